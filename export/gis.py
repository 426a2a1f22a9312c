"""GIS outputs: DSM and true orthophoto as Cloud-Optimised GeoTIFFs, the point cloud as
LAS 1.4, and a placement sidecar for the OBJ.

Grids are north-up in the scene's metric CRS: easting/northing of the frame's UTM zone with
WGS84 ellipsoidal heights for real scenes, the local engineering CRS of
:func:`o2g_warp.geo.local_crs_wkt` (ENU metres, not on the Earth) for synthetic scenes.
The LAS file carries the 3D CRS (UTM + ellipsoidal height) as its WKT. GeoTIFF keys cannot
hold a projected 3D CRS (GDAL would put it in a side ``.aux.xml``), so the rasters carry the
2D CRS in their keys and name the heights' reference in the band metadata
(``VERTICAL_DATUM``, units ``metre``).

The DSM and the orthophoto come from one top-down rasterization of the textured mesh
(:func:`o2g_warp.texture.raster.rasterize_projected`): the highest surface of each cell
gives its height and, through its UVs, its colour (a true orthophoto: roofs where they
are, facades hidden).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from o2g_warp.atomic import atomic_path, write_json
from o2g_warp.errors import InputError

if TYPE_CHECKING:
    from o2g_warp.geo import GeoFrame

COG_BLOCK = 256
"""Tile size of the COGs (pixels)."""


@dataclass
class TopDown:
    """A north-up top-down raster of the mesh.

    Attributes:
        height: (H, W) float32 surface height (metres), NaN where no surface.
        rgb: (H, W, 3) uint8 colour, or ``None`` (untextured).
        origin: (x_west, y_north) of the raster's outer corner (CRS metres).
        gsd: Cell size (metres).
    """

    height: np.ndarray
    rgb: np.ndarray | None
    origin: tuple[float, float]
    gsd: float

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool: cells that see the surface."""
        return np.isfinite(self.height)


def scene_crs_wkt(geo: GeoFrame | None, vertical: bool = True) -> str:
    """WKT of the rasters' and the point cloud's CRS.

    Args:
        geo: The frame, or ``None``.
        vertical: For real scenes, the 3D CRS (UTM + WGS84 ellipsoidal height).

    Returns:
        WKT2 of ``EPSG:epsg`` (3D when ``vertical``), or the local engineering CRS.
    """
    from o2g_warp.geo import is_georeferenced, local_crs_wkt

    if not is_georeferenced(geo):
        return local_crs_wkt()
    from pyproj import CRS

    assert geo is not None and geo.epsg is not None
    crs = CRS.from_epsg(int(geo.epsg))
    return str((crs.to_3d() if vertical else crs).to_wkt())


def to_scene_crs(enu: np.ndarray, geo: GeoFrame | None) -> np.ndarray:
    """(N, 3) ENU metres to the scene CRS (identity for synthetic scenes)."""
    from o2g_warp.geo import enu_to_crs, is_georeferenced

    if not is_georeferenced(geo):
        return np.asarray(enu, np.float64)
    assert geo is not None
    return enu_to_crs(enu, geo)


