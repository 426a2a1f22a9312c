"""Top-down height-map rasterizer of a triangle mesh (supplement eqs. A3-A4), Warp kernels.

A mesh in tile-normalised coordinates [-1, 1]^3 is projected onto an R x R grid of the
xy plane; pixel (u, v) has its centre at x = -1 + (2u + 1) / R, y = -1 + (2v + 1) / R
(u along x, v along y, the indexing of eq. A1). Per pixel the top surface is found in two
non-differentiable passes (``raster_top`` keeps the largest (height, triangle id) key with
one 64-bit ``atomic_max``, ``decode_top`` reads the triangle id back) and one differentiable pass
(``raster_interpolate``) re-evaluates the barycentric height and the face normal of the
winning triangle from the vertices, so Warp's tape carries gradients to the vertices without
differentiating through the max.
"""

from __future__ import annotations

import warp as wp

EMPTY_TRI = -1
"""Triangle id of a pixel that no triangle covers."""


@wp.func
def to_pixel(p: wp.vec3, res: float) -> wp.vec2:
    """Eq. A3: normalised (x, y) in [-1, 1] to continuous pixel coordinates in [0, R]."""
    return wp.vec2((p[0] + 1.0) * 0.5 * res, (p[1] + 1.0) * 0.5 * res)


@wp.func
def pixel_box(a: wp.vec2, b: wp.vec2, c: wp.vec2, res: int) -> wp.vec4i:
    """(u0, u1, v0, v1): the pixels whose centres may lie in triangle abc, clipped to R."""
    return wp.vec4i(wp.max(int(wp.ceil(wp.min(a[0], wp.min(b[0], c[0])) - 0.5)), 0),
                    wp.min(int(wp.floor(wp.max(a[0], wp.max(b[0], c[0])) - 0.5)), res - 1),
                    wp.max(int(wp.ceil(wp.min(a[1], wp.min(b[1], c[1])) - 0.5)), 0),
                    wp.min(int(wp.floor(wp.max(a[1], wp.max(b[1], c[1])) - 0.5)), res - 1))


@wp.func
def edge_fn(a: wp.vec2, b: wp.vec2, p: wp.vec2) -> float:
    """Twice the signed area of triangle (a, b, p)."""
    return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])


@wp.func
def tri_pixel_height(a: wp.vec2, b: wp.vec2, c: wp.vec2, za: float, zb: float, zc: float,
                     p: wp.vec2, area: float) -> wp.vec2:
    """Barycentric height at ``p`` and a coverage flag (1 inside or on an edge, else 0)."""
    w0 = edge_fn(b, c, p) / area
    w1 = edge_fn(c, a, p) / area
    w2 = 1.0 - w0 - w1
    eps = -1.0e-6
    inside = 0.0
    if w0 >= eps and w1 >= eps and w2 >= eps:
        inside = 1.0
    return wp.vec2(w0 * za + w1 * zb + w2 * zc, inside)


TRI_BITS = wp.constant(wp.int64(8388608))
"""``2^23``: the triangle id occupies the low 23 bits of a z-buffer key (< 8.4 M triangles)."""

TRI_MASK = wp.constant(wp.int64(8388607))
"""``2^23 - 1``: ``key & TRI_MASK`` is the triangle id (two's complement keeps the low bits)."""

Z_LIMIT = wp.constant(549755813888.0)
"""``2^39``: scaled heights are clamped to +-2^39, so ``key`` never overflows 64 bits."""

EMPTY_KEY = wp.constant(wp.int64(-9223372036854775807))
"""Key of a pixel no triangle covers (below every real key, which are >= -2^62)."""


@wp.func
def top_key(z: float, z_scale: float, f: int) -> wp.int64:
    """Z-buffer key of triangle f at height z: larger z wins, equal z the larger id.

    ``z_scale`` is a power of two with ``|z| z_scale <= 2^38`` (``raster.key_scale``), so
    ``int64(z z_scale)`` keeps the order of all float32 heights above ``2^-15`` of the
    height bound apart; closer heights count as a tie.
    """
    q = wp.clamp(z * z_scale, -Z_LIMIT, Z_LIMIT)
    return wp.int64(q) * TRI_BITS + wp.int64(f)


