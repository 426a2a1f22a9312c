"""Geometry losses of the Z-SDF optimisation (supplement eqs. A4-A6), Warp kernels.

- ``height_l1``: L_H, mean absolute height error over the valid target cells (A4).
- ``laplacian_accumulate`` + ``laplacian_loss``: uniform Laplacian (A5). Neighbour sums are
  gathered per triangle, so on a closed manifold every neighbour is counted exactly twice
  (once per incident triangle) and the average is the uniform 1-ring mean; on open borders a
  border neighbour counts once.
- ``normal_tv``: total variation of the rendered normal map (A6), with a small epsilon
  inside the square root so that the gradient at zero difference is zero, not NaN.

- ``pixel_losses`` + ``pixel_losses_backward``: L_H and the normal TV of face normals in one
  per-row pass over the pixels, with a hand-written adjoint (the optimisation loop's form).

Every kernel adds its term into a one-element ``loss`` array with ``atomic_add``.
"""

from __future__ import annotations

import warp as wp

from o2g_warp.kernels import heightmap as hk


@wp.kernel
def height_l1(pred: wp.array2d(dtype=float), target: wp.array2d(dtype=float),
              valid: wp.array2d(dtype=wp.uint8), inv_count: float,
              loss: wp.array(dtype=float)):
    """Eq. A4: ``loss += inv_count * |pred - target|`` over pixels with ``valid != 0``.

    Args:
        pred: (R, R) rendered heights.
        target: (R, R) target heights (max point height per cell).
        valid: (R, R) 1 where the target holds points.
        inv_count: 1 / |Omega|.
        loss: (1,) accumulator.
    """
    u, v = wp.tid()
    if valid[u, v] != wp.uint8(0):
        wp.atomic_add(loss, 0, wp.abs(pred[u, v] - target[u, v]) * inv_count)


@wp.kernel
def laplacian_count(tris: wp.array(dtype=wp.int32), count: wp.array(dtype=float)):
    """Neighbour counts per vertex (two per incident triangle); not differentiated.

    Args:
        tris: (3F,) vertex indices.
        count: (V,) output, zero-initialised.
    """
    f = wp.tid()
    for c in range(3):
        wp.atomic_add(count, tris[3 * f + c], 2.0)


@wp.kernel
def laplacian_accumulate(verts: wp.array(dtype=wp.vec3), tris: wp.array(dtype=wp.int32),
                         nsum: wp.array(dtype=wp.vec3)):
    """Sum of neighbour positions per vertex, gathered per triangle.

    Args:
        verts: (V,) vertices.
        tris: (3F,) vertex indices.
        nsum: (V,) output, zero-initialised.
    """
    f = wp.tid()
    ia = tris[3 * f]
    ib = tris[3 * f + 1]
    ic = tris[3 * f + 2]
    pa = verts[ia]
    pb = verts[ib]
    pc = verts[ic]
    wp.atomic_add(nsum, ia, pb + pc)
    wp.atomic_add(nsum, ib, pa + pc)
    wp.atomic_add(nsum, ic, pa + pb)


@wp.kernel
def laplacian_loss(verts: wp.array(dtype=wp.vec3), nsum: wp.array(dtype=wp.vec3),
                   count: wp.array(dtype=float), inv_num: float, loss: wp.array(dtype=float)):
    """Eq. A5: ``loss += inv_num * |v_i - mean of neighbours|^2`` (vertices in no triangle skip).

    Args:
        verts: (V,) vertices.
        nsum: (V,) neighbour sums from :func:`laplacian_accumulate`.
        count: (V,) neighbour counts from :func:`laplacian_count`.
        inv_num: 1 / |V|.
        loss: (1,) accumulator.
    """
    i = wp.tid()
    n = count[i]
    if n > 0.0:
        r = verts[i] - nsum[i] / n
        wp.atomic_add(loss, 0, wp.dot(r, r) * inv_num)


@wp.func
def _tv_pair(a: wp.vec3, b: wp.vec3, eps: float) -> float:
    d = a - b
    return wp.sqrt(wp.dot(d, d) + eps)


