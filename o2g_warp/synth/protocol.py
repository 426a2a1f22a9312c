"""Camera protocol of the synthetic benchmark (supplement C.1, MatrixCity-Satellite).

Training views: perspective satellites at a fixed altitude, near-nadir (optical axis tilted
``off_nadir`` degrees towards the heading), FOV from the GSD by eq. A10, centres on a
regular grid, one camera per heading per grid point. Test views: oblique cameras (pitch
45 deg below the horizon) on a grid at one or more altitudes; headings cycle through
north, east, south, west over the grid so the test set sees facades from all sides.
"""

from __future__ import annotations

import math

import numpy as np

from o2g_warp.cameras import PinholeCamera
from o2g_warp.synth.config import HEADINGS, SynthConfig


def fov_from_gsd(altitude_m: float, width_px: int, gsd_m: float) -> float:
    """Horizontal FOV (degrees) giving ``gsd_m`` at nadir: eq. A10,
    ``theta = 2 atan(W GSD / (2 H))``.
    """
    return math.degrees(2.0 * math.atan(width_px * gsd_m / (2.0 * altitude_m)))


def grid_positions(half: float, stride: float) -> np.ndarray:
    """Grid coordinates ``-half, -half + stride, ...`` up to ``half`` (inclusive within 1e-6).

    Returns:
        (n,) float64; ``[0]`` when ``half`` is 0.
    """
    n = math.floor(2 * half / stride + 1e-6) + 1
    return -half + stride * np.arange(n)


def tilted_camera(eye: np.ndarray, heading: tuple[float, float], pitch_deg: float,
                  fov_x_deg: float, width: int, height: int, name: str) -> PinholeCamera:
    """Camera at ``eye`` looking towards ``heading``, ``pitch_deg`` below the horizon;
    image "up" is the heading side.

    Args:
        eye: (3,) camera centre (metres).
        heading: Horizontal unit vector (x, y).
        pitch_deg: Depression angle of the optical axis (90 = nadir).
        fov_x_deg: Horizontal FOV.
        width: Image width.
        height: Image height.
        name: Image name.
    """
    p = math.radians(pitch_deg)
    h = np.array([heading[0], heading[1], 0.0])
    fwd = math.cos(p) * h + np.array([0.0, 0.0, -math.sin(p)])
    up = math.sin(p) * h + np.array([0.0, 0.0, math.cos(p)])
    e = np.asarray(eye, np.float64)
    return PinholeCamera.look_at(e.tolist(), (e + fwd).tolist(), up.tolist(), fov_x_deg, width,
                                 height, name)


def satellite_cameras(cfg: SynthConfig) -> list[PinholeCamera]:
    """Training cameras of a preset (names ``sat_000.png`` ...; ``meta`` holds heading,
    grid position and GSD).
    """
    fov = fov_from_gsd(cfg.sat_altitude_m, cfg.sat_width, cfg.sat_gsd_m)
    xs = grid_positions(cfg.sat_grid_half_m[0], cfg.sat_stride_m)
    ys = grid_positions(cfg.sat_grid_half_m[1], cfg.sat_stride_m)
    cams = []
    for y in ys:
        for x in xs:
            for hname in cfg.sat_headings:
                cam = tilted_camera(np.array([x, y, cfg.sat_altitude_m]), HEADINGS[hname],
                                    90.0 - cfg.sat_off_nadir_deg, fov, cfg.sat_width,
                                    cfg.sat_height, f"sat_{len(cams):03d}.png")
                cam.meta = {"heading": hname, "grid_xy": [float(x), float(y)],
                            "gsd_m": cfg.sat_gsd_m, "fov_x_deg": fov,
                            "off_nadir_deg": cfg.sat_off_nadir_deg}
                cams.append(cam)
    return cams


def test_cameras(cfg: SynthConfig) -> list[PinholeCamera]:
    """Held-out oblique test cameras (names ``test_<alt>m_<k>.png``)."""
    order = ("north", "east", "south", "west")
    g = grid_positions(cfg.test_grid_half_m, cfg.test_grid_step_m)
    cams = []
    for alt in cfg.test_altitudes_m:
        k = 0
        for y in g:
            for x in g:
                hname = order[k % 4]
                eye = np.array([x, y, alt])
                if cfg.test_aim == "target":
                    back = alt / math.tan(math.radians(cfg.test_pitch_deg))
                    eye[:2] -= back * np.asarray(HEADINGS[hname], np.float64)
                cam = tilted_camera(eye, HEADINGS[hname], cfg.test_pitch_deg,
                                    cfg.test_fov_deg, cfg.test_width, cfg.test_height,
                                    f"test_{round(alt):04d}m_{k:03d}.png")
                cam.meta = {"heading": hname, "altitude_m": float(alt),
                            "grid_xy": [float(x), float(y)], "aim": cfg.test_aim}
                cams.append(cam)
                k += 1
    return cams
