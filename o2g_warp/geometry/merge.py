"""One watertight world-space mesh from the optimised tiles, with no seams.

Scheme (tested in ``tests/test_geometry_merge.py``): the tiles' Z-SDFs are blended into one
global field with a partition of unity and the surface is extracted once on a global grid.

- Weights: tile t has ``w_t(x, y) = r_x(x) r_y(y)``; along each axis ``r`` is 1 on the core
  shrunk by the overlap margin m, falls linearly to 0 across ``[edge - m, edge + m]`` and
  stays 1 up to the scene border where the tile has no neighbour. Neighbouring ramps sum
  to one, so the weights are a partition of unity and the field is continuous across tiles.
- Every tile uses the same z normalisation (the scene's padded z range) and the same cell
  size, so the tiles' SDF values are comparable and their blend is still monotone in z.
- The global grid has the tiles' extraction spacing; one layer of air (+1) is padded on
  every side, so the solid under the surface is closed and marching cubes gives a
  watertight mesh (flat bottom at the padded floor, vertical skirts at the scene border).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import warp as wp

from o2g_warp import warp_util
from o2g_warp.geometry.tiles import TileSpec


@dataclass
class MergedMesh:
    """The merged mesh.

    Attributes:
        vertices: (V, 3) float64 world metres.
        faces: (F, 3) int32.
        face_tile: (F,) int32 index (into the tile list) of the tile whose core holds each
            face's centroid.
        grid_shape: (nx, ny, nz) corner counts of the global grid (before padding).
        is_bottom: (F,) bool, faces of the (invisible) bottom cap.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_tile: np.ndarray
    grid_shape: tuple[int, int, int]
    is_bottom: np.ndarray | None = None

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The mesh as arrays (the result of an array task): the attributes by name,
        ``grid_shape`` (3,) int64 and ``is_bottom`` empty when there is none.
        """
        return {"vertices": self.vertices, "faces": self.faces, "face_tile": self.face_tile,
                "grid_shape": np.asarray(self.grid_shape, np.int64),
                "is_bottom": (np.zeros(0, bool) if self.is_bottom is None else self.is_bottom)}

    @staticmethod
    def from_arrays(d: dict[str, np.ndarray]) -> MergedMesh:
        """Inverse of :meth:`to_arrays`."""
        bottom = d["is_bottom"]
        return MergedMesh(d["vertices"], d["faces"], d["face_tile"],
                          tuple(int(x) for x in d["grid_shape"]),  # type: ignore[arg-type]
                          bottom if len(bottom) else None)


def _ramp(x: np.ndarray, lo: float, hi: float, m: float, open_lo: bool,
          open_hi: bool) -> np.ndarray:
    """1D partition-of-unity weight of one tile's core [lo, hi] with margin m."""
    w = np.ones_like(x)
    if m <= 0.0:
        inside = np.ones_like(x, dtype=bool)
        if not open_lo:
            inside &= x >= lo
        if not open_hi:
            inside &= x < hi
        return inside.astype(np.float64)
    if not open_lo:
        w = np.minimum(w, np.clip((x - (lo - m)) / (2 * m), 0.0, 1.0))
    if not open_hi:
        w = np.minimum(w, np.clip(((hi + m) - x) / (2 * m), 0.0, 1.0))
    return w


def tile_weights(tiles: Sequence[TileSpec], x: np.ndarray, y: np.ndarray,
                 n: int) -> np.ndarray:
    """Blend weights of every tile on the xy grid.

    Args:
        tiles: Tiles of an n x n split.
        x: (A,) x coordinates (metres).
        y: (B,) y coordinates.
        n: Tiles per axis.

    Returns:
        (T, A, B) float64 weights that sum to one at every (x, y).
    """
    out = np.zeros((len(tiles), len(x), len(y)))
    for t, s in enumerate(tiles):
        mx = s.core[0] - s.box.lo[0]
        my = s.core[1] - s.box.lo[1]
        wx = _ramp(x, s.core[0], s.core[2], mx, s.ix == 0, s.ix == n - 1)
        wy = _ramp(y, s.core[1], s.core[3], my, s.iy == 0, s.iy == n - 1)
        out[t] = wx[:, None] * wy[None, :]
    return out


