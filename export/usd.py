"""USD writer: the city as a Z-up, metre-scaled stage with one Mesh per tile.

Layout of the stage (``defaultPrim`` = the asset name, ``City`` by default)::

    /City                      Xform, kind assembly, geo attributes, variant set "texture"
      Geometry/                Xform, kind group
        tile_0000/             Xform, kind component, extentsHint (or a payload to a tile layer)
          Mesh                 Mesh
      Looks/CityMaterial       UsdPreviewSurface <- UsdUVTexture <- UsdPrimvarReader_float2
      Cameras/Satellite/<img>  UsdGeom.Camera per satellite view
      Cameras/Test/<img>       UsdGeom.Camera per held-out test view

Meshes: ``points`` (float32 world ENU metres, one point per distinct position of the tile,
so the surface is welded across UV seams), triangle ``faceVertexCounts`` /
``faceVertexIndices``, faceVarying ``normals`` (crease-angle smoothing), ``primvars:st``
as an indexed faceVarying primvar (one value per atlas vertex, ``primvars:st:indices`` per
face corner; (0, 0) = bottom-left of the texture), ``extent``, ``subdivisionScheme = none``.
The texture is referenced by a path relative to the layer; with a refined and a base
texture, the variant set ``texture`` on the root prim switches between them.

Cameras: USD cameras look down their local -Z with +Y up, so the local-to-world matrix is
the OpenCV camera-to-world rotation times ``diag(1, -1, -1)``. USD reads ``focalLength``
and the apertures in tenths of a scene unit; the stage is in metres, so a 36 mm wide
aperture is written as 0.36. ``focalLength = fx * aperture / width``,
``verticalAperture = focalLength * height / fy`` and the aperture offsets follow from the
principal point (derivation in :func:`camera_parameters`).

Geo frame: as typed attributes on the root prim (:data:`GEO_ATTRIBUTES`, each with its
documentation string), readable by any USD tool, and as a dictionary in the root layer's
``customLayerData`` under ``o2g:geo``.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from o2g_warp.atomic import atomic_dir, atomic_path
from o2g_warp.errors import InputError
from o2g_warp.export.asset import (
    CityAsset,
    TileMesh,
    asset_normals,
    bounds,
    check_writable,
    geo_metadata,
)

if TYPE_CHECKING:
    from pxr import Usd

    from o2g_warp.cameras import PinholeCamera

APERTURE_MM = 36.0
"""Horizontal aperture of every camera in millimetres (the "35 mm film" habit of DCC tools)."""

TEXTURE_VARIANT_SET = "texture"
"""Name of the root prim's variant set switching between texture files."""

GEO_KEY = "o2g:geo"
"""Key of the geo metadata dictionary in ``customLayerData``."""

USD_FORMATS = ("usdc", "usda")
"""Layer formats :func:`write_usd` writes (``usdz`` is a package: :func:`write_usdz`)."""


_CV_TO_GL = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class UsdWriteResult:
    """What :func:`write_usd` wrote.

    Attributes:
        path: The root layer.
        tile_layers: Payload layers (empty unless written with payloads).
        texture: The texture file beside the layer, or ``None``.
        n_tiles: Number of tile meshes.
        n_points: Total number of mesh points over all tiles.
        n_faces: Total number of triangles.
        n_cameras: Number of camera prims.
    """

    path: Path
    tile_layers: tuple[Path, ...]
    texture: Path | None
    n_tiles: int
    n_points: int
    n_faces: int
    n_cameras: int


