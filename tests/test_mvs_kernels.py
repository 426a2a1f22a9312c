"""Stereo kernels against NumPy references on small arrays."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from o2g_warp import warp_util
from o2g_warp.cameras import PinholeCamera
from o2g_warp.kernels import stereo as K
from o2g_warp.mvs.planesweep import box_stats, plane_homographies, ray_matrix, sgm_starts
from o2g_warp.reference import stereo_kernels as ref_kernels

DEV = warp_util.device()


def arr(a: np.ndarray, dtype=float) -> wp.array:
    return wp.array(np.ascontiguousarray(a, np.float32), dtype=dtype, device=DEV)


def bilinear_ref(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    h, w = img.shape
    x, y = u - 0.5, v - 0.5
    out = np.full(u.shape, -1.0)
    ok = (x >= 0) & (y >= 0) & (x <= w - 1) & (y <= h - 1)
    x0 = np.clip(np.floor(x).astype(int), 0, w - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, h - 2)
    fx, fy = x - x0, y - y0
    val = ((img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx) * (1 - fy)
           + (img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx) * fy)
    out[ok] = val[ok]
    return out


def rig() -> tuple[PinholeCamera, PinholeCamera]:
    ref = PinholeCamera.look_at((0, 0, 300), (0, 0, 0), (0, 1, 0), 8.0, 24, 20, "a")
    src = PinholeCamera.look_at((40, 15, 310), (4, 1, 0), (0, 1, 0), 6.0, 20, 18, "b")
    return ref, src


def test_homography_equals_ray_plane_projection():
    ref, src = rig()
    heights = np.array([-3.0, 0.0, 7.5])
    H = plane_homographies(ref, src, heights)
    uv = np.array([[0.5, 0.5], [12.3, 7.9], [23.5, 19.5]])
    o, d = ref.pixel_rays(uv)
    for k, z in enumerate(heights):
        X = o + ((z - o[:, 2]) / d[:, 2])[:, None] * d
        want, depth = src.project(X)
        p = np.c_[uv, np.ones(3)] @ H[k].T
        assert np.all(p[:, 2] > 0) and np.all(depth > 0)
        np.testing.assert_allclose(p[:, :2] / p[:, 2:], want, atol=1e-8)


def test_warp_planes_matches_numpy():
    rng = np.random.default_rng(1)
    ref, src = rig()
    img = rng.random((src.height, src.width)).astype(np.float32)
    heights = np.linspace(-5, 10, 4)
    H = plane_homographies(ref, src, heights).astype(np.float32)
    out = wp.empty((4, ref.height, ref.width), dtype=float, device=DEV)
    wp.launch(K.warp_planes, dim=out.shape, inputs=[arr(img), wp.array(H, dtype=wp.mat33,
                                                                        device=DEV), out],
              device=DEV)
    got = out.numpy()
    u, v = np.meshgrid(np.arange(ref.width) + 0.5, np.arange(ref.height) + 0.5)
    for k in range(4):
        p = np.stack([u, v, np.ones_like(u)], -1) @ H[k].astype(np.float64).T
        want = bilinear_ref(img.astype(np.float64), p[..., 0] / p[..., 2], p[..., 1] / p[..., 2])
        inside = want >= 0
        assert inside.mean() > 0.3 and (~inside).any()
        np.testing.assert_array_equal(got[k] < 0, ~inside)
        np.testing.assert_allclose(got[k][inside], want[inside], atol=2e-4)


def ncc_ref(ref: np.ndarray, warped: np.ndarray, r: int, min_std: float) -> np.ndarray:
    d, h, w = warped.shape
    out = np.empty((d, h, w))
    for k in range(d):
        for i in range(h):
            for j in range(w):
                sl = (slice(max(i - r, 0), i + r + 1), slice(max(j - r, 0), j + r + 1))
                a, b = ref[sl].ravel(), warped[k][sl].ravel()
                if a.std() < min_std or (b < 0).any() or b.std() < min_std:
                    out[k, i, j] = -1.0
                    continue
                ncc = ((a - a.mean()) * (b - b.mean())).mean() / (a.std() * b.std())
                out[k, i, j] = 1.0 - np.clip(ncc, -1, 1)
    return out


@pytest.mark.parametrize("radius", [1, 2])
def test_ncc_cost_matches_numpy(radius):
    rng = np.random.default_rng(2)
    h, w, d = 9, 11, 3
    ref = rng.random((h, w))
    ref[:4, :4] = 0.5  # untextured corner
    warped = np.stack([0.7 * ref + 0.1, rng.random((h, w)), 1.0 - ref])
    warped[1, 6, 7] = -1.0  # one invalid sample
    mean, std = box_stats(ref, radius)
    np.testing.assert_allclose(mean[5, 5], ref[5 - radius:6 + radius, 5 - radius:6 + radius]
                               .mean(), atol=1e-6)
    out = wp.empty((d, h, w), dtype=float, device=DEV)
    wp.launch(K.ncc_cost, dim=out.shape, inputs=[arr(ref), arr(mean), arr(std), arr(warped),
                                                 radius, 0.01, out], device=DEV)
    got = out.numpy()
    want = ncc_ref(ref, warped, radius, 0.01)
    np.testing.assert_array_equal(got < 0, want < 0)
    np.testing.assert_allclose(got, want, atol=2e-4)
    # gain/bias change: NCC = 1; contrast inversion: NCC = -1.
    textured = want[0] >= 0
    assert textured.sum() > 40
    np.testing.assert_allclose(got[0][textured], 0.0, atol=1e-3)
    np.testing.assert_allclose(got[2][textured], 2.0, atol=1e-3)


def test_accumulate_and_finalise():
    rng = np.random.default_rng(3)
    costs = rng.random((3, 2, 4, 5)) * 2
    costs[costs > 1.7] = -1.0
    total = wp.zeros((2, 4, 5), dtype=float, device=DEV)
    count = wp.zeros((2, 4, 5), dtype=float, device=DEV)
    for c in costs:
        wp.launch(K.accumulate_cost, dim=total.shape, inputs=[arr(c), 1.2, total, count],
                  device=DEV)
    out = wp.empty((2, 4, 5), dtype=float, device=DEV)
    wp.launch(K.finalise_cost, dim=out.shape, inputs=[total, count, 1.2, out], device=DEV)
    ok = costs >= 0
    n = ok.sum(0)
    s = np.where(ok, np.minimum(costs, 1.2), 0).sum(0)
    want = np.where(n > 0, s / np.maximum(n, 1), 1.2)
    np.testing.assert_allclose(out.numpy(), want, atol=1e-5)
    np.testing.assert_array_equal(count.numpy(), n)


@pytest.mark.parametrize("corners", [0, 1])
def test_shifted_window_min_matches_numpy(corners):
    rng = np.random.default_rng(11)
    d, h, w, s = 3, 7, 9, 2
    cost = rng.random((d, h, w)) * 2
    cost[rng.random((d, h, w)) < 0.3] = -1.0
    cost[1] = -1.0  # nothing observed at one hypothesis
    out = wp.empty((d, h, w), dtype=float, device=DEV)
    wp.launch(K.shifted_window_min, dim=out.shape, inputs=[arr(cost), s, corners, out],
              device=DEV)
    shifts = [(di, dj) for di in (-s, 0, s) for dj in (-s, 0, s)
              if corners or di == 0 or dj == 0]
    want = np.full((d, h, w), np.inf)
    for di, dj in shifts:
        moved = np.full((d, h, w), np.inf)
        src = np.where(cost >= 0, cost, np.inf)
        i0, i1 = max(0, -di), min(h, h - di)
        j0, j1 = max(0, -dj), min(w, w - dj)
        moved[:, i0:i1, j0:j1] = src[:, i0 + di:i1 + di, j0 + dj:j1 + dj]
        want = np.minimum(want, moved)
    want[~np.isfinite(want)] = -1.0
    np.testing.assert_allclose(out.numpy(), want, atol=1e-6)
    assert (want[1] == -1.0).all() and (want[0] >= 0).mean() > 0.9


def census_blend_ref(ref: np.ndarray, warped: np.ndarray, cost: np.ndarray, r: int,
                     weight: float) -> np.ndarray:
    """Plain NumPy census blend, one pixel at a time."""
    d, h, w = warped.shape
    out = cost.copy()
    for k in range(d):
        for i in range(h):
            for j in range(w):
                if cost[k, i, j] < 0 or warped[k, i, j] < 0:
                    continue
                diff = n = 0
                for ii in range(max(0, i - r), min(h, i + r + 1)):
                    for jj in range(max(0, j - r), min(w, j + r + 1)):
                        if (ii, jj) == (i, j) or warped[k, ii, jj] < 0:
                            continue
                        diff += (ref[ii, jj] > ref[i, j]) != (warped[k, ii, jj] > warped[k, i, j])
                        n += 1
                if n:
                    out[k, i, j] = (1 - weight) * cost[k, i, j] + weight * 2.0 * diff / n
    return out


@pytest.mark.parametrize("radius", [1, 2])
def test_census_blend_matches_numpy(radius):
    rng = np.random.default_rng(5)
    d, h, w = 3, 8, 10
    ref = rng.random((h, w)).astype(np.float32)
    warped = rng.random((d, h, w)).astype(np.float32)
    warped[0] = ref  # a perfect match: Hamming distance 0
    warped[2] = 1.0 - ref  # every comparison flipped (ties aside): distance 1
    warped[1][rng.random((h, w)) < 0.2] = -1.0  # INVALID samples drop out of the window
    cost = (rng.random((d, h, w)) * 2).astype(np.float32)
    cost[rng.random((d, h, w)) < 0.1] = -1.0  # NO_COST stays
    out = arr(cost)
    wp.launch(K.census_blend, dim=cost.shape, inputs=[arr(ref), arr(warped), radius, 0.4, out],
              device=DEV)
    want = census_blend_ref(ref, warped, cost, radius, 0.4)
    np.testing.assert_allclose(out.numpy(), want, atol=1e-6)
    ok = cost[0] >= 0
    np.testing.assert_allclose(out.numpy()[0][ok], 0.6 * cost[0][ok], atol=1e-6)
    ok = cost[2] >= 0
    np.testing.assert_allclose(out.numpy()[2][ok], 0.6 * cost[2][ok] + 0.8, atol=1e-6)
    assert (out.numpy()[cost < 0] == -1.0).all()


@pytest.mark.parametrize("k", [1, 2])
def test_best_k_accumulation_matches_numpy(k):
    rng = np.random.default_rng(8)
    costs = rng.random((4, 3, 5, 6)) * 2
    costs[costs > 1.8] = -1.0
    best = wp.full((k, 3, 5, 6), 1.0e9, dtype=float, device=DEV)
    count = wp.zeros((3, 5, 6), dtype=float, device=DEV)
    for c in costs:
        wp.launch(K.accumulate_best, dim=count.shape, inputs=[arr(c), 1.5, best, count],
                  device=DEV)
    out = wp.empty((3, 5, 6), dtype=float, device=DEV)
    wp.launch(K.finalise_best, dim=out.shape, inputs=[best, count, 1.5, out], device=DEV)
    vals = np.where(costs >= 0, np.minimum(costs, 1.5), np.inf)
    srt = np.sort(vals, axis=0)[:k]
    n = np.minimum((costs >= 0).sum(0), k)
    s = np.where(np.isfinite(srt), srt, 0).sum(0)
    want = np.where(n > 0, s / np.maximum(n, 1), 1.5)
    np.testing.assert_allclose(out.numpy(), want, atol=1e-5)
    np.testing.assert_array_equal(count.numpy(), (costs >= 0).sum(0))


def sgm_ref(cost: np.ndarray, guide: np.ndarray, dirs, p1: float, p2: float,
            edge: float) -> np.ndarray:
    nd, h, w = cost.shape
    total = np.zeros_like(cost)
    for si, sj in dirs:
        L = np.full_like(cost, np.nan)
        order = [(i, j) for i in range(h) for j in range(w)]
        if si < 0 or (si == 0 and sj < 0):
            order = order[::-1]
        for i, j in order:
            qi, qj = i - si, j - sj
            if not (0 <= qi < h and 0 <= qj < w):
                L[:, i, j] = cost[:, i, j]
                continue
            prev = L[:, qi, qj]
            assert not np.isnan(prev).any()
            m = prev.min()
            pen2 = p1 + (p2 - p1) / (1 + abs(guide[i, j] - guide[qi, qj]) / edge)
            up = np.r_[np.inf, prev[:-1]] + p1
            dn = np.r_[prev[1:], np.inf] + p1
            best = np.minimum.reduce([prev, up, dn, np.full(nd, m + pen2)])
            L[:, i, j] = cost[:, i, j] + best - m
        total += L
    return total


def test_sgm_paths_match_numpy():
    rng = np.random.default_rng(4)
    nd, h, w = 5, 6, 7
    cost = rng.random((nd, h, w)).astype(np.float32)
    guide = rng.random((h, w)).astype(np.float32)
    dirs = [(0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (-1, -1), (1, -1), (-1, 1)]
    total = wp.zeros((nd, h, w), dtype=float, device=DEV)
    for si, sj in dirs:
        starts = sgm_starts(h, w, si, sj)
        scratch = wp.empty((len(starts), 2, nd), dtype=float, device=DEV)
        wp.launch(K.sgm_path, dim=len(starts),
                  inputs=[arr(cost), arr(guide), wp.array(starts, dtype=wp.vec2i, device=DEV),
                          si, sj, 0.1, 0.5, 0.2, scratch, total], device=DEV)
    want = sgm_ref(cost.astype(np.float64), guide.astype(np.float64), dirs, 0.1, 0.5, 0.2)
    np.testing.assert_allclose(total.numpy(), want, atol=1e-4)


def test_wta_refine_parabola():
    nd, h, w = 6, 2, 3
    z = np.arange(nd, dtype=np.float64)
    centres = np.array([[1.3, 2.0, 3.7], [4.45, 0.0, 2.6]])
    agg = (z[:, None, None] - centres[None]) ** 2  # exact parabolas
    raw = agg * 0.1
    count = np.ones_like(agg)
    count[:, 0, 1] = 0  # never observed
    idx = wp.empty((h, w), dtype=float, device=DEV)
    best = wp.empty((h, w), dtype=float, device=DEV)
    seen = wp.empty((h, w), dtype=float, device=DEV)
    wp.launch(K.wta_refine, dim=(h, w), inputs=[arr(agg), arr(raw), arr(count), idx, best,
                                                seen], device=DEV)
    got = idx.numpy()
    assert got[0, 1] == -1.0 and seen.numpy()[0, 1] == 0
    m = np.ones((h, w), bool)
    m[0, 1] = False
    m[1, 1] = False  # minimum at the border: no refinement
    np.testing.assert_allclose(got[m], centres[m], atol=1e-4)
    assert got[1, 1] == 0.0
    kb = np.round(centres).astype(int)
    np.testing.assert_allclose(best.numpy()[m], (raw[kb, np.arange(h)[:, None],
                                                     np.arange(w)[None]])[m], atol=1e-6)


def test_depth_consistency_matches_numpy():
    ref = PinholeCamera.look_at((0, 0, 300), (0, 0, 0), (0, 1, 0), 8.0, 24, 20, "a")
    src = PinholeCamera.look_at((40, 0, 300), (0, 0, 0), (0, 1, 0), 8.0, 24, 20, "b")

    def plane_depth(cam):
        uv = np.stack(np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5), -1)
        o, d = cam.pixel_rays(uv)
        X = o + ((2.0 - o[..., 2]) / d[..., 2])[..., None] * d
        return cam.world_to_camera(X)[..., 2], X

    dr, Xr = plane_depth(ref)
    ds, _ = plane_depth(src)
    ds_bad = ds.copy()
    ds_bad[:, :12] += 6.0  # left half of the source disagrees
    for dsrc, expect_some_fail in ((ds, False), (ds_bad, True)):
        count = wp.zeros((20, 24), dtype=float, device=DEV)
        xyz = wp.zeros((20, 24), dtype=wp.vec3d, device=DEV)

        def cam_args(c):
            return [wp.mat33d(*ray_matrix(c).ravel()), wp.vec3d(*c.center),
                    wp.mat33d(*(c.K @ c.R).ravel()), wp.vec3d(*(c.K @ c.t))]

        wp.launch(K.depth_consistency, dim=(20, 24), inputs=[
            wp.array(dr, dtype=wp.float64, device=DEV), *cam_args(ref),
            wp.array(dsrc, dtype=wp.float64, device=DEV), *cam_args(src), 1.0, 1.0, count,
            xyz], device=DEV)
        # NumPy reference of the same round trip.
        uv, z = src.project(Xr)
        inside = (uv[..., 0] >= 0) & (uv[..., 0] < 24) & (uv[..., 1] >= 0) & (uv[..., 1] < 20)
        cj = np.clip(uv[..., 0].astype(int), 0, 23)
        ci = np.clip(uv[..., 1].astype(int), 0, 19)
        dd = dsrc[ci, cj]
        Xs = src.unproject(np.stack([cj + 0.5, ci + 0.5], -1), dd)
        back, _ = ref.project(Xs)
        pix = np.stack(np.meshgrid(np.arange(24) + 0.5, np.arange(20) + 0.5), -1)
        ok = inside & (np.abs(dd - z) <= 1.0) & (np.linalg.norm(back - pix, axis=-1) <= 1.0)
        np.testing.assert_array_equal(count.numpy() > 0, ok)
        np.testing.assert_allclose(xyz.numpy()[ok], Xs[ok], atol=1e-6)
        assert ok.mean() > (0.4 if expect_some_fail else 0.95)
        assert (~ok[inside]).any() == expect_some_fail


def test_warp_and_ncc_match_pytorch_twin():
    from o2g_warp.reference.stereo import plane_cost_torch

    rng = np.random.default_rng(7)
    ref_cam, src_cam = rig()
    src = rng.random((src_cam.height, src_cam.width)).astype(np.float32)
    ref = rng.random((ref_cam.height, ref_cam.width)).astype(np.float32)
    H = plane_homographies(ref_cam, src_cam, np.linspace(-5, 10, 5)).astype(np.float32)
    want = plane_cost_torch(ref, src, H, 2, 0.01)
    shape = (5, ref_cam.height, ref_cam.width)
    warped = wp.empty(shape, dtype=float, device=DEV)
    cost = wp.empty(shape, dtype=float, device=DEV)
    wp.launch(K.warp_planes, dim=shape, inputs=[arr(src), wp.array(H, dtype=wp.mat33,
                                                                    device=DEV), warped],
              device=DEV)
    mean, std = box_stats(ref, 2)
    wp.launch(K.ncc_cost, dim=shape, inputs=[arr(ref), arr(mean), arr(std), warped, 2, 0.01,
                                             cost], device=DEV)
    got = cost.numpy()
    both = (got >= 0) & (want >= 0)
    assert both.mean() > 0.3 and (want < 0).any()
    assert np.mean((got >= 0) == (want >= 0)) > 0.99
    np.testing.assert_allclose(got[both], want[both], atol=2e-3)


@pytest.mark.parametrize("radius", [1, 3])
def test_box_filtered_ncc_matches_direct(radius):
    rng = np.random.default_rng(9)
    ref_cam, src_cam = rig()
    src = rng.random((src_cam.height, src_cam.width)).astype(np.float32)
    ref = rng.random((ref_cam.height, ref_cam.width)).astype(np.float32)
    ref[:5, :6] = 0.4  # untextured corner
    H = wp.array(plane_homographies(ref_cam, src_cam, np.linspace(-5, 10, 4)).astype(
        np.float32), dtype=wp.mat33, device=DEV)
    shape = (4, ref_cam.height, ref_cam.width)
    mean, std = box_stats(ref, radius)
    warped = wp.empty(shape, dtype=float, device=DEV)
    direct = wp.empty(shape, dtype=float, device=DEV)
    wp.launch(K.warp_planes, dim=shape, inputs=[arr(src), H, warped], device=DEV)
    wp.launch(K.ncc_cost, dim=shape, inputs=[arr(ref), arr(mean), arr(std), warped, radius,
                                             0.01, direct], device=DEV)
    # Unfused: row sums of the warped volume, then the column pass.
    rows = wp.empty(shape, dtype=wp.vec4, device=DEV)
    acc = wp.empty((4, ref_cam.width), dtype=wp.vec4d, device=DEV)
    box = wp.empty(shape, dtype=float, device=DEV)
    wp.launch(ref_kernels.ncc_row_sums, dim=shape[:2], inputs=[arr(ref), warped, radius, rows],
              device=DEV)
    wp.launch(K.ncc_col_cost, dim=4, inputs=[rows, arr(mean), arr(std), radius, 0.01, acc, box],
              device=DEV)
    # Fused warp + row sums.
    warped2 = wp.empty(shape, dtype=float, device=DEV)
    rows2 = wp.empty(shape, dtype=wp.vec4, device=DEV)
    fused = wp.empty(shape, dtype=float, device=DEV)
    wp.launch(K.warp_row_sums, dim=shape[:2], inputs=[arr(src), H, arr(ref), radius, warped2,
                                                      rows2], device=DEV)
    wp.launch(K.ncc_col_cost, dim=4, inputs=[rows2, arr(mean), arr(std), radius, 0.01, acc,
                                             fused], device=DEV)
    d = direct.numpy()
    assert (d >= 0).mean() > 0.15 and (d < 0).any()
    # The fused kernel steps the homography along the row (float32 rounding differs).
    w1, w2 = warped.numpy(), warped2.numpy()
    np.testing.assert_array_equal(w2 < 0, w1 < 0)
    np.testing.assert_allclose(w2, w1, atol=1e-5)
    for got in (box.numpy(), fused.numpy()):
        np.testing.assert_array_equal(got < 0, d < 0)
        np.testing.assert_allclose(got, d, atol=5e-5)
