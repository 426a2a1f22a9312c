"""GLB writer: geometry and UV round trip, embedded texture, cameras, metadata, bad input."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
from export_util import city_asset
from PIL import Image

from o2g_warp.errors import InputError
from o2g_warp.export.asset import CityAsset
from o2g_warp.export.gltf import ENU_TO_GLTF, glb_accessor, read_glb_json, write_glb


def _prims(tree: dict, bin_chunk: bytes) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for node in tree["nodes"]:
        if "mesh" not in node:
            continue
        prim = tree["meshes"][node["mesh"]]["primitives"][0]
        a = prim["attributes"]
        out[node["name"]] = {
            "pos": glb_accessor(tree, bin_chunk, a["POSITION"]),
            "nrm": glb_accessor(tree, bin_chunk, a["NORMAL"]),
            "uv": glb_accessor(tree, bin_chunk, a["TEXCOORD_0"]) if "TEXCOORD_0" in a else None,
            "idx": glb_accessor(tree, bin_chunk, prim["indices"]).reshape(-1, 3),
        }
    return out


def test_glb_round_trip(tmp_path: Path) -> None:
    asset, vmap = city_asset(tmp_path)
    out = tmp_path / "out" / "city.glb"
    counts = write_glb(out, asset, weld=vmap)
    assert counts["n_tiles"] == 2 and counts["n_faces"] == len(asset.faces)
    tree, bin_chunk = read_glb_json(out)
    prims = _prims(tree, bin_chunk)
    assert sorted(prims) == ["tile_0000", "tile_0001"]
    assert sum(len(p["pos"]) for p in prims.values()) == counts["n_vertices"]
    # Every glTF triangle maps back (Y-up -> ENU) onto an asset triangle with its UVs.
    lookup = {}
    for f in np.asarray(asset.faces):
        for k in range(3):
            lookup.setdefault(tuple(np.round(asset.vertices[f[k]], 4)), set()).add(
                tuple(np.round(asset.uvs[f[k]], 5)))
    n_tri = 0
    for p in prims.values():
        enu = p["pos"].astype(np.float64) @ ENU_TO_GLTF  # inverse rotation = transpose
        uv_obj = p["uv"].copy()
        uv_obj[:, 1] = 1.0 - uv_obj[:, 1]  # glTF origin top-left -> OBJ bottom-left
        for tri in p["idx"]:
            for vi in tri:
                key = tuple(np.round(enu[vi], 4))
                assert key in lookup
                assert any(np.allclose(uv_obj[vi], u, atol=1e-5) for u in lookup[key])
            n_tri += 1
        np.testing.assert_allclose(np.linalg.norm(p["nrm"], axis=1), 1.0, atol=1e-4)
        # Normals agree with the winding (outward): n . (e1 x e2) > 0.
        tri = enu[p["idx"]]
        cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n_enu = p["nrm"].astype(np.float64) @ ENU_TO_GLTF
        assert (np.einsum("ij,ij->i", cr, n_enu[p["idx"][:, 0]]) > 0).all()
    assert n_tri == len(asset.faces)
    # Flat box faces: 24 distinct (position, normal) pairs per box at most.
    assert counts["n_vertices"] <= 3 * 24 + len(asset.vertices)


def test_glb_embedded_texture_and_material(tmp_path: Path) -> None:
    asset, _ = city_asset(tmp_path)
    out = tmp_path / "city.glb"
    write_glb(out, asset)
    tree, bin_chunk = read_glb_json(out)
    assert len(tree["images"]) == 1 and tree["images"][0]["mimeType"] == "image/png"
    view = tree["bufferViews"][tree["images"][0]["bufferView"]]
    png = bin_chunk[view.get("byteOffset", 0): view.get("byteOffset", 0) + view["byteLength"]]
    assert png == asset.texture.read_bytes()  # the file itself, not a re-encoding
    assert len(bin_chunk) % 4 == 0 and tree["buffers"][0]["byteLength"] == len(bin_chunk)
    mat = tree["materials"][0]
    assert mat["name"] == "CityMaterial"
    assert mat["pbrMetallicRoughness"]["baseColorTexture"]["index"] == 0
    geo = tree["asset"]["extras"]["o2g:geo"]
    assert geo["crs"] == "EPSG:32617" and geo["up_axis"] == "Y"  # glTF is Y up
    assert "+Y = up" in geo["axes"]
    # The texture is clamped at its edges (the USD's wrap mode), not repeated.
    sampler = tree["samplers"][tree["textures"][0]["sampler"]]
    assert sampler["wrapS"] == sampler["wrapT"] == 33071
    # trimesh reads it back as two textured meshes.
    scene = trimesh.load(out)
    assert len(scene.geometry) == 2
    assert all(g.visual.uv is not None for g in scene.geometry.values())


@pytest.mark.parametrize("kind", ["jpeg", "png16"])
def test_glb_other_texture_files(tmp_path: Path, kind: str) -> None:
    asset, _ = city_asset(tmp_path)
    rgb = np.asarray(Image.open(asset.texture).convert("RGB"))
    if kind == "jpeg":
        asset.texture = tmp_path / "t.jpg"
        Image.fromarray(rgb).save(asset.texture, quality=90)
    else:
        asset.texture = tmp_path / "t16.png"
        Image.fromarray(rgb[..., 0].astype(np.uint16) * 257).save(asset.texture)
    out = tmp_path / "c.glb"
    write_glb(out, asset)
    tree, bin_chunk = read_glb_json(out)
    img = tree["images"][0]
    view = tree["bufferViews"][img["bufferView"]]
    blob = bin_chunk[view["byteOffset"]: view["byteOffset"] + view["byteLength"]]
    got = np.asarray(Image.open(io.BytesIO(blob)))
    if kind == "jpeg":
        assert img["mimeType"] == "image/jpeg" and blob == asset.texture.read_bytes()
    else:  # 16-bit grey is re-encoded as 8-bit RGB PNG
        assert img["mimeType"] == "image/png" and got.dtype == np.uint8 and got.ndim == 3
        np.testing.assert_array_equal(got[..., 1], rgb[..., 0])
    # Accessors still decode after the re-pack.
    pos = glb_accessor(tree, bin_chunk, tree["meshes"][0]["primitives"][0]["attributes"][
        "POSITION"])
    assert np.isfinite(pos).all() and len(pos) > 0


def test_glb_cameras(tmp_path: Path) -> None:
    asset, _ = city_asset(tmp_path)
    out = tmp_path / "city.glb"
    counts = write_glb(out, asset)
    assert counts["n_cameras"] == 3
    tree, _ = read_glb_json(out)
    cam_nodes = [n for n in tree["nodes"] if "camera" in n]
    assert [n["name"] for n in cam_nodes] == ["sat_000", "sat_001", "test_000"]
    scene_nodes = set(tree["scenes"][0]["nodes"])
    assert all(tree["nodes"].index(n) in scene_nodes for n in cam_nodes)
    test_cam = asset.test_cameras[0]
    node = cam_nodes[2]
    m = np.asarray(node["matrix"]).reshape(4, 4).T  # column-major -> row-major
    # Camera centre (glTF Y-up) and optical axis (-Z local) map back to ours.
    np.testing.assert_allclose(ENU_TO_GLTF.T @ m[:3, 3], test_cam.center, atol=1e-9)
    np.testing.assert_allclose(ENU_TO_GLTF.T @ -m[:3, 2], test_cam.forward, atol=1e-9)
    persp = tree["cameras"][node["camera"]]["perspective"]
    assert persp["yfov"] == pytest.approx(math.radians(test_cam.fov_deg()[1]))
    assert persp["aspectRatio"] == pytest.approx(80 / 60)


def test_glb_untextured(tmp_path: Path) -> None:
    m = trimesh.creation.box((2, 2, 2))
    out = tmp_path / "plain.glb"
    counts = write_glb(out, CityAsset(m.vertices, m.faces.astype(np.int32)))
    assert counts["n_vertices"] == 24  # flat shading splits each corner
    tree, _ = read_glb_json(out)
    assert "images" not in tree or not tree["images"]
    assert tree["materials"][0]["pbrMetallicRoughness"]["baseColorFactor"][:3] == \
        pytest.approx([0.7, 0.7, 0.7], abs=1 / 255)  # trimesh stores 8-bit colours


def test_glb_bad_input(tmp_path: Path) -> None:
    asset, _ = city_asset(tmp_path)
    asset.texture = tmp_path / "missing.png"
    with pytest.raises(InputError, match="texture file not found"):
        write_glb(tmp_path / "a.glb", asset)
    asset, _ = city_asset(tmp_path)
    asset.vertices = asset.vertices.copy()
    asset.vertices[0] = np.inf
    with pytest.raises(InputError, match="NaN or Inf"):
        write_glb(tmp_path / "a.glb", asset)
    with pytest.raises(InputError, match=r"\.glb"):
        write_glb(tmp_path / "a.gltf", city_asset(tmp_path)[0])
    blocker = tmp_path / "blocker"
    blocker.write_text("x")
    with pytest.raises(InputError, match="cannot create the output folder"):
        write_glb(blocker / "a.glb", city_asset(tmp_path)[0])
    assert not list(tmp_path.glob("*.glb")) and not list(tmp_path.glob(".*"))


def test_read_glb_rejects_junk(tmp_path: Path) -> None:
    p = tmp_path / "x.glb"
    p.write_bytes(b"not a glb file at all")
    with pytest.raises(InputError, match="bad magic"):
        read_glb_json(p)
