"""``o2g train-dsmnet`` as a library call: training cities, training, export, pictures, card.

The run folder (``-w``) holds ``dsmnet/cities/seed_<N>/`` (scene workspaces after
``o2g run --only synth,mvs``; each stage skips itself when done, so an interrupted run
picks up where it stopped), ``dsmnet/checkpoint.pt`` (training resumes from it),
``dsmnet/dsmnet.onnx``, ``metrics.json``, ``DSMNET_CARD.md``, ``loss_curve.png`` and
``samples.png`` (held-out city: the fused cloud's DSM, the refined one, the truth, and both
errors). ``install`` copies the model, card and pictures to ``o2g_warp/models/``.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp import logs
from o2g_warp.atomic import atomic_path, write_json
from o2g_warp.dsmnet.config import DSMNetConfig
from o2g_warp.dsmnet.data import Pair, load_pair
from o2g_warp.dsmnet.features import HEIGHT_SCALE_M
from o2g_warp.dsmnet.model import HeightNetSpec
from o2g_warp.dsmnet.train import TrainSettings, export_model, train
from o2g_warp.errors import InputError
from o2g_warp.manifest import StepTimer, no_timer

_log = logs.get("train-dsmnet")

MODELS = Path(__file__).resolve().parents[1] / "models"
CELL_M = 0.5
"""Cell size of the training grids (the ground-truth DSM of the synthetic cities)."""


def city_workspace(root: Path, seed: int) -> Path:
    """The scene workspace of one training city."""
    return root / "dsmnet" / "cities" / f"seed_{seed}"


def prepare_city(ws: Path, seed: int, cfg: DSMNetConfig, quiet: bool = True) -> None:
    """Run ``o2g synth`` and ``o2g mvs`` on one city (each skips itself when done).

    Raises:
        InputError: A stage failed (its log is in the city's workspace).
    """
    cmd = [sys.executable, "-m", "o2g_warp.cli", "run", "--out", str(ws), "--preset",
           cfg.preset, "--only", "synth,mvs", "--set", f"synth.seed={seed}",
           "--set", "mvs.dsm_refine=false"]
    for s in cfg.city_overrides(seed):
        cmd += ["--set", s]
    if quiet:
        cmd.append("--quiet")
    rc = subprocess.run(cmd, check=False).returncode
    if rc != 0:
        raise InputError(ws, f"synth and mvs of training city {seed} failed (exit {rc}); see "
                             "the stage logs in this workspace")


def spec_of(cfg: DSMNetConfig) -> HeightNetSpec:
    """The network shape of a config."""
    return HeightNetSpec(width=cfg.width, enc_blocks=tuple(cfg.enc_blocks),
                         mid_blocks=cfg.mid_blocks, dec_blocks=tuple(cfg.dec_blocks))


def _errors(model: Any, pair: Pair) -> tuple[np.ndarray, np.ndarray]:
    import torch

    with torch.no_grad():
        out = model(torch.from_numpy(pair.x[None]))[0, 0].numpy()
    return pair.x[0] * HEIGHT_SCALE_M, out * HEIGHT_SCALE_M


def samples_picture(model: Any, pair: Pair, path: Path) -> None:
    """Held-out city: fused DSM | refined | truth | error before | error after (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    before, after = _errors(model, pair)
    truth = pair.target * HEIGHT_SCALE_M
    v = pair.valid
    lo, hi = np.percentile(truth[v], [1, 99.5])
    fig, ax = plt.subplots(1, 5, figsize=(25, 5.4))
    for a, img, title in ((ax[0], before, "fused MVS cloud, highest point per cell"),
                          (ax[1], after, "refined"), (ax[2], truth, "truth")):
        im = a.imshow(np.where(v, img, np.nan), vmin=lo, vmax=hi, cmap="viridis",
                      interpolation="nearest")
        a.set_title(title)
    fig.colorbar(im, ax=ax[:3], fraction=0.02, pad=0.01, label="height above ground (m)")
    for a, err, title in ((ax[3], before - truth, "fused - truth"),
                          (ax[4], after - truth, "refined - truth")):
        im2 = a.imshow(np.where(v, err, np.nan), vmin=-8, vmax=8, cmap="RdBu_r",
                       interpolation="nearest")
        a.set_title(f"{title}, MAE {np.abs(err[v]).mean():.2f} m")
    fig.colorbar(im2, ax=ax[3:], fraction=0.02, pad=0.01, label="error (m)")
    for a in ax:
        a.set_xticks([])
        a.set_yticks([])
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=70, bbox_inches="tight")
    plt.close(fig)


def curve_picture(history: list[dict[str, float]], path: Path) -> None:
    """Training L1 and held-out MAE against steps (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    s = [h["step"] for h in history]
    ax.plot(s, [h["train_l1_m"] for h in history], "o-", ms=3, label="training crops, L1")
    ax.plot(s, [h["heldout_mae_m"] for h in history], "s-", ms=3, label="held-out cities")
    if history:
        ax.axhline(history[0]["heldout_input_mae_m"], color="gray", ls="--",
                   label="held-out, fused cloud (input)")
    ax.set_xlabel("step")
    ax.set_ylabel("height error (m)")
    ax.legend()
    ax.set_title("height refiner training")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def _captures(cfg: DSMNetConfig) -> str:
    """The card's list of the cities' captures (empty without variants)."""
    if not cfg.city_variants:
        return ""
    lines = [f"\n  City i takes capture i mod {len(cfg.city_variants)}:"]
    for k, v in enumerate(cfg.city_variants):
        lines.append(f"  {k}. `{v}`" if v.strip() else f"  {k}. the preset's own")
    return "\n".join(lines)


def model_card(cfg: DSMNetConfig, m: dict[str, Any]) -> str:
    """The model card (Markdown) of a run."""
    t, h = m["training"], m["heldout"]
    train_seeds, held_seeds = cfg.seeds()
    return f"""# Height refiner (`dsmnet.onnx`)

A U-Net of gated blocks ({m['parameters']:,} parameters) that corrects the DSM of a fused
MVS cloud binned on 0.5 m cells; `o2g mvs` runs it after fusion with `mvs.dsm_refine = true`
(`o2g_warp/dsmnet/`).

- **Input**: float32 (N, {len(m['channels'])}, H, W): {', '.join(m['channels'])}. Heights
  are relative to a smooth local ground surface and divided by {HEIGHT_SCALE_M:g} m; colours
  are standardised per scene.
- **Output**: float32 (N, 1, H, W), the height above that ground / {HEIGHT_SCALE_M:g} m,
  predicted as a correction of the first channel.
- **Training data**: {len(train_seeds)} synthetic cities (seeds {train_seeds[0]}-{train_seeds[-1]},
  preset `{cfg.preset}`), their own MVS clouds and depth maps against their true DSMs;
  held out: seeds {', '.join(map(str, held_seeds)) or 'none'}. No benchmark scene is among
  them (benchmark and test scenes use seeds below 10 000).{_captures(cfg)}
- **Training**: {t['steps']} steps of {cfg.batch} crops of {cfg.crop}^2 cells with random
  quarter turns and flips, L1 loss, AdamW at {cfg.lr:g} (cosine decay, gradient norm
  clipped at {cfg.grad_clip:g}); {t['seconds'] / 60:.1f} min on
  {cfg.threads} threads.
- **Held-out cities**: height MAE {h['input_mae_m']:.2f} m (fused cloud) ->
  {h['refined_mae_m']:.2f} m (refined).

Command: `o2g train-dsmnet -w RUN --preset demo{' --set install=true' if cfg.install else ''}`.

![loss curve](dsmnet_loss_curve.png)

![held-out city](dsmnet_samples.png)
"""


def run_training(cfg: DSMNetConfig, root: Path, quiet: bool = False,
                 timer: StepTimer = no_timer) -> dict[str, Any]:
    """Prepare the cities, train, export and describe the refiner.

    Args:
        cfg: The run's config.
        root: Run folder.
        quiet: No progress bars or chain output.
        timer: Times each phase.

    Returns:
        The metrics written to ``metrics.json``.
    """
    out = root / "dsmnet"
    out.mkdir(parents=True, exist_ok=True)
    train_seeds, held_seeds = cfg.seeds()
    with timer("cities"):
        seeds = train_seeds + held_seeds
        for seed in logs.progress(seeds, total=len(seeds), desc="o2g train-dsmnet: cities",
                                  unit="city", enabled=not quiet):
            prepare_city(city_workspace(root, seed), seed, cfg, quiet=True)
        pairs = [load_pair(city_workspace(root, s)) for s in train_seeds]
        held = [load_pair(city_workspace(root, s)) for s in held_seeds]
    settings = TrainSettings(steps=cfg.steps, batch=cfg.batch, crop=cfg.crop, lr=cfg.lr,
                             weight_decay=cfg.weight_decay, grad_clip=cfg.grad_clip,
                             seed=cfg.seed,
                             time_budget_s=60.0 * cfg.time_budget_min,
                             eval_every=cfg.eval_every, threads=cfg.threads)
    t0 = time.perf_counter()
    with timer("train"):
        res = train(pairs, held, settings, spec_of(cfg), out / "checkpoint.pt",
                    progress=not quiet)
    # Training ends with an evaluation of the final weights (or resumed one that had it).
    last = res.history[-1] if res.history else {}
    net_mae = last.get("heldout_mae_m", float("nan"))
    in_mae = last.get("heldout_input_mae_m", float("nan"))
    from o2g_warp.dsmnet.features import CHANNELS

    metrics: dict[str, Any] = {
        "parameters": sum(p.numel() for p in res.model.parameters()),
        "channels": list(CHANNELS),
        "spec": dataclasses.asdict(res.model.spec),
        "training": {"steps": res.steps_done, "resumed_at": res.resumed_at,
                     "seconds": res.history[-1]["seconds"] if res.history else 0.0,
                     "seconds_this_run": time.perf_counter() - t0,
                     "train_seeds": train_seeds},
        "heldout": {"seeds": held_seeds, "input_mae_m": in_mae, "refined_mae_m": net_mae},
        "history": res.history,
    }
    with timer("export"):
        export_model(res.model, out / "dsmnet.onnx",
                     {"o2g.cell_m": str(CELL_M), "o2g.train_seeds": train_seeds,
                      "o2g.heldout_mae_m": {"input": in_mae, "refined": net_mae}})
        curve_picture(res.history, out / "loss_curve.png")
        if held:
            samples_picture(res.model, held[0], out / "samples.png")
        write_json(out / "metrics.json", metrics)
        card = model_card(cfg, metrics)
        with atomic_path(out / "DSMNET_CARD.md") as tmp:
            tmp.write_text(card)
    if cfg.install:
        for src, dst in (("dsmnet.onnx", "dsmnet.onnx"), ("DSMNET_CARD.md", "DSMNET_CARD.md"),
                         ("loss_curve.png", "dsmnet_loss_curve.png"),
                         ("samples.png", "dsmnet_samples.png")):
            if (out / src).is_file():
                with atomic_path(MODELS / dst) as tmp:
                    shutil.copyfile(out / src, tmp)
        with atomic_path(MODELS / "dsmnet_train.json") as tmp:
            tmp.write_text(json.dumps(dataclasses.asdict(cfg), indent=2) + "\n")
    return metrics
