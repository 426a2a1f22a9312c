"""Baselines of the geometry ablation (paper Fig. A15): naive 2.5D marching cubes and Z-SDF + MC.

- ``mc128`` / ``mc256``: the height target of the whole scene (max point height per cell,
  eqs. A1-A2, holes filled from the nearest cell) on a res x res grid over the AOI, read as
  the field ``s = z - h(cell)`` on a res x res x res grid and extracted with Warp's marching
  cubes (closed by one layer of air, so watertight like ours).
- ``zsdf_mc``: our full tile optimisation with marching cubes (differentiable through its
  edge interpolation) in place of FlexiCubes: no per-cube weights, no FlexiCubes regulariser.

:func:`compare` evaluates meshes against a synthetic workspace's ground-truth points with
the eval stage's own function and settings (:func:`o2g_warp.eval.geometry.point_metrics`:
area-uniform samples in the evaluation box, Chamfer and F1 at ``EvalConfig.d_tau``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp.eval.config import EvalConfig
from o2g_warp.eval.geometry import load_meta, point_metrics
from o2g_warp.geo import GeoFrame
from o2g_warp.geometry.carve import DepthViews, views_for
from o2g_warp.geometry.config import GeometryConfig
from o2g_warp.geometry.merge import extract_closed
from o2g_warp.geometry.reconstruct import optimise_and_merge, write_mesh_ply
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
    tiles_dir.mkdir(parents=True, exist_ok=True)
    mc_cfg = dataclasses.replace(cfg, extractor="mc", learn_weights=False)
    merged, _, _ = optimise_and_merge(xyz, frame, mc_cfg, tiles_dir, progress=progress,
                                      views=views)
    return merged.vertices, merged.faces


def ablation_row(ws: Workspace, vertices: np.ndarray, faces: np.ndarray,
                 cfg: EvalConfig) -> dict[str, Any]:
    """One row of the ablation table: the eval stage's point metrics of a mesh
    (:func:`o2g_warp.eval.geometry.point_metrics`).

    Args:
        ws: A synthetic workspace (``gt/scene.json``, ``gt/points.ply``).
        vertices: (V, 3) world mesh vertices, metres.
        faces: (F, 3) faces.
        cfg: The eval stage's settings (sampling, ``d_tau``, ``taus_m``).

    Returns:
        ``chamfer_m``, ``chamfer_norm``, ``precision``, ``recall``, ``f1`` and ``tau_m`` at
        ``d_tau``, ``faces``, and ``f1_{t}m`` per metric threshold of ``cfg.taus_m``.

    Raises:
        InputError: No ground truth, or no part of the mesh inside the evaluation box.
    """
    m, _ = point_metrics(ws, vertices, faces, cfg, load_meta(ws))
    f1 = m["f1_d_tau"]
    out: dict[str, Any] = {"chamfer_m": float(m["chamfer_m"]),
                           "chamfer_norm": float(m["chamfer_norm"]),
                           "precision": float(f1["precision"]), "recall": float(f1["recall"]),
                           "f1": float(f1["f1"]), "tau_m": f1["tau_m"], "faces": len(faces)}
    for name, prf in m["f1_metric"].items():
        out[f"f1_{name}"] = prf["f1"]
    return out


def compare(ws: Workspace, cfg: GeometryConfig, eval_cfg: EvalConfig,
            ours: tuple[np.ndarray, np.ndarray], xyz: np.ndarray, frame: GeoFrame,
            variants: tuple[str, ...] = ("mc128", "mc256", "zsdf_mc"),
            progress: bool = True) -> dict[str, Any]:
    """The ablation table: each variant's mesh and its metrics, beside ours.

    Meshes go to ``ws.geometry_baseline_mesh(name)``, the table to
    ``ws.geometry_baselines_table``.

    Args:
        ws: Synthetic workspace with ground truth.
        cfg: Geometry settings (for ``zsdf_mc``).
        eval_cfg: The eval stage's settings the meshes are scored with.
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
        write_mesh_ply(ws.geometry_baseline_mesh(name), v, f)
        rows[name] = {**ablation_row(ws, v, f, eval_cfg), "seconds": round(secs, 2)}
    rows["ours"] = ablation_row(ws, *ours, eval_cfg)
    lines = ["| variant | F1 (d_tau) | precision | recall | Chamfer (m) | Chamfer (norm.) | "
             "faces |", "|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['f1']:.3f} | {r['precision']:.3f} | {r['recall']:.3f} | "
                     f"{r['chamfer_m']:.3f} | {r['chamfer_norm']:.4f} | {r['faces']} |")
    tau = next(iter(rows.values()))["tau_m"]
    write_text(ws.geometry_baselines_table, "\n".join(lines) + f"\n\nd_tau = {eval_cfg.d_tau:g} "
               f"normalised = {tau:.3f} m\n")
    return rows
