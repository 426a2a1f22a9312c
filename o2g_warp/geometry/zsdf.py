"""The Z-Monotonic SDF (supplement B.2, eq. 5): a learnable height grid read as a monotone field.

For a query ``(x, y, z)`` in a tile's normalised frame [-1, 1]^3,

    s(x, y, z) = sum_j w_j tanh(k (z - h_j)),    k = 80,

over a 3 x 3 neighbourhood; ``s < 0`` below the surface (solid), ``s > 0`` above (air), and
``ds/dz > 0`` everywhere, so every column crosses zero exactly once.

The two points the paper leaves open, as decided here:

* **Neighbour.** The 3 x 3 neighbourhood is a stencil centred on the query itself: the
  points ``(x, y) + d (u, v)``, ``u, v in {-1, 0, 1}``, ``d = 2 / G`` (one height cell), and
  ``h_j`` is the bilinear sample of ``H`` at each stencil point (this is why the paper
  samples bilinearly: the neighbours are not grid nodes). Node indices are clamped at the
  grid border (clamp-to-edge).
* **Continuity.** Because the stencil moves with the query, the neighbourhood never
  "switches" at a cell border: the xy distances to the neighbours are the fixed stencil
  radii ``r in {0, 1, sqrt 2}`` (in cells), so the softmax weights
  ``w_j = softmax_j(1 / (r_j + eps))`` are constants, and ``s`` is a composition of
  continuous maps: continuous in ``(x, y)`` (Lipschitz, C0 across cell borders where the
  bilinear sampling has a kink) and smooth in ``z``. ``eps`` (default 0.5, in cells) keeps
  the centre finite; it gives weights 0.34 (centre), 0.089 (edge), 0.077 (corner). The
  alternative reading (the 3 x 3 grid nodes nearest the query, weights from the true
  distance) jumps at every cell border; ``tests/test_geometry_zsdf.py`` measures both
  (a step of 1e-5 cells across each border: ours moves s by < 5e-3, the alternative by
  > 0.05).

What the weights do: for large k the zero crossing of a column is the weighted median of
its nine neighbour heights. With ``eps = 0.5`` the centre weight (0.34) is below 1/2, so the
surface follows the majority of the stencil: step edges (facades) stay sharp, and features
narrower than about two cells are suppressed like by a median filter. ``eps <= 0.35`` makes
the centre weight exceed 1/2 and the surface is then the bilinear interpolation of ``H``.

Narrow band (``evaluate_grid``): a corner is *saturated* when ``k |z - h_j| >= k * band``
for all nine neighbours on the same side, i.e. ``z <= min_j h_j - band`` (written -1) or
``z >= max_j h_j + band`` (written +1); its value is not computed and it gets no gradient.
The default ``band = 9 / k`` makes this exact in float32 (``1 - tanh 9 = 3e-8``). Inside
the band, each neighbour contributes exactly ``+-w_j`` where ``k |z - h_j| >= 9`` and a tanh
only on its own span, computed from one ``exp`` per (column, neighbour) advanced by a
constant factor per corner. The kernels run column-wise: one thread per (x, y) column reads
the 4 x 4 height block and forms the nine neighbour heights once, then walks z.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import warp as wp

from o2g_warp import warp_util
from o2g_warp.errors import InputError
from o2g_warp.kernels import zsdf as kz

SATURATION = float(kz.SATURATION)
"""``k * band`` of the default narrow band: tanh(9) equals 1 to float32 precision."""


def stencil_weights(eps: float = 0.5) -> np.ndarray:
    """Softmax weights of the 3 x 3 stencil by offset radius.

    Args:
        eps: Added to the stencil radius (in cells) before the inverse, > 0.

    Returns:
        ``(3,)`` float64: weights of the centre, of each of the 4 edge and of each of the 4
        corner neighbours; ``w0 + 4 w1 + 4 w2 = 1``.
    """
    if eps <= 0.0:
        raise ValueError(f"eps must be > 0, got {eps}")
    logits = 1.0 / (np.array([0.0, 1.0, np.sqrt(2.0)]) + eps)
    e = np.exp(logits - logits.max())
    return e / (e[0] + 4.0 * e[1] + 4.0 * e[2])  # type: ignore[no-any-return]


def launch(kernel: Any, dim: int, inputs: list[Any], outputs: list[Any], device: Any,
           tape: wp.Tape | None = None) -> None:
    """``wp.launch`` recorded on ``tape`` when given, else on the active tape (if any).

    Warp keeps one active tape per process, so threads that optimise tiles side by side
    each pass their own ``tape`` instead of entering ``with tape:``.
    """
    if tape is None:
        wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=device)
    else:
        wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=device,
                  record_tape=False)
        tape.record_launch(kernel, dim, 0, inputs, outputs, device)


def corner_coords(res: int) -> np.ndarray:
    """Positions of the ``(res + 1)^3`` extraction-grid corners.

    Args:
        res: Cubes per axis.

    Returns:
        ``((res + 1)^3, 3)`` float32, flat index ``(i (res + 1) + j)(res + 1) + k``,
        corner ``(i, j, k)`` at ``-1 + 2 (i, j, k) / res``.
    """
    t = np.linspace(-1.0, 1.0, res + 1, dtype=np.float32)
    gx, gy, gz = np.meshgrid(t, t, t, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)


class ZSDF:
    """Evaluates the Z-Monotonic SDF of a height grid (tile frame [-1, 1]^3).

    Args:
        grid_res: ``G``, the height grid is ``(G, G)``.
        k: Curve sharpness of the tanh (1 / normalised units).
        device: Warp device; ``None`` = ``warp_util.device()``.
        eps: Softmax radius offset in cells (see the module docstring).
    """

    def __init__(self, grid_res: int = 256, k: float = 80.0, device: Any = None,
                 eps: float = 0.5) -> None:
        if grid_res < 2:
            raise ValueError(f"grid_res must be >= 2, got {grid_res}")
        if k <= 0.0:
            raise ValueError(f"k must be > 0, got {k}")
        dev = warp_util.init() if device is None else device
        self.grid_res = int(grid_res)
        self.k = float(k)
        self.device = dev
        self.weights = stencil_weights(eps)
        self._wts = wp.vec3(*[float(w) for w in self.weights])

    def _check(self, heights: wp.array) -> None:
        g = self.grid_res
        if heights.ndim != 2 or heights.shape != (g, g):
            raise InputError(None, f"heights must be a ({g}, {g}) wp.array2d, got shape "
                                   f"{heights.shape}")
        if heights.dtype != wp.float32:
            raise InputError(None, f"heights must be float32, got {heights.dtype}")
        if not np.isfinite(heights.numpy()).all():
            raise InputError(None, "heights contain NaN or infinite values")

    def evaluate_grid(self, heights: wp.array, res: int, band: float | None = None,
                      close_boundary: bool = False, tape: wp.Tape | None = None) -> wp.array:
        """SDF on the corners of a ``res^3`` extraction grid, column-wise and narrow-band.

        Recorded on the active ``wp.Tape`` (a custom adjoint): ``tape.backward`` adds to
        ``heights.grad``.

        Args:
            heights: ``(G, G)`` float heights in normalised units.
            res: Cubes per axis of the extraction grid (corners ``(res + 1)^3``).
            band: Half-width (normalised z) of the evaluated band beyond the column's
                neighbour heights; ``None`` = ``9 / k`` (exact in float32), ``inf`` = dense.
            close_boundary: Write +1 (air, no gradient) on the outer layer of corners (the
                four sides, the bottom and the top) so that the solid below the surface is a
                closed region inside the grid and the extracted mesh is watertight.
            tape: Record on this tape instead of the active one (for threads: Warp has one
                active tape per process).

        Returns:
            ``((res + 1)^3,)`` float32 array, flat index ``(i (res + 1) + j)(res + 1) + k``;
            ``requires_grad`` when ``heights`` does.
        """
        self._check(heights)
        if res < 1:
            raise ValueError(f"res must be >= 1, got {res}")
        b = SATURATION / self.k if band is None else float(band)
        b = min(b, 1.0e6)
        r1 = res + 1
        grad = bool(heights.requires_grad)
        sdf = wp.empty(r1 ** 3, dtype=float, device=self.device, requires_grad=grad)
        bands = wp.empty(r1 * r1, dtype=wp.vec2i, device=self.device)
        args = (heights, res, self.grid_res, self.k, self._wts)
        wp.launch(kz.zsdf_grid_forward, dim=r1 * r1,
                  inputs=[*args, b, int(close_boundary)], outputs=[sdf, bands],
                  device=self.device, record_tape=False)
        tape = warp_util.active_tape() if tape is None else tape
        if grad and tape is not None:
            def backward() -> None:
                wp.launch(kz.zsdf_grid_backward, dim=r1 * r1,
                          inputs=[*args, b, bands, sdf.grad], outputs=[heights.grad],
                          device=self.device, record_tape=False)

            tape.record_func(backward, [heights, sdf])
        return sdf

    def evaluate_points(self, heights: wp.array, points: wp.array,
                        tape: wp.Tape | None = None) -> wp.array:
        """SDF at arbitrary points (one thread per point, automatic adjoint).

        Args:
            heights: ``(G, G)`` float heights.
            points: ``(N,)`` ``wp.vec3`` positions in the tile frame.
            tape: Record on this tape instead of the active one.

        Returns:
            ``(N,)`` float32 array, ``requires_grad`` when ``heights`` does.
        """
        self._check(heights)
        out = wp.empty(points.shape[0], dtype=float, device=self.device,
                       requires_grad=bool(heights.requires_grad))
        launch(kz.zsdf_points_kernel, points.shape[0],
               [heights, points, self.grid_res, self.k, self._wts], [out], self.device, tape)
        return out
