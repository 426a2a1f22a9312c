"""Feature grids of a fused MVS cloud for the learned height refiner.

A cloud is binned onto a north-up grid (row 0 at ``ymax``, column 0 at ``xmin``, as
:func:`o2g_warp.mvs.pictures.rasterize_dsm`). Per cell: the highest, lowest and mean point
height, the point count relative to the scene's median and the colour of the highest point;
and from the per-view depth maps before fusion, each binned on its own, the quartiles and
median of the views' heights and the share of views that hold one (where views disagree,
which fusion hides). Empty cells take the values of their nearest filled cell and are
flagged, so the network sees a continuous field.

Every channel is meant to read the same for a capture of 8 views or of 20, at any altitude
and radiometry: heights enter relative to a smooth local ground surface (a low percentile
over a window wider than a large building) and divided by :data:`HEIGHT_SCALE_M`; the
views enter by quartiles rather than extremes (the lowest of 17 views lies further below a
roof than the lowest of 8); counts and colours are standardised per scene.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

HEIGHT_SCALE_M = 10.0
"""Metres per unit of the normalised heights."""

CHANNELS = ("z_max", "z_min", "z_mean", "filled", "log_count_rel", "red", "green", "blue",
            "view_median", "view_q25", "view_q75", "view_share")
"""Input channels, in order."""

GROUND_BLOCK_M = 4.0
"""Block size (metres) of the ground surface's block minima."""

GROUND_WINDOW_M = 128.0
"""Window (metres) of the ground surface's percentile filter."""

GROUND_PERCENTILE = 20.0
"""Percentile of the block minima taken as local ground."""


@dataclass(frozen=True)
class GridSpec:
    """A north-up raster over an area.

    Attributes:
        x0: West edge (metres).
        y1: North edge (metres).
        cell_m: Cell size (metres).
        rows: Number of rows (north to south).
        cols: Number of columns (west to east).
    """

    x0: float
    y1: float
    cell_m: float
    rows: int
    cols: int

    @staticmethod
    def over(aoi: tuple[float, float, float, float], cell_m: float) -> GridSpec:
        """The grid covering ``aoi = (xmin, ymin, xmax, ymax)`` with cells of ``cell_m``."""
        if cell_m <= 0:
            raise ValueError(f"cell size must be > 0, got {cell_m}")
        x0, y0, x1, y1 = (float(v) for v in aoi)
        if x1 <= x0 or y1 <= y0:
            raise ValueError(f"empty area {aoi}")
        return GridSpec(x0, y1, float(cell_m), max(1, int(np.ceil((y1 - y0) / cell_m))),
                        max(1, int(np.ceil((x1 - x0) / cell_m))))

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) x and y of the cell centres (metres)."""
        x = self.x0 + (np.arange(self.cols) + 0.5) * self.cell_m
        y = self.y1 - (np.arange(self.rows) + 0.5) * self.cell_m
        return np.meshgrid(x, y)

    def cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Row and column of each (N, 2) point, and a mask of those inside the grid.

        Returns:
            flat: (M,) flat cell index of the points inside.
            inside: (N,) bool.
        """
        c = np.floor((xy[:, 0] - self.x0) / self.cell_m).astype(np.int64)
        r = np.floor((self.y1 - xy[:, 1]) / self.cell_m).astype(np.int64)
        inside = (c >= 0) & (c < self.cols) & (r >= 0) & (r < self.rows)
        return r[inside] * self.cols + c[inside], inside


@dataclass
class CloudFeatures:
    """The network input of one scene and what is needed to turn its output into heights.

    Attributes:
        x: (C, rows, cols) float32 input channels (:data:`CHANNELS`).
        base: (rows, cols) float64 filled highest-point heights (metres); the network
            predicts a correction to it.
        ground: (rows, cols) float64 local ground surface (metres).
        filled: (rows, cols) bool, the cells that hold points.
        grid: The raster.
        colours: (rows * cols, 3) uint8 colour of each cell's highest point (of the nearest
            filled cell for an empty one), or None for a cloud without colours.
    """

    x: np.ndarray
    base: np.ndarray
    ground: np.ndarray
    filled: np.ndarray
    grid: GridSpec
    colours: np.ndarray | None = None

    def to_heights(self, out: np.ndarray) -> np.ndarray:
        """Network output (rows, cols) in normalised units -> heights (metres)."""
        return self.ground + HEIGHT_SCALE_M * np.asarray(out, np.float64)


def _nearest_fill(values: np.ndarray, filled: np.ndarray) -> np.ndarray:
    """Give every empty cell the value of its nearest filled cell (any trailing axes)."""
    if filled.all():
        return values
    _, (ri, ci) = ndimage.distance_transform_edt(~filled, return_indices=True)
    return values[ri, ci]


