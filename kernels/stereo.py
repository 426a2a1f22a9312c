"""Warp kernels of plane-sweep stereo over world height planes.

Pipeline per reference view: warp each neighbour image onto the reference through one
homography per height plane (:func:`warp_planes`); windowed NCC against the reference,
box-filtered in two sliding passes whose cost does not grow with the window
(:func:`warp_row_sums` = warp fused with ``ncc_row_sums``, then :func:`ncc_col_cost`;
optionally blended with a census cost, :func:`census_blend`, and the lowest cost of the
shifted windows that hold the pixel, :func:`shifted_window_min`;
:func:`ncc_cost` is the direct reference; :func:`warp_row_sums_surface` does the same for
hypotheses that follow a per-pixel surface, used by the fine refinement);
accumulation over neighbours (mean: :func:`accumulate_cost`, :func:`finalise_cost`; mean
of the k best, robust to occlusion and moving shadows: :func:`accumulate_best`,
:func:`finalise_best`); semi-global aggregation along scanlines (:func:`sgm_path`);
winner-take-all with parabolic sub-hypothesis refinement (:func:`wta_refine`); the
multi-view geometric consistency check of depth maps (:func:`depth_consistency`); and the
free-space (visibility) check of depth maps (:func:`depth_visibility`).

Conventions: images are indexed ``[row, col]``; the continuous pixel coordinate of pixel
centre ``(col, row)`` is ``(col + 0.5, row + 0.5)``. Cost volumes are ``(D, H, W)`` with
``D`` the number of height hypotheses. Invalid warped samples hold :data:`INVALID` (< 0;
images are in [0, 1]).
"""

# Warp needs typed constructors (float(0.0), int(0)) for variables mutated in loops.
# ruff: noqa: UP018, RUF046

from __future__ import annotations

import warp as wp

INVALID = wp.constant(-1.0)
"""Marker of a warped sample that fell outside the source image."""

NO_COST = wp.constant(-1.0)
"""Marker of a cost without any valid observation."""


@wp.func
def sample_bilinear(img: wp.array2d(dtype=float), u: float, v: float) -> float:
    """Bilinear sample at continuous pixel coordinate (u, v); INVALID outside the centres."""
    h = img.shape[0]
    w = img.shape[1]
    x = u - 0.5
    y = v - 0.5
    if x < 0.0 or y < 0.0 or x > float(w - 1) or y > float(h - 1):
        return INVALID
    x0 = wp.min(int(x), w - 2)
    y0 = wp.min(int(y), h - 2)
    x0 = wp.max(x0, 0)
    y0 = wp.max(y0, 0)
    fx = x - float(x0)
    fy = y - float(y0)
    x1 = wp.min(x0 + 1, w - 1)
    y1 = wp.min(y0 + 1, h - 1)
    a = img[y0, x0] * (1.0 - fx) + img[y0, x1] * fx
    b = img[y1, x0] * (1.0 - fx) + img[y1, x1] * fx
    return a * (1.0 - fy) + b * fy


@wp.kernel
def warp_planes(src: wp.array2d(dtype=float), homographies: wp.array(dtype=wp.mat33),
                out: wp.array3d(dtype=float)):
    """Warp ``src`` onto the reference grid, one homography per plane.

    Launch dim (D, H, W). ``homographies[k]`` maps homogeneous reference pixel coordinates
    to source pixel coordinates for plane ``k``. ``out`` (D, H, W): warped intensities or
    INVALID.
    """
    k, i, j = wp.tid()
    p = homographies[k] @ wp.vec3(float(j) + 0.5, float(i) + 0.5, 1.0)
    if p[2] <= 1.0e-12:
        out[k, i, j] = INVALID
        return
    out[k, i, j] = sample_bilinear(src, p[0] / p[2], p[1] / p[2])


