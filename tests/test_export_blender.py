"""Blender (bpy) imports our USD, USDZ and GLB headlessly and renders a preview."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from export_util import city_asset, make_workspace

from o2g_warp import config as cfgmod
from o2g_warp.blender_check import bpy_available, bpy_import_error
from o2g_warp.export.gltf import write_glb
from o2g_warp.export.usd import write_usd, write_usdz
from o2g_warp.exporting import export_workspace
from o2g_warp.workspace import Workspace

pytestmark = [
    pytest.mark.dcc,
    pytest.mark.skipif(not bpy_available(),
                       reason="Blender's bpy module is not installed (pip install -e .[dcc])"),
]


@pytest.fixture(autouse=True)
def _bpy_imports() -> None:
    """Skip (not fail) when bpy is installed but cannot be imported here."""
    why = bpy_import_error()
    if why is not None:
        pytest.skip(why)


def test_blender_imports_usd_usdz_and_glb(tmp_path: Path) -> None:
    from o2g_warp import blender_check as bc

    asset, vmap = city_asset(tmp_path)
    out = tmp_path / "out"
    r = write_usd(out / "city.usdc", asset, weld=vmap, texture_name="texture.png")
    write_usdz(out / "city.usdc", out / "city.usdz")
    g = write_glb(out / "city.glb", asset, weld=vmap)
    for path in (out / "city.usdc", out / "city.usdz"):
        s = bc.import_usd(path)
        assert sorted(s.mesh_objects) == ["tile_0000", "tile_0001"], s
        assert (s.n_vertices, s.n_faces) == (r.n_points, r.n_faces)
        assert s.materials == ["CityMaterial"]
        assert s.texture_resolved and s.images[0]["size"] == [64, 64]
        assert s.n_cameras == 3
        # welded tiles: open only along the tile border as imported, closed once joined
        assert s.open_edges > 0 and s.open_edges_joined == 0, s
    write_usd(out / "payload" / "city.usdc", asset, weld=vmap, payloads=True)
    s = bc.import_usd(out / "payload" / "city.usdc")  # Blender loads the tile payloads
    assert sorted(s.mesh_objects) == ["tile_0000", "tile_0001"]
    assert (s.n_vertices, s.n_faces) == (r.n_points, r.n_faces) and s.texture_resolved
    s = bc.import_glb(out / "city.glb")
    assert sorted(s.mesh_objects) == ["tile_0000", "tile_0001"]
    assert (s.n_vertices, s.n_faces) == (g["n_vertices"], g["n_faces"])
    assert s.texture_resolved and s.images[0]["packed"] and s.images[0]["size"] == [64, 64]
    assert s.n_cameras == 3


def test_blender_sees_enu_positions(tmp_path: Path) -> None:
    """Both importers put the 20 m tower top at z = 20 (Z up, metres)."""
    import bpy

    from o2g_warp import blender_check as bc

    asset, _ = city_asset(tmp_path, textured=False)
    write_usd(tmp_path / "c.usda", asset)
    write_glb(tmp_path / "c.glb", asset)
    for imp, path in ((bc.import_usd, tmp_path / "c.usda"), (bc.import_glb, tmp_path / "c.glb")):
        imp(path)
        pts = np.concatenate([
            np.array([obj.matrix_world @ v.co for v in obj.data.vertices])
            for obj in bpy.context.scene.objects if obj.type == "MESH"])
        np.testing.assert_allclose(pts.min(0), asset.vertices.min(0), atol=1e-4)
        np.testing.assert_allclose(pts.max(0), asset.vertices.max(0), atol=1e-4)


def _loop_uvs(bpy) -> np.ndarray:
    """(L, 5) world position and UV of every face corner Blender holds."""
    rows = []
    for obj in bpy.context.scene.objects:
        if obj.type != "MESH":
            continue
        me = obj.data
        uv = me.uv_layers.active.data
        for loop in me.loops:
            co = obj.matrix_world @ me.vertices[loop.vertex_index].co
            rows.append((*co, *uv[loop.index].uv))
    return np.array(rows)


def _same_rows(a: np.ndarray, b: np.ndarray, tol: float = 1e-4) -> bool:
    from scipy.spatial import cKDTree

    return bool(cKDTree(b).query(a)[0].max() < tol and cKDTree(a).query(b)[0].max() < tol)


def test_usd_and_glb_uvs_agree_in_blender(tmp_path: Path) -> None:
    """USD keeps (0, 0) bottom-left, the GLB flips v; Blender must see the same UVs."""
    import bpy

    from o2g_warp import blender_check as bc

    asset, _ = city_asset(tmp_path)
    write_usd(tmp_path / "c.usdc", asset)
    write_glb(tmp_path / "c.glb", asset)
    bc.import_usd(tmp_path / "c.usdc")
    from_usd = _loop_uvs(bpy)
    bc.import_glb(tmp_path / "c.glb")
    from_glb = _loop_uvs(bpy)
    assert len(from_usd) == len(from_glb) == 3 * len(asset.faces)
    assert _same_rows(from_usd, from_glb)
    f = np.asarray(asset.faces).ravel()
    ref = np.column_stack([asset.vertices[f], asset.uvs[f]])
    assert _same_rows(from_usd, ref)
    flipped = ref.copy()
    flipped[:, 4] = 1.0 - flipped[:, 4]
    assert not _same_rows(from_usd, flipped)  # the check can tell a v flip apart


def test_export_stage_blender_check_and_preview(tmp_path: Path) -> None:
    from PIL import Image

    root = make_workspace(tmp_path / "ws")
    ws = Workspace(root)
    cfg = cfgmod.resolve("export", "test", None, ["blender_check=true"])
    res = export_workspace(ws, cfg)
    assert res.blender is not None and res.blender["problems"] == []
    assert res.blender["usdc"]["n_vertices"] == res.counts["n_points"]
    img = np.asarray(Image.open(ws.export_blender_preview).convert("RGB"), np.float32)
    assert img.shape == (120, 160, 3)
    assert img.std() > 5.0  # not a blank frame
    centre = img[40:80, 50:110].reshape(-1, 3)
    corner = img[:10, :10].reshape(-1, 3)
    assert np.abs(centre.mean(0) - corner.mean(0)).max() > 5.0  # the city, not just sky
    assert ws.export_blender_report.is_file()
