"""FlexiCubes mesh extraction (dual marching cubes with learnable weights) in Warp.

Our own implementation of FlexiCubes (Shen et al. 2023) for a ``res^3`` grid over [-1, 1]^3
(grid convention of ``o2g_warp.geometry.zsdf``; cube and edge numbering of
``o2g_warp.geometry.fc_tables``):

1. Topology, without gradient: the inside bits (``s < 0``) of every corner column packed in
   32-bit words, so cube columns skip whole words without a sign change; each active cube's
   configuration and dual vertices (one per patch, from the generated tables); one quad per
   interior grid edge with a sign change, joining the dual vertices of the edge's four cubes,
   oriented counter-clockwise seen from the +s (air) side, so triangle normals point out.
2. Positions, differentiable, one thread per active cube (``kernels.flexicubes.cube_positions``
   with its hand-written adjoint ``cube_positions_backward``, recorded on the tape with
   ``Tape.record_func``; per-pair kernels of the same formulas are the reference,
   :mod:`o2g_warp.reference.flexicubes_kernels`):
   the crossing point of edge (a, b) is
   ``u_e = (x_a alpha_b s_b - x_b alpha_a s_a) / (alpha_b s_b - alpha_a s_a)`` (the alphas
   of that cube's corners), the dual vertex is ``sum beta_e u_e / sum beta_e`` over its
   patch's edges. ``training=True`` splits every quad into four triangles around the
   gamma-weighted blend of its diagonal midpoints (differentiable in gamma);
   ``training=False`` cuts each quad into two along the diagonal with the larger product of
   the gammas of its cubes (FlexiCubes' rule). Raw weights are mapped as in FlexiCubes
   (``beta, alpha = 1 + 0.99 tanh(raw)``, ``gamma = 0.005 + 0.99 sigmoid(raw)``); raw 0 (or
   ``None``) is the neutral weight, i.e. plain dual marching cubes.
3. ``reg`` is FlexiCubes' L_dev: the mean, over all (dual vertex, crossing edge) pairs, of
   ``|d_e - mean_patch(d)|`` with ``d_e = |u_e - v|``. (FlexiCubes' optional penalties on the
   raw weights and on SDF sign flips are left to the caller.)

Boundary: only grid edges with four cubes inside the grid produce quads, so the mesh is closed
exactly when no grid edge on the outer faces of the grid has a sign change (``open_edges``
counts those). For a field that is solid up to the grid border (a height field) make the
outer corner layer positive first (``ZSDF.evaluate_grid(..., close_boundary=True)``, or
:func:`close_boundary`). Every dual edge then has exactly two faces (``trimesh``
``is_watertight``); see ``fc_tables`` for the one configuration family where a dual vertex
can be non-manifold.

Threads: Warp has one active tape per process, so tiles optimised in two threads pass their
own ``tape=`` to :meth:`FlexiCubes.extract` and ``ZSDF.evaluate_grid`` instead of entering
``with tape:``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import warp as wp

from o2g_warp import warp_util
from o2g_warp.errors import InputError
from o2g_warp.geometry import fc_tables
from o2g_warp.kernels import flexicubes as kf


@dataclass
class FlexiMesh:
    """One extracted mesh in the tile's normalised frame.

    Attributes:
        vertices: ``(n,)`` ``wp.vec3``, requires_grad; the dual vertices first
            (``num_dual``), then (training mode) one split vertex per quad.
        triangles: ``(3 m,)`` int32 vertex indices, CCW seen from outside (+s side).
        reg: ``(1,)`` float, the FlexiCubes regulariser L_dev (a mean), requires_grad.
        num_vertices: ``n``.
        num_triangles: ``m``.
        num_dual: Number of dual vertices.
        quads: ``(q,)`` ``wp.vec4i`` dual-vertex indices of each quad (CCW from outside).
        sdf: The ``((res + 1)^3,)`` SDF it was extracted from (for :attr:`open_edges`).
        extra: ``active_cubes`` (count), ``active`` (``(A,)`` int32 ids of the cubes with a
            sign change, ascending), ``pairs`` (count of (dual vertex, crossing edge) pairs),
            ``pair_cube`` / ``pair_vert`` (``(pairs,)`` int32: cube and dual vertex of each),
            ``quad_cubes`` (``(q,)`` ``wp.vec4i``: the four cubes of each quad).
    """

    vertices: wp.array
    triangles: wp.array
    reg: wp.array
    num_vertices: int
    num_triangles: int
    num_dual: int = 0
    quads: wp.array | None = None
    sdf: wp.array | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    _open_edges: int | None = field(default=None, repr=False)

    @property
    def open_edges(self) -> int:
        """Sign changes on grid edges of the outer faces (0 = closed mesh), counted on first
        use (a pass over the grid that an optimisation step does not need).
        """
        if self._open_edges is None:
            n = 0
            if self.sdf is not None:
                res = round(self.sdf.shape[0] ** (1.0 / 3.0)) - 1
                n = open_edge_count(self.sdf.numpy(), res)
            self._open_edges = n
        return self._open_edges

    def to_numpy(self) -> tuple[np.ndarray, np.ndarray]:
        """Vertices ``(n, 3)`` float64 and faces ``(m, 3)`` int32 as NumPy arrays."""
        v = self.vertices.numpy().astype(np.float64).reshape(-1, 3)
        f = self.triangles.numpy().astype(np.int32).reshape(-1, 3)
        return v, f


def open_edge_count(sdf: np.ndarray, res: int) -> int:
    """Sign changes (``s < 0`` vs ``s >= 0``) on grid edges lying on the grid's outer faces.

    Args:
        sdf: ``((res + 1)^3,)`` SDF values.
        res: Cubes per axis.

    Returns:
        Number of such edges; 0 means the extracted mesh is closed.
    """
    inside = np.asarray(sdf).reshape(res + 1, res + 1, res + 1) < 0.0
    n = 0
    for axis in range(3):
        o1, o2 = [a for a in range(3) if a != axis]
        for side in (0, res):
            plane = np.take(inside, side, axis=o1)  # axes: remaining in order
            ax = axis if axis < o1 else axis - 1
            n += int(np.count_nonzero(np.diff(plane, axis=ax)))
        for side in (0, res):
            plane = np.take(inside, side, axis=o2)
            ax = axis if axis < o2 else axis - 1
            oo = o1 if o1 < o2 else o1 - 1
            ch = np.diff(plane, axis=ax)
            inner = np.take(ch, np.arange(1, res), axis=oo)
            n += int(np.count_nonzero(inner))
    return n


def close_boundary(sdf: wp.array, res: int) -> None:
    """Set the outer layer of corners to +1 in place (no gradient through those values)."""
    a = sdf.numpy().reshape(res + 1, res + 1, res + 1).copy()
    for axis in range(3):
        for side in (0, -1):
            idx: list[Any] = [slice(None)] * 3
            idx[axis] = side
            a[tuple(idx)] = 1.0
    sdf.assign(a.ravel())


class FlexiCubes:
    """FlexiCubes extractor for a fixed grid resolution.

    Args:
        res: Cubes per axis (the SDF has ``(res + 1)^3`` corner values).
        device: Warp device; ``None`` = ``warp_util.device()``.
    """

    def __init__(self, res: int, device: Any = None) -> None:
        if res < 2:
            raise ValueError(f"res must be >= 2, got {res}")
        self.res = int(res)
        self.device = warp_util.init() if device is None else device
        t = fc_tables.build_tables()
        d = self.device
        self._edge_patch = wp.array(t.edge_patch, dtype=wp.int32, device=d)
        self._num_patches = wp.array(t.num_patches, dtype=wp.int32, device=d)
        crossing = (t.edge_patch >= 0).sum(axis=1).astype(np.int32)
        self._crossing_count = wp.array(crossing, dtype=wp.int32, device=d)
        n = self.res ** 3
        # dense per cube, written and read only at active cubes (never cleared)
        self._config = wp.empty(n, dtype=wp.int32, device=d)
        self._vert_offset = wp.empty(n, dtype=wp.int32, device=d)
        self._dummy12 = wp.zeros((1, 12), dtype=float, device=d)
        self._dummy8 = wp.zeros((1, 8), dtype=float, device=d)
        self._dummy20 = wp.zeros((1, 20), dtype=float, device=d)
        self._dummy1 = wp.zeros(1, dtype=float, device=d)
        self.last_timings: dict[str, float] = {}

    def _check(self, sdf: wp.array, beta: wp.array | None, alpha: wp.array | None,
               gamma: wp.array | None) -> None:
        r1 = self.res + 1
        n = self.res ** 3
        if sdf.ndim != 1 or sdf.shape[0] != r1 ** 3:
            raise InputError(None, f"sdf must have shape ({r1 ** 3},) for res {self.res}, "
                                   f"got {sdf.shape}")
        if beta is not None and tuple(beta.shape) != (n, 12):
            raise InputError(None, f"beta must have shape ({n}, 12), got {beta.shape}")
        if alpha is not None and tuple(alpha.shape) != (n, 8):
            raise InputError(None, f"alpha must have shape ({n}, 8), got {alpha.shape}")
        if gamma is not None and tuple(gamma.shape) != (n,):
            raise InputError(None, f"gamma must have shape ({n},), got {gamma.shape}")

    def extract(self, sdf: wp.array, beta: wp.array | None = None,
                alpha: wp.array | None = None, gamma: wp.array | None = None,
                training: bool = True, tape: wp.Tape | None = None,
                list_pairs: bool = True) -> FlexiMesh:
        """Extract the mesh of the zero level set.

        Args:
            sdf: ``((res + 1)^3,)`` float SDF (negative inside), flat index
                ``(i (res + 1) + j)(res + 1) + k``.
            beta: ``(res^3, 12)`` raw edge weights or ``None`` (neutral).
            alpha: ``(res^3, 8)`` raw corner weights or ``None`` (neutral).
            gamma: ``(res^3,)`` raw quad-split weights or ``None`` (neutral).
            training: Four triangles per quad around a differentiable split vertex (True)
                or two triangles along the gamma-chosen diagonal (False).
            tape: Record on this tape instead of the active one (for threads: Warp has one
                active tape per process).
            list_pairs: List the (cube, edge, dual vertex) pairs in ``extra`` (an
                optimisation step does not need them).

        Returns:
            The mesh; its vertex positions and ``reg`` are recorded on the active tape, so
            ``tape.backward`` reaches ``sdf``, ``beta``, ``alpha`` and ``gamma`` (those with
            ``requires_grad``).
        """
        self._check(sdf, beta, alpha, gamma)
        d = self.device
        res = self.res
        tm = _lap_timer(self.last_timings)
        words = (res + 1 + 31) // 32
        bits = wp.empty(((res + 1) ** 2, words), dtype=wp.uint32, device=d)
        bad = wp.zeros(1, dtype=wp.int32, device=d)
        wp.launch(kf.sign_bits, dim=(res + 1) ** 2, inputs=[sdf, res, words],
                  outputs=[bits, bad], device=d, record_tape=False)
        nbad = int(bad.numpy()[0])
        if nbad:
            raise InputError(None, f"sdf has {nbad} NaN or infinite values")
        counts = wp.empty(res * res, dtype=wp.vec3i, device=d)
        wp.launch(kf.count_columns, dim=res * res,
                  inputs=[bits, res, words, self._num_patches, self._crossing_count],
                  outputs=[counts], device=d, record_tape=False)
        cnt = counts.numpy().astype(np.int64)
        tot = cnt.sum(axis=0)
        n_active, num_dual, pairs = int(tot[0]), int(tot[1]), int(tot[2])
        tm("classify")

        grad_v = bool(sdf.requires_grad
                      or any(w is not None and w.requires_grad for w in (beta, alpha, gamma)))
        reg = wp.zeros(1, dtype=float, device=d, requires_grad=grad_v)
        if n_active == 0:
            empty_v = wp.zeros(0, dtype=wp.vec3, device=d, requires_grad=grad_v)
            return FlexiMesh(vertices=empty_v, triangles=wp.zeros(0, dtype=wp.int32, device=d),
                             reg=reg, num_vertices=0, num_triangles=0,
                             sdf=sdf)
        offs = np.zeros_like(cnt)
        np.cumsum(cnt[:-1], axis=0, out=offs[1:])
        offs[cnt[:, 0] == 0] = -1  # columns without active cubes are skipped
        offsets = wp.array(offs.astype(np.int32), dtype=wp.vec3i, device=d)
        active = wp.empty(n_active, dtype=wp.int32, device=d)
        n_pairs, n_dual = (pairs, num_dual) if list_pairs else (0, 0)
        pair_cube = wp.empty(n_pairs, dtype=wp.int32, device=d)
        pair_edge = wp.empty(n_pairs, dtype=wp.int32, device=d)
        pair_vert = wp.empty(n_pairs, dtype=wp.int32, device=d)
        vert_edges = wp.empty(n_dual, dtype=float, device=d)
        active_config = wp.empty(n_active, dtype=wp.int32, device=d)
        active_voff = wp.empty(n_active, dtype=wp.int32, device=d)
        wp.launch(kf.emit_columns, dim=res * res,
                  inputs=[bits, res, words, self._num_patches, self._edge_patch, offsets],
                  outputs=[active, self._config, self._vert_offset, pair_cube, pair_edge,
                           pair_vert, vert_edges, active_config, active_voff,
                           int(list_pairs)], device=d,
                  record_tape=False)
        quad_count = wp.empty(n_active, dtype=wp.int32, device=d)
        wp.launch(kf.count_quads, dim=n_active, inputs=[active, self._config, res],
                  outputs=[quad_count], device=d, record_tape=False)
        qc = quad_count.numpy()
        nq = int(qc.sum())
        quad_offset = wp.array(np.concatenate([[0], np.cumsum(qc)[:-1]]).astype(np.int32),
                               dtype=wp.int32, device=d)
        quads = wp.empty(nq, dtype=wp.vec4i, device=d)
        quad_cubes = wp.empty(nq, dtype=wp.vec4i, device=d)
        wp.launch(kf.write_quads, dim=n_active,
                  inputs=[active, self._config, sdf, res, quad_offset, self._vert_offset,
                          self._edge_patch], outputs=[quads, quad_cubes], device=d,
                  record_tape=False)
        tm("topology")

        n_verts = num_dual + (nq if training else 0)
        # every dual vertex belongs to one cube's patch and every split vertex to one quad
        vertices = wp.empty(n_verts, dtype=wp.vec3, device=d, requires_grad=grad_v)
        beta_a = beta if beta is not None else self._dummy12
        alpha_a = alpha if alpha is not None else self._dummy8
        # tanh of the cubes' raw alpha and beta, written by the forward pass for the adjoint
        tanh_w = (wp.empty((n_active, 20), dtype=float, device=d)
                  if beta is not None or alpha is not None else self._dummy20)
        args = [sdf, res, active, active_config, active_voff, self._edge_patch, beta_a,
                int(beta is not None), alpha_a, int(alpha is not None), 1.0 / max(pairs, 1),
                tanh_w]
        wp.launch(kf.cube_positions, dim=n_active, inputs=args, outputs=[vertices, reg],
                  device=d, record_tape=False)
        rec = warp_util.active_tape() if tape is None else tape
        if grad_v and rec is not None:
            def backward() -> None:
                grads = [sdf.grad if sdf.requires_grad else self._dummy1,
                         beta.grad if beta is not None and beta.requires_grad else self._dummy12,
                         alpha.grad if alpha is not None and alpha.requires_grad
                         else self._dummy8]
                wants = [int(sdf.requires_grad),
                         int(beta is not None and beta.requires_grad),
                         int(alpha is not None and alpha.requires_grad)]
                wp.launch(kf.cube_positions_backward, dim=n_active,
                          inputs=[*args, vertices, vertices.grad, reg.grad, *grads, *wants],
                          device=d, record_tape=False)

            rec.record_func(backward, [x for x in (sdf, beta, alpha, vertices, reg)
                                       if x is not None and x.requires_grad])
        gam = gamma if gamma is not None else self._dummy1
        if training:
            tris = wp.empty(12 * nq, dtype=wp.int32, device=d)
            if nq:
                qargs = [vertices, quads, quad_cubes, gam, int(gamma is not None), num_dual]
                wp.launch(kf.quad_centres, dim=nq, inputs=qargs, outputs=[vertices], device=d,
                          record_tape=False)
                if grad_v and rec is not None:
                    gamma_grad = (gamma.grad if gamma is not None and gamma.requires_grad
                                  else None)

                    def backward_centres() -> None:
                        wp.launch(kf.quad_centres_backward, dim=nq,
                                  inputs=[*qargs, int(gamma_grad is not None), vertices.grad,
                                          self._dummy1 if gamma_grad is None else gamma_grad],
                                  device=d, record_tape=False)

                    rec.record_func(backward_centres, [x for x in (vertices, gamma)
                                                       if x is not None and x.requires_grad])
                wp.launch(kf.split_quads_train, dim=nq, inputs=[quads, num_dual],
                          outputs=[tris], device=d, record_tape=False)
            n_tris = 4 * nq
        else:
            tris = wp.empty(6 * nq, dtype=wp.int32, device=d)
            if nq:
                wp.launch(kf.split_quads_infer, dim=nq,
                          inputs=[quads, quad_cubes, gam, int(gamma is not None)],
                          outputs=[tris], device=d, record_tape=False)
            n_tris = 2 * nq
        tm("positions")
        return FlexiMesh(vertices=vertices, triangles=tris, reg=reg, num_vertices=n_verts,
                         num_triangles=n_tris, num_dual=num_dual, quads=quads,
                         sdf=sdf,
                         extra={"active_cubes": n_active, "active": active,
                                "pairs": pairs, "quad_cubes": quad_cubes,
                                **({"pair_cube": pair_cube, "pair_vert": pair_vert,
                                    "pair_edge": pair_edge, "vert_edges": vert_edges}
                                   if list_pairs else {})})


def _lap_timer(laps: dict[str, float]) -> Any:
    """A lap timer: ``t(name)`` stores the seconds since the previous lap in ``laps``."""
    laps.clear()
    last = [time.perf_counter()]

    def lap(name: str) -> None:
        now = time.perf_counter()
        laps[name] = now - last[0]
        last[0] = now

    return lap
