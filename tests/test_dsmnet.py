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
from o2g_warp.pointcloud import PointCloud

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
    med = np.median(count[filled])
    np.testing.assert_allclose(f.x[4][filled], np.log(count[filled] / med) / 3.0, atol=1e-6)
    np.testing.assert_allclose(f.x[4][~filled], -1.0)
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


def test_view_channels_match_a_loop_reference_and_ignore_the_view_count() -> None:
    rng = np.random.default_rng(4)
    xyz, rgb = _cloud(rng)
    grid = GridSpec.over((0.0, 0.0, 6.0, 5.0), 1.0)
    views = []
    for _ in range(5):
        v = np.column_stack([rng.uniform(0, 6, 60), rng.uniform(0, 5, 60), rng.normal(3, 2, 60)])
        v[:3] = np.nan  # invalid depth samples
        views.append(v)
    f = cloud_features(xyz, rgb, grid, iter(views))
    idx = {c: i for i, c in enumerate(CHANNELS)}
    seen = np.zeros((5, 6), bool)
    for r in range(5):
        for c in range(6):
            tops = []
            for v in views:
                ok = np.all(np.isfinite(v), axis=1)
                inside = ok & ((v[:, 0] >= c) & (v[:, 0] < c + 1)
                               & (v[:, 1] <= 5 - r) & (v[:, 1] > 4 - r))
                if inside.any():
                    tops.append(v[inside, 2].max())
            if not tops:
                continue
            seen[r, c] = True
            g = f.ground[r, c]
            for name, q in (("view_median", 50), ("view_q25", 25), ("view_q75", 75)):
                assert f.x[idx[name], r, c] == pytest.approx(
                    (np.percentile(tops, q, method="averaged_inverted_cdf") - g)
                    / HEIGHT_SCALE_M, abs=1e-5)
            assert f.x[idx["view_share"], r, c] == pytest.approx(len(tops) / len(views))
    assert seen.sum() > 20
    # Twice the views (each seen twice) or twice the points: the same input.
    f2 = cloud_features(np.repeat(xyz, 2, axis=0), np.repeat(rgb, 2, axis=0), grid,
                        iter(views + views))
    np.testing.assert_allclose(f2.x, f.x, atol=1e-5)


def test_clamp_keeps_cells_the_views_agree_on_and_frees_the_rest() -> None:
    from o2g_warp.dsmnet.runtime import clamp_to_views

    grid = GridSpec.over((0.0, 0.0, 4.0, 1.0), 1.0)  # 4 cells in a row
    xyz = np.array([[0.5, 0.5, 10.0], [1.5, 0.5, 10.0], [2.5, 0.5, 10.0]])
    views = []
    for k in range(6):
        v = [[0.5, 0.5, 10.0 + 0.1 * k]]  # cell 0: all six views, 10.0-10.5 m
        if k < 1:
            v.append([1.5, 0.5, 12.0])  # cell 1: one view of six
        v.append([2.5, 0.5, 8.0 + k])  # cell 2: all six, 8-13 m
        views.append(np.array(v))
    f = cloud_features(xyz, None, grid, iter(views))
    z = np.full((1, 4), 20.0)  # the network lifts every cell to 20 m
    out, moved = clamp_to_views(z, f, 0.5, 0.34)
    q75_0 = np.percentile([10.0 + 0.1 * k for k in range(6)], 75,
                          method="averaged_inverted_cdf")
    assert out[0, 0] == pytest.approx(q75_0 + 0.5, abs=1e-4)
    assert out[0, 1] == 20.0  # too few views: free
    assert out[0, 2] == pytest.approx(np.percentile(8.0 + np.arange(6), 75,
                                                    method="averaged_inverted_cdf") + 0.5,
                                      abs=1e-4)
    assert out[0, 3] == 20.0  # empty cell: free
    assert moved.tolist() == [[True, False, True, False]]
    low, _ = clamp_to_views(np.zeros((1, 4)), f, 0.5, 0.34)
    assert low[0, 0] == pytest.approx(np.percentile([10.0 + 0.1 * k for k in range(6)], 25,
                                                    method="averaged_inverted_cdf") - 0.5,
                                      abs=1e-4)
    same, none = clamp_to_views(z, f, -1.0, 0.34)
    assert np.array_equal(same, z) and not none.any()


