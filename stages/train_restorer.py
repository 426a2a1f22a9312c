"""o2g train-restorer: render paired views, train the single-step restorer, export to ONNX.

The workspace (``-w``) is a training run folder: pairs are cached in ``restorer/data/``,
training resumes from ``restorer/checkpoint.pt`` after an interruption, and the run leaves
``restorer/restorer.onnx``, ``metrics.json``, ``MODEL_CARD.md``, ``loss_curve.png`` and
``samples.png``. ``--set install=true`` also replaces the shipped model
(``o2g_warp/models/restorer.onnx``) and its model card. A run with unchanged config is
skipped; ``--force`` re-runs it but still resumes a finished checkpoint of the same config
(delete ``restorer/checkpoint.pt`` to train from scratch).

Example::

    o2g train-restorer -w runs/restorer --preset demo
"""

from __future__ import annotations

import argparse

from o2g_warp import config as cfgmod
from o2g_warp import logs, manifest, stage_common
from o2g_warp.workspace import Workspace

_log = logs.get("train-restorer")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Common options (the workspace is the run folder)."""
    stage_common.add_common(parser)


def main(args: argparse.Namespace) -> int:
    """Run the stage; returns the exit status."""
    from o2g_warp.restorer.train import run_training

    cfg = stage_common.resolve_config(args, "train-restorer")
    ws = Workspace(args.workspace)
    outputs = [ws.restorer_onnx, ws.restorer_metrics, ws.restorer_model_card]
    if not args.force and manifest.up_to_date(ws.restorer_manifest, cfgmod.to_dict(cfg), {},
                                              outputs):
        _log.info("o2g train-restorer: up to date (config unchanged); --force to re-run",
                  extra=logs.SUMMARY)
        return 0
    rec = manifest.begin("train-restorer", ws.restorer_manifest, cfgmod.to_dict(cfg), [],
                         ws.root)
    metrics = run_training(cfg, ws, quiet=args.quiet, timer=rec.step)
    rec.extra.update(metrics)
    rec.write()
    ho = metrics["heldout"]
    print(f"o2g train-restorer: {metrics['data']['train_pairs']} training pairs, "
          f"{metrics['training']['steps']} steps; held-out PSNR {ho['input_psnr']:.2f} -> "
          f"{ho['restored_psnr']:.2f} dB, SSIM {ho['input_ssim']:.4f} -> "
          f"{ho['restored_ssim']:.4f}; model {ws.restorer_onnx}")
    return 0
