"""`o2g geometry` end to end on a small hand-made workspace; DSM GeoTIFF with a CRS."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from o2g_warp import cli
from o2g_warp.geo import GeoFrame
from o2g_warp.geometry import dsm as dsm_mod
from o2g_warp.pointcloud import PointCloud, write_ply
from o2g_warp.workspace import Workspace


def _scene_points(n=20000, seed=0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-30, 30, (n, 2))
    z = np.full(n, 1.0)
    z[(np.abs(xy[:, 0] - 5) < 9) & (np.abs(xy[:, 1] + 4) < 12)] = 18.0
    z[(np.abs(xy[:, 0] + 15) < 6) & (np.abs(xy[:, 1] - 14) < 6)] = 9.0
    return np.c_[xy, z]


@pytest.fixture()
def workspace(tmp_path):
    ws = Workspace(tmp_path / "ws")
    GeoFrame(aoi=(-30.0, -30.0, 30.0, 30.0), z_range=(-2.0, 25.0)).save(ws.geo_json)
    write_ply(ws.mvs_points, PointCloud(_scene_points()))
    return ws


def test_stage_writes_watertight_mesh_atlas_dsm_and_skips_rerun(workspace, capsys):
    ws = workspace
    assert cli.main(["geometry", "-w", str(ws.root), "--preset", "test", "-q"]) == 0
    mesh = trimesh.load(ws.geometry_mesh, process=False)
    assert mesh.is_watertight and len(mesh.faces) > 1000
    lo, hi = mesh.bounds
    assert lo[0] == pytest.approx(-30, abs=2) and hi[1] == pytest.approx(30, abs=2)
    with np.load(ws.geometry_atlas) as z:
        assert set(z.files) == {"vertices", "faces", "uvs", "vmapping", "face_tile"}
        assert z["vertices"].dtype == np.float64 and z["faces"].dtype == np.int32
        assert z["uvs"].dtype == np.float32 and z["vmapping"].dtype == np.int32
        np.testing.assert_allclose(z["vertices"], np.asarray(mesh.vertices)[z["vmapping"]])
        assert len(z["face_tile"]) == len(z["faces"]) == len(mesh.faces)
    with np.load(ws.geometry_dsm_npz) as z:
        dsm, origin, gsd = z["dsm"], z["origin"], float(z["gsd"])
    assert origin.tolist() == [-30.0, 30.0] and gsd == 1.0 and dsm.shape == (60, 60)
    # Roof of the tall block (row 0 is north: y = 30 - (row + 0.5))
    assert np.nanmedian(dsm[30:40, 30:40]) == pytest.approx(18.0, abs=1.0)
    assert np.nanmedian(dsm[50:58, 2:8]) == pytest.approx(1.0, abs=1.0)
    for name in ("mesh_render.png", "height_error.png", "losses.png"):
        assert (ws.geometry_pictures_dir / name).stat().st_size > 1000
    capsys.readouterr()
    assert cli.main(["geometry", "-w", str(ws.root), "--preset", "test", "-q"]) == 0
    assert "up to date" in capsys.readouterr().err


def test_stage_reports_missing_and_outside_clouds(workspace, capsys):
    ws = workspace
    write_ply(ws.mvs_points, PointCloud(_scene_points() + np.array([1000.0, 0.0, 0.0])))
    assert cli.main(["geometry", "-w", str(ws.root), "--preset", "test", "-q"]) == 2
    assert "no point lies inside the AOI" in capsys.readouterr().err
    ws.mvs_points.unlink()
    assert cli.main(["geometry", "-w", str(ws.root), "--preset", "test", "-q"]) == 2
    assert "points.ply" in capsys.readouterr().err


def test_dsm_geotiff_has_crs_and_north_up_transform(tmp_path):
    import rasterio

    box = trimesh.creation.box(extents=(10.0, 6.0, 4.0))
    box.apply_translation((500005.0, 3000003.0, 2.0))
    d = dsm_mod.rasterize_dsm(np.asarray(box.vertices), np.asarray(box.faces), 0.5,
                              (500000.0, 3000000.0, 500012.0, 3000008.0))
    assert d.dsm.shape == (16, 24)
    dsm_mod.write_geotiff(tmp_path / "dsm.tif", d, 32617)
    with rasterio.open(tmp_path / "dsm.tif") as src:
        assert src.crs.to_epsg() == 32617
        a = src.read(1)
        assert src.transform.c == 500000.0 and src.transform.f == 3000008.0
        # Box top (z = 4) covers x 500000..500010, y 3000000..3000006; row 0 is north.
        assert np.allclose(a[4:, :20], 4.0) and np.isnan(a[:4]).all()


def test_scene_with_crs_gets_a_geotiff_in_that_crs(tmp_path):
    import rasterio

    from o2g_warp.geometry.config import GeometryConfig
    from o2g_warp.geometry.merge import MergedMesh
    from o2g_warp.geometry.pipeline import _write_dsm

    ws = Workspace(tmp_path / "ws")
    frame = GeoFrame(lat_deg=30.3, lon_deg=-81.6, alt_m=0.0, epsg=32617,
                     aoi=(-20.0, -20.0, 20.0, 20.0), z_range=(-2.0, 20.0))
    box = trimesh.creation.box(extents=(40.0, 40.0, 10.0))
    box.apply_translation((0.0, 0.0, 5.0))
    m = MergedMesh(np.asarray(box.vertices), np.asarray(box.faces, np.int32),
                   np.zeros(len(box.faces), np.int32), (2, 2, 2))
    pts = np.c_[np.random.default_rng(0).uniform(-19, 19, (500, 2)), np.full(500, 10.0)]
    info = _write_dsm(ws, frame, m, pts, GeometryConfig(dsm_gsd_m=1.0))
    assert info["dsm"] == "geometry/dsm.tif"
    assert info["median_abs_height_error_m"] == pytest.approx(0.0, abs=1e-3)
    with rasterio.open(ws.geometry_dsm) as src:
        assert src.crs.to_epsg() == 32617
        a = src.read(1)
        # Jacksonville lies in UTM 17N near easting 442 km; the top of the box is flat at 10 m
        # (ellipsoidal height, the frame's origin at 0 m).
        assert 400_000 < src.transform.c < 480_000
        assert np.nanmedian(a) == pytest.approx(10.0, abs=0.05)
        assert np.isfinite(a).mean() > 0.8


def test_carving_lowers_a_hole_beside_a_block_to_the_ground_a_view_sees(tmp_path):
    """A hole of the cloud beside a 10 m block: the nearest fill carries the roof into it;
    with ``carve`` a depth map that sees the ground there brings it back down, and a run
    without depth maps says (in its log) that it fills without the ceiling."""
    import json

    from test_geometry_carve import box_depth, look_at

    def make(name: str, with_depth: bool) -> Workspace:
        ws = Workspace(tmp_path / name)
        GeoFrame(aoi=(-20.0, -20.0, 20.0, 20.0), z_range=(-2.0, 15.0)).save(ws.geo_json)
        rng = np.random.default_rng(0)
        xy = rng.uniform(-20, 20, (30000, 2))
        z = np.where((xy[:, 0] >= 0) & (xy[:, 0] < 10) & (xy[:, 1] >= 0) & (xy[:, 1] < 10),
                     10.0, 0.0)
        keep = ~((xy[:, 0] >= 10) & (xy[:, 0] < 14))  # the hole beside the block
        write_ply(ws.mvs_points, PointCloud(np.c_[xy, z][keep]))
        if with_depth:
            ws.mvs_depth_dir.mkdir(parents=True)
            K, R, t = look_at(np.array([40.0, 5.0, 120.0]), np.array([5.0, 5.0, 0.0]), 400.0,
                              160, 160)
            np.savez(ws.mvs_depth_dir / "v.npz", K=K, R=R, t=t,
                     depth=box_depth(K, R, t, 160, 160, (10.0, 10.0, 10.0)),
                     confidence=np.ones((160, 160)))
        return ws

    def strip_height(ws: Workspace) -> float:
        with np.load(ws.geometry_dsm_npz) as d:
            dsm, (x0, y0), gsd = d["dsm"], d["origin"], float(d["gsd"])
        cols = slice(int((10.5 - x0) / gsd), int((11.5 - x0) / gsd))
        rows = slice(int((y0 - 8.0) / gsd), int((y0 - 2.0) / gsd))
        return float(np.nanmedian(dsm[rows, cols]))

    plain, carved, blind = make("plain", True), make("carved", True), make("blind", False)
    assert cli.main(["geometry", "-w", str(plain.root), "--preset", "test", "-q"]) == 0
    for ws in (carved, blind):
        assert cli.main(["geometry", "-w", str(ws.root), "--preset", "test", "-q",
                         "--set", "carve=true"]) == 0
    assert strip_height(plain) > 6.0  # the roof spread over the hole
    assert strip_height(carved) < 2.0  # carved back to the ground
    assert json.loads(carved.manifest("geometry").read_text())["extra"]["carved"] is True
    assert json.loads(blind.manifest("geometry").read_text())["extra"]["carved"] is False
    assert "without the free-space ceiling" in blind.stage_log("geometry").read_text()
    with np.load(carved.geometry_tiles_dir / "t1_1" / "input.npz") as z:
        assert "ceiling" in z.files


@pytest.mark.parametrize("setting", ["lap_sigma=-0.1", "fill_radius_m=-1", "cell_m=-2",
                                     "carve_step_m=0", "carve_min_views=0", "carve_tol_m=-1"])
def test_bad_settings_of_the_new_pieces_are_refused(workspace, capsys, setting):
    ws = workspace
    assert cli.main(["geometry", "-w", str(ws.root), "--preset", "test", "-q",
                     "--set", setting]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and setting.split("=")[0] in err
    assert not ws.stage_dir("geometry").exists()
