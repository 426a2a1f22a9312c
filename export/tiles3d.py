"""3D Tiles 1.1 writer: a ``tileset.json`` over one GLB per geometry tile and a coarse root.

Layout of the folder::

    tileset.json          asset.version "1.1", root transform ENU -> ECEF (real scenes)
    coarse.glb            root content: every tile decimated, vertex colours from the texture
    tiles/tile_NNNN.glb   children: the full-resolution tiles with the texture atlas

The root renders the coarse level until its screen-space error exceeds the viewer's limit,
then ``refine: "REPLACE"`` swaps it for the full-resolution children. The contents are glTF
(Y up) as 3D Tiles expects: a runtime turns glTF's Y-up into the tileset's Z-up
(``(x, y, z) -> (x, -z, y)``), which undoes the glTF writer's ENU mapping, so each content
sits in the workspace's ENU frame and the root ``transform`` (column-major) takes ENU to
ECEF (EPSG:4978). Synthetic scenes are not on the Earth: their transform is the identity and
``asset.extras`` says so.

Bounding volumes are oriented boxes in ENU (axis-aligned there) from the mesh. The
``geometricError`` of the root is the largest distance between the coarse and the full
surface (a two-sided Hausdorff distance over surface samples), that of the tileset the
diagonal of the scene box (the error of drawing nothing); the full-resolution leaves have 0.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp.atomic import atomic_dir, write_json
from o2g_warp.errors import InputError
from o2g_warp.export.asset import CityAsset, asset_normals, bounds

TILESET_NAME = "tileset.json"
COARSE_NAME = "coarse.glb"
TILES_DIR = "tiles"


@dataclass
class TilesetResult:
    """What :func:`write_tileset` wrote.

    Attributes:
        n_tiles: Full-resolution contents (children of the root).
        n_faces: Faces of the full level.
        n_coarse_faces: Faces of the coarse root level.
        root_error_m: ``geometricError`` of the root (metres).
        tileset_error_m: Top-level ``geometricError`` (metres).
        ecef: Whether the root transform places the scene in ECEF.
    """

    n_tiles: int
    n_faces: int
    n_coarse_faces: int
    root_error_m: float
    tileset_error_m: float
    ecef: bool


def box_volume(lo: np.ndarray, hi: np.ndarray) -> list[float]:
    """3D Tiles ``box`` (centre and three half-axis vectors) of an axis-aligned box.

    Degenerate extents get a 1 mm half-axis so that the box stays a volume.
    """
    c = 0.5 * (np.asarray(lo, np.float64) + np.asarray(hi, np.float64))
    h = np.maximum(0.5 * (np.asarray(hi, np.float64) - np.asarray(lo, np.float64)), 1e-3)
    return [float(x) for x in (*c, h[0], 0, 0, 0, h[1], 0, 0, 0, h[2])]


def decimate_tile(vertices: np.ndarray, faces: np.ndarray, ratio: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation of one tile (``pyfqmr``) keeping its open border in place, so
    that neighbouring coarse tiles still meet.

    Args:
        vertices: (V, 3) positions.
        faces: (F, 3) faces.
        ratio: Target share of the faces to keep, in (0, 1].

    Returns:
        (V', 3) float64 vertices and (F', 3) int32 faces; the input when decimation would
        leave nothing.
    """
    import pyfqmr

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int32)
    target = max(int(len(f) * ratio), 4)
    if ratio >= 1.0 or target >= len(f):
        return v, f
    simp = pyfqmr.Simplify()
    simp.setMesh(v, f)
    simp.simplify_mesh(target_count=target, aggressiveness=7, preserve_border=True,
                       verbose=False)
    v2, f2, _ = simp.getMesh()
    if len(f2) == 0:
        return v, f
    return np.asarray(v2, np.float64), np.asarray(f2, np.int32)


