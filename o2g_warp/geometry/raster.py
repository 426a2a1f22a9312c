"""Height-map rendering of a mesh onto the R x R supervision grid (eqs. A3-A4), op API.

:func:`rasterize_heightmap` runs the passes of :mod:`o2g_warp.kernels.heightmap`.
Call it inside a ``wp.Tape`` to get gradients of the height and normal maps w.r.t. the
vertices: only the last pass is recorded as differentiable, the first two only choose
which triangle each pixel shows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from o2g_warp import warp_util
from o2g_warp.kernels import heightmap as hk

EMPTY_HEIGHT = -1.0
"""Normalised height written to pixels no triangle covers (the tile floor)."""


@dataclass
class HeightMap:
    """A rendered height map.

    Attributes:
        height: (R, R) float heights, normalised z; ``EMPTY_HEIGHT`` where uncovered.
        normal: (R, R) vec3 unit normals pointing up.
        tri_id: (R, R) int32 triangle per pixel, -1 where uncovered.
        zbuf: (R, R) int64 z-buffer keys of the first pass (internal; kept for reuse).
    """

    height: wp.array
    normal: wp.array
    tri_id: wp.array
    zbuf: wp.array | None = None

    def numpy(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(height (R,R), normal (R,R,3), tri_id (R,R))`` as NumPy arrays."""
        return self.height.numpy(), self.normal.numpy(), self.tri_id.numpy()


def key_scale(z_bound: float) -> float:
    """Height scale of the z-buffer keys: the power of two ``s`` with ``z_bound s <= 2^38``.

    Args:
        z_bound: Bound on ``|z|`` of the vertices (> 0).

    Returns:
        ``2^(38 - ceil(log2 z_bound))`` (exact multiplications in float32).
    """
    return float(2.0 ** (38 - int(np.ceil(np.log2(max(float(z_bound), 1.0e-30))))))


def top_triangles(verts: wp.array, tris: wp.array, res: int,
                  zbuf: wp.array | None = None, tri_id: wp.array | None = None,
                  z_bound: float | None = None, decode: bool = True) -> wp.array:
    """The triangle each pixel shows from above (not differentiable).

    The highest triangle at the pixel centre wins; of triangles at the same height (a
    shared edge) the one with the larger id.

    Args:
        verts: (V,) wp.vec3 vertices in normalised coordinates.
        tris: (3F,) wp.int32 vertex indices.
        res: Grid size R.
        zbuf: Optional (R, R) int64 scratch buffer (z-buffer keys) to reuse.
        tri_id: Optional (R, R) int32 output buffer to reuse.
        z_bound: Bound on the vertices' ``|z|`` (1 for meshes inside [-1, 1]^3); ``None``
            = measured from ``verts``.
        decode: False = return the z-buffer keys themselves (consumers that decode them on
            the fly, ``heightmap.key_tri``, save a pass over the pixels).

    Returns:
        (R, R) int32 triangle ids, -1 where uncovered; or with ``decode=False`` the (R, R)
        int64 keys (``zbuf``).
    """
    device = warp_util.device()
    num_tris = tris.shape[0] // 3
    if num_tris >= int(hk.TRI_BITS):
        raise ValueError(f"{num_tris} triangles: the rasterizer takes at most "
                         f"{int(hk.TRI_BITS) - 1}")
    if zbuf is None or zbuf.dtype != wp.int64:
        zbuf = wp.empty((res, res), dtype=wp.int64, device=device)
    zbuf.fill_(int(hk.EMPTY_KEY))
    if num_tris > 0:
        if z_bound is None:
            z = verts.numpy().reshape(-1, 3)[:, 2]
            z_bound = float(np.abs(z).max()) if len(z) else 1.0
        min_area = 1.0e-9
        wp.launch(hk.raster_top, dim=num_tris,
                  inputs=[verts, tris, res, min_area, key_scale(z_bound)], outputs=[zbuf],
                  device=device, record_tape=False)
    if not decode:
        return zbuf
    if tri_id is None:
        tri_id = wp.empty((res, res), dtype=wp.int32, device=device)
    wp.launch(hk.decode_top, dim=res, inputs=[zbuf], outputs=[tri_id], device=device,
              record_tape=False)
    return tri_id


def rasterize_heightmap(verts: wp.array, tris: wp.array, res: int,
                        empty_height: float = EMPTY_HEIGHT,
                        requires_grad: bool | None = None,
                        out: HeightMap | None = None) -> HeightMap:
    """Render the top surface of a mesh onto an R x R grid over [-1, 1]^2.

    Args:
        verts: (V,) wp.vec3 vertices in normalised coordinates.
        tris: (3F,) wp.int32 vertex indices.
        res: Grid size R (pixel (u, v) centred at x = -1 + (2u+1)/R, y = -1 + (2v+1)/R).
        empty_height: Height of uncovered pixels.
        requires_grad: Whether the outputs carry gradients (default: ``verts.requires_grad``).
        out: Buffers of an earlier call with the same ``res`` to reuse (an optimisation loop
            renders every step); their contents are overwritten.

    Returns:
        The :class:`HeightMap`.
    """
    device = warp_util.device()
    if requires_grad is None:
        requires_grad = bool(verts.requires_grad)
    if out is not None and out.height.shape == (res, res) and out.zbuf is not None:
        zbuf, height, normal = out.zbuf, out.height, out.normal
        tri_id = top_triangles(verts, tris, res, zbuf, out.tri_id)
    else:
        zbuf = wp.empty((res, res), dtype=wp.int64, device=device)
        tri_id = top_triangles(verts, tris, res, zbuf)
        height = wp.zeros((res, res), dtype=float, device=device, requires_grad=requires_grad)
        normal = wp.zeros((res, res), dtype=wp.vec3, device=device,
                          requires_grad=requires_grad)
    wp.launch(hk.raster_interpolate, dim=(res, res),
              inputs=[verts, tris, tri_id, res, float(empty_height)],
              outputs=[height, normal], device=device)
    return HeightMap(height, normal, tri_id, zbuf)


def rasterize_numpy(vertices: np.ndarray, faces: np.ndarray, res: int,
                    empty_height: float = EMPTY_HEIGHT) -> tuple[np.ndarray, np.ndarray]:
    """Forward-only convenience wrapper for NumPy meshes.

    Args:
        vertices: (V, 3) normalised vertices.
        faces: (F, 3) int vertex indices.
        res: Grid size R.
        empty_height: Height of uncovered pixels.

    Returns:
        ``(height (R, R) float32, covered (R, R) bool)``.
    """
    warp_util.init()
    device = warp_util.device()
    v = wp.array(np.ascontiguousarray(vertices, np.float32), dtype=wp.vec3, device=device)
    f = wp.array(np.ascontiguousarray(faces, np.int32).reshape(-1), dtype=wp.int32,
                 device=device)
    hm = rasterize_heightmap(v, f, res, empty_height, requires_grad=False)
    return hm.height.numpy(), hm.tri_id.numpy() >= 0
