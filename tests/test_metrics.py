"""Metrics on cases with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from o2g_warp import metrics
from o2g_warp.errors import InputError


def _plane(n=60, spacing=0.5):
    g = np.arange(n) * spacing
    X, Y = np.meshgrid(g, g)
    return np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], -1)


def test_plane_shifted_by_d_has_chamfer_d():
    a = _plane()
    for d in (0.1, 0.37, 2.0):
        r = metrics.chamfer(a + np.array([0, 0, d]), a)
        assert r["accuracy"] == pytest.approx(d)
        assert r["completeness"] == pytest.approx(d)
        assert r["chamfer"] == pytest.approx(d)


def test_chamfer_one_sided_extra_points():
    a = _plane()
    extra = np.vstack([a, [[0.0, 0.0, 10.0]]])
    r = metrics.chamfer(extra, a)
    assert r["completeness"] == 0.0
    assert r["accuracy"] == pytest.approx(10.0 / len(extra))


def test_identical_clouds_f1_one_and_threshold_behaviour():
    a = _plane()
    r = metrics.precision_recall_f1(a, a, 0.01)
    assert r["precision"] == r["recall"] == r["f1"] == 1.0
    off = metrics.precision_recall_f1(a + np.array([0, 0, 1.0]), a, 0.5)
    assert off["f1"] == 0.0
    on = metrics.precision_recall_f1(a + np.array([0, 0, 1.0]), a, 1.5)
    assert on["f1"] == 1.0
    half = np.vstack([a, a + np.array([0, 0, 5.0])])
    r = metrics.precision_recall_f1(half, a, 0.5)
    assert r["precision"] == pytest.approx(0.5) and r["recall"] == 1.0
    assert r["f1"] == pytest.approx(2 * 0.5 / 1.5)


def test_normalisation_scale():
    assert metrics.normalisation_scale((-400, -400, 400, 400)) == 400
    assert metrics.normalisation_scale((0, 0, 10, 30)) == 15


def _dsm(seed=0, n=64):
    rng = np.random.default_rng(seed)
    z = np.zeros((n, n))
    for _ in range(12):
        r, c = rng.integers(0, n - 10, 2)
        z[r:r + rng.integers(4, 10), c:c + rng.integers(4, 10)] = rng.uniform(5, 30)
    return z


def test_dsm_constant_offset_registers_to_zero():
    gt = _dsm()
    r = metrics.dsm_errors(gt + 3.25, gt, gsd=0.5)
    assert r["mae"] == pytest.approx(0.0, abs=1e-12) and r["rmse"] == pytest.approx(0.0)
    assert r["z_offset"] == pytest.approx(3.25)
    assert r["shift_px"] == [0, 0] and r["completeness"] == 1.0


def test_dsm_shift_is_found_and_masks_apply():
    gt = _dsm(1)
    pred = np.full_like(gt, np.nan)
    pred[:, 2:] = gt[:, :-2]  # prediction moved 2 cells east
    pred -= 1.0
    r = metrics.dsm_errors(pred, gt, gsd=0.5, max_shift_px=3)
    assert r["shift_px"] == [0, 2] and r["shift_m"] == [1.0, -0.0]
    assert r["mae"] == pytest.approx(0.0, abs=1e-12)
    assert r["z_offset"] == pytest.approx(-1.0)
    assert r["completeness"] < 1.0
    water = np.zeros_like(gt, bool)
    water[:10] = True
    noisy = gt.copy()
    noisy[:10] += 50.0
    assert metrics.dsm_errors(noisy, gt, water=water)["mae"] == pytest.approx(0.0, abs=1e-12)
    assert metrics.dsm_errors(noisy, gt)["mae"] > 1.0


def test_dsm_error_of_known_noise():
    gt = _dsm(2)
    e = np.where(np.arange(gt.size).reshape(gt.shape) % 2 == 0, 1.0, -1.0)
    r = metrics.dsm_errors(gt + e, gt, max_shift_px=0)
    assert r["mae"] == pytest.approx(1.0) and r["rmse"] == pytest.approx(1.0)


def test_psnr_known_value_and_mask():
    ref = np.full((8, 8, 3), 0.5)
    img = ref + 0.1
    assert metrics.psnr(img, ref) == pytest.approx(20.0)
    assert metrics.psnr(ref, ref) == math.inf
    bad = img.copy()
    bad[:4] = 0.0
    mask = np.zeros((8, 8), bool)
    mask[4:] = True
    assert metrics.psnr(bad, ref, mask) == pytest.approx(20.0)
    assert math.isnan(metrics.psnr(img, ref, np.zeros((8, 8), bool)))


def test_ssim_identity_and_degradation():
    rng = np.random.default_rng(0)
    ref = rng.uniform(size=(40, 48, 3)).astype(np.float32)
    assert metrics.ssim(ref, ref) == pytest.approx(1.0, abs=1e-5)
    noisy = np.clip(ref + rng.normal(0, 0.2, ref.shape), 0, 1)
    s = metrics.ssim(noisy, ref)
    assert 0.0 < s < 0.9
    mask = np.zeros((40, 48), bool)
    mask[:, :24] = True
    half = ref.copy()
    half[:, 30:] = noisy[:, 30:]
    assert metrics.ssim(half, ref, mask) > metrics.ssim(half, ref)
    # one map serves both means (the eval stage's full-frame and AOI figures)
    smap = metrics.ssim_map(half, ref)
    assert smap.shape == (40, 48)
    assert metrics.masked_mean(smap) == pytest.approx(metrics.ssim(half, ref), abs=1e-7)
    assert metrics.masked_mean(smap, mask) == pytest.approx(metrics.ssim(half, ref, mask),
                                                            abs=1e-7)
    assert math.isnan(metrics.masked_mean(smap, np.zeros((40, 48), bool)))


def test_depth_errors():
    gt = np.full((10, 10), 100.0)
    gt[0] = np.inf
    pred = gt + 2.0
    pred[1] = np.nan
    r = metrics.depth_errors(pred, gt)
    assert r["mae"] == pytest.approx(2.0) and r["abs_rel"] == pytest.approx(0.02)
    assert r["completeness"] == pytest.approx(80 / 90)


def test_bad_shapes_raise():
    with pytest.raises(InputError):
        metrics.chamfer(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(InputError):
        metrics.chamfer(np.zeros((0, 3)), np.zeros((3, 3)))
    with pytest.raises(InputError):
        metrics.dsm_errors(np.zeros((3, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError):
        metrics.precision_recall_f1(np.zeros((3, 3)), np.zeros((3, 3)), 0.0)


def _two_buildings(gsd: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A 40 m square of ground at 10 m with two 10 x 10 m buildings 4 m apart."""
    n = round(40 / gsd)
    gt = np.full((n, n), 10.0)
    obj = np.zeros((n, n), np.int32)
    a = slice(round(10 / gsd), round(20 / gsd))
    b = slice(round(24 / gsd), round(34 / gsd))
    gt[a, a] = 30.0
    obj[a, a] = 1
    gt[a, b] = 20.0
    obj[a, b] = 2
    return gt, obj


