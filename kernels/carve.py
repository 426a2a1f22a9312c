"""Free-space carving of height columns from depth maps (Warp kernels only).

A view's depth map says that the space between its camera and the measured surface is
empty. For a ground column (x, y), a point (x, y, z) that some view sees past (the view's
measured depth at the point's pixel lies beyond the point's own depth by more than a
tolerance) is air; the highest point of the column that too few views see past bounds the
surface from above. Used by the geometry stage to fill holes of the height target with
what the images rule out, not with the nearest roof.
"""

from __future__ import annotations

import warp as wp


@wp.kernel
def column_ceiling(xy: wp.array(dtype=wp.vec2), z_top: float, dz: float, levels: int,
                   proj: wp.array(dtype=wp.mat33), proj_t: wp.array(dtype=wp.vec3),
                   depth: wp.array3d(dtype=float), sizes: wp.array(dtype=wp.vec2i),
                   tol: float, min_views: int, ceiling: wp.array(dtype=float)):
    """Highest level of each column that fewer than ``min_views`` views see past.

    Levels are ``z_top - l dz`` for ``l = 0 .. levels - 1``, scanned from the top; the
    first one with fewer than ``min_views`` carving views is the column's ceiling (the
    lowest level when every level is carved). A view carves the point ``X`` when ``X``
    projects in front of its camera into a pixel ``(floor(u), floor(v))`` inside its image
    whose depth ``D`` is valid (> 0) and ``D > z_cam(X) + tol``.

    Args:
        xy: (M,) column positions (world metres).
        z_top: Highest level (metres).
        dz: Level spacing (metres, > 0).
        levels: Number of levels.
        proj: (V,) ``K R`` per view (pixel-homogeneous = ``proj X + proj_t``; its third
            row is the camera z, as ``K``'s is ``(0, 0, 1)``).
        proj_t: (V,) ``K t`` per view.
        depth: (V, Hmax, Wmax) camera-z depth per pixel, 0 where none (padded with 0).
        sizes: (V,) image width, height.
        tol: Depth margin a view must see past a point by (metres).
        min_views: Views needed to call a point air.
        ceiling: (M,) output heights (metres).
    """
    i = wp.tid()
    p = xy[i]
    nv = proj.shape[0]
    z = z_top
    for lv in range(levels):
        z = z_top - float(lv) * dz
        x = wp.vec3(p[0], p[1], z)
        count = int(0)  # noqa: UP018, RUF046 (a mutable Warp loop variable)
        for k in range(nv):
            h = proj[k] * x + proj_t[k]
            if h[2] > 0.0:
                u = int(wp.floor(h[0] / h[2]))
                v = int(wp.floor(h[1] / h[2]))
                s = sizes[k]
                if u >= 0 and v >= 0 and u < s[0] and v < s[1]:
                    d = depth[k, v, u]
                    if d > 0.0 and d > h[2] + tol:
                        count += 1
        if count < min_views:
            ceiling[i] = z
            return
    ceiling[i] = z
