"""Procedural city, camera protocol and the synthetic workspace writer."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from o2g_warp import colmap_io
from o2g_warp.cameras import load_cameras
from o2g_warp.geo import GeoFrame
from o2g_warp.images import read_image
from o2g_warp.pointcloud import read_points
from o2g_warp.synth import materials as M
from o2g_warp.synth import protocol
from o2g_warp.synth.city import generate_city
from o2g_warp.synth.config import SynthConfig
from o2g_warp.synth.protocol import fov_from_gsd, grid_positions, satellite_cameras
from o2g_warp.views import load_views
from o2g_warp.workspace import Workspace


def test_city_is_deterministic_and_lods_share_layout():
    a = generate_city(5, 120.0)
    b = generate_city(5, 120.0)
    r = generate_city(5, 120.0, "reduced")
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.face_object, b.face_object)
    assert [x["center"] for x in a.buildings] == [x["center"] for x in r.buildings]
    assert [x["shape"] for x in a.buildings] == [x["shape"] for x in r.buildings]
    assert r.num_faces < a.num_faces
    assert r.texture_detail == 0.0 and a.texture_detail == 1.0
    c = generate_city(6, 120.0)
    assert not np.array_equal(c.vertices[:100], a.vertices[:100]) or c.num_faces != a.num_faces


def _footprints(city) -> np.ndarray:
    """Roof-plan area (m^2) of each building: its faces' extent in x times y."""
    out = []
    for b in city.buildings:
        v = city.vertices[city.faces[city.face_object == b["id"]]].reshape(-1, 3)
        out.append(np.ptp(v[:, 0]) * np.ptp(v[:, 1]))
    return np.array(out)


def test_block_and_lot_scale_grow_the_buildings_and_keep_the_default_layout():
    a = generate_city(20002, 240.0)
    same = generate_city(20002, 240.0, block_scale=1.0, lot_scale=1.0)
    assert np.array_equal(a.vertices, same.vertices) and a.buildings == same.buildings
    big = generate_city(20002, 240.0, block_scale=2.0, lot_scale=3.0)
    fa, fb = _footprints(a), _footprints(big)
    assert len(fb) < len(fa)
    assert np.median(fb) > 3.0 * np.median(fa)
    assert np.sqrt(fb.max()) > 60.0  # a hall of 60 m and more, as in real downtowns
    with pytest.raises(ValueError, match="block_scale"):
        generate_city(0, 240.0, block_scale=0.0)
    with pytest.raises(ValueError, match="lot_scale"):
        generate_city(0, 240.0, lot_scale=-1.0)
    with pytest.raises(ValueError, match="block_scale"):
        SynthConfig(block_scale=-1.0)


def _facade_family(city, ids: list[int]) -> set[int]:
    """Index of the FACADE_COLORS entry each building's colour is a tint (0.9-1.1) of."""
    out = set()
    for i in ids:
        ratio = city.object_color[i][None, :] / M.FACADE_COLORS
        ok = np.all((ratio > 0.89) & (ratio < 1.11), axis=1)
        assert ok.sum() >= 1
        out.add(int(np.argmax(ok)))
    return out


def test_style_families_keep_the_layout_and_use_only_their_shapes_and_colours():
    from o2g_warp.synth.city import STYLES
    from o2g_warp.synth.config import STYLE_NAMES

    assert set(STYLE_NAMES) == {"all", *STYLES}

    a = generate_city(3, 240.0)
    assert generate_city(3, 240.0, style="all").buildings == a.buildings
    cities = {s: generate_city(3, 240.0, style=s) for s in STYLES}
    for name, c in cities.items():
        shapes, facades = STYLES[name]
        assert {b["shape"] for b in c.buildings} <= set(shapes)
        assert len({b["shape"] for b in c.buildings}) >= 2
        assert _facade_family(c, [b["id"] for b in c.buildings]) <= set(facades)
        # Same lots: the style changes what stands on a lot, not where the lots are.
        assert [b["center"] for b in c.buildings] == [b["center"] for b in a.buildings]
    assert not set(STYLES["modern"][0]) & set(STYLES["traditional"][0])
    assert not set(STYLES["modern"][1]) & set(STYLES["traditional"][1])
    with pytest.raises(ValueError, match="style"):
        generate_city(0, 240.0, style="gothic")
    with pytest.raises(ValueError, match="style"):
        SynthConfig(style="gothic")


