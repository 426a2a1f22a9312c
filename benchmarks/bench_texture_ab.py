"""One texture optimisation step of two code trees, alternating, in one run (A/B).

Each measurement runs in a fresh subprocess whose ``PYTHONPATH`` selects the tree (an
installed copy: ``pip install --no-deps --target DIR CHECKOUT``; ``.`` = this checkout's
installed package). The step is that of ``bench_texture.py`` (height-field atlas of 180k faces,
random texture and images, 2 views per step); only the public ``paint`` API is used (with
its settings as keywords or, in newer trees, as one ``OptimiseSettings``), so older trees run
the same code path.

    pip install --no-deps --no-build-isolation --target /tmp/old-site OLD_CHECKOUT
    python benchmarks/bench_texture_ab.py --tree old=/tmp/old-site --tree new=. \\
        --size 8192 --width 2560 --height 1440 --steps 3 --rounds 2
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

CHILD = r"""
import json, sys, time
import numpy as np
sys.path.insert(0, {bench!r})
from bench_texture import heightfield
from o2g_warp.cameras import PinholeCamera
from o2g_warp.texture import paint
size, width, height, steps, threads = {size}, {width}, {height}, {steps}, {threads}
atlas = heightfield(300)
rng = np.random.default_rng(0)
tex = rng.random((size, size, 3)).astype(np.float32)
cams = [PinholeCamera.look_at([150 * np.sin(a), -150 * np.cos(a), 150], [0, 0, 0], [0, 0, 1],
                              60.0, width, height, f"v{{k}}.png")
        for k, a in enumerate(np.linspace(0, 2 * np.pi, 4, endpoint=False))]
imgs = [rng.random((height, width, 3)).astype(np.float32) for _ in cams]
views = paint.prepare_views(atlas, cams, imgs)
def run(n):
    if hasattr(paint, "OptimiseSettings"):  # settings as one dataclass
        settings = paint.OptimiseSettings(n, views_per_step=2, threads=threads)
        return paint.optimise(tex, views, settings, progress=False)
    return paint.optimise(tex, views, n, views_per_step=2, threads=threads, progress=False)
run(1)
c0 = time.process_time()
res = run(steps)
print("RESULT", json.dumps({{"step_s": res.step_s,
                            "cpu_s": (time.process_time() - c0) / steps,
                            "loss": res.losses[-1]}}))
"""


def measure(tree: str, args: argparse.Namespace, threads: int) -> dict[str, float]:
    """One subprocess run of ``args.steps`` steps (after a warm-up step) with ``tree``."""
    env = dict(os.environ)
    if tree != ".":
        env["PYTHONPATH"] = tree
    code = CHILD.format(bench=str(Path(__file__).resolve().parent), size=args.size,
                        width=args.width, height=args.height, steps=args.steps, threads=threads)
    out = subprocess.run([sys.executable, "-c", code], env=env, check=True,
                         capture_output=True, text=True, cwd="/tmp").stdout
    line = next(ln for ln in out.splitlines() if ln.startswith("RESULT "))
    return json.loads(line[len("RESULT "):])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", action="append", required=True, metavar="NAME=PATH")
    ap.add_argument("--size", type=int, default=8192)
    ap.add_argument("--width", type=int, default=2560)
    ap.add_argument("--height", type=int, default=1440)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    a = ap.parse_args()
    trees = [t.split("=", 1) for t in a.tree]
    load0 = os.getloadavg()
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    rows: dict[tuple[str, int], list[dict[str, float]]] = {}
    for _ in range(a.rounds):
        for th in a.threads:
            for name, path in trees:
                r = measure(path, a, th)
                rows.setdefault((name, th), []).append(r)
                print(name, th, r, flush=True)
    load1 = os.getloadavg()
    print(json.dumps({"started": started, "load_start": load0, "load_end": load1,
                      "settings": vars(a),
                      "rows": {f"{n} {th}": v for (n, th), v in rows.items()}}, indent=1))


if __name__ == "__main__":
    main()