@wp.kernel
def ncc_cost(ref: wp.array2d(dtype=float), ref_mean: wp.array2d(dtype=float),
             ref_std: wp.array2d(dtype=float), warped: wp.array3d(dtype=float), radius: int,
             min_std: float, out: wp.array3d(dtype=float)):
    """Windowed NCC cost ``1 - ncc`` in [0, 2] of a warped source against the reference.

    Launch dim (D, H, W). ``ref_mean``/``ref_std`` are the reference window statistics over
    the same (2 radius + 1)^2 window (population std, window clipped at the border).
    Windows with an INVALID sample or a standard deviation below ``min_std`` (either image)
    give NO_COST.
    """
    k, i, j = wp.tid()
    h = ref.shape[0]
    w = ref.shape[1]
    sr = ref_std[i, j]
    if sr < min_std:
        out[k, i, j] = NO_COST
        return
    s1 = float(0.0)
    s2 = float(0.0)
    s12 = float(0.0)
    n = float(0.0)
    for di in range(-radius, radius + 1):
        ii = i + di
        if ii < 0 or ii >= h:
            continue
        for dj in range(-radius, radius + 1):
            jj = j + dj
            if jj < 0 or jj >= w:
                continue
            b = warped[k, ii, jj]
            if b < 0.0:
                out[k, i, j] = NO_COST
                return
            s1 += b
            s2 += b * b
            s12 += ref[ii, jj] * b
            n += 1.0
    mb = s1 / n
    vb = wp.max(s2 / n - mb * mb, 0.0)
    sb = wp.sqrt(vb)
    if sb < min_std:
        out[k, i, j] = NO_COST
        return
    ncc = (s12 / n - ref_mean[i, j] * mb) / (sr * sb)
    out[k, i, j] = 1.0 - wp.clamp(ncc, -1.0, 1.0)


@wp.func
def window_terms(a: float, b: float) -> wp.vec4d:
    """(b, b^2, a b, invalid) of one sample pair; an INVALID sample counts as invalid."""
    if b < 0.0:
        return wp.vec4d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0), wp.float64(1.0))
    bd = wp.float64(b)
    return wp.vec4d(bd, bd * bd, wp.float64(a) * bd, wp.float64(0.0))


@wp.func
def sample_projective(src: wp.array2d(dtype=float), p: wp.vec3) -> float:
    """Source intensity at homogeneous source pixel coordinates ``p``, or INVALID."""
    if p[2] <= 1.0e-12:
        return INVALID
    inv = 1.0 / p[2]
    return sample_bilinear(src, p[0] * inv, p[1] * inv)


@wp.func
def window_terms32(a: float, b: float) -> wp.vec4d:
    """:func:`window_terms` with the products formed in float32 (summed in float64)."""
    if b < 0.0:
        return wp.vec4d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0), wp.float64(1.0))
    return wp.vec4d(wp.float64(b), wp.float64(b * b), wp.float64(a * b), wp.float64(0.0))


@wp.kernel
def warp_row_sums(src: wp.array2d(dtype=float), homographies: wp.array(dtype=wp.mat33),
                  ref: wp.array2d(dtype=float), radius: int, warped: wp.array3d(dtype=float),
                  out: wp.array3d(dtype=wp.vec4)):
    """:func:`warp_planes` fused with ``ncc_row_sums`` (one pass over the volume; the unfused
    row sums are the reference, ``o2g_warp.reference.stereo_kernels``).

    Launch dim (D, H). Each warped sample is computed once, when it enters the sliding
    window, and kept in ``warped`` (D, H, W) until it leaves. Along a row the homogeneous
    source coordinate grows by the homography's first column per pixel. ``out`` as in
    ``ncc_row_sums`` (products in float32, window sums in float64).
    """
    k, i = wp.tid()
    w = warped.shape[2]
    hom = homographies[k]
    step = wp.vec3(hom[0, 0], hom[1, 0], hom[2, 0])
    p0 = hom @ wp.vec3(0.5, float(i) + 0.5, 1.0)
    acc = wp.vec4d()
    for jj in range(wp.min(radius, w - 1) + 1):
        b = sample_projective(src, p0 + float(jj) * step)
        warped[k, i, jj] = b
        acc += window_terms32(ref[i, jj], b)
    for j in range(w):
        out[k, i, j] = wp.vec4(float(acc[0]), float(acc[1]), float(acc[2]), float(acc[3]))
        ja = j + radius + 1
        if ja < w:
            b = sample_projective(src, p0 + float(ja) * step)
            warped[k, i, ja] = b
            acc += window_terms32(ref[i, ja], b)
        jr = j - radius
        if jr >= 0:
            acc -= window_terms32(ref[i, jr], warped[k, i, jr])


