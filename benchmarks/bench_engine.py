"""Tile engine benchmarks: scheduling overhead at 16 and 64 tiles (recorded durations replayed).

Run: python benchmarks/bench_engine.py [--seconds S] [--workers 2] [--counts 16,64]
       [--out benchmarks/results/engine_overhead.json]
Writes the JSON (command, machine with load average, date, rows) and prints a Markdown table.
Overhead = (wall - ideal) / ideal with ideal = sum(tile seconds) / workers, measured after
the cluster is up (cluster start-up is reported separately).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from bench_buildings import machine

from o2g_warp.engine.dask_engine import EngineConfig, client_for
from o2g_warp.engine.tasks import TileTask, run_tile

RESULTS = Path(__file__).resolve().parent / "results"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=2.0, help="replayed tile duration")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--counts", default="16,64")
    ap.add_argument("--out", type=Path, default=RESULTS / "engine_overhead.json")
    a = ap.parse_args()
    load0 = os.getloadavg()
    os.environ["O2G_NO_PROGRESS"] = "1"
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        cfg = EngineConfig(workers=a.workers)
        with client_for(cfg) as client:
            startup = time.perf_counter() - t0
            for n in map(int, a.counts.split(",")):
                tasks = [TileTask(f"r{n}-{i}", "o2g_warp.engine.replay:replay_tile", {},
                                  {"seconds": a.seconds, "run": n},
                                  f"file://{tmp}/n{n}/t{i}") for i in range(n)]
                t1 = time.perf_counter()
                futs = [client.submit(run_tile, t, pure=False) for t in tasks]  # type: ignore[attr-defined]
                res = [f.result() for f in futs]
                wall = time.perf_counter() - t1
                ideal = sum(r.seconds for r in res) / a.workers
                rows.append({"tiles": n, "tile_s": a.seconds, "workers": a.workers,
                             "wall_s": round(wall, 3), "ideal_s": round(ideal, 3),
                             "overhead_pct": round(100 * (wall - ideal) / ideal, 2),
                             "peak_rss_mb_per_worker": max(r.peak_rss_mb for r in res)})
    out = {"command": "python benchmarks/bench_engine.py " + " ".join(sys.argv[1:]),
           "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "machine": machine(load0),
           "cluster_startup_s": round(startup, 2), "rows": rows}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"cluster start-up: {startup:.2f} s")
    print("| tiles | tile s | workers | wall s | ideal s | overhead % | peak MiB/worker |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['tiles']} | {r['tile_s']} | {r['workers']} | {r['wall_s']} | "
              f"{r['ideal_s']} | {r['overhead_pct']} | {r['peak_rss_mb_per_worker']:.0f} |")


if __name__ == "__main__":
    main()
