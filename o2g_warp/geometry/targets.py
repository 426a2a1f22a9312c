"""Height supervision from the MVS point cloud (supplement eqs. A1-A2).

Points are normalised to a tile box [-1, 1]^3, binned onto the R x R grid with
``u = floor((x + 1) / 2 * R)``, ``v = floor((y + 1) / 2 * R)`` and each cell keeps its highest
point. Cells without points are invalid (mask 0) and do not enter L_H.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from o2g_warp.errors import InputError


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in world ENU metres, mapped to [-1, 1]^3 per axis.

    Attributes:
        lo: (3,) lower corner (x, y, z).
        hi: (3,) upper corner.
    """

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def __post_init__(self) -> None:
        if not all(h > lo for lo, h in zip(self.lo, self.hi, strict=True)):
            raise ValueError(f"empty box {self.lo} .. {self.hi}")

    @property
    def center(self) -> np.ndarray:
        """(3,) centre."""
        return 0.5 * (np.asarray(self.lo) + np.asarray(self.hi))

    @property
    def half(self) -> np.ndarray:
        """(3,) half extents (metres per normalised unit)."""
        return 0.5 * (np.asarray(self.hi) - np.asarray(self.lo))

    def normalise(self, xyz: np.ndarray) -> np.ndarray:
        """World (N, 3) metres -> normalised (N, 3)."""
        return (np.asarray(xyz, np.float64) - self.center) / self.half

    def denormalise(self, xyz: np.ndarray) -> np.ndarray:
        """Normalised (N, 3) -> world (N, 3) metres."""
        return np.asarray(xyz, np.float64) * self.half + self.center

    def to_list(self) -> list[float]:
        """``[xmin, ymin, zmin, xmax, ymax, zmax]``."""
        return [*map(float, self.lo), *map(float, self.hi)]

    @staticmethod
    def from_list(v: list[float] | np.ndarray) -> Box:
        """Inverse of :meth:`to_list`."""
        v = [float(x) for x in v]
        return Box((v[0], v[1], v[2]), (v[3], v[4], v[5]))


def check_points(xyz: np.ndarray, source: str | os.PathLike[str] | None = None) -> np.ndarray:
    """Validate a world point array.

    Args:
        xyz: (N, 3) points.
        source: File the points came from (for messages).

    Returns:
        The points as float64.

    Raises:
        InputError: Wrong shape, empty, or NaN/Inf coordinates.
    """
    a = np.asarray(xyz, np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(source, f"points have shape {a.shape}, expected (N, 3)")
    if a.shape[0] == 0:
        raise InputError(source, "point cloud is empty: no height supervision possible")
    bad = ~np.isfinite(a).all(1)
    if bad.any():
        raise InputError(source, f"{int(bad.sum())} of {len(a)} points have NaN or Inf "
                                 "coordinates (heights)")
    return a


def height_target(points: np.ndarray, res: int,
                  source: str | os.PathLike[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. A1-A2: the maximum normalised height per cell of an R x R grid.

    Args:
        points: (N, 3) normalised points; those outside [-1, 1]^2 in xy are dropped, z is
            clipped to [-1, 1].
        res: Grid size R.
        source: File the points came from (for messages).

    Returns:
        ``(target (R, R) float32, valid (R, R) uint8)``; invalid cells hold -1.

    Raises:
        InputError: Empty cloud, NaN coordinates, or no point inside the tile.
    """
    p = check_points(points, source)
    u = np.floor((p[:, 0] + 1.0) * 0.5 * res).astype(np.int64)
    v = np.floor((p[:, 1] + 1.0) * 0.5 * res).astype(np.int64)
    # x = 1 exactly belongs to the last cell.
    u[p[:, 0] == 1.0] = res - 1
    v[p[:, 1] == 1.0] = res - 1
    inside = (u >= 0) & (u < res) & (v >= 0) & (v < res)
    if not inside.any():
        lo, hi = p[:, :2].min(0), p[:, :2].max(0)
        raise InputError(source, f"no point lies inside the tile bounds: normalised xy spans "
                                 f"{lo.round(3).tolist()} .. {hi.round(3).tolist()}, "
                                 "expected within [-1, 1]")
    flat = u[inside] * res + v[inside]
    z = np.clip(p[inside, 2], -1.0, 1.0)
    target = np.full(res * res, -np.inf)
    np.maximum.at(target, flat, z)
    valid = np.isfinite(target)
    target[~valid] = -1.0
    return (target.reshape(res, res).astype(np.float32),
            valid.reshape(res, res).astype(np.uint8))


def fill_nearest(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill invalid cells of a 2D grid with the value of the nearest valid cell.

    Args:
        values: (A, B) grid.
        valid: (A, B) bool or 0/1 mask with at least one valid cell.

    Returns:
        (A, B) filled copy.
    """
    from scipy import ndimage

    mask = np.asarray(valid).astype(bool)
    if mask.all():
        return values.copy()
    if not mask.any():
        raise ValueError("fill_nearest needs at least one valid cell")
    _, (ii, jj) = ndimage.distance_transform_edt(~mask, return_indices=True)
    return values[ii, jj]


def fill_lower(values: np.ndarray, valid: np.ndarray, radius: float) -> np.ndarray:
    """Fill invalid cells with the lowest valid value within ``radius`` cells, else the nearest.

    Where the cloud has a hole beside a height jump (the ground a wall hides from some
    views, a shadow), the images have not decided between the roof and the ground; the
    lower neighbour (the ground) keeps the wall where the roof's points end instead of
    pushing the roof out over the hole. Holes farther than ``radius`` from any valid cell
    (inside a large roof, say) take the nearest valid value as :func:`fill_nearest` does.

    Args:
        values: (A, B) grid.
        valid: (A, B) bool or 0/1 mask with at least one valid cell.
        radius: Search radius (cells, > 0).

    Returns:
        (A, B) filled copy.
    """
    from scipy import ndimage

    mask = np.asarray(valid).astype(bool)
    out = fill_nearest(values, mask)
    if mask.all():
        return out
    r = int(np.floor(radius))
    if r < 1:
        return out
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    disk = xx**2 + yy**2 <= radius * radius
    low = ndimage.grey_erosion(np.where(mask, values, np.inf), footprint=disk, mode="nearest")
    near = ~mask & np.isfinite(low)
    out[near] = low[near]
    return out


def pool_max(values: np.ndarray, valid: np.ndarray, out_res: int) -> tuple[np.ndarray,
                                                                            np.ndarray]:
    """Max-pool an R x R target onto an out_res x out_res grid (R a multiple of out_res or not).

    Args:
        values: (R, R) heights.
        valid: (R, R) mask.
        out_res: Output size G.

    Returns:
        ``(pooled (G, G) float32, valid (G, G) bool)``.
    """
    r = values.shape[0]
    idx = np.minimum((np.arange(r) * out_res) // r, out_res - 1)
    out = np.full((out_res, out_res), -np.inf)
    m = np.asarray(valid).astype(bool)
    uu, vv = np.nonzero(m)
    np.maximum.at(out, (idx[uu], idx[vv]), values[uu, vv])
    ok = np.isfinite(out)
    out[~ok] = -1.0
    return out.astype(np.float32), ok
