"""Geometry losses of the Z-SDF optimisation (supplement eqs. A4-A6), Warp kernels.

- ``height_l1``: L_H, mean absolute height error over the valid target cells (A4).
- ``laplacian_accumulate`` + ``laplacian_loss``: uniform Laplacian (A5), with a hand-written
  adjoint (``laplacian_backward_vertices`` + ``laplacian_backward_triangles``). Neighbour sums are
  gathered per triangle, so on a closed manifold every neighbour is counted exactly twice
  (once per incident triangle) and the average is the uniform 1-ring mean; on open borders a
  border neighbour counts once.
- ``normal_tv``: total variation of the rendered normal map (A6), with a small epsilon
  inside the square root so that the gradient at zero difference is zero, not NaN.

- ``pixel_losses``: L_H and the normal TV of face normals and their gradients in one
  per-row pass over the pixels (the optimisation loop's form); ``face_normals_laplacian``,
  ``mesh_backward_vertices`` and ``mesh_backward_triangles`` give that loop one pass over the
  triangles forward (face normals, Laplacian sums) and one per vertex and per triangle
  backward for all three mesh terms.

Every kernel adds its term into a one-element ``loss`` array with ``atomic_add``.
"""

# Warp needs typed constructors (int(0), float(1.0)) for locals that are reassigned.
# ruff: noqa: UP018, RUF046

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


@wp.func
def _add_other_two(tris: wp.array(dtype=wp.int32), f: int, src: wp.array(dtype=wp.vec3),
                   dst: wp.array(dtype=wp.vec3)):
    """Each vertex of triangle f gets the ``src`` values of the other two added to ``dst``
    (the neighbour sum of :func:`laplacian_accumulate`, and its own adjoint).
    """
    ia = tris[3 * f]
    ib = tris[3 * f + 1]
    ic = tris[3 * f + 2]
    sa = src[ia]
    sb = src[ib]
    sc = src[ic]
    wp.atomic_add(dst, ia, sb + sc)
    wp.atomic_add(dst, ib, sa + sc)
    wp.atomic_add(dst, ic, sa + sb)


@wp.kernel(enable_backward=False)
def laplacian_accumulate(verts: wp.array(dtype=wp.vec3), tris: wp.array(dtype=wp.int32),
                         nsum: wp.array(dtype=wp.vec3), count: wp.array(dtype=float)):
    """Sum of neighbour positions and neighbour count (two per incident triangle) per
    vertex, gathered per triangle; not recorded on a tape (the adjoint is
    :func:`laplacian_backward_vertices` + :func:`laplacian_backward_triangles`).

    Args:
        verts: (V,) vertices.
        tris: (3F,) vertex indices.
        nsum: (V,) output, zero-initialised.
        count: (V,) output, zero-initialised.
    """
    f = wp.tid()
    _add_other_two(tris, f, verts, nsum)
    for c in range(3):
        wp.atomic_add(count, tris[3 * f + c], 2.0)


@wp.func
def lap_rho(s: float, sigma2: float) -> wp.vec2:
    """Penalty of a squared Laplacian residual ``s`` and its derivative d rho / d s.

    ``sigma2 = 0``: the paper's quadratic, ``rho = s``. Otherwise the Cauchy penalty
    ``rho = sigma2 ln(1 + s / sigma2)``, ``rho' = 1 / (1 + s / sigma2)``: equal to the
    quadratic for residuals well below ``sqrt(sigma2)``, growing only logarithmically for
    larger ones, so a roof edge (a large residual) is smoothed far less than noise.
    """
    if sigma2 <= 0.0:
        return wp.vec2(s, 1.0)
    return wp.vec2(sigma2 * wp.log(1.0 + s / sigma2), 1.0 / (1.0 + s / sigma2))


@wp.kernel(enable_backward=False)
def laplacian_loss(verts: wp.array(dtype=wp.vec3), nsum: wp.array(dtype=wp.vec3),
                   count: wp.array(dtype=float), inv_num: float, sigma2: float,
                   loss: wp.array(dtype=float)):
    """Eq. A5: ``loss += inv_num * rho(|v_i - mean of neighbours|^2)`` (vertices in no
    triangle skip); ``rho`` is :func:`lap_rho` (the identity for ``sigma2 = 0``).

    Args:
        verts: (V,) vertices.
        nsum: (V,) neighbour sums from :func:`laplacian_accumulate`.
        count: (V,) neighbour counts from :func:`laplacian_accumulate`.
        inv_num: 1 / |V|.
        sigma2: Squared scale of the robust penalty (0 = quadratic).
        loss: (1,) accumulator.
    """
    i = wp.tid()
    n = count[i]
    if n > 0.0:
        r = verts[i] - nsum[i] / n
        wp.atomic_add(loss, 0, lap_rho(wp.dot(r, r), sigma2)[0] * inv_num)


