"""3D Tiles output: structure, geometric errors, ECEF placement, independent readers, browser."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from export_util import city_asset, make_workspace
from tools_util import (
    REPO,
    chromium,
    gltf_validate,
    gltf_validator_missing,
    read_tileset,
    screenshot_tileset,
    web_modules_missing,
)

from o2g_warp.export.tiles3d import read_tileset as read_json
from o2g_warp.export.tiles3d import root_matrix, write_tileset
from o2g_warp.geo import GeoFrame

JAX = REPO.parent / "shared" / "data" / "jax068"


def _ecef(lon: float, lat: float, alt: float) -> np.ndarray:
    from pyproj import Transformer

    tr = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    return np.array(tr.transform(lon, lat, alt))


def test_tileset_structure_and_errors(tmp_path: Path) -> None:
    asset, _ = city_asset(tmp_path)
    r = write_tileset(tmp_path / "ts", asset, coarse_ratio=0.5)
    ts = read_json(tmp_path / "ts")
    assert ts["asset"]["version"] == "1.1"
    root = ts["root"]
    assert root["refine"] == "REPLACE" and root["content"]["uri"] == "coarse.glb"
    assert len(root["children"]) == r.n_tiles == 2
    assert 0 < r.n_coarse_faces < r.n_faces == len(asset.faces)
    lo, hi = asset.vertices.min(0), asset.vertices.max(0)
    assert ts["geometricError"] == pytest.approx(np.linalg.norm(hi - lo))
    assert 0 < root["geometricError"] < ts["geometricError"]
    # Root box: centre and half-axes of the mesh's box in ENU.
    box = np.asarray(root["boundingVolume"]["box"])
    assert np.allclose(box[:3], (lo + hi) / 2) and np.allclose(box[[3, 7, 11]], (hi - lo) / 2)
    for child, tid in zip(root["children"], asset.tile_ids, strict=True):
        assert child["geometricError"] == 0.0
        assert (tmp_path / "ts" / child["content"]["uri"]).is_file()
        v = asset.tile(int(tid)).vertices
        c, h = np.asarray(child["boundingVolume"]["box"][:3]), \
            np.asarray(child["boundingVolume"]["box"])[[3, 7, 11]]
        assert (np.abs(v - c) <= h + 1e-6).all()
    assert not list(tmp_path.glob(".ts.*"))  # no temporary folder left behind


def test_root_error_grows_with_decimation(tmp_path: Path) -> None:
    asset, _ = city_asset(tmp_path)
    fine = write_tileset(tmp_path / "a", asset, coarse_ratio=1.0)
    coarse = write_tileset(tmp_path / "b", asset, coarse_ratio=0.3)
    assert fine.n_coarse_faces == fine.n_faces and fine.root_error_m < 0.5
    assert coarse.n_coarse_faces < fine.n_coarse_faces
    assert coarse.root_error_m > 2.0  # boxes lose corners: metres, not a placeholder


def test_root_transform_places_scene_in_ecef(tmp_path: Path) -> None:
    asset, _ = city_asset(tmp_path)
    write_tileset(tmp_path / "ts", asset)
    ts = read_json(tmp_path / "ts")
    m = root_matrix(ts)
    g = asset.geo
    assert g is not None
    cx, cy = (g.aoi[0] + g.aoi[2]) / 2, (g.aoi[1] + g.aoi[3]) / 2  # the AOI centre: origin
    got = (m @ [cx, cy, 0.0, 1.0])[:3]
    assert np.linalg.norm(got - _ecef(g.lon_deg, g.lat_deg, g.alt_m)) < 1.0
    # The rotation is orthonormal and its third column points up (along the ellipsoid normal).
    assert np.allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-12)
    up = _ecef(g.lon_deg, g.lat_deg, g.alt_m + 100.0) - _ecef(g.lon_deg, g.lat_deg, g.alt_m)
    assert np.allclose(m[:3, 2], up / 100.0, atol=1e-6)
    assert "EPSG:4978" in ts["asset"]["extras"]["crs"]


def test_synthetic_scene_has_identity_transform(tmp_path: Path) -> None:
    asset, _ = city_asset(tmp_path)
    asset.geo = GeoFrame(aoi=(-30.0, -20.0, 30.0, 20.0), z_range=(-2.0, 20.0))
    write_tileset(tmp_path / "ts", asset)
    ts = read_json(tmp_path / "ts")
    assert np.array_equal(root_matrix(ts), np.eye(4))
    assert "no ECEF placement" in ts["asset"]["extras"]["crs"]


def test_export_stage_writes_tileset(tmp_path: Path) -> None:
    from o2g_warp.cli import main as cli_main

    ws = make_workspace(tmp_path / "ws")
    assert cli_main(["export", "-w", str(ws), "--set", 'formats=["3dtiles"]', "-q"]) == 0
    ts = json.loads((ws / "export" / "3dtiles" / "tileset.json").read_text())
    assert len(ts["root"]["children"]) == 2
    assert not (ws / "export" / "city.usdc").exists()


@pytest.mark.skipif(web_modules_missing() is not None, reason=str(web_modules_missing()))
def test_loaders_gl_reads_the_tileset(tmp_path: Path) -> None:
    asset, _ = city_asset(tmp_path)
    write_tileset(tmp_path / "ts", asset)
    rep = read_tileset(tmp_path / "ts" / "tileset.json")
    assert rep["version"] == "1.1" and rep["children"] == 2
    assert [c["type"] for c in rep["contents"]] == ["glTF"] * 3
    assert all(c["vertices"] > 0 for c in rep["contents"])
    assert rep["contents"][0]["refine"] == 2  # loaders.gl's TILE_REFINEMENT.REPLACE
    g = asset.geo
    assert g is not None
    lon, lat, _ = rep["cartographicCenter"]
    assert abs(lon - g.lon_deg) < 1e-6 and abs(lat - g.lat_deg) < 1e-6


@pytest.mark.skipif(gltf_validator_missing() is not None, reason=str(gltf_validator_missing()))
def test_tile_contents_pass_gltf_validator(tmp_path: Path) -> None:
    asset, _ = city_asset(tmp_path)
    write_tileset(tmp_path / "ts", asset)
    for glb in sorted((tmp_path / "ts").rglob("*.glb")):
        issues = gltf_validate(glb)["issues"]
        assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, (glb, issues)


@pytest.mark.skipif(chromium() is None, reason="chromium is not installed (apt-get install "
                                               "chromium; see .ci/run)")
@pytest.mark.skipif(web_modules_missing() is not None, reason=str(web_modules_missing()))
def test_browser_draws_the_city(tmp_path: Path) -> None:
    from PIL import Image

    from o2g_warp.cli import main as cli_main

    ws = make_workspace(tmp_path / "ws")
    assert cli_main(["export", "-w", str(ws), "--set", 'formats=["3dtiles"]', "-q"]) == 0
    png = tmp_path / "view.png"
    title = screenshot_tileset(ws / "export" / "3dtiles", png)
    assert title == "ready: 3"  # the coarse root and both full-resolution tiles
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    background = np.array([0x20, 0x30, 0x40])
    drawn = (np.abs(img - background).sum(-1) > 30).mean()
    assert drawn > 0.05, f"only {drawn:.1%} of the pixels differ from the background"


@pytest.mark.slow
@pytest.mark.shared_data
@pytest.mark.skipif(not JAX.is_dir(), reason=f"shared data absent ({JAX})")
def test_jax068_tileset_centre_in_ecef(tmp_path: Path) -> None:
    """The cameras stage's geo frame of JAX_068 (from the RPCs) and a box mesh over its AOI:
    the root transform puts the AOI centre within 1 m of its ECEF point; the DSM COG and
    the LAS are in UTM 17N where the frame puts the box."""
    import trimesh

    from o2g_warp.cli import main as cli_main
    from o2g_warp.workspace import Workspace

    rdir = tmp_path / "rpc"
    rdir.mkdir()
    names = ["JAX_068_004_RGB", "JAX_068_011_RGB", "JAX_068_013_RGB"]
    for n in names:
        shutil.copy(JAX / "rpc_ba" / f"{n}.json", rdir)
    shutil.copy(JAX / "rpc_ba" / "pts3d.npy", rdir)
    out = tmp_path / "ws"
    assert cli_main(["cameras", "--images", str(JAX / "images"), "--rpc", str(rdir),
                     "--out", str(out), "--preset", "test", "-q"]) == 0
    ws = Workspace(out)
    g = GeoFrame.load(ws.geo_json)
    x0, y0, x1, y1 = g.aoi
    z0, z1 = g.z_range
    box = trimesh.creation.box((x1 - x0, y1 - y0, z1 - z0))
    box.apply_translation(((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2))
    ws.geometry_mesh.parent.mkdir(parents=True, exist_ok=True)
    box.export(ws.geometry_mesh)
    from o2g_warp.pointcloud import PointCloud, write_ply

    rng = np.random.default_rng(0)
    top = np.column_stack([rng.uniform(x0, x1, 400), rng.uniform(y0, y1, 400), np.full(400, z1)])
    write_ply(ws.mvs_points, PointCloud(top))
    assert cli_main(["export", "-w", str(out), "--set", 'formats=["3dtiles", "dsm", "las"]',
                     "-q"]) == 0
    # the DSM COG and the LAS in the scene's UTM zone, where the ENU frame puts the AOI
    import laspy
    import rasterio

    from o2g_warp.geo import enu_to_crs

    utm_box = enu_to_crs(np.asarray(box.vertices), g)  # the ENU box, a little turned in UTM
    with rasterio.open(ws.export_output("dsm")) as d:
        assert d.crs.to_epsg() == g.epsg == 32617
        assert d.transform.c == pytest.approx(utm_box[:, 0].min(), abs=1.0)
        assert d.transform.f == pytest.approx(utm_box[:, 1].max(), abs=1.0)
        assert np.nanmedian(d.read(1)) == pytest.approx(utm_box[:, 2].max(), abs=0.5)
    las = laspy.read(ws.export_output("las"))
    assert las.header.parse_crs().to_2d().to_epsg() == 32617
    utm = enu_to_crs(top, g)
    assert float(las.x.min()) == pytest.approx(utm[:, 0].min(), abs=0.01)
    ts = json.loads((ws.export_dir / "3dtiles" / "tileset.json").read_text())
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2, 1.0])
    got = (root_matrix(ts) @ centre)[:3]
    from pyproj import Transformer

    # The AOI centre in geodetic coordinates through pyproj's own ENU-free path: its UTM
    # position (the frame's CRS) back to WGS84, then to ECEF.
    from o2g_warp.geo import enu_to_crs

    e, n, h = enu_to_crs(centre[:3], g)
    lon, lat = Transformer.from_crs(f"EPSG:{g.epsg}", "EPSG:4326",
                                    always_xy=True).transform(e, n)
    assert np.linalg.norm(got - _ecef(lon, lat, h)) < 1.0
    # And near the scene of the RPC localisation file (ECEF offsets of scene.loc).
    loc = json.loads((JAX / "scene.loc").read_text())
    ref = np.array([loc["X_offset"], loc["Y_offset"], loc["Z_offset"]])
    assert np.linalg.norm(got - ref) < 500.0