@wp.kernel
def normal_tv(normal: wp.array2d(dtype=wp.vec3), covered: wp.array2d(dtype=wp.int32),
              inv_pairs: float, eps: float, loss: wp.array(dtype=float)):
    """Eq. A6: ``loss += inv_pairs * (|n_uv - n_u+1,v| + |n_uv - n_u,v+1|)``.

    Pairs where either pixel is uncovered (``covered < 0``, the rasterizer's triangle id)
    contribute nothing; the mean runs over all R (R - 1) pairs of each direction.

    Args:
        normal: (R, R) unit normals.
        covered: (R, R) triangle id per pixel (negative = empty).
        inv_pairs: 1 / (R (R - 1)).
        eps: Added under the square root.
        loss: (1,) accumulator.
    """
    u, v = wp.tid()
    r = normal.shape[0]
    if covered[u, v] < 0:
        return
    acc = wp.float32(0.0)
    if u + 1 < r:
        if covered[u + 1, v] >= 0:
            acc += _tv_pair(normal[u, v], normal[u + 1, v], eps)
    if v + 1 < r:
        if covered[u, v + 1] >= 0:
            acc += _tv_pair(normal[u, v], normal[u, v + 1], eps)
    wp.atomic_add(loss, 0, acc * inv_pairs)


@wp.kernel
def weighted_total(lh: wp.array(dtype=float), lap: wp.array(dtype=float),
                   nrm: wp.array(dtype=float), reg: wp.array(dtype=float), w_lap: float,
                   w_nrm: float, w_reg: float, total: wp.array(dtype=float)):
    """``total = L_H + w_lap L_Lap + w_nrm L_Nrm + w_reg L_reg`` (one thread).

    Args:
        lh: (1,) height loss.
        lap: (1,) Laplacian loss.
        nrm: (1,) normal TV loss.
        reg: (1,) extractor regulariser.
        w_lap: Laplacian weight.
        w_nrm: Normal TV weight.
        w_reg: Regulariser weight.
        total: (1,) output.
    """
    total[0] = lh[0] + w_lap * lap[0] + w_nrm * nrm[0] + w_reg * reg[0]


@wp.kernel
def normal_tv_faces(face_n: wp.array(dtype=wp.vec3), tri_id: wp.array2d(dtype=wp.int32),
                    inv_pairs: float, eps: float, loss: wp.array(dtype=float)):
    """Eq. A6 from face normals: the rendered normal map is the winning face's normal, so a
    neighbour pair differs only where the pixels show different triangles.

    Same value as :func:`normal_tv` on the rendered normal map, less the constant
    ``sqrt(eps)`` of pairs inside one triangle; gradients flow to ``face_n``.

    Args:
        face_n: (F,) unit face normals.
        tri_id: (R, R) winning triangle per pixel (negative = empty).
        inv_pairs: 1 / (R (R - 1)).
        eps: Added under the square root.
        loss: (1,) accumulator.
    """
    u, v = wp.tid()
    r = tri_id.shape[0]
    f = tri_id[u, v]
    if f < 0:
        return
    acc = wp.float32(0.0)
    if u + 1 < r:
        g = tri_id[u + 1, v]
        if g >= 0 and g != f:
            acc += _tv_pair(face_n[f], face_n[g], eps)
    if v + 1 < r:
        g = tri_id[u, v + 1]
        if g >= 0 and g != f:
            acc += _tv_pair(face_n[f], face_n[g], eps)
    if acc > 0.0:
        wp.atomic_add(loss, 0, acc * inv_pairs)


@wp.func
def _face_tv(face_n: wp.array(dtype=wp.vec3), f: int, g: int, eps: float) -> float:
    """TV term of a neighbour pair showing triangles f and g (zero unless both differ, >= 0)."""
    out = wp.float32(0.0)
    if g >= 0 and g != f:
        out = _tv_pair(face_n[f], face_n[g], eps)
    return out


