"""The dense PyTorch step (the speed yardstick) computes the same step as our Warp step."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from o2g_warp.geometry.config import GeometryConfig
from o2g_warp.geometry.optimize import TileOptimizer
from o2g_warp.kernels import heightmap as hk
from o2g_warp.reference.tile_step import TorchFlexiStep, top_triangles_torch


def _setup(seed: int = 0) -> tuple[GeometryConfig, np.ndarray, np.ndarray, np.ndarray]:
    """16^3 grid, G = 16, R = 64: a smooth hill with a box on it, target a shifted copy."""
    g, r = 16, 64
    cfg = GeometryConfig(grid_res=g, extract_res=16, raster_res=r, k=20.0)

    def field(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        z = -0.5 + 0.3 * np.exp(-4.0 * ((x - 0.2) ** 2 + (y + 0.1) ** 2))
        return np.where((np.abs(x + 0.4) < 0.25) & (np.abs(y - 0.3) < 0.2), 0.35, z)

    cg = -1 + (2 * np.arange(g) + 1) / g
    h0 = field(*np.meshgrid(cg, cg, indexing="ij")).astype(np.float32)
    cr = -1 + (2 * np.arange(r) + 1) / r
    gx, gy = np.meshgrid(cr, cr, indexing="ij")
    target = (field(gx + 0.03, gy - 0.02) + 0.02).astype(np.float32)
    valid = (np.random.default_rng(seed).random((r, r)) > 0.1).astype(np.uint8)
    return cfg, target, valid, h0


def test_same_mesh_loss_and_gradient_as_warp_step() -> None:
    cfg, target, valid, h0 = _setup()
    ours = TileOptimizer(cfg, target, valid, init=h0)
    ref = TorchFlexiStep(cfg, target, valid, h0)
    # random FlexiCubes weights: with neutral ones the regulariser's |d_e - mean d| sits at
    # its kink (two equal edge distances), where the two backends pick different subgradients
    rng = np.random.default_rng(7)
    for name, w in ours.weights.items():
        raw = rng.normal(0.0, 0.5, w.shape).astype(np.float32)
        w.assign(raw)
        with torch.no_grad():
            ref.weights[name].copy_(torch.from_numpy(raw.reshape(ref.weights[name].shape)))
    terms, mesh = ours.forward_backward()
    assert mesh is not None
    out = ref.forward()
    ref.backward()
    v, f = mesh.to_numpy()
    np.testing.assert_array_equal(f, out["faces"].numpy())
    np.testing.assert_allclose(v, out["vertices"].detach().numpy(), atol=2e-5)
    keys = ours._zbuf.numpy().reshape(-1)  # the step keeps the undecoded z-buffer keys
    tri_ours = np.where(keys == int(hk.EMPTY_KEY), -1, keys & int(hk.TRI_MASK))
    assert np.mean(tri_ours == out["tri_id"].numpy()) > 0.995
    for k in ("total", "height", "lap", "nrm", "reg"):
        assert terms[k] == pytest.approx(out[k].item(), rel=2e-3, abs=1e-6), k
    g_ours = ours.heights.grad.numpy()
    g_ref = ref.heights.grad.numpy()
    scale = np.abs(g_ref).max()
    assert scale > 0
    np.testing.assert_allclose(g_ours, g_ref, atol=2e-2 * scale)
    assert np.linalg.norm(g_ours - g_ref) < 1e-2 * np.linalg.norm(g_ref)
    # the FlexiCubes weights' gradients (sparse rows in torch, dense arrays in Warp)
    for name, w in ours.weights.items():
        gw = ref.weights[name].grad.to_dense().numpy().reshape(w.grad.shape)
        assert np.abs(gw).max() > 0, name
        rel = np.linalg.norm(w.grad.numpy() - gw) / np.linalg.norm(gw)
        assert rel < 2e-2, (name, rel)


def test_one_step_updates_agree() -> None:
    cfg, target, valid, h0 = _setup(1)
    ours = TileOptimizer(cfg, target, valid, init=h0)
    ref = TorchFlexiStep(cfg, target, valid, h0)
    a = ours.step()
    b = ref.step()
    assert a["total"] == pytest.approx(b["total"], rel=2e-3)
    moved = np.abs(ours.heights.numpy() - h0)
    d = np.abs(ours.heights.numpy() - ref.heights.detach().numpy())
    # Adam's first step moves every entry with a gradient by lr: same entries, same size
    assert moved.max() == pytest.approx(cfg.lr, rel=1e-3)
    assert np.mean(d < 1e-4) > 0.97


def test_torch_raster_matches_warp_on_random_triangles() -> None:
    import warp as wp

    from o2g_warp.geometry.raster import top_triangles

    rng = np.random.default_rng(4)
    v = rng.uniform(-1, 1, (300, 3)).astype(np.float32)
    f = rng.integers(0, 300, (200, 3)).astype(np.int64)
    tw = top_triangles(wp.array(v, dtype=wp.vec3), wp.array(f.reshape(-1).astype(np.int32),
                                                             dtype=wp.int32), 48).numpy()
    tt = top_triangles_torch(torch.from_numpy(v), torch.from_numpy(f), 48).numpy()
    assert (tw >= 0).mean() > 0.5
    np.testing.assert_array_equal(tw.reshape(-1), tt)