# Cameras ---------------------------------------------------------------------------------
def camera_parameters(cam: PinholeCamera, aperture_mm: float = APERTURE_MM,
                      meters_per_unit: float = 1.0) -> dict[str, float]:
    """USD camera lens parameters equivalent to a pinhole camera.

    With the aperture window ``[ox - ha/2, ox + ha/2]`` on the image plane at distance
    ``f`` (USD), a camera-space point (X, Y, -Z) lands at pixel
    ``u = (f X / Z - ox + ha/2) / ha * W``; matching ``u = fx X / Z + cx`` gives
    ``f / ha = fx / W`` and ``ox = (W/2 - cx) ha / W``. Along y (USD up, image down)
    the same argument gives ``va = f H / fy`` and ``oy = (cy - H/2) va / H``.

    Args:
        cam: The pinhole camera (pixels).
        aperture_mm: Horizontal aperture in millimetres.
        meters_per_unit: The stage's ``metersPerUnit``.

    Returns:
        ``focalLength``, ``horizontalAperture``, ``verticalAperture``,
        ``horizontalApertureOffset``, ``verticalApertureOffset``, all in tenths of a scene
        unit (``value * 0.1 * meters_per_unit`` metres).

    Raises:
        InputError: A camera with skew, which USD cameras cannot express.
    """
    if abs(cam.K[0, 1]) > 1e-9 * cam.fx:
        raise InputError(None, f"camera {cam.name!r} has skew {cam.K[0, 1]:.3g}; "
                               "USD cameras cannot express it")
    w, h = float(cam.width), float(cam.height)
    ha = float(aperture_mm) * 1e-3 / (0.1 * float(meters_per_unit))
    f = cam.fx * ha / w
    va = f * h / cam.fy
    return {"focalLength": f, "horizontalAperture": ha, "verticalAperture": va,
            "horizontalApertureOffset": (w / 2 - cam.cx) * ha / w,
            "verticalApertureOffset": (cam.cy - h / 2) * va / h}


def camera_to_world_gl(cam: PinholeCamera) -> np.ndarray:
    """(4, 4) column-vector camera-to-world matrix with OpenGL/USD camera axes."""
    m = np.eye(4)
    m[:3, :3] = cam.R.T @ _CV_TO_GL
    m[:3, 3] = cam.center
    return m


def clipping_range(cam: PinholeCamera, lo: np.ndarray, hi: np.ndarray) -> tuple[float, float]:
    """Near and far clipping distances that keep the box [lo, hi] in view.

    Args:
        cam: The camera.
        lo: (3,) box minimum (metres).
        hi: (3,) box maximum (metres).

    Returns:
        (near, far) in metres along the viewing axis, near > 0.
    """
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])
    depth = cam.world_to_camera(corners)[:, 2]
    far = float(max(depth.max(), 1.0) * 1.5)
    near = float(depth.min() * 0.5) if depth.min() > 0 else 0.05
    return max(near, far * 1e-7, 1e-3), far


# Writing ---------------------------------------------------------------------------------
def _unique_names(names: list[str]) -> list[str]:
    from pxr import Tf

    out: list[str] = []
    seen: set[str] = set()
    for n in names:
        base = Tf.MakeValidIdentifier(Path(n).stem or "camera")
        cand, k = base, 1
        while cand in seen:
            cand, k = f"{base}_{k}", k + 1
        seen.add(cand)
        out.append(cand)
    return out


def weld_tile(tile: TileMesh) -> tuple[np.ndarray, np.ndarray]:
    """Merge the tile's vertices that share a position (atlas copies made at UV seams).

    Args:
        tile: The tile mesh.

    Returns:
        points: (P, 3) float32 distinct positions, P <= V_t.
        point_of_vertex: (V_t,) int32 index of each tile vertex in ``points``.
    """
    pts = np.ascontiguousarray(tile.vertices.astype(np.float32))
    uniq, inv = np.unique(pts, axis=0, return_inverse=True)
    return uniq, inv.reshape(-1).astype(np.int32)


