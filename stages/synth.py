"""o2g synth: render a procedural city into a scene workspace (images, cameras, ground truth).

Example::

    o2g synth --preset test --out /tmp/ws_test
"""

from __future__ import annotations

import argparse

from o2g_warp import logs, stage_common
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
    if stage_common.should_skip(ws, "synth", cfg, [], outputs, args.force):
        return 0
    ws.stage_dir("synth").mkdir(parents=True, exist_ok=True)
    rec = stage_common.begin(ws, "synth", cfg, [])
    write_workspace(cfg, ws.root, record=rec, progress=True, preset_name=args.preset)
    import json

    meta = json.loads(ws.gt_meta.read_text(encoding="utf-8"))
    rec.extra.update({"preset": args.preset, **meta["counts"]})
    rec.write()
    c = meta["counts"]
    _log.info(f"o2g synth: {ws.root}: {c['train_views']} satellite views, {c['test_views']} test "
              f"views, {c['buildings']} buildings, {c['faces']} faces, {c['gt_points']} GT points "
              f"({sum(rec.steps.values()):.1f} s)", extra=logs.SUMMARY)
    return 0
