"""Small hand-made image pairs for the restorer tests (no renderer needed).

Targets are facade-like pictures: a sky band, blocks with window grids and a street; sources
are the same pictures with the windows washed out (a stand-in for a reduced level of detail).
"""

from __future__ import annotations

import numpy as np
import torch

from o2g_warp.restorer.data import PairSet
from o2g_warp.restorer.model import RestorerNet, build_model

# Two busy-waiting intra-op threads on a machine shared with other jobs are a hundred times
# slower than one thread for the small tensors of these tests.
torch.set_num_threads(1)


def facade_pair(seed: int, h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One (target, source, facade) triple: (H, W, 3) uint8, (H, W, 3) uint8, (H, W) uint8."""
    rng = np.random.default_rng(seed)
    tgt = np.empty((h, w, 3), np.float64)
    tgt[:] = rng.uniform(0.5, 0.9, 3)
    src = tgt.copy()
    fac = np.zeros((h, w), np.uint8)
    sky = h // 5
    x = 0
    while x < w:
        bw = int(rng.integers(w // 6, w // 3))
        top = int(rng.integers(sky, h // 2))
        wall = rng.uniform(0.2, 0.8, 3)
        win = np.clip(wall * rng.uniform(0.3, 0.6), 0, 1)
        block = (slice(top, h - h // 8), slice(x, min(w, x + bw)))
        tgt[block] = wall
        src[block] = 0.7 * wall + 0.3 * win
        fac[block] = 1
        yy, xx = np.mgrid[top:h - h // 8, x:min(w, x + bw)]
        windows = ((yy - top) % 6 < 3) & ((xx - x) % 5 < 2)
        tgt[yy[windows], xx[windows]] = win
        x += bw + int(rng.integers(1, 4))
    tgt[h - h // 8:] = 0.35
    src[h - h // 8:] = 0.35
    u8 = lambda a: (np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8)  # noqa: E731
    return u8(tgt), u8(src), fac


def facade_pairs(seeds: list[int], h: int, w: int, city: int = 10_000) -> PairSet:
    """A :class:`PairSet` of :func:`facade_pair` images."""
    t, s, f = zip(*(facade_pair(k, h, w) for k in seeds), strict=True)
    return PairSet(np.stack(t), np.stack(s), np.stack(f), np.full(len(seeds), city, np.int64))


def random_model(seed: int = 0, width: int = 8, enc: tuple[int, ...] = (1, 1),
                 mid: int = 1) -> RestorerNet:
    """An untrained net whose residual branches are switched on (scales drawn at random)."""
    from o2g_warp.restorer.model import NetSpec

    model = build_model(NetSpec(width=width, enc_blocks=enc, mid_blocks=mid,
                                dec_blocks=tuple(1 for _ in enc)), seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith(("beta", "gamma")):
                p.copy_(torch.randn(p.shape, generator=g) * 0.3)
    return model


def smooth_image(seed: int, h: int, w: int) -> np.ndarray:
    """(H, W, 3) float32 smooth random image in [0, 1]."""
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    img = gaussian_filter(rng.random((h, w, 3)), (2.0, 2.0, 0))
    img = (img - img.min()) / (img.max() - img.min() + 1e-9)
    return img.astype(np.float32)
