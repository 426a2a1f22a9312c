"""Dense PyTorch reference of one optimisation step of ``TileOptimizer`` (the speed yardstick).

The same step as :meth:`o2g_warp.geometry.optimize.TileOptimizer.step` with FlexiCubes,
written with torch ops and differentiated by autograd:

1. Z-SDF (eq. 5) on all ``(res + 1)^3`` corners (:func:`.zsdf.zsdf_dense_torch`,
   no narrow band);
2. FlexiCubes over all ``res^3`` cubes (:func:`.flexicubes.flexicubes_torch`: sign
   classification, the tables of ``fc_tables``, alpha-weighted crossings, beta-weighted dual
   vertices, training-mode quad split around the gamma-weighted centre, the regulariser);
3. the top-down rasterization: every triangle's pixel bounding box enumerated with
   ``repeat_interleave``, the z-buffer by ``scatter_reduce("amax")`` over the same 64-bit
   (height, triangle id) keys as ``kernels/heightmap.py`` (the higher triangle wins, a tie the
   larger id), no gradient through the choice;
4. the same losses from the mesh and the per-pixel triangle ids: L_H, the uniform
   Laplacian, the normal TV of face normals, the regulariser, weighted as in the config;
5. ``torch.optim.Adam`` on the heights and ``torch.optim.SparseAdam`` on the FlexiCubes
   weights (gathered as embedding rows, so only the rows of active cubes get a gradient and
   an update, as our sparse Adam does).

All float32 arithmetic follows the Warp kernels' formulas, so the mesh, the triangle per
pixel and the loss agree to float round-off (``tests/test_geometry_torch_step.py``).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from o2g_warp.geometry.config import GeometryConfig
from o2g_warp.geometry.raster import EMPTY_HEIGHT
from o2g_warp.reference.flexicubes import flexicubes_torch
from o2g_warp.reference.zsdf import zsdf_dense_torch

TORCH_PARTS = ("sdf", "extract", "raster", "losses", "backward", "adam")
"""Timed parts of a torch step (seconds, accumulated), named as ``optimize.PARTS``."""

MIN_AREA = 1.0e-9
"""Doubled projected area (pixels^2) below which a triangle is skipped, as in ``raster``."""

Z_SCALE = 2.0 ** 38
"""Height scale of a z-buffer key for vertices in [-1, 1]^3 (``raster.key_scale(1.0)``)."""

TRI_BITS = 2 ** 23
"""Triangle-id range of a z-buffer key (``kernels.heightmap.TRI_BITS``)."""

EMPTY_KEY = -(2 ** 63) + 1
"""Key of an uncovered pixel (``kernels.heightmap.EMPTY_KEY``)."""

TV_EPS = 1.0e-10
"""Added under the square root of the normal TV, as ``geometry.losses.TV_EPS``."""


def _edge(ax: torch.Tensor, ay: torch.Tensor, bx: torch.Tensor, by: torch.Tensor,
          px: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
    """Twice the signed area of (a, b, p), the formula of ``heightmap.edge_fn``."""
    return (bx - ax) * (py - ay) - (by - ay) * (px - ax)


def _pixel_xy(v: torch.Tensor, r: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Continuous pixel coordinates (eq. A3) of vertices ``(..., 3)``."""
    return (v[..., 0] + 1.0) * 0.5 * r, (v[..., 1] + 1.0) * 0.5 * r


def top_triangles_torch(v: torch.Tensor, f: torch.Tensor, r: int) -> torch.Tensor:
    """The triangle each pixel shows from above (no gradient).

    Args:
        v: ``(V, 3)`` float32 vertices, normalised coordinates.
        f: ``(F, 3)`` int64 vertex indices.
        r: Grid size R.

    Returns:
        ``(R * R,)`` int64 triangle id per pixel (row-major ``u * R + v``), -1 where
        uncovered.
    """
    with torch.no_grad():
        px, py = _pixel_xy(v, r)
        ax, bx, cx = px[f[:, 0]], px[f[:, 1]], px[f[:, 2]]
        ay, by, cy = py[f[:, 0]], py[f[:, 1]], py[f[:, 2]]
        area = _edge(ax, ay, bx, by, cx, cy)
        u0 = torch.ceil(torch.minimum(torch.minimum(ax, bx), cx) - 0.5).long().clamp(min=0)
        u1 = torch.floor(torch.maximum(torch.maximum(ax, bx), cx) - 0.5).long().clamp(max=r - 1)
        v0 = torch.ceil(torch.minimum(torch.minimum(ay, by), cy) - 0.5).long().clamp(min=0)
        v1 = torch.floor(torch.maximum(torch.maximum(ay, by), cy) - 0.5).long().clamp(max=r - 1)
        nu = (u1 - u0 + 1).clamp(min=0)
        nv = (v1 - v0 + 1).clamp(min=0)
        cnt = torch.where(area.abs() < MIN_AREA, torch.zeros_like(nu), nu * nv)
        fi = torch.nonzero(cnt > 0).squeeze(1)
        cnt = cnt[fi]
        tri = torch.repeat_interleave(fi, cnt)
        start = torch.cumsum(cnt, 0) - cnt
        local = torch.arange(int(cnt.sum())) - torch.repeat_interleave(start, cnt)
        nvt = nv[tri]
        pu = u0[tri] + local // nvt
        pv = v0[tri] + local % nvt
        qx = pu.to(v.dtype) + 0.5
        qy = pv.to(v.dtype) + 0.5
        at = area[tri]
        w0 = _edge(bx[tri], by[tri], cx[tri], cy[tri], qx, qy) / at
        w1 = _edge(cx[tri], cy[tri], ax[tri], ay[tri], qx, qy) / at
        w2 = 1.0 - w0 - w1
        zf = v[:, 2][f[tri]]
        z = w0 * zf[:, 0] + w1 * zf[:, 1] + w2 * zf[:, 2]
        ok = (w0 >= -1.0e-6) & (w1 >= -1.0e-6) & (w2 >= -1.0e-6)
        pix = (pu * r + pv)[ok]
        key = (z[ok] * Z_SCALE).clamp(-(2.0 ** 39), 2.0 ** 39).long() * TRI_BITS + tri[ok]
        keys = torch.full((r * r,), EMPTY_KEY, dtype=torch.long).scatter_reduce(
            0, pix, key, "amax")
        return torch.where(keys == EMPTY_KEY, -1, keys % TRI_BITS)


