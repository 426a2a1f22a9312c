"""USD writer: round trip, layer metadata, material, payloads, cameras, usdz, bad input."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh
from export_util import checker_texture, city_asset, with_atlas
from pxr import Usd, UsdGeom, UsdShade

from o2g_warp.cameras import PinholeCamera
from o2g_warp.errors import InputError
from o2g_warp.export.asset import CityAsset, corner_normals, face_normals
from o2g_warp.export.usd import (
    GEO_KEY,
    camera_parameters,
    project_with_usd_camera,
    read_usd,
    write_usd,
    write_usdz,
)


def _corners(asset: CityAsset, data) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(corner positions, corner uvs) written vs read back, over all tiles in tile order."""
    want_p, want_uv, got_p, got_uv = [], [], [], []
    for tid in asset.tile_ids:
        tile = asset.tile(int(tid))
        p, f, st = data.tiles[tile.prim_name]
        want_p.append(tile.vertices[tile.faces].astype(np.float32))
        want_uv.append(tile.uvs[tile.faces])
        got_p.append(p[f])
        got_uv.append(st)
    return tuple(np.concatenate(x) for x in (want_p, want_uv, got_p, got_uv))


@pytest.mark.parametrize("ext", ["usdc", "usda"])
@pytest.mark.parametrize("payloads", [False, True])
def test_round_trip_points_faces_uvs(tmp_path: Path, ext: str, payloads: bool) -> None:
    asset, vmap = city_asset(tmp_path)
    out = tmp_path / "out" / f"city.{ext}"
    r = write_usd(out, asset, payloads=payloads, weld=vmap)
    assert r.n_faces == len(asset.faces)
    assert len(r.tile_layers) == (2 if payloads else 0)
    data = read_usd(out)
    assert sorted(data.tiles) == ["tile_0000", "tile_0001"]
    want_p, want_uv, got_p, got_uv = _corners(asset, data)
    np.testing.assert_array_equal(got_p, want_p)
    np.testing.assert_array_equal(got_uv, want_uv)
    # Welded: one point per distinct position in each tile, fewer than the atlas vertices.
    n_atlas = 0
    for tid in asset.tile_ids:
        tile = asset.tile(int(tid))
        pts = data.tiles[tile.prim_name][0]
        assert len(pts) == len(np.unique(tile.vertices.astype(np.float32), axis=0))
        n_atlas += len(tile.vertices)
    assert r.n_tiles == 2 and r.n_points == sum(len(t[0]) for t in data.tiles.values())
    assert r.n_points < n_atlas


