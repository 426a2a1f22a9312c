"""The learned DSM refiner: feature grids against loop references, the network's identity
start, ONNX export and tiled inference against PyTorch, the grid cloud's normals against
the closed form, training that lowers its loss and resumes bit for bit, and the model file
contract."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from o2g_warp.dsmnet.data import Pair, make_pair, random_crops
from o2g_warp.dsmnet.features import (
    CHANNELS,
    HEIGHT_SCALE_M,
    GridSpec,
    cloud_features,
    ground_surface,
)
from o2g_warp.dsmnet.model import HeightNetSpec, build_model
from o2g_warp.dsmnet.runtime import HeightRefiner, grid_cloud
from o2g_warp.dsmnet.train import TrainSettings, export_model, train
from o2g_warp.errors import InputError

SMALL = HeightNetSpec(width=4, enc_blocks=(1, 1), mid_blocks=1, dec_blocks=(1, 1))


def _cloud(rng: np.random.Generator, n: int = 400) -> tuple[np.ndarray, np.ndarray]:
    xyz = np.column_stack([rng.uniform(0, 6, n), rng.uniform(0, 5, n), rng.normal(3, 2, n)])
    xyz[:40, :2] = rng.uniform(0, 1, (40, 2))  # the cell at row 4, column 0 is crowded
    keep = ~((xyz[:, 0] > 4) & (xyz[:, 1] > 3))  # and a corner stays empty
    return xyz[keep], rng.integers(0, 256, (int(keep.sum()), 3)).astype(np.uint8)


def test_features_match_a_loop_reference() -> None:
    rng = np.random.default_rng(3)
    xyz, rgb = _cloud(rng)
    grid = GridSpec.over((0.0, 0.0, 6.0, 5.0), 1.0)
    f = cloud_features(xyz, rgb, grid)
    assert f.x.shape == (len(CHANNELS), 5, 6)
    zmax = np.full((5, 6), np.nan)
    zmin = np.full((5, 6), np.nan)
    zmean = np.full((5, 6), np.nan)
    count = np.zeros((5, 6))
    top = np.zeros((5, 6, 3))
    for r in range(5):
        for c in range(6):
            inside = ((xyz[:, 0] >= c) & (xyz[:, 0] < c + 1)
                      & (xyz[:, 1] <= 5 - r) & (xyz[:, 1] > 4 - r))
            if inside.any():
                z = xyz[inside, 2]
                zmax[r, c], zmin[r, c], zmean[r, c] = z.max(), z.min(), z.mean()
                count[r, c] = inside.sum()
                top[r, c] = rgb[inside][np.argmax(z)] / 255.0
    filled = count > 0
    assert np.array_equal(f.filled, filled)
    assert not filled.all() and filled.sum() > 20
    g = f.ground
    np.testing.assert_allclose(f.base[filled], zmax[filled])
    np.testing.assert_allclose(f.x[0][filled], ((zmax - g) / HEIGHT_SCALE_M)[filled], atol=1e-6)
    np.testing.assert_allclose(f.x[1][filled], ((zmin - g) / HEIGHT_SCALE_M)[filled], atol=1e-6)
    np.testing.assert_allclose(f.x[2][filled], ((zmean - g) / HEIGHT_SCALE_M)[filled],
                               atol=1e-6)
    np.testing.assert_allclose(f.x[3], filled.astype(np.float32))
    np.testing.assert_allclose(f.x[4], np.log1p(count) / 3.0, atol=1e-6)
    assert f.colours is not None
    np.testing.assert_array_equal(f.colours.reshape(5, 6, 3)[filled],
                                  np.round(top[filled] * 255).astype(np.uint8))
    # Colour channels are standardised over the filled cells.
    for k in range(5, 8):
        assert abs(f.x[k][filled].mean()) < 1e-5
    # An empty cell carries its nearest filled cell's values.
    rr, cc = np.nonzero(~filled)
    fr, fc = np.nonzero(filled)
    for r, c in zip(rr, cc, strict=True):
        d = (fr - r) ** 2 + (fc - c) ** 2
        nearest = d == d.min()
        assert any(np.isclose(f.base[r, c], zmax[a, b])
                   for a, b in zip(fr[nearest], fc[nearest], strict=True))


def test_features_refuse_a_cloud_off_the_grid() -> None:
    with pytest.raises(ValueError, match="no point"):
        cloud_features(np.array([[100.0, 100.0, 0.0]]), None, GridSpec.over((0, 0, 4, 4), 1))


def test_ground_surface_ignores_buildings() -> None:
    z = np.full((200, 200), 12.0)
    z[40:80, 40:90] += 20.0  # a 20 m x 25 m block, 20 m high, on 0.5 m cells
    z[120:150, 100:130] += 9.0
    g = ground_surface(z, 0.5)
    np.testing.assert_allclose(g, 12.0, atol=1e-6)
    # A 2 % slope (a steep street) is followed, a little low (a low percentile), by the same
    # offset everywhere away from the borders.
    slope = 12.0 + 0.01 * np.arange(200)[None, :] * np.ones((200, 1))
    off = (ground_surface(slope, 0.5) - slope)[:, 50:-50]
    assert -0.5 < off.min() and off.max() < 0.0 and np.ptp(off) < 0.1


def test_untrained_net_returns_its_input_dsm() -> None:
    model = build_model(SMALL)
    x = torch.randn(2, len(CHANNELS), 21, 19)
    with torch.no_grad():
        y = model(x)
    assert y.shape == (2, 1, 21, 19)
    torch.testing.assert_close(y, x[:, :1])


def _perturbed(seed: int = 0) -> torch.nn.Module:
    model = build_model(SMALL)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=g))
    return model.eval()


def test_onnx_export_and_tiled_inference_match_pytorch(tmp_path: Path) -> None:
    model = _perturbed()
    path = export_model(model, tmp_path / "h.onnx", {"o2g.cell_m": "0.5"})
    rng = np.random.default_rng(0)
    x = rng.normal(size=(len(CHANNELS), 70, 53)).astype(np.float32)
    # The runtime pads a grid to the alignment by repeating its edges, then crops.
    a = SMALL.align
    xp = np.pad(x, ((0, 0), (0, -70 % a), (0, -53 % a)), mode="edge")
    with torch.no_grad():
        ref = model(torch.from_numpy(xp[None]))[0, 0].numpy()[:70, :53]
    whole = HeightRefiner(path, tile=512, overlap=16, threads=1)
    assert whole.metadata["o2g.cell_m"] == "0.5"
    assert whole.align == SMALL.align
    np.testing.assert_allclose(whole.predict(x), ref, atol=1e-4)
    tiled = HeightRefiner(path, tile=48, overlap=24, threads=1)
    out = tiled.predict(x)
    # Tiles see less context near their borders; the blend keeps the difference small
    # against the spread of the output (these weights are random, so the field is rough).
    err = np.abs(out - ref)
    assert err.mean() < 0.02 * ref.std() and err.max() < 0.2 * ref.std()


def test_refiner_refuses_missing_and_foreign_models(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found"):
        HeightRefiner(tmp_path / "none.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not onnx")
    with pytest.raises(InputError, match="not a loadable ONNX model"):
        HeightRefiner(bad)
    from o2g_warp.export.onnx_export import export_onnx
    from o2g_warp.restorer.model import NetSpec
    from o2g_warp.restorer.model import build_model as build_restorer

    rgb = export_onnx(build_restorer(NetSpec(width=4, enc_blocks=(1,), dec_blocks=(1,),
                                             mid_blocks=1)),
                      tmp_path / "restorer.onnx", exporter="legacy")
    with pytest.raises(InputError, match="contract"):
        HeightRefiner(rgb)


def test_grid_cloud_normals_of_a_plane() -> None:
    grid = GridSpec.over((0.0, 0.0, 8.0, 6.0), 0.5)
    x, y = grid.centres()
    heights = 2.0 + 0.3 * x - 0.2 * y
    feats = cloud_features(np.column_stack([x.ravel(), y.ravel(), heights.ravel()]),
                           np.full((x.size, 3), 100, np.uint8), grid)
    pc = grid_cloud(feats, heights)
    assert len(pc) == grid.rows * grid.cols
    np.testing.assert_allclose(pc.xyz[:, 2], heights.ravel())
    expect = np.array([-0.3, 0.2, 1.0]) / np.linalg.norm([-0.3, 0.2, 1.0])
    assert pc.normals is not None
    np.testing.assert_allclose(pc.normals, np.broadcast_to(expect, pc.normals.shape),
                               atol=1e-6)


def _toy_pair(seed: int) -> Pair:
    """A flat city whose cloud lost the roof of one block: the network must put it back."""
    rng = np.random.default_rng(seed)
    grid = GridSpec.over((0.0, 0.0, 24.0, 24.0), 0.5)
    x, y = grid.centres()
    truth = np.zeros_like(x)
    truth[10:30, 12:34] = 8.0
    xyz = np.column_stack([x.ravel(), y.ravel(), truth.ravel() + rng.normal(0, 0.05, x.size)])
    lost = np.zeros_like(truth, bool)
    lost[14:26, 16:30] = True
    xyz[lost.ravel(), 2] = rng.normal(0, 0.05, int(lost.sum()))
    rgb = np.where((truth > 0).ravel()[:, None], 200, 60).astype(np.uint8).repeat(3, 1)
    feats = cloud_features(xyz, rgb, grid)
    return make_pair(feats, truth, np.ones_like(truth, bool), f"toy{seed}")


def test_random_crops_keep_input_and_target_aligned() -> None:
    p = _toy_pair(0)
    p.x[7] = p.target  # mark a channel with the target to follow it through the turns
    x, t, v = random_crops([p], 6, 16, np.random.default_rng(1))
    assert x.shape == (6, len(CHANNELS), 16, 16) and t.shape == v.shape == (6, 1, 16, 16)
    np.testing.assert_array_equal(x[:, 7:8], t)
    with pytest.raises(ValueError, match="larger than city"):
        random_crops([p], 1, 64, np.random.default_rng(0))


def test_training_lowers_the_error_and_resumes_bit_for_bit(tmp_path: Path) -> None:
    pairs = [_toy_pair(0), _toy_pair(1)]
    held = [_toy_pair(2)]
    s = TrainSettings(steps=6, batch=2, crop=32, lr=5e-3, eval_every=3, threads=1)
    straight = train(pairs, held, s, SMALL, progress=False)
    assert straight.steps_done == 6 and len(straight.history) == 2
    first, last = straight.history[0], straight.history[-1]
    assert last["heldout_input_mae_m"] == pytest.approx(first["heldout_input_mae_m"])
    long = train(pairs, held, TrainSettings(steps=60, batch=2, crop=32, lr=5e-3,
                                            eval_every=60, threads=1), SMALL, progress=False)
    assert long.history[-1]["heldout_mae_m"] < 0.8 * long.history[-1]["heldout_input_mae_m"]
    ckpt = tmp_path / "ckpt.pt"

    def interrupt(entry: dict[str, float]) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(pairs, held, s, SMALL, ckpt, progress=False, on_eval=interrupt)
    assert ckpt.is_file()
    resumed = train(pairs, held, s, SMALL, ckpt, progress=False)
    assert resumed.resumed_at == 3 and straight.resumed_at == 0
    assert resumed.steps_done == 6 and len(resumed.history) == 2
    for a, b in zip(straight.model.state_dict().values(),
                    resumed.model.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_a_broken_checkpoint_restarts_training(tmp_path: Path) -> None:
    ckpt = tmp_path / "ckpt.pt"
    ckpt.write_bytes(b"garbage")
    res = train([_toy_pair(0)], [], TrainSettings(steps=2, batch=1, crop=16, eval_every=2,
                                                  threads=1), SMALL, ckpt, progress=False)
    assert res.steps_done == 2 and res.resumed_at == 0 and ckpt.is_file()


def test_shipped_model_keeps_the_contract_and_lifts_a_lost_roof() -> None:
    from o2g_warp.dsmnet.runtime import DEFAULT_MODEL

    refiner = HeightRefiner(DEFAULT_MODEL, threads=1)
    assert refiner.metadata["o2g.cell_m"] == "0.5"
    assert refiner.metadata["o2g.channels"] == ",".join(CHANNELS)
    pair = _toy_pair(5)
    out = refiner.predict(pair.x)
    assert out.shape == pair.target.shape and np.all(np.isfinite(out))
    lost = np.zeros_like(pair.valid)
    lost[14:26, 16:30] = True
    # The 8 m roof the cloud lost (its points at the ground) is raised, not left at 0 m.
    assert HEIGHT_SCALE_M * (out[lost] - pair.x[0][lost]).mean() > 1.0
