"""Pseudo drone cameras on a regular grid over the scene (refinement views).

For each grid point ``g`` on the ground and each heading ``a`` (azimuth from north, +y,
clockwise), the camera looks at ``g`` from altitude ``h`` above the ground with downward
pitch ``p``: its centre is ``g - h / tan(p) * d(a) + h * up``. Placing the look-at targets
(not the centres) on the grid keeps every view on the scene. The paper's setting is
h = 450 m, p = 45 deg, 150 m spacing, four headings, for a scene about 1 km across;
:func:`scene_scaled` scales h and spacing to a scene's extent.
"""

from __future__ import annotations

import math

import numpy as np

from o2g_warp.cameras import PinholeCamera

__all__ = ["drone_grid", "scene_scaled"]


def scene_scaled(altitude_m: float, spacing_m: float, extent_m: float,
                 reference_extent_m: float = 1000.0) -> tuple[float, float]:
    """Altitude and spacing scaled by ``extent_m / reference_extent_m``."""
    s = extent_m / reference_extent_m
    return altitude_m * s, spacing_m * s


def drone_grid(xy_min: tuple[float, float], xy_max: tuple[float, float], ground_z: float,
               altitude_m: float, pitch_deg: float, spacing_m: float, headings: int,
               width: int, height: int, fov_deg: float) -> list[PinholeCamera]:
    """Pseudo drone cameras over a rectangle.

    Args:
        xy_min: (x, y) lower corner of the area, metres (ENU).
        xy_max: (x, y) upper corner.
        ground_z: Ground height (m) the altitude is measured from.
        altitude_m: Camera height above ``ground_z``.
        pitch_deg: Downward pitch (90 = nadir).
        spacing_m: Grid spacing of the look-at targets.
        headings: Number of evenly spread azimuths per grid point.
        width: Image width (pixels).
        height: Image height (pixels).
        fov_deg: Horizontal field of view (degrees).

    Returns:
        Cameras named ``drone_<row>_<col>_h<azimuth>.png``.
    """
    x0, y0 = xy_min
    x1, y1 = xy_max
    nx = max(1, math.floor((x1 - x0) / spacing_m) + 1)
    ny = max(1, math.floor((y1 - y0) / spacing_m) + 1)
    xs = (x0 + x1) / 2 + (np.arange(nx) - (nx - 1) / 2) * spacing_m
    ys = (y0 + y1) / 2 + (np.arange(ny) - (ny - 1) / 2) * spacing_m
    pitch = math.radians(pitch_deg)
    back = altitude_m / math.tan(pitch) if pitch_deg < 90 else 0.0
    cams = []
    for r, y in enumerate(ys):
        for c, x in enumerate(xs):
            target = np.array([x, y, ground_z])
            for k in range(headings):
                az = 360.0 * k / headings
                d = np.array([math.sin(math.radians(az)), math.cos(math.radians(az)), 0.0])
                eye = target - back * d + np.array([0.0, 0.0, altitude_m])
                # At nadir the heading sets the image "up" direction.
                up = d if pitch_deg >= 89.999 else np.array([0.0, 0.0, 1.0])
                cams.append(PinholeCamera.look_at(eye.tolist(), target.tolist(), up.tolist(),
                                                  fov_deg, width, height,
                                                  f"drone_{r:02d}_{c:02d}_h{int(az):03d}.png"))
    return cams
