"""Tie points and bundle adjustment: Jacobians, tracks, triangulation, synthetic recovery."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from o2g_warp.cameras import PinholeCamera
from o2g_warp.sat import bundle as B

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
JAX = DATA / "jax068"
needs_jax = pytest.mark.skipif(not JAX.is_dir(), reason=f"shared data absent ({JAX})")


def satellites(n: int = 5) -> list[PinholeCamera]:
    """Far, satellite-like pinholes (650 km up, 10-30 degrees off nadir, f ~ 2e6 px)."""
    cams = []
    for i in range(n):
        az = 2 * np.pi * i / n
        off = np.radians(10 + 20 * i / max(n - 1, 1))
        eye = 650e3 * np.array([np.sin(off) * np.cos(az), np.sin(off) * np.sin(az), np.cos(off)])
        c = PinholeCamera.look_at(eye, [0, 0, 0], [0, 1, 0], 0.02, 800, 800, f"s{i}.png")
        f = 650e3 / np.cos(off) / 0.3
        c.K = np.array([[f, 0, 400.0], [0, f, 400.0], [0, 0, 1]])
        cams.append(c)
    return cams


def scene(n_pts: int = 300, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-100, 100, (n_pts, 2)), rng.uniform(0, 40, n_pts)]


def observe(cams: list[PinholeCamera], X: np.ndarray, noise: float = 0.0,
            seed: int = 1) -> B.Tracks:
    rng = np.random.default_rng(seed)
    ci, pi, uv = [], [], []
    for i, c in enumerate(cams):
        p = c.project(X)[0] + rng.normal(0, noise, (len(X), 2))
        ci.append(np.full(len(X), i))
        pi.append(np.arange(len(X)))
        uv.append(p)
    return B.Tracks(np.concatenate(ci), np.concatenate(pi), np.concatenate(uv), len(X))


def test_jacobians_match_finite_differences() -> None:
    cams = satellites(3)
    X = scene(20)
    tr = observe(cams, X)
    Ks = np.stack([c.K for c in cams])
    R = np.stack([c.R for c in cams])
    Cs = np.stack([c.center for c in cams])
    _r, y, h = B._project_obs(Ks, R, Cs, X, tr.cam_idx, tr.point_idx, tr.uv)
    Jc, Jp = B._jacobians(Ks, R, tr.cam_idx, y, h)
    eps_w, eps_x = 1e-9, 1e-3
    for k in range(3):
        dw = np.zeros((3, 3))
        dw[:, k] = eps_w
        Rp = Rotation.from_rotvec(dw).as_matrix() @ R
        Rm = Rotation.from_rotvec(-dw).as_matrix() @ R
        fd = (B._project_obs(Ks, Rp, Cs, X, tr.cam_idx, tr.point_idx, tr.uv)[0]
              - B._project_obs(Ks, Rm, Cs, X, tr.cam_idx, tr.point_idx, tr.uv)[0]) / (2 * eps_w)
        np.testing.assert_allclose(Jc[:, :, k], fd, rtol=1e-4, atol=1e-2 * np.abs(fd).max())
        dx = np.zeros_like(X)
        dx[:, k] = eps_x
        fd = (B._project_obs(Ks, R, Cs, X + dx, tr.cam_idx, tr.point_idx, tr.uv)[0]
              - B._project_obs(Ks, R, Cs, X - dx, tr.cam_idx, tr.point_idx, tr.uv)[0]) / (2 * eps_x)
        np.testing.assert_allclose(Jp[:, :, k], fd, rtol=1e-5, atol=1e-6)
    assert np.abs(Jc).max() > 1e5  # ~f px per radian: the derivative is not trivially zero


def test_build_tracks_chains_and_drops_conflicts() -> None:
    kps = [np.array([[1.0, 1], [2, 2], [3, 3]]), np.array([[10.0, 10], [20, 20]]),
           np.array([[5.0, 5], [6, 6]])]
    matches = [(0, 1, np.array([[0, 0], [1, 1]])), (1, 2, np.array([[0, 1]])),
               # conflict: image-0 keypoints 1 and 2 end in one track through image 2
               (0, 2, np.array([[1, 0], [2, 0]]))]
    tr = B.build_tracks(kps, matches)
    assert tr.n_points == 1
    assert sorted(tr.cam_idx.tolist()) == [0, 1, 2]
    np.testing.assert_allclose(tr.uv[np.argsort(tr.cam_idx)], [[1, 1], [10, 10], [6, 6]])


def test_triangulation_is_exact_without_noise() -> None:
    cams = satellites(4)
    X = scene(50)
    tr = observe(cams, X)
    P = B.triangulate(cams, tr)
    assert np.abs(P - X).max() < 1e-4
    assert B.reprojection_errors(cams, P, tr).max() < 1e-6


def test_adjust_removes_pointing_errors() -> None:
    true = satellites(5)
    X = scene(300)
    tr = observe(true, X, noise=0.1)
    rng = np.random.default_rng(3)
    bad = []
    for c in true:
        dR = Rotation.from_rotvec(rng.normal(0, 4e-6, 3)).as_matrix()  # ~ a few pixels
        R = dR @ c.R
        bad.append(PinholeCamera(c.K, R, -R @ c.center, c.width, c.height, c.name))
    P0 = B.triangulate(bad, tr)
    before = B.reprojection_errors(bad, P0, tr)
    new, P1, _ = B.adjust(bad, P0, tr, max_iter=30)
    after = B.reprojection_errors(new, P1, tr)
    assert before.mean() > 1.0
    assert after.mean() < 0.2  # ~ the 0.1 px noise (mean of a 2D norm ~ 0.125)
    for c, n in zip(bad, new, strict=True):
        np.testing.assert_allclose(n.center, c.center, atol=1e-3)  # centres stay fixed
        np.testing.assert_allclose(n.K, c.K)


@needs_jax
@pytest.mark.shared_data
def test_sift_bundle_on_three_raw_jax_crops(tmp_path: Path) -> None:
    from o2g_warp.atomic import save_image
    from o2g_warp.sat.fit import fit_pinhole
    from o2g_warp.sat.io import read_pixels, read_satnerf_json, to_display_rgb
    from o2g_warp.sat.scene import scene_frame

    names = ["JAX_068_004_RGB", "JAX_068_011_RGB", "JAX_068_016_RGB"]
    sats = [read_satnerf_json(JAX / "rpc_raw" / f"{n}.json", JAX / "images") for n in names]
    frame = scene_frame(sats)
    cams = [fit_pinhole(s, frame, 9, 4)[0] for s in sats]
    for s in sats:
        save_image(tmp_path / s.name, to_display_rgb(read_pixels(s.image_path))[0])
    _new, pts, tracks, rep = B.bundle_adjust(cams, tmp_path, max_size=500, max_features=1500,
                                            max_iter=10)
    assert rep.pairs_verified == 3 and rep.n_points > 100
    assert len(pts) == tracks.n_points == rep.n_points
    # 016's raw RPC is off by ~36 px (compared with the adjusted one): the adjustment must
    # bring the tie points to about a pixel or less.
    assert rep.before["mean"] > 1.5 * rep.after["mean"]
    assert rep.after["median"] < 1.0
    assert max(rep.pointing_correction_px.values()) > 5.0
    shutil.rmtree(tmp_path, ignore_errors=True)