def top_down(vertices: np.ndarray, faces: np.ndarray, gsd: float,
             uvs: np.ndarray | None = None, texture: np.ndarray | None = None) -> TopDown:
    """Rasterize a mesh top-down: the highest surface's height and texture colour per cell.

    Args:
        vertices: (V, 3) metres (x east, y north, z up) in the output CRS.
        faces: (F, 3) int.
        gsd: Cell size (metres), > 0.
        uvs: (V, 2) texture coordinates ((0, 0) bottom-left), or ``None``.
        texture: (Ht, Wt, 3) uint8 image (row 0 at the top), or ``None``.

    Returns:
        The :class:`TopDown` raster over the mesh's xy bounds.
    """
    from o2g_warp.texture import raster

    if gsd <= 0:
        raise ValueError(f"gsd must be > 0, got {gsd}")
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    x0, y0 = v[:, 0].min(), v[:, 1].min()
    x1, y1 = v[:, 0].max(), v[:, 1].max()
    w = max(int(np.ceil((x1 - x0) / gsd - 1e-9)), 1)
    h = max(int(np.ceil((y1 - y0) / gsd - 1e-9)), 1)
    y_north = y0 + h * gsd
    z_top = float(v[:, 2].max()) + 1.0
    # Screen space: column, row (row 0 north), depth below the highest point (> 0).
    proj = np.stack([(v[:, 0] - x0) / gsd, (y_north - v[:, 1]) / gsd, z_top - v[:, 2]], 1)
    rast = raster.rasterize_projected(proj.astype(np.float32), f.astype(np.int32), h, w,
                                      near=1e-6)
    fid = rast.face_id
    hit = fid >= 0
    rows, cols = np.nonzero(hit)
    tri = proj[f[fid[hit]]]  # (N, 3 corners, 3)
    # Linear (orthographic) barycentrics of the cell centres in screen space.
    px, py = cols + 0.5, rows + 0.5
    a, b, c = tri[:, 0, :2], tri[:, 1, :2], tri[:, 2, :2]
    den = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    den = np.where(np.abs(den) < 1e-12, 1e-12, den)
    wa = ((b[:, 1] - c[:, 1]) * (px - c[:, 0]) + (c[:, 0] - b[:, 0]) * (py - c[:, 1])) / den
    wb = ((c[:, 1] - a[:, 1]) * (px - c[:, 0]) + (a[:, 0] - c[:, 0]) * (py - c[:, 1])) / den
    bary = np.clip(np.stack([wa, wb, 1.0 - wa - wb], 1), 0.0, 1.0)
    bary /= bary.sum(1, keepdims=True)
    height = np.full((h, w), np.nan, np.float32)
    height[hit] = np.einsum("nk,nk->n", bary, v[f[fid[hit]], 2])
    rgb = None
    if uvs is not None and texture is not None:
        uv = np.einsum("nk,nkc->nc", bary, np.asarray(uvs, np.float64)[f[fid[hit]]])
        rgb = np.zeros((h, w, 3), np.uint8)
        rgb[hit] = _bilinear(np.asarray(texture), uv)
    return TopDown(height, rgb, (float(x0), float(y_north)), float(gsd))


