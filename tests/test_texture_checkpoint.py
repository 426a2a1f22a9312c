"""Resume points of the texture stage: an interrupted optimisation or stage continues and
ends with the same texels as an uninterrupted run.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from texture_scene_util import cube_atlas, orbit_cameras, smooth_texture

from o2g_warp.texture import paint, refine
from o2g_warp.texture.checkpoint import Checkpoint, load_phase, save_phase
from o2g_warp.texture.render import render_mesh


class Interrupt(Exception):
    pass


@pytest.fixture(scope="module")
def views():
    atlas = cube_atlas()
    gt = smooth_texture(64, seed=1, cells=20)
    cams = orbit_cameras(5.0, 40.0, 96)
    imgs = [render_mesh(atlas.vertices, atlas.faces, atlas.uvs, gt, c)[0] * (0.9 + 0.04 * k)
            for k, c in enumerate(cams)]
    return paint.prepare_views(atlas, cams, imgs), np.full_like(gt, 0.5)


def _run(views, start, steps, ckpt=None, stop_at=None):
    def cb(step: int, _loss: float) -> None:
        if stop_at is not None and step == stop_at:
            raise Interrupt

    settings = paint.OptimiseSettings(steps, lr=0.02, learn_gain=True, gain_lr=0.01,
                                      views_per_step=2, ssim_crop=48, seed=3)
    return paint.optimise(start, views, settings, progress=False, callback=cb,
                          checkpoint=ckpt)


def test_optimise_resumes_bit_for_bit(views, tmp_path: Path) -> None:
    vs, start = views
    whole = _run(vs, start, 12)
    ck = Checkpoint(tmp_path / "ckpt.npz", "key-a", every_s=0.0)
    with pytest.raises(Interrupt):
        _run(vs, start, 12, ck, stop_at=6)
    assert ck.path.is_file()
    # A checkpoint of another run (other key) is ignored: starts from scratch.
    other = _run(vs, start, 3, Checkpoint(ck.path, "key-b", 1e9))
    assert np.array_equal(other.texture, _run(vs, start, 3).texture)
    resumed = _run(vs, start, 12, ck)
    assert np.array_equal(resumed.texture, whole.texture)
    assert np.array_equal(resumed.gains, whole.gains)
    assert np.array_equal(resumed.biases, whole.biases)
    assert resumed.losses == whole.losses
    assert len(resumed.losses) == 12


def test_phase_files_keyed(tmp_path: Path) -> None:
    tex = np.random.default_rng(0).random((8, 8, 3)).astype(np.float32)
    (tmp_path / "p_ckpt.npz").write_bytes(b"an older checkpoint of phase p")
    save_phase(tmp_path, "p", "k1", tex, np.ones((2, 3)), np.zeros((2, 3)), [0.5, 0.25],
               {"step_s": 0.1, "final_loss": float("nan")})
    assert not (tmp_path / "p_ckpt.npz").exists()  # the finished phase supersedes it
    got = load_phase(tmp_path, "p", "k1")
    assert got is not None and np.array_equal(got["texture"], tex)
    assert got["losses"] == [0.5, 0.25] and got["info"]["step_s"] == 0.1
    assert load_phase(tmp_path, "p", "k2") is None
    assert load_phase(tmp_path, "missing", "k1") is None
    (tmp_path / "bad.npz").write_bytes(b"not an npz")
    assert load_phase(tmp_path, "bad", "k1") is None


def test_refine_resumes_rounds(views, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from o2g_warp.texture.config import TextureConfig

    vs, start = views

    class Brighter:
        def restore(self, images: np.ndarray) -> np.ndarray:
            return np.clip(images * 1.1, 0, 1)

    cfg = TextureConfig(texture_size=64, refine_iterations=2, refine_steps=6, threads=2,
                        ssim_crop=48, checkpoint_s=0.0)
    sat, pseudo = vs[:4], vs[4:]
    g, b = np.ones((len(vs), 3), np.float32), np.zeros((len(vs), 3), np.float32)

    def go(resume=None):
        for v in vs:
            v.target_backup = getattr(v, "target_backup", v.target)
            v.target, v.loss_mask, v.gain_index, v.weight = v.target_backup, None, 0, 1.0
        for i, v in enumerate(sat):
            v.gain_index = i
        return refine.refine(start, sat, pseudo, Brighter(), cfg, g, b, progress=False,
                             resume=resume)

    whole = go()
    folder = tmp_path / "partial"
    calls = {"n": 0}
    real = paint.optimise

    def flaky(*a, **k):
        calls["n"] += 1
        if calls["n"] == 2:  # the second round: stop after its third step
            k["callback"] = lambda s, _l: (_ for _ in ()).throw(Interrupt) if s == 2 else None
        return real(*a, **k)

    monkeypatch.setattr(paint, "optimise", flaky)
    with pytest.raises(Interrupt):
        go((folder, "k"))
    assert (folder / "round0.npz").is_file() and (folder / "round1_ckpt.npz").is_file()
    monkeypatch.setattr(paint, "optimise", real)
    resumed = go((folder, "k"))
    assert np.array_equal(resumed.texture, whole.texture)
    assert resumed.losses == whole.losses
    assert [r["final_loss"] for r in resumed.rounds] == [r["final_loss"] for r in whole.rounds]
    assert not (folder / "round1_ckpt.npz").exists() and (folder / "round1.npz").is_file()
