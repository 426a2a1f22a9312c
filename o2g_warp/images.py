"""Image reading with clear errors: 8/16-bit, grey or RGB(A), to float32 RGB in [0, 1].

Every image is checked before it is used: the size its header claims must fit the
machine (:func:`o2g_warp.limits.max_decoded_pixels`), and its pixels are decoded in full
(a truncated or corrupt file is refused, never padded with zeros).
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Literal

import numpy as np

from o2g_warp import limits
from o2g_warp.atomic import save_image as write_image
from o2g_warp.errors import InputError

__all__ = ["check_image", "image_size", "open_image", "read_image", "read_raw", "write_image"]

TIFF_SUFFIXES = (".tif", ".tiff", ".ntf")


def _check_size(p: Path, width: int, height: int, channels: int = 1) -> None:
    limit = limits.max_decoded_pixels()
    if width < 1 or height < 1:
        raise InputError(p, f"image header claims an empty image ({width}x{height})")
    if width * height * max(channels, 3) > 3 * limit:
        raise InputError(p, f"image header claims {width}x{height} pixels, more than the "
                            f"{limit} this machine decodes "
                            f"({limits.human_bytes(limits.machine_memory_bytes())} of memory)")


def _read_pil(p: Path, decode: bool) -> tuple[np.ndarray | None, tuple[int, int]]:
    """PIL: raises UnidentifiedImageError for formats PIL does not know."""
    from PIL import Image, UnidentifiedImageError

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        try:
            im = Image.open(p)
        except UnidentifiedImageError:
            raise
        except Image.DecompressionBombError as e:
            raise InputError(p, f"image header claims too many pixels to decode ({e})") from e
        except (OSError, SyntaxError, ValueError, EOFError, MemoryError) as e:
            raise InputError(p, f"corrupt image header ({e})") from e
        with im:
            size = int(im.width), int(im.height)
            _check_size(p, *size)
            if not decode:
                return None, size
            try:
                im.load()
                arr = np.asarray(im)
            except (OSError, SyntaxError, ValueError, EOFError, MemoryError) as e:
                raise InputError(p, f"truncated or corrupt image ({e})") from e
    return arr, size


def _read_rasterio(p: Path, decode: bool) -> tuple[np.ndarray | None, tuple[int, int]]:
    import rasterio
    from rasterio.errors import RasterioError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)
            with rasterio.open(p) as ds:
                size = int(ds.width), int(ds.height)
                _check_size(p, *size, channels=int(ds.count))
                if not decode:
                    return None, size
                if ds.count < 1:
                    raise InputError(p, "image has no bands")
                arr = np.moveaxis(ds.read(), 0, -1)
    except (RasterioError, MemoryError, ValueError) as e:
        raise InputError(p, f"cannot read image ({e})") from e
    return arr, size


def open_image(p: Path, decode: bool, prefer: Literal["pil", "rasterio"]
               ) -> tuple[np.ndarray | None, tuple[int, int]]:
    """Check an image's header and, with ``decode``, decode its pixels in full.

    Args:
        p: Image file.
        decode: Decode the pixels (else only the header is read).
        prefer: ``"rasterio"`` reads TIFF and NITF with GDAL first (see :func:`read_raw`).

    Returns:
        The pixels as stored (``None`` without ``decode``) and (width, height).

    Raises:
        InputError: Missing, truncated, corrupt or oversized file.
    """
    from PIL import UnidentifiedImageError

    if not p.is_file():
        raise InputError(p, "image not found")
    if prefer == "rasterio" and p.suffix.lower() in TIFF_SUFFIXES:
        return _read_rasterio(p, decode)
    try:
        return _read_pil(p, decode)
    except UnidentifiedImageError as e:
        # Formats PIL does not know (multi-band or 16-bit RGB TIFF, NITF, JPEG 2000): GDAL.
        try:
            return _read_rasterio(p, decode)
        except InputError:
            raise InputError(p, f"cannot read image ({e})") from e


def read_raw(path: str | os.PathLike[str], prefer: Literal["pil", "rasterio"] = "pil"
             ) -> np.ndarray:
    """Decode an image in full, in its stored dtype.

    Args:
        path: PNG, JPEG, TIFF or another format PIL or GDAL reads.
        prefer: ``"rasterio"`` reads TIFF and NITF with GDAL first; otherwise PIL first,
            GDAL for what PIL does not identify.

    Returns:
        (H, W, C) array, C >= 1.

    Raises:
        InputError: Missing, truncated, corrupt or oversized file.
    """
    arr, _ = open_image(Path(path), True, prefer)
    assert arr is not None
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or 0 in arr.shape:
        raise InputError(path, f"unsupported image shape {arr.shape}")
    return arr


def read_image(path: str | os.PathLike[str]) -> np.ndarray:
    """Read an image as float32 RGB.

    Integer images are divided by their type's maximum (255 or 65535); grey images are
    repeated to three channels; alpha is dropped.

    Args:
        path: PNG, JPEG or TIFF file.

    Returns:
        (H, W, 3) float32 in [0, 1].

    Raises:
        InputError: Missing, truncated, corrupt, oversized or unreadable file.
    """
    p = Path(path)
    arr = read_raw(p)
    if arr.shape[-1] == 1:
        arr = arr[..., 0]
    if arr.dtype == np.uint8:
        out = arr.astype(np.float32) / 255.0
    elif arr.dtype == np.uint16:
        out = arr.astype(np.float32) / 65535.0
    elif arr.dtype.kind == "f":
        out = np.clip(arr.astype(np.float32), 0.0, 1.0)
    elif arr.dtype == bool:
        out = arr.astype(np.float32)
    elif arr.dtype.kind in "iu":
        out = arr.astype(np.float32) / float(np.iinfo(arr.dtype).max)
    else:
        raise InputError(p, f"unsupported pixel type {arr.dtype}")
    if out.ndim == 2:
        out = np.repeat(out[..., None], 3, axis=-1)
    if out.ndim != 3 or out.shape[-1] < 3:
        raise InputError(p, f"unsupported image shape {arr.shape}")
    return np.ascontiguousarray(out[..., :3])


def check_image(path: str | os.PathLike[str]) -> tuple[int, int]:
    """Decode an image in full to prove it readable, and return its (width, height).

    Raises:
        InputError: Missing, truncated, corrupt or oversized file.
    """
    h, w = read_raw(path).shape[:2]
    return int(w), int(h)


def image_size(path: str | os.PathLike[str]) -> tuple[int, int]:
    """(width, height) of an image file from its header, without decoding its pixels.

    Raises:
        InputError: Missing or unreadable file, or a header claiming more pixels than
            the machine decodes.
    """
    return open_image(Path(path), False, "pil")[1]


def resize_box(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """Box-filtered resize of an (H, W, 3) float32 image to (height, width, 3), channel by
    channel (PIL's float mode).
    """
    from PIL import Image

    chans = [np.asarray(Image.fromarray(np.ascontiguousarray(image[..., c], np.float32))
                        .resize((width, height), Image.Resampling.BOX)) for c in range(3)]
    return np.stack(chans, axis=-1).astype(np.float32)
