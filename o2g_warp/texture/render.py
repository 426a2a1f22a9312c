"""Render a textured mesh from a pinhole camera (library entry point for other stages)."""

from __future__ import annotations

import numpy as np

from o2g_warp.cameras import PinholeCamera
from o2g_warp.texture import raster

__all__ = ["render_mesh"]


def render_mesh(vertices: np.ndarray, faces: np.ndarray, uvs: np.ndarray, texture: np.ndarray,
                camera: PinholeCamera, threads: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Rasterize and texture a mesh.

    Args:
        vertices: (V, 3) world positions, metres.
        faces: (F, 3) int indices into ``vertices`` and ``uvs``.
        uvs: (V, 2) texture coordinates in [0, 1], (0, 0) = bottom-left of ``texture``.
        texture: (Ht, Wt, 3) float32 RGB in [0, 1] (row 0 = top of the image, as read from
            a PNG); uint8 is scaled by 1/255.
        camera: The camera; the output has its size.
        threads: Row bands rasterized concurrently.

    Returns:
        rgb: (H, W, 3) float32 in [0, 1]; black where the mesh is not seen.
        mask: (H, W) bool pixels that see the mesh.

    Raises:
        ValueError: Mismatched shapes.
    """
    uv = np.asarray(uvs, np.float32)
    if uv.shape != (len(vertices), 2):
        raise ValueError(f"uvs must have shape ({len(vertices)}, 2), got {uv.shape}")
    tex = np.asarray(texture)
    if tex.dtype == np.uint8:
        tex = tex.astype(np.float32) / 255.0
    if tex.ndim != 3 or tex.shape[2] != 3:
        raise ValueError(f"texture must have shape (Ht, Wt, 3), got {tex.shape}")
    r = raster.rasterize(vertices, faces, camera, threads=threads)
    uv_px = raster.interpolate(uv, faces, r)
    rgb = raster.texture(tex.astype(np.float32), uv_px, r.face_id)
    return rgb, r.mask
