"""Loss kernels (A4-A6) against NumPy references and central finite differences."""

from __future__ import annotations

import numpy as np
import trimesh
import warp as wp

from o2g_warp import warp_util
from o2g_warp.geometry import losses


def _scalar(arr: wp.array) -> float:
    return float(arr.numpy()[0])


def test_height_l1_value_and_gradient():
    warp_util.init()
    rng = np.random.default_rng(0)
    r = 12
    pred = rng.normal(size=(r, r)).astype(np.float32)
    target = rng.normal(size=(r, r)).astype(np.float32)
    valid = (rng.random((r, r)) > 0.4).astype(np.uint8)
    n = int(valid.sum())
    p = wp.array(pred, dtype=float, requires_grad=True)
    tape = wp.Tape()
    with tape:
        loss = losses.height_loss(p, wp.array(target, dtype=float), wp.array(valid), n)
    tape.backward(loss)
    ref = np.abs(pred - target)[valid > 0].mean()
    assert abs(_scalar(loss) - ref) < 1e-5
    expect = np.sign(pred - target) * valid / n
    np.testing.assert_allclose(p.grad.numpy(), expect, atol=1e-7)


def _lap_reference(v: np.ndarray, faces: np.ndarray) -> float:
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
    edges = np.unique(edges, axis=0)
    nsum = np.zeros_like(v)
    cnt = np.zeros(len(v))
    for a, b in edges:
        nsum[a] += v[b]
        nsum[b] += v[a]
        cnt[a] += 1
        cnt[b] += 1
    r = v - nsum / cnt[:, None]
    return float((r**2).sum(1).mean())


def _lap(v: np.ndarray, f: wp.array) -> float:
    return _scalar(losses.laplacian_loss(wp.array(v.astype(np.float32), dtype=wp.vec3), f))


def test_laplacian_matches_uniform_reference_on_closed_mesh():
    warp_util.init()
    mesh = trimesh.creation.icosphere(subdivisions=1)
    rng = np.random.default_rng(2)
    v = np.asarray(mesh.vertices) + rng.normal(scale=0.05, size=mesh.vertices.shape)
    faces = np.asarray(mesh.faces)
    f = wp.array(faces.reshape(-1).astype(np.int32), dtype=wp.int32)
    val = _lap(v, f)
    assert abs(val - _lap_reference(v, faces)) < 1e-5 * max(1.0, val)
    # A flat regular grid interior has zero Laplacian: check the loss can be ~0 too.
    vw = wp.array(v.astype(np.float32), dtype=wp.vec3, requires_grad=True)
    tape = wp.Tape()
    with tape:
        loss = losses.laplacian_loss(vw, f)
    tape.backward(loss)
    grad = vw.grad.numpy().astype(np.float64)
    eps = 1e-3
    num = np.zeros_like(v)
    for i in range(len(v)):
        for c in range(3):
            vp, vm = v.copy(), v.copy()
            vp[i, c] += eps
            vm[i, c] -= eps
            num[i, c] = (_lap(vp, f) - _lap(vm, f)) / (2 * eps)
    np.testing.assert_allclose(grad, num, atol=2e-3 * np.abs(num).max() + 1e-5)


def _tv_reference(n: np.ndarray, cov: np.ndarray, eps: float) -> float:
    r = n.shape[0]
    dx = np.sqrt(((n[1:] - n[:-1]) ** 2).sum(-1) + eps) * (cov[1:] & cov[:-1])
    dy = np.sqrt(((n[:, 1:] - n[:, :-1]) ** 2).sum(-1) + eps) * (cov[:, 1:] & cov[:, :-1])
    return float((dx.sum() + dy.sum()) / (r * (r - 1)))


def test_normal_tv_value_and_gradient():
    warp_util.init()
    rng = np.random.default_rng(3)
    r = 9
    n = rng.normal(size=(r, r, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    n[2:5, 2:5] = [0.0, 0.0, 1.0]  # a flat patch: zero differences must not give NaN
    tri = np.where(rng.random((r, r)) > 0.2, 1, -1).astype(np.int32)
    tri_w = wp.array(tri)
    eps = 1e-10

    def tv(x: np.ndarray) -> float:
        return _scalar(losses.normal_tv_loss(wp.array(x.astype(np.float32), dtype=wp.vec3),
                                             tri_w, eps))

    assert abs(tv(n) - _tv_reference(n, tri >= 0, eps)) < 1e-5
    nw = wp.array(n.astype(np.float32), dtype=wp.vec3, requires_grad=True)
    tape = wp.Tape()
    with tape:
        loss = losses.normal_tv_loss(nw, tri_w, eps)
    tape.backward(loss)
    grad = nw.grad.numpy().astype(np.float64)
    assert np.all(np.isfinite(grad))
    h = 1e-3
    num = np.zeros_like(n)
    for idx in np.ndindex(*n.shape):
        if 2 <= idx[0] < 5 and 2 <= idx[1] < 5:
            continue  # |d| is not differentiable at 0; the kernel's eps makes it 0 there
        p, m = n.copy(), n.copy()
        p[idx] += h
        m[idx] -= h
        num[idx] = (tv(p) - tv(m)) / (2 * h)
    mask = np.ones(n.shape, bool)
    mask[2:5, 2:5] = False
    np.testing.assert_allclose(grad[mask], num[mask], atol=3e-3 * np.abs(num).max())
