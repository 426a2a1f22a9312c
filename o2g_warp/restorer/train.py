"""Training of the restorer on the CPU: data caching, loop, evaluation, export, model card.

The loop minimises ``Charbonnier(y, t) + ssim_weight * (1 - SSIM(y, t)) + grad_weight *
Charbonnier(Sobel(y), Sobel(t))`` with AdamW under a cosine schedule, stops at ``steps`` or
at the wall-clock budget, evaluates the held-out cities every ``eval_every`` steps and keeps
a resumable checkpoint, so an interrupted run continues where it stopped. The result is
exported to ONNX and evaluated again through onnxruntime (the artefact that ships), and a
model card is written beside it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from o2g_warp import logs
from o2g_warp.atomic import atomic_path, save_image, write_json, write_text
from o2g_warp.manifest import StepTimer, no_timer
from o2g_warp.restorer.config import RestorerConfig
from o2g_warp.restorer.data import (
    PairSet,
    city_seeds,
    heldout_inputs,
    iter_city_caches,
    random_crops,
    render_city_pairs,
    to_tensor,
)
from o2g_warp.restorer.model import NetSpec, RestorerNet, build_model, count_parameters
from o2g_warp.workspace import Workspace


@dataclass
class History:
    """What the loop records.

    Attributes:
        step: Steps done.
        loss: (step, loss) every step.
        evals: Held-out evaluations (step, psnr, ssim).
        train_s: Wall time spent in the loop (seconds, over all resumptions).
    """

    step: int = 0
    loss: list[tuple[int, float]] = field(default_factory=list)
    evals: list[dict[str, float]] = field(default_factory=list)
    train_s: float = 0.0


def net_spec(cfg: RestorerConfig) -> NetSpec:
    """The network shape a config asks for."""
    return NetSpec(width=cfg.width_ch, enc_blocks=tuple(cfg.enc_blocks),
                   mid_blocks=cfg.mid_blocks, dec_blocks=tuple(cfg.dec_blocks))


# Data --------------------------------------------------------------------------------------
def prepare_data(cfg: RestorerConfig, ws: Workspace, quiet: bool = False
                 ) -> tuple[PairSet, PairSet]:
    """Render (or reuse) the pairs of every training and held-out city.

    Args:
        cfg: Stage config.
        ws: Run workspace; caches go to ``ws.restorer_data_dir``.
        quiet: No progress bar.

    Returns:
        train, heldout pair sets.
    """
    train_seeds, held_seeds = city_seeds(cfg)
    todo = [(s, p) for s, p in iter_city_caches(ws.restorer_data_dir, train_seeds + held_seeds,
                                                cfg) if not p.is_file()]
    bar = logs.progress(total=len(todo) * cfg.views_per_city, desc="render pairs", unit="view",
                        enabled=not quiet and bool(todo))
    for seed, path in todo:
        render_city_pairs(cfg, seed, progress=bar.update).save(path)
    bar.close()

    def load(seeds: list[int]) -> PairSet:
        return PairSet.concat([PairSet.load(p) for _, p in
                               iter_city_caches(ws.restorer_data_dir, seeds, cfg)])

    return load(train_seeds), load(held_seeds) if held_seeds else load(train_seeds[-1:])


# Losses and metrics ------------------------------------------------------------------------
def charbonnier(pred: torch.Tensor, target: torch.Tensor, eps: float) -> torch.Tensor:
    """Mean ``sqrt((pred - target)^2 + eps^2) - eps`` (zero for a perfect prediction)."""
    return (torch.sqrt((pred - target) ** 2 + eps * eps) - eps).mean()


def ssim_map(pred: torch.Tensor, target: torch.Tensor, window: int) -> torch.Tensor:
    """Per-pixel SSIM (kornia, Gaussian window, sigma 1.5), (B, 3, H, W)."""
    import kornia

    return kornia.metrics.ssim(pred, target, window, max_val=1.0, padding="valid")


def image_gradients(img: torch.Tensor) -> torch.Tensor:
    """Sobel derivatives of every channel (kornia's, kernel divided by 8, so that a ramp of
    slope 1 per pixel gives 1), over the pixels whose 3 x 3 window is inside.

    Args:
        img: (B, C, H, W) images (intensity units), H and W >= 3.

    Returns:
        (B, C, 2, H - 2, W - 2): ``[:, :, 0]`` the derivative along x (right minus left),
        ``[:, :, 1]`` along y (down minus up), in intensity units per pixel.

    Raises:
        ValueError: ``img`` is not 4-D or smaller than 3 x 3.
    """
    import kornia

    if img.ndim != 4 or img.shape[2] < 3 or img.shape[3] < 3:
        raise ValueError(f"image_gradients needs (B, C, H, W) with H, W >= 3, got "
                         f"{tuple(img.shape)}")
    # kornia pads the border; the inner pixels are the valid correlation.
    return kornia.filters.spatial_gradient(img, "sobel", 1, True)[..., 1:-1, 1:-1]


def gradient_loss(pred: torch.Tensor, target: torch.Tensor, eps: float) -> torch.Tensor:
    """Charbonnier distance between the Sobel derivatives of ``pred`` and ``target``.

    The pixel terms (Charbonnier, SSIM) let a network that is unsure where an edge lies
    blur it: the mean of the plausible edges costs less than a sharp one in the wrong place.
    A term on the derivatives themselves charges for the missing edge contrast directly
    (a blurred edge loses most of its derivative however well its mean matches). Both
    components of every channel are compared, as the SSIM term compares every channel; an
    L1-like distance rather than a GMSD-style one, because GMSD's ratio of magnitudes has
    no gradient where both are near zero (flat crops) and its deviation over a crop is
    noisy with batches of 64 px crops.

    Args:
        pred: (B, C, H, W) output, intensity units (H, W >= 3).
        target: Target of the same shape.
        eps: Charbonnier epsilon (intensity units per pixel).

    Returns:
        Scalar: the mean over batch, channels, both directions and the (H - 2) x (W - 2)
        inner pixels of ``sqrt(d^2 + eps^2) - eps``, ``d`` the derivative difference; zero
        for a perfect prediction.
    """
    if pred.shape != target.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)} differ")
    return charbonnier(image_gradients(pred), image_gradients(target), eps)


def restoration_loss(pred: torch.Tensor, target: torch.Tensor, cfg: RestorerConfig
                     ) -> torch.Tensor:
    """Charbonnier + ``ssim_weight`` * (1 - SSIM) + ``grad_weight`` * gradient term.

    Args:
        pred: (B, 3, H, W) network output in [0, 1].
        target: (B, 3, H, W) target in [0, 1].
        cfg: ``charbonnier_eps``, ``ssim_weight``, ``ssim_window``, ``grad_weight``.

    Returns:
        Scalar loss.
    """
    loss = charbonnier(pred, target, cfg.charbonnier_eps)
    if cfg.ssim_weight > 0:
        loss = loss + cfg.ssim_weight * (1.0 - ssim_map(pred, target, cfg.ssim_window).mean())
    if cfg.grad_weight > 0:
        loss = loss + cfg.grad_weight * gradient_loss(pred, target, cfg.charbonnier_eps)
    return loss


def image_metrics(pred: torch.Tensor, target: torch.Tensor) -> dict[str, float]:
    """Mean PSNR (dB, peak 1) and SSIM (11-pixel window) over a batch (B, 3, H, W)."""
    mse = ((pred - target) ** 2).flatten(1).mean(dim=1).clamp_min(1e-10)
    psnr = (10.0 * torch.log10(1.0 / mse)).mean()
    ssim = ssim_map(pred, target, 11).flatten(1).mean(dim=1).mean()
    return {"psnr": float(psnr), "ssim": float(ssim)}


@torch.no_grad()
def evaluate(model: torch.nn.Module, inputs: torch.Tensor, targets: torch.Tensor,
             chunk: int = 4) -> dict[str, float]:
    """Held-out metrics of ``model`` (restored vs target)."""
    model.eval()
    out = torch.cat([model(inputs[i:i + chunk]) for i in range(0, len(inputs), chunk)])
    return image_metrics(out, targets)


# Checkpoints -------------------------------------------------------------------------------
def _cfg_key(cfg: RestorerConfig) -> dict[str, Any]:
    """The config fields a checkpoint must agree on to be resumed."""
    d = dataclasses.asdict(cfg)
    for k in ("steps", "time_budget_min", "eval_every", "install", "exporter", "opset",
              "render_threads", "train_threads"):
        d.pop(k)
    return json.loads(json.dumps(d))


def save_checkpoint(path: Path, model: torch.nn.Module, opt: torch.optim.Optimizer,
                    gen: torch.Generator, hist: History, cfg: RestorerConfig) -> None:
    """Write the resumable state atomically."""
    with atomic_path(path) as tmp:
        torch.save({"model": model.state_dict(), "opt": opt.state_dict(),
                    "gen": gen.get_state(), "hist": dataclasses.asdict(hist),
                    "cfg": _cfg_key(cfg)}, tmp)


def load_checkpoint(path: Path, model: torch.nn.Module, opt: torch.optim.Optimizer,
                    gen: torch.Generator, cfg: RestorerConfig) -> History | None:
    """Restore a checkpoint of the same config; ``None`` when absent or from another config.

    The file is read with ``torch.load(weights_only=True)``: tensors and plain containers
    only, so a crafted pickle in a workspace cannot run code. A file that is corrupt, holds
    anything else or does not fit the model is discarded (with a warning) and training
    restarts.
    """
    if not path.is_file():
        return None
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(state, dict) or state.get("cfg") != _cfg_key(cfg):
            return None
        h = state["hist"]
        hist = History(int(h["step"]), [tuple(x) for x in h["loss"]], list(h["evals"]),
                       float(h["train_s"]))
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        gen.set_state(state["gen"])
    except Exception as e:  # torch and pickle raise many kinds of errors on bad files
        why = str(e).strip().splitlines()[0][:200] if str(e).strip() else ""
        print(f"o2g train-restorer: warning: {path}: checkpoint discarded, training restarts "
              f"({type(e).__name__}: {why})", file=sys.stderr)
        return None
    return hist


# Loop --------------------------------------------------------------------------------------
def lr_at(step: int, cfg: RestorerConfig, elapsed_frac: float = 0.0) -> float:
    """Linear warm-up, then cosine decay to 1 % of ``lr``.

    Args:
        step: Steps done.
        cfg: ``lr``, ``warmup_steps``, ``steps``.
        elapsed_frac: Fraction of the time budget used; the decay follows whichever of
            steps and time runs out first, so a run cut by its budget still ends annealed.

    Returns:
        The learning rate.
    """
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    t = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    t = min(1.0, max(t, elapsed_frac))
    return cfg.lr * (0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * t)))


def _batch(cfg: RestorerConfig, train: PairSet, real: PairSet | None, gen: torch.Generator
           ) -> tuple[torch.Tensor, torch.Tensor]:
    """Crops of hand-made pairs (degraded now) and, when given, of pipeline pairs."""
    if real is None:
        return random_crops(train, cfg, gen)
    n_real = round(cfg.pipeline_fraction * cfg.batch_size)
    x, t = random_crops(train, cfg, gen, count=cfg.batch_size - n_real)
    if n_real:
        xr, tr = random_crops(real, cfg, gen, count=n_real, degrade_inputs=False)
        x, t = torch.cat([x, xr]), torch.cat([t, tr])
    return x, t


def train_model(cfg: RestorerConfig, train: PairSet, held: PairSet, ws: Workspace,
                quiet: bool = False, clock: Callable[[], float] = time.perf_counter,
                real_train: PairSet | None = None, real_held: PairSet | None = None
                ) -> tuple[RestorerNet, History, dict[str, torch.Tensor]]:
    """Train (or resume) the network.

    Args:
        cfg: Stage config.
        train: Training pairs (hand-made degradations).
        held: Held-out pairs.
        ws: Run workspace (checkpoint).
        quiet: No progress bar.
        clock: Seconds clock (for the budget).
        real_train: Pipeline pairs (:mod:`o2g_warp.restorer.pipeline_pairs`), a
            ``cfg.pipeline_fraction`` share of every batch.
        real_held: Held-out pipeline pairs, evaluated beside ``held`` (``real_*`` keys of
            the evaluations).

    Returns:
        model (eval mode), history, and the held-out tensors ``inputs``/``targets`` (and
        ``real_inputs``/``real_targets`` with pipeline pairs).
    """
    torch.set_num_threads(cfg.train_threads)
    model = build_model(net_spec(cfg), seed=cfg.seed)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    hist = load_checkpoint(ws.restorer_checkpoint, model, opt, gen, cfg) or History()
    h_in, h_tg = heldout_inputs(held, cfg)
    held_sets = {"inputs": h_in, "targets": h_tg}
    if real_held is not None:
        held_sets.update(real_inputs=to_tensor(real_held.source),
                         real_targets=to_tensor(real_held.target))

    def eval_all() -> dict[str, float]:
        m = evaluate(model, h_in, h_tg)
        if real_held is not None:
            r = evaluate(model, held_sets["real_inputs"], held_sets["real_targets"])
            m.update(real_psnr=r["psnr"], real_ssim=r["ssim"])
        return m

    if not hist.evals:
        base = image_metrics(h_in, h_tg)
        first = {"step": 0, **eval_all(), "input_psnr": base["psnr"],
                 "input_ssim": base["ssim"]}
        if real_held is not None:
            rb = image_metrics(held_sets["real_inputs"], held_sets["real_targets"])
            first.update(real_input_psnr=rb["psnr"], real_input_ssim=rb["ssim"])
        hist.evals.append(first)
    budget = cfg.time_budget_min * 60.0 if cfg.time_budget_min > 0 else math.inf
    start = clock() - hist.train_s
    bar = logs.progress(total=cfg.steps, initial=hist.step, desc="train restorer", unit="step",
                        enabled=not quiet)
    last_save = clock()
    while hist.step < cfg.steps and clock() - start < budget:
        model.train()
        for g in opt.param_groups:
            g["lr"] = lr_at(hist.step, cfg, (clock() - start) / budget)
        x, t = _batch(cfg, train, real_train, gen)
        loss = restoration_loss(model(x), t, cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        hist.step += 1
        hist.loss.append((hist.step, loss.item()))
        bar.update(1)
        if hist.step % cfg.eval_every == 0 or hist.step == cfg.steps:
            m = eval_all()
            hist.evals.append({"step": hist.step, **m})
            bar.set_postfix(loss=f"{loss.item():.4f}", psnr=f"{m['psnr']:.2f}")
        if clock() - last_save > 60.0:
            hist.train_s = clock() - start
            save_checkpoint(ws.restorer_checkpoint, model, opt, gen, hist, cfg)
            last_save = clock()
    bar.close()
    hist.train_s = clock() - start
    if hist.evals[-1]["step"] != hist.step:
        hist.evals.append({"step": hist.step, **eval_all()})
    save_checkpoint(ws.restorer_checkpoint, model, opt, gen, hist, cfg)
    return model.eval(), hist, held_sets


# Pictures ----------------------------------------------------------------------------------
def plot_history(hist: History, path: Path, grad: bool = False) -> None:
    """Loss curve (raw and smoothed) and held-out PSNR against steps, as a PNG (``grad``: the
    loss has the gradient term).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.6))
    if hist.loss:
        s, v = np.array(hist.loss).T
        a1.plot(s, v, lw=0.5, alpha=0.4, label="loss per step")
        k = max(1, len(v) // 50)
        if len(v) >= k:
            sm = np.convolve(v, np.ones(k) / k, mode="valid")
            a1.plot(s[k - 1:], sm, lw=1.5, label=f"moving mean ({k})")
        a1.set_yscale("log")
    a1.set_xlabel("step")
    a1.set_ylabel("Charbonnier + w (1 - SSIM)" + (" + w' grad" if grad else ""))
    a1.legend()
    a1.set_title("training loss")
    ev = hist.evals
    a2.plot([e["step"] for e in ev], [e["psnr"] for e in ev], "o-", ms=3, label="restored")
    if "input_psnr" in ev[0]:
        a2.axhline(ev[0]["input_psnr"], color="gray", ls="--", label="input (degraded)")
    real = [e for e in ev if "real_psnr" in e]
    if real:
        a2.plot([e["step"] for e in real], [e["real_psnr"] for e in real], "s-", ms=3,
                label="restored, pipeline pairs")
    if "real_input_psnr" in ev[0]:
        a2.axhline(ev[0]["real_input_psnr"], color="tab:orange", ls=":",
                   label="input, pipeline pairs")
    a2.set_xlabel("step")
    a2.set_ylabel("PSNR vs target (dB)")
    a2.set_title("held-out cities")
    a2.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def samples_picture(inputs: np.ndarray, restored: np.ndarray, targets: np.ndarray,
                    path: Path, n: int = 3) -> None:
    """Rows of input | restored | target for the first ``n`` held-out views.

    Args:
        inputs: (N, H, W, 3) float in [0, 1], degraded.
        restored: (N, H, W, 3) float in [0, 1], network output.
        targets: (N, H, W, 3) float in [0, 1], full-detail renders.
        path: PNG path.
        n: Rows.
    """
    rows = [np.concatenate([inputs[i], restored[i], targets[i]], axis=1)
            for i in range(min(n, len(inputs)))]
    save_image(path, np.concatenate(rows, axis=0))


# Whole run ---------------------------------------------------------------------------------
def onnx_metrics(onnx_path: Path, inputs: torch.Tensor, targets: torch.Tensor,
                 threads: int = 2) -> tuple[dict[str, float], np.ndarray, float]:
    """Held-out metrics of the exported model through onnxruntime.

    Returns:
        metrics, restored (N, H, W, 3) float32, seconds per megapixel.
    """
    from o2g_warp.restorer.runtime import Restorer

    r = Restorer(onnx_path, tile=0, threads=threads)
    x = inputs.permute(0, 2, 3, 1).numpy()
    t0 = time.perf_counter()
    out = r.restore(x)
    dt = time.perf_counter() - t0
    mpix = x.shape[0] * x.shape[1] * x.shape[2] / 1e6
    m = image_metrics(torch.from_numpy(out).permute(0, 3, 1, 2), targets)
    return m, out, dt / mpix


def run_training(cfg: RestorerConfig, ws: Workspace, quiet: bool = False,
                 timer: StepTimer = no_timer) -> dict[str, Any]:
    """Data, training, export, evaluation, pictures and model card of one run.

    Args:
        cfg: Stage config.
        ws: Run workspace (outputs under ``ws.restorer_dir``).
        quiet: No progress bars.
        timer: Times the named steps (:data:`o2g_warp.manifest.StepTimer`).

    Returns:
        The metrics written to ``metrics.json``.
    """
    from o2g_warp.export.onnx_export import export_onnx
    from o2g_warp.restorer.runtime import DEFAULT_MODEL

    t_all = time.perf_counter()
    from o2g_warp.restorer.pipeline_pairs import manifest_path, prepare_pipeline_pairs

    with timer("data"):
        train, held = prepare_data(cfg, ws, quiet)
        real_train, real_held = prepare_pipeline_pairs(cfg, ws.restorer_data_dir, quiet)
    with timer("train"):
        model, hist, ho = train_model(cfg, train, held, ws, quiet, real_train=real_train,
                                      real_held=real_held)
    spec = net_spec(cfg)
    with timer("export"):
        export_onnx(model, ws.restorer_onnx, exporter=cfg.exporter, opset=cfg.opset,  # type: ignore[arg-type]
                    align=2 ** spec.levels,
                    metadata={"o2g.spec": dataclasses.asdict(spec), "o2g.steps": hist.step})
    with timer("evaluate"):
        with torch.no_grad():
            torch_out = torch.cat([model(ho["inputs"][i:i + 4])
                                   for i in range(0, len(ho["inputs"]), 4)])
        m_onnx, restored, s_per_mp = onnx_metrics(ws.restorer_onnx, ho["inputs"], ho["targets"])
        max_diff = float(np.abs(restored - torch_out.permute(0, 2, 3, 1).numpy()).max())
        base = image_metrics(ho["inputs"], ho["targets"])
        plot_history(hist, ws.restorer_loss_png, grad=cfg.grad_weight > 0)
        samples_picture(ho["inputs"].permute(0, 2, 3, 1).numpy(), restored,
                        ho["targets"].permute(0, 2, 3, 1).numpy(), ws.restorer_samples_png)
        pipeline: dict[str, Any] | None = None
        if "real_inputs" in ho:
            m_real, restored_real, _ = onnx_metrics(ws.restorer_onnx, ho["real_inputs"],
                                                    ho["real_targets"])
            base_real = image_metrics(ho["real_inputs"], ho["real_targets"])
            samples_picture(ho["real_inputs"].permute(0, 2, 3, 1).numpy(), restored_real,
                            ho["real_targets"].permute(0, 2, 3, 1).numpy(),
                            ws.restorer_samples_png.with_name("samples_pipeline.png"))
            pipeline = {"n_views": len(ho["real_inputs"]),
                        "input_psnr": base_real["psnr"], "input_ssim": base_real["ssim"],
                        "restored_psnr": m_real["psnr"], "restored_ssim": m_real["ssim"],
                        "manifest": str(manifest_path(ws.restorer_data_dir))}
    train_seeds, held_seeds = city_seeds(cfg)
    h, w = train.target.shape[1:3]
    metrics: dict[str, Any] = {
        "heldout": {"n_views": len(held), "input_psnr": base["psnr"],
                    "input_ssim": base["ssim"], "restored_psnr": m_onnx["psnr"],
                    "restored_ssim": m_onnx["ssim"]},
        "heldout_pipeline": pipeline,
        "torch_vs_onnx_max_abs": max_diff,
        "data": {"train_pairs": len(train), "heldout_pairs": len(held),
                 "pipeline_train_pairs": len(real_train) if real_train is not None else 0,
                 "pipeline_heldout_pairs": len(real_held) if real_held is not None else 0,
                 "train_city_seeds": train_seeds, "heldout_city_seeds": held_seeds,
                 "image_size": [int(w), int(h)]},
        "model": {"parameters": count_parameters(model), "spec": dataclasses.asdict(spec),
                  "onnx_bytes": ws.restorer_onnx.stat().st_size, "exporter": cfg.exporter,
                  "opset": cfg.opset},
        "training": {"steps": hist.step, "train_s": round(hist.train_s, 1),
                     "threads": cfg.train_threads, "batch_size": cfg.batch_size,
                     "crop": cfg.crop, "budget_min": cfg.time_budget_min,
                     "final_loss": hist.loss[-1][1] if hist.loss else None},
        "onnx_s_per_megapixel_2threads": round(s_per_mp, 3),
        "wall_s": round(time.perf_counter() - t_all, 1),
        "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    write_json(ws.restorer_metrics, metrics)
    write_text(ws.restorer_model_card, model_card(cfg, metrics))
    if cfg.install:
        with atomic_path(DEFAULT_MODEL) as tmp:
            shutil.copyfile(ws.restorer_onnx, tmp)
        write_text(DEFAULT_MODEL.with_name("MODEL_CARD.md"), model_card(cfg, metrics))
        extra = ws.restorer_samples_png.with_name("samples_pipeline.png")
        for src in (ws.restorer_loss_png, ws.restorer_samples_png,
                    *([extra] if extra.is_file() and pipeline is not None else [])):
            with atomic_path(DEFAULT_MODEL.with_name(f"restorer_{src.name}")) as tmp:
                shutil.copyfile(src, tmp)
    return metrics


def _pipeline_card(cfg: RestorerConfig, m: dict[str, Any]) -> str:
    """The model card's part on pipeline pairs ('' without them)."""
    p = m.get("heldout_pipeline")
    if not p:
        return ""
    d = m["data"]
    return f"""
## Pipeline pairs
Besides the hand-made pairs, {d['pipeline_train_pairs']} training pairs from
{cfg.pipeline_cities} cities (seeds from {cfg.pipeline_seed_base}) run through the chain
itself (preset `{cfg.pipeline_preset}`: MVS, geometry, base texture): the base-textured mesh
rendered from the texture stage's pseudo drone poses, paired with the ground-truth render of
the same pose; {cfg.pipeline_fraction:g} of every batch. Data set manifest:
`{Path(p['manifest']).name}`.

Held-out pipeline city ({p['n_views']} pseudo views, through onnxruntime; pictures in
`samples_pipeline.png`, shipped as `restorer_samples_pipeline.png`: input | restored | truth):

| | PSNR (dB) | SSIM |
|---|---|---|
| base-textured render vs truth | {p['input_psnr']:.2f} | {p['input_ssim']:.4f} |
| restored vs truth | {p['restored_psnr']:.2f} | {p['restored_ssim']:.4f} |
"""


def _grad_card(cfg: RestorerConfig) -> str:
    """The model card's words on the gradient term ('' without it)."""
    if cfg.grad_weight <= 0:
        return ""
    return f" +\n{cfg.grad_weight:g} x (Charbonnier of the per-channel Sobel derivatives)"


def model_card(cfg: RestorerConfig, m: dict[str, Any]) -> str:
    """Markdown model card from a run's metrics."""
    ho, d, mo, tr = m["heldout"], m["data"], m["model"], m["training"]
    return f"""# Restorer model card

`restorer.onnx`: a compact, deterministic, single-step image restorer (one network
evaluation, no noise). It stands in for the paper's FLUX-Schnell restorer, whose weights
and scale are out of reach here, with the same contract.

## Contract
- Input `image`: float32, NCHW, RGB in [0, 1], dynamic batch, height and width.
- Output `restored`: float32, same shape, RGB in [0, 1].
- Metadata: `o2g.contract`, `o2g.align` = {2 ** len(mo['spec']['enc_blocks'])} (tile offsets
  the net is shift-equivariant for), `o2g.spec` (network shape), `o2g.steps`.
- Run it with `o2g_warp.restorer.runtime.Restorer` (onnxruntime CPU, tiling + overlap
  blending, batching). Any ONNX file with this contract can replace it.

## Network
NAFNet-style residual U-Net, `y = clamp(x + f(x), 0, 1)`: width {mo['spec']['width']},
encoder blocks {mo['spec']['enc_blocks']}, middle {mo['spec']['mid_blocks']}, decoder
{mo['spec']['dec_blocks']}; layer norm per pixel, depthwise 3x3 convs, gated activations; no
global pooling (so tiled and whole-image inference agree). {mo['parameters']:,} parameters,
{mo['onnx_bytes'] / 1e6:.2f} MB ONNX (opset {mo['opset']}, `{mo['exporter']}` exporter).

## Data
Procedural cities of the synthetic benchmark (`o2g_warp.synth`), seeds
{d['train_city_seeds'][0]}..{d['train_city_seeds'][-1]} for training and
{d['heldout_city_seeds']} held out: disjoint from every benchmark and test scene (seeds
below 10 000). Side {cfg.extent_m:g} m; oblique views at
{cfg.altitude_m[0]:g}-{cfg.altitude_m[1]:g} m (paper scale, multiplied by
{cfg.extent_m / cfg.reference_extent_m:g} for the city size), pitch
{cfg.pitch_deg[0]:g}-{cfg.pitch_deg[1]:g} deg, FOV {cfg.fov_deg:g} deg,
{d['image_size'][0]}x{d['image_size'][1]} px.
Target: full level-of-detail render. Input: reduced level-of-detail render, degraded on the
fly: blur (sigma {cfg.blur_sigma[0]:g}-{cfg.blur_sigma[1]:g} px) or down/up-sampling (x1-3),
smeared facades (vertical box {cfg.smear_len[0]}-{cfg.smear_len[1]} px, p = {cfg.smear_prob:g}),
seams (colour steps along lines, p = {cfg.seam_prob:g}), colour shift (gain/gamma
+-{cfg.color_shift:g}), noise (sigma <= {cfg.noise_sigma:g}).
Set size: {d['train_pairs']} training pairs, {d['heldout_pairs']} held-out pairs.

## Training
PyTorch CPU, AdamW (lr {cfg.lr:g}, cosine), Charbonnier (eps {cfg.charbonnier_eps:g}) +
{cfg.ssim_weight:g} x (1 - SSIM, kornia, window {cfg.ssim_window}){_grad_card(cfg)};
batch {tr['batch_size']} crops of {tr['crop']} px, horizontal flips. Intended budget: about
45 min on two cores. This run:
{tr['steps']} steps in {tr['train_s'] / 60:.1f} min on {tr['threads']} thread(s) (budget
{tr['budget_min']:g} min; the machine was shared with other jobs). Final loss
{tr['final_loss'] if tr['final_loss'] is None else round(tr['final_loss'], 5)}.

## Held-out evaluation ({ho['n_views']} views of unseen cities, through onnxruntime)
| | PSNR (dB) | SSIM |
|---|---|---|
| input (degraded) vs target | {ho['input_psnr']:.2f} | {ho['input_ssim']:.4f} |
| restored vs target | {ho['restored_psnr']:.2f} | {ho['restored_ssim']:.4f} |

{_pipeline_card(cfg, m)}
torch vs onnxruntime max abs difference on these views: {m['torch_vs_onnx_max_abs']:.2e}.
onnxruntime speed (2 threads, whole image): {m['onnx_s_per_megapixel_2threads']:.2f} s per
megapixel. Produced by `o2g train-restorer` on {m['finished']}.

## Reproduce
`o2g train-restorer -w RUN --preset PRESET [--config FILE] [--set key=value]` with the
resolved settings in the run's `restorer/manifest.json`; the shipped model's settings are in
`o2g_warp/models/restorer_train.toml`.

## Limits
A small model trained for minutes on synthetic renders: it sharpens and removes colour casts
and seams of the kind it saw, it does not hallucinate detail as a diffusion model would.
"""
