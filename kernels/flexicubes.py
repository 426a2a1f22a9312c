"""Warp kernels of FlexiCubes extraction: topology (no gradient) and differentiable positions.

Grid: ``res`` cubes per axis, corner ``(i, j, k)`` at ``-1 + 2 (i, j, k) / res`` with flat
index ``(i (res + 1) + j)(res + 1) + k``; cube ``(i, j, k)`` has flat index
``(i res + j) res + k``. Local corner and edge numbering as in ``o2g_warp.geometry.fc_tables``.

Weights enter raw and are mapped as in FlexiCubes (scale 0.99):
``beta = 1 + 0.99 tanh(b)``, ``alpha = 1 + 0.99 tanh(a)``,
``gamma = 0.005 + 0.99 sigmoid(c)``; raw 0 is the neutral weight (dual marching cubes).
"""

# Warp needs typed constructors (float(0.0), int(0)) for locals that are reassigned.
# ruff: noqa: UP018, RUF046

from __future__ import annotations

import warp as wp

from o2g_warp.kernels.prefetch import AHEAD, prefetch, prefetch_i32, prefetch_row
from o2g_warp.kernels.zsdf import fast_tanh

WEIGHT_SCALE = wp.constant(0.99)

mat24 = wp.types.matrix(shape=(2, 4), dtype=float)
"""Local store of 8 per-corner values of a cube (entry ``l`` at ``[l / 4, l % 4]``)."""

mat34 = wp.types.matrix(shape=(3, 4), dtype=float)
"""Local store of 12 per-edge values of a cube (entry ``e`` at ``[e / 4, e % 4]``)."""


@wp.func
def cube_ijk(c: int, res: int) -> wp.vec3i:
    """Grid coordinates (i, j, k) of the cube with flat index ``c = (i res + j) res + k``."""
    ci = c / (res * res)
    rem = c - ci * res * res
    cj = rem / res
    return wp.vec3i(ci, cj, rem - cj * res)


@wp.func
def corner_flat(i: int, j: int, k: int, res: int) -> int:
    """Flat index of grid corner (i, j, k)."""
    r1 = res + 1
    return (i * r1 + j) * r1 + k


@wp.func
def local_corner(e: int, upper: int) -> wp.vec3i:
    """Offset (dx, dy, dz) of the lower (upper = 0) or upper corner of local edge e."""
    axis = e / 4
    m = e - axis * 4
    p = m / 2
    q = m - p * 2
    off = wp.vec3i(0, 0, 0)
    if axis == 0:
        off = wp.vec3i(upper, p, q)
    elif axis == 1:
        off = wp.vec3i(p, upper, q)
    else:
        off = wp.vec3i(p, q, upper)
    return off


@wp.func
def local_index(off: wp.vec3i) -> int:
    """Local corner number 4 dx + 2 dy + dz."""
    return 4 * off[0] + 2 * off[1] + off[2]


@wp.func
def map_beta_alpha(raw: float) -> float:
    """Edge / corner weight from its raw parameter: 1 + 0.99 tanh(raw)."""
    return 1.0 + WEIGHT_SCALE * fast_tanh(raw)


@wp.func
def map_gamma(raw: float) -> float:
    """Quad-split weight from its raw parameter: 0.005 + 0.99 sigmoid(raw)."""
    return (1.0 - WEIGHT_SCALE) * 0.5 + WEIGHT_SCALE / (1.0 + wp.exp(-raw))


@wp.kernel
def sign_bits(sdf: wp.array(dtype=float), res: int, words: int,
              bits: wp.array2d(dtype=wp.uint32), bad: wp.array(dtype=wp.int32)):
    """Inside bits (s < 0) of each corner column: bit k of ``bits[col, k // 32]``; the
    column's NaN or infinite values (``|s| <= FLT_MAX`` fails) are counted into ``bad[0]``.
    """
    col = wp.tid()
    base = col * (res + 1)
    nbad = int(0)
    for w in range(words):
        m = wp.uint32(0)
        for b in range(32):
            k = w * 32 + b
            if k <= res:
                s = sdf[base + k]
                if s < 0.0:
                    m = m | (wp.uint32(1) << wp.uint32(b))
                if not (wp.abs(s) <= 3.4028235e38):
                    nbad += 1
        bits[col, w] = m
    if nbad > 0:
        wp.atomic_add(bad, 0, nbad)


