"""DCC check: import our USD and GLB into Blender (``bpy`` as a Python module), headless.

Blender is the strictest consumer we can run here: its USD importer resolves the material
network and texture asset path, its glTF importer decodes the embedded image. The check
reports what Blender sees (meshes, vertex and face counts, materials, images and whether
their pixels loaded, cameras) so callers can compare against what was written, and renders
a small Cycles CPU picture of the imported asset.

``bpy`` is an optional dependency (``pip install -e .[dcc]``, about 1 GB); every function
imports it lazily and :func:`bpy_available` tells whether it is there.
"""

from __future__ import annotations

import contextlib
import functools
import importlib.util
import io
import math
import os
import sys
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp.atomic import atomic_path
from o2g_warp.errors import InputError, StageNotBuiltError


def bpy_available() -> bool:
    """Whether Blender's Python module is installed (cheap: does not import it)."""
    return importlib.util.find_spec("bpy") is not None


@functools.cache
def bpy_import_error() -> str | None:
    """``None`` when ``import bpy`` works, else why not (for test skip reasons)."""
    if not bpy_available():
        return "Blender's bpy module is not installed (pip install -e .[dcc])"
    try:
        _bpy()
    except Exception as e:  # a broken bpy raises anything from ImportError to OSError
        return f"bpy is installed but does not import: {type(e).__name__}: {e}"
    return None


@contextlib.contextmanager
def _quiet(fds: tuple[int, ...] = (1,)) -> Iterator[None]:
    """Silence file descriptors (default stdout) at the OS level: Blender's C code prints
    there directly.
    """
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(fd) for fd in fds]
    try:
        with open(os.devnull, "w") as null:
            for fd in fds:
                os.dup2(null.fileno(), fd)
            with contextlib.redirect_stdout(io.StringIO()):
                yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        for fd, s in zip(fds, saved, strict=True):
            os.dup2(s, fd)
            os.close(s)


def _bpy() -> Any:
    if not bpy_available():
        raise StageNotBuiltError("Blender check needs the bpy module: pip install -e .[dcc]")
    # The bpy 5.0 wheel asks for numpy<2; with numpy 2 one optional extension prints an ABI
    # notice on import (USD and glTF import and Cycles work). Failures still raise.
    with _quiet((1, 2)):
        import bpy
    return bpy


@dataclass
class ImportSummary:
    """What Blender holds after importing one file.

    Attributes:
        path: The imported file.
        mesh_objects: Names of the imported mesh objects.
        n_vertices: Total vertices over all mesh objects.
        n_faces: Total polygons over all mesh objects.
        materials: Names of materials used by the meshes.
        images: One dict per image used by a material: ``name``, ``filepath``,
            ``size`` (w, h) and ``loaded`` (pixels readable).
        n_cameras: Number of camera objects.
        texture_resolved: Some material samples an image whose pixels loaded.
        open_edges: Edges with one face, summed over the mesh objects as imported.
        open_edges_joined: Edges with one face once all mesh objects are joined in world
            space and their vertices at the same position (within 1e-4 m) are merged.
    """

    path: str
    mesh_objects: list[str] = field(default_factory=list)
    n_vertices: int = 0
    n_faces: int = 0
    materials: list[str] = field(default_factory=list)
    images: list[dict[str, Any]] = field(default_factory=list)
    n_cameras: int = 0
    texture_resolved: bool = False
    open_edges: int = 0
    open_edges_joined: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return asdict(self)


def reset() -> None:
    """Start from an empty Blender scene (no default cube, camera or light)."""
    bpy = _bpy()
    with _quiet():
        bpy.ops.wm.read_factory_settings(use_empty=True)


