"""Consistency filtering, fusion, outlier removal, normals and the DSM raster."""

from __future__ import annotations

import numpy as np
from mvs_scene_util import intersect_plane, satellite_rig

from o2g_warp.mvs.fusion import (
    consistency,
    fuse,
    pca_normals,
    statistical_outliers,
    visibility,
    voxel_merge,
)
from o2g_warp.mvs.pictures import rasterize_dsm
from o2g_warp.mvs.planesweep import DepthMap

PLANE = (0.05, 0.02, 3.0)


def plane_map(cam, plane=PLANE) -> DepthMap:
    uv = np.stack(np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5), -1)
    X = intersect_plane(cam, uv, *plane)
    depth = cam.world_to_camera(X)[..., 2].astype(np.float32)
    h = cam.height
    return DepthMap(cam.name, cam, depth, X[..., 2].astype(np.float32),
                    np.ones((h, cam.width), np.float32), np.ones((h, cam.width), np.float32))


def _fuse_each_against_all(maps, **options):
    """:func:`fuse` with every map checked against all others (grey colours, one point per
    pixel: no voxel merge, no outlier removal); ``options`` add fusion settings."""
    h, w = maps[0].depth.shape
    cols = [np.full((h, w, 3), 0.5, np.float32) for _ in maps]
    nb = {k: [j for j in range(len(maps)) if j != k] for k in range(len(maps))}
    return fuse(maps, cols, nb, min_consistent=1, max_reproj_px=1.0, max_depth_m=1.0,
                voxel_m=0.0, outlier_k=0, outlier_std=2.0, normal_k=10, **options)


def test_fusion_keeps_consistent_and_drops_inconsistent():
    cams = satellite_rig(2, 48, gsd=0.5, altitude=500.0, baseline=80.0)
    maps = [plane_map(c) for c in cams]
    # Corrupt a block of view 0: 8 m too high there (a false match no other view supports).
    bad = np.zeros(maps[0].depth.shape, bool)
    bad[10:20, 10:20] = True
    maps[0].depth[bad] -= 8.0 / abs(cams[0].forward[2])
    n, mean = consistency(maps[0], maps[1:], 1.0, 1.0)
    assert (n[bad] == 0).all()
    inside = ~bad
    inside[:, :4] = inside[:, -4:] = False  # border pixels other views may not see
    assert (n[inside] >= 1).mean() > 0.95
    X0 = maps[0].points()
    np.testing.assert_allclose(mean[inside & (n > 0)][:, 2],
                               X0[inside & (n > 0)][:, 2], atol=0.3)
    cols = [np.full((48, 48, 3), 0.5, np.float32) for _ in cams]
    nb = {0: [1, 2], 1: [0, 2], 2: [0, 1]}
    cloud, stats = fuse(maps, cols, nb, min_consistent=1, max_reproj_px=1.0, max_depth_m=1.0,
                        voxel_m=0.0, outlier_k=0, outlier_std=2.0, normal_k=10)
    z_true = PLANE[0] * cloud.xyz[:, 0] + PLANE[1] * cloud.xyz[:, 1] + PLANE[2]
    assert np.abs(cloud.xyz[:, 2] - z_true).max() < 0.3  # no corrupted point survived
    assert stats["per_view"]["view_00.png"]["consistent"] <= 48 * 48 - 100
    assert len(cloud) > 0.8 * 3 * 48 * 48
    assert cloud.rgb is not None and cloud.rgb.dtype == np.uint8 and (cloud.rgb == 128).all()
    # Normals of the plane z = a x + b y + c are (-a, -b, 1) / norm.
    want = np.array([-PLANE[0], -PLANE[1], 1.0])
    want /= np.linalg.norm(want)
    assert np.median(cloud.normals @ want) > 0.99
    # Without the consistency check the corrupted block comes through.
    raw, _ = fuse(maps, cols, nb, min_consistent=0, max_reproj_px=1.0, max_depth_m=1.0,
                  voxel_m=0.0, outlier_k=0, outlier_std=2.0, normal_k=10)
    z_raw = PLANE[0] * raw.xyz[:, 0] + PLANE[1] * raw.xyz[:, 1] + PLANE[2]
    assert (np.abs(raw.xyz[:, 2] - z_raw) > 5).sum() == 100


