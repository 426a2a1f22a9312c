"""Plane-sweep stereo over world height planes ``z = const`` for one reference view.

Satellite views look almost straight down, so hypotheses are heights, not depths: the ray
of reference pixel p meets plane ``z_k`` at one point, which projects into a neighbour view
through a 3x3 homography per plane. The cost is windowed NCC (robust to gain and bias
changes between acquisition dates), averaged over neighbours with truncation (robust to
occlusion), aggregated by semi-global matching and resolved by winner-take-all with a
parabola fit (sub-hypothesis height). Kernels are in :mod:`o2g_warp.kernels.stereo`.

Two kinds of hypotheses: :class:`Planes` (one height per hypothesis, the sweep) and
:class:`Surface` (a per-pixel base height plus one offset per hypothesis), which
:func:`refine_depth` uses to re-match a coarse result at full resolution in fine steps
around its own smoothed height, so the final height is not locked to the coarse planes
(and, next to height jumps, around the heights on both sides of the jump).

Memory: the reference image is processed in row strips sized so that the cost volume and
its buffers of one strip stay below ``MVSConfig.max_volume_mb``; strips overlap by
``MVSConfig.strip_overlap`` rows, which covers the NCC window exactly (the cost of a kept
row does not depend on the strip) and lets the vertical and diagonal SGM paths, which
restart at every strip edge, settle before the kept rows.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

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
class Surface:
    """Hypotheses that follow a surface: height ``base[i, j] + z0 + k dz``, k = 0..n-1.

    Attributes:
        base: (H, W) float64 finite base heights (metres), at the matched resolution.
        z0: First offset (metres).
        dz: Offset step (metres).
        n: Number of offsets.
    """

    base: np.ndarray
    z0: float
    dz: float
    n: int

    @property
    def offsets(self) -> np.ndarray:
        """(n,) float64 offsets from the base (metres)."""
        return self.z0 + self.dz * np.arange(self.n, dtype=np.float64)


Hypotheses = Planes | Surface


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
        planar: Optional (H, W) bool, pixels whose height is a segment-plane fill of a
            hole (no accepted match of their own); fusion may check them harder.
    """

    name: str
    camera: PinholeCamera
    depth: np.ndarray
    height: np.ndarray
    confidence: np.ndarray
    views: np.ndarray
    planar: np.ndarray | None = None

    def points(self) -> np.ndarray:
        """(H, W, 3) float64 world points of every pixel (NaN where invalid)."""
        return pixel_points(self.camera, self.depth)


def pixel_points(camera: PinholeCamera, depth: np.ndarray) -> np.ndarray:
    """World points of every pixel centre of a depth map.

    Args:
        camera: The camera of the map.
        depth: (H, W) camera z (metres); 0 or less where invalid.

    Returns:
        (H, W, 3) float64 points, NaN where invalid.
    """
    h, w = depth.shape
    uv = np.stack(np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5), axis=-1)
    return camera.unproject(uv, np.where(depth > 0, depth, np.nan))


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


def surface_homographies(ref: PinholeCamera, src: PinholeCamera,
                         h0: float) -> tuple[np.ndarray, np.ndarray]:
    """Decomposition ``H(h) = g0 + (h - h0) g1`` of :func:`plane_homographies`.

    Both matrices are divided by the norm of ``g0`` (a homography's scale is free; the
    sign convention of :func:`plane_homographies` is kept).

    Args:
        ref: Reference camera.
        src: Source camera.
        h0: Height the decomposition is taken at (metres).

    Returns:
        g0, g1: (3, 3) float64 each.
    """
    h = plane_homographies(ref, src, np.array([h0, h0 + 1.0]))
    g0, g1 = h[0], h[1] - h[0]
    s = float(np.linalg.norm(g0))
    return g0 / s, g1 / s


def row_shift(row0: int) -> np.ndarray:
    """(3, 3) map of strip pixel coordinates to image pixel coordinates (strip from row0)."""
    t = np.eye(3)
    t[1, 2] = float(row0)
    return t


def volume_bytes_per_cell(cfg: MVSConfig) -> int:
    """Bytes the sweep holds per (hypothesis, pixel): warped sample, row sums (vec4),
    cost, count, the neighbour accumulator (k best or a sum), the SGM sum and, with
    shifted windows, their minimum.
    """
    k = cfg.best_k if cfg.best_k > 0 else 1
    return (4 + 16 + 4 + 4 + 4 * k + (4 if cfg.sgm_paths else 0)
            + (4 if cfg.shift_windows > 1 else 0))


