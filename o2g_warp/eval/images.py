"""Image metrics of the eval stage: PSNR, SSIM, GMSD and MS-SSIM of the held-out test views.

The renders of ``texture/test_views/{refined,base}`` are scored against ``gt/test/images``
over the pixels whose ground-truth surface lies inside the reconstruction area
(:func:`aoi_masks`), per view, as means and per test altitude.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp import logs, metrics
from o2g_warp.eval.config import EvalConfig
from o2g_warp.workspace import Workspace


def image_metrics(ws: Workspace, cfg: EvalConfig
                  ) -> tuple[dict[str, Any], dict[str, list[tuple[str, np.ndarray, np.ndarray]]]]:
    """PSNR / SSIM of test-view renders per variant (``refined``, ``base``)."""
    from o2g_warp.images import read_image

    out: dict[str, Any] = {}
    shown: dict[str, list[tuple[str, np.ndarray, np.ndarray]]] = {}
    gts = sorted(ws.gt_test_images_dir.glob("*.png")) if ws.gt_test_images_dir.is_dir() else []
    masks = aoi_masks(ws)
    for variant in ("refined", "base"):
        d = ws.texture_test_views_dir / variant
        if not d.is_dir():
            out[variant] = {"skipped": f"{d} not found (run o2g texture)"}
            continue
        per: dict[str, Any] = {}
        shown[variant] = []
        for g in logs.progress(gts, desc=f"eval: {variant} views", leave=False):
            p = d / g.name
            if not p.is_file():
                continue
            ref = read_image(g)
            img = read_image(p)
            matched, factor = match_size(ref, img.shape)
            if matched is None:
                per[g.name] = {"error": f"render size {img.shape[:2]} is not the GT size "
                                        f"{read_image(g).shape[:2]} divided by an integer"}
                continue
            ref = matched
            smap = metrics.ssim_map(img, ref)  # one map for the full-frame and AOI means
            row: dict[str, Any] = {"psnr_full": metrics.psnr(img, ref),
                                   "ssim_full": metrics.masked_mean(smap),
                                   "gt_downsample": factor}
            m = masks.get(Path(g.name).stem)
            if m is not None:
                m = m.reshape(img.shape[0], factor, img.shape[1], factor).mean(axis=(1, 3)) > 0.5
                row["aoi_fraction"] = float(m.mean())
                if m.mean() < cfg.min_aoi_fraction:
                    row["excluded"] = (f"only {100 * m.mean():.0f} % of the view shows the "
                                       "reconstruction area (< "
                                       f"{100 * cfg.min_aoi_fraction:.0f} %)")
                    per[g.name] = row
                    continue
                row["psnr"], row["ssim"] = metrics.psnr(img, ref, m), metrics.masked_mean(smap, m)
            else:
                row["psnr"], row["ssim"] = row["psnr_full"], row["ssim_full"]
            row["gmsd"], row["ms_ssim"] = metrics.gmsd(img, ref, m), metrics.ms_ssim(img, ref, m)
            per[g.name] = row
            if len(shown[variant]) < cfg.report_views:
                shown[variant].append((g.name, ref, img))
        ok = {k: m for k, m in per.items() if "psnr" in m}
        full = [{"psnr": m["psnr_full"], "ssim": m["ssim_full"]} for m in ok.values()]
        out[variant] = {"views": per, "n": len(ok), "n_missing": len(gts) - len(per),
                        "n_excluded": sum("excluded" in m for m in per.values()),
                        "n_failed": sum("error" in m for m in per.values()),
                        "masked_to_aoi": bool(masks), **means(ok.values()),
                        "full_frame": means(full), "by_altitude": by_altitude(ok)}
    return out, shown


def aoi_masks(ws: Workspace) -> dict[str, np.ndarray]:
    """Per test view, the pixels whose ground-truth surface lies inside the reconstruction
    area (``geo.json`` aoi), from the GT depth of the test views.

    Test views near the edge of the scene also see ground the satellites' reconstruction
    area does not include; scoring those pixels would measure the scene's extent, not the
    reconstruction. Sky and pixels outside the area are masked out. Empty when the
    workspace has no GT test depth (real scenes: full frames are scored).
    """
    from o2g_warp.cameras import load_cameras
    from o2g_warp.geo import GeoFrame

    if not (ws.gt_test_depth_dir.is_dir() and ws.gt_test_cameras.is_file()
            and ws.geo_json.is_file()):
        return {}
    x0, y0, x1, y1 = GeoFrame.load(ws.geo_json).aoi
    out: dict[str, np.ndarray] = {}
    for cam in load_cameras(ws.gt_test_cameras):
        p = ws.gt_test_depth_dir / f"{Path(cam.name).stem}.npy"
        if not p.is_file():
            continue
        depth = np.load(p).astype(np.float64)
        if depth.shape != (cam.height, cam.width):
            continue
        xs, ys = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
        finite = np.isfinite(depth) & (depth > 0)
        X = cam.unproject(np.stack([xs, ys], -1), np.where(finite, depth, 1.0))
        out[Path(cam.name).stem] = finite & (X[..., 0] >= x0) & (X[..., 0] <= x1) & (
            X[..., 1] >= y0) & (X[..., 1] <= y1)
    return out


def means(rows: Any) -> dict[str, float | None]:
    """Mean PSNR and SSIM of per-view rows (None without rows), and of GMSD and MS-SSIM
    where the rows have finite values.
    """
    rows = list(rows)
    out: dict[str, float | None] = {
        "mean_psnr": float(np.mean([m["psnr"] for m in rows])) if rows else None,
        "mean_ssim": float(np.mean([m["ssim"] for m in rows])) if rows else None}
    for key in ("gmsd", "ms_ssim"):  # perceptual proxies (no LPIPS weights here)
        vals = [m[key] for m in rows if key in m and math.isfinite(m[key])]
        if vals:
            out[f"mean_{key}"] = float(np.mean(vals))
    return out


def by_altitude(per: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Mean PSNR/SSIM per test altitude, read from view names like ``test_0200m_012.png``."""
    import re

    groups: dict[str, list[dict[str, Any]]] = {}
    for name, m in per.items():
        hit = re.search(r"_(\d+)m_", name)
        groups.setdefault(f"{int(hit.group(1))}m" if hit else "other", []).append(m)
    return {k: {"n": len(v), **means(v)} for k, v in sorted(groups.items())}


def match_size(ref: np.ndarray, shape: tuple[int, ...]) -> tuple[np.ndarray | None, int]:
    """Box-downsample the GT image ``ref`` by an integer factor to ``shape``.

    Renders may be made at a fraction of the GT resolution (``texture.test_view_scale``);
    the GT is then averaged over f x f blocks, the way a lower-resolution camera would see it.
    """
    if ref.shape == tuple(shape):
        return ref, 1
    h, w = shape[:2]
    if h == 0 or ref.shape[0] % h or ref.shape[1] % w or ref.shape[0] // h != ref.shape[1] // w:
        return None, 0
    f = ref.shape[0] // h
    return ref.reshape(h, f, w, f, -1).mean(axis=(1, 3)), f
