"""MVS re-runs after a change of fusion settings only: depth maps reused by their key.

A copy of a workspace whose MVS stage has run is re-run with ``o2g mvs`` three times, each
with another value of ``--set KEY=VALUE`` (a fusion-only key, ``outlier_std`` by default):
the first run re-sweeps every view whose depth map carries no key or another key (a
workspace written before depth maps were keyed), the next ones load every view. The table
gives the stage's wall time, its sweep and fusion steps and the views it resumed, and checks
that each re-run's cloud is the cloud a run from scratch with the same settings gives
(``--verify``: one more sweep per value).

    python benchmarks/bench_mvs_reuse.py --ws WS --preset demo --key outlier_std \\
        --values 2.1,2.2,2.3 --verify --out benchmarks/results/mvs_reuse.md
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from bench_buildings import copy_workspace, o2g, write_results

from o2g_warp.pointcloud import read_points

KEEP = ("images", "sparse", "geo.json", "views.json", "synth", "gt", "mvs")
"""What an MVS re-run needs (``mvs`` with its depth maps)."""


def _stage(ws: Path) -> dict[str, Any]:
    m = json.loads((ws / "mvs" / "manifest.json").read_text())
    planes = m.get("extra", {}).get("planes", {})
    return {"resumed": sum(1 for v in planes.values() if v.get("resumed")),
            "views": len(planes), "steps_s": m.get("steps_s", {})}


def _same_cloud(a: Path, b: Path) -> bool:
    pa, pb = read_points(a), read_points(b)
    return bool(len(pa) == len(pb) and (pa.xyz == pb.xyz).all() and (pa.rgb == pb.rgb).all())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ws", required=True, type=Path, help="workspace whose MVS stage has run")
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--key", default="outlier_std", help="a fusion-only MVS key")
    ap.add_argument("--values", default="2.1,2.2,2.3", help="comma-separated values")
    ap.add_argument("--verify", action="store_true",
                    help="compare each cloud with a run from scratch")
    ap.add_argument("--out", required=True, type=Path, help="Markdown results file")
    a = ap.parse_args()
    load0 = os.getloadavg()
    work = Path(f"{a.ws}-reuse")
    copy_workspace(a.ws, work, KEEP)
    rows = []
    for v in a.values.split(","):
        wall = o2g("mvs", "-w", str(work), "--preset", a.preset, "--set", f"{a.key}={v}", "-q")
        row: dict[str, Any] = {"value": v, "wall_s": round(wall, 1), **_stage(work)}
        if a.verify:
            fresh = Path(f"{a.ws}-fresh")
            copy_workspace(a.ws, fresh, tuple(k for k in KEEP if k != "mvs"))
            o2g("mvs", "-w", str(fresh), "--preset", a.preset, "--set", f"{a.key}={v}", "-q")
            row["same_as_fresh"] = _same_cloud(work / "mvs" / "points.ply",
                                               fresh / "mvs" / "points.ply")
        rows.append(row)
    lines = ["| run | setting | stage wall (s) | sweep (s) | fusion (s) | views resumed |"
             + (" cloud = fresh run |" if a.verify else ""),
             "|---|---|---|---|---|---|" + ("---|" if a.verify else "")]
    for i, r in enumerate(rows):
        st = r["steps_s"]
        lines.append(f"| {i + 1} | {a.key}={r['value']} | {r['wall_s']:.1f} | "
                     f"{st.get('sweep', float('nan')):.1f} | {st.get('fusion', float('nan')):.1f}"
                     f" | {r['resumed']} of {r['views']} |"
                     + (f" {'yes' if r['same_as_fresh'] else 'NO'} |" if a.verify else ""))
    cmd = " ".join(["python", "benchmarks/bench_mvs_reuse.py", "--ws", str(a.ws), "--preset",
                    a.preset, "--key", a.key, "--values", a.values,
                    *(["--verify"] if a.verify else []), "--out", str(a.out)])
    write_results(a.out, f"MVS re-runs after a fusion-only change, preset `{a.preset}`", cmd,
                  load0, lines, rows)

if __name__ == "__main__":
    main()
