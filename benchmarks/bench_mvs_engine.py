"""MVS stage wall time: views swept in threads (the default) vs as engine tasks, same run.

Runs ``run_mvs`` (without writing; the engine's task files go to a temporary folder) on a
workspace once per path and round, in the order given, alternating so that the paths share
the machine's load, and checks that every path gives the same depth maps and fused cloud
as the first bit for bit. ``--workers`` is both ``threads`` of the thread path and
``workers`` of the engine paths.

    python benchmarks/bench_mvs_engine.py WS --preset demo --engines threads,dask --rounds 2

(WS: a workspace with images, sparse/ and geo.json, e.g. after `o2g run --out ws-demo
--only synth`). Writes benchmarks/results/mvs_engine.json and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from bench_buildings import machine

from o2g_warp import config as cfgmod
from o2g_warp.mvs.pipeline import MVSResult, run_mvs
from o2g_warp.workspace import Workspace

RESULTS = Path(__file__).resolve().parent / "results"


def _same(a: MVSResult, b: MVSResult) -> bool:
    """Every depth-map array and the fused cloud equal bit for bit."""
    if [m.name for m in a.depth_maps] != [m.name for m in b.depth_maps]:
        return False
    for x, y in zip(a.depth_maps, b.depth_maps, strict=True):
        for k in ("depth", "height", "confidence", "views", "planar"):
            u, v = getattr(x, k), getattr(y, k)
            if (u is None) != (v is None) or (u is not None
                                              and not np.array_equal(u, v, equal_nan=True)):
                return False
    return all(np.array_equal(getattr(a.cloud, k), getattr(b.cloud, k))
               for k in ("xyz", "rgb", "normals"))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--engines", default="threads,dask")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    a = ap.parse_args()
    os.environ["O2G_NO_PROGRESS"] = "1"
    ws = Workspace(a.workspace)
    load0 = os.getloadavg()
    engines = a.engines.split(",")
    runs: list[dict[str, Any]] = []
    first: MVSResult | None = None
    for rnd in range(a.rounds):
        for eng in engines:
            cfg = cfgmod.resolve("mvs", a.preset, None,
                                 [*a.overrides, f"engine={eng}", f"workers={a.workers}",
                                  f"threads={a.workers}"])
            steps: dict[str, float] = {}

            @contextlib.contextmanager
            def timer(name: str, steps: dict[str, float] = steps) -> Iterator[None]:
                t = time.perf_counter()
                yield
                steps[name] = round(time.perf_counter() - t, 2)

            load = os.getloadavg()[0]
            t0 = time.perf_counter()
            res = run_mvs(ws, cfg, progress=False, write=False, timer=timer)
            wall = time.perf_counter() - t0
            first = first or res
            runs.append({"round": rnd + 1, "engine": eng, "wall_s": round(wall, 2),
                         "steps_s": steps, "load_1min_at_start": load,
                         "views": len(res.depth_maps), "points": len(res.cloud),
                         "same_as_first": _same(first, res)})
            print(json.dumps(runs[-1]), flush=True)
    best = {e: min(r["wall_s"] for r in runs if r["engine"] == e) for e in engines}
    sweep = {e: min(r["steps_s"]["sweep"] for r in runs if r["engine"] == e) for e in engines}
    out = {"command": "python benchmarks/bench_mvs_engine.py " + " ".join(
               [str(a.workspace), "--preset", a.preset, "--engines", a.engines, "--workers",
                str(a.workers), "--rounds", str(a.rounds),
                *[f"--set {o}" for o in a.overrides]]),
           "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "machine": machine(load0), "runs": runs, "best_wall_s": best,
           "best_sweep_s": sweep}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "mvs_engine.json").write_text(json.dumps(out, indent=2) + "\n")
    print("| path | best wall s | best sweep s | runs (wall s) | same maps and cloud |")
    print("|---|---:|---:|---|---|")
    for e in engines:
        mine = [r for r in runs if r["engine"] == e]
        print(f"| {e} | {best[e]} | {sweep[e]} | "
              f"{', '.join(str(r['wall_s']) for r in mine)} | "
              f"{all(r['same_as_first'] for r in mine)} |")
    print(f"machine: {out['machine']}; {out['date']}")


if __name__ == "__main__":
    main()
