"""Satellite inputs: RPC metadata (Sat-NeRF JSON, GeoTIFF RPC tags) and image radiometry.

Two sources of cameras are read:

* Sat-NeRF JSON (one file per image, as in DFC2019 / Sat-NeRF): ``img``, ``width``,
  ``height``, ``min_alt``, ``max_alt``, ``sun_elevation``, ``sun_azimuth``,
  ``acquisition_date`` (``YYYYmmddHHMMSS``), ``rpc`` (offsets, scales, 20-term lists) and
  optionally ``keypoints`` (``2d_coordinates`` and ``pts3d_indices`` into ``pts3d.npy``).
* GeoTIFF files whose GDAL ``RPC`` metadata domain holds the model (read with rasterio).
  When the image lies outside the model's normalisation box but has the box's size, the
  file is a crop that kept the full-image RPC offsets: the model is shifted so that it
  describes the crop (centred on the box), and the shift is reported.

Radiometry (what ``images/`` in the workspace holds, 8-bit RGB PNG):

* 8-bit images are kept as they are (value / 255).
* Deeper images (e.g. 11/12-bit panchromatic in uint16) are mapped linearly so that the
  ``low`` and ``high`` percentiles of the valid (non-zero) pixels become 0 and 1, then
  clipped; the percentiles are a config value and the (low, high) values are reported.
* Grey images are repeated to three channels.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp.errors import InputError
from o2g_warp.sat.rpc import RPCModel


@dataclass
class SatImage:
    """One satellite image and its camera metadata (pixels are read on demand).

    Attributes:
        name: Output image file name in the workspace (``<stem>.png``).
        image_path: Source image file.
        rpc: The RPC model, in this image's pixel frame (RPC convention).
        width: Image width (pixels).
        height: Image height (pixels).
        min_alt: Lowest scene height (metres, ellipsoidal).
        max_alt: Highest scene height (metres, ellipsoidal).
        sun_elevation_deg: Sun elevation (degrees) or None.
        sun_azimuth_deg: Sun azimuth clockwise from north (degrees) or None.
        date: Acquisition time, ISO 8601, or None.
        rpc_path: File the RPC came from.
        keypoints: (K, 2) float64 tie-point (col, row) in RPC pixels, or None.
        keypoint_ids: (K,) int64 indices into the scene's ``pts3d.npy``, or None.
        extra: Notes (crop shift, source format).
    """

    name: str
    image_path: Path
    rpc: RPCModel
    width: int
    height: int
    min_alt: float
    max_alt: float
    sun_elevation_deg: float | None = None
    sun_azimuth_deg: float | None = None
    date: str | None = None
    rpc_path: Path | None = None
    keypoints: np.ndarray | None = None
    keypoint_ids: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def parse_date(text: str | None) -> str | None:
    """``YYYYmmddHHMMSS`` (or an ISO string) to ISO 8601 UTC; None stays None."""
    if text is None or str(text).strip() == "":
        return None
    s = str(text).strip()
    if s.isdigit() and len(s) == 14:
        dt = datetime.strptime(s, "%Y%m%d%H%M%S").replace(tzinfo=UTC)
        return dt.strftime("%Y-%m-%dT%H:%M:%SZ")
    return s


def _date(value: Any, source: Path) -> str | None:
    if value is not None and not isinstance(value, str | int):
        raise InputError(source, f"'acquisition_date' is not a date: {str(value)[:40]!r}")
    try:
        return parse_date(None if value is None else str(value))
    except ValueError:
        raise InputError(source, f"'acquisition_date' {str(value)[:40]!r} is not a date "
                                 "(YYYYmmddHHMMSS)") from None


def _opt_float(d: dict[str, Any], key: str, source: Path) -> float | None:
    if d.get(key) is None:
        return None
    try:
        v = float(d[key])
    except (TypeError, ValueError, OverflowError):
        raise InputError(source, f"{key!r} is not a number: {str(d[key])[:40]!r}") from None
    if not math.isfinite(v):
        raise InputError(source, f"{key!r} is NaN or infinite")
    return v


def _opt_int(d: dict[str, Any], key: str, source: Path) -> int | None:
    """An optional whole-number entry (``640`` or ``640.0``); other values are refused."""
    v = d.get(key)
    if v is None:
        return None
    whole = (isinstance(v, int) and not isinstance(v, bool)) or (
        isinstance(v, float) and math.isfinite(v) and v == int(v))
    if not whole or not 0 <= v < 2**31:
        raise InputError(source, f"{key!r} is not a whole number of pixels: {str(v)[:40]!r}")
    return int(v)


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file from its header (GDAL for TIFF, PIL otherwise).

    Raises:
        InputError: Missing or unreadable file, or a header claiming more pixels than the
            machine decodes.
    """
    from o2g_warp.images import open_image

    return open_image(Path(path), False, "rasterio")[1]


