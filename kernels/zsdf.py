"""Warp kernels of the Z-Monotonic SDF (supplement eq. 5): per-point and column-wise.

Conventions (shared with ``o2g_warp.geometry.zsdf``, which documents them in full):

* The height grid ``H`` is ``(G, G)``; ``H[a, b]`` is the surface height of the cell whose
  centre is ``(-1 + (2a + 1) / G, -1 + (2b + 1) / G)`` in the tile's normalised [-1, 1] frame.
* A query ``(x, y)`` maps to the continuous grid index ``f = (x + 1) G / 2 - 0.5`` (so cell
  centres sit on integers). Its 3 x 3 neighbourhood is the stencil ``f + (u, v)``,
  ``u, v in {-1, 0, 1}`` (one cell apart, centred on the query); each neighbour height is a
  bilinear sample of ``H`` there, with node indices clamped to the grid (clamp-to-edge).
  All nine samples share the fractional offsets of the query, so they read one 4 x 4 block.
* The softmax weights of the stencil depend only on the offset radius ``|(u, v)|``; they are
  passed in as ``wts = (w_centre, w_edge, w_corner)``.
* ``s(x, y, z) = sum_j w_j tanh(k (z - h_j))``.
"""

# Warp needs typed constructors (float(0.0), int(0)) for locals that are reassigned.
# ruff: noqa: UP018

from __future__ import annotations

import warp as wp

SATURATION = wp.constant(9.0)
"""``k |z - h|`` beyond which tanh equals +-1 in float32 (``1 - tanh 9 = 3e-8``)."""


@wp.func
def fast_tanh(x: float) -> float:
    """Tanh via one exp (4x faster than wp.tanh on the CPU; absolute error ~1e-7)."""
    return 1.0 - 2.0 / (wp.exp(2.0 * x) + 1.0)


@wp.func
def grid_index(x: float, g: int) -> float:
    """Continuous grid index of a normalised coordinate (cell centres on integers)."""
    return (x + 1.0) * float(g) * 0.5 - 0.5


@wp.func
def clamp_node(i: int, g: int) -> int:
    """Clamp a node index to [0, g - 1]."""
    return wp.clamp(i, 0, g - 1)


@wp.func
def stencil_weight(u: int, v: int, wts: wp.vec3) -> float:
    """Softmax weight of stencil offset (u, v): centre, edge or corner."""
    r = wp.abs(u) + wp.abs(v)
    w = wts[0]
    if r == 1:
        w = wts[1]
    if r == 2:
        w = wts[2]
    return w


@wp.func
def bilinear_at(heights: wp.array2d(dtype=float), a0: int, b0: int, t: float, s: float,
                g: int) -> float:
    """Bilinear sample between nodes (a0, b0) and (a0 + 1, b0 + 1), clamped to the grid."""
    a1 = clamp_node(a0 + 1, g)
    b1 = clamp_node(b0 + 1, g)
    a = clamp_node(a0, g)
    b = clamp_node(b0, g)
    return ((1.0 - t) * ((1.0 - s) * heights[a, b] + s * heights[a, b1])
            + t * ((1.0 - s) * heights[a1, b] + s * heights[a1, b1]))


@wp.func
def zsdf_point(heights: wp.array2d(dtype=float), p: wp.vec3, g: int, k: float,
               wts: wp.vec3) -> float:
    """Z-SDF at one point, differentiable by Warp's automatic adjoint."""
    fa = grid_index(p[0], g)
    fb = grid_index(p[1], g)
    a0 = int(wp.floor(fa))
    b0 = int(wp.floor(fb))
    t = fa - float(a0)
    s = fb - float(b0)
    acc = float(0.0)
    for u in range(3):
        for v in range(3):
            h = bilinear_at(heights, a0 + u - 1, b0 + v - 1, t, s, g)
            acc += stencil_weight(u - 1, v - 1, wts) * fast_tanh(k * (p[2] - h))
    return acc


@wp.kernel
def zsdf_points_kernel(heights: wp.array2d(dtype=float), points: wp.array(dtype=wp.vec3),
                       g: int, k: float, wts: wp.vec3, out: wp.array(dtype=float)):
    """``out[i] = s(points[i])``; one thread per point (automatic adjoint)."""
    i = wp.tid()
    out[i] = zsdf_point(heights, points[i], g, k, wts)


@wp.func
def load_block(heights: wp.array2d(dtype=float), a0: int, b0: int, g: int) -> wp.mat44:
    """The 4 x 4 node block ``H[a0 - 1 .. a0 + 2, b0 - 1 .. b0 + 2]`` (clamped)."""
    m = wp.mat44()
    for i in range(4):
        for j in range(4):
            m[i, j] = heights[clamp_node(a0 - 1 + i, g), clamp_node(b0 - 1 + j, g)]
    return m