@wp.func
def warp_sample_surface(src: wp.array2d(dtype=float), g0: wp.mat33d, g1: wp.mat33d,
                        z: float, i: int, j: int) -> float:
    """Source intensity seen by reference pixel (i, j) at height ``z`` (see
    :func:`warp_row_sums_surface`), or INVALID.
    """
    x = wp.vec3d(wp.float64(j) + wp.float64(0.5), wp.float64(i) + wp.float64(0.5),
                 wp.float64(1.0))
    p = g0 @ x + wp.float64(z) * (g1 @ x)
    if p[2] <= wp.float64(1.0e-12):
        return INVALID
    return sample_bilinear(src, float(p[0] / p[2]), float(p[1] / p[2]))


@wp.kernel
def warp_row_sums_surface(src: wp.array2d(dtype=float), g0: wp.mat33d, g1: wp.mat33d,
                          base: wp.array2d(dtype=float), offsets: wp.array(dtype=float),
                          ref: wp.array2d(dtype=float), radius: int,
                          warped: wp.array3d(dtype=float), out: wp.array3d(dtype=wp.vec4)):
    """:func:`warp_row_sums` for hypotheses that follow a surface: per-pixel height
    ``base[i, j] + offsets[k]`` instead of one plane per hypothesis.

    Launch dim (D, H). Heights are relative to the height ``h0`` of the decomposition
    ``H(h) = g0 + (h - h0) g1`` of the plane homographies (float64: the two terms nearly
    cancel for distant cameras). ``warped`` and ``out`` as in :func:`warp_row_sums`.
    """
    k, i = wp.tid()
    w = warped.shape[2]
    dz = offsets[k]
    acc = wp.vec4d()
    for jj in range(wp.min(radius, w - 1) + 1):
        b = warp_sample_surface(src, g0, g1, base[i, jj] + dz, i, jj)
        warped[k, i, jj] = b
        acc += window_terms(ref[i, jj], b)
    for j in range(w):
        out[k, i, j] = wp.vec4(float(acc[0]), float(acc[1]), float(acc[2]), float(acc[3]))
        ja = j + radius + 1
        if ja < w:
            b = warp_sample_surface(src, g0, g1, base[i, ja] + dz, i, ja)
            warped[k, i, ja] = b
            acc += window_terms(ref[i, ja], b)
        jr = j - radius
        if jr >= 0:
            acc -= window_terms(ref[i, jr], warped[k, i, jr])


@wp.kernel
def ncc_col_cost(rows: wp.array3d(dtype=wp.vec4), ref_mean: wp.array2d(dtype=float),
                 ref_std: wp.array2d(dtype=float), radius: int, min_std: float,
                 acc: wp.array2d(dtype=wp.vec4d), out: wp.array3d(dtype=float)):
    """Second pass of the box-filtered NCC: slide the window down, emit ``1 - NCC``.

    Launch dim (D,). Plane k walks its rows top to bottom keeping one float64 running
    window sum per column in ``acc[k]`` (scratch, (D, W)), so memory is read row by row.
    Same result as :func:`ncc_cost` (window clipped at the border, NO_COST for invalid or
    untextured windows) at a cost independent of the window size.
    """
    k = wp.tid()
    h = rows.shape[1]
    w = rows.shape[2]
    for j in range(w):
        s = wp.vec4d()
        for ii in range(wp.min(radius, h - 1) + 1):
            s += wp.vec4d(rows[k, ii, j])
        acc[k, j] = s
    min_var = wp.float64(min_std * min_std)
    for i in range(h):
        nrows = wp.min(i + radius, h - 1) - wp.max(i - radius, 0) + 1
        ia = i + radius + 1
        ir = i - radius
        for j in range(w):
            s = acc[k, j]
            sr = ref_std[i, j]
            c = NO_COST
            if s[3] < wp.float64(0.5) and sr >= min_std:
                inv_n = wp.float64(1.0) / wp.float64(
                    nrows * (wp.min(j + radius, w - 1) - wp.max(j - radius, 0) + 1))
                mb = s[0] * inv_n
                # Moments in float64 (they cancel), the normalisation in float32.
                vb = s[1] * inv_n - mb * mb
                if vb >= min_var:
                    cov = s[2] * inv_n - wp.float64(ref_mean[i, j]) * mb
                    ncc = float(cov) / (sr * wp.sqrt(float(vb)))
                    c = 1.0 - wp.clamp(ncc, -1.0, 1.0)
            out[k, i, j] = c
            if ia < h:
                s += wp.vec4d(rows[k, ia, j])
            if ir >= 0:
                s -= wp.vec4d(rows[k, ir, j])
            acc[k, j] = s