def test_fusion_aoi_crop_and_voxel_merge():
    cams = satellite_rig(1, 40, gsd=0.5, altitude=500.0, baseline=60.0)
    maps = [plane_map(c) for c in cams]
    cols = [np.zeros((40, 40, 3), np.float32) for _ in cams]
    cloud, stats = fuse(maps, cols, {0: [1], 1: [0]}, min_consistent=1, max_reproj_px=1.0,
                        max_depth_m=1.0, voxel_m=1.0, outlier_k=8, outlier_std=3.0,
                        normal_k=8, aoi=(-5.0, -5.0, 5.0, 5.0))
    assert np.all(np.abs(cloud.xyz[:, :2]) <= 5.0 + 1e-9)
    assert stats["after_voxel_merge"] < stats["in_aoi"]
    assert len(cloud) <= 11 * 11 * 2  # about one point per 1 m voxel


def test_voxel_merge_averages():
    xyz = np.array([[0.1, 0.1, 0.1], [0.3, 0.2, 0.4], [5.0, 5.0, 5.0]])
    rgb = np.array([[0.0, 0, 0], [1.0, 1, 1], [0.5, 0.5, 0.5]])
    m, c, n = voxel_merge(xyz, rgb, 1.0)
    order = np.argsort(m[:, 0])
    np.testing.assert_allclose(m[order][0], [0.2, 0.15, 0.25])
    np.testing.assert_allclose(c[order][0], [0.5, 0.5, 0.5])
    np.testing.assert_array_equal(n[order], [2, 1])


def test_statistical_outliers_drop_far_points():
    rng = np.random.default_rng(0)
    grid = np.stack(np.meshgrid(np.arange(30.0), np.arange(30.0)), -1).reshape(-1, 2)
    pts = np.c_[grid, rng.normal(0, 0.05, len(grid))]
    far = np.array([[15.0, 15.0, 40.0], [3.0, 20.0, -30.0]])
    keep = statistical_outliers(np.r_[pts, far], k=8, std_ratio=2.0)
    assert not keep[-2:].any()
    assert keep[:-2].mean() > 0.97


def test_pca_normals_tilted_plane():
    rng = np.random.default_rng(1)
    xy = rng.uniform(-10, 10, (2000, 2))
    z = 0.3 * xy[:, 0] - 0.2 * xy[:, 1] + 1
    n = pca_normals(np.c_[xy, z], 12)
    want = np.array([-0.3, 0.2, 1.0]) / np.linalg.norm([-0.3, 0.2, 1.0])
    assert np.all(n[:, 2] >= 0)
    np.testing.assert_allclose(n @ want, 1.0, atol=1e-6)


def test_rasterize_dsm_keeps_highest_point():
    xyz = np.array([[0.5, 9.5, 1.0], [0.6, 9.4, 3.0], [9.5, 0.5, 2.0], [20.0, 0.0, 9.0]])
    rgb = np.array([[10, 10, 10], [200, 0, 0], [0, 200, 0], [1, 1, 1]], np.uint8)
    dsm, ortho = rasterize_dsm(xyz, (0.0, 0.0, 10.0, 10.0), 1.0, rgb)
    assert dsm.shape == (10, 10)
    assert dsm[0, 0] == 3.0 and dsm[9, 9] == 2.0  # row 0 = north
    assert np.isfinite(dsm).sum() == 2
    np.testing.assert_array_equal(ortho[0, 0], [200, 0, 0])


