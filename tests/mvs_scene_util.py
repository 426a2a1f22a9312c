"""Crafted stereo scenes for the MVS tests: textured height fields seen by pinhole cameras.

Rendering is plain NumPy ray casting (2x2 supersampling) of a surface ``z = f(x, y)``
carrying a value-noise texture fixed to world (x, y), so every view sees the same texture.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from o2g_warp.cameras import PinholeCamera


class Texture:
    """Smooth random texture over world (x, y): bilinear value noise at two scales."""

    def __init__(self, seed: int = 0, cell_m: float = 1.0, extent_m: float = 400.0) -> None:
        rng = np.random.default_rng(seed)
        self.cell = cell_m
        self.extent = extent_m
        n = int(2 * extent_m / cell_m) + 2
        self.fine = rng.random((n, n))
        self.coarse = rng.random((n // 4 + 2, n // 4 + 2))

    @staticmethod
    def _bilinear(grid: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x0 = np.clip(np.floor(x).astype(int), 0, grid.shape[1] - 2)
        y0 = np.clip(np.floor(y).astype(int), 0, grid.shape[0] - 2)
        fx, fy = x - x0, y - y0
        a = grid[y0, x0] * (1 - fx) + grid[y0, x0 + 1] * fx
        b = grid[y0 + 1, x0] * (1 - fx) + grid[y0 + 1, x0 + 1] * fx
        return a * (1 - fy) + b * fy

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        gx = (x + self.extent) / self.cell
        gy = (y + self.extent) / self.cell
        return 0.65 * self._bilinear(self.fine, gx, gy) + 0.35 * self._bilinear(
            self.coarse, gx / 4, gy / 4)


def intersect_plane(cam: PinholeCamera, uv: np.ndarray, a: float, b: float,
                    c: float) -> np.ndarray:
    """World points where pixel rays meet the plane ``z = a x + b y + c``."""
    o, d = cam.pixel_rays(uv)
    s = (c + a * o[..., 0] + b * o[..., 1] - o[..., 2]) / (d[..., 2] - a * d[..., 0]
                                                          - b * d[..., 1])
    return o + s[..., None] * d


def render_plane(cam: PinholeCamera, tex: Callable[[np.ndarray, np.ndarray], np.ndarray],
                 a: float, b: float, c: float, gain: float = 1.0,
                 bias: float = 0.0) -> np.ndarray:
    """(H, W, 3) float32 image of the textured plane ``z = a x + b y + c``."""
    acc = np.zeros((cam.height, cam.width))
    for ox in (0.25, 0.75):
        for oy in (0.25, 0.75):
            uv = np.stack(np.meshgrid(np.arange(cam.width) + ox, np.arange(cam.height) + oy),
                          axis=-1)
            X = intersect_plane(cam, uv, a, b, c)
            acc += tex(X[..., 0], X[..., 1])
    img = np.clip(gain * acc / 4 + bias, 0, 1).astype(np.float32)
    return np.repeat(img[..., None], 3, axis=-1)


def satellite_rig(n_side: int = 2, size: int = 96, gsd: float = 0.5, altitude: float = 500.0,
                  baseline: float = 100.0) -> list[PinholeCamera]:
    """A nadir reference plus off-nadir views looking at the origin (north up in the image).

    Args:
        n_side: Number of views besides the reference (placed around it).
        size: Image width and height (pixels).
        gsd: Ground sampling distance at z = 0 (metres per pixel).
        altitude: Camera height (metres).
        baseline: Horizontal distance of the side views from the reference (metres).

    Returns:
        Cameras named ``view_00.png``, ``view_01.png``, ...
    """
    import math

    fov = math.degrees(2 * math.atan(size * gsd / 2 / altitude))
    eyes = [(0.0, 0.0, altitude)]
    for k in range(n_side):
        ang = 2 * math.pi * k / max(n_side, 1)
        eyes.append((baseline * math.cos(ang), baseline * math.sin(ang), altitude))
    return [PinholeCamera.look_at(e, (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), fov, size, size,
                                  name=f"view_{i:02d}.png") for i, e in enumerate(eyes)]


PLANE = (0.1, -0.05, 3.0)
"""``z = a x + b y + c`` of the small plane rig (:func:`plane_rig`)."""


def plane_rig(size: int = 64) -> tuple[list[PinholeCamera], list[np.ndarray]]:
    """Four ``size`` x ``size`` views of :data:`PLANE` (a nadir reference and three side
    views 90 m away, 32 m across at any size), each with its own gain.
    """
    cams = satellite_rig(3, size, gsd=0.5 * 64 / size, altitude=500.0, baseline=90.0)
    tex = Texture(seed=3, cell_m=0.9)
    imgs = [render_plane(c, tex, *PLANE, gain=g) for c, g in zip(cams, (1, 0.8, 1.1, 0.9),
                                                                   strict=True)]
    return cams, imgs


TILTED_PLANE = (0.12, -0.06, 4.0)
"""``z = a x + b y + c`` of the crafted tilted-plane scene."""


def tilted_plane_scene() -> tuple[list[PinholeCamera], list[np.ndarray]]:
    """Four 80x80 satellite views of :data:`TILTED_PLANE` with a different gain and bias
    per view (acquisitions on different dates).
    """
    cams = satellite_rig(3, 80, gsd=0.5, altitude=500.0, baseline=100.0)
    tex = Texture(seed=5, cell_m=0.9)
    looks = [(1.0, 0.0), (0.7, 0.15), (1.25, -0.1), (0.9, 0.05)]
    imgs = [render_plane(c, tex, *TILTED_PLANE, gain=g, bias=b)
            for c, (g, b) in zip(cams, looks, strict=True)]
    return cams, imgs


def make_workspace(root, cameras: list[PinholeCamera], images: list[np.ndarray],
                   aoi: tuple[float, float, float, float] = (-15.0, -15.0, 15.0, 15.0),
                   z_range: tuple[float, float] = (-6.0, 18.0), views: dict | None = None):
    """Write a minimal scene workspace (images, COLMAP model, geo.json, views.json)."""
    from o2g_warp.atomic import save_image
    from o2g_warp.colmap_io import write_model
    from o2g_warp.geo import GeoFrame
    from o2g_warp.views import save_views
    from o2g_warp.workspace import Workspace

    ws = Workspace(root)
    for cam, img in zip(cameras, images, strict=True):
        save_image(ws.images_dir / cam.name, img)
    write_model(ws.sparse_dir, cameras)
    GeoFrame(aoi=aoi, z_range=z_range).save(ws.geo_json)
    if views is not None:
        save_views(ws.views_json, views)
    return ws