def height_loss_torch(v: torch.Tensor, f: torch.Tensor, tri_id: torch.Tensor,
                      target: torch.Tensor, valid_idx: torch.Tensor, r: int) -> torch.Tensor:
    """L_H (eq. A4) from the winning triangles' barycentric heights.

    Args:
        v: ``(V, 3)`` vertices.
        f: ``(F, 3)`` faces.
        tri_id: ``(R * R,)`` triangle per pixel.
        target: ``(R * R,)`` target heights.
        valid_idx: ``(K,)`` flat indices of the valid target cells.
        r: Grid size R.

    Returns:
        Scalar mean absolute error over the valid cells (uncovered pixels at
        ``EMPTY_HEIGHT``).
    """
    t = tri_id[valid_idx]
    cov = t >= 0
    pid = valid_idx[cov]
    ft = f[t[cov]]
    pa, pb, pc = v[ft[:, 0]], v[ft[:, 1]], v[ft[:, 2]]
    ax, ay = _pixel_xy(pa, r)
    bx, by = _pixel_xy(pb, r)
    cx, cy = _pixel_xy(pc, r)
    qx = (pid // r).to(v.dtype) + 0.5
    qy = (pid % r).to(v.dtype) + 0.5
    area = _edge(ax, ay, bx, by, cx, cy)
    w0 = _edge(bx, by, cx, cy, qx, qy) / area
    w1 = _edge(cx, cy, ax, ay, qx, qy) / area
    h = w0 * pa[:, 2] + w1 * pb[:, 2] + (1.0 - w0 - w1) * pc[:, 2]
    err = (h - target[pid]).abs().sum() + (EMPTY_HEIGHT - target[valid_idx[~cov]]).abs().sum()
    return err / valid_idx.shape[0]


def laplacian_loss_torch(v: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """Uniform Laplacian (eq. A5), as :func:`.losses.laplacian_loss`: sums per triangle."""
    nsum = torch.zeros_like(v)
    cnt = torch.zeros(v.shape[0], dtype=v.dtype)
    two = torch.full((f.shape[0],), 2.0, dtype=v.dtype)
    for i, (j, k) in enumerate(((1, 2), (0, 2), (0, 1))):
        nsum = nsum.index_add(0, f[:, i], v[f[:, j]] + v[f[:, k]])
        cnt = cnt.index_add(0, f[:, i], two)
    used = torch.nonzero(cnt > 0).squeeze(1)
    d = v[used] - nsum[used] / cnt[used, None]
    return (d * d).sum() / v.shape[0]


def normal_tv_loss_torch(v: torch.Tensor, f: torch.Tensor, tri_id: torch.Tensor,
                         r: int) -> torch.Tensor:
    """Normal TV (eq. A6) from face normals, as :func:`.losses.normal_tv_loss_mesh`."""
    pa = v[f[:, 0]]
    n = torch.linalg.cross(v[f[:, 1]] - pa, v[f[:, 2]] - pa)
    n = torch.where(n[:, 2:3] < 0.0, -n, n)
    ln = torch.linalg.vector_norm(n, dim=1, keepdim=True)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=v.dtype)
    fn = torch.where(ln > 0.0, n / torch.where(ln > 0.0, ln, torch.ones_like(ln)), up)
    t = tri_id.reshape(r, r)
    total = torch.zeros((), dtype=v.dtype)
    for a, b in ((t[:-1], t[1:]), (t[:, :-1], t[:, 1:])):
        sel = (a >= 0) & (b >= 0) & (a != b)
        d = fn[a[sel]] - fn[b[sel]]
        total = total + torch.sqrt((d * d).sum(1) + TV_EPS).sum()
    return total / (r * max(r - 1, 1))


class TorchFlexiStep:
    """The FlexiCubes optimisation step with torch ops (see the module docstring).

    Args:
        cfg: Geometry settings (``grid_res``, ``k``, ``extract_res``, ``raster_res``, loss
            weights, ``lr``, ``learn_weights``).
        target: ``(R, R)`` float32 normalised target heights.
        valid: ``(R, R)`` validity mask.
        h0: ``(G, G)`` starting heights.
    """

    def __init__(self, cfg: GeometryConfig, target: np.ndarray, valid: np.ndarray,
                 h0: np.ndarray) -> None:
        r = cfg.raster_res
        if target.shape != (r, r) or valid.shape != (r, r) or h0.shape != (cfg.grid_res,) * 2:
            raise ValueError(f"target/valid must be ({r}, {r}) and h0 ({cfg.grid_res}, "
                             f"{cfg.grid_res}); got {target.shape}, {valid.shape}, {h0.shape}")
        self.cfg = cfg
        self.heights = torch.tensor(h0, dtype=torch.float32, requires_grad=True)
        self.target = torch.tensor(np.asarray(target, np.float32)).reshape(-1)
        self.valid_idx = torch.nonzero(torch.from_numpy(np.asarray(valid).reshape(-1) > 0)
                                       ).squeeze(1)
        if self.valid_idx.numel() == 0:
            raise ValueError("height target has no valid cell")
        self.opt = torch.optim.Adam([self.heights], lr=cfg.lr)
        n = cfg.extract_res ** 3
        self.weights: dict[str, torch.Tensor] = {}
        self.opt_w: torch.optim.Optimizer | None = None
        if cfg.learn_weights:
            self.weights = {name: torch.zeros((n, w), dtype=torch.float32, requires_grad=True)
                            for name, w in (("beta", 12), ("alpha", 8), ("gamma", 1))}
            self.opt_w = torch.optim.SparseAdam(list(self.weights.values()), lr=cfg.lr)
        self.part_seconds = dict.fromkeys(TORCH_PARTS, 0.0)
        self.part_cpu_seconds = dict.fromkeys(TORCH_PARTS, 0.0)
        self.last: dict[str, torch.Tensor] = {}

    def forward(self) -> dict[str, torch.Tensor]:
        """The step's forward pass; times "sdf", "extract", "raster" and "losses".

        Returns:
            ``total``, ``height``, ``lap``, ``nrm``, ``reg`` (scalars), ``vertices``
            ``(V, 3)``, ``faces`` ``(F, 3)`` and ``tri_id`` ``(R * R,)``.
        """
        cfg = self.cfg
        t, c = time.perf_counter(), time.process_time()

        def lap(name: str) -> None:
            nonlocal t, c
            t2, c2 = time.perf_counter(), time.process_time()
            self.part_seconds[name] += t2 - t
            self.part_cpu_seconds[name] += c2 - c
            t, c = t2, c2

        sdf = zsdf_dense_torch(self.heights, cfg.extract_res, k=cfg.k)
        lap("sdf")
        w = self.weights
        v, f, reg = flexicubes_torch(sdf, cfg.extract_res, w.get("beta"), w.get("alpha"),
                                     w.get("gamma"), training=True, sparse_weights=True)
        lap("extract")
        tri_id = top_triangles_torch(v, f, cfg.raster_res)
        lap("raster")
        lh = height_loss_torch(v, f, tri_id, self.target, self.valid_idx, cfg.raster_res)
        ll = laplacian_loss_torch(v, f)
        ln = normal_tv_loss_torch(v, f, tri_id, cfg.raster_res)
        total = lh + cfg.w_lap * ll + cfg.w_nrm * ln + cfg.w_reg * reg
        lap("losses")
        self.last = {"total": total, "height": lh, "lap": ll, "nrm": ln, "reg": reg,
                     "vertices": v, "faces": f, "tri_id": tri_id}
        return self.last

    def backward(self) -> None:
        """Autograd of the last forward's total into the parameters' ``.grad``."""
        t, c = time.perf_counter(), time.process_time()
        self.opt.zero_grad(set_to_none=True)
        if self.opt_w is not None:
            self.opt_w.zero_grad(set_to_none=True)
        self.last["total"].backward()
        self.part_seconds["backward"] += time.perf_counter() - t
        self.part_cpu_seconds["backward"] += time.process_time() - c

    def step(self) -> dict[str, float]:
        """Forward, backward and the Adam updates.

        Returns:
            The loss terms before the update ("total", "height", "lap", "nrm", "reg").
        """
        out = self.forward()
        self.backward()
        t, c = time.perf_counter(), time.process_time()
        self.opt.step()
        if self.opt_w is not None:
            self.opt_w.step()
        self.part_seconds["adam"] += time.perf_counter() - t
        self.part_cpu_seconds["adam"] += time.process_time() - c
        return {k: out[k].item() for k in ("total", "height", "lap", "nrm", "reg")}
