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
