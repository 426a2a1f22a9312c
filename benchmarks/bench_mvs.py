"""Cost-volume throughput of the plane sweep: Warp (1 and 2 threads) vs the PyTorch twin.

One reference and one source image, D height planes: warp through the plane homographies,
then windowed NCC. Warp runs it as the stage does (warp fused with the row pass of a
two-pass sliding box filter) and, for comparison, as plain warp + direct (2r+1)^2-tap NCC.
Throughput = H * W * D / seconds (pixel-hypotheses per second). Both implementations
compute the same cost (checked here against each other). Best of ``--repeat`` runs; the
CPU column (process time, all threads) is what the 1-thread comparison uses on a shared
machine, where wall times also count other processes.

    python benchmarks/bench_mvs.py --size 512 --planes 64 --radius 3 --repeat 3

``--paper-view`` instead measures one reference view of the ``paper`` preset's size
(2560 x 1440, 256 planes, 4 neighbours, 7x7 NCC, 8 SGM paths) processed in row strips
under ``max_volume_mb``: time and peak RSS of the first ``--strips`` strips, and the
projected time of the whole view and of the preset (32 views, 2 at a time):

    python benchmarks/bench_mvs.py --paper-view --strips 2 --max-volume-mb 2048
"""

from __future__ import annotations

import argparse
import os
import platform
import threading
import time

import numpy as np
import torch
import warp as wp

from o2g_warp import warp_util
from o2g_warp.cameras import PinholeCamera
from o2g_warp.kernels import stereo as K
from o2g_warp.mvs.planesweep import box_stats, plane_homographies
from o2g_warp.reference.stereo import ncc_cost_torch, warp_planes_torch