def strip_overlap_rows(cfg: MVSConfig) -> int:
    """Rows a strip needs on each side: ``strip_overlap``, at least the NCC window (twice
    the radius with shifted windows, plus the census window where it is blended in).
    """
    reach = cfg.ncc_radius * (2 if cfg.shift_windows > 1 else 1)
    if cfg.census_weight > 0:
        reach = max(reach, cfg.census_radius + (cfg.ncc_radius if cfg.shift_windows > 1
                                                else 0))
    return max(cfg.strip_overlap, reach)


def strip_layout(height: int, width: int, n_hyp: int, cfg: MVSConfig
                 ) -> tuple[int, int]:
    """Rows per strip (kept rows) and the overlap added on each side.

    Args:
        height: Image rows.
        width: Image columns.
        n_hyp: Hypotheses.
        cfg: Stage config (``max_volume_mb``, ``strip_overlap``, window and SGM settings).

    Returns:
        (core rows, overlap rows); core >= height means one strip.

    Raises:
        ValueError: ``max_volume_mb`` does not hold a strip of at least 8 kept rows.
    """
    overlap = strip_overlap_rows(cfg)
    if cfg.max_volume_mb <= 0:
        return height, overlap
    budget = int(cfg.max_volume_mb * 2**20 // (n_hyp * width * volume_bytes_per_cell(cfg)))
    if budget >= height:
        return height, overlap
    core = budget - 2 * overlap
    if core < 8:
        need = (8 + 2 * overlap) * n_hyp * width * volume_bytes_per_cell(cfg) / 2**20
        raise ValueError(f"max_volume_mb = {cfg.max_volume_mb:g} is too small for {n_hyp} "
                         f"hypotheses x {width} columns (strip of 8 rows + 2 x {overlap} "
                         f"overlap needs {need:.0f} MB)")
    return core, overlap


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
        self.gray = gray
        self.mean, self.std = box_stats(gray, cfg.ncc_radius)
        self.strips: list[tuple[int, int]] = []

    def _upload(self, a: np.ndarray) -> wp.array:
        return wp.array(np.ascontiguousarray(a, np.float32), dtype=float, device=self.device)

    def cost_volume(self, sources: Sequence[tuple[PinholeCamera, np.ndarray]],
                    hyp: Hypotheses, rows: tuple[int, int] | None = None,
                    ) -> tuple[wp.array, wp.array]:
        """Truncated NCC cost over neighbours (with ``cfg.census_weight`` > 0 blended with
        a census cost, :func:`kernels.stereo.census_blend`): the mean, or the mean of the
        ``cfg.best_k`` lowest per hypothesis (views occluded or shadowed there drop out). With
        ``cfg.shift_windows`` > 1 (plane hypotheses only) each neighbour's cost is first the
        lowest of the shifted windows holding the pixel.

        Args:
            sources: (camera, (Hs, Ws) float32 gray image) per neighbour.
            hyp: Height hypotheses.
            rows: Reference rows [r0, r1) to evaluate (default: all).

        Returns:
            cost: (D, r1 - r0, W) warp array, ``cfg.cost_trunc`` where nobody observed.
            count: (D, r1 - r0, W) warp array, neighbours that observed each hypothesis.
        """
        cfg = self.cfg
        r0, r1 = rows if rows is not None else (0, self.camera.height)
        shape = (hyp.n, r1 - r0, self.camera.width)
        dev = self.device
        ref = self._upload(self.gray[r0:r1])
        ref_mean = self._upload(self.mean[r0:r1])
        ref_std = self._upload(self.std[r0:r1])
        warped = wp.empty(shape, dtype=float, device=dev)
        cost = wp.empty(shape, dtype=float, device=dev)
        row_sums = wp.empty(shape, dtype=wp.vec4, device=dev)
        col_acc = wp.empty((shape[0], shape[2]), dtype=wp.vec4d, device=dev)
        count = wp.zeros(shape, dtype=float, device=dev)
        k_best = cfg.best_k if 0 < cfg.best_k < len(sources) else 0
        if k_best:
            best = wp.full((k_best, *shape), 1.0e9, dtype=float, device=dev)
        else:
            total = wp.zeros(shape, dtype=float, device=dev)
        shifted = None
        if cfg.shift_windows > 1 and not isinstance(hyp, Surface):
            shifted = wp.empty(shape, dtype=float, device=dev)
        shift = row_shift(r0)
        if isinstance(hyp, Surface):
            h0 = float(np.median(hyp.base))
            base = self._upload(hyp.base[r0:r1] - h0)
            offsets = self._upload(hyp.offsets)
        for cam, img in sources:
            src = self._upload(img)
            if isinstance(hyp, Surface):
                g0, g1 = surface_homographies(self.camera, cam, h0)
                wp.launch(K.warp_row_sums_surface, dim=shape[:2],
                          inputs=[src, wp.mat33d(*(g0 @ shift).ravel()),
                                  wp.mat33d(*(g1 @ shift).ravel()), base, offsets, ref,
                                  cfg.ncc_radius, warped, row_sums], device=dev)
            else:
                hs = plane_homographies(self.camera, cam, hyp.heights) @ shift
                hw = wp.array(hs.astype(np.float32), dtype=wp.mat33, device=dev)
                wp.launch(K.warp_row_sums, dim=shape[:2],
                          inputs=[src, hw, ref, cfg.ncc_radius, warped, row_sums], device=dev)
            wp.launch(K.ncc_col_cost, dim=shape[0],
                      inputs=[row_sums, ref_mean, ref_std, cfg.ncc_radius, cfg.min_std,
                              col_acc, cost], device=dev)
            if cfg.census_weight > 0:
                wp.launch(K.census_blend, dim=shape,
                          inputs=[ref, warped, cfg.census_radius, cfg.census_weight, cost],
                          device=dev)
            if shifted is not None:
                wp.launch(K.shifted_window_min, dim=shape,
                          inputs=[cost, cfg.ncc_radius, int(cfg.shift_windows == 9), shifted],
                          device=dev)
                cost, shifted = shifted, cost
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

    def aggregate(self, cost: wp.array, rows: tuple[int, int] | None = None) -> wp.array:
        """Semi-global aggregation of a (D, H, W) cost volume (``cfg.sgm_paths`` paths).

        Args:
            cost: The cost volume of reference rows ``rows``.
            rows: [r0, r1) of the reference the volume covers (default: all).

        Returns:
            (D, H, W) warp array, the sum of path costs (``cost`` itself when paths = 0).
        """
        cfg = self.cfg
        if cfg.sgm_paths == 0:
            return cost
        nd, h, w = cost.shape
        r0 = rows[0] if rows is not None else 0
        dev = self.device
        guide = self._upload(self.gray[r0:r0 + h])
        total = wp.zeros(cost.shape, dtype=float, device=dev)
        dirs = _SGM_DIRS4 if cfg.sgm_paths == 4 else _SGM_DIRS8
        for si, sj in dirs:
            starts = sgm_starts(h, w, si, sj)
            scratch = wp.empty((len(starts), 2, nd), dtype=float, device=dev)
            wp.launch(K.sgm_path, dim=len(starts),
                      inputs=[cost, guide, wp.array(starts, dtype=wp.vec2i, device=dev),
                              si, sj, cfg.sgm_p1, cfg.sgm_p2, cfg.sgm_edge, scratch, total],
                      device=dev)
        return total

    def solve(self, sources: Sequence[tuple[PinholeCamera, np.ndarray]], hyp: Hypotheses,
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cost, aggregation and winner-take-all, strip by strip.

        Returns:
            index: (H, W) float32 sub-hypothesis index (-1: nothing observed).
            cost: (H, W) float32 raw cost at the chosen hypothesis.
            views: (H, W) float32 neighbours that observed it.
        """
        h, w = self.camera.height, self.camera.width
        core, overlap = strip_layout(h, w, hyp.n, self.cfg)
        index = np.empty((h, w), np.float32)
        cost_best = np.empty((h, w), np.float32)
        views = np.empty((h, w), np.float32)
        self.strips = []
        for a in range(0, h, core):
            b = min(a + core, h)
            r0, r1 = max(a - overlap, 0), min(b + overlap, h)
            self.strips.append((r0, r1))
            keep = slice(a - r0, b - r0)
            idx, best, seen = self.solve_rows(sources, hyp, r0, r1)
            index[a:b], cost_best[a:b], views[a:b] = idx[keep], best[keep], seen[keep]
        return index, cost_best, views

    def solve_rows(self, sources: Sequence[tuple[PinholeCamera, np.ndarray]], hyp: Hypotheses,
                   r0: int, r1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`solve` on the reference rows [r0, r1) alone (one strip).

        Returns:
            index, cost, views: (r1 - r0, W) float32 each, as in :meth:`solve`.
        """
        w = self.camera.width
        dev = self.device
        cost, count = self.cost_volume(sources, hyp, (r0, r1))
        agg = self.aggregate(cost, (r0, r1))
        idx = wp.empty((r1 - r0, w), dtype=float, device=dev)
        best = wp.empty((r1 - r0, w), dtype=float, device=dev)
        seen = wp.empty((r1 - r0, w), dtype=float, device=dev)
        wp.launch(K.wta_refine, dim=(r1 - r0, w), inputs=[agg, cost, count, idx, best, seen],
                  device=dev)
        return idx.numpy(), best.numpy(), seen.numpy()

    def run(self, sources: Sequence[tuple[PinholeCamera, np.ndarray]], hyp: Hypotheses,
            name: str = "") -> DepthMap:
        """Full sweep: cost, aggregation, winner-take-all, validity masks.

        Args:
            sources: (camera, gray image) per neighbour.
            hyp: Height hypotheses (planes, or offsets around a surface).
            name: Image name stored in the result.

        Returns:
            The depth map; pixels failing ``min_confidence`` or ``min_views_seen`` are
            invalid (depth 0, height NaN) but keep their confidence for inspection. With
            :class:`Surface` hypotheses, a minimum at the first or last offset is invalid
            too (the height lies outside the searched range).
        """
        cfg = self.cfg
        index, best, views = self.solve(sources, hyp)
        conf = (1.0 - best).astype(np.float32)
        step = index.astype(np.float64)
        valid = (index >= 0) & (conf >= cfg.min_confidence) & (views >= cfg.min_views_seen)
        if isinstance(hyp, Surface):
            height = hyp.base + hyp.z0 + hyp.dz * step
            valid &= (index > 0) & (index < hyp.n - 1)
        else:
            height = hyp.z0 + hyp.dz * step
        depth = self.depth_from_height(np.where(valid, height, np.nan))
        valid &= np.isfinite(depth) & (depth > 0)
        return DepthMap(name=name, camera=self.camera,
                        depth=np.where(valid, depth, 0.0),
                        height=np.where(valid, height, np.nan).astype(np.float32),
                        confidence=conf, views=views.astype(np.float32))

    def depth_from_height(self, height: np.ndarray) -> np.ndarray:
        """Camera z (metres) where each pixel's ray meets its height plane (see
        :func:`depth_from_height`).
        """
        return depth_from_height(self.camera, height)


def depth_from_height(camera: PinholeCamera, height: np.ndarray) -> np.ndarray:
    """Camera z (metres) where each pixel's ray meets its height plane.

    Args:
        camera: The view.
        height: (H, W) world heights (NaN allowed) at the camera's resolution.

    Returns:
        (H, W) float64 depth.
    """
    h, w = height.shape
    A = ray_matrix(camera)
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    uv1 = np.stack([u, v, np.ones((h, w))], axis=-1)
    dz = uv1 @ A[2]
    with np.errstate(invalid="ignore", divide="ignore"):
        return (height - camera.center[2]) / dz


def with_heights(dm: DepthMap, height: np.ndarray, planar: np.ndarray | None = None
                 ) -> DepthMap:
    """A copy of ``dm`` with new heights (NaN = invalid) and the matching depths.

    ``planar`` optionally replaces the (H, W) bool plane-fill mask (else ``dm.planar``
    is kept); it is cleared where the new height is invalid.
    """
    depth = depth_from_height(dm.camera, np.asarray(height, np.float64))
    valid = np.isfinite(depth) & (depth > 0)
    if planar is None:
        planar = dm.planar
    return DepthMap(name=dm.name, camera=dm.camera, depth=np.where(valid, depth, 0.0),
                    height=np.where(valid, height, np.nan).astype(np.float32),
                    confidence=dm.confidence, views=dm.views,
                    planar=None if planar is None else planar & valid)


def parallax_per_m(ref: PinholeCamera, sources: Sequence[PinholeCamera], z_lo: float,
                   z_hi: float) -> float:
    """Largest image motion (pixels per metre of height) of the reference's centre pixel
    in any source, measured between heights ``z_lo`` and ``z_hi``.
    """
    centre = np.array([ref.width / 2, ref.height / 2, 1.0])
    parallax = 0.0
    for src in sources:
        p = plane_homographies(ref, src, np.array([z_lo, z_hi])) @ centre
        uv = p[:, :2] / p[:, 2:]
        parallax = max(parallax, float(np.linalg.norm(uv[1] - uv[0])))
    return parallax / max(z_hi - z_lo, 1e-9)


def smooth_base(height: np.ndarray, size: int) -> np.ndarray | None:
    """Holes filled with the nearest valid height, then a ``size`` x ``size`` median.

    Args:
        height: (h, w) heights, NaN where invalid.
        size: Median window (pixels; <= 1: none).

    Returns:
        (h, w) float64 finite heights, or None when no pixel is valid.
    """
    from scipy.ndimage import distance_transform_edt, median_filter

    bad = ~np.isfinite(height)
    if bad.all():
        return None
    h = np.asarray(height, np.float64)
    if bad.any():
        _, (ii, jj) = distance_transform_edt(bad, return_indices=True)
        h = h[ii, jj]
    return median_filter(h, size=size, mode="nearest") if size > 1 else h


def upsample(a: np.ndarray, height: int, width: int) -> np.ndarray:
    """Bilinear resampling of (h, w) to (height, width) on pixel centres (edges clamped)."""
    from scipy.ndimage import map_coordinates

    h, w = a.shape
    y = (np.arange(height) + 0.5) * h / height - 0.5
    x = (np.arange(width) + 0.5) * w / width - 0.5
    yy, xx = np.meshgrid(y, x, indexing="ij")
    return map_coordinates(a, [yy, xx], order=1, mode="nearest")


def refine_depth(coarse: DepthMap, coarse_step_m: float, camera: PinholeCamera,
                 gray: np.ndarray, sources: Sequence[tuple[PinholeCamera, np.ndarray]],
                 cfg: MVSConfig) -> DepthMap:
    """Re-match a coarse depth map at ``camera``'s resolution in fine height steps.

    The coarse heights (holes filled by the nearest valid height, median-smoothed over
    ``cfg.refine_smooth`` pixels) become the base of :class:`Surface` hypotheses spanning
    +-``cfg.refine_range`` coarse plane steps in steps of ``cfg.refine_px_per_step``
    pixels of parallax; the window is ``cfg.refine_radius`` and the aggregation uses
    ``cfg.refine_sgm_paths``, ``refine_sgm_p1``, ``refine_sgm_p2``. Validity as in
    :meth:`PlaneSweep.run`; coarse holes may become valid when the fine match is good.
    With ``cfg.refine_edge_px``, pixels near a jump of the base heights are also matched
    around the lowest and the highest base height nearby (:func:`_edge_candidates`), in
    ``cfg.refine_edge_passes`` passes (later ones around the previous pass's heights).
    With ``cfg.refine_keep_coarse``, pixels valid in the sweep (all four nearest coarse
    pixels) whose fine NCC is below ``cfg.min_confidence`` take the smoothed swept
    height.

    Args:
        coarse: Result of the sweep.
        coarse_step_m: Plane step of the sweep (metres).
        camera: Reference camera at the refinement resolution.
        gray: (H, W) float32 reference intensities at that resolution.
        sources: (camera, gray image) per neighbour, at that resolution.
        cfg: Stage config.

    Returns:
        The refined depth map at ``camera``'s resolution.
    """
    base = smooth_base(coarse.height, cfg.refine_smooth)
    if base is None:
        h, w = camera.height, camera.width
        nan = np.full((h, w), np.nan, np.float32)
        return DepthMap(coarse.name, camera, np.zeros((h, w)), nan,
                        np.full((h, w), -1.0, np.float32), np.zeros((h, w), np.float32))
    coarse_valid = upsample(np.isfinite(coarse.height).astype(np.float64), camera.height,
                            camera.width) > 0.999
    base = upsample(base, camera.height, camera.width)
    lo, hi = float(base.min()), float(base.max())
    ppm = parallax_per_m(camera, [c for c, _ in sources], lo - 1.0, hi + 1.0)
    dz = cfg.refine_px_per_step / max(ppm, 1e-9)
    half = max(1, math.ceil(cfg.refine_range * coarse_step_m / dz))
    half = min(half, cfg.refine_max_steps // 2)
    hyp = Surface(base=base, z0=-half * dz, dz=dz, n=2 * half + 1)
    rcfg = replace(cfg, ncc_radius=cfg.refine_radius, sgm_paths=cfg.refine_sgm_paths,
                   sgm_p1=cfg.refine_sgm_p1, sgm_p2=cfg.refine_sgm_p2,
                   census_weight=cfg.refine_census_weight)
    matcher = PlaneSweep(camera, gray, rcfg)
    fine = matcher.run(sources, hyp, coarse.name)
    if cfg.refine_edge_px > 0:
        fine = _edge_candidates(fine, hyp, matcher, sources, cfg)
        for _ in range(cfg.refine_edge_passes - 1):
            # Later passes look for jumps in what the previous pass matched (3x3 median):
            # ground won back next to a jump is the lower candidate of the pixels behind it.
            again = smooth_base(fine.height, 3)
            if again is None:
                break
            fine = _edge_candidates(fine, replace(hyp, base=again), matcher, sources, cfg)
    if not cfg.refine_keep_coarse:
        return fine
    keep = coarse_valid & ~np.isfinite(fine.height) & (fine.confidence < cfg.min_confidence)
    return with_heights(fine, np.where(keep, base, fine.height))


def _edge_candidates(fine: DepthMap, hyp: Surface, matcher: PlaneSweep,
                     sources: Sequence[tuple[PinholeCamera, np.ndarray]],
                     cfg: MVSConfig) -> DepthMap:
    """Re-match pixels next to a height jump on the surfaces at both sides of it.

    A window-based sweep spreads the height of the better textured side of a jump over
    the other side by up to a window: a roof's or a tree's height over the ground next to
    it, less often the ground's height over a plain roof. Near a jump of more than
    ``cfg.refine_edge_m`` within ``cfg.refine_edge_px`` pixels, the fine match is also run
    around the lowest base height of that neighbourhood, and a pixel takes it where its
    NCC is higher; the highest base height nearby is tried the same way, but only for
    pixels whose fine NCC is below ``cfg.refine_edge_up_ncc`` (a roof that did not match
    its own height), and taken only where it reaches that NCC itself, so that neither a
    well matched ground pixel nor a weak match next to a tower is pulled up to the top of
    the jump.

    Args:
        fine: The fine match around ``hyp.base`` (H, W).
        hyp: Its hypotheses; ``hyp.base`` (H, W) float64 heights (metres).
        matcher: The sweep that made ``fine`` (reference view at the refinement
            resolution, window and SGM of the refinement).
        sources: (camera, gray image) per neighbour, at that resolution.
        cfg: Stage config (``refine_edge_px`` in pixels, ``refine_edge_m`` in metres,
            ``refine_edge_up_ncc``, ``refine_edge_down_margin``).

    Returns:
        ``fine`` with the pixels where a candidate matched better replaced.
    """
    from scipy.ndimage import maximum_filter, minimum_filter

    size = 2 * cfg.refine_edge_px + 1
    for upper, cand in ((False, minimum_filter(hyp.base, size)),
                        (True, maximum_filter(hyp.base, size))):
        jump = np.abs(cand - hyp.base) > cfg.refine_edge_m
        if upper:
            jump &= ~(fine.confidence >= cfg.refine_edge_up_ncc)
        if not jump.any():
            continue
        alt = matcher.run(sources, replace(hyp, base=cand), fine.name)
        margin = 0.0 if upper else cfg.refine_edge_down_margin
        take = jump & np.isfinite(alt.height) & (~np.isfinite(fine.height)
                                                 | (alt.confidence > fine.confidence + margin))
        if upper:
            take &= alt.confidence >= cfg.refine_edge_up_ncc
        fine = DepthMap(fine.name, fine.camera, np.where(take, alt.depth, fine.depth),
                        np.where(take, alt.height, fine.height),
                        np.where(take, alt.confidence, fine.confidence),
                        np.where(take, alt.views, fine.views))
    return fine
