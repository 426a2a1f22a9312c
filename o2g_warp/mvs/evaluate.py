"""MVS accuracy on a synthetic workspace (reads ``gt/``; never used by the stage itself).

Two figures, on roof and ground only (facades are barely seen from orbit):

- DSM height error: the fused cloud is rasterised (highest point per cell) on the GT DSM
  grid; "flat" cells are GT cells whose 3x3 neighbourhood spans less than ``flat_m``
  (roofs and ground away from building edges), not water. Reported: median absolute
  error over flat cells that hold a point, in metres and in GSD, and the filled fraction.
- Completeness: GT surface points with a near-vertical normal (|n_z| >= 0.9) inside the
  evaluation region; fraction within ``tau_m`` (3D) of the cloud.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
from scipy.ndimage import maximum_filter, minimum_filter
from scipy.spatial import cKDTree

from o2g_warp.errors import InputError
from o2g_warp.mvs.pictures import rasterize_dsm
from o2g_warp.pointcloud import PointCloud, read_points
from o2g_warp.workspace import Workspace


def evaluate_synthetic(ws: Workspace, cloud: PointCloud | None = None, gsd_m: float | None = None,
                       tau_m: float = 1.0, flat_m: float = 0.5) -> dict[str, Any]:
    """Height error and completeness of the MVS cloud against the synthetic ground truth.

    Args:
        ws: A workspace written by ``o2g synth`` (with ``gt/dsm.npz`` and ``gt/points.ply``).
        cloud: The cloud to judge (default: ``ws.mvs_points``).
        gsd_m: GSD for the error in GSD units (default: median of ``views.json``).
        tau_m: Completeness distance (metres).
        flat_m: Largest 3x3 height span of a "flat" GT DSM cell (metres).

    Returns:
        Metrics (metres unless named otherwise).
    """
    if not ws.gt_dsm.is_file() or not ws.gt_points.is_file():
        raise InputError(ws.gt_dir, "no synthetic ground truth (gt/dsm.npz, gt/points.ply)")
    pc = cloud if cloud is not None else read_points(ws.mvs_points)
    if gsd_m is None:
        views = json.loads(ws.views_json.read_text())["views"] if ws.views_json.is_file() else {}
        g = [v.get("gsd_m") for v in views.values() if v.get("split") != "test"]
        gsd_m = float(np.median([x for x in g if x])) if any(g) else float("nan")
    with np.load(ws.gt_dsm) as z:
        gt = z["dsm"].astype(np.float64)
        valid = z["valid"] & ~z["water"] if "water" in z else z["valid"]
        x0, y1 = (float(v) for v in z["origin"])
        cell = float(z["gsd"])
    rows, cols = gt.shape
    aoi = (x0, y1 - rows * cell, x0 + cols * cell, y1)
    ours, _ = rasterize_dsm(pc.xyz, aoi, cell)
    span = maximum_filter(gt, 3, mode="nearest") - minimum_filter(gt, 3, mode="nearest")
    flat = valid & (span < flat_m)
    have = flat & np.isfinite(ours)
    err = np.abs(ours[have] - gt[have])
    out: dict[str, Any] = {
        "gsd_m": gsd_m,
        "flat_cells": int(flat.sum()),
        "flat_filled": float(have.sum() / max(flat.sum(), 1)),
        "median_abs_height_err_m": float(np.median(err)) if err.size else float("nan"),
        "mean_abs_height_err_m": float(err.mean()) if err.size else float("nan"),
        "p90_abs_height_err_m": float(np.percentile(err, 90)) if err.size else float("nan"),
    }
    out["median_abs_height_err_gsd"] = out["median_abs_height_err_m"] / gsd_m
    gtp = read_points(ws.gt_points)
    keep = np.ones(len(gtp), bool)
    if gtp.normals is not None:
        keep &= np.abs(gtp.normals[:, 2]) >= 0.9
    xy = gtp.xyz[:, :2]
    keep &= ((xy[:, 0] >= aoi[0]) & (xy[:, 0] <= aoi[2]) & (xy[:, 1] >= aoi[1])
             & (xy[:, 1] <= aoi[3]))
    d, _ = cKDTree(pc.xyz).query(gtp.xyz[keep], k=1, workers=2)
    out["gt_roof_ground_points"] = int(keep.sum())
    out[f"completeness_{tau_m:g}m"] = float(np.mean(d <= tau_m)) if d.size else 0.0
    dp, _ = cKDTree(gtp.xyz).query(pc.xyz, k=1, workers=2)
    out[f"accuracy_{tau_m:g}m"] = float(np.mean(dp <= tau_m))
    out["points"] = len(pc)
    return out


def cloud_noise_m(xyz: np.ndarray, k: int = 16, sample: int = 20000, seed: int = 0) -> float:
    """Median RMS distance of points to the PCA plane of their k nearest neighbours (metres).

    On roofs and ground (planes) this measures the cloud's noise.
    """
    if len(xyz) <= k:
        return float("nan")
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(xyz), size=min(sample, len(xyz)), replace=False)
    _, idx = cKDTree(xyz).query(xyz[pick], k=k, workers=2)
    nb = xyz[idx] - xyz[idx].mean(axis=1, keepdims=True)
    ev = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", nb, nb) / k)
    return float(np.median(np.sqrt(np.maximum(ev[:, 0], 0.0))))


def heldout_reprojection(ws: Workspace, cloud: PointCloud | None = None) -> dict[str, Any]:
    """Judge a cloud with the held-out views (``views.json`` split "test").

    Each test camera sees the cloud splatted with a z-buffer (nearest point per pixel).
    Reported per view: ``coverage`` (fraction of pixels holding a point) and the Pearson
    correlation of grey values between splat and image over covered pixels (1 = the cloud
    sits where the test image says; misplaced points decorrelate), next to the same figure
    for the cloud flattened to its median height (what correct heights add). Plus
    ``noise_m``.

    Args:
        ws: Workspace with a COLMAP model, images and views.json.
        cloud: Cloud to judge (default ``ws.mvs_points``); needs colours.

    Returns:
        Metrics, with per-view details under ``views``.
    """
    from o2g_warp.colmap_io import read_model
    from o2g_warp.images import read_image
    from o2g_warp.views import load_views

    pc = cloud if cloud is not None else read_points(ws.mvs_points)
    if pc.rgb is None:
        raise InputError(ws.mvs_points, "cloud has no colours")
    meta = load_views(ws.views_json)
    cams, _, _ = read_model(ws.sparse_dir)
    tests = [c for c in cams if meta.get(c.name) is not None and meta[c.name].split == "test"]
    grey = pc.rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114]) / 255.0
    views: dict[str, dict[str, float]] = {}
    flat_xyz = pc.xyz.copy()
    flat_xyz[:, 2] = np.median(pc.xyz[:, 2])

    def splat_corr(cam: Any, g: np.ndarray, xyz: np.ndarray) -> tuple[float, float]:
        uv, z = cam.project(xyz)
        ok = ((z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0)
              & (uv[:, 1] < cam.height))
        flat = (uv[ok, 1].astype(np.int64) * cam.width + uv[ok, 0].astype(np.int64))
        order = np.argsort(-z[ok])  # far first, so the nearest point is written last
        splat = np.full(cam.width * cam.height, np.nan)
        splat[flat[order]] = grey[ok][order]
        cov = np.isfinite(splat)
        a, b = splat[cov], g.ravel()[cov]
        corr = float(np.corrcoef(a, b)[0, 1]) if cov.sum() > 10 else float("nan")
        return float(cov.mean()), corr

    for cam in tests:
        img = read_image(ws.images_dir / cam.name)
        g = img @ np.array([0.299, 0.587, 0.114], np.float32)
        cov, corr = splat_corr(cam, g, pc.xyz)
        _, corr_flat = splat_corr(cam, g, flat_xyz)
        views[cam.name] = {"coverage": cov, "grey_correlation": corr,
                           "grey_correlation_flattened": corr_flat}
    out: dict[str, Any] = {"points": len(pc), "noise_m": cloud_noise_m(pc.xyz), "views": views}
    if views:
        out["mean_coverage"] = float(np.mean([v["coverage"] for v in views.values()]))
        for key in ("grey_correlation", "grey_correlation_flattened"):
            out[f"mean_{key}"] = float(np.nanmean([v[key] for v in views.values()]))
    return out
