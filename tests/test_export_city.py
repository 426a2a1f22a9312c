"""Export of a procedural city through the geometry stage's atlas contract (atlas.npz)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from export_util import cameras, geo

from o2g_warp import config as cfgmod
from o2g_warp.blender_check import bpy_available, bpy_import_error
from o2g_warp.export.usd import read_usd
from o2g_warp.export.usd_validate import validate_usd
from o2g_warp.exporting import export_workspace, load_atlas
from o2g_warp.workspace import Workspace


def _city_workspace(root: Path, size: int = 256) -> Workspace:
    """Synthetic city (reduced LOD, 200 m) -> atlas.npz + a texture of object colours."""
    from PIL import Image, ImageDraw

    from o2g_warp.cameras import save_cameras
    from o2g_warp.colmap_io import write_model
    from o2g_warp.geometry.atlas import build_atlas
    from o2g_warp.synth.city import generate_city

    city = generate_city(0, 200.0, "reduced")
    mesh = city.to_trimesh()
    # Drop the far horizon ground (kilometres wide) so that the city fills the atlas.
    inside = (np.abs(mesh.vertices[mesh.faces][..., :2]) <= 110.0).all(axis=(1, 2))
    mesh.update_faces(inside)
    mesh.remove_unreferenced_vertices()
    obj = np.asarray(mesh.face_attributes["object"])
    ft = (mesh.triangles_center[:, 0] > 0).astype(np.int32) + 2 * (
        mesh.triangles_center[:, 1] > 0).astype(np.int32)
    atlas = build_atlas(np.asarray(mesh.vertices), np.asarray(mesh.faces), ft,
                        texture_size=size, workers=1)
    ws = Workspace(root)
    ws.geometry_atlas.parent.mkdir(parents=True)
    atlas.save(str(ws.geometry_atlas))
    # Paint each face's UV triangle with its object's colour (row = (1 - v) * size).
    face_obj = _atlas_face_objects(atlas, mesh, obj)
    img = Image.new("RGB", (size, size), (90, 90, 90))
    draw = ImageDraw.Draw(img)
    col = (np.clip(city.object_color, 0, 1) ** (1 / 2.2) * 255).astype(int)
    for f, o in zip(atlas.faces, face_obj, strict=True):
        uv = atlas.uvs[f]
        draw.polygon([(u * size, (1 - v) * size) for u, v in uv], fill=tuple(col[o]))
    ws.texture_image.parent.mkdir(parents=True)
    img.save(ws.texture_image)
    sat, test = cameras()
    write_model(ws.sparse_dir, sat)
    save_cameras(ws.gt_test_cameras, test)
    g = geo()
    g.aoi = (-100.0, -100.0, 100.0, 100.0)
    g.z_range = (-5.0, max(city.max_height_m, 1.0) + 5.0)
    g.save(ws.geo_json)
    return ws


def _atlas_face_objects(atlas, mesh, obj: np.ndarray) -> np.ndarray:
    """Object id of each atlas face (atlas faces map to mesh faces through vmapping)."""
    key = {tuple(sorted(f)): o for f, o in zip(np.asarray(mesh.faces), obj, strict=True)}
    return np.array([key.get(tuple(sorted(atlas.vmapping[f])), 0) for f in atlas.faces])


def test_city_atlas_exports_and_validates(tmp_path: Path) -> None:
    ws = _city_workspace(tmp_path / "ws")
    v, f, _uv, _vmap, ft = load_atlas(ws.geometry_atlas)
    res = export_workspace(ws, cfgmod.resolve("export", "test", None, ["payloads=true"]))
    assert res.counts["n_tiles"] == len(np.unique(ft)) == 4
    assert res.counts["n_faces"] == len(f)
    for ext in ("usdc", "usdz"):
        assert validate_usd(ws.export_usd(ext)).ok
    data = read_usd(ws.export_usd("usdz"))
    assert sum(len(t[1]) for t in data.tiles.values()) == len(f)
    all_pts = np.concatenate([t[0] for t in data.tiles.values()])
    np.testing.assert_allclose(all_pts.max(0), v.max(0), atol=1e-4)
    geo_data = data.custom_layer_data["o2g:geo"]
    assert list(geo_data["aoi_m"]) == [-100.0, -100.0, 100.0, 100.0]


@pytest.mark.dcc
@pytest.mark.skipif(not bpy_available(),
                    reason="Blender's bpy module is not installed (pip install -e .[dcc])")
def test_city_blender_check(tmp_path: Path) -> None:
    if bpy_import_error() is not None:
        pytest.skip(str(bpy_import_error()))
    ws = _city_workspace(tmp_path / "ws")
    res = export_workspace(ws, cfgmod.resolve("export", "test", None, [
        "blender_check=true", "preview_size=[320, 240]", "preview_samples=16"]))
    assert res.blender is not None and res.blender["problems"] == []
    assert res.blender["usdc"]["texture_resolved"] and res.blender["glb"]["texture_resolved"]
    assert ws.export_blender_preview.is_file()