@wp.func
def active_word(bits: wp.array2d(dtype=wp.uint32), c00: int, c01: int, c10: int, c11: int,
                w: int, words: int, res: int) -> wp.uint32:
    """Bit k set when cube k of a cube column (corner columns c00 .. c11) has a sign change.

    A cube is inactive when its 8 corners agree: all four columns inside (or all outside)
    at both level k and level k + 1.
    """
    one = wp.uint32(1)
    a = bits[c00, w] & bits[c01, w] & bits[c10, w] & bits[c11, w]
    o = bits[c00, w] | bits[c01, w] | bits[c10, w] | bits[c11, w]
    an = wp.uint32(0)
    on = wp.uint32(0)
    if w + 1 < words:
        an = bits[c00, w + 1] & bits[c01, w + 1] & bits[c10, w + 1] & bits[c11, w + 1]
        on = bits[c00, w + 1] | bits[c01, w + 1] | bits[c10, w + 1] | bits[c11, w + 1]
    a1 = (a >> one) | (an << wp.uint32(31))
    o1 = (o >> one) | (on << wp.uint32(31))
    act = ~((a & a1) | (~o & ~o1))
    nb = res - w * 32
    if nb <= 0:
        act = wp.uint32(0)
    elif nb < 32:
        act = act & ((one << wp.uint32(nb)) - one)
    return act


@wp.func
def bit_at(bits: wp.array2d(dtype=wp.uint32), col: int, k: int) -> int:
    """Inside bit of corner column ``col`` at height k."""
    return int((bits[col, k >> 5] >> wp.uint32(k & 31)) & wp.uint32(1))


@wp.func
def cube_config(bits: wp.array2d(dtype=wp.uint32), c00: int, c01: int, c10: int, c11: int,
                k: int) -> int:
    """8-bit configuration of cube k of a cube column from the corner-column bits."""
    return (bit_at(bits, c00, k) | (bit_at(bits, c00, k + 1) << 1)
            | (bit_at(bits, c01, k) << 2) | (bit_at(bits, c01, k + 1) << 3)
            | (bit_at(bits, c10, k) << 4) | (bit_at(bits, c10, k + 1) << 5)
            | (bit_at(bits, c11, k) << 6) | (bit_at(bits, c11, k + 1) << 7))


@wp.kernel
def count_columns(bits: wp.array2d(dtype=wp.uint32), res: int, words: int,
                  num_patches: wp.array(dtype=wp.int32),
                  crossing_count: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.vec3i)):
    """Per column of cubes (ci, cj): (active cubes, dual vertices, vertex-edge pairs).

    Whole 32-cube words without a sign change are skipped with a few bit operations.
    """
    col = wp.tid()
    ci = col / res
    cj = col - ci * res
    r1 = res + 1
    c00 = ci * r1 + cj
    c10 = c00 + r1
    na = int(0)
    nv = int(0)
    npairs = int(0)
    for w in range(words):
        act = active_word(bits, c00, c00 + 1, c10, c10 + 1, w, words, res)
        if act != wp.uint32(0):
            for b in range(32):
                if ((act >> wp.uint32(b)) & wp.uint32(1)) != wp.uint32(0):
                    cfg = cube_config(bits, c00, c00 + 1, c10, c10 + 1, w * 32 + b)
                    n = num_patches[cfg]
                    if n > 0:
                        na += 1
                        nv += n
                        npairs += crossing_count[cfg]
    counts[col] = wp.vec3i(na, nv, npairs)


@wp.kernel
def emit_columns(bits: wp.array2d(dtype=wp.uint32), res: int, words: int,
                 num_patches: wp.array(dtype=wp.int32), edge_patch: wp.array2d(dtype=wp.int32),
                 offsets: wp.array(dtype=wp.vec3i), active: wp.array(dtype=wp.int32),
                 config: wp.array(dtype=wp.int32), vert_offset: wp.array(dtype=wp.int32),
                 pair_cube: wp.array(dtype=wp.int32), pair_edge: wp.array(dtype=wp.int32),
                 pair_vert: wp.array(dtype=wp.int32), vert_edges: wp.array(dtype=float),
                 active_config: wp.array(dtype=wp.int32),
                 active_voff: wp.array(dtype=wp.int32), want_pairs: int):
    """Second pass: list the active cubes, their configuration and first dual vertex, and
    (with ``want_pairs``) one (cube, edge, vertex) *pair* per crossing edge of each cube.

    ``config`` and ``vert_offset`` are dense per cube but only written (and only valid) at
    active cubes; ``active_config`` / ``active_voff`` hold the same per active cube (a
    compact copy that later extractions with the same buffers do not overwrite).
    ``vert_edges[v]`` counts the crossing edges of dual vertex v.
    """
    col = wp.tid()
    o = offsets[col]
    if o[0] < 0:
        return
    ci = col / res
    cj = col - ci * res
    r1 = res + 1
    c00 = ci * r1 + cj
    c10 = c00 + r1
    a = o[0]
    v = o[1]
    q = o[2]
    for w in range(words):
        act = active_word(bits, c00, c00 + 1, c10, c10 + 1, w, words, res)
        if act != wp.uint32(0):
            for b in range(32):
                if ((act >> wp.uint32(b)) & wp.uint32(1)) != wp.uint32(0):
                    ck = w * 32 + b
                    cfg = cube_config(bits, c00, c00 + 1, c10, c10 + 1, ck)
                    n = num_patches[cfg]
                    if n > 0:
                        c = (ci * res + cj) * res + ck
                        active[a] = c
                        config[c] = cfg
                        vert_offset[c] = v
                        active_config[a] = cfg
                        active_voff[a] = v
                        if want_pairs != 0:
                            for p in range(n):
                                vert_edges[v + p] = 0.0
                            for e in range(12):
                                pe = edge_patch[cfg, e]
                                if pe >= 0:
                                    pair_cube[q] = c
                                    pair_edge[q] = e
                                    pair_vert[q] = v + pe
                                    vert_edges[v + pe] = vert_edges[v + pe] + 1.0
                                    q += 1
                        a += 1
                        v += n