def test_footprint_iou_exact_merged_and_missing():
    gt, obj = _two_buildings()
    ground = metrics.ground_height(gt, obj == 0)
    np.testing.assert_allclose(ground, 10.0)
    others = obj > 0
    exact = metrics.footprint_ious(gt, gt, obj, ground, [1, 2], others, 0.5)
    assert exact[1]["iou"] == 1.0 and exact[2]["iou"] == 1.0
    assert exact[1]["height_m"] == 20.0 and exact[2]["area_m2"] == 100.0
    # the 4 m gap filled at 25 m: one blob; each building's halo takes the 20 x 8 gap cells
    blob = gt.copy()
    blob[20:40, 40:48] = 25.0
    merged = metrics.footprint_ious(blob, gt, obj, ground, [1, 2], others, 0.5)
    assert merged[1]["iou"] == pytest.approx(400 / 560)
    assert merged[2]["iou"] == pytest.approx(400 / 560)
    # a gap only 8 m above the ground reaches half the low building's height, not the tall one's
    low = gt.copy()
    low[20:40, 40:48] = 18.0
    part = metrics.footprint_ious(low, gt, obj, ground, [1, 2], others, 0.5)
    assert part[1]["iou"] == 1.0 and part[2]["iou"] == pytest.approx(400 / 560)
    # building 2 missing (flattened): 0; half its height is the threshold, not 1 m
    flat = gt.copy()
    flat[20:40, 48:68] = 14.0
    gone = metrics.footprint_ious(flat, gt, obj, ground, [2], others, 0.5)
    assert gone[2]["iou"] == 0.0
    # NaN (no reconstruction) never counts as elevated
    nan = gt.copy()
    nan[20:30, 20:40] = np.nan
    half = metrics.footprint_ious(nan, gt, obj, ground, [1], others, 0.5)
    assert half[1]["iou"] == pytest.approx(0.5)


def test_dsm_class_errors_shares_add_up():
    err = np.array([[1.0, -1.0], [2.0, np.nan]])
    cls = {"a": np.array([[True, True], [False, False]]),
           "b": np.array([[False, False], [True, True]])}
    out = metrics.dsm_class_errors(err, cls)
    assert out["a"]["n"] == 2 and out["a"]["mae"] == 1.0 and out["a"]["within_1m"] == 0.0
    assert out["b"]["n"] == 1 and out["b"]["rmse"] == 2.0
    assert out["a"]["share_abs"] + out["b"]["share_abs"] == pytest.approx(1.0)
    assert out["a"]["share_abs"] == pytest.approx(0.5)


