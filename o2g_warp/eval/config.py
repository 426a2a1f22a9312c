"""Configuration of the eval stage (``[eval]`` table of the presets)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class EvalConfig:
    """Settings of ``o2g eval``.

    Attributes:
        points_per_m2: Density of points sampled on the reconstructed mesh.
        max_points: Cap on sampled points (each cloud is subsampled to it).
        d_tau: F1 threshold in normalised units (paper: 0.036).
        scale_m: Metres per normalised unit; 0 takes ``scale_m`` of ``gt/scene.json`` (the
            evaluation box's longest half side).
        taus_m: Extra metric F1 thresholds (metres).
        dsm_max_shift_m: Horizontal registration search radius (metres).
        seed: Sampling seed.
        report_views: Number of test views shown in the report.
        min_aoi_fraction: Test views in which less than this fraction of the pixels shows
            the reconstruction area (``geo.json`` aoi) are excluded from the image metrics.
        threads: KD-tree and render threads.
    """

    points_per_m2: float = 4.0
    max_points: int = 2_000_000
    d_tau: float = 0.036
    scale_m: float = 0.0
    taus_m: list[float] = field(default_factory=lambda: [0.5, 1.0, 2.0])
    dsm_max_shift_m: float = 2.0
    seed: int = 0
    report_views: int = 4
    min_aoi_fraction: float = 0.25
    threads: int = 2