def _define_mesh(stage: Usd.Stage, path: str, tile: TileMesh, normals: np.ndarray,
                 display_color: tuple[float, float, float] | None) -> None:
    """Define the tile's component Xform at ``path`` and its welded Mesh below it.

    The Mesh has the tile's name too (``.../tile_0000/tile_0000``): Blender's USD importer
    folds a single-child Xform into its child and names the object after the Mesh prim.
    """
    from pxr import Gf, Kind, Sdf, Usd, UsdGeom, Vt

    xform = UsdGeom.Xform.Define(stage, path)
    mesh = UsdGeom.Mesh.Define(stage, f"{path}/{path.rsplit('/', 1)[-1]}")
    pts, point_of = weld_tile(tile)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(
        np.full(len(tile.faces), 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(
        np.ascontiguousarray(point_of[tile.faces.ravel()])))
    mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(
        np.ascontiguousarray(normals.reshape(-1, 3).astype(np.float32))))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.faceVarying)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    mesh.CreateDoubleSidedAttr(False)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    extent = [Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]
    mesh.CreateExtentAttr(Vt.Vec3fArray(extent))
    if tile.uvs is not None:
        st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(
            "st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
        st.Set(Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(tile.uvs.astype(np.float32))))
        st.SetIndices(Vt.IntArray.FromNumpy(
            np.ascontiguousarray(tile.faces.ravel().astype(np.int32))))
    if display_color is not None:
        mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(
            Vt.Vec3fArray([Gf.Vec3f(*display_color)]))
    prim = xform.GetPrim()
    Usd.ModelAPI(prim).SetKind(Kind.Tokens.component)
    UsdGeom.ModelAPI(prim).SetExtentsHint(Vt.Vec3fArray(extent))
    prim.SetCustomDataByKey("o2g:tile_id", int(tile.tile_id))


def _define_material(stage: Usd.Stage, path: str, texture_rel: str | None,
                     base_color: tuple[float, float, float], set_file: bool = True) -> Any:
    """UsdPreviewSurface material; ``set_file=False`` declares the texture's
    ``inputs:file`` without a value (variants set it).
    """
    from pxr import Gf, Sdf, UsdShade

    material = UsdShade.Material.Define(stage, path)
    surface = UsdShade.Shader.Define(stage, f"{path}/Surface")
    surface.CreateIdAttr("UsdPreviewSurface")
    surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(0.9)
    surface.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    surface.CreateInput("useSpecularWorkflow", Sdf.ValueTypeNames.Int).Set(0)
    diffuse = surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f)
    if texture_rel is None:
        diffuse.Set(Gf.Vec3f(*base_color))
    else:
        reader = UsdShade.Shader.Define(stage, f"{path}/StReader")
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
        st_out = reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)
        tex = UsdShade.Shader.Define(stage, f"{path}/Texture")
        tex.CreateIdAttr("UsdUVTexture")
        file_input = tex.CreateInput("file", Sdf.ValueTypeNames.Asset)
        if set_file:
            file_input.Set(Sdf.AssetPath(texture_rel))
        tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(st_out)
        tex.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set("clamp")
        tex.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set("clamp")
        tex.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
        rgb = tex.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
        diffuse.ConnectToSource(rgb)
    material.CreateSurfaceOutput().ConnectToSource(
        surface.CreateOutput("surface", Sdf.ValueTypeNames.Token))
    return material


def _bind(prim: Any, material: Any) -> None:
    from pxr import UsdShade

    UsdShade.MaterialBindingAPI.Apply(prim).Bind(material)


