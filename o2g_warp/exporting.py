"""Export of a workspace: gather the mesh, texture, cameras and geo frame, write, check.

Inputs (first found wins): ``geometry/atlas.npz`` (mesh with UV atlas and tile ids) or
``geometry/mesh.ply`` (untextured); ``texture/texture.png`` (or the base texture);
cameras of ``sparse/`` and ``gt/test/cameras.json``; ``geo.json``. Outputs go to
``export/``, built in a temporary folder that replaces ``export/`` only when every file is
written and has passed validation, so a failed or interrupted export leaves the previous
one intact and never a partial one.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp import logs
from o2g_warp.atomic import atomic_dir, write_json
from o2g_warp.errors import InputError
from o2g_warp.export.asset import CityAsset, check_writable, corner_normals
from o2g_warp.export_config import ExportConfig
from o2g_warp.manifest import StepTimer, no_timer
from o2g_warp.workspace import Workspace

_ATLAS_KEYS = ("vertices", "faces")


@dataclass
class ExportInputs:
    """What :func:`gather` found in a workspace.

    Attributes:
        asset: The city to write.
        weld: (V,) atlas ``vmapping`` (vertex ids in ``mesh.ply``) or ``None``.
        files: Input files and folders the export depends on (for the manifest).
        notes: Human-readable remarks (e.g. "untextured: no texture found").
    """

    asset: CityAsset
    weld: np.ndarray | None
    files: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


@dataclass
class ExportResult:
    """What :func:`export_workspace` wrote.

    Attributes:
        outputs: Format -> path (``usdc``, ``usda``, ``usdz``, ``glb``).
        counts: Tiles, points, faces, cameras.
        validation: USD file name -> validator summary (``to_dict`` of the report).
        blender: Blender import summaries, when the check ran.
        notes: Remarks from gathering the inputs.
    """

    outputs: dict[str, Path]
    counts: dict[str, int]
    validation: dict[str, Any]
    blender: dict[str, Any] | None
    notes: list[str]


def load_atlas(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None,
                                    np.ndarray | None, np.ndarray | None]:
    """Read ``geometry/atlas.npz``.

    Args:
        path: The file.

    Returns:
        vertices (V, 3) float64, faces (F, 3) int32, uvs (V, 2) float32 or None,
        vmapping (V,) int64 or None, face_tile (F,) int32 or None.

    Raises:
        InputError: Unreadable file or missing arrays.
    """
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as e:
        raise InputError(path, f"cannot read atlas ({type(e).__name__}: {e})") from e
    missing = [k for k in _ATLAS_KEYS if k not in data]
    if missing:
        raise InputError(path, f"atlas lacks arrays {missing}; has {sorted(data)}")
    uvs = data.get("uvs")
    vm = data.get("vmapping")
    ft = data.get("face_tile")
    return (np.asarray(data["vertices"], np.float64), np.asarray(data["faces"]),
            None if uvs is None else np.asarray(uvs, np.float32),
            None if vm is None else np.asarray(vm, np.int64),
            None if ft is None else np.asarray(ft))


def load_mesh_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh (PLY) as (V, 3) float64 vertices and (F, 3) int32 faces.

    Raises:
        InputError: Unreadable file, not a triangle mesh, or empty.
    """
    import trimesh

    try:
        m = trimesh.load(path, process=False, force="mesh")
    except Exception as e:  # trimesh raises many exception types for malformed files
        raise InputError(path, f"cannot read mesh ({type(e).__name__}: {e})") from e
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise InputError(path, "not a triangle mesh or no faces")
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int32)


def _pick_texture(ws: Workspace, cfg: ExportConfig) -> Path | None:
    if cfg.texture == "none":
        return None
    if cfg.texture == "refined":
        if not ws.texture_image.is_file():
            raise InputError(ws.texture_image, "texture file not found (export.texture = "
                                               "'refined'); run o2g texture or set 'auto'")
        return ws.texture_image
    if cfg.texture == "base":
        if not ws.texture_base_image.is_file():
            raise InputError(ws.texture_base_image, "base texture file not found "
                                                    "(export.texture = 'base')")
        return ws.texture_base_image
    for p in (ws.texture_image, ws.texture_base_image):
        if p.is_file():
            return p
    return None


