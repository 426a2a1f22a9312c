"""``o2g train-dsmnet`` end to end on the test preset: cities, training, export, skip, resume."""

from __future__ import annotations

import json

import numpy as np
import pytest

from o2g_warp import config as cfgmod
from o2g_warp.cli import main
from o2g_warp.dsmnet.data import load_pair
from o2g_warp.dsmnet.run import city_workspace
from o2g_warp.dsmnet.runtime import HeightRefiner
from o2g_warp.errors import ConfigError


def test_train_dsmnet_runs_skips_and_resumes(tmp_path, capsys):
    root = tmp_path / "run"
    assert main(["train-dsmnet", "-w", str(root), "--preset", "test", "-q"]) == 0
    out = root / "dsmnet"
    m = json.loads((out / "metrics.json").read_text())
    assert m["training"]["steps"] == 4 and m["training"]["train_seeds"] == [20000]
    assert m["heldout"]["seeds"] == [20001] and np.isfinite(m["heldout"]["refined_mae_m"])
    for name in ("DSMNET_CARD.md", "loss_curve.png", "samples.png", "checkpoint.pt"):
        assert (out / name).stat().st_size > 100
    refiner = HeightRefiner(out / "dsmnet.onnx", threads=1)
    assert refiner.metadata["o2g.cell_m"] == "0.5"
    pair = load_pair(city_workspace(root, 20001))
    assert refiner.predict(pair.x).shape == pair.target.shape
    capsys.readouterr()
    assert main(["train-dsmnet", "-w", str(root), "--preset", "test", "-q"]) == 0
    assert "up to date" in capsys.readouterr().err
    # More steps with the same network: training resumes at step 4 from the checkpoint.
    assert main(["train-dsmnet", "-w", str(root), "--preset", "test", "-q", "--set",
                 "steps=6"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["training"]["steps"] == 6 and m["training"]["resumed_at"] == 4
    assert [h["step"] for h in m["history"]] == [2, 4, 6]


def test_train_dsmnet_refuses_benchmark_seeds():
    with pytest.raises(ConfigError, match="seed_base"):
        cfgmod.resolve("train-dsmnet", "test", overrides=["seed_base=0"])


def test_train_dsmnet_city_variants_cycle_and_refuse_bad_entries():
    cfg = cfgmod.resolve("train-dsmnet", "demo", overrides=[])
    first = cfg.seed_base
    assert cfg.city_overrides(first) == []  # the preset's own capture
    assert "synth.lot_scale=3" in cfg.city_overrides(first + 2)
    assert cfg.city_overrides(first + 3) == cfg.city_overrides(first)
    with pytest.raises(ConfigError, match="not KEY=VALUE"):
        cfgmod.resolve("train-dsmnet", "test", overrides=['city_variants=["synth.seed"]'])


def test_refiner_clamp_share_and_city_scales_refuse_bad_values():
    with pytest.raises(ConfigError, match="dsm_refine_band_share"):
        cfgmod.resolve("mvs", "test", overrides=["dsm_refine_band_share=1.5"])
    with pytest.raises(ConfigError, match="lot_scale"):
        cfgmod.resolve("synth", "test", overrides=["lot_scale=0"])