def _define_camera(stage: Usd.Stage, path: str, cam: PinholeCamera, lo: np.ndarray,
                   hi: np.ndarray) -> None:
    from pxr import Gf, UsdGeom

    ucam = UsdGeom.Camera.Define(stage, path)
    p = camera_parameters(cam)
    ucam.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    ucam.CreateFocalLengthAttr(p["focalLength"])
    ucam.CreateHorizontalApertureAttr(p["horizontalAperture"])
    ucam.CreateVerticalApertureAttr(p["verticalAperture"])
    ucam.CreateHorizontalApertureOffsetAttr(p["horizontalApertureOffset"])
    ucam.CreateVerticalApertureOffsetAttr(p["verticalApertureOffset"])
    ucam.CreateClippingRangeAttr(Gf.Vec2f(*clipping_range(cam, lo, hi)))
    # USD matrices act on row vectors: the transpose of the column-vector matrix.
    ucam.AddTransformOp().Set(Gf.Matrix4d(camera_to_world_gl(cam).T.tolist()))
    prim = ucam.GetPrim()
    prim.SetCustomDataByKey("o2g:image", cam.name)
    prim.SetCustomDataByKey("o2g:width", int(cam.width))
    prim.SetCustomDataByKey("o2g:height", int(cam.height))


def _copy_texture(src: Path, dst: Path) -> None:
    if dst.exists() and os.path.samefile(src, dst):
        return
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


GEO_ATTRIBUTES: dict[str, tuple[str, str]] = {
    "o2g:geo:crs": ("String", "CRS of the ENU frame's map projection: 'EPSG:<code>' for real "
                              "scenes, 'local' for synthetic scenes (not on the Earth)."),
    "o2g:geo:crsWkt": ("String", "OGC WKT of that CRS (a LOCAL_CS for synthetic scenes)."),
    "o2g:geo:originLonLatHeight": ("Double3", "WGS84 longitude, latitude (degrees) and "
                                              "ellipsoidal height (metres) of the stage "
                                              "origin; real scenes only."),
    "o2g:geo:enuToEcef": ("Matrix4d", "Stage (ENU metres, x east, y north, z up) to ECEF "
                                      "(EPSG:4978) metres, USD row-vector convention: "
                                      "ecef = p * M; real scenes only."),
    "o2g:geo:aoi": ("Double4", "Reconstruction area xmin, ymin, xmax, ymax in stage metres."),
    "o2g:geo:zRange": ("Double2", "Scene height range zmin, zmax in stage metres."),
}
"""Geo attributes on the root prim: name -> (Sdf value type name, documentation)."""


def _set_geo_attributes(prim: Any, geo: dict[str, Any]) -> None:
    from pxr import Gf, Sdf

    values: dict[str, Any] = {"o2g:geo:crs": geo["crs"], "o2g:geo:crsWkt": geo["crs_wkt"]}
    if "origin_lat_deg" in geo:
        values["o2g:geo:originLonLatHeight"] = Gf.Vec3d(
            geo["origin_lon_deg"], geo["origin_lat_deg"], geo["origin_alt_m"])
        m = np.asarray(geo["enu_to_ecef"], np.float64).reshape(4, 4)
        values["o2g:geo:enuToEcef"] = Gf.Matrix4d(m.T.tolist())
    if "aoi_m" in geo:
        values["o2g:geo:aoi"] = Gf.Vec4d(*geo["aoi_m"])
        values["o2g:geo:zRange"] = Gf.Vec2d(*geo["z_range_m"])
    for name, value in values.items():
        type_name, doc = GEO_ATTRIBUTES[name]
        attr = prim.CreateAttribute(name, getattr(Sdf.ValueTypeNames, type_name), custom=True)
        attr.Set(value)
        attr.SetDocumentation(doc)


def _set_layer_metadata(stage: Usd.Stage, name: str, geo: dict[str, Any]) -> None:
    from pxr import UsdGeom, Vt

    import o2g_warp

    # Crate files hold typed arrays only, not lists of VtValues.
    geo = {k: Vt.DoubleArray([float(x) for x in v]) if isinstance(v, list) else v
           for k, v in geo.items()}

    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, UsdGeom.LinearUnits.meters)
    layer = stage.GetRootLayer()
    layer.customLayerData = {GEO_KEY: geo, "o2g:generator": f"o2g-warp {o2g_warp.__version__}"}
    layer.documentation = f"{name}: reconstructed city, ENU metres, Z up"


