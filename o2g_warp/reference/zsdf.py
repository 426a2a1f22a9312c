"""References of the Z-Monotonic SDF (:mod:`o2g_warp.geometry.zsdf`), for tests and benchmarks.

NumPy float64 twins of the field at arbitrary points (:func:`zsdf_reference`, with the nine
bilinear neighbour heights of :func:`stencil_heights_reference`), the rejected
nearest-node reading the continuity test measures against (:func:`nearest_node_reference`),
and a dense PyTorch twin of ``ZSDF.evaluate_grid`` on every grid corner
(:func:`zsdf_dense_torch`, no narrow band, differentiated by autograd).
"""

from __future__ import annotations

import numpy as np
import torch

from o2g_warp.geometry.zsdf import stencil_weights


def stencil_heights_reference(heights: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """NumPy float64 reference of the nine bilinear neighbour heights of each query.

    Args:
        heights: ``(G, G)`` heights.
        xy: ``(N, 2)`` (or ``(N, 3)``, z ignored) query positions in [-1, 1].

    Returns:
        ``(N, 9)`` heights at stencil offsets ``(u, v)``, row-major over u, v in -1, 0, 1.
    """
    h = np.asarray(heights, dtype=np.float64)
    g = h.shape[0]
    p = np.asarray(xy, dtype=np.float64)
    fa = (p[:, 0] + 1.0) * g / 2.0 - 0.5
    fb = (p[:, 1] + 1.0) * g / 2.0 - 0.5
    a0 = np.floor(fa).astype(np.int64)
    b0 = np.floor(fb).astype(np.int64)
    t = fa - a0
    s = fb - b0
    out = []
    for u in (-1, 0, 1):
        for v in (-1, 0, 1):
            a, b = a0 + u, b0 + v
            ia, ia1 = np.clip(a, 0, g - 1), np.clip(a + 1, 0, g - 1)
            ib, ib1 = np.clip(b, 0, g - 1), np.clip(b + 1, 0, g - 1)
            out.append((1 - t) * ((1 - s) * h[ia, ib] + s * h[ia, ib1])
                       + t * ((1 - s) * h[ia1, ib] + s * h[ia1, ib1]))
    return np.stack(out, axis=1)


def zsdf_reference(heights: np.ndarray, points: np.ndarray, k: float = 80.0,
                   eps: float = 0.5) -> np.ndarray:
    """NumPy float64 reference of the Z-SDF (same conventions as ``ZSDF``).

    Args:
        heights: ``(G, G)`` heights.
        points: ``(N, 3)`` query points in [-1, 1]^3.
        k: Curve sharpness.
        eps: Softmax radius offset in cells.

    Returns:
        ``(N,)`` float64 SDF values.
    """
    p = np.asarray(points, dtype=np.float64)
    hj = stencil_heights_reference(heights, p)
    w = stencil_weights(eps)
    wj = np.array([w[abs(u) + abs(v)] for u in (-1, 0, 1) for v in (-1, 0, 1)])
    return np.tanh(k * (p[:, 2:3] - hj)) @ wj  # type: ignore[no-any-return]


def nearest_node_reference(heights: np.ndarray, points: np.ndarray, k: float = 80.0,
                           eps: float = 0.5) -> np.ndarray:
    """The rejected reading, for the continuity measurement: the 3 x 3 grid nodes around the
    nearest node, weights ``softmax(1 / (dist + eps))`` of the true xy distance (in cells).

    Args:
        heights: ``(G, G)`` heights.
        points: ``(N, 3)`` query points.
        k: Curve sharpness.
        eps: Distance offset in cells.

    Returns:
        ``(N,)`` float64 SDF values (discontinuous where the nearest node changes).
    """
    h = np.asarray(heights, dtype=np.float64)
    g = h.shape[0]
    p = np.asarray(points, dtype=np.float64)
    fa = (p[:, 0] + 1.0) * g / 2.0 - 0.5
    fb = (p[:, 1] + 1.0) * g / 2.0 - 0.5
    na = np.rint(fa).astype(np.int64)
    nb = np.rint(fb).astype(np.int64)
    logits, tanhs = [], []
    for u in (-1, 0, 1):
        for v in (-1, 0, 1):
            a, b = na + u, nb + v
            d = np.hypot(fa - a, fb - b)
            logits.append(1.0 / (d + eps))
            tanhs.append(np.tanh(k * (p[:, 2] - h[np.clip(a, 0, g - 1), np.clip(b, 0, g - 1)])))
    lg = np.stack(logits)
    w = np.exp(lg - lg.max(axis=0))
    w /= w.sum(axis=0)
    return (w * np.stack(tanhs)).sum(axis=0)  # type: ignore[no-any-return]


def zsdf_dense_torch(heights: torch.Tensor, res: int, k: float = 80.0, eps: float = 0.5,
                     close_boundary: bool = False) -> torch.Tensor:
    """Z-SDF on all ``(res + 1)^3`` corners.

    Args:
        heights: ``(G, G)`` heights.
        res: Cubes per axis.
        k: Curve sharpness.
        eps: Softmax radius offset in cells.
        close_boundary: Outer corner layer set to +1.

    Returns:
        ``((res + 1)^3,)`` SDF values, flat index ``(i (res + 1) + j)(res + 1) + k``.
    """
    g = heights.shape[0]
    r1 = res + 1
    t = torch.linspace(-1.0, 1.0, r1, dtype=heights.dtype)
    f = (t + 1.0) * g / 2.0 - 0.5
    f0 = torch.floor(f)
    fr = f - f0
    i0 = f0.long()
    w = stencil_weights(eps)
    s = torch.zeros((r1, r1, r1), dtype=heights.dtype)
    for u in (-1, 0, 1):
        ia = torch.clamp(i0 + u, 0, g - 1)
        ia1 = torch.clamp(i0 + u + 1, 0, g - 1)
        for v in (-1, 0, 1):
            ib = torch.clamp(i0 + v, 0, g - 1)
            ib1 = torch.clamp(i0 + v + 1, 0, g - 1)
            ta = fr[:, None]
            tb = fr[None, :]
            hj = ((1 - ta) * ((1 - tb) * heights[ia][:, ib] + tb * heights[ia][:, ib1])
                  + ta * ((1 - tb) * heights[ia1][:, ib] + tb * heights[ia1][:, ib1]))
            s = s + float(w[abs(u) + abs(v)]) * torch.tanh(k * (t[None, None, :] - hj[..., None]))
    if close_boundary:
        mask = torch.zeros((r1, r1, r1), dtype=torch.bool)
        mask[0] = mask[-1] = True
        mask[:, 0] = mask[:, -1] = True
        mask[:, :, 0] = mask[:, :, -1] = True
        s = torch.where(mask, torch.ones_like(s), s)
    return s.reshape(-1)