@wp.func
def crosses(cfg: int, e: int) -> bool:
    """True when local edge e of a cube with configuration cfg has a sign change."""
    l0 = local_index(local_corner(e, 0))
    l1 = local_index(local_corner(e, 1))
    return ((cfg >> l0) & 1) != ((cfg >> l1) & 1)


@wp.func
def owned_edge_interior(axis: int, ci: int, cj: int, ck: int, res: int) -> bool:
    """True when the cube's owned edge along ``axis`` (local m = 3) has 4 cubes in the grid."""
    ok = True
    if axis == 0:
        ok = cj <= res - 2 and ck <= res - 2
    elif axis == 1:
        ok = ci <= res - 2 and ck <= res - 2
    else:
        ok = ci <= res - 2 and cj <= res - 2
    return ok


@wp.kernel
def count_quads(active: wp.array(dtype=wp.int32), config: wp.array(dtype=wp.int32), res: int,
                quad_count: wp.array(dtype=wp.int32)):
    """Quads owned by each active cube: its crossing edges with local m = 3 (0 .. 3).

    Every interior grid edge is the m = 3 edge of exactly one cube, which emits its quad.
    """
    a = wp.tid()
    c = active[a]
    ijk = cube_ijk(c, res)
    ci = ijk[0]
    cj = ijk[1]
    ck = ijk[2]
    cfg = config[c]
    n = int(0)
    for axis in range(3):
        if crosses(cfg, 4 * axis + 3) and owned_edge_interior(axis, ci, cj, ck, res):
            n += 1
    quad_count[a] = n


@wp.func
def ring_cube(axis: int, slot: int, ci: int, cj: int, ck: int, res: int) -> wp.vec2i:
    """Cube flat index and local edge of position ``slot`` (0 .. 3) around an owned edge.

    The four cubes are listed counter-clockwise seen from the +axis end of the edge.
    """
    # (offset along the first other axis, along the second, local m) per slot
    d0 = int(0)
    d1 = int(0)
    m = int(3)
    if axis == 1:
        # CCW about +y runs z -> x: slots (z-, x-), (z+, x-), (z+, x+), (z-, x+)
        if slot == 1:
            d1 = 1
            m = 2
        elif slot == 2:
            d0 = 1
            d1 = 1
            m = 0
        elif slot == 3:
            d0 = 1
            m = 1
    else:
        # CCW about +x runs y -> z and about +z runs x -> y: (-, -), (+, -), (+, +), (-, +)
        if slot == 1:
            d0 = 1
            m = 1
        elif slot == 2:
            d0 = 1
            d1 = 1
            m = 0
        elif slot == 3:
            d1 = 1
            m = 2
    qi = ci
    qj = cj
    qk = ck
    if axis == 0:
        qj = cj + d0
        qk = ck + d1
    elif axis == 1:
        qi = ci + d0
        qk = ck + d1
    else:
        qi = ci + d0
        qj = cj + d1
    return wp.vec2i((qi * res + qj) * res + qk, 4 * axis + m)


@wp.kernel
def write_quads(active: wp.array(dtype=wp.int32), config: wp.array(dtype=wp.int32),
                sdf: wp.array(dtype=float), res: int, quad_offset: wp.array(dtype=wp.int32),
                vert_offset: wp.array(dtype=wp.int32), edge_patch: wp.array2d(dtype=wp.int32),
                quads: wp.array(dtype=wp.vec4i), quad_cubes: wp.array(dtype=wp.vec4i)):
    """Emit each owned crossing edge's quad, oriented CCW seen from the +s (outside) side."""
    a = wp.tid()
    if a + AHEAD < active.shape[0]:
        # the ring cubes of a cube's owned edges lie in its column and the three next ones
        cn = active[a + AHEAD]
        for l in range(4):
            q = cn + (l / 2) * res * res + (l % 2) * res
            prefetch_i32(config, q)
            prefetch_i32(vert_offset, q)
    c = active[a]
    ijk = cube_ijk(c, res)
    ci = ijk[0]
    cj = ijk[1]
    ck = ijk[2]
    cfg = config[c]
    o = quad_offset[a]
    for axis in range(3):
        e = 4 * axis + 3
        if crosses(cfg, e) and owned_edge_interior(axis, ci, cj, ck, res):
            vs = wp.vec4i()
            cs = wp.vec4i()
            for slot in range(4):
                rc = ring_cube(axis, slot, ci, cj, ck, res)
                q = rc[0]
                vs[slot] = vert_offset[q] + edge_patch[config[q], rc[1]]
                cs[slot] = q
            # lower end inside: the surface faces +axis, the CCW ring is already outward
            lo = local_corner(e, 0)
            if sdf[corner_flat(ci + lo[0], cj + lo[1], ck + lo[2], res)] >= 0.0:
                vs = wp.vec4i(vs[0], vs[3], vs[2], vs[1])
                cs = wp.vec4i(cs[0], cs[3], cs[2], cs[1])
            quads[o] = vs
            quad_cubes[o] = cs
            o += 1


