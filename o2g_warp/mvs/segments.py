"""Plane fitting of weakly textured image segments of a depth map.

Plain roofs and roads carry almost no texture, so their matched heights scatter by metres
although the surface is a plane. The reference image is cut into segments at intensity
edges (connected regions of low gradient); in each segment a plane
``height = a u + b v + c`` (pixel coordinates) is fitted robustly (iteratively reweighted
least squares, Tukey weights) to the valid matched heights. When most samples agree with
the plane, the segment's agreeing pixels and its holes take the plane's height; pixels
that disagree keep their own height (a chimney, a car). Only the images and the matched
heights are used.

A segment that is textureless throughout (water, a lawn, a plain roof) has few matched
heights inside; with ``border_px`` > 0 the matched heights of the edge pixels within
``border_px`` of the segment (its outline, where the texture is) join its samples, so the
plane can be spanned from the border. Border pixels keep their own heights.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage


@dataclass
class SegmentFit:
    """Outcome of :func:`fit_segment_planes`.

    Attributes:
        height: (H, W) float32 heights after the fit (NaN where still invalid).
        labels: (H, W) int32 segment label per pixel (0 = edge pixel, no segment).
        planar: (H, W) bool, pixels whose height now comes from a segment plane.
        segments: Segments considered (large enough).
        fitted: Segments whose plane was accepted.
    """

    height: np.ndarray
    labels: np.ndarray
    planar: np.ndarray
    segments: int
    fitted: int


def segment_image(gray: np.ndarray, edge: float, min_size: int) -> np.ndarray:
    """Connected regions of low intensity gradient.

    Args:
        gray: (H, W) float intensities in [0, 1].
        edge: Gradient magnitude (intensity per pixel, after a sigma-1 Gaussian) at and
            above which a pixel is an edge.
        min_size: Regions with fewer pixels get label 0.

    Returns:
        (H, W) int32 labels 1..n (0: edge or small region).
    """
    g = ndimage.gaussian_filter(np.asarray(gray, np.float64), 1.0, mode="nearest")
    mag = np.hypot(ndimage.sobel(g, 0, mode="nearest"), ndimage.sobel(g, 1, mode="nearest")) / 8.0
    labels, n = ndimage.label(mag < edge)
    if n == 0:
        return labels.astype(np.int32)
    size = np.bincount(labels.ravel(), minlength=n + 1)
    keep = size >= min_size
    keep[0] = False
    remap = np.zeros(n + 1, np.int32)
    remap[keep] = np.arange(1, int(keep.sum()) + 1, dtype=np.int32)
    return remap[labels]


def _weighted_planes(lab: np.ndarray, u: np.ndarray, v: np.ndarray, z: np.ndarray,
                     w: np.ndarray, n: int) -> np.ndarray:
    """(n + 1, 3) plane coefficients (a, b, c) per label by weighted least squares."""
    def s(x: np.ndarray) -> np.ndarray:
        return np.bincount(lab, weights=w * x, minlength=n + 1)

    one = np.ones_like(u)
    m = np.empty((n + 1, 3, 3))
    rhs = np.empty((n + 1, 3))
    cols = (u, v, one)
    for r in range(3):
        rhs[:, r] = s(cols[r] * z)
        for c in range(r, 3):
            m[:, r, c] = m[:, c, r] = s(cols[r] * cols[c])
    m += np.eye(3)[None] * 1e-6
    return np.linalg.solve(m, rhs[..., None])[..., 0]


def fit_segment_planes(height: np.ndarray, gray: np.ndarray, *, edge: float = 0.01,
                       min_size: int = 40, min_valid: float = 0.2, tol_m: float = 1.0,
                       min_inliers: float = 0.5, iterations: int = 6,
                       border_px: int = 0) -> SegmentFit:
    """Replace the heights of weakly textured segments by robust planes.

    Args:
        height: (H, W) matched heights (metres), NaN where invalid.
        gray: (H, W) reference intensities in [0, 1] at the same resolution.
        edge: Edge threshold of :func:`segment_image`.
        min_size: Smallest segment (pixels).
        min_valid: Smallest fraction of a segment's pixels with a valid height.
        tol_m: Inlier distance to the plane (metres); also the Tukey scale floor.
        min_inliers: Smallest inlier fraction of the valid samples to accept the plane.
        iterations: Reweighting iterations.
        border_px: Edge pixels (label 0) within this many pixels of a segment add their
            matched heights to its samples (0 = interior samples only). ``min_valid``
            then counts samples against the segment plus its border. An edge pixel near
            several segments joins the one with the highest label only.

    Returns:
        The fit; ``height`` is the input where no plane was accepted.
    """
    hgt = np.asarray(height, np.float64)
    if hgt.shape != gray.shape:
        raise ValueError(f"height {hgt.shape} and image {gray.shape} differ in size")
    labels = segment_image(gray, edge, min_size)
    n = int(labels.max())
    out = hgt.astype(np.float32)
    if n == 0:
        return SegmentFit(out, labels, np.zeros(hgt.shape, bool), 0, 0)
    grid = np.indices(hgt.shape)
    rows, cols = grid[0], grid[1]
    sample_lab = labels
    if border_px > 0:
        grown = ndimage.grey_dilation(labels, size=2 * border_px + 1, mode="nearest")
        sample_lab = np.where(labels > 0, labels, grown)
    sel = (sample_lab > 0) & np.isfinite(hgt)
    lab = sample_lab[sel]
    u = cols[sel].astype(np.float64)
    v = rows[sel].astype(np.float64)
    z = hgt[sel]
    size = np.bincount(sample_lab.ravel(), minlength=n + 1)
    nvalid = np.bincount(lab, minlength=n + 1)
    # Centre the pixel coordinates per segment: better conditioned normal equations.
    cu = np.bincount(lab, weights=u, minlength=n + 1) / np.maximum(nvalid, 1)
    cv = np.bincount(lab, weights=v, minlength=n + 1) / np.maximum(nvalid, 1)
    du, dv = u - cu[lab], v - cv[lab]
    # Start from the segment median (flat), then reweight around the current plane.
    order = np.lexsort((z, lab))
    first = np.searchsorted(lab[order], np.arange(n + 1))
    mid = np.minimum(first + nvalid // 2, len(z) - 1)
    coef = np.zeros((n + 1, 3))
    coef[:, 2] = z[order][mid]
    for _ in range(iterations):
        r = z - (coef[lab, 0] * du + coef[lab, 1] * dv + coef[lab, 2])
        mad = np.bincount(lab, weights=np.abs(r), minlength=n + 1) / np.maximum(nvalid, 1)
        c = np.maximum(3.0 * mad, tol_m)[lab]
        w = np.where(np.abs(r) < c, (1.0 - (r / c) ** 2) ** 2, 0.0)
        coef = _weighted_planes(lab, du, dv, z, w, n)
    r = z - (coef[lab, 0] * du + coef[lab, 1] * dv + coef[lab, 2])
    inl = np.abs(r) <= tol_m
    ninl = np.bincount(lab, weights=inl.astype(np.float64), minlength=n + 1)
    ok = ((nvalid >= min_valid * size) & (nvalid >= 10)
          & (ninl >= min_inliers * np.maximum(nvalid, 1)))
    ok[0] = False
    seg = labels > 0
    plane = np.full(hgt.shape, np.nan)
    ls = labels[seg]
    plane[seg] = (coef[ls, 0] * (cols[seg] - cu[ls]) + coef[ls, 1] * (rows[seg] - cv[ls])
                  + coef[ls, 2])
    take = seg & ok[labels] & (~np.isfinite(hgt) | (np.abs(hgt - plane) <= tol_m))
    out[take] = plane[take].astype(np.float32)
    return SegmentFit(out, labels, take, n, int(ok.sum()))
