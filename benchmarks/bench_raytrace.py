"""Rays per second of the Warp city renderer on 1 and 2 threads (run on demand).

Usage::

    python benchmarks/bench_raytrace.py [--extent 240] [--size 640 480] [--repeats 3]

Counts camera rays only (spp**2 colour rays + 1 centre ray per pixel); shadow rays come on
top for lit surfaces and are reported separately by the shadows-off run.
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from o2g_warp.synth.city import generate_city
from o2g_warp.synth.protocol import fov_from_gsd, tilted_camera
from o2g_warp.synth.render import Renderer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--extent", type=float, default=240.0)
    ap.add_argument("--size", type=int, nargs=2, default=(640, 480))
    ap.add_argument("--spp", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    t0 = time.perf_counter()
    city = generate_city(0, a.extent)
    t_city = time.perf_counter() - t0
    W, H = a.size
    cams = {
        "satellite (nadir, 625 m)": tilted_camera(np.array([0.0, 0.0, 625.0]), (0.0, -1.0), 89.0,
                                                  fov_from_gsd(625.0, W, 0.4), W, H, "sat"),
        "oblique (45 deg, 100 m)": tilted_camera(np.array([0.0, -60.0, 100.0]), (0.0, 1.0), 45.0,
                                                 45.0, W, H, "obl"),
    }
    print(f"city: extent {a.extent} m, {city.num_faces} faces, built in {t_city:.2f} s; "
          f"{platform.processor() or platform.machine()}")
    print("| view | shadows | threads | best s | Mrays/s (camera rays) |")
    print("|---|---|---|---|---|")
    for shadows in (True, False):
        r = Renderer(city, shadows=shadows)
        for name, cam in cams.items():
            r.render(cam, threads=2, spp=a.spp)  # warm-up (module load, caches)
            for threads in (1, 2):
                ts = []
                for _ in range(a.repeats):
                    t = time.perf_counter()
                    r.render(cam, threads=threads, spp=a.spp)
                    ts.append(time.perf_counter() - t)
                rays = W * H * (a.spp**2 + 1)
                print(f"| {name} | {'on' if shadows else 'off'} | {threads} | {min(ts):.3f} | "
                      f"{rays / min(ts) / 1e6:.2f} |")


if __name__ == "__main__":
    main()
