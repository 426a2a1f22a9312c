"""Baselines of the geometry ablation (paper Fig. A15): naive 2.5D marching cubes and Z-SDF + MC.

- ``mc128`` / ``mc256``: the height target of the whole scene (max point height per cell,
  eqs. A1-A2, holes filled from the nearest cell) on a res x res grid over the AOI, read as
  the field ``s = z - h(cell)`` on a res x res x res grid and extracted with Warp's marching
  cubes (closed by one layer of air, so watertight like ours).
- ``zsdf_mc``: our full tile optimisation with marching cubes (differentiable through its
  edge interpolation) in place of FlexiCubes: no per-cube weights, no FlexiCubes regulariser.

:func:`compare` evaluates meshes against a synthetic workspace's ground-truth points with
the eval stage's protocol (area-uniform samples in the evaluation box, Chamfer and F1 at
d_tau = 0.036 normalised units, :mod:`o2g_warp.metrics`).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp.errors import InputError
from o2g_warp.geo import GeoFrame
from o2g_warp.geometry.carve import DepthViews, views_for
from o2g_warp.geometry.config import GeometryConfig
from o2g_warp.geometry.merge import extract_closed
from o2g_warp.geometry.targets import Box, fill_nearest, height_target
from o2g_warp.workspace import Workspace


def naive_mc(xyz: np.ndarray, frame: GeoFrame, res: int,
             z_pad: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Naive 2.5D mesh: marching cubes of the height target at ``res`` cells per axis.

    Args:
        xyz: (N, 3) world points.
        frame: Scene frame (aoi, z_range).
        res: Cells per axis (128 or 256 in the paper's ablation).
        z_pad: Padding of the z range, fraction of its extent.

    Returns:
        ``(vertices (V, 3) world, faces (F, 3) int32)``, watertight.
    """
    x0, y0, x1, y1 = frame.aoi
    z0, z1 = frame.z_range
    dz = (z1 - z0) * z_pad
    box = Box((x0, y0, z0 - dz), (x1, y1, z1 + dz))
    t, v = height_target(box.normalise(xyz), res)
    h = fill_nearest(t.astype(np.float64), v > 0)
    hw = box.lo[2] + (h + 1.0) * box.half[2]
    # Corner (i, j) takes the height of the cell it starts (clamped at the far border).
    idx = np.minimum(np.arange(res + 1), res - 1)
    hc = hw[np.ix_(idx, idx)]
    xs = np.linspace(x0, x1, res + 1)
    ys = np.linspace(y0, y1, res + 1)
    zs = np.linspace(box.lo[2], box.hi[2], res + 1)
    field = (zs[None, None, :] - hc[:, :, None]).astype(np.float32)
    return extract_closed(field, xs, ys, zs)


def zsdf_mc(xyz: np.ndarray, frame: GeoFrame, cfg: GeometryConfig, tiles_dir: Path,
            progress: bool = True, views: DepthViews | None = None
            ) -> tuple[np.ndarray, np.ndarray]:
    """Our tile optimisation with marching cubes in place of FlexiCubes, merged.

    Args:
        xyz: (N, 3) world points.
        frame: Scene frame.
        cfg: Settings (``extractor`` is forced to "mc").
        tiles_dir: Folder for this variant's tile work units.
        progress: Progress bars.
        views: MVS depth maps for ``cfg.carve``.

    Returns:
        ``(vertices, faces)`` of the merged mesh.
    """
    from o2g_warp.geometry.pipeline import optimise_and_merge

    tiles_dir.mkdir(parents=True, exist_ok=True)
    mc_cfg = dataclasses.replace(cfg, extractor="mc", learn_weights=False)
    merged, _, _ = optimise_and_merge(xyz, frame, mc_cfg, tiles_dir, progress=progress,
                                      views=views)
    return merged.vertices, merged.faces


