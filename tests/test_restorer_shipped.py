"""The shipped restorer on freshly rendered held-out pairs: restored beats input."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from restorer_util import smooth_image  # noqa: F401  (sets one torch thread)

from o2g_warp import config as cfgmod
from o2g_warp.export.onnx_export import read_metadata
from o2g_warp.restorer.runtime import DEFAULT_MODEL, Restorer

TRAIN_TOML = DEFAULT_MODEL.with_name("restorer_train.toml")


def test_shipped_model_beats_input_on_heldout_city() -> None:
    pytest.importorskip("o2g_warp.synth.render", reason="synthetic renderer not available")
    if not TRAIN_TOML.is_file():
        pytest.skip(f"no training settings beside the shipped model ({TRAIN_TOML})")
    if "o2g.spec" not in read_metadata(DEFAULT_MODEL):
        pytest.skip("shipped model is not a trained restorer")
    import dataclasses

    from o2g_warp.restorer.data import PairSet, city_seeds, heldout_inputs, render_city_pairs
    from o2g_warp.restorer.train import image_metrics

    cfg = cfgmod.resolve("train-restorer", "demo", str(TRAIN_TOML))
    _, held = city_seeds(cfg)
    # Four views of an unseen city (not even the held-out cities of training).
    small = dataclasses.replace(cfg, views_per_city=4, render_threads=1)
    pairs: PairSet = render_city_pairs(small, held[-1] + 1)
    x, t = heldout_inputs(pairs, cfg, seed=777)
    out = Restorer(tile=0, threads=1).restore(x.permute(0, 2, 3, 1).numpy())
    restored = torch.from_numpy(out).permute(0, 3, 1, 2)
    before, after = image_metrics(x, t), image_metrics(restored, t)
    assert after["psnr"] > before["psnr"] + 0.2
    assert after["ssim"] > before["ssim"]
    assert np.isfinite(out).all()
