"""Geometry metrics of the eval stage: mesh samples against the GT points, and the DSM.

Points: samples drawn uniformly by area on the mesh inside the evaluation box (from
``gt/scene.json``; without the closed solid's bottom cap, ``synth.groundtruth.closing_cap``,
and z within 10 m of the box's range) against ``gt/points.ply``: Chamfer (metres and
normalised units), precision / recall / F1 at ``EvalConfig.d_tau`` normalised units and at
metric thresholds. Normalisation: the evaluation box mapped to [-1, 1] by its longest
horizontal half side (``scale_m`` metres per unit), so the F1 threshold is
``d_tau * scale_m`` metres. :func:`point_metrics` is this protocol for any mesh (the
ablation table of ``o2g geometry --baselines`` uses it too).
DSM: the mesh rasterised top-down (ray cast) on the GT DSM grid, registered by a horizontal
shift search and a median vertical offset, water masked; with the GT's material and object
rasters, the errors per surface class and the building footprints (:func:`dsm_breakdown`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp import metrics
from o2g_warp.errors import InputError
from o2g_warp.eval.config import EvalConfig
from o2g_warp.workspace import Workspace


def load_meta(ws: Workspace) -> dict[str, Any]:
    """``gt/scene.json`` of a synthetic workspace.

    Raises:
        InputError: Missing (no ground truth) or not JSON.
    """
    if not ws.gt_meta.is_file():
        raise InputError(ws.gt_meta, "no ground truth in this workspace (run o2g synth)")
    try:
        return json.loads(ws.gt_meta.read_text(encoding="utf-8"))  # type: ignore[no-any-return]
    except json.JSONDecodeError as e:
        raise InputError(ws.gt_meta, f"not valid JSON ({e})") from e


def load_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A triangle mesh file: ``(vertices (V, 3) float64, faces (F, 3) int64)``.

    Raises:
        InputError: Unreadable, without faces, or with NaN or Inf vertices.
    """
    import trimesh

    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as e:
        raise InputError(path, f"cannot read mesh ({e})") from e
    v = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), np.float64)
    f = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), np.int64)
    if len(f) == 0:
        raise InputError(path, "mesh has no faces")
    if not np.all(np.isfinite(v)):
        raise InputError(path, "mesh has NaN or Inf vertices")
    return v, f