@wp.kernel
def census_blend(ref: wp.array2d(dtype=float), warped: wp.array3d(dtype=float), radius: int,
                 weight: float, cost: wp.array3d(dtype=float)):
    """Blend a census cost into a matching cost in place: ``(1 - weight) c + weight 2 d``.

    Launch dim (D, H, W). ``d`` is the Hamming distance, as a fraction of the comparisons
    made, between the census bit strings of the reference and the warped source over the
    (2 radius + 1)^2 window (bit: the neighbour is brighter than the centre pixel), so
    ``2 d`` spans the NCC cost's [0, 2]. Each pixel of the window counts once however
    strong its contrast, so a strongly textured part of the window (the ground beside a
    roof) does not outweigh a weakly textured one as it does in NCC. Neighbours outside
    the image or with an INVALID warped sample are left out; a cost that is NO_COST, an
    INVALID centre sample or a window without comparisons leave the cost as it is.
    """
    k, i, j = wp.tid()
    c = cost[k, i, j]
    bc = warped[k, i, j]
    if c < 0.0 or bc < 0.0:
        return
    h = ref.shape[0]
    w = ref.shape[1]
    rc = ref[i, j]
    diff = float(0.0)
    n = float(0.0)
    for di in range(-radius, radius + 1):
        ii = i + di
        if ii < 0 or ii >= h:
            continue
        for dj in range(-radius, radius + 1):
            jj = j + dj
            if jj < 0 or jj >= w or (di == 0 and dj == 0):
                continue
            b = warped[k, ii, jj]
            if b < 0.0:
                continue
            ra = int(0)
            if ref[ii, jj] > rc:
                ra = 1
            ba = int(0)
            if b > bc:
                ba = 1
            if ra != ba:
                diff += 1.0
            n += 1.0
    if n > 0.0:
        cost[k, i, j] = (1.0 - weight) * c + weight * 2.0 * diff / n


@wp.kernel
def shifted_window_min(cost: wp.array3d(dtype=float), shift: int, corners: int,
                       out: wp.array3d(dtype=float)):
    """Symmetric multiple windows: the lowest cost of the windows that hold the pixel.

    Launch dim (D, H, W). ``out[k, i, j]`` is the minimum of ``cost[k, i + di, j + dj]``
    over the centred window (0, 0), the four windows shifted by ``shift`` pixels along a
    row or column (the pixel at the middle of an edge), and with ``corners`` = 1 the four
    diagonal shifts (the pixel at a corner). With ``shift`` equal to the NCC radius a
    pixel next to a height jump finds a window that does not cross it. NO_COST entries and
    windows outside the array are skipped; NO_COST when nothing is left.
    """
    k, i, j = wp.tid()
    h = cost.shape[1]
    w = cost.shape[2]
    best = float(1.0e30)
    for di in range(-1, 2):
        for dj in range(-1, 2):
            if corners == 0 and di != 0 and dj != 0:
                continue
            ii = i + di * shift
            jj = j + dj * shift
            if ii < 0 or ii >= h or jj < 0 or jj >= w:
                continue
            c = cost[k, ii, jj]
            if c >= 0.0:
                best = wp.min(best, c)
    if best > 1.0e29:
        out[k, i, j] = NO_COST
    else:
        out[k, i, j] = best