def test_lowering_bound_caps_drops_only_of_filled_cells() -> None:
    from o2g_warp.dsmnet.runtime import bound_lowering

    grid = GridSpec.over((0.0, 0.0, 4.0, 1.0), 1.0)  # 4 cells in a row; cell 3 empty
    xyz = np.array([[0.5, 0.5, 10.0], [0.5, 0.5, 4.0], [1.5, 0.5, 10.0], [2.5, 0.5, 10.0]])
    f = cloud_features(xyz, None, grid)
    z = np.array([[3.0, 9.8, 14.0, 1.0]])  # drop 7 m, drop 0.2 m, raise 4 m, empty cell
    out, moved = bound_lowering(z, f, 0.5)
    np.testing.assert_allclose(out, [[9.5, 9.8, 14.0, 1.0]])  # the highest point bounds
    assert moved.tolist() == [[True, False, False, False]]
    raise_only, _ = bound_lowering(z, f, 0.0)
    np.testing.assert_allclose(raise_only, [[10.0, 10.0, 14.0, 1.0]])
    same, none = bound_lowering(z, f, -1.0)
    assert np.array_equal(same, z) and not none.any()


def test_edit_cloud_drops_points_above_adds_cells_below_and_keeps_walls() -> None:
    from o2g_warp.dsmnet.runtime import edit_cloud

    grid = GridSpec.over((0.0, 0.0, 5.0, 3.0), 1.0)  # 3 rows of 5 cells; the cloud in row 1
    heights = np.full((3, 5), 8.0)  # the refined DSM: an 8 m roof east of a ground column
    heights[:, 0] = 0.0
    xyz = np.array([[2.5, 1.5, 8.0],    # on the roof: kept
                    [2.6, 1.5, 3.0],    # under the roof's middle: dropped
                    [1.2, 1.5, 4.0],    # on the wall above the ground column: kept
                    [3.5, 1.5, 12.0],   # above the roof: dropped
                    [0.5, 1.5, 0.1]])   # the ground: kept
    rgb = np.arange(15, dtype=np.uint8).reshape(5, 3)
    normals = np.tile(np.array([0, 0, 1], np.float32), (5, 1))
    f = cloud_features(xyz, rgb, grid)
    out, counts = edit_cloud(PointCloud(xyz, rgb, normals), f, heights, 0.5)
    # Added: the 10 empty cells of rows 0 and 2, the wall cell (its top is missing), the
    # cell whose only point went and the empty east cell.
    assert counts == {"dropped": 2, "added": 13}
    np.testing.assert_array_equal(out.xyz[:3], xyz[[0, 2, 4]])
    np.testing.assert_array_equal(out.rgb[:3], rgb[[0, 2, 4]])
    added = out.xyz[3:]
    cells = {(round(x - 0.5), round(2.5 - y)) for x, y in added[:, :2]}
    assert (1, 1) in cells and (3, 1) in cells and (4, 1) in cells
    assert (2, 1) not in cells and (0, 1) not in cells
    g = grid.cells(added[:, :2])[0]
    np.testing.assert_allclose(added[:, 2], heights.ravel()[g])
    assert out.normals is not None and out.normals.shape == (16, 3)


def test_features_refuse_a_cloud_off_the_grid() -> None:
    with pytest.raises(ValueError, match="no point"):
        cloud_features(np.array([[100.0, 100.0, 0.0]]), None, GridSpec.over((0, 0, 4, 4), 1))


def test_ground_surface_ignores_buildings() -> None:
    z = np.full((200, 200), 12.0)
    z[40:80, 40:90] += 20.0  # a 20 m x 25 m block, 20 m high, on 0.5 m cells
    z[120:150, 100:130] += 9.0
    g = ground_surface(z, 0.5)
    np.testing.assert_allclose(g, 12.0, atol=1e-6)
    # A 90 m x 80 m hall, as large as the largest roofs of JAX_068, is not taken for ground.
    big = np.full((400, 400), 12.0)
    big[120:300, 110:270] += 15.0
    np.testing.assert_allclose(ground_surface(big, 0.5), 12.0, atol=1e-6)
    # A 2 % slope (a steep street) is followed, a little low (a low percentile over the
    # window), by the same offset everywhere a window's width from the borders.
    slope = 12.0 + 0.01 * np.arange(600)[None, :] * np.ones((600, 1))
    off = (ground_surface(slope, 0.5) - slope)[:, 150:-150]
    assert -1.0 < off.min() and off.max() < 0.0 and np.ptp(off) < 0.1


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