def test_city_has_variety_and_non_25d_structures():
    city = generate_city(0, 240.0)
    shapes = {b["shape"] for b in city.buildings}
    assert len(shapes) >= 6
    kinds = {city.object_kind[i] for i in city.non_25d}
    assert "overpass" in kinds and ("bridge" in kinds or "building" in kinds)
    mats = set(np.unique(city.face_material).tolist())
    for name in ("road", "sidewalk", "facade", "roof_flat", "tree", "grass"):
        assert M.MATERIALS[name] in mats
    heights = np.array([b["height_m"] for b in city.buildings])
    assert heights.min() >= 4.0 and heights.max() > 40.0
    assert city.vertices[:, 2].min() >= -1e-9


def test_faces_point_outwards_on_a_building():
    city = generate_city(0, 80.0)
    bid = next(b["id"] for b in city.buildings if b["shape"] in ("rect", "L", "U", "gable"))
    sel = city.face_object == bid
    tri = city.vertices[city.faces[sel]]
    cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cr, axis=1)
    n = cr / (2 * area[:, None])
    cen = tri.mean(1)
    # Divergence theorem: an outward-oriented closed surface has positive enclosed volume.
    vol = np.sum((cen * n).sum(1) * area) / 3.0
    assert vol > 0


def test_protocol_matches_paper_numbers():
    assert math.isclose(fov_from_gsd(2000.0, 2560, 0.31), 22.44, abs_tol=0.01)
    g = grid_positions(500.0, 317.44)
    assert len(g) == 4 and g[0] == -500.0
    cfg = SynthConfig(sat_altitude_m=2000.0, sat_width=2560, sat_height=1440, sat_gsd_m=0.31,
                      sat_grid_half_m=(500.0, 500.0), sat_stride_m=317.44)
    cams = satellite_cameras(cfg)
    assert len(cams) == 32
    for c in cams:
        off = math.degrees(math.acos(-c.forward[2]))
        assert math.isclose(off, 1.0, abs_tol=1e-6)
        assert math.isclose(c.center[2], 2000.0)
        assert math.isclose(c.fov_deg()[0], 22.4435, abs_tol=1e-3)
    south = cams[0].forward
    west = cams[1].forward
    assert south[1] < 0 and abs(south[0]) < 1e-9 and west[0] < 0 and abs(west[1]) < 1e-9


@pytest.mark.parametrize("aim", ["position", "target"])
def test_test_views_on_the_grid_by_position_or_by_target(aim: str):
    cfg = SynthConfig(test_altitudes_m=[100.0, 200.0], test_grid_half_m=60.0,
                      test_grid_step_m=60.0, test_pitch_deg=45.0, test_aim=aim)
    cams = protocol.test_cameras(cfg)
    assert len(cams) == 18
    grid = {(x, y) for x in (-60.0, 0.0, 60.0) for y in (-60.0, 0.0, 60.0)}
    for c in cams:
        gx, gy = c.meta["grid_xy"]
        alt = c.meta["altitude_m"]
        assert math.isclose(c.center[2], alt)
        assert math.isclose(math.degrees(math.asin(-c.forward[2])), 45.0, abs_tol=1e-9)
        if aim == "position":
            assert np.allclose(c.center[:2], [gx, gy])
        else:
            # The optical axis meets the ground plane z = 0 at the grid point.
            t = -c.center[2] / c.forward[2]
            assert np.allclose((c.center + t * c.forward)[:2], [gx, gy], atol=1e-9)
    assert {tuple(c.meta["grid_xy"]) for c in cams} == grid
    with pytest.raises(ValueError, match="test_aim"):
        SynthConfig(test_aim="sky")


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    from o2g_warp.synth.scene import write_workspace

    return write_workspace("test", tmp_path_factory.mktemp("synth") / "ws", progress=False)


def test_workspace_is_complete_and_consistent(ws: Workspace):
    cams, pts, _ = colmap_io.read_model(ws.sparse_dir)
    assert len(cams) == 4 and len(pts) > 0
    views = load_views(ws.views_json)
    for c in cams:
        img = read_image(ws.images_dir / c.name)
        assert img.shape == (c.height, c.width, 3)
        assert views[c.name].split == "train" and views[c.name].sun_elevation_deg is not None
        depth = np.load(ws.gt_depth_dir / (c.name[:-4] + ".npy"))
        assert depth.shape == (c.height, c.width) and np.isfinite(depth).all()
    geo = GeoFrame.load(ws.geo_json)
    assert geo.epsg is None and geo.aoi[2] > geo.aoi[0]
    tc = load_cameras(ws.gt_test_cameras)
    assert len(tc) == 9
    for c in tc:
        assert (ws.gt_test_images_dir / c.name).is_file()
    meta = json.loads(ws.gt_meta.read_text())
    assert meta["normalisation"]["scale_m"] == pytest.approx(32.0)
    assert ws.gt_preview.is_file() and ws.gt_mesh.is_file()