@wp.kernel
def accumulate_cost(cost: wp.array3d(dtype=float), trunc: float,
                    total: wp.array3d(dtype=float), count: wp.array3d(dtype=float)):
    """Add one neighbour's cost, truncated at ``trunc``, to ``total`` and ``count``.

    Launch dim (D, H, W); NO_COST entries are skipped.
    """
    k, i, j = wp.tid()
    c = cost[k, i, j]
    if c >= 0.0:
        total[k, i, j] = total[k, i, j] + wp.min(c, trunc)
        count[k, i, j] = count[k, i, j] + 1.0


@wp.kernel
def accumulate_best(cost: wp.array3d(dtype=float), trunc: float,
                    best: wp.array4d(dtype=float), count: wp.array3d(dtype=float)):
    """Insert one neighbour's truncated cost into the per-hypothesis list of the k lowest.

    Launch dim (D, H, W). ``best`` (k, D, H, W) is kept sorted ascending and must start
    at a large value; NO_COST entries are skipped; ``count`` += 1 per observation.
    """
    k, i, j = wp.tid()
    c = cost[k, i, j]
    if c < 0.0:
        return
    count[k, i, j] = count[k, i, j] + 1.0
    v = wp.min(c, trunc)
    nk = best.shape[0]
    for m in range(nk):
        b = best[m, k, i, j]
        if v < b:
            best[m, k, i, j] = v
            v = b


@wp.kernel
def finalise_best(best: wp.array4d(dtype=float), count: wp.array3d(dtype=float),
                  trunc: float, out: wp.array3d(dtype=float)):
    """Mean of the lowest min(k, count) neighbour costs; ``trunc`` where nobody observed."""
    k, i, j = wp.tid()
    n = wp.min(int(count[k, i, j]), best.shape[0])
    if n <= 0:
        out[k, i, j] = trunc
        return
    s = float(0.0)
    for m in range(n):
        s += best[m, k, i, j]
    out[k, i, j] = s / float(n)


@wp.kernel
def finalise_cost(total: wp.array3d(dtype=float), count: wp.array3d(dtype=float),
                  trunc: float, out: wp.array3d(dtype=float)):
    """Mean cost over neighbours; ``trunc`` where no neighbour observed the hypothesis."""
    k, i, j = wp.tid()
    n = count[k, i, j]
    if n > 0.0:
        out[k, i, j] = total[k, i, j] / n
    else:
        out[k, i, j] = trunc


@wp.kernel
def sgm_path(cost: wp.array3d(dtype=float), guide: wp.array2d(dtype=float),
             starts: wp.array(dtype=wp.vec2i), step_i: int, step_j: int, p1: float,
             p2: float, edge: float, scratch: wp.array3d(dtype=float),
             total: wp.array3d(dtype=float)):
    """One semi-global matching direction; adds the path costs to ``total``.

    Launch dim (number of paths,). Path ``t`` starts at ``starts[t]`` = (row, col) and
    walks by (step_i, step_j) until it leaves the image. Recurrence per pixel p::

        L(p, d) = C(p, d) + min(L(q, d), L(q, d +- 1) + p1, min_e L(q, e) + p2') - min_e L(q, e)

    with q the previous pixel and ``p2' = p1 + (p2 - p1) / (1 + |I(p) - I(q)| / edge)``
    (smaller jump penalty across intensity edges). ``scratch`` (paths, 2, D) holds the
    previous and current L.
    """
    t = wp.tid()
    nd = cost.shape[0]
    h = cost.shape[1]
    w = cost.shape[2]
    i = starts[t][0]
    j = starts[t][1]
    cur = int(0)
    prev_min = float(0.0)
    for d in range(nd):
        c = cost[d, i, j]
        scratch[t, cur, d] = c
        total[d, i, j] = total[d, i, j] + c
    prev_min = float(1.0e30)
    for d in range(nd):
        prev_min = wp.min(prev_min, scratch[t, cur, d])
    qi = i
    qj = j
    i += step_i
    j += step_j
    while i >= 0 and i < h and j >= 0 and j < w:
        prv = cur
        cur = 1 - cur
        grad = wp.abs(guide[i, j] - guide[qi, qj])
        pen2 = p1 + (p2 - p1) / (1.0 + grad / edge)
        new_min = float(1.0e30)
        for d in range(nd):
            best = scratch[t, prv, d]
            if d > 0:
                best = wp.min(best, scratch[t, prv, d - 1] + p1)
            if d < nd - 1:
                best = wp.min(best, scratch[t, prv, d + 1] + p1)
            best = wp.min(best, prev_min + pen2)
            val = cost[d, i, j] + best - prev_min
            scratch[t, cur, d] = val
            total[d, i, j] = total[d, i, j] + val
            new_min = wp.min(new_min, val)
        prev_min = new_min
        qi = i
        qj = j
        i += step_i
        j += step_j