@wp.kernel(enable_backward=False)
def laplacian_backward_vertices(verts: wp.array(dtype=wp.vec3), nsum: wp.array(dtype=wp.vec3),
                                count: wp.array(dtype=float), inv_num: float, sigma2: float,
                                adj_loss: wp.array(dtype=float),
                                verts_grad: wp.array(dtype=wp.vec3),
                                q: wp.array(dtype=wp.vec3)):
    """Adjoint of :func:`laplacian_loss`, per vertex: with ``r_i = v_i - nsum_i / n_i`` and
    ``g_i = 2 adj inv_num rho'(|r_i|^2) r_i``, ``dL/dv_i += g_i`` and
    ``q_i = dL/dnsum_i = -g_i / n_i``.

    Args:
        verts: (V,) vertices.
        nsum: (V,) neighbour sums.
        count: (V,) neighbour counts.
        inv_num: 1 / |V|.
        sigma2: Squared scale of the robust penalty (0 = quadratic).
        adj_loss: (1,) gradient of the objective w.r.t. the loss.
        verts_grad: (V,) vertex gradients (added to).
        q: (V,) output: gradient w.r.t. the neighbour sums (0 for vertices in no triangle).
    """
    i = wp.tid()
    n = count[i]
    if n > 0.0:
        r = verts[i] - nsum[i] / n
        g = r * (2.0 * adj_loss[0] * inv_num * lap_rho(wp.dot(r, r), sigma2)[1])
        verts_grad[i] = verts_grad[i] + g
        q[i] = -g / n
    else:
        q[i] = wp.vec3()


@wp.kernel(enable_backward=False)
def laplacian_backward_triangles(tris: wp.array(dtype=wp.int32), q: wp.array(dtype=wp.vec3),
                                 verts_grad: wp.array(dtype=wp.vec3)):
    """Adjoint of :func:`laplacian_accumulate`: each vertex of a triangle gets the ``q`` of
    the other two (``nsum_a`` holds ``v_b + v_c``, and so on).

    Args:
        tris: (3F,) vertex indices.
        q: (V,) gradient w.r.t. the neighbour sums.
        verts_grad: (V,) vertex gradients (added to).
    """
    _add_other_two(tris, wp.tid(), q, verts_grad)


@wp.kernel(enable_backward=False)
def face_normals_laplacian(verts: wp.array(dtype=wp.vec3), tris: wp.array(dtype=wp.int32),
                           normals: wp.array(dtype=wp.vec3), nsum: wp.array(dtype=wp.vec3),
                           count: wp.array(dtype=float)):
    """:func:`heightmap.face_normals` and :func:`laplacian_accumulate` in one pass over the
    triangles (the same values: each triangle's vertices are read once for both).

    Args:
        verts: (V,) vertices.
        tris: (3F,) vertex indices.
        normals: (F,) output unit normals, oriented up (+z).
        nsum: (V,) neighbour sums (added to; zero-initialised by the caller).
        count: (V,) neighbour counts (added to; zero-initialised by the caller).
    """
    f = wp.tid()
    ia = tris[3 * f]
    ib = tris[3 * f + 1]
    ic = tris[3 * f + 2]
    pa = verts[ia]
    pb = verts[ib]
    pc = verts[ic]
    normals[f] = hk.up_unit_normal(pa, pb, pc)
    wp.atomic_add(nsum, ia, pb + pc)
    wp.atomic_add(nsum, ib, pa + pc)
    wp.atomic_add(nsum, ic, pa + pb)
    wp.atomic_add(count, ia, 2.0)
    wp.atomic_add(count, ib, 2.0)
    wp.atomic_add(count, ic, 2.0)


