"""The texture stage in tiles against the whole-scene stage: quality, seams, time, memory.

Copies a finished workspace once per variant, runs ``o2g texture --force`` and ``o2g eval
--force`` on each copy (separate processes, one after another, so that each stage's peak
memory is its own), and reports per variant:

- the eval's held-out test-view PSNR / SSIM per altitude, base and refined;
- the colour step across geometry-tile borders in the refined test-view renders
  (:func:`o2g_warp.texture.tiled.border_step`: mean |colour difference| of adjacent pixels
  that see two different tiles, minus the same in the ground truth), over all test views;
- the stage's wall time, its process's peak memory and, for tile engines with worker
  processes, the largest worker's.

Run:
    python benchmarks/bench_texture_tiles.py WS --out DIR [--preset demo]
        [--variant "NAME=key=value,key=value"] ... [--results benchmarks/results/texture_tiles.md]

WS is a workspace the whole chain has run on (``o2g run``); its texture and eval outputs
are not touched. Default variants: the whole scene; tiles on threads; tiles on a pool of
two worker processes.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from bench_buildings import write_results

from o2g_warp.texture.tiled import test_view_seams
from o2g_warp.workspace import Workspace

RESULTS = Path(__file__).resolve().parent / "results"
DEFAULT_VARIANTS = ("whole scene=tiles=false",
                    "tiles, threads=tiles=true,engine=threads",
                    "tiles, 2 worker processes=tiles=true,engine=process,workers=2")


def parse_variant(spec: str) -> tuple[str, list[str]]:
    """``NAME=key=value,key=value`` -> (name, ["texture.key=value", ...])."""
    name, _, rest = spec.partition("=")
    sets = [f"texture.{kv.strip()}" for kv in rest.split(",") if kv.strip()]
    return name, sets


def run_variant(src: Path, dst: Path, preset: str, sets: list[str]) -> dict[str, Any]:
    """Copy ``src`` to ``dst``, run the texture stage and the eval there."""
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, symlinks=True)
    o2g = [sys.executable, "-m", "o2g_warp.cli"]
    env = {**os.environ, "O2G_NO_PROGRESS": "1"}
    args = [a for s in sets for a in ("--set", s)]
    t0 = time.perf_counter()
    subprocess.run([*o2g, "texture", "-w", str(dst), "--preset", preset, "--force", *args],
                   check=True, env=env, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    subprocess.run([*o2g, "eval", "-w", str(dst), "--preset", preset, "--force"], check=True,
                   env=env, stdout=subprocess.DEVNULL)
    man = json.loads((dst / "texture" / "manifest.json").read_text())
    tm = json.loads((dst / "texture" / "metrics.json").read_text())
    ev = json.loads((dst / "eval" / "metrics.json").read_text())["images"]
    tasks = tm.get("tiled", {}).get("tasks", [])
    worker_peak = max([t.get("peak_rss_mb", 0.0) for t in tasks
                       if t.get("status") == "done"] + [0.0])
    return {"wall_s": wall, "stage_peak_mb": man.get("peak_rss_self_mb"),
            "worker_peak_mb": worker_peak if worker_peak > 0 else None,
            "tiles": len(tm.get("tiled", {}).get("tiles", [])),
            "scores": {k: ev[k]["by_altitude"] for k in ("base", "refined")},
            "seam": test_view_seams(Workspace(dst))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--out", type=Path, required=True, help="folder for the copies")
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME=K=V[,K=V]")
    ap.add_argument("--results", type=Path, default=RESULTS / "texture_tiles.md")
    a = ap.parse_args()
    load0 = os.getloadavg()
    rows = []
    for i, spec in enumerate(a.variant or DEFAULT_VARIANTS):
        name, sets = parse_variant(spec)
        print(f"== {name}: {' '.join(sets)}", flush=True)
        row = {"name": name, "set": sets,
               **run_variant(a.workspace, a.out / f"variant{i}", a.preset, sets)}
        rows.append(row)
        print(json.dumps(row, indent=1), flush=True)
    alts = sorted(rows[0]["scores"]["refined"])
    head = ("| variant | " + " | ".join(f"{al} base / refined PSNR (dB)" for al in alts)
            + " | " + " | ".join(f"{al} SSIM base / refined" for al in alts)
            + " | border step: render / truth / excess | wall (s) | stage peak (MiB) "
              "| largest worker (MiB) |")
    body = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        sc, seam = r["scores"], r["seam"]
        b, f = sc["base"], sc["refined"]
        psnr = " | ".join(f"{b[al]['mean_psnr']:.2f} / {f[al]['mean_psnr']:.2f}" for al in alts)
        ssim = " | ".join(f"{b[al]['mean_ssim']:.3f} / {f[al]['mean_ssim']:.3f}" for al in alts)
        step = (f"{seam['render_step']:.4f} / {seam['truth_step']:.4f} / {seam['excess']:+.4f}"
                if seam.get("views") else "n/a")
        wp = "" if r["worker_peak_mb"] is None else f"{r['worker_peak_mb']:.0f}"
        body.append(f"| {r['name']} | {psnr} | {ssim} | {step} | {r['wall_s']:.0f} | "
                    f"{r['stage_peak_mb']:.0f} | {wp} |")
    body += ["", "Border step: over the refined test-view renders, pixels next to a pixel "
                 "of another geometry tile (colour units in [0, 1]); the whole-scene row has "
                 "the same tile borders (the atlas is charted per tile), so a seam the "
                 "tiling adds shows as an excess above that row's."]
    cmd = "python benchmarks/bench_texture_tiles.py " + " ".join(sys.argv[1:])
    write_results(a.results, "Texture stage in tiles against the whole scene", cmd, load0,
                  body, rows)


if __name__ == "__main__":
    main()