@wp.kernel
def wta_refine(agg: wp.array3d(dtype=float), raw: wp.array3d(dtype=float),
               count: wp.array3d(dtype=float), out_index: wp.array2d(dtype=float),
               out_cost: wp.array2d(dtype=float), out_views: wp.array2d(dtype=float)):
    """Winner-take-all over hypotheses with a parabola through the three costs at the minimum.

    Launch dim (H, W). ``out_index``: sub-hypothesis index of the minimum of ``agg``
    (fractional; -1 where no hypothesis had an observation). Hypotheses nobody observed
    (untextured reference windows) still take part: aggregation fills them from their
    surroundings. ``out_cost``: ``raw`` cost
    at the chosen integer hypothesis. ``out_views``: number of neighbours that observed it.
    """
    i, j = wp.tid()
    nd = agg.shape[0]
    best = float(1.0e30)
    kb = int(-1)
    seen = float(0.0)
    for d in range(nd):
        seen = wp.max(seen, count[d, i, j])
        a = agg[d, i, j]
        if a < best:
            best = a
            kb = d
    if seen <= 0.0:
        out_index[i, j] = -1.0
        out_cost[i, j] = 2.0
        out_views[i, j] = 0.0
        return
    off = float(0.0)
    if kb > 0 and kb < nd - 1:
        cm = agg[kb - 1, i, j]
        cp = agg[kb + 1, i, j]
        den = cm - 2.0 * best + cp
        if den > 1.0e-9:
            off = wp.clamp(0.5 * (cm - cp) / den, -0.5, 0.5)
    out_index[i, j] = float(kb) + off
    out_cost[i, j] = raw[kb, i, j]
    out_views[i, j] = count[kb, i, j]


@wp.func
def project_into(d: wp.float64, i: int, j: int, ref_rays: wp.mat33d, ref_center: wp.vec3d,
                 src_proj: wp.mat33d, src_proj_t: wp.vec3d, h: int, w: int) -> wp.vec3d:
    """Point of reference pixel (i, j) at depth ``d`` projected into a source image of h x w
    pixels: (column, row, source depth), continuous pixel coordinates; all zero when the
    point is behind the source camera or projects outside its image. Cameras as in
    :func:`depth_consistency`.
    """
    zero = wp.float64(0.0)
    half = wp.float64(0.5)
    x = ref_center + d * (ref_rays @ wp.vec3d(wp.float64(j) + half, wp.float64(i) + half,
                                              wp.float64(1.0)))
    ps = src_proj @ x + src_proj_t
    out = wp.vec3d(zero, zero, zero)
    if ps[2] > zero:
        us = ps[0] / ps[2]
        vs = ps[1] / ps[2]
        if us >= zero and vs >= zero and us < wp.float64(w) and vs < wp.float64(h):
            out = wp.vec3d(us, vs, ps[2])
    return out


