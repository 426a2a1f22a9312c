"""Configuration of the ``cameras`` stage (RPC -> local frame -> pinholes -> bundle adjustment)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class CamerasConfig:
    """Settings of ``o2g cameras``.

    Attributes:
        fit_grid: Pixel grid points per image axis used to fit each pinhole.
        fit_levels: Height levels between the altitude bounds used for the fit.
        max_fit_mean_px: Refuse a camera whose mean fit error (check grid) exceeds this.
        bundle: "auto" (adjust when the RPCs look unadjusted: Sat-NeRF files without
            ``keypoints``, or GeoTIFF tags), "on" or "off".
        sift_max_size: Longest image side for SIFT (images are downscaled for matching).
        sift_max_features: SIFT features per image.
        min_track_length: Tie points seen in fewer images are dropped.
        max_reproj_px: Tie-point observations with a larger error (full-resolution pixels)
            are dropped after triangulation and after adjustment.
        ba_iterations: Maximum solver iterations of the bundle adjustment.
        radiometry_percentiles: (low, high) percentiles mapped to 0 and 1 for images
            deeper than 8 bits.
        alt_margin_m: Added below and above the RPC files' altitude bounds for the fit
            grid and the scene's z range (metres).
        alt_from_tie_points: Where the altitude bounds are only the RPC's normalisation box
            (GeoTIFF tags, JSON without ``min_alt``/``max_alt``), replace them by the tie
            points' height range (0.5-99.5 percentiles, widened by 20 % and 10 m) after a
            first adjustment, then place the frame, fit and adjust again.
        threads: Worker threads (SIFT, matching, adjustment).
        split: Where the train/test split comes from: "files" (``train.txt`` / ``test.txt``
            beside the RPC folder, everything train when absent) or "all_train".
    """

    fit_grid: int = 21
    fit_levels: int = 11
    max_fit_mean_px: float = 0.5
    bundle: Literal["auto", "on", "off"] = "auto"
    sift_max_size: int = 1000
    sift_max_features: int = 8000
    min_track_length: int = 2
    max_reproj_px: float = 4.0
    ba_iterations: int = 20
    radiometry_percentiles: tuple[float, float] = (0.5, 99.5)
    alt_margin_m: float = 0.0
    alt_from_tie_points: bool = True
    threads: int = 2
    split: Literal["files", "all_train"] = "files"

    def footprint(self) -> dict[str, float]:
        """Lower bounds of the bytes the stage holds, by setting."""
        return {
            "fit_grid x fit_levels (float64 fit points)":
                24.0 * float(self.fit_grid) * float(self.fit_grid) * float(self.fit_levels),
            "sift_max_size (one float32 grey image for SIFT)":
                4.0 * float(self.sift_max_size) * float(self.sift_max_size),
        }
