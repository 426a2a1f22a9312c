"""o2g train-dsmnet: synthetic training cities through synth and mvs, then the height refiner
trained on their clouds against their true DSMs and exported to ONNX.

The workspace (``-w``) is a training run folder (layout in :mod:`o2g_warp.dsmnet.run`):
cities that are done are skipped, training resumes from ``dsmnet/checkpoint.pt`` after an
interruption. ``--set install=true`` also replaces the shipped model
(``o2g_warp/models/dsmnet.onnx``) and its card. A run with unchanged config is skipped;
``--force`` re-runs it (resuming a finished checkpoint of the same network shape; delete
``dsmnet/checkpoint.pt`` to train from scratch).

Example::

    o2g train-dsmnet -w runs/dsmnet --preset demo
"""

from __future__ import annotations

import argparse
from pathlib import Path

from o2g_warp import config as cfgmod
from o2g_warp import logs, manifest, stage_common

_log = logs.get("train-dsmnet")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Common options (the workspace is the run folder)."""
    stage_common.add_common(parser)


def main(args: argparse.Namespace) -> int:
    """Run the command; returns the exit status."""
    from o2g_warp.dsmnet.run import run_training

    cfg = stage_common.resolve_config(args, "train-dsmnet")
    root = Path(args.workspace)
    out = root / "dsmnet"
    outputs = [out / "dsmnet.onnx", out / "metrics.json", out / "DSMNET_CARD.md"]
    mpath = out / "manifest.json"
    if not args.force and manifest.up_to_date(mpath, cfgmod.to_dict(cfg), {}, outputs):
        _log.info("o2g train-dsmnet: up to date (config unchanged); --force to re-run",
                  extra=logs.SUMMARY)
        return 0
    rec = manifest.begin("train-dsmnet", mpath, cfgmod.to_dict(cfg), [], root)
    metrics = run_training(cfg, root, quiet=args.quiet, timer=rec.step)
    rec.extra.update({k: v for k, v in metrics.items() if k != "history"})
    rec.write()
    h = metrics["heldout"]
    _log.info(f"o2g train-dsmnet: {len(metrics['training']['train_seeds'])} cities, "
              f"{metrics['training']['steps']} steps; held-out height MAE "
              f"{h['input_mae_m']:.2f} -> {h['refined_mae_m']:.2f} m; model "
              f"{out / 'dsmnet.onnx'}", extra=logs.SUMMARY)
    return 0
