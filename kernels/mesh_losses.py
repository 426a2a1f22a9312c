"""Geometry losses of the Z-SDF optimisation (supplement eqs. A4-A6), Warp kernels.

- ``height_l1``: L_H, mean absolute height error over the valid target cells (A4).
- ``laplacian_accumulate`` + ``laplacian_loss``: uniform Laplacian (A5). Neighbour sums are
  gathered per triangle, so on a closed manifold every neighbour is counted exactly twice
  (once per incident triangle) and the average is the uniform 1-ring mean; on open borders a
  border neighbour counts once.
- ``normal_tv``: total variation of the rendered normal map (A6), with a small epsilon
  inside the square root so that the gradient at zero difference is zero, not NaN.

Every kernel adds its term into a one-element ``loss`` array with ``atomic_add``.
"""

from __future__ import annotations

import warp as wp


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
