"""The city asset the USD and glTF writers take: mesh, tiles, UVs, texture, cameras, geo.

:class:`CityAsset` is writer-neutral and checked once (:meth:`CityAsset.validate`) so that
both writers see the same, clean data. Also here: crease-angle corner normals (flat across
sharp edges such as roof/facade, smooth elsewhere) shared by both writers.

Conventions: world ENU metres, Z up. UVs follow the OBJ convention, (0, 0) at the
bottom-left of the texture image (USD ``primvars:st`` uses the same; the glTF writer flips v).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from o2g_warp.errors import InputError

if TYPE_CHECKING:
    from o2g_warp.cameras import PinholeCamera
    from o2g_warp.geo import GeoFrame


@dataclass
class CityAsset:
    """Everything one export writes.

    Attributes:
        vertices: (V, 3) float64 world ENU metres.
        faces: (F, 3) int32 vertex indices, counter-clockwise seen from outside.
        uvs: (V, 2) float32 texture coordinates in [0, 1] (OBJ convention), or ``None``.
        face_tile: (F,) int32 tile id of each face, or ``None`` (one tile).
        texture: Path of the texture image (PNG/JPEG), or ``None`` (untextured).
        cameras: Satellite cameras, exported as ``Cameras/Satellite/<name>``.
        test_cameras: Held-out test cameras, exported as ``Cameras/Test/<name>``.
        geo: Geo-reference of the ENU frame, or ``None``.
        name: Root prim / glTF scene name (a valid USD identifier).
        source: File the mesh came from, for error messages.
        texture_variants: Variant name -> texture file (e.g. ``refined`` and ``base``);
            the USD writer offers them as a variant set, :attr:`texture` is the default.
            Empty: no variants.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray | None = None
    face_tile: np.ndarray | None = None
    texture: Path | None = None
    cameras: list[PinholeCamera] = field(default_factory=list)
    test_cameras: list[PinholeCamera] = field(default_factory=list)
    geo: GeoFrame | None = None
    name: str = "City"
    source: str | os.PathLike[str] | None = None
    texture_variants: dict[str, Path] = field(default_factory=dict)

    def validate(self) -> None:
        """Check shapes, index ranges, finiteness and the texture file.

        Raises:
            InputError: Naming :attr:`source` (or the texture file) and the problem.
        """
        src = self.source
        v = np.asarray(self.vertices)
        f = np.asarray(self.faces)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
            raise InputError(src, f"vertices must have shape (V, 3) with V > 0, got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise InputError(src, f"faces must have shape (F, 3) with F > 0, got {f.shape}")
        if f.dtype.kind not in "iu":
            raise InputError(src, f"faces must be integers, got dtype {f.dtype}")
        bad = ~np.isfinite(v).all(axis=1)
        if bad.any():
            raise InputError(src, f"mesh has {int(bad.sum())} vertices with NaN or Inf "
                                  f"(first: vertex {int(np.flatnonzero(bad)[0])})")
        if f.min() < 0 or f.max() >= len(v):
            raise InputError(src, f"face indices outside [0, {len(v)}): "
                                  f"min {int(f.min())}, max {int(f.max())}")
        if self.uvs is not None:
            uv = np.asarray(self.uvs)
            if uv.shape != (len(v), 2):
                raise InputError(src, f"uvs must have shape ({len(v)}, 2), got {uv.shape}")
            if not np.isfinite(uv).all():
                raise InputError(src, "uvs contain NaN or Inf")
        if self.face_tile is not None:
            ft = np.asarray(self.face_tile)
            if ft.shape != (len(f),):
                raise InputError(src, f"face_tile must have shape ({len(f)},), got {ft.shape}")
            if ft.dtype.kind not in "iu" or (len(ft) and ft.min() < 0):
                raise InputError(src, "face_tile must hold non-negative integers")
        if self.texture is not None:
            tex = Path(self.texture)
            if not tex.is_file():
                raise InputError(tex, "texture file not found")
            if tex.suffix.lower() not in (".png", ".jpg", ".jpeg"):
                raise InputError(tex, "texture must be PNG or JPEG (USD and glTF core formats)")
            if self.uvs is None:
                raise InputError(src, "a texture was given but the mesh has no UVs")
        if self.texture_variants:
            if self.texture is None or Path(self.texture) not in map(
                    Path, self.texture_variants.values()):
                raise InputError(self.texture, "the texture must be one of the texture "
                                               "variants")
            for nm, tex in self.texture_variants.items():
                if not nm.isidentifier():
                    raise InputError(tex, f"texture variant name {nm!r} is not an identifier")
                if not Path(tex).is_file():
                    raise InputError(tex, f"texture of variant {nm!r} not found")
        if not self.name.isidentifier():
            raise InputError(None, f"asset name {self.name!r} is not a valid identifier")

    @property
    def tile_ids(self) -> np.ndarray:
        """Sorted distinct tile ids (one id, 0, when :attr:`face_tile` is ``None``)."""
        if self.face_tile is None:
            return np.zeros(1, np.int64)
        return np.unique(np.asarray(self.face_tile))

    def tile(self, tile_id: int) -> TileMesh:
        """The faces of one tile with their own compact vertex list.

        Args:
            tile_id: One of :attr:`tile_ids`.

        Returns:
            The tile's mesh; ``vertex_index`` maps its vertices back to :attr:`vertices`.
        """
        f = np.asarray(self.faces, np.int64)
        if self.face_tile is not None:
            f = f[np.asarray(self.face_tile) == tile_id]
        used, inv = np.unique(f.ravel(), return_inverse=True)
        uv = None if self.uvs is None else np.asarray(self.uvs, np.float32)[used]
        return TileMesh(int(tile_id), np.asarray(self.vertices, np.float64)[used],
                        inv.reshape(-1, 3).astype(np.int32), uv, used.astype(np.int64))


@dataclass
class TileMesh:
    """One tile of a :class:`CityAsset`.

    Attributes:
        tile_id: Tile id.
        vertices: (V_t, 3) float64 world metres.
        faces: (F_t, 3) int32 indices into ``vertices``.
        uvs: (V_t, 2) float32 or ``None``.
        vertex_index: (V_t,) int64 index of each vertex in the asset's vertex list.
    """

    tile_id: int
    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray | None
    vertex_index: np.ndarray

    @property
    def prim_name(self) -> str:
        """USD prim / glTF node name of the tile."""
        return f"tile_{self.tile_id:04d}"


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit face normals and face areas.

    Args:
        vertices: (V, 3) positions.
        faces: (F, 3) indices, counter-clockwise seen from the normal's side.

    Returns:
        normals: (F, 3) float64 unit normals (zero for degenerate faces).
        areas: (F,) float64 areas (square units of ``vertices``).
    """
    p = np.asarray(vertices, np.float64)[np.asarray(faces)]
    c = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    length = np.linalg.norm(c, axis=1)
    n = np.divide(c, length[:, None], out=np.zeros_like(c), where=length[:, None] > 0)
    return n, 0.5 * length


def corner_normals(vertices: np.ndarray, faces: np.ndarray, crease_deg: float = 40.0,
                   weld: np.ndarray | None = None) -> np.ndarray:
    """Per-corner normals smoothed across edges flatter than a crease angle.

    The normal at corner (f, k) is the area-weighted mean of the normals of all faces that
    share the corner's vertex and lie within ``crease_deg`` of face f. ``crease_deg = 0``
    gives flat shading, 180 smooth shading.

    Args:
        vertices: (V, 3) positions.
        faces: (F, 3) indices.
        crease_deg: Crease angle in degrees.
        weld: (V,) optional id per vertex; vertices with equal ids count as one (e.g. the
            atlas ``vmapping``, so that UV seams do not split the shading).

    Returns:
        (F, 3, 3) float32 unit normals, one per face corner.
    """
    faces = np.asarray(faces, np.int64)
    fn, area = face_normals(vertices, faces)
    vid = faces.ravel() if weld is None else np.asarray(weld, np.int64)[faces.ravel()]
    n_corner = len(vid)
    face_of_corner = np.repeat(np.arange(len(faces)), 3)
    # CSR: for each vertex id, the faces around it.
    order = np.argsort(vid, kind="stable")
    sorted_vid = vid[order]
    starts = np.searchsorted(sorted_vid, vid, side="left")
    ends = np.searchsorted(sorted_vid, vid, side="right")
    deg = ends - starts
    cos_t = math.cos(math.radians(min(max(crease_deg, 0.0), 180.0)))
    out = np.zeros((n_corner, 3))
    # Pairs (corner, neighbouring face) in chunks to bound memory.
    chunk = 1 << 20
    corner_idx = np.arange(n_corner)
    cum = np.concatenate([[0], np.cumsum(deg)])
    lo = 0
    while lo < n_corner:
        hi = int(np.searchsorted(cum, cum[lo] + chunk, side="right")) - 1
        hi = max(hi, lo + 1)
        c = np.repeat(corner_idx[lo:hi], deg[lo:hi])
        offs = np.arange(len(c)) - np.repeat(cum[lo:hi] - cum[lo], deg[lo:hi])
        g = face_of_corner[order[starts[c] + offs]]
        f = face_of_corner[c]
        keep = np.einsum("ij,ij->i", fn[f], fn[g]) >= cos_t - 1e-9
        keep |= f == g
        ck, gk = c[keep] - lo, g[keep]
        for axis in range(3):
            out[lo:hi, axis] += np.bincount(ck, weights=fn[gk, axis] * area[gk],
                                            minlength=hi - lo)
        lo = hi
    length = np.linalg.norm(out, axis=1)
    fallback = fn[face_of_corner]
    out = np.where(length[:, None] > 0, out / np.maximum(length, 1e-300)[:, None], fallback)
    return out.reshape(-1, 3, 3).astype(np.float32)


def check_writable(folder: str | os.PathLike[str]) -> None:
    """Create ``folder`` if needed and check that files can be written in it.

    Raises:
        InputError: Naming the folder when it cannot be created or written.
    """
    d = Path(folder)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(d, f"cannot create the output folder ({e.strerror})") from e
    if not os.access(d, os.W_OK | os.X_OK):
        raise InputError(d, "output folder is not writable")


def bounds(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(3,) minimum and (3,) maximum corner of the vertices' bounding box."""
    v = np.asarray(vertices, np.float64)
    return v.min(axis=0), v.max(axis=0)


def geo_metadata(geo: GeoFrame | None, up_axis: str = "Z") -> dict[str, Any]:
    """Geo-reference as plain values for USD custom layer data and glTF extras.

    Args:
        geo: The scene's frame, or ``None``.
        up_axis: The up axis of the file the entry goes into (``Z`` or ``Y``).

    Returns:
        Always ``frame`` ("ENU"), ``units``, ``up_axis``, ``crs`` and ``crs_wkt`` (the
        local engineering CRS for synthetic scenes); for real scenes also
        ``origin_lat_deg``, ``origin_lon_deg``, ``origin_alt_m`` (WGS84 ellipsoid),
        ``epsg`` and ``enu_to_ecef`` (16 values, row-major 4x4); with a frame ``aoi_m`` and
        ``z_range_m``.
    """
    from o2g_warp.geo import (
        LOCAL_CRS_NAME,
        enu_to_ecef_matrix,
        horizontal_crs_wkt,
        is_georeferenced,
    )

    out: dict[str, Any] = {"frame": "ENU", "units": "metres", "up_axis": up_axis,
                           "crs": "local", "crs_wkt": horizontal_crs_wkt(geo),
                           "crs_name": LOCAL_CRS_NAME}
    if geo is None:
        return out
    if is_georeferenced(geo):
        assert geo.epsg is not None
        out.update({
            "crs": f"EPSG:{int(geo.epsg)}", "crs_name": f"EPSG:{int(geo.epsg)}",
            "epsg": int(geo.epsg), "datum": "WGS84",
            "origin_lat_deg": float(geo.lat_deg),
            "origin_lon_deg": float(geo.lon_deg),
            "origin_alt_m": float(geo.alt_m),
            "enu_to_ecef": [float(x) for x in enu_to_ecef_matrix(geo).ravel()],
        })
    out.update({"aoi_m": [float(x) for x in geo.aoi],
                "z_range_m": [float(x) for x in geo.z_range]})
    return out


def asset_normals(asset: CityAsset, normals: np.ndarray | None, crease_deg: float,
                  weld: np.ndarray | None) -> np.ndarray:
    """Corner normals of an asset: computed by :func:`corner_normals`, or the given ones
    checked for shape (F, 3, 3).

    Raises:
        InputError: Given normals of the wrong shape.
    """
    if normals is None:
        return corner_normals(asset.vertices, asset.faces, crease_deg, weld)
    out = np.asarray(normals, np.float32)
    if out.shape != (len(asset.faces), 3, 3):
        raise InputError(asset.source, f"normals must have shape ({len(asset.faces)}, 3, 3), "
                                       f"got {out.shape}")
    return out
