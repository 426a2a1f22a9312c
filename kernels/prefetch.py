"""Software prefetch for the sparse CPU kernels (Warp native snippets).

A Warp CPU launch runs its threads one after another on one core, so a thread can ask for
the memory that thread ``t + d`` will read while it computes. The sparse kernels (Adam on
the active cubes' weight rows, the dual-vertex positions) jump through ``res^3``-sized
arrays with strides of whole pages, where the hardware prefetcher cannot follow; each of
their threads otherwise waits for several cache misses in turn. A prefetch is only a hint:
it changes no value, and on CUDA it compiles to nothing.
"""

from __future__ import annotations

import warp as wp

AHEAD = wp.constant(8)
"""How many threads ahead the sparse kernels prefetch."""

_PREFETCH_1D = """
#if !defined(__CUDA_ARCH__)
__builtin_prefetch(((const char*)a.data) + (size_t)i * sizeof(float), 1, 3);
#endif
"""

_PREFETCH_2D = """
#if !defined(__CUDA_ARCH__)
__builtin_prefetch(((const char*)a.data) + (size_t)i * (size_t)a.strides[0]
                   + (size_t)j * (size_t)a.strides[1], 1, 3);
#endif
"""


@wp.func_native(_PREFETCH_1D)
def prefetch(a: wp.array(dtype=float), i: int):  # type: ignore[empty-body]
    """Hint that ``a[i]`` (the cache line holding it) will be read and written soon."""
    ...


@wp.func_native(_PREFETCH_1D.replace("sizeof(float)", "sizeof(int)"))
def prefetch_i32(a: wp.array(dtype=wp.int32), i: int):  # type: ignore[empty-body]
    """Hint that ``a[i]`` of an int32 array will be read soon."""
    ...


@wp.func_native(_PREFETCH_2D)
def prefetch2d(a: wp.array2d(dtype=float), i: int, j: int):  # type: ignore[empty-body]
    """Hint that ``a[i, j]`` (the cache line holding it) will be read and written soon."""
    ...


@wp.func
def prefetch_row(a: wp.array2d(dtype=float), i: int, width: int):
    """Hint that row ``a[i, :width]`` (its first and last cache line) will be used soon."""
    prefetch2d(a, i, 0)
    prefetch2d(a, i, width - 1)
