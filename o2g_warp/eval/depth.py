"""Depth metrics of the eval stage: mesh (and MVS) depth per training view against GT depth."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp import metrics
from o2g_warp.workspace import Workspace


def depth_metrics(ws: Workspace, caster: Any | None, threads: int = 1) -> dict[str, Any]:
    """Depth errors per training view: reconstructed mesh depth and, when present, MVS depth.

    Args:
        ws: The workspace.
        caster: Ray caster of the reconstructed mesh, or None (MVS depth only).
        threads: Views scored at once (the ray casts run in Warp, outside the GIL).

    Returns:
        ``{"mesh": {view: errors}, "mvs": {view: errors}, "mesh_mean_mae_m", "mvs_mean_mae_m"}``.
    """
    from concurrent.futures import ThreadPoolExecutor

    from o2g_warp import colmap_io

    if not ws.gt_depth_dir.is_dir() or not ws.sparse_dir.is_dir():
        return {"skipped": "no GT depth or no COLMAP model"}
    cams, _, _ = colmap_io.read_model(ws.sparse_dir)

    def score(cam: Any) -> tuple[str, dict[str, Any] | None, dict[str, Any] | None]:
        stem = Path(cam.name).stem
        gp = ws.gt_depth_dir / f"{stem}.npy"
        if not gp.is_file():
            return cam.name, None, None
        gt = np.load(gp)
        mesh_err = mvs_err = None
        if caster is not None:
            o, dirs = cam.pixel_rays()
            t, _, _ = caster.cast(o.reshape(-1, 3), dirs.reshape(-1, 3))
            z = (t * (dirs.reshape(-1, 3) @ cam.forward)).reshape(gt.shape)
            mesh_err = metrics.depth_errors(z, gt)
        mp = ws.mvs_depth_dir / f"{stem}.npz"
        if mp.is_file():
            with np.load(mp) as d:
                if "depth" in d and d["depth"].shape == gt.shape:
                    mvs_err = metrics.depth_errors(d["depth"], gt)
        return cam.name, mesh_err, mvs_err

    out: dict[str, Any] = {"mesh": {}, "mvs": {}}
    with ThreadPoolExecutor(max_workers=max(1, int(threads))) as pool:
        for name, mesh_err, mvs_err in pool.map(score, cams):
            if mesh_err is not None:
                out["mesh"][name] = mesh_err
            if mvs_err is not None:
                out["mvs"][name] = mvs_err
    for key in ("mesh", "mvs"):
        vals = [m["mae"] for m in out[key].values() if math.isfinite(m["mae"])]
        out[f"{key}_mean_mae_m"] = float(np.mean(vals)) if vals else None
    return out
