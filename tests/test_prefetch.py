"""Software prefetch hints (``kernels.prefetch``): they compile and change no value.

The hints are used ahead of the current thread in the sparse kernels, so the indices they
get run past the last row; a hint must not fault there or write anything anywhere.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from o2g_warp import warp_util
from o2g_warp.kernels import prefetch as kp


@wp.kernel
def _copy_with_hints(a: wp.array(dtype=float), b: wp.array(dtype=wp.int32),
                     m: wp.array2d(dtype=float), ahead: int, out: wp.array(dtype=float)):
    i = wp.tid()
    kp.prefetch(a, i + ahead)
    kp.prefetch_i32(b, i + ahead)
    kp.prefetch_row(m, i + ahead, m.shape[1])
    kp.prefetch2d(m, i, m.shape[1] - 1)
    out[i] = a[i] + float(b[i]) + m[i, 0]


def test_prefetch_hints_leave_values_alone():
    dev = warp_util.init()
    rng = np.random.default_rng(0)
    n = 257
    a = rng.normal(size=n).astype(np.float32)
    b = rng.integers(-5, 5, n).astype(np.int32)
    m = rng.normal(size=(n, 12)).astype(np.float32)
    wa, wb, wm = (wp.array(x, device=dev) for x in (a, b, m))
    for ahead in (0, 8, 1000):  # 1000: hints far past the arrays' ends
        out = wp.zeros(n, dtype=float, device=dev)
        wp.launch(_copy_with_hints, dim=n, inputs=[wa, wb, wm, ahead], outputs=[out],
                  device=dev)
        np.testing.assert_array_equal(out.numpy(), a + b.astype(np.float32) + m[:, 0])
    np.testing.assert_array_equal(wa.numpy(), a)
    np.testing.assert_array_equal(wb.numpy(), b)
    np.testing.assert_array_equal(wm.numpy(), m)
