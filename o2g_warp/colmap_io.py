"""COLMAP models (``sparse/``) written and read with pycolmap: PINHOLE cameras, one per image.

Camera ``name`` is the image file name. Images keep COLMAP's convention: world-to-camera
pose, pixel (0, 0) at the top-left corner of the image.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from o2g_warp.atomic import atomic_dir
from o2g_warp.cameras import PinholeCamera
from o2g_warp.errors import InputError

_MODEL_FILES = ("cameras", "images", "points3D")


def write_model(sparse_dir: str | os.PathLike[str], cameras: Sequence[PinholeCamera],
                points: np.ndarray | None = None, colors: np.ndarray | None = None) -> None:
    """Write a COLMAP binary model atomically (the folder is replaced as a whole).

    Args:
        sparse_dir: Target folder (``ws.sparse_dir``).
        cameras: One camera per image; ``name`` is the image file name (unique).
        points: (N, 3) world points (metres), optional.
        colors: (N, 3) uint8 colours of ``points``, optional.

    Raises:
        InputError: Duplicate or empty names, skewed intrinsics, bad point arrays.
    """
    import pycolmap

    names = [c.name for c in cameras]
    if any(not n for n in names) or len(set(names)) != len(names):
        raise InputError(sparse_dir, "cameras need unique, non-empty image names")
    rec = pycolmap.Reconstruction()
    for i, cam in enumerate(cameras, start=1):
        if abs(cam.K[0, 1]) > 1e-9 * cam.fx:
            raise InputError(sparse_dir, f"camera {cam.name!r} has skew; PINHOLE cannot hold it")
        c = pycolmap.Camera(model="PINHOLE", width=cam.width, height=cam.height,
                            params=[cam.fx, cam.fy, cam.cx, cam.cy], camera_id=i)
        rec.add_camera_with_trivial_rig(c)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(cam.R), cam.t)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=cam.name, camera_id=i, image_id=i),
                                         pose)
    if points is not None:
        pts = np.asarray(points, np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
            raise InputError(sparse_dir, "points must be a finite (N, 3) array")
        cols = (np.full((len(pts), 3), 128, np.uint8) if colors is None
                else np.asarray(colors, np.uint8).reshape(len(pts), 3))
        for p, col in zip(pts, cols, strict=True):
            rec.add_point3D(p, pycolmap.Track(), col)
    with atomic_dir(sparse_dir) as tmp:
        rec.write_binary(str(tmp))


def _find_model_format(d: Path) -> str:
    if all((d / f"{n}.bin").is_file() for n in _MODEL_FILES):
        return "bin"
    if all((d / f"{n}.txt").is_file() for n in _MODEL_FILES):
        return "txt"
    if (d / "0").is_dir():
        return _find_model_format(d / "0")
    raise InputError(d, "not a COLMAP model folder (expected cameras/images/points3D "
                        ".bin or .txt)")


def read_model(sparse_dir: str | os.PathLike[str]
               ) -> tuple[list[PinholeCamera], np.ndarray, np.ndarray]:
    """Read a COLMAP model (binary or text) into pinhole cameras and points.

    Cameras of model PINHOLE and SIMPLE_PINHOLE are taken as they are; models with
    distortion are refused (undistort first).

    Args:
        sparse_dir: Model folder (a ``0/`` sub-folder is also accepted).

    Returns:
        cameras: Sorted by image name.
        points: (N, 3) float64 world points.
        colors: (N, 3) uint8.

    Raises:
        InputError: Missing, truncated or malformed model; unsupported camera model.
    """
    import pycolmap

    d = Path(sparse_dir)
    if not d.is_dir():
        raise InputError(d, "COLMAP model folder not found")
    _find_model_format(d)
    if (d / "0").is_dir() and not (d / "cameras.bin").exists() and not (
            d / "cameras.txt").exists():
        d = d / "0"
    try:
        rec = pycolmap.Reconstruction(str(d))
    except Exception as e:  # pycolmap raises plain RuntimeError/ValueError subclasses
        raise InputError(d, f"cannot read COLMAP model ({type(e).__name__}: {e})") from e
    cams: list[PinholeCamera] = []
    for _, im in sorted(rec.images.items(), key=lambda kv: kv[1].name):
        c = im.camera
        model = str(c.model).split(".")[-1]
        p = np.asarray(c.params, np.float64)
        if model == "PINHOLE":
            fx, fy, cx, cy = p
        elif model == "SIMPLE_PINHOLE":
            fx, cx, cy = p
            fy = fx
        else:
            raise InputError(d, f"image {im.name!r}: camera model {model} has distortion; "
                                "undistort the images first (colmap image_undistorter)")
        if not im.has_pose:
            raise InputError(d, f"image {im.name!r} has no pose")
        m = np.asarray(im.cam_from_world().matrix(), np.float64)
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        cam = PinholeCamera.__new__(PinholeCamera)
        cam.K, cam.R, cam.t = K, m[:, :3].copy(), m[:, 3].copy()
        cam.width, cam.height, cam.name, cam.meta = int(c.width), int(c.height), im.name, {}
        cam.validate(str(d))
        cams.append(cam)
    if not cams:
        raise InputError(d, "COLMAP model holds no images")
    ids = sorted(rec.points3D)
    pts = np.array([rec.points3D[i].xyz for i in ids], np.float64).reshape(-1, 3)
    cols = np.array([rec.points3D[i].color for i in ids], np.uint8).reshape(-1, 3)
    return cams, pts, cols


def copy_model(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
    """Validate a COLMAP model folder and rewrite it as binary into ``dst``."""
    cams, pts, cols = read_model(src)
    write_model(dst, cams, pts, cols)