@wp.kernel
def raster_top(verts: wp.array(dtype=wp.vec3), tris: wp.array(dtype=wp.int32), res: int,
               min_area: float, z_scale: float, keys: wp.array2d(dtype=wp.int64)):
    """One thread per triangle: the top triangle per pixel as the largest (height, id) key.

    Args:
        verts: (V,) vertices, normalised coordinates.
        tris: (3F,) vertex indices.
        res: Grid size R.
        min_area: Triangles whose doubled projected area (pixels^2) is below this are skipped
            (vertical facades cover no pixel centre).
        z_scale: Height scale of the keys (see :func:`top_key`).
        keys: (R, R) output, initialised to ``EMPTY_KEY`` by the caller.
    """
    f = wp.tid()
    ia = tris[3 * f]
    ib = tris[3 * f + 1]
    ic = tris[3 * f + 2]
    rf = float(res)
    pa = verts[ia]
    pb = verts[ib]
    pc = verts[ic]
    a = to_pixel(pa, rf)
    b = to_pixel(pb, rf)
    c = to_pixel(pc, rf)
    area = edge_fn(a, b, c)
    if wp.abs(area) < min_area:
        return
    box = pixel_box(a, b, c, res)
    inv = 1.0 / area
    for u in range(box[0], box[1] + 1):
        for v in range(box[2], box[3] + 1):
            p = wp.vec2(float(u) + 0.5, float(v) + 0.5)
            w0 = edge_fn(b, c, p) * inv
            w1 = edge_fn(c, a, p) * inv
            w2 = 1.0 - w0 - w1
            if w0 >= -1.0e-6 and w1 >= -1.0e-6 and w2 >= -1.0e-6:
                wp.atomic_max(keys, u, v, top_key(w0 * pa[2] + w1 * pb[2] + w2 * pc[2],
                                                  z_scale, f))


@wp.func
def key_tri(k: wp.int64) -> int:
    """The triangle id of a z-buffer key (``EMPTY_TRI`` for ``EMPTY_KEY``)."""
    f = int(EMPTY_TRI)
    if k != EMPTY_KEY:
        f = int(k & TRI_MASK)
    return f


@wp.kernel
def decode_top(keys: wp.array2d(dtype=wp.int64), tri_id: wp.array2d(dtype=wp.int32)):
    """Triangle id per pixel from its key (``EMPTY_TRI`` where no triangle covers it); one
    thread per row.
    """
    u = wp.tid()
    for v in range(keys.shape[1]):
        tri_id[u, v] = key_tri(keys[u, v])


@wp.kernel
def encode_ids(tri_id: wp.array2d(dtype=wp.int32), keys: wp.array2d(dtype=wp.int64)):
    """Keys that decode to the given triangle ids (height 0; ``EMPTY_KEY`` where negative),
    one thread per pixel.
    """
    u, v = wp.tid()
    f = tri_id[u, v]
    k = wp.int64(EMPTY_KEY)
    if f >= 0:
        k = wp.int64(f)
    keys[u, v] = k


@wp.kernel
def raster_interpolate(verts: wp.array(dtype=wp.vec3), tris: wp.array(dtype=wp.int32),
                       tri_id: wp.array2d(dtype=wp.int32), res: int, empty_height: float,
                       height: wp.array2d(dtype=float), normal: wp.array2d(dtype=wp.vec3)):
    """Pass 3, one thread per pixel, differentiable: height and unit normal of the top surface.

    The normal is the face normal of the winning triangle, oriented to point up (+z).
    Uncovered pixels get ``empty_height`` and the normal (0, 0, 1).

    Args:
        verts: (V,) vertices (gradients flow to them).
        tris: (3F,) vertex indices.
        tri_id: (R, R) winning triangle per pixel from pass 2.
        res: Grid size R.
        empty_height: Height written where no triangle covers the pixel.
        height: (R, R) output heights (normalised z).
        normal: (R, R) output unit normals.
    """
    u, v = wp.tid()
    f = tri_id[u, v]
    if f < 0:
        height[u, v] = empty_height
        normal[u, v] = wp.vec3(0.0, 0.0, 1.0)
        return
    pa = verts[tris[3 * f]]
    pb = verts[tris[3 * f + 1]]
    pc = verts[tris[3 * f + 2]]
    rf = float(res)
    a = to_pixel(pa, rf)
    b = to_pixel(pb, rf)
    c = to_pixel(pc, rf)
    area = edge_fn(a, b, c)
    p = wp.vec2(float(u) + 0.5, float(v) + 0.5)
    hz = tri_pixel_height(a, b, c, pa[2], pb[2], pc[2], p, area)
    height[u, v] = hz[0]
    n = wp.cross(pb - pa, pc - pa)
    if n[2] < 0.0:
        n = -n
    normal[u, v] = wp.normalize(n)


@wp.func
def up_unit_normal(pa: wp.vec3, pb: wp.vec3, pc: wp.vec3) -> wp.vec3:
    """Unit normal of triangle (pa, pb, pc) oriented up (+z); +z for a degenerate one."""
    n = wp.cross(pb - pa, pc - pa)
    if n[2] < 0.0:
        n = -n
    ln = wp.length(n)
    out = wp.vec3(0.0, 0.0, 1.0)
    if ln > 0.0:
        out = n / ln
    return out


