"""GIS outputs of o2g export: DSM and orthophoto COGs, LAS 1.4 points, OBJ placement sidecar."""

from __future__ import annotations

import json
from pathlib import Path

import laspy
import numpy as np
import pytest
import rasterio
from export_util import make_workspace

from o2g_warp import config as cfgmod
from o2g_warp.exporting import export_workspace
from o2g_warp.geo import GeoFrame, enu_to_crs
from o2g_warp.pointcloud import PointCloud, write_ply
from o2g_warp.workspace import Workspace

GIS = ["dsm", "ortho", "las", "obj"]


def _export(root: Path, synthetic: bool = False, gsd: float = 0.1) -> Workspace:
    make_workspace(root)
    ws = Workspace(root)
    if synthetic:
        GeoFrame(aoi=(-30.0, -20.0, 30.0, 20.0), z_range=(-2.0, 20.0)).save(ws.geo_json)
    rng = np.random.default_rng(0)
    xyz = np.column_stack([rng.uniform(-30, 30, 500), rng.uniform(-20, 20, 500),
                           rng.uniform(0, 20, 500)])
    rgb = rng.integers(0, 256, (500, 3)).astype(np.uint8)
    write_ply(ws.mvs_points, PointCloud(xyz, rgb))
    cfg = cfgmod.resolve("export", "test", None, [f"formats={['usdc', *GIS]}",
                                                  f"raster_gsd_m={gsd}"])
    export_workspace(ws, cfg)
    return ws


def test_real_scene_rasters_points_and_sidecar(tmp_path: Path) -> None:
    ws = _export(tmp_path / "ws")
    geo = GeoFrame.load(ws.geo_json)
    with rasterio.open(ws.export_output("dsm")) as d:
        assert d.crs.to_epsg() == 32617  # in the GeoTIFF keys, no side .aux.xml
        assert not list(ws.export_dir.glob("*.aux.xml"))
        assert d.profile["tiled"] and d.block_shapes == [(256, 256)]
        assert d.overviews(1), "a COG of 600 x 400 cells has overviews"
        assert np.isnan(d.nodata) and d.units == ("metre",)
        assert d.descriptions[0].startswith("surface height")
        assert d.tags(1)["VERTICAL_DATUM"].startswith("WGS84 ellipsoidal height")
        assert d.res == (0.1, 0.1)
        h = d.read(1)
        # The outer corner is the mesh's west/north bound in UTM, the tower top 20 m above
        # the 5 m origin height.
        v = enu_to_crs(np.array([[-30.0, -20.0, 0.0], [30.0, 20.0, 20.0]]), geo)
        utm = enu_to_crs(np.load(ws.geometry_atlas)["vertices"], geo)
        assert d.transform.c == pytest.approx(utm[:, 0].min(), abs=1e-6)
        assert d.transform.f == pytest.approx(utm[:, 1].min() + d.height * 0.1, abs=1e-6)
        assert np.nanmax(h) == pytest.approx(v[1, 2], abs=0.05)
        assert np.isfinite(h).mean() > 0.9
        dsm_crs, dsm_transform = d.crs, d.transform
    with rasterio.open(ws.export_output("ortho")) as o:
        assert o.count == 4 and o.dtypes[0] == "uint8" and o.crs == dsm_crs
        assert o.transform == dsm_transform and o.overviews(1)
        rgba = o.read()
        assert (rgba[3] == 255).mean() > 0.9 and rgba[:3].std() > 10
    las = laspy.read(ws.export_output("las"))
    assert las.header.version.minor == 4 and len(las.points) == 500
    crs = las.header.parse_crs()  # UTM 17N with WGS84 ellipsoidal heights as third axis
    assert crs.to_2d().to_epsg() == 32617 and len(crs.axis_info) == 3
    assert "ellipsoidal height" in crs.axis_info[2].name.lower()
    assert 300_000 < las.x.min() < 500_000 and las.red.max() > 255  # UTM metres, 16-bit colour
    side = json.loads((ws.export_dir / "city.obj.json").read_text())
    assert side["file"] == "city.obj" and side["crs"] == "EPSG:32617"
    assert side["origin_lat_deg"] == pytest.approx(30.3)
    assert len(side["enu_to_ecef"]) == 16
    assert (ws.export_dir / "city.mtl").is_file()


def test_synthetic_scene_gets_a_local_crs_not_lat_lon(tmp_path: Path) -> None:
    ws = _export(tmp_path / "ws", synthetic=True, gsd=0.5)
    for fmt in ("dsm", "ortho"):
        with rasterio.open(ws.export_output(fmt)) as d:
            wkt = d.crs.to_wkt()
            assert "o2g local ENU" in wkt and not d.crs.is_geographic
            assert not list(ws.export_dir.glob("*.aux.xml"))
            assert d.transform.c == pytest.approx(-30.0) and d.transform.f == pytest.approx(20.0)
    las = laspy.read(ws.export_output("las"))
    assert "o2g local ENU" in las.header.parse_crs().to_wkt()
    assert las.x.min() > -31 and las.x.max() < 31  # ENU metres as they are
    side = json.loads((ws.export_dir / "city.obj.json").read_text())
    assert side["crs"] == "local" and "origin_lat_deg" not in side
