"""Tile optimisation: a two-building height field converges; bad targets are refused."""

from __future__ import annotations

import numpy as np
import pytest

from o2g_warp.geometry.config import GeometryConfig
from o2g_warp.geometry.optimize import Adam, TileOptimizer, initial_heights
from o2g_warp.geometry.raster import rasterize_numpy
from o2g_warp.geometry.targets import height_target


def _field(x, y):
    z = np.full(np.shape(x), -0.6)
    z = np.where((x > -0.6) & (x < -0.1) & (y > -0.5) & (y < 0.2), 0.3, z)
    return np.where((x > 0.2) & (x < 0.7) & (y > -0.2) & (y < 0.6), 0.0, z)


def _target(res, n=40000, seed=0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-1, 1, (n, 2))
    return height_target(np.c_[xy, _field(xy[:, 0], xy[:, 1])], res)


@pytest.mark.parametrize("extractor", ["flexicubes", "mc"])
def test_two_buildings_converge_from_flat(extractor):
    g = 32
    cfg = GeometryConfig(grid_res=g, extract_res=32, raster_res=64, steps=250,
                         extractor=extractor, init="flat", log_every=10)
    t, v = _target(cfg.raster_res)
    opt = TileOptimizer(cfg, t, v)
    res = opt.run()
    # The surface (not the raw parameters, which the 3 x 3 blend leaves under-determined
    # next to facades) is compared with the field on the R x R grid.
    verts, faces = opt.mesh(training=False).to_numpy()
    r = cfg.raster_res
    h, cov = rasterize_numpy(verts, faces, r)
    c = -1 + (2 * np.arange(r) + 1) / r
    gx, gy = np.meshgrid(c, c, indexing="ij")
    # FlexiCubes' dual vertices stop half a cube short of the tile border.
    assert cov[2:-2, 2:-2].all()
    err = np.abs(h - _field(gx, gy))[cov]
    cell = 2.0 / cfg.extract_res
    # Roofs and ground within one grid cell; only the facade band around the outlines,
    # where the surface turns vertical within a cell, may be worse.
    assert np.median(err) < 0.5 * cell
    assert np.mean(err < cell) > 0.9
    h = res.history
    assert h["height"][-1] < 0.25 * h["height"][0]
    assert all(k in res.part_seconds for k in ("sdf", "extract", "raster", "backward"))


def test_initial_heights_from_target_and_flat():
    t, v = _target(64)
    h = initial_heights(t, v, 32, "target")
    c = -1 + (2 * np.arange(32) + 1) / 32
    gx, gy = np.meshgrid(c, c, indexing="ij")
    assert np.mean(np.abs(h - _field(gx, gy)) < 1e-6) > 0.8
    f = initial_heights(t, v, 16, "flat")
    assert f.shape == (16, 16) and np.ptp(f) == 0