def _texture_variants(stage: Usd.Stage, root: Any, shader_path: str,
                      files: dict[str, str], default: str) -> None:
    """Variant set :data:`TEXTURE_VARIANT_SET` on ``root``: each variant sets the texture
    shader's ``inputs:file`` to its file (paths relative to the layer).
    """
    from pxr import Sdf

    vset = root.GetVariantSets().AddVariantSet(TEXTURE_VARIANT_SET)
    for nm, rel in files.items():
        vset.AddVariant(nm)
        vset.SetVariantSelection(nm)
        with vset.GetVariantEditContext():
            stage.GetPrimAtPath(shader_path).GetAttribute("inputs:file").Set(
                Sdf.AssetPath(rel))
    vset.SetVariantSelection(default)


def write_usd(path: str | os.PathLike[str], asset: CityAsset, *, payloads: bool = False,
              crease_deg: float = 40.0, tiles_dir: str | os.PathLike[str] | None = None,
              texture_name: str | None = None, weld: np.ndarray | None = None,
              normals: np.ndarray | None = None,
              base_color: tuple[float, float, float] = (0.7, 0.7, 0.7)) -> UsdWriteResult:
    """Write the city as a USD layer (``.usdc`` or ``.usda`` by the suffix).

    Every file is written to a temporary name and renamed on success, so an interrupted
    or failed write leaves no partial stage. The texture is copied beside the layer and
    referenced by a relative path.

    Args:
        path: Output layer, suffix ``.usdc`` or ``.usda``.
        asset: The city (validated here).
        payloads: Put each tile in its own layer under ``tiles_dir`` and load it as a
            payload, so that a viewer can open the city unloaded and load tiles on demand.
        crease_deg: Crease angle of the normals (0 flat, 180 smooth).
        tiles_dir: Folder of the tile layers (default ``<stem>_tiles`` beside ``path``);
            replaced as a whole.
        texture_name: File name of the texture copy (default: the texture's own name).
        weld: (V,) optional vertex ids treated as one for normal smoothing (atlas
            ``vmapping``).
        normals: (F, 3, 3) precomputed corner normals (:func:`corner_normals`); overrides
            ``crease_deg`` and ``weld``.
        base_color: Linear RGB of the untextured material.

    Returns:
        What was written.

    Raises:
        InputError: Bad asset, unknown suffix, or an output folder that cannot be written.
    """
    from pxr import Kind, Sdf, Usd, UsdGeom

    out = Path(path)
    ext = out.suffix.lstrip(".").lower()
    if ext not in USD_FORMATS:
        raise InputError(out, f"USD layer suffix must be one of {USD_FORMATS}, got {ext!r}")
    asset.validate()
    check_writable(out.parent)

    texture_rel = None
    tex_dst = None
    copies: dict[Path, Path] = {}
    variant_files: dict[str, str] = {}
    default_variant = ""
    if asset.texture is not None:
        tex_dst = out.parent / (texture_name or Path(asset.texture).name)
        texture_rel = f"./{tex_dst.name}"
        copies[Path(asset.texture)] = tex_dst
        for nm, src in asset.texture_variants.items():
            dst = copies.setdefault(Path(src), out.parent / f"{tex_dst.stem}_{nm}"
                                                            f"{Path(src).suffix.lower()}")
            variant_files[nm] = f"./{dst.name}"
            if Path(src) == Path(asset.texture):
                default_variant = nm

    root = f"/{asset.name}"
    stage = Usd.Stage.CreateInMemory(f"{out.stem}.{ext}", load=Usd.Stage.LoadNone)
    geo = geo_metadata(asset.geo)
    _set_layer_metadata(stage, asset.name, geo)
    city = UsdGeom.Xform.Define(stage, root).GetPrim()
    _set_geo_attributes(city, geo)
    stage.SetDefaultPrim(city)
    Usd.ModelAPI(city).SetKind(Kind.Tokens.assembly)
    geom = UsdGeom.Xform.Define(stage, f"{root}/Geometry").GetPrim()
    Usd.ModelAPI(geom).SetKind(Kind.Tokens.group)
    UsdGeom.Scope.Define(stage, f"{root}/Looks")
    material = _define_material(stage, f"{root}/Looks/CityMaterial", texture_rel, base_color,
                                set_file=not variant_files)
    if variant_files:
        _texture_variants(stage, city, f"{root}/Looks/CityMaterial/Texture", variant_files,
                          default_variant)
    display = None if texture_rel is not None else base_color

    tdir = Path(tiles_dir) if tiles_dir is not None else out.parent / f"{out.stem}_tiles"
    tiles_rel = "./" + Path(os.path.relpath(tdir, out.parent)).as_posix()
    tile_layers: list[Path] = []
    n_points = n_faces = 0
    all_normals = asset_normals(asset, normals, crease_deg, weld)
    face_tile = None if asset.face_tile is None else np.asarray(asset.face_tile)
    with contextlib.ExitStack() as stack:
        tiles_tmp = stack.enter_context(atomic_dir(tdir)) if payloads else None
        for tid in asset.tile_ids:
            tile = asset.tile(int(tid))
            tile_normals = all_normals if face_tile is None else all_normals[face_tile == tid]
            prim_path = f"{root}/Geometry/{tile.prim_name}"
            n_points += len(np.unique(tile.vertices.astype(np.float32), axis=0))
            n_faces += len(tile.faces)
            if tiles_tmp is None:
                _define_mesh(stage, prim_path, tile, tile_normals, display)
                _bind(stage.GetPrimAtPath(prim_path), material)
                continue
            tstage = Usd.Stage.CreateInMemory(f"{tile.prim_name}.{ext}")
            UsdGeom.SetStageUpAxis(tstage, UsdGeom.Tokens.z)
            UsdGeom.SetStageMetersPerUnit(tstage, UsdGeom.LinearUnits.meters)
            _define_mesh(tstage, f"/{tile.prim_name}", tile, tile_normals, display)
            tstage.SetDefaultPrim(tstage.GetPrimAtPath(f"/{tile.prim_name}"))
            if not tstage.GetRootLayer().Export(str(tiles_tmp / f"{tile.prim_name}.{ext}")):
                raise InputError(tdir, f"USD could not write the layer of {tile.prim_name}")
            tile_layers.append(tdir / f"{tile.prim_name}.{ext}")
            prim = stage.DefinePrim(prim_path)
            prim.GetPayloads().AddPayload(Sdf.Payload(f"{tiles_rel}/{tile.prim_name}.{ext}"))
            Usd.ModelAPI(prim).SetKind(Kind.Tokens.component)
            lo, hi = bounds(tile.vertices.astype(np.float32))
            UsdGeom.ModelAPI(prim).SetExtentsHint([tuple(map(float, lo)), tuple(map(float, hi))])
            _bind(prim, material)

        lo, hi = bounds(asset.vertices)
        n_cams = 0
        for group, cams in (("Satellite", asset.cameras), ("Test", asset.test_cameras)):
            if not cams:
                continue
            UsdGeom.Scope.Define(stage, f"{root}/Cameras")
            UsdGeom.Scope.Define(stage, f"{root}/Cameras/{group}")
            for nm, cam in zip(_unique_names([c.name for c in cams]), cams, strict=True):
                _define_camera(stage, f"{root}/Cameras/{group}/{nm}", cam, lo, hi)
                n_cams += 1
        for src, dst in copies.items():
            _copy_texture(src, dst)
        lo32, hi32 = bounds(asset.vertices.astype(np.float32))
        UsdGeom.ModelAPI(city).SetExtentsHint([tuple(map(float, lo32)),
                                               tuple(map(float, hi32))])
        with atomic_path(out) as tmp:
            if not stage.GetRootLayer().Export(str(tmp)):
                raise InputError(out, "USD could not write the layer")
    return UsdWriteResult(out, tuple(tile_layers), tex_dst, len(asset.tile_ids), n_points,
                          n_faces, n_cams)


