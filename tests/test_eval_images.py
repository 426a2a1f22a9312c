import numpy as np

from o2g_warp.eval.images import by_altitude, match_size


def test_match_size_box_downsamples_by_integer_factor() -> None:
    ref = np.arange(4 * 6 * 3, dtype=np.float32).reshape(4, 6, 3)
    out, f = match_size(ref, (2, 3, 3))
    assert f == 2 and out is not None
    assert np.allclose(out[0, 0], ref[:2, :2].mean(axis=(0, 1)))
    same, f1 = match_size(ref, ref.shape)
    assert f1 == 1 and same is ref
    bad, f0 = match_size(ref, (3, 3, 3))
    assert bad is None and f0 == 0


def test_by_altitude_groups_view_names() -> None:
    per = {"test_0200m_000.png": {"psnr": 10.0, "ssim": 0.2},
           "test_0200m_001.png": {"psnr": 12.0, "ssim": 0.4},
           "test_0500m_000.png": {"psnr": 20.0, "ssim": 0.5}}
    g = by_altitude(per)
    assert g["200m"]["n"] == 2 and g["200m"]["mean_psnr"] == 11.0
    assert g["500m"]["mean_ssim"] == 0.5


def test_real_scene_eval_uses_held_out_views_only(tmp_path) -> None:
    import pytest

    from o2g_warp.atomic import save_image
    from o2g_warp.cameras import PinholeCamera, save_cameras
    from o2g_warp.errors import InputError
    from o2g_warp.eval.config import EvalConfig
    from o2g_warp.eval.pipeline import evaluate
    from o2g_warp.workspace import Workspace

    ws = Workspace(tmp_path / "ws")
    with pytest.raises(InputError, match="no ground truth"):
        evaluate(ws, EvalConfig())
    cam = PinholeCamera.look_at([0, 0, 100], [0, 0, 0], [0, 1, 0], 40, 16, 12, "v_002.png")
    save_cameras(ws.gt_test_cameras, [cam])
    rng = np.random.default_rng(0)
    gt = rng.uniform(0, 1, (12, 16, 3)).astype(np.float32)
    save_image(ws.gt_test_images_dir / "v_002.png", gt)
    save_image(ws.texture_test_views_dir / "refined" / "v_002.png", gt)
    save_image(ws.texture_test_views_dir / "base" / "v_002.png", np.clip(gt + 0.2, 0, 1))
    res = evaluate(ws, EvalConfig())
    assert "skipped" in res["geometry"]
    ref, base = res["images"]["refined"], res["images"]["base"]
    assert ref["n"] == 1 and base["n"] == 1
    assert ref["mean_psnr"] > 40 > base["mean_psnr"]
    assert ws.eval_report_md.is_file()


def test_aoi_mask_from_gt_depth(tmp_path) -> None:
    from o2g_warp.atomic import save_npy
    from o2g_warp.cameras import PinholeCamera, save_cameras
    from o2g_warp.eval.images import aoi_masks
    from o2g_warp.geo import GeoFrame
    from o2g_warp.workspace import Workspace

    ws = Workspace(tmp_path / "ws")
    # Nadir camera over the ground plane z = 0, 20 x 10 px, 1 m per pixel at 100 m.
    cam = PinholeCamera(np.array([[100.0, 0, 10], [0, 100.0, 5], [0, 0, 1]]),
                        np.diag([1.0, -1.0, -1.0]), [0, 0, 100.0], 20, 10, "v.png")
    save_cameras(ws.gt_test_cameras, [cam])
    depth = np.full((10, 20), 100.0, np.float32)
    depth[0, 0] = np.inf  # sky
    save_npy(ws.gt_test_depth_dir / "v.npy", depth)
    GeoFrame(aoi=(0.0, -100.0, 100.0, 100.0)).save(ws.geo_json)
    m = aoi_masks(ws)["v"]
    assert m.shape == (10, 20)
    assert m[:, 10:].all() and not m[:, :10].any()
