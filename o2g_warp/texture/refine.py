"""Iterative texture refinement with the restorer (supplement B.3, D.15).

Each round: render every pseudo drone view with the current texture, restore the renders
with the ONNX restorer (onnxruntime, deterministic and single-step), turn the restored images
into targets (:func:`make_target`: the restorer's change scaled by ``refine_strength``,
optionally with the render's low frequencies kept) and optimise the texture against them while
keeping the satellite views' loss. The pseudo views are shuffled within each round. Renders,
restored images and targets are written for inspection.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from o2g_warp import logs
from o2g_warp.atomic import save_image
from o2g_warp.texture import paint
from o2g_warp.texture.checkpoint import load_phase, phase_checkpoint, save_phase
from o2g_warp.texture.config import TextureConfig

__all__ = ["RefineResult", "RestorerLike", "RoundTargets", "make_target", "masked_lowpass",
           "refine", "round_settings", "set_targets"]


class RestorerLike(Protocol):
    """Anything with ``restore((N, H, W, 3) float32) -> same shape`` (the ONNX restorer)."""

    def restore(self, images: np.ndarray) -> np.ndarray:
        """Restore a batch of images."""
        ...


@dataclass
class RefineResult:
    """Outcome of :func:`refine`.

    Attributes:
        texture: (S, S, 3) float32 refined texture.
        gains: (N, 3) satellite gains after refinement.
        biases: (N, 3) satellite biases.
        losses: Loss per step, all rounds in order.
        rounds: Per round: mean |restored - render| and |target - render| over covered
            pixels, step time, wall time (over all parts of an interrupted run), whether it
            was resumed, and final loss.
    """

    texture: np.ndarray
    gains: np.ndarray
    biases: np.ndarray
    losses: list[float] = field(default_factory=list)
    rounds: list[dict[str, float]] = field(default_factory=list)


def _erode(mask: np.ndarray, px: int) -> np.ndarray:
    """``mask`` minus a ``px``-pixel band along its border with empty pixels (where the
    restorer sees the black background and its output is least trustworthy).
    """
    if px <= 0:
        return mask
    from scipy.ndimage import binary_erosion

    return np.asarray(binary_erosion(mask, iterations=px, border_value=1), bool)


def masked_lowpass(img: np.ndarray, mask: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian low-pass of ``img`` over the pixels of ``mask`` only (normalised convolution:
    empty pixels neither contribute nor dilute).

    Args:
        img: (H, W, C) float32 image.
        mask: (H, W) bool valid pixels.
        sigma_px: Gaussian standard deviation in pixels (> 0).

    Returns:
        (H, W, C) float32; 0 where no valid pixel is within reach of the kernel.
    """
    from scipy.ndimage import gaussian_filter

    m = mask.astype(np.float32)
    w = gaussian_filter(m, sigma_px, mode="constant")
    out = np.stack([gaussian_filter(img[..., c] * m, sigma_px, mode="constant")
                    for c in range(img.shape[2])], axis=-1)
    return (out / np.maximum(w, 1e-6)[..., None]).astype(np.float32)


def make_target(render: np.ndarray, restored: np.ndarray, mask: np.ndarray,
                strength: float = 1.0, lowfreq_sigma_px: float = 0.0) -> np.ndarray:
    """Refinement target of one pseudo view from its render and the restorer's output.

    ``target = render + strength * (A(restored) - render)`` over ``mask`` (0 elsewhere),
    with ``A(x) = x`` or, when ``lowfreq_sigma_px > 0``, ``A(x) = L(render) + x - L(x)``:
    the render's low frequencies (masked Gaussian ``L``) with the restored image's detail.

    Args:
        render: (H, W, 3) float32 render of the current texture.
        restored: (H, W, 3) float32 restorer output for it.
        mask: (H, W) bool pixels that see the mesh.
        strength: Fraction of the restorer's change kept (1 = the restored image itself).
        lowfreq_sigma_px: Low-frequency anchor width in pixels (0 = off).

    Returns:
        (H, W, 3) float32 target in [0, 1].
    """
    t = restored
    if lowfreq_sigma_px > 0 and mask.any():
        t = masked_lowpass(render, mask, lowfreq_sigma_px) + restored - masked_lowpass(
            restored, mask, lowfreq_sigma_px)
    t = render + strength * (t - render)
    return np.where(mask[..., None], np.clip(t, 0.0, 1.0), 0.0).astype(np.float32)


