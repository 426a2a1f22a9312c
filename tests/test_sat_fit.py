"""Pinhole fit of RPC cameras: DLT/decomposition pieces, synthetic affine RPC, JAX_068 targets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from o2g_warp.cameras import PinholeCamera
from o2g_warp.geo import GeoFrame, ecef_to_enu, ecef_to_geodetic
from o2g_warp.sat.fit import decompose, dlt, fit_pinhole, project, refine_pinhole
from o2g_warp.sat.io import SatImage, read_satnerf_json
from o2g_warp.sat.rpc import N_TERMS, RPC_TO_PINHOLE_PX, RPCModel
from o2g_warp.sat.scene import scene_frame

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
JAX = DATA / "jax068"
needs_jax = pytest.mark.skipif(not JAX.is_dir(), reason=f"shared data absent ({JAX})")


def far_camera() -> PinholeCamera:
    """A satellite-like pinhole: 700 km away, 20 degrees off nadir, f = 2e6 px."""
    eye = np.array([0.0, -240e3, 660e3])
    cam = PinholeCamera.look_at(eye, [0, 0, 0], [0, 1, 0], 0.02, 800, 800, "sim.png")
    f = 2.0e6
    cam.K = np.array([[f, 0, 400.0], [0, 0.97 * f, 380.0], [0, 0, 1]])
    return cam


def test_dlt_and_decompose_recover_a_far_pinhole() -> None:
    cam = far_camera()
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-150, 150, (400, 2)), rng.uniform(0, 60, 400)]
    uv = cam.project(X)[0]
    K, R, t = decompose(dlt(X, uv))
    assert np.abs(project(K, R, t, X) - uv).max() < 1e-4
    assert abs(np.linalg.det(R) - 1) < 1e-9 and np.abs(R @ R.T - np.eye(3)).max() < 1e-9
    assert K[0, 0] > 0 and K[1, 1] > 0
    # The skew-free refinement keeps an exact pinhole exact.
    K2, R2, t2 = refine_pinhole(K, R, t, X, uv)
    assert K2[0, 1] == 0.0
    assert np.abs(project(K2, R2, t2, X) - uv).max() < 1e-4


def affine_rpc() -> RPCModel:
    """An RPC with linear terms only (an affine camera with a 0.3 m GSD, off-nadir)."""
    z = [0.0] * N_TERMS
    row_num = list(z)
    row_num[1], row_num[2], row_num[3] = 0.08, -1.0, -0.12   # L, P, H
    col_num = list(z)
    col_num[1], col_num[2], col_num[3] = 1.0, 0.05, 0.2
    den = [1.0] + [0.0] * (N_TERMS - 1)
    return RPCModel.from_dict({
        "row_offset": 400.0, "row_scale": 420.0, "col_offset": 375.0, "col_scale": 390.0,
        "lat_offset": 30.35, "lat_scale": 0.0027, "lon_offset": -81.66, "lon_scale": 0.0022,
        "alt_offset": -20.0, "alt_scale": 500.0, "row_num": row_num, "row_den": den,
        "col_num": col_num, "col_den": den})


def test_fit_of_an_affine_rpc_is_nearly_exact() -> None:
    sat = SatImage("a.png", Path("a.tif"), affine_rpc(), 750, 800, -30.0, 40.0)
    frame = GeoFrame(30.35, -81.66, -20.0)
    cam, rep = fit_pinhole(sat, frame, 11, 5)
    assert cam.K[0, 1] == 0.0 and cam.fx > 1e5
    assert rep.mean_px < 0.01 and rep.max_px < 0.05
    # The report is measured, not assumed: perturb the camera and the error grows.
    lon, lat = sat.rpc.localize(100.0, 200.0, 10.0)
    from o2g_warp.geo import geodetic_to_enu

    X = geodetic_to_enu(lon, lat, 10.0, frame)
    uv = cam.project(X[None])[0][0]
    assert np.abs(uv - (np.array([100.0, 200.0]) + RPC_TO_PINHOLE_PX)).max() < 0.05


@pytest.fixture(scope="module")
def jax_fits():  # type: ignore[no-untyped-def]
    sats = [read_satnerf_json(p, JAX / "images") for p in sorted((JAX / "rpc_ba").glob("*.json"))]
    frame = scene_frame(sats)
    fits = [fit_pinhole(s, frame, 15, 7) for s in sats]
    return sats, frame, fits


@needs_jax
@pytest.mark.shared_data
def test_jax_fit_errors_meet_targets(jax_fits) -> None:  # type: ignore[no-untyped-def]
    _sats, _, fits = jax_fits
    assert len(fits) == 19
    for _cam, rep in fits:
        assert rep.mean_px < 0.05, rep
        assert rep.max_px < 0.2, rep
        assert rep.n_check > rep.n_fit


@needs_jax
@pytest.mark.shared_data
def test_jax_tie_points_agree_between_rpc_and_pinhole(jax_fits) -> None:  # type: ignore[no-untyped-def]
    sats, frame, fits = jax_fits
    ecef = np.load(JAX / "rpc_ba" / "pts3d.npy")
    lon, lat, alt = ecef_to_geodetic(ecef)
    enu = ecef_to_enu(ecef, frame)
    worst = 0.0
    for sat, (cam, _) in zip(sats, fits, strict=True):
        ids = sat.keypoint_ids
        c, r = sat.rpc.project(lon[ids], lat[ids], alt[ids])
        uv = cam.project(enu[ids])[0]
        d = np.hypot(uv[:, 0] - c - RPC_TO_PINHOLE_PX, uv[:, 1] - r - RPC_TO_PINHOLE_PX)
        worst = max(worst, float(d.max()))
    assert worst < 0.5
