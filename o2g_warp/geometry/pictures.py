"""Pictures of the geometry stage: shaded mesh DSM, height error map, loss curves (PNG)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import numpy as np

from o2g_warp.atomic import atomic_path


def hillshade(dsm: np.ndarray, gsd: float, azimuth_deg: float = 315.0,
              altitude_deg: float = 45.0) -> np.ndarray:
    """Lambertian shading of a north-up DSM.

    Args:
        dsm: (H, W) heights (metres), NaN = empty.
        gsd: Cell size (metres).
        azimuth_deg: Light azimuth, clockwise from north.
        altitude_deg: Light elevation.

    Returns:
        (H, W) float32 in [0, 1].
    """
    z = np.nan_to_num(dsm, nan=float(np.nanmin(dsm)) if np.isfinite(dsm).any() else 0.0)
    gy, gx = np.gradient(z, gsd)  # rows run south, so -gy is the northward slope
    nx, ny = -gx, gy
    n = np.stack([nx, ny, np.ones_like(z)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    az, alt = np.radians(azimuth_deg), np.radians(altitude_deg)
    light = np.array([np.sin(az) * np.cos(alt), np.cos(az) * np.cos(alt), np.sin(alt)])
    return np.clip(n @ light, 0.0, 1.0).astype(np.float32)


def save_mesh_render(path: str | os.PathLike[str], dsm: np.ndarray, gsd: float,
                     title: str = "geometry: shaded mesh (top view)") -> None:
    """Shaded top view of the mesh DSM, tinted by height."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shade = hillshade(dsm, gsd)
    fig, ax = plt.subplots(figsize=(7, 6), dpi=110)
    ax.imshow(shade, cmap="gray", vmin=0, vmax=1)
    im = ax.imshow(dsm, cmap="terrain", alpha=0.45)
    fig.colorbar(im, ax=ax, label="height (m)", shrink=0.8)
    ax.set_title(title)
    ax.set_axis_off()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, bbox_inches="tight")
    plt.close(fig)


def save_error_map(path: str | os.PathLike[str], error: np.ndarray,
                   title: str = "|mesh height - point-cloud height| (m)") -> None:
    """Absolute height error per cell (NaN = no points there)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 6), dpi=110)
    finite = error[np.isfinite(error)]
    vmax = float(np.percentile(finite, 99)) if finite.size else 1.0
    cmap = plt.get_cmap("magma").with_extremes(bad="lightgray")
    im = ax.imshow(error, cmap=cmap, vmin=0.0, vmax=max(vmax, 1e-6))
    fig.colorbar(im, ax=ax, label="metres", shrink=0.8)
    med = float(np.median(finite)) if finite.size else float("nan")
    ax.set_title(f"{title}\nmedian {med:.2f} m over {finite.size} cells (gray: no points)")
    ax.set_axis_off()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, bbox_inches="tight")
    plt.close(fig)


def save_loss_curves(path: str | os.PathLike[str],
                     histories: Sequence[tuple[str, Mapping[str, np.ndarray]]]) -> None:
    """Loss terms against step, one panel per term, one line per tile."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    terms = ("total", "height", "lap", "nrm", "reg")
    fig, axes = plt.subplots(1, len(terms), figsize=(3.2 * len(terms), 3), dpi=100)
    for ax, t in zip(axes, terms, strict=True):
        for name, h in histories:
            if len(h.get("step", [])) and t in h:
                ax.plot(h["step"], h[t], label=name)
        ax.set_title(t)
        ax.set_xlabel("step")
        ax.set_yscale("symlog", linthresh=1e-4)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
