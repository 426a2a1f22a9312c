"""o2g eval: metrics of a reconstruction against the workspace's ground truth, with a report.

Example::

    o2g eval --workspace /tmp/ws_test --preset test
"""

from __future__ import annotations

import argparse

from o2g_warp import logs, stage_common
from o2g_warp.manifest import StageRecord
from o2g_warp.workspace import Workspace

_log = logs.get("eval")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of this stage."""
    stage_common.add_common(parser)


def main(args: argparse.Namespace) -> int:
    """Evaluate what the workspace holds and write ``eval/metrics.json`` and ``report.md``."""
    from o2g_warp.eval.pipeline import evaluate

    cfg = stage_common.resolve_config(args, "eval")
    ws = Workspace(args.workspace)
    inputs = [ws.gt_meta, ws.gt_points, ws.gt_dsm, ws.gt_test_dir, ws.geometry_mesh,
              ws.texture_test_views_dir, ws.mvs_depth_dir]
    outputs = [ws.eval_metrics, ws.eval_report_md, ws.eval_report_html]

    def work(rec: StageRecord) -> str:
        with rec.step("evaluate"):
            res = evaluate(ws, cfg)
        g = res["geometry"]
        summary = "geometry skipped" if "skipped" in g else (
            f"CD {g['chamfer_m']:.3f} m, F1@d_tau {g['f1_d_tau']['f1']:.3f}, "
            f"DSM MAE {g['dsm']['mae']:.3f} m")
        for variant, m in res["images"].items():
            if m.get("mean_psnr") is not None:
                summary += f", {variant} PSNR {m['mean_psnr']:.2f} dB"
        rec.extra["summary"] = summary
        return summary

    summary = stage_common.run_stage(ws, "eval", cfg, inputs, outputs, args.force, work)
    if summary is None:
        return 0
    _log.info(f"o2g eval: {summary}; report {ws.eval_report_md}", extra=logs.SUMMARY)
    return 0