@wp.kernel
def depth_consistency(ref_depth: wp.array2d(dtype=wp.float64), ref_rays: wp.mat33d,
                      ref_center: wp.vec3d, ref_proj: wp.mat33d, ref_proj_t: wp.vec3d,
                      src_depth: wp.array2d(dtype=wp.float64), src_rays: wp.mat33d,
                      src_center: wp.vec3d, src_proj: wp.mat33d, src_proj_t: wp.vec3d,
                      max_reproj_px: wp.float64, max_depth_m: wp.float64,
                      count: wp.array2d(dtype=float), xyz_sum: wp.array2d(dtype=wp.vec3d)):
    """Forward-backward check of a reference depth map against one source depth map.

    Launch dim (H, W) of the reference. Float64 throughout: pinhole fits of satellite
    cameras sit 500-1500 km from the scene, where float32 world coordinates lose metres.
    Depths are camera z in metres (<= 0: invalid). ``*_rays`` = R^T K^-1 (pixel -> world
    direction with unit camera z), ``*_center`` the camera centre, ``*_proj``/``*_proj_t``
    = K R and K t. A reference point X is projected into the source, lifted with the
    source depth there to X', and X' projected back; when the round trip lands within
    ``max_reproj_px`` pixels and the depths along the source ray agree within
    ``max_depth_m``, ``count`` += 1 and ``xyz_sum`` += X'.
    """
    i, j = wp.tid()
    zero = wp.float64(0.0)
    half = wp.float64(0.5)
    one = wp.float64(1.0)
    d = ref_depth[i, j]
    if d <= zero:
        return
    u = wp.float64(j) + half
    v = wp.float64(i) + half
    ps = project_into(d, i, j, ref_rays, ref_center, src_proj, src_proj_t,
                      src_depth.shape[0], src_depth.shape[1])
    if ps[2] <= zero:
        return
    cj = int(ps[0])
    ci = int(ps[1])
    ds = src_depth[ci, cj]
    if ds <= zero:
        return
    if wp.abs(ds - ps[2]) > max_depth_m:
        return
    xs = src_center + ds * (src_rays @ wp.vec3d(wp.float64(cj) + half,
                                                wp.float64(ci) + half, one))
    pr = ref_proj @ xs + ref_proj_t
    if pr[2] <= zero:
        return
    du = pr[0] / pr[2] - u
    dv = pr[1] / pr[2] - v
    if du * du + dv * dv > max_reproj_px * max_reproj_px:
        return
    count[i, j] = count[i, j] + 1.0
    xyz_sum[i, j] = xyz_sum[i, j] + xs


@wp.kernel
def depth_visibility(ref_depth: wp.array2d(dtype=wp.float64), ref_rays: wp.mat33d,
                     ref_center: wp.vec3d, src_depth: wp.array2d(dtype=wp.float64),
                     src_proj: wp.mat33d, src_proj_t: wp.vec3d, free_space_m: wp.float64,
                     conflicts: wp.array2d(dtype=float), seen: wp.array2d(dtype=float)):
    """Free-space check of a reference depth map against one source depth map.

    Launch dim (H, W) of the reference. Cameras and depths as in
    :func:`depth_consistency`. The reference point X of pixel (i, j) is projected into the
    source; the source pixel it lands on and its 8 neighbours (clipped at the border) are
    looked up. When any of them holds a depth, the source checked the point (``seen`` += 1);
    when X lies more than ``free_space_m`` in front of the nearest of those surfaces
    (smallest depth), the source saw through the place where X would be (``conflicts``
    += 1). Taking the nearest of 3 x 3 depths keeps points at a height jump (a roof edge
    next to the ground) from conflicting with the lower side.
    """
    i, j = wp.tid()
    zero = wp.float64(0.0)
    d = ref_depth[i, j]
    if d <= zero:
        return
    hs = src_depth.shape[0]
    ws = src_depth.shape[1]
    ps = project_into(d, i, j, ref_rays, ref_center, src_proj, src_proj_t, hs, ws)
    if ps[2] <= zero:
        return
    cj = int(ps[0])
    ci = int(ps[1])
    nearest = wp.float64(1.0e300)
    for di in range(-1, 2):
        ii = ci + di
        if ii < 0 or ii >= hs:
            continue
        for dj in range(-1, 2):
            jj = cj + dj
            if jj < 0 or jj >= ws:
                continue
            ds = src_depth[ii, jj]
            if ds > zero:
                nearest = wp.min(nearest, ds)
    if nearest > wp.float64(1.0e299):
        return
    seen[i, j] = seen[i, j] + 1.0
    if ps[2] < nearest - free_space_m:
        conflicts[i, j] = conflicts[i, j] + 1.0