@wp.func
def _face_tv_adj(face_n: wp.array(dtype=wp.vec3), f: int, g: int, eps: float, scale: float,
                 face_grad: wp.array(dtype=wp.vec3)):
    """Adjoint of :func:`_face_tv` times ``scale``, added to ``face_grad``."""
    if g >= 0 and g != f:
        d = face_n[f] - face_n[g]
        gd = d * (scale / wp.sqrt(wp.dot(d, d) + eps))
        wp.atomic_add(face_grad, f, gd)
        wp.atomic_sub(face_grad, g, gd)


@wp.kernel
def pixel_losses(verts: wp.array(dtype=wp.vec3), tris: wp.array(dtype=wp.int32),
                 tri_id: wp.array2d(dtype=wp.int32), face_n: wp.array(dtype=wp.vec3),
                 target: wp.array2d(dtype=float), valid: wp.array2d(dtype=wp.uint8),
                 empty_height: float, inv_count: float, inv_pairs: float, eps: float,
                 lh: wp.array(dtype=float), tv: wp.array(dtype=float)):
    """Eqs. A4 and A6 in one pass, one thread per pixel row u (not recorded on a tape).

    ``lh += inv_count |h - target|`` over valid pixels (``h`` the barycentric height of the
    pixel's top triangle, ``empty_height`` where none) and ``tv += inv_pairs |n_f - n_g|_eps``
    over neighbour pairs showing different triangles (the forms of ``heightmap.height_l1_fused``
    and :func:`normal_tv_faces`); each row adds its sums once. The adjoint is
    :func:`pixel_losses_backward`.

    Args:
        verts: (V,) vertices.
        tris: (3F,) vertex indices.
        tri_id: (R, R) top triangle per pixel (negative = empty).
        face_n: (F,) unit face normals.
        target: (R, R) target heights.
        valid: (R, R) 1 where the target holds points.
        empty_height: Height of uncovered pixels.
        inv_count: 1 / |Omega|.
        inv_pairs: 1 / (R (R - 1)).
        eps: Added under the square root of the TV.
        lh: (1,) height-loss accumulator.
        tv: (1,) normal-TV accumulator.
    """
    u = wp.tid()
    r = tri_id.shape[0]
    rf = float(r)
    acc_h = wp.float32(0.0)
    acc_n = wp.float32(0.0)
    for v in range(r):
        f = tri_id[u, v]
        if valid[u, v] != wp.uint8(0):
            h = empty_height
            if f >= 0:
                pa = verts[tris[3 * f]]
                pb = verts[tris[3 * f + 1]]
                pc = verts[tris[3 * f + 2]]
                a = hk.to_pixel(pa, rf)
                b = hk.to_pixel(pb, rf)
                c = hk.to_pixel(pc, rf)
                h = hk.tri_pixel_height(a, b, c, pa[2], pb[2], pc[2],
                                        wp.vec2(float(u) + 0.5, float(v) + 0.5),
                                        hk.edge_fn(a, b, c))[0]
            acc_h += wp.abs(h - target[u, v])
        if f >= 0:
            if u + 1 < r:
                acc_n += _face_tv(face_n, f, tri_id[u + 1, v], eps)
            if v + 1 < r:
                acc_n += _face_tv(face_n, f, tri_id[u, v + 1], eps)
    wp.atomic_add(lh, 0, acc_h * inv_count)
    wp.atomic_add(tv, 0, acc_n * inv_pairs)