def _gauss_blur_ref(x: np.ndarray, sigma: float = 1.5) -> np.ndarray:
    """11-tap Gaussian filter by explicit 11 x 11 windows (symmetric padding)."""
    t = np.arange(-5, 6)
    g = np.exp(-(t**2) / (2 * sigma**2))
    k = np.outer(g, g) / np.outer(g, g).sum()
    win = np.lib.stride_tricks.sliding_window_view(np.pad(x, 5, mode="symmetric"), (11, 11))
    return np.einsum("ijkl,kl->ij", win, k)


def _halve_ref(x: np.ndarray) -> np.ndarray:
    h, w = x.shape[0] // 2, x.shape[1] // 2
    return x[: 2 * h, : 2 * w].reshape(h, 2, w, 2).mean((1, 3))


def _ms_ssim_ref(a: np.ndarray, b: np.ndarray) -> float:
    w = (0.0448, 0.2856, 0.3001, 0.2363, 0.1333)
    vals = []
    for ch in range(a.shape[2]):
        x, y, v = a[..., ch], b[..., ch], 1.0
        for j, wj in enumerate(w):
            mx, my = _gauss_blur_ref(x), _gauss_blur_ref(y)
            sx = _gauss_blur_ref(x * x) - mx**2
            sy = _gauss_blur_ref(y * y) - my**2
            sxy = _gauss_blur_ref(x * y) - mx * my
            v *= max(np.mean((2 * sxy + 9e-4) / (sx + sy + 9e-4)), 0) ** wj
            if j == 4:
                v *= max(np.mean((2 * mx * my + 1e-4) / (mx**2 + my**2 + 1e-4)), 0) ** wj
            else:
                x, y = _halve_ref(x), _halve_ref(y)
        vals.append(v)
    return float(np.mean(vals))


def _gmsd_ref(a: np.ndarray, b: np.ndarray) -> float:
    def luma(x):
        return 0.299 * x[..., 0] + 0.587 * x[..., 1] + 0.114 * x[..., 2]

    def mag(y):
        p = np.pad(y, 1, mode="edge")
        gx = (p[:-2, :-2] + p[1:-1, :-2] + p[2:, :-2] - p[:-2, 2:] - p[1:-1, 2:] - p[2:, 2:]) / 3
        gy = (p[:-2, :-2] + p[:-2, 1:-1] + p[:-2, 2:] - p[2:, :-2] - p[2:, 1:-1] - p[2:, 2:]) / 3
        return np.hypot(gx, gy)

    c = 170.0 / 255.0**2
    ma, mb = mag(_halve_ref(luma(a))), mag(_halve_ref(luma(b)))
    return float(((2 * ma * mb + c) / (ma**2 + mb**2 + c)).std())


def test_gmsd_and_ms_ssim_match_numpy_references_and_order_degradations():
    from scipy import ndimage

    rng = np.random.default_rng(3)
    ref = np.clip(ndimage.gaussian_filter(rng.random((70, 90, 3)), (1.2, 1.2, 0)) * 2 - 0.5,
                  0, 1)
    soft = ndimage.gaussian_filter(ref, (1.0, 1.0, 0))
    softer = ndimage.gaussian_filter(ref, (2.5, 2.5, 0))
    for img in (soft, softer):
        assert metrics.gmsd(img, ref) == pytest.approx(_gmsd_ref(img, ref), rel=1e-9)
        assert metrics.ms_ssim(img, ref) == pytest.approx(_ms_ssim_ref(img, ref), rel=1e-9)
    assert metrics.gmsd(ref, ref) == 0.0 and metrics.ms_ssim(ref, ref) == pytest.approx(1.0)
    assert 0 < metrics.gmsd(soft, ref) < metrics.gmsd(softer, ref)
    assert 1 > metrics.ms_ssim(soft, ref) > metrics.ms_ssim(softer, ref)
    # a mask keeps the score to its pixels: damage outside it is not seen
    mask = np.zeros(ref.shape[:2], bool)
    mask[:, :40] = True
    hurt = ref.copy()
    hurt[:, 48:] = rng.random((70, 42, 3))
    assert metrics.gmsd(hurt, ref, mask) == 0.0
    assert metrics.ms_ssim(hurt, ref, mask) == pytest.approx(1.0, abs=0.02)
    assert metrics.ms_ssim(hurt, ref) < 0.9 and metrics.gmsd(hurt, ref) > 0.05
    assert math.isnan(metrics.ms_ssim(ref[:8, :8], ref[:8, :8]))  # too small for 5 scales