def ground_surface(z: np.ndarray, cell_m: float) -> np.ndarray:
    """A smooth local ground height under a filled height field.

    Block minima over :data:`GROUND_BLOCK_M`, their :data:`GROUND_PERCENTILE` percentile
    over :data:`GROUND_WINDOW_M`, smoothed and brought back to the cell grid.

    Args:
        z: (rows, cols) heights with no NaN (metres).
        cell_m: Cell size (metres).

    Returns:
        (rows, cols) float64 heights (metres).
    """
    rows, cols = z.shape
    b = max(1, round(GROUND_BLOCK_M / cell_m))
    pr, pc = -(-rows // b) * b, -(-cols // b) * b
    zp = np.pad(z, ((0, pr - rows), (0, pc - cols)), mode="edge")
    blocks = zp.reshape(pr // b, b, pc // b, b).min(axis=(1, 3))
    win = max(1, round(GROUND_WINDOW_M / (b * cell_m))) | 1
    low = ndimage.percentile_filter(blocks, GROUND_PERCENTILE, size=win, mode="nearest")
    low = ndimage.gaussian_filter(low, sigma=win / 4.0, mode="nearest")
    up = np.repeat(np.repeat(low, b, axis=0), b, axis=1)[:rows, :cols]
    return ndimage.gaussian_filter(up, sigma=b / 2.0, mode="nearest")


def relative_log_count(count: np.ndarray, filled: np.ndarray) -> np.ndarray:
    """Point counts as ``log(count / median count of the filled cells) / 3``, -1 where empty.

    Args:
        count: (rows, cols) points per cell.
        filled: (rows, cols) bool, ``count > 0``.

    Returns:
        (rows, cols) float64.
    """
    med = float(np.median(count[filled])) if filled.any() else 1.0
    rel = np.log(np.maximum(count, 1.0) / max(med, 1.0)) / 3.0
    return np.where(filled, rel, -1.0)


def view_heights(views: Iterable[np.ndarray], grid: GridSpec) -> np.ndarray:
    """Highest point per cell of each view's points.

    Args:
        views: Per view, (N_i, 3) world points (metres; NaN rows are ignored), consumed one
            at a time (a generator keeps one view's points in memory).
        grid: The raster.

    Returns:
        (V, rows, cols) float32 heights, NaN where a view has no point.
    """
    out = []
    for pts in views:
        pts = np.asarray(pts, np.float64).reshape(-1, 3)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        flat, inside = grid.cells(pts[:, :2])
        top = np.full(grid.rows * grid.cols, -np.inf)
        np.maximum.at(top, flat, pts[inside, 2])
        top[~np.isfinite(top)] = np.nan
        out.append(top.astype(np.float32).reshape(grid.rows, grid.cols))
    return np.stack(out) if out else np.zeros((0, grid.rows, grid.cols), np.float32)


def cloud_features(xyz: np.ndarray, rgb: np.ndarray | None, grid: GridSpec,
                   views: Iterable[np.ndarray] | None = None) -> CloudFeatures:
    """Bin a cloud onto ``grid`` and build the network input.

    Args:
        xyz: (N, 3) points (metres).
        rgb: (N, 3) uint8 colours, or None (the colour channels are then zero).
        grid: The raster.
        views: Per-view points of the depth maps before fusion ((N_i, 3) each); None
            leaves the view channels at the fused heights with a share of zero.

    Returns:
        The features.

    Raises:
        ValueError: No point falls on the grid.
    """
    xyz = np.asarray(xyz, np.float64)
    flat, inside = grid.cells(xyz[:, :2])
    if flat.size == 0:
        raise ValueError("no point of the cloud falls on the grid")
    z = xyz[inside, 2]
    n = grid.rows * grid.cols
    zmax = np.full(n, -np.inf)
    zmin = np.full(n, np.inf)
    np.maximum.at(zmax, flat, z)
    np.minimum.at(zmin, flat, z)
    count = np.bincount(flat, minlength=n).astype(np.float64)
    zsum = np.bincount(flat, weights=z, minlength=n)
    filled = count > 0
    zmean = np.where(filled, zsum / np.maximum(count, 1), 0.0)
    colour = np.zeros((n, 3))
    if rgb is not None:
        c = np.asarray(rgb, np.float64)[inside] / 255.0
        order = np.argsort(z, kind="stable")
        colour[flat[order]] = c[order]
    shape = (grid.rows, grid.cols)
    filled2 = filled.reshape(shape)
    stack = np.stack([np.where(filled, zmax, 0.0), np.where(filled, zmin, 0.0), zmean,
                      *colour.T], axis=-1).reshape(*shape, 6)
    stack = _nearest_fill(stack, filled2)
    colours = None
    if rgb is not None:
        colours = np.round(np.clip(stack[..., 3:], 0, 1) * 255).astype(np.uint8).reshape(-1, 3)
        ok = stack[..., 3:][filled2]
        stack[..., 3:] = (stack[..., 3:] - ok.mean(axis=0)) / np.maximum(ok.std(axis=0), 1e-3)
    base = stack[..., 0]
    ground = ground_surface(base, grid.cell_m)
    s = 1.0 / HEIGHT_SCALE_M
    vh = view_heights(views, grid) if views is not None else None
    if vh is not None and len(vh):
        seen = np.isfinite(vh)
        nseen = seen.sum(axis=0)
        any_seen = nseen > 0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN cells: filled below
            # Quantiles of the empirical distribution: the same for every view seen twice.
            q = np.nanpercentile(vh, [50.0, 25.0, 75.0], axis=0,
                                 method="averaged_inverted_cdf")
            vstats = np.moveaxis(q, 0, -1).astype(np.float64)
        vstats = _nearest_fill(np.where(any_seen[..., None], vstats, 0.0), any_seen) \
            if any_seen.any() else np.repeat(base[..., None], 3, axis=-1)
        share = nseen / len(vh)
    else:
        vstats = np.repeat(base[..., None], 3, axis=-1)
        share = np.zeros(shape)
    x = np.stack([(stack[..., 0] - ground) * s, (stack[..., 1] - ground) * s,
                  (stack[..., 2] - ground) * s, filled2.astype(np.float64),
                  relative_log_count(count.reshape(shape), filled2),
                  stack[..., 3], stack[..., 4], stack[..., 5],
                  (vstats[..., 0] - ground) * s, (vstats[..., 1] - ground) * s,
                  (vstats[..., 2] - ground) * s, share]).astype(np.float32)
    return CloudFeatures(x, base, ground, filled2, grid, colours)