def _open_edges(corners: list[np.ndarray]) -> int:
    """Edges used by exactly one polygon; ``corners`` holds each polygon's vertex ids."""
    edges = [np.stack([c, np.roll(c, -1)], 1) for c in corners]
    if not edges:
        return 0
    e = np.sort(np.concatenate(edges), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return int(np.sum(counts == 1))


def _summarise(path: Path) -> ImportSummary:
    bpy = _bpy()
    s = ImportSummary(str(path))
    mats: dict[str, Any] = {}
    world: list[np.ndarray] = []
    joined: list[np.ndarray] = []
    for obj in bpy.context.scene.objects:
        if obj.type == "MESH":
            s.mesh_objects.append(obj.name)
            s.n_vertices += len(obj.data.vertices)
            s.n_faces += len(obj.data.polygons)
            co = np.array([obj.matrix_world @ v.co for v in obj.data.vertices], np.float64)
            polys = [np.asarray(p.vertices, np.int64) for p in obj.data.polygons]
            s.open_edges += _open_edges(polys)
            base = sum(len(w) for w in world)
            world.append(co.reshape(-1, 3))
            joined += [p + base for p in polys]
            for slot in obj.material_slots:
                if slot.material is not None:
                    mats[slot.material.name] = slot.material
        elif obj.type == "CAMERA":
            s.n_cameras += 1
    if world:
        _, same = np.unique(np.round(np.concatenate(world) / 1e-4), axis=0, return_inverse=True)
        s.open_edges_joined = _open_edges([same.reshape(-1)[p] for p in joined])
    s.materials = sorted(mats)
    seen: set[str] = set()
    for mat in mats.values():
        if mat.node_tree is None:
            continue
        for node in mat.node_tree.nodes:
            img = getattr(node, "image", None)
            if node.type != "TEX_IMAGE" or img is None or img.name in seen:
                continue
            seen.add(img.name)
            w, h = int(img.size[0]), int(img.size[1])
            loaded = w > 0 and h > 0 and img.has_data
            s.images.append({"name": img.name, "filepath": bpy.path.abspath(img.filepath),
                             "packed": img.packed_file is not None, "size": [w, h],
                             "loaded": bool(loaded)})
            s.texture_resolved |= bool(loaded)
    return s


def import_usd(path: str | os.PathLike[str], fresh: bool = True) -> ImportSummary:
    """Import a ``.usd``/``.usdc``/``.usda``/``.usdz`` file into Blender.

    Args:
        path: The stage.
        fresh: Reset Blender to an empty scene first.

    Returns:
        What Blender imported.

    Raises:
        InputError: Missing file or an import Blender refuses.
    """
    return _import(path, "USD", fresh)


def import_glb(path: str | os.PathLike[str], fresh: bool = True) -> ImportSummary:
    """Import a ``.glb``/``.gltf`` file into Blender (see :func:`import_usd`)."""
    return _import(path, "glTF", fresh)


def _import(path: str | os.PathLike[str], kind: str, fresh: bool) -> ImportSummary:
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "file to import into Blender not found")
    bpy = _bpy()
    if fresh:
        reset()
    op = bpy.ops.wm.usd_import if kind == "USD" else bpy.ops.import_scene.gltf
    with _quiet():
        res = op(filepath=str(p))
    if "FINISHED" not in res:
        raise InputError(p, f"Blender's {kind} import returned {set(res)}")
    return _summarise(p)


def render_preview(out_png: str | os.PathLike[str], size: tuple[int, int] = (160, 120),
                   samples: int = 8, threads: int = 2) -> Path:
    """Render the meshes in the current Blender scene with Cycles on the CPU.

    A camera 45 degrees above the horizon, looking north-east at the centre of the meshes'
    bounding box, frames the whole asset; a sun lamp and a grey sky light it.

    Args:
        out_png: Output PNG (written atomically).
        size: (width, height) in pixels.
        samples: Cycles samples per pixel.
        threads: CPU threads for Cycles.

    Returns:
        ``out_png``.

    Raises:
        InputError: No mesh in the scene.
    """
    bpy = _bpy()
    from mathutils import Vector

    scene = bpy.context.scene
    corners = [obj.matrix_world @ Vector(c) for obj in scene.objects if obj.type == "MESH"
               for c in obj.bound_box]
    if not corners:
        raise InputError(out_png, "no mesh in the Blender scene to render")
    lo = Vector([min(c[i] for c in corners) for i in range(3)])
    hi = Vector([max(c[i] for c in corners) for i in range(3)])
    centre = (lo + hi) / 2
    radius = max((hi - lo).length / 2, 1e-3)
    fov = math.radians(40.0)
    dist = radius / math.sin(fov / 2) * 1.05
    direction = Vector((-1.0, -1.0, math.sqrt(2.0))).normalized()

    cam_data = bpy.data.cameras.new("o2g_preview")
    cam_data.angle = fov
    cam_data.clip_start = max(dist - 2 * radius, dist * 1e-3)
    cam_data.clip_end = dist + 2 * radius
    cam = bpy.data.objects.new("o2g_preview", cam_data)
    scene.collection.objects.link(cam)
    cam.location = centre + direction * dist
    cam.rotation_euler = (-direction).to_track_quat("-Z", "Y").to_euler()
    scene.camera = cam

    sun_data = bpy.data.lights.new("o2g_sun", type="SUN")
    sun_data.energy = 3.0
    sun = bpy.data.objects.new("o2g_sun", sun_data)
    sun.rotation_euler = (math.radians(40.0), 0.0, math.radians(30.0))
    scene.collection.objects.link(sun)
    if scene.world is None:
        scene.world = bpy.data.worlds.new("o2g_world")
    if bpy.app.version < (5, 0, 0):
        scene.world.use_nodes = True
    bg = scene.world.node_tree.nodes.get("Background")
    if bg is not None:
        bg.inputs["Color"].default_value = (0.55, 0.6, 0.7, 1.0)
        bg.inputs["Strength"].default_value = 0.6

    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = int(samples)
    scene.cycles.use_denoising = False
    scene.render.resolution_x, scene.render.resolution_y = int(size[0]), int(size[1])
    scene.render.resolution_percentage = 100
    scene.render.threads_mode = "FIXED"
    scene.render.threads = int(threads)
    scene.render.image_settings.file_format = "PNG"
    out = Path(out_png)
    with atomic_path(out) as tmp:
        scene.render.filepath = str(tmp)
        with _quiet():
            bpy.ops.render.render(write_still=True)
    return out
