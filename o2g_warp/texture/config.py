"""Configuration of the appearance stage (``o2g texture``): painting and refinement."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class TextureConfig:
    """Settings of ``o2g texture``.

    Attributes:
        texture_size: Side of the square texture atlas in texels (paper: 8192).
        sat_max_side: Satellite images (and their cameras) are downscaled so that their
            longer side is at most this many pixels before painting (0 = full size).
        backproject_power: Back-projection weight is ``cos(view angle) ** power``.
        backproject_min_cos: Views more grazing than this cosine do not paint a texel.
        visibility_tol_px: Depth-test tolerance of back-projection, in pixel footprints.
        sat_steps: Optimisation steps of the base texture against the satellite views.
        lr: Adam learning rate of the texels (colour units per step).
        gain_lr: Adam learning rate of the per-image gain and bias.
        views_per_step: Views whose losses are summed per step (processed two at a time).
        mse_weight: Weight of the masked MSE term.
        ssim_weight: Weight of the ``1 - SSIM`` term (kornia SSIM, gradient sent back into
            the Warp tape).
        ssim_window: SSIM Gaussian window size (pixels, odd).
        ssim_crop: The SSIM term of each view and step is computed on a random window of
            this side (centred on a pixel that sees the mesh); 0 = whole image.
        gain_bias: Give each satellite image a colour gain and bias (per channel).
        gains: How they are found, with ``gain_bias``: "fit" regresses each image on the
            back-projected texture over the pixels that see the mesh (pooled over the
            tiles with ``tiles``, so that neighbouring tiles see every image in the same
            colours), back-projects again with them and keeps them fixed; "learn"
            optimises them with the texels (per tile with ``tiles``).
        gain_reg: Weight of the pull of gain towards 1 and bias towards 0.
        refine_iterations: Render -> restore -> optimise rounds (paper: 2).
        refine_steps: Optimisation steps per refinement round.
        refine_lr: Texel learning rate during refinement (a fresh Adam takes steps of about
            this size even where gradients are tiny, so it is kept well below ``lr``; the
            default was chosen on a development city, seed 10100, with the restorer of
            hand-made pairs, see ``benchmarks/results/texture.md``; re-measured with the
            restorer of pipeline pairs in ``benchmarks/results/refine_demo.md``: faster rates
            gain more on synthetic cities and lose SSIM on JAX_068).
        refine_sat_weight: Weight of the satellite loss kept during refinement.
        refine_ssim_weight: Weight of the ``1 - SSIM`` term during refinement (every view,
            pseudo and satellite); negative = ``ssim_weight``.
        refine_mask_erode_px: Pseudo-view pixels within this distance of the background
            are left out of the refinement loss.
        refine_strength: Fraction of the restorer's change (restored - render) kept in each
            pseudo-view target: ``target = render + strength * (restored - render)``
            (1 = the restored image itself, the paper's scheme). With the shipped
            restorer, trained on pipeline pairs, 1 gives the demo test views the largest
            gain (``benchmarks/results/refine_demo.md``); the earlier restorer, trained on
            hand-made degradations only, needed 0.25 (``benchmarks/results/texture.md``).
        refine_lowfreq_sigma_px: When > 0, the targets keep the render's low frequencies
            (masked Gaussian of this sigma, pixels) and take only the restorer's detail
            (high-pass transfer); 0 = off.
        pseudo_altitude_m: Pseudo drone altitude above ground (paper: about 450 m).
        pseudo_pitch_deg: Downward pitch of the pseudo drone cameras (paper: 45).
        pseudo_spacing_m: Grid spacing of the pseudo drone targets (paper: 150 m).
        pseudo_headings: Headings per grid point, evenly spread (paper: 4).
        pseudo_reference_extent_m: Scene extent the distances above are given for; with
            ``pseudo_scale_to_scene`` they scale by ``scene extent / this``.
        pseudo_scale_to_scene: Scale altitude and spacing to the scene's extent.
        pseudo_width: Pseudo view width in pixels.
        pseudo_height: Pseudo view height in pixels.
        pseudo_fov_deg: Horizontal field of view of the pseudo views (degrees).
        pseudo_max_views: Keep at most this many pseudo views (evenly subsampled; 0 = all).
        restorer_model: Path of the ONNX restorer; empty = the shipped model.
        restorer_tile: Tile size the restorer runs at (pixels).
        restorer_overlap: Overlap of restorer tiles (pixels).
        test_view_scale: Scale of the held-out test-view renders relative to their cameras.
        tiles: Paint and refine each geometry tile's part of the atlas as its own engine
            task, from crops of the views that see it (:mod:`o2g_warp.texture.tiled`); off:
            one optimisation over the whole scene in this process.
        engine: Where the tile tasks run with ``tiles``: "threads" (``threads`` tasks at a
            time in this process), "process" (a pool of ``workers`` processes), "dask" (a
            local cluster of ``workers`` processes, or the cluster at ``scheduler``) or
            "inline" (this process, in order).
        workers: Worker processes of engines "process" and "dask".
        scheduler: Address of a running Dask scheduler (``tcp://host:8786``), engine "dask".
        tile_pad_px: Pixels around a tile's projected bounding box in each view crop.
        threads: Worker threads (Warp launches use one core each).
        seed: Seed of the view shuffling.
        checkpoint_s: Wall seconds between saves of the optimiser state inside a phase
            (``texture/partial/``, see :mod:`o2g_warp.texture.checkpoint`); 0 = after
            every step. Finished phases are always kept until the stage completes.
    """

    texture_size: int = 2048
    sat_max_side: int = 0
    backproject_power: float = 2.0
    backproject_min_cos: float = 0.05
    visibility_tol_px: float = 2.0
    sat_steps: int = 200
    lr: float = 0.01
    gain_lr: float = 0.002
    views_per_step: int = 2
    mse_weight: float = 1.0
    ssim_weight: float = 0.2
    ssim_window: int = 11
    ssim_crop: int = 256
    gain_bias: bool = True
    gains: str = "fit"
    gain_reg: float = 0.01
    refine_iterations: int = 2
    refine_steps: int = 100
    refine_lr: float = 0.0005
    refine_sat_weight: float = 1.0
    refine_ssim_weight: float = -1.0
    refine_mask_erode_px: int = 3
    refine_strength: float = 1.0
    refine_lowfreq_sigma_px: float = 0.0
    pseudo_altitude_m: float = 450.0
    pseudo_pitch_deg: float = 45.0
    pseudo_spacing_m: float = 150.0
    pseudo_headings: int = 4
    pseudo_reference_extent_m: float = 1000.0
    pseudo_scale_to_scene: bool = True
    pseudo_width: int = 512
    pseudo_height: int = 512
    pseudo_fov_deg: float = 60.0
    pseudo_max_views: int = 0
    restorer_model: str = ""
    restorer_tile: int = 512
    restorer_overlap: int = 32
    test_view_scale: float = 1.0
    tiles: bool = False
    engine: str = "threads"
    workers: int = 2
    scheduler: str = ""
    tile_pad_px: int = 16
    threads: int = 2
    seed: int = 0
    checkpoint_s: float = 600.0

    def __post_init__(self) -> None:
        if self.texture_size < 8:
            raise ValueError(f"texture_size must be >= 8, got {self.texture_size}")
        if self.ssim_window < 3 or self.ssim_window % 2 == 0:
            raise ValueError(f"ssim_window must be odd and >= 3, got {self.ssim_window}")
        if not 0.0 < self.pseudo_pitch_deg <= 90.0:
            raise ValueError(f"pseudo_pitch_deg must be in (0, 90], got {self.pseudo_pitch_deg}")
        if self.pseudo_headings < 1 or self.pseudo_spacing_m <= 0 or self.pseudo_altitude_m <= 0:
            raise ValueError("pseudo_headings, pseudo_spacing_m and pseudo_altitude_m must be > 0")
        if self.threads < 1 or self.views_per_step < 1:
            raise ValueError("threads and views_per_step must be >= 1")
        if not 0.0 <= self.refine_strength <= 1.0:
            raise ValueError(f"refine_strength must be in [0, 1], got {self.refine_strength}")
        if self.refine_lowfreq_sigma_px < 0:
            raise ValueError("refine_lowfreq_sigma_px must be >= 0, got "
                             f"{self.refine_lowfreq_sigma_px}")
        if self.checkpoint_s < 0:
            raise ValueError(f"checkpoint_s must be >= 0, got {self.checkpoint_s}")
        if self.engine not in ("threads", "process", "dask", "inline"):
            raise ValueError(f"engine must be threads, process, dask or inline, got "
                             f"{self.engine!r}")
        if self.gains not in ("fit", "learn"):
            raise ValueError(f"gains must be fit or learn, got {self.gains!r}")
        if self.workers < 1 or self.tile_pad_px < 0:
            raise ValueError("workers must be >= 1 and tile_pad_px >= 0")
        if self.test_view_scale <= 0:
            raise ValueError(f"test_view_scale must be > 0, got {self.test_view_scale}")

    @property
    def learns_gains(self) -> bool:
        """The optimiser learns the images' gains and biases."""
        return self.gain_bias and self.gains == "learn"

    @property
    def fits_gains(self) -> bool:
        """The gains and biases are fitted before the base and kept fixed."""
        return self.gain_bias and self.gains == "fit"

    def footprint(self) -> dict[str, float]:
        """Lower bounds of the bytes the stage holds, by setting."""
        rgb32 = 12.0
        return {
            "texture_size (float32 RGB texels, gradient and two Adam moments)":
                4.0 * rgb32 * float(self.texture_size) ** 2,
            "pseudo_width x pseudo_height (one float32 RGB pseudo view)":
                rgb32 * float(self.pseudo_width) * float(self.pseudo_height),
            "restorer_tile (one float32 RGB tile in and out)":
                2.0 * rgb32 * float(self.restorer_tile) ** 2,
            "sat_max_side (one float32 RGB satellite view)": rgb32 * float(self.sat_max_side) ** 2,
        }
