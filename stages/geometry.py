"""o2g geometry: Z-Monotonic SDF per tile with FlexiCubes -> one watertight mesh, UV atlas, DSM.

Reads mvs/points.ply and geo.json of a workspace; optimises every tile (tile work units in
geometry/tiles/<id>/, two at a time), merges them into geometry/mesh.ply (world ENU metres,
watertight), charts geometry/atlas.npz with xatlas, writes the DSM (geometry/dsm.tif with a
CRS, geometry/dsm.npz without) and pictures (geometry/pictures/).
"""

from __future__ import annotations

import argparse
from typing import Any

from o2g_warp import config as cfgmod
from o2g_warp import logs, stage_common
from o2g_warp.manifest import StageRecord
from o2g_warp.workspace import Workspace

_log = logs.get("geometry")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Common options and ``--baselines``."""
    stage_common.add_common(parser)
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="run the tiles on the Dask cluster at ADDRESS (tcp://host:8786) "
                             "instead of a local cluster (same as --set scheduler=ADDRESS)")
    parser.add_argument("--baselines", action="store_true",
                        help="also build the ablation meshes (naive MC-128/256, Z-SDF with "
                             "marching cubes) and their F1/Chamfer table, scored with the "
                             "[eval] settings (needs gt/)")


def main(args: argparse.Namespace) -> int:
    """Run the stage; returns the exit status."""
    from o2g_warp.geometry.pipeline import run_baselines, run_geometry

    ws = Workspace(args.workspace)
    if args.scheduler:
        args.overrides = [*args.overrides, "engine=dask", f"scheduler={args.scheduler}"]
    cfg = stage_common.resolve_config(args, "geometry")
    # the ablation table is scored with the eval stage's settings (its [eval] table, eval.*)
    also = ({"eval": cfgmod.resolve_all(["geometry", "eval"], args.preset, args.config,
                                        args.overrides)["eval"]} if args.baselines else {})
    if cfg.engine == "dask" and cfg.scheduler:
        from o2g_warp.engine.dask_engine import check_scheduler

        check_scheduler(cfg.scheduler)
    inputs = [ws.mvs_points, ws.geo_json]
    outputs = [ws.geometry_mesh]
    if cfg.atlas:
        outputs.append(ws.geometry_atlas)
    if args.baselines:
        outputs.append(ws.geometry_baselines_table)

    def work(rec: StageRecord) -> dict[str, Any]:
        result = run_geometry(ws, cfg, progress=True, timer=rec.step)
        rec.extra.update(result)
        if args.baselines:
            with rec.step("baselines"):
                rec.extra["baselines"] = run_baselines(ws, cfg, also["eval"], progress=True)
            _log.info(ws.geometry_baselines_table.read_text(encoding="utf-8"))
        return result

    result = stage_common.run_stage(ws, "geometry", cfg, inputs, outputs, args.force, work,
                                    also)
    if result is None:
        return 0
    secs = sum(t.get("seconds", 0.0) for t in result["tiles"])
    skipped = sum(bool(t.get("skipped")) for t in result["tiles"])
    err = result.get("median_abs_height_error_m")
    err_text = "n/a" if err is None else f"{err:.2f} m"
    _log.info(f"o2g geometry: {len(result['tiles'])} tiles ({skipped} reused, {secs:.0f} s "
              f"optimising) -> {ws.geometry_mesh} ({result['faces']} faces, "
              f"watertight={result['watertight']}), DSM {result['dsm']}, median height error "
              f"{err_text}", extra=logs.SUMMARY)
    return 0
