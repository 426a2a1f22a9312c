"""glTF 2.0 binary (GLB) writer: one node per tile, the texture embedded, cameras as nodes.

glTF is Y-up, so ENU (x east, y north, z up) maps to glTF (x, z, -y); Blender's importer
maps it back to Z-up exactly. Vertices are split wherever a corner's normal differs
(crease-angle shading) or the atlas already split them at UV seams. UVs are handed to
trimesh in the OBJ convention and flipped to glTF's top-left origin on export.
Satellite and test cameras become glTF perspective cameras (glTF has no principal point
offset, so off-centre cameras are approximated; USD keeps them exact) named after their
images. The texture is sampled with clamping at the edges (as in the USD). Geo metadata
goes into ``asset.extras["o2g:geo"]`` with ``up_axis`` "Y" and the axis mapping.
"""

from __future__ import annotations

import io
import json
import math
import os
import struct
from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp.atomic import atomic_path
from o2g_warp.errors import InputError
from o2g_warp.export.asset import (
    CityAsset,
    TileMesh,
    asset_normals,
    check_writable,
    geo_metadata,
)
from o2g_warp.export.usd import camera_to_world_gl, clipping_range

ENU_TO_GLTF = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""(3, 3) rotation taking ENU (Z up) vectors to glTF (Y up) vectors."""

GLTF_AXES = "glTF +X = east, +Y = up, +Z = south (ENU (x, y, z) stored as (x, z, -y))"
"""How the file's axes relate to the ENU frame (written into ``asset.extras``)."""

GL_LINEAR, GL_LINEAR_MIPMAP_LINEAR, GL_CLAMP_TO_EDGE = 9729, 9987, 33071
GL_ARRAY_BUFFER, GL_ELEMENT_ARRAY_BUFFER = 34962, 34963


