"""Scene readers into a workspace: a COLMAP model plus images, or a Skyfall-GS style scene.

Skyfall-GS layout: ``images/``, ``transforms_train.json``, ``transforms_test.json``
(NeRF-style frames with OpenGL camera axes, camera-to-world), ``points3D.txt`` (COLMAP text
points) and optional ``masks/``. Training views become the workspace's images and COLMAP
model; test views go to the held-out ``gt/test/`` folder.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp import colmap_io
from o2g_warp.atomic import atomic_path, write_json
from o2g_warp.cameras import PinholeCamera, save_cameras
from o2g_warp.errors import InputError
from o2g_warp.geo import GeoFrame
from o2g_warp.images import check_image
from o2g_warp.views import ViewMeta, save_views
from o2g_warp.workspace import Workspace

_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")


def check_image_sizes(cameras: Sequence[PinholeCamera], images_dir: Path) -> dict[str, Path]:
    """Find each camera's image, decode it in full and check its size.

    Returns:
        Image path per camera name.

    Raises:
        InputError: Missing image, or a size that disagrees with the camera.
    """
    out: dict[str, Path] = {}
    for cam in cameras:
        p = images_dir / cam.name
        if not p.is_file():
            raise InputError(p, f"image of camera {cam.name!r} not found")
        w, h = check_image(p)
        if (w, h) != (cam.width, cam.height):
            raise InputError(p, f"image is {w}x{h} but its camera says "
                                f"{cam.width}x{cam.height}")
        out[cam.name] = p
    return out


def _copy(src: Path, dst: Path) -> None:
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def frame_from_points(points: np.ndarray, cameras: Sequence[PinholeCamera]) -> GeoFrame:
    """A synthetic-style geo frame (no CRS) bounding the points, or the camera centres."""
    ref = points if len(points) >= 4 else np.array([c.center for c in cameras])
    lo, hi = np.percentile(ref, 1, axis=0), np.percentile(ref, 99, axis=0)
    pad = 0.05 * max(float(hi[0] - lo[0]), float(hi[1] - lo[1]), 1.0)
    z0, z1 = float(lo[2]), float(hi[2])
    if z1 - z0 < 1.0:
        z0, z1 = z0 - 1.0, z1 + 1.0
    return GeoFrame(aoi=(float(lo[0] - pad), float(lo[1] - pad), float(hi[0] + pad),
                         float(hi[1] + pad)), z_range=(z0, z1),
                    extra={"source": "bounds of the imported points"})


def import_colmap(model_dir: str | os.PathLike[str], images_dir: str | os.PathLike[str],
                  out: str | os.PathLike[str], geo: GeoFrame | None = None) -> Workspace:
    """Create a workspace from a COLMAP model and its images.

    Args:
        model_dir: COLMAP model folder (binary or text; PINHOLE/SIMPLE_PINHOLE).
        images_dir: Folder holding the images named in the model.
        out: Workspace folder.
        geo: Geo frame; default: no CRS, AOI from the model's points.

    Returns:
        The workspace.

    Raises:
        InputError: Malformed model, missing images or size mismatches (nothing written).
    """
    cams, pts, cols = colmap_io.read_model(model_dir)
    paths = check_image_sizes(cams, Path(images_dir))
    ws = Workspace(out)
    frame = geo or frame_from_points(pts, cams)
    for name, p in paths.items():
        _copy(p, ws.images_dir / name)
    colmap_io.write_model(ws.sparse_dir, cams, pts, cols)
    save_views(ws.views_json, {c.name: ViewMeta() for c in cams})
    frame.save(ws.geo_json)
    return ws


def _load_transforms(path: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    if not path.is_file():
        raise InputError(path, "transforms file not found")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(path, f"not valid JSON ({e})") from e
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list):
        raise InputError(path, "expected an object with a 'frames' list")
    defaults = {k: v for k, v in data.items() if k != "frames"}
    if "camera_angle_x" in defaults and "fl_x" not in defaults and "w" in defaults:
        defaults["fl_x"] = 0.5 * float(defaults["w"]) / np.tan(
            0.5 * float(defaults["camera_angle_x"]))
    return defaults, data["frames"]


def _resolve_image(scene: Path, file_path: str, source: Path) -> Path:
    p = (scene / file_path).resolve()
    if p.is_file():
        return p
    for ext in _IMAGE_EXTS:
        q = p.with_name(p.name + ext)
        if q.is_file():
            return q
    raise InputError(source, f"image {file_path!r} of a frame not found under {scene}")


def read_transforms(path: str | os.PathLike[str], scene_dir: str | os.PathLike[str] | None = None,
                    need_images: bool = True) -> list[tuple[PinholeCamera, Path | None]]:
    """Read NeRF-style frames into cameras named by their image file name.

    Image sizes missing from the file are taken from the images; present ones are checked
    against them.

    Returns:
        (camera, image path or None) per frame.
    """
    p = Path(path)
    scene = Path(scene_dir) if scene_dir is not None else p.parent
    defaults, frames = _load_transforms(p)
    out: list[tuple[PinholeCamera, Path | None]] = []
    for fr in frames:
        if not isinstance(fr, dict) or "file_path" not in fr:
            raise InputError(p, "a frame lacks 'file_path'")
        img = _resolve_image(scene, str(fr["file_path"]), p) if need_images else None
        merged = dict(defaults)
        merged.update(fr)
        if img is not None:
            w, h = check_image(img)
            if ("w" in merged and int(merged["w"]) != w) or ("h" in merged and
                                                           int(merged["h"]) != h):
                raise InputError(img, f"image is {w}x{h} but {p.name} says "
                                      f"{merged['w']}x{merged['h']}")
            merged["w"], merged["h"] = w, h
        cam = PinholeCamera.from_nerf_frame(merged, None, str(p))
        cam.name = img.name if img is not None else Path(str(fr["file_path"])).name
        out.append((cam, img))
    if not out:
        raise InputError(p, "no frames")
    return out


def read_points3d_txt(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Parse COLMAP ``points3D.txt`` (``ID X Y Z R G B ERROR TRACK...``).

    Returns:
        (N, 3) float64 points and (N, 3) uint8 colours.

    Raises:
        InputError: A malformed line (its number is named).
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "points file not found")
    xyz, rgb = [], []
    for n, line in enumerate(p.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        try:
            vals = [float(v) for v in parts[1:7]]
        except ValueError as e:
            raise InputError(p, f"line {n}: {e}") from e
        if len(vals) < 6 or not np.all(np.isfinite(vals)):
            raise InputError(p, f"line {n}: expected 'ID X Y Z R G B ...' with finite values")
        xyz.append(vals[:3])
        rgb.append(vals[3:6])
    return (np.asarray(xyz, np.float64).reshape(-1, 3),
            np.clip(np.asarray(rgb), 0, 255).astype(np.uint8).reshape(-1, 3))


def import_skyfall(scene_dir: str | os.PathLike[str], out: str | os.PathLike[str]) -> Workspace:
    """Create a workspace from a Skyfall-GS style scene folder.

    Args:
        scene_dir: Folder with ``images/``, ``transforms_train.json``,
            ``transforms_test.json`` (optional), ``points3D.txt`` (optional), ``masks/``.
        out: Workspace folder.

    Returns:
        The workspace.
    """
    scene = Path(scene_dir)
    train = read_transforms(scene / "transforms_train.json", scene)
    test_path = scene / "transforms_test.json"
    test = read_transforms(test_path, scene) if test_path.is_file() else []
    pts_path = scene / "points3D.txt"
    pts, cols = (read_points3d_txt(pts_path) if pts_path.is_file()
                 else (np.zeros((0, 3)), np.zeros((0, 3), np.uint8)))
    cams = [c for c, _ in train]
    ws = Workspace(out)
    frame = frame_from_points(pts, cams)
    for cam, img in train:
        assert img is not None
        _copy(img, ws.images_dir / cam.name)
        mask = scene / "masks" / img.name
        if mask.is_file():
            _copy(mask, ws.masks_dir / cam.name)
    colmap_io.write_model(ws.sparse_dir, cams, pts, cols)
    views = {c.name: ViewMeta(split="train") for c in cams}
    if test:
        for cam, img in test:
            assert img is not None
            _copy(img, ws.gt_test_images_dir / cam.name)
        save_cameras(ws.gt_test_cameras, [c for c, _ in test])
        views.update({c.name: ViewMeta(split="test") for c, _ in test})
    save_views(ws.views_json, views)
    frame.save(ws.geo_json)
    return ws


def write_transforms(path: str | os.PathLike[str], cameras: Sequence[PinholeCamera],
                     prefix: str = "images/") -> None:
    """Write NeRF-style ``transforms.json`` (per-frame intrinsics) atomically."""
    frames = []
    for c in cameras:
        fr = c.to_nerf_frame()
        fr["file_path"] = prefix + c.name
        frames.append(fr)
    write_json(path, {"frames": frames})


def export_transforms(ws: Workspace, out_dir: str | os.PathLike[str]) -> None:
    """Write ``transforms_train.json`` (and ``transforms_test.json`` when the workspace has
    held-out cameras) for the workspace's cameras into ``out_dir``.
    """
    from o2g_warp.cameras import load_cameras

    cams, _, _ = colmap_io.read_model(ws.sparse_dir)
    write_transforms(Path(out_dir) / "transforms_train.json", cams)
    if ws.gt_test_cameras.is_file():
        write_transforms(Path(out_dir) / "transforms_test.json",
                         load_cameras(ws.gt_test_cameras), prefix="test/")
