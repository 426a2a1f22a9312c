"""Error budget of the building geometry: the chain with the MVS cloud and with the
ground-truth cloud, per-class DSM errors and building footprints, plus ablation rows.

The MVS row is the workspace as ``o2g run`` leaves it; the GT row runs the same geometry
settings on ``gt/points.ply`` (``o2g mvs --points``) in a copy of the workspace, so the
difference between the two rows is the share of the error that lies in the cloud. Each
``--variant NAME=KEY=VALUE[,KEY=VALUE]`` adds a row: the geometry stage re-run on the MVS
cloud in a copy with those geometry settings changed (an ablation of one piece); each
``--mvs-variant NAME=KEY=VALUE[,KEY=VALUE]`` re-fuses the workspace's depth maps in a copy
with those ``[mvs]`` settings changed (``o2g mvs --depths``), then runs geometry and eval.

Run:
    python benchmarks/bench_buildings.py --out ws-demo --preset demo
    python benchmarks/bench_buildings.py --out ws-demo-s1 --preset demo --set synth.seed=1
    python benchmarks/bench_buildings.py --out ws-demo --preset demo \\
        --variant "paper L1 on cell maxima=height_loss=l1,target=max,fill=nearest"

Writes benchmarks/results/buildings_<preset>[_<tag>].md and .json (command, machine, date,
load average, figures).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from o2g_warp.workspace import Workspace

RESULTS = Path(__file__).resolve().parent / "results"
COPY = ("geo.json", "views.json", "images", "sparse", "gt", "mvs")
"""What a geometry-only copy of a workspace needs (texture and export are left out)."""


def _fmt(x: Any, nd: int = 3) -> str:
    return "n/a" if x is None else f"{x:.{nd}f}"


def o2g(*args: str, script: Path | None = None) -> float:
    """Run one ``o2g`` command in a subprocess; its wall time (seconds).

    Args:
        args: The command's arguments (``"texture", "-w", WS, ...``).
        script: A Python script that takes ``o2g``'s arguments in its place (for instance
            ``oracle_texture.py``); None runs ``o2g`` itself.
    """
    entry = [str(script)] if script is not None else ["-m", "o2g_warp.cli"]
    t0 = time.perf_counter()
    subprocess.run([sys.executable, *entry, *args], check=True)
    return time.perf_counter() - t0


def copy_workspace(src: Path, dst: Path, names: tuple[str, ...] = COPY) -> None:
    """A fresh ``dst`` holding copies of the entries ``names`` of workspace ``src``."""
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for name in names:
        p = src / name
        if p.is_dir():
            shutil.copytree(p, dst / name)
        elif p.is_file():
            shutil.copy2(p, dst / name)


def machine(load0: tuple[float, float, float]) -> str:
    """Cores, memory, CPU and the load average at the start (``load0``) and now."""
    with open("/proc/meminfo") as f:
        mem = int(f.readline().split()[1]) / 2**20
    return (f"{os.cpu_count()} cores, {mem:.0f} GiB, "
            f"{platform.processor() or platform.machine()}, no GPU; load average "
            f"{load0[0]:.2f} at the start, {os.getloadavg()[0]:.2f} at the end")


def write_results(out: Path, title: str, cmd: str, load0: tuple[float, float, float],
                  body: list[str], rows: list[dict[str, Any]]) -> None:
    """Write a results file ``out`` (Markdown: title, command, machine, date, ``body``) and
    ``rows`` beside it as JSON (``out`` with suffix ``.json``); print the Markdown."""
    md = [f"# {title}", "", f"Command: `{cmd}`  ", f"Machine: {machine(load0)}  ",
          f"Date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}", "", *body, ""]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(md))
    out.with_suffix(".json").write_text(json.dumps(rows, indent=2))
    print("\n".join(md))


def _row(name: str, ws: Workspace, wall: float | None) -> dict[str, Any]:
    m = json.loads(ws.eval_metrics.read_text())["geometry"]
    d, bd = m["dsm"], m.get("dsm_breakdown", {})
    geo = json.loads(ws.manifest("geometry").read_text())
    return {"name": name, "dsm_mae": d["mae"], "dsm_rmse": d["rmse"],
            "dsm_median": d["median_abs"], "within_1m": d["within_1m"],
            "f1": {k: v["f1"] for k, v in m["f1_metric"].items()},
            "chamfer_m": m["chamfer_m"], "classes": bd.get("classes", {}),
            "buildings": {k: v for k, v in bd.get("buildings", {}).items()
                          if k != "per_building"},
            "per_building": bd.get("buildings", {}).get("per_building", []),
            "geometry_wall_s": geo.get("wall_s"), "wall_s": wall}


def _geometry_eval(ws: Path, preset: str, sets: list[str]) -> float:
    t = o2g("geometry", "-w", str(ws), "--preset", preset, "--force",
             *[x for s in sets for x in ("--set", s)])
    return t + o2g("eval", "-w", str(ws), "--preset", preset, "--force")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path, help="workspace (made by o2g run)")
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="STAGE.KEY=VALUE", help="passed to o2g run")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME=K=V[,K=V]",
                    help="an ablation row: geometry re-run on the MVS cloud with these keys")
    ap.add_argument("--mvs-variant", action="append", default=[], metavar="NAME=K=V[,K=V]",
                    help="a row: the depth maps re-fused with these mvs keys, then geometry")
    ap.add_argument("--no-gt", action="store_true", help="leave out the GT-cloud row")
    ap.add_argument("--tag", default="", help="suffix of the results file names")
    a = ap.parse_args()
    load0 = os.getloadavg()
    ws = Workspace(a.out)
    t_run = o2g("run", "--out", str(ws.root), "--preset", a.preset,
                 *[x for o in a.overrides for x in ("--set", o)])
    geo_sets = [o.split(".", 1)[1] for o in a.overrides if o.startswith("geometry.")]
    rows = [_row("MVS cloud", ws, t_run)]
    if not a.no_gt:
        g = Path(f"{ws.root}-gtcloud")
        copy_workspace(ws.root, g)
        o2g("mvs", "-w", str(g), "--preset", a.preset, "--force", "--points",
             str(Workspace(g).gt_points))
        rows.append(_row("GT cloud", Workspace(g), _geometry_eval(g, a.preset, geo_sets)))
    for k, spec in enumerate(a.variant):
        name, _, keys = spec.partition("=")
        v = Path(f"{ws.root}-variant{k}")
        copy_workspace(ws.root, v)
        rows.append(_row(name, Workspace(v),
                         _geometry_eval(v, a.preset, geo_sets + keys.split(","))))
    for k, spec in enumerate(a.mvs_variant):
        name, _, keys = spec.partition("=")
        v = Path(f"{ws.root}-mvsvariant{k}")
        copy_workspace(ws.root, v)
        shutil.copytree(ws.mvs_depth_dir, v / "depth-in", dirs_exist_ok=True)
        mvs_sets = [o.split(".", 1)[1] for o in a.overrides if o.startswith("mvs.")]
        t = o2g("mvs", "-w", str(v), "--preset", a.preset, "--force", "--depths",
                 str(v / "depth-in"), *[x for s in mvs_sets + keys.split(",")
                                        for x in ("--set", s)])
        rows.append(_row(name, Workspace(v), t + _geometry_eval(v, a.preset, geo_sets)))
    taus = list(rows[0]["f1"])
    head = ["cloud / variant", "DSM MAE (m)", "RMSE (m)", "median (m)", "within 1 m",
            *[f"F1 @{t}" for t in taus], "Chamfer (m)", "buildings IoU >= 0.7",
            "worst IoU", "geometry wall (s)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        b = r["buildings"]
        lines.append("| " + " | ".join([
            r["name"], _fmt(r["dsm_mae"], 2), _fmt(r["dsm_rmse"], 2), _fmt(r["dsm_median"], 2),
            _fmt(r["within_1m"]), *[_fmt(r["f1"][t]) for t in taus], _fmt(r["chamfer_m"], 2),
            f"{b.get('n_found')} of {b.get('n_eligible')}", _fmt(b.get("worst_iou")),
            _fmt(r["geometry_wall_s"], 1)]) + " |")
    classes = list(rows[0]["classes"])
    cls_lines = ["| cloud / variant | " + " | ".join(f"{c} MAE (share)" for c in classes)
                 + " |", "|---|" + "---|" * len(classes)]
    for r in rows:
        cls_lines.append(f"| {r['name']} | " + " | ".join(
            f"{_fmt(r['classes'][c]['mae'], 2)} ({_fmt(r['classes'][c]['share_abs'], 2)})"
            for c in classes) + " |")
    host = machine(load0)
    cmdline = " ".join(["python", "benchmarks/bench_buildings.py", "--out", str(a.out),
                        "--preset", a.preset, *[f"--set {o}" for o in a.overrides],
                        *[f'--variant "{v}"' for v in a.variant],
                        *[f'--mvs-variant "{v}"' for v in a.mvs_variant],
                        *(["--no-gt"] if a.no_gt else []),
                        *([f"--tag {a.tag}"] if a.tag else [])])
    md = [f"# Building geometry error budget, preset `{a.preset}`", "",
          f"Command: `{cmdline}`  ", f"Machine: {host}  ",
          f"Date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}", "",
          "DSM against the GT DSM after registration (o2g eval); F1 and Chamfer of mesh "
          "samples against the GT points; a building is found when its footprint IoU "
          "(cells rising above half its height, within 5 m of it) is 0.7 or more, counted "
          "over the buildings whose roof two training views see.", "", *lines, "",
          "Per-class DSM MAE and each class's share of the summed absolute error (edge band: "
          "within 2 m of a building outline, either side; the other classes away from it):",
          "", *cls_lines, ""]
    RESULTS.mkdir(exist_ok=True)
    stem = f"buildings_{a.preset}" + (f"_{a.tag}" if a.tag else "")
    (RESULTS / f"{stem}.md").write_text("\n".join(md))
    (RESULTS / f"{stem}.json").write_text(json.dumps(
        {"command": cmdline, "machine": host, "date": time.strftime("%Y-%m-%d %H:%M UTC"),
         "rows": rows}, indent=2))
    print("\n".join(md))


if __name__ == "__main__":
    main()
