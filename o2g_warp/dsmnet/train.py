"""Training of the height refiner on synthetic cities, with checkpoints and ONNX export.

Random crops of the training cities' feature grids (:mod:`o2g_warp.dsmnet.data`) are fitted
to the true DSM with an L1 loss over the cells that have a true height (robust to the
cloud's outliers, and it keeps edges sharp where a squared loss would blur them). Progress
is saved to a checkpoint with the optimiser state and the step, so an interrupted run
resumes where it stopped; the result is exported to ONNX with the grid
alignment in its metadata.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from o2g_warp import logs
from o2g_warp.atomic import atomic_path
from o2g_warp.dsmnet.data import Pair, random_crops
from o2g_warp.dsmnet.features import CHANNELS, HEIGHT_SCALE_M
from o2g_warp.dsmnet.model import HeightNet, HeightNetSpec, build_model

_log = logs.get("dsmnet")


@dataclass(frozen=True)
class TrainSettings:
    """How long and how the network is fitted.

    Attributes:
        steps: Optimiser steps.
        batch: Crops per step.
        crop: Crop side (cells).
        lr: Peak learning rate (AdamW, cosine decay after a short warm-up).
        weight_decay: AdamW weight decay.
        grad_clip: Largest gradient norm of a step (0 = no clipping); keeps a step on a
            crop with a far outlier from throwing the weights off.
        seed: Seed of the weights and the crops.
        time_budget_s: Stop after this many seconds of training (0 = no limit).
        eval_every: Steps between held-out evaluations and checkpoints.
        threads: Torch intra-op threads.
    """

    steps: int = 3000
    batch: int = 8
    crop: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    seed: int = 0
    time_budget_s: float = 0.0
    eval_every: int = 250
    threads: int = 2


@dataclass
class TrainResult:
    """What a run produced.

    Attributes:
        model: The fitted network (eval mode).
        history: One entry per evaluation: step, seconds, train loss, held-out MAE (metres)
            of the network and of its input DSM.
        steps_done: Optimiser steps taken in total (a resumed run counts earlier ones).
        resumed_at: The step a checkpoint was resumed from (0 = trained from scratch).
    """

    model: HeightNet
    history: list[dict[str, float]] = field(default_factory=list)
    steps_done: int = 0
    resumed_at: int = 0


def heldout_mae(model: HeightNet, pairs: list[Pair]) -> tuple[float, float]:
    """Mean absolute height error (metres) of the network and of its input on whole cities.

    Returns:
        (network MAE, input MAE) over the valid cells of every pair.
    """
    err_net = err_in = 0.0
    n = 0
    with torch.no_grad():
        for p in pairs:
            out = model(torch.from_numpy(p.x[None]))[0, 0].numpy()
            v = p.valid
            err_net += float(np.abs(out - p.target)[v].sum())
            err_in += float(np.abs(p.x[0] - p.target)[v].sum())
            n += int(v.sum())
    scale = HEIGHT_SCALE_M / max(n, 1)
    return err_net * scale, err_in * scale


def _lr_at(step: int, s: TrainSettings) -> float:
    warm = max(1, s.steps // 50)
    if step < warm:
        return s.lr * (step + 1) / warm
    t = (step - warm) / max(1, s.steps - warm)
    return float(s.lr * 0.5 * (1.0 + np.cos(np.pi * min(t, 1.0))))


def save_checkpoint(path: Path, model: HeightNet, opt: torch.optim.Optimizer, step: int,
                    history: list[dict[str, float]]) -> None:
    """Weights, AdamW state and progress, written atomically (tensors and plain data only)."""
    with atomic_path(path) as tmp:
        torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "step": step,
                    "history": history, "spec": json.dumps(asdict(model.spec))}, tmp)


def load_checkpoint(path: Path, model: HeightNet, opt: torch.optim.Optimizer
                    ) -> tuple[int, list[dict[str, float]]] | None:
    """Restore a :func:`save_checkpoint` file into ``model`` and ``opt``.

    Read with ``torch.load(weights_only=True)`` (no pickled code runs). A file of another
    network shape, or one that cannot be read, is discarded with a warning.

    Returns:
        (step, history), or None when there is nothing to resume.
    """
    if not path.is_file():
        return None
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        if state.get("spec") != json.dumps(asdict(model.spec)):
            _log.warning("%s: checkpoint of another network shape, training restarts", path)
            return None
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        return int(state["step"]), [dict(h) for h in state["history"]]
    except Exception as e:  # torch and pickle raise many kinds of errors on bad files
        _log.warning("%s: checkpoint discarded, training restarts (%s: %s)", path,
                     type(e).__name__, str(e).strip()[:200])
        return None


def train(pairs: list[Pair], heldout: list[Pair], settings: TrainSettings,
          spec: HeightNetSpec | None = None, checkpoint: Path | None = None,
          progress: bool = True, on_eval: Callable[[dict[str, float]], None] | None = None
          ) -> TrainResult:
    """Fit a height refiner.

    Args:
        pairs: Training cities.
        heldout: Cities for the held-out MAE (not trained on).
        settings: Optimisation settings.
        spec: Network shape.
        checkpoint: A checkpoint file to resume from (when present) and save to.
        progress: Show a progress bar.
        on_eval: Called with every history entry.

    Returns:
        The fitted model and its history.
    """
    if not pairs:
        raise ValueError("no training city")
    torch.set_num_threads(settings.threads)
    model = build_model(spec, settings.seed).train()
    opt = torch.optim.AdamW(model.parameters(), lr=settings.lr,
                            weight_decay=settings.weight_decay)
    start, history = 0, []
    resumed = load_checkpoint(checkpoint, model, opt) if checkpoint is not None else None
    if resumed is not None:
        start, history = resumed
        _log.info("resumed from %s at step %d", checkpoint, start)
    t0 = time.perf_counter() - (history[-1]["seconds"] if history else 0.0)
    losses: list[float] = []
    step = start
    bar = logs.progress(range(start, settings.steps), total=settings.steps - start,
                        desc="o2g dsmnet: train", unit="step", enabled=progress)
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = _lr_at(step, settings)
        # One random stream per step: a resumed run draws the crops an unbroken one draws.
        rng = np.random.default_rng([settings.seed, step])
        x, t, v = (torch.from_numpy(a) for a in random_crops(pairs, settings.batch,
                                                              settings.crop, rng))
        out = model(x)
        loss = (torch.abs(out - t) * v).sum() / v.sum().clamp_min(1.0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if settings.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), settings.grad_clip)
        opt.step()
        losses.append(float(loss.detach()))
        last = step + 1 == settings.steps
        over = settings.time_budget_s > 0 and time.perf_counter() - t0 > settings.time_budget_s
        if (step + 1) % settings.eval_every == 0 or last or over:
            model.eval()
            net, inp = heldout_mae(model, heldout) if heldout else (float("nan"),) * 2
            model.train()
            entry = {"step": step + 1, "seconds": time.perf_counter() - t0,
                     "train_l1_m": HEIGHT_SCALE_M * float(np.mean(losses)),
                     "heldout_mae_m": net, "heldout_input_mae_m": inp}
            losses = []
            history.append(entry)
            if checkpoint is not None:
                save_checkpoint(checkpoint, model, opt, step + 1, history)
            if on_eval is not None:
                on_eval(entry)
        if over:
            _log.info("time budget of %.0f s reached at step %d", settings.time_budget_s,
                      step + 1)
            break
    done = step + 1 if settings.steps > start else start
    return TrainResult(model.eval(), history, done, start)


INPUT_NAME, OUTPUT_NAME = "features", "height"
CONTRACT = (f"input float32 (N, {len(CHANNELS)}, H, W) features {','.join(CHANNELS)}; output "
            f"float32 (N, 1, H, W) height above the local ground / {HEIGHT_SCALE_M:g} m")


def export_model(model: HeightNet, path: Path, metadata: dict[str, Any] | None = None) -> Path:
    """Write the network as ONNX (dynamic batch, height and width), atomically.

    Metadata: ``o2g.align`` (grid offsets the network is shift-equivariant for),
    ``o2g.channels``, ``o2g.height_scale_m``, ``o2g.spec`` and any ``metadata`` entries.
    """
    from o2g_warp.export.onnx_export import export_onnx

    meta: dict[str, object] = {"o2g.channels": ",".join(CHANNELS),
                               "o2g.height_scale_m": str(HEIGHT_SCALE_M),
                               "o2g.spec": asdict(model.spec), **(metadata or {})}
    return export_onnx(model, path, exporter="legacy", opset=18, align=model.spec.align,
                       metadata=meta, channels=model.spec.in_channels,
                       names=(INPUT_NAME, OUTPUT_NAME), contract=CONTRACT)