def gather(ws: Workspace, cfg: ExportConfig) -> ExportInputs:
    """Collect the export inputs of a workspace.

    Args:
        ws: The workspace.
        cfg: Export settings.

    Returns:
        The asset and the files it came from.

    Raises:
        InputError: No mesh, unreadable inputs, a required texture missing, or bad data
            (NaN vertices, out-of-range indices...).
    """
    from o2g_warp.cameras import load_cameras
    from o2g_warp.geo import GeoFrame

    notes: list[str] = []
    files: list[Path] = []
    weld = uvs = face_tile = None
    if ws.geometry_atlas.is_file():
        vertices, faces, uvs, weld, face_tile = load_atlas(ws.geometry_atlas)
        source = ws.geometry_atlas
    elif ws.geometry_mesh.is_file():
        vertices, faces = load_mesh_ply(ws.geometry_mesh)
        source = ws.geometry_mesh
        notes.append("no UV atlas: exporting the mesh untextured")
    else:
        raise InputError(ws.geometry_atlas, "no mesh to export (neither geometry/atlas.npz "
                                            "nor geometry/mesh.ply); run o2g geometry")
    files.append(source)
    texture = _pick_texture(ws, cfg) if uvs is not None else None
    if texture is None and uvs is not None:
        notes.append("no texture found: exporting untextured")
    if texture is not None:
        files.append(texture)
    if weld is not None and len(weld) != len(vertices):
        raise InputError(source, f"vmapping has {len(weld)} entries for {len(vertices)} "
                                 "vertices")

    cameras = []
    if cfg.cameras and ws.sparse_dir.is_dir():
        from o2g_warp.colmap_io import read_model

        cameras = read_model(ws.sparse_dir)[0]
        files.append(ws.sparse_dir)
    test_cameras = []
    if cfg.test_cameras and ws.gt_test_cameras.is_file():
        test_cameras = load_cameras(ws.gt_test_cameras)
        files.append(ws.gt_test_cameras)
    geo = None
    if ws.geo_json.is_file():
        geo = GeoFrame.load(ws.geo_json)
        files.append(ws.geo_json)
    else:
        notes.append("no geo.json: geo metadata holds axes and units only")
    variants: dict[str, Path] = {}
    if texture is not None and cfg.texture in ("auto", "refined") and \
            texture == ws.texture_image and ws.texture_base_image.is_file():
        variants = {"refined": ws.texture_image, "base": ws.texture_base_image}
        files.append(ws.texture_base_image)
    asset = CityAsset(vertices, faces, uvs, face_tile, texture, cameras, test_cameras, geo,
                      source=source, texture_variants=variants)
    asset.validate()
    return ExportInputs(asset, weld, files, notes)


def check_glb(path: Path, expect_vertices: int, expect_faces: int, textured: bool) -> None:
    """Structural check of a written GLB: header, accessor counts, embedded image.

    Raises:
        InputError: When the file does not hold what was written.
    """
    from o2g_warp.export.gltf import glb_accessor, read_glb_json

    tree, bin_chunk = read_glb_json(path)
    nv = nf = 0
    for mesh in tree.get("meshes", []):
        for prim in mesh["primitives"]:
            pos = glb_accessor(tree, bin_chunk, prim["attributes"]["POSITION"])
            if not np.isfinite(pos).all():
                raise InputError(path, "GLB positions hold NaN or Inf")
            nv += len(pos)
            nf += tree["accessors"][prim["indices"]]["count"] // 3
    if (nv, nf) != (expect_vertices, expect_faces):
        raise InputError(path, f"GLB holds {nv} vertices / {nf} faces, wrote "
                               f"{expect_vertices} / {expect_faces}")
    if textured and not tree.get("images"):
        raise InputError(path, "GLB has no embedded texture image")


def export_workspace(ws: Workspace, cfg: ExportConfig,
                     timer: StepTimer = no_timer) -> ExportResult:
    """Write the workspace's city as USD (usdc/usda/usdz) and GLB, validate, optionally
    check in Blender.

    Args:
        ws: The workspace.
        cfg: Export settings.
        timer: Times the named steps (:data:`o2g_warp.manifest.StepTimer`).

    Returns:
        Paths, counts, validation and Blender summaries.

    Raises:
        InputError: Bad inputs, an unwritable export folder, validation errors, or a
            Blender check that disagrees with what was written.
    """
    with timer("gather"):
        inputs = gather(ws, cfg)
    check_writable(ws.export_dir.parent)
    if ws.export_dir.exists() and not ws.export_dir.is_dir():
        raise InputError(ws.export_dir, "exists and is not a folder; move it away")
    try:
        with atomic_dir(ws.export_dir) as tmp:
            outputs, counts, validation, blender = _write_outputs(ws, cfg, inputs, tmp, timer)
    except PermissionError as e:
        raise InputError(ws.export_dir, f"cannot write the export folder ({e})") from e
    for n in inputs.notes:
        logs.get("export").warning(f"o2g export: note: {n}")
    return ExportResult(outputs, counts, validation, blender, inputs.notes)


