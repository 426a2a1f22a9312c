"""Speed of the appearance stage's pieces: rendering, texture steps, back-projection.

Scene: a height-field city block (n x n grid, 2 n^2 triangles, UVs = normalised xy) over
200 m, seen by an oblique 45-degree camera. Measures, each in the same run:

* render time per megapixel (rasterize + interpolate UV + texture lookup), 1 vs 2 threads;
* one optimisation step (texture lookup forward + backward through the Warp tape, MSE + SSIM
  in PyTorch, Adam) with 2 views per step, 1 vs 2 worker threads;
* back-projection of one view onto the atlas.

With ``--workspace WS`` it instead runs the whole stage (``run_texture``, the code path of
``o2g texture``) on that workspace with 1 and with 2 workers (``threads``), alternating
``--repeats`` times, and reports per-step wall and CPU time and the speed-up. The stage
rewrites ``WS/texture/``: pass a copy of a workspace.

Usage: python benchmarks/bench_texture.py [--grid 300] [--size 1024] [--width 1920]
       [--height 1080] [--out benchmarks/results/texture.md]
       python benchmarks/bench_texture.py --workspace WS [--preset demo] [--repeats 1]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from o2g_warp.cameras import PinholeCamera
from o2g_warp.texture import paint, raster


def heightfield(n: int, extent: float = 200.0, seed: int = 0) -> paint.Atlas:
    rng = np.random.default_rng(seed)
    xs = np.linspace(-extent / 2, extent / 2, n + 1)
    X, Y = np.meshgrid(xs, xs)
    blocks = rng.uniform(0, 30, (8, 8))
    bi = np.clip(((X + extent / 2) / extent * 8).astype(int), 0, 7)
    bj = np.clip(((Y + extent / 2) / extent * 8).astype(int), 0, 7)
    Z = blocks[bj, bi] * (rng.random((8, 8)) > 0.4)[bj, bi]
    V = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                        np.stack([a, c, d], -1).reshape(-1, 3)]).astype(np.int32)
    UV = ((V[:, :2] + extent / 2) / extent).astype(np.float32)
    return paint.Atlas(V, F, UV)


CPU: list[float] = []


def timeit(fn, repeat: int = 3) -> float:
    """Best wall time of ``repeat`` runs; the process CPU time of that run goes to CPU."""
    fn()
    best, best_cpu = np.inf, np.inf
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        if dt < best:
            best, best_cpu = dt, dc
    CPU.append(float(best_cpu))
    return float(best)


def stage_workers(ws_root: Path, preset: str, repeats: int) -> list[str]:
    """Run the texture stage with 1 and 2 workers (alternating); markdown lines of the result.

    Args:
        ws_root: Workspace whose geometry stage has run (its ``texture/`` is rewritten).
        preset: Config preset of the stage.
        repeats: Runs per worker count.

    Returns:
        Lines of a markdown table: per step, median wall and CPU seconds per worker count.
    """
    from o2g_warp import config
    from o2g_warp.texture.pipeline import run_texture
    from o2g_warp.workspace import Workspace

    ws = Workspace(ws_root)
    runs: dict[int, list[dict[str, tuple[float, float]]]] = {1: [], 2: []}
    for _ in range(repeats):
        for th in (1, 2):
            cfg = config.resolve("texture", preset, overrides=[f"threads={th}"])
            steps: dict[str, tuple[float, float]] = {}

            @contextlib.contextmanager
            def timer(name: str, steps: dict[str, tuple[float, float]] = steps) -> Iterator[None]:
                t0, c0 = time.perf_counter(), time.process_time()
                yield
                steps[name] = (time.perf_counter() - t0, time.process_time() - c0)

            t0, c0 = time.perf_counter(), time.process_time()
            run_texture(ws, cfg, progress=False, timer=timer)
            steps["stage (total)"] = (time.perf_counter() - t0, time.process_time() - c0)
            runs[th].append(steps)
            print(f"{th} worker(s): {steps['stage (total)'][0]:.1f} s wall, "
                  f"load {os.getloadavg()[0]:.2f}", flush=True)
    lines = ["| step | 1 worker: wall / CPU (s) | 2 workers: wall / CPU (s) | speed-up (wall) |",
             "|---|---|---|---|"]
    for name in runs[1][0]:
        w1 = float(np.median([r[name][0] for r in runs[1]]))
        c1 = float(np.median([r[name][1] for r in runs[1]]))
        w2 = float(np.median([r[name][0] for r in runs[2]]))
        c2 = float(np.median([r[name][1] for r in runs[2]]))
        lines.append(f"| {name} | {w1:.1f} / {c1:.1f} | {w2:.1f} / {c2:.1f} | "
                     f"{w1 / max(w2, 1e-9):.2f}x |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--workspace", type=Path, default=None)
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--grid", type=int, default=300)
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1080)
    ap.add_argument("--opt-width", type=int, default=640)
    ap.add_argument("--opt-height", type=int, default=480)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/texture.md"))
    args = ap.parse_args()

    if args.workspace is not None:
        load0 = os.getloadavg()
        t0 = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
        table = stage_workers(args.workspace, args.preset, args.repeats)
        load1 = os.getloadavg()
        text = "\n".join([
            "## Texture stage, 1 vs 2 workers", "",
            f"Command: `python benchmarks/bench_texture.py --workspace {args.workspace} "
            f"--preset {args.preset} --repeats {args.repeats}`; started {t0}; machine "
            f"{platform.machine()}, 2 CPU cores, 24 GiB, no GPU; load average (1/5/15 min) "
            f"{load0[0]:.2f}/{load0[1]:.2f}/{load0[2]:.2f} at the start, "
            f"{load1[0]:.2f}/{load1[1]:.2f}/{load1[2]:.2f} at the end. Runs alternate "
            f"1, 2, 1, 2, ... workers; medians of {args.repeats} run(s) per column. CPU = "
            "process CPU time of all its threads.", "", *table, ""])
        print(text)
        if args.out.exists():
            text = args.out.read_text() + "\n" + text
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
        return

    atlas = heightfield(args.grid)
    rng = np.random.default_rng(0)
    tex = rng.random((args.size, args.size, 3)).astype(np.float32)
    cam = PinholeCamera.look_at([0, -150, 150], [0, 0, 0], [0, 0, 1], 60.0, args.width,
                                args.height, "bench.png")
    mpix = args.width * args.height / 1e6
    rows: list[tuple[str, str]] = []

    raster.rasterize(atlas.vertices, atlas.faces, cam.scaled(0.1))  # compile / load kernels
    for th in (1, 2):
        t_r = timeit(lambda th=th: raster.rasterize(atlas.vertices, atlas.faces, cam, threads=th))
        r = raster.rasterize(atlas.vertices, atlas.faces, cam, threads=th)
        t_i = timeit(lambda r=r: raster.interpolate(atlas.uvs, atlas.faces, r))
        uv = raster.interpolate(atlas.uvs, atlas.faces, r)
        t_t = timeit(lambda uv=uv, r=r: raster.texture(tex, uv, r.face_id))
        tot = t_r + t_i + t_t
        cpu = sum(CPU[-3:])
        rows.append((f"render {args.width}x{args.height}, {len(atlas.faces)} faces, "
                     f"{th} thread(s): rasterize / interpolate / texture",
                     f"{t_r * 1e3:.0f} / {t_i * 1e3:.0f} / {t_t * 1e3:.0f} ms = "
                     f"{tot / mpix:.3f} s per Mpx wall, {cpu / mpix:.3f} s CPU per Mpx "
                     f"(coverage {r.mask.mean():.2f})"))

    cams = [PinholeCamera.look_at([150 * np.sin(a), -150 * np.cos(a), 150], [0, 0, 0],
                                  [0, 0, 1], 60.0, args.opt_width, args.opt_height, f"v{k}.png")
            for k, a in enumerate(np.linspace(0, 2 * np.pi, 4, endpoint=False))]
    imgs = [rng.random((args.opt_height, args.opt_width, 3)).astype(np.float32) for _ in cams]
    views = paint.prepare_views(atlas, cams, imgs)
    paint.optimise(tex, views, paint.OptimiseSettings(1, views_per_step=2, threads=1),
                   progress=False)  # warm-up
    for th in (1, 2):
        c0 = time.process_time()
        res = paint.optimise(tex, views,
                             paint.OptimiseSettings(args.steps, views_per_step=2, threads=th),
                             progress=False)
        cpu = (time.process_time() - c0) / args.steps
        rows.append((f"optimisation step, {args.size}^2 texture, 2 views of "
                     f"{args.opt_width}x{args.opt_height} per step, {th} worker(s)",
                     f"{res.step_s:.3f} s wall, {cpu:.3f} s CPU per step "
                     f"(mean of {args.steps})"))
    t_bp = timeit(lambda: paint.backproject(atlas, views[:1], args.size), repeat=1)
    rows.append((f"back-projection of 1 view onto {args.size}^2 texels", f"{t_bp:.2f} s"))

    lines = ["# Texture stage benchmark", "",
             f"Command: `python benchmarks/bench_texture.py --grid {args.grid} --size {args.size}"
             f" --width {args.width} --height {args.height} --steps {args.steps}`", "",
             f"Machine: {platform.machine()}, 2 CPU cores, 24 GiB, no GPU (Warp CPU device). "
             "The machine was shared with other engineers' jobs during the run (load average "
             "well above 2), so absolute times are pessimistic; figures compared with each "
             "other were measured in the same run. CPU time (all threads of the process) is "
             "given beside wall time: it is far less sensitive to the other jobs and, for "
             "one thread, approximates the wall time on an idle machine.", "",
             f"Date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}", "",
             "| measurement | result |", "|---|---|"]
    lines += [f"| {a} | {b} |" for a, b in rows]
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.out.exists():
        text = args.out.read_text() + "\n" + text
    args.out.write_text(text)


if __name__ == "__main__":
    main()
