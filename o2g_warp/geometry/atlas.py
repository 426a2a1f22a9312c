"""UV atlas of the merged mesh with xatlas, charted per tile in parallel and packed once.

xatlas charts 200k triangles in about 90 s on one core; charting is per connected region,
so the mesh is cut along tile borders (``face_tile``), each sub-mesh is charted and packed
by xatlas in its own process at one common texel density, and the sub-atlases (rectangles
in texels) are then shelf-packed into one square atlas.

Faces marked hidden (the merged mesh's bottom cap) are not charted: their UVs are all (0, 0),
so they take no texture space.

UV convention: (0, 0) is the bottom-left corner of the texture image and v grows upward
(OBJ / glTF-flipped): texel row = ``(1 - v) * height``, column = ``u * width``.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context

import numpy as np

from o2g_warp.atomic import save_npz


@dataclass
class Atlas:
    """A mesh with per-vertex UVs (vertices split at chart seams).

    Attributes:
        vertices: (V, 3) float64 world metres.
        faces: (F, 3) int32.
        uvs: (V, 2) float32 in [0, 1], (0, 0) = bottom-left of the texture.
        vmapping: (V,) int32 index of each vertex in the merged mesh.
        face_tile: (F,) int32 tile of each face.
        utilization: Fraction of the square atlas covered by the packed sub-atlas rectangles.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray
    vmapping: np.ndarray
    face_tile: np.ndarray
    utilization: float

    def save(self, path: str) -> None:
        """Write ``atlas.npz`` with the contract's keys (vertices faces uvs vmapping face_tile)."""
        save_npz(path, vertices=self.vertices.astype(np.float64),
                 faces=self.faces.astype(np.int32), uvs=self.uvs.astype(np.float32),
                 vmapping=self.vmapping.astype(np.int32),
                 face_tile=self.face_tile.astype(np.int32))


def _chart(args: tuple[np.ndarray, np.ndarray, float, int]) -> tuple[np.ndarray, np.ndarray,
                                                                     np.ndarray, int, int]:
    """Chart and pack one sub-mesh; returns (vmapping, faces, uv texels, width, height)."""
    import xatlas

    v, f, tpu, padding = args
    atlas = xatlas.Atlas()
    atlas.add_mesh(v.astype(np.float32), f.astype(np.uint32))
    po = xatlas.PackOptions()
    po.texels_per_unit = float(tpu)
    po.padding = int(padding)
    po.bilinear = True
    po.rotate_charts = True
    atlas.generate(xatlas.ChartOptions(), po)
    vmap, idx, uv = atlas[0]
    w, h = int(atlas.width), int(atlas.height)
    return (np.asarray(vmap, np.int64), np.asarray(idx, np.int64).reshape(-1, 3),
            np.asarray(uv, np.float64) * np.array([w, h]), w, h)


def _shelf_pack(sizes: list[tuple[int, int]]) -> tuple[list[tuple[int, int]], int]:
    """Place rectangles (w, h) on shelves in a square of side S; returns offsets and S."""
    total = sum(w * h for w, h in sizes)
    side = max(int(np.ceil(np.sqrt(total))), max(max(w, h) for w, h in sizes))
    while True:
        order = sorted(range(len(sizes)), key=lambda i: -sizes[i][1])
        offs: list[tuple[int, int]] = [(0, 0)] * len(sizes)
        x = y = shelf = 0
        ok = True
        for i in order:
            w, h = sizes[i]
            if x + w > side:
                x, y, shelf = 0, y + shelf, 0
            if y + h > side:
                ok = False
                break
            offs[i] = (x, y)
            x += w
            shelf = max(shelf, h)
        if ok:
            return offs, side
        side = int(side * 1.1) + 1


def chart_arrays(vertices: np.ndarray, faces: np.ndarray, tpu: np.ndarray,
                 padding: np.ndarray) -> dict[str, np.ndarray]:
    """:func:`_chart` with array arguments and results (an engine array task)."""
    vmap, idx, uv, w, h = _chart((vertices, faces, float(tpu), int(padding)))
    return {"vmap": vmap, "idx": idx, "uv": uv, "size": np.array([w, h], np.int64)}


ChartRunner = Callable[[list[tuple[np.ndarray, np.ndarray, float, int]]], list[tuple]]


def build_atlas(vertices: np.ndarray, faces: np.ndarray, face_tile: np.ndarray,
                texture_size: int = 2048, padding: int = 2, workers: int = 2,
                hidden: np.ndarray | None = None, runner: ChartRunner | None = None) -> Atlas:
    """Chart every tile's sub-mesh in parallel and pack them into one atlas.

    Args:
        vertices: (V, 3) world vertices of the merged mesh.
        faces: (F, 3) int faces.
        face_tile: (F,) tile id per face (sub-meshes to chart independently).
        texture_size: Texture side the texel density is chosen for (texels).
        padding: Texels between charts.
        workers: Processes (1 = in this process).
        hidden: (F,) bool faces nobody sees (the bottom cap): they get no texture space,
            all their UVs are (0, 0), and they come last.
        runner: Charts the sub-meshes (a list of ``(vertices, faces, texels per unit,
            padding)`` -> ``(vmap, indices, uv_texels, width, height)`` each), e.g. on the
            tile engine; default: ``workers`` local processes.

    Returns:
        The :class:`Atlas` (faces grouped by tile, hidden faces last).
    """
    faces = np.asarray(faces, np.int64)
    hid = np.zeros(len(faces), bool) if hidden is None else np.asarray(hidden, bool)
    tiles = np.unique(face_tile[~hid])
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    area = area[~hid]
    # Aim at ~60 % utilisation of texture_size^2 texels at a uniform density.
    tpu = np.sqrt(0.6 * texture_size**2 / max(float(area.sum()), 1e-12))
    jobs, keep = [], []
    for t in tiles:
        sel = np.flatnonzero((face_tile == t) & ~hid)
        used, inv = np.unique(faces[sel], return_inverse=True)
        jobs.append((vertices[used], inv.reshape(-1, 3), tpu, padding))
        keep.append((t, sel, used))
    if runner is not None:
        results = runner(jobs)
    elif workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as ex:
            results = list(ex.map(_chart, jobs))
    else:
        results = [_chart(j) for j in jobs]
    offs, side = _shelf_pack([(r[3], r[4]) for r in results])
    vs, fs, uvs, vmaps, fts = [], [], [], [], []
    base = 0
    for (t, _sel, used), (vmap, idx, uv_tex, _w, _h), (ox, oy) in zip(keep, results, offs,
                                                                       strict=True):
        glob = used[vmap]
        vs.append(vertices[glob])
        vmaps.append(glob)
        uvs.append((uv_tex + np.array([ox, oy])) / side)
        fs.append(idx + base)
        fts.append(np.full(len(idx), t, np.int32))
        base += len(vmap)
    if hid.any():
        used, inv = np.unique(faces[hid], return_inverse=True)
        vs.append(vertices[used])
        vmaps.append(used)
        uvs.append(np.zeros((len(used), 2)))
        fs.append(inv.reshape(-1, 3) + base)
        fts.append(np.asarray(face_tile[hid], np.int32))
    covered = sum(r[3] * r[4] for r in results) / float(side * side)
    return Atlas(np.concatenate(vs), np.concatenate(fs).astype(np.int32),
                 np.clip(np.concatenate(uvs), 0.0, 1.0).astype(np.float32),
                 np.concatenate(vmaps).astype(np.int32), np.concatenate(fts), covered)
