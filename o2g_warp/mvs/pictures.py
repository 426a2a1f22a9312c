"""DSM rasters of point clouds and their pictures (height map beside a colour ortho)."""

from __future__ import annotations

import os

import numpy as np

from o2g_warp.atomic import atomic_path


def rasterize_dsm(xyz: np.ndarray, aoi: tuple[float, float, float, float], cell_m: float,
                  rgb: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Highest point per grid cell.

    Row 0 is the northern edge (y = ymax), column 0 the western edge (x = xmin).

    Args:
        xyz: (N, 3) points (metres).
        aoi: (xmin, ymin, xmax, ymax) grid extent (metres).
        cell_m: Cell size (metres).
        rgb: Optional (N, 3) uint8 colours; the colour of the highest point is kept.

    Returns:
        dsm: (rows, cols) float64 heights, NaN in empty cells.
        ortho: (rows, cols, 3) uint8 colours (0 in empty cells), or None.
    """
    x0, y0, x1, y1 = aoi
    cols = max(1, int(np.ceil((x1 - x0) / cell_m)))
    rows = max(1, int(np.ceil((y1 - y0) / cell_m)))
    c = np.floor((xyz[:, 0] - x0) / cell_m).astype(np.int64)
    r = np.floor((y1 - xyz[:, 1]) / cell_m).astype(np.int64)
    ok = (c >= 0) & (c < cols) & (r >= 0) & (r < rows)
    flat = r[ok] * cols + c[ok]
    z = xyz[ok, 2]
    dsm = np.full(rows * cols, -np.inf)
    np.maximum.at(dsm, flat, z)
    ortho = None
    if rgb is not None:
        order = np.argsort(z, kind="stable")
        ortho_flat = np.zeros((rows * cols, 3), np.uint8)
        ortho_flat[flat[order]] = np.asarray(rgb)[ok][order]
        ortho = ortho_flat.reshape(rows, cols, 3)
    dsm[~np.isfinite(dsm)] = np.nan
    return dsm.reshape(rows, cols), ortho


def save_dsm_png(path: str | os.PathLike[str], dsm: np.ndarray,
                 aoi: tuple[float, float, float, float], ortho: np.ndarray | None = None,
                 title: str = "DSM of the fused cloud") -> None:
    """Write a picture of a DSM (and its colour ortho) atomically.

    Args:
        path: PNG target.
        dsm: (rows, cols) heights (NaN = empty).
        aoi: Extent for the axes (metres).
        ortho: Optional (rows, cols, 3) uint8 colour image.
        title: Figure title.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    extent = (aoi[0], aoi[2], aoi[1], aoi[3])
    n = 2 if ortho is not None else 1
    fig, axes = plt.subplots(1, n, figsize=(6.5 * n, 6), squeeze=False)
    finite = dsm[np.isfinite(dsm)]
    vmin, vmax = (np.percentile(finite, [1, 99]) if finite.size else (0.0, 1.0))
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.85")
    im = axes[0, 0].imshow(np.ma.masked_invalid(dsm), cmap=cmap, vmin=vmin, vmax=vmax,
                           extent=extent, interpolation="nearest")
    fill = float(np.isfinite(dsm).mean()) if dsm.size else 0.0
    axes[0, 0].set_title(f"height (m), {100 * fill:.0f}% of cells filled")
    axes[0, 0].set_xlabel("east (m)")
    axes[0, 0].set_ylabel("north (m)")
    fig.colorbar(im, ax=axes[0, 0], fraction=0.046, pad=0.04)
    if ortho is not None:
        axes[0, 1].imshow(ortho, extent=extent, interpolation="nearest")
        axes[0, 1].set_title("colour of the highest point")
        axes[0, 1].set_xlabel("east (m)")
    fig.suptitle(title)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