@wp.func
def prefetch_quad_cubes(quad_cubes: wp.array(dtype=wp.vec4i), q: int,
                        per_cube: wp.array(dtype=float)):
    """Prefetch the per-cube values (gamma or its gradient) of quad ``q + AHEAD``'s four
    cubes.
    """
    if q + AHEAD < quad_cubes.shape[0]:
        cn = quad_cubes[q + AHEAD]
        for i in range(4):
            prefetch(per_cube, cn[i])


@wp.func
def diagonal_gammas(quad_cubes: wp.array(dtype=wp.vec4i), q: int, gamma: wp.array(dtype=float),
                    use_gamma: int) -> wp.vec2:
    """``(g02, g13)`` of quad ``q``: the products of the mapped gammas of the cubes on each
    of its diagonals (cubes 0 and 2, 1 and 3); (1, 1), the neutral split, without gammas.
    """
    g02 = float(1.0)
    g13 = float(1.0)
    if use_gamma != 0:
        cs = quad_cubes[q]
        g02 = map_gamma(gamma[cs[0]]) * map_gamma(gamma[cs[2]])
        g13 = map_gamma(gamma[cs[1]]) * map_gamma(gamma[cs[3]])
    return wp.vec2(g02, g13)


@wp.kernel
def quad_centres(vertices: wp.array(dtype=wp.vec3), quads: wp.array(dtype=wp.vec4i),
                 quad_cubes: wp.array(dtype=wp.vec4i), gamma: wp.array(dtype=float),
                 use_gamma: int, first: int, out: wp.array(dtype=wp.vec3)):
    """Training-mode split vertex of each quad: gamma-weighted blend of its two diagonals.

    ``out[first + q] = (g02 (v0 + v2) / 2 + g13 (v1 + v3) / 2) / (g02 + g13)``.
    """
    q = wp.tid()
    if use_gamma != 0:
        prefetch_quad_cubes(quad_cubes, q, gamma)
    vs = quads[q]
    g = diagonal_gammas(quad_cubes, q, gamma, use_gamma)
    g02 = g[0]
    g13 = g[1]
    d02 = (vertices[vs[0]] + vertices[vs[2]]) * 0.5
    d13 = (vertices[vs[1]] + vertices[vs[3]]) * 0.5
    out[first + q] = (d02 * g02 + d13 * g13) / (g02 + g13)


@wp.kernel(enable_backward=False)
def quad_centres_backward(vertices: wp.array(dtype=wp.vec3), quads: wp.array(dtype=wp.vec4i),
                          quad_cubes: wp.array(dtype=wp.vec4i), gamma: wp.array(dtype=float),
                          use_gamma: int, first: int, want_gamma: int,
                          vertices_grad: wp.array(dtype=wp.vec3),
                          gamma_grad: wp.array(dtype=float)):
    """Hand-written adjoint of :func:`quad_centres` (the split vertices read from
    ``vertices_grad[first + q]``, their four quad corners and, with ``want_gamma``, the raw
    gamma of the four cubes added to).

    With ``G = g02 + g13`` and the split vertex ``m``: ``dm/dv0 = dm/dv2 = g02 / (2 G)``,
    ``dm/dv1 = dm/dv3 = g13 / (2 G)``, ``dm/dg02 = (d02 - m) / G``, ``dm/dg13 = (d13 - m) / G``;
    ``g02 = mg(c0) mg(c2)`` with ``mg(x) = 0.005 + 0.99 sigmoid(x)``,
    ``mg'(x) = 0.99 sigmoid(x) (1 - sigmoid(x))``. The products are those of
    :func:`diagonal_gammas`, formed here from the sigmoids the derivative needs.
    """
    q = wp.tid()
    if use_gamma != 0:
        prefetch_quad_cubes(quad_cubes, q, gamma)
        if want_gamma != 0:
            prefetch_quad_cubes(quad_cubes, q, gamma_grad)
    gm = vertices_grad[first + q]
    if gm[0] == 0.0 and gm[1] == 0.0 and gm[2] == 0.0:
        return
    vs = quads[q]
    cs = quad_cubes[q]
    sg = wp.vec4()
    mg = wp.vec4(1.0)
    if use_gamma != 0:
        for i in range(4):
            sg[i] = 1.0 / (1.0 + wp.exp(-gamma[cs[i]]))
            mg[i] = (1.0 - WEIGHT_SCALE) * 0.5 + WEIGHT_SCALE * sg[i]
    m0 = mg[0]
    m1 = mg[1]
    m2 = mg[2]
    m3 = mg[3]
    g02 = m0 * m2
    g13 = m1 * m3
    inv = 1.0 / (g02 + g13)
    a02 = gm * (0.5 * g02 * inv)
    a13 = gm * (0.5 * g13 * inv)
    wp.atomic_add(vertices_grad, vs[0], a02)
    wp.atomic_add(vertices_grad, vs[2], a02)
    wp.atomic_add(vertices_grad, vs[1], a13)
    wp.atomic_add(vertices_grad, vs[3], a13)
    if use_gamma != 0 and want_gamma != 0:
        d02 = (vertices[vs[0]] + vertices[vs[2]]) * 0.5
        d13 = (vertices[vs[1]] + vertices[vs[3]]) * 0.5
        mv = (d02 * g02 + d13 * g13) * inv
        b02 = wp.dot(gm, d02 - mv) * inv
        b13 = wp.dot(gm, d13 - mv) * inv
        for i in range(4):
            dmg = WEIGHT_SCALE * sg[i] * (1.0 - sg[i])
            g = float(0.0)
            if i == 0:
                g = b02 * m2
            elif i == 2:
                g = b02 * m0
            elif i == 1:
                g = b13 * m3
            else:
                g = b13 * m1
            wp.atomic_add(gamma_grad, cs[i], g * dmg)


