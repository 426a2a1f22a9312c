"""Height-map rasterizer: NumPy reference forward, finite-difference gradients."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from o2g_warp import warp_util
from o2g_warp.geometry.raster import EMPTY_HEIGHT, rasterize_heightmap, rasterize_numpy
from o2g_warp.kernels import heightmap as hk


def _grid_mesh(n: int, rng: np.random.Generator, jitter: float = 0.3):
    """A jittered (n x n) height-field mesh over [-0.9, 0.9]^2 plus one floating triangle."""
    xs = np.linspace(-0.9, 0.9, n)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    step = xs[1] - xs[0]
    gx = gx + rng.uniform(-jitter, jitter, gx.shape) * step
    gy = gy + rng.uniform(-jitter, jitter, gy.shape) * step
    gz = rng.uniform(-0.5, 0.5, gx.shape)
    verts = np.stack([gx, gy, gz], -1).reshape(-1, 3)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1
            faces += [(a, b, c), (a, c, d)]
    # A triangle hovering above part of the field: the rasterizer must keep the top one.
    k = len(verts)
    verts = np.vstack([verts, [[-0.5, -0.5, 0.9], [0.4, -0.3, 0.7], [-0.2, 0.5, 0.8]]])
    faces.append((k, k + 1, k + 2))
    return verts.astype(np.float64), np.array(faces, np.int64)


def _reference(verts: np.ndarray, faces: np.ndarray, res: int):
    """Brute force: every pixel against every triangle, highest covering height wins."""
    c = -1.0 + (2.0 * np.arange(res) + 1.0) / res
    px, py = np.meshgrid(c, c, indexing="ij")
    best = np.full((res, res), -np.inf)
    for f in faces:
        a, b, cc = verts[f]
        m = np.array([[b[0] - a[0], cc[0] - a[0]], [b[1] - a[1], cc[1] - a[1]]])
        if abs(np.linalg.det(m)) < 1e-12:
            continue
        inv = np.linalg.inv(m)
        rel = np.stack([px - a[0], py - a[1]], -1) @ inv.T
        w1, w2 = rel[..., 0], rel[..., 1]
        w0 = 1 - w1 - w2
        inside = (w0 >= -1e-6) & (w1 >= -1e-6) & (w2 >= -1e-6)
        z = w0 * a[2] + w1 * b[2] + w2 * cc[2]
        best = np.where(inside & (z > best), z, best)
    return best


def test_forward_matches_numpy_reference():
    rng = np.random.default_rng(0)
    verts, faces = _grid_mesh(6, rng)
    res = 48
    height, covered = rasterize_numpy(verts, faces, res)
    ref = _reference(verts, faces, res)
    ref_cov = np.isfinite(ref)
    # Pixel centres that lie within float32 noise of an edge may flip; allow a handful.
    assert (covered != ref_cov).sum() <= 3
    both = covered & ref_cov
    assert both.sum() > 0.5 * res * res
    np.testing.assert_allclose(height[both], ref[both], atol=1e-4)
    assert np.all(height[~covered] == EMPTY_HEIGHT)
    # The floating triangle is on top where it covers.
    assert height.max() > 0.69


def test_normals_are_unit_and_up_for_a_tilted_plane():
    warp_util.init()
    # Plane z = 0.3 x - 0.2 y, as two triangles covering [-1, 1]^2, one wound downward.
    p = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float64)
    p[:, 2] = 0.3 * p[:, 0] - 0.2 * p[:, 1]
    faces = np.array([[0, 1, 2], [0, 3, 2]], np.int32)
    v = wp.array(p.astype(np.float32), dtype=wp.vec3)
    f = wp.array(faces.reshape(-1), dtype=wp.int32)
    hm = rasterize_heightmap(v, f, 16)
    h, n, tri = hm.numpy()
    assert np.all(tri >= 0)
    expect = np.array([-0.3, 0.2, 1.0]) / np.linalg.norm([-0.3, 0.2, 1.0])
    np.testing.assert_allclose(n.reshape(-1, 3), np.tile(expect, (256, 1)), atol=1e-5)
    c = -1.0 + (2.0 * np.arange(16) + 1.0) / 16
    gx, gy = np.meshgrid(c, c, indexing="ij")
    np.testing.assert_allclose(h, 0.3 * gx - 0.2 * gy, atol=1e-5)


def _interp_loss(verts_np, faces_flat, tri_id, res, wh, wn):
    """Weighted sum of pass-3 outputs for fixed triangle ids (NumPy weights)."""
    v = wp.array(verts_np.astype(np.float32), dtype=wp.vec3)
    h = wp.zeros((res, res), dtype=float)
    n = wp.zeros((res, res), dtype=wp.vec3)
    wp.launch(hk.raster_interpolate, dim=(res, res), inputs=[v, faces_flat, tri_id, res, -1.0],
              outputs=[h, n])
    return float((h.numpy().astype(np.float64) * wh).sum() + (n.numpy() * wn).sum())


def test_gradient_matches_central_differences():
    warp_util.init()
    rng = np.random.default_rng(1)
    verts, faces = _grid_mesh(4, rng)
    res = 20
    v = wp.array(verts.astype(np.float32), dtype=wp.vec3, requires_grad=True)
    f = wp.array(faces.reshape(-1).astype(np.int32), dtype=wp.int32)
    wh = rng.normal(size=(res, res))
    wn = rng.normal(size=(res, res, 3))
    wh_w = wp.array(wh.astype(np.float32), dtype=float)
    wn_w = wp.array(wn.astype(np.float32), dtype=wp.vec3)

    @wp.kernel
    def weigh(h: wp.array2d(dtype=float), n: wp.array2d(dtype=wp.vec3),
              a: wp.array2d(dtype=float), b: wp.array2d(dtype=wp.vec3),
              out: wp.array(dtype=float)):
        i, j = wp.tid()
        wp.atomic_add(out, 0, h[i, j] * a[i, j] + wp.dot(n[i, j], b[i, j]))

    tape = wp.Tape()
    with tape:
        hm = rasterize_heightmap(v, f, res)
        out = wp.zeros(1, dtype=float, requires_grad=True)
        wp.launch(weigh, dim=(res, res), inputs=[hm.height, hm.normal, wh_w, wn_w], outputs=[out])
    tape.backward(out)
    grad = v.grad.numpy().astype(np.float64)
    tri_id = hm.tri_id
    eps = 1e-3
    num = np.zeros_like(verts)
    for i in range(verts.shape[0]):
        for c in range(3):
            vp = verts.copy()
            vp[i, c] += eps
            vm = verts.copy()
            vm[i, c] -= eps
            num[i, c] = (_interp_loss(vp, f, tri_id, res, wh, wn)
                         - _interp_loss(vm, f, tri_id, res, wh, wn)) / (2 * eps)
    assert np.abs(grad).max() > 1e-2
    np.testing.assert_allclose(grad, num, rtol=2e-2, atol=2e-2 * np.abs(num).max())


def test_empty_mesh_gives_empty_map():
    warp_util.init()
    v = wp.zeros(0, dtype=wp.vec3)
    f = wp.zeros(0, dtype=wp.int32)
    hm = rasterize_heightmap(v, f, 8)
    h, _, tri = hm.numpy()
    assert np.all(tri == -1) and np.all(h == EMPTY_HEIGHT)


@pytest.mark.parametrize("res", [7, 33])
def test_odd_resolutions(res):
    rng = np.random.default_rng(res)
    verts, faces = _grid_mesh(5, rng)
    height, covered = rasterize_numpy(verts, faces, res)
    ref = _reference(verts, faces, res)
    both = covered & np.isfinite(ref)
    np.testing.assert_allclose(height[both], ref[both], atol=1e-4)


def test_top_triangle_keys_keep_their_order_at_any_height_scale():
    """The 64-bit z-buffer keys scale with the heights: metres work like normalised units."""
    from o2g_warp.geometry.raster import top_triangles

    rng = np.random.default_rng(11)
    v = rng.uniform(-1, 1, (400, 3)).astype(np.float32)
    f = wp.array(rng.integers(0, 400, 900).astype(np.int32), dtype=wp.int32)
    ref = top_triangles(wp.array(v, dtype=wp.vec3), f, 40).numpy()
    assert (ref >= 0).mean() > 0.5
    for scale, shift in ((512.0, 0.0), (1.0 / 64.0, 0.0), (1.0, 300.0)):
        w = v.copy()
        w[:, 2] = w[:, 2] * scale + shift
        got = top_triangles(wp.array(w, dtype=wp.vec3), f, 40).numpy()
        np.testing.assert_array_equal(got, ref)
