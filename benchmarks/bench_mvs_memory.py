"""Peak memory of the MVS stage process and of its workers, with the images read lazily
(this checkout) and held (an older checkout, ``--before``), on the same scenes.

Each ``--scene NAME=WS:PRESET[:KEY=VALUE,...]`` is a workspace whose synth (or cameras)
stage has run, the ``[mvs]`` preset to run it with and further ``[mvs]`` keys (``max_views``
picks a subset of the views, spread evenly: the same scene at several view counts). For
each scene, engine (``--engine``) and checkout, ``o2g mvs`` runs in a fresh copy of the
workspace's inputs, in a child process that reports its own peak resident memory
(``RUSAGE_SELF``: the stage process alone) and its children's (``RUSAGE_CHILDREN``: the
largest finished child, such as a worker of engine "process"; a helper program a library
forks counts with the memory it shared at the fork). With this checkout the stage's
manifest also gives the workers' peak as the engine's tasks report it
(``extra.sweep_workers``). The outputs of the two checkouts are compared bit for bit
(every depth-map array, ``points.ply``, ``dsm.png``).

Run:
    python benchmarks/bench_mvs_memory.py --before ../o2g-before \\
        --scene "16 views=ws-big:test:engine=process,fusion_tile_m=110" \\
        --scene "8 views=ws-big:test:engine=process,fusion_tile_m=110,max_views=8" \\
        --scene "demo=ws-demo:demo" --scene "demo=ws-demo:demo:engine=process" \\
        --out benchmarks/results/mvs_memory.md

Writes the Markdown file ``--out`` and its rows as JSON beside it (command, machine, date,
load average, figures).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from bench_buildings import copy_workspace, write_results

HERE = Path(__file__).resolve().parents[1]
KEEP = ("images", "sparse", "geo.json", "views.json")
"""What the MVS stage reads of a workspace."""

RUNNER = """
import json, resource, sys
import o2g_warp
from o2g_warp.cli import main
rc = main(sys.argv[2:])
ru = resource.getrusage
with open(sys.argv[1], "w") as f:
    json.dump({"rc": rc, "self_kb": ru(resource.RUSAGE_SELF).ru_maxrss,
               "children_kb": ru(resource.RUSAGE_CHILDREN).ru_maxrss,
               "package": o2g_warp.__file__}, f)