def setup(size: int, planes: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    ref = PinholeCamera.look_at((0, 0, 600), (0, 0, 0), (0, 1, 0), 20.0, size, size, "r")
    src = PinholeCamera.look_at((90, 20, 600), (0, 0, 0), (0, 1, 0), 20.0, size, size, "s")
    from scipy.ndimage import gaussian_filter

    img_r = gaussian_filter(rng.random((size, size)), 1.0).astype(np.float32)
    img_s = gaussian_filter(rng.random((size, size)), 1.0).astype(np.float32)
    H = plane_homographies(ref, src, np.linspace(-5, 60, planes)).astype(np.float32)
    return img_r, img_s, H


class WarpCost:
    """Warp cost volume split over ``threads`` plane chunks (one launch pair per chunk)."""

    def __init__(self, ref, src, H, radius, threads, box=True):
        self.box = box
        warp_util.init()
        self.dev = warp_util.device()
        wp.load_module(K, device=self.dev)
        mean, std = box_stats(ref, radius)
        f = lambda a: wp.array(np.ascontiguousarray(a, np.float32), dtype=float, device=self.dev)  # noqa: E731
        self.ref, self.mean, self.std, self.src = f(ref), f(mean), f(std), f(src)
        self.radius = radius
        chunks = np.array_split(np.arange(len(H)), threads)
        self.parts = []
        for c in chunks:
            shape = (len(c), ref.shape[0], ref.shape[1])
            self.parts.append((wp.array(H[c], dtype=wp.mat33, device=self.dev),
                               wp.empty(shape, dtype=float, device=self.dev),
                               wp.empty(shape, dtype=float, device=self.dev),
                               wp.empty(shape, dtype=wp.vec4, device=self.dev),
                               wp.empty((len(c), shape[2]), dtype=wp.vec4d, device=self.dev)))

    def run_part(self, k):
        h, warped, cost, rows, acc = self.parts[k]
        if self.box:
            d, hh, _ = cost.shape
            wp.launch(K.warp_row_sums, dim=(d, hh),
                      inputs=[self.src, h, self.ref, self.radius, warped, rows], device=self.dev)
            wp.launch(K.ncc_col_cost, dim=d, inputs=[rows, self.mean, self.std, self.radius,
                                                     0.005, acc, cost], device=self.dev)
        else:
            wp.launch(K.warp_planes, dim=warped.shape, inputs=[self.src, h, warped],
                      device=self.dev)
            wp.launch(K.ncc_cost, dim=cost.shape, inputs=[self.ref, self.mean, self.std, warped,
                                                          self.radius, 0.005, cost],
                      device=self.dev)

    def __call__(self):
        if len(self.parts) == 1:
            self.run_part(0)
            return
        ts = [threading.Thread(target=self.run_part, args=(k,)) for k in range(len(self.parts))]
        for t in ts:
            t.start()
        for t in ts:
            t.join()

    def result(self):
        return np.concatenate([p[2].numpy() for p in self.parts])


def best_time(fn, repeat):
    """(best wall seconds, best CPU seconds of this process) over ``repeat`` calls."""
    fn()  # warm-up (compilation, allocator)
    times, cpus = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return min(times), min(cpus)


def paper_view(a) -> None:
    """One paper-size reference view in strips: time, peak RSS, projection."""
    import resource

    from o2g_warp.mvs.config import MVSConfig
    from o2g_warp.mvs.planesweep import Planes, PlaneSweep, strip_layout, volume_bytes_per_cell

    w, h = 2560, 1440
    rng = np.random.default_rng(0)
    from scipy.ndimage import gaussian_filter

    cfg = MVSConfig(ncc_radius=a.radius, sgm_paths=8, max_volume_mb=a.max_volume_mb,
                    strip_overlap=16)
    fov = float(np.degrees(2 * np.arctan(w * 0.3 / 2 / 600.0)))
    ref = PinholeCamera.look_at((0, 0, 600), (0, 0, 0), (0, 1, 0), fov, w, h, "ref")
    eyes = [(90, 0), (-90, 0), (0, 90), (0, -90)][: a.neighbours]
    sources = [(PinholeCamera.look_at((x, y, 600), (0, 0, 0), (0, 1, 0), fov, w, h, f"s{x}{y}"),
                gaussian_filter(rng.random((h, w)), 1.0).astype(np.float32)) for x, y in eyes]
    gray = gaussian_filter(rng.random((h, w)), 1.0).astype(np.float32)
    planes = Planes(-5.0, 60.0 / (a.planes - 1), a.planes)
    core, overlap = strip_layout(h, w, planes.n, cfg)
    n_strips = -(-h // core)
    warp_util.init()
    wp.load_module(K, device=warp_util.device())
    sweep = PlaneSweep(ref, gray, cfg)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    times, cpus = [], []
    for s_ in range(min(a.strips, n_strips)):
        a0 = s_ * core
        r0, r1 = max(a0 - overlap, 0), min(a0 + core + overlap, h)
        t0, c0 = time.perf_counter(), time.process_time()
        sweep.solve_rows(sources, planes, r0, r1)
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        print(f"# strip {s_}: rows {r0}-{r1}, wall {times[-1]:.1f} s, cpu {cpus[-1]:.1f} s")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    vol = (core + 2 * overlap) * w * planes.n * volume_bytes_per_cell(cfg) / 2**20
    per_strip = float(np.median(cpus))
    view_s = per_strip * n_strips
    print(f"# paper-size view {w}x{h}, {planes.n} planes, {a.neighbours} neighbours, "
          f"{2 * a.radius + 1}x{2 * a.radius + 1} NCC, 8 SGM paths; max_volume_mb "
          f"{a.max_volume_mb:g}: {n_strips} strips of {core} rows (+{overlap} overlap), "
          f"strip volume {vol:.0f} MiB")
    print(f"# peak RSS {rss:.0f} MiB (before the sweep {rss0:.0f} MiB)")
    print(f"# cpu per strip {per_strip:.1f} s -> one view {view_s / 60:.1f} min on one core; "
          f"32 views, 2 at a time: {32 * view_s / 2 / 3600:.2f} h")


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--planes", type=int, default=64)
    ap.add_argument("--radius", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--paper-view", action="store_true")
    ap.add_argument("--strips", type=int, default=2)
    ap.add_argument("--neighbours", type=int, default=4)
    ap.add_argument("--max-volume-mb", type=float, default=2048.0)
    a = ap.parse_args()
    if a.paper_view:
        if a.planes == 64:
            a.planes = 256
        paper_view(a)
        return
    ref, src, H = setup(a.size, a.planes)
    work = a.size * a.size * a.planes
    print(f"# cost volume {a.size}x{a.size} x {a.planes} planes, NCC window "
          f"{2 * a.radius + 1}x{2 * a.radius + 1}; {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, torch {torch.__version__}, warp {wp.__version__}")
    rows = []
    results = {}
    for box, label in ((True, "box-filtered NCC"), (False, "direct window NCC")):
        for threads in (1, 2):
            wc = WarpCost(ref, src, H, a.radius, threads, box)
            t, c = best_time(wc, a.repeat)
            results[f"warp{threads}{'box' if box else ''}"] = wc.result()
            rows.append((f"Warp CPU, {label}, {threads} thread(s)", t, c))
    rt, st, ht = (torch.from_numpy(x) for x in (ref, src, H))
    for threads in (1, 2):
        torch.set_num_threads(threads)

        def tfn():
            with torch.no_grad():
                w = warp_planes_torch(st, ht, a.size, a.size)
                results["torch"] = ncc_cost_torch(rt, w, a.radius, 0.005).numpy()

        rows.append((f"PyTorch (vectorised), {threads} thread(s)", *best_time(tfn, a.repeat)))
    g, w = results["warp2box"], results["torch"]
    both = (g >= 0) & (w >= 0)
    agree = float(np.mean((g >= 0) == (w >= 0)))
    err = float(np.abs(g[both] - w[both]).max()) if both.any() else float("nan")
    print(f"# agreement: defined-mask {100 * agree:.2f}%, max |cost diff| {err:.2e}")
    print("| implementation | wall (s) | Mpix*hyp/s | CPU (s) |")
    print("|---|---:|---:|---:|")
    for name, t, c in rows:
        print(f"| {name} | {t:.3f} | {work / t / 1e6:.1f} | {c:.3f} |")
    best_torch = min(t for n, t, _ in rows if n.startswith("PyTorch"))
    for name, t, _ in rows[:4]:
        print(f"# {name}: {best_torch / t:.2f}x the best PyTorch wall time")
    # One thread each: CPU time is not inflated by other processes on a shared machine.
    warp1 = next(c for n, _, c in rows if n.startswith("Warp CPU, box") and "1 thread" in n)
    torch1 = next(c for n, _, c in rows if n.startswith("PyTorch") and "1 thread" in n)
    print(f"# 1 thread, CPU time: box-filtered Warp {torch1 / warp1:.2f}x PyTorch")


if __name__ == "__main__":
    main()
