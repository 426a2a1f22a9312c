"""Dense PyTorch twin of the FlexiCubes extraction (for tests and the speed baseline).

Same conventions and outputs as ``o2g_warp.geometry.flexicubes.FlexiCubes`` (same vertex,
quad and triangle order) over every cube of the grid, written with torch ops and
differentiated by autograd. The per-pair Warp kernels of the same formulas are in
:mod:`o2g_warp.reference.flexicubes_kernels`.
"""

from __future__ import annotations

import numpy as np
import torch

from o2g_warp.geometry import fc_tables

WEIGHT_SCALE = 0.99


# ring of 4 cubes around each cube's owned edge (local m = 3): (offset i, j, k), local edge
_RING = {
    0: [((0, 0, 0), 3), ((0, 1, 0), 1), ((0, 1, 1), 0), ((0, 0, 1), 2)],
    1: [((0, 0, 0), 7), ((0, 0, 1), 6), ((1, 0, 1), 4), ((1, 0, 0), 5)],
    2: [((0, 0, 0), 11), ((1, 0, 0), 9), ((1, 1, 0), 8), ((0, 1, 0), 10)],
}


def _rows(w: torch.Tensor, idx: torch.Tensor, sparse: bool) -> torch.Tensor:
    """``w[idx]``; as an embedding lookup with a sparse gradient when ``sparse``."""
    if not sparse:
        return w[idx]
    return torch.nn.functional.embedding(idx, w, sparse=True)