def test_consistency_with_orbit_distance_cameras():
    # Pinhole fits of satellite RPCs sit ~700 km away with focal lengths of millions of px.
    cams = satellite_rig(2, 48, gsd=0.5, altitude=700_000.0, baseline=120_000.0)
    maps = [plane_map(c) for c in cams]
    n, mean = consistency(maps[0], maps[1:], 1.0, 1.0)
    inner = np.zeros_like(n, bool)
    inner[6:-6, 6:-6] = True
    assert (n[inner] == 2).all()
    X0 = maps[0].points()
    z_true = PLANE[0] * X0[..., 0] + PLANE[1] * X0[..., 1] + PLANE[2]
    assert np.abs(mean[inner][:, 2] - z_true[inner]).max() < 0.1


def test_plane_fill_needs_its_own_consistency():
    cams = satellite_rig(3, 48, gsd=0.5, altitude=500.0, baseline=80.0)
    maps = [plane_map(c) for c in cams]
    # View 1 sits 3 m too high everywhere (a wrong fill of its own); views 2 and 3 are right.
    maps[1] = plane_map(cams[1], (PLANE[0], PLANE[1], PLANE[2] + 3.0))
    high = plane_map(cams[0], (PLANE[0], PLANE[1], PLANE[2] + 3.0))
    wrong = np.zeros(maps[0].depth.shape, bool)
    wrong[8:18, 8:18] = True  # view 0's fill at view 1's wrong height: one view agrees
    right = np.zeros_like(wrong)
    right[26:40, 26:40] = True  # view 0's fill at the right height: two views agree
    maps[0].depth[wrong] = high.depth[wrong]
    maps[0].height[wrong] = high.height[wrong]
    maps[0].planar = wrong | right
    n, _ = consistency(maps[0], maps[1:], 1.0, 1.0)
    assert (n[wrong] == 1).all() and (n[right] == 2).all()
    _, loose = _fuse_each_against_all(maps)
    strict_cloud, strict = _fuse_each_against_all(maps, fill_min_consistent=2)
    v0, s0 = loose["per_view"]["view_00.png"], strict["per_view"]["view_00.png"]
    assert v0["planar_kept"] == wrong.sum() + right.sum()
    assert s0["planar_kept"] == right.sum()  # the inconsistent fill is dropped
    assert v0["consistent"] - s0["consistent"] == wrong.sum()  # nothing else changes
    # Without any plane mask the stricter setting changes nothing.
    for m in maps:
        m.planar = None
    _, none = _fuse_each_against_all(maps, fill_min_consistent=2)
    assert none["per_view"]["view_00.png"]["consistent"] == v0["consistent"]
    assert len(strict_cloud) > 0


def test_voxel_merge_matches_rowwise_reference():
    """The packed-key merge gives the voxels, order and means of a row-wise unique."""
    rng = np.random.default_rng(5)
    xyz = rng.normal(0, 20, (20000, 3)) + np.array([500.0, -300.0, 10.0])
    rgb = rng.random((20000, 3))
    m, c, n = voxel_merge(xyz, rgb, 0.7)
    keys = np.floor((xyz - xyz.min(axis=0)) / 0.7).astype(np.int64)
    _, inv, cnt = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    ref_xyz = np.zeros((len(cnt), 3))
    ref_rgb = np.zeros((len(cnt), 3))
    np.add.at(ref_xyz, inv.ravel(), xyz)
    np.add.at(ref_rgb, inv.ravel(), rgb)
    assert np.array_equal(n, cnt)
    np.testing.assert_allclose(m, ref_xyz / cnt[:, None], rtol=0, atol=1e-9)
    np.testing.assert_allclose(c, ref_rgb / cnt[:, None], rtol=0, atol=1e-12)


