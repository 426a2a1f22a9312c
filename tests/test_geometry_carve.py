"""Free-space ceilings of height columns: the Warp kernel against a NumPy loop, and on a
box standing on the ground seen by two oblique views."""

from __future__ import annotations

import numpy as np
import pytest

from o2g_warp.errors import InputError
from o2g_warp.geometry.carve import DepthViews, column_ceiling, load_depth_views


def ceiling_reference(views: DepthViews, xy: np.ndarray, z_lo: float, z_hi: float, dz: float,
                      tol: float, min_views: int) -> np.ndarray:
    levels = int(np.floor((z_hi - z_lo) / dz)) + 1
    out = np.empty(len(xy))
    for i, (x, y) in enumerate(xy):
        z = z_hi
        for lv in range(levels):
            z = z_hi - lv * dz
            count = 0
            for P, Pt, dep, (w, h) in zip(views.proj, views.proj_t, views.depth, views.sizes,
                                          strict=True):
                q = P.astype(np.float64) @ np.array([x, y, z]) + Pt
                if q[2] <= 0:
                    continue
                u, v = int(np.floor(q[0] / q[2])), int(np.floor(q[1] / q[2]))
                if 0 <= u < w and 0 <= v < h and dep[v, u] > 0 and dep[v, u] > q[2] + tol:
                    count += 1
            if count < min_views:
                break
        out[i] = z
    return out


def look_at(center: np.ndarray, target: np.ndarray, f: float, w: int, h: int
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K, R, t of a pinhole at ``center`` looking at ``target`` (x_cam = R X + t, y down)."""
    fwd = target - center
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    return K, R, -R @ center


def box_depth(K: np.ndarray, R: np.ndarray, t: np.ndarray, w: int, h: int,
              box: tuple[float, float, float]) -> np.ndarray:
    """Camera-z depth of the ground z = 0 with a box [0, s]^2 x [0, top] on it."""
    s, _, top = box
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    d_cam = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    d_w = R.T @ d_cam  # world direction per unit camera z
    c = -R.T @ t
    best = np.full(u.size, np.inf)
    # slab test of the box, then the ground
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([s, s, top])
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo[:, None] - c[:, None]) / d_w
        t2 = (hi[:, None] - c[:, None]) / d_w
    tn = np.nanmax(np.minimum(t1, t2), 0)
    tf = np.nanmin(np.maximum(t1, t2), 0)
    hit = (tn <= tf) & (tf > 0)
    best[hit] = tn[hit]
    tg = -c[2] / d_w[2]
    best = np.minimum(best, np.where(tg > 0, tg, np.inf))
    return best.reshape(h, w).astype(np.float32)  # t is camera z: d_cam has z = 1


def _views(n: int = 2) -> DepthViews:
    w, h, f = 96, 96, 160.0
    centers = [np.array([-60.0, 5.0, 100.0]), np.array([70.0, 5.0, 100.0]),
               np.array([5.0, -60.0, 100.0])][:n]
    proj, proj_t, deps = [], [], []
    for c in centers:
        K, R, t = look_at(c, np.array([5.0, 5.0, 0.0]), f, w, h)
        proj.append(K @ R)
        proj_t.append(K @ t)
        deps.append(box_depth(K, R, t, w, h, (10.0, 10.0, 10.0)))
    return DepthViews(np.asarray(proj, np.float32), np.asarray(proj_t, np.float32),
                      np.asarray(deps, np.float32), np.full((n, 2), (w, h), np.int32))


def test_kernel_matches_numpy_reference():
    views = _views(3)
    rng = np.random.default_rng(0)
    views.depth[1, rng.random(views.depth[1].shape) < 0.2] = 0.0  # some pixels without depth
    xy = rng.uniform(-15, 25, (300, 2))
    for min_views, tol in ((1, 1.0), (2, 0.5)):
        got = column_ceiling(views, xy, -2.0, 20.0, 0.5, tol, min_views)
        ref = ceiling_reference(views, xy, -2.0, 20.0, 0.5, tol, min_views)
        np.testing.assert_allclose(got, ref, atol=1e-4)


def test_ground_beside_the_box_is_carved_and_its_roof_is_kept():
    views = _views(2)
    roof = column_ceiling(views, np.array([[3.0, 5.0], [7.0, 5.0]]), -2.0, 20.0, 0.25, 1.0, 1)
    assert np.all(np.abs(roof - 10.0) <= 1.25)
    # beside the box on both sides: one view sees the ground past the column, the other
    # looks at the wall; with one carving view the ground is the ceiling
    ground = column_ceiling(views, np.array([[-2.0, 5.0], [12.0, 5.0]]), -2.0, 20.0, 0.25,
                            1.0, 1)
    assert np.all(ground <= 1.25)
    two = column_ceiling(views, np.array([[-2.0, 5.0], [12.0, 5.0]]), -2.0, 20.0, 0.25, 1.0, 2)
    assert np.all(two >= 5.0)  # the occluded side needs one view: two ask too much there


def test_loader_reads_mvs_depth_maps_and_refuses_broken_ones(tmp_path):
    assert load_depth_views(tmp_path / "none") is None
    K = np.diag([100.0, 100.0, 1.0])
    dep = np.full((8, 10), 50.0)
    conf = np.zeros((8, 10))
    conf[:, :5] = 0.9
    np.savez(tmp_path / "a.npz", K=K, R=np.eye(3), t=np.zeros(3), depth=dep, confidence=conf)
    v = load_depth_views(tmp_path, min_confidence=0.3)
    assert v is not None and v.depth.shape == (1, 8, 10) and tuple(v.sizes[0]) == (10, 8)
    assert np.all(v.depth[0, :, :5] == 50.0) and np.all(v.depth[0, :, 5:] == 0.0)
    np.savez(tmp_path / "b.npz", K=K, R=np.eye(3), depth=dep)
    with pytest.raises(InputError, match="lacks t"):
        load_depth_views(tmp_path)
