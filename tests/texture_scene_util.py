"""Small textured scenes for the texture tests: an xatlas-unwrapped cube and a toy city."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import scipy.ndimage as nd
import trimesh
import xatlas
from onnx import TensorProto, helper

from o2g_warp.atomic import save_image, save_npz
from o2g_warp.cameras import PinholeCamera, save_cameras
from o2g_warp.colmap_io import write_model
from o2g_warp.texture.paint import Atlas
from o2g_warp.texture.render import render_mesh
from o2g_warp.workspace import Workspace


def unwrap(mesh: trimesh.Trimesh) -> Atlas:
    vm, ind, uvs = xatlas.parametrize(mesh.vertices, mesh.faces)
    return Atlas(np.asarray(mesh.vertices)[vm], ind.astype(np.int32), uvs.astype(np.float32))


def cube_atlas(subdivisions: int = 2) -> Atlas:
    box = trimesh.creation.box(extents=(2, 2, 2))
    for _ in range(subdivisions):
        box = box.subdivide()
    return unwrap(box)


def city_mesh() -> trimesh.Trimesh:
    ground = trimesh.creation.box(extents=(40, 40, 1))
    ground.apply_translation((0, 0, -0.5))
    parts = [ground]
    for (x, y, w, d, h) in [(-8, -6, 8, 10, 6), (9, 7, 10, 8, 10), (6, -10, 6, 6, 4)]:
        b = trimesh.creation.box(extents=(w, d, h))
        b.apply_translation((x, y, h / 2))
        parts.append(b)
    m = trimesh.util.concatenate(parts)
    return m.subdivide()


def smooth_texture(size: int, seed: int = 0, cells: int = 24) -> np.ndarray:
    rng = np.random.default_rng(seed)
    coarse = rng.random((cells, cells, 3))
    return nd.zoom(coarse, (size / cells, size / cells, 1), order=1).clip(0, 1).astype(np.float32)


def orbit_cameras(dist: float, fov: float, res: int, elevations=(-40, 0, 40),
                  azimuths=range(0, 360, 60), poles: bool = True) -> list[PinholeCamera]:
    dirs = [(a, e) for e in elevations for a in azimuths]
    if poles:
        dirs += [(0, 89.0), (0, -89.0)]
    cams = []
    for i, (az, el) in enumerate(dirs):
        d = np.array([np.cos(np.radians(el)) * np.cos(np.radians(az)),
                      np.cos(np.radians(el)) * np.sin(np.radians(az)), np.sin(np.radians(el))])
        up = [0, 0, 1] if abs(el) < 80 else [1, 0, 0]
        cams.append(PinholeCamera.look_at(dist * d, [0, 0, 0], up, fov, res, res, f"v{i:02d}.png"))
    return cams


def make_test_cameras() -> list[PinholeCamera]:
    cams = []
    for i, alt in enumerate([20.0, 20.0, 40.0]):
        eye = np.array([-10.0 + 10 * i, -30.0, alt])
        c = PinholeCamera.look_at(eye, [eye[0], eye[1] + alt, 0], [0, 0, 1], 50.0, 96, 64,
                                  f"test_{int(alt)}m_{i}.png")
        c.meta = {"altitude_m": alt}
        cams.append(c)
    # A view without a nominal altitude, like a held-out satellite view of a real scene.
    cams.append(PinholeCamera.look_at([0.0, -20.0, 60.0], [0, 0, 0], [0, 0, 1], 50.0, 96, 64,
                                      "held_out.png"))
    return cams


def tiny_onnx(path: Path, scale: tuple[float, float, float]) -> Path:
    """A restorer-contract ONNX model: y = x * scale (per channel)."""
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["n", 3, "h", "w"])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["n", 3, "h", "w"])
    s = helper.make_tensor("s", TensorProto.FLOAT, [1, 3, 1, 1], list(scale))
    graph = helper.make_graph([helper.make_node("Mul", ["x", "s"], ["y"])], "scale", [x], [y],
                              initializer=[s])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, path)
    return path


def write_texture_workspace(root: Path, atlas: Atlas, face_tile: np.ndarray,
                            cams: list[PinholeCamera]) -> tuple[Workspace, Path]:
    """A texture-stage workspace over ``atlas``: the atlas (with ``face_tile``), satellite
    images rendered from a smooth ground-truth texture with a gain per view, their COLMAP
    model, test views with ground truth, and an identity ONNX restorer.

    Returns:
        The workspace and the restorer's path.
    """
    ws = Workspace(root)
    gt = smooth_texture(256, seed=4, cells=32)
    save_npz(ws.geometry_atlas, vertices=atlas.vertices, faces=atlas.faces, uvs=atlas.uvs,
             vmapping=np.arange(len(atlas.vertices), dtype=np.int32), face_tile=face_tile)
    for k, c in enumerate(cams):
        img, _ = render_mesh(atlas.vertices, atlas.faces, atlas.uvs, gt, c)
        save_image(ws.images_dir / c.name, np.clip(img * (0.9 + 0.05 * k), 0, 1))
    write_model(ws.sparse_dir, cams)
    tcams = make_test_cameras()
    for c in tcams:
        save_image(ws.gt_test_images_dir / c.name,
                   render_mesh(atlas.vertices, atlas.faces, atlas.uvs, gt, c)[0])
    save_cameras(ws.gt_test_cameras, tcams)
    return ws, tiny_onnx(root / "restorer.onnx", (1.0, 1.0, 1.0))
