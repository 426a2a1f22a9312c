"""Per-pair Warp kernels of the FlexiCubes positions: the reference of the fused
``kernels.flexicubes.cube_positions``, for tests.

One thread per (cube, crossing edge) pair, with atomics and Warp's own adjoints:
``pair_crossings`` (crossing points, :func:`crossing_point`, and the beta-weighted sums of
each dual vertex),
``vertex_divide`` (the dual vertices), ``pair_distances`` and ``pair_deviation`` (the
FlexiCubes regulariser L_dev). Grid and numbering as in :mod:`o2g_warp.kernels.flexicubes`.
"""

# Warp needs typed constructors (float(1.0)) for locals that are reassigned.
# ruff: noqa: UP018

from __future__ import annotations

import warp as wp

from o2g_warp.kernels.flexicubes import (
    corner_flat,
    cube_ijk,
    local_corner,
    local_index,
    map_beta_alpha,
)


@wp.func
def crossing_point(sdf: wp.array(dtype=float), alpha: wp.array2d(dtype=float), use_alpha: int,
                   c: int, ci: int, cj: int, ck: int, e: int, res: int) -> wp.vec3:
    """Zero crossing on local edge e with alpha-weighted SDF values (FlexiCubes eq. 2)."""
    o0 = local_corner(e, 0)
    o1 = local_corner(e, 1)
    s0 = sdf[corner_flat(ci + o0[0], cj + o0[1], ck + o0[2], res)]
    s1 = sdf[corner_flat(ci + o1[0], cj + o1[1], ck + o1[2], res)]
    if use_alpha != 0:
        s0 = s0 * map_beta_alpha(alpha[c, local_index(o0)])
        s1 = s1 * map_beta_alpha(alpha[c, local_index(o1)])
    h = 2.0 / float(res)
    x0 = wp.vec3(-1.0 + h * float(ci + o0[0]), -1.0 + h * float(cj + o0[1]),
                 -1.0 + h * float(ck + o0[2]))
    x1 = wp.vec3(-1.0 + h * float(ci + o1[0]), -1.0 + h * float(cj + o1[1]),
                 -1.0 + h * float(ck + o1[2]))
    return (x0 * s1 - x1 * s0) / (s1 - s0)


@wp.kernel
def pair_crossings(sdf: wp.array(dtype=float), res: int, pair_cube: wp.array(dtype=wp.int32),
                   pair_edge: wp.array(dtype=wp.int32), pair_vert: wp.array(dtype=wp.int32),
                   beta: wp.array2d(dtype=float), use_beta: int, alpha: wp.array2d(dtype=float),
                   use_alpha: int, ue: wp.array(dtype=wp.vec3), num: wp.array(dtype=wp.vec3),
                   den: wp.array(dtype=float)):
    """Per (cube, crossing edge) pair: its crossing point, and its beta-weighted share of
    the dual vertex: ``num[v] += beta u_e``, ``den[v] += beta``.
    """
    i = wp.tid()
    c = pair_cube[i]
    e = pair_edge[i]
    ijk = cube_ijk(c, res)
    ci = ijk[0]
    cj = ijk[1]
    ck = ijk[2]
    u = crossing_point(sdf, alpha, use_alpha, c, ci, cj, ck, e, res)
    ue[i] = u
    b = float(1.0)
    if use_beta != 0:
        b = map_beta_alpha(beta[c, e])
    v = pair_vert[i]
    wp.atomic_add(num, v, b * u)
    wp.atomic_add(den, v, b)


@wp.kernel
def vertex_divide(num: wp.array(dtype=wp.vec3), den: wp.array(dtype=float),
                  vertices: wp.array(dtype=wp.vec3)):
    """Dual vertex = sum beta u_e / sum beta."""
    v = wp.tid()
    vertices[v] = num[v] / den[v]


@wp.kernel
def pair_distances(ue: wp.array(dtype=wp.vec3), pair_vert: wp.array(dtype=wp.int32),
                   vertices: wp.array(dtype=wp.vec3), vert_edges: wp.array(dtype=float),
                   dist: wp.array(dtype=float), dmean: wp.array(dtype=float)):
    """``d_e = |u_e - v|`` per pair, and the per-vertex mean of d (atomic)."""
    i = wp.tid()
    v = pair_vert[i]
    d = wp.length(ue[i] - vertices[v])
    dist[i] = d
    wp.atomic_add(dmean, v, d / vert_edges[v])


@wp.kernel
def pair_deviation(dist: wp.array(dtype=float), pair_vert: wp.array(dtype=wp.int32),
                   dmean: wp.array(dtype=float), inv_pairs: float, reg: wp.array(dtype=float)):
    """FlexiCubes L_dev: ``reg += |d_e - mean_v(d)| / pairs``."""
    i = wp.tid()
    wp.atomic_add(reg, 0, wp.abs(dist[i] - dmean[pair_vert[i]]) * inv_pairs)