@wp.kernel
def split_quads_train(quads: wp.array(dtype=wp.vec4i), first: int,
                      tris: wp.array(dtype=wp.int32)):
    """Four triangles per quad around its split vertex ``first + q`` (orientation kept)."""
    q = wp.tid()
    vs = quads[q]
    m = first + q
    for t in range(4):
        tris[12 * q + 3 * t] = vs[t]
        tris[12 * q + 3 * t + 1] = vs[(t + 1) % 4]
        tris[12 * q + 3 * t + 2] = m


@wp.kernel
def split_quads_infer(quads: wp.array(dtype=wp.vec4i), quad_cubes: wp.array(dtype=wp.vec4i),
                      gamma: wp.array(dtype=float), use_gamma: int,
                      tris: wp.array(dtype=wp.int32)):
    """Two triangles per quad, cut along the diagonal with the larger gamma product."""
    q = wp.tid()
    if use_gamma != 0:
        prefetch_quad_cubes(quad_cubes, q, gamma)
    vs = quads[q]
    g = diagonal_gammas(quad_cubes, q, gamma, use_gamma)
    if g[0] >= g[1]:
        tris[6 * q + 0] = vs[0]
        tris[6 * q + 1] = vs[1]
        tris[6 * q + 2] = vs[2]
        tris[6 * q + 3] = vs[0]
        tris[6 * q + 4] = vs[2]
        tris[6 * q + 5] = vs[3]
    else:
        tris[6 * q + 0] = vs[0]
        tris[6 * q + 1] = vs[1]
        tris[6 * q + 2] = vs[3]
        tris[6 * q + 3] = vs[1]
        tris[6 * q + 4] = vs[2]
        tris[6 * q + 5] = vs[3]


@wp.func
def corner_of(l: int) -> wp.vec3i:
    """Offset (dx, dy, dz) of local corner l = 4 dx + 2 dy + dz."""
    return wp.vec3i(l / 4, (l / 2) % 2, l % 2)


@wp.func
def prefetch_cube(sdf: wp.array(dtype=float), res: int, w12: wp.array2d(dtype=float),
                  use12: int, w8: wp.array2d(dtype=float), use8: int, c: int):
    """Prefetch what cube ``c`` reads: its four corner columns of ``sdf`` and, where used,
    its rows of the per-edge (12) and per-corner (8) weight arrays.
    """
    ijk = cube_ijk(c, res)
    for l in range(4):
        prefetch(sdf, corner_flat(ijk[0] + l / 2, ijk[1] + l % 2, ijk[2], res))
    if use12 != 0:
        prefetch_row(w12, c, 12)
    if use8 != 0:
        prefetch_row(w8, c, 8)


