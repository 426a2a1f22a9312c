"""Satellite inputs: Sat-NeRF JSON and GeoTIFF RPC readers, radiometry, bad files."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from o2g_warp.errors import InputError
from o2g_warp.sat.io import (
    parse_date,
    read_geotiff_rpc,
    read_pixels,
    read_satnerf_json,
    to_display_rgb,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
JAX = DATA / "jax068"
PLEIADES = DATA / "pleiades_pair"
needs_jax = pytest.mark.skipif(not JAX.is_dir(), reason=f"shared data absent ({JAX})")
needs_pleiades = pytest.mark.skipif(not PLEIADES.is_dir(),
                                    reason=f"shared data absent ({PLEIADES})")


def test_parse_date() -> None:
    assert parse_date("20141005160138") == "2014-10-05T16:01:38Z"
    assert parse_date(None) is None
    assert parse_date("2015-01-02") == "2015-01-02"


def test_radiometry_8bit_is_kept_and_16bit_is_stretched() -> None:
    raw8 = np.arange(256, dtype=np.uint8).reshape(16, 16, 1).repeat(3, -1)
    rgb, info = to_display_rgb(raw8)
    assert info["scaling"] == "uint8/255"
    np.testing.assert_allclose(rgb[..., 0], raw8[..., 0] / 255.0, atol=1e-7)
    rng = np.random.default_rng(0)
    raw16 = rng.integers(100, 3000, (64, 64, 1)).astype(np.uint16)
    rgb, info = to_display_rgb(raw16, (1.0, 99.0))
    assert rgb.shape == (64, 64, 3) and rgb.dtype == np.float32
    assert np.array_equal(rgb[..., 0], rgb[..., 2])
    assert abs(float((rgb[..., 0] == 0).mean()) - 0.01) < 0.005
    assert abs(float((rgb[..., 0] == 1).mean()) - 0.01) < 0.005
    assert info["low"] < info["high"]
    with pytest.raises(InputError, match="no valid"):
        to_display_rgb(np.zeros((4, 4, 1), np.uint16))
    with pytest.raises(InputError, match="unsupported image shape"):
        to_display_rgb(np.zeros((4, 4, 2), np.uint8))


def _write_tif(path: Path, h: int = 20, w: int = 30, rpcs: object = None) -> None:
    import rasterio

    with rasterio.open(path, "w", driver="GTiff", width=w, height=h, count=1,
                       dtype="uint16") as ds:
        ds.write(np.full((1, h, w), 500, np.uint16))
        if rpcs is not None:
            ds.rpcs = rpcs


def test_geotiff_without_rpc_tags_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "plain.tif"
    _write_tif(p)
    with pytest.raises(InputError, match="no RPC tags") as e:
        read_geotiff_rpc(p)
    assert e.value.path == str(p)
    with pytest.raises(InputError, match="image not found"):
        read_geotiff_rpc(tmp_path / "missing.tif")


def _jax_copy(tmp_path: Path, name: str = "JAX_068_001_RGB") -> tuple[Path, Path, dict]:
    rdir = tmp_path / "rpc"
    idir = tmp_path / "images"
    rdir.mkdir()
    idir.mkdir()
    shutil.copy(JAX / "images" / f"{name}.tif", idir)
    d = json.loads((JAX / "rpc_ba" / f"{name}.json").read_text())
    return rdir, idir, d


@needs_jax
@pytest.mark.shared_data
def test_satnerf_json_fields(tmp_path: Path) -> None:
    sat = read_satnerf_json(JAX / "rpc_ba" / "JAX_068_001_RGB.json", JAX / "images")
    assert (sat.width, sat.height) == (746, 815)
    assert sat.name == "JAX_068_001_RGB.png"
    assert sat.sun_elevation_deg == pytest.approx(50.8)
    assert sat.sun_azimuth_deg == pytest.approx(150.3)
    assert sat.date == "2014-10-05T16:01:38Z"
    assert (sat.min_alt, sat.max_alt) == (-27.0, 30.0)
    assert sat.keypoints is not None and sat.keypoint_ids is not None
    assert sat.keypoints.shape == (len(sat.keypoint_ids), 2)
    raw = read_satnerf_json(JAX / "rpc_raw" / "JAX_068_001_RGB.json", JAX / "images")
    assert raw.keypoints is None


@needs_jax
@pytest.mark.shared_data
@pytest.mark.parametrize("change, message", [
    (lambda d: d.update(width=700), "width 700 disagrees"),
    (lambda d: d.update(height=1), "height 1 disagrees"),
    (lambda d: d["rpc"]["col_num"].append(1.0), "21 coefficients"),
    (lambda d: d["rpc"].pop("row_den"), "lacks the 'row_den'"),
    (lambda d: d["rpc"].update(row_scale=0), "'row_scale' is zero"),
    (lambda d: d["rpc"].update(lat_offset=float("nan")), "NaN"),
    (lambda d: d.update(sun_elevation=float("nan")), "NaN"),
    (lambda d: d.update(min_alt=50, max_alt=10), "altitude range"),
    (lambda d: d.update(img="nope.tif"), "image not found"),
    (lambda d: d.pop("rpc"), "expected an object with an 'rpc'"),
])
def test_bad_satnerf_files(tmp_path: Path, change, message) -> None:  # type: ignore[no-untyped-def]
    rdir, idir, d = _jax_copy(tmp_path)
    change(d)
    p = rdir / "JAX_068_001_RGB.json"
    p.write_text(json.dumps(d))
    with pytest.raises(InputError, match=message):
        read_satnerf_json(p, idir)


def test_malformed_json(tmp_path: Path) -> None:
    p = tmp_path / "x.json"
    p.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        read_satnerf_json(p, tmp_path)


@needs_pleiades
@pytest.mark.shared_data
def test_pleiades_geotiff_rpc_and_16bit_radiometry() -> None:
    sats = [read_geotiff_rpc(PLEIADES / f"img_0{i}.tif") for i in (1, 2)]
    for s in sats:
        assert s.width > 1000 and s.height > 1000
        # The crop kept the full-image offsets: the reader moves the model onto the crop.
        assert abs(s.extra["rpc_shift_px"][0]) > 1e4
        c0, r0, c1, r1 = s.rpc.image_domain()
        assert abs((c0 + c1) / 2 - (s.width - 1) / 2) < 1e-6
        assert abs((r0 + r1) / 2 - (s.height - 1) / 2) < 1e-6
        assert s.max_alt > s.min_alt
        raw = read_pixels(s.image_path)
        assert raw.dtype == np.uint16 and raw.shape == (s.height, s.width, 1)
        rgb, info = to_display_rgb(raw)
        assert info["scaling"] == "percentile" and 0 < info["low"] < info["high"] <= 4095
        assert rgb.shape == (s.height, s.width, 3) and 0.2 < float(rgb.mean()) < 0.8
    # Both crops look at the same ground: the centre of one projects into the other.
    s1, s2 = sats
    z = 0.5 * (s1.min_alt + s1.max_alt)
    for z_try in np.linspace(s1.min_alt, s1.max_alt, 9):
        lon, lat = s1.rpc.localize(511.5, 511.5, z_try)
        c, r = s2.rpc.project(lon, lat, z_try)
        if 0 <= c < s2.width and 0 <= r < s2.height:
            break
    else:
        pytest.fail(f"img_01's centre is not seen in img_02 at any height (z ~ {z})")


@needs_jax
@pytest.mark.shared_data
def test_jax_geotiff_tags_equal_the_raw_json() -> None:
    tif = read_geotiff_rpc(JAX / "images" / "JAX_068_001_RGB.tif")
    raw = read_satnerf_json(JAX / "rpc_raw" / "JAX_068_001_RGB.json", JAX / "images")
    assert "rpc_shift_px" not in tif.extra  # these crops' tags already describe the crop
    assert tif.date == raw.date
    lon, lat = raw.rpc.localize(np.array([0.0, 745.0]), np.array([0.0, 814.0]), 0.0)
    c1, r1 = tif.rpc.project(lon, lat, 0.0)
    np.testing.assert_allclose(c1, [0.0, 745.0], atol=1e-6)
    np.testing.assert_allclose(r1, [0.0, 814.0], atol=1e-6)
