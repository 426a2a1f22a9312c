"""Configuration of the ``mvs`` stage (plane-sweep stereo, consistency, fusion)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class MVSConfig:
    """Settings of ``o2g mvs``.

    Attributes:
        image_scale: Resize factor applied to images and cameras before matching (1 = full).
        max_views: Use at most this many reference views (0 = all training views).
        num_neighbours: Source views per reference view.
        min_angle_deg: Smallest triangulation angle of a usable neighbour (degrees).
        max_angle_deg: Largest triangulation angle of a usable neighbour (degrees).
        preferred_angle_deg: Triangulation angle that scores best (degrees).
        min_overlap: Smallest fraction of the reference footprint a neighbour must see.
        max_incidence_deg: Largest off-nadir angle of any used view (degrees).
        num_planes: Height hypotheses (0 = automatic from ``px_per_plane``).
        px_per_plane: Automatic mode: parallax in pixels between adjacent height planes in
            the neighbour with the largest parallax.
        max_planes: Upper bound of the automatic plane count.
        z_margin_m: Added below and above the scene's ``z_range`` (metres).
        ncc_radius: NCC window half size (window = 2 r + 1 pixels).
        census_weight: Share of a census cost blended into the sweep's NCC cost of every
            neighbour, in [0, 1) (0 = NCC alone; :func:`kernels.stereo.census_blend`):
            every pixel of its window counts once, whatever its contrast. While both
            census weights are 0 the census keys do not enter a view's key, so depth maps
            swept before they existed stay valid.
        census_radius: Census window half size (pixels).
        refine_census_weight: ``census_weight`` of the fine re-match (``refine``).
        prefilter_sigma_px: Gaussian blur of the grey images before matching (pixels; 0 =
            off). Suppresses aliased detail that differs between views.
        shift_windows: Windows per pixel of the sweep's NCC (symmetric multiple windows):
            1 (centred only), 5 (+ the four shifted by ``ncc_radius`` along a row or
            column) or 9 (+ the four diagonal shifts); the lowest cost counts, so pixels
            next to a height jump match with a window that does not cross it. The
            refinement always uses centred windows.
        min_std: Windows with an intensity standard deviation below this are untextured.
        cost_trunc: Per-neighbour cost ``1 - NCC`` is truncated at this value (occlusions).
        best_k: Average only the k lowest neighbour costs per hypothesis (0 = all).
        sgm_paths: Semi-global aggregation paths: 0 (off), 4 or 8.
        sgm_p1: Penalty of a one-plane height change between neighbouring pixels.
        sgm_p2: Penalty of a larger height change (lowered across intensity edges).
        sgm_edge: Intensity step at which the large-jump penalty halves.
        refine: Re-match each sweep result at ``refine_scale`` in fine height steps around
            its own smoothed height (:func:`o2g_warp.mvs.planesweep.refine_depth`).
        refine_scale: Resolution of the refinement (resize factor of the native images).
        refine_range: Half range of the refinement in sweep plane steps.
        refine_px_per_step: Refinement step: parallax in pixels between adjacent offsets.
        refine_max_steps: Upper bound of the refinement offsets.
        refine_radius: NCC window half size of the refinement.
        refine_smooth: Median window (pixels of the sweep) applied to the base heights.
        refine_edge_px: Next to a height jump of the swept heights within this many
            pixels (of the refinement), also re-match around the lowest and the highest
            height nearby and keep the better NCC (against window fattening; 0 = off).
        refine_edge_m: Smallest height jump for ``refine_edge_px`` (metres).
        refine_edge_up_ncc: The highest nearby height is only tried for pixels whose
            fine NCC is below this, and taken only where its own NCC reaches it (the
            lowest is tried for all pixels and taken where it matches better).
        refine_edge_down_margin: The lowest nearby height replaces a pixel's match only
            where its NCC is higher by more than this (0 = any higher NCC). A periodic
            roof texture (tiles) can match the ground's height a little better by
            aliasing; a real fattened band matches its own ground clearly better.
        refine_edge_passes: Passes of the height-jump candidates; each later pass finds
            the jumps in the heights the previous one matched (3 x 3 median), so ground
            won back next to a roof or tree offers its height a further
            ``refine_edge_px`` into a fattened area.
        refine_sgm_paths: SGM paths of the refinement: 0, 4 or 8.
        refine_sgm_p1: Refinement penalty of a one-offset change between neighbours.
        refine_sgm_p2: Refinement penalty of a larger change.
        refine_keep_coarse: Pixels whose fine match is not confident (NCC below
            ``min_confidence``; weak texture for the smaller fine window) keep their swept
            height instead of becoming holes. A fine minimum at the edge of the searched
            range (the swept height is off) still makes a hole.
        segment_planes: Fit robust planes to weakly textured image segments of every depth
            map and fill them (:mod:`o2g_warp.mvs.segments`).
        segment_edge: Gradient magnitude (intensity per pixel) that separates segments.
        segment_min_px: Smallest segment (pixels of the depth map).
        segment_tol_m: Inlier distance to a segment plane (metres).
        segment_min_inliers: Smallest inlier fraction of a segment's matched heights.
        segment_min_valid: Smallest fraction of a segment's pixels with a matched height.
        segment_border_px: Matched edge pixels within this distance of a segment (pixels)
            join its plane samples, so textureless segments are spanned from their outline
            (0 = interior samples only, the earlier behaviour).
        max_volume_mb: Memory bound of one view's cost volume and buffers (MiB); the
            reference is processed in row strips that fit (0 = whole image).
        strip_overlap: Rows added on each side of a strip (at least ``ncc_radius``).
        min_confidence: Smallest NCC at the chosen height for a pixel to be kept.
        min_views_seen: Smallest number of neighbours that observed the chosen height.
        min_consistent: Geometric consistency: other views' depth maps that must agree.
        fill_min_consistent: Agreeing depth maps a pixel needs whose height is a
            segment-plane fill of a hole (0 = ``min_consistent``).
        consistency_all: Check each depth map against every other map in fusion, not only
            against its matching neighbours and the views that matched against it (a view
            at the same place with another heading is no stereo partner but an
            independent check).
        free_space_m: Free-space check in fusion: a point lying more than this in front of
            the surface another view's depth map sees there conflicts with that view
            (metres; 0 = off). See :mod:`o2g_warp.mvs.fusion`.
        max_conflict_ratio: With the free-space check: conflicting views a kept point may
            have per agreeing view.
        keep_unchecked: Fusion keeps points that no other depth map can check (outside
            them or on their holes) without support.
        max_reproj_px: Consistency: round-trip reprojection error bound (pixels).
        max_depth_m: Consistency: depth disagreement bound along the source ray (metres).
        voxel_m: Fusion voxel size (metres; 0 = half the median GSD).
        outlier_k: Statistical outlier removal: neighbours per point (0 = off).
        outlier_std: Drop points whose mean neighbour distance exceeds mean + this * std.
        normal_k: Neighbours for PCA normals.
        fusion_tile_m: Fuse in square tiles of this edge over the AOI (metres; 0 = the
            whole scene at once): each view's consistent points, then each tile's voxel
            merge, outlier test and normals are engine tasks (``engine``) that hold only
            the points of one view or of one tile and its margin
            (:mod:`o2g_warp.mvs.tiled_fusion`). The cloud is the whole-scene one, voxels
            whose neighbours reach beyond the margin aside (counted in the manifest).
        fusion_margin_m: Margin each fusion tile reads around itself (metres): voxels within
            it less one voxel are the neighbours the outlier test and the normals see.
        dsm_cell_m: DSM picture cell size (metres; 0 = median GSD).
        dsm_refine: Learned DSM refinement after fusion (:mod:`o2g_warp.dsmnet`): the fused
            cloud is binned, a network trained on synthetic cities corrects its DSM (roofs
            matched at the ground's height, fattening beside walls, holes), and the stage's
            ``points.ply`` holds one point per cell of the result; the fused cloud is kept
            as ``points_fused.ply``. Not applied to an external cloud (``--points``).
        dsm_refine_model: ONNX file of the refiner ("" = the shipped model).
        dsm_refine_cell_m: Cell size of the refined DSM (metres; the shipped model was
            trained at 0.5 m).
        dsm_refine_band_m: Where at least ``dsm_refine_band_share`` of the views' depth
            maps hold a height in a cell, the refined height stays within their
            interquartile range widened by this much (metres; < 0, the default = no clamp,
            :func:`o2g_warp.dsmnet.runtime.clamp_to_views`): the network fills and corrects
            what the views leave open, not what many of them agree on. 0.5 halves the
            refiner's loss on JAX_068 and gives back a sixth of its gain on the synthetic
            cities (``benchmarks/results/buildings.md``).
        dsm_refine_band_share: Share of the views a cell needs for that clamp, in [0, 1].
        dsm_refine_lower_m: >= 0: a cell the fused cloud fills is lowered by at most this
            much below its highest fused point (metres; < 0, the default = no bound,
            :func:`o2g_warp.dsmnet.runtime.bound_lowering`). Raising, hole filling and the
            cells the cloud leaves empty are not bounded.
        dsm_refine_edit_m: < 0: the refined cloud is one point per cell of the refined
            DSM. >= 0: the fused cloud edited by it with this tolerance (metres): points
            above the refined surface dropped, cells below it given a point at its height,
            walls and the rest kept (:func:`o2g_warp.dsmnet.runtime.edit_cloud`).
        min_points: A fused cloud with fewer points is an error, not a result.
        min_external_overlap: External input: smallest fraction of points inside the
            cameras' footprint.
        threads: Reference views processed at once with engine "threads" (each launch runs
            on one core).
        engine: How reference views are swept: "threads" (this process, ``threads`` views
            at a time), or one engine task per view (:mod:`o2g_warp.mvs.tasks`): "dask" (a
            local Dask cluster of ``workers`` single-threaded processes, or the cluster at
            ``scheduler``), "process" (a pool of ``workers`` processes) or "inline" (this
            process, one after another). The depth maps are the same on every path.
        workers: Worker processes of engine "dask" (local cluster) and "process".
        scheduler: Address of a running Dask scheduler (``tcp://host:8786``) to join
            instead of starting a local cluster; with engine "dask" only.
    """

    image_scale: float = 1.0
    max_views: int = 0
    num_neighbours: int = 4
    min_angle_deg: float = 2.0
    max_angle_deg: float = 40.0
    preferred_angle_deg: float = 12.0
    min_overlap: float = 0.3
    max_incidence_deg: float = 60.0
    num_planes: int = 0
    px_per_plane: float = 1.0
    max_planes: int = 192
    z_margin_m: float = 2.0
    ncc_radius: int = 3
    census_weight: float = 0.0
    census_radius: int = 3
    refine_census_weight: float = 0.0
    prefilter_sigma_px: float = 0.0
    shift_windows: int = 1
    min_std: float = 0.005
    cost_trunc: float = 1.0
    best_k: int = 0
    sgm_paths: int = 8
    sgm_p1: float = 0.03
    sgm_p2: float = 0.3
    sgm_edge: float = 0.05
    refine: bool = False
    refine_scale: float = 1.0
    refine_range: float = 1.5
    refine_px_per_step: float = 0.1
    refine_max_steps: int = 64
    refine_radius: int = 3
    refine_smooth: int = 5
    refine_edge_px: int = 0
    refine_edge_m: float = 1.0
    refine_edge_up_ncc: float = 0.5
    refine_edge_down_margin: float = 0.0
    refine_edge_passes: int = 1
    refine_sgm_paths: int = 8
    refine_sgm_p1: float = 0.02
    refine_sgm_p2: float = 0.2
    refine_keep_coarse: bool = False
    segment_planes: bool = False
    segment_edge: float = 0.01
    segment_min_px: int = 40
    segment_tol_m: float = 1.0
    segment_min_inliers: float = 0.5
    segment_min_valid: float = 0.2
    segment_border_px: int = 0
    max_volume_mb: float = 2048.0
    strip_overlap: int = 16
    min_confidence: float = 0.3
    min_views_seen: int = 1
    min_consistent: int = 1
    fill_min_consistent: int = 0
    consistency_all: bool = False
    free_space_m: float = 0.0
    max_conflict_ratio: float = 0.5
    keep_unchecked: bool = False
    max_reproj_px: float = 1.0
    max_depth_m: float = 1.5
    voxel_m: float = 0.0
    outlier_k: int = 16
    outlier_std: float = 2.5
    normal_k: int = 12
    fusion_tile_m: float = 0.0
    fusion_margin_m: float = 4.0
    dsm_cell_m: float = 0.0
    dsm_refine: bool = False
    dsm_refine_model: str = ""
    dsm_refine_cell_m: float = 0.5
    dsm_refine_band_m: float = -1.0
    dsm_refine_band_share: float = 0.34
    dsm_refine_lower_m: float = -1.0
    dsm_refine_edit_m: float = -1.0
    min_points: int = 100
    min_external_overlap: float = 0.5
    threads: int = 2
    engine: Literal["threads", "dask", "process", "inline"] = "threads"
    workers: int = 2
    scheduler: str = ""

    def __post_init__(self) -> None:
        if not 0.0 < self.image_scale <= 4.0:
            raise ValueError(f"image_scale must be in (0, 4], got {self.image_scale}")
        if self.num_neighbours < 1:
            raise ValueError("num_neighbours must be >= 1")
        if self.sgm_paths not in (0, 4, 8):
            raise ValueError(f"sgm_paths must be 0, 4 or 8, got {self.sgm_paths}")
        if self.refine_sgm_paths not in (0, 4, 8):
            raise ValueError(f"refine_sgm_paths must be 0, 4 or 8, got {self.refine_sgm_paths}")
        if self.shift_windows not in (1, 5, 9):
            raise ValueError(f"shift_windows must be 1, 5 or 9, got {self.shift_windows}")
        if self.ncc_radius < 1 or self.refine_radius < 1:
            raise ValueError("ncc_radius and refine_radius must be >= 1")
        if not (0.0 <= self.census_weight < 1.0 and 0.0 <= self.refine_census_weight < 1.0
                and self.census_radius >= 1):
            raise ValueError(f"census_weight and refine_census_weight must be in [0, 1) and "
                             f"census_radius >= 1, got {self.census_weight}, "
                             f"{self.refine_census_weight} and {self.census_radius}")
        if not 0.0 < self.refine_scale <= 4.0:
            raise ValueError(f"refine_scale must be in (0, 4], got {self.refine_scale}")
        if self.refine_px_per_step <= 0 or self.refine_range <= 0 or self.refine_max_steps < 3:
            raise ValueError("refine_px_per_step and refine_range must be > 0, "
                             "refine_max_steps >= 3")
        if self.refine_edge_px < 0 or self.refine_edge_m <= 0 or self.refine_edge_passes < 1:
            raise ValueError("refine_edge_px must be >= 0, refine_edge_m > 0 and "
                             "refine_edge_passes >= 1")
        if self.segment_min_px < 1 or self.segment_tol_m <= 0 or self.segment_edge <= 0:
            raise ValueError("segment_min_px must be >= 1, segment_tol_m and segment_edge > 0")
        if self.segment_border_px < 0 or self.fill_min_consistent < 0:
            raise ValueError("segment_border_px and fill_min_consistent must be >= 0")
        if not 0.0 <= self.refine_edge_down_margin < 2.0:
            raise ValueError("refine_edge_down_margin must be in [0, 2) (an NCC difference), "
                             f"got {self.refine_edge_down_margin}")
        if self.free_space_m < 0 or self.max_conflict_ratio < 0:
            raise ValueError("free_space_m and max_conflict_ratio must be >= 0")
        if self.fusion_tile_m < 0 or self.fusion_margin_m < 0:
            raise ValueError("fusion_tile_m and fusion_margin_m must be >= 0, got "
                             f"{self.fusion_tile_m} and {self.fusion_margin_m}")
        if 0 < self.fusion_tile_m <= self.fusion_margin_m / 8:
            raise ValueError(f"fusion_tile_m {self.fusion_tile_m} is tiny beside "
                             f"fusion_margin_m {self.fusion_margin_m}: each tile would read "
                             "hundreds of times its own area")
        if self.max_volume_mb < 0 or self.strip_overlap < 0:
            raise ValueError("max_volume_mb and strip_overlap must be >= 0")
        if self.num_planes < 0 or self.num_planes == 1:
            raise ValueError("num_planes must be 0 (automatic) or >= 2")
        if self.best_k < 0:
            raise ValueError("best_k must be >= 0")
        if self.threads < 1 or self.workers < 1:
            raise ValueError("threads and workers must be >= 1")
        if not 0.0 <= self.dsm_refine_band_share <= 1.0:
            raise ValueError(f"dsm_refine_band_share must be in [0, 1], got "
                             f"{self.dsm_refine_band_share}")
        if self.dsm_refine_cell_m <= 0:
            raise ValueError(f"dsm_refine_cell_m must be > 0, got {self.dsm_refine_cell_m}")
        if not self.min_angle_deg < self.max_angle_deg:
            raise ValueError("min_angle_deg must be below max_angle_deg")

    def footprint(self) -> dict[str, float]:
        """Lower bounds of the bytes the stage holds, by setting (the rest follows images)."""
        return {"max_volume_mb (the cost volume budget)": self.max_volume_mb * 2.0**20}
