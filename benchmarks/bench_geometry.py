"""Geometry benchmark: one optimisation step at paper settings, Warp vs dense PyTorch on the CPU.

Run (from the repository root, venv active):

    python benchmarks/bench_geometry.py --steps 5 [--res 128 --grid 256 --raster 1024]
    python benchmarks/bench_geometry.py --kernels --steps 3    # per-kernel CPU profile only
    python benchmarks/bench_geometry.py --adam-ab --steps 8    # fused vs separate Adam only

Measures, in one run on one synthetic tile (a field of random boxes):

- our step with FlexiCubes (the method) and with marching cubes (the ablation), per part
  (Z-SDF, extraction, rasterization, losses, backward, Adam) and per FlexiCubes phase;
- the dense PyTorch reference of our FlexiCubes step (``o2g_warp.reference.tile_step``): the
  Z-SDF on all (res+1)^3 corners, FlexiCubes over all res^3 cubes with the same tables and
  weights, the same rasterization and losses, autograd, torch Adam (SparseAdam for the
  FlexiCubes weights), with 1 and with 2 torch threads;
- a dense PyTorch reference of the marching-cubes step: the Z-SDF on all (res+1)^3 corners,
  marching-cubes vertices by edge interpolation, the top-down rasterization (z-buffer by
  ``scatter_reduce``, barycentric interpolation), the same losses, autograd and torch Adam.
  Only the marching-cubes face table lookup is borrowed from Warp (its time is charged to the
  torch step);
- a wall estimate for a 1 km^2 scene at paper settings: 4 tiles x 2000 steps, two tiles at a
  time on the two cores, and the peak resident memory of this process.

Every figure is given as wall time and as process CPU time: the Warp steps and the 1-thread
torch steps run on one thread, so on a shared, overloaded machine the CPU time is the better
estimate of the wall time on an idle core (for the 2-thread row the CPU time is the sum over
both threads).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import time

import numpy as np
import torch
import warp as wp

from o2g_warp import warp_util
from o2g_warp.geometry.config import GeometryConfig
from o2g_warp.geometry.optimize import TileOptimizer, initial_heights
from o2g_warp.geometry.targets import height_target
from o2g_warp.geometry.zsdf import stencil_weights
from o2g_warp.reference.tile_step import TorchFlexiStep


def boxes_target(res: int, seed: int = 0, n_points: int = 3_000_000):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-1, 1, (n_points, 2))
    z = np.full(n_points, -0.8)
    for _ in range(40):
        c = rng.uniform(-0.9, 0.9, 2)
        half = rng.uniform(0.03, 0.15, 2)
        top = rng.uniform(-0.6, 0.8)
        inside = np.all(np.abs(xy - c) < half, axis=1)
        z[inside] = np.maximum(z[inside], top)
    return height_target(np.c_[xy, z], res)


# ------------------------------------------------------------------------------------------
# Dense PyTorch reference of the marching-cubes step
# ------------------------------------------------------------------------------------------
class TorchStep:
    """The ablation step written with torch ops (dense Z-SDF, MC vertices, raster, losses)."""

    def __init__(self, cfg: GeometryConfig, target: np.ndarray, valid: np.ndarray,
                 h0: np.ndarray) -> None:
        self.cfg = cfg
        self.H = torch.tensor(h0, dtype=torch.float32, requires_grad=True)
        self.opt = torch.optim.Adam([self.H], lr=cfg.lr)
        self.target = torch.tensor(target)
        self.valid = torch.tensor(valid > 0)
        n = cfg.extract_res + 1
        t = torch.linspace(-1.0, 1.0, n)
        self.gx, self.gy, self.gz = torch.meshgrid(t, t, t, indexing="ij")
        self.w = torch.tensor(stencil_weights(), dtype=torch.float32)
        self.parts: dict[str, float] = {}
        self.parts_cpu: dict[str, float] = {}
        self._c = 0.0
        self.checked = False

    def _lap(self, name: str, t0: float) -> float:
        now = time.perf_counter()
        self.parts[name] = self.parts.get(name, 0.0) + now - t0
        c = time.process_time()
        self.parts_cpu[name] = self.parts_cpu.get(name, 0.0) + c - self._c
        self._c = c
        return now

    def zsdf(self) -> torch.Tensor:
        """Eq. 5 on every corner: 3 x 3 stencil of bilinear samples, tanh, fixed softmax."""
        g = self.cfg.grid_res
        x, y, z = self.gx[:, :, 0], self.gy[:, :, 0], self.gz
        d = 2.0 / g
        s = torch.zeros_like(z)
        for u in (-1, 0, 1):
            for v in (-1, 0, 1):
                fa = (x + u * d + 1.0) * g / 2.0 - 0.5
                fb = (y + v * d + 1.0) * g / 2.0 - 0.5
                a0 = torch.floor(fa)
                b0 = torch.floor(fb)
                ta, tb = fa - a0, fb - b0
                a0, b0 = a0.long(), b0.long()
                ia, ia1 = a0.clamp(0, g - 1), (a0 + 1).clamp(0, g - 1)
                ib, ib1 = b0.clamp(0, g - 1), (b0 + 1).clamp(0, g - 1)
                H = self.H
                hj = ((1 - ta) * ((1 - tb) * H[ia, ib] + tb * H[ia, ib1])
                      + ta * ((1 - tb) * H[ia1, ib] + tb * H[ia1, ib1]))
                s = s + self.w[abs(u) + abs(v)] * torch.tanh(self.cfg.k * (z - hj[:, :, None]))
        return s

    def mc_vertices(self, s: torch.Tensor) -> tuple[torch.Tensor, np.ndarray]:
        """Vertices on crossing edges (Warp's vertex order) and Warp's face indices."""
        from warp.geometry import IsoSurfaceMarchingCubes

        n = s.shape[0]
        sd = s.detach()
        verts_all, ids = [], []
        for axis in range(3):
            a = sd.narrow(axis, 0, n - 1)
            b = sd.narrow(axis, 1, n - 1)
            cross = (a >= 0) != (b >= 0)
            full = torch.zeros((n, n, n), dtype=torch.bool)
            full.narrow(axis, 0, n - 1).copy_(cross)
            idx = torch.nonzero(full)
            flat = ((idx[:, 0] * n + idx[:, 1]) * n + idx[:, 2]) * 3 + axis
            ids.append(flat)
            off = torch.zeros(3, dtype=torch.long)
            off[axis] = 1
            j = idx + off
            sa = s[idx[:, 0], idx[:, 1], idx[:, 2]]
            sb = s[j[:, 0], j[:, 1], j[:, 2]]
            tt = ((0.0 - sa) / (sb - sa)).clamp(0.0, 1.0)
            pa = -1.0 + 2.0 * idx.float() / (n - 1)
            pb = -1.0 + 2.0 * j.float() / (n - 1)
            verts_all.append(pa + tt[:, None] * (pb - pa))
        order = torch.argsort(torch.cat(ids))
        verts = torch.cat(verts_all)[order]
        fw = wp.array(sd.numpy(), dtype=float, device="cpu")
        wv, tris = IsoSurfaceMarchingCubes.extract(fw, 0.0, lower=(-1.0, -1.0, -1.0),
                                                   upper=(1.0, 1.0, 1.0))
        if not self.checked:  # the face indices refer to Warp's vertex order: same as ours?
            err = np.abs(wv.numpy() - verts.detach().numpy()).max()
            assert err < 1e-4, f"torch MC vertices differ from Warp's by {err}"
            self.checked = True
        return verts, tris.numpy().reshape(-1, 3).astype(np.int64)

    def raster(self, v: torch.Tensor, f: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Top-down z-buffer (non-differentiable) then differentiable interpolation."""
        r = self.cfg.raster_res
        with torch.no_grad():
            p = (v[:, :2] + 1.0) * 0.5 * r
            a, b, c = p[f[:, 0]], p[f[:, 1]], p[f[:, 2]]
            area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (
                c[:, 0] - a[:, 0])
            keep = area.abs() > 1e-9
            fi = torch.nonzero(keep).squeeze(1)
            a, b, c, area = a[fi], b[fi], c[fi], area[fi]
            lo = torch.ceil(torch.minimum(torch.minimum(a, b), c) - 0.5).long()
            span = r // self.cfg.extract_res + 2  # an MC triangle lies in one cube
            du, dv = torch.meshgrid(torch.arange(span), torch.arange(span), indexing="ij")
            pu = lo[:, None, 0] + du.reshape(1, -1)
            pv = lo[:, None, 1] + dv.reshape(1, -1)
            cx, cy = pu + 0.5, pv + 0.5

            def ef(p0, p1, x, y):
                return (p1[:, None, 0] - p0[:, None, 0]) * (y - p0[:, None, 1]) - (
                    p1[:, None, 1] - p0[:, None, 1]) * (x - p0[:, None, 0])

            w0 = ef(b, c, cx, cy) / area[:, None]
            w1 = ef(c, a, cx, cy) / area[:, None]
            w2 = 1 - w0 - w1
            z = v[:, 2][f[fi]]
            zz = w0 * z[:, 0:1] + w1 * z[:, 1:2] + w2 * z[:, 2:3]
            ok = (w0 >= -1e-6) & (w1 >= -1e-6) & (w2 >= -1e-6) & (pu >= 0) & (pu < r) & (
                pv >= 0) & (pv < r)
            pix = (pu * r + pv)[ok]
            zs = zz[ok]
            tri = fi[:, None].expand_as(pu)[ok]
            zbuf = torch.full((r * r,), -1e30).scatter_reduce(0, pix, zs, "amax")
            win = zs >= zbuf[pix]
            tri_id = torch.full((r * r,), -1, dtype=torch.long)
            tri_id[pix[win]] = tri[win]
        cov = tri_id >= 0
        pid = torch.nonzero(cov).squeeze(1)
        ft = f[tri_id[pid]]
        pa, pb, pc = v[ft[:, 0]], v[ft[:, 1]], v[ft[:, 2]]
        u = (pid // r).float() + 0.5
        w = (pid % r).float() + 0.5
        A = (pa[:, :2] + 1.0) * 0.5 * r
        B = (pb[:, :2] + 1.0) * 0.5 * r
        C = (pc[:, :2] + 1.0) * 0.5 * r

        def ef2(p0, p1, x, y):
            return (p1[:, 0] - p0[:, 0]) * (y - p0[:, 1]) - (p1[:, 1] - p0[:, 1]) * (x - p0[:, 0])

        ar = ef2(A, B, C[:, 0], C[:, 1])
        b0 = ef2(B, C, u, w) / ar
        b1 = ef2(C, A, u, w) / ar
        hz = b0 * pa[:, 2] + b1 * pb[:, 2] + (1 - b0 - b1) * pc[:, 2]
        height = torch.full((r * r,), -1.0).index_put((pid,), hz)
        nrm = torch.linalg.cross(pb - pa, pc - pa)
        nrm = nrm * torch.sign(nrm[:, 2:3] + 1e-30)
        nrm = nrm / nrm.norm(dim=1, keepdim=True)
        normal = torch.zeros((r * r, 3)).index_put((pid,), nrm)
        normal[~cov, 2] = 1.0
        return height.reshape(r, r), normal.reshape(r, r, 3), cov.reshape(r, r)

    def losses(self, v, f, height, normal, cov) -> torch.Tensor:
        cfg = self.cfg
        lh = (height - self.target).abs()[self.valid].mean()
        nsum = torch.zeros_like(v)
        cnt = torch.zeros(v.shape[0])
        for i, (j, k) in enumerate(((1, 2), (0, 2), (0, 1))):
            nsum = nsum.index_add(0, f[:, i], v[f[:, j]] + v[f[:, k]])
            cnt = cnt.index_add(0, f[:, i], torch.full((f.shape[0],), 2.0))
        used = cnt > 0
        lap = ((v[used] - nsum[used] / cnt[used, None]) ** 2).sum(1).sum() / v.shape[0]
        r = cfg.raster_res
        dx = torch.sqrt(((normal[1:] - normal[:-1]) ** 2).sum(-1) + 1e-10) * (cov[1:] & cov[:-1])
        dy = torch.sqrt(((normal[:, 1:] - normal[:, :-1]) ** 2).sum(-1) + 1e-10) * (
            cov[:, 1:] & cov[:, :-1])
        tv = (dx.sum() + dy.sum()) / (r * (r - 1))
        return lh + cfg.w_lap * lap + cfg.w_nrm * tv

    def step(self) -> None:
        t = time.perf_counter()
        self._c = time.process_time()
        self.opt.zero_grad()
        s = self.zsdf()
        t = self._lap("sdf", t)
        v, f_np = self.mc_vertices(s)
        f = torch.from_numpy(f_np)
        t = self._lap("extract", t)
        height, normal, cov = self.raster(v, f)
        t = self._lap("raster", t)
        loss = self.losses(v, f, height, normal, cov)
        t = self._lap("losses", t)
        loss.backward()
        t = self._lap("backward", t)
        self.opt.step()
        self._lap("adam", t)


def time_warp(cfg: GeometryConfig, target, valid, steps: int) -> dict:
    opt = TileOptimizer(cfg, target, valid)
    first = opt.step()  # compile / warm caches; the loss of the first step is kept
    opt.part_seconds = dict.fromkeys(opt.part_seconds, 0.0)
    opt.part_cpu_seconds = dict.fromkeys(opt.part_cpu_seconds, 0.0)
    fc_laps: dict[str, float] = {}
    t0 = time.perf_counter()
    c0 = time.process_time()
    for _ in range(steps):
        opt.step()
        fc = getattr(getattr(opt.extractor, "_fc", None), "last_timings", {})
        for k, v in fc.items():
            fc_laps[k] = fc_laps.get(k, 0.0) + v
    wall = (time.perf_counter() - t0) / steps
    cpu = (time.process_time() - c0) / steps
    m = opt.mesh()
    return {"step_s": wall, "step_cpu_s": cpu,
            "parts_s": {k: v / steps for k, v in opt.part_seconds.items()},
            "parts_cpu_s": {k: v / steps for k, v in opt.part_cpu_seconds.items()},
            "flexicubes_phases_s": {k: v / steps for k, v in fc_laps.items()},
            "triangles": m.num_triangles, "first_step_terms": first}


def time_torch_fc(cfg: GeometryConfig, target, valid, steps: int, threads: int) -> dict:
    """The dense torch FlexiCubes step, ``threads`` torch threads, one warm-up step."""
    torch.set_num_threads(threads)
    ts = TorchFlexiStep(cfg, target, valid, initial_heights(target, valid, cfg.grid_res))
    first = ts.step()
    ts.part_seconds = dict.fromkeys(ts.part_seconds, 0.0)
    ts.part_cpu_seconds = dict.fromkeys(ts.part_cpu_seconds, 0.0)
    t0 = time.perf_counter()
    c0 = time.process_time()
    for _ in range(steps):
        ts.step()
    out = {"step_s": (time.perf_counter() - t0) / steps,
           "step_cpu_s": (time.process_time() - c0) / steps,
           "parts_s": {k: v / steps for k, v in ts.part_seconds.items()},
           "parts_cpu_s": {k: v / steps for k, v in ts.part_cpu_seconds.items()},
           "triangles": int(ts.last["faces"].shape[0]), "threads": threads,
           "first_step_terms": first}
    torch.set_num_threads(1)
    return out


def time_merge_and_atlas(cfg: GeometryConfig, workers: int = 2) -> dict:
    """Merge + atlas of a 2 x 2 tile scene of 1 km^2 at paper settings (no optimisation)."""
    from o2g_warp.geometry.atlas import build_atlas
    from o2g_warp.geometry.merge import merge_tiles
    from o2g_warp.geometry.tiles import plan_tiles

    tiles = plan_tiles((-500.0, -500.0, 500.0, 500.0), (0.0, 120.0), 2, cfg.overlap, cfg.z_pad)
    heights = []
    for i, _ in enumerate(tiles):
        t, v = boxes_target(cfg.raster_res, seed=10 + i, n_points=1_000_000)
        heights.append(initial_heights(t, v, cfg.grid_res))
    t0, c0 = time.perf_counter(), time.process_time()
    m = merge_tiles(tiles, heights, cfg.k, cfg.extract_res, 2)
    t1, c1 = time.perf_counter(), time.process_time()
    ch0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    at = build_atlas(m.vertices, m.faces, m.face_tile, workers=workers)
    ch1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t2, c2 = time.perf_counter(), time.process_time()
    child = (ch1.ru_utime + ch1.ru_stime) - (ch0.ru_utime + ch0.ru_stime)
    return {"faces": len(m.faces), "merge_s": t1 - t0, "merge_cpu_s": c1 - c0,
            "atlas_s": t2 - t1, "atlas_cpu_s_all_processes": (c2 - c1) + child,
            "atlas_workers": workers, "atlas_vertices": len(at.vertices)}


def time_flat_decimation(cfg: GeometryConfig, tol: float) -> dict:
    """Merge of the 1 km^2 2 x 2 scene without and with the flat-region decimation."""
    import trimesh

    from o2g_warp.geometry.merge import merge_tiles
    from o2g_warp.geometry.tiles import plan_tiles

    tiles = plan_tiles((-500.0, -500.0, 500.0, 500.0), (0.0, 120.0), 2, cfg.overlap, cfg.z_pad)
    heights = []
    for i, _ in enumerate(tiles):
        t, v = boxes_target(cfg.raster_res, seed=10 + i, n_points=1_000_000)
        heights.append(initial_heights(t, v, cfg.grid_res))
    out: dict = {"flat_tol_m": tol}
    for name, ft in (("plain", 0.0), ("flat", tol)):
        t0, c0 = time.perf_counter(), time.process_time()
        m = merge_tiles(tiles, heights, cfg.k, cfg.extract_res, 2, True, ft)
        out[name] = {"faces": len(m.faces), "merge_s": time.perf_counter() - t0,
                     "merge_cpu_s": time.process_time() - c0,
                     "watertight": bool(trimesh.Trimesh(m.vertices, m.faces,
                                                        process=False).is_watertight)}
    return out


def profile_kernels(cfg: GeometryConfig, target, valid, steps: int) -> dict:
    """CPU ms per step of every Warp kernel of our step (adjoint launches marked " ADJ").

    Wraps ``wp.launch`` (Warp's CPU launches return when the kernel is done) for ``steps``
    steps after two warm-up steps.
    """
    opt = TileOptimizer(cfg, target, valid)
    opt.step()
    opt.step()
    ms: dict[str, float] = {}
    calls: dict[str, int] = {}
    launch = wp.launch

    def timed_launch(kernel, *a, **kw):
        c0 = time.process_time()
        r = launch(kernel, *a, **kw)
        key = kernel.key + (" ADJ" if kw.get("adjoint") else "")
        ms[key] = ms.get(key, 0.0) + (time.process_time() - c0) * 1e3 / steps
        calls[key] = calls.get(key, 0) + 1
        return r

    wp.launch = timed_launch
    try:
        c0 = time.process_time()
        for _ in range(steps):
            opt.step()
        step_ms = (time.process_time() - c0) * 1e3 / steps
    finally:
        wp.launch = launch
    return {"step_cpu_ms": step_ms, "kernels_cpu_ms": sum(ms.values()),
            "launches_per_step": sum(calls.values()) / steps,
            "per_kernel_cpu_ms": dict(sorted(ms.items(), key=lambda kv: -kv[1]))}


def adam_ab(cfg: GeometryConfig, target, valid, steps: int) -> dict:
    """Fused sparse Adam + gradient clearing (one launch) vs three Adam and three clearing
    launches, two optimisers in one process, alternating; parameters compared bit for bit.
    """
    new = TileOptimizer(cfg, target, valid)
    old = TileOptimizer(cfg, target, valid)
    fb = old.forward_backward

    def fb_separate():
        terms, m = fb()
        if m is not None:
            m.in_cubes = None  # the step falls back to the separate launches
        return terms, m

    old.forward_backward = fb_separate
    cpu = {"old": 0.0, "new": 0.0}
    identical = True
    for i in range(steps + 1):
        order = (("old", old), ("new", new)) if i % 2 == 0 else (("new", new), ("old", old))
        for name, opt in order:
            c0 = time.process_time()
            opt.step()
            if i > 0:  # step 0 compiles
                cpu[name] += time.process_time() - c0
        identical &= all(np.array_equal(a.numpy(), b.numpy())
                         for a, b in zip(old.params, new.params, strict=True))
        if i == 0:
            for opt in (old, new):
                opt.part_cpu_seconds = dict.fromkeys(opt.part_cpu_seconds, 0.0)
    return {"step_cpu_s_separate": cpu["old"] / steps, "step_cpu_s_fused": cpu["new"] / steps,
            "adam_cpu_s_separate": old.part_cpu_seconds["adam"] / steps,
            "adam_cpu_s_fused": new.part_cpu_seconds["adam"] / steps,
            "parameters_identical": bool(identical)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--grid", type=int, default=256)
    ap.add_argument("--raster", type=int, default=1024)
    ap.add_argument("--skip-torch", action="store_true")
    ap.add_argument("--skip-mc", action="store_true", help="skip both marching-cubes rows")
    ap.add_argument("--skip-steps", action="store_true", help="skip the step timings")
    ap.add_argument("--flat-tol", type=float, default=0.0,
                    help="also time the flat-region decimation of the 1 km^2 merge (metres)")
    ap.add_argument("--merge", action="store_true",
                    help="also time merge + atlas of a 1 km^2 2 x 2 scene")
    ap.add_argument("--kernels", action="store_true",
                    help="only the per-kernel CPU profile of our step")
    ap.add_argument("--adam-ab", action="store_true",
                    help="only fused vs separate sparse-Adam launches, alternating")
    args = ap.parse_args()
    warp_util.init()
    torch.set_num_threads(1)
    cfg = GeometryConfig(grid_res=args.grid, extract_res=args.res, raster_res=args.raster)
    target, valid = boxes_target(cfg.raster_res)
    out: dict = {"load_average_start": list(os.getloadavg()),
                 "settings": {"grid_res": cfg.grid_res, "extract_res": cfg.extract_res,
                              "raster_res": cfg.raster_res, "steps_timed": args.steps}}
    if args.flat_tol > 0:
        out["flat_decimation_1km2"] = time_flat_decimation(cfg, args.flat_tol)
        print(json.dumps(out["flat_decimation_1km2"], indent=1), flush=True)
    if args.kernels or args.adam_ab:
        fn = profile_kernels if args.kernels else adam_ab
        out["kernels" if args.kernels else "adam_ab"] = fn(cfg, target, valid, args.steps)
        out["load_average_end"] = list(os.getloadavg())
        print(json.dumps(out, indent=1))
        return
    if args.skip_steps:
        print("JSON", json.dumps(out))
        return
    out["warp_flexicubes"] = time_warp(cfg, target, valid, args.steps)
    print(json.dumps(out["warp_flexicubes"], indent=1), flush=True)
    if not args.skip_torch:
        for threads in (1, 2):
            key = f"torch_flexicubes_{threads}t"
            out[key] = time_torch_fc(cfg, target, valid, args.steps, threads)
            print(json.dumps(out[key], indent=1), flush=True)
            for k in ("step_s", "step_cpu_s"):
                out[f"speedup_fc_step_{threads}t_{k}"] = (out[key][k]
                                                          / out["warp_flexicubes"][k])
    mc_cfg = dataclasses.replace(cfg, extractor="mc", learn_weights=False)
    if not args.skip_mc:
        out["warp_mc"] = time_warp(mc_cfg, target, valid, args.steps)
        print(json.dumps(out["warp_mc"], indent=1), flush=True)
    if not args.skip_torch and not args.skip_mc:
        ts = TorchStep(mc_cfg, target, valid, initial_heights(target, valid, cfg.grid_res))
        ts.step()
        ts.parts, ts.parts_cpu = {}, {}
        t0 = time.perf_counter()
        c0 = time.process_time()
        for _ in range(args.steps):
            ts.step()
        out["torch_mc"] = {"step_s": (time.perf_counter() - t0) / args.steps,
                           "step_cpu_s": (time.process_time() - c0) / args.steps,
                           "parts_s": {k: v / args.steps for k, v in ts.parts.items()},
                           "parts_cpu_s": {k: v / args.steps for k, v in ts.parts_cpu.items()}}
        out["speedup_mc_step"] = out["torch_mc"]["step_s"] / out["warp_mc"]["step_s"]
        out["speedup_mc_step_cpu"] = (out["torch_mc"]["step_cpu_s"]
                                      / out["warp_mc"]["step_cpu_s"])
        print(json.dumps(out["torch_mc"], indent=1), flush=True)
    # 1 km^2 at paper settings: 4 tiles x 2000 steps, two tiles at a time (one per core).
    if args.merge:
        out["merge_atlas_1km2"] = time_merge_and_atlas(cfg)
        print(json.dumps(out["merge_atlas_1km2"], indent=1), flush=True)
    # CPU seconds per step = the wall of a step on an otherwise idle core.
    for key in ("step_s", "step_cpu_s"):
        per_step = out["warp_flexicubes"][key]
        out[f"estimate_1km2_paper_min_from_{key}"] = 4 * 2000 * per_step / 2 / 60.0
    out["load_average_end"] = list(os.getloadavg())
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(json.dumps({k: v for k, v in out.items() if not isinstance(v, dict)}, indent=1))
    print("JSON", json.dumps(out))


if __name__ == "__main__":
    main()
