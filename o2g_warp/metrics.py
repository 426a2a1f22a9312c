"""Evaluation metrics: point-cloud Chamfer and F1, DSM errors with registration, PSNR, SSIM,
depth errors.

Conventions: point clouds are (N, 3) arrays in metres; ``pred`` is the reconstruction and
``gt`` the ground truth. Accuracy is the distance from each predicted point to its nearest
GT point, completeness the reverse; Chamfer is their mean. Images are (H, W, 3) float arrays
in [0, 1]; masks are (H, W) bool, true where a pixel counts.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from o2g_warp.errors import InputError


def _points(x: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(x, np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(None, f"{name} has shape {a.shape}, expected (N, 3)")
    if len(a) == 0:
        raise InputError(None, f"{name} is empty")
    if not np.all(np.isfinite(a)):
        raise InputError(None, f"{name} contains NaN or Inf")
    return a


def nearest_distances(src: np.ndarray, dst: np.ndarray, workers: int = 2) -> np.ndarray:
    """Distance from every point of ``src`` to its nearest neighbour in ``dst``.

    Args:
        src: (N, 3) points.
        dst: (M, 3) points.
        workers: Threads of the KD-tree query.

    Returns:
        (N,) float64 distances (metres).
    """
    from scipy.spatial import cKDTree

    d, _ = cKDTree(_points(dst, "dst")).query(_points(src, "src"), k=1, workers=workers)
    return np.asarray(d, np.float64)


def chamfer_from_distances(d_ab: np.ndarray, d_ba: np.ndarray) -> dict[str, float]:
    """Chamfer summary from nearest-neighbour distances both ways (see :func:`chamfer`)."""
    acc, comp = float(np.mean(d_ab)), float(np.mean(d_ba))
    return {"accuracy": acc, "completeness": comp, "chamfer": 0.5 * (acc + comp),
            "accuracy_median": float(np.median(d_ab)),
            "completeness_median": float(np.median(d_ba)), "n_a": len(d_ab), "n_b": len(d_ba)}


def chamfer(a: np.ndarray, b: np.ndarray, workers: int = 2) -> dict[str, float]:
    """Chamfer distance between a predicted cloud ``a`` and a reference cloud ``b``.

    Args:
        a: (N, 3) predicted points.
        b: (M, 3) reference points.
        workers: KD-tree threads.

    Returns:
        ``accuracy`` (mean a->b), ``completeness`` (mean b->a), ``chamfer`` (their mean),
        ``accuracy_median``, ``completeness_median`` (all in the input units), ``n_a``, ``n_b``.
    """
    return chamfer_from_distances(nearest_distances(a, b, workers),
                                  nearest_distances(b, a, workers))


def prf_from_distances(d_pred: np.ndarray, d_gt: np.ndarray, tau: float) -> dict[str, float]:
    """Precision / recall / F1 from distances pred->GT and GT->pred (see
    :func:`precision_recall_f1`).
    """
    if not tau > 0:
        raise ValueError(f"tau must be positive, got {tau}")
    p = float(np.mean(np.asarray(d_pred) < tau))
    r = float(np.mean(np.asarray(d_gt) < tau))
    f = 0.0 if p + r == 0 else 2 * p * r / (p + r)
    return {"precision": p, "recall": r, "f1": f, "tau": float(tau)}


def precision_recall_f1(pred: np.ndarray, gt: np.ndarray, tau: float, workers: int = 2
                        ) -> dict[str, float]:
    """Precision, recall and F-score at distance threshold ``tau``.

    Precision: fraction of predicted points within ``tau`` of the GT; recall: fraction of
    GT points within ``tau`` of the prediction; F1 their harmonic mean (0 when both are 0).

    Args:
        pred: (N, 3) predicted points.
        gt: (M, 3) GT points.
        tau: Threshold, same units as the points (> 0).
        workers: KD-tree threads.

    Returns:
        ``precision``, ``recall``, ``f1``, ``tau``.
    """
    if not tau > 0:
        raise ValueError(f"tau must be positive, got {tau}")
    return prf_from_distances(nearest_distances(pred, gt, workers),
                              nearest_distances(gt, pred, workers), tau)


def normalisation_scale(box: tuple[float, float, float, float]) -> float:
    """Metres per normalised unit for an evaluation box (xmin, ymin, xmax, ymax): the
    longest horizontal half side, so the box maps to [-1, 1] along its longest axis.
    A threshold of ``d_tau`` normalised units (``EvalConfig.d_tau``) is ``d_tau * scale``
    metres.
    """
    return 0.5 * max(box[2] - box[0], box[3] - box[1])


def dsm_errors(pred: np.ndarray, gt: np.ndarray, gsd: float = 1.0, max_shift_px: int = 3,
               valid: np.ndarray | None = None, water: np.ndarray | None = None,
               vertical: str = "median") -> dict[str, Any]:
    """DSM altitude errors after registration (horizontal shift search + vertical offset).

    For each integer shift (dy, dx) in ``[-max_shift_px, max_shift_px]^2`` the prediction is
    sampled at ``(r + dy, c + dx)``; the vertical offset is the median (or mean) of
    ``pred - gt`` over cells valid in both and not water; the shift with the lowest MAE
    after removing the offset wins (the usual satellite-DSM protocol).

    Args:
        pred: (H, W) predicted heights (metres); NaN = nodata.
        gt: (H, W) GT heights on the same grid; NaN = nodata.
        gsd: Cell size (metres), used to report the shift in metres.
        max_shift_px: Search radius (cells).
        valid: Optional (H, W) bool mask of GT cells to evaluate.
        water: Optional (H, W) bool mask of water cells (excluded).
        vertical: "median" or "mean" vertical offset.

    Returns:
        ``mae``, ``rmse``, ``median_abs``, ``nmad`` (metres), ``z_offset`` (metres, removed
        from pred), ``shift_px`` (dy, dx), ``shift_m`` (east, north), ``completeness``
        (share of evaluated GT cells with a prediction), ``within_1m`` (share of compared
        cells with |error| < 1 m), ``n`` (cells compared) and ``error`` ((H, W) float32
        signed error map of the best shift, NaN where not compared).
    """
    P = np.asarray(pred, np.float64)
    G = np.asarray(gt, np.float64)
    if P.shape != G.shape or P.ndim != 2:
        raise InputError(None, f"DSM shapes differ or are not 2-D: {P.shape} vs {G.shape}")
    if vertical not in ("median", "mean"):
        raise ValueError(f"vertical must be 'median' or 'mean', got {vertical!r}")
    H, W = G.shape
    base = np.isfinite(G)
    if valid is not None:
        base &= np.asarray(valid, bool)
    if water is not None:
        base &= ~np.asarray(water, bool)
    k = int(max_shift_px)
    Pp = np.pad(P, k, constant_values=np.nan)
    best: dict[str, Any] | None = None
    for dy in range(-k, k + 1):
        for dx in range(-k, k + 1):
            S = Pp[k + dy:k + dy + H, k + dx:k + dx + W]
            m = base & np.isfinite(S)
            if m.sum() == 0:
                continue
            diff = S[m] - G[m]
            off = float(np.median(diff) if vertical == "median" else diff.mean())
            mae = float(np.abs(diff - off).mean())
            if best is None or mae < best["mae"] - 1e-12:
                best = {"mae": mae, "dy": dy, "dx": dx, "off": off, "S": S, "m": m}
    n_eval = int(base.sum())
    if best is None:
        return {"mae": math.nan, "rmse": math.nan, "median_abs": math.nan, "nmad": math.nan,
                "z_offset": math.nan, "shift_px": [0, 0], "shift_m": [0.0, 0.0],
                "completeness": 0.0, "within_1m": 0.0, "n": 0,
                "error": np.full(G.shape, np.nan, np.float32)}
    m = best["m"]
    e = best["S"][m] - G[m] - best["off"]
    err = np.full(G.shape, np.nan, np.float32)
    err[m] = e
    med = float(np.median(e))
    return {"mae": float(np.abs(e).mean()), "rmse": float(np.sqrt(np.mean(e**2))),
            "median_abs": float(np.median(np.abs(e))),
            "nmad": float(1.4826 * np.median(np.abs(e - med))),
            "z_offset": best["off"], "shift_px": [best["dy"], best["dx"]],
            "shift_m": [best["dx"] * gsd, -best["dy"] * gsd],
            "completeness": float(m.sum() / max(n_eval, 1)),
            "within_1m": float(np.mean(np.abs(e) < 1.0)), "n": int(m.sum()), "error": err}


def _images(img: np.ndarray, ref: np.ndarray, mask: np.ndarray | None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a = np.asarray(img, np.float64)
    b = np.asarray(ref, np.float64)
    if a.shape != b.shape or a.ndim not in (2, 3):
        raise InputError(None, f"image shapes differ: {a.shape} vs {b.shape}")
    if a.ndim == 2:
        a, b = a[..., None], b[..., None]
    m = np.ones(a.shape[:2], bool) if mask is None else np.asarray(mask, bool)
    if m.shape != a.shape[:2]:
        raise InputError(None, f"mask shape {m.shape} does not match image {a.shape[:2]}")
    return a, b, m


def psnr(img: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None,
         data_range: float = 1.0) -> float:
    """Peak signal-to-noise ratio (dB) over the masked pixels.

    Args:
        img: (H, W, C) or (H, W) image.
        ref: Reference of the same shape.
        mask: Optional (H, W) bool.
        data_range: Peak value (1 for [0, 1] images).

    Returns:
        PSNR in dB (``inf`` for identical images, NaN for an empty mask).
    """
    a, b, m = _images(img, ref, mask)
    if not m.any():
        return math.nan
    mse = float(np.mean((a[m] - b[m]) ** 2))
    return math.inf if mse == 0 else 10.0 * math.log10(data_range**2 / mse)


def ssim_map(img: np.ndarray, ref: np.ndarray, window: int = 11) -> np.ndarray:
    """Per-pixel structural similarity (Gaussian window, kornia), averaged over channels.

    Args:
        img: (H, W, C) or (H, W) image in [0, 1].
        ref: Reference of the same shape.
        window: Gaussian window size (odd).

    Returns:
        (H, W) float32 SSIM map (1 where the images agree).
    """
    import kornia
    import torch

    a, b, _ = _images(img, ref, None)
    ta = torch.from_numpy(a.transpose(2, 0, 1)[None].astype(np.float32))
    tb = torch.from_numpy(b.transpose(2, 0, 1)[None].astype(np.float32))
    with torch.no_grad():
        smap = kornia.metrics.ssim(ta, tb, window, max_val=1.0, padding="same")
    return smap[0].mean(0).numpy()


def masked_mean(values: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean of an (H, W) map over the true pixels of ``mask`` (all when None; NaN if none)."""
    if mask is None:
        return float(values.mean())
    m = np.asarray(mask, bool)
    if m.shape != values.shape:
        raise InputError(None, f"mask shape {m.shape} does not match the map {values.shape}")
    return float(values[m].mean()) if m.any() else math.nan