sys.exit(rc)
"""
"""Runs ``o2g`` with the arguments after the report path, then writes its peak memory."""


def run_stage(code: Path, ws: Path, preset: str, sets: list[str]) -> dict[str, Any]:
    """``o2g mvs`` on ``ws`` with the checkout ``code`` in a child process.

    Returns:
        Wall time (s), the stage process's and its children's peak resident memory (MiB),
        and what its manifest says (steps, workers' peak).
    """
    report = ws.parent / f"{ws.name}.rusage.json"
    env = {**os.environ, "PYTHONPATH": str(code)}
    args = ["mvs", "-w", str(ws), "--preset", preset, "--force", "-q",
            *[x for s in sets for x in ("--set", s)]]
    t0 = time.perf_counter()
    # Run in the copy's folder: ``python -c`` puts the working folder first on sys.path.
    subprocess.run([sys.executable, "-c", RUNNER, str(report), *args], check=True, env=env,
                   cwd=ws.parent)
    wall = time.perf_counter() - t0
    r = json.loads(report.read_text())
    if not Path(r["package"]).resolve().is_relative_to(code.resolve()):
        raise SystemExit(f"{ws}: ran o2g_warp from {r['package']}, not from {code}")
    m = json.loads((ws / "mvs" / "manifest.json").read_text())
    extra = m.get("extra", {})
    return {"wall_s": round(wall, 1), "stage_peak_mb": round(r["self_kb"] / 1024, 1),
            "children_peak_mb": round(r["children_kb"] / 1024, 1),
            "workers_peak_mb": extra.get("sweep_workers", {}).get("workers_peak_rss_mb"),
            "steps_s": m.get("steps_s", {}), "views": len(extra.get("views", [])),
            "points": extra.get("points")}


def _digest(path: Path) -> str | None:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None


def same_outputs(a: Path, b: Path) -> bool:
    """Whether two workspaces hold the same MVS outputs bit for bit (every array of every
    depth map, ``points.ply``, ``points_fused.ply`` and ``dsm.png``)."""
    da, db = (sorted((w / "mvs" / "depth").glob("*.npz")) for w in (a, b))
    if [p.name for p in da] != [p.name for p in db]:
        return False
    for pa, pb in zip(da, db, strict=True):
        with np.load(pa) as za, np.load(pb) as zb:
            if sorted(za.files) != sorted(zb.files):
                return False
            for k in za.files:
                x, y = za[k], zb[k]
                if x.dtype != y.dtype or x.shape != y.shape or x.tobytes() != y.tobytes():
                    return False
    return all(_digest(a / "mvs" / f) == _digest(b / "mvs" / f)
               for f in ("points.ply", "points_fused.ply", "dsm.png"))


def _scene(spec: str) -> tuple[str, Path, str, list[str]]:
    name, _, rest = spec.partition("=")
    parts = rest.split(":", 2)
    if len(parts) < 2:
        raise SystemExit(f"--scene {spec!r}: expected NAME=WS:PRESET[:KEY=VALUE,...]")
    sets = [s for s in parts[2].split(",") if s] if len(parts) == 3 else []
    return name, Path(parts[0]), parts[1], sets


def _yes(x: bool | None) -> str:
    return "n/a" if x is None else ("yes" if x else "NO")


def _fmt(x: Any, nd: int = 0) -> str:
    return "n/a" if x is None else f"{x:.{nd}f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", action="append", required=True,
                    metavar="NAME=WS:PRESET[:KEY=VALUE,...]", help="a scene to run (repeat)")
    ap.add_argument("--engine", action="append", default=[],
                    help="[mvs] engine to run every scene with (repeat; default: as the "
                         "scene's keys say, threads unless engine=...)")
    ap.add_argument("--before", type=Path, default=None,
                    help="checkout that holds every image (skipped when not given)")
    ap.add_argument("--work", type=Path, default=Path("bench-mvs-memory"),
                    help="folder of the workspace copies")
    ap.add_argument("--out", required=True, type=Path, help="Markdown results file")
    a = ap.parse_args()
    load0 = os.getloadavg()
    codes = {"after": HERE, **({"before": a.before.resolve()} if a.before else {})}
    rows: list[dict[str, Any]] = []
    for spec in a.scene:
        name, ws, preset, sets = _scene(spec)
        for engine in a.engine or [None]:
            slug = f"{name}-{engine}".replace(" ", "_").replace(",", "")
            runs = {}
            run_sets = [*sets, *([f"engine={engine}"] if engine else [])]
            shown = next((s.split("=", 1)[1] for s in reversed(run_sets)
                          if s.startswith("engine=")), "threads")
            for label, code in codes.items():
                copy = a.work / label / slug
                copy_workspace(ws, copy, KEEP)
                row = {"scene": name, "workspace": str(ws), "preset": preset, "sets": sets,
                       "engine": shown, "code": label,
                       **run_stage(code, copy, preset, run_sets)}
                runs[label] = copy
                rows.append(row)
                print(json.dumps(row), flush=True)
            if len(runs) == 2:
                same = same_outputs(runs["before"], runs["after"])
                for r in rows[-2:]:
                    r["same_outputs"] = same
    body = ["Peak resident memory (MiB) of the MVS stage process alone and of its largest "
            "child process (a worker of engine \"process\"), images held by the stage "
            "(before) and read per view (after); same scene, same outputs.", "",
            "| scene | keys | views | engine | code | stage peak | children peak | workers "
            "peak (tasks) | wall s | sweep s | same outputs |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        keys = ", ".join(f"`{s}`" for s in r["sets"]) or "-"
        body.append(f"| {r['scene']} | {r['preset']}: {keys} | {r['views']} | {r['engine']} | "
                    f"{r['code']} | "
                    f"{_fmt(r['stage_peak_mb'])} | {_fmt(r['children_peak_mb'])} | "
                    f"{_fmt(r['workers_peak_mb'])} | {_fmt(r['wall_s'], 1)} | "
                    f"{_fmt(r['steps_s'].get('sweep'), 1)} | "
                    f"{_yes(r.get('same_outputs'))} |")
    cmd = shlex.join(["python", "benchmarks/bench_mvs_memory.py", *sys.argv[1:]])
    write_results(a.out, "MVS stage memory: images read per view", cmd, load0, body, rows)


if __name__ == "__main__":
    main()
