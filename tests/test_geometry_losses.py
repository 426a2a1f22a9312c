"""Loss kernels (A4-A6) against NumPy references and central finite differences."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
import warp as wp

from o2g_warp import warp_util
from o2g_warp.geometry import losses
from o2g_warp.kernels import mesh_losses as mk
from o2g_warp.reference import losses as ref_losses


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
        loss = ref_losses.height_loss(p, wp.array(target, dtype=float), wp.array(valid), n)
    tape.backward(loss)
    ref = np.abs(pred - target)[valid > 0].mean()
    assert abs(_scalar(loss) - ref) < 1e-5
    expect = np.sign(pred - target) * valid / n
    np.testing.assert_allclose(p.grad.numpy(), expect, atol=1e-7)


def _lap_reference(v: np.ndarray, faces: np.ndarray, sigma: float = 0.0) -> float:
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
    edges = np.unique(edges, axis=0)
    nsum = np.zeros_like(v)
    cnt = np.zeros(len(v))
    for a, b in edges:
        nsum[a] += v[b]
        nsum[b] += v[a]
        cnt[a] += 1
        cnt[b] += 1
    s = (v - nsum / cnt[:, None]) ** 2
    s = s.sum(1)
    rho = s if sigma == 0.0 else sigma**2 * np.log1p(s / sigma**2)
    return float(rho.mean())


def _lap(v: np.ndarray, f: wp.array, sigma: float = 0.0) -> float:
    return _scalar(ref_losses.laplacian_loss(wp.array(v.astype(np.float32), dtype=wp.vec3), f,
                                         sigma=sigma))


@pytest.mark.parametrize("sigma", [0.0, 0.05])
def test_laplacian_matches_uniform_reference_on_closed_mesh(sigma):
    warp_util.init()
    mesh = trimesh.creation.icosphere(subdivisions=1)
    rng = np.random.default_rng(2)
    v = np.asarray(mesh.vertices) + rng.normal(scale=0.05, size=mesh.vertices.shape)
    faces = np.asarray(mesh.faces)
    f = wp.array(faces.reshape(-1).astype(np.int32), dtype=wp.int32)
    val = _lap(v, f, sigma)
    assert abs(val - _lap_reference(v, faces, sigma)) < 1e-5 * max(1.0, val)
    vw = wp.array(v.astype(np.float32), dtype=wp.vec3, requires_grad=True)
    tape = wp.Tape()
    with tape:
        loss = ref_losses.laplacian_loss(vw, f, sigma=sigma)
    tape.backward(loss)
    grad = vw.grad.numpy().astype(np.float64)
    eps = 1e-3
    num = np.zeros_like(v)
    for i in range(len(v)):
        for c in range(3):
            vp, vm = v.copy(), v.copy()
            vp[i, c] += eps
            vm[i, c] -= eps
            num[i, c] = (_lap(vp, f, sigma) - _lap(vm, f, sigma)) / (2 * eps)
    np.testing.assert_allclose(grad, num, atol=2e-3 * np.abs(num).max() + 1e-5)


def test_robust_laplacian_keeps_a_step_that_the_quadratic_smooths():
    """On a height step (a wall) the Cauchy penalty's gradient at the edge is far smaller,
    relative to the noise's, than the quadratic's: edges are smoothed less."""
    warp_util.init()
    n = 12
    xs, ys = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    z = np.where(xs > 0.5, 0.3, 0.0) + np.random.default_rng(0).normal(scale=0.002, size=xs.shape)
    v = np.stack([xs, ys, z], -1).reshape(-1, 3)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                            np.stack([a, c, d], -1).reshape(-1, 3)])
    f = wp.array(faces.reshape(-1).astype(np.int32), dtype=wp.int32)
    edge = (np.abs(xs - 0.5) < 0.06).reshape(-1)
    inner = ((xs > 0.2) & (xs < 0.3) & (ys > 0.2) & (ys < 0.8)).reshape(-1)

    def grad_ratio(sigma: float) -> float:
        vw = wp.array(v.astype(np.float32), dtype=wp.vec3, requires_grad=True)
        tape = wp.Tape()
        with tape:
            loss = ref_losses.laplacian_loss(vw, f, sigma=sigma)
        tape.backward(loss)
        g = np.linalg.norm(vw.grad.numpy(), axis=1)
        return float(g[edge].mean() / g[inner].mean())

    assert grad_ratio(0.01) < 0.05 * grad_ratio(0.0)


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
        return _scalar(ref_losses.normal_tv_loss(wp.array(x.astype(np.float32), dtype=wp.vec3),
                                             tri_w, eps))

    assert abs(tv(n) - _tv_reference(n, tri >= 0, eps)) < 1e-5
    nw = wp.array(n.astype(np.float32), dtype=wp.vec3, requires_grad=True)
    tape = wp.Tape()
    with tape:
        loss = ref_losses.normal_tv_loss(nw, tri_w, eps)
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


def _mesh(n=5, seed=4):
    rng = np.random.default_rng(seed)
    xs = np.linspace(-0.95, 0.95, n)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    step = xs[1] - xs[0]
    gx = gx + rng.uniform(-0.25, 0.25, gx.shape) * step
    gy = gy + rng.uniform(-0.25, 0.25, gy.shape) * step
    v = np.stack([gx, gy, rng.uniform(-0.5, 0.5, gx.shape)], -1).reshape(-1, 3)
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1
            f += [(a, b, c), (a, c, d)]
    return v, np.array(f, np.int32)


def test_mesh_forms_of_height_and_tv_losses_match_rendered_maps_and_fd():
    from o2g_warp.geometry.raster import rasterize_heightmap, top_triangles

    warp_util.init()
    v, f = _mesh()
    r = 24
    rng = np.random.default_rng(5)
    # Targets below or above every surface height keep |h - t| away from its kink for the
    # finite differences; the sign differs per pixel.
    target = np.where(rng.random((r, r)) > 0.5, rng.uniform(-1.0, -0.6, (r, r)),
                      rng.uniform(0.6, 1.0, (r, r))).astype(np.float32)
    valid = (rng.random((r, r)) > 0.3).astype(np.uint8)
    n = int(valid.sum())
    fw = wp.array(f.reshape(-1), dtype=wp.int32)
    tw, vw_ = wp.array(target, dtype=float), wp.array(valid)

    def both(vn: np.ndarray, tri=None):
        vw = wp.array(vn.astype(np.float32), dtype=wp.vec3, requires_grad=True)
        tri = top_triangles(vw, fw, r) if tri is None else tri
        tape = wp.Tape()
        with tape:
            lh = ref_losses.height_loss_mesh(vw, fw, tri, tw, vw_, n)
            ln = ref_losses.normal_tv_loss_mesh(vw, fw, tri)
        return vw, tape, lh, ln, tri

    vw, tape, lh, ln, tri = both(v)
    # Against the rendered maps.
    hm = rasterize_heightmap(wp.array(v.astype(np.float32), dtype=wp.vec3), fw, r)
    ref_h = ref_losses.height_loss(hm.height, tw, vw_, n)
    ref_n = ref_losses.normal_tv_loss(hm.normal, hm.tri_id)
    tri_np = hm.tri_id.numpy()
    same = ((tri_np[1:] == tri_np[:-1]) & (tri_np[1:] >= 0)).sum() + \
        ((tri_np[:, 1:] == tri_np[:, :-1]) & (tri_np[:, 1:] >= 0)).sum()
    assert abs(_scalar(lh) - _scalar(ref_h)) < 1e-5
    const = same * np.sqrt(losses.TV_EPS) / (r * (r - 1))
    assert abs(_scalar(ln) + const - _scalar(ref_n)) < 1e-5
    assert _scalar(ln) > 1e-3
    # Gradients against central differences with the triangle ids held fixed.
    for loss in (lh, ln):
        vw.grad.zero_()
        tape.backward(loss)
        grad = vw.grad.numpy().astype(np.float64)
        tape.zero()
        num = np.zeros_like(v)
        which = 0 if loss is lh else 1
        eps = 1e-3
        for i in range(len(v)):
            for c in range(3):
                vp, vm = v.copy(), v.copy()
                vp[i, c] += eps
                vm[i, c] -= eps
                num[i, c] = (_scalar(both(vp, tri)[2 + which])
                             - _scalar(both(vm, tri)[2 + which])) / (2 * eps)
        assert np.abs(num).max() > 1e-3
        np.testing.assert_allclose(grad, num, atol=3e-2 * np.abs(num).max())


def test_fused_pixel_losses_match_separate_kernels_and_fd():
    """``pixel_losses_mesh`` (one pass that also gives the gradients) against the two auto-adjoint
    kernels: same values and vertex gradients, and central differences."""
    from o2g_warp.geometry.raster import top_triangles

    warp_util.init()
    v, f = _mesh(6, seed=8)
    r = 28
    rng = np.random.default_rng(9)
    target = np.where(rng.random((r, r)) > 0.5, rng.uniform(-1.0, -0.6, (r, r)),
                      rng.uniform(0.6, 1.0, (r, r))).astype(np.float32)
    valid = (rng.random((r, r)) > 0.3).astype(np.uint8)
    n = int(valid.sum())
    fw = wp.array(f.reshape(-1), dtype=wp.int32)
    tw, vw_ = wp.array(target, dtype=float), wp.array(valid)
    tri = top_triangles(wp.array(v.astype(np.float32), dtype=wp.vec3), fw, r)
    keys = top_triangles(wp.array(v.astype(np.float32), dtype=wp.vec3), fw, r, decode=False)
    assert keys.dtype == wp.int64
    w_n = 3.0

    def run(vn: np.ndarray, fused: bool, top: wp.array = tri) -> tuple[float, float, np.ndarray]:
        vw = wp.array(vn.astype(np.float32), dtype=wp.vec3, requires_grad=True)
        total = wp.zeros(1, dtype=float, requires_grad=True)
        zero = wp.zeros(1, dtype=float, requires_grad=True)
        tape = wp.Tape()
        with tape:
            if fused:
                lh, ln = ref_losses.pixel_losses_mesh(vw, fw, top, tw, vw_, n)
            else:
                lh = ref_losses.height_loss_mesh(vw, fw, tri, tw, vw_, n)
                ln = ref_losses.normal_tv_loss_mesh(vw, fw, tri)
            wp.launch(mk.weighted_total, dim=1, inputs=[lh, zero, ln, zero, 0.0, w_n, 0.0],
                      outputs=[total])
        tape.backward(total)
        return _scalar(lh), _scalar(ln), vw.grad.numpy().astype(np.float64)

    lh_a, ln_a, g_a = run(v, True)
    lh_b, ln_b, g_b = run(v, False)
    lh_k, ln_k, g_k = run(v, True, keys)  # the undecoded keys give the same pass
    assert (lh_k, ln_k) == (lh_a, ln_a) and np.array_equal(g_k, g_a)
    assert lh_a == pytest.approx(lh_b, rel=1e-5) and ln_a == pytest.approx(ln_b, rel=1e-5)
    assert ln_a > 1e-3
    np.testing.assert_allclose(g_a, g_b, atol=1e-5 * np.abs(g_b).max())
    eps = 1e-3
    # central differences on the 16 largest gradient entries and 8 random ones
    flat = np.abs(g_a).reshape(-1)
    picks = np.r_[np.argsort(flat)[-16:], rng.choice(flat.size, 8, replace=False)]
    for j in picks:
        i, c = divmod(int(j), 3)
        vp, vm = v.copy(), v.copy()
        vp[i, c] += eps
        vm[i, c] -= eps
        fp, fm = run(vp, True), run(vm, True)
        num = (fp[0] + w_n * fp[1] - fm[0] - w_n * fm[1]) / (2 * eps)
        assert abs(g_a[i, c] - num) <= 3e-2 * flat.max(), (i, c, g_a[i, c], num)


@pytest.mark.parametrize("lap_sigma", [0.0, 0.02])
def test_mesh_losses_match_separate_terms(lap_sigma):
    """``mesh_losses`` (one triangle pass forward, one vertex and one triangle pass backward
    for L_H, the Laplacian and the TV) against ``pixel_losses_mesh`` + ``laplacian_loss``:
    the same three values and the same vertex gradient of a weighted sum."""
    from o2g_warp.geometry.raster import top_triangles

    warp_util.init()
    v, f = _mesh(6, seed=3)
    r = 30
    rng = np.random.default_rng(4)
    target = rng.uniform(-1.0, 1.0, (r, r)).astype(np.float32)
    valid = (rng.random((r, r)) > 0.2).astype(np.uint8)
    n = int(valid.sum())
    fw = wp.array(f.reshape(-1), dtype=wp.int32)
    tw, vw_ = wp.array(target, dtype=float), wp.array(valid)
    keys = top_triangles(wp.array(v.astype(np.float32), dtype=wp.vec3), fw, r, decode=False)
    weights = (0.5, 0.01)

    def run(fused: bool, vn: np.ndarray = v) -> tuple[list[float], np.ndarray]:
        vw = wp.array(vn.astype(np.float32), dtype=wp.vec3, requires_grad=True)
        total = wp.zeros(1, dtype=float, requires_grad=True)
        zero = wp.zeros(1, dtype=float, requires_grad=True)
        tape = wp.Tape()
        with tape:
            if fused:
                lh, ll, ln = losses.mesh_losses(vw, fw, keys, tw, vw_, n, lap_sigma=lap_sigma)
            else:
                lh, ln = ref_losses.pixel_losses_mesh(vw, fw, keys, tw, vw_, n)
                ll = ref_losses.laplacian_loss(vw, fw, sigma=lap_sigma)
            wp.launch(mk.weighted_total, dim=1,
                      inputs=[lh, ll, ln, zero, weights[0], weights[1], 0.0], outputs=[total])
        tape.backward(total)
        return [_scalar(x) for x in (lh, ll, ln)], vw.grad.numpy().astype(np.float64)

    vals_a, g_a = run(True)
    vals_b, g_b = run(False)
    assert min(vals_b) > 1e-4
    assert vals_a == pytest.approx(vals_b, rel=1e-6)
    assert np.abs(g_b).max() > 0
    np.testing.assert_allclose(g_a, g_b, atol=1e-6 * np.abs(g_b).max())

    def objective(vals: list[float]) -> float:
        return vals[0] + weights[0] * vals[1] + weights[1] * vals[2]

    # central differences of the weighted sum on the largest entries and a few random ones
    flat = np.abs(g_a).reshape(-1)
    eps = 1e-3
    for j in np.r_[np.argsort(flat)[-8:], rng.choice(flat.size, 4, replace=False)]:
        i, c = divmod(int(j), 3)
        vp, vm = v.copy(), v.copy()
        vp[i, c] += eps
        vm[i, c] -= eps
        num = (objective(run(True, vp)[0]) - objective(run(True, vm)[0])) / (2 * eps)
        assert abs(g_a[i, c] - num) <= 3e-2 * flat.max(), (i, c, g_a[i, c], num)


def test_face_normals_backward_matches_generated_adjoint():
    """The hand-written face-normal adjoint against Warp's generated one, with some faces
    flipped (downward normals) and some without a gradient."""
    from o2g_warp.kernels import heightmap as hk

    warp_util.init()
    v, f = _mesh(6, seed=3)
    f[::5] = f[::5, ::-1]
    nf = f.shape[0]
    rng = np.random.default_rng(4)
    g = rng.normal(size=(nf, 3)).astype(np.float32)
    g[::3] = 0.0
    fw = wp.array(f.reshape(-1), dtype=wp.int32)
    vw = wp.array(v.astype(np.float32), dtype=wp.vec3, requires_grad=True)
    fn = wp.zeros(nf, dtype=wp.vec3, requires_grad=True)
    tape = wp.Tape()
    with tape:
        wp.launch(hk.face_normals, dim=nf, inputs=[vw, fw], outputs=[fn])
    tape.backward(grads={fn: wp.array(g, dtype=wp.vec3)})
    ref = vw.grad.numpy().copy()
    ours = wp.zeros_like(vw.grad)
    wp.launch(hk.face_normals_backward, dim=nf,
              inputs=[vw, fw, wp.array(g / 2.0, dtype=wp.vec3), wp.array([2.0], dtype=float)],
              outputs=[ours])
    assert np.abs(ref).max() > 0.1
    np.testing.assert_allclose(ours.numpy(), ref, atol=1e-5 * np.abs(ref).max())
