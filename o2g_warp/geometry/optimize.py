"""Optimisation of one tile's Z-Monotonic SDF (supplement B.2), all under ``wp.Tape``.

One step: heights H (G x G) -> Z-SDF on the (res+1)^3 extraction corners -> mesh (FlexiCubes,
or marching cubes for the ablation) -> top triangle per pixel of the R x R grid ->
``L = L_H + w_lap L_Lap + w_nrm L_Nrm + w_reg L_reg`` -> backward to H (and the FlexiCubes
weights) -> Adam. Everything is in the tile's normalised frame [-1, 1]^3. L_H and L_Nrm are
evaluated straight from the mesh and the per-pixel triangle ids (the rendered height and
normal maps are barycentric heights and face normals of those triangles), in one pass over
the pixels that also yields their gradients (``losses.mesh_losses``, which also holds the
Laplacian), which keeps two per-pixel maps off the tape; ``tests/test_geometry_losses.py``
checks the forms agree.

The paper does not say how H starts; ``init="target"`` starts from the target's cell maxima
(holes filled with the nearest valid cell), ``"flat"`` from the median target height.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import warp as wp

from o2g_warp import logs, warp_util
from o2g_warp.geometry import losses
from o2g_warp.geometry.config import GeometryConfig
from o2g_warp.geometry.extract import ExtractedMesh, make_extractor
from o2g_warp.geometry.raster import EMPTY_HEIGHT, top_triangles
from o2g_warp.geometry.targets import fill_lower, fill_nearest, pool_max
from o2g_warp.kernels import mesh_losses as mk
from o2g_warp.kernels import optim as ko

PARTS = ("sdf", "extract", "raster", "losses", "backward", "adam")
"""Named parts of a step, timed separately (seconds, accumulated)."""


class Adam:
    """Adam over float arrays of shape (N,) or (N, width).

    ``step`` updates every entry, or for arrays given ``rows`` only those rows (sparse Adam:
    rows without a gradient this step keep their moments).

    Args:
        params: Parameter arrays (float32, contiguous).
        lr: Learning rate.
        betas: Moment decays.
        eps: Denominator epsilon.
    """

    def __init__(self, params: list[wp.array], lr: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1.0e-8) -> None:
        self.params = [p.flatten() for p in params]
        self.widths = [int(np.prod(p.shape[1:])) if p.ndim > 1 else 1 for p in params]
        self.m = [wp.zeros_like(p) for p in self.params]
        self.v = [wp.zeros_like(p) for p in self.params]
        self.lr, self.betas, self.eps = lr, betas, eps
        self.t = 0

    def _advance(self) -> tuple[float, float, float, float]:
        """Count a step; returns ``(beta1, beta2, lr / (1 - beta1^t), 1 / sqrt(1 - beta2^t))``."""
        self.t += 1
        b1, b2 = self.betas
        return b1, b2, self.lr / (1.0 - b1**self.t), 1.0 / float(np.sqrt(1.0 - b2**self.t))

    def step_rows_and_clear(self, grads: list[wp.array], rows: wp.array,
                            update: wp.array) -> None:
        """One update of a dense first parameter and three row-aligned sparse ones.

        The first parameter (the heights) gets a dense update; the other three (the
        FlexiCubes weights) are updated at the rows ``rows[t]`` with ``update[t] != 0``, and
        their gradients are zeroed at all ``rows`` in the same launch
        (``kernels.optim.adam_rows_clear3``). Same arithmetic as :meth:`step` with
        ``rows[update != 0]`` followed by clearing those gradient rows.

        Args:
            grads: The four gradients, same order and shapes as the parameters.
            rows: (K,) int32 rows of the sparse parameters (ascending, unique).
            update: (K,) int32 1 = update the row, 0 = only clear its gradient.
        """
        if len(self.params) != 4 or len(grads) != 4 or self.widths[1:] != [12, 8, 1]:
            raise ValueError("step_rows_and_clear takes the heights and the three FlexiCubes "
                             "weight arrays (12, 8 and 1 entries per cube)")
        b1, b2, step, rsb2 = self._advance()
        p = self.params[0]
        wp.launch(ko.adam_step, dim=p.shape[0],
                  inputs=[p, grads[0].flatten(), self.m[0], self.v[0], step, b1, b2,
                          self.eps, rsb2, 0], device=p.device, record_tape=False)
        if rows.shape[0] == 0:
            return
        args: list[Any] = []
        for k in range(1, 4):
            args += [self.params[k], grads[k].flatten(), self.m[k], self.v[k]]
        wp.launch(ko.adam_rows_clear3, dim=rows.shape[0],
                  inputs=[*args, rows, update, step, b1, b2, self.eps, rsb2],
                  device=p.device, record_tape=False)

    def step(self, grads: list[wp.array], rows: list[wp.array | None] | None = None) -> None:
        """Apply one update.

        Args:
            grads: Gradients, same order and shapes as the parameters.
            rows: Per parameter, (K,) int32 rows to update, or None for all entries.
        """
        b1, b2, step, rsb2 = self._advance()
        rows = rows or [None] * len(self.params)
        for p, g, m, v, w, r in zip(self.params, grads, self.m, self.v, self.widths, rows,
                                    strict=True):
            if r is None:
                wp.launch(ko.adam_step, dim=p.shape[0],
                          inputs=[p, g.flatten(), m, v, step, b1, b2, self.eps, rsb2, 0],
                          device=p.device, record_tape=False)
            elif r.shape[0] > 0:
                wp.launch(ko.adam_step_rows, dim=r.shape[0],
                          inputs=[p, g.flatten(), m, v, r, w, step, b1, b2, self.eps,
                                  rsb2], device=p.device, record_tape=False)


def initial_heights(target: np.ndarray, valid: np.ndarray, grid_res: int,
                    mode: str = "target", fill_radius: float = 0.0,
                    ceiling: np.ndarray | None = None) -> np.ndarray:
    """Starting heights of the learnable grid.

    Args:
        target: (R, R) normalised target heights.
        valid: (R, R) validity mask.
        grid_res: G.
        mode: "target" (cell maxima, holes filled) or "flat" (median valid height).
        fill_radius: With "target", holes within this many grid cells of a valid cell take
            the lowest valid value in that radius (:func:`targets.fill_lower`), the others
            the nearest one; 0 = the nearest valid value everywhere.
        ceiling: With "target", an optional (G, G) normalised free-space ceiling
            (``geometry.carve``): grid cells without a point start no higher than it.

    Returns:
        (G, G) float32 heights in [-1, 1].
    """
    ok = np.asarray(valid).astype(bool)
    if not ok.any():
        raise ValueError("the height target has no valid cell")
    if mode == "flat":
        return np.full((grid_res, grid_res), np.median(target[ok]), np.float32)
    if mode != "target":
        raise ValueError(f"unknown init {mode!r}; known: target, flat")
    pooled, pok = pool_max(target, ok, grid_res)
    filled = (fill_lower(pooled, pok, fill_radius) if fill_radius > 0.0
              else fill_nearest(pooled, pok))
    if ceiling is not None:
        if ceiling.shape != filled.shape or not np.all(np.isfinite(ceiling)):
            raise ValueError(f"ceiling must be finite {filled.shape}, got {ceiling.shape}")
        filled = np.where(pok, filled, np.minimum(filled, ceiling))
    return np.clip(filled, -1.0, 1.0).astype(np.float32)


@dataclass
class TileResult:
    """Outcome of one tile's optimisation.

    Attributes:
        heights: (G, G) float32 optimised heights, normalised z.
        weights: FlexiCubes weights by name ("beta" (res^3, 12), "alpha" (res^3, 8),
            "gamma" (res^3,)), empty when not learnt.
        history: "step" and the loss terms ("total", "height", "lap", "nrm", "reg") every
            ``log_every`` steps.
        part_seconds: Accumulated seconds per part of the step (:data:`PARTS`).
        seconds: Wall time of the whole optimisation.
    """

    heights: np.ndarray
    weights: dict[str, np.ndarray] = field(default_factory=dict)
    history: dict[str, list[float]] = field(default_factory=dict)
    part_seconds: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0


class TileOptimizer:
    """Adam on a tile's height grid (and FlexiCubes weights) against a height target.

    Args:
        cfg: Geometry settings (``grid_res``, ``k``, ``extract_res``, ``raster_res``, weights,
            ``lr``, ``extractor``, ``learn_weights``, ``init``).
        target: (R, R) float32 normalised target heights (R = ``cfg.raster_res``).
        valid: (R, R) uint8 validity mask.
        init: Optional (G, G) starting heights (overrides ``cfg.init``).
        cell_m: Size of a height-grid cell in metres (needed by ``cfg.fill_radius_m``).
        ceiling: Optional (G, G) normalised free-space ceiling (``geometry.carve``): grid
            cells without a point start no higher than it.
    """

    def __init__(self, cfg: GeometryConfig, target: np.ndarray, valid: np.ndarray,
                 init: np.ndarray | None = None, cell_m: float | None = None,
                 ceiling: np.ndarray | None = None) -> None:
        from o2g_warp.geometry.zsdf import ZSDF

        warp_util.init()
        self.device = warp_util.device()
        self.cfg = cfg
        r = cfg.raster_res
        if target.shape != (r, r) or valid.shape != (r, r):
            raise ValueError(f"target {target.shape} / valid {valid.shape} must be ({r}, {r})")
        if not np.all(np.isfinite(target)):
            raise ValueError("height target contains NaN or Inf")
        self.num_valid = int(np.count_nonzero(valid))
        if self.num_valid == 0:
            raise ValueError("height target has no valid cell")
        if init is None and cfg.fill_radius_m > 0.0 and cell_m is None:
            raise ValueError("fill_radius_m is set: the tile's cell size (cell_m) is needed")
        fill_cells = cfg.fill_radius_m / cell_m if cell_m else 0.0
        h0 = init if init is not None else initial_heights(target, valid, cfg.grid_res,
                                                             cfg.init, fill_cells, ceiling)
        if h0.shape != (cfg.grid_res, cfg.grid_res) or not np.all(np.isfinite(h0)):
            raise ValueError(f"initial heights must be finite ({cfg.grid_res}, {cfg.grid_res})")
        self.zsdf = ZSDF(grid_res=cfg.grid_res, k=cfg.k)
        self.extractor = make_extractor(cfg.extractor, cfg.extract_res)
        self.heights = wp.array(np.ascontiguousarray(h0, np.float32), dtype=float,
                                device=self.device, requires_grad=True)
        self.target = wp.array(np.ascontiguousarray(target, np.float32), dtype=float,
                               device=self.device)
        self.valid = wp.array(np.ascontiguousarray(valid, np.uint8), dtype=wp.uint8,
                              device=self.device)
        self.weights: dict[str, wp.array] = {}
        if cfg.extractor == "flexicubes" and cfg.learn_weights:
            n = cfg.extract_res**3
            self.weights = {
                "beta": wp.zeros((n, 12), dtype=float, device=self.device, requires_grad=True),
                "alpha": wp.zeros((n, 8), dtype=float, device=self.device, requires_grad=True),
                "gamma": wp.zeros(n, dtype=float, device=self.device, requires_grad=True),
            }
        self.params = [self.heights, *self.weights.values()]
        self.adam = Adam(self.params, lr=cfg.lr)
        self.part_seconds = dict.fromkeys(PARTS, 0.0)
        self.part_cpu_seconds = dict.fromkeys(PARTS, 0.0)
        self.steps_done = 0
        self._zbuf: wp.array | None = None

    def sdf(self) -> wp.array:
        """Z-SDF on the (res+1)^3 extraction corners (recorded on an active tape)."""
        return self.zsdf.evaluate_grid(self.heights, self.cfg.extract_res)

    def mesh(self, sdf: wp.array | None = None, training: bool = True) -> ExtractedMesh:
        """Extract the current mesh (normalised coordinates)."""
        s = self.sdf() if sdf is None else sdf
        if self.cfg.extractor == "flexicubes":
            return self.extractor.extract(s, training=training, **self.weights)
        return self.extractor.extract(s)

    def _timed(self, part: str, fn: Callable[[], Any]) -> Any:
        t0 = time.perf_counter()
        c0 = time.process_time()
        out = fn()
        self.part_seconds[part] += time.perf_counter() - t0
        self.part_cpu_seconds[part] += time.process_time() - c0
        return out

    def forward_backward(self) -> tuple[dict[str, float], ExtractedMesh | None]:
        """Forward pass and backward pass of one step, without the update.

        Leaves the gradients in the parameters' ``.grad`` (cleared by :meth:`step`).

        Returns:
            The loss terms ("total", "height", "lap", "nrm", "reg") and the mesh; an empty
            dict and ``None`` when the mesh has no triangle.
        """
        cfg = self.cfg
        tape = wp.Tape()
        with tape:
            sdf = self._timed("sdf", self.sdf)
            m = self._timed("extract", lambda: self.mesh(sdf))
            if m.num_triangles == 0:
                return {}, None
            if self._zbuf is None:
                self._zbuf = wp.empty((cfg.raster_res, cfg.raster_res), dtype=wp.int64,
                                      device=self.device)
            keys = self._timed("raster", lambda: top_triangles(
                m.vertices, m.triangles, cfg.raster_res, self._zbuf, z_bound=1.0,
                decode=False))

            def _losses() -> tuple[wp.array, ...]:
                lh, ll, ln = losses.mesh_losses(m.vertices, m.triangles, keys, self.target,
                                                self.valid, self.num_valid, EMPTY_HEIGHT,
                                                lap_sigma=cfg.lap_sigma)
                total = wp.zeros(1, dtype=float, device=self.device, requires_grad=True)
                wp.launch(mk.weighted_total, dim=1,
                          inputs=[lh, ll, ln, m.reg, cfg.w_lap, cfg.w_nrm, cfg.w_reg],
                          outputs=[total], device=self.device)
                return total, lh, ll, ln

            total, lh, ll, ln = self._timed("losses", _losses)
        self._timed("backward", lambda: tape.backward(total))
        return {"total": float(total.numpy()[0]), "height": float(lh.numpy()[0]),
                "lap": float(ll.numpy()[0]), "nrm": float(ln.numpy()[0]),
                "reg": float(m.reg.numpy()[0])}, m

    def _clear_grads(self, m: ExtractedMesh) -> None:
        """Zero the parameters' gradients for the next step.

        Only the parameters persist across steps (every other array on the tape is new each
        step), and of the FlexiCubes weights only the rows of the active cubes can hold a
        gradient, so only those rows are cleared (not all ``res^3`` rows, as
        ``wp.Tape.zero`` would).
        """
        self.heights.grad.zero_()
        touched = m.touched
        for w in self.weights.values():
            if touched is None:
                w.grad.zero_()
            elif touched.shape[0] > 0:
                width = int(np.prod(w.shape[1:])) if w.ndim > 1 else 1
                wp.launch(ko.zero_rows, dim=touched.shape[0],
                          inputs=[w.grad.flatten(), touched, width], device=self.device,
                          record_tape=False)

    def step(self) -> dict[str, float]:
        """One Adam step.

        Returns:
            The loss terms of this step before the update ("total", "height", "lap", "nrm",
            "reg"); an empty dict when the mesh has no triangle (nothing to update).
        """
        terms, m = self.forward_backward()
        if m is None:
            return {}
        grads = [p.grad for p in self.params]
        touched, in_cubes = m.touched, m.in_cubes
        if len(self.weights) == 3 and touched is not None and in_cubes is not None:
            # update and clear in one launch; only the heights' gradient is left to clear
            self._timed("adam", lambda: self.adam.step_rows_and_clear(grads, touched,
                                                                      in_cubes))
            self._timed("adam", self.heights.grad.zero_)
            self.steps_done += 1
            return terms
        rows: list[wp.array | None] = [None]
        if self.weights:
            cubes = m.cubes if m.cubes is not None else wp.zeros(0, dtype=wp.int32)
            rows += [cubes] * len(self.weights)
        self._timed("adam", lambda: self.adam.step(grads, rows))
        self._timed("adam", lambda: self._clear_grads(m))
        self.steps_done += 1
        return terms

    def run(self, steps: int | None = None, progress: bool = False,
            desc: str = "tile") -> TileResult:
        """Run the optimisation.

        Args:
            steps: Number of steps (default ``cfg.steps``).
            progress: Show progress on stderr (:func:`o2g_warp.logs.progress`).
            desc: Bar label.

        Returns:
            The :class:`TileResult`.
        """
        n = self.cfg.steps if steps is None else steps
        hist: dict[str, list[float]] = {k: [] for k in
                                        ("step", "total", "height", "lap", "nrm", "reg")}
        t0 = time.perf_counter()
        bar = logs.progress(range(n), desc=desc, enabled=progress, leave=False)
        for i in bar:
            terms = self.step()
            if not terms:
                break
            if i % self.cfg.log_every == 0 or i == n - 1:
                hist["step"].append(float(i))
                for k, v in terms.items():
                    hist[k].append(v)
                bar.set_postfix(loss=f"{terms['total']:.4f}")
        heights = self.heights.numpy().copy()
        if not np.all(np.isfinite(heights)):
            raise FloatingPointError("optimisation produced NaN heights")
        return TileResult(heights=heights,
                          weights={k: v.numpy().copy() for k, v in self.weights.items()},
                          history=hist, part_seconds=dict(self.part_seconds),
                          seconds=time.perf_counter() - t0)
