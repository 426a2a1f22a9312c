import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from o2g_warp.cameras import PinholeCamera, load_cameras, save_cameras
from o2g_warp.errors import InputError


def _random_camera(rng: np.random.Generator) -> PinholeCamera:
    eye = rng.uniform(-500, 500, 3) + np.array([0, 0, 1500.0])
    target = rng.uniform(-50, 50, 3)
    return PinholeCamera.look_at(eye, target, [0, 1, 0], rng.uniform(10, 60), 640, 480, "a.png")


def test_project_unproject_round_trip() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        cam = _random_camera(rng)
        uv = rng.uniform(0, [cam.width, cam.height], (100, 2))
        depth = rng.uniform(100, 3000, 100)
        X = cam.unproject(uv, depth)
        uv2, d2 = cam.project(X)
        assert np.abs(uv2 - uv).max() < 1e-9
        assert np.abs(d2 - depth).max() < 1e-9 * depth.max()


def test_huge_focal_length_round_trip() -> None:
    # Satellite pinholes: f ~ 1e6 px, centre ~ 6e5 m away.
    K = np.array([[1.2e6, 0, 1024.0], [0, 1.2e6, 1024.0], [0, 0, 1]])
    cam = PinholeCamera(K, np.eye(3), [0, 0, 6.0e5], 2048, 2048, "sat.tif")
    uv = np.array([[10.5, 20.25], [2000.0, 1500.0]])
    X = cam.unproject(uv, np.array([6.0e5 + 30, 6.0e5 - 12]))
    assert np.abs(cam.project(X)[0] - uv).max() < 1e-9


def test_rays_and_centre() -> None:
    cam = PinholeCamera.look_at([0, 0, 100], [0, 0, 0], [0, 1, 0], 90, 4, 4)
    assert np.allclose(cam.center, [0, 0, 100])
    assert np.allclose(cam.forward, [0, 0, -1])
    o, d = cam.pixel_rays()
    assert o.shape == (4, 4, 3) and d.shape == (4, 4, 3)
    assert np.allclose(np.linalg.norm(d, axis=-1), 1)
    # A ray through a pixel hits the ground where unproject says.
    uv = np.array([[0.5, 3.5]])
    o1, d1 = cam.pixel_rays(uv)
    s = -o1[0, 2] / d1[0, 2]
    hit = o1[0] + s * d1[0]
    assert np.abs(cam.project(hit[None])[0] - uv).max() < 1e-9
    fx_deg, _ = cam.fov_deg()
    assert math.isclose(fx_deg, 90.0)


def test_nerf_frame_and_dict_round_trip(tmp_path) -> None:
    rng = np.random.default_rng(1)
    cams = [_random_camera(rng) for _ in range(3)]
    for c in cams:
        c2 = PinholeCamera.from_nerf_frame(c.to_nerf_frame())
        assert np.abs(c2.R - c.R).max() < 1e-12 and np.abs(c2.t - c.t).max() < 1e-9
        assert np.allclose(c2.K, c.K)
    save_cameras(tmp_path / "c.json", cams)
    back = load_cameras(tmp_path / "c.json")
    for a, b in zip(cams, back, strict=True):
        assert np.array_equal(a.K, b.K) and np.array_equal(a.R, b.R) and a.name == b.name


def test_nerf_frame_axes() -> None:
    # OpenGL camera looking down -z of the world from above: c2w = identity at height 10.
    fr = {"fl_x": 100, "fl_y": 100, "cx": 50, "cy": 50, "w": 100, "h": 100,
          "transform_matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 10], [0, 0, 0, 1]]}
    cam = PinholeCamera.from_nerf_frame(fr)
    uv, z = cam.project(np.array([[1.0, 1.0, 0.0]]))
    assert z[0] == pytest.approx(10)
    # world +y is image up (smaller v), world +x is image right.
    assert uv[0, 0] > 50 and uv[0, 1] < 50


@pytest.mark.parametrize("bad", ["nan_K", "not_rotation", "zero_size"])
def test_bad_cameras_rejected(bad: str) -> None:
    K, R, t = np.eye(3) * 100, np.eye(3), np.zeros(3)
    K[2, 2] = 1
    w = 10
    if bad == "nan_K":
        K[0, 0] = np.nan
    elif bad == "not_rotation":
        R = R * 2
    else:
        w = 0
    with pytest.raises(InputError):
        PinholeCamera(K, R, t, w, 10)


def test_load_cameras_errors(tmp_path) -> None:
    with pytest.raises(InputError, match="not found"):
        load_cameras(tmp_path / "missing.json")
    p = tmp_path / "bad.json"
    p.write_text('{"cameras": [{"K": 1}]')
    with pytest.raises(InputError, match=r"bad\.json"):
        load_cameras(p)


@settings(max_examples=60, deadline=None)
@given(st.text(max_size=200))
def test_load_cameras_never_crashes_on_garbage(tmp_path_factory, text: str) -> None:
    p = tmp_path_factory.mktemp("g") / "c.json"
    p.write_text(text)
    try:
        load_cameras(p)
    except InputError as e:
        assert "c.json" in str(e)
