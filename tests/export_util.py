"""Test inputs for the export tests: small textured meshes, cameras and a workspace."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
import xatlas

from o2g_warp.cameras import PinholeCamera
from o2g_warp.export.asset import CityAsset
from o2g_warp.geo import GeoFrame


def checker_texture(path: Path, size: int = 64) -> np.ndarray:
    """Write a colourful checker PNG and return it as (size, size, 3) uint8."""
    from PIL import Image

    yy, xx = np.mgrid[0:size, 0:size]
    img = np.stack([(xx * 255 // size), (yy * 255 // size),
                    ((xx // 8 + yy // 8) % 2) * 200 + 30], axis=-1).astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img).save(path)
    return img


def with_atlas(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """xatlas UVs: (V, 3) split vertices, (F, 3) faces, (V, 2) uvs, (V,) vmapping."""
    vmap, faces, uvs = xatlas.parametrize(np.asarray(mesh.vertices, np.float32),
                                          np.asarray(mesh.faces, np.uint32))
    return (np.asarray(mesh.vertices, np.float64)[vmap], faces.astype(np.int32),
            uvs.astype(np.float32), vmap.astype(np.int64))


def two_buildings() -> tuple[trimesh.Trimesh, np.ndarray]:
    """Ground slab with two boxes (8 m and 20 m tall); faces tiled by the sign of x."""
    ground = trimesh.creation.box((60.0, 40.0, 2.0))
    ground.apply_translation((0, 0, -1.0))
    b1 = trimesh.creation.box((10.0, 12.0, 8.0))
    b1.apply_translation((-15.0, 0.0, 4.0))
    b2 = trimesh.creation.box((8.0, 8.0, 20.0))
    b2.apply_translation((14.0, 5.0, 10.0))
    mesh = trimesh.util.concatenate([ground, b1, b2])
    centroid_x = mesh.triangles_center[:, 0]
    return mesh, (centroid_x > 0).astype(np.int32)


def cameras() -> tuple[list[PinholeCamera], list[PinholeCamera]]:
    """Two near-nadir 'satellite' cameras and one oblique test camera."""
    sat = [PinholeCamera.look_at((5.0, -40.0, 400.0), (0, 0, 0), (0, 1, 0), 12.0, 96, 64,
                                 "sat_000.png"),
           PinholeCamera.look_at((-40.0, 5.0, 400.0), (0, 0, 0), (0, 1, 0), 12.0, 96, 64,
                                 "sat_001.png")]
    test = [PinholeCamera.look_at((0.0, -80.0, 60.0), (0, 0, 5), (0, 0, 1), 45.0, 80, 60,
                                  "test_000.png")]
    return sat, test


def geo() -> GeoFrame:
    """A UTM-referenced frame over the test scene."""
    return GeoFrame(lat_deg=30.3, lon_deg=-81.7, alt_m=5.0, epsg=32617,
                    aoi=(-30.0, -20.0, 30.0, 20.0), z_range=(-2.0, 20.0))


def city_asset(tmp: Path, textured: bool = True) -> tuple[CityAsset, np.ndarray]:
    """The two-building asset with xatlas UVs, two tiles, cameras and geo; plus vmapping."""
    mesh, face_tile = two_buildings()
    v, f, uv, vmap = with_atlas(mesh)
    tex = None
    if textured:
        tex = tmp / "src" / "city_tex.png"
        checker_texture(tex)
    sat, test = cameras()
    return CityAsset(v, f, uv, face_tile, tex, sat, test, geo()), vmap


def make_workspace(root: Path, textured: bool = True, atlas: bool = True) -> Path:
    """A workspace with geometry (atlas or plain PLY), texture, cameras and geo.json."""
    from o2g_warp.atomic import save_npz
    from o2g_warp.cameras import save_cameras
    from o2g_warp.colmap_io import write_model
    from o2g_warp.workspace import Workspace

    ws = Workspace(root)
    mesh, face_tile = two_buildings()
    ws.geometry_mesh.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(ws.geometry_mesh)
    if atlas:
        v, f, uv, vmap = with_atlas(mesh)
        save_npz(ws.geometry_atlas, vertices=v, faces=f, uvs=uv, vmapping=vmap.astype(np.int32),
                 face_tile=face_tile)
    if textured:
        checker_texture(ws.texture_image, 128)
    sat, test = cameras()
    write_model(ws.sparse_dir, sat)
    ws.images_dir.mkdir(parents=True, exist_ok=True)
    save_cameras(ws.gt_test_cameras, test)
    geo().save(ws.geo_json)
    return root
