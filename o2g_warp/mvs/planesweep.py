"""Plane-sweep stereo over world height planes ``z = const`` for one reference view.

Satellite views look almost straight down, so hypotheses are heights, not depths: the ray
of reference pixel p meets plane ``z_k`` at one point, which projects into a neighbour view
through a 3x3 homography per plane. The cost is windowed NCC (robust to gain and bias
changes between acquisition dates), averaged over neighbours with truncation (robust to
occlusion), aggregated by semi-global matching and resolved by winner-take-all with a
parabola fit (sub-hypothesis height). Kernels are in :mod:`o2g_warp.kernels.stereo`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import warp as wp

from o2g_warp import warp_util
from o2g_warp.cameras import PinholeCamera
from o2g_warp.kernels import stereo as K
from o2g_warp.mvs.config import MVSConfig

_SGM_DIRS4 = ((0, 1), (0, -1), (1, 0), (-1, 0))
_SGM_DIRS8 = (*_SGM_DIRS4, (1, 1), (-1, -1), (1, -1), (-1, 1))


@dataclass
class Planes:
    """Height hypotheses ``z_k = z0 + k * dz``, k = 0..n-1 (metres, world z up)."""

    z0: float
    dz: float
    n: int

    @property
    def heights(self) -> np.ndarray:
        """(n,) float64 plane heights (metres)."""
        return self.z0 + self.dz * np.arange(self.n, dtype=np.float64)


@dataclass
class DepthMap:
    """Result of the sweep for one reference view (arrays of the matched resolution).

    Attributes:
        name: Image name of the reference view.
        camera: The camera the arrays belong to (scaled to the matched resolution).
        depth: (H, W) float64 camera z (metres); 0 where invalid (float64: satellite
            pinholes sit hundreds of km away).
        height: (H, W) float32 world height of the point (metres); NaN where invalid.
        confidence: (H, W) float32 NCC at the chosen height, in [-1, 1].
        views: (H, W) float32 number of neighbours that observed the chosen height.
    """

    name: str
    camera: PinholeCamera
    depth: np.ndarray
    height: np.ndarray
    confidence: np.ndarray
    views: np.ndarray

    def points(self) -> np.ndarray:
        """(H, W, 3) float64 world points of every pixel (NaN where invalid)."""
        h, w = self.depth.shape
        uv = np.stack(np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5), axis=-1)
        d = np.where(self.depth > 0, self.depth, np.nan)
        return self.camera.unproject(uv, d)


def to_gray(rgb: np.ndarray, sigma_px: float = 0.0) -> np.ndarray:
    """(H, W, 3) float RGB -> (H, W) float32 luma (Rec. 601 weights), optionally blurred.

    Args:
        rgb: The image.
        sigma_px: Gaussian blur sigma in pixels (0 = none).
    """
    rgb = np.asarray(rgb, np.float32)
    gray = rgb @ np.array([0.299, 0.587, 0.114], np.float32)
    if sigma_px > 0:
        from scipy.ndimage import gaussian_filter

        gray = gaussian_filter(gray, sigma_px, mode="nearest")
    return np.ascontiguousarray(gray, np.float32)


def box_stats(img: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Window mean and population std with the window clipped at the image border.

    Args:
        img: (H, W) float image.
        radius: Window half size (window 2 radius + 1).

    Returns:
        mean, std: (H, W) float32 each.
    """
    a = np.asarray(img, np.float64)
    h, w = a.shape

    def box_sum(x: np.ndarray) -> np.ndarray:
        s = np.zeros((h + 1, w + 1))
        s[1:, 1:] = x.cumsum(0).cumsum(1)
        i0 = np.clip(np.arange(h) - radius, 0, h)
        i1 = np.clip(np.arange(h) + radius + 1, 0, h)
        j0 = np.clip(np.arange(w) - radius, 0, w)
        j1 = np.clip(np.arange(w) + radius + 1, 0, w)
        return (s[i1][:, j1] - s[i0][:, j1] - s[i1][:, j0] + s[i0][:, j0])

    n = box_sum(np.ones_like(a))
    mean = box_sum(a) / n
    var = np.maximum(box_sum(a * a) / n - mean * mean, 0.0)
    return mean.astype(np.float32), np.sqrt(var).astype(np.float32)


def ray_matrix(cam: PinholeCamera) -> np.ndarray:
    """(3, 3) ``R^T K^-1``: homogeneous pixel -> world ray direction with unit camera z."""
    return cam.R.T @ np.linalg.inv(cam.K)


