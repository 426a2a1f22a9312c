"""Gradient term of the restorer loss: Sobel derivatives, loss value, gradient, config key."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from restorer_util import facade_pairs

from o2g_warp import config as cfgmod
from o2g_warp.restorer import train as trainmod
from o2g_warp.restorer.config import RestorerConfig
from o2g_warp.restorer.train import (
    charbonnier,
    gradient_loss,
    image_gradients,
    restoration_loss,
)
from o2g_warp.workspace import Workspace


def sobel_reference(img: np.ndarray) -> np.ndarray:
    """Sobel derivatives by explicit shifts: (B, C, H, W) -> (B, C, 2, H - 2, W - 2)."""
    h, w = img.shape[2:]

    def at(dy: int, dx: int) -> np.ndarray:  # img[y + dy, x + dx] over the inner pixels
        return img[:, :, 1 + dy:h - 1 + dy, 1 + dx:w - 1 + dx]

    gx = (at(-1, 1) + 2 * at(0, 1) + at(1, 1) - at(-1, -1) - 2 * at(0, -1) - at(1, -1)) / 8
    gy = (at(1, -1) + 2 * at(1, 0) + at(1, 1) - at(-1, -1) - 2 * at(-1, 0) - at(-1, 1)) / 8
    return np.stack([gx, gy], axis=2)


def test_image_gradients_match_numpy_and_ramps() -> None:
    rng = np.random.default_rng(0)
    img = rng.random((2, 3, 7, 9))
    got = image_gradients(torch.from_numpy(img)).numpy()
    assert got.shape == (2, 3, 2, 5, 7)
    np.testing.assert_allclose(got, sobel_reference(img), rtol=0, atol=1e-12)
    # A ramp of 0.1 per column, 0.03 per row: derivatives 0.1 and 0.03 everywhere.
    yy, xx = np.mgrid[0:6, 0:8].astype(np.float64)
    ramp = torch.from_numpy((0.1 * xx + 0.03 * yy)[None, None])
    g = image_gradients(ramp)
    assert torch.allclose(g[0, 0, 0], torch.full((4, 6), 0.1, dtype=torch.float64))
    assert torch.allclose(g[0, 0, 1], torch.full((4, 6), 0.03, dtype=torch.float64))


def test_gradient_loss_matches_numpy_reference() -> None:
    rng = np.random.default_rng(1)
    p, t = rng.random((2, 3, 8, 6)), rng.random((2, 3, 8, 6))
    eps = 1e-2
    d = sobel_reference(p) - sobel_reference(t)
    want = float(np.mean(np.sqrt(d**2 + eps**2) - eps))
    got = float(gradient_loss(torch.from_numpy(p), torch.from_numpy(t), eps))
    assert got == pytest.approx(want, rel=1e-12)
    # Zero for the truth and for a constant offset (no edge is missed), not for a blur.
    tt = torch.from_numpy(t)
    assert float(gradient_loss(tt, tt, eps)) == 0.0
    assert float(gradient_loss(tt + 0.2, tt, eps)) < 1e-12
    blurred = torch.nn.functional.avg_pool2d(tt, 3, stride=1, padding=1,
                                             count_include_pad=False)
    assert float(gradient_loss(blurred, tt, eps)) > 0.01


def test_gradient_loss_gradcheck() -> None:
    gen = torch.Generator().manual_seed(2)
    t = torch.rand(1, 3, 6, 7, dtype=torch.float64, generator=gen)
    p = (t + 0.1 * torch.rand(1, 3, 6, 7, dtype=torch.float64, generator=gen)
         ).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda q: gradient_loss(q, t, 1e-2), (p,), eps=1e-6,
                                    atol=1e-7)
    cfg = RestorerConfig(ssim_weight=0.3, ssim_window=3, grad_weight=0.7)
    assert torch.autograd.gradcheck(lambda q: restoration_loss(q, t, cfg), (p,), eps=1e-6,
                                    atol=1e-6)


def test_bad_shapes_are_named() -> None:
    with pytest.raises(ValueError, match=r"\(1, 3, 2, 5\)"):
        image_gradients(torch.zeros(1, 3, 2, 5))
    with pytest.raises(ValueError, match=r"\(3, 4, 4\)"):
        image_gradients(torch.zeros(3, 4, 4))
    with pytest.raises(ValueError, match="differ"):
        gradient_loss(torch.zeros(1, 3, 4, 4), torch.zeros(1, 3, 4, 5), 1e-3)


def test_grad_weight_reaches_the_loss() -> None:
    cfg = cfgmod.resolve("train-restorer", "demo", overrides=["grad_weight=0.5"])
    assert cfg.grad_weight == 0.5
    assert cfgmod.resolve("train-restorer", "demo").grad_weight == 0.0
    gen = torch.Generator().manual_seed(3)
    t = torch.rand(2, 3, 16, 16, generator=gen)
    p = torch.rand(2, 3, 16, 16, generator=gen)
    off = dataclasses.replace(cfg, grad_weight=0.0)
    want = restoration_loss(p, t, off) + 0.5 * gradient_loss(p, t, cfg.charbonnier_eps)
    assert torch.allclose(restoration_loss(p, t, cfg), want)
    # Weight 0 (the shipped recipe) is the loss of before: no gradient term at all.
    no_ssim = dataclasses.replace(off, ssim_weight=0.0)
    assert torch.equal(restoration_loss(p, t, no_ssim), charbonnier(p, t, cfg.charbonnier_eps))
    with pytest.raises(ValueError, match="grad_weight"):
        RestorerConfig(grad_weight=-0.1)


def test_training_loop_uses_the_configured_weight(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[float] = []
    real = trainmod.gradient_loss

    def spy(pred: torch.Tensor, target: torch.Tensor, eps: float) -> torch.Tensor:
        seen.append(eps)
        return real(pred, target, eps)

    monkeypatch.setattr(trainmod, "gradient_loss", spy)
    base = cfgmod.resolve("train-restorer", "test", overrides=["grad_weight=0.25"])
    cfg = dataclasses.replace(base, steps=2, time_budget_min=0.0, eval_every=10, crop=32,
                              batch_size=2, warmup_steps=1)
    pairs = facade_pairs([0, 1], 48, 64)
    trainmod.train_model(cfg, pairs, pairs, Workspace(tmp_path), quiet=True)
    assert seen == [cfg.charbonnier_eps] * 2