def flexicubes_torch(sdf: torch.Tensor, res: int, beta: torch.Tensor | None = None,
                     alpha: torch.Tensor | None = None, gamma: torch.Tensor | None = None,
                     training: bool = True, sparse_weights: bool = False,
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Dense FlexiCubes: every cube is classified with tensor ops, then active ones gathered.

    Args:
        sdf: ``((res + 1)^3,)`` SDF values.
        res: Cubes per axis.
        beta: ``(res^3, 12)`` raw edge weights or ``None``.
        alpha: ``(res^3, 8)`` raw corner weights or ``None``.
        gamma: ``(res^3,)`` raw split weights (``(res^3, 1)`` with ``sparse_weights``) or
            ``None``.
        training: Four triangles per quad (split vertex) or two (gamma diagonal).
        sparse_weights: Gather the weight rows as embedding lookups, so their gradients are
            sparse (only the rows of active cubes; for ``torch.optim.SparseAdam``).

    Returns:
        vertices ``(n, 3)``, faces ``(m, 3)`` int64 and the scalar regulariser L_dev.
    """
    tab = fc_tables.build_tables()
    edge_patch = torch.from_numpy(tab.edge_patch.astype(np.int64))
    num_patches = torch.from_numpy(tab.num_patches.astype(np.int64))
    ec = torch.from_numpy(fc_tables.EDGE_CORNERS.astype(np.int64))
    corners = torch.from_numpy(fc_tables.CORNERS.astype(np.int64))
    r1 = res + 1
    s3 = sdf.reshape(r1, r1, r1)
    inside = (s3 < 0).long()
    cfg = torch.zeros((res, res, res), dtype=torch.long)
    for l in range(8):
        dx, dy, dz = (int(x) for x in fc_tables.CORNERS[l])
        cfg |= inside[dx:dx + res, dy:dy + res, dz:dz + res] << l
    cfg = cfg.reshape(-1)
    nv = num_patches[cfg]
    active = torch.nonzero(nv > 0).squeeze(1)
    nva = nv[active]
    vert_offset = torch.zeros(res ** 3, dtype=torch.long)
    vert_offset[active] = torch.cumsum(nva, 0) - nva
    cube_of_v = torch.repeat_interleave(active, nva)
    patch_of_v = torch.arange(len(cube_of_v)) - torch.repeat_interleave(vert_offset[active], nva)
    cidx = torch.stack([active // (res * res), (active // res) % res, active % res], 1)

    # crossing points of the 12 edges of every active cube: (A, 12, 3)
    pc = cidx[:, None, :] + corners[None, :, :]                       # (A, 8, 3)
    flat = (pc[..., 0] * r1 + pc[..., 1]) * r1 + pc[..., 2]
    sc = sdf[flat]                                                    # (A, 8)
    if alpha is not None:
        sc = sc * (1.0 + WEIGHT_SCALE * torch.tanh(_rows(alpha, active, sparse_weights)))
    xc = -1.0 + 2.0 * pc.to(sdf.dtype) / res
    s0, s1 = sc[:, ec[:, 0]], sc[:, ec[:, 1]]
    x0, x1 = xc[:, ec[:, 0]], xc[:, ec[:, 1]]
    ep = edge_patch[cfg[active]]                                      # (A, 12)
    den = torch.where(ep >= 0, s1 - s0, torch.ones_like(s0))
    ue = (x0 * s1[..., None] - x1 * s0[..., None]) / den[..., None]

    a_of_v = torch.repeat_interleave(torch.arange(len(active)), nva)
    mask = (ep[a_of_v] == patch_of_v[:, None]).to(sdf.dtype)          # (V, 12)
    bw = mask if beta is None else mask * (
        1.0 + WEIGHT_SCALE * torch.tanh(_rows(beta, cube_of_v, sparse_weights)))
    uev = ue[a_of_v]
    vd = (bw[..., None] * uev).sum(1) / bw.sum(1, keepdim=True)
    dist = torch.linalg.norm(uev - vd[:, None, :], dim=-1)
    mean = (dist * mask).sum(1, keepdim=True) / mask.sum(1, keepdim=True)
    mad = ((dist - mean).abs() * mask).sum()
    reg = mad / mask.sum()

    # quads, in (owner cube, axis) order
    quads, qcubes = [], []
    own = []
    for axis in range(3):
        e = 4 * axis + 3
        o = [a for a in range(3) if a != axis]
        ok = (ep[:, e] >= 0) & (cidx[:, o[0]] <= res - 2) & (cidx[:, o[1]] <= res - 2)
        own.append(ok)
    own_t = torch.stack(own, 1)                                        # (A, 3)
    ai, axes = torch.nonzero(own_t, as_tuple=True)
    for axis in range(3):
        sel = axes == axis
        base = cidx[ai[sel]]
        vs, cs = [], []
        for off, le in _RING[axis]:
            q3 = base + torch.tensor(off)
            q = (q3[:, 0] * res + q3[:, 1]) * res + q3[:, 2]
            vs.append(vert_offset[q] + edge_patch[cfg[q], le])
            cs.append(q)
        v4 = torch.stack(vs, 1)
        c4 = torch.stack(cs, 1)
        lo = base + corners[int(fc_tables.EDGE_CORNERS[4 * axis + 3, 0])]
        outside_lo = sdf[(lo[:, 0] * r1 + lo[:, 1]) * r1 + lo[:, 2]] >= 0
        v4 = torch.where(outside_lo[:, None], v4[:, [0, 3, 2, 1]], v4)
        c4 = torch.where(outside_lo[:, None], c4[:, [0, 3, 2, 1]], c4)
        quads.append(v4)
        qcubes.append(c4)
    # nonzero() lists (cube, axis) row-major: the Warp order; put each axis's quads back there
    axis_rank = torch.cat([torch.nonzero(axes == a).squeeze(1) for a in range(3)])
    quad_all = torch.empty((len(ai), 4), dtype=torch.long)
    cube_all = torch.empty((len(ai), 4), dtype=torch.long)
    quad_all[axis_rank] = torch.cat(quads)
    cube_all[axis_rank] = torch.cat(qcubes)

    if gamma is None:
        g = torch.ones((len(quad_all), 4), dtype=sdf.dtype)
    else:
        gq = _rows(gamma, cube_all.reshape(-1), sparse_weights).reshape(-1, 4)
        g = WEIGHT_SCALE * torch.sigmoid(gq) + (1.0 - WEIGHT_SCALE) / 2
    g02 = g[:, 0] * g[:, 2]
    g13 = g[:, 1] * g[:, 3]
    if training:
        d02 = (vd[quad_all[:, 0]] + vd[quad_all[:, 2]]) / 2
        d13 = (vd[quad_all[:, 1]] + vd[quad_all[:, 3]]) / 2
        centre = (d02 * g02[:, None] + d13 * g13[:, None]) / (g02 + g13)[:, None]
        m = torch.arange(len(quad_all)) + len(vd)
        faces = torch.stack([torch.stack([quad_all[:, t], quad_all[:, (t + 1) % 4], m], 1)
                             for t in range(4)], 1).reshape(-1, 3)
        return torch.cat([vd, centre]), faces, reg
    a = quad_all[:, [0, 1, 2, 0, 2, 3]]
    b = quad_all[:, [0, 1, 3, 1, 2, 3]]
    faces = torch.where((g02 >= g13)[:, None], a, b).reshape(-1, 3)
    return vd, faces, reg
