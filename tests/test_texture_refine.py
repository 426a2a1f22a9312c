"""Refinement loop through onnxruntime with a tiny known ONNX model; pseudo drone grid."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from texture_scene_util import cube_atlas, orbit_cameras, smooth_texture, tiny_onnx

from o2g_warp.restorer.runtime import Restorer
from o2g_warp.texture import paint, raster
from o2g_warp.texture.config import TextureConfig
from o2g_warp.texture.pseudo_views import drone_grid, scene_scaled
from o2g_warp.texture.refine import make_target, masked_lowpass, refine
from o2g_warp.texture.render import render_mesh


def cube_scene(seed: int) -> tuple[paint.Atlas, int, np.ndarray, list,
                                   list[paint.PaintView], list[paint.PaintView], np.ndarray]:
    """A cube with a smooth 64^2 texture ``gt`` seen by 8 orbit cameras: the satellite views,
    the same cameras as pseudo views (no targets yet) and the back-projected start texture.
    """
    atlas = cube_atlas(1)
    size = 64
    gt = smooth_texture(size, seed=seed, cells=8) * 0.6 + 0.3
    cams = orbit_cameras(5.0, 40.0, 96, elevations=(-30, 30), azimuths=range(0, 360, 90))
    imgs = [render_mesh(atlas.vertices, atlas.faces, atlas.uvs, gt, c)[0] for c in cams]
    sat = paint.prepare_views(atlas, cams, imgs)
    pseudo = paint.prepare_views(atlas, cams, [None] * len(cams))
    tex, _ = paint.backproject(atlas, sat, size)
    return atlas, size, gt, cams, sat, pseudo, tex


def test_refine_follows_the_restorer(tmp_path: Path) -> None:
    atlas, size, _gt, cams, sat, pseudo, tex = cube_scene(1)
    # the "restorer" halves green and blue: the refined texture must follow it there
    model = tiny_onnx(tmp_path / "tiny.onnx", (1.0, 0.5, 0.5))
    restorer = Restorer(model, tile=0, threads=1)
    cfg = TextureConfig(texture_size=size, refine_iterations=2, refine_steps=25,
                        refine_sat_weight=0.0, refine_lr=0.02, ssim_weight=0.0,
                        views_per_step=2, refine_strength=1.0)
    out = tmp_path / "views"
    res = refine(tex, sat, pseudo, restorer, cfg, np.ones((len(cams), 3), np.float32),
                 np.zeros((len(cams), 3), np.float32), out_dir=out, progress=False)
    valid = raster.rasterize_uv(atlas.uvs, atlas.faces, size).face_id >= 0
    before = tex[valid].mean(0)
    after = res.texture[valid].mean(0)
    assert after[1] < 0.85 * before[1] and after[2] < 0.85 * before[2], (before, after)
    assert abs(after[0] - before[0]) < 0.05, (before, after)
    # the second round starts from a texture already closer to the first round's targets
    assert res.rounds[1]["restore_change"] < res.rounds[0]["restore_change"]
    assert len(res.rounds) == 2
    stems = [Path(v.name).stem for v in pseudo]
    for k in range(2):
        for s in stems:
            assert (out / f"round{k}" / f"{s}_render.png").is_file()
            assert (out / f"round{k}" / f"{s}_restored.png").is_file()
            assert (out / f"round{k}" / f"{s}_target.png").is_file()
        assert (out / f"round{k}_sheet.png").is_file()


def test_refine_keeps_satellite_loss(tmp_path: Path) -> None:
    atlas, size, gt, cams, sat, pseudo, tex = cube_scene(2)
    model = tiny_onnx(tmp_path / "tiny.onnx", (1.0, 0.5, 0.5))
    cfg_free = TextureConfig(texture_size=size, refine_iterations=1, refine_steps=25,
                             refine_sat_weight=0.0, refine_lr=0.02, ssim_weight=0.0,
                             gain_bias=False)
    cfg_kept = TextureConfig(texture_size=size, refine_iterations=1, refine_steps=25,
                             refine_sat_weight=4.0, refine_lr=0.02, ssim_weight=0.0,
                             gain_bias=False)
    ones, zeros = np.ones((len(cams), 3), np.float32), np.zeros((len(cams), 3), np.float32)
    r = Restorer(model, tile=0, threads=1)
    free = refine(tex, sat, pseudo, r, cfg_free, ones, zeros, progress=False)
    kept = refine(tex, sat, pseudo, r, cfg_kept, ones, zeros, progress=False)
    valid = raster.rasterize_uv(atlas.uvs, atlas.faces, size).face_id >= 0
    assert paint.psnr(kept.texture, gt, valid) > paint.psnr(free.texture, gt, valid) + 1.0


def test_drone_grid_geometry() -> None:
    alt, spacing = scene_scaled(450.0, 150.0, 200.0, 1000.0)
    assert alt == pytest.approx(90.0) and spacing == pytest.approx(30.0)
    cams = drone_grid((-50, -40), (50, 40), 2.0, alt, 45.0, spacing, 4, 64, 48, 60.0)
    nx, ny = 4, 3  # floor(100 / 30) + 1, floor(80 / 30) + 1
    assert len(cams) == nx * ny * 4
    assert len({c.name for c in cams}) == len(cams)
    for c in cams:
        f = c.forward
        pitch = math.degrees(math.asin(-f[2]))
        assert pitch == pytest.approx(45.0, abs=1e-6)
        assert c.center[2] == pytest.approx(2.0 + alt)
        # the optical axis meets the ground inside the area
        s = (2.0 - c.center[2]) / f[2]
        hit = c.center + s * f
        assert -50 <= hit[0] <= 50 and -40 <= hit[1] <= 40
        assert c.width == 64 and c.height == 48
    headings = {round(math.degrees(math.atan2(c.forward[0], c.forward[1]))) % 360 for c in cams}
    assert headings == {0, 90, 180, 270}
    nadir = drone_grid((0, 0), (1, 1), 0.0, 10.0, 90.0, 5.0, 2, 8, 8, 30.0)
    assert len(nadir) == 2 and all(c.forward[2] == pytest.approx(-1.0) for c in nadir)


def test_pseudo_cameras_clip_to_aoi_and_scale() -> None:
    from o2g_warp.texture.paint import Atlas
    from o2g_warp.texture.pipeline import pseudo_cameras

    v = np.array([[-100, -100, 0], [100, -100, 0], [100, 100, 0], [-100, 100, 5.0]])
    atlas = Atlas(v, np.array([[0, 1, 2], [0, 2, 3]], np.int32),
                  np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32))
    cfg = TextureConfig(pseudo_width=16, pseudo_height=16)
    full = pseudo_cameras(atlas, cfg)  # extent 200 m: altitude 90 m, spacing 30 m
    assert len(full) == 7 * 7 * 4
    # the AOI is the scene: 40 m across -> altitude 18 m, spacing 6 m, targets inside it
    clipped = pseudo_cameras(atlas, cfg, aoi=(-20.0, -20.0, 20.0, 20.0))
    assert len(clipped) == 7 * 7 * 4
    ground = float(np.percentile(v[:, 2], 2.0))
    for c in clipped:
        assert c.center[2] == pytest.approx(ground + 18.0)
        hit = c.center + (ground - c.center[2]) / c.forward[2] * c.forward
        assert np.all(np.abs(hit[:2]) <= 20.0 + 1e-6)
    cfg_max = TextureConfig(pseudo_width=16, pseudo_height=16, pseudo_max_views=10)
    assert len(pseudo_cameras(atlas, cfg_max)) == 10


def test_erode_keeps_interior_only() -> None:
    from o2g_warp.texture.refine import _erode

    m = np.zeros((20, 20), bool)
    m[:, :12] = True
    e = _erode(m, 3)
    assert e[:, :9].all() and not e[:, 9:].any()  # image borders are not eroded
    assert _erode(m, 0) is m


def test_refine_strength_scales_the_restorers_pull(tmp_path: Path) -> None:
    atlas, size, _gt, cams, sat, pseudo, tex = cube_scene(3)
    restorer = Restorer(tiny_onnx(tmp_path / "tiny.onnx", (1.0, 0.5, 1.0)), tile=0, threads=1)
    ones, zeros = np.ones((len(cams), 3), np.float32), np.zeros((len(cams), 3), np.float32)
    valid = raster.rasterize_uv(atlas.uvs, atlas.faces, size).face_id >= 0
    drop = {}
    for strength in (1.0, 0.5, 0.0):
        cfg = TextureConfig(texture_size=size, refine_iterations=1, refine_steps=30,
                            refine_sat_weight=0.0, refine_lr=0.02, ssim_weight=0.0,
                            refine_strength=strength)
        res = refine(tex, sat, pseudo, restorer, cfg, ones, zeros, progress=False)
        drop[strength] = 1.0 - res.texture[valid][:, 1].mean() / tex[valid][:, 1].mean()
        assert res.rounds[0]["target_change"] == pytest.approx(
            strength * res.rounds[0]["restore_change"], rel=1e-3, abs=1e-6)
    # the green target is 0.5, 0.75 and 1.0 times the render: the texture follows it
    assert drop[1.0] > 0.3 and 0.12 < drop[0.5] < 0.7 * drop[1.0], drop
    assert abs(drop[0.0]) < 0.01, drop


def test_make_target_blend_and_lowfreq_anchor() -> None:
    rng = np.random.default_rng(0)
    h, w = 48, 64
    mask = np.zeros((h, w), bool)
    mask[4:44, 6:50] = True
    render = (0.3 + 0.4 * rng.random((h, w, 3))).astype(np.float32)
    restored = render + rng.normal(0, 0.05, (h, w, 3)).astype(np.float32)
    m3 = mask[..., None]
    np.testing.assert_allclose(make_target(render, restored, mask, 0.0), render * m3, atol=1e-6)
    np.testing.assert_allclose(make_target(render, restored, mask, 1.0),
                               np.clip(restored, 0, 1) * m3, atol=1e-6)
    half = make_target(render, restored, mask, 0.5)
    np.testing.assert_allclose(half, np.clip(0.5 * (render + restored), 0, 1) * m3, atol=1e-6)
    # a colour shift is low frequency: the anchor removes it and keeps the render
    shifted = render + np.array([0.1, -0.05, 0.02], np.float32)
    anch = make_target(render, shifted, mask, 1.0, lowfreq_sigma_px=4.0)
    np.testing.assert_allclose(anch[mask], render[mask], atol=1e-5)
    # fine detail (a one-pixel checkerboard) passes through the anchor almost unchanged
    yy, xx = np.mgrid[:h, :w]
    detail = (0.05 * (((yy + xx) % 2) * 2 - 1))[..., None].astype(np.float32)
    kept = make_target(render, render + detail, mask, 1.0, lowfreq_sigma_px=4.0) - render
    inner = np.zeros_like(mask)
    inner[12:36, 14:42] = True
    corr = (kept[inner] * detail[inner]).sum() / (detail[inner] ** 2).sum()
    assert corr > 0.9, corr


def test_masked_lowpass_ignores_empty_pixels() -> None:
    mask = np.zeros((40, 40), bool)
    mask[10:30, 5:25] = True
    img = np.where(mask[..., None], np.float32(0.6), np.float32(0.0)) * np.ones((1, 1, 3))
    lp = masked_lowpass(img.astype(np.float32), mask, 3.0)
    np.testing.assert_allclose(lp[mask], 0.6, atol=1e-5)  # no darkening at the silhouette
    # a linear ramp is its own Gaussian blur away from the mask's border
    ramp = np.linspace(0.2, 0.8, 40, dtype=np.float32)[None, :, None] * np.ones((40, 1, 3),
                                                                                np.float32)
    wide = np.zeros((40, 40), bool)
    wide[:, 2:38] = True
    lr = masked_lowpass(ramp * wide[..., None], wide, 3.0)
    np.testing.assert_allclose(lr[:, 15:25], ramp[:, 15:25], atol=1e-4)


def test_refine_ssim_weight_reaches_the_optimiser(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    _atlas, size, _gt, cams, sat, pseudo, tex = cube_scene(4)
    restorer = Restorer(tiny_onnx(tmp_path / "tiny.onnx", (1.0, 1.0, 1.0)), tile=0, threads=1)
    ones, zeros = np.ones((len(cams), 3), np.float32), np.zeros((len(cams), 3), np.float32)
    seen: list[float] = []
    real = paint.optimise

    def spy(texture: np.ndarray, views: list, settings: paint.OptimiseSettings,
            **kwargs: object) -> paint.OptimiseResult:
        seen.append(settings.ssim_weight)
        return real(texture, views, settings, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(paint, "optimise", spy)
    for weight in (-1.0, 0.0, 1.5):
        cfg = TextureConfig(texture_size=size, refine_iterations=1, refine_steps=2,
                            ssim_weight=0.3, refine_ssim_weight=weight)
        refine(tex, sat, pseudo, restorer, cfg, ones, zeros, progress=False)
    # negative: the stage's own SSIM weight
    assert seen == [0.3, 0.0, 1.5]


def test_oracle_restorer_hands_back_the_truth_in_order() -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    try:
        from oracle_texture import OracleRestorer
    finally:
        sys.path.pop(0)
    truths = [np.full((4, 5, 3), k / 10, np.float32) for k in range(3)]
    oracle = OracleRestorer(truths)
    renders = np.zeros((2, 4, 5, 3), np.float32)
    first = oracle.restore(renders)
    second = oracle.restore(renders)  # the third view, then round 2 starts again
    np.testing.assert_array_equal(first, np.stack(truths[:2]))
    np.testing.assert_array_equal(second, np.stack([truths[2], truths[0]]))
    with pytest.raises(ValueError, match="not restored in order"):
        oracle.restore(np.zeros((1, 3, 3, 3), np.float32))
