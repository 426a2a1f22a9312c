"""Configuration of the geometry stage (``[geometry]`` table of the presets)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class GeometryConfig:
    """Settings of ``o2g geometry``; the defaults are the paper's (supplement B.2).

    Attributes:
        grid_res: Learnable height grid G x G per tile (paper: 256).
        k: Sharpness of the Z-SDF's tanh (paper: 80, normalised units).
        extract_res: Extraction grid, cubes per axis (paper: 128 for FlexiCubes).
        raster_res: Height-map supervision grid R x R (paper: 1024).
        steps: Adam steps per tile (paper: 2000).
        lr: Adam learning rate (paper: 0.01).
        w_lap: Weight of the uniform Laplacian (paper: 0.5).
        lap_sigma: Scale (normalised tile units) of an edge-preserving Laplacian: each
            vertex's squared 1-ring residual s enters as ``sigma^2 ln(1 + s / sigma^2)``
            (Cauchy) instead of s, so roof edges and walls are smoothed far less than noise
            well below sigma. 0 = the paper's uniform Laplacian.
        w_nrm: Weight of the normal-map TV (paper: 0.01).
        w_reg: Weight of the FlexiCubes regulariser (paper: 0.1).
        extractor: "flexicubes" (the method) or "mc" (the ablation: Warp's marching cubes,
            differentiable through its edge interpolation, no per-cube weights).
        learn_weights: Optimise the FlexiCubes weights (beta, alpha, gamma) with the heights.
        init: Initial heights: "target" (the cell maximum of the height target, holes filled
            from the nearest valid cell) or "flat" (the median target height everywhere).
        fill_radius_m: Holes of the height target (cells without points) within this many
            metres of a point start at the lowest height found in that radius (the ground
            beside a wall rather than the roof); farther ones at the nearest point's height.
            0 = the nearest point's height everywhere.
        carve: Start holes of the height target no higher than their free-space ceiling
            from the MVS depth maps (``geometry.carve``): a column that a view sees past is
            air down to where no view sees past it. Needs ``mvs/depth/``; without it (a
            cloud given by ``o2g mvs --points``) the stage says so and fills holes without.
        carve_tol_m: A view must see past a point by this many metres to carve it.
        carve_min_views: Views that must see past a point to carve it.
        carve_step_m: Height step of the carving scan (metres).
        carve_min_confidence: Depth-map pixels matched with a lower confidence carve
            nothing.
        tiles: Tiles per axis: the scene is split into ``tiles x tiles`` work units (paper:
            2, its four tiles).
        cell_m: Resolution in metres: when > 0, the scene is split into the fewest tiles
            per axis whose extraction cells (tile box / ``extract_res``) are at most this
            size, so that a larger scene keeps the same detail (``tiles`` is then ignored).
        overlap: Extra margin around each tile, as a fraction of the tile's core size per side.
        z_pad: Padding of the scene's z range on both sides, as a fraction of its extent.
        workers: Tiles optimised at the same time (worker processes, one core each).
        engine: How tiles run: "dask" (a local Dask cluster of ``workers`` single-threaded
            processes, or the cluster at ``scheduler``), "process" (a process pool), or
            "inline" (this process, one after another).
        scheduler: Address of a running Dask scheduler (``tcp://host:8786``) to join
            instead of starting a local cluster; with engine "dask" only.
        merge_res: Cubes per axis and tile of the merged global extraction (0 = extract_res).
        decimate: Replace the flat bottom cap of the merged solid (two triangles per grid
            cell, never seen) by a fan over its outline; keeps the mesh watertight.
        flat_tol_m: Decimate the flat regions of the merged mesh (roofs, ground, walls) by
            quadric edge collapses whose error stays below this many metres; the mesh stays
            watertight. 0 = off. Needs the ``pyfqmr`` package.
        atlas: Build the UV atlas (xatlas).
        atlas_workers: Processes charting sub-meshes in parallel.
        dsm_gsd_m: Ground sampling distance of the output DSM (metres).
        log_every: Record the loss every this many steps.
        seed: Seed of anything random (none in the default path; kept for the record).
    """

    grid_res: int = 256
    k: float = 80.0
    extract_res: int = 128
    raster_res: int = 1024
    steps: int = 2000
    lr: float = 0.01
    w_lap: float = 0.5
    lap_sigma: float = 0.0
    w_nrm: float = 0.01
    w_reg: float = 0.1
    extractor: Literal["flexicubes", "mc"] = "flexicubes"
    learn_weights: bool = True
    init: Literal["target", "flat"] = "target"
    fill_radius_m: float = 0.0
    carve: bool = False
    carve_tol_m: float = 1.0
    carve_min_views: int = 1
    carve_step_m: float = 0.5
    carve_min_confidence: float = 0.3
    tiles: int = 2
    cell_m: float = 0.0
    overlap: float = 0.125
    z_pad: float = 0.05
    workers: int = 2
    engine: Literal["dask", "process", "inline"] = "dask"
    scheduler: str = ""
    merge_res: int = 0
    decimate: bool = True
    flat_tol_m: float = 0.0
    atlas: bool = True
    atlas_workers: int = 2
    dsm_gsd_m: float = 0.5
    log_every: int = 10
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("grid_res", "extract_res", "raster_res", "tiles", "workers",
                     "atlas_workers", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.steps < 0:
            raise ValueError(f"steps must be >= 0, got {self.steps}")
        if not 0.0 <= self.overlap < 0.5:
            raise ValueError(f"overlap must be in [0, 0.5), got {self.overlap}")
        if self.lr <= 0 or self.k <= 0 or self.dsm_gsd_m <= 0:
            raise ValueError("lr, k and dsm_gsd_m must be positive")
        if self.flat_tol_m < 0:
            raise ValueError(f"flat_tol_m must be >= 0, got {self.flat_tol_m}")
        if not (self.carve_tol_m >= 0 and self.carve_step_m > 0 and self.carve_min_views >= 1):
            raise ValueError("carve_tol_m must be >= 0, carve_step_m > 0 and "
                             f"carve_min_views >= 1, got {self.carve_tol_m}, "
                             f"{self.carve_step_m}, {self.carve_min_views}")
        if not self.cell_m >= 0:
            raise ValueError(f"cell_m must be >= 0, got {self.cell_m}")
        if not self.lap_sigma >= 0:
            raise ValueError(f"lap_sigma must be >= 0, got {self.lap_sigma}")
        if not self.fill_radius_m >= 0:
            raise ValueError(f"fill_radius_m must be >= 0, got {self.fill_radius_m}")
        if self.merge_res < 0:
            raise ValueError(f"merge_res must be >= 0, got {self.merge_res}")

    def footprint(self) -> dict[str, float]:
        """Lower bounds of the bytes one tile (and the merge) holds, by setting."""
        merge = float(self.tiles) * (self.merge_res or self.extract_res) + 1.0
        return {
            "grid_res (float32 heights, gradient and two Adam moments)":
                16.0 * float(self.grid_res) ** 2,
            "extract_res (one sign bit per SDF corner)":
                float(self.extract_res + 1) ** 3 / 8.0,
            "raster_res (float32 height and normal maps)": 16.0 * float(self.raster_res) ** 2,
            "tiles (the plan of tiles x tiles work units)": 512.0 * float(self.tiles) ** 2,
            "tiles x merge_res (one float32 per column of the merged grid)": 4.0 * merge * merge,
        }