@wp.kernel(enable_backward=False)
def mesh_backward_vertices(verts: wp.array(dtype=wp.vec3), nsum: wp.array(dtype=wp.vec3),
                           count: wp.array(dtype=float), inv_num: float, sigma2: float,
                           adj_lap: wp.array(dtype=float), height_unit: wp.array(dtype=wp.vec3),
                           adj_height: wp.array(dtype=float),
                           verts_grad: wp.array(dtype=wp.vec3), q: wp.array(dtype=wp.vec3)):
    """Per-vertex part of the adjoint of the mesh losses: :func:`laplacian_backward_vertices`
    and :func:`add_scaled_vec3` of L_H's unit gradient in one pass.

    ``dL/dv_i += 2 adj_lap inv_num rho'_i r_i + adj_height height_unit_i`` with
    ``r_i = v_i - nsum_i / n_i`` and ``rho'_i`` of :func:`lap_rho`;
    ``q_i = -2 adj_lap inv_num rho'_i r_i / n_i`` (0 for vertices in no triangle).

    Args:
        verts: (V,) vertices.
        nsum: (V,) neighbour sums.
        count: (V,) neighbour counts.
        inv_num: 1 / |V|.
        sigma2: Squared scale of the robust Laplacian penalty (0 = quadratic).
        adj_lap: (1,) gradient of the objective w.r.t. the Laplacian term.
        height_unit: (V,) d L_H / d verts (from :func:`pixel_losses`).
        adj_height: (1,) gradient of the objective w.r.t. L_H.
        verts_grad: (V,) vertex gradients (added to).
        q: (V,) output: gradient w.r.t. the neighbour sums.
    """
    i = wp.tid()
    gi = height_unit[i] * adj_height[0]
    n = count[i]
    if n > 0.0:
        r = verts[i] - nsum[i] / n
        g = r * (2.0 * adj_lap[0] * inv_num * lap_rho(wp.dot(r, r), sigma2)[1])
        gi = gi + g
        q[i] = -g / n
    else:
        q[i] = wp.vec3()
    verts_grad[i] = verts_grad[i] + gi


@wp.kernel(enable_backward=False)
def mesh_backward_triangles(verts: wp.array(dtype=wp.vec3), tris: wp.array(dtype=wp.int32),
                            normals_grad: wp.array(dtype=wp.vec3), scale: wp.array(dtype=float),
                            q: wp.array(dtype=wp.vec3), verts_grad: wp.array(dtype=wp.vec3)):
    """Per-triangle part of the adjoint of the mesh losses:
    :func:`heightmap.face_normals_backward` (normal gradient ``scale[0] normals_grad``) and
    :func:`laplacian_backward_triangles` (``q`` of the other two vertices) in one pass, three
    atomic adds per triangle.

    Args:
        verts: (V,) vertices.
        tris: (3F,) vertex indices.
        normals_grad: (F,) gradient w.r.t. the face normals, up to ``scale``.
        scale: (1,) factor of ``normals_grad``.
        q: (V,) gradient w.r.t. the Laplacian's neighbour sums.
        verts_grad: (V,) vertex gradients (added to).
    """
    f = wp.tid()
    ia = tris[3 * f]
    ib = tris[3 * f + 1]
    ic = tris[3 * f + 2]
    qa = q[ia]
    qb = q[ib]
    qc = q[ic]
    ga = qb + qc
    gb = qa + qc
    gc = qa + qb
    g = normals_grad[f]
    if g[0] != 0.0 or g[1] != 0.0 or g[2] != 0.0:
        g1, g2 = hk.up_unit_normal_adjoint(verts[ia], verts[ib], verts[ic], g * scale[0])
        ga = ga - (g1 + g2)
        gb = gb + g1
        gc = gc + g2
    wp.atomic_add(verts_grad, ia, ga)
    wp.atomic_add(verts_grad, ib, gb)
    wp.atomic_add(verts_grad, ic, gc)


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
def _face_tv_pair(n_f: wp.vec3, n_g: wp.vec3, eps: float, scale: float) -> wp.vec4:
    """TV term ``|n_f - n_g|_eps`` of a neighbour pair showing two different triangles, and
    its gradient w.r.t. ``n_f`` times ``scale`` (``-`` that w.r.t. ``n_g``): (term, gx, gy, gz).
    """
    d = n_f - n_g
    out = wp.sqrt(wp.dot(d, d) + eps)
    gd = d * (scale / out)
    return wp.vec4(out, gd[0], gd[1], gd[2])