def write_usdz(usd_path: str | os.PathLike[str], usdz_path: str | os.PathLike[str],
               up_axis: str = "Y") -> Path:
    """Package a written stage, its payload layers and its textures into one ``.usdz``.

    With ``up_axis="Y"`` (the default: AR viewers and the ARKit profile of pxr's compliance
    checker want Y up) the package's root layer is a small Y-up layer whose root prim
    references the Z-up stage and turns it by -90 degrees about x, so ENU (x, y, z) is
    shown at (x, z, -y); the Z-up layer is packaged beside it unchanged.

    Args:
        usd_path: Root layer written by :func:`write_usd`.
        usdz_path: Output package (suffix ``.usdz``).
        up_axis: ``Y`` (wrapped as above) or ``Z`` (the layer packaged as it is).

    Returns:
        ``usdz_path``.

    Raises:
        InputError: Missing source layer, wrong suffix, bad axis, or packaging failure.
    """
    from pxr import Sdf, UsdUtils

    src, dst = Path(usd_path), Path(usdz_path)
    if not src.is_file():
        raise InputError(src, "USD layer to package not found")
    if dst.suffix.lower() != ".usdz":
        raise InputError(dst, "package path must end in .usdz")
    if up_axis not in ("Y", "Z"):
        raise InputError(dst, f"up_axis must be 'Y' or 'Z', got {up_axis!r}")
    check_writable(dst.parent)
    root = src
    if up_axis == "Y":
        root = src.with_name(f"{src.stem}_yup.usdc")
        if root.exists():
            raise InputError(root, "exists; it would be overwritten by the usdz root layer")
    try:
        if up_axis == "Y":
            _write_y_up_wrapper(src, root)
        with atomic_path(dst) as tmp:
            if not UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(root)), str(tmp)):
                raise InputError(src, "USD could not package the stage as usdz")
    finally:
        if root != src:
            root.unlink(missing_ok=True)
    return dst


