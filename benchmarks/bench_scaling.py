"""Time and memory of the whole chain as the city grows, at one capture density.

Runs ``o2g run`` on synthetic cities whose side is ``s`` times the demo city's (the demo
preset, s = 1: a 220 m AOI, 8 satellite views) for each ``--scales`` entry, keeping every
density fixed: satellite views per km^2 (the camera-centre grid grows), geometry cells in
metres (``geometry.cell_m``: the tile count follows), MVS fusion tiles of 110 m, texels per
metre (``texture.texture_size`` = 1024 s, painted in tiles), pseudo drone views per km^2
(fixed altitude and spacing, at most 24 s^2), test views and ground truth over the grown
area. Per stage it reports the wall time, the stage process's peak memory and the largest
worker process's (engine tasks in other processes), and per scale the time per km^2.

Run:
    python benchmarks/bench_scaling.py --out DIR [--scales 1,2] [--workers 2]
        [--results benchmarks/results/scaling_demo.md]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from bench_buildings import write_results

RESULTS = Path(__file__).resolve().parent / "results"
STAGES = ("synth", "mvs", "geometry", "texture", "export", "eval")


def scaled_settings(s: int, workers: int) -> list[str]:
    """``--set`` assignments of the demo city grown ``s`` times in side."""
    from o2g_warp import config as cfgmod

    geo = cfgmod.resolve("geometry", "demo")
    aoi_half = 110.0 * s
    # The demo's tile core (2 tiles over 220 m) at the demo's extraction resolution.
    cell_m = 110.0 * (1.0 + 2.0 * geo.overlap) / geo.extract_res + 1e-6
    return [
        f"synth.extent_m={240.0 * s}", f"synth.aoi_half_m={aoi_half}",
        f"synth.sat_grid_half_m=[{100.0 * s - 50.0}, {100.0 * s - 50.0}]",
        f"synth.gt_half_m={100.0 * s}", f"synth.test_grid_half_m={60.0 * s}",
        f"geometry.cell_m={cell_m}", f"geometry.workers={workers}",
        "mvs.fusion_tile_m=110.0",
        f"texture.texture_size={1024 * s}", "texture.tiles=true",
        "texture.pseudo_scale_to_scene=false", "texture.pseudo_altitude_m=99.0",
        "texture.pseudo_spacing_m=33.0", f"texture.pseudo_max_views={24 * s * s}",
    ]


def stage_row(ws: Path, stage: str) -> dict[str, Any]:
    """Wall time and peak memory of one stage from its manifest (and its tasks' records)."""
    man = json.loads((ws / stage / "manifest.json").read_text())
    row = {"wall_s": man.get("wall_s"), "peak_self_mb": man.get("peak_rss_self_mb"),
           "peak_children_mb": man.get("peak_rss_children_mb")}
    if stage == "texture":
        tm = json.loads((ws / "texture" / "metrics.json").read_text())
        tasks = tm.get("tiled", {}).get("tasks", [])
        row["tasks"] = len(tasks)
        row["largest_task_mb"] = max([t.get("peak_rss_mb", 0.0) for t in tasks] + [0.0])
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--scales", default="1,2")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--results", type=Path, default=RESULTS / "scaling_demo.md")
    a = ap.parse_args()
    load0 = os.getloadavg()
    rows = []
    for s in [int(x) for x in a.scales.split(",")]:
        ws = a.out / f"scale{s}"
        sets = scaled_settings(s, a.workers)
        cmd = [sys.executable, "-m", "o2g_warp.cli", "run", "--out", str(ws), "--preset",
               "demo", *[x for kv in sets for x in ("--set", kv)]]
        print("==", " ".join(cmd), flush=True)
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, env={**os.environ, "O2G_NO_PROGRESS": "1"})
        wall = time.perf_counter() - t0
        geo = json.loads((ws / "geo.json").read_text())
        x0, y0, x1, y1 = geo["aoi"]
        area = (x1 - x0) * (y1 - y0) / 1e6
        views = len(list((ws / "images").glob("*.png")))
        ev = json.loads((ws / "eval" / "metrics.json").read_text())
        stages = {st: stage_row(ws, st) for st in STAGES}
        # Stages finished by an earlier invocation are skipped by `o2g run`: the total is
        # the sum of the stages' own wall times, from their manifests.
        total = sum(float(stages[st]["wall_s"] or 0.0) for st in STAGES)
        rows.append({"scale": s, "aoi_km2": area, "satellite_views": views, "wall_s": total,
                     "this_invocation_s": wall,
                     "stages": stages, "dsm_mae": ev["geometry"]["dsm"]["mae"],
                     "psnr": ev["images"]["refined"]["by_altitude"],
                     "settings": sets})
        print(json.dumps(rows[-1], indent=1), flush=True)
    head = ("| side x | AOI (km^2) | views | " + " | ".join(f"{st} s / MiB" for st in STAGES)
            + " | texture largest task (MiB) | total (s) | s per km^2 | DSM MAE (m) |")
    body = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        cells = " | ".join(
            f"{r['stages'][st]['wall_s']:.0f} / {max(r['stages'][st]['peak_self_mb'] or 0, r['stages'][st]['peak_children_mb'] or 0):.0f}"  # noqa: E501
            for st in STAGES)
        body.append(f"| {r['scale']} | {r['aoi_km2']:.3f} | {r['satellite_views']} | {cells} | "
                    f"{r['stages']['texture'].get('largest_task_mb', 0):.0f} | "
                    f"{r['wall_s']:.0f} | {r['wall_s'] / r['aoi_km2']:.0f} | "
                    f"{r['dsm_mae']:.2f} |")
    body += ["", "Total: the sum of the stages' wall times from their manifests (a stage an "
                 "earlier invocation finished is skipped by `o2g run` and keeps its figures). "
                 "MiB: the larger of the stage process's peak resident memory and its largest "
                 "child process's (engine workers, exporters). Settings per scale are in the "
                 "JSON beside this file."]
    cmdline = "python benchmarks/bench_scaling.py " + " ".join(sys.argv[1:])
    write_results(a.results, "The whole chain as the city grows (demo density)", cmdline,
                  load0, body, rows)


if __name__ == "__main__":
    main()