def _open_edges(faces: np.ndarray) -> int:
    """Edges used by exactly one triangle."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, n = np.unique(e, axis=0, return_counts=True)
    return int((n == 1).sum())


def test_welded_tiles_are_open_only_at_the_tile_border(tmp_path: Path) -> None:
    """Closed boxes split into two tiles: each tile is open only where the other tile
    continues it, and the two joined (positions merged) are closed."""
    asset, _ = city_asset(tmp_path)
    out = tmp_path / "out" / "city.usdc"
    write_usd(out, asset)
    data = read_usd(out)
    joined_p, joined_f = [], []
    border: list[set[tuple]] = []
    for name in ("tile_0000", "tile_0001"):
        p, f, _ = data.tiles[name]
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        uniq, n = np.unique(e, axis=0, return_counts=True)
        assert n.max() == 2  # manifold inside the tile
        border.append({tuple(sorted(map(tuple, p[k]))) for k in uniq[n == 1]})
        joined_f.append(f + sum(len(x) for x in joined_p))
        joined_p.append(p)
    # Every open edge of one tile is an open edge of the other (the shared tile border).
    assert border[0] and border[0] == border[1]
    pts = np.concatenate(joined_p)
    _, inv = np.unique(pts, axis=0, return_inverse=True)
    assert _open_edges(inv.reshape(-1)[np.concatenate(joined_f)]) == 0
    # Without welding (one point per atlas vertex) the UV seams would show as open edges.
    tile = asset.tile(0)
    assert _open_edges(tile.faces) > len(border[0])


def test_stage_metadata_material_and_texture(tmp_path: Path) -> None:
    asset, _ = city_asset(tmp_path)
    out = tmp_path / "out" / "city.usda"
    r = write_usd(out, asset, texture_name="texture.png")
    assert r.texture == out.parent / "texture.png" and r.texture.is_file()
    stage = Usd.Stage.Open(str(out))
    assert stage.GetDefaultPrim().GetPath() == "/City"
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    geo = stage.GetRootLayer().customLayerData[GEO_KEY]
    assert geo["crs"] == "EPSG:32617" and geo["origin_lat_deg"] == pytest.approx(30.3)
    assert list(geo["aoi_m"]) == [-30.0, -20.0, 30.0, 20.0]
    tile = stage.GetPrimAtPath("/City/Geometry/tile_0000")
    assert tile.IsA(UsdGeom.Xform) and Usd.ModelAPI(tile).GetKind() == "component"
    assert [c.GetName() for c in tile.GetChildren()] == ["tile_0000"]
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/City/Geometry/tile_0000/tile_0000"))
    hint = np.asarray(UsdGeom.ModelAPI(tile).GetExtentsHint())
    np.testing.assert_allclose(hint, np.asarray(mesh.GetExtentAttr().Get()))
    st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    assert st.GetInterpolation() == UsdGeom.Tokens.faceVarying and st.IsIndexed()
    assert len(st.GetIndices()) == 3 * len(mesh.GetFaceVertexCountsAttr().Get())
    assert mesh.GetSubdivisionSchemeAttr().Get() == UsdGeom.Tokens.none
    assert mesh.GetNormalsInterpolation() == UsdGeom.Tokens.faceVarying
    n = np.asarray(mesh.GetNormalsAttr().Get())
    assert len(n) == 3 * len(mesh.GetFaceVertexCountsAttr().Get())
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    ext = np.asarray(mesh.GetExtentAttr().Get())
    pts = np.asarray(mesh.GetPointsAttr().Get())
    np.testing.assert_allclose(ext, [pts.min(0), pts.max(0)])
    mat, _ = UsdShade.MaterialBindingAPI(mesh.GetPrim()).ComputeBoundMaterial()
    assert mat.GetPath() == "/City/Looks/CityMaterial"
    tex = UsdShade.Shader(stage.GetPrimAtPath("/City/Looks/CityMaterial/Texture"))
    file_input = tex.GetInput("file").Get()
    assert file_input.path == "./texture.png"  # relative asset path
    assert Path(file_input.resolvedPath) == (out.parent / "texture.png").resolve()
    surf = UsdShade.Shader(stage.GetPrimAtPath("/City/Looks/CityMaterial/Surface"))
    src = surf.GetInput("diffuseColor").GetConnectedSources()[0][0]
    assert src.source.GetPath() == tex.GetPath()


def test_untextured_mesh_exports(tmp_path: Path) -> None:
    m = trimesh.creation.icosphere(subdivisions=2, radius=5.0)
    asset = CityAsset(m.vertices, m.faces.astype(np.int32))
    out = tmp_path / "plain.usdc"
    write_usd(out, asset)
    data = read_usd(out)
    assert data.texture_files == []
    (p, f, st), = data.tiles.values()
    assert st is None and len(p) == len(m.vertices) and len(f) == len(m.faces)
    stage = Usd.Stage.Open(str(out))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/City/Geometry/tile_0000/tile_0000"))
    assert np.allclose(mesh.GetDisplayColorAttr().Get()[0], (0.7, 0.7, 0.7))


def test_payloads_load_per_tile(tmp_path: Path) -> None:
    asset, _ = city_asset(tmp_path)
    out = tmp_path / "out" / "city.usdc"
    write_usd(out, asset, payloads=True)
    stage = Usd.Stage.Open(str(out), Usd.Stage.LoadNone)
    meshes = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    assert meshes == []
    tile = stage.GetPrimAtPath("/City/Geometry/tile_0001")
    assert tile.HasPayload() and not tile.IsLoaded()
    hint = UsdGeom.ModelAPI(tile).GetExtentsHint()
    assert len(hint) == 2 and hint[1][2] == pytest.approx(20.0)
    stage.Load("/City/Geometry/tile_0001")
    meshes = [str(p.GetPath()) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    assert meshes == ["/City/Geometry/tile_0001/tile_0001"]
    mat, _ = UsdShade.MaterialBindingAPI(stage.GetPrimAtPath(
        "/City/Geometry/tile_0001")).ComputeBoundMaterial()
    assert mat and mat.GetPath() == "/City/Looks/CityMaterial"


def test_camera_projection_matches_pinhole(tmp_path: Path) -> None:
    base = PinholeCamera.look_at((30.0, -50.0, 80.0), (0, 0, 0), (0, 0, 1), 50.0, 200, 120)
    # Off-centre principal point and non-square pixels exercise every lens parameter.
    K = np.array([[180.0, 0.0, 91.0], [0.0, 205.0, 70.5], [0.0, 0.0, 1.0]])
    cam = PinholeCamera(K, base.R, base.t, 200, 120, "odd.png")
    m = trimesh.creation.box((4, 4, 4))
    asset = CityAsset(m.vertices, m.faces.astype(np.int32), test_cameras=[cam])
    out = tmp_path / "cam.usda"
    write_usd(out, asset)
    data = read_usd(out)
    gf_cam = data.cameras["/City/Cameras/Test/odd"]
    rng = np.random.default_rng(0)
    X = rng.uniform(-20, 20, (50, 3))
    uv_usd = project_with_usd_camera(gf_cam, X, 200, 120)
    uv_ref, z = cam.project(X)
    assert (z > 0).all()
    np.testing.assert_allclose(uv_usd, uv_ref, atol=1e-3)
    p = camera_parameters(cam)
    assert p["focalLength"] / p["horizontalAperture"] == pytest.approx(180.0 / 200)
    near, far = gf_cam.clippingRange.min, gf_cam.clippingRange.max
    depth = cam.world_to_camera(m.vertices)[:, 2]
    assert near < depth.min() and far > depth.max()


def test_camera_lens_in_tenths_of_a_metre(tmp_path: Path) -> None:
    """On a metres stage USD reads focalLength and apertures in decimetres: a 36 mm wide
    aperture is 0.36, and the focal length in mm is fx * 36 / width."""
    cam = PinholeCamera.look_at((0.0, -50.0, 80.0), (0, 0, 0), (0, 0, 1), 50.0, 200, 120)
    m = trimesh.creation.box((4, 4, 4))
    out = tmp_path / "cam.usda"
    write_usd(out, CityAsset(m.vertices, m.faces.astype(np.int32), test_cameras=[cam]))
    stage = Usd.Stage.Open(str(out))
    ucam = UsdGeom.Camera(stage.GetPrimAtPath("/City/Cameras/Test/camera"))
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    to_mm = 0.1 * mpu * 1000.0
    assert ucam.GetHorizontalApertureAttr().Get() * to_mm == pytest.approx(36.0)
    assert ucam.GetFocalLengthAttr().Get() * to_mm == pytest.approx(cam.fx * 36.0 / 200)
    assert ucam.GetVerticalApertureAttr().Get() * to_mm == pytest.approx(
        cam.fx * 36.0 / 200 * 120 / cam.fy)


def test_geo_frame_as_documented_attributes(tmp_path: Path) -> None:
    from o2g_warp.geo import GeoFrame, enu_to_ecef, geodetic_to_ecef

    asset, _ = city_asset(tmp_path)
    out = tmp_path / "out" / "city.usdc"
    write_usd(out, asset)
    stage = Usd.Stage.Open(str(out))
    city = stage.GetPrimAtPath("/City")
    attrs = {a.GetName(): a for a in city.GetAttributes() if a.GetName().startswith("o2g:geo:")}
    assert set(attrs) == {"o2g:geo:crs", "o2g:geo:crsWkt", "o2g:geo:originLonLatHeight",
                          "o2g:geo:enuToEcef", "o2g:geo:aoi", "o2g:geo:zRange"}
    assert all(a.GetDocumentation() for a in attrs.values())
    assert attrs["o2g:geo:crs"].Get() == "EPSG:32617"
    assert "UTM zone 17N" in attrs["o2g:geo:crsWkt"].Get()
    lon, lat, h = attrs["o2g:geo:originLonLatHeight"].Get()
    assert (lon, lat, h) == pytest.approx((-81.7, 30.3, 5.0))
    # Row-vector matrix: a stage point p lands at p * M in ECEF.
    m = np.array(attrs["o2g:geo:enuToEcef"].Get())
    p = np.array([10.0, 20.0, 5.0, 1.0])
    np.testing.assert_allclose((p @ m)[:3], enu_to_ecef(p[:3], asset.geo), atol=1e-6)
    np.testing.assert_allclose(m[3, :3], geodetic_to_ecef(-81.7, 30.3, 5.0), atol=1e-6)
    # A synthetic scene (no CRS) says so, and carries no lat/lon.
    asset.geo = GeoFrame(aoi=(-30.0, -20.0, 30.0, 20.0))
    out = tmp_path / "synthetic" / "city.usdc"
    write_usd(out, asset)
    stage = Usd.Stage.Open(str(out))
    city = stage.GetPrimAtPath("/City")
    assert city.GetAttribute("o2g:geo:crs").Get() == "local"
    assert "LOCAL_CS" in city.GetAttribute("o2g:geo:crsWkt").Get()
    assert not city.HasAttribute("o2g:geo:originLonLatHeight")
    geo = stage.GetRootLayer().customLayerData[GEO_KEY]
    assert "origin_lat_deg" not in geo and geo["crs"] == "local"


def test_texture_variant_set_switches_files(tmp_path: Path) -> None:
    asset, _ = city_asset(tmp_path)
    base = tmp_path / "src" / "base.png"
    checker_texture(base, 32)
    asset.texture_variants = {"refined": asset.texture, "base": base}
    out = tmp_path / "out" / "city.usdc"
    write_usd(out, asset, texture_name="texture.png")
    stage = Usd.Stage.Open(str(out))
    city = stage.GetPrimAtPath("/City")
    vset = city.GetVariantSets().GetVariantSet("texture")
    assert vset.GetVariantNames() == ["base", "refined"]
    assert vset.GetVariantSelection() == "refined"
    shader = UsdShade.Shader(stage.GetPrimAtPath("/City/Looks/CityMaterial/Texture"))

    def resolved() -> Path:
        return Path(shader.GetInput("file").Get().resolvedPath)

    assert resolved().read_bytes() == Path(asset.texture).read_bytes()
    vset.SetVariantSelection("base")
    assert resolved().read_bytes() == base.read_bytes()
    assert resolved().parent == out.parent.resolve()
    z = write_usdz(out, tmp_path / "out" / "city.usdz")
    with zipfile.ZipFile(z) as zf:
        assert {"texture.png", "texture_base.png"} <= set(zf.namelist())


def test_camera_skew_is_refused() -> None:
    base = PinholeCamera.look_at((0, -10, 10), (0, 0, 0), (0, 0, 1), 50.0, 64, 48)
    K = base.K.copy()
    K[0, 1] = 3.0
    with pytest.raises(InputError, match="skew"):
        camera_parameters(PinholeCamera(K, base.R, base.t, 64, 48, "s.png"))


def test_usdz_opens_and_holds_texture(tmp_path: Path) -> None:
    asset, _ = city_asset(tmp_path)
    out = tmp_path / "out" / "city.usdc"
    write_usd(out, asset, payloads=True, texture_name="texture.png")
    z = write_usdz(out, tmp_path / "out" / "city.usdz")
    with zipfile.ZipFile(z) as zf:
        names = zf.namelist()
        assert names[0] == "city_yup.usdc"  # the Y-up root layer over the Z-up city.usdc
        assert {"city.usdc", "texture.png", "city_tiles/tile_0000.usdc"} <= set(names)
        assert all(i.compress_type == zipfile.ZIP_STORED for i in zf.infolist())
    data = read_usd(z)
    assert sorted(data.tiles) == ["tile_0000", "tile_0001"]
    assert data.texture_files and data.texture_files[0].endswith("[texture.png]")
    want_p, _, got_p, _ = _corners(asset, data)
    np.testing.assert_array_equal(got_p, want_p)
    assert len(data.cameras) == 3
    stage = Usd.Stage.Open(str(z))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    # The 20 m tower top is at world y = 20 in the Y-up package.
    bbox = UsdGeom.BBoxCache(Usd.TimeCode.Default(), ["default"]).ComputeWorldBound(
        stage.GetPrimAtPath("/City/Geometry"))
    rng = bbox.ComputeAlignedRange()
    assert rng.GetMax()[1] == pytest.approx(20.0) and rng.GetMin()[2] == pytest.approx(-20.0)


def test_corner_normals_flat_and_smooth() -> None:
    box = trimesh.creation.box((2, 2, 2))
    fn, area = face_normals(box.vertices, box.faces)
    np.testing.assert_allclose(area.sum(), 24.0)
    flat = corner_normals(box.vertices, box.faces, crease_deg=40.0)
    np.testing.assert_allclose(flat, np.repeat(fn[:, None], 3, axis=1), atol=1e-6)
    sphere = trimesh.creation.icosphere(subdivisions=3)
    smooth = corner_normals(sphere.vertices, sphere.faces, crease_deg=180.0)
    radial = sphere.vertices[sphere.faces] / np.linalg.norm(
        sphere.vertices[sphere.faces], axis=-1, keepdims=True)
    assert np.max(np.linalg.norm(smooth - radial, axis=-1)) < 0.02
    # Welding UV-split copies gives the same normals as the unsplit mesh.
    v, f, _, vmap = with_atlas(sphere)
    welded = corner_normals(v, f, crease_deg=180.0, weld=vmap)
    ref = corner_normals(sphere.vertices, vmap[f], crease_deg=180.0)
    np.testing.assert_allclose(welded, ref, atol=1e-6)


def test_corner_normals_reference_loop() -> None:
    """Vectorised chunked version against a plain loop on a random mesh."""
    rng = np.random.default_rng(3)
    m = trimesh.creation.icosphere(subdivisions=1)
    v = m.vertices + rng.normal(0, 0.08, m.vertices.shape)
    fn, area = face_normals(v, m.faces)
    cos_t = np.cos(np.radians(25.0))
    ref = np.zeros((len(m.faces), 3, 3))
    for fi, face in enumerate(m.faces):
        for k, vi in enumerate(face):
            acc = np.zeros(3)
            for gi in np.flatnonzero((m.faces == vi).any(axis=1)):
                if gi == fi or fn[fi] @ fn[gi] >= cos_t:
                    acc += fn[gi] * area[gi]
            ref[fi, k] = acc / np.linalg.norm(acc)
    got = corner_normals(v, m.faces, crease_deg=25.0)
    np.testing.assert_allclose(got, ref, atol=1e-5)


def _no_stray_files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob("*")) if folder.exists() else []


def test_missing_texture_is_a_clear_error(tmp_path: Path) -> None:
    asset, _ = city_asset(tmp_path)
    asset.texture = tmp_path / "nope.png"
    out = tmp_path / "out" / "city.usdc"
    with pytest.raises(InputError, match="texture file not found") as e:
        write_usd(out, asset)
    assert "nope.png" in str(e.value)
    assert _no_stray_files(tmp_path / "out") == []


def test_nan_mesh_is_a_clear_error(tmp_path: Path) -> None:
    asset, _ = city_asset(tmp_path)
    asset.vertices = asset.vertices.copy()
    asset.vertices[7, 2] = np.nan
    asset.source = "geometry/atlas.npz"
    out = tmp_path / "out" / "city.usdc"
    with pytest.raises(InputError, match=r"atlas\.npz.*NaN.*vertex 7"):
        write_usd(out, asset)
    assert _no_stray_files(tmp_path / "out") == []


def test_bad_indices_and_shapes(tmp_path: Path) -> None:
    v = np.zeros((3, 3))
    with pytest.raises(InputError, match="face indices"):
        write_usd(tmp_path / "a.usdc", CityAsset(v + np.eye(3), np.array([[0, 1, 3]])))
    with pytest.raises(InputError, match="uvs must have shape"):
        write_usd(tmp_path / "a.usdc", CityAsset(v + np.eye(3), np.array([[0, 1, 2]]),
                                                 uvs=np.zeros((2, 2), np.float32)))
    with pytest.raises(InputError, match="suffix"):
        write_usd(tmp_path / "a.obj", CityAsset(v + np.eye(3), np.array([[0, 1, 2]])))
    assert not list(tmp_path.glob("*.usd*"))


def test_unwritable_output_folder(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    asset, _ = city_asset(tmp_path)
    with pytest.raises(InputError, match="cannot create the output folder") as e:
        write_usd(blocker / "sub" / "city.usdc", asset)
    assert str(blocker) in str(e.value)


def test_failed_write_leaves_no_partial_file(tmp_path: Path, monkeypatch) -> None:
    asset, _ = city_asset(tmp_path)
    out = tmp_path / "out" / "city.usdc"
    out.parent.mkdir()

    def boom(*a, **k):
        raise RuntimeError("disk full")

    from o2g_warp.export import usd as usd_mod

    monkeypatch.setattr(usd_mod, "_define_camera", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        write_usd(out, asset, payloads=True)
    assert _no_stray_files(out.parent) == []


def test_texture_png_unchanged_in_copy(tmp_path: Path) -> None:
    tex = tmp_path / "t.png"
    img = checker_texture(tex, 32)
    m = trimesh.creation.box((1, 1, 1))
    v, f, uv, _ = with_atlas(m)
    write_usd(tmp_path / "o" / "c.usdc", CityAsset(v, f, uv, texture=tex))
    from PIL import Image

    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "o" / "t.png")), img)


def test_precomputed_normals(tmp_path: Path) -> None:
    asset, vmap = city_asset(tmp_path)
    n = corner_normals(asset.vertices, asset.faces, 40.0, vmap)
    write_usd(tmp_path / "a.usda", asset, weld=vmap)
    write_usd(tmp_path / "b.usda", asset, normals=n)
    sa, sb = Usd.Stage.Open(str(tmp_path / "a.usda")), Usd.Stage.Open(str(tmp_path / "b.usda"))
    for name in ("tile_0000", "tile_0001"):
        na = UsdGeom.Mesh(sa.GetPrimAtPath(f"/City/Geometry/{name}")).GetNormalsAttr().Get()
        nb = UsdGeom.Mesh(sb.GetPrimAtPath(f"/City/Geometry/{name}")).GetNormalsAttr().Get()
        np.testing.assert_array_equal(np.asarray(na), np.asarray(nb))
    with pytest.raises(InputError, match="normals must have shape"):
        write_usd(tmp_path / "c.usda", asset, normals=n[:-1])
    assert not (tmp_path / "c.usda").exists()
