"""Paired data of the restorer: cameras, degradations against SciPy references, caches."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from restorer_util import facade_pairs
from scipy.ndimage import gaussian_filter1d, uniform_filter1d

from o2g_warp.cameras import PinholeCamera
from o2g_warp.errors import InputError
from o2g_warp.restorer.config import RestorerConfig
from o2g_warp.restorer.data import (
    PairSet,
    city_seeds,
    colour_transform,
    degrade,
    facade_mask,
    gaussian_blur,
    heldout_inputs,
    iter_city_caches,
    oblique_cameras,
    random_crops,
    render_key,
    smear_vertical,
)


def test_oblique_cameras_follow_the_paper_ranges() -> None:
    cfg = RestorerConfig(views_per_city=20, extent_m=200.0)
    cams = oblique_cameras(cfg, 10_001)
    assert len(cams) == 20
    scale = cfg.extent_m / cfg.reference_extent_m
    for c in cams:
        pitch = math.degrees(math.asin(-c.forward[2]))
        assert 45.0 - 1e-6 <= pitch <= 60.0 + 1e-6
        assert 400 * scale - 1e-6 <= c.center[2] <= 600 * scale + 1e-6
        # The optical axis meets the ground inside the central 60 % of the city.
        s = -c.center[2] / c.forward[2]
        hit = c.center + s * c.forward
        assert np.all(np.abs(hit[:2]) <= 0.3 * cfg.extent_m + 1e-6)
        assert abs(c.R[0, 2]) < 1e-9  # no roll: image x stays horizontal
    headings = [math.atan2(c.forward[1], c.forward[0]) for c in cams]
    assert np.ptp(headings) > 1.0
    again = oblique_cameras(cfg, 10_001)
    assert all(np.array_equal(a.t, b.t) for a, b in zip(cams, again, strict=True))
    assert not np.array_equal(cams[0].t, oblique_cameras(cfg, 10_002)[0].t)


def test_city_seeds_are_disjoint_from_benchmarks() -> None:
    train, held = city_seeds(RestorerConfig(n_cities=5, n_heldout_cities=2))
    assert train == list(range(10_000, 10_005)) and held == [10_005, 10_006]
    assert not set(train) & set(held)


def test_facade_mask() -> None:
    cam = PinholeCamera.look_at((0, -10, 10), (0, 0, 0), (0, 0, 1), 60, 4, 3)
    n = np.zeros((3, 4, 3), np.float32)
    n[..., 2] = 1.0  # roofs
    n[0, :2] = (0.0, -1.0, 0.0)  # a wall
    d = np.full((3, 4), 5.0, np.float32)
    d[0, 0] = np.inf  # sky
    m = facade_mask(n, d, cam)
    assert m.dtype == np.uint8 and m.sum() == 1 and m[0, 1] == 1


def test_gaussian_blur_matches_scipy() -> None:
    rng = np.random.default_rng(0)
    x = rng.random((2, 3, 30, 40)).astype(np.float32)
    sig = torch.tensor([0.8, 2.0])
    out = gaussian_blur(torch.from_numpy(x), sig, radius=8).numpy()
    for b, s in enumerate(sig.tolist()):
        ref = gaussian_filter1d(gaussian_filter1d(x[b], s, axis=1, mode="nearest", truncate=8 / s),
                                s, axis=2, mode="nearest", truncate=8 / s)
        assert np.abs(out[b] - ref).max() < 1e-5


def test_vertical_smear_matches_scipy_on_facades_only() -> None:
    rng = np.random.default_rng(1)
    x = rng.random((2, 3, 24, 20)).astype(np.float32)
    mask = np.zeros((2, 1, 24, 20), np.float32)
    mask[:, :, 5:15, 3:12] = 1.0
    lengths = torch.tensor([5, 9])
    out = smear_vertical(torch.from_numpy(x), torch.from_numpy(mask), lengths, lmax=11).numpy()
    for b, ln in enumerate(lengths.tolist()):
        ref = uniform_filter1d(x[b], ln, axis=1, mode="nearest")
        m = mask[b, 0] > 0
        assert np.abs(out[b][:, m] - ref[:, m]).max() < 1e-5
        assert np.array_equal(out[b][:, ~m], x[b][:, ~m])


def test_colour_transform_closed_form() -> None:
    x = torch.rand(2, 3, 5, 6)
    gain, bias, gamma = torch.rand(2, 3) + 0.5, torch.rand(2, 3) * 0.1, torch.rand(2, 1) + 0.5
    out = colour_transform(x, gain, bias, gamma)
    ref = x[1, 2] ** gamma[1, 0] * gain[1, 2] + bias[1, 2]
    assert torch.allclose(out[1, 2], ref, atol=1e-6)


def test_degrade_is_seeded_bounded_and_harmful() -> None:
    cfg = RestorerConfig()
    pairs = facade_pairs([0, 1, 2, 3], 48, 64)
    src = torch.from_numpy(pairs.source).permute(0, 3, 1, 2).float() / 255
    fac = torch.from_numpy(pairs.facade.astype(np.float32))[:, None]
    a = degrade(src, fac, cfg, torch.Generator().manual_seed(3))
    b = degrade(src, fac, cfg, torch.Generator().manual_seed(3))
    c = degrade(src, fac, cfg, torch.Generator().manual_seed(4))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert a.shape == src.shape and float(a.min()) >= 0 and float(a.max()) <= 1
    mse = ((a - src) ** 2).flatten(1).mean(1)
    assert torch.all(mse > 1e-5)
    with pytest.raises(ValueError, match="facade"):
        degrade(src, fac[:, :, :10], cfg, torch.Generator())


def test_random_crops_and_heldout() -> None:
    cfg = RestorerConfig(crop=32, batch_size=5, width=64, height=48)
    pairs = facade_pairs([0, 1, 2], 48, 64)
    x, t = random_crops(pairs, cfg, torch.Generator().manual_seed(0))
    assert x.shape == t.shape == (5, 3, 32, 32)
    # Targets are crops of the stored targets (possibly flipped).
    tgt = pairs.target
    found = 0
    for k in range(5):
        crop = (t[k].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        for img in tgt:
            for yy in range(17):
                for xx in range(33):
                    win = img[yy:yy + 32, xx:xx + 32]
                    if np.array_equal(win, crop) or np.array_equal(win[:, ::-1], crop):
                        found += 1
                        break
                else:
                    continue
                break
    assert found == 5
    hi, ht = heldout_inputs(pairs, cfg)
    hi2, _ = heldout_inputs(pairs, cfg)
    assert torch.equal(hi, hi2) and hi.shape == ht.shape == (3, 3, 48, 64)


def test_pairset_round_trip_and_errors(tmp_path: Path) -> None:
    ps = facade_pairs([0, 1], 16, 24)
    ps.save(tmp_path / "p.npz")
    back = PairSet.load(tmp_path / "p.npz")
    assert np.array_equal(back.target, ps.target) and np.array_equal(back.city, ps.city)
    assert len(PairSet.concat([ps, back])) == 4
    (tmp_path / "bad.npz").write_bytes(b"nope")
    with pytest.raises(InputError, match="unreadable pair cache"):
        PairSet.load(tmp_path / "bad.npz")
    np.savez(tmp_path / "shape.npz", target=ps.target, source=ps.source[:, :8],
             facade=ps.facade, city=ps.city)
    with pytest.raises(InputError, match="inconsistent"):
        PairSet.load(tmp_path / "shape.npz")


def test_cache_names_follow_render_settings(tmp_path: Path) -> None:
    a, b = RestorerConfig(), RestorerConfig(width=320)
    assert render_key(a) != render_key(b)
    assert render_key(a) == render_key(RestorerConfig(steps=1))  # training knobs do not count
    pa = dict(iter_city_caches(tmp_path, [10_000], a))[10_000]
    pb = dict(iter_city_caches(tmp_path, [10_000], b))[10_000]
    assert pa != pb and pa.parent == tmp_path


def test_render_pairs_with_the_synthetic_city() -> None:
    pytest.importorskip("o2g_warp.synth.render", reason="synthetic renderer not available")
    from o2g_warp.restorer.data import render_city_pairs

    cfg = RestorerConfig(views_per_city=2, width=64, height=48, crop=32, render_threads=1)
    ps = render_city_pairs(cfg, 10_000)
    assert ps.target.shape == ps.source.shape == (2, 48, 64, 3)
    assert ps.facade.shape == (2, 48, 64) and 0 < ps.facade.mean() < 1
    # Reduced detail differs from full detail, but shows the same scene.
    diff = np.abs(ps.target.astype(float) - ps.source.astype(float)).mean()
    assert 1.0 < diff < 60.0
