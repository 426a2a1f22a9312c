"""o2g cameras: satellite RPC cameras -> local ENU frame, fitted pinholes, COLMAP model.

Reads Sat-NeRF JSON camera files (``--rpc``) or the RPC tags of GeoTIFF images, fits a
pinhole camera per image over the scene volume, optionally bundle-adjusts them on SIFT tie
points, and writes a scene workspace (``images/``, ``sparse/``, ``geo.json``,
``views.json``, ``cameras/report.json``).

Example::

    o2g cameras --images ../shared/data/jax068/images --rpc ../shared/data/jax068/rpc_ba
        --out /tmp/ws_jax   (one line)
"""

from __future__ import annotations

import argparse
from pathlib import Path

from o2g_warp import logs, stage_common
from o2g_warp.manifest import StageRecord
from o2g_warp.workspace import Workspace

_log = logs.get("cameras")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of this stage."""
    stage_common.add_common(parser, workspace_flag="--out")
    parser.add_argument("--images", required=True, type=Path,
                        help="folder with the satellite images")
    parser.add_argument("--rpc", type=Path, default=None,
                        help="folder with Sat-NeRF .json camera files (default: read the "
                             "RPC tags of the GeoTIFF images)")
    parser.add_argument("--bundle", choices=("auto", "on", "off"), default=None,
                        help="bundle adjustment (default: the config's, 'auto' = on for "
                             "raw RPCs)")


def main(args: argparse.Namespace) -> int:
    """Build the workspace and print a summary."""
    from o2g_warp.sat.scene import CamerasResult, build_workspace

    if args.bundle is not None:
        args.overrides = [*args.overrides, f"bundle={args.bundle}"]
    cfg = stage_common.resolve_config(args, "cameras")
    ws = Workspace(args.workspace)
    inputs = [args.images] + ([args.rpc] if args.rpc is not None else [])
    outputs = [ws.images_dir, ws.sparse_dir, ws.geo_json, ws.views_json, ws.cameras_report]

    def work(rec: StageRecord) -> tuple[CamerasResult, float]:
        with rec.step("build"):
            res = build_workspace(args.images, args.rpc, ws, cfg, progress=True)
        fits = res.fits
        rec.extra.update({
            "images": len(res.cameras), "tie_points": res.n_points,
            "fit_worst_mean_px": max(f.mean_px for f in fits),
            "fit_worst_max_px": max(f.max_px for f in fits),
            "bundle": None if res.bundle is None else {"before": res.bundle.before,
                                                       "after": res.bundle.after},
            "epsg": res.frame.epsg, "aoi": list(res.frame.aoi)})
        return res, sum(rec.steps.values())

    done = stage_common.run_stage(ws, "cameras", cfg, inputs, outputs, args.force, work)
    if done is None:
        return 0
    res, seconds = done
    fits = res.fits
    msg = (f"o2g cameras: {ws.root}: {len(res.cameras)} cameras, fit error mean <= "
           f"{max(f.mean_px for f in fits):.4f} px, max <= {max(f.max_px for f in fits):.4f} px")
    if res.bundle is not None and res.bundle.n_points:
        msg += (f"; {res.bundle.n_points} tie points, reprojection mean "
                f"{res.bundle.before['mean']:.3f} -> {res.bundle.after['mean']:.3f} px")
    _log.info(msg + f" ({seconds:.1f} s)", extra=logs.SUMMARY)
    for note in res.notes:
        _log.info(f"o2g cameras: note: {note}")
    return 0
