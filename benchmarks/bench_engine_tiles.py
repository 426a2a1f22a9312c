"""Tiles per hour on 1 and 2 local Dask workers for a scene's geometry tiles (same run).

Run: python benchmarks/bench_engine_tiles.py WS [--preset demo] [--set KEY=VALUE ...]
(WS: a workspace whose mvs stage has run, e.g. after `o2g run --out ws-demo --only synth,mvs`).
Writes benchmarks/results/engine_tiles.json and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from o2g_warp import config as cfgmod
from o2g_warp.geometry.pipeline import load_inputs
from o2g_warp.geometry.tiles import plan_tiles, run_tiles_engine, write_tile_input
from o2g_warp.workspace import Workspace

RESULTS = Path(__file__).resolve().parent / "results"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    a = ap.parse_args()
    os.environ["O2G_NO_PROGRESS"] = "1"
    ws = Workspace(a.workspace)
    cfg = cfgmod.resolve("geometry", a.preset, None, a.overrides)
    xyz, frame = load_inputs(ws)
    specs = plan_tiles(frame.aoi, frame.z_range, cfg.tiles, cfg.overlap, cfg.z_pad)
    rows = []
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as tmp:
            dirs = []
            for s in specs:
                d = Path(tmp) / "tiles" / s.tid
                write_tile_input(d, s, xyz, cfg, ws.mvs_points)
                dirs.append(d)
            t0 = time.perf_counter()
            res = run_tiles_engine(dirs, workers=workers)
            wall = time.perf_counter() - t0
        rows.append({"workers": workers, "tiles": len(dirs), "wall_s": round(wall, 2),
                     "tiles_per_hour": round(3600 * len(dirs) / wall, 1),
                     "tile_s_mean": round(sum(r["seconds"] for r in res) / len(res), 2),
                     "peak_rss_mb_per_worker": max(r["peak_rss_mb"] for r in res)})
    speedup = rows[0]["wall_s"] / rows[1]["wall_s"]
    out = {"command": "python benchmarks/bench_engine_tiles.py " + " ".join(
               [str(a.workspace), "--preset", a.preset, *[f"--set {o}" for o in a.overrides]]),
           "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "machine": f"{os.cpu_count()} cores, 24 GiB, no GPU", "load_average": os.getloadavg(),
           "rows": rows, "speedup_2_vs_1": round(speedup, 3)}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "engine_tiles.json").write_text(json.dumps(out, indent=2) + "\n")
    print("| workers | tiles | wall s | tiles/hour | mean tile s | peak MiB/worker |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['workers']} | {r['tiles']} | {r['wall_s']} | {r['tiles_per_hour']} | "
              f"{r['tile_s_mean']} | {r['peak_rss_mb_per_worker']:.0f} |")
    print(f"2 workers vs 1: {speedup:.2f}x")


if __name__ == "__main__":
    main()
