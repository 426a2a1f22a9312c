"""MVS fusion of the whole scene at once vs in tiles of the AOI (``mvs.fusion_tile_m``).

Fuses a workspace's saved depth maps (``mvs/depth/``, as ``o2g mvs --depths``) once per
tile size, each in a fresh process so that its peak resident memory is its own, and checks
that every tiled cloud equals the whole-scene one (tile size 0) bit for bit. Reports the
fusion step's wall time, the stage's wall time, the peak memory of the stage process and of
its largest worker process, the tiles and the most points any one tile task read.

    python benchmarks/bench_tiled_fusion.py WS --preset demo --tiles 0,110,55 \
        [--set engine=process]

(WS: a workspace after ``o2g run --out WS --only synth,mvs``.) Writes
benchmarks/results/tiled_fusion.json and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import resource
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from bench_buildings import machine

RESULTS = Path(__file__).resolve().parent / "results"


def one(workspace: Path, preset: str, tile_m: float, overrides: list[str]) -> dict[str, Any]:
    """Fuse once in this process; the figures of the run (no file is written)."""
    from o2g_warp import config as cfgmod
    from o2g_warp.mvs.pipeline import run_mvs
    from o2g_warp.workspace import Workspace

    cfg = cfgmod.resolve("mvs", preset, None, [*overrides, f"fusion_tile_m={tile_m}",
                                               "dsm_refine=false"])
    steps: dict[str, float] = {}

    @contextlib.contextmanager
    def timer(name: str) -> Iterator[None]:
        t = time.perf_counter()
        yield
        steps[name] = round(time.perf_counter() - t, 2)

    t0 = time.perf_counter()
    res = run_mvs(Workspace(workspace), cfg, depths=workspace / "mvs" / "depth",
                  progress=False, write=False, timer=timer)
    wall = time.perf_counter() - t0
    h = hashlib.sha256()
    for k in ("xyz", "rgb", "normals"):
        h.update(getattr(res.cloud, k).tobytes())
    tiles = res.stats.get("fusion_tiles", {})
    return {"tile_m": tile_m, "wall_s": round(wall, 2), "fusion_s": steps.get("fusion"),
            "points": len(res.cloud), "cloud_sha256": h.hexdigest(),
            "peak_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "peak_worker_mib": round(
                resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, 1),
            "tiles": tiles.get("tiles"), "most_points_per_tile": tiles.get("most_points_read"),
            "margin_short": (tiles.get("margin_short_outliers", 0)
                             + tiles.get("margin_short_normals", 0)) if tiles else None}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--tiles", default="0,110,55", help="tile edges in metres (0 = whole)")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--one", type=float, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    os.environ["O2G_NO_PROGRESS"] = "1"
    if a.one is not None:
        print(json.dumps(one(a.workspace, a.preset, a.one, a.overrides)))
        return
    load0 = os.getloadavg()
    runs: list[dict[str, Any]] = []
    for t in (float(v) for v in a.tiles.split(",")):
        cmd = [sys.executable, __file__, str(a.workspace), "--preset", a.preset, "--one",
               str(t), *[x for o in a.overrides for x in ("--set", o)]]
        load = os.getloadavg()[0]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        r = json.loads(out.strip().splitlines()[-1])
        r["load_1min_at_start"] = load
        r["same_as_whole"] = r["cloud_sha256"] == runs[0]["cloud_sha256"] if runs else True
        runs.append(r)
        print(json.dumps(r), flush=True)
    res = {"command": "python benchmarks/bench_tiled_fusion.py " + " ".join(
               [str(a.workspace), "--preset", a.preset, "--tiles", a.tiles,
                *[f"--set {o}" for o in a.overrides]]),
           "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "machine": machine(load0), "runs": runs}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "tiled_fusion.json").write_text(json.dumps(res, indent=2) + "\n")
    print("| tile (m) | tiles | fusion s | stage s | peak MiB (stage / worker) | most points "
          "per tile | points | same cloud as whole scene |")
    print("|---|---:|---:|---:|---|---:|---:|---|")
    for r in runs:
        print(f"| {r['tile_m']:g} | {r['tiles'] or 1} | {r['fusion_s']} | {r['wall_s']} | "
              f"{r['peak_mib']} / {r['peak_worker_mib']} | {r['most_points_per_tile'] or ''} | "
              f"{r['points']} | {r['same_as_whole']} |")
    print(f"machine: {res['machine']}; {res['date']}")


if __name__ == "__main__":
    main()
