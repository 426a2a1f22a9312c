"""o2g texture: texture by differentiable rendering, refined with the restorer.

Reads geometry/atlas.npz (mesh with UVs), the COLMAP model in sparse/, images/ and
views.json. Paints a base texture from the satellite views (back-projection, then Adam on
MSE + SSIM with a per-image gain and bias), refines it against restored renders of pseudo
drone views (restorer through onnxruntime, 2 rounds by default) and writes
texture/texture_base.png, texture/texture.png, texture/mesh.obj + mesh.mtl, the pseudo views
and restored targets (texture/views/), renders of gt/test cameras
(texture/test_views/{base,refined}/), texture/metrics.json and texture/pictures/.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from o2g_warp import logs, stage_common
from o2g_warp.manifest import StageRecord
from o2g_warp.workspace import Workspace

_log = logs.get("texture")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Common options only."""
    stage_common.add_common(parser)


def main(args: argparse.Namespace) -> int:
    """Run the stage; returns the exit status."""
    from o2g_warp.restorer.runtime import DEFAULT_MODEL
    from o2g_warp.texture.pipeline import run_texture

    ws = Workspace(args.workspace)
    cfg = stage_common.resolve_config(args, "texture")
    model = cfg.restorer_model or str(DEFAULT_MODEL)
    inputs = [ws.geometry_atlas, ws.sparse_dir, ws.images_dir, ws.views_json,
              ws.gt_test_cameras]
    if Path(model).is_file():
        inputs.append(Path(model))
    outputs = [ws.texture_image, ws.texture_base_image, ws.texture_mesh, ws.texture_metrics]

    def work(rec: StageRecord) -> dict[str, Any]:
        summary = run_texture(ws, cfg, progress=True, timer=rec.step)
        rec.extra.update(summary)
        return summary

    summary = stage_common.run_stage(ws, "texture", cfg, inputs, outputs, args.force, work)
    if summary is None:
        return 0
    line = (f"o2g texture: {summary['satellite_views']} satellite + {summary['pseudo_views']} "
            f"pseudo views, {cfg.texture_size}^2 texture -> {ws.texture_image}")
    def num(x: float | None, digits: int) -> str:
        return "n/a" if x is None else f"{x:.{digits}f}"

    for alt, kinds in summary["test_views"].get("by_altitude", {}).items():
        b, r = kinds["base"], kinds["refined"]
        label = "held-out views" if alt == "other" else f"{alt} m"
        line += (f"\n  test {label}: PSNR base {num(b['psnr'], 2)} -> refined "
                 f"{num(r['psnr'], 2)} dB, SSIM {num(b['ssim'], 3)} -> {num(r['ssim'], 3)}")
    _log.info(line, extra=logs.SUMMARY)
    return 0