def ssim(img: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None,
         window: int = 11) -> float:
    """Structural similarity (Gaussian window, kornia), averaged over the masked pixels.

    Args:
        img: (H, W, C) or (H, W) image in [0, 1].
        ref: Reference of the same shape.
        mask: Optional (H, W) bool; the SSIM map is averaged where true.
        window: Gaussian window size (odd).

    Returns:
        Mean SSIM (1 for identical images, NaN for an empty mask).
    """
    _, _, m = _images(img, ref, mask)
    if not m.any():
        return math.nan
    return masked_mean(ssim_map(img, ref, window), m)


def _luma(a: np.ndarray) -> np.ndarray:
    """(H, W) luma (ITU-R BT.601 weights) of an (H, W, C) image in [0, 1]."""
    if a.shape[2] == 1:
        return a[..., 0]
    return 0.299 * a[..., 0] + 0.587 * a[..., 1] + 0.114 * a[..., 2]  # type: ignore[no-any-return]


def _halve(x: np.ndarray) -> np.ndarray:
    """2 x 2 mean pooling of the leading two axes (an odd last row or column is dropped)."""
    h, w = (x.shape[0] // 2) * 2, (x.shape[1] // 2) * 2
    x = x[:h, :w]
    return 0.25 * (x[0::2, 0::2] + x[1::2, 0::2] + x[0::2, 1::2] + x[1::2, 1::2])  # type: ignore[no-any-return]


def gmsd(img: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None,
         c: float = 170.0 / 255.0**2) -> float:
    """Gradient magnitude similarity deviation (Xue et al., 2014); 0 = identical, lower is better.

    Luma of both images, 2 x 2 mean pooling, Prewitt gradient magnitudes ``m_i``, ``m_r``,
    the similarity ``(2 m_i m_r + c) / (m_i^2 + m_r^2 + c)`` per pixel and its standard
    deviation over the pixels (those whose pooled mask is more than half true).

    Args:
        img: (H, W, C) or (H, W) image in [0, 1].
        ref: Reference of the same shape.
        mask: Optional (H, W) bool.
        c: Stability constant (the paper's 170 for 8-bit images, scaled to [0, 1]).

    Returns:
        GMSD (NaN for an empty mask or an image smaller than 4 x 4).
    """
    from scipy import ndimage

    a, b, m = _images(img, ref, mask)
    if min(a.shape[:2]) < 4:
        return math.nan
    ya, yb = _halve(_luma(a)), _halve(_luma(b))
    mh = _halve(m.astype(np.float64)) > 0.5
    px = np.array([[1.0, 0.0, -1.0]] * 3) / 3.0

    def mag(y: np.ndarray) -> np.ndarray:
        gx = ndimage.correlate(y, px, mode="nearest")
        gy = ndimage.correlate(y, px.T, mode="nearest")
        return np.sqrt(gx**2 + gy**2)  # type: ignore[no-any-return]

    ma, mb = mag(ya), mag(yb)
    gms = (2.0 * ma * mb + c) / (ma**2 + mb**2 + c)
    return float(gms[mh].std()) if mh.any() else math.nan


MS_SSIM_WEIGHTS = (0.0448, 0.2856, 0.3001, 0.2363, 0.1333)
"""Scale weights of MS-SSIM (Wang, Simoncelli and Bovik, 2003), finest first."""


def ms_ssim(img: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None,
            weights: tuple[float, ...] = MS_SSIM_WEIGHTS, sigma: float = 1.5) -> float:
    """Multi-scale SSIM (Wang et al., 2003); 1 = identical.

    Per channel and scale j (the images 2 x 2 mean pooled j times): the contrast-structure
    term ``cs_j = (2 s_ab + C2) / (s_a^2 + s_b^2 + C2)`` averaged over the pixels, and at the
    coarsest scale the luminance ``l = (2 mu_a mu_b + C1) / (mu_a^2 + mu_b^2 + C1)`` too, with
    Gaussian local statistics (``sigma`` pixels, 11 taps), C1 = 0.01^2 and C2 = 0.03^2;
    ``MS-SSIM = l^w_M prod_j cs_j^w_j`` (negative terms clipped to 0), averaged over the
    channels. With a mask, each scale averages over the pixels whose pooled mask is more
    than half true.

    Args:
        img: (H, W, C) or (H, W) image in [0, 1].
        ref: Reference of the same shape.
        mask: Optional (H, W) bool.
        weights: Scale weights, finest first.
        sigma: Gaussian window width (pixels).

    Returns:
        MS-SSIM (NaN for an empty mask or an image too small for its scales).
    """
    from scipy import ndimage

    a, b, m = _images(img, ref, mask)
    if min(a.shape[:2]) < 2 ** (len(weights) - 1):
        return math.nan
    c1, c2 = 0.01**2, 0.03**2
    mf = m.astype(np.float64)

    def blur(x: np.ndarray) -> np.ndarray:
        return ndimage.gaussian_filter(x, sigma, truncate=5.0 / sigma, mode="reflect")  # type: ignore[no-any-return]

    out = []
    for ch in range(a.shape[2]):
        x, y, mm = a[..., ch], b[..., ch], mf
        value = 1.0
        for j, w in enumerate(weights):
            sel = mm > 0.5
            if not sel.any():
                return math.nan
            mx, my = blur(x), blur(y)
            vx = blur(x * x) - mx**2
            vy = blur(y * y) - my**2
            cov = blur(x * y) - mx * my
            cs = float(((2.0 * cov + c2) / (vx + vy + c2))[sel].mean())
            value *= max(cs, 0.0) ** w
            if j == len(weights) - 1:
                lum = float(((2.0 * mx * my + c1) / (mx**2 + my**2 + c1))[sel].mean())
                value *= max(lum, 0.0) ** w
            else:
                x, y, mm = _halve(x), _halve(y), _halve(mm)
        out.append(value)
    return float(np.mean(out))


def depth_errors(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None
                 ) -> dict[str, float]:
    """Depth map errors over pixels finite in both (and in ``mask``).

    Args:
        pred: (H, W) predicted depth (metres); NaN, inf or <= 0 = no prediction.
        gt: (H, W) GT depth (metres); inf = sky.
        mask: Optional (H, W) bool.

    Returns:
        ``mae``, ``rmse``, ``median_abs`` (metres), ``abs_rel``, ``within_1m``,
        ``completeness`` (share of finite GT pixels with a prediction) and ``n``.
    """
    p = np.asarray(pred, np.float64)
    g = np.asarray(gt, np.float64)
    if p.shape != g.shape:
        raise InputError(None, f"depth shapes differ: {p.shape} vs {g.shape}")
    gv = np.isfinite(g) & (g > 0)
    if mask is not None:
        gv &= np.asarray(mask, bool)
    m = gv & np.isfinite(p) & (p > 0)
    if not m.any():
        return {"mae": math.nan, "rmse": math.nan, "median_abs": math.nan,
                "abs_rel": math.nan, "within_1m": 0.0, "completeness": 0.0, "n": 0}
    e = p[m] - g[m]
    return {"mae": float(np.abs(e).mean()), "rmse": float(np.sqrt(np.mean(e**2))),
            "median_abs": float(np.median(np.abs(e))),
            "abs_rel": float(np.mean(np.abs(e) / g[m])),
            "within_1m": float(np.mean(np.abs(e) < 1.0)),
            "completeness": float(m.sum() / max(gv.sum(), 1)), "n": int(m.sum())}


def ground_height(gt: np.ndarray, is_ground: np.ndarray) -> np.ndarray:
    """Bare-ground height under every DSM cell: the nearest ground cell's height.

    Args:
        gt: (H, W) GT DSM (metres).
        is_ground: (H, W) bool, cells whose first hit from above is ground (roads, grass,
            plazas, water).

    Returns:
        (H, W) float64 metres.

    Raises:
        InputError: No finite ground cell.
    """
    from scipy import ndimage

    ok = np.asarray(is_ground, bool) & np.isfinite(gt)
    if not ok.any():
        raise InputError(None, "the GT DSM has no ground cell")
    _, (ii, jj) = ndimage.distance_transform_edt(~ok, return_indices=True)
    return np.asarray(gt, np.float64)[ii, jj]


def dsm_class_errors(err: np.ndarray, classes: dict[str, np.ndarray]) -> dict[str, Any]:
    """DSM error split by surface class.

    Args:
        err: (H, W) signed registered error (metres), NaN where not compared (the ``error``
            of :func:`dsm_errors`).
        classes: Name -> (H, W) bool mask; the masks should not overlap for the shares to
            add up to one.

    Returns:
        Per class ``n`` (cells compared), ``mae``, ``rmse``, ``within_1m`` and
        ``share_abs`` (its part of the summed absolute error of all compared cells).
    """
    e = np.asarray(err, np.float64)
    ok = np.isfinite(e)
    total = float(np.abs(e[ok]).sum()) or 1.0
    out: dict[str, Any] = {}
    for name, mask in classes.items():
        m = ok & np.asarray(mask, bool)
        v = e[m]
        out[name] = {"n": int(m.sum()),
                     "mae": float(np.abs(v).mean()) if v.size else None,
                     "rmse": float(np.sqrt(np.mean(v**2))) if v.size else None,
                     "within_1m": float(np.mean(np.abs(v) < 1.0)) if v.size else None,
                     "share_abs": float(np.abs(v).sum() / total)}
    return out


def footprint_ious(pred: np.ndarray, gt: np.ndarray, obj: np.ndarray, ground: np.ndarray,
                   buildings: list[int], others: np.ndarray, gsd: float,
                   halo_m: float = 5.0, rel_height: float = 0.5,
                   min_height_m: float = 1.0) -> dict[int, dict[str, float]]:
    """Footprint IoU of each GT building with the reconstruction.

    A building's footprint F is the set of GT DSM cells whose first hit is that building
    and that rise more than ``t = max(rel_height * h, min_height_m)`` above the ground,
    with h the median of ``gt - ground`` over the building's cells. The reconstruction's
    footprint of it is the set of cells within ``halo_m`` of the building, not covered by
    another elevated GT object (``others``: other buildings, rooftop units, trees, bridges),
    where the registered reconstruction rises more than t above the ground.
    Neighbouring buildings merged into one blob, filled courtyards and walls pushed
    outwards lower the IoU; a missing building scores 0.

    Args:
        pred: (H, W) registered reconstructed DSM (metres), NaN = no data.
        gt: (H, W) GT DSM.
        obj: (H, W) int GT object id per cell (-1 = nothing).
        ground: (H, W) bare-ground height (:func:`ground_height`).
        buildings: Object ids of the buildings to score.
        others: (H, W) bool, cells of elevated GT objects (buildings, rooftop units, trees,
            bridges).
        gsd: Cell size (metres).
        halo_m: How far around the footprint reconstructed cells are attributed to it.
        rel_height: Share of the building's height a cell must reach to count.
        min_height_m: Lowest threshold (metres).

    Returns:
        Building id -> ``iou``, ``height_m``, ``area_m2``.
    """
    from scipy import ndimage

    P = np.asarray(pred, np.float64)
    G = np.asarray(gt, np.float64)
    above = np.where(np.isfinite(P), P - ground, -np.inf)
    r = max(1, round(halo_m / gsd))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    disk = xx**2 + yy**2 <= r * r
    labels = np.asarray(obj)
    out: dict[int, dict[str, float]] = {}
    boxes = ndimage.find_objects(np.where(np.isin(labels, buildings), labels + 1, 0))
    for b in buildings:
        sl = boxes[b] if b < len(boxes) else None
        if sl is None:
            continue
        rs = slice(max(sl[0].start - r, 0), min(sl[0].stop + r, G.shape[0]))
        cs = slice(max(sl[1].start - r, 0), min(sl[1].stop + r, G.shape[1]))
        F = labels[rs, cs] == b
        gz = G[rs, cs] - ground[rs, cs]
        h = float(np.median(gz[F]))
        thr = max(rel_height * h, min_height_m)
        halo = ndimage.binary_dilation(F, structure=disk) & ~(others[rs, cs] & ~F)
        rec = halo & (above[rs, cs] > thr)
        F = F & (gz > thr)  # a low wing of the building is not asked to rise above thr
        union = int((F | rec).sum())
        out[int(b)] = {"iou": float((F & rec).sum() / union) if union else 0.0,
                       "height_m": h, "area_m2": float(F.sum() * gsd * gsd)}
    return out
