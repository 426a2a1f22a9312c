"""Plane sweep on crafted scenes: a textured tilted plane seen by near-nadir cameras."""

from __future__ import annotations

import numpy as np
import pytest
from mvs_scene_util import TILTED_PLANE, intersect_plane, satellite_rig, tilted_plane_scene

from o2g_warp.mvs.config import MVSConfig
from o2g_warp.mvs.planesweep import PlaneSweep, auto_planes, box_stats, to_gray
from o2g_warp.mvs.selection import footprint_overlap, select_neighbours

PLANE = TILTED_PLANE  # z = a x + b y + c


def truth_height(cam, a, b, c):
    uv = np.stack(np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5), -1)
    return intersect_plane(cam, uv, a, b, c)


@pytest.fixture(scope="module")
def scene():
    return tilted_plane_scene()


@pytest.mark.parametrize(("sgm_paths", "best_k"), [(0, 0), (8, 0), (4, 2)])
def test_tilted_plane_within_half_a_step(scene, sgm_paths, best_k):
    cams, imgs = scene
    cfg = MVSConfig(px_per_plane=1.0, sgm_paths=sgm_paths, ncc_radius=3, min_confidence=0.5,
                    best_k=best_k)
    planes = auto_planes(cams[0], cams[1:], (-6.0, 18.0), cfg)
    assert planes.n >= 8 and planes.z0 == -8.0
    dm = PlaneSweep(cams[0], to_gray(imgs[0]), cfg).run(
        [(c, to_gray(i)) for c, i in zip(cams[1:], imgs[1:], strict=True)], planes, "view_00")
    X = truth_height(cams[0], *PLANE)
    err = np.abs(dm.height - X[..., 2]) / planes.dz
    valid = np.isfinite(dm.height)
    assert valid.mean() > 0.95
    r = cfg.ncc_radius  # windows clipped at the border are weaker: check them apart
    assert np.nanmax(err[r:-r, r:-r]) < 0.5, np.nanmax(err[r:-r, r:-r])
    assert np.nanmax(err) < 1.0
    assert np.nanmedian(err) < 0.15
    # Depth and points agree with the plane too.
    P = dm.points()
    assert np.nanmax(np.linalg.norm(P - X, axis=-1)) < 0.5 * planes.dz * 3
    assert np.nanmedian(dm.confidence) > 0.8


def test_wrong_height_range_gives_low_confidence(scene):
    cams, imgs = scene
    cfg = MVSConfig(num_planes=16, sgm_paths=0, min_confidence=0.8)
    planes = auto_planes(cams[0], cams[1:], (40.0, 80.0), cfg)  # plane lies far below
    dm = PlaneSweep(cams[0], to_gray(imgs[0]), cfg).run(
        [(c, to_gray(i)) for c, i in zip(cams[1:], imgs[1:], strict=True)], planes)
    assert np.isfinite(dm.height).mean() < 0.05


def test_box_stats_against_naive():
    rng = np.random.default_rng(0)
    img = rng.random((7, 9))
    mean, std = box_stats(img, 2)
    for i, j in [(0, 0), (3, 4), (6, 8), (1, 7)]:
        win = img[max(i - 2, 0):i + 3, max(j - 2, 0):j + 3]
        assert mean[i, j] == pytest.approx(win.mean(), abs=1e-6)
        assert std[i, j] == pytest.approx(win.std(), abs=1e-6)


def test_neighbour_selection_prefers_overlap_and_angle():
    cams = satellite_rig(4, 64, gsd=0.5, altitude=500.0, baseline=100.0)
    # A far-away view that sees none of the footprint, and a nearly identical one.
    from o2g_warp.cameras import PinholeCamera

    fov = cams[0].fov_deg()[0]
    far = PinholeCamera.look_at((3000, 0, 500), (3000, 0, 0), (0, 1, 0), fov, 64, 64, "far")
    twin = PinholeCamera.look_at((1, 0, 500), (0, 0, 0), (0, 1, 0), fov, 64, 64, "twin")
    allc = [*cams, far, twin]
    assert footprint_overlap(cams[0], far, 0.0) == 0.0
    assert footprint_overlap(cams[0], cams[1], 0.0) > 0.9
    cfg = MVSConfig(num_neighbours=3)
    nb, scores = select_neighbours(allc, 0.0, cfg)
    assert 5 not in nb[0] and 6 not in nb[0]  # no overlap; angle below min_angle_deg
    assert len(nb[0]) == 3 and set(nb[0]) <= {1, 2, 3, 4}
    assert nb[5] == []
    s_twin = next(s for s in scores[0] if s.src == 6)
    assert s_twin.angle_deg < cfg.min_angle_deg and s_twin.score == 0.0
