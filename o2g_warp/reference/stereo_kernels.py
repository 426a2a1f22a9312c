"""The unfused first pass of the box-filtered NCC: the reference of the fused
``kernels.stereo.warp_row_sums``, for tests.

``ncc_row_sums`` forms the row-window sums of an already warped volume (conventions of
:mod:`o2g_warp.kernels.stereo`).
"""

from __future__ import annotations

import warp as wp

from o2g_warp.kernels.stereo import window_terms


@wp.kernel
def ncc_row_sums(ref: wp.array2d(dtype=float), warped: wp.array3d(dtype=float), radius: int,
                 out: wp.array3d(dtype=wp.vec4)):
    """First pass of the box-filtered NCC: sums along each row's window.

    Launch dim (D, H). ``out[k, i, j]`` = sum over columns j - r .. j + r (clipped) of
    (b, b^2, a b, invalid) with a the reference and b the warped source. The window
    slides in float64, so the cost per pixel does not grow with the window.
    """
    k, i = wp.tid()
    w = warped.shape[2]
    acc = wp.vec4d()
    for jj in range(wp.min(radius, w - 1) + 1):
        acc += window_terms(ref[i, jj], warped[k, i, jj])
    for j in range(w):
        out[k, i, j] = wp.vec4(float(acc[0]), float(acc[1]), float(acc[2]), float(acc[3]))
        ja = j + radius + 1
        if ja < w:
            acc += window_terms(ref[i, ja], warped[k, i, ja])
        jr = j - radius
        if jr >= 0:
            acc -= window_terms(ref[i, jr], warped[k, i, jr])
