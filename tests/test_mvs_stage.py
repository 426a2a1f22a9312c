"""``o2g mvs`` end to end on a crafted workspace: outputs, skip, external input, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mvs_scene_util import (
    PLANE,
    intersect_plane,
    make_workspace,
    plane_rig,
)

from o2g_warp.cli import main as cli
from o2g_warp.errors import InputError
from o2g_warp.mvs.config import MVSConfig
from o2g_warp.mvs.pipeline import run_mvs
from o2g_warp.pointcloud import PointCloud, read_points, write_ply
from o2g_warp.views import ViewMeta


@pytest.fixture(scope="module")
def rig():
    return plane_rig()


@pytest.fixture
def ws(tmp_path, rig):
    cams, imgs = rig
    return make_workspace(tmp_path / "ws", cams, imgs)


def plane_err(xyz):
    return np.abs(xyz[:, 2] - (PLANE[0] * xyz[:, 0] + PLANE[1] * xyz[:, 1] + PLANE[2]))


def test_stage_writes_cloud_depths_picture_and_skips(ws, capsys):
    assert cli(["mvs", "-w", str(ws.root), "--preset", "test", "-q"]) == 0
    pc = read_points(ws.mvs_points)
    assert len(pc) > 500 and pc.rgb is not None and pc.normals is not None
    assert np.median(plane_err(pc.xyz)) < 0.25
    assert np.percentile(plane_err(pc.xyz), 95) < 1.0
    assert np.all(np.abs(pc.xyz[:, :2]) <= 15.0 + 1e-6)  # cropped to the aoi
    depth_files = sorted(p.name for p in ws.mvs_depth_dir.iterdir())
    assert depth_files == [f"view_0{i}.npz" for i in range(4)]
    with np.load(ws.mvs_depth_dir / "view_00.npz") as z:
        assert z["depth"].shape == (64, 64) and (z["depth"] > 0).mean() > 0.8
    assert ws.mvs_dsm_png.stat().st_size > 5000
    man = json.loads(ws.manifest("mvs").read_text())
    assert man["extra"]["points"] == len(pc)
    assert {"load", "sweep", "fusion", "write"} <= set(man["steps_s"])
    assert not ws.mvs_partial_dir.exists()  # per-view resume files go once the stage is done
    capsys.readouterr()
    assert cli(["mvs", "-w", str(ws.root), "--preset", "test", "-q"]) == 0
    assert "up to date" in capsys.readouterr().err


def test_test_views_are_not_used(tmp_path, rig):
    cams, imgs = rig
    views = {c.name: ViewMeta(split="test" if i == 3 else "train") for i, c in enumerate(cams)}
    w = make_workspace(tmp_path / "ws", cams, imgs, views=views)
    res = run_mvs(w, MVSConfig(num_neighbours=2, sgm_paths=4, outlier_k=8), progress=False)
    assert "view_03.png" not in res.stats["views"]
    assert len(res.depth_maps) == 3


def test_external_points(ws, tmp_path):
    rng = np.random.default_rng(0)
    xy = rng.uniform(-12, 12, (3000, 2))
    xyz = np.c_[xy, PLANE[0] * xy[:, 0] + PLANE[1] * xy[:, 1] + PLANE[2]]
    f = tmp_path / "lidar.ply"
    write_ply(f, PointCloud(xyz))
    assert cli(["mvs", "-w", str(ws.root), "--preset", "test", "-q", "--points", str(f)]) == 0
    pc = read_points(ws.mvs_points)
    assert len(pc) > 2900 and pc.normals is not None and pc.rgb is not None
    assert plane_err(pc.xyz).max() < 1e-6
    # The same cloud in UTM-like coordinates: refused, nothing written.
    ws.mvs_points.unlink()
    g = tmp_path / "utm.ply"
    write_ply(g, PointCloud(xyz + np.array([435000.0, 3350000.0, 0.0])))
    with pytest.raises(InputError, match="another frame") as e:
        run_mvs(ws, MVSConfig(), points=g, progress=False)
    assert "utm.ply" in str(e.value)
    assert not ws.mvs_points.exists()


def test_external_ascii_ply_points(ws, tmp_path, capsys):
    rng = np.random.default_rng(1)
    xy = rng.uniform(-12, 12, (800, 2))
    z = PLANE[0] * xy[:, 0] + PLANE[1] * xy[:, 1] + PLANE[2]
    f = tmp_path / "ascii.ply"
    body = "".join(f"{x:.6f} {y:.6f} {h:.6f} 200 100 50\n" for x, y, h in zip(*xy.T, z,
                                                                            strict=True))
    f.write_text("ply\nformat ascii 1.0\ncomment made by hand\nelement vertex 800\n"
                 "property float x\nproperty float y\nproperty float z\nproperty uchar red\n"
                 "property uchar green\nproperty uchar blue\nelement face 0\n"
                 "property list uchar int vertex_indices\nend_header\n" + body)
    assert cli(["mvs", "-w", str(ws.root), "--preset", "test", "-q", "--points", str(f)]) == 0
    pc = read_points(ws.mvs_points)
    assert len(pc) > 750 and plane_err(pc.xyz).max() < 1e-5
    assert np.all(pc.rgb == np.array([200, 100, 50], np.uint8))
    # Too few points: the error names the points file, not sparse/.
    ws.mvs_points.unlink()
    few = tmp_path / "few.ply"
    write_ply(few, PointCloud(np.c_[xy[:20], z[:20]]))
    capsys.readouterr()
    assert cli(["mvs", "-w", str(ws.root), "--preset", "test", "-q", "--points", str(few)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "few.ply" in err and "min_points 50" in err
    assert "sparse" not in err and not ws.mvs_points.exists()


def test_external_depths(ws, tmp_path, rig):
    cams, _ = rig
    d = tmp_path / "learned"
    d.mkdir()
    for c in cams:
        half = c.scaled(0.5)
        uv = np.stack(np.meshgrid(np.arange(32) + 0.5, np.arange(32) + 0.5), -1)
        X = intersect_plane(half, uv, *PLANE)
        np.savez(d / f"{c.name[:-4]}.npz", depth=half.world_to_camera(X)[..., 2])
    res = run_mvs(ws, MVSConfig(outlier_k=8), depths=d, progress=False)
    assert len(res.depth_maps) == 4 and res.depth_maps[0].depth.shape == (32, 32)
    assert plane_err(res.cloud.xyz).max() < 0.2
    assert ws.mvs_points.exists()
    bad = tmp_path / "bad"
    bad.mkdir()
    np.savez(bad / "view_00.npz", depth=np.ones((10, 30)))
    with pytest.raises(InputError, match="aspect"):
        run_mvs(ws, MVSConfig(), depths=bad, progress=False)
    empty = tmp_path / "none"
    empty.mkdir()
    with pytest.raises(InputError, match="no depth map matches"):
        run_mvs(ws, MVSConfig(), depths=empty, progress=False)


def test_one_image_is_refused(tmp_path, rig):
    cams, imgs = rig
    w = make_workspace(tmp_path / "ws", cams[:1], imgs[:1])
    with pytest.raises(InputError, match="at least 2"):
        run_mvs(w, MVSConfig(), progress=False)


def test_views_that_do_not_overlap(tmp_path, rig):
    from o2g_warp.cameras import PinholeCamera

    cams, imgs = rig
    fov = cams[0].fov_deg()[0]
    far = PinholeCamera.look_at((5000, 0, 500), (5000, 0, 0), (0, 1, 0), fov, 64, 64,
                                "far.png")
    w = make_workspace(tmp_path / "ws", [cams[0], far], [imgs[0], imgs[1]])
    with pytest.raises(InputError, match="no two views overlap") as e:
        run_mvs(w, MVSConfig(), progress=False)
    assert "0% footprint" in str(e.value) or "overlap of any pair is 0%" in str(e.value)
    assert not w.mvs_points.exists()
    # Via the CLI: exit status 2 and a one-line message.
    assert cli(["mvs", "-w", str(w.root), "-q"]) == 2


def test_image_size_mismatch(tmp_path, rig):
    cams, imgs = rig
    w = make_workspace(tmp_path / "ws", cams, imgs)
    from o2g_warp.atomic import save_image

    save_image(w.images_dir / cams[2].name, imgs[2][:50])
    with pytest.raises(InputError, match="64x50 pixels but its camera") as e:
        run_mvs(w, MVSConfig(), progress=False)
    assert cams[2].name in str(e.value)


def test_untextured_scene_gives_an_error_not_an_empty_cloud(tmp_path, rig):
    cams, imgs = rig
    flat = [np.full_like(i, 0.5) for i in imgs]
    w = make_workspace(tmp_path / "ws", cams, flat)
    with pytest.raises(InputError, match="fused cloud has 0 points"):
        run_mvs(w, MVSConfig(), progress=False)
    assert not w.mvs_points.exists()


def test_heldout_reprojection_and_noise(tmp_path, rig):
    from o2g_warp.mvs.evaluate import cloud_noise_m, heldout_reprojection

    cams, imgs = rig
    views = {c.name: ViewMeta(split="test" if i == 3 else "train") for i, c in enumerate(cams)}
    w = make_workspace(tmp_path / "ws", cams, imgs, views=views)
    res = run_mvs(w, MVSConfig(num_neighbours=2, sgm_paths=4, outlier_k=8), progress=False)
    rep = heldout_reprojection(w)
    v = rep["views"]["view_03.png"]
    assert v["coverage"] > 0.5
    assert v["grey_correlation"] > 0.8
    assert v["grey_correlation"] > v["grey_correlation_flattened"] + 0.01
    assert rep["noise_m"] == pytest.approx(cloud_noise_m(res.cloud.xyz))
    rng = np.random.default_rng(0)
    xy = rng.uniform(-10, 10, (5000, 2))
    for sigma in (0.0, 0.2):
        z = rng.normal(0, sigma, len(xy)) if sigma else np.zeros(len(xy))
        noise = cloud_noise_m(np.c_[xy, z])
        assert noise == pytest.approx(sigma, abs=0.05)


def test_evaluate_synthetic_on_crafted_truth(ws):
    from o2g_warp.atomic import save_npz
    from o2g_warp.mvs.evaluate import evaluate_synthetic

    cell, half = 0.5, 12.0
    n = int(2 * half / cell)
    xs = -half + (np.arange(n) + 0.5) * cell
    ys = half - (np.arange(n) + 0.5) * cell
    X, Y = np.meshgrid(xs, ys)
    dsm = PLANE[0] * X + PLANE[1] * Y + PLANE[2]
    save_npz(ws.gt_dsm, dsm=dsm.astype(np.float32), origin=np.array([-half, half]),
             gsd=np.float64(cell), valid=np.ones((n, n), bool), water=np.zeros((n, n), bool))
    rng = np.random.default_rng(1)
    xy = rng.uniform(-half, half, (4000, 2))
    pts = np.c_[xy, PLANE[0] * xy[:, 0] + PLANE[1] * xy[:, 1] + PLANE[2]]
    nrm = np.tile(np.array([-PLANE[0], -PLANE[1], 1.0]) / np.linalg.norm(
        [-PLANE[0], -PLANE[1], 1.0]), (len(pts), 1)).astype(np.float32)
    write_ply(ws.gt_points, PointCloud(pts, None, nrm))
    dense = rng.uniform(-half, half, (40000, 2))
    good = PointCloud(np.c_[dense, PLANE[0] * dense[:, 0] + PLANE[1] * dense[:, 1] + PLANE[2]])
    m = evaluate_synthetic(ws, good, gsd_m=0.5)
    assert m["median_abs_height_err_m"] < 0.1 and m["completeness_1m"] > 0.99
    assert m["flat_filled"] > 0.9
    bad = PointCloud(good.xyz + np.array([0.0, 0.0, 2.0]))
    m = evaluate_synthetic(ws, bad, gsd_m=0.5)
    assert m["median_abs_height_err_m"] > 1.8 and m["completeness_1m"] < 0.01
    assert m["median_abs_height_err_gsd"] == pytest.approx(m["median_abs_height_err_m"] / 0.5)


def test_observed_completeness_leaves_out_what_one_position_sees(ws, rig):
    """GT points that only the nadir view sees (an occluder in front of them in every
    other view) are not observed; a cloud without them is complete on the observed ones."""
    from o2g_warp.atomic import save_npy, save_npz
    from o2g_warp.errors import InputError
    from o2g_warp.mvs.evaluate import evaluate_synthetic, observed_mask

    cams, _ = rig
    for k, cam in enumerate(cams):
        uv = np.stack(np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5), -1)
        X = intersect_plane(cam, uv, *PLANE)
        depth = cam.world_to_camera(X)[..., 2]
        if k > 0:
            depth = np.where(X[..., 0] > 5.0, depth - 5.0, depth)  # something in front
        save_npy(ws.gt_depth_dir / f"{cam.name.rsplit('.', 1)[0]}.npy",
                 depth.astype(np.float32))
    rng = np.random.default_rng(2)
    xy = rng.uniform(-12.0, 12.0, (3000, 2))
    pts = np.c_[xy, PLANE[0] * xy[:, 0] + PLANE[1] * xy[:, 1] + PLANE[2]]
    obs = observed_mask(ws, pts)
    assert not obs[xy[:, 0] > 5.5].any()
    assert obs[xy[:, 0] < 4.5].mean() > 0.98

    cell, half = 0.5, 12.0
    n = int(2 * half / cell)
    save_npz(ws.gt_dsm, dsm=np.zeros((n, n), np.float32), origin=np.array([-half, half]),
             gsd=np.float64(cell), valid=np.ones((n, n), bool), water=np.zeros((n, n), bool))
    nrm = np.tile([0.0, 0.0, 1.0], (len(pts), 1)).astype(np.float32)
    write_ply(ws.gt_points, PointCloud(pts, None, nrm))
    dense = rng.uniform([-half, -half], [5.0, half], (40000, 2))  # none where one view looks
    cloud = PointCloud(np.c_[dense, PLANE[0] * dense[:, 0] + PLANE[1] * dense[:, 1]
                             + PLANE[2]])
    m = evaluate_synthetic(ws, cloud, gsd_m=0.5)
    seen = np.mean(xy[:, 0] <= 6.0)
    assert m["completeness_1m"] == pytest.approx(seen, abs=0.03)
    assert m["completeness_observed_1m"] > 0.99
    assert m["observed_share"] == pytest.approx(obs.mean())
    vis = m["visibility"]
    assert vis["not_triangulable"]["share"] == pytest.approx(1.0 - obs.mean())
    assert vis["facing_down"]["share"] == vis["seen_by_no_view"]["share"] == 0.0
    assert m["completeness_1m_ceiling"] == pytest.approx(m["completeness_1m"], abs=0.01)

    (ws.gt_depth_dir / f"{cams[2].name.rsplit('.', 1)[0]}.npy").unlink()
    with pytest.raises(InputError, match="no GT depth map"):
        observed_mask(ws, pts)


@pytest.mark.parametrize("setting", ["refine_edge_px=-1", "refine_edge_m=0",
                                     "refine_edge_passes=0"])
def test_bad_edge_pass_settings_are_refused_before_anything_is_written(ws, capsys, setting):
    assert cli(["mvs", "-w", str(ws.root), "--preset", "test", "-q", "--set", setting]) == 2
    assert "refine_edge_passes >= 1" in capsys.readouterr().err
    assert not ws.mvs_points.exists() and not ws.mvs_depth_dir.exists()


def test_sweep_resumes_view_by_view(ws, monkeypatch):
    import dataclasses

    from o2g_warp import config as cfgmod
    from o2g_warp.mvs import pipeline
    from o2g_warp.mvs.planesweep import PlaneSweep
    from o2g_warp.mvs.scene import load_scene

    cfg = cfgmod.resolve("mvs", "test", None, [])
    scene = load_scene(ws, cfg.image_scale, cfg.max_views,
                       cfg.refine_scale if cfg.refine else None)
    nb, _ = pipeline.neighbours_or_fail(ws, scene, cfg)
    part = ws.mvs_partial_dir
    maps1, refs1, _ = pipeline.sweep_views(scene, nb, cfg, progress=False, resume_dir=part)
    assert len(list(part.glob("*.npz"))) == len(refs1) == 4

    def swept_again(*_args, **_kwargs):
        raise AssertionError("swept again")

    monkeypatch.setattr(PlaneSweep, "run", swept_again)
    maps2, refs2, info = pipeline.sweep_views(scene, nb, cfg, progress=False, resume_dir=part)
    assert refs2 == refs1 and all(v["resumed"] for v in info.values())
    for a, b in zip(maps1, maps2, strict=True):
        assert a.name == b.name
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.height, b.height)
        np.testing.assert_array_equal(a.confidence, b.confidence)
        np.testing.assert_array_equal(a.camera.K, b.camera.K)
        np.testing.assert_array_equal(a.camera.t, b.camera.t)
    # A changed setting, or a changed image, invalidates the saved views.
    cfg2 = dataclasses.replace(cfg, ncc_radius=cfg.ncc_radius + 1)
    with pytest.raises(AssertionError, match="swept again"):
        pipeline.sweep_views(scene, nb, cfg2, progress=False, resume_dir=part)
    from o2g_warp.images import read_image, write_image

    write_image(scene.files[1].path, read_image(scene.files[1].path) * 0.5)
    with pytest.raises(AssertionError, match="swept again"):
        pipeline.sweep_views(scene, nb, cfg, progress=False, resume_dir=part)


def test_dsm_refinement_replaces_the_cloud_by_its_grid_and_keeps_the_fused_one(ws, tmp_path):
    import torch

    from o2g_warp.dsmnet.model import HeightNetSpec, build_model
    from o2g_warp.dsmnet.train import export_model

    model = build_model(HeightNetSpec(width=4, enc_blocks=(1,), mid_blocks=1, dec_blocks=(1,)))
    with torch.no_grad():
        model.ending.bias.add_(0.1)  # the refiner lifts every cell by 1 m (0.1 x 10 m)
    onnx = export_model(model, tmp_path / "lift.onnx", {"o2g.cell_m": "0.5"})
    sets = ["--set", "dsm_refine=true", "--set", f"dsm_refine_model={onnx}",
            "--set", "dsm_refine_band_m=-1"]
    assert cli(["mvs", "-w", str(ws.root), "--preset", "test", "-q"]) == 0
    fused = read_points(ws.mvs_points)
    assert not ws.mvs_points_fused.exists()
    assert cli(["mvs", "-w", str(ws.root), "--preset", "test", "-q", *sets]) == 0
    grid = read_points(ws.mvs_points)
    kept = read_points(ws.mvs_points_fused)
    np.testing.assert_allclose(np.sort(kept.xyz[:, 2]), np.sort(fused.xyz[:, 2]))
    assert len(grid) == 60 * 60  # one point per 0.5 m cell of the 30 m aoi
    assert grid.rgb is not None and grid.normals is not None
    # Every refined cell is its fused DSM cell (highest point, nearest where empty) + 1 m.
    assert np.median(plane_err(grid.xyz) - 1.0) == pytest.approx(0.0, abs=0.25)
    man = json.loads(ws.manifest("mvs").read_text())
    assert man["extra"]["dsm_refine"]["cells"] == 3600
    assert man["extra"]["dsm_refine"]["mean_change_m"] == pytest.approx(1.0, abs=1e-3)
    assert "dsm refine" in man["steps_s"]
    # Another model at the same path: the stage runs again (the model is an input).
    with torch.no_grad():
        model.ending.bias.add_(0.1)
    export_model(model, onnx, {"o2g.cell_m": "0.5"})
    assert cli(["mvs", "-w", str(ws.root), "--preset", "test", "-q", *sets]) == 0
    man = json.loads(ws.manifest("mvs").read_text())
    assert man["extra"]["dsm_refine"]["mean_change_m"] == pytest.approx(2.0, abs=1e-3)
    # With the clamp, cells that most views see stay within their heights' band.
    assert cli(["mvs", "-w", str(ws.root), "--preset", "test", "-q", *sets[:4],
                "--set", "dsm_refine_band_m=0.25", "--set", "dsm_refine_band_share=0.5"]) == 0
    man = json.loads(ws.manifest("mvs").read_text())
    assert 0.2 < man["extra"]["dsm_refine"]["clamped"] <= 1.0
    assert man["extra"]["dsm_refine"]["mean_change_m"] < 1.5
    assert cli(["mvs", "-w", str(ws.root), "--preset", "test", "-q", "--force"]) == 0
    assert not ws.mvs_points_fused.exists()  # the refinement off again: no stale copy


def test_dsm_refinement_with_a_missing_model_names_the_file(ws, tmp_path, capsys):
    missing = tmp_path / "none.onnx"
    assert cli(["mvs", "-w", str(ws.root), "--preset", "test", "-q", "--set",
                "dsm_refine=true", "--set", f"dsm_refine_model={missing}"]) != 0
    assert str(missing) in capsys.readouterr().err
