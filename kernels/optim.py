"""Adam update for the geometry parameters (Warp kernel).

``adam_step`` is dense (or lazy: ``lazy = 1`` skips zero gradients); ``adam_step_rows`` updates
only given rows, as sparse Adam does:
the FlexiCubes weights live on all res^3 cubes but only the ~2 % of cubes that the surface
crosses receive a gradient, and their moments should not decay while the surface is away.
``adam_rows_clear3`` does that for three row-aligned arrays at once and clears their gradient
rows in the same pass (one launch per step for the three FlexiCubes weight arrays).
"""

from __future__ import annotations

import warp as wp

from o2g_warp.kernels.prefetch import AHEAD, prefetch


@wp.func
def adam_entry(param: wp.array(dtype=float), m: wp.array(dtype=float),
               v: wp.array(dtype=float), i: int, g: float, step: float, beta1: float,
               beta2: float, eps: float, rsb2: float):
    """The Adam update of entry ``i`` for gradient ``g`` (moments and parameter in place):
    ``p -= step m / (sqrt(v) rsb2 + eps)`` with the bias corrections folded into
    ``step = lr / (1 - beta1^t)`` and ``rsb2 = 1 / sqrt(1 - beta2^t)`` (torch's form).
    """
    mi = beta1 * m[i] + (1.0 - beta1) * g
    vi = beta2 * v[i] + (1.0 - beta2) * g * g
    m[i] = mi
    v[i] = vi
    param[i] = param[i] - step * mi / (wp.sqrt(vi) * rsb2 + eps)


@wp.kernel
def adam_step(param: wp.array(dtype=float), grad: wp.array(dtype=float),
              m: wp.array(dtype=float), v: wp.array(dtype=float), step: float, beta1: float,
              beta2: float, eps: float, rsb2: float, lazy: int):
    """One Adam step in place.

    Args:
        param: (N,) parameters (updated).
        grad: (N,) gradients.
        m: (N,) first moments (updated).
        v: (N,) second moments (updated).
        step: ``lr / (1 - beta1^t)`` (learning rate over the first bias correction).
        beta1: First-moment decay.
        beta2: Second-moment decay.
        eps: Denominator epsilon.
        rsb2: ``1 / sqrt(1 - beta2^t)``.
        lazy: 1 = skip entries with zero gradient.
    """
    i = wp.tid()
    g = grad[i]
    if lazy != 0 and g == 0.0:
        return
    adam_entry(param, m, v, i, g, step, beta1, beta2, eps, rsb2)


@wp.kernel
def adam_step_rows(param: wp.array(dtype=float), grad: wp.array(dtype=float),
                   m: wp.array(dtype=float), v: wp.array(dtype=float),
                   rows: wp.array(dtype=wp.int32), width: int, step: float, beta1: float,
                   beta2: float, eps: float, rsb2: float):
    """Adam step on selected rows of a (N, width) parameter stored flat, one thread per row.

    Args:
        param: (N * width,) parameters (updated).
        grad: (N * width,) gradients.
        m: (N * width,) first moments (updated).
        v: (N * width,) second moments (updated).
        rows: (K,) row indices to update (e.g. the cubes the surface crosses).
        width: Entries per row.
        step: ``lr / (1 - beta1^t)`` (learning rate over the first bias correction).
        beta1: First-moment decay.
        beta2: Second-moment decay.
        eps: Denominator epsilon.
        rsb2: ``1 / sqrt(1 - beta2^t)``.
    """
    t = wp.tid()
    base = rows[t] * width
    for j in range(width):
        i = base + j
        g = grad[i]
        adam_entry(param, m, v, i, g, step, beta1, beta2, eps, rsb2)


@wp.kernel
def zero_rows(arr: wp.array(dtype=float), rows: wp.array(dtype=wp.int32), width: int):
    """Set the given rows of a (N, width) array stored flat to zero, one thread per row.

    Args:
        arr: (N * width,) values (cleared in place at the rows).
        rows: (K,) row indices.
        width: Entries per row.
    """
    t = wp.tid()
    base = rows[t] * width
    for j in range(width):
        arr[base + j] = 0.0