def plane_homographies(ref: PinholeCamera, src: PinholeCamera,
                       heights: np.ndarray) -> np.ndarray:
    """Homographies reference pixel -> source pixel induced by planes ``z = h``.

    The result is scaled so that its third homogeneous coordinate is positive exactly
    when the plane point lies in front of the source camera.

    Args:
        ref: Reference camera.
        src: Source camera.
        heights: (D,) plane heights (metres).

    Returns:
        (D, 3, 3) float64 homographies acting on ``(u, v, 1)`` continuous pixel coordinates.
    """
    A = ray_matrix(ref)
    C = ref.center
    M = src.K @ src.R
    q = src.K @ src.t
    # H p = d_z (M X + q) with d_z = e3^T A p the ray's world z per unit depth.
    centre_dir = A @ np.array([ref.width / 2, ref.height / 2, 1.0])
    sign = 1.0 if centre_dir[2] >= 0 else -1.0
    base = np.outer(M @ C + q, A[2])
    return sign * (base[None] + (np.asarray(heights, np.float64) - C[2])[:, None, None]
                   * (M @ A)[None])


def auto_planes(ref: PinholeCamera, sources: Sequence[PinholeCamera],
                z_range: tuple[float, float], cfg: MVSConfig) -> Planes:
    """Height hypotheses over ``z_range`` (+ margin).

    With ``cfg.num_planes == 0`` the step makes adjacent planes ``cfg.px_per_plane``
    pixels apart in the neighbour with the largest parallax at the image centre.

    Args:
        ref: Reference camera.
        sources: Neighbour cameras.
        z_range: (zmin, zmax) of the scene (metres).
        cfg: Stage config.

    Returns:
        The planes.
    """
    z_lo = z_range[0] - cfg.z_margin_m
    z_hi = z_range[1] + cfg.z_margin_m
    n = cfg.num_planes
    if n == 0:
        centre = np.array([ref.width / 2, ref.height / 2, 1.0])
        parallax = 0.0
        for src in sources:
            Hs = plane_homographies(ref, src, np.array([z_lo, z_hi]))
            p = Hs @ centre
            uv = p[:, :2] / p[:, 2:]
            parallax = max(parallax, float(np.linalg.norm(uv[1] - uv[0])))
        n = math.ceil(parallax / cfg.px_per_plane) + 1
        n = int(np.clip(n, 8, cfg.max_planes))
    return Planes(z_lo, (z_hi - z_lo) / (n - 1), n)


def sgm_starts(height: int, width: int, step_i: int, step_j: int) -> np.ndarray:
    """Start pixels (row, col) of the scanlines of one SGM direction.

    A pixel starts a path when its predecessor (row - step_i, col - step_j) is outside.

    Returns:
        (P, 2) int32 array.
    """
    ii, jj = np.mgrid[0:height, 0:width]
    pi, pj = ii - step_i, jj - step_j
    outside = (pi < 0) | (pi >= height) | (pj < 0) | (pj >= width)
    return np.stack([ii[outside], jj[outside]], axis=-1).astype(np.int32)