def _write_y_up_wrapper(src: Path, out: Path) -> None:
    """A Y-up layer whose root prim references ``src``'s default prim, turned Z-up -> Y-up."""
    from pxr import Kind, Sdf, Usd, UsdGeom

    zstage = Usd.Stage.Open(str(src), Usd.Stage.LoadNone)
    if zstage is None or not zstage.GetDefaultPrim():
        raise InputError(src, "stage has no default prim to package")
    name = zstage.GetDefaultPrim().GetName()
    geo = dict(zstage.GetRootLayer().customLayerData).get(GEO_KEY, {})
    geo = {**dict(geo), "up_axis": "Y"}
    stage = Usd.Stage.CreateNew(str(out), load=Usd.Stage.LoadNone)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, UsdGeom.LinearUnits.meters)
    layer = stage.GetRootLayer()
    layer.customLayerData = {**dict(zstage.GetRootLayer().customLayerData), GEO_KEY: geo}
    layer.documentation = (f"{name}: reconstructed city, Y up (ENU x, y, z shown at x, z, -y); "
                           f"the Z-up layer is {src.name}")
    xf = UsdGeom.Xform.Define(stage, f"/{name}")
    prim = xf.GetPrim()
    prim.GetReferences().AddReference(Sdf.Reference(f"./{src.name}"))
    xf.AddRotateXOp().Set(-90.0)
    Usd.ModelAPI(prim).SetKind(Kind.Tokens.assembly)
    stage.SetDefaultPrim(prim)
    if not layer.Save():
        raise InputError(out, "USD could not write the Y-up root layer")