def render_views(texture: np.ndarray, views: Sequence[paint.PaintView],
                 threads: int = 2) -> list[np.ndarray]:
    """Render prepared views with identity colour, ``threads`` views at a time."""
    with ThreadPoolExecutor(max(1, threads)) as ex:
        return list(ex.map(lambda v: paint.render_view(texture, v), views))


SHEET_ROWS = 6
"""Pseudo views shown on a round's contact sheet."""


def contact_sheet(path: Path, rows: Sequence[tuple[np.ndarray, ...]],
                   max_rows: int = SHEET_ROWS) -> None:
    """Save rows of images side by side (render | restored | target), stacked vertically.

    At most ``max_rows`` rows are kept.
    """
    sel = list(rows)[:max_rows]
    if not sel:
        return
    tiles = [np.concatenate(list(r), axis=1) for r in sel]
    w = max(t.shape[1] for t in tiles)
    tiles = [np.pad(t, ((0, 4), (0, w - t.shape[1]), (0, 0)), constant_values=1.0)
             for t in tiles]
    save_image(path, np.concatenate(tiles, axis=0))


@dataclass
class RoundTargets:
    """What one round's targets changed, view by view (:func:`set_targets`).

    Attributes:
        diffs: Mean |restored - render| over covered pixels, per view.
        tdiffs: Mean |target - render|, per view.
        rows: (render, restored, target) of the first views, for the contact sheet.
    """

    diffs: list[float] = field(default_factory=list)
    tdiffs: list[float] = field(default_factory=list)
    rows: list[tuple[np.ndarray, ...]] = field(default_factory=list)


def set_targets(texture: np.ndarray, part: Sequence[paint.PaintView], restorer: RestorerLike,
                cfg: TextureConfig, k: int, out_dir: Path | None, stats: RoundTargets) -> None:
    """Render ``part`` with ``texture``, restore the renders and set each view's target and
    loss mask (:func:`make_target`, the mask eroded by ``cfg.refine_mask_erode_px``);
    renders, restored images and targets go to ``out_dir/round<k>/`` when given.
    """
    renders = render_views(texture, part, cfg.threads)
    restored = restorer.restore(np.stack(renders).astype(np.float32))
    for v, r, t in zip(part, renders, restored, strict=True):
        m = v.mask
        v.loss_mask = _erode(m, cfg.refine_mask_erode_px)
        t = np.where(m[..., None], t, 0.0).astype(np.float32)
        v.target = make_target(r, t, m, cfg.refine_strength, cfg.refine_lowfreq_sigma_px)
        stats.diffs.append(float(np.abs(t - r)[m].mean()) if m.any() else 0.0)
        stats.tdiffs.append(float(np.abs(v.target - r)[m].mean()) if m.any() else 0.0)
        if len(stats.rows) < SHEET_ROWS:
            stats.rows.append((r, t, v.target))
        if out_dir is not None:
            stem = Path(v.name).stem
            save_image(out_dir / f"round{k}" / f"{stem}_render.png", r)
            save_image(out_dir / f"round{k}" / f"{stem}_restored.png", t)
            save_image(out_dir / f"round{k}" / f"{stem}_target.png", v.target)


def round_settings(cfg: TextureConfig, k: int, seed_offset: int = 0,
                   threads: int | None = None) -> paint.OptimiseSettings:
    """Optimiser settings of refinement round ``k`` (seed ``cfg.seed + 1000 (k + 1)`` plus
    ``seed_offset``; ``threads`` defaults to ``cfg.threads``).
    """
    s = paint.OptimiseSettings.from_config(
        cfg, cfg.refine_steps, cfg.refine_lr,
        learn_gain=cfg.learns_gains and cfg.refine_sat_weight > 0,
        seed=cfg.seed + 1000 * (k + 1) + seed_offset,
        ssim_weight=cfg.refine_ssim_weight if cfg.refine_ssim_weight >= 0 else None)
    return s if threads is None else dataclasses.replace(s, threads=threads)