def point_metrics(ws: Workspace, vertices: np.ndarray, faces: np.ndarray,
                  points_per_m2: float = 4.0, d_tau: float = 0.036, seed: int = 0,
                  max_points: int = 2_000_000,
                  taus_m: tuple[float, ...] = (1.0, 2.0)) -> dict[str, float]:
    """Chamfer and F1 of a mesh against ``ws.gt_points`` (protocol of the eval stage).

    Args:
        ws: A synthetic workspace (``gt/scene.json``, ``gt/points.ply``).
        vertices: (V, 3) world mesh vertices.
        faces: (F, 3) faces.
        points_per_m2: Sample density on the mesh.
        d_tau: F1 threshold in normalised units.
        seed: Sampling seed.
        max_points: Cap per cloud.
        taus_m: Extra F1 thresholds in metres (d_tau is loose on a large scene).

    Returns:
        ``chamfer_m``, ``chamfer_norm``, ``precision``, ``recall``, ``f1``, ``tau_m``, and
        ``f1_{t}m`` per extra threshold.
    """
    from o2g_warp import metrics
    from o2g_warp.pointcloud import read_points
    from o2g_warp.synth.groundtruth import (
        closing_cap,
        face_normals_areas,
        faces_in_box,
        sample_surface,
    )

    if not ws.gt_meta.is_file():
        raise InputError(ws.gt_meta, "no ground truth in this workspace (run o2g synth)")
    meta = json.loads(ws.gt_meta.read_text(encoding="utf-8"))
    reg = meta["eval_region"]
    box = (reg["xmin"], reg["ymin"], reg["xmax"], reg["ymax"])
    scale = float(meta.get("normalisation", {}).get("scale_m",
                                                    metrics.normalisation_scale(box)))
    rng = np.random.default_rng(seed)
    f = np.asarray(faces, np.int64)
    sub = faces_in_box(vertices, f, box)
    sub = sub[~closing_cap(vertices, f[sub])]
    _, area = face_normals_areas(vertices, f[sub])
    n = max(1, min(round(float(points_per_m2 * area.sum())), 4 * max_points))
    pts, _ = sample_surface(vertices, f, n, rng, sub)
    # As the eval stage: no bottom cap, the box in xy, and z within 10 m of the GT range.
    inside = ((pts[:, 0] >= box[0]) & (pts[:, 0] <= box[2]) & (pts[:, 1] >= box[1])
              & (pts[:, 1] <= box[3]) & (pts[:, 2] >= reg["zmin"] - 10.0)
              & (pts[:, 2] <= reg["zmax"] + 10.0))
    pred = pts[inside]
    if len(pred) > max_points:
        pred = pred[rng.choice(len(pred), max_points, replace=False)]
    gt = read_points(ws.gt_points).xyz
    if len(gt) > max_points:
        gt = gt[rng.choice(len(gt), max_points, replace=False)]
    d_pred = metrics.nearest_distances(pred, gt)
    d_gt = metrics.nearest_distances(gt, pred)
    ch = metrics.chamfer_from_distances(d_pred, d_gt)
    tau = d_tau * scale
    prf = metrics.prf_from_distances(d_pred, d_gt, tau)
    out = {"chamfer_m": float(ch["chamfer"]), "chamfer_norm": float(ch["chamfer"]) / scale,
           "precision": float(prf["precision"]), "recall": float(prf["recall"]),
           "f1": float(prf["f1"]), "tau_m": tau, "faces": len(faces)}
    for t in taus_m:
        out[f"f1_{t:g}m"] = metrics.prf_from_distances(d_pred, d_gt, t)["f1"]
    return out


def compare(ws: Workspace, cfg: GeometryConfig, ours: tuple[np.ndarray, np.ndarray],
            xyz: np.ndarray, frame: GeoFrame, variants: tuple[str, ...] = (
                "mc128", "mc256", "zsdf_mc"), progress: bool = True) -> dict[str, Any]:
    """The ablation table: each variant's mesh and its metrics, beside ours.

    Meshes go to ``ws.geometry_baseline_mesh(name)``, the table to
    ``ws.geometry_baselines_table``.

    Args:
        ws: Synthetic workspace with ground truth.
        cfg: Geometry settings (for ``zsdf_mc``).
        ours: ``(vertices, faces)`` of our merged mesh.
        xyz: The input points used by every variant.
        frame: Scene frame.
        variants: Which baselines to run.
        progress: Progress bars.

    Returns:
        ``{name: metrics}`` including "ours".
    """
    import time

    from o2g_warp.atomic import write_text
    from o2g_warp.geometry.pipeline import mesh_to_world_ply

    rows: dict[str, Any] = {}
    for name in variants:
        t0 = time.perf_counter()
        if name.startswith("mc"):
            v, f = naive_mc(xyz, frame, int(name[2:]), cfg.z_pad)
        elif name == "zsdf_mc":
            v, f = zsdf_mc(xyz, frame, cfg, ws.geometry_baselines_dir / "zsdf_mc_tiles",
                           progress, views_for(ws.mvs_depth_dir, cfg.carve,
                                               cfg.carve_min_confidence))
        else:
            raise ValueError(f"unknown baseline {name!r}")
        secs = time.perf_counter() - t0
        mesh_to_world_ply(ws.geometry_baseline_mesh(name), v, f)
        rows[name] = {**point_metrics(ws, v, f), "seconds": round(secs, 2)}
    rows["ours"] = point_metrics(ws, *ours)
    lines = ["| variant | F1 (d_tau) | precision | recall | Chamfer (m) | Chamfer (norm.) | "
             "faces |", "|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['f1']:.3f} | {r['precision']:.3f} | {r['recall']:.3f} | "
                     f"{r['chamfer_m']:.3f} | {r['chamfer_norm']:.4f} | {r['faces']} |")
    tau = next(iter(rows.values()))["tau_m"]
    write_text(ws.geometry_baselines_table, "\n".join(lines) + f"\n\nd_tau = 0.036 normalised = "
               f"{tau:.3f} m\n")
    return rows
