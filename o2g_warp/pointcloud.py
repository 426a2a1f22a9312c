"""Point clouds: read PLY (trimesh) and LAS/LAZ (laspy), write binary PLY atomically.

Coordinates are world metres in the scene's local ENU frame; colours uint8 RGB; normals
unit float32 vectors.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from o2g_warp.atomic import atomic_path
from o2g_warp.errors import InputError


@dataclass
class PointCloud:
    """A coloured point cloud.

    Attributes:
        xyz: (N, 3) float64 positions (metres).
        rgb: (N, 3) uint8 colours, or None.
        normals: (N, 3) float32 unit normals, or None.
    """

    xyz: np.ndarray
    rgb: np.ndarray | None = None
    normals: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    def validate(self, source: str | os.PathLike[str] | None = None) -> None:
        """Check shapes, finiteness and non-emptiness.

        Raises:
            InputError: Naming ``source``.
        """
        if self.xyz.ndim != 2 or self.xyz.shape[1] != 3:
            raise InputError(source, f"points have shape {self.xyz.shape}, expected (N, 3)")
        if len(self) == 0:
            raise InputError(source, "point cloud is empty")
        if not np.all(np.isfinite(self.xyz)):
            raise InputError(source, f"{int((~np.isfinite(self.xyz)).any(1).sum())} points "
                                     "have NaN or Inf coordinates")
        for name, a in (("rgb", self.rgb), ("normals", self.normals)):
            if a is not None and a.shape != self.xyz.shape:
                raise InputError(source, f"{name} has shape {a.shape}, points {self.xyz.shape}")

    def subset(self, mask: np.ndarray) -> PointCloud:
        """Points where ``mask`` (N,) is true."""
        return PointCloud(self.xyz[mask], None if self.rgb is None else self.rgb[mask],
                          None if self.normals is None else self.normals[mask])


def _read_ply(p: Path) -> PointCloud:
    import trimesh

    try:
        geom = trimesh.load(p, process=False, force=None)
    except Exception as e:  # trimesh raises many kinds of errors on broken files
        raise InputError(p, f"cannot parse PLY ({type(e).__name__}: {e})") from e
    if isinstance(geom, trimesh.Scene):
        raise InputError(p, "PLY holds a scene, expected one point cloud or mesh")
    xyz = np.asarray(geom.vertices, np.float64)  # type: ignore[attr-defined]
    rgb = None
    normals = None
    raw = geom.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    if raw is not None and raw.dtype.names:
        names = raw.dtype.names
        if all(c in names for c in ("red", "green", "blue")):
            rgb = np.stack([raw[c] for c in ("red", "green", "blue")], -1).reshape(-1, 3)
            rgb = rgb.astype(np.uint8) if rgb.dtype == np.uint8 else np.clip(
                rgb, 0, 255).astype(np.uint8)
        if all(c in names for c in ("nx", "ny", "nz")):
            normals = np.stack([raw[c] for c in ("nx", "ny", "nz")], -1).reshape(-1, 3)
            normals = normals.astype(np.float32)
    return PointCloud(xyz, rgb, normals)


def _read_las(p: Path) -> PointCloud:
    import laspy

    try:
        las = laspy.read(p)
    except Exception as e:  # laspy errors are not one family
        raise InputError(p, f"cannot parse LAS/LAZ ({type(e).__name__}: {e})") from e
    xyz = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], -1)
    rgb = None
    dims = set(las.point_format.dimension_names)
    if {"red", "green", "blue"} <= dims:
        c = np.stack([np.asarray(las.red), np.asarray(las.green), np.asarray(las.blue)], -1)
        rgb = (c >> 8).astype(np.uint8) if c.max(initial=0) > 255 else c.astype(np.uint8)
    return PointCloud(xyz.astype(np.float64), rgb, None)


def read_points(path: str | os.PathLike[str]) -> PointCloud:
    """Read a point cloud from PLY, LAS or LAZ.

    Args:
        path: File path; the suffix selects the reader.

    Returns:
        The validated, non-empty cloud.

    Raises:
        InputError: Missing, truncated, malformed, empty or non-finite cloud.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "point cloud file not found")
    suffix = p.suffix.lower()
    if suffix == ".ply":
        pc = _read_ply(p)
    elif suffix in (".las", ".laz"):
        pc = _read_las(p)
    else:
        raise InputError(p, f"unsupported point cloud format {suffix!r} (use .ply, .las, .laz)")
    pc.validate(p)
    return pc


def write_ply(path: str | os.PathLike[str], pc: PointCloud) -> None:
    """Write a binary little-endian PLY atomically (x, y, z as double; rgb; normals).

    Raises:
        InputError: An empty or non-finite cloud (never written).
    """
    pc.validate(path)
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if pc.rgb is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if pc.normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    data = np.empty(len(pc), dtype=fields)
    data["x"], data["y"], data["z"] = pc.xyz.T
    if pc.rgb is not None:
        data["red"], data["green"], data["blue"] = np.asarray(pc.rgb, np.uint8).T
    if pc.normals is not None:
        data["nx"], data["ny"], data["nz"] = np.asarray(pc.normals, np.float32).T
    types = {"<f8": "double", "u1": "uchar", "<f4": "float"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(pc)}"]
    header += [f"property {types[t]} {n}" for n, t in fields]
    header.append("end_header")
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(data.tobytes())
