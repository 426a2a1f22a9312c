"""The paper's table on the synthetic benchmark: geometry (F1, precision, recall, Chamfer),
novel views (PSNR/SSIM per test altitude), the ablation rows (naive MC-128/256, Z-SDF with
marching cubes instead of FlexiCubes, w/o image restoration) and wall times.

Run:
    python benchmarks/bench_paper.py --out ws-paper --preset paper   # `just bench-paper`; hours
    python benchmarks/bench_paper.py --out ws-demo --preset demo     # minutes

Writes benchmarks/results/paper_<preset>.md and .json (command, machine, date, figures).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from o2g_warp import config as cfgmod
from o2g_warp.geometry.pipeline import run_baselines
from o2g_warp.manifest import read_manifest
from o2g_warp.workspace import Workspace

RESULTS = Path(__file__).resolve().parent / "results"


def _fmt(x: Any, nd: int = 3) -> str:
    return "n/a" if x is None else f"{x:.{nd}f}"


def _mem_gib() -> float:
    with open("/proc/meminfo") as f:
        return int(f.readline().split()[1]) / 2**20


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path, help="workspace folder")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="STAGE.KEY=VALUE")
    a = ap.parse_args()
    ws = Workspace(a.out)
    cmd = [sys.executable, "-m", "o2g_warp.cli", "run", "--out", str(ws.root), "--preset",
           a.preset]
    for o in a.overrides:
        cmd += ["--set", o]
    started = time.time()
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    run_wall = time.perf_counter() - t0
    gcfg = cfgmod.resolve("geometry", a.preset, None,
                          [o for o in a.overrides if o.startswith("geometry.")])
    t1 = time.perf_counter()
    ecfg = cfgmod.resolve("eval", a.preset, None,
                          [o for o in a.overrides if o.startswith("eval.")])
    base = run_baselines(ws, gcfg, ecfg)
    base_wall = time.perf_counter() - t1
    m = json.loads(ws.eval_metrics.read_text())
    g, imgs = m["geometry"], m["images"]
    alts = sorted({k for v in imgs.values() for k in v.get("by_altitude", {})},
                  key=lambda s: (len(s), s))

    def img_cells(variant: str | None) -> list[str]:
        by = imgs.get(variant, {}).get("by_altitude", {}) if variant else {}
        return [c for alt in alts for c in (_fmt(by.get(alt, {}).get("mean_psnr"), 2),
                                           _fmt(by.get(alt, {}).get("mean_ssim")))]

    f1 = g["f1_d_tau"]
    # F1 at metre thresholds, from the baselines' protocol for every row (ours included)
    taus = sorted(k for k in base.get("ours", {}) if k.startswith("f1_") and k.endswith("m"))

    def tau_cells(r: dict[str, Any]) -> list[str]:
        return [_fmt(r.get(k)) for k in taus]

    ours_t = tau_cells(base.get("ours", {}))
    rows = [("Ours", f1["f1"], f1["precision"], f1["recall"], g["chamfer_norm"], g["chamfer_m"],
             ours_t + img_cells("refined")),
            ("Ours w/o image restoration", f1["f1"], f1["precision"], f1["recall"],
             g["chamfer_norm"], g["chamfer_m"], ours_t + img_cells("base"))]
    names = {"mc128": "naive 2.5D MC-128", "mc256": "naive 2.5D MC-256",
             "zsdf_mc": "Z-SDF + marching cubes (no FlexiCubes)"}
    for key, label in names.items():
        r = base.get(key)
        if r:
            rows.append((label, r["f1"], r["precision"], r["recall"], r["chamfer_norm"],
                         r["chamfer_m"], tau_cells(r) + img_cells(None)))
    head = ["method", "F1", "precision", "recall", "CD (norm.)", "CD (m)"]
    head += [f"F1 @{k[3:-1]} m" for k in taus]
    head += [f"{k} {alt}" for alt in alts for k in ("PSNR", "SSIM")]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, f, p, r, cdn, cdm, cells in rows:
        lines.append("| " + " | ".join([name, _fmt(f), _fmt(p), _fmt(r), _fmt(cdn, 4),
                                        _fmt(cdm, 2), *cells]) + " |")
    stage_rows = ["| stage | wall (s) | peak RSS (MiB) | ran |", "|---|---|---|---|"]
    for stage in ("synth", "mvs", "geometry", "texture", "export", "eval"):
        man = read_manifest(ws.manifest(stage)) or {}
        when = "this run"
        try:
            fin = datetime.datetime.strptime(man["finished"], "%Y-%m-%dT%H:%M:%S%z")
            if fin.timestamp() < started:
                when = f"earlier (finished {man['finished']}, up to date)"
        except (KeyError, ValueError):
            when = "?"
        stage_rows.append(f"| {stage} | {_fmt(man.get('wall_s'), 1)} | "
                          f"{_fmt(man.get('peak_rss_mb'), 0)} | {when} |")
    tex_extra = (read_manifest(ws.manifest("texture")) or {}).get("extra", {})
    if tex_extra.get("resumed"):
        parts = ", ".join(f"{k} {v:.0f} s" for k, v in tex_extra.get("phase_wall_s", {}).items())
        stage_rows += ["", "The texture stage resumed an interrupted run from "
                       "`texture/partial/`; its wall time above is the last part's. "
                       f"Optimisation wall time per phase, all parts: {parts}."]
    cpu = platform.processor() or platform.machine()
    machine = f"{os.cpu_count()} cores, {_mem_gib():.0f} GiB, {cpu}, no GPU"
    cmdline = " ".join(["python", "benchmarks/bench_paper.py", "--out", str(a.out), "--preset",
                        a.preset, *[f"--set {o}" for o in a.overrides]])
    md = [f"# Paper table on the synthetic benchmark, preset `{a.preset}`", "",
          f"Command: `{cmdline}`  ", f"Machine: {machine}  ",
          f"Date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}  ",
          f"d_tau = {f1['d_tau']} normalised = {f1['tau_m']:.2f} m "
          f"({g['normalisation']['scale_m']:.1f} m per unit). The F1 @ m columns use the "
          "baselines' sampling for every row (4 points per m^2 on the mesh).", "", *lines, "",
          f"Pipeline wall time {run_wall:.0f} s (the stages that ran in this invocation); "
          f"baselines {base_wall:.0f} s.", "",
          *stage_rows, "",
          "Paper (MatrixCity-Satellite, its own data and GPU): F1 0.643, CD 0.036; MC-128 F1 "
          "0.279, MC-256 0.412. Our synthetic city stands in for MatrixCity (not available); "
          "figures are comparable in kind, not in value.", ""]
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"paper_{a.preset}.md").write_text("\n".join(md))
    (RESULTS / f"paper_{a.preset}.json").write_text(json.dumps(
        {"command": cmdline, "machine": machine, "date": time.strftime("%Y-%m-%d"),
         "run_wall_s": run_wall, "baselines_wall_s": base_wall, "geometry": g,
         "images": {k: {kk: vv for kk, vv in v.items() if kk != "views"}
                    for k, v in imgs.items()}, "baselines": base}, indent=2, default=str))
    print("\n".join(md))


if __name__ == "__main__":
    main()