def _bilinear(tex: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 bilinear lookup of (N, 2) uvs (clamped at the edges) in (Ht, Wt, 3)."""
    ht, wt = tex.shape[:2]
    x = np.clip(uv[:, 0] * wt - 0.5, 0, wt - 1)
    y = np.clip((1.0 - uv[:, 1]) * ht - 0.5, 0, ht - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, wt - 1), np.minimum(y0 + 1, ht - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    t = tex[..., :3].astype(np.float64)
    out = (t[y0, x0] * (1 - fx) * (1 - fy) + t[y0, x1] * fx * (1 - fy)
           + t[y1, x0] * (1 - fx) * fy + t[y1, x1] * fx * fy)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def _transform(td: TopDown) -> Any:
    from rasterio.transform import Affine

    return Affine(td.gsd, 0.0, td.origin[0], 0.0, -td.gsd, td.origin[1])


def write_dsm_cog(path: str | os.PathLike[str], td: TopDown, crs_wkt: str,
                  vertical: str) -> None:
    """Write the heights as a float32 Cloud-Optimised GeoTIFF (tiled, overviews, NaN
    nodata, band "surface height" in metres), atomically.

    Args:
        path: The ``.tif``.
        td: The raster.
        crs_wkt: Horizontal CRS (:func:`scene_crs_wkt` with ``vertical=False``).
        vertical: What the heights are measured from (:func:`vertical_reference`).
    """
    import rasterio
    from rasterio.crs import CRS

    h, w = td.height.shape
    with atomic_path(path) as tmp, rasterio.open(
            tmp, "w", driver="COG", height=h, width=w, count=1, dtype="float32",
            crs=CRS.from_wkt(crs_wkt), transform=_transform(td), nodata=float("nan"),
            compress="deflate", predictor=3, blocksize=COG_BLOCK,
            overview_resampling="average") as dst:
        dst.write(td.height.astype(np.float32), 1)
        dst.set_band_description(1, "surface height (top of the reconstructed mesh)")
        dst.units = ("metre",)
        dst.update_tags(1, VERTICAL_DATUM=vertical)


def write_ortho_cog(path: str | os.PathLike[str], td: TopDown, crs_wkt: str) -> None:
    """Write the colours as an RGBA uint8 Cloud-Optimised GeoTIFF (alpha 0 off the mesh)."""
    import rasterio
    from rasterio.crs import CRS
    from rasterio.enums import ColorInterp

    if td.rgb is None:
        raise InputError(path, "no texture: cannot render an orthophoto")
    h, w = td.height.shape
    alpha = np.where(td.mask, 255, 0).astype(np.uint8)
    with atomic_path(path) as tmp, rasterio.open(
            tmp, "w", driver="COG", height=h, width=w, count=4, dtype="uint8",
            crs=CRS.from_wkt(crs_wkt), transform=_transform(td), compress="deflate",
            blocksize=COG_BLOCK, overview_resampling="average") as dst:
        dst.write(np.moveaxis(td.rgb, 2, 0), (1, 2, 3))
        dst.write(alpha, 4)
        dst.colorinterp = (ColorInterp.red, ColorInterp.green, ColorInterp.blue,
                           ColorInterp.alpha)
        for i, nm in enumerate(("red", "green", "blue", "alpha"), start=1):
            dst.set_band_description(i, nm)


def vertical_reference(geo: GeoFrame | None) -> str:
    """What the heights are measured from: the WGS84 ellipsoid for real scenes."""
    from o2g_warp.geo import is_georeferenced

    if is_georeferenced(geo):
        return "WGS84 ellipsoidal height (EPSG:4979 vertical axis), metre"
    return "local scene up axis (ENU z), metre"


def write_las(path: str | os.PathLike[str], xyz: np.ndarray, rgb: np.ndarray | None,
              crs_wkt: str) -> None:
    """Write points as LAS 1.4 (point format 7 with RGB, else 6) with the CRS as a WKT VLR.

    Args:
        path: ``.las`` file (written atomically).
        xyz: (N, 3) float64 metres in the CRS.
        rgb: (N, 3) uint8 or ``None``.
        crs_wkt: WKT of the CRS.
    """
    import laspy
    from pyproj import CRS

    p = np.asarray(xyz, np.float64)
    header = laspy.LasHeader(point_format=7 if rgb is not None else 6, version="1.4")
    header.offsets = np.floor(p.min(0))
    header.scales = np.array([0.001, 0.001, 0.001])
    header.add_crs(CRS.from_wkt(crs_wkt))
    header.generating_software = "o2g-warp"
    las = laspy.LasData(header)
    las.x, las.y, las.z = p[:, 0], p[:, 1], p[:, 2]
    if rgb is not None:
        c = np.asarray(rgb, np.uint16) * 257  # 8-bit to LAS 16-bit colour
        las.red, las.green, las.blue = c[:, 0], c[:, 1], c[:, 2]
    with atomic_path(path) as tmp:
        las.write(str(tmp))


def write_placement(path: str | os.PathLike[str], geo: GeoFrame | None, described: str,
                    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
    """Write a JSON sidecar saying where a file in local ENU metres lies.

    Args:
        path: The sidecar (``<file>.json``).
        geo: The frame, or ``None``.
        described: Name of the file it describes.
        offset: Added to the file's coordinates to get ENU metres.

    The sidecar holds the ENU frame, the CRS WKT and, for real scenes, the origin
    (WGS84 lon/lat/ellipsoidal height), the ENU -> ECEF matrix and the origin in the UTM CRS.
    """
    from o2g_warp.export.asset import geo_metadata
    from o2g_warp.geo import enu_to_crs, is_georeferenced

    meta = geo_metadata(geo)
    out: dict[str, Any] = {
        "file": described, "coordinates": "local ENU metres (x east, y north, z up)",
        "offset_to_enu_m": [float(x) for x in offset], **meta}
    if is_georeferenced(geo):
        assert geo is not None
        e, n, hgt = enu_to_crs(np.zeros((1, 3)), geo)[0]
        out["origin_in_crs_m"] = [float(e), float(n), float(hgt)]
        out["note"] = ("ENU is tangent to the ellipsoid at the origin: ENU -> ECEF by "
                       "enu_to_ecef (row-major 4x4, column vectors); the ENU axes are not "
                       "the UTM grid axes (meridian convergence).")
    write_json(path, out)


