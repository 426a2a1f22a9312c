"""Restorer training: losses, schedule, loop, checkpoints, the whole stage and its outputs."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from restorer_util import facade_pairs

from o2g_warp import config as cfgmod
from o2g_warp.restorer.config import RestorerConfig
from o2g_warp.restorer.data import city_seeds, iter_city_caches
from o2g_warp.restorer.train import (
    History,
    charbonnier,
    image_metrics,
    load_checkpoint,
    lr_at,
    restoration_loss,
    train_model,
)
from o2g_warp.workspace import Workspace


def tiny_cfg(**kw: object) -> RestorerConfig:
    base = cfgmod.resolve("train-restorer", "test")
    return dataclasses.replace(base, **kw)


def test_charbonnier_value_and_gradient() -> None:
    p = torch.rand(2, 3, 4, 5, dtype=torch.float64, requires_grad=True)
    t = torch.rand(2, 3, 4, 5, dtype=torch.float64)
    eps = 1e-2
    loss = charbonnier(p, t, eps)
    d = p - t
    assert torch.allclose(loss, (torch.sqrt(d**2 + eps**2) - eps).mean())
    loss.backward()
    assert torch.allclose(p.grad, d / torch.sqrt(d**2 + eps**2) / d.numel())
    assert float(charbonnier(t, t, eps)) == 0.0


def test_restoration_loss_gradient_finite_differences() -> None:
    cfg = RestorerConfig(ssim_weight=0.5, ssim_window=3)
    t = torch.rand(1, 3, 6, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    p = (t + 0.1 * torch.rand(1, 3, 6, 6, dtype=torch.float64)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda q: restoration_loss(q, t, cfg), (p,), eps=1e-6,
                                    atol=1e-6)
    assert float(restoration_loss(t, t, cfg)) < 1e-9


def test_image_metrics() -> None:
    t = torch.rand(2, 3, 32, 32)
    m = image_metrics(t, t)
    assert m["psnr"] > 90 and abs(m["ssim"] - 1.0) < 1e-5
    noisy = (t + 0.1).clamp(0, 1)
    mse = float(((noisy - t) ** 2).flatten(1).mean(1)[0])
    m2 = image_metrics(noisy[:1], t[:1])
    assert abs(m2["psnr"] - 10 * np.log10(1 / mse)) < 1e-3 and m2["ssim"] < 1.0


def test_lr_schedule() -> None:
    cfg = RestorerConfig(lr=1e-3, warmup_steps=10, steps=110)
    assert lr_at(0, cfg) == pytest.approx(1e-4)
    assert lr_at(9, cfg) == pytest.approx(1e-3)
    assert lr_at(10, cfg) == pytest.approx(1e-3)
    assert lr_at(60, cfg) == pytest.approx(0.505e-3)
    assert lr_at(110, cfg) == pytest.approx(1e-5)
    # The time budget anneals too: half the budget used = half-way down the cosine.
    assert lr_at(20, cfg, elapsed_frac=0.5) == pytest.approx(0.505e-3)
    assert lr_at(20, cfg, elapsed_frac=2.0) == pytest.approx(1e-5)


def test_training_lowers_the_loss_and_resumes(tmp_path: Path) -> None:
    cfg = tiny_cfg(steps=40, time_budget_min=0.0, eval_every=20, crop=32, batch_size=4,
                   lr=3e-3, warmup_steps=5)
    train = facade_pairs(list(range(6)), 48, 64)
    held = facade_pairs([100, 101], 48, 64, city=10_001)
    ws = Workspace(tmp_path)
    _model, hist, ho = train_model(cfg, train, held, ws, quiet=True)
    assert hist.step == 40 and len(hist.loss) == 40
    first = np.mean([v for _, v in hist.loss[:8]])
    last = np.mean([v for _, v in hist.loss[-8:]])
    assert last < 0.8 * first
    assert [e["step"] for e in hist.evals] == [0, 20, 40]
    assert hist.evals[-1]["psnr"] > hist.evals[0]["psnr"]
    assert ws.restorer_checkpoint.is_file()
    # Resuming with a higher step count continues from step 40.
    more = dataclasses.replace(cfg, steps=45)
    _, hist2, _ = train_model(more, train, held, ws, quiet=True)
    assert hist2.step == 45 and hist2.loss[:40] == hist.loss
    # Another config does not resume from this checkpoint.
    other = dataclasses.replace(cfg, lr=1e-3)
    m = torch.nn.Linear(1, 1)
    assert load_checkpoint(ws.restorer_checkpoint, m, torch.optim.SGD(m.parameters(), 0.1),
                           torch.Generator(), other) is None
    assert isinstance(hist, History) and ho["inputs"].shape == (2, 3, 48, 64)


def _fill_cache(ws: Workspace, cfg: RestorerConfig) -> None:
    train, held = city_seeds(cfg)
    for k, (seed, path) in enumerate(iter_city_caches(ws.restorer_data_dir, train + held, cfg)):
        facade_pairs([2 * k, 2 * k + 1][: cfg.views_per_city], cfg.height, cfg.width,
                     city=seed).save(path)


def test_stage_end_to_end_from_cached_pairs(tmp_path: Path) -> None:
    from o2g_warp.cli import main

    ws = Workspace(tmp_path / "run")
    cfg = tiny_cfg()
    _fill_cache(ws, cfg)
    assert main(["train-restorer", "-w", str(ws.root), "--preset", "test", "-q"]) == 0
    for p in (ws.restorer_onnx, ws.restorer_metrics, ws.restorer_model_card,
              ws.restorer_loss_png, ws.restorer_samples_png, ws.restorer_dir / "manifest.json"):
        assert p.is_file(), p
    metrics = json.loads(ws.restorer_metrics.read_text())
    assert metrics["torch_vs_onnx_max_abs"] < 1e-4
    assert metrics["data"]["train_pairs"] == 2 and metrics["training"]["steps"] == 6
    card = ws.restorer_model_card.read_text()
    assert f"{metrics['heldout']['restored_psnr']:.2f}" in card and "float32" in card
    assert ws.restorer_loss_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from o2g_warp.restorer.runtime import Restorer

    out = Restorer(ws.restorer_onnx, tile=0).restore(np.full((20, 24, 3), 0.5, np.float32))
    assert out.shape == (20, 24, 3)
    # A second run with the same config is skipped and leaves the outputs alone.
    stamp = ws.restorer_onnx.stat().st_mtime_ns
    assert main(["train-restorer", "-w", str(ws.root), "--preset", "test", "-q"]) == 0
    assert ws.restorer_onnx.stat().st_mtime_ns == stamp


def test_config_validation() -> None:
    from o2g_warp.errors import ConfigError

    with pytest.raises(ConfigError, match="crop"):
        cfgmod.resolve("train-restorer", "test", overrides=["crop=500"])
    with pytest.raises(ConfigError, match="exporter"):
        cfgmod.resolve("train-restorer", "test", overrides=["exporter=tf"])
    for preset in cfgmod.presets():
        assert isinstance(cfgmod.resolve("train-restorer", preset), RestorerConfig)