@wp.func
def up_unit_normal_adjoint(pa: wp.vec3, pb: wp.vec3, pc: wp.vec3, g: wp.vec3):
    """Hand-written adjoint of :func:`up_unit_normal` for the normal gradient ``g``:
    ``(dL/db, dL/dc)``, with ``dL/da = -(dL/db + dL/dc)``; zero for a degenerate triangle.

    With ``c = (b - a) x (c - a)``, ``s`` its orientation sign and ``n = s c / |c|``:
    ``dL/dc = s (g - n (n . g)) / |c|``, then ``dL/db = (c - a) x dL/dc`` and
    ``dL/dc_v = dL/dc x (b - a)``.
    """
    e1 = pb - pa
    e2 = pc - pa
    n = wp.cross(e1, e2)
    sg = 1.0
    if n[2] < 0.0:
        sg = -1.0
    ln = wp.length(n)
    g1 = wp.vec3()
    g2 = wp.vec3()
    if ln > 0.0:
        nu = n / ln
        gc = (g - nu * wp.dot(nu, g)) * (sg / ln)
        g1 = wp.cross(e2, gc)
        g2 = wp.cross(gc, e1)
    return g1, g2


@wp.kernel
def face_normals(verts: wp.array(dtype=wp.vec3), tris: wp.array(dtype=wp.int32),
                 normals: wp.array(dtype=wp.vec3)):
    """Unit face normal per triangle, oriented up (+z), differentiable.

    Args:
        verts: (V,) vertices.
        tris: (3F,) vertex indices.
        normals: (F,) output.
    """
    f = wp.tid()
    normals[f] = up_unit_normal(verts[tris[3 * f]], verts[tris[3 * f + 1]],
                                verts[tris[3 * f + 2]])


@wp.kernel(enable_backward=False)
def face_normals_backward(verts: wp.array(dtype=wp.vec3), tris: wp.array(dtype=wp.int32),
                          normals_grad: wp.array(dtype=wp.vec3), scale: wp.array(dtype=float),
                          verts_grad: wp.array(dtype=wp.vec3)):
    """Hand-written adjoint of :func:`face_normals` for the normal gradient
    ``g = scale[0] normals_grad`` (:func:`up_unit_normal_adjoint`); faces without a gradient
    are skipped.

    Args:
        verts: (V,) vertices.
        tris: (3F,) vertex indices.
        normals_grad: (F,) gradient w.r.t. the normals, up to ``scale``.
        scale: (1,) factor of ``normals_grad``.
        verts_grad: (V,) vertex gradients (added to).
    """
    f = wp.tid()
    g = normals_grad[f]
    if g[0] == 0.0 and g[1] == 0.0 and g[2] == 0.0:
        return
    ia = tris[3 * f]
    ib = tris[3 * f + 1]
    ic = tris[3 * f + 2]
    g1, g2 = up_unit_normal_adjoint(verts[ia], verts[ib], verts[ic], g * scale[0])
    wp.atomic_add(verts_grad, ib, g1)
    wp.atomic_add(verts_grad, ic, g2)
    wp.atomic_sub(verts_grad, ia, g1 + g2)


@wp.kernel
def height_l1_fused(verts: wp.array(dtype=wp.vec3), tris: wp.array(dtype=wp.int32),
                    tri_id: wp.array2d(dtype=wp.int32), target: wp.array2d(dtype=float),
                    valid: wp.array2d(dtype=wp.uint8), res: int, empty_height: float,
                    inv_count: float, loss: wp.array(dtype=float)):
    """Eq. A4 straight from the mesh: ``loss += inv_count |h(u, v) - target(u, v)|``.

    ``h`` is the barycentric height of the pixel's winning triangle (as in
    :func:`raster_interpolate`), ``empty_height`` where none covers it; only valid target
    cells are visited, so the height map itself is never stored on the tape.

    Args:
        verts: (V,) vertices (gradients flow to them).
        tris: (3F,) vertex indices.
        tri_id: (R, R) winning triangle per pixel.
        target: (R, R) target heights.
        valid: (R, R) 1 where the target holds points.
        res: Grid size R.
        empty_height: Height of uncovered pixels.
        inv_count: 1 / |Omega|.
        loss: (1,) accumulator.
    """
    u, v = wp.tid()
    if valid[u, v] == wp.uint8(0):
        return
    f = tri_id[u, v]
    h = empty_height
    if f >= 0:
        pa = verts[tris[3 * f]]
        pb = verts[tris[3 * f + 1]]
        pc = verts[tris[3 * f + 2]]
        rf = float(res)
        a = to_pixel(pa, rf)
        b = to_pixel(pb, rf)
        c = to_pixel(pc, rf)
        hz = tri_pixel_height(a, b, c, pa[2], pb[2], pc[2], wp.vec2(float(u) + 0.5,
                                                                     float(v) + 0.5),
                              edge_fn(a, b, c))
        h = hz[0]
    wp.atomic_add(loss, 0, wp.abs(h - target[u, v]) * inv_count)