def read_satnerf_json(path: str | os.PathLike[str], images_dir: str | os.PathLike[str]
                      ) -> SatImage:
    """Read one Sat-NeRF camera file and check it against its image.

    Args:
        path: The ``.json`` file.
        images_dir: Folder holding the image named by the file's ``img`` key.

    Returns:
        The image description.

    Raises:
        InputError: Malformed file, bad coefficients, missing image, size mismatch.
    """
    p = Path(path)
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(p, "RPC file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise InputError(p, f"not valid JSON ({str(e)[:200]})") from e
    if not isinstance(d, dict) or "rpc" not in d:
        raise InputError(p, "expected an object with an 'rpc' entry (Sat-NeRF format)")
    rpc = RPCModel.from_dict(d["rpc"], str(p))
    sizes = {key: _opt_int(d, key, p) for key in ("width", "height")}
    img = d.get("img")
    if img is not None and (not isinstance(img, str) or Path(img).name != img or not img):
        raise InputError(p, f"'img' must be a file name, got {str(img)[:60]!r}")
    img_name = img or p.with_suffix(".tif").name
    img_path = Path(images_dir) / img_name
    w, h = image_size(img_path)
    for key, actual in (("width", w), ("height", h)):
        if sizes[key] is not None and sizes[key] != actual:
            raise InputError(p, f"{key} {sizes[key]} disagrees with the image {img_path.name} "
                                f"({w}x{h})")
    lo = _opt_float(d, "min_alt", p)
    hi = _opt_float(d, "max_alt", p)
    alt_source = "file"
    if lo is None or hi is None:
        lo, hi = rpc.alt_offset - abs(rpc.alt_scale), rpc.alt_offset + abs(rpc.alt_scale)
        alt_source = "rpc_box"
    if not hi > lo:
        raise InputError(p, f"altitude range [{lo}, {hi}] is empty")
    kp = ids = None
    if isinstance(d.get("keypoints"), dict):
        try:
            kp = np.asarray(d["keypoints"]["2d_coordinates"], np.float64).reshape(-1, 2)
            ids = np.asarray(d["keypoints"]["pts3d_indices"], np.int64).reshape(-1)
        except (KeyError, TypeError, ValueError, OverflowError) as e:
            raise InputError(p, f"malformed keypoints ({str(e)[:200]})") from e
        if len(kp) != len(ids) or not np.all(np.isfinite(kp)):
            raise InputError(p, "keypoints: coordinates and indices differ in length or "
                                "contain NaN")
    return SatImage(
        name=Path(img_name).with_suffix(".png").name, image_path=img_path, rpc=rpc,
        width=w, height=h, min_alt=lo, max_alt=hi,
        sun_elevation_deg=_opt_float(d, "sun_elevation", p),
        sun_azimuth_deg=_opt_float(d, "sun_azimuth", p),
        date=_date(d.get("acquisition_date"), p), rpc_path=p, keypoints=kp,
        keypoint_ids=ids, extra={"rpc_source": "satnerf_json", "alt_range_source": alt_source})


def read_geotiff_rpc(path: str | os.PathLike[str], alt_range: tuple[float, float] | None = None
                     ) -> SatImage:
    """Read the RPC tags of a GeoTIFF (or any GDAL raster) with rasterio.

    Args:
        path: Image file with a GDAL ``RPC`` metadata domain.
        alt_range: (min, max) scene heights (metres); default: the RPC's height
            normalisation box ``alt_offset -/+ alt_scale``.

    Returns:
        The image description (RPC shifted to the crop when needed, see module notes).

    Raises:
        InputError: Missing file, no RPC tags, malformed tags.
    """
    import rasterio

    p = Path(path)
    if not p.is_file():
        raise InputError(p, "image not found")
    try:
        with rasterio.open(p) as ds:
            rpcs = ds.rpcs
            w, h = int(ds.width), int(ds.height)
            tags = ds.tags()
    except rasterio.errors.RasterioIOError as e:
        raise InputError(p, f"cannot read image ({e})") from e
    if rpcs is None:
        raise InputError(p, "no RPC tags in this file (GDAL metadata domain 'RPC')")
    rpc = RPCModel.from_gdal(rpcs, str(p))
    extra: dict[str, Any] = {"rpc_source": "geotiff"}
    c0, r0, c1, r1 = rpc.image_domain()
    centre_inside = c0 <= (w - 1) / 2 <= c1 and r0 <= (h - 1) / 2 <= r1
    if not centre_inside:
        if abs((c1 - c0) - w) > 2 or abs((r1 - r0) - h) > 2:
            raise InputError(p, f"image {w}x{h} lies outside the RPC domain "
                                f"cols [{c0:.1f}, {c1:.1f}], rows [{r0:.1f}, {r1:.1f}]")
        d_col = (w - 1) / 2 - rpc.col_offset
        d_row = (h - 1) / 2 - rpc.row_offset
        rpc = rpc.shifted(d_col, d_row)
        extra["rpc_shift_px"] = [d_col, d_row]
    lo, hi = alt_range or (rpc.alt_offset - abs(rpc.alt_scale),
                           rpc.alt_offset + abs(rpc.alt_scale))
    extra["alt_range_source"] = "argument" if alt_range else "rpc_box"
    return SatImage(name=p.with_suffix(".png").name, image_path=p, rpc=rpc, width=w, height=h,
                    min_alt=float(lo), max_alt=float(hi),
                    date=parse_date(tags.get("NITF_IDATIM")), rpc_path=p, extra=extra)


def read_pixels(path: Path) -> np.ndarray:
    """Raw pixels as (H, W, C) in their stored dtype (GDAL for TIFF, PIL otherwise).

    Raises:
        InputError: Missing, truncated, corrupt or oversized file.
    """
    from o2g_warp.images import read_raw

    return read_raw(path, prefer="rasterio")


def to_display_rgb(raw: np.ndarray, percentiles: tuple[float, float] = (0.5, 99.5),
                   source: Path | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """Radiometric scaling to float RGB in [0, 1] (see the module notes).

    Args:
        raw: (H, W, C) pixels, C in {1, 3, 4}; uint8, uint16 or float.
        percentiles: (low, high) percentiles for images deeper than 8 bits.
        source: File name for error messages.

    Returns:
        rgb: (H, W, 3) float32 in [0, 1].
        info: ``{"scaling": ..., "low": ..., "high": ...}`` as applied.

    Raises:
        InputError: Unsupported channel count or an image without valid pixels.
    """
    if raw.ndim != 3 or raw.shape[-1] not in (1, 3, 4):
        raise InputError(source, f"unsupported image shape {raw.shape}")
    x = raw[..., :3] if raw.shape[-1] >= 3 else np.repeat(raw, 3, axis=-1)
    if raw.dtype == np.uint8:
        return x.astype(np.float32) / 255.0, {"scaling": "uint8/255", "low": 0.0,
                                              "high": 255.0}
    xf = x.astype(np.float64)
    valid = np.isfinite(xf) & (xf > 0)
    if not valid.any():
        raise InputError(source, "image has no valid (finite, non-zero) pixels")
    lo, hi = (float(v) for v in np.percentile(xf[valid], percentiles))
    if not hi > lo:
        hi = lo + 1.0
    out = np.clip((np.nan_to_num(xf) - lo) / (hi - lo), 0.0, 1.0).astype(np.float32)
    return out, {"scaling": "percentile", "percentiles": list(percentiles), "low": lo,
                 "high": hi}
