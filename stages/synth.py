"""o2g synth: render a procedural city into a scene workspace (images, cameras, ground truth).

Example::

    o2g synth --preset test --out /tmp/ws_test
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from o2g_warp import logs, stage_common
from o2g_warp.manifest import StageRecord
from o2g_warp.workspace import Workspace

_log = logs.get("synth")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of this stage."""
    stage_common.add_common(parser, workspace_flag="--out")


def main(args: argparse.Namespace) -> int:
    """Generate the city, render the views and write the workspace."""
    from o2g_warp.synth.scene import write_workspace

    cfg = stage_common.resolve_config(args, "synth")
    ws = Workspace(args.workspace)
    outputs = [ws.images_dir, ws.sparse_dir, ws.geo_json, ws.views_json, ws.gt_mesh,
               ws.gt_points, ws.gt_dsm, ws.gt_test_cameras, ws.gt_meta]

    def work(rec: StageRecord) -> tuple[dict[str, Any], float]:
        write_workspace(cfg, ws.root, timer=rec.step, progress=True, preset_name=args.preset)
        meta = json.loads(ws.gt_meta.read_text(encoding="utf-8"))
        rec.extra.update({"preset": args.preset, **meta["counts"]})
        return meta["counts"], sum(rec.steps.values())

    done = stage_common.run_stage(ws, "synth", cfg, [], outputs, args.force, work)
    if done is None:
        return 0
    c, seconds = done
    _log.info(f"o2g synth: {ws.root}: {c['train_views']} satellite views, {c['test_views']} test "
              f"views, {c['buildings']} buildings, {c['faces']} faces, {c['gt_points']} GT points "
              f"({seconds:.1f} s)", extra=logs.SUMMARY)
    return 0
