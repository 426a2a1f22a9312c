"""o2g export: the city as USD (usdc/usda/usdz), glTF/GLB, OBJ and GIS rasters and points.

Reads ``geometry/atlas.npz`` (or ``geometry/mesh.ply``), ``texture/texture.png``, the
cameras of ``sparse/`` and ``gt/test/cameras.json`` and ``geo.json``; writes ``export/``
(``city.usdc``, ``city.usdz``, ``city.glb``, ``texture.png``, ``dsm.tif``, ``ortho.tif``,
``points.las``, ``city.obj`` with ``city.obj.json``, ``validation.json``). Every USD
output is checked with pxr's validators; an error fails the stage. ``--blender`` also
imports the results into Blender (``bpy``) and renders a small preview.
"""

from __future__ import annotations

import argparse

from o2g_warp import logs, stage_common
from o2g_warp.exporting import ExportResult, export_workspace
from o2g_warp.manifest import StageRecord
from o2g_warp.workspace import Workspace

_log = logs.get("export")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``o2g export``."""
    stage_common.add_common(parser)
    parser.add_argument("--blender", action="store_true",
                        help="also check the outputs in Blender (bpy) and render a preview "
                             "(same as --set blender_check=true)")


def main(args: argparse.Namespace) -> int:
    """Run the export stage on one workspace."""
    ws = Workspace(args.workspace)
    if args.blender:
        args.overrides = [*args.overrides, "blender_check=true"]
    cfg = stage_common.resolve_config(args, "export")
    inputs = [ws.geometry_atlas, ws.geometry_mesh, ws.texture_image, ws.texture_base_image,
              ws.sparse_dir, ws.gt_test_cameras, ws.geo_json, ws.mvs_points]
    textured = (cfg.texture != "none" and ws.geometry_atlas.is_file()
                and (ws.texture_image.is_file() or ws.texture_base_image.is_file()))
    # Outputs the inputs allow: no LAS without an MVS cloud, no orthophoto or OBJ untextured.
    expected = [ws.export_output(f) for f in cfg.formats
                if not (f == "las" and not ws.mvs_points.is_file())
                and not (f in ("ortho", "obj") and not textured)]

    def work(rec: StageRecord) -> ExportResult:
        result = export_workspace(ws, cfg, timer=rec.step)
        rec.extra.update(counts=result.counts, outputs={k: str(v.relative_to(ws.root))
                                                        for k, v in result.outputs.items()},
                         validation=result.validation, notes=result.notes)
        if result.blender is not None:
            rec.extra["blender"] = {k: v for k, v in result.blender.items() if k != "problems"}
        return result

    result = stage_common.run_stage(ws, "export", cfg, inputs, expected, args.force, work)
    if result is None:
        return 0
    c = result.counts
    n_warn = sum(len(v.get("warnings", [])) for v in result.validation.values())
    _log.info(f"o2g export: {c.get('n_tiles', 0)} tiles, {c.get('n_points', 0)} points, "
              f"{c.get('n_faces', 0)} faces, {c.get('n_cameras', 0)} cameras -> "
              f"{', '.join(p.name for p in result.outputs.values())} in {ws.export_dir} "
              f"(validation: 0 errors, {n_warn} warnings"
              f"{'; Blender check passed' if result.blender is not None else ''})",
              extra=logs.SUMMARY)
    return 0
