"""MVS accuracy on a synthetic workspace (reads ``gt/``; never used by the stage itself).

Two figures, on roof and ground only (facades are barely seen from orbit):

- DSM height error: the fused cloud is rasterised (highest point per cell) on the GT DSM
  grid; "flat" cells are GT cells whose 3x3 neighbourhood spans less than ``flat_m``
  (roofs and ground away from building edges), not water. Reported: median absolute
  error over flat cells that hold a point, in metres and in GSD, and the filled fraction.
- Completeness: GT surface points with a near-vertical normal (|n_z| >= 0.9) inside the
  evaluation region; fraction within ``tau_m`` (3D) of the cloud. Reported over all of them
  and, as in the DTU benchmark's observation mask, over the *observed* ones: points that
  at least two training views with a triangulation angle of ``min_angle_deg`` or more see
  (the GT depth of the pixel a point projects to is within ``vis_tol_m`` of the point's
  depth). Ground under trees and bridges, undersides and ground seen from a single
  satellite position cannot be triangulated by any stereo method; the share of observed
  points is reported with it, the classes of the others (facing down, seen by no view,
  seen from one position only) and the all-points completeness a cloud complete on every
  observed point would reach (``completeness_1m_ceiling``).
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


def view_visibility(ws: Workspace, xyz: np.ndarray, vis_tol_m: float = 0.5
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Which training views see each point, and the unit rays from the points to them.

    A view sees a point when the point projects inside the image and the GT depth
    (``gt/depth/<stem>.npy``, camera z of the first hit) of that pixel is within
    ``vis_tol_m`` of the point's own depth.

    Args:
        ws: Workspace with a COLMAP model, ``views.json`` and GT depth maps.
        xyz: (N, 3) world points (metres).
        vis_tol_m: Depth tolerance of the visibility test (metres).

    Returns:
        seen: (V, N) bool, one row per training view.
        rays: (V, N, 3) float64 unit vectors from the points to the view's centre.

    Raises:
        InputError: A training view has no GT depth map, or one of another size.
    """
    from o2g_warp.colmap_io import read_model
    from o2g_warp.views import load_views

    meta = load_views(ws.views_json) if ws.views_json.is_file() else {}
    cams, _, _ = read_model(ws.sparse_dir)
    cams = [c for c in cams if meta.get(c.name) is None or meta[c.name].split != "test"]
    seen = np.zeros((len(cams), len(xyz)), bool)
    rays = np.zeros((len(cams), len(xyz), 3))
    for k, cam in enumerate(cams):
        path = ws.gt_depth_dir / f"{cam.name.rsplit('.', 1)[0]}.npy"
        if not path.is_file():
            raise InputError(path, f"no GT depth map for training view {cam.name}")
        gd = np.load(path)
        if gd.shape != (cam.height, cam.width):
            raise InputError(path, f"GT depth is {gd.shape[1]}x{gd.shape[0]}, the camera "
                                   f"{cam.width}x{cam.height}")
        uv, d = cam.project(xyz)
        inside = ((d > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0)
                  & (uv[:, 1] < cam.height))
        u = np.where(inside, uv[:, 0], 0).astype(np.int64)
        v = np.where(inside, uv[:, 1], 0).astype(np.int64)
        seen[k] = inside & (np.abs(gd[v, u] - d) <= vis_tol_m)
        ray = cam.center[None, :] - xyz
        rays[k] = ray / np.linalg.norm(ray, axis=1, keepdims=True)
    return seen, rays


def observed_mask(ws: Workspace, xyz: np.ndarray, min_angle_deg: float = 2.0,
                  vis_tol_m: float = 0.5) -> np.ndarray:
    """Which points two training views with a usable stereo angle see (synthetic workspaces).

    Visibility as in :func:`view_visibility`. Views of the same position (another
    heading) have no baseline, so the angle condition is what makes a point triangulable.

    Args:
        ws: Workspace with a COLMAP model, ``views.json`` and GT depth maps.
        xyz: (N, 3) world points (metres).
        min_angle_deg: Smallest angle between the two viewing rays at the point (degrees).
        vis_tol_m: Depth tolerance of the visibility test (metres).

    Returns:
        (N,) bool.

    Raises:
        InputError: A training view has no GT depth map, or one of another size.
    """
    return _triangulable(*view_visibility(ws, xyz, vis_tol_m), min_angle_deg)


def _triangulable(seen: np.ndarray, rays: np.ndarray, min_angle_deg: float) -> np.ndarray:
    """(N,) bool: two views of ``seen`` (V, N) whose ``rays`` (V, N, 3) meet at the point at
    ``min_angle_deg`` or more see it.
    """
    cos_max = np.cos(np.radians(min_angle_deg))
    out = np.zeros(seen.shape[1], bool)
    for i in range(len(seen)):
        for j in range(i + 1, len(seen)):
            pair = seen[i] & seen[j]
            out |= pair & (np.einsum("ij,ij->i", rays[i], rays[j]) <= cos_max)
    return out


def evaluate_synthetic(ws: Workspace, cloud: PointCloud | None = None, gsd_m: float | None = None,
                       tau_m: float = 1.0, flat_m: float = 0.5,
                       min_angle_deg: float = 2.0) -> dict[str, Any]:
    """Height error and completeness of the MVS cloud against the synthetic ground truth.

    Args:
        ws: A workspace written by ``o2g synth`` (with ``gt/dsm.npz`` and ``gt/points.ply``).
        cloud: The cloud to judge (default: ``ws.mvs_points``).
        gsd_m: GSD for the error in GSD units (default: median of ``views.json``).
        tau_m: Completeness distance (metres).
        flat_m: Largest 3x3 height span of a "flat" GT DSM cell (metres).
        min_angle_deg: Observed points: smallest triangulation angle (degrees); needs
            ``gt/depth/`` (without it the observed figures are left out).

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
    if ws.gt_depth_dir.is_dir() and d.size:
        seen, rays = view_visibility(ws, gtp.xyz[keep])
        obs = _triangulable(seen, rays, min_angle_deg)
        out["observed_share"] = float(obs.mean())
        out[f"completeness_observed_{tau_m:g}m"] = (float(np.mean(d[obs] <= tau_m))
                                                    if obs.any() else 0.0)
        down = (gtp.normals[keep, 2] < 0) if gtp.normals is not None else np.zeros_like(obs)
        none = ~down & ~seen.any(axis=0)
        classes = {"observed": obs, "facing_down": down & ~obs, "seen_by_no_view": none,
                   "not_triangulable": ~down & ~none & ~obs}
        out["visibility"] = {k: {"share": float(m.mean()),
                                 f"completeness_{tau_m:g}m": (float(np.mean(d[m] <= tau_m))
                                                              if m.any() else float("nan"))}
                             for k, m in classes.items()}
        # All-points completeness of a cloud complete on every observed point, the rest
        # as found by this cloud.
        out[f"completeness_{tau_m:g}m_ceiling"] = float(np.mean(obs | (d <= tau_m)))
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
