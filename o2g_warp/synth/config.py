"""Configuration of the synthetic city benchmark (``[synth]`` table of the presets).

Distances in metres, angles in degrees, image sizes in pixels. The ``paper`` preset holds the
MatrixCity-Satellite protocol of supplement C.1; ``demo`` and ``test`` scale it down while
keeping the base-to-height ratio of neighbouring satellite views (stride / altitude ~ 0.16).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

STYLE_NAMES = ("all", "modern", "traditional")
"""Values of ``style``: every building style, or one family of ``o2g_warp.synth.city.STYLES``
(the restorer's training cities take the same values)."""


def check_style(style: str) -> None:
    """Raise ValueError unless ``style`` is one of :data:`STYLE_NAMES`."""
    if style not in STYLE_NAMES:
        raise ValueError(f"style must be 'all', 'modern' or 'traditional', got {style!r}")


@dataclass
class SynthConfig:
    """Settings of ``o2g synth``.

    Attributes:
        seed: City layout seed (same seed, same city at both levels of detail).
        extent_m: Side of the square city, centred on the origin.
        block_scale: Factor on the city's block sizes (1: the blocks the extent gives).
        lot_scale: Factor on its lot sizes, one building each (1: the lots the extent gives;
            with ``block_scale = 2``, 3 gives buildings of 35-100 m).
        style: Building style family: ``"all"``, or ``"modern"`` / ``"traditional"``
            (``synth.city.STYLES``: only that family's shapes and facade colours).
        lod: Level of detail rendered into the workspace ("full" or "reduced").
        aoi_half_m: Half side of the reconstruction area written to ``geo.json``.
        sat_altitude_m: Satellite camera height above the ground (z = 0).
        sat_width: Satellite image width.
        sat_height: Satellite image height.
        sat_gsd_m: Ground sampling distance at nadir; the FOV follows eq. A10.
        sat_off_nadir_deg: Tilt of the optical axis from nadir towards the heading.
        sat_grid_half_m: (x, y) half extents of the camera-centre grid.
        sat_stride_m: Spacing of the camera-centre grid.
        sat_headings: Headings per grid point ("north", "east", "south", "west").
        sat_spp: Samples per pixel along each axis (spp**2 rays per pixel).
        degrade: Apply satellite degradation (blur, haze, noise) to the training images.
        blur_sigma_px: Gaussian optical blur (pixels).
        noise_std: Additive Gaussian noise (fraction of full scale).
        haze: Haze mix factor in [0, 1).
        sun_elevation_deg: Sun elevation.
        sun_azimuth_deg: Sun azimuth, clockwise from north (+y).
        sun_jitter_deg: Per-view variation of the sun angles (multi-date acquisitions).
        gain_jitter: Per-view, per-channel colour gain variation (multi-date radiometry),
            e.g. 0.05 for gains in [0.95, 1.05]; applied with the degradation.
        test_altitudes_m: Heights of the held-out test views.
        test_width: Test view width.
        test_height: Test view height.
        test_fov_deg: Horizontal FOV of test views.
        test_pitch_deg: Downward pitch of test views.
        test_grid_half_m: Half side of the test camera-centre grid.
        test_grid_step_m: Spacing of the test camera-centre grid.
        test_aim: What the test grid gives: ``"position"``, the camera centres (the
            MatrixCity protocol); ``"target"``, the ground points (z = 0) the optical axes
            hit, each camera set back along its heading by altitude / tan(pitch), so that
            every test view looks into the scene whatever its size.
        test_spp: Samples per pixel along each axis for test views.
        gt_half_m: Half side of the ground-truth evaluation region.
        gt_points_per_m2: Density of the GT point cloud (points per square metre of surface).
        dsm_gsd_m: GT DSM cell size.
        sparse_points: Number of GT surface points put into the COLMAP model (0: none).
        lat_deg: Nominal latitude of the ENU origin (synthetic scenes have no CRS).
        lon_deg: Nominal longitude of the ENU origin.
        threads: Render threads (one Warp launch per thread).
    """

    seed: int = 0
    extent_m: float = 240.0
    block_scale: float = 1.0
    lot_scale: float = 1.0
    style: str = "all"
    lod: Literal["full", "reduced"] = "full"
    aoi_half_m: float = 110.0
    sat_altitude_m: float = 625.0
    sat_width: int = 640
    sat_height: int = 480
    sat_gsd_m: float = 0.4
    sat_off_nadir_deg: float = 1.0
    sat_grid_half_m: tuple[float, float] = (50.0, 50.0)
    sat_stride_m: float = 100.0
    sat_headings: list[str] = field(default_factory=lambda: ["south", "west"])
    sat_spp: int = 2
    degrade: bool = True
    blur_sigma_px: float = 0.5
    noise_std: float = 0.008
    haze: float = 0.04
    sun_elevation_deg: float = 55.0
    sun_azimuth_deg: float = 150.0
    sun_jitter_deg: float = 0.0
    gain_jitter: float = 0.0
    test_altitudes_m: list[float] = field(default_factory=lambda: [100.0, 200.0])
    test_width: int = 320
    test_height: int = 180
    test_fov_deg: float = 45.0
    test_pitch_deg: float = 45.0
    test_grid_half_m: float = 60.0
    test_grid_step_m: float = 60.0
    test_aim: str = "position"
    test_spp: int = 2
    gt_half_m: float = 100.0
    gt_points_per_m2: float = 4.0
    dsm_gsd_m: float = 0.5
    sparse_points: int = 2000
    lat_deg: float = 0.0
    lon_deg: float = 0.0
    threads: int = 2

    def __post_init__(self) -> None:
        if min(self.extent_m, self.block_scale, self.lot_scale, self.sat_altitude_m,
               self.sat_gsd_m) <= 0:
            raise ValueError("extent_m, block_scale, lot_scale, sat_altitude_m and sat_gsd_m "
                             "must be positive")
        check_style(self.style)
        if min(self.sat_width, self.sat_height, self.test_width, self.test_height) <= 0:
            raise ValueError("image sizes must be positive")
        bad = [h for h in self.sat_headings if h not in HEADINGS]
        if bad or not self.sat_headings:
            raise ValueError(f"sat_headings {self.sat_headings!r}: use {', '.join(HEADINGS)}")
        if self.test_aim not in ("position", "target"):
            raise ValueError(f"test_aim must be 'position' or 'target', got {self.test_aim!r}")
        if self.sat_spp < 1 or self.test_spp < 1 or self.threads < 1:
            raise ValueError("sat_spp, test_spp and threads must be >= 1")
        if not 0 <= self.haze < 1:
            raise ValueError(f"haze {self.haze} outside [0, 1)")
        if self.sat_stride_m <= 0 or self.test_grid_step_m <= 0 or self.dsm_gsd_m <= 0:
            raise ValueError("strides and dsm_gsd_m must be positive")

    def footprint(self) -> dict[str, float]:
        """Lower bounds of the bytes the stage holds, by setting."""
        rgb32 = 12.0
        return {
            "sat_width x sat_height (one float32 RGB view)":
                rgb32 * float(self.sat_width) * float(self.sat_height),
            "test_width x test_height (one float32 RGB view)":
                rgb32 * float(self.test_width) * float(self.test_height),
            "extent_m / dsm_gsd_m (float32 ground-truth DSM)":
                4.0 * (self.extent_m / self.dsm_gsd_m) ** 2,
            "gt_points_per_m2 x gt_half_m (float64 ground-truth points)":
                24.0 * self.gt_points_per_m2 * (2.0 * self.gt_half_m) ** 2,
            "sparse_points (float64 points)": 24.0 * float(self.sparse_points),
        }


HEADINGS: dict[str, tuple[float, float]] = {
    "north": (0.0, 1.0), "east": (1.0, 0.0), "south": (0.0, -1.0), "west": (-1.0, 0.0)}
"""Heading name -> horizontal unit vector (ENU x east, y north)."""
