"""A/B of one geometry optimisation step: a base revision against the working tree.

Exports the base revision's package (``git archive``) to a temporary folder laid out as the
installed package (``kernels/`` as ``o2g_warp/kernels`` and so on) and runs
``bench_geometry.py --kernels`` from the base and from the working tree, alternating, in
fresh processes, so both see the same machine load. Reports the per-step CPU time and the
per-kernel CPU times of each side (medians over the rounds).

    python benchmarks/bench_geometry_ab.py --base HEAD --rounds 3 --steps 3
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYOUT = {"o2g_warp": "o2g_warp", "kernels": "o2g_warp/kernels", "export": "o2g_warp/export",
          "stages": "o2g_warp/stages", "benchmarks": "benchmarks"}


def export_revision(rev: str, dest: Path) -> None:
    """Write the package of ``rev`` to ``dest`` in the installed layout."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev, *LAYOUT],
                             check=True, capture_output=True).stdout
    raw = dest / "raw"
    raw.mkdir()
    subprocess.run(["tar", "-x", "-C", str(raw)], input=archive, check=True)
    for src, dst in LAYOUT.items():
        (dest / dst).parent.mkdir(parents=True, exist_ok=True)
        (raw / src).rename(dest / dst)


def run_side(tree: Path, pythonpath: str | None, steps: int) -> dict:
    """One ``bench_geometry.py --kernels`` run; returns its ``kernels`` record."""
    env = dict(os.environ)
    if pythonpath is not None:
        env["PYTHONPATH"] = pythonpath
    out = subprocess.run([sys.executable, str(tree / "benchmarks" / "bench_geometry.py"),
                          "--kernels", "--steps", str(steps)], check=True,
                         capture_output=True, text=True, env=env, cwd=str(ROOT)).stdout
    return json.loads(out[out.index("{\n"):])["kernels"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="HEAD", help="git revision to compare against")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=3)
    args = ap.parse_args()
    runs: dict[str, list[dict]] = {"base": [], "work": []}
    with tempfile.TemporaryDirectory(prefix="o2g_ab_") as tmp:
        base = Path(tmp)
        export_revision(args.base, base)
        for r in range(args.rounds):
            order = ("base", "work") if r % 2 == 0 else ("work", "base")
            for side in order:
                rec = (run_side(base, str(base), args.steps) if side == "base"
                       else run_side(ROOT, None, args.steps))
                runs[side].append(rec)
                print(f"round {r + 1} {side}: step {rec['step_cpu_ms']:.1f} ms CPU",
                      flush=True)
    summary: dict = {"base": args.base, "rounds": args.rounds, "steps": args.steps,
                     "load_average_end": list(os.getloadavg())}
    for side, recs in runs.items():
        kernels: dict[str, list[float]] = {}
        for rec in recs:
            for k, v in rec["per_kernel_cpu_ms"].items():
                kernels.setdefault(k, []).append(v)
        summary[side] = {
            "step_cpu_ms": statistics.median(r["step_cpu_ms"] for r in recs),
            "step_cpu_ms_all": [round(r["step_cpu_ms"], 1) for r in recs],
            "launches_per_step": recs[0]["launches_per_step"],
            "per_kernel_cpu_ms": dict(sorted(((k, round(statistics.median(v), 2))
                                              for k, v in kernels.items()),
                                             key=lambda kv: -kv[1]))}
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