def split_by_corners(tile: TileMesh, normals: np.ndarray, decimals: int = 4
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    """Give every distinct (vertex, corner normal) pair its own vertex.

    Args:
        tile: The tile mesh.
        normals: (F_t, 3, 3) corner normals.
        decimals: Normals equal after rounding to this many decimals share a vertex.

    Returns:
        vertices: (V', 3) float64 positions.
        faces: (F_t, 3) int32 indices into the new vertices.
        vnormals: (V', 3) float32 unit normals.
        uvs: (V', 2) float32 or ``None``.
        source: (V',) int64 index of each new vertex in ``tile.vertices``.
    """
    vid = tile.faces.reshape(-1).astype(np.int64)
    n = normals.reshape(-1, 3)
    key = np.column_stack([vid.astype(np.float64), np.round(n, decimals)])
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    src = vid[first]
    vn = n[first].astype(np.float32)
    uv = None if tile.uvs is None else tile.uvs[src]
    return tile.vertices[src], inv.reshape(-1, 3).astype(np.int32), vn, uv, src


def _camera_entries(asset: CityAsset) -> list[tuple[str, dict[str, Any], np.ndarray]]:
    lo = np.asarray(asset.vertices).min(axis=0)
    hi = np.asarray(asset.vertices).max(axis=0)
    a4 = np.eye(4)
    a4[:3, :3] = ENU_TO_GLTF
    out = []
    taken: set[str] = set()
    for group, cams in (("sat", asset.cameras), ("test", asset.test_cameras)):
        for cam in cams:
            near, far = clipping_range(cam, lo, hi)
            persp = {"yfov": 2 * math.atan(cam.height / (2 * cam.fy)),
                     "aspectRatio": cam.width * cam.fy / (cam.height * cam.fx),
                     "znear": near, "zfar": far}
            name = Path(cam.name).stem or "camera"
            if name in taken:
                name = f"{group}_{name}"
            base, k = name, 1
            while name in taken:
                name, k = f"{base}_{k}", k + 1
            taken.add(name)
            out.append((name, persp, a4 @ camera_to_world_gl(cam)))
    return out


def write_glb(path: str | os.PathLike[str], asset: CityAsset, *, crease_deg: float = 40.0,
              weld: np.ndarray | None = None, normals: np.ndarray | None = None,
              include_cameras: bool = True,
              base_color: tuple[float, float, float] = (0.7, 0.7, 0.7),
              vertex_colors: np.ndarray | None = None) -> dict[str, int]:
    """Write the city as a GLB with the texture embedded.

    Args:
        path: Output file (``.glb``); written atomically.
        asset: The city (validated here).
        crease_deg: Crease angle of the normals (degrees).
        weld: (V,) optional vertex ids treated as one for normal smoothing.
        normals: (F, 3, 3) precomputed corner normals; overrides ``crease_deg`` and ``weld``.
        include_cameras: Add the satellite and test cameras as camera nodes.
        base_color: Linear RGB of the untextured material.
        vertex_colors: (V, 3) uint8 sRGB colour per asset vertex, written as ``COLOR_0``
            of an untextured asset (the material's base colour is then white).

    Returns:
        Counts: ``n_tiles``, ``n_vertices`` (after splitting), ``n_faces``, ``n_cameras``.

    Raises:
        InputError: Bad asset, wrong suffix or an output folder that cannot be written.
    """
    import trimesh
    from PIL import Image

    out = Path(path)
    if out.suffix.lower() != ".glb":
        raise InputError(out, "glTF binary output must end in .glb")
    asset.validate()
    check_writable(out.parent)
    colors = None
    if vertex_colors is not None:
        colors = np.asarray(vertex_colors)
        if colors.shape != (len(asset.vertices), 3) or asset.texture is not None:
            raise InputError(asset.source, f"vertex_colors must have shape "
                                           f"({len(asset.vertices)}, 3) on an untextured asset")
        colors = np.concatenate([colors.astype(np.uint8),
                                 np.full((len(colors), 1), 255, np.uint8)], axis=1)
        base_color = (1.0, 1.0, 1.0)
    tex_bytes: tuple[bytes, str] | None = None
    if asset.texture is not None:
        tex_bytes = _texture_bytes(Path(asset.texture))
        # trimesh encodes a 1x1 stand-in; the file's own bytes replace it afterwards, which
        # spares re-encoding a large PNG and keeps a JPEG lossless.
        material = trimesh.visual.material.PBRMaterial(
            name="CityMaterial", baseColorTexture=Image.new("RGB", (1, 1)),
            metallicFactor=0.0, roughnessFactor=0.9)
    else:
        material = trimesh.visual.material.PBRMaterial(
            name="CityMaterial", baseColorFactor=[*base_color, 1.0], metallicFactor=0.0,
            roughnessFactor=0.9)

    all_normals = asset_normals(asset, normals, crease_deg, weld)
    ft = None if asset.face_tile is None else np.asarray(asset.face_tile)
    scene = trimesh.Scene()
    n_vert = n_face = 0
    for tid in asset.tile_ids:
        tile = asset.tile(int(tid))
        tile_normals = all_normals if ft is None else all_normals[ft == tid]
        v, f, vn, uv, src = split_by_corners(tile, tile_normals)
        visual: Any
        if colors is not None:
            # trimesh writes COLOR_0 without a material; ``post`` adds the material.
            visual = trimesh.visual.ColorVisuals(vertex_colors=colors[tile.vertex_index[src]])
        elif uv is not None:
            visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
        else:
            visual = trimesh.visual.TextureVisuals(material=material)
        mesh = trimesh.Trimesh(vertices=v @ ENU_TO_GLTF.T, faces=f,
                               vertex_normals=vn @ ENU_TO_GLTF.T.astype(np.float32),
                               visual=visual, process=False, validate=False)
        scene.add_geometry(mesh, geom_name=tile.prim_name, node_name=tile.prim_name)
        n_vert += len(v)
        n_face += len(f)

    cams = _camera_entries(asset) if include_cameras else []
    geo = {**geo_metadata(asset.geo, up_axis="Y"), "axes": GLTF_AXES}

    def post(tree: dict[str, Any]) -> None:
        import o2g_warp

        tree["asset"]["generator"] = f"o2g-warp {o2g_warp.__version__} (trimesh)"
        tree["asset"]["extras"] = {"o2g:geo": geo}
        if colors is not None:
            tree["materials"] = [{"name": "CityMaterial", "pbrMetallicRoughness": {
                "baseColorFactor": [*base_color, 1.0], "metallicFactor": 0.0,
                "roughnessFactor": 0.9}}]
            for mesh in tree.get("meshes", []):
                for prim in mesh["primitives"]:
                    prim["material"] = 0
        if tree.get("textures"):
            tree["samplers"] = [{"magFilter": GL_LINEAR, "minFilter": GL_LINEAR_MIPMAP_LINEAR,
                                 "wrapS": GL_CLAMP_TO_EDGE, "wrapT": GL_CLAMP_TO_EDGE}]
            for tex in tree["textures"]:
                tex["sampler"] = 0
        views = tree.get("bufferViews", [])
        for mesh in tree.get("meshes", []):
            for prim in mesh["primitives"]:
                for acc in prim["attributes"].values():
                    views[tree["accessors"][acc]["bufferView"]]["target"] = GL_ARRAY_BUFFER
                if "indices" in prim:
                    view = views[tree["accessors"][prim["indices"]]["bufferView"]]
                    view["target"] = GL_ELEMENT_ARRAY_BUFFER
        if cams:
            tree.setdefault("cameras", [])
            nodes = tree.setdefault("nodes", [])
            root = tree["scenes"][0].setdefault("nodes", [])
            for name, persp, m in cams:
                tree["cameras"].append({"type": "perspective", "perspective": persp,
                                        "name": name})
                nodes.append({"name": name, "camera": len(tree["cameras"]) - 1,
                              "matrix": m.T.ravel().tolist()})
                root.append(len(nodes) - 1)

    data = trimesh.exchange.gltf.export_glb(scene, include_normals=True,
                                            tree_postprocessor=post)
    if tex_bytes is not None:
        data = replace_glb_image(data, 0, *tex_bytes)
    with atomic_path(out) as tmp:
        tmp.write_bytes(data)
    return {"n_tiles": len(asset.tile_ids), "n_vertices": n_vert, "n_faces": n_face,
            "n_cameras": len(cams)}


def _texture_bytes(path: Path) -> tuple[bytes, str]:
    """The texture file as glTF image bytes and MIME type (re-encoded only when glTF
    viewers could not read it as it is, e.g. a 16-bit PNG).
    """
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            fmt, mode = im.format, im.mode
            if fmt in ("PNG", "JPEG") and mode in ("RGB", "RGBA", "L"):
                return path.read_bytes(), f"image/{fmt.lower()}"
            arr = np.asarray(im)
    except (OSError, UnidentifiedImageError) as e:
        raise InputError(path, f"cannot read the texture ({e})") from e
    if arr.dtype == np.uint16:
        arr = (arr >> 8).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(arr).convert("RGB").save(buf, format="PNG")
    return buf.getvalue(), "image/png"


def _glb_bytes(tree: dict[str, Any], bin_chunk: bytes) -> bytes:
    js = json.dumps(tree, separators=(",", ":")).encode("utf-8")
    js += b" " * (-len(js) % 4)
    bn = bin_chunk + b"\0" * (-len(bin_chunk) % 4)
    total = 12 + 8 + len(js) + (8 + len(bn) if bn else 0)
    out = struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<II", len(js), 0x4E4F534A) + js
    if bn:
        out += struct.pack("<II", len(bn), 0x004E4942) + bn
    return out


def replace_glb_image(data: bytes, image: int, content: bytes, mime: str) -> bytes:
    """Swap the bytes of one embedded image of a GLB, re-packing the binary chunk.

    Args:
        data: The GLB file content (one buffer, as trimesh writes it).
        image: Index into ``images``.
        content: New encoded image (PNG or JPEG bytes).
        mime: ``image/png`` or ``image/jpeg``.

    Returns:
        The new GLB content.
    """
    tree, bin_chunk = _split_glb(data, None)
    target = tree["images"][image]["bufferView"]
    blob = bytearray()
    for i, view in enumerate(tree["bufferViews"]):
        if view.get("buffer", 0) != 0:
            raise InputError(None, "GLB with several buffers: cannot re-pack")
        start = view.get("byteOffset", 0)
        part = content if i == target else bin_chunk[start:start + view["byteLength"]]
        blob += b"\0" * (-len(blob) % 4)
        view["byteOffset"] = len(blob)
        view["byteLength"] = len(part)
        blob += part
    tree["images"][image]["mimeType"] = mime
    tree["buffers"][0]["byteLength"] = len(blob)
    return _glb_bytes(tree, bytes(blob))


def read_glb_json(path: str | os.PathLike[str]) -> tuple[dict[str, Any], bytes]:
    """Split a GLB into its JSON header and binary chunk (for checks and tests).

    Args:
        path: A ``.glb`` file.

    Returns:
        (gltf JSON as a dict, BIN chunk bytes).

    Raises:
        InputError: Not a GLB 2.0 file.
    """
    p = Path(path)
    return _split_glb(p.read_bytes(), p)


def _split_glb(data: bytes, p: Path | None) -> tuple[dict[str, Any], bytes]:
    if len(data) < 20 or data[:4] != b"glTF":
        raise InputError(p, "not a binary glTF file (bad magic)")
    version, length = struct.unpack_from("<II", data, 4)
    if version != 2 or length != len(data):
        raise InputError(p, f"GLB version {version} / length {length} != file size {len(data)}")
    jlen, jtype = struct.unpack_from("<II", data, 12)
    if jtype != 0x4E4F534A:
        raise InputError(p, "first GLB chunk is not JSON")
    tree = json.loads(data[20:20 + jlen])
    off = 20 + jlen
    bin_chunk = b""
    if off + 8 <= len(data):
        blen, _ = struct.unpack_from("<II", data, off)
        bin_chunk = data[off + 8: off + 8 + blen]
    return tree, bin_chunk


def glb_accessor(tree: dict[str, Any], bin_chunk: bytes, index: int) -> np.ndarray:
    """Decode one accessor of a GLB (float32/uint32/uint16/uint8, tightly packed).

    Args:
        tree: The glTF JSON.
        bin_chunk: The BIN chunk.
        index: Accessor index.

    Returns:
        (count, components) array (components 1 is squeezed).
    """
    acc = tree["accessors"][index]
    view = tree["bufferViews"][acc["bufferView"]]
    dtype = {5126: np.float32, 5125: np.uint32, 5123: np.uint16, 5121: np.uint8}[
        acc["componentType"]]
    ncomp = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    arr = np.frombuffer(bin_chunk, dtype=dtype, count=acc["count"] * ncomp, offset=start)
    return arr.reshape(acc["count"], ncomp) if ncomp > 1 else arr