@wp.func
def _flush_run_grads(dst: wp.array(dtype=wp.vec3), ia: int, ib: int, ic: int, a: wp.vec2,
                     b: wp.vec2, c: wp.vec2, za: float, zb: float, zc: float, inv_area: float,
                     half: float, p0: float, s0: float, s1: float):
    """Add ``d lh / d verts`` of a run of pixels of one triangle in one row to ``dst``.

    Along the row (pixel x ``p0`` fixed) every per-pixel term of the gradient is
    ``s (X + Y t)`` with ``t = p1 - c[1]`` (p1 the pixel's y) and ``s = +-1/|Omega|``, so the
    run only needs ``s0 = sum s`` and ``s1 = sum s t``; X and Y follow from the per-pixel forms
    in :func:`pixel_losses` with ``w0 = w0c + b0 t``, ``w1 = w1c + b1 t`` and
    ``hh = g0 w0 + g1 w1 = H0 + H1 t``.
    """
    g0 = za - zc
    g1 = zb - zc
    b0 = (c[0] - b[0]) * inv_area
    b1 = (a[0] - c[0]) * inv_area
    w0c = (c[1] - b[1]) * (c[0] - p0) * inv_area
    w1c = -(a[1] - c[1]) * (p0 - c[0]) * inv_area
    h0 = g0 * w0c + g1 * w1c
    h1 = g0 * b0 + g1 * b1
    kk = half * inv_area
    dax = -h0 * (b[1] - c[1]) * s0 + (g1 - h1 * (b[1] - c[1])) * s1
    day = (g1 * (c[0] - p0) - h0 * (c[0] - b[0])) * s0 - h1 * (c[0] - b[0]) * s1
    dbx = -h0 * (c[1] - a[1]) * s0 + (-g0 - h1 * (c[1] - a[1])) * s1
    dby = (g0 * (p0 - c[0]) - h0 * (a[0] - c[0])) * s0 - h1 * (a[0] - c[0]) * s1
    dcx = ((g0 * (c[1] - b[1]) + g1 * (a[1] - c[1]) - h0 * (a[1] - b[1])) * s0
           + (g0 - g1 - h1 * (a[1] - b[1])) * s1)
    dcy = ((g0 * (b[0] - p0) + g1 * (p0 - a[0]) - h0 * (b[0] - a[0])) * s0
           - h1 * (b[0] - a[0]) * s1)
    wa = w0c * s0 + b0 * s1
    wb = w1c * s0 + b1 * s1
    wp.atomic_add(dst, ia, wp.vec3(dax * kk, day * kk, wa))
    wp.atomic_add(dst, ib, wp.vec3(dbx * kk, dby * kk, wb))
    wp.atomic_add(dst, ic, wp.vec3(dcx * kk, dcy * kk, s0 - wa - wb))


