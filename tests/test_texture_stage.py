"""`o2g texture` end to end on a toy city workspace (test preset, tiny ONNX restorer)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from texture_scene_util import city_mesh, unwrap, write_texture_workspace

from o2g_warp import cli
from o2g_warp.cameras import PinholeCamera
from o2g_warp.colmap_io import write_model
from o2g_warp.images import read_image
from o2g_warp.workspace import Workspace


def sat_cameras() -> list[PinholeCamera]:
    cams = []
    for i, (az, off) in enumerate([(0, 8), (90, 12), (180, 10), (270, 15), (45, 20)]):
        d = np.array([math.sin(math.radians(az)), math.cos(math.radians(az)), 0.0])
        eye = np.array([0, 0, 300.0]) - 300.0 * math.tan(math.radians(off)) * d
        cams.append(PinholeCamera.look_at(eye, [0, 0, 0], d, 9.0, 160, 160, f"sat_{i}.png"))
    return cams


@pytest.fixture(scope="module")
def city_ws(tmp_path_factory: pytest.TempPathFactory) -> tuple[Workspace, Path]:
    atlas = unwrap(city_mesh())
    return write_texture_workspace(tmp_path_factory.mktemp("city"), atlas,
                                   np.zeros(len(atlas.faces), np.int32), sat_cameras())


def test_stage_runs_and_skips(city_ws, capsys: pytest.CaptureFixture[str]) -> None:
    ws, model = city_ws
    argv = ["texture", "-w", str(ws.root), "--preset", "test", "-q",
            "--set", f'restorer_model="{model}"']
    assert cli.main(argv) == 0
    for p in (ws.texture_image, ws.texture_base_image, ws.texture_mesh, ws.texture_mtl,
              ws.texture_metrics, ws.texture_pictures_dir / "atlas.png",
              ws.texture_pictures_dir / "loss.png", ws.texture_pictures_dir / "test_views.png",
              ws.manifest("texture")):
        assert p.is_file(), p
    assert not ws.texture_partial_dir.exists()  # resume points go once the stage is done
    tex = read_image(ws.texture_image)
    assert tex.shape == (128, 128, 3)
    for kind in ("base", "refined"):
        for name in ("test_20m_0.png", "test_20m_1.png", "test_40m_2.png"):
            img = read_image(ws.texture_test_views_dir / kind / name)
            assert img.shape == (32, 48, 3)
    assert len(list((ws.texture_views_dir / "round1").glob("*_restored.png"))) == 4
    m = json.loads(ws.texture_metrics.read_text())
    assert list(m["test_views"]["by_altitude"]) == ["20", "40", "other"]
    b = m["test_views"]["by_altitude"]["20"]["base"]
    assert b["psnr_mesh"] > 15.0, b  # the toy texture is recovered, roughly, from 5 views
    assert m["satellite_views"] == 5 and m["pseudo_views"] == 4
    obj = ws.texture_mesh.read_text()
    assert obj.startswith("mtllib mesh.mtl") and "\nvt " in obj and "\nf " in obj
    assert "map_Kd texture.png" in ws.texture_mtl.read_text()
    err = capsys.readouterr().err
    assert "test 20 m: PSNR" in err and "test held-out views: PSNR" in err
    assert cli.main(argv) == 0
    assert "up to date" in capsys.readouterr().err


def test_stage_without_atlas(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ws = Workspace(tmp_path)
    write_model(ws.sparse_dir, sat_cameras()[:1])
    assert cli.main(["texture", "-w", str(tmp_path), "--preset", "test", "-q"]) == 2
    err = capsys.readouterr().err
    assert "atlas.npz" in err and "o2g geometry" in err


def test_interrupted_stage_resumes(city_ws, tmp_path: Path,
                                   monkeypatch: pytest.MonkeyPatch) -> None:
    import shutil

    from o2g_warp.texture import paint

    ws0, model = city_ws
    copies = []
    for name in ("whole", "resumed"):
        root = tmp_path / name
        shutil.copytree(ws0.root, root, ignore=shutil.ignore_patterns("texture"))
        copies.append(Workspace(root))
    argv = ["texture", "--preset", "test", "-q", "--set", f'restorer_model="{model}"',
            "--set", "checkpoint_s=0"]
    assert cli.main([*argv, "-w", str(copies[0].root)]) == 0

    real = paint.optimise
    calls = {"n": 0}

    class Stop(Exception):
        pass

    def stop_in_round1(*a, **k):
        calls["n"] += 1
        if calls["n"] == 2:  # base, then the first refinement round: stop at its step 3
            def cb(step: int, _loss: float) -> None:
                if step == 2:
                    raise Stop
            k["callback"] = cb
        return real(*a, **k)

    monkeypatch.setattr(paint, "optimise", stop_in_round1)
    with pytest.raises(Stop):
        cli.main([*argv, "-w", str(copies[1].root)])
    partial = copies[1].texture_partial_dir
    assert sorted(p.name for p in partial.iterdir()) == ["base.npz", "round0_ckpt.npz"]
    assert not copies[1].texture_image.exists()
    monkeypatch.setattr(paint, "optimise", real)
    assert cli.main([*argv, "-w", str(copies[1].root)]) == 0
    assert not partial.exists()
    for p in ("texture.png", "texture_base.png"):
        a, b = (read_image(c.root / "texture" / p) for c in copies)
        assert np.array_equal(a, b), p
    m = [json.loads(c.texture_metrics.read_text()) for c in copies]
    assert not m[0]["resumed"] and m[1]["resumed"]
    assert set(m[1]["phase_wall_s"]) == {"base", "refine 1", "refine 2"}
    assert all(t > 0 for t in m[1]["phase_wall_s"].values())
    for mm in m:
        mm["test_views"].pop("render_s_per_mpix")
    assert m[0]["test_views"] == m[1]["test_views"]  # the scores, not the timing