def global_field(tiles: Sequence[TileSpec], heights: Sequence[np.ndarray], k: float,
                 res: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The blended Z-SDF on the global grid.

    Args:
        tiles: The n x n tiles.
        heights: (G, G) optimised heights per tile (normalised).
        k: Z-SDF sharpness.
        res: Cubes per axis of one tile's box (sets the spacing).
        n: Tiles per axis.

    Returns:
        ``(field (nx, ny, nz) float32, x (nx,), y (ny,), z (nz,))`` world coordinates.
    """
    from o2g_warp.geometry.zsdf import ZSDF

    warp_util.init()
    device = warp_util.device()
    b0 = tiles[0].box
    dx = (b0.hi[0] - b0.lo[0]) / res
    dy = (b0.hi[1] - b0.lo[1]) / res
    xmin = min(s.core[0] for s in tiles)
    xmax = max(s.core[2] for s in tiles)
    ymin = min(s.core[1] for s in tiles)
    ymax = max(s.core[3] for s in tiles)
    nx = int(np.ceil((xmax - xmin) / dx - 1e-9)) + 1
    ny = int(np.ceil((ymax - ymin) / dy - 1e-9)) + 1
    x = np.linspace(xmin, xmax, nx)
    y = np.linspace(ymin, ymax, ny)
    z = np.linspace(b0.lo[2], b0.hi[2], res + 1)
    w = tile_weights(tiles, x, y, n)
    field = np.zeros((nx, ny, res + 1), np.float64)
    for t, (s, h) in enumerate(zip(tiles, heights, strict=True)):
        ia, ib = np.nonzero(w[t] > 0.0)
        if ia.size == 0:
            continue
        zs = ZSDF(grid_res=h.shape[0], k=k)
        hw = wp.array(np.ascontiguousarray(h, np.float32), dtype=float, device=device)
        pts = np.empty((ia.size, res + 1, 3), np.float64)
        pts[..., 0] = x[ia][:, None]
        pts[..., 1] = y[ib][:, None]
        pts[..., 2] = z[None, :]
        pn = s.box.normalise(pts.reshape(-1, 3)).astype(np.float32)
        vals = zs.evaluate_points(hw, wp.array(pn, dtype=wp.vec3, device=device)).numpy()
        field[ia, ib, :] += w[t][ia, ib][:, None] * vals.reshape(ia.size, res + 1)
    return field.astype(np.float32), x, y, z


def extract_closed(field: np.ndarray, x: np.ndarray, y: np.ndarray,
                   z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of the field padded with one layer of air: a watertight mesh.

    The field's lowest z layer is made solid, so the solid always has a flat floor.

    Args:
        field: (nx, ny, nz) SDF, negative inside.
        x: (nx,) uniform world x of the nodes; y, z likewise.
        y: (ny,) world y.
        z: (nz,) world z.

    Returns:
        ``(vertices (V, 3) float64 world, faces (F, 3) int32)``.
    """
    from warp.geometry import IsoSurfaceMarchingCubes

    warp_util.init()
    pad = np.pad(field.astype(np.float32), 1, constant_values=1.0)
    # The lowest layer is the floor of the solid: solid everywhere (a surface that dips below
    # the padded z range is cut there), so the bottom cap is one rectangle.
    pad[1:-1, 1:-1, 1] = np.minimum(pad[1:-1, 1:-1, 1], -1.0)
    d = [a[1] - a[0] for a in (x, y, z)]
    lo = (float(x[0] - d[0]), float(y[0] - d[1]), float(z[0] - d[2]))
    hi = (float(x[-1] + d[0]), float(y[-1] + d[1]), float(z[-1] + d[2]))
    fw = wp.array3d(pad, dtype=float, device=warp_util.device())
    verts, tris = IsoSurfaceMarchingCubes.extract(fw, 0.0, lower=lo, upper=hi)
    v = verts.numpy().astype(np.float64)
    f = tris.numpy().reshape(-1, 3).astype(np.int32)
    return v, f


def face_tiles(vertices: np.ndarray, faces: np.ndarray, tiles: Sequence[TileSpec],
               n: int) -> np.ndarray:
    """Index of the tile whose core holds each face's centroid (border faces clamp in).

    Args:
        vertices: (V, 3) world vertices.
        faces: (F, 3) indices.
        tiles: The n x n tiles, x-major (index ``ix * n + iy``).
        n: Tiles per axis.

    Returns:
        (F,) int32.
    """
    c = vertices[faces].mean(1)
    x0 = min(s.core[0] for s in tiles)
    y0 = min(s.core[1] for s in tiles)
    sx = tiles[0].core[2] - tiles[0].core[0]
    sy = tiles[0].core[3] - tiles[0].core[1]
    ix = np.clip(np.floor((c[:, 0] - x0) / sx), 0, n - 1).astype(np.int64)
    iy = np.clip(np.floor((c[:, 1] - y0) / sy), 0, n - 1).astype(np.int64)
    lookup = {(s.ix, s.iy): t for t, s in enumerate(tiles)}
    table = np.array([[lookup[(i, j)] for j in range(n)] for i in range(n)], np.int32)
    return table[ix, iy]


def merge_tiles(tiles: Sequence[TileSpec], heights: Sequence[np.ndarray], k: float, res: int,
                n: int, decimate: bool = True, flat_tol: float = 0.0) -> MergedMesh:
    """Blend the tiles' fields and extract one watertight world mesh.

    Args:
        tiles: The n x n tiles.
        heights: Optimised (G, G) heights per tile.
        k: Z-SDF sharpness.
        res: Cubes per axis of a tile box in the global grid.
        n: Tiles per axis.
        decimate: Replace the flat bottom cap by a fan (:func:`decimate_bottom`).
        flat_tol: Decimate flat regions within this error (metres, :func:`decimate_flat`);
            0 = off.

    Returns:
        The :class:`MergedMesh`.
    """
    if len(tiles) != n * n or len(heights) != n * n:
        raise ValueError(f"expected {n * n} tiles, got {len(tiles)} specs / {len(heights)} grids")
    for s, h in zip(tiles, heights, strict=True):
        if not np.all(np.isfinite(h)):
            raise ValueError(f"tile {s.tid}: heights contain NaN or Inf")
    field, x, y, z = global_field(tiles, heights, k, res, n)
    v, f = extract_closed(field, x, y, z)
    bottom = np.zeros(len(f), bool)
    if decimate:
        v, f, bottom = decimate_bottom(v, f)
    if flat_tol > 0.0:
        v, f = decimate_flat(v, f, flat_tol)
        bottom = bottom_faces(v, f) if decimate else np.zeros(len(f), bool)
    return MergedMesh(v, f, face_tiles(v, f, tiles, n), field.shape, bottom)


def bottom_faces(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) bool: faces of the flat bottom cap (all corners on the lowest level, facing down)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    tol = 1e-3 * max(1.0, float(np.ptp(v[:, 2])))
    on = np.abs(v[:, 2] - v[:, 2].min()) <= tol
    nrm = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return on[f].all(1) & (nrm[:, 2] < 0)  # type: ignore[no-any-return]


def decimate_flat(vertices: np.ndarray, faces: np.ndarray,
                  tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge the many small triangles of flat regions (roofs, ground, facades) into few.

    Quadric edge collapses (``pyfqmr``'s lossless mode) that are only taken while a
    collapse's quadric error, the sum of squared distances to the planes of the faces around
    it, stays below ``tol^2``: planar regions are decimated, curved and stepped parts keep
    their triangles, and the surface moves by about ``tol`` at most
    (``tests/test_geometry_merge.py`` measures it). The mesh is kept as it is when the result
    is not watertight.

    Args:
        vertices: (V, 3) world vertices (metres).
        faces: (F, 3) faces of a closed mesh.
        tol: Error bound (metres, > 0).

    Returns:
        ``(vertices (V', 3) float64, faces (F', 3) int32)``.

    Raises:
        ImportError: When ``pyfqmr`` is not installed.
    """
    import trimesh

    try:
        import pyfqmr
    except ImportError as e:
        raise ImportError("geometry flat_tol_m > 0 needs the pyfqmr package "
                          "(pip install pyfqmr)") from e
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int32)
    simp = pyfqmr.Simplify()
    simp.setMesh(v, f)
    simp.simplify_mesh_lossless(verbose=False, epsilon=float(tol) ** 2)
    v2, f2, _ = simp.getMesh()
    if len(f2) == 0 or not trimesh.Trimesh(v2, f2, process=False).is_watertight:
        return v, f
    return np.asarray(v2, np.float64), np.asarray(f2, np.int32)


def decimate_bottom(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                       np.ndarray]:
    """Replace the flat bottom cap of a closed merged mesh by a fan over its outline.

    The cap closes the solid at the padded floor with two triangles per grid cell (a third of
    all faces, never seen). Its outline is the loop of edges it shares with the skirts; a fan
    from the outline's centre keeps exactly those edges, so the mesh stays watertight. The
    cap is left as it is when its outline is not one convex loop.

    Args:
        vertices: (V, 3) world vertices.
        faces: (F, 3) faces of a closed mesh.

    Returns:
        ``(vertices, faces, is_bottom (F',) bool)`` with unused vertices dropped.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    zmin = v[:, 2].min()
    # The cap's heights scatter by float32 rounding of the edge interpolation (~1e-5 of the
    # range); the next vertex layer lies half a grid cell higher.
    tol = 1e-3 * max(1.0, float(np.ptp(v[:, 2])))
    on = np.abs(v[:, 2] - zmin) <= tol
    nrm = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    cap = on[f].all(1) & (nrm[:, 2] < 0)
    keep_all = (v, f.astype(np.int32), cap)
    if cap.sum() < 4:
        return keep_all
    # Directed boundary half-edges of the cap: those whose twin is not in the cap.
    he = np.concatenate([f[cap][:, [0, 1]], f[cap][:, [1, 2]], f[cap][:, [2, 0]]])
    key = he[:, 0] * len(v) + he[:, 1]
    twin = he[:, 1] * len(v) + he[:, 0]
    border = he[~np.isin(twin, key)]
    nxt = dict(zip(border[:, 0].tolist(), border[:, 1].tolist(), strict=True))
    if len(nxt) != len(border):
        return keep_all
    start = int(border[0, 0])
    loop = [start]
    while True:
        n = nxt.get(loop[-1])
        if n is None:
            return keep_all
        if n == start:
            break
        loop.append(n)
        if len(loop) > len(border):
            return keep_all
    if len(loop) != len(border):
        return keep_all
    p = v[loop, :2]
    d1 = np.roll(p, -1, 0) - p
    d2 = np.roll(p, -2, 0) - np.roll(p, -1, 0)
    turn = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    scale = float(np.ptp(p, axis=0).max())
    if not ((turn <= 1e-9 * scale**2).all() or (turn >= -1e-9 * scale**2).all()):
        return keep_all
    centre = np.array([*p.mean(0), zmin])
    c = len(v)
    ring = np.asarray(loop)
    # The loop runs along the cap's own half-edges, so (a, b, centre) keeps the cap's winding.
    fan = np.stack([ring, np.roll(ring, -1), np.full(len(ring), c)], 1)
    f2 = np.concatenate([f[~cap], fan])
    v2 = np.vstack([v, centre])
    used, inv = np.unique(f2, return_inverse=True)
    is_bottom = np.concatenate([np.zeros((~cap).sum(), bool), np.ones(len(fan), bool)])
    return v2[used], inv.reshape(-1, 3).astype(np.int32), is_bottom


def merge_arrays(boxes: np.ndarray, cores: np.ndarray, grid_pos: np.ndarray,
                 heights: np.ndarray, k: np.ndarray, res: np.ndarray, n: np.ndarray,
                 decimate: np.ndarray, flat_tol: np.ndarray | None = None,
                 ) -> dict[str, np.ndarray]:
    """:func:`merge_tiles` with array arguments and results (an engine array task).

    Args:
        boxes: (T, 6) tile boxes (:meth:`TileSpec.to_arrays`, like ``cores`` and
            ``grid_pos``).
        cores: (T, 4) tile core areas.
        grid_pos: (T, 2) tile grid positions (ix, iy).
        heights: (T, G, G) optimised heights.
        k: Sharpness of the Z-SDF.
        res: Cubes per axis and tile of the merged extraction.
        n: Tiles per axis.
        decimate: Whether to decimate the bottom cap.
        flat_tol: Error bound of the flat-region decimation (metres; absent or 0 = off).

    Returns:
        :meth:`MergedMesh.to_arrays` of the merged mesh.
    """
    m = merge_tiles(TileSpec.from_arrays(boxes, cores, grid_pos), list(heights), float(k),
                    int(res), int(n), bool(decimate),
                    0.0 if flat_tol is None else float(flat_tol))
    return m.to_arrays()