def _write_outputs(ws: Workspace, cfg: ExportConfig, inputs: ExportInputs, tmp: Path,
                   timer: StepTimer) -> tuple[
                       dict[str, Path], dict[str, int], dict[str, Any], dict[str, Any] | None]:
    """Write every output into ``tmp`` (the future ``export/``); see :func:`export_workspace`."""
    from o2g_warp.export.gltf import write_glb
    from o2g_warp.export.usd import write_usd, write_usdz
    from o2g_warp.export.usd_validate import validate_usd

    asset = inputs.asset
    outputs: dict[str, Path] = {}
    counts: dict[str, int] = {}
    validation: dict[str, Any] = {}
    blender: dict[str, Any] | None = None

    def local(p: Path) -> Path:
        return tmp / p.relative_to(ws.export_dir)

    with timer("normals"):
        normals = corner_normals(asset.vertices, asset.faces, cfg.crease_deg, inputs.weld)
    layers = [f for f in cfg.formats if f in ("usdc", "usda")]
    if "usdz" in cfg.formats and not layers:
        layers = ["usdc"]
    for ext in layers:
        tiles = local(ws.export_tiles_dir)
        if ext != layers[0]:
            tiles = tiles.with_name(f"{tiles.name}_{ext}")
        with timer(f"write_{ext}"):
            r = write_usd(local(ws.export_usd(ext)), asset, payloads=cfg.payloads,
                          tiles_dir=tiles, texture_name=ws.export_texture.name,
                          normals=normals)
        outputs[ext] = ws.export_usd(ext)
        counts.update(n_tiles=r.n_tiles, n_points=r.n_points, n_faces=r.n_faces,
                      n_cameras=r.n_cameras)
    if "usdz" in cfg.formats:
        with timer("write_usdz"):
            write_usdz(local(ws.export_usd(layers[0])), local(ws.export_usd("usdz")))
        outputs["usdz"] = ws.export_usd("usdz")
    if cfg.validate:
        with timer("validate"):
            for ext in [*layers, *(["usdz"] if "usdz" in cfg.formats else [])]:
                rep = validate_usd(local(ws.export_usd(ext)))
                validation[ws.export_usd(ext).name] = rep.to_dict()
                bad = rep.errors + (rep.warnings if cfg.fail_on_warnings else [])
                if bad:
                    shown = "; ".join(str(f) for f in bad[:5])
                    raise InputError(ws.export_usd(ext), f"USD validation failed with "
                                                         f"{len(bad)} finding(s): {shown}")
    if "glb" in cfg.formats:
        with timer("write_glb"):
            g = write_glb(local(ws.export_glb), asset, normals=normals)
            check_glb(local(ws.export_glb), g["n_vertices"], g["n_faces"],
                      asset.texture is not None)
        outputs["glb"] = ws.export_glb
        counts["glb_vertices"] = g["n_vertices"]
        validation[ws.export_glb.name] = {"errors": [], "checked": "structure"}
    if any(f in cfg.formats for f in ("dsm", "ortho", "las", "obj")):
        with timer("gis"):
            _write_gis(ws, cfg, inputs, local, outputs, counts)
    if "3dtiles" in cfg.formats:
        from o2g_warp.export.tiles3d import write_tileset

        with timer("write_3dtiles"):
            t = write_tileset(local(ws.export_output("3dtiles")).parent, asset, normals=normals,
                              crease_deg=cfg.crease_deg, coarse_ratio=cfg.tiles_coarse_ratio)
        outputs["3dtiles"] = ws.export_output("3dtiles")
        counts.update(tiles3d_contents=t.n_tiles + 1, tiles3d_coarse_faces=t.n_coarse_faces)
        if not t.ecef:
            inputs.notes.append("synthetic scene: 3D Tiles root transform is the identity "
                                "(no ECEF placement)")
    if cfg.blender_check:
        with timer("blender_check"):
            blender = _blender_check(ws, cfg, local, outputs, counts, asset.texture is not None)
    if validation:
        write_json(local(ws.export_validation), validation)
    _shareable(tmp)
    return outputs, counts, validation, blender


