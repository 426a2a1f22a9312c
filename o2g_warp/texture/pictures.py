"""Pictures of the texture stage: atlas before/after refinement, loss curves, test views."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from o2g_warp.atomic import atomic_path


def _thumb(img: np.ndarray, side: int) -> np.ndarray:
    step = max(1, int(np.ceil(max(img.shape[:2]) / side)))
    return img[::step, ::step]


def atlas_pair(path: Path, base: np.ndarray, refined: np.ndarray, side: int = 1024) -> None:
    """Base and refined texture side by side (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(12, 6.3))
    for a, img, title in ((ax[0], base, "base (satellite views)"),
                          (ax[1], refined, "refined (restorer targets)")):
        a.imshow(np.clip(_thumb(img, side), 0, 1))
        a.set_title(title)
        a.axis("off")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


def loss_curves(path: Path, curves: dict[str, Sequence[float]]) -> None:
    """Loss per step of each optimisation phase (PNG, log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    start = 0
    for name, ys in curves.items():
        if len(ys):
            ax.plot(np.arange(start, start + len(ys)), ys, label=name)
            start += len(ys)
    ax.set_xlabel("step")
    ax.set_ylabel("loss (MSE + SSIM term)")
    ax.set_yscale("log")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


def test_view_grid(path: Path, rows: Sequence[tuple[str, np.ndarray | None, np.ndarray,
                                                    np.ndarray]], max_rows: int = 4) -> None:
    """Per test view: ground truth (if any) | base | refined (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(rows)[:max_rows]
    if not rows:
        return
    fig, ax = plt.subplots(len(rows), 3, figsize=(12, 2.6 * len(rows)), squeeze=False)
    for r, (name, gt, base, refined) in enumerate(rows):
        for c, (img, title) in enumerate(((gt, "ground truth"), (base, "base"),
                                          (refined, "refined"))):
            a = ax[r, c]
            if img is not None:
                a.imshow(np.clip(img, 0, 1))
            a.set_title(f"{name}: {title}", fontsize=8)
            a.axis("off")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)
