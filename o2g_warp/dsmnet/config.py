"""Configuration of ``o2g train-dsmnet`` (training cities, network shape, optimisation)."""

from __future__ import annotations

from dataclasses import dataclass, field

_FOUR_HEADINGS = 'synth.sat_headings=["north","east","south","west"]'

CAPTURES: tuple[str, ...] = (
    "",
    f"{_FOUR_HEADINGS};synth.sun_jitter_deg=15;synth.gain_jitter=0.12",
    f"synth.block_scale=2;synth.lot_scale=3;{_FOUR_HEADINGS}",
)
"""The training cities' captures: the preset's (8 views of the demo); 16 views from four
headings with a stronger spread of sun and colour between dates; 16 views of a city of
large blocks and buildings (35-100 m, as the halls and towers of JAX_068)."""


@dataclass
class DSMNetConfig:
    """Settings of ``o2g train-dsmnet``.

    Training cities are synthetic scenes (seed ``seed_base + i``; seeds from 20 000 are used
    by no benchmark scene, test or other training set) run through ``o2g synth`` and
    ``o2g mvs`` of ``preset`` with the refinement off; the last ``heldout_cities`` are only
    evaluated.

    Attributes:
        cities: Training cities.
        heldout_cities: Further cities for the held-out error (not trained on).
        seed_base: Seed of the first city.
        preset: Preset of the cities' synth and mvs runs.
        city_sets: Extra ``--set`` overrides of every city's runs.
        city_variants: Captures the cities cycle through: city ``i`` (training, then
            held-out) takes entry ``i % len(city_variants)``, a ``;``-separated list of
            ``--set`` overrides ("" = the preset's capture), so that the network meets more
            than one view count, sun and radiometry.
        width: Network channels at the first level (doubles per level).
        enc_blocks: Blocks per encoder level.
        mid_blocks: Blocks at the coarsest level.
        dec_blocks: Blocks per decoder level.
        steps: Optimiser steps.
        batch: Crops per step.
        crop: Crop side (cells of 0.5 m).
        lr: Peak learning rate.
        weight_decay: AdamW weight decay.
        grad_clip: Largest gradient norm of a step (0 = no clipping).
        time_budget_min: Stop training after this many minutes (0 = no limit).
        eval_every: Steps between held-out evaluations and checkpoints.
        seed: Seed of the weights and the crops.
        threads: Torch threads.
        install: Replace the shipped model (``o2g_warp/models/dsmnet.onnx``) and its card.
    """

    cities: int = 12
    heldout_cities: int = 3
    seed_base: int = 20_000
    preset: str = "demo"
    city_sets: list[str] = field(default_factory=list)
    city_variants: list[str] = field(default_factory=lambda: list(CAPTURES))
    width: int = 16
    enc_blocks: list[int] = field(default_factory=lambda: [1, 1, 2, 2])
    mid_blocks: int = 2
    dec_blocks: list[int] = field(default_factory=lambda: [1, 1, 1, 1])
    steps: int = 5000
    batch: int = 2
    crop: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    time_budget_min: float = 0.0
    eval_every: int = 250
    seed: int = 0
    threads: int = 2
    install: bool = False

    def __post_init__(self) -> None:
        if self.cities < 1 or self.heldout_cities < 0:
            raise ValueError("cities must be >= 1 and heldout_cities >= 0")
        if self.seed_base < 20_000:
            raise ValueError("seed_base must be >= 20000 (lower seeds belong to benchmark "
                             "scenes, tests and the restorer's training cities)")
        if self.steps < 1 or self.batch < 1 or self.eval_every < 1 or self.threads < 1:
            raise ValueError("steps, batch, eval_every and threads must be >= 1")
        if self.crop < 32 or self.crop % 32:
            raise ValueError(f"crop must be a multiple of 32, >= 32, got {self.crop}")
        if self.lr <= 0 or min(self.weight_decay, self.time_budget_min, self.grad_clip) < 0:
            raise ValueError("lr must be > 0, weight_decay, grad_clip and time_budget_min >= 0")
        for v in self.city_variants:
            bad = [o for o in v.split(";") if o.strip() and "=" not in o]
            if bad:
                raise ValueError(f"city_variants entry {v!r}: {bad[0]!r} is not KEY=VALUE")

    def city_overrides(self, seed: int) -> list[str]:
        """The ``--set`` overrides of city ``seed`` (shared ones, then its variant's)."""
        sets = list(self.city_sets)
        if self.city_variants:
            variant = self.city_variants[(seed - self.seed_base) % len(self.city_variants)]
            sets += [v.strip() for v in variant.split(";") if v.strip()]
        return sets

    def seeds(self) -> tuple[list[int], list[int]]:
        """Seeds of the training and held-out cities."""
        train = [self.seed_base + i for i in range(self.cities)]
        held = [self.seed_base + self.cities + i for i in range(self.heldout_cities)]
        return train, held