@wp.func
def stencil_heights(block: wp.mat44, t: float, s: float) -> wp.mat33:
    """The nine bilinear neighbour heights h[u + 1, v + 1] from a 4 x 4 node block."""
    h = wp.mat33()
    for u in range(3):
        for v in range(3):
            h[u, v] = ((1.0 - t) * ((1.0 - s) * block[u, v] + s * block[u, v + 1])
                       + t * ((1.0 - s) * block[u + 1, v] + s * block[u + 1, v + 1]))
    return h


@wp.func
def column_setup(heights: wp.array2d(dtype=float), col: int, res: int, g: int) -> wp.vec4:
    """Fractional offsets and block origin of grid column ``col``: (t, s, a0, b0)."""
    r1 = res + 1
    i = col / r1
    j = col - i * r1
    x = -1.0 + 2.0 * float(i) / float(res)
    y = -1.0 + 2.0 * float(j) / float(res)
    fa = grid_index(x, g)
    fb = grid_index(y, g)
    a0 = wp.floor(fa)
    b0 = wp.floor(fb)
    return wp.vec4(fa - a0, fb - b0, a0, b0)


@wp.func
def band_limits(h: wp.mat33, band: float, res: int) -> wp.vec2i:
    """Corner indices [lo, hi] along z where some neighbour is not saturated."""
    hmin = h[0, 0]
    hmax = h[0, 0]
    for u in range(3):
        for v in range(3):
            hmin = wp.min(hmin, h[u, v])
            hmax = wp.max(hmax, h[u, v])
    half = float(res) * 0.5
    lo = wp.ceil((hmin - band + 1.0) * half)
    hi = wp.floor((hmax + band + 1.0) * half)
    lo = wp.clamp(lo, -1.0, float(res + 1))
    hi = wp.clamp(hi, -1.0, float(res + 1))
    return wp.vec2i(wp.max(int(lo), 0), wp.min(int(hi), res))


@wp.func
def is_closed_column(col: int, res: int) -> bool:
    """True for columns on the grid's four side faces."""
    r1 = res + 1
    i = col / r1
    j = col - i * r1
    return i == 0 or j == 0 or i == res or j == res


@wp.func
def neighbour_span(hj: float, band: float, k: float, lo: int, hi: int, res: int) -> wp.vec2i:
    """Corner indices [n0, n1] (within [lo, hi]) where neighbour j is not saturated:
    ``|z - h_j| < min(band, 9 / k)``.
    """
    half = float(res) * 0.5
    band = wp.min(band, SATURATION / k)
    a = wp.clamp(wp.ceil((hj - band + 1.0) * half), float(lo), float(hi + 1))
    b = wp.clamp(wp.floor((hj + band + 1.0) * half), float(lo - 1), float(hi))
    return wp.vec2i(int(a), int(b))


