"""Back-projection and optimisation of a texture; bad inputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from texture_scene_util import cube_atlas, orbit_cameras, smooth_texture

from o2g_warp.cameras import PinholeCamera
from o2g_warp.errors import InputError
from o2g_warp.texture import paint, raster
from o2g_warp.texture.losses import ssim_map, view_loss
from o2g_warp.texture.render import render_mesh


@pytest.fixture(scope="module")
def cube_scene():
    atlas = cube_atlas()
    size = 128
    gt = smooth_texture(size, seed=0, cells=40)
    cams = orbit_cameras(5.0, 40.0, 128)
    imgs = [render_mesh(atlas.vertices, atlas.faces, atlas.uvs, gt, c)[0] for c in cams]
    valid = raster.rasterize_uv(atlas.uvs, atlas.faces, size).face_id >= 0
    return atlas, gt, cams, imgs, valid


def test_paint_cube_recovers_texture(cube_scene) -> None:
    atlas, gt, cams, imgs, valid = cube_scene
    views = paint.prepare_views(atlas, cams, imgs)
    assert len(views) == len(cams)
    tex, weight = paint.backproject(atlas, views, gt.shape[0])
    assert (weight[valid] > 0).mean() > 0.99
    p_bp = paint.psnr(tex, gt, valid)
    start = np.full_like(gt, 0.5)
    res = paint.optimise(start, views, paint.OptimiseSettings(30, lr=0.03, learn_gain=False),
                         progress=False)
    p_opt_grey = paint.psnr(res.texture, gt, valid)
    res2 = paint.optimise(tex, views, paint.OptimiseSettings(10, lr=0.005, learn_gain=False),
                          progress=False)
    p_opt = paint.psnr(res2.texture, gt, valid)
    print(f"PSNR back-projection {p_bp:.1f} dB, optimised {p_opt:.1f} dB, "
          f"from grey {p_opt_grey:.1f} dB")
    assert p_bp >= 30.0
    assert p_opt >= 30.0
    assert p_opt >= p_bp + 1.0  # optimisation undoes the resampling blur of back-projection
    # optimisation alone, from a flat grey start, must move far towards the truth
    assert p_opt_grey > paint.psnr(start, gt, valid) + 8.0
    assert res.losses[-1] < res.losses[0]


def test_gain_bias_absorb_per_image_colour(cube_scene) -> None:
    atlas, gt, cams, imgs, _valid = cube_scene
    imgs = list(imgs)
    gain = np.array([1.3, 0.8, 1.0], np.float32)
    imgs[3] = imgs[3] * gain  # one image taken "on another date"
    views = paint.prepare_views(atlas, cams, imgs)
    tex, _ = paint.backproject(atlas, views, gt.shape[0])
    settings = paint.OptimiseSettings(40, lr=0.005, gain_lr=0.01, learn_gain=True,
                                      gain_reg=1e-4, views_per_step=4)
    res = paint.optimise(tex, views, settings, progress=False)
    g3 = res.gains[3] / res.gains[[i for i in range(len(cams)) if i != 3]].mean(0)
    assert g3[0] > 1.1 and g3[1] < 0.92, g3


def test_fill_holes() -> None:
    tex = np.zeros((8, 8, 3), np.float32)
    valid = np.zeros((8, 8), bool)
    tex[:4], valid[:4] = 0.2, True
    tex[6:, 6:], valid[6:, 6:] = 0.9, True
    out = paint.fill_holes(tex, valid)
    np.testing.assert_array_equal(out[valid], tex[valid])
    assert np.all((out >= 0.2 - 1e-6) & (out <= 0.9 + 1e-6))
    assert abs(out[5, 7, 0] - 0.9) < abs(out[5, 7, 0] - 0.2)
    assert abs(out[4, 0, 0] - 0.2) < abs(out[4, 0, 0] - 0.9)


def test_ssim_matches_kornia() -> None:
    import kornia

    rng = np.random.default_rng(0)
    a = torch.tensor(rng.random((1, 3, 30, 40)), dtype=torch.float32)
    b = (a + 0.1 * torch.tensor(rng.standard_normal((1, 3, 30, 40)), dtype=torch.float32))
    ours = ssim_map(a, b, 11)
    ref = kornia.metrics.ssim(a, b, 11)
    np.testing.assert_allclose(ours.numpy(), ref.numpy(), atol=1e-4)


def test_view_loss_gradient_fd() -> None:
    rng = np.random.default_rng(2)
    pred = torch.tensor(rng.random((16, 18, 3)), dtype=torch.float64, requires_grad=True)
    tgt = torch.tensor(rng.random((16, 18, 3)), dtype=torch.float64)
    mask = torch.tensor(rng.random((16, 18)) < 0.8, dtype=torch.float64)
    loss = view_loss(pred, tgt, mask, 1.0, 0.5, 7)
    (g,) = torch.autograd.grad(loss, [pred])
    for _ in range(4):  # directional central differences, float64
        d = torch.tensor(rng.standard_normal(pred.shape), dtype=torch.float64)
        eps = 1e-5
        with torch.no_grad():
            num = (view_loss(pred + eps * d, tgt, mask, 1.0, 0.5, 7)
                   - view_loss(pred - eps * d, tgt, mask, 1.0, 0.5, 7)) / (2 * eps)
        assert abs(float((g * d).sum()) - float(num)) < 1e-6 * max(1.0, abs(float(num)))


def test_atlas_without_uvs(tmp_path: Path) -> None:
    p = tmp_path / "atlas.npz"
    np.savez(p, vertices=np.zeros((3, 3)), faces=np.array([[0, 1, 2]]))
    with pytest.raises(InputError, match="no UV"):
        paint.load_atlas(p)
    np.savez(p, vertices=np.eye(3), faces=np.array([[0, 1, 2]]), uvs=np.zeros((2, 2)))
    with pytest.raises(InputError, match="uvs must have shape"):
        paint.load_atlas(p)
    with pytest.raises(InputError, match="not found"):
        paint.load_atlas(tmp_path / "missing.npz")


def test_cameras_that_see_nothing(cube_scene) -> None:
    atlas = cube_scene[0]
    away = [PinholeCamera.look_at([0, 0, 10], [0, 0, 20], [0, 1, 0], 40, 32, 32, "a.png"),
            PinholeCamera.look_at([30, 0, 0], [60, 0, 0], [0, 0, 1], 40, 32, 32, "b.png")]
    imgs = [np.zeros((32, 32, 3), np.float32)] * 2
    with pytest.raises(InputError, match="sees the mesh"):
        paint.prepare_views(atlas, away, imgs, source="sparse")


def test_image_camera_size_mismatch(cube_scene) -> None:
    atlas, _, cams, imgs, _ = cube_scene
    with pytest.raises(InputError, match="camera is 128x128"):
        paint.prepare_views(atlas, cams[:1], [imgs[0][:100]])


def test_backproject_row_bands_equal_one_launch(cube_scene) -> None:
    atlas, gt, cams, imgs, _valid = cube_scene
    views = paint.prepare_views(atlas, cams, imgs)
    one = paint.backproject(atlas, views, gt.shape[0], threads=1)
    for th in (2, 3):
        banded = paint.backproject(atlas, views, gt.shape[0], threads=th)
        assert np.array_equal(one[0], banded[0]) and np.array_equal(one[1], banded[1])