@wp.kernel
def pixel_losses_backward(verts: wp.array(dtype=wp.vec3), tris: wp.array(dtype=wp.int32),
                          tri_id: wp.array2d(dtype=wp.int32), face_n: wp.array(dtype=wp.vec3),
                          target: wp.array2d(dtype=float), valid: wp.array2d(dtype=wp.uint8),
                          inv_count: float, inv_pairs: float, eps: float,
                          adj_lh: wp.array(dtype=float), adj_tv: wp.array(dtype=float),
                          verts_grad: wp.array(dtype=wp.vec3),
                          face_grad: wp.array(dtype=wp.vec3)):
    """Hand-written adjoint of :func:`pixel_losses`, one thread per pixel row u.

    With pixel coordinates ``a, b, c`` of the triangle, ``A = E(a, b, c)``,
    ``w0 = E(b, c, p) / A``, ``w1 = E(c, a, p) / A`` and
    ``h = zc + w0 (za - zc) + w1 (zb - zc)``: ``dh/dz = (w0, w1, 1 - w0 - w1)`` and
    ``dh/dxy = (g0 dE(b,c,p) + g1 dE(c,a,p) - (g0 w0 + g1 w1) dA) / A`` with
    ``g0 = za - zc``, ``g1 = zb - zc``; d|x|/dx is +1 at 0 (as Warp's ``abs`` adjoint).

    Args:
        verts: (V,) vertices.
        tris: (3F,) vertex indices.
        tri_id: (R, R) top triangle per pixel.
        face_n: (F,) unit face normals.
        target: (R, R) target heights.
        valid: (R, R) validity mask.
        inv_count: 1 / |Omega|.
        inv_pairs: 1 / (R (R - 1)).
        eps: As in the forward pass.
        adj_lh: (1,) gradient of the objective w.r.t. the height loss.
        adj_tv: (1,) gradient of the objective w.r.t. the TV loss.
        verts_grad: (V,) vertex gradients (added to).
        face_grad: (F,) face-normal gradients (added to).
    """
    u = wp.tid()
    r = tri_id.shape[0]
    rf = float(r)
    gh = adj_lh[0] * inv_count
    gn = adj_tv[0] * inv_pairs
    half = 0.5 * rf
    for v in range(r):
        f = tri_id[u, v]
        if f < 0:
            continue
        if valid[u, v] != wp.uint8(0) and gh != 0.0:
            ia = tris[3 * f]
            ib = tris[3 * f + 1]
            ic = tris[3 * f + 2]
            pa = verts[ia]
            pb = verts[ib]
            pc = verts[ic]
            a = hk.to_pixel(pa, rf)
            b = hk.to_pixel(pb, rf)
            c = hk.to_pixel(pc, rf)
            p = wp.vec2(float(u) + 0.5, float(v) + 0.5)
            area = hk.edge_fn(a, b, c)
            w0 = hk.edge_fn(b, c, p) / area
            w1 = hk.edge_fn(c, a, p) / area
            h = w0 * pa[2] + w1 * pb[2] + (1.0 - w0 - w1) * pc[2]
            s = gh
            if h - target[u, v] < 0.0:
                s = -gh
            g0 = pa[2] - pc[2]
            g1 = pb[2] - pc[2]
            hh = g0 * w0 + g1 * w1
            k = s * half / area
            # d/da: e1 = E(c, a, p) and A; d/db: e0 = E(b, c, p) and A; d/dc: e0, e1 and A
            da = wp.vec2(g1 * (p[1] - c[1]) - hh * (b[1] - c[1]),
                         g1 * (c[0] - p[0]) - hh * (c[0] - b[0])) * k
            db = wp.vec2(g0 * (c[1] - p[1]) - hh * (c[1] - a[1]),
                         g0 * (p[0] - c[0]) - hh * (a[0] - c[0])) * k
            dc = wp.vec2(g0 * (p[1] - b[1]) + g1 * (a[1] - p[1]) - hh * (a[1] - b[1]),
                         g0 * (b[0] - p[0]) + g1 * (p[0] - a[0]) - hh * (b[0] - a[0])) * k
            wp.atomic_add(verts_grad, ia, wp.vec3(da[0], da[1], s * w0))
            wp.atomic_add(verts_grad, ib, wp.vec3(db[0], db[1], s * w1))
            wp.atomic_add(verts_grad, ic, wp.vec3(dc[0], dc[1], s * (1.0 - w0 - w1)))
        if gn != 0.0:
            if u + 1 < r:
                _face_tv_adj(face_n, f, tri_id[u + 1, v], eps, gn, face_grad)
            if v + 1 < r:
                _face_tv_adj(face_n, f, tri_id[u, v + 1], eps, gn, face_grad)
