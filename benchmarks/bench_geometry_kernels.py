"""Per-kernel timing of the Z-SDF and FlexiCubes kernels against their dense PyTorch twins.

Run:  python benchmarks/bench_geometry_kernels.py [--res 128] [--grid 256] [--repeat 7]

One tile at paper settings (G = 256 heights, 128^3 extraction grid, k = 80) with a city-like
height field; forward and backward of each part, Warp (one CPU core per launch) vs the dense
torch reference (every corner and every cube) with 1 and 2 torch threads, all in one run.
Also the throughput of two tiles in two threads (the stage's layout). Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import threading
import time

import numpy as np
import torch
import warp as wp

from o2g_warp import warp_util
from o2g_warp.geometry.flexicubes import FlexiCubes
from o2g_warp.geometry.zsdf import ZSDF
from o2g_warp.reference.flexicubes import flexicubes_torch
from o2g_warp.reference.zsdf import zsdf_dense_torch


def city_heights(g: int, seed: int = 0) -> np.ndarray:
    """Ground with noise plus 30 box buildings of random size and height (normalised)."""
    rng = np.random.default_rng(seed)
    h = np.full((g, g), -0.6, np.float32) + rng.normal(0, 0.004, (g, g)).astype(np.float32)
    for _ in range(30):
        a, b = rng.integers(0, g - 30, 2)
        w, d = rng.integers(8, 30, 2)
        h[a:a + w, b:b + d] = rng.uniform(-0.4, 0.6)
    return h


def timed(fn, repeat: int) -> tuple[float, float]:
    """(wall, CPU) seconds of ``fn()``, each the minimum over ``repeat`` runs after a warm-up.

    CPU time is this thread's (``time.thread_time``): what the work costs on one core, robust
    to other processes competing for the cores (this machine is shared).
    """
    fn()
    wall, cpu = [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        c0 = time.thread_time()
        fn()
        cpu.append(time.thread_time() - c0)
        wall.append(time.perf_counter() - t0)
    return min(wall), min(cpu)


def warp_parts(h: np.ndarray, res: int, repeat: int) -> dict[str, tuple[float, float]]:
    zs = ZSDF(grid_res=h.shape[0], k=80.0)
    fc = FlexiCubes(res)
    hw = wp.array(h, dtype=float, requires_grad=True)
    out: dict[str, tuple[float, float]] = {}
    state: dict = {}

    def sdf_fwd() -> None:
        state["t1"] = wp.Tape()
        with state["t1"]:
            state["s"] = zs.evaluate_grid(hw, res, close_boundary=True)

    def fc_fwd() -> None:
        state["t2"] = wp.Tape()
        with state["t2"]:
            state["m"] = fc.extract(state["s"], training=True)

    def fc_bwd() -> None:
        m = state["m"]
        state["s"].grad.zero_()
        state["t2"].backward(grads={m.vertices: state["gv"], m.reg: state["gr"]})

    def sdf_bwd() -> None:
        hw.grad.zero_()
        state["t1"].backward()

    out["zsdf forward"] = timed(sdf_fwd, repeat)
    sdf_fwd()
    out["flexicubes forward"] = timed(fc_fwd, repeat)
    laps = []
    for _ in range(repeat):
        fc_fwd()
        laps.append(dict(fc.last_timings))
    for k in laps[0]:
        vals = [lp[k] for lp in laps]
        out[f"  flexicubes {k} (wall only)"] = (min(vals), statistics.median(vals))
    m = state["m"]
    rng = np.random.default_rng(0)
    state["gv"] = wp.array(rng.normal(size=(m.num_vertices, 3)).astype(np.float32),
                           dtype=wp.vec3)
    state["gr"] = wp.array([1.0], dtype=float)
    out["flexicubes backward"] = timed(fc_bwd, repeat)
    out["zsdf backward"] = timed(sdf_bwd, repeat)

    def step() -> None:
        sdf_fwd()
        fc_fwd()
        mm = state["m"]
        gv = wp.zeros(mm.num_vertices, dtype=wp.vec3)
        gv.fill_(wp.vec3(0.1, 0.2, 0.3))
        state["t2"].backward(grads={mm.vertices: gv, mm.reg: state["gr"]})
        state["t1"].backward()

    out["total (fwd + bwd)"] = timed(step, repeat)
    out["_mesh"] = (float(m.num_vertices), float(m.num_triangles))
    out["_active"] = (float(m.extra["active_cubes"]), float(res ** 3))
    return out


def torch_parts(h: np.ndarray, res: int, repeat: int, threads: int) -> dict:
    torch.set_num_threads(threads)
    out: dict[str, tuple[float, float]] = {}
    state: dict = {}
    th = torch.tensor(h, requires_grad=True)

    def sdf_fwd() -> None:
        state["s"] = zsdf_dense_torch(th, res, k=80.0, close_boundary=True)

    def fc_fwd() -> None:
        state["sd"] = state["s"].detach().requires_grad_(True)
        state["v"], state["f"], state["r"] = flexicubes_torch(state["sd"], res, training=True)

    def fc_bwd() -> None:
        ((state["v"] * state["gv"]).sum() + state["r"]).backward(retain_graph=True)

    def sdf_bwd() -> None:
        th.grad = None
        state["s"].backward(state["gs"], retain_graph=True)

    out["zsdf forward"] = timed(sdf_fwd, repeat)
    sdf_fwd()
    out["flexicubes forward"] = timed(fc_fwd, repeat)
    fc_fwd()
    state["gv"] = torch.randn_like(state["v"])
    out["flexicubes backward"] = timed(fc_bwd, repeat)
    state["gs"] = torch.randn_like(state["s"])
    out["zsdf backward"] = timed(sdf_bwd, repeat)

    def step() -> None:
        th.grad = None
        s = zsdf_dense_torch(th, res, k=80.0, close_boundary=True)
        v, _, r = flexicubes_torch(s, res, training=True)
        ((v * 0.1).sum() + r).backward()

    out["total (fwd + bwd)"] = timed(step, repeat)
    return out


def two_tiles(h: np.ndarray, res: int, steps: int) -> float:
    """Seconds per step per tile with two tiles stepped in two threads."""
    zs = ZSDF(grid_res=h.shape[0], k=80.0)

    def run(seed: int, out: list) -> None:
        fc = FlexiCubes(res)
        hw = wp.array(np.roll(h, seed * 17, axis=0), dtype=float, requires_grad=True)
        t0 = time.perf_counter()
        for _ in range(steps):
            tape = wp.Tape()  # Warp has one active tape per process: pass it explicitly
            s = zs.evaluate_grid(hw, res, close_boundary=True, tape=tape)
            m = fc.extract(s, training=True, tape=tape)
            gv = wp.zeros(m.num_vertices, dtype=wp.vec3)
            gv.fill_(wp.vec3(0.1, 0.2, 0.3))
            tape.backward(grads={m.vertices: gv, m.reg: wp.array([1.0], dtype=float)})
        out.append(time.perf_counter() - t0)

    res_t: list[float] = []
    ths = [threading.Thread(target=run, args=(i, res_t)) for i in range(2)]
    t0 = time.perf_counter()
    for t in ths:
        t.start()
    for t in ths:
        t.join()
    return (time.perf_counter() - t0) / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--grid", type=int, default=256)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--tile-steps", type=int, default=10)
    args = ap.parse_args()
    warp_util.init()
    h = city_heights(args.grid)
    w = warp_parts(h, args.res, args.repeat)
    t1 = torch_parts(h, args.res, max(3, args.repeat // 2), 1)
    t2 = torch_parts(h, args.res, max(3, args.repeat // 2), 2)
    pair = two_tiles(h, args.res, args.tile_steps)
    nv, nt = w.pop("_mesh")
    na, nc = w.pop("_active")
    print(f"# geometry kernels, G = {args.grid}, res = {args.res}, k = 80 "
          f"({platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"warp {wp.__version__})\n")
    print(f"mesh: {int(nv)} vertices, {int(nt)} triangles; active cubes {int(na)} of "
          f"{int(nc)} ({100 * na / nc:.1f} %)\n")
    print("| part | Warp wall / CPU (ms) | torch 1 thread wall / CPU (ms) | torch 2 threads "
          "wall (ms) | speed-up (CPU, vs torch 1 thread) |")
    print("|---|---|---|---|---|")
    for k, (mn, cp) in w.items():
        a = t1.get(k)
        b = t2.get(k)
        if "wall only" in k:
            print(f"| {k} | {1e3 * mn:.1f} | | | |")
            continue
        sp = f"{a[1] / cp:.1f}x" if a else ""
        print(f"| {k} | {1e3 * mn:.1f} / {1e3 * cp:.1f} | "
              f"{'' if a is None else f'{1e3 * a[0]:.0f} / {1e3 * a[1]:.0f}'} | "
              f"{'' if b is None else f'{1e3 * b[0]:.0f}'} | {sp} |")
    print(f"\ntwo tiles in two threads (own tapes): {1e3 * pair:.0f} ms wall per step of the "
          f"pair ({args.tile_steps} steps)")


if __name__ == "__main__":
    main()
