"""The eval stage on a synthetic workspace with known reconstructions."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import trimesh

from o2g_warp.atomic import save_image
from o2g_warp.cli import main as cli_main
from o2g_warp.eval.config import EvalConfig
from o2g_warp.eval.pipeline import evaluate
from o2g_warp.images import read_image
from o2g_warp.workspace import Workspace


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    import dataclasses

    from o2g_warp import config
    from o2g_warp.synth.scene import write_workspace

    cfg = dataclasses.replace(config.resolve("synth", "test"), test_grid_half_m=10.0)
    return write_workspace(cfg, tmp_path_factory.mktemp("eval") / "ws", progress=False,
                           preset_name="test")


def test_eval_without_reconstruction_skips_and_says_so(ws: Workspace):
    res = evaluate(ws, EvalConfig())
    assert "skipped" in res["geometry"]
    assert "skipped" in res["images"]["refined"]
    text = ws.eval_report_md.read_text()
    assert "Skipped" in text and "LPIPS" in text
    page = ws.eval_report_html.read_text()
    assert page.startswith("<!DOCTYPE html>") and "<h1>Evaluation report</h1>" in page


def test_gt_mesh_as_reconstruction(ws: Workspace):
    ws.geometry_mesh.parent.mkdir(parents=True, exist_ok=True)
    m = trimesh.load(ws.gt_mesh, process=False)
    # A vertical offset, which DSM registration removes.
    m.vertices = np.asarray(m.vertices) + np.array([0.0, 0.0, 1.5])
    m.export(ws.geometry_mesh)
    ref = ws.texture_test_views_dir / "refined"
    base = ws.texture_test_views_dir / "base"
    rng = np.random.default_rng(0)
    for p in sorted(ws.gt_test_images_dir.glob("*.png")):
        img = read_image(p)
        save_image(ref / p.name, np.clip(img + rng.normal(0, 0.01, img.shape), 0, 1))
        save_image(base / p.name, np.clip(img + rng.normal(0, 0.05, img.shape), 0, 1))
    res = evaluate(ws, EvalConfig(points_per_m2=1.0, report_views=2))
    d = res["geometry"]["dsm"]
    assert d["mae"] < 0.05 and d["z_offset"] == pytest.approx(1.5, abs=0.01)
    assert d["shift_px"] == [0, 0]
    g = res["geometry"]
    assert g["accuracy_m"] > 1.0  # every predicted point is 1.5 m off
    # registration removes the offset: footprints are still exact
    assert g["dsm_breakdown"]["buildings"]["worst_iou"] > 0.99
    r = res["images"]
    assert r["refined"]["mean_psnr"] > r["base"]["mean_psnr"] > 20.0
    assert r["refined"]["mean_ssim"] > r["base"]["mean_ssim"]
    # the perceptual proxies agree: less noise, lower GMSD and higher MS-SSIM
    assert 0 < r["refined"]["mean_gmsd"] < r["base"]["mean_gmsd"]
    assert 1 > r["refined"]["mean_ms_ssim"] > r["base"]["mean_ms_ssim"]
    assert "GMSD" in ws.eval_report_md.read_text()
    assert res["depth"]["mesh_mean_mae_m"] > 0.5
    saved = json.loads(ws.eval_metrics.read_text())
    assert saved["geometry"]["f1_d_tau"]["tau_m"] == pytest.approx(EvalConfig().d_tau * 32.0)
    assert (ws.eval_figures_dir / "dsm.png").is_file()


def test_restorer_picture_shows_base_restored_refined_truth(ws: Workspace, tmp_path):
    """The report's restorer picture: per view, the base render, the texture stage's
    restorer on it, the refined render and the truth, side by side."""
    from o2g_warp.atomic import write_json
    from o2g_warp.eval.figures import restorer_views

    rng = np.random.default_rng(1)
    gt = [np.clip(rng.random((48, 64, 3)) * 0.2 + 0.4, 0, 1) for _ in range(2)]
    base = [np.clip(g + rng.normal(0, 0.05, g.shape), 0, 1) for g in gt]
    refined = [np.clip(g + rng.normal(0, 0.02, g.shape), 0, 1) for g in gt]
    shown = {"base": [(f"v{k}.png", gt[k], base[k]) for k in range(2)],
             "refined": [(f"v{k}.png", gt[k], refined[k]) for k in range(2)]}
    manifest = ws.manifest("texture")
    had = manifest.read_bytes() if manifest.is_file() else None
    try:
        write_json(manifest, {"config": {"restorer_model": "", "restorer_tile": 0}})
        figs = restorer_views(ws, shown)
    finally:
        if had is None:
            manifest.unlink()
        else:
            manifest.write_bytes(had)
    assert figs == [(figs[0][0], "figures/views_restorer.png")]
    sheet = read_image(ws.eval_figures_dir / "views_restorer.png")
    assert sheet.shape[:2] == (2 * (48 + 4), 4 * 64)
    row = sheet[:48]
    panels = [row[:, 64 * i:64 * (i + 1)] for i in range(4)]
    assert np.abs(panels[0] - base[0]).max() < 2 / 255
    assert np.abs(panels[3] - gt[0]).max() < 2 / 255
    assert np.abs(panels[1] - panels[0]).mean() > 1e-3  # the restorer changed the render
    assert restorer_views(ws, {"base": shown["base"]}) == []  # nothing refined: no picture


def test_eval_stage_cli_exact_mesh(ws: Workspace):
    shutil.copy(ws.gt_mesh, ws.geometry_mesh)
    rc = cli_main(["eval", "-w", str(ws.root), "--preset", "test", "-q", "--force"])
    assert rc == 0
    res = json.loads(ws.eval_metrics.read_text())
    g = res["geometry"]
    assert g["dsm"]["mae"] < 1e-3
    # Hidden faces of the GT mesh (ground under buildings) cost precision, not recall.
    assert g["f1_d_tau"]["recall"] > 0.99 and g["completeness_m"] < 0.5
    assert res["depth"]["mesh_mean_mae_m"] < 1e-2
    rc = g["recall_by_class"]
    assert rc["facade"]["n"] > 0 and rc["facade"]["recall"] > 0.99
    assert rc["non_25d"]["n"] > 0 and rc["non_25d"]["recall"] > 0.99
    # the exact mesh: every building found with IoU 1, no class with an error
    bd = g["dsm_breakdown"]
    b = bd["buildings"]
    assert b["n"] == 4 and 0 < b["n_eligible"] <= b["n"] and b["n_found"] == b["n_eligible"]
    assert b["worst_iou"] > 0.99
    assert bd["classes"]["roof"]["n"] > 0 and bd["classes"]["edge_band"]["n"] > 0
    assert all(c["mae"] is None or c["mae"] < 1e-3 for c in bd["classes"].values())
    assert "footprint IoU" in ws.eval_report_md.read_text()
    assert (ws.eval_figures_dir / "points.png").is_file()
    assert "non_25d" in ws.eval_report_md.read_text()
    page = ws.eval_report_html.read_text()
    assert "<table>" in page and "src='figures/dsm.png'" in page
    assert ws.manifest("eval").is_file()


def test_baseline_point_metrics_thresholds(ws: Workspace):
    """The ablation table's rows (``baselines.ablation_row``, the eval stage's point metrics):
    the GT mesh scores F1 near 1 at every threshold; lifted by 1.5 m, its roofs and ground
    fail at 1 m (the walls still match) and everything passes at 2 m."""
    from o2g_warp.geometry.baselines import ablation_row

    m = trimesh.load(ws.gt_mesh, process=False)
    v, f = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
    cfg = EvalConfig(points_per_m2=2.0, taus_m=[1.0, 2.0])
    exact = ablation_row(ws, v, f, cfg)
    assert min(exact["f1_1m"], exact["f1_2m"], exact["f1"]) > 0.97
    assert exact["tau_m"] == pytest.approx(cfg.d_tau * 32.0)
    lifted = ablation_row(ws, v + np.array([0.0, 0.0, 1.5]), f, cfg)
    assert lifted["f1_1m"] < exact["f1_1m"] - 0.4 and lifted["f1_2m"] > 0.97
    assert exact["chamfer_m"] < 0.5 < 0.8 < lifted["chamfer_m"] < 1.5


def test_baselines_table_takes_the_threshold_of_the_eval_config(ws: Workspace):
    """An ``eval.d_tau`` setting reaches the ablation table (its rows and its footer)."""
    from o2g_warp.geometry.baselines import compare
    from o2g_warp.geometry.config import GeometryConfig

    m = trimesh.load(ws.gt_mesh, process=False)
    ours = (np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64))
    rows = compare(ws, GeometryConfig(), EvalConfig(points_per_m2=1.0, d_tau=0.05), ours,
                   np.zeros((0, 3)), None, variants=())  # type: ignore[arg-type]
    assert rows["ours"]["tau_m"] == pytest.approx(0.05 * 32.0)
    assert "d_tau = 0.05 normalised = 1.600 m" in ws.geometry_baselines_table.read_text()


def test_closing_cap_marks_only_the_floor():
    """The cap is the straight-down faces at the lowest vertex: a box's bottom, not the
    underside of a deck above the floor nor a tilted face."""
    from o2g_warp.synth.groundtruth import closing_cap

    box = trimesh.creation.box(extents=(4.0, 4.0, 2.0))
    deck = trimesh.creation.box(extents=(1.0, 1.0, 0.2))
    deck.apply_translation((0.0, 0.0, 3.0))
    tilt = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    tilt.apply_transform(trimesh.transformations.rotation_matrix(0.3, (1.0, 0.0, 0.0)))
    tilt.apply_translation((0.0, 0.0, 6.0))
    m = trimesh.util.concatenate([box, deck, tilt])
    cap = closing_cap(m.vertices, m.faces)
    n = m.face_normals
    assert cap.sum() == 2
    assert np.all(n[cap][:, 2] < -0.999) and np.allclose(m.triangles[cap][..., 2], -1.0)
    assert closing_cap(m.vertices, m.faces[:0]).shape == (0,)


def test_bottom_cap_is_not_sampled(ws: Workspace):
    """A closed solid's bottom cap 9 m under the ground (inside the +-10 m z window) is
    never seen and holds no GT point: the eval and the ablation protocol score the GT mesh
    the same with and without it."""
    from o2g_warp.geometry.baselines import ablation_row

    m = trimesh.load(ws.gt_mesh, process=False)
    v, f = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
    meta = json.loads(ws.gt_meta.read_text())["eval_region"]
    z = meta["zmin"] - 9.0
    x0, y0, x1, y1 = (meta[k] for k in ("xmin", "ymin", "xmax", "ymax"))
    cap_v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]])
    cap_f = np.array([[0, 2, 1], [0, 3, 2]]) + len(v)  # facing down
    vc, fc = np.vstack([v, cap_v]), np.vstack([f, cap_f])
    a = ablation_row(ws, v, f, EvalConfig(points_per_m2=2.0))
    b = ablation_row(ws, vc, fc, EvalConfig(points_per_m2=2.0))
    assert b["precision"] == pytest.approx(a["precision"], abs=0.01)
    assert b["chamfer_m"] == pytest.approx(a["chamfer_m"], rel=0.05)
    trimesh.Trimesh(vc, fc, process=False).export(ws.geometry_mesh)
    capped = evaluate(ws, EvalConfig(points_per_m2=1.0))["geometry"]
    trimesh.Trimesh(v, f, process=False).export(ws.geometry_mesh)
    plain = evaluate(ws, EvalConfig(points_per_m2=1.0))["geometry"]
    assert capped["accuracy_m"] == pytest.approx(plain["accuracy_m"], rel=0.1, abs=0.02)
    assert capped["f1_d_tau"]["precision"] == pytest.approx(plain["f1_d_tau"]["precision"],
                                                           abs=0.01)


def test_depth_metrics_same_with_two_threads(ws: Workspace):
    """Views scored two at a time give the same per-view depth errors as one at a time."""
    from o2g_warp.eval.depth import depth_metrics
    from o2g_warp.synth.render import RayCaster

    m = trimesh.load(ws.gt_mesh, process=False)
    rc = RayCaster(np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64))
    one, two = depth_metrics(ws, rc, threads=1), depth_metrics(ws, rc, threads=2)
    assert one["mesh"] and list(one["mesh"]) == list(two["mesh"])
    for name, e in one["mesh"].items():
        assert e["mae"] == two["mesh"][name]["mae"]
    assert one["mesh_mean_mae_m"] == two["mesh_mean_mae_m"] < 0.05
