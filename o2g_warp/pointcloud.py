"""Point clouds: read PLY (ASCII or binary, our own reader) and LAS/LAZ (laspy), write binary
PLY atomically.

Readers check a file's header against its size and the machine's memory before reading
its points: a header that claims more points than the file holds is refused.

Coordinates are world metres in the scene's local ENU frame; colours uint8 RGB; normals
unit float32 vectors.
"""

from __future__ import annotations

import math
import os
import struct
import typing
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from o2g_warp import limits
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


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
              "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
              "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
              "float64": "f8"}
_PLY_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}
_PLY_MAX_HEADER = 1 << 16


@dataclass
class _PlyElement:
    name: str
    count: int
    props: list[tuple[str, str]]  # (name, numpy type); a list property has type "list"


def _ply_header(p: Path, f: typing.BinaryIO) -> tuple[str, list[_PlyElement]]:
    """Parse a PLY header; the file is left at the first byte of the data."""
    head = f.read(_PLY_MAX_HEADER)
    if not (head.startswith(b"ply\n") or head.startswith(b"ply\r\n")):
        raise InputError(p, "not a PLY file (it does not start with 'ply')")
    end = head.find(b"end_header")
    if end < 0:
        raise InputError(p, f"PLY header has no 'end_header' in its first {_PLY_MAX_HEADER} "
                            "bytes (truncated or not a PLY file)")
    stop = head.find(b"\n", end)
    if stop < 0:
        raise InputError(p, "PLY header ends without a newline after 'end_header'")
    f.seek(stop + 1)
    try:
        lines = head[:end].decode("ascii").splitlines()[1:]
    except UnicodeDecodeError:
        raise InputError(p, "PLY header holds non-ASCII bytes") from None
    fmt: str | None = None
    elements: list[_PlyElement] = []
    for n, line in enumerate(lines, 2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        bad = InputError(p, f"malformed PLY header line {n}: {line.strip()[:80]!r}")
        if words[0] == "format":
            if len(words) != 3 or words[1] not in _PLY_FORMATS:
                raise bad
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise bad
            elements.append(_PlyElement(words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise bad
            if len(words) == 5 and words[1] == "list" and words[2] in _PLY_TYPES \
                    and words[3] in _PLY_TYPES:
                elements[-1].props.append((words[4], "list"))
            elif len(words) == 3 and words[1] in _PLY_TYPES:
                elements[-1].props.append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise bad
        else:
            raise bad
    if fmt is None:
        raise InputError(p, "PLY header has no 'format' line")
    return fmt, elements


def _read_ply(p: Path) -> PointCloud:
    """Read the ``vertex`` element of an ASCII or binary PLY, checking sizes first."""
    with open(p, "rb") as f:
        fmt, elements = _ply_header(p, f)
        vi = next((i for i, e in enumerate(elements) if e.name == "vertex"), None)
        if vi is None:
            raise InputError(p, "PLY has no 'vertex' element")
        vertex = elements[vi]
        names = [n for n, _ in vertex.props]
        if not {"x", "y", "z"} <= set(names):
            raise InputError(p, f"PLY vertices lack x, y or z (properties: {', '.join(names)})")
        if any(t == "list" for _, t in vertex.props):
            raise InputError(p, "PLY vertex element has a list property")
        if len(set(names)) != len(names):
            raise InputError(p, "PLY vertex element names a property twice")
        for e in elements[:vi]:
            if fmt != "ascii" and any(t == "list" for _, t in e.props):
                raise InputError(p, f"PLY element {e.name!r} before 'vertex' has a list "
                                    "property; put the vertices first")
        need = 8 * len(names) * vertex.count
        if need > limits.machine_memory_bytes() // 2:
            raise InputError(p, f"PLY header claims {vertex.count} vertices "
                                f"({limits.human_bytes(need)} decoded), more than this "
                                "machine holds")
        data = f.read()
    if fmt == "ascii":
        table = _ply_ascii(p, data, elements[:vi], vertex)
    else:
        order = _PLY_FORMATS[fmt]
        offset = 0
        for e in elements[:vi]:
            offset += e.count * sum(np.dtype(t).itemsize for _, t in e.props)
        dtype = np.dtype([(n, order + t) for n, t in vertex.props])
        want = offset + vertex.count * dtype.itemsize
        if want > len(data):
            raise InputError(p, f"PLY header claims {vertex.count} vertices "
                                f"({want} bytes of data) but only {len(data)} bytes follow "
                                "its header (truncated?)")
        rec = np.frombuffer(data, dtype, vertex.count, offset)
        table = {n: rec[n] for n in names}
    xyz = np.stack([table[c].astype(np.float64) for c in "xyz"], -1).reshape(-1, 3)
    rgb = normals = None
    if all(c in table for c in ("red", "green", "blue")):
        c3 = np.stack([table[c] for c in ("red", "green", "blue")], -1).reshape(-1, 3)
        rgb = c3.astype(np.uint8) if c3.dtype == np.uint8 else np.clip(
            np.nan_to_num(c3.astype(np.float64)), 0, 255).astype(np.uint8)
    if all(c in table for c in ("nx", "ny", "nz")):
        normals = np.stack([table[c] for c in ("nx", "ny", "nz")], -1).reshape(-1, 3)
        normals = normals.astype(np.float32)
    return PointCloud(xyz, rgb, normals)


def _ply_ascii(p: Path, data: bytes, before: list[_PlyElement], vertex: _PlyElement
               ) -> dict[str, np.ndarray]:
    """The vertex columns of an ASCII PLY body (one element per line)."""
    skip = sum(e.count for e in before)
    lines = data.split(b"\n", skip + vertex.count)
    if len(lines) < skip + vertex.count:
        raise InputError(p, f"PLY header claims {skip + vertex.count} lines of data, the "
                            f"file holds {len(lines)} (truncated?)")
    rows = lines[skip:skip + vertex.count]
    tokens = b" ".join(rows).split()
    n_props = len(vertex.props)
    if len(tokens) != n_props * vertex.count:
        bad = next((i for i, r in enumerate(rows) if len(r.split()) != n_props), 0)
        raise InputError(p, f"PLY data line {skip + bad + 1} after the header does not hold "
                            f"{n_props} values")
    try:
        values = np.array(tokens).astype(np.float64).reshape(vertex.count, n_props)
    except ValueError as e:
        raise InputError(p, f"PLY data holds a value that is not a number ({e})") from None
    out: dict[str, np.ndarray] = {}
    for j, (name, t) in enumerate(vertex.props):
        col = values[:, j]
        out[name] = col.astype(t) if t == "u1" and np.all((col >= 0) & (col <= 255)) else col
    return out


_LAS_MIN_RECORD = {0: 20, 1: 28, 2: 26, 3: 34, 4: 57, 5: 63, 6: 30, 7: 36, 8: 38, 9: 59,
                   10: 67}
"""Smallest point record length (bytes) of each LAS point data format."""


def _check_las_header(p: Path) -> None:
    """Check a LAS/LAZ public header and its VLRs against the file size before laspy reads it.

    Raises:
        InputError: Bad signature or version, sizes or counts that do not fit the file.
    """
    size = p.stat().st_size
    with open(p, "rb") as f:
        head = f.read(375)
        if len(head) < 227 or head[:4] != b"LASF":
            raise InputError(p, "not a LAS/LAZ file (no 'LASF' signature or a header shorter "
                                "than 227 bytes)")
        major, minor = head[24], head[25]
        header_size, point_offset, n_vlrs = struct.unpack_from("<HII", head, 94)
        fmt_byte, record_len, legacy_count = struct.unpack_from("<BHI", head, 104)
        scales = struct.unpack_from("<3d", head, 131)
        offsets = struct.unpack_from("<3d", head, 155)
        if major != 1 or minor > 4:
            raise InputError(p, f"unsupported LAS version {major}.{minor} (1.0 to 1.4)")
        if not 227 <= header_size <= min(size, point_offset):
            raise InputError(p, f"LAS header size {header_size} does not fit the file")
        if point_offset > size:
            raise InputError(p, f"LAS point data offset {point_offset} lies beyond the file's "
                                f"{size} bytes (truncated?)")
        fmt, compressed = fmt_byte & 0x3F, bool(fmt_byte & 0xC0)
        if fmt not in _LAS_MIN_RECORD or record_len < _LAS_MIN_RECORD[fmt]:
            raise InputError(p, f"LAS point format {fmt} with records of {record_len} bytes "
                                "is not valid")
        count = legacy_count
        if minor >= 4 and header_size >= 375 and len(head) >= 255:
            count = max(count, struct.unpack_from("<Q", head, 247)[0])
        if not all(math.isfinite(v) and v != 0 for v in scales) or not all(
                math.isfinite(v) for v in offsets):
            raise InputError(p, f"LAS scale factors {scales} or offsets {offsets} are zero "
                                "or not finite")
        pos = header_size
        for i in range(n_vlrs):
            f.seek(pos)
            vlr = f.read(54)
            if len(vlr) < 54 or pos + 54 > point_offset:
                raise InputError(p, f"LAS header claims {n_vlrs} VLRs; VLR {i} does not fit "
                                    f"before the point data at byte {point_offset}")
            pos += 54 + struct.unpack_from("<H", vlr, 20)[0]
            if pos > point_offset:
                raise InputError(p, f"LAS VLR {i} runs past the point data at byte "
                                    f"{point_offset}")
    need = count * record_len
    if not compressed and need > size - point_offset:
        raise InputError(p, f"LAS header claims {count} points ({need} bytes) but only "
                            f"{size - point_offset} bytes of point data follow (truncated?)")
    if 3 * need > limits.machine_memory_bytes():
        raise InputError(p, f"LAS header claims {count} points ({limits.human_bytes(need)}), "
                            "more than this machine holds")


def _read_las(p: Path) -> PointCloud:
    import laspy

    _check_las_header(p)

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
