"""Z-Monotonic SDF: Warp kernels vs the NumPy reference, monotonicity, continuity, gradients."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from o2g_warp import warp_util
from o2g_warp.errors import InputError
from o2g_warp.geometry.zsdf import ZSDF, corner_coords, stencil_weights
from o2g_warp.reference.zsdf import (
    nearest_node_reference,
    stencil_heights_reference,
    zsdf_reference,
)

warp_util.init()


def _heights(g: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    h = np.full((g, g), -0.4, dtype=np.float32)
    h[g // 4: g // 2, g // 5: g // 2] = 0.35
    h[g // 2 + 2: g - 3, g // 3: g - 4] = 0.05
    return h + rng.normal(0.0, 0.02, h.shape).astype(np.float32)


def _warp(h: np.ndarray, grad: bool = False) -> wp.array:
    return wp.array(h, dtype=float, requires_grad=grad)


def test_stencil_weights_sum_to_one_and_decrease() -> None:
    w = stencil_weights(0.5)
    assert w[0] + 4 * w[1] + 4 * w[2] == pytest.approx(1.0)
    assert w[0] > w[1] > w[2] > 0
    with pytest.raises(ValueError):
        stencil_weights(0.0)


@pytest.mark.parametrize("k", [20.0, 80.0])
def test_grid_matches_numpy_reference(k: float) -> None:
    g, res = 32, 24
    h = _heights(g)
    z = ZSDF(grid_res=g, k=k)
    ref = zsdf_reference(h, corner_coords(res), k=k)
    band = z.evaluate_grid(_warp(h), res).numpy()
    dense = z.evaluate_grid(_warp(h), res, band=float("inf")).numpy()
    assert np.abs(dense - ref).max() < 2e-5
    assert np.abs(band - ref).max() < 2e-5
    # the band really skips work: many corners are written as exact +-1
    assert np.mean(np.abs(band) == 1.0) > 0.3


def test_points_match_reference_including_borders() -> None:
    g = 16
    h = _heights(g, seed=3)
    rng = np.random.default_rng(1)
    pts = rng.uniform(-1.0, 1.0, (4000, 3)).astype(np.float32)
    pts[:200, 0] = -1.0
    pts[200:400, 1] = 1.0
    z = ZSDF(grid_res=g, k=80.0)
    out = z.evaluate_points(_warp(h), wp.array(pts, dtype=wp.vec3)).numpy()
    assert np.abs(out - zsdf_reference(h, pts, k=80.0)).max() < 2e-5


def test_close_boundary_sets_outer_layer_to_air() -> None:
    g, res = 16, 12
    h = _heights(g)
    z = ZSDF(grid_res=g, k=80.0)
    s = z.evaluate_grid(_warp(h), res, close_boundary=True).numpy().reshape((res + 1,) * 3)
    ref = zsdf_reference(h, corner_coords(res), k=80.0).reshape((res + 1,) * 3)
    for axis in range(3):
        for side in (0, -1):
            assert np.all(np.take(s, side, axis=axis) == 1.0)
    assert np.abs(s[1:-1, 1:-1, 1:-1] - ref[1:-1, 1:-1, 1:-1]).max() < 2e-5


def test_monotone_in_z_with_one_crossing_per_column() -> None:
    g, res = 32, 64
    h = np.random.default_rng(5).uniform(-0.8, 0.8, (g, g)).astype(np.float32)
    z = ZSDF(grid_res=g, k=80.0)
    s = z.evaluate_grid(_warp(h), res, band=float("inf")).numpy().reshape(-1, res + 1)
    assert np.all(np.diff(s, axis=1) >= -1e-6)
    crossings = np.count_nonzero(np.diff(np.sign(s), axis=1), axis=1)
    assert crossings.max() == 1


def test_continuity_across_cell_borders() -> None:
    """Jump test: step 1e-5 cells across every cell border along a line near the surface."""
    g = 16
    h = np.random.default_rng(7).uniform(-0.3, 0.3, (g, g))
    cell = 2.0 / g
    borders = -1.0 + cell * np.arange(1, g)          # x where the nearest node changes
    eps = 1e-5 * cell
    y = -1.0 + cell * 5.3
    z = 0.02
    left = np.stack([borders - eps, np.full_like(borders, y), np.full_like(borders, z)], 1)
    right = left + np.array([2 * eps, 0.0, 0.0])
    ours = np.abs(zsdf_reference(h, right) - zsdf_reference(h, left))
    other = np.abs(nearest_node_reference(h, right) - nearest_node_reference(h, left))
    # ours: Lipschitz, a 2e-5-cell step moves s by at most ~k * dh (~1e-3 here)
    assert ours.max() < 5e-3
    # the nearest-node reading jumps (the 3x3 set and its weights switch at the border)
    assert other.max() > 0.05
    # and the Warp kernel agrees with the reference on both sides
    zs = ZSDF(grid_res=g, k=80.0)
    pts = np.concatenate([left, right]).astype(np.float32)
    out = zs.evaluate_points(_warp(h.astype(np.float32)), wp.array(pts, dtype=wp.vec3)).numpy()
    assert np.abs(out - zsdf_reference(h.astype(np.float32), pts)).max() < 2e-5


def _fd_heights(h: np.ndarray, fn, idx: list[tuple[int, int]], step: float) -> np.ndarray:
    out = []
    for a, b in idx:
        hp = h.astype(np.float64).copy()
        hm = hp.copy()
        hp[a, b] += step
        hm[a, b] -= step
        out.append((fn(hp) - fn(hm)) / (2 * step))
    return np.array(out)


@pytest.mark.parametrize("close", [False, True])
def test_grid_gradient_matches_finite_differences(close: bool) -> None:
    g, res, k = 16, 16, 20.0
    h = _heights(g, seed=2)
    z = ZSDF(grid_res=g, k=k)
    rng = np.random.default_rng(0)
    c = rng.normal(size=(res + 1) ** 3)
    hw = _warp(h, grad=True)
    tape = wp.Tape()
    with tape:
        s = z.evaluate_grid(hw, res, close_boundary=close)
    tape.backward(grads={s: wp.array(c.astype(np.float32), dtype=float)})
    got = hw.grad.numpy()
    pts = corner_coords(res)
    mask = np.ones((res + 1,) * 3, dtype=bool)
    if close:
        mask[1:-1, 1:-1, 1:-1] = False
        mask = ~mask
    mask = mask.ravel()

    def loss(hh: np.ndarray) -> float:
        return float(c[mask] @ zsdf_reference(hh, pts[mask], k=k))

    idx = [(0, 0), (3, 4), (5, 5), (8, 12), (15, 15), (g // 3, g // 4), (12, 9)]
    fd = _fd_heights(h, loss, idx, 1e-3)
    an = np.array([got[a, b] for a, b in idx])
    np.testing.assert_allclose(an, fd, rtol=2e-3, atol=2e-3 * np.abs(fd).max())
    assert np.abs(fd).max() > 0.1


def test_grid_gradient_k80_and_band_saturated_corners_get_none() -> None:
    g, res, k = 16, 32, 80.0
    h = _heights(g, seed=4)
    z = ZSDF(grid_res=g, k=k)
    hw = _warp(h, grad=True)
    tape = wp.Tape()
    with tape:
        s = z.evaluate_grid(hw, res)
    pts = corner_coords(res)
    hj = stencil_heights_reference(h, pts)
    band = 9.0 / k
    sat = (pts[:, 2] <= hj.min(axis=1) - band) | (pts[:, 2] >= hj.max(axis=1) + band)
    assert 0.5 < sat.mean() < 0.99
    assert np.all(np.abs(s.numpy()[sat]) == 1.0)
    # a gradient only on saturated corners reaches nothing
    c = np.where(sat, 1.0, 0.0).astype(np.float32)
    tape.backward(grads={s: wp.array(c, dtype=float)})
    assert np.all(hw.grad.numpy() == 0.0)
    tape.zero()
    c = np.random.default_rng(1).normal(size=(res + 1) ** 3)
    tape.backward(grads={s: wp.array(c.astype(np.float32), dtype=float)})
    got = hw.grad.numpy()
    idx = [(4, 4), (6, 5), (9, 10), (12, 3)]
    fd = _fd_heights(h, lambda hh: float(c @ zsdf_reference(hh, pts, k=k)), idx, 1e-4)
    np.testing.assert_allclose([got[a, b] for a, b in idx], fd, rtol=1e-2,
                               atol=1e-2 * np.abs(fd).max())


def test_points_gradient_matches_finite_differences() -> None:
    g, k = 8, 20.0
    h = _heights(g, seed=6)
    rng = np.random.default_rng(2)
    pts = rng.uniform(-1, 1, (500, 3)).astype(np.float32)
    pts[:, 2] = rng.uniform(-0.5, 0.5, 500)
    c = rng.normal(size=500)
    z = ZSDF(grid_res=g, k=k)
    hw = _warp(h, grad=True)
    tape = wp.Tape()
    with tape:
        out = z.evaluate_points(hw, wp.array(pts, dtype=wp.vec3))
    tape.backward(grads={out: wp.array(c.astype(np.float32), dtype=float)})
    idx = [(0, 0), (2, 3), (4, 4), (7, 1), (5, 6)]
    fd = _fd_heights(h, lambda hh: float(c @ zsdf_reference(hh, pts, k=k)), idx, 1e-3)
    np.testing.assert_allclose([hw.grad.numpy()[a, b] for a, b in idx], fd, rtol=2e-3,
                               atol=2e-3 * np.abs(fd).max())


def test_bad_heights_raise_clear_errors() -> None:
    z = ZSDF(grid_res=8)
    h = np.zeros((8, 8), dtype=np.float32)
    h[3, 3] = np.nan
    with pytest.raises(InputError, match="NaN"):
        z.evaluate_grid(_warp(h), 8)
    with pytest.raises(InputError, match="shape"):
        z.evaluate_grid(_warp(np.zeros((8, 9), np.float32)), 8)
    with pytest.raises(InputError, match="float32"):
        z.evaluate_grid(wp.zeros((8, 8), dtype=wp.float64), 8)
    with pytest.raises(ValueError):
        ZSDF(grid_res=8, k=-1.0)


def test_grid_matches_dense_torch_twin_and_its_gradient() -> None:
    import torch

    from o2g_warp.reference.zsdf import zsdf_dense_torch

    g, res, k = 16, 20, 30.0
    h = _heights(g, seed=8)
    z = ZSDF(grid_res=g, k=k)
    hw = _warp(h, grad=True)
    tape = wp.Tape()
    with tape:
        s = z.evaluate_grid(hw, res, close_boundary=True)
    th = torch.tensor(h, dtype=torch.float64, requires_grad=True)
    ts = zsdf_dense_torch(th, res, k=k, close_boundary=True)
    np.testing.assert_allclose(s.numpy(), ts.detach().numpy(), atol=2e-5)
    c = np.random.default_rng(3).normal(size=ts.shape[0])
    tape.backward(grads={s: wp.array(c.astype(np.float32), dtype=float)})
    (ts * torch.from_numpy(c)).sum().backward()
    ref = th.grad.numpy()
    np.testing.assert_allclose(hw.grad.numpy(), ref, atol=1e-3 * np.abs(ref).max())


def _surface_height(h: np.ndarray, x: float, y: float, eps: float) -> float:
    """Zero crossing of one column by bisection on the reference."""
    lo, hi = -1.0, 1.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        s = zsdf_reference(h, np.array([[x, y, mid]]), k=80.0, eps=eps)[0]
        lo, hi = (mid, hi) if s < 0 else (lo, mid)
    return 0.5 * (lo + hi)


def test_weights_median_behaviour_step_edge_and_spike() -> None:
    g = 16
    cell = 2.0 / g
    centre = -1.0 + cell * (np.arange(g) + 0.5)
    h = np.full((g, g), -0.5)
    h[8:, :] = 0.3                      # a step edge between rows 7 and 8 (x = 0)
    h[3, 4] = 0.4                       # a one-cell spike
    y = centre[10]
    # eps = 0.5: a facade, sharp: half a cell either side of the edge the surface is at the
    # low and the high level; the spike is suppressed (median of the stencil)
    assert _surface_height(h, -0.5 * cell, y, 0.5) == pytest.approx(-0.5, abs=1e-2)
    assert _surface_height(h, 0.5 * cell, y, 0.5) == pytest.approx(0.3, abs=1e-2)
    assert _surface_height(h, centre[3], centre[4], 0.5) == pytest.approx(-0.5, abs=1e-2)
    # eps = 0.25 (centre weight > 1/2): the surface is the bilinear interpolation of H
    assert _surface_height(h, centre[3], centre[4], 0.25) == pytest.approx(0.4, abs=1e-2)
    assert _surface_height(h, 0.0, y, 0.25) == pytest.approx(-0.1, abs=2e-2)