def test_gt_depth_agrees_with_gt_mesh_points(ws: Workspace):
    """Unprojected GT depth lands on the DSM surface where the DSM sees the same point."""
    cams, _, _ = colmap_io.read_model(ws.sparse_dir)
    cam = cams[0]
    depth = np.load(ws.gt_depth_dir / (cam.name[:-4] + ".npy"))
    ys, xs = np.mgrid[0:cam.height:7, 0:cam.width:7]
    uv = np.stack([xs + 0.5, ys + 0.5], -1).reshape(-1, 2)
    X = cam.unproject(uv, depth[ys, xs].ravel())
    d = np.load(ws.gt_dsm)
    gsd, (x0, y0) = float(d["gsd"]), d["origin"]
    c = np.floor((X[:, 0] - x0) / gsd).astype(int)
    r = np.floor((y0 - X[:, 1]) / gsd).astype(int)
    ok = (r >= 0) & (r < d["dsm"].shape[0]) & (c >= 0) & (c < d["dsm"].shape[1])
    err = np.abs(d["dsm"][r[ok], c[ok]] - X[ok, 2])
    # Near-nadir views see (almost) what the DSM sees; facades and edges make the rest.
    assert np.median(err) < 0.05 and np.mean(err < 0.5) > 0.85


def test_gt_points_exclude_hidden_surfaces(ws: Workspace):
    pc = read_points(ws.gt_points)
    d = np.load(ws.gt_dsm)
    gsd, (x0, y0) = float(d["gsd"]), d["origin"]
    c = np.clip(np.floor((pc.xyz[:, 0] - x0) / gsd).astype(int), 0, d["dsm"].shape[1] - 1)
    r = np.clip(np.floor((y0 - pc.xyz[:, 1]) / gsd).astype(int), 0, d["dsm"].shape[0] - 1)
    from scipy.ndimage import maximum_filter, minimum_filter

    # Points on walls and slopes lie within one cell of a DSM cell at least as high; only
    # parapets thinner than a cell (<= 1.2 m high) may rise above the sampled DSM.
    above = pc.xyz[:, 2] - maximum_filter(d["dsm"], size=3)[r, c]
    assert np.all(above < 1.25) and np.mean(above > 0.05) < 0.01
    meta = json.loads(ws.gt_meta.read_text())
    # Under a closed building nothing horizontal may remain; overhangs, bridges, the skybridge,
    # tree crowns and (at cell resolution) rooftop units legitimately cover exterior surfaces.
    covers = np.isin(d["object"], [o["id"] for o in meta["non_25d_objects"]])
    kinds = np.array(meta["object_kinds"])
    covers |= (d["object"] >= 0) & np.isin(kinds[np.maximum(d["object"], 0)],
                                           ["tree", "rooftop_unit"])
    covers = maximum_filter(covers, size=5)
    flat = np.abs(pc.normals[:, 2]) > 0.9
    hidden = flat & (minimum_filter(np.nan_to_num(d["dsm"]), size=3)[r, c] > pc.xyz[:, 2] + 2.0)
    assert meta["non_25d_objects"]
    assert (hidden & covers[r, c]).any()  # e.g. the ground under the skybridge is kept
    assert (hidden & ~covers[r, c]).mean() < 0.002
    assert len(pc) > 5000


def test_synth_stage_writes_manifest_and_skips_when_unchanged(tmp_path, capsys):
    from o2g_warp.cli import main as cli_main

    out = tmp_path / "ws"
    args = ["synth", "--preset", "test", "--out", str(out), "-q",
            "--set", "sat_width=96", "--set", "sat_height=80", "--set", "test_altitudes_m=[]"]
    assert cli_main(args) == 0
    ws = Workspace(out)
    m1 = ws.manifest("synth").read_text()
    assert json.loads(m1)["extra"]["train_views"] == 4
    assert cli_main(args) == 0
    assert "up to date" in capsys.readouterr().err
    assert ws.manifest("synth").read_text() == m1
    assert cli_main(["synth", "--preset", "nope", "--out", str(out), "-q"]) == 2
    # A different config re-runs and leaves no files of the earlier run behind.
    assert cli_main([*args[:-4], "--set", "sat_headings=['south']", "--set",
                     "sat_grid_half_m=[0.0, 0.0]", "--set", "test_altitudes_m=[]"]) == 0
    assert sorted(p.name for p in ws.images_dir.iterdir()) == ["sat_000.png"]
    assert len(list(ws.gt_depth_dir.iterdir())) == 1
