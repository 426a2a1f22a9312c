"""Tile planning, self-contained tile work units, reuse, and clear errors for bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from o2g_warp.atomic import save_npz
from o2g_warp.errors import InputError
from o2g_warp.geometry import tiles as tl
from o2g_warp.geometry.config import GeometryConfig
from o2g_warp.geometry.targets import Box, check_points, height_target

CFG = GeometryConfig(grid_res=12, extract_res=12, raster_res=24, steps=3, log_every=1,
                     workers=1)


def _points(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-40, 40, (n, 2))
    z = np.where((np.abs(xy[:, 0]) < 10) & (np.abs(xy[:, 1]) < 15), 20.0, 1.0)
    return np.c_[xy, z]


def test_plan_tiles_cover_the_aoi_with_overlap():
    ts = tl.plan_tiles((-40, -20, 40, 20), (0, 30), 4, 0.25, 0.1)
    assert len(ts) == 16 and len({t.tid for t in ts}) == 16
    cores = np.array([t.core for t in ts])
    assert cores[:, 0].min() == -40 and cores[:, 2].max() == 40
    assert np.isclose((cores[:, 2] - cores[:, 0]) * (cores[:, 3] - cores[:, 1]), 20 * 10).all()
    for t in ts:
        assert t.box.lo[0] == pytest.approx(t.core[0] - 0.25 * 20)
        assert t.box.hi[1] == pytest.approx(t.core[3] + 0.25 * 10)
        assert t.box.lo[2] == pytest.approx(-3) and t.box.hi[2] == pytest.approx(33)


def test_height_target_takes_max_per_cell_and_box_round_trip():
    b = Box((0.0, 0.0, 0.0), (4.0, 4.0, 2.0))
    pts = np.array([[0.5, 0.5, 0.2], [0.6, 0.7, 1.0], [3.9, 3.9, 1.5], [1.5, 0.5, 0.4]])
    n = b.normalise(pts)
    np.testing.assert_allclose(b.denormalise(n), pts)
    t, v = height_target(n, 4)
    assert v.sum() == 3
    assert t[0, 0] == pytest.approx(0.0)  # max(0.2, 1.0) = 1.0 m -> normalised 0
    assert t[3, 3] == pytest.approx(0.5) and t[1, 0] == pytest.approx(-0.6)
    assert t[2, 2] == -1 and v[2, 2] == 0


def test_tile_work_unit_runs_from_its_folder_and_is_reused(tmp_path):
    spec = tl.plan_tiles((-40, -40, 40, 40), (0, 25), 2, 0.125, 0.05)[0]
    d = tmp_path / spec.tid
    tl.write_tile_input(d, spec, _points(), CFG)
    assert not tl.tile_done(d)
    s = tl.run_tile(d)
    assert not s["skipped"] and s["steps"] == 3 and tl.tile_done(d)
    with np.load(d / tl.OUTPUT_NPZ) as z:
        assert z["heights"].shape == (12, 12) and np.isfinite(z["heights"]).all()
        assert len(z["history_total"]) == 3
    assert tl.run_tile(d)["skipped"]
    # The command-line entry a scheduler would call, after the input changed.
    tl.write_tile_input(d, spec, _points(seed=1), CFG)
    assert not tl.tile_done(d)
    assert tl.main([str(d)]) == 0 and tl.tile_done(d)
    got, h = tl.load_tile_output(d)
    assert got.tid == spec.tid and got.box == spec.box and h.shape == (12, 12)


def test_bad_input_gets_clear_errors(tmp_path):
    spec = tl.plan_tiles((-40, -40, 40, 40), (0, 25), 2, 0.125, 0.05)[0]
    with pytest.raises(InputError, match="empty"):
        check_points(np.zeros((0, 3)), "cloud.ply")
    pts = _points()
    pts[5, 2] = np.nan
    with pytest.raises(InputError, match="NaN"):
        tl.write_tile_input(tmp_path / "a", spec, pts, CFG, "cloud.ply")
    far = _points() + np.array([500.0, 0.0, 0.0])
    with pytest.raises(InputError, match="inside tile t0_0"):
        tl.write_tile_input(tmp_path / "b", spec, far, CFG, "cloud.ply")
    with pytest.raises(InputError, match="inside the tile bounds"):
        height_target(np.array([[3.0, 3.0, 0.0]]), 8)
    # NaN heights in a tile's output are refused when merging.
    d = tmp_path / "c"
    tl.write_tile_input(d, spec, _points(), CFG)
    save_npz(d / tl.OUTPUT_NPZ, heights=np.full((12, 12), np.nan, np.float32))
    with pytest.raises(InputError, match="NaN"):
        tl.load_tile_output(d)
    with pytest.raises(InputError, match="tile description missing"):
        tl.load_tile_config(tmp_path / "nothing")
    assert json.loads((d / tl.TILE_JSON).read_text())["tid"] == "t0_0"


def test_cell_size_in_metres_sets_the_tile_count():
    import dataclasses

    cfg = dataclasses.replace(CFG, extract_res=64, overlap=0.125, tiles=2)
    assert tl.tiles_for_cell((-110, -110, 110, 110), cfg) == 2  # cell_m = 0: tiles as given
    for cell in (1.0, 2.0, 2.2, 4.0):
        c = dataclasses.replace(cfg, cell_m=cell)
        n = tl.tiles_for_cell((-110, -110, 110, 110), c)
        spec = tl.plan_tiles((-110, -110, 110, 110), (0, 30), n, c.overlap, c.z_pad)[0]
        size = (spec.box.hi[0] - spec.box.lo[0]) / c.extract_res
        assert size <= cell + 1e-9  # cells no larger than asked
        if n > 1:  # and the fewest tiles that do it
            fewer = tl.plan_tiles((-110, -110, 110, 110), (0, 30), n - 1, c.overlap, c.z_pad)[0]
            assert (fewer.box.hi[0] - fewer.box.lo[0]) / c.extract_res > cell
    # a scene twice as wide keeps the cell size with about twice the tiles per axis
    c = dataclasses.replace(cfg, cell_m=1.0)
    n1 = tl.tiles_for_cell((-110, -110, 110, 110), c)
    n2 = tl.tiles_for_cell((-220, -220, 220, 220), c)
    assert (n1, n2) == (5, 9)  # ceil(220 / 51.2), ceil(440 / 51.2)