# Reading back ----------------------------------------------------------------------------
@dataclass
class UsdMeshData:
    """Geometry read back from a stage (tests, round trips, the Blender check).

    Attributes:
        tiles: Tile name (the Mesh's parent Xform) -> (points (P_t, 3) float32,
            faces (F_t, 3) int32 into points, st (F_t, 3, 2) float32 per face corner or
            None).
        cameras: Prim path -> ``UsdGeom.Camera``'s ``Gf.Camera`` at the default time.
        custom_layer_data: The root layer's ``customLayerData``.
        texture_files: Resolved paths of every ``UsdUVTexture`` ``inputs:file``.
    """

    tiles: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]]
    cameras: dict[str, Any]
    custom_layer_data: dict[str, Any]
    texture_files: list[str]


def read_usd(path: str | os.PathLike[str]) -> UsdMeshData:
    """Open a stage (payloads loaded) and gather its meshes, cameras and textures.

    Args:
        path: A ``.usdc``, ``.usda`` or ``.usdz`` file.

    Returns:
        The data.

    Raises:
        InputError: The file cannot be opened as a stage.
    """
    from pxr import Usd, UsdGeom, UsdShade

    p = Path(path)
    if not p.is_file():
        raise InputError(p, "USD file not found")
    stage = Usd.Stage.Open(str(p), Usd.Stage.LoadAll)
    if stage is None:
        raise InputError(p, "not a USD stage")
    tiles: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]] = {}
    cams: dict[str, Any] = {}
    textures: list[str] = []
    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.Mesh):
            mesh = UsdGeom.Mesh(prim)
            pts = np.asarray(mesh.GetPointsAttr().Get(), np.float32)
            idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), np.int32)
            counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(), np.int32)
            if not np.all(counts == 3):
                raise InputError(p, f"{prim.GetPath()}: non-triangle faces")
            pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("st")
            st = None
            if pv and pv.HasValue():
                flat = np.asarray(pv.ComputeFlattened(), np.float32)
                if pv.GetInterpolation() == UsdGeom.Tokens.vertex:
                    flat = flat[idx]
                elif pv.GetInterpolation() != UsdGeom.Tokens.faceVarying:
                    raise InputError(p, f"{prim.GetPath()}: st is {pv.GetInterpolation()}")
                st = flat.reshape(-1, 3, 2)
            tiles[prim.GetName()] = (pts, idx.reshape(-1, 3), st)
        elif prim.IsA(UsdGeom.Camera):
            cams[str(prim.GetPath())] = UsdGeom.Camera(prim).GetCamera(Usd.TimeCode.Default())
        elif prim.IsA(UsdShade.Shader):
            sh = UsdShade.Shader(prim)
            if sh.GetIdAttr().Get() == "UsdUVTexture":
                f = sh.GetInput("file").Get()
                textures.append(f.resolvedPath if f is not None else "")
    return UsdMeshData(tiles, cams, dict(stage.GetRootLayer().customLayerData), textures)


def project_with_usd_camera(gf_camera: Any, points: np.ndarray, width: int, height: int
                            ) -> np.ndarray:
    """Project world points through a ``Gf.Camera`` to pixel coordinates (top-left origin).

    Uses USD's own view and projection matrices, independently of our parameter mapping.

    Args:
        gf_camera: ``Gf.Camera`` from ``UsdGeom.Camera.GetCamera``.
        points: (N, 3) world points.
        width: Image width (pixels).
        height: Image height (pixels).

    Returns:
        (N, 2) pixel coordinates.
    """
    fr = gf_camera.frustum
    view = np.array(fr.ComputeViewMatrix(), np.float64)
    proj = np.array(fr.ComputeProjectionMatrix(), np.float64)
    ph = np.hstack([np.asarray(points, np.float64), np.ones((len(points), 1))])
    clip = ph @ view @ proj
    ndc = clip[:, :2] / clip[:, 3:4]
    return np.stack([(ndc[:, 0] + 1) / 2 * width, (1 - ndc[:, 1]) / 2 * height], axis=1)