def visibility_reference(ref: DepthMap, others: list[DepthMap], free_space_m: float
                         ) -> tuple[np.ndarray, np.ndarray]:
    """NumPy twin of :func:`visibility`: project, nearest surface of 3 x 3, compare."""
    h, w = ref.depth.shape
    conflicts = np.zeros((h, w), np.int32)
    seen = np.zeros((h, w), np.int32)
    pts = ref.points()
    for o in others:
        z = (pts @ (o.camera.K @ o.camera.R).T + o.camera.K @ o.camera.t)
        with np.errstate(invalid="ignore", divide="ignore"):
            us, vs, zc = z[..., 0] / z[..., 2], z[..., 1] / z[..., 2], z[..., 2]
        hs, ws = o.depth.shape
        for i in range(h):
            for j in range(w):
                if not ref.depth[i, j] > 0 or not zc[i, j] > 0:
                    continue
                if not (0 <= us[i, j] < ws and 0 <= vs[i, j] < hs):
                    continue
                ci, cj = int(vs[i, j]), int(us[i, j])
                win = o.depth[max(ci - 1, 0):ci + 2, max(cj - 1, 0):cj + 2]
                win = win[win > 0]
                if win.size == 0:
                    continue
                seen[i, j] += 1
                conflicts[i, j] += int(zc[i, j] < win.min() - free_space_m)
    return conflicts, seen


def test_visibility_matches_numpy():
    cams = satellite_rig(2, 24, gsd=0.5, altitude=500.0, baseline=80.0)
    maps = [plane_map(c) for c in cams]
    rng = np.random.default_rng(3)
    ref = maps[0]
    # Random heights above and below the plane, holes in the reference and the others.
    ref.depth[:] += rng.uniform(-4.0, 4.0, ref.depth.shape)
    for m in maps:
        m.depth[rng.random(m.depth.shape) < 0.3] = 0.0
    maps[1].depth[:, :8] = 0.0  # a wide hole: nothing to check against there
    conflicts, seen = visibility(ref, maps[1:], 1.0)
    want_c, want_s = visibility_reference(ref, maps[1:], 1.0)
    np.testing.assert_array_equal(conflicts, want_c)
    np.testing.assert_array_equal(seen, want_s)
    assert conflicts.max() >= 1 and (seen == 0).any() and (seen >= 2).any()


def test_free_space_drops_a_pair_false_match():
    cams = satellite_rig(3, 48, gsd=0.5, altitude=500.0, baseline=80.0)
    maps = [plane_map(c) for c in cams]
    # Views 0 and 1 agree on a false surface 6 m above the plane (one pair's wrong match:
    # each supports the other); views 2 and 3 see the plane there.
    high = [plane_map(c, (PLANE[0], PLANE[1], PLANE[2] + 6.0)) for c in cams[:2]]
    X = maps[0].points()
    block = (np.abs(X[..., 0] - X[24, 24, 0]) < 3.0) & (np.abs(X[..., 1] - X[24, 24, 1]) < 3.0)
    for k in (0, 1):
        Xk = maps[k].points()
        bk = ((np.abs(Xk[..., 0] - X[24, 24, 0]) < 3.0)
              & (np.abs(Xk[..., 1] - X[24, 24, 1]) < 3.0))
        maps[k].depth[bk] = high[k].depth[bk]
    n, _ = consistency(maps[0], maps[1:], 1.0, 1.0)
    assert (n[block] >= 1).mean() > 0.5  # the false surface passes consistency
    plain, _ = _fuse_each_against_all(maps)
    checked, _ = _fuse_each_against_all(maps, free_space_m=1.0)

    def floating(cloud):
        z = PLANE[0] * cloud.xyz[:, 0] + PLANE[1] * cloud.xyz[:, 1] + PLANE[2]
        return int((cloud.xyz[:, 2] - z > 3.0).sum())

    assert floating(plain) > 20
    assert floating(checked) == 0
    # The plane itself is kept as before (away from the block).
    assert len(checked) >= len(plain) - floating(plain) - 4 * block.sum()


def test_keep_unchecked_keeps_what_no_view_can_check():
    cams = satellite_rig(2, 32, gsd=0.5, altitude=500.0, baseline=80.0)
    maps = [plane_map(c) for c in cams]
    for m in maps[1:]:
        m.depth[:] = 0.0  # the other views found nothing: view 0's depths cannot be checked
    _, strict = _fuse_each_against_all(maps)
    _, loose = _fuse_each_against_all(maps, keep_unchecked=True)
    assert strict["per_view"]["view_00.png"]["consistent"] == 0
    assert loose["per_view"]["view_00.png"]["consistent"] == 32 * 32
