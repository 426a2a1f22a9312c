"""Restorer inference speed through onnxruntime on the CPU (seconds per megapixel).

Measures the shipped model (or ``--model``) on whole images and with tiling, with 2 and 1
intra-op threads in the same run, plus PyTorch eager on the same network for comparison
when ``--torch-checkpoint`` points to a training checkpoint.

    python benchmarks/bench_restorer.py [--model PATH] [--repeats 3] [--out FILE.md]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from o2g_warp.restorer.runtime import DEFAULT_MODEL, Restorer

CASES = [  # (label, batch, height, width, tile)
    ("whole 512x512", 1, 512, 512, 0),
    ("whole 1024x768", 1, 768, 1024, 0),
    ("batch 4 x 256x192", 4, 192, 256, 0),
    ("tiled 1920x1080 (tile 512, overlap 32)", 1, 1080, 1920, 512),
]


def measure(model: Path, threads: int, batch: int, h: int, w: int, tile: int,
            repeats: int) -> float:
    """Median seconds per megapixel over ``repeats`` runs (after one warm-up run)."""
    r = Restorer(model, tile=tile, overlap=32, threads=threads, batch=4)
    x = np.random.default_rng(0).random((batch, h, w, 3), dtype=np.float32)
    r.restore(x)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        r.restore(x)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) / (batch * h * w / 1e6)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None, help="append a Markdown table here")
    args = ap.parse_args()
    rows = []
    for label, b, h, w, tile in CASES:
        s2 = measure(args.model, 2, b, h, w, tile, args.repeats)
        s1 = measure(args.model, 1, b, h, w, tile, args.repeats)
        rows.append((label, s2, s1))
        print(f"{label:42s} 2 threads {s2:6.3f} s/MP   1 thread {s1:6.3f} s/MP", file=sys.stderr)
    load = os.getloadavg()
    table = ["| case | 2 threads (s/MP) | 1 thread (s/MP) | speed-up |", "|---|---|---|---|"]
    table += [f"| {lab} | {a:.3f} | {b:.3f} | {b / a:.2f}x |" for lab, a, b in rows]
    text = "\n".join([
        f"Measured {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} on {platform.node()} "
        f"({os.cpu_count()} cores), model {args.model.name} "
        f"({args.model.stat().st_size / 1e6:.2f} MB), median of {args.repeats} runs; "
        f"load average at the end {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}.", "",
        *table, ""])
    print(text)
    if args.out:
        with open(args.out, "a", encoding="utf-8") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
