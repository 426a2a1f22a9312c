"""Configuration of ``o2g train-restorer``: paired data, network, training, export."""

from __future__ import annotations

from dataclasses import dataclass

from o2g_warp.synth.config import check_style


@dataclass
class RestorerConfig:
    """Settings of the restorer training stage (section ``[train-restorer]``).

    Paired data: each city (seed ``seed_base + i``, disjoint from benchmark and test
    scenes, which use seeds below 10 000) is rendered from oblique low-altitude views at
    full detail (target) and reduced detail (input, then degraded on the fly).

    Attributes:
        seed_base: Seed of the first training city; city ``i`` uses ``seed_base + i``.
        n_cities: Cities rendered for training.
        n_heldout_cities: Further cities (after the training ones) kept for evaluation.
        views_per_city: Oblique views rendered per city.
        style: Building style family of every training city, hand-made and pipeline ones
            (``"all"``, or a family of ``o2g_warp.synth.city.STYLES``: a restorer trained on
            ``"modern"`` never sees the ``"traditional"`` roofs and walls, the held-out
            style check of ``benchmarks/results/refine_demo.md``).
        extent_m: Side of each synthetic city (metres).
        altitude_m: Camera height range (metres) at the paper's scale (400-600 m).
        reference_extent_m: City size the paper's altitudes refer to; altitudes are scaled
            by ``extent_m / reference_extent_m`` to fit the synthetic city.
        pitch_deg: Camera pitch range below the horizon (degrees; paper 45-60).
        fov_deg: Horizontal field of view of the views (degrees).
        width: Render width (pixels).
        height: Render height (pixels).
        render_threads: Threads of the renderer.
        blur_sigma: Range of the Gaussian blur sigma (pixels) of the degradation.
        smear_prob: Probability of smeared facades (blur along image vertical on
            near-vertical surfaces).
        smear_len: Range of the smear length (pixels).
        color_shift: Maximum per-channel gain deviation (fraction), bias and gamma change.
        seam_prob: Probability of texture seams (colour steps along random lines).
        noise_sigma: Maximum Gaussian noise sigma (intensity units).
        width_ch: Network width (channels at full resolution).
        enc_blocks: Blocks per encoder level.
        mid_blocks: Blocks at the coarsest level.
        dec_blocks: Blocks per decoder level.
        steps: Maximum optimiser steps.
        time_budget_min: Wall-clock training budget (minutes); training stops at whichever
            of ``steps`` and the budget comes first. 0 = no time limit.
        batch_size: Crops per step.
        crop: Crop side (pixels) of each training sample.
        lr: Peak learning rate of AdamW (cosine decay to 1 % after warm-up).
        weight_decay: AdamW weight decay.
        warmup_steps: Linear warm-up steps.
        charbonnier_eps: Epsilon of the Charbonnier loss (intensity units).
        ssim_weight: Weight of ``1 - SSIM`` in the loss.
        ssim_window: SSIM window size (pixels, odd).
        grad_weight: Weight of the gradient term, the Charbonnier (``charbonnier_eps``)
            distance between the per-channel Sobel derivatives of output and target
            (:func:`o2g_warp.restorer.train.gradient_loss`); 0 = none, as the shipped model.
        train_threads: PyTorch intra-op threads for training.
        eval_every: Steps between held-out evaluations.
        seed: Seed of weight initialisation, crops and degradations.
        exporter: ONNX exporter path (``dynamo`` or ``legacy``).
        opset: ONNX opset.
        install: Copy the exported model onto the shipped ``o2g_warp/models/restorer.onnx``.
        pipeline_cities: Training cities run through the chain itself (MVS, geometry, base
            texture) for pairs of base-textured renders and ground-truth renders of the
            texture stage's pseudo views (:mod:`o2g_warp.restorer.pipeline_pairs`); 0 = the
            hand-made degradations only.
        pipeline_heldout_cities: Further pipeline cities kept for evaluation.
        pipeline_seed_base: Seed of the first pipeline city (>= 10 000, apart from the
            benchmark scenes and from the hand-made pairs' cities).
        pipeline_preset: Preset of the pipeline cities' chain.
        pipeline_sets: Extra ``STAGE.KEY=VALUE`` overrides of that chain.
        pipeline_fraction: Share of each batch drawn from the pipeline pairs (the rest from
            the hand-made ones, which stay as augmentation).
    """

    seed_base: int = 10_000
    n_cities: int = 6
    n_heldout_cities: int = 1
    views_per_city: int = 8
    style: str = "all"
    extent_m: float = 200.0
    altitude_m: tuple[float, float] = (400.0, 600.0)
    reference_extent_m: float = 1000.0
    pitch_deg: tuple[float, float] = (45.0, 60.0)
    fov_deg: float = 50.0
    width: int = 256
    height: int = 192
    render_threads: int = 2
    blur_sigma: tuple[float, float] = (0.6, 2.5)
    smear_prob: float = 0.5
    smear_len: tuple[int, int] = (3, 11)
    color_shift: float = 0.08
    seam_prob: float = 0.5
    noise_sigma: float = 0.02
    width_ch: int = 16
    enc_blocks: tuple[int, ...] = (1, 1, 2)
    mid_blocks: int = 2
    dec_blocks: tuple[int, ...] = (1, 1, 1)
    steps: int = 4000
    time_budget_min: float = 35.0
    batch_size: int = 8
    crop: int = 96
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    charbonnier_eps: float = 1e-3
    ssim_weight: float = 0.2
    ssim_window: int = 7
    grad_weight: float = 0.0
    train_threads: int = 1
    eval_every: int = 250
    seed: int = 0
    exporter: str = "dynamo"
    opset: int = 18
    install: bool = False
    pipeline_cities: int = 0
    pipeline_heldout_cities: int = 1
    pipeline_seed_base: int = 10_100
    pipeline_preset: str = "demo"
    pipeline_sets: tuple[str, ...] = ()
    pipeline_fraction: float = 0.5

    def __post_init__(self) -> None:
        if self.pipeline_cities < 0 or self.pipeline_heldout_cities < 0:
            raise ValueError("pipeline_cities and pipeline_heldout_cities must be >= 0")
        if not 0.0 <= self.pipeline_fraction <= 1.0:
            raise ValueError(f"pipeline_fraction must lie in [0, 1], got "
                             f"{self.pipeline_fraction}")
        if self.pipeline_cities and self.pipeline_seed_base < 10_000:
            raise ValueError("pipeline_seed_base must be >= 10000 (benchmark scenes use lower "
                             "seeds)")
        bad = [s for s in self.pipeline_sets if "=" not in s or "." not in s.split("=")[0]]
        if bad:
            raise ValueError(f"pipeline_sets entries must read STAGE.KEY=VALUE, got {bad}")
        if self.n_cities < 1 or self.views_per_city < 1 or self.n_heldout_cities < 0:
            raise ValueError("n_cities and views_per_city must be >= 1, n_heldout_cities >= 0")
        check_style(self.style)
        if self.width < 16 or self.height < 16:
            raise ValueError(f"render size {self.width}x{self.height} is below 16 pixels")
        if self.crop < 16 or self.crop > min(self.width, self.height):
            raise ValueError(f"crop {self.crop} must lie in [16, min(width, height)]")
        if self.ssim_weight < 0 or self.grad_weight < 0:
            raise ValueError(f"ssim_weight and grad_weight must be >= 0, got "
                             f"{self.ssim_weight} and {self.grad_weight}")
        if self.ssim_window < 3 or self.ssim_window % 2 == 0:
            raise ValueError(f"ssim_window must be odd and >= 3, got {self.ssim_window}")
        if self.exporter not in ("dynamo", "legacy"):
            raise ValueError(f"exporter must be 'dynamo' or 'legacy', got {self.exporter!r}")
        for name in ("altitude_m", "pitch_deg", "blur_sigma", "smear_len"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"{name} range {lo}..{hi} is reversed")

    def footprint(self) -> dict[str, float]:
        """Lower bounds of the bytes the stage holds, by setting."""
        return {
            "views_per_city x width x height (one city's uint8 RGB source and target pairs)":
                6.0 * float(self.views_per_city) * float(self.width) * float(self.height),
            "batch_size x width_ch x crop (one float32 feature map of a batch)":
                4.0 * float(self.batch_size) * float(self.width_ch) * float(self.crop) ** 2,
        }