def surface_samples(vertices: np.ndarray, faces: np.ndarray, spacing: float,
                    max_points: int = 200_000, seed: int = 0) -> np.ndarray:
    """Points on a mesh: its vertices plus area-uniform random samples about ``spacing``
    apart (at most ``max_points``).
    """
    v = np.asarray(vertices, np.float64)
    tri = v[np.asarray(faces)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = float(area.sum())
    n = int(min(max_points, max(total / max(spacing, 1e-6) ** 2, 0)))
    if n == 0 or total <= 0:
        return v
    rng = np.random.default_rng(seed)
    fid = rng.choice(len(tri), size=n, p=area / total)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    a, b, c = tri[fid, 0], tri[fid, 1], tri[fid, 2]
    pts = (1 - s)[:, None] * a + (s * (1 - r2))[:, None] * b + (s * r2)[:, None] * c
    return np.concatenate([v, pts])


def hausdorff(va: np.ndarray, fa: np.ndarray, vb: np.ndarray, fb: np.ndarray,
              spacing: float) -> float:
    """Two-sided Hausdorff distance between two surfaces, over samples ``spacing`` apart
    (the estimate is within about ``spacing`` of the true value).
    """
    from o2g_warp.metrics import nearest_distances

    pa = surface_samples(va, fa, spacing)
    pb = surface_samples(vb, fb, spacing, seed=1)
    return float(max(nearest_distances(pa, pb).max(), nearest_distances(pb, pa).max()))


def vertex_colors_from_texture(query: np.ndarray, asset: CityAsset) -> np.ndarray | None:
    """Colour (sRGB) of the texture at the asset vertex nearest to each query point.

    Returns:
        (Q, 3) uint8, or ``None`` for an untextured asset.
    """
    if asset.texture is None or asset.uvs is None:
        return None
    from PIL import Image
    from scipy.spatial import cKDTree

    with Image.open(asset.texture) as im:
        tex = np.asarray(im.convert("RGB"))
    _, idx = cKDTree(np.asarray(asset.vertices, np.float64)).query(query, workers=2)
    uv = np.asarray(asset.uvs, np.float64)[idx]
    h, w = tex.shape[:2]
    col = np.clip((uv[:, 0] * w).astype(np.int64), 0, w - 1)
    row = np.clip(((1.0 - uv[:, 1]) * h).astype(np.int64), 0, h - 1)
    return np.asarray(tex[row, col, :3], np.uint8)


def write_tileset(folder: str | os.PathLike[str], asset: CityAsset, *,
                  normals: np.ndarray | None = None, crease_deg: float = 40.0,
                  coarse_ratio: float = 0.25) -> TilesetResult:
    """Write the city as a 3D Tiles 1.1 tileset folder (atomically: built beside it, then
    renamed into place).

    Args:
        folder: Output folder (replaced when it exists).
        asset: The city, ENU metres; its ``geo`` gives the ECEF placement.
        normals: (F, 3, 3) corner normals of the full mesh (computed when ``None``).
        crease_deg: Crease angle of computed normals (degrees).
        coarse_ratio: Share of each tile's faces the coarse root level keeps, in (0, 1].

    Returns:
        Counts and the geometric errors written.

    Raises:
        InputError: Bad asset or ratio, or an output folder that cannot be written.
    """
    from o2g_warp.export.asset import corner_normals
    from o2g_warp.export.gltf import write_glb
    from o2g_warp.geo import enu_to_ecef_matrix, is_georeferenced

    if not 0.0 < coarse_ratio <= 1.0:
        raise InputError(None, f"coarse_ratio must be in (0, 1], got {coarse_ratio}")
    asset.validate()
    all_normals = asset_normals(asset, normals, crease_deg, None)
    ft = None if asset.face_tile is None else np.asarray(asset.face_tile)
    lo, hi = bounds(asset.vertices)
    diagonal = float(np.linalg.norm(hi - lo))
    spacing = max(diagonal / 500.0, 0.05)

    children: list[dict[str, Any]] = []
    coarse_v: list[np.ndarray] = []
    coarse_f: list[np.ndarray] = []
    coarse_t: list[np.ndarray] = []
    n_full = n_coarse = 0
    root_error = 0.0
    ecef = is_georeferenced(asset.geo)
    out = Path(folder)
    with atomic_dir(out) as tmp:
        (tmp / TILES_DIR).mkdir()
        offset = 0
        for tid in asset.tile_ids:
            tile = asset.tile(int(tid))
            sub = CityAsset(tile.vertices, tile.faces, tile.uvs, None, asset.texture,
                            geo=asset.geo, name=asset.name, source=asset.source)
            tile_normals = all_normals if ft is None else all_normals[ft == tid]
            name = f"{TILES_DIR}/{tile.prim_name}.glb"
            write_glb(tmp / name, sub, normals=tile_normals, include_cameras=False)
            tlo, thi = bounds(tile.vertices)
            children.append({"boundingVolume": {"box": box_volume(tlo, thi)},
                             "geometricError": 0.0, "content": {"uri": name}})
            # The coarse level decimates the welded tile (UV seams would stay as borders).
            wv, inv = np.unique(np.round(tile.vertices, 6), axis=0, return_inverse=True)
            wf = inv.reshape(-1)[tile.faces]
            cv, cf = decimate_tile(wv, wf, coarse_ratio)
            root_error = max(root_error, hausdorff(cv, cf, tile.vertices, tile.faces, spacing))
            coarse_v.append(cv)
            coarse_f.append(cf + offset)
            coarse_t.append(np.full(len(cf), int(tid), np.int32))
            offset += len(cv)
            n_full += len(tile.faces)
            n_coarse += len(cf)
        cv_all = np.concatenate(coarse_v)
        cf_all = np.concatenate(coarse_f).astype(np.int32)
        coarse = CityAsset(cv_all, cf_all, None, np.concatenate(coarse_t), None,
                           geo=asset.geo, name=asset.name, source=asset.source)
        write_glb(tmp / COARSE_NAME, coarse,
                  normals=corner_normals(cv_all, cf_all, crease_deg),
                  include_cameras=False,
                  vertex_colors=vertex_colors_from_texture(cv_all, asset))
        transform = enu_to_ecef_matrix(asset.geo) if ecef and asset.geo is not None \
            else np.eye(4)
        root_error = max(root_error, 1e-3)
        tileset_error = max(diagonal, root_error)
        extras: dict[str, Any] = {
            "generator": _generator(),
            "frame": "ENU metres, Z up; contents glTF Y up (the 3D Tiles convention)",
            "geometricError": "root: two-sided Hausdorff distance of the coarse level from "
                              "the full mesh; tileset: scene box diagonal; leaves: 0",
        }
        if ecef and asset.geo is not None:
            extras.update({"crs": "EPSG:4978 (root transform: local ENU -> ECEF)",
                           "origin_lat_deg": float(asset.geo.lat_deg),
                           "origin_lon_deg": float(asset.geo.lon_deg),
                           "origin_alt_m": float(asset.geo.alt_m)})
        else:
            extras["crs"] = ("local: synthetic scene, not placed on the Earth (no ECEF "
                             "placement, identity root transform)")
        tileset = {
            "asset": {"version": "1.1", "extras": extras},
            "geometricError": tileset_error,
            "root": {
                "transform": [float(x) for x in transform.T.ravel()],
                "boundingVolume": {"box": box_volume(lo, hi)},
                "geometricError": root_error,
                "refine": "REPLACE",
                "content": {"uri": COARSE_NAME},
                "children": children,
            },
        }
        write_json(tmp / TILESET_NAME, tileset)
    return TilesetResult(len(children), n_full, n_coarse, root_error, tileset_error, ecef)


def _generator() -> str:
    import o2g_warp

    return f"o2g-warp {o2g_warp.__version__}"


def read_tileset(folder: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``tileset.json`` of a folder written by :func:`write_tileset` (for checks).

    Raises:
        InputError: Missing or malformed file.
    """
    p = Path(folder) / TILESET_NAME
    try:
        tree: dict[str, Any] = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(p, f"cannot read the tileset ({e})") from e
    return tree


def root_matrix(tileset: dict[str, Any]) -> np.ndarray:
    """(4, 4) root transform of a tileset (identity when absent)."""
    t = tileset["root"].get("transform")
    return np.eye(4) if t is None else np.asarray(t, np.float64).reshape(4, 4).T