@wp.kernel
def zsdf_grid_forward(heights: wp.array2d(dtype=float), res: int, g: int, k: float,
                      wts: wp.vec3, band: float, close: int, sdf: wp.array(dtype=float),
                      bands: wp.array(dtype=wp.vec2i)):
    """Column-wise Z-SDF on the (res + 1)^3 corners; one thread per (x, y) column.

    Corners below the column's band get -1, above it +1 (no tanh evaluated). Inside it, each
    neighbour j adds ``-w_j`` below its own unsaturated span, ``+w_j`` above it, and
    ``w_j tanh(k (z - h_j))`` on it, the tanh from ``e = exp(2 k (z - h_j))`` advanced by
    one constant factor per corner (``tanh = 1 - 2 / (e + 1)``). With ``close`` set, the outer
    layer of corners (side columns, bottom and top rows) is +1 (air). ``bands`` records each
    column's evaluated [lo, hi] for the backward pass (empty: lo > hi). A band corner's nine
    terms are summed in a register in neighbour order, the nine running exponentials side
    by side (independent chains the core overlaps).
    """
    col = wp.tid()
    r1 = res + 1
    base = col * r1
    if close != 0 and is_closed_column(col, res):
        for kz in range(r1):
            sdf[base + kz] = 1.0
        bands[col] = wp.vec2i(1, 0)
        return
    cs = column_setup(heights, col, res, g)
    block = load_block(heights, int(cs[2]), int(cs[3]), g)
    h = stencil_heights(block, cs[0], cs[1])
    lim = band_limits(h, band, res)
    lo = lim[0]
    hi = lim[1]
    if close != 0:
        lo = wp.max(lo, 1)
        hi = wp.min(hi, res - 1)
    bands[col] = wp.vec2i(lo, hi)
    first = wp.min(lo, r1)
    for kz in range(first):
        sdf[base + kz] = -1.0
    for kz in range(wp.max(hi + 1, first), r1):
        sdf[base + kz] = 1.0
    if close != 0:
        sdf[base] = 1.0
        sdf[base + res] = 1.0
    if lo > hi:
        return
    dz = 2.0 / float(res)
    ratio = wp.exp(2.0 * k * dz)
    span0 = wp.mat33()
    span1 = wp.mat33()
    es = wp.mat33()
    wm = wp.mat33()
    for u in range(3):
        for v in range(3):
            hj = h[u, v]
            sp = neighbour_span(hj, band, k, lo, hi, res)
            span0[u, v] = float(sp[0])
            span1[u, v] = float(sp[1])
            wm[u, v] = stencil_weight(u - 1, v - 1, wts)
            es[u, v] = wp.exp(2.0 * k * (-1.0 + dz * float(sp[0]) - hj))
    for kz in range(lo, hi + 1):
        fz = float(kz)
        val = float(0.0)
        for u in range(3):
            for v in range(3):
                w = wm[u, v]
                if fz < span0[u, v]:
                    val = val - w
                elif fz <= span1[u, v]:
                    e = es[u, v]
                    val = val + w * (1.0 - 2.0 / (e + 1.0))
                    es[u, v] = e * ratio
                else:
                    val = val + w
        sdf[base + kz] = val


@wp.kernel
def zsdf_grid_backward(heights: wp.array2d(dtype=float), res: int, g: int, k: float,
                       wts: wp.vec3, band: float, bands: wp.array(dtype=wp.vec2i),
                       sdf_grad: wp.array(dtype=float), heights_grad: wp.array2d(dtype=float)):
    """Adjoint of ``zsdf_grid_forward``: per column and neighbour, sum over its span, scatter.

    ``ds/dh_j = -w_j k (1 - tanh^2(k (z - h_j)))`` on neighbour j's unsaturated span (zero
    elsewhere, as in the forward pass), summed corner by corner with the nine sums side by
    side; they go to the 4 x 4 node block through the bilinear weights (16 atomic adds per
    column).
    """
    col = wp.tid()
    lim = bands[col]
    lo = lim[0]
    hi = lim[1]
    if lo > hi:
        return
    r1 = res + 1
    base = col * r1
    cs = column_setup(heights, col, res, g)
    t = cs[0]
    s = cs[1]
    a0 = int(cs[2])
    b0 = int(cs[3])
    block = load_block(heights, a0, b0, g)
    h = stencil_heights(block, t, s)
    dz = 2.0 / float(res)
    ratio = wp.exp(2.0 * k * dz)
    span0 = wp.mat33()
    span1 = wp.mat33()
    es = wp.mat33()
    acc = wp.mat33()
    for u in range(3):
        for v in range(3):
            hj = h[u, v]
            sp = neighbour_span(hj, band, k, lo, hi, res)
            span0[u, v] = float(sp[0])
            span1[u, v] = float(sp[1])
            es[u, v] = wp.exp(2.0 * k * (-1.0 + dz * float(sp[0]) - hj))
    for kz in range(lo, hi + 1):
        fz = float(kz)
        gz = sdf_grad[base + kz]
        for u in range(3):
            for v in range(3):
                if fz >= span0[u, v] and fz <= span1[u, v]:
                    e = es[u, v]
                    th = 1.0 - 2.0 / (e + 1.0)
                    acc[u, v] = acc[u, v] + gz * (1.0 - th * th)
                    es[u, v] = e * ratio
    gb = wp.mat44()
    for u in range(3):
        for v in range(3):
            gj = -acc[u, v] * stencil_weight(u - 1, v - 1, wts) * k
            gb[u, v] = gb[u, v] + gj * (1.0 - t) * (1.0 - s)
            gb[u, v + 1] = gb[u, v + 1] + gj * (1.0 - t) * s
            gb[u + 1, v] = gb[u + 1, v] + gj * t * (1.0 - s)
            gb[u + 1, v + 1] = gb[u + 1, v + 1] + gj * t * s
    for i in range(4):
        for j in range(4):
            if gb[i, j] != 0.0:
                wp.atomic_add(heights_grad, clamp_node(a0 - 1 + i, g), clamp_node(b0 - 1 + j, g),
                              gb[i, j])