def refine(texture: np.ndarray, sat_views: Sequence[paint.PaintView],
           pseudo_views: Sequence[paint.PaintView], restorer: RestorerLike, cfg: TextureConfig,
           gains: np.ndarray, biases: np.ndarray, out_dir: Path | None = None,
           progress: bool = True, resume: tuple[Path, str] | None = None) -> RefineResult:
    """Render -> restore -> optimise, ``cfg.refine_iterations`` times.

    Args:
        texture: (S, S, 3) float32 base texture.
        sat_views: Satellite views (targets are the images, learnable gain/bias rows).
        pseudo_views: Pseudo drone views (targets are overwritten each round).
        restorer: The restorer (``restore`` on (N, H, W, 3) float32).
        cfg: Stage config (steps, weights, learning rates, threads).
        gains: (N, 3) satellite gains from the base optimisation.
        biases: (N, 3) satellite biases.
        out_dir: Where ``round<k>/<name>_render.png``, ``_restored.png`` (restorer output)
            and ``_target.png`` (what the loss uses) go (None: nowhere).
        progress: Progress bars on stderr.
        resume: ``(folder, key)``: each finished round is saved as ``round<k>.npz`` and
            the optimiser state inside a round as ``round<k>_ckpt.npz`` (every
            ``cfg.checkpoint_s`` seconds); rounds found there with this key are not run
            again (see :mod:`o2g_warp.texture.checkpoint`).

    Returns:
        The :class:`RefineResult`.
    """
    tex = np.asarray(texture, np.float32).copy()
    res = RefineResult(tex, gains.copy(), biases.copy())
    pviews = list(pseudo_views)
    for v in pviews:
        v.gain_index, v.weight = -1, 1.0
    sviews = list(sat_views)
    for v in sviews:
        v.weight = cfg.refine_sat_weight
    for k in range(cfg.refine_iterations):
        if resume is not None:
            done = load_phase(resume[0], f"round{k}", resume[1])
            if done is not None:
                res.texture, res.gains, res.biases = done["texture"], done["gains"], done["biases"]
                res.losses.extend(done["losses"])
                res.rounds.append({**done["info"], "resumed": True})
                continue
        stats = RoundTargets()
        # A few views at a time: at paper size (196 views of 1024^2) the renders and
        # restored images of a whole round would hold several GB at once.
        chunk = 4 * max(1, cfg.threads)
        bar = logs.progress(total=len(pviews), desc=f"refine {k + 1}: restore", unit="view",
                            enabled=progress, leave=False)
        for c0 in range(0, len(pviews), chunk):
            part = pviews[c0:c0 + chunk]
            set_targets(res.texture, part, restorer, cfg, k, out_dir, stats)
            bar.update(len(part))
        bar.close()
        if out_dir is not None:
            contact_sheet(out_dir / f"round{k}_sheet.png", stats.rows)
        diffs, tdiffs = stats.diffs, stats.tdiffs
        views = pviews + (sviews if cfg.refine_sat_weight > 0 else [])
        settings = round_settings(cfg, k)
        opt = paint.optimise(
            res.texture, views, settings, gains=res.gains, biases=res.biases,
            desc=f"refine {k + 1}", progress=progress,
            checkpoint=None if resume is None else phase_checkpoint(
                resume[0], f"round{k}", resume[1], cfg.checkpoint_s))
        res.texture, res.gains, res.biases = opt.texture, opt.gains, opt.biases
        res.losses.extend(opt.losses)
        res.rounds.append({"restore_change": float(np.mean(diffs)) if diffs else 0.0,
                           "target_change": float(np.mean(tdiffs)) if tdiffs else 0.0,
                           "step_s": opt.step_s, "wall_s": opt.wall_s,
                           "resumed": opt.resumed,
                           "final_loss": opt.losses[-1] if opt.losses else float("nan")})
        if resume is not None:
            save_phase(resume[0], f"round{k}", resume[1], res.texture, res.gains,
                       res.biases, opt.losses, res.rounds[-1])
    return res