class PlaneSweep:
    """Plane-sweep matcher of one reference view against its neighbours.

    Args:
        ref_camera: Reference camera (at the matched resolution).
        ref_gray: (H, W) float32 reference intensities in [0, 1].
        cfg: Stage config.
    """

    def __init__(self, ref_camera: PinholeCamera, ref_gray: np.ndarray, cfg: MVSConfig) -> None:
        warp_util.init()
        self.device = warp_util.device()
        self.camera = ref_camera
        self.cfg = cfg
        gray = np.ascontiguousarray(ref_gray, np.float32)
        if gray.shape != (ref_camera.height, ref_camera.width):
            raise ValueError(f"reference image {gray.shape} does not match its camera "
                             f"({ref_camera.height}, {ref_camera.width})")
        mean, std = box_stats(gray, cfg.ncc_radius)
        self.ref = wp.array(gray, dtype=float, device=self.device)
        self.ref_mean = wp.array(mean, dtype=float, device=self.device)
        self.ref_std = wp.array(std, dtype=float, device=self.device)

    def cost_volume(self, sources: Sequence[tuple[PinholeCamera, np.ndarray]],
                    planes: Planes) -> tuple[wp.array, wp.array]:
        """Truncated NCC cost over neighbours: the mean, or the mean of the ``cfg.best_k``
        lowest per hypothesis (views occluded or shadowed there drop out).

        Args:
            sources: (camera, (Hs, Ws) float32 gray image) per neighbour.
            planes: Height hypotheses.

        Returns:
            cost: (D, H, W) warp array, ``cfg.cost_trunc`` where nobody observed.
            count: (D, H, W) warp array, neighbours that observed each hypothesis.
        """
        cfg = self.cfg
        shape = (planes.n, self.camera.height, self.camera.width)
        dev = self.device
        warped = wp.empty(shape, dtype=float, device=dev)
        cost = wp.empty(shape, dtype=float, device=dev)
        rows = wp.empty(shape, dtype=wp.vec4, device=dev)
        col_acc = wp.empty((shape[0], shape[2]), dtype=wp.vec4d, device=dev)
        count = wp.zeros(shape, dtype=float, device=dev)
        k_best = cfg.best_k if 0 < cfg.best_k < len(sources) else 0
        if k_best:
            best = wp.full((k_best, *shape), 1.0e9, dtype=float, device=dev)
        else:
            total = wp.zeros(shape, dtype=float, device=dev)
        for cam, img in sources:
            Hs = plane_homographies(self.camera, cam, planes.heights).astype(np.float32)
            src = wp.array(np.ascontiguousarray(img, np.float32), dtype=float, device=dev)
            hw = wp.array(Hs, dtype=wp.mat33, device=dev)
            wp.launch(K.warp_row_sums, dim=shape[:2],
                      inputs=[src, hw, self.ref, cfg.ncc_radius, warped, rows], device=dev)
            wp.launch(K.ncc_col_cost, dim=shape[0],
                      inputs=[rows, self.ref_mean, self.ref_std, cfg.ncc_radius, cfg.min_std,
                              col_acc, cost], device=dev)
            if k_best:
                wp.launch(K.accumulate_best, dim=shape,
                          inputs=[cost, cfg.cost_trunc, best, count], device=dev)
            else:
                wp.launch(K.accumulate_cost, dim=shape,
                          inputs=[cost, cfg.cost_trunc, total, count], device=dev)
        if k_best:
            wp.launch(K.finalise_best, dim=shape, inputs=[best, count, cfg.cost_trunc, cost],
                      device=dev)
        else:
            wp.launch(K.finalise_cost, dim=shape, inputs=[total, count, cfg.cost_trunc, cost],
                      device=dev)
        return cost, count

    def aggregate(self, cost: wp.array) -> wp.array:
        """Semi-global aggregation of a (D, H, W) cost volume (``cfg.sgm_paths`` paths).

        Returns:
            (D, H, W) warp array, the sum of path costs (``cost`` itself when paths = 0).
        """
        cfg = self.cfg
        if cfg.sgm_paths == 0:
            return cost
        nd, h, w = cost.shape
        dev = self.device
        total = wp.zeros(cost.shape, dtype=float, device=dev)
        dirs = _SGM_DIRS4 if cfg.sgm_paths == 4 else _SGM_DIRS8
        for si, sj in dirs:
            starts = sgm_starts(h, w, si, sj)
            scratch = wp.empty((len(starts), 2, nd), dtype=float, device=dev)
            wp.launch(K.sgm_path, dim=len(starts),
                      inputs=[cost, self.ref, wp.array(starts, dtype=wp.vec2i, device=dev),
                              si, sj, cfg.sgm_p1, cfg.sgm_p2, cfg.sgm_edge, scratch, total],
                      device=dev)
        return total

    def run(self, sources: Sequence[tuple[PinholeCamera, np.ndarray]], planes: Planes,
            name: str = "") -> DepthMap:
        """Full sweep: cost, aggregation, winner-take-all, validity masks.

        Args:
            sources: (camera, gray image) per neighbour.
            planes: Height hypotheses.
            name: Image name stored in the result.

        Returns:
            The depth map; pixels failing ``min_confidence`` or ``min_views_seen`` are
            invalid (depth 0, height NaN) but keep their confidence for inspection.
        """
        cfg = self.cfg
        cost, count = self.cost_volume(sources, planes)
        agg = self.aggregate(cost)
        h, w = self.camera.height, self.camera.width
        dev = self.device
        idx = wp.empty((h, w), dtype=float, device=dev)
        best = wp.empty((h, w), dtype=float, device=dev)
        seen = wp.empty((h, w), dtype=float, device=dev)
        wp.launch(K.wta_refine, dim=(h, w), inputs=[agg, cost, count, idx, best, seen],
                  device=dev)
        index = idx.numpy()
        conf = (1.0 - best.numpy()).astype(np.float32)
        views = seen.numpy()
        height = planes.z0 + planes.dz * index.astype(np.float64)
        valid = (index >= 0) & (conf >= cfg.min_confidence) & (views >= cfg.min_views_seen)
        depth = self.depth_from_height(np.where(valid, height, np.nan))
        valid &= np.isfinite(depth) & (depth > 0)
        return DepthMap(name=name, camera=self.camera,
                        depth=np.where(valid, depth, 0.0),
                        height=np.where(valid, height, np.nan).astype(np.float32),
                        confidence=conf, views=views.astype(np.float32))

    def depth_from_height(self, height: np.ndarray) -> np.ndarray:
        """Camera z (metres) where each pixel's ray meets its height plane.

        Args:
            height: (H, W) world heights (NaN allowed).

        Returns:
            (H, W) float64 depth.
        """
        h, w = height.shape
        A = ray_matrix(self.camera)
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        uv1 = np.stack([u, v, np.ones((h, w))], axis=-1)
        dz = uv1 @ A[2]
        with np.errstate(invalid="ignore", divide="ignore"):
            return (height - self.camera.center[2]) / dz