@wp.kernel(enable_backward=False)
def cube_positions(sdf: wp.array(dtype=float), res: int, active: wp.array(dtype=wp.int32),
                   active_config: wp.array(dtype=wp.int32),
                   active_voff: wp.array(dtype=wp.int32),
                   edge_patch: wp.array2d(dtype=wp.int32), beta: wp.array2d(dtype=float),
                   use_beta: int, alpha: wp.array2d(dtype=float), use_alpha: int,
                   inv_pairs: float, tanh_w: wp.array2d(dtype=float),
                   vertices: wp.array(dtype=wp.vec3), reg: wp.array(dtype=float)):
    """Dual vertices and the regulariser, one thread per active cube (no tape; the adjoint
    is :func:`cube_positions_backward`).

    The formulas of the per-pair reference kernels (``o2g_warp.reference.flexicubes_kernels``:
    ``pair_crossings`` / ``vertex_divide`` / ``pair_distances`` / ``pair_deviation``) in
    the same order, with the sums of a cube's patches kept in registers instead of atomics
    (all crossing edges of a dual vertex belong to its cube),
    the alpha-weighted corner values computed once per corner instead of once per edge, and
    each divisor (an edge's ``s1 - s0``, a patch's weight sum and edge count) inverted once
    and multiplied (equal to the per-pair kernels to rounding).
    ``tanh_w[a]`` receives ``tanh`` of the cube's raw alpha (columns 0-7, with ``use_alpha``)
    and of the raw beta of its crossing edges (columns 8-19, with ``use_beta``) for the
    adjoint.
    """
    a = wp.tid()
    if a + AHEAD < active.shape[0]:
        prefetch_cube(sdf, res, beta, use_beta, alpha, use_alpha, active[a + AHEAD])
    c = active[a]
    ijk = cube_ijk(c, res)
    ci = ijk[0]
    cj = ijk[1]
    ck = ijk[2]
    cfg = active_config[a]
    v0 = active_voff[a]
    sc = mat24()
    for l in range(8):
        o = corner_of(l)
        sv = sdf[corner_flat(ci + o[0], cj + o[1], ck + o[2], res)]
        if use_alpha != 0:
            t = fast_tanh(alpha[c, l])
            tanh_w[a, l] = t
            sv = sv * (1.0 + WEIGHT_SCALE * t)
        sc[l / 4, l % 4] = sv
    h = 2.0 / float(res)
    ux = mat34()
    uy = mat34()
    uz = mat34()
    nx = wp.vec4()
    ny = wp.vec4()
    nz = wp.vec4()
    den = wp.vec4()
    cnt = wp.vec4()
    npatch = int(0)
    for e in range(12):
        p = edge_patch[cfg, e]
        if p >= 0:
            o0 = local_corner(e, 0)
            o1 = local_corner(e, 1)
            l0 = local_index(o0)
            l1 = local_index(o1)
            s0 = sc[l0 / 4, l0 % 4]
            s1 = sc[l1 / 4, l1 % 4]
            x0 = wp.vec3(-1.0 + h * float(ci + o0[0]), -1.0 + h * float(cj + o0[1]),
                         -1.0 + h * float(ck + o0[2]))
            x1 = wp.vec3(-1.0 + h * float(ci + o1[0]), -1.0 + h * float(cj + o1[1]),
                         -1.0 + h * float(ck + o1[2]))
            idd = 1.0 / (s1 - s0)
            u = (x0 * s1 - x1 * s0) * idd
            ux[e / 4, e % 4] = u[0]
            uy[e / 4, e % 4] = u[1]
            uz[e / 4, e % 4] = u[2]
            b = float(1.0)
            if use_beta != 0:
                t = fast_tanh(beta[c, e])
                tanh_w[a, 8 + e] = t
                b = 1.0 + WEIGHT_SCALE * t
            bu = b * u
            nx[p] += bu[0]
            ny[p] += bu[1]
            nz[p] += bu[2]
            den[p] += b
            cnt[p] += 1.0
            npatch = wp.max(npatch, p + 1)
    vx = wp.vec4()
    vy = wp.vec4()
    vz = wp.vec4()
    icnt = wp.vec4()
    for p in range(npatch):
        vp = wp.vec3(nx[p], ny[p], nz[p]) * (1.0 / den[p])
        icnt[p] = 1.0 / cnt[p]
        vertices[v0 + p] = vp
        vx[p] = vp[0]
        vy[p] = vp[1]
        vz[p] = vp[2]
    dist = mat34()
    dm = wp.vec4()
    for e in range(12):
        p = edge_patch[cfg, e]
        if p >= 0:
            d = wp.length(wp.vec3(ux[e / 4, e % 4], uy[e / 4, e % 4], uz[e / 4, e % 4])
                          - wp.vec3(vx[p], vy[p], vz[p]))
            dist[e / 4, e % 4] = d
            dm[p] += d * icnt[p]
    acc = float(0.0)
    for e in range(12):
        p = edge_patch[cfg, e]
        if p >= 0:
            acc += wp.abs(dist[e / 4, e % 4] - dm[p]) * inv_pairs
    wp.atomic_add(reg, 0, acc)


