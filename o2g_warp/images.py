"""Image reading with clear errors: 8/16-bit, grey or RGB(A), to float32 RGB in [0, 1]."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from o2g_warp.atomic import save_image as write_image
from o2g_warp.errors import InputError

__all__ = ["image_size", "read_image", "write_image"]


def read_image(path: str | os.PathLike[str]) -> np.ndarray:
    """Read an image as float32 RGB.

    Integer images are divided by their type's maximum (255 or 65535); grey images are
    repeated to three channels; alpha is dropped.

    Args:
        path: PNG, JPEG or TIFF file.

    Returns:
        (H, W, 3) float32 in [0, 1].

    Raises:
        InputError: Missing, truncated or unreadable file.
    """
    from PIL import Image, UnidentifiedImageError

    p = Path(path)
    if not p.is_file():
        raise InputError(p, "image not found")
    try:
        with Image.open(p) as im:
            im.load()
            arr = np.asarray(im)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        try:
            import rasterio

            with rasterio.open(p) as ds:
                arr = np.moveaxis(ds.read(), 0, -1)
        except Exception:
            raise InputError(p, f"cannot read image ({e})") from e
    if arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    if arr.dtype == np.uint8:
        out = arr.astype(np.float32) / 255.0
    elif arr.dtype == np.uint16:
        out = arr.astype(np.float32) / 65535.0
    elif arr.dtype.kind == "f":
        out = np.clip(arr.astype(np.float32), 0.0, 1.0)
    elif arr.dtype == bool:
        out = arr.astype(np.float32)
    else:
        out = arr.astype(np.float32) / float(np.iinfo(arr.dtype).max)
    if out.ndim == 2:
        out = np.repeat(out[..., None], 3, axis=-1)
    if out.ndim != 3 or out.shape[-1] < 3:
        raise InputError(p, f"unsupported image shape {arr.shape}")
    return np.ascontiguousarray(out[..., :3])


def image_size(path: str | os.PathLike[str]) -> tuple[int, int]:
    """(width, height) of an image file without decoding its pixels."""
    from PIL import Image, UnidentifiedImageError

    p = Path(path)
    if not p.is_file():
        raise InputError(p, "image not found")
    try:
        with Image.open(p) as im:
            return int(im.width), int(im.height)
    except (UnidentifiedImageError, OSError) as e:
        raise InputError(p, f"cannot read image header ({e})") from e
