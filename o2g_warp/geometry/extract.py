"""Mesh extraction from SDF grid values: FlexiCubes (the method) or marching cubes (ablation).

Both wrappers take the SDF on the (res+1)^3 corners of the tile grid over [-1, 1]^3 (flat
index ``(i*(res+1)+j)*(res+1)+k``, corner (i, j, k) at ``-1 + 2*(i, j, k)/res``) and return
an :class:`ExtractedMesh` in normalised coordinates whose vertices are differentiable w.r.t.
the SDF values when called under a ``wp.Tape``. Marching cubes uses Warp's
``IsoSurfaceMarchingCubes``, whose vertices are the lerp along crossing edges (differentiable;
the topology is not) and which has no regulariser (``reg`` is zero).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import warp as wp

from o2g_warp import warp_util
from o2g_warp.kernels import flexicubes as kf


@dataclass
class ExtractedMesh:
    """A triangle mesh on Warp arrays.

    Attributes:
        vertices: (V,) wp.vec3, normalised coordinates.
        triangles: (3F,) wp.int32 vertex indices.
        reg: (1,) float regulariser of the extraction (zero for marching cubes).
        cubes: (K,) int32 cubes whose weights the mesh depends on (FlexiCubes), or None.
        touched: (A,) int32 cubes whose weight gradients a backward pass can write (the
            active cubes, a superset of ``cubes``), or None.
        in_cubes: (A,) int32, 1 where ``touched[t]`` is one of ``cubes``, or None.
    """

    vertices: wp.array
    triangles: wp.array
    reg: wp.array
    cubes: wp.array | None = None
    touched: wp.array | None = None
    in_cubes: wp.array | None = None

    @property
    def num_vertices(self) -> int:
        """V."""
        return int(self.vertices.shape[0])

    @property
    def num_triangles(self) -> int:
        """F."""
        return int(self.triangles.shape[0]) // 3

    def to_numpy(self) -> tuple[np.ndarray, np.ndarray]:
        """``(vertices (V, 3) float32, faces (F, 3) int32)``."""
        return (self.vertices.numpy().reshape(-1, 3),
                self.triangles.numpy().reshape(-1, 3).astype(np.int32))


class MarchingCubesExtractor:
    """Marching cubes on the corner grid (Warp's built-in, differentiable vertex positions).

    Args:
        res: Cubes per axis.
        lower: World of corner (0, 0, 0) (default (-1, -1, -1)).
        upper: World of corner (res, res, res) (default (1, 1, 1)).
    """

    def __init__(self, res: int, lower: tuple[float, float, float] = (-1.0, -1.0, -1.0),
                 upper: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> None:
        self.res = int(res)
        self.lower = lower
        self.upper = upper

    def extract(self, sdf: wp.array, **_: Any) -> ExtractedMesh:
        """Extract the zero level set.

        Args:
            sdf: ((res+1)^3,) float corner values (flat, see module docstring).

        Returns:
            The mesh (``reg`` zero).
        """
        from warp.geometry import IsoSurfaceMarchingCubes

        n = self.res + 1
        field = sdf.reshape((n, n, n))
        verts, tris = IsoSurfaceMarchingCubes.extract(field, 0.0, lower=self.lower,
                                                      upper=self.upper)
        reg = wp.zeros(1, dtype=float, device=warp_util.device(),
                       requires_grad=bool(sdf.requires_grad))
        return ExtractedMesh(verts, tris, reg)


class FlexiCubesExtractor:
    """FlexiCubes (per-cube weights, regulariser) through :mod:`o2g_warp.geometry.flexicubes`.

    Args:
        res: Cubes per axis.
    """

    def __init__(self, res: int) -> None:
        from o2g_warp.geometry.flexicubes import FlexiCubes

        self.res = int(res)
        self._fc = FlexiCubes(self.res)
        self._mark: wp.array | None = None

    def extract(self, sdf: wp.array, beta: wp.array | None = None,
                alpha: wp.array | None = None, gamma: wp.array | None = None,
                training: bool = True) -> ExtractedMesh:
        """Extract the zero level set with optional learnable weights.

        Args:
            sdf: ((res+1)^3,) corner values.
            beta: (res^3, 12) edge weights or None.
            alpha: (res^3, 8) corner weights or None.
            gamma: (res^3,) quad-split weights or None.
            training: Passed to FlexiCubes (regulariser and training-mode splitting).

        Returns:
            The mesh with FlexiCubes' regulariser.
        """
        m = self._fc.extract(sdf, beta=beta, alpha=alpha, gamma=gamma, training=training,
                             list_pairs=False)
        qc = m.extra.get("quad_cubes")
        cubes = in_cubes = None
        active = m.extra.get("active")
        dev = warp_util.device()
        if qc is not None and active is not None:
            # the quads' cubes marked on a res^3 scratch kept zero between calls
            if self._mark is None:
                self._mark = wp.zeros(self.res**3, dtype=wp.int32, device=dev)
            counts = wp.zeros(2, dtype=wp.int32, device=dev)
            marked = wp.empty(active.shape[0], dtype=wp.int32, device=dev)
            if qc.shape[0] > 0:
                wp.launch(kf.mark_quad_cubes, dim=qc.shape[0], inputs=[qc],
                          outputs=[self._mark, counts], device=dev, record_tape=False)
            if active.shape[0] > 0:
                wp.launch(kf.gather_marks, dim=active.shape[0], inputs=[active],
                          outputs=[self._mark, marked, counts], device=dev, record_tape=False)
            n_marked, n_in = (int(x) for x in counts.numpy())
            if n_marked == n_in:
                in_cubes = marked
                act = active.numpy()
                cubes = wp.array(act[marked.numpy() != 0], dtype=wp.int32, device=dev)
            else:  # a quad's cube without a sign change (not seen on closed grids)
                self._mark.zero_()
        if qc is not None and cubes is None:
            q = qc.numpy().reshape(-1)
            cubes = wp.array(np.unique(q[q >= 0]).astype(np.int32), dtype=wp.int32, device=dev)
        return ExtractedMesh(m.vertices, m.triangles, m.reg, cubes, active, in_cubes)


def make_extractor(kind: str, res: int) -> MarchingCubesExtractor | FlexiCubesExtractor:
    """Extractor by name ("flexicubes" or "mc")."""
    if kind == "mc":
        return MarchingCubesExtractor(res)
    if kind == "flexicubes":
        return FlexiCubesExtractor(res)
    raise ValueError(f"unknown extractor {kind!r}; known: flexicubes, mc")