@wp.kernel(enable_backward=False)
def pixel_losses(verts: wp.array(dtype=wp.vec3), tris: wp.array(dtype=wp.int32),
                 keys: wp.array2d(dtype=wp.int64), face_n: wp.array(dtype=wp.vec3),
                 target: wp.array2d(dtype=float), valid: wp.array2d(dtype=wp.uint8),
                 empty_height: float, inv_count: float, inv_pairs: float, eps: float,
                 want_grad: int, lh: wp.array(dtype=float), tv: wp.array(dtype=float),
                 verts_unit: wp.array(dtype=wp.vec3), face_unit: wp.array(dtype=wp.vec3)):
    """Eqs. A4 and A6 in one pass, one thread per pixel row u, with their gradients.

    ``lh += inv_count |h - target|`` over valid pixels (``h`` the barycentric height of the
    pixel's top triangle, ``empty_height`` where none) and ``tv += inv_pairs |n_f - n_g|_eps``
    over neighbour pairs showing different triangles (the forms of ``heightmap.height_l1_fused``
    and :func:`normal_tv_faces`); each row adds its sums once.

    The derivatives of both sums do not depend on the loss values, so with ``want_grad`` the
    same pass adds ``d lh / d verts`` to ``verts_unit`` and ``d tv / d face_n`` to
    ``face_unit``; a tape's backward only scales them by the incoming adjoints
    (:func:`add_scaled_vec3`). Not recorded on a tape. A row's consecutive pixels of one
    triangle reuse its vertices and sum their vertex gradients before adding them.

    With pixel coordinates ``a, b, c`` of the triangle, ``A = E(a, b, c)``,
    ``w0 = E(b, c, p) / A``, ``w1 = E(c, a, p) / A`` and
    ``h = zc + w0 (za - zc) + w1 (zb - zc)``: ``dh/dz = (w0, w1, 1 - w0 - w1)`` and
    ``dh/dxy = (g0 dE(b,c,p) + g1 dE(c,a,p) - (g0 w0 + g1 w1) dA) / A`` with
    ``g0 = za - zc``, ``g1 = zb - zc``; d|x|/dx is +1 at 0 (as Warp's ``abs`` adjoint).

    Args:
        verts: (V,) vertices.
        tris: (3F,) vertex indices.
        keys: (R, R) z-buffer keys of the top triangle per pixel (``heightmap.key_tri``).
        face_n: (F,) unit face normals.
        target: (R, R) target heights.
        valid: (R, R) 1 where the target holds points.
        empty_height: Height of uncovered pixels.
        inv_count: 1 / |Omega|.
        inv_pairs: 1 / (R (R - 1)).
        eps: Added under the square root of the TV.
        want_grad: 1 to add the gradients.
        lh: (1,) height-loss accumulator.
        tv: (1,) normal-TV accumulator.
        verts_unit: (V,) d lh / d verts, added to (not read without ``want_grad``).
        face_unit: (F,) d tv / d face_n, added to (not read without ``want_grad``).
    """
    u = wp.tid()
    r = keys.shape[0]
    rf = float(r)
    half = 0.5 * rf
    acc_h = wp.float32(0.0)
    acc_n = wp.float32(0.0)
    cf = int(-1)
    ia = int(0)
    ib = int(0)
    ic = int(0)
    pa = wp.vec3()
    pb = wp.vec3()
    pc = wp.vec3()
    a = wp.vec2()
    b = wp.vec2()
    c = wp.vec2()
    inv_area = float(1.0)
    p0 = float(u) + 0.5
    # sums over the current triangle's pixels in this row: s and s (p1 - c[1])
    s0 = float(0.0)
    s1 = float(0.0)
    # the TV's current triangle, its normal and its summed normal gradient
    tf = int(-1)
    n_tf = wp.vec3()
    gtf = wp.vec3()
    f_next = hk.key_tri(keys[u, 0])
    for v in range(r):
        f = f_next
        f_next = int(-1)
        if v + 1 < r:
            f_next = hk.key_tri(keys[u, v + 1])
        if valid[u, v] != wp.uint8(0):
            h = empty_height
            if f >= 0:
                if f != cf:
                    if want_grad != 0 and cf >= 0:
                        _flush_run_grads(verts_unit, ia, ib, ic, a, b, c, pa[2], pb[2], pc[2],
                                         inv_area, half, p0, s0, s1)
                        s0 = 0.0
                        s1 = 0.0
                    cf = f
                    ia = tris[3 * f]
                    ib = tris[3 * f + 1]
                    ic = tris[3 * f + 2]
                    pa = verts[ia]
                    pb = verts[ib]
                    pc = verts[ic]
                    a = hk.to_pixel(pa, rf)
                    b = hk.to_pixel(pb, rf)
                    c = hk.to_pixel(pc, rf)
                    inv_area = 1.0 / hk.edge_fn(a, b, c)
                p = wp.vec2(p0, float(v) + 0.5)
                w0 = hk.edge_fn(b, c, p) * inv_area
                w1 = hk.edge_fn(c, a, p) * inv_area
                h = w0 * pa[2] + w1 * pb[2] + (1.0 - w0 - w1) * pc[2]
                if want_grad != 0:
                    sg = inv_count
                    if h - target[u, v] < 0.0:
                        sg = -inv_count
                    s0 += sg
                    s1 += sg * (p[1] - c[1])
            acc_h += wp.abs(h - target[u, v])
        if f >= 0:
            if f != tf:
                if want_grad != 0 and tf >= 0:
                    wp.atomic_add(face_unit, tf, gtf)
                    gtf = wp.vec3()
                tf = f
                n_tf = face_n[f]
            g_down = int(-1)
            if u + 1 < r:
                g_down = hk.key_tri(keys[u + 1, v])
            for q in range(2):  # the pixel's neighbours at u + 1 and v + 1
                g = g_down
                if q == 1:
                    g = f_next
                if g >= 0 and g != f:
                    t = _face_tv_pair(n_tf, face_n[g], eps, inv_pairs)
                    acc_n += t[0]
                    if want_grad != 0:
                        gd = wp.vec3(t[1], t[2], t[3])
                        gtf += gd
                        wp.atomic_sub(face_unit, g, gd)
    if want_grad != 0 and cf >= 0:
        _flush_run_grads(verts_unit, ia, ib, ic, a, b, c, pa[2], pb[2], pc[2], inv_area, half,
                         p0, s0, s1)
    if want_grad != 0 and tf >= 0:
        wp.atomic_add(face_unit, tf, gtf)
    wp.atomic_add(lh, 0, acc_h * inv_count)
    wp.atomic_add(tv, 0, acc_n * inv_pairs)


@wp.kernel
def add_scaled_vec3(src: wp.array(dtype=wp.vec3), scale: wp.array(dtype=float),
                    dst: wp.array(dtype=wp.vec3)):
    """``dst += scale[0] * src`` (the tape backward of :func:`pixel_losses`).

    Args:
        src: (N,) unit-seed gradients.
        scale: (1,) incoming adjoint.
        dst: (N,) gradient accumulator.
    """
    i = wp.tid()
    dst[i] = dst[i] + src[i] * scale[0]