@wp.func
def _adam_entry_and_clear(param: wp.array(dtype=float), grad: wp.array(dtype=float),
                          m: wp.array(dtype=float), v: wp.array(dtype=float), i: int,
                          update: int, step: float, beta1: float, beta2: float, eps: float,
                          rsb2: float):
    """Adam on entry ``i`` when ``update != 0`` (the arithmetic of :func:`adam_step_rows`),
    then zero its gradient.

    An entry whose gradient and moments are all zero (an edge weight whose edge has not yet
    crossed the surface) is left alone: its update would be exactly zero, and skipping it
    spares the stores.
    """
    g = grad[i]
    if g == 0.0:
        if m[i] == 0.0 and v[i] == 0.0:
            return
    if update != 0:
        adam_entry(param, m, v, i, g, step, beta1, beta2, eps, rsb2)
    if g != 0.0:
        grad[i] = 0.0


@wp.kernel
def adam_rows_clear3(p0: wp.array(dtype=float), g0: wp.array(dtype=float),
                     m0: wp.array(dtype=float), v0: wp.array(dtype=float),
                     p1: wp.array(dtype=float), g1: wp.array(dtype=float),
                     m1: wp.array(dtype=float), v1: wp.array(dtype=float),
                     p2: wp.array(dtype=float), g2: wp.array(dtype=float),
                     m2: wp.array(dtype=float), v2: wp.array(dtype=float),
                     rows: wp.array(dtype=wp.int32), update: wp.array(dtype=wp.int32),
                     step: float, beta1: float, beta2: float, eps: float, rsb2: float):
    """Sparse Adam on the three FlexiCubes weight arrays (12, 8 and 1 entries per cube) and
    the clearing of their gradient rows, one thread per row (one launch in place of three
    :func:`adam_step_rows` and three :func:`zero_rows`; the same arithmetic, so the same
    result bit for bit). The row widths are fixed so that the loops unroll.

    Row ``rows[t]`` of each parameter gets an Adam update when ``update[t] != 0``; its
    gradient entries are zeroed in every case.

    Args:
        p0: (N * 12,) beta (updated); ``p1`` (N * 8,) alpha, ``p2`` (N,) gamma.
        g0: Its gradient (zeroed at the rows); likewise ``g1``, ``g2``.
        m0: Its first moments (updated); likewise ``m1``, ``m2``.
        v0: Its second moments (updated); likewise ``v1``, ``v2``.
        p1: See ``p0``.
        g1: See ``g0``.
        m1: See ``m0``.
        v1: See ``v0``.
        p2: See ``p0``.
        g2: See ``g0``.
        m2: See ``m0``.
        v2: See ``v0``.
        rows: (K,) row indices (e.g. the active cubes).
        update: (K,) 1 = update the row (e.g. the cube is in a quad), 0 = only clear it.
        step: ``lr / (1 - beta1^t)`` (learning rate over the first bias correction).
        beta1: First-moment decay.
        beta2: Second-moment decay.
        eps: Denominator epsilon.
        rsb2: ``1 / sqrt(1 - beta2^t)``.
    """
    t = wp.tid()
    if t + AHEAD < rows.shape[0]:
        q = rows[t + AHEAD]
        for j in range(2):
            prefetch(p0, q * 12 + 11 * j)
            prefetch(g0, q * 12 + 11 * j)
            prefetch(m0, q * 12 + 11 * j)
            prefetch(v0, q * 12 + 11 * j)
        prefetch(p1, q * 8)
        prefetch(g1, q * 8)
        prefetch(m1, q * 8)
        prefetch(v1, q * 8)
        prefetch(p2, q)
        prefetch(g2, q)
        prefetch(m2, q)
        prefetch(v2, q)
    r = rows[t]
    u = update[t]
    for j in range(12):
        _adam_entry_and_clear(p0, g0, m0, v0, r * 12 + j, u, step, beta1, beta2, eps,
                              rsb2)
    for j in range(8):
        _adam_entry_and_clear(p1, g1, m1, v1, r * 8 + j, u, step, beta1, beta2, eps,
                              rsb2)
    _adam_entry_and_clear(p2, g2, m2, v2, r, u, step, beta1, beta2, eps, rsb2)
