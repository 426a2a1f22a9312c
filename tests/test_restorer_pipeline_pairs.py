"""Restorer pairs from the pipeline: a city through the chain, its pseudo views vs the truth."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from o2g_warp.manifest import file_digest
from o2g_warp.restorer import pipeline_pairs as pp
from o2g_warp.restorer.config import RestorerConfig
from o2g_warp.restorer.data import PairSet
from o2g_warp.restorer.train import _batch
from o2g_warp.workspace import Workspace

CFG = RestorerConfig(pipeline_cities=1, pipeline_heldout_cities=0, pipeline_preset="test",
                     pipeline_seed_base=10_100, render_threads=2)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("pipeline_pairs")
    train, held = pp.prepare_pipeline_pairs(CFG, d, quiet=True)
    assert held is None
    return d, train


def test_pairs_are_the_pseudo_views_of_the_base_texture_and_the_truth(data_dir):
    d, train = data_dir
    ws = Workspace(pp.city_workspace(d, 10_100))
    tex = json.loads(ws.manifest("texture").read_text())["config"]
    assert tex["refine_iterations"] == 0  # the base texture only
    n, h, w, _ = train.target.shape
    assert n == tex["pseudo_max_views"] and (w, h) == (tex["pseudo_width"],
                                                      tex["pseudo_height"])
    assert train.source.shape == train.target.shape and set(train.city) == {10_100}
    # black where the mesh is not seen, in both images alike
    dark_s = train.source.max(-1) == 0
    dark_t = train.target.max(-1) == 0
    assert (dark_s != dark_t).mean() < 0.01
    seen = ~dark_s
    assert seen.mean() > 0.1
    # the base-textured render resembles the truth without being it
    s = train.source[seen].astype(np.float64)
    t = train.target[seen].astype(np.float64)
    mse = np.mean((s - t) ** 2)
    psnr = 10 * np.log10(255.0**2 / mse)
    assert 10.0 < psnr < 35.0
    # and each render pairs with the truth of its own pose: closer to it than to the others
    src = train.source.astype(np.float64)
    tgt = train.target.astype(np.float64)
    own = np.mean([np.mean((src[i] - tgt[i]) ** 2) for i in range(n)])
    other = np.mean([np.mean((src[i] - tgt[j]) ** 2) for i in range(n) for j in range(n)
                     if i != j])
    assert own < 0.8 * other


def test_manifest_names_every_file_and_a_rerun_reuses_the_cache(data_dir, monkeypatch):
    d, train = data_dir
    man = json.loads(pp.manifest_path(d).read_text())
    assert man["version"] == pp.DATASET_VERSION and man["preset"] == "test"
    assert man["overrides"] == ["texture.refine_iterations=0"]
    (city,) = man["cities"]
    f = d / city["file"]
    assert city["pairs"] == len(train) and city["sha256"] == file_digest(f)

    def no_chain(*a, **k):
        raise AssertionError("the chain ran again")

    monkeypatch.setattr(pp, "run_city_chain", no_chain)
    again, _ = pp.prepare_pipeline_pairs(CFG, d, quiet=True)
    assert np.array_equal(again.source, train.source)
    # another chain setting is another data set: it does not reuse this cache
    other = dataclasses.replace(CFG, pipeline_sets=("texture.sat_steps=5",))
    assert pp.cache_path(d, 10_100, other) != pp.cache_path(d, 10_100, CFG)
    with pytest.raises(AssertionError, match="ran again"):
        pp.prepare_pipeline_pairs(other, d, quiet=True)


def test_batches_mix_pipeline_crops_undegraded(data_dir):
    _, real = data_dir
    cfg = dataclasses.replace(CFG, crop=32, batch_size=8, pipeline_fraction=0.5)
    rng = np.random.default_rng(0)
    lod = PairSet(rng.integers(0, 255, (3, 64, 64, 3), dtype=np.uint8),
                  rng.integers(0, 255, (3, 64, 64, 3), dtype=np.uint8),
                  np.zeros((3, 64, 64), np.uint8), np.zeros(3, np.int64))
    x, t = _batch(cfg, lod, real, torch.Generator().manual_seed(0))
    assert x.shape == t.shape == (8, 3, 32, 32)
    # the last half are pipeline crops, passed through as rendered: each input crop is a
    # crop of a pipeline source (up to a horizontal flip)
    src = torch.from_numpy(real.source).permute(0, 3, 1, 2).float() / 255.0
    for k in range(4, 8):
        crop = x[k]
        hit = False
        for img in src:
            for cand in (crop, crop.flip(-1)):
                win = img.unfold(1, 32, 1).unfold(2, 32, 1)  # (3, H', W', 32, 32)
                diff = (win - cand[:, None, None]).abs().amax(dim=(0, 3, 4))
                if float(diff.min()) < 1e-6:
                    hit = True
                    break
            if hit:
                break
        assert hit, f"crop {k} is not an undegraded pipeline crop"
    with pytest.raises(ValueError, match="pipeline_fraction"):
        RestorerConfig(pipeline_fraction=1.5)
    with pytest.raises(ValueError, match=r"STAGE\.KEY=VALUE"):
        RestorerConfig(pipeline_sets=("steps=3",))


def test_render_pairs_names_what_is_missing_or_unreadable(tmp_path):
    from o2g_warp.errors import InputError

    ws = Workspace(tmp_path / "city")
    with pytest.raises(InputError, match="run the chain") as e:
        pp.render_pairs(ws)
    assert str(ws.texture_base_image) in str(e.value)
    for p in (ws.texture_base_image, ws.geometry_atlas):
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"")
    ws.manifest("synth").parent.mkdir(parents=True, exist_ok=True)
    ws.manifest("synth").write_text("{ not json")
    with pytest.raises(InputError, match="unreadable") as e:
        pp.render_pairs(ws)
    assert str(ws.manifest("synth")) in str(e.value)


def test_the_truth_is_rendered_from_the_city_the_chain_built(data_dir, tmp_path, monkeypatch):
    """Scales and style of the city's synth run reach the ground-truth render."""
    import shutil

    from o2g_warp.synth import city as city_mod

    d, _ = data_dir
    root = tmp_path / "ws"
    shutil.copytree(pp.city_workspace(d, 10_100), root)
    ws = Workspace(root)
    man = json.loads(ws.manifest("synth").read_text())
    man["config"].update(block_scale=2.0, lot_scale=3.0, style="traditional")
    ws.manifest("synth").write_text(json.dumps(man))
    seen: dict[str, tuple] = {}

    def record(*args, **kwargs):
        seen["args"] = args
        raise RuntimeError("recorded")

    monkeypatch.setattr(city_mod, "generate_city", record)
    with pytest.raises(RuntimeError, match="recorded"):
        pp.render_pairs(ws, threads=1)
    assert seen["args"] == (10_100, man["config"]["extent_m"], "full", 2.0, 3.0, "traditional")


def test_a_style_family_is_its_own_data_set():
    styled = dataclasses.replace(CFG, style="modern")
    assert "synth.style=modern" in pp.chain_overrides(styled, 10_100)
    assert "synth.style=modern" not in " ".join(pp.chain_overrides(CFG, 10_100))
    assert pp.settings_key(styled) != pp.settings_key(CFG)
    assert pp.city_workspace(Path("d"), 1, "modern") != pp.city_workspace(Path("d"), 1)
    with pytest.raises(ValueError, match="style"):
        RestorerConfig(style="gothic")
