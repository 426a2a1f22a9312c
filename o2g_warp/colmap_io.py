"""COLMAP models (``sparse/``) written and read with pycolmap: PINHOLE cameras, one per image.

Camera ``name`` is the image file name. Images keep COLMAP's convention: world-to-camera
pose, pixel (0, 0) at the top-left corner of the image.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from o2g_warp import limits
from o2g_warp.atomic import atomic_dir
from o2g_warp.cameras import PinholeCamera
from o2g_warp.errors import InputError

_MODEL_FILES = ("cameras", "images", "points3D")

_CAMERA_PARAMS = {0: 3, 1: 4, 2: 4, 3: 5, 4: 8, 5: 8, 6: 12, 7: 5, 8: 4, 9: 5, 10: 12, 11: 16}
"""COLMAP camera model id -> number of parameters (SIMPLE_PINHOLE, PINHOLE, ...)."""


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


def _check_binary_model(d: Path) -> None:
    """Walk the records of ``cameras.bin``, ``images.bin`` and ``points3D.bin``.

    Every count and length must fit the file, which must end with the last record, so
    that a corrupt or crafted file is refused before pycolmap allocates for it.

    Raises:
        InputError: Naming the file and the first record that does not fit.
    """
    def fail(path: Path, what: str) -> InputError:
        return InputError(path, f"corrupt COLMAP binary file: {what}")

    for name in _MODEL_FILES:
        path = d / f"{name}.bin"
        data = path.read_bytes()
        if len(data) < 8:
            raise fail(path, "shorter than its record count")
        (count,), pos = struct.unpack_from("<Q", data, 0), 8
        if count > len(data):
            raise fail(path, f"claims {count} records in {len(data)} bytes")
        for i in range(count):
            if name == "cameras":
                if pos + 24 > len(data):
                    raise fail(path, f"camera record {i} is cut off")
                model_id = struct.unpack_from("<i", data, pos + 4)[0]
                if model_id not in _CAMERA_PARAMS:
                    raise fail(path, f"camera record {i} has unknown model id {model_id}")
                pos += 24 + 8 * _CAMERA_PARAMS[model_id]
            elif name == "images":
                end = data.find(b"\0", pos + 64)
                if pos + 64 > len(data) or end < 0 or end + 9 > len(data):
                    raise fail(path, f"image record {i} is cut off")
                try:
                    data[pos + 64:end].decode("utf-8")
                except UnicodeDecodeError:
                    raise fail(path, f"image record {i} has a name that is not UTF-8") from None
                n2d = struct.unpack_from("<Q", data, end + 1)[0]
                pos = end + 9
                if n2d > (len(data) - pos) // 24:
                    raise fail(path, f"image record {i} claims {n2d} 2D points")
                pos += 24 * n2d
            else:
                if pos + 51 > len(data):
                    raise fail(path, f"point record {i} is cut off")
                track = struct.unpack_from("<Q", data, pos + 43)[0]
                pos += 51
                if track > (len(data) - pos) // 8:
                    raise fail(path, f"point record {i} claims a track of {track}")
                pos += 8 * track
            if pos > len(data):
                raise fail(path, f"record {i} runs past the end of the file")
        if pos != len(data):
            raise fail(path, f"{len(data) - pos} bytes follow the last of {count} records")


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
    if _find_model_format(d) == "bin":
        _check_binary_model(d)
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
        if cam.width * cam.height > limits.max_decoded_pixels():
            raise InputError(d, f"image {im.name!r}: camera size {cam.width}x{cam.height} is "
                                "more than this machine can hold")
        name = Path(im.name)
        if not im.name or name.is_absolute() or ".." in name.parts:
            raise InputError(d, f"image name {im.name!r} must be a relative path inside the "
                                "images folder")
        cams.append(cam)
    if not cams:
        raise InputError(d, "COLMAP model holds no images")
    ids = sorted(rec.points3D)
    pts = np.array([rec.points3D[i].xyz for i in ids], np.float64).reshape(-1, 3)
    cols = np.array([rec.points3D[i].color for i in ids], np.uint8).reshape(-1, 3)
    if not np.all(np.isfinite(pts)):
        raise InputError(d, f"{int((~np.isfinite(pts)).any(1).sum())} 3D points have NaN or "
                            "Inf coordinates")
    return cams, pts, cols
