"""Wavefront OBJ + MTL writer for a textured mesh (one material, one texture image)."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from o2g_warp.atomic import write_text

__all__ = ["write_obj"]


def write_obj(obj_path: str | os.PathLike[str], mtl_path: str | os.PathLike[str],
              vertices: np.ndarray, faces: np.ndarray, uvs: np.ndarray,
              texture_file: str, material: str = "city") -> None:
    """Write a textured mesh as OBJ with its MTL, both atomically.

    Args:
        obj_path: The ``.obj`` file.
        mtl_path: The ``.mtl`` file (referenced by name from the OBJ; keep them together).
        vertices: (V, 3) positions (world ENU metres, z up; written as they are).
        faces: (F, 3) int indices into ``vertices`` and ``uvs`` (counter-clockwise outward).
        uvs: (V, 2) texture coordinates, (0, 0) = bottom-left of the image (OBJ convention).
        texture_file: Texture image path as written in the MTL (relative to the MTL).
        material: Material name.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64) + 1
    t = np.asarray(uvs, np.float64)
    buf = io.StringIO()
    buf.write(f"mtllib {Path(mtl_path).name}\no {material}\n")
    np.savetxt(buf, v, fmt="v %.6f %.6f %.6f")
    np.savetxt(buf, t, fmt="vt %.7f %.7f")
    buf.write(f"usemtl {material}\n")
    np.savetxt(buf, np.repeat(f, 2, axis=1), fmt="f %d/%d %d/%d %d/%d")
    write_text(obj_path, buf.getvalue())
    write_text(mtl_path, f"newmtl {material}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\n"
                         f"map_Kd {texture_file}\n")