@wp.kernel(enable_backward=False)
def cube_positions_backward(sdf: wp.array(dtype=float), res: int,
                            active: wp.array(dtype=wp.int32),
                            active_config: wp.array(dtype=wp.int32),
                            active_voff: wp.array(dtype=wp.int32),
                            edge_patch: wp.array2d(dtype=wp.int32),
                            beta: wp.array2d(dtype=float), use_beta: int,
                            alpha: wp.array2d(dtype=float), use_alpha: int, inv_pairs: float,
                            tanh_w: wp.array2d(dtype=float), vertices: wp.array(dtype=wp.vec3),
                            vertices_grad: wp.array(dtype=wp.vec3),
                            reg_grad: wp.array(dtype=float), sdf_grad: wp.array(dtype=float),
                            beta_grad: wp.array2d(dtype=float),
                            alpha_grad: wp.array2d(dtype=float), want_sdf: int,
                            want_beta: int, want_alpha: int):
    """Hand-written adjoint of :func:`cube_positions`, one thread per active cube.

    With ``u_e = (x0 s1' - x1 s0') / D`` (``s' = alpha s``, ``D = s1' - s0'``), the dual
    vertex ``v = sum beta_e u_e / sum beta_e`` and ``reg = sum |d_e - mean_p d| / pairs``
    (``d_e = |u_e - v|``):
    ``dreg/dd_e = (sgn_e - mean_p sgn) / pairs`` (``sgn`` of ``d_e - mean_p d``, +1 at 0, as
    Warp's ``abs`` adjoint), ``dd_e/du_e = -dd_e/dv = (u_e - v) / d_e``,
    ``dv/du_e = beta_e / sum beta``, ``dv/dbeta_e = (u_e - v) / sum beta``,
    ``du/ds1' = (x0 - u) / D``, ``du/ds0' = (u - x1) / D``. ``sdf_grad`` gets one atomic per
    corner (a corner is shared by eight cubes); a cube's weight rows are its own. The tanh of
    the raw weights come from the forward pass (``tanh_w``).
    """
    a = wp.tid()
    c = active[a]
    ijk = cube_ijk(c, res)
    ci = ijk[0]
    cj = ijk[1]
    ck = ijk[2]
    cfg = active_config[a]
    v0 = active_voff[a]
    g_reg = reg_grad[0] * inv_pairs
    sr = mat24()
    am = mat24()
    # tanh of the raw weights (from the forward pass), kept for their derivatives 1 - tanh^2
    ta = mat24()
    tb = mat34()
    for l in range(8):
        o = corner_of(l)
        sr[l / 4, l % 4] = sdf[corner_flat(ci + o[0], cj + o[1], ck + o[2], res)]
        am[l / 4, l % 4] = 1.0
        if use_alpha != 0:
            t = tanh_w[a, l]
            ta[l / 4, l % 4] = t
            am[l / 4, l % 4] = 1.0 + WEIGHT_SCALE * t
    h = 2.0 / float(res)
    # forward replay: distances and their patch means (the vertices are stored)
    den = wp.vec4()
    cnt = wp.vec4()
    for e in range(12):
        p = edge_patch[cfg, e]
        if p >= 0:
            b = float(1.0)
            if use_beta != 0:
                t = tanh_w[a, 8 + e]
                tb[e / 4, e % 4] = t
                b = 1.0 + WEIGHT_SCALE * t
            den[p] += b
            cnt[p] += 1.0
    vx = wp.vec4()
    vy = wp.vec4()
    vz = wp.vec4()
    icnt = wp.vec4()
    iden = wp.vec4()
    for p in range(4):
        if cnt[p] > 0.0:
            icnt[p] = 1.0 / cnt[p]
            iden[p] = 1.0 / den[p]
            vp = vertices[v0 + p]
            vx[p] = vp[0]
            vy[p] = vp[1]
            vz[p] = vp[2]
    ux = mat34()
    uy = mat34()
    uz = mat34()
    ddi = mat34()
    dist = mat34()
    dm = wp.vec4()
    for e in range(12):
        p = edge_patch[cfg, e]
        if p >= 0:
            l0 = local_index(local_corner(e, 0))
            l1 = local_index(local_corner(e, 1))
            s0 = sr[l0 / 4, l0 % 4] * am[l0 / 4, l0 % 4]
            s1 = sr[l1 / 4, l1 % 4] * am[l1 / 4, l1 % 4]
            o0 = local_corner(e, 0)
            o1 = local_corner(e, 1)
            x0 = wp.vec3(-1.0 + h * float(ci + o0[0]), -1.0 + h * float(cj + o0[1]),
                         -1.0 + h * float(ck + o0[2]))
            x1 = wp.vec3(-1.0 + h * float(ci + o1[0]), -1.0 + h * float(cj + o1[1]),
                         -1.0 + h * float(ck + o1[2]))
            idd = 1.0 / (s1 - s0)
            u = (x0 * s1 - x1 * s0) * idd
            ux[e / 4, e % 4] = u[0]
            uy[e / 4, e % 4] = u[1]
            uz[e / 4, e % 4] = u[2]
            ddi[e / 4, e % 4] = idd
            d = wp.length(u - wp.vec3(vx[p], vy[p], vz[p]))
            dist[e / 4, e % 4] = d
            dm[p] += d * icnt[p]
    ssum = wp.vec4()
    for e in range(12):
        p = edge_patch[cfg, e]
        if p >= 0:
            if dist[e / 4, e % 4] - dm[p] < 0.0:
                ssum[p] -= 1.0
            else:
                ssum[p] += 1.0
    # reg -> d_e -> (u_e, v_p); the vertex adjoints gather first, then flow to the edges
    gvx = wp.vec4()
    gvy = wp.vec4()
    gvz = wp.vec4()
    for p in range(4):
        if cnt[p] > 0.0:
            g = vertices_grad[v0 + p]
            gvx[p] = g[0]
            gvy[p] = g[1]
            gvz[p] = g[2]
    gux = mat34()
    guy = mat34()
    guz = mat34()
    if g_reg != 0.0:
        for e in range(12):
            p = edge_patch[cfg, e]
            if p >= 0:
                d = dist[e / 4, e % 4]
                if d > 0.0:
                    sg = float(1.0)
                    if d - dm[p] < 0.0:
                        sg = -1.0
                    gd = g_reg * (sg - ssum[p] * icnt[p])
                    u = wp.vec3(ux[e / 4, e % 4], uy[e / 4, e % 4], uz[e / 4, e % 4])
                    n = (u - wp.vec3(vx[p], vy[p], vz[p])) * (gd / d)
                    gux[e / 4, e % 4] = n[0]
                    guy[e / 4, e % 4] = n[1]
                    guz[e / 4, e % 4] = n[2]
                    gvx[p] -= n[0]
                    gvy[p] -= n[1]
                    gvz[p] -= n[2]
    gs = mat24()
    for e in range(12):
        p = edge_patch[cfg, e]
        if p >= 0:
            u = wp.vec3(ux[e / 4, e % 4], uy[e / 4, e % 4], uz[e / 4, e % 4])
            gv = wp.vec3(gvx[p], gvy[p], gvz[p])
            b = float(1.0)
            if use_beta != 0:
                t = tb[e / 4, e % 4]
                b = 1.0 + WEIGHT_SCALE * t
                if want_beta != 0:
                    gb = wp.dot(u - wp.vec3(vx[p], vy[p], vz[p]), gv) * iden[p]
                    beta_grad[c, e] = beta_grad[c, e] + gb * WEIGHT_SCALE * (1.0 - t * t)
            gu = wp.vec3(gux[e / 4, e % 4], guy[e / 4, e % 4], guz[e / 4, e % 4])
            gu = gu + gv * (b * iden[p])
            o0 = local_corner(e, 0)
            o1 = local_corner(e, 1)
            l0 = local_index(o0)
            l1 = local_index(o1)
            s0 = sr[l0 / 4, l0 % 4] * am[l0 / 4, l0 % 4]
            s1 = sr[l1 / 4, l1 % 4] * am[l1 / 4, l1 % 4]
            x0 = wp.vec3(-1.0 + h * float(ci + o0[0]), -1.0 + h * float(cj + o0[1]),
                         -1.0 + h * float(ck + o0[2]))
            x1 = wp.vec3(-1.0 + h * float(ci + o1[0]), -1.0 + h * float(cj + o1[1]),
                         -1.0 + h * float(ck + o1[2]))
            idd = ddi[e / 4, e % 4]
            gs[l1 / 4, l1 % 4] += wp.dot(gu, x0 - u) * idd
            gs[l0 / 4, l0 % 4] += wp.dot(gu, u - x1) * idd
    for l in range(8):
        gl = gs[l / 4, l % 4]
        if gl != 0.0:
            o = corner_of(l)
            if want_sdf != 0:
                wp.atomic_add(sdf_grad, corner_flat(ci + o[0], cj + o[1], ck + o[2], res),
                              gl * am[l / 4, l % 4])
            if want_alpha != 0 and use_alpha != 0:
                t = ta[l / 4, l % 4]
                alpha_grad[c, l] = (alpha_grad[c, l]
                                    + gl * sr[l / 4, l % 4] * WEIGHT_SCALE * (1.0 - t * t))


@wp.kernel
def mark_quad_cubes(quad_cubes: wp.array(dtype=wp.vec4i), mark: wp.array(dtype=wp.int32),
                    counts: wp.array(dtype=wp.int32)):
    """Set ``mark[c] = 1`` for the four cubes ``c >= 0`` of each quad, counting the distinct
    cubes into ``counts[0]``. Launch dim (Q,); ``mark`` (res^3,) zero before.
    """
    q = quad_cubes[wp.tid()]
    for j in range(4):
        c = q[j]
        if c >= 0:
            if mark[c] == 0:
                mark[c] = 1
                wp.atomic_add(counts, 0, 1)


@wp.kernel
def gather_marks(active: wp.array(dtype=wp.int32), mark: wp.array(dtype=wp.int32),
                 marked: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32)):
    """``marked[a] = mark[active[a]]``, counted into ``counts[1]``, and the mark cleared
    (``mark`` is zero again where the marked cubes are all active). Launch dim (A,).
    """
    a = wp.tid()
    c = active[a]
    m = mark[c]
    marked[a] = m
    if m != 0:
        mark[c] = 0
        wp.atomic_add(counts, 1, 1)
