"""Rasterizer and texture lookup against NumPy references; texel gradients vs finite
differences."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from o2g_warp.cameras import PinholeCamera
from o2g_warp.texture import raster


def ref_rasterize(proj: np.ndarray, faces: np.ndarray, h: int, w: int):
    """Brute-force per-pixel reference: every face tested at every pixel centre."""
    fid = np.full((h, w), -1, np.int64)
    depth = np.full((h, w), np.inf)
    bary = np.zeros((h, w, 3))
    margin = np.full((h, w), np.inf)  # distance of the decision to a tie or an edge
    ys, xs = np.mgrid[0:h, 0:w] + 0.5
    for f, (i, j, k) in enumerate(faces):
        a, b, c = proj[i].astype(np.float64), proj[j].astype(np.float64), proj[k].astype(np.float64)
        if min(a[2], b[2], c[2]) <= 1e-3:
            continue
        area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        w0 = ((c[0] - b[0]) * (ys - b[1]) - (c[1] - b[1]) * (xs - b[0])) / area
        w1 = ((a[0] - c[0]) * (ys - c[1]) - (a[1] - c[1]) * (xs - c[0])) / area
        w2 = 1 - w0 - w1
        bs = np.stack([w0, w1, w2], -1)
        inside = bs.min(-1) >= 0
        iz = w0 / a[2] + w1 / b[2] + w2 / c[2]
        z = 1 / iz
        margin = np.minimum(margin, np.where(np.abs(bs).min(-1) < 1e-4, 0, np.inf))
        closer = inside & (z < depth)
        tie = inside & (np.abs(z - depth) < 1e-4 * z)
        margin[tie] = 0
        fid[closer] = f
        depth[closer] = z[closer]
        pc = bs / np.array([a[2], b[2], c[2]]) / iz[..., None]
        bary[closer] = pc[closer]
    depth[fid < 0] = 0
    return fid, bary, depth, margin


def random_tris(rng: np.random.Generator, n: int, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    pts = []
    for _ in range(n):
        c = rng.uniform([0, 0], [w, h])
        for _ in range(3):
            p = c + rng.normal(0, 0.25 * min(h, w), 2)
            pts.append([p[0], p[1], rng.uniform(1.0, 10.0)])
    return np.array(pts, np.float32), np.arange(3 * n).reshape(n, 3)


@pytest.mark.parametrize("seed", [0, 1])
def test_raster_matches_numpy_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    h, w = 37, 53
    proj, faces = random_tris(rng, 12, h, w)
    r = raster.rasterize_projected(proj, faces, h, w, threads=2)
    fid, bary, depth, margin = ref_rasterize(proj, faces, h, w)
    clear = np.isinf(margin)
    assert clear.mean() > 0.8
    assert (r.face_id >= 0).sum() > 200, "triangles should cover a good part of the image"
    # coverage and depth order: identical face ids away from edges and depth ties
    np.testing.assert_array_equal(r.face_id[clear], fid[clear])
    hit = clear & (fid >= 0)
    np.testing.assert_allclose(r.depth[hit], depth[hit], rtol=1e-5)
    np.testing.assert_allclose(r.bary[hit], bary[hit], atol=2e-5)
    np.testing.assert_allclose(r.bary[hit].sum(-1), 1.0, atol=1e-5)
    assert np.all(r.bary[r.face_id < 0] == 0) and np.all(r.depth[r.face_id < 0] == 0)


def test_depth_order_independent_of_face_order() -> None:
    # two overlapping triangles: the near one (z=2) must win wherever both cover
    proj = np.array([[2, 2, 5], [30, 2, 5], [2, 30, 5], [4, 4, 2], [28, 6, 2], [6, 28, 2]],
                    np.float32)
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    a = raster.rasterize_projected(proj, faces, 32, 32)
    b = raster.rasterize_projected(proj, faces[::-1].copy(), 32, 32)
    both = (a.face_id >= 0)
    assert np.array_equal(both, b.face_id >= 0)
    near_a = a.face_id == 1
    near_b = b.face_id == 0
    assert near_a.sum() > 50
    assert np.array_equal(near_a, near_b)
    np.testing.assert_allclose(a.depth[near_a], 2.0, rtol=1e-6)


def test_threads_give_identical_result() -> None:
    rng = np.random.default_rng(3)
    proj, faces = random_tris(rng, 30, 64, 48)
    a = raster.rasterize_projected(proj, faces, 64, 48, threads=1)
    b = raster.rasterize_projected(proj, faces, 64, 48, threads=2)
    np.testing.assert_array_equal(a.face_id, b.face_id)
    np.testing.assert_array_equal(a.bary, b.bary)


def test_perspective_camera_depth_and_interpolation() -> None:
    # a tilted quad seen in perspective: depth and interpolated world position must match
    # the ray-plane intersection through each pixel centre
    cam = PinholeCamera.look_at([0.3, -4.0, 3.0], [0, 0, 0], [0, 0, 1], 50.0, 40, 30)
    verts = np.array([[-2, -2, 0], [2, -2, 0.5], [2, 2, 1.0], [-2, 2, 0.5]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    r = raster.rasterize(verts, faces, cam)
    m = r.mask
    assert m.mean() > 0.3
    pos = raster.interpolate(verts, faces, r)
    # plane z = 0.125 x + 0.125 y + 0.5 (passes through all four vertices)
    n = np.array([-0.125, -0.125, 1.0])
    o, d = cam.pixel_rays()
    s = (0.5 - o @ n) / (d @ n)
    X = o + s[..., None] * d
    np.testing.assert_allclose(pos[m], X[m], atol=2e-4)
    z = cam.world_to_camera(X)[..., 2]
    np.testing.assert_allclose(r.depth[m], z[m], rtol=1e-5)
    assert not m[X[..., 0] > 2.2].any()


def test_nothing_behind_camera() -> None:
    cam = PinholeCamera.look_at([0, 0, 5], [0, 0, 10], [0, 1, 0], 60.0, 20, 20)
    verts = np.array([[-1, -1, 0], [1, -1, 0], [0, 1, 0]], float)  # behind the camera
    r = raster.rasterize(verts, np.array([[0, 1, 2]]), cam)
    assert not r.mask.any()


def ref_bilinear(tex: np.ndarray, uv: np.ndarray) -> np.ndarray:
    th, tw = tex.shape[:2]
    x = uv[..., 0] * tw - 0.5
    y = (1 - uv[..., 1]) * th - 0.5
    x0 = np.floor(x).astype(int)
    y0 = np.floor(y).astype(int)
    ax = (x - x0)[..., None]
    ay = (y - y0)[..., None]

    def at(yy: np.ndarray, xx: np.ndarray) -> np.ndarray:
        return tex[np.clip(yy, 0, th - 1), np.clip(xx, 0, tw - 1)]

    return ((1 - ay) * ((1 - ax) * at(y0, x0) + ax * at(y0, x0 + 1))
            + ay * ((1 - ax) * at(y0 + 1, x0) + ax * at(y0 + 1, x0 + 1)))


def test_texture_lookup_matches_numpy() -> None:
    rng = np.random.default_rng(0)
    tex = rng.random((9, 13, 3)).astype(np.float32)
    uv = rng.uniform(-0.05, 1.05, (20, 30, 2)).astype(np.float32)
    fid = np.where(rng.random((20, 30)) < 0.8, 0, -1).astype(np.int32)
    out = raster.texture(tex, uv, fid, gain=np.array([1.1, 0.9, 1.0]), bias=np.array([0, .1, 0]))
    ref = ref_bilinear(tex, uv) * np.array([1.1, 0.9, 1.0]) + np.array([0, 0.1, 0])
    ref[fid < 0] = 0
    np.testing.assert_allclose(out, ref, atol=1e-5)
    # uv (0, 0) is the bottom-left corner: texel centre of the last row, first column
    c = raster.texture(tex, np.array([[[0.5 / 13, 0.5 / 9]]], np.float32),
                       np.zeros((1, 1), np.int32))
    np.testing.assert_allclose(c[0, 0], tex[-1, 0], atol=1e-6)


def test_gradients_match_finite_differences() -> None:
    rng = np.random.default_rng(1)
    th, tw, h, w = 6, 7, 10, 12
    tex0 = rng.random((th, tw, 3))
    uv = rng.uniform(0.0, 1.0, (h, w, 2)).astype(np.float32)
    fid = np.where(rng.random((h, w)) < 0.9, 0, -1).astype(np.int32)
    target = torch.tensor(rng.random((h, w, 3)), dtype=torch.float32)
    wts = torch.tensor(rng.random((h, w, 3)), dtype=torch.float32)

    def loss_of(tex: torch.Tensor, gain: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        img = raster.texture_torch(tex, gain, bias, 1, uv, fid)
        return (wts * (img - target) ** 2).sum()

    tex = torch.tensor(tex0, dtype=torch.float32, requires_grad=True)
    gain = torch.tensor([[1.0, 1.0, 1.0], [1.2, 0.8, 1.1]], requires_grad=True)
    bias = torch.tensor([[0.0, 0.0, 0.0], [0.05, -0.1, 0.0]], requires_grad=True)
    loss_of(tex, gain, bias).backward()
    assert tex.grad is not None and gain.grad is not None and bias.grad is not None
    assert float(tex.grad.abs().sum()) > 0
    assert torch.all(gain.grad[0] == 0) and torch.all(bias.grad[0] == 0)

    def fd(param: torch.Tensor, idx: tuple[int, ...], eps: float = 1e-2) -> float:
        with torch.no_grad():
            p = param.detach().clone()
            p[idx] += eps
            args = [tex.detach(), gain.detach(), bias.detach()]
            k = next(i for i, q in enumerate((tex, gain, bias)) if q is param)
            args[k] = p
            lp = float(loss_of(*args).double())
            p[idx] -= 2 * eps
            lm = float(loss_of(*args).double())
        return (lp - lm) / (2 * eps)

    checks = [(tex, (int(rng.integers(th)), int(rng.integers(tw)), int(rng.integers(3))))
              for _ in range(8)]
    checks += [(gain, (1, c)) for c in range(3)] + [(bias, (1, c)) for c in range(3)]
    for param, idx in checks:
        assert param.grad is not None
        an = float(param.grad[idx])
        num = fd(param, idx)
        assert abs(an - num) <= 2e-3 * max(1.0, abs(num)), (idx, an, num)


def test_texel_sorted_pixels_and_gradient_buffer() -> None:
    """The texel-sorted pixel list gives the image-order result (the gradient up to the
    order of float additions), and a caller's gradient buffer is added into and handed back.
    """
    rng = np.random.default_rng(2)
    th, tw, h, w = 16, 20, 24, 30
    tex0 = torch.tensor(rng.random((th, tw, 3)), dtype=torch.float32)
    uv = rng.uniform(0.0, 1.0, (h, w, 2)).astype(np.float32)
    fid = np.where(rng.random((h, w)) < 0.8, 3, -1).astype(np.int32)
    wts = torch.tensor(rng.random((h, w, 3)), dtype=torch.float32)
    gain = torch.tensor([[1.1, 0.9, 1.0]], requires_grad=True)
    bias = torch.tensor([[0.02, 0.0, -0.03]], requires_grad=True)
    plain = raster.pixel_list(fid)
    srt = raster.pixel_list(fid, (th, tw), uv)
    assert np.array_equal(plain, np.flatnonzero(fid.ravel() >= 0))
    assert sorted(srt.tolist()) == plain.tolist() and not np.array_equal(srt, plain)
    # the sort key is the first tap's texel, non-decreasing along the list
    q = uv.reshape(-1, 2)[srt]
    key = (np.clip(np.floor((1 - q[:, 1]) * th - 0.5), 0, th - 1) * tw
           + np.clip(np.floor(q[:, 0] * tw - 0.5), 0, tw - 1))
    assert np.all(np.diff(key) >= 0)

    grads = []
    for pix in (None, srt):
        tex = tex0.clone().requires_grad_(True)
        img = raster.texture_torch(tex, gain, bias, 0, uv, fid, pixels=pix)
        (wts * img).sum().backward()
        grads.append((img.detach(), tex.grad.clone(), gain.grad.clone(), bias.grad.clone()))
        gain.grad = bias.grad = None
    assert torch.equal(grads[0][0], grads[1][0])
    for a, b in zip(grads[0][1:], grads[1][1:], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)

    buf = torch.full((th, tw, 3), 0.5)
    tex = tex0.clone().requires_grad_(True)
    img = raster.texture_torch(tex, gain, bias, 0, uv, fid, tex_grad=buf, pixels=srt)
    (g,) = torch.autograd.grad((wts * img).sum(), [tex])
    assert g.data_ptr() == buf.data_ptr()
    torch.testing.assert_close(buf - 0.5, grads[1][1], rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="tex_grad"):
        raster.texture_torch(tex, gain, bias, 0, uv, fid, tex_grad=torch.zeros(3, 3, 3))
