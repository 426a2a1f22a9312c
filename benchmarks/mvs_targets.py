"""MVS targets on a synthetic workspace: run ``o2g mvs`` (unless --no-run), then report
height error on roof/ground cells and completeness against ``gt/`` as JSON.

    o2g synth --preset demo --out /tmp/ws_demo
    python benchmarks/mvs_targets.py /tmp/ws_demo --preset demo
"""

from __future__ import annotations

import argparse
import json
import time

from o2g_warp.cli import main as cli
from o2g_warp.mvs.evaluate import evaluate_synthetic
from o2g_warp.workspace import Workspace


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("workspace")
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--no-run", action="store_true", help="evaluate the existing cloud")
    a = ap.parse_args()
    t = time.time()
    if not a.no_run:
        args = ["mvs", "-w", a.workspace, "--preset", a.preset, "-q", "--force"]
        for o in a.overrides:
            args += ["--set", o]
        if cli(args) != 0:
            return 1
    wall = time.time() - t
    m = evaluate_synthetic(Workspace(a.workspace))
    m["mvs_wall_s"] = round(wall, 1)
    m["targets_met"] = {"median_height_err_le_1_gsd": m["median_abs_height_err_gsd"] <= 1.0,
                        "completeness_1m_ge_80pct": m["completeness_1m"] >= 0.8}
    print(json.dumps(m, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
