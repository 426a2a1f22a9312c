"""External MVS input: a point cloud (learned MVS, LiDAR tile) or per-view depth maps.

Both go through the same checks as our own results: the data must lie in the scene's ENU
frame and overlap the cameras' footprint, otherwise the error names the file and what
was found (a cloud in UTM or ECEF coordinates falls outside every image).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from o2g_warp import logs
from o2g_warp.cameras import PinholeCamera
from o2g_warp.errors import InputError
from o2g_warp.mvs.planesweep import DepthMap
from o2g_warp.pointcloud import PointCloud, read_points

_log = logs.get("mvs")


def visible_mask(xyz: np.ndarray, cameras: Sequence[PinholeCamera]) -> np.ndarray:
    """(N,) bool: the point projects inside at least one image, in front of the camera."""
    seen = np.zeros(len(xyz), bool)
    for cam in cameras:
        uv, z = cam.project(xyz)
        seen |= ((z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0)
                 & (uv[:, 1] < cam.height))
    return seen


def sample_colours(xyz: np.ndarray, cameras: Sequence[PinholeCamera],
                   images: Sequence[np.ndarray]) -> np.ndarray:
    """Colour of each point from the most nadir view that sees it (occlusion ignored).

    Args:
        xyz: (N, 3) points.
        cameras: Cameras of ``images``.
        images: (H, W, 3) float RGB per camera.

    Returns:
        (N, 3) uint8 colours (grey where no view sees the point).
    """
    out = np.full((len(xyz), 3), 128, np.uint8)
    best = np.full(len(xyz), np.inf)
    for cam, img in zip(cameras, images, strict=True):
        uv, z = cam.project(xyz)
        ok = ((z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0)
              & (uv[:, 1] < cam.height))
        ray = cam.center[None] - xyz
        off = 1.0 - ray[:, 2] / np.linalg.norm(ray, axis=1)
        take = ok & (off < best)
        j = np.clip(uv[take, 0].astype(int), 0, cam.width - 1)
        i = np.clip(uv[take, 1].astype(int), 0, cam.height - 1)
        out[take] = np.clip(np.round(img[i, j] * 255), 0, 255).astype(np.uint8)
        best[take] = off[take]
    return out


def check_overlap(path: str | os.PathLike[str], xyz: np.ndarray,
                  cameras: Sequence[PinholeCamera], min_fraction: float) -> np.ndarray:
    """Refuse a cloud that mostly misses the cameras' footprint.

    Returns:
        The visibility mask (N,).

    Raises:
        InputError: Fewer than ``min_fraction`` of the points are seen by any camera.
    """
    seen = visible_mask(xyz, cameras)
    frac = float(seen.mean()) if len(seen) else 0.0
    if frac < min_fraction:
        lo, hi = xyz.min(axis=0), xyz.max(axis=0)
        centres = np.array([c.center for c in cameras])
        raise InputError(path, f"only {100 * frac:.1f}% of its {len(xyz)} points fall inside "
                               f"the cameras' footprint (need {100 * min_fraction:.0f}%); "
                               f"cloud spans x {lo[0]:.1f}..{hi[0]:.1f}, y {lo[1]:.1f}.."
                               f"{hi[1]:.1f}, z {lo[2]:.1f}..{hi[2]:.1f} m while camera "
                               f"centres span x {centres[:, 0].min():.1f}.."
                               f"{centres[:, 0].max():.1f}, y {centres[:, 1].min():.1f}.."
                               f"{centres[:, 1].max():.1f}; is it in another frame? "
                               "expected the scene's local ENU metres (geo.json)")
    return seen


def load_points(path: str | os.PathLike[str], cameras: Sequence[PinholeCamera],
                images: Sequence[np.ndarray], min_fraction: float) -> PointCloud:
    """Read an external cloud, check its frame, keep the visible points, add colours.

    Args:
        path: PLY, LAS or LAZ file in the scene's ENU frame (metres).
        cameras: Scene cameras.
        images: Their images (for colours when the file has none; iterated once, so a
            lazy sequence such as :meth:`o2g_warp.mvs.scene.MVSScene.images` reads one at
            a time).
        min_fraction: Smallest visible fraction accepted.

    Returns:
        The visible part of the cloud with colours (normals as in the file or None).
    """
    pc = read_points(path)
    seen = check_overlap(path, pc.xyz, cameras, min_fraction)
    if not seen.all():
        _log.warning(f"o2g mvs: warning: {path}: {int((~seen).sum())} points outside every image "
                     "were dropped")
    pc = pc.subset(seen)
    if pc.rgb is None:
        pc.rgb = sample_colours(pc.xyz, cameras, images)
    return pc


def load_depths(folder: str | os.PathLike[str], cameras: Sequence[PinholeCamera]
                ) -> list[DepthMap]:
    """Read external depth maps ``<image stem>.npz`` (key ``depth``) or ``<stem>.npy``.

    Depth is camera z in metres (<= 0 or non-finite = invalid). A map may have any size
    with the image's aspect ratio; its camera is scaled to match. An optional
    ``confidence`` array (same shape) is kept.

    Args:
        folder: Folder of depth files.
        cameras: Scene cameras (full resolution).

    Returns:
        One depth map per camera that has a file.

    Raises:
        InputError: Missing folder, no matching file, wrong shape or content.
    """
    d = Path(folder)
    if not d.is_dir():
        raise InputError(d, "depth map folder not found")
    maps: list[DepthMap] = []
    names = {Path(c.name).stem for c in cameras}
    stray = sorted(p.name for p in d.iterdir() if p.suffix in (".npz", ".npy")
                   and p.stem not in names)
    if stray:
        _log.warning(f"o2g mvs: warning: {d}: ignoring {len(stray)} depth file(s) without a camera "
                     f"({', '.join(stray[:3])}{', ...' if len(stray) > 3 else ''})")
    for cam in cameras:
        stem = Path(cam.name).stem
        path = next((p for p in (d / f"{stem}.npz", d / f"{stem}.npy") if p.is_file()), None)
        if path is None:
            continue
        try:
            if path.suffix == ".npz":
                with np.load(path) as z:
                    if "depth" not in z:
                        raise InputError(path, f"no 'depth' array (has {', '.join(z.files)})")
                    depth = np.asarray(z["depth"], np.float64)
                    conf = np.asarray(z["confidence"], np.float32) if "confidence" in z else None
                    planar = np.asarray(z["planar"], bool) if "planar" in z else None
            else:
                depth = np.asarray(np.load(path), np.float64)
                conf = planar = None
        except (OSError, ValueError) as e:
            raise InputError(path, f"cannot read depth map ({e})") from e
        depth = np.squeeze(depth)
        if depth.ndim != 2:
            raise InputError(path, f"depth has shape {depth.shape}, expected (H, W)")
        h, w = depth.shape
        factor = w / cam.width
        if abs(cam.height * factor - h) > 1.0:
            raise InputError(path, f"depth map is {w}x{h} but image {cam.name} is "
                                   f"{cam.width}x{cam.height} (aspect ratios differ)")
        sc = cam if (w, h) == (cam.width, cam.height) else cam.scaled(factor)
        sc = PinholeCamera(sc.K, sc.R, sc.t, w, h, cam.name)
        valid = np.isfinite(depth) & (depth > 0)
        if not valid.any():
            raise InputError(path, "depth map holds no valid (positive, finite) depth")
        dm = DepthMap(name=cam.name, camera=sc,
                      depth=np.where(valid, depth, 0.0),
                      height=np.full((h, w), np.nan, np.float32),
                      confidence=(conf if conf is not None and conf.shape == (h, w)
                                  else valid.astype(np.float32)),
                      views=np.zeros((h, w), np.float32),
                      planar=(planar & valid if planar is not None and planar.shape == (h, w)
                              else None))
        pts = dm.points()
        dm.height = pts[..., 2].astype(np.float32)
        maps.append(dm)
    if not maps:
        raise InputError(d, f"no depth map matches an image of the scene (expected "
                            f"<image stem>.npz, e.g. {Path(cameras[0].name).stem}.npz)")
    return maps