def _cap(x: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    return x if len(x) <= n else x[rng.choice(len(x), n, replace=False)]


def point_metrics(ws: Workspace, vertices: np.ndarray, faces: np.ndarray, cfg: EvalConfig,
                  meta: dict[str, Any], source: str | os.PathLike[str] | None = None,
                  ) -> tuple[dict[str, Any], dict[str, Any]]:
    """Chamfer and F1 of a mesh against ``ws.gt_points`` (the protocol of the module doc).

    Args:
        ws: A synthetic workspace (``gt/points.ply``).
        vertices: (V, 3) world mesh vertices, metres.
        faces: (F, 3) faces.
        cfg: Sampling density and cap, seed, thresholds, normalisation, KD-tree threads.
        meta: ``gt/scene.json`` (:func:`load_meta`).
        source: The mesh file (for messages).

    Returns:
        The metrics (``normalisation``, point counts, ``chamfer_m`` / ``accuracy_m`` /
        ``completeness_m`` with medians and normalised values, ``f1_d_tau`` with
        ``d_tau`` and ``tau_m``, ``f1_metric`` per ``cfg.taus_m``) and the arrays behind
        them: ``pred`` (P, 3) and ``gt`` (G, 3) points, ``gt_index`` (G,) rows of
        ``gt/points.ply``, ``n_gt_all``, distances ``d_pred`` (P,) and ``d_gt`` (G,)
        (metres) and ``tau_m``.

    Raises:
        InputError: No face or no sampled point inside the evaluation box.
    """
    from o2g_warp.pointcloud import read_points
    from o2g_warp.synth.groundtruth import (
        closing_cap,
        face_normals_areas,
        faces_in_box,
        sample_surface,
    )

    reg = meta["eval_region"]
    box = (reg["xmin"], reg["ymin"], reg["xmax"], reg["ymax"])
    scale = cfg.scale_m or float(meta.get("normalisation", {}).get(
        "scale_m", metrics.normalisation_scale(box)))
    v, f = vertices, faces
    rng = np.random.default_rng(cfg.seed)
    sub = faces_in_box(v, f, box)
    sub = sub[~closing_cap(v, f[sub])]
    if len(sub) == 0:
        raise InputError(source, f"mesh has no faces inside the evaluation box {box}")
    _, area = face_normals_areas(v, f[sub])
    n = min(round(float(cfg.points_per_m2 * area.sum())), 4 * cfg.max_points)
    pts, _ = sample_surface(v, f, max(n, 1), rng, sub)
    inside = ((pts[:, 0] >= box[0]) & (pts[:, 0] <= box[2]) & (pts[:, 1] >= box[1])
              & (pts[:, 1] <= box[3]) & (pts[:, 2] >= reg["zmin"] - 10.0)
              & (pts[:, 2] <= reg["zmax"] + 10.0))
    pred = _cap(pts[inside], cfg.max_points, rng)
    gt_all = read_points(ws.gt_points).xyz
    keep = (np.sort(rng.choice(len(gt_all), cfg.max_points, replace=False))
            if len(gt_all) > cfg.max_points else np.arange(len(gt_all)))
    gt = gt_all[keep]
    if len(pred) == 0:
        raise InputError(source, "no sampled mesh point lies in the evaluation box")
    d_pred = metrics.nearest_distances(pred, gt, cfg.threads)
    d_gt = metrics.nearest_distances(gt, pred, cfg.threads)
    ch = metrics.chamfer_from_distances(d_pred, d_gt)
    tau_m = cfg.d_tau * scale
    out: dict[str, Any] = {
        "normalisation": {"scale_m": scale,
                          "definition": "evaluation box longest half side" if not cfg.scale_m
                          else "set by eval.scale_m"},
        "n_pred_points": len(pred), "n_gt_points": len(gt),
        "chamfer_m": ch["chamfer"], "accuracy_m": ch["accuracy"],
        "completeness_m": ch["completeness"], "accuracy_median_m": ch["accuracy_median"],
        "completeness_median_m": ch["completeness_median"],
        "chamfer_norm": ch["chamfer"] / scale, "accuracy_norm": ch["accuracy"] / scale,
        "completeness_norm": ch["completeness"] / scale,
        "f1_d_tau": {**metrics.prf_from_distances(d_pred, d_gt, tau_m),
                     "d_tau": cfg.d_tau, "tau_m": tau_m},
        "f1_metric": {f"{t:g}m": metrics.prf_from_distances(d_pred, d_gt, t)
                      for t in cfg.taus_m},
    }
    return out, {"pred": pred, "gt": gt, "gt_index": keep, "n_gt_all": len(gt_all),
                 "d_pred": d_pred, "d_gt": d_gt, "tau_m": tau_m}


def geometry_metrics(ws: Workspace, cfg: EvalConfig, meta: dict[str, Any]
                     ) -> tuple[dict[str, Any], dict[str, Any]]:
    """Point-cloud (:func:`point_metrics`) and DSM metrics of ``ws.geometry_mesh``.

    Args:
        ws: A synthetic workspace whose geometry stage has run.
        cfg: Settings.
        meta: ``gt/scene.json``.

    Returns:
        The metrics dict (with ``recall_by_class``, ``dsm`` and ``dsm_breakdown`` where the
        GT allows) and arrays for the figures: ``dsm_gt``, ``dsm_pred``, ``dsm_err`` (H, W)
        metres, the mesh's ``caster``, and ``pred``, ``gt``, ``d_pred``, ``d_gt``, ``tau_m``
        of :func:`point_metrics`.
    """
    from o2g_warp.synth.render import RayCaster

    reg = meta["eval_region"]
    v, f = load_mesh(ws.geometry_mesh)
    out, pts = point_metrics(ws, v, f, cfg, meta, ws.geometry_mesh)
    d_gt, keep, tau_m = pts["d_gt"], pts["gt_index"], pts["tau_m"]
    if ws.gt_point_labels.is_file():
        with np.load(ws.gt_point_labels) as lab:
            obj, mat = lab["object"], lab["material"]
        if len(obj) == pts["n_gt_all"]:
            out["recall_by_class"] = _class_recall(d_gt, obj[keep], mat[keep], meta, tau_m)
    d = np.load(ws.gt_dsm)
    gsd = float(d["gsd"])
    x0, y0 = (float(x) for x in d["origin"])
    rc = RayCaster(v, f)
    z_top = float(max(v[:, 2].max(), reg["zmax"])) + 100.0
    pred_dsm, _ = rc.dsm(x0, y0, gsd, d["dsm"].shape, z_top=z_top)
    de = metrics.dsm_errors(pred_dsm, d["dsm"], gsd,
                            max_shift_px=round(cfg.dsm_max_shift_m / gsd), valid=d["valid"],
                            water=d["water"])
    err = de.pop("error")
    out["dsm"] = de
    if "material" in d.files and "object" in d.files and meta.get("object_kinds"):
        out["dsm_breakdown"] = dsm_breakdown(ws, meta, d, err)
    return out, {"dsm_gt": d["dsm"], "dsm_pred": pred_dsm, "dsm_err": err, "caster": rc,
                 "pred": pts["pred"], "gt": pts["gt"], "d_pred": pts["d_pred"], "d_gt": d_gt,
                 "tau_m": tau_m}


_CLASSES = {
    "ground": ("grass", "road", "asphalt", "sidewalk", "plaza", "water"),
    "facade": ("facade",),
    "roof": ("roof_flat", "roof_tiles", "parapet", "metal"),
    "vegetation": ("tree", "trunk"),
}


def dsm_breakdown(ws: Workspace, meta: dict[str, Any], gt: Any, err: np.ndarray,
                  band_m: float = 2.0, iou_ok: float = 0.7) -> dict[str, Any]:
    """DSM errors per surface class and building footprints (synthetic workspaces).

    Classes (disjoint): ``edge_band`` (cells within ``band_m`` of a building footprint's
    outline, either side), and away from it ``roof``, ``ground``, ``trees`` and ``other``
    by the GT material of the first hit from above. Buildings are scored by
    :func:`metrics.footprint_ious`; those whose roof cells are at least half seen by two
    training views at a usable stereo angle (``mvs.evaluate.observed_mask``) are the
    eligible ones, and ``found`` counts those with an IoU of ``iou_ok`` or more.

    Args:
        ws: The workspace (GT depth maps for the roof visibility).
        meta: ``gt/scene.json``.
        gt: The GT DSM arrays (``dsm``, ``material``, ``object``, ``origin``, ``gsd``).
        err: (H, W) registered signed error of the reconstructed DSM (metres).
        band_m: Width of the edge band on each side of a footprint outline (metres).
        iou_ok: Footprint IoU a building needs to count as found.

    Returns:
        ``classes`` (see :func:`metrics.dsm_class_errors`) and ``buildings``.
    """
    from scipy import ndimage

    from o2g_warp.mvs.evaluate import observed_mask

    names = meta.get("materials", {})
    kinds = meta["object_kinds"]
    mat, obj, G = gt["material"], gt["object"], np.asarray(gt["dsm"], np.float64)
    gsd = float(gt["gsd"])

    def of(cls: str) -> np.ndarray:
        return np.isin(mat, [names[m] for m in _CLASSES[cls] if m in names])

    bids = [i for i, k in enumerate(kinds) if k == "building"]
    # everything that stands on the ground: buildings, rooftop units, trees, bridges
    elevated = np.isin(obj, [i for i, k in enumerate(kinds) if k not in ("ground", "road")])
    is_b = np.isin(obj, bids)
    dist = np.where(is_b, ndimage.distance_transform_edt(is_b),
                    ndimage.distance_transform_edt(~is_b)) * gsd
    band = dist <= band_m
    ground_m, roof, trees = of("ground"), of("roof"), of("vegetation")
    classes = {"edge_band": band, "roof": roof & ~band, "ground": ground_m & ~band,
               "trees": trees & ~band, "other": ~(band | roof | ground_m | trees)}
    ground = metrics.ground_height(G, ground_m & ~elevated)
    pred = G + np.asarray(err, np.float64)
    ious = metrics.footprint_ious(pred, G, obj, ground, bids, elevated, gsd)
    rr, cc = np.nonzero(is_b)
    x0, y0 = (float(v) for v in gt["origin"])
    xyz = np.stack([x0 + (cc + 0.5) * gsd, y0 - (rr + 0.5) * gsd, G[rr, cc]], 1)
    seen = observed_mask(ws, xyz) if ws.gt_depth_dir.is_dir() else np.ones(len(xyz), bool)
    ids_here = obj[rr, cc]
    rows = []
    for b, m in ious.items():
        share = float(seen[ids_here == b].mean())
        rows.append({"id": b, **m, "roof_observed": share, "eligible": share >= 0.5})
    elig = [r for r in rows if r["eligible"]]
    worst = min(elig, key=lambda r: r["iou"]) if elig else None
    return {"classes": metrics.dsm_class_errors(err, classes), "band_m": band_m,
            "buildings": {"n": len(rows), "n_eligible": len(elig), "iou_ok": iou_ok,
                          "n_found": sum(r["iou"] >= iou_ok for r in elig),
                          "mean_iou": float(np.mean([r["iou"] for r in elig])) if elig
                          else None,
                          "worst_iou": worst["iou"] if worst else None,
                          "worst_id": worst["id"] if worst else None, "per_building": rows}}


def _class_recall(d_gt: np.ndarray, obj: np.ndarray, mat: np.ndarray, meta: dict[str, Any],
                  tau_m: float) -> dict[str, Any]:
    """Recall and completeness of GT points per surface class and for the non-2.5D objects."""
    names = meta.get("materials", {})
    groups: dict[str, np.ndarray] = {}
    for cls, mats in _CLASSES.items():
        ids = [names[m] for m in mats if m in names]
        groups[cls] = np.isin(mat, ids)
    groups["non_25d"] = np.isin(obj, [o["id"] for o in meta.get("non_25d_objects", [])])
    out: dict[str, Any] = {}
    for cls, m in groups.items():
        n = int(m.sum())
        out[cls] = {"n": n, "recall": float(np.mean(d_gt[m] < tau_m)) if n else None,
                    "completeness_m": float(np.mean(d_gt[m])) if n else None}
    return out
