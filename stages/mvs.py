"""o2g mvs: plane-sweep multi-view stereo over height planes -> fused point cloud.

Reads the COLMAP model, the training images and geo.json of a workspace; writes per-view
depth maps (mvs/depth/<stem>.npz), the fused cloud with colours and normals
(mvs/points.ply) and a DSM picture (mvs/dsm.png). --points FILE (PLY/LAS/LAZ) or
--depths DIR (<image stem>.npz with 'depth' in metres) replace our own matching.
--scheduler ADDRESS sweeps the views on a Dask cluster, one task per view. A re-run sweeps
only the views whose key (sweep settings, neighbours, images, cameras) differs from that of
their depth map in mvs/depth/; a change of fusion settings alone sweeps none.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from o2g_warp import logs, stage_common
from o2g_warp.manifest import StageRecord
from o2g_warp.workspace import Workspace

_log = logs.get("mvs")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Common options plus the external-input door."""
    stage_common.add_common(parser)
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="sweep the views on the Dask cluster at ADDRESS "
                             "(tcp://host:8786), one task per view (same as --set "
                             "engine=dask --set scheduler=ADDRESS)")
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--points", type=Path, default=None, metavar="FILE",
                     help="external point cloud (PLY/LAS/LAZ, scene ENU metres) to use")
    src.add_argument("--depths", type=Path, default=None, metavar="DIR",
                     help="external depth maps <image stem>.npz ('depth', metres) to fuse")


def main(args: argparse.Namespace) -> int:
    """Run the stage; returns the exit status."""
    from o2g_warp.mvs.pipeline import MVSResult, run_mvs

    ws = Workspace(args.workspace)
    if args.scheduler:
        args.overrides = [*args.overrides, "engine=dask", f"scheduler={args.scheduler}"]
    cfg = stage_common.resolve_config(args, "mvs")
    if cfg.engine == "dask" and cfg.scheduler:
        from o2g_warp.engine.dask_engine import check_scheduler

        check_scheduler(cfg.scheduler)
    inputs = [ws.sparse_dir, ws.images_dir, ws.geo_json, ws.views_json]
    if args.points is not None:
        inputs.append(args.points)
    if args.depths is not None:
        inputs.append(args.depths)
    if cfg.dsm_refine and args.points is None:
        from o2g_warp.dsmnet.runtime import DEFAULT_MODEL

        # A new model at the same path (an upgrade, train-dsmnet's install) re-runs the stage.
        inputs.append(Path(cfg.dsm_refine_model or DEFAULT_MODEL))
    outputs = [ws.mvs_points, ws.mvs_dsm_png]

    def work(rec: StageRecord) -> MVSResult:
        result = run_mvs(ws, cfg, points=args.points, depths=args.depths, timer=rec.step)
        rec.extra.update({k: v for k, v in result.stats.items() if k != "per_view"})
        rec.extra["per_view"] = result.stats.get("per_view", {})
        return result

    result = stage_common.run_stage(ws, "mvs", cfg, inputs, outputs, args.force, work)
    if result is None:
        return 0
    _log.info(f"o2g mvs: {len(result.cloud)} points -> {ws.mvs_points} "
              f"({len(result.depth_maps)} depth maps, DSM picture {ws.mvs_dsm_png}, "
              f"{100 * result.stats.get('dsm_fill', 0):.0f}% of the aoi filled)",
              extra=logs.SUMMARY)
    return 0
