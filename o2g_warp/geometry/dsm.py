"""DSM of the merged mesh: top-surface height on a north-up grid, GeoTIFF or ``.npz``.

The mesh is rasterized top-down with the height-map kernels (:mod:`o2g_warp.geometry.raster`)
at the requested GSD. With a CRS in ``geo.json`` the vertices are first transformed to it
(easting, northing, ellipsoidal height) and the raster is a GeoTIFF in that CRS; synthetic
scenes (no CRS) get an ``.npz`` in ENU metres with the keys of the ground-truth DSM
(``dsm`` (H, W) float32, row 0 north; ``origin`` (x_west, y_north); ``gsd``; ``valid``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from o2g_warp.atomic import atomic_path, save_npz
from o2g_warp.geometry.raster import rasterize_numpy


@dataclass
class DSM:
    """A north-up raster.

    Attributes:
        dsm: (H, W) float32 heights (metres), NaN where no surface; row 0 is north.
        origin: (x_west, y_north) of the raster's outer corner (metres).
        gsd: Cell size (metres).
    """

    dsm: np.ndarray
    origin: tuple[float, float]
    gsd: float


def rasterize_dsm(vertices: np.ndarray, faces: np.ndarray, gsd: float,
                  bounds: tuple[float, float, float, float] | None = None) -> DSM:
    """Top-surface heights of a mesh on a north-up grid.

    Args:
        vertices: (V, 3) metres (x east, y north, z up).
        faces: (F, 3) int.
        gsd: Cell size (metres).
        bounds: (xmin, ymin, xmax, ymax); default the mesh's xy bounds.

    Returns:
        The :class:`DSM`.
    """
    v = np.asarray(vertices, np.float64)
    x0, y0, x1, y1 = bounds if bounds is not None else (*v[:, :2].min(0), *v[:, :2].max(0))
    nx = max(int(np.ceil((x1 - x0) / gsd - 1e-9)), 1)
    ny = max(int(np.ceil((y1 - y0) / gsd - 1e-9)), 1)
    r = max(nx, ny)
    side = r * gsd
    # Square [-1, 1]^2 frame anchored at (x0, y0) with R cells of size gsd; z stays metres
    # relative to its mean (float32 precision) and is restored below.
    zc = float(v[:, 2].mean()) if len(v) else 0.0
    vn = np.stack([2 * (v[:, 0] - x0) / side - 1, 2 * (v[:, 1] - y0) / side - 1,
                   v[:, 2] - zc], 1)
    h, cov = rasterize_numpy(vn, faces, r, empty_height=0.0)
    grid = np.where(cov, h.astype(np.float64) + zc, np.nan)[:nx, :ny]
    return DSM(grid[:, ::-1].T.astype(np.float32), (float(x0), float(y0 + ny * gsd)), float(gsd))


def write_npz(path: str | os.PathLike[str], dsm: DSM) -> None:
    """Write the ENU ``.npz`` (keys dsm, origin, gsd, valid)."""
    save_npz(path, dsm=dsm.dsm, origin=np.asarray(dsm.origin, np.float64),
             gsd=np.asarray(dsm.gsd, np.float64), valid=np.isfinite(dsm.dsm))


def write_geotiff(path: str | os.PathLike[str], dsm: DSM, epsg: int) -> None:
    """Write a float32 GeoTIFF (NaN nodata) in ``EPSG:epsg``."""
    import rasterio
    from rasterio.transform import from_origin

    h, w = dsm.dsm.shape
    with atomic_path(path) as tmp, rasterio.open(
            tmp, "w", driver="GTiff", height=h, width=w, count=1, dtype="float32",
            crs=f"EPSG:{int(epsg)}", transform=from_origin(dsm.origin[0], dsm.origin[1],
                                                             dsm.gsd, dsm.gsd),
            nodata=float("nan"), compress="deflate") as dst:
        dst.write(dsm.dsm.astype(np.float32), 1)
