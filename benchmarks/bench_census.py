"""Cost of the census term in the plane sweep: one reference view swept with and without it.

The same view with its neighbours is swept (``o2g_warp.mvs.tasks.sweep_view``: sweep, fine
re-match, segment planes) at the preset's settings with each census setting in turn,
alternating, ``--repeats`` times, in one process, so the settings share the machine's load.

Run:
    python benchmarks/bench_census.py WS [--preset demo] [--view 0] [--repeats 2]
        [--setting "NCC only=census_weight=0"]
        [--setting "census 0.5=census_weight=0.5,refine_census_weight=0.5"]
        [--out benchmarks/results/census_speed.json]

WS is a workspace whose synth (or cameras) stage has run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

from bench_buildings import machine

from o2g_warp import config as cfgmod
from o2g_warp.mvs import pipeline, tasks
from o2g_warp.mvs.scene import load_scene
from o2g_warp.workspace import Workspace

RESULTS = Path(__file__).resolve().parent / "results"
DEFAULT_SETTINGS = ("NCC only=census_weight=0",
                    "census 0.5, sweep and fine re-match="
                    "census_weight=0.5,refine_census_weight=0.5",
                    "census 0.5, sweep only=census_weight=0.5")


def parse_setting(spec: str) -> tuple[str, dict[str, float]]:
    """``NAME=KEY=VALUE[,KEY=VALUE]`` -> (name, {key: value})."""
    name, _, keys = spec.partition("=")
    out: dict[str, float] = {}
    for kv in keys.split(","):
        k, _, v = kv.partition("=")
        out[k.strip()] = float(v)
    return name, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--view", type=int, default=0, help="index of the reference view")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--setting", action="append", default=[], metavar="NAME=K=V[,K=V]")
    ap.add_argument("--out", type=Path, default=RESULTS / "census_speed.json")
    a = ap.parse_args()
    settings = [parse_setting(s) for s in (a.setting or DEFAULT_SETTINGS)]
    load0 = os.getloadavg()
    ws = Workspace(a.workspace)
    cfg = cfgmod.resolve("mvs", a.preset, None, [])
    scene = load_scene(ws, cfg.image_scale, cfg.max_views,
                       cfg.refine_scale if cfg.refine else None)
    neighbours, _ = pipeline.neighbours_or_fail(ws, scene, cfg)
    ref = a.view
    idx = [ref, *neighbours[ref]]
    views = {i: tasks.read_view(scene.files[i], cfg.prefilter_sigma_px) for i in idx}
    times: dict[str, list[float]] = {name: [] for name, _ in settings}
    for _ in range(a.repeats):
        for name, keys in settings:
            c = replace(cfg, **keys)  # type: ignore[arg-type]
            t = time.perf_counter()
            tasks.sweep_view(views[ref], [views[j] for j in neighbours[ref]],
                             scene.geo.z_range, c)
            times[name].append(round(time.perf_counter() - t, 2))
            print(f"{name}: {times[name][-1]:.1f} s", flush=True)
    base = min(times[settings[0][0]])
    out = {"command": "python benchmarks/bench_census.py " + " ".join(sys.argv[1:]),
           "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "machine": machine(load0), "view": scene.names[ref],
           "neighbours": [scene.names[j] for j in neighbours[ref]],
           "rows": [{"setting": name, "keys": keys, "sweep_s": times[name],
                     "best_s": min(times[name]), "vs_first": round(min(times[name]) / base, 2)}
                    for name, keys in settings]}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=2) + "\n")
    print("| setting | sweep s (each run) | best vs first |\n|---|---|---|")
    for r in out["rows"]:
        print(f"| {r['setting']} | {', '.join(map(str, r['sweep_s']))} | {r['vs_first']}x |")


if __name__ == "__main__":
    main()
