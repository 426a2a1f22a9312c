"""Adam update for the geometry parameters (Warp kernel).

``adam_step`` is dense (or lazy: ``lazy = 1`` skips zero gradients); ``adam_step_rows`` updates
only given rows, as sparse Adam does:
the FlexiCubes weights live on all res^3 cubes but only the ~2 % of cubes that the surface
crosses receive a gradient, and their moments should not decay while the surface is away.
"""

from __future__ import annotations

import warp as wp


@wp.kernel
def adam_step(param: wp.array(dtype=float), grad: wp.array(dtype=float),
              m: wp.array(dtype=float), v: wp.array(dtype=float), lr: float, beta1: float,
              beta2: float, eps: float, bias1: float, bias2: float, lazy: int):
    """One Adam step in place.

    Args:
        param: (N,) parameters (updated).
        grad: (N,) gradients.
        m: (N,) first moments (updated).
        v: (N,) second moments (updated).
        lr: Learning rate.
        beta1: First-moment decay.
        beta2: Second-moment decay.
        eps: Denominator epsilon.
        bias1: ``1 - beta1^t``.
        bias2: ``1 - beta2^t``.
        lazy: 1 = skip entries with zero gradient.
    """
    i = wp.tid()
    g = grad[i]
    if lazy != 0 and g == 0.0:
        return
    mi = beta1 * m[i] + (1.0 - beta1) * g
    vi = beta2 * v[i] + (1.0 - beta2) * g * g
    m[i] = mi
    v[i] = vi
    param[i] = param[i] - lr * (mi / bias1) / (wp.sqrt(vi / bias2) + eps)


@wp.kernel
def adam_step_rows(param: wp.array(dtype=float), grad: wp.array(dtype=float),
                   m: wp.array(dtype=float), v: wp.array(dtype=float),
                   rows: wp.array(dtype=wp.int32), width: int, lr: float, beta1: float,
                   beta2: float, eps: float, bias1: float, bias2: float):
    """Adam step on selected rows of a (N, width) parameter stored flat, one thread per entry.

    Args:
        param: (N * width,) parameters (updated).
        grad: (N * width,) gradients.
        m: (N * width,) first moments (updated).
        v: (N * width,) second moments (updated).
        rows: (K,) row indices to update (e.g. the cubes the surface crosses).
        width: Entries per row.
        lr: Learning rate.
        beta1: First-moment decay.
        beta2: Second-moment decay.
        eps: Denominator epsilon.
        bias1: ``1 - beta1^t``.
        bias2: ``1 - beta2^t``.
    """
    t = wp.tid()
    i = rows[t / width] * width + t % width
    g = grad[i]
    mi = beta1 * m[i] + (1.0 - beta1) * g
    vi = beta2 * v[i] + (1.0 - beta2) * g * g
    m[i] = mi
    v[i] = vi
    param[i] = param[i] - lr * (mi / bias1) / (wp.sqrt(vi / bias2) + eps)
