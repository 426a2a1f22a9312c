"""MVS targets on a synthetic workspace: run ``o2g mvs`` (unless --no-run), then report
height error on roof/ground cells and completeness against ``gt/`` as JSON (over all GT
roof/ground points and over the observed ones, see :mod:`o2g_warp.mvs.evaluate`).

    o2g synth --preset demo --out /tmp/ws_demo
    python benchmarks/mvs_targets.py /tmp/ws_demo --preset demo
    python benchmarks/mvs_targets.py /tmp/ws_demo --no-run --losses

``--losses`` adds where the GT roof/ground pixels (flat GT DSM cells, water included) are
lost, per view and GT material, from the written depth maps: no depth, no depth with NCC
below ``min_confidence``, a depth within 1 m of the GT depth, one passing the consistency
check (``min_consistent``, ``max_reproj_px``, ``max_depth_m`` of the preset), both.
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict

import numpy as np
from scipy.ndimage import maximum_filter, minimum_filter

from o2g_warp.cli import main as cli
from o2g_warp.config import resolve
from o2g_warp.mvs.evaluate import evaluate_synthetic
from o2g_warp.mvs.external import load_depths
from o2g_warp.mvs.fusion import consistency
from o2g_warp.mvs.planesweep import DepthMap
from o2g_warp.mvs.scene import load_scene
from o2g_warp.workspace import Workspace

MATERIALS = {0: "grass", 1: "road", 4: "water", 5: "plaza", 7: "roof_flat", 12: "concrete"}


def losses(ws: Workspace, preset: str, overrides: list[str]) -> dict[str, dict[str, float]]:
    """Fractions of GT flat pixels (all views together) reaching each step, per material."""
    cfg = resolve("mvs", preset, None, overrides)
    with np.load(ws.gt_dsm) as g:
        gt, valid, mat = g["dsm"].astype(np.float64), g["valid"], g["material"]
        x0, y1 = (float(q) for q in g["origin"])
        cell = float(g["gsd"])
    span = maximum_filter(gt, 3, mode="nearest") - minimum_filter(gt, 3, mode="nearest")
    flat = valid & (span < 0.5)
    scene = load_scene(ws, cfg.image_scale, 0, None)
    maps = load_depths(ws.mvs_depth_dir, scene.full_cameras)
    tot: dict[tuple[str, str], int] = defaultdict(int)
    steps = ("flat", "depth", "no_depth_low_ncc", "within_1m", "consistent", "consistent_1m")
    for k, dm in enumerate(maps):
        gd = np.load(ws.gt_dir / "depth" / f"{dm.name.rsplit('.', 1)[0]}.npy")
        h, w = dm.depth.shape
        gd = gd[:: gd.shape[0] // h, :: gd.shape[1] // w][:h, :w]
        gp = DepthMap(dm.name, dm.camera, gd.astype(np.float64), dm.height, dm.confidence,
                      dm.views).points()
        ci = np.floor((y1 - gp[..., 1]) / cell)
        cj = np.floor((gp[..., 0] - x0) / cell)
        ok = (gd > 0) & (ci >= 0) & (ci < gt.shape[0]) & (cj >= 0) & (cj < gt.shape[1])
        ci, cj = np.where(ok, ci, 0).astype(int), np.where(ok, cj, 0).astype(int)
        fl = ok & flat[ci, cj] & (np.abs(gp[..., 2] - gt[ci, cj]) < 0.5)
        m = np.where(ok, mat[ci, cj], -1)
        have = dm.depth > 0
        good = have & (np.abs(dm.depth - gd) < 1.0)
        n, _ = consistency(dm, [o for j, o in enumerate(maps) if j != k], cfg.max_reproj_px,
                           cfg.max_depth_m)
        cons = have & (n >= max(cfg.min_consistent, 1))
        masks = (fl, fl & have, fl & ~have & (dm.confidence < cfg.min_confidence), fl & good,
                 fl & cons, fl & cons & good)
        for step, mask in zip(steps, masks, strict=True):
            tot[("all", step)] += int(mask.sum())
            for q, name in MATERIALS.items():
                tot[(name, step)] += int((mask & (m == q)).sum())
    return {name: {"pixels": tot[(name, "flat")],
                   **{s: round(tot[(name, s)] / max(tot[(name, "flat")], 1), 3)
                      for s in steps[1:]}}
            for name in ("all", *MATERIALS.values())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("workspace")
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--no-run", action="store_true", help="evaluate the existing cloud")
    ap.add_argument("--losses", action="store_true",
                    help="also report where GT flat pixels are lost (per view, per material)")
    a = ap.parse_args()
    t = time.time()
    if not a.no_run:
        args = ["mvs", "-w", a.workspace, "--preset", a.preset, "-q", "--force"]
        for o in a.overrides:
            args += ["--set", o]
        if cli(args) != 0:
            return 1
    wall = time.time() - t
    m = evaluate_synthetic(Workspace(a.workspace))
    m["mvs_wall_s"] = round(wall, 1)
    m["targets_met"] = {"median_height_err_le_1_gsd": m["median_abs_height_err_gsd"] <= 1.0,
                        "completeness_1m_ge_80pct": m["completeness_1m"] >= 0.8}
    if "completeness_observed_1m" in m:
        m["targets_met"]["completeness_observed_1m_ge_80pct"] = (
            m["completeness_observed_1m"] >= 0.8)
    if a.losses:
        m["losses"] = losses(Workspace(a.workspace), a.preset, a.overrides)
    print(json.dumps(m, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