def _write_gis(ws: Workspace, cfg: ExportConfig, inputs: ExportInputs,
               local: Callable[[Path], Path], outputs: dict[str, Path],
               counts: dict[str, int]) -> None:
    """DSM and orthophoto COGs, LAS points and OBJ with its placement sidecar."""
    import shutil

    from o2g_warp.export import gis
    from o2g_warp.export.obj import write_obj

    asset = inputs.asset
    crs_wkt = gis.scene_crs_wkt(asset.geo, vertical=False)
    tex = None
    if asset.texture is not None:
        from PIL import Image

        with Image.open(asset.texture) as im:
            tex = np.asarray(im.convert("RGB"))
    if "dsm" in cfg.formats or ("ortho" in cfg.formats and tex is not None):
        td = gis.top_down(gis.to_scene_crs(asset.vertices, asset.geo), asset.faces,
                          cfg.raster_gsd_m, asset.uvs, tex)
        if "dsm" in cfg.formats:
            gis.write_dsm_cog(local(ws.export_output("dsm")), td, crs_wkt,
                              gis.vertical_reference(asset.geo))
            outputs["dsm"] = ws.export_output("dsm")
        if "ortho" in cfg.formats and td.rgb is not None:
            gis.write_ortho_cog(local(ws.export_output("ortho")), td, crs_wkt)
            outputs["ortho"] = ws.export_output("ortho")
    if "ortho" in cfg.formats and tex is None:
        inputs.notes.append("untextured: no orthophoto")
    if "las" in cfg.formats:
        if ws.mvs_points.is_file():
            from o2g_warp.pointcloud import read_points

            pc = read_points(ws.mvs_points)
            gis.write_las(local(ws.export_output("las")), gis.to_scene_crs(pc.xyz, asset.geo),
                          pc.rgb, gis.scene_crs_wkt(asset.geo))
            outputs["las"] = ws.export_output("las")
            counts["las_points"] = len(pc)
        else:
            inputs.notes.append("no mvs/points.ply: no LAS point cloud")
    if "obj" in cfg.formats:
        if asset.uvs is not None and asset.texture is not None:
            obj = ws.export_output("obj")
            tex_copy = local(ws.export_texture)
            if not tex_copy.is_file():
                shutil.copyfile(asset.texture, tex_copy)
            write_obj(local(obj), local(obj.with_suffix(".mtl")), asset.vertices, asset.faces,
                      asset.uvs, tex_copy.name)
            gis.write_placement(local(obj.with_name(obj.name + ".json")), asset.geo, obj.name)
            outputs["obj"] = obj
        else:
            inputs.notes.append("untextured: no OBJ (it carries the texture atlas)")


def _umask() -> int:
    """The process umask, read without changing it where the OS allows."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _shareable(folder: Path) -> None:
    """Give the folder and its files the usual umask permissions (temporary files and
    folders are created private), so that other users and DCC tools can open the export.
    """
    mask = _umask()
    folder.chmod(0o777 & ~mask)
    for p in folder.rglob("*"):
        p.chmod((0o777 if p.is_dir() else 0o666) & ~mask)


def _blender_check(ws: Workspace, cfg: ExportConfig, local: Callable[[Path], Path],
                   outputs: dict[str, Path], counts: dict[str, int],
                   textured: bool) -> dict[str, Any]:
    from o2g_warp import blender_check as bc

    report: dict[str, Any] = {}
    problems: list[str] = []
    usd_ext = next((e for e in ("usdc", "usda", "usdz") if e in outputs), None)
    if usd_ext is not None:
        s = bc.import_usd(local(outputs[usd_ext]))
        report[usd_ext] = s.to_dict()
        if (s.n_vertices, s.n_faces) != (counts["n_points"], counts["n_faces"]):
            problems.append(f"Blender sees {s.n_vertices} vertices / {s.n_faces} faces in "
                            f"the USD, we wrote {counts['n_points']} / {counts['n_faces']}")
        if textured and not s.texture_resolved:
            problems.append("Blender did not resolve the USD texture")
        bc.render_preview(local(ws.export_blender_preview), cfg.preview_size,
                          cfg.preview_samples)
        report["preview"] = ws.export_blender_preview.name
    if "glb" in outputs:
        s = bc.import_glb(local(outputs["glb"]))
        report["glb"] = s.to_dict()
        if (s.n_vertices, s.n_faces) != (counts["glb_vertices"], counts["n_faces"]):
            problems.append(f"Blender sees {s.n_vertices} vertices / {s.n_faces} faces in "
                            f"the GLB, we wrote {counts['glb_vertices']} / {counts['n_faces']}")
        if textured and not s.texture_resolved:
            problems.append("Blender did not load the GLB's embedded texture")
    report["problems"] = problems
    # Paths as they will be once the temporary folder has become export/.
    tmp_root = str(local(ws.export_dir / "x").parent)
    report = json.loads(json.dumps(report).replace(tmp_root, str(ws.export_dir)))
    write_json(local(ws.export_blender_report), report)
    if problems:
        raise InputError(local(ws.export_blender_report), "; ".join(problems))
    return report