def test_bad_targets_are_refused():
    cfg = GeometryConfig(grid_res=8, extract_res=8, raster_res=16, steps=1)
    t, v = _target(16)
    bad = t.copy()
    bad[3, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        TileOptimizer(cfg, bad, v)
    with pytest.raises(ValueError, match="no valid cell"):
        TileOptimizer(cfg, t, np.zeros_like(v))
    with pytest.raises(ValueError, match="must be"):
        TileOptimizer(cfg, t[:8, :8], v[:8, :8])


def test_adam_matches_closed_form_first_step():
    import warp as wp

    from o2g_warp import warp_util

    warp_util.init()
    p = wp.array(np.array([1.0, 2.0, 3.0], np.float32), dtype=float)
    g = wp.array(np.array([0.5, -2.0, 0.0], np.float32), dtype=float)
    opt = Adam([p], lr=0.1)
    opt.step([g])
    # First Adam step moves each entry by lr * sign(g) (bias-corrected moments), 0 for g = 0.
    np.testing.assert_allclose(p.numpy(), [0.9, 2.1, 3.0], atol=1e-5)
    q = wp.array(np.zeros((4, 2), np.float32), dtype=float)
    gq = wp.array(np.ones((4, 2), np.float32), dtype=float)
    opt2 = Adam([q], lr=0.1)
    opt2.step([gq], rows=[wp.array(np.array([1, 3], np.int32), dtype=wp.int32)])
    np.testing.assert_allclose(q.numpy(), [[0, 0], [-0.1, -0.1], [0, 0], [-0.1, -0.1]],
                               atol=1e-5)


def _adam_numpy(p, g, m, v, t, lr=0.01, b1=0.9, b2=0.999, eps=1e-8):
    m = b1 * m + (1 - b1) * g
    v = b2 * v + (1 - b2) * g * g
    return p - lr * (m / (1 - b1**t)) / (np.sqrt(v / (1 - b2**t)) + eps), m, v


def test_fused_sparse_adam_and_clear_matches_numpy_and_separate_launches():
    import warp as wp

    from o2g_warp import warp_util

    warp_util.init()
    rng = np.random.default_rng(3)
    n = 9
    shapes = [(5, 5), (n, 12), (n, 8), (n,)]
    init = [rng.normal(size=s).astype(np.float32) for s in shapes]
    rows = np.array([0, 2, 3, 7], np.int32)
    update = np.array([1, 0, 1, 1], np.int32)
    fused = [wp.array(a, dtype=float) for a in init]
    sep = [wp.array(a, dtype=float) for a in init]
    opt_f, opt_s = Adam(fused, lr=0.01), Adam(sep, lr=0.01)
    ref_p = [a.astype(np.float64) for a in init]
    ref_m = [np.zeros(s) for s in shapes]
    ref_v = [np.zeros(s) for s in shapes]
    upd_rows = rows[update != 0]
    for t in (1, 2):
        grads = [rng.normal(size=s).astype(np.float32) for s in shapes]
        # beta column 5 never gets a gradient (an edge that never crosses: the fused kernel
        # skips it), column 6 only at t = 1 (its moments carry the update at t = 2)
        grads[1][:, 5] = 0.0
        if t == 2:
            grads[1][:, 6] = 0.0
        gf = [wp.array(g, dtype=float) for g in grads]
        gs = [wp.array(g, dtype=float) for g in grads]
        opt_f.step_rows_and_clear(gf, wp.array(rows, dtype=wp.int32),
                                  wp.array(update, dtype=wp.int32))
        opt_s.step(gs, [None] + [wp.array(upd_rows, dtype=wp.int32)] * 3)
        for k in range(4):
            sel = slice(None) if k == 0 else upd_rows
            p, m, v = _adam_numpy(ref_p[k][sel], grads[k][sel].astype(np.float64),
                                  ref_m[k][sel], ref_v[k][sel], t)
            ref_p[k][sel], ref_m[k][sel], ref_v[k][sel] = p, m, v
            np.testing.assert_allclose(fused[k].numpy(), ref_p[k], rtol=1e-5, atol=1e-6)
            np.testing.assert_array_equal(fused[k].numpy(), sep[k].numpy())
            np.testing.assert_array_equal(opt_f.m[k].numpy(), opt_s.m[k].numpy().ravel())
            if k > 0:
                # the rows' gradients are cleared (updated or not), the others kept
                g_after = gf[k].numpy().reshape(n, -1)
                assert not g_after[rows].any()
                keep = np.setdiff1d(np.arange(n), rows)
                np.testing.assert_array_equal(g_after[keep], grads[k].reshape(n, -1)[keep])
    # rows without an update keep their parameters and moments
    assert np.array_equal(fused[1].numpy()[2], init[1][2])
    beta = fused[1].numpy().reshape(n, 12)
    assert np.array_equal(beta[upd_rows, 5], init[1][upd_rows, 5])
    assert not np.array_equal(beta[upd_rows, 6], init[1][upd_rows, 6])
    assert not opt_f.m[1].numpy().reshape(n, 12)[2].any()


def test_lower_fill_takes_the_ground_beside_a_roof_and_the_nearest_far_away():
    from o2g_warp.geometry.targets import fill_lower, fill_nearest

    # a 3-cell hole between a roof (0.5) and the ground (-0.5), a large hole inside the roof
    vals = np.full((12, 30), -0.5)
    vals[:, 10:] = 0.5
    ok = np.ones_like(vals, bool)
    ok[:, 10:13] = False
    ok[4:8, 20:28] = False
    low = fill_lower(vals, ok, radius=4.0)
    near = fill_nearest(vals, ok)
    assert np.all(low[:, 10:13] == -0.5)  # the ground, where the nearest fill splits it
    assert np.any(near[:, 11:13] == 0.5)
    # the roof hole is 2+ cells from the roof edge hole and > 4 cells from the ground
    np.testing.assert_array_equal(low[4:8, 20:28], 0.5)
    assert np.all(low[ok] == vals[ok])
    np.testing.assert_array_equal(fill_lower(vals, ok, radius=0.5), near)
    # a brute-force reference: min over valid cells within the disk, else the nearest
    r = 4.0
    ii, jj = np.nonzero(ok)
    for a, b in zip(*np.nonzero(~ok), strict=True):
        d2 = (ii - a) ** 2 + (jj - b) ** 2
        ref = vals[ii[d2 <= r * r], jj[d2 <= r * r]].min() if (d2 <= r * r).any() else near[a, b]
        assert low[a, b] == ref


def test_tile_optimizer_fill_radius_needs_the_cell_size():
    t, v = _target(32)
    cfg = GeometryConfig(grid_res=16, extract_res=8, raster_res=32, steps=1, fill_radius_m=2.0)
    with pytest.raises(ValueError, match="cell_m"):
        TileOptimizer(cfg, t, v)
    opt = TileOptimizer(cfg, t, v, cell_m=1.0)
    assert opt.heights.numpy().shape == (16, 16)


def test_ceiling_lowers_only_the_holes():
    t, v = _target(32)
    v = v.copy()
    v[:, :8] = 0  # a hole along one side
    ceiling = np.full((16, 16), -0.9, np.float32)
    free = initial_heights(t, v, 16, "target")
    low = initial_heights(t, v, 16, "target", ceiling=ceiling)
    np.testing.assert_array_equal(low[:, 4:], free[:, 4:])  # cells with points keep their start
    np.testing.assert_array_equal(low[:, :4], np.minimum(free[:, :4], -0.9))
    assert np.any(free[:, :4] > -0.9)
    with pytest.raises(ValueError, match="ceiling"):
        initial_heights(t, v, 16, "target", ceiling=np.full((8, 8), 0.0, np.float32))
