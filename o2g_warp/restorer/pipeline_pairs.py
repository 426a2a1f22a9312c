"""Restorer training pairs made by the pipeline itself: base-textured renders vs the truth.

Each training city (a synthetic scene with a seed of its own, apart from every benchmark
scene) runs through the chain up to the satellite-painted base texture (``o2g run --only
synth,mvs,geometry,texture`` with no refinement round). The base-textured mesh is then
rendered from the texture stage's own pseudo drone poses, the very renders the restorer
receives at refinement time, and each render is paired with the ground-truth render of the
same pose. So the inputs carry the degradations the restorer really meets: geometry errors
next to walls, smeared facades, shadows baked in from the satellite images, seams.

The pairs of one city are cached as a :class:`~o2g_warp.restorer.data.PairSet` file; the data
set's manifest (``pipeline_pairs.json`` beside them) records its version, the chain's
settings and, per city, the file, its SHA-256 and its pair count. Caches whose settings
differ get other names, so a changed setting never reuses stale pairs.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from o2g_warp.atomic import write_json
from o2g_warp.errors import InputError
from o2g_warp.manifest import file_digest, read_manifest
from o2g_warp.restorer.config import RestorerConfig
from o2g_warp.restorer.data import PairSet, facade_mask
from o2g_warp.workspace import Workspace

if TYPE_CHECKING:
    from o2g_warp.synth.render import Renderer

DATASET_VERSION = 1
"""Version of the pair definition; bump it when what a pair means changes."""

CHAIN = ("synth", "mvs", "geometry", "texture")
"""Stages each training city runs through (the texture stage with no refinement round)."""


def pipeline_seeds(cfg: RestorerConfig) -> tuple[list[int], list[int]]:
    """Seeds of the training and held-out pipeline cities."""
    train = [cfg.pipeline_seed_base + i for i in range(cfg.pipeline_cities)]
    held = [cfg.pipeline_seed_base + cfg.pipeline_cities + i
            for i in range(cfg.pipeline_heldout_cities if cfg.pipeline_cities else 0)]
    return train, held


def chain_overrides(cfg: RestorerConfig, seed: int) -> list[str]:
    """``--set`` overrides of one city's chain run."""
    style = [f"synth.style={cfg.style}"] if cfg.style != "all" else []
    return [f"synth.seed={seed}", "texture.refine_iterations=0", *style, *cfg.pipeline_sets]


def settings_key(cfg: RestorerConfig) -> str:
    """Short digest of everything that shapes a city's pairs (part of the cache names)."""
    doc: dict[str, Any] = {"version": DATASET_VERSION, "preset": cfg.pipeline_preset,
                           "sets": list(cfg.pipeline_sets)}
    if cfg.style != "all":  # the caches of every earlier run keep their names
        doc["style"] = cfg.style
    return hashlib.sha1(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:10]


def city_workspace(data_dir: Path, seed: int, style: str = "all") -> Path:
    """The scene workspace of one training city (of a style family other than "all": a
    folder of its own, so that both can be kept).
    """
    return data_dir / "cities" / (f"seed_{seed}" if style == "all" else f"seed_{seed}_{style}")


def cache_path(data_dir: Path, seed: int, cfg: RestorerConfig) -> Path:
    """The pair file of one city."""
    return data_dir / f"pipeline_{seed}_{settings_key(cfg)}.npz"


def manifest_path(data_dir: Path) -> Path:
    """The data set's manifest."""
    return data_dir / "pipeline_pairs.json"


def run_city_chain(root: Path, seed: int, cfg: RestorerConfig, quiet: bool = True) -> None:
    """Run the chain through the base texture on one training city (a no-op when done).

    Each stage skips itself when its inputs and config are unchanged, so an interrupted
    run picks up at the stage it stopped in.

    Raises:
        InputError: A stage failed (its log is in the city's workspace).
    """
    cmd = [sys.executable, "-m", "o2g_warp.cli", "run", "--out", str(root), "--preset",
           cfg.pipeline_preset, "--only", ",".join(CHAIN)]
    for s in chain_overrides(cfg, seed):
        cmd += ["--set", s]
    if quiet:
        cmd.append("--quiet")
    rc = subprocess.run(cmd, check=False).returncode
    if rc != 0:
        raise InputError(root, f"the chain of training city {seed} failed (exit {rc}); "
                               "see the stage logs in this workspace")


def _u8(img: np.ndarray) -> np.ndarray:
    return (np.clip(np.nan_to_num(img), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def truth_renderer(ws: Workspace) -> tuple[Renderer, int]:
    """The ground-truth renderer of a synthetic workspace's city, and its samples per pixel.

    The city is rebuilt from the synth stage's recorded settings (seed, extent, block and
    lot scale, style) with the recorded sun, as the stage rendered its test views.

    Raises:
        InputError: No synth manifest (not a synthetic workspace, or synth has not run).
    """
    from o2g_warp.synth.city import generate_city
    from o2g_warp.synth.render import Renderer

    m = read_manifest(ws.manifest("synth"))
    if m is None or not isinstance(m.get("config"), dict):
        raise InputError(ws.manifest("synth"), "missing or unreadable: the ground truth needs "
                                               "a synthetic scene whose synth stage has run")
    synth = m["config"]
    city = generate_city(int(synth["seed"]), float(synth["extent_m"]), "full",
                         float(synth.get("block_scale", 1.0)),
                         float(synth.get("lot_scale", 1.0)), str(synth.get("style", "all")))
    return (Renderer(city, float(synth["sun_elevation_deg"]), float(synth["sun_azimuth_deg"])),
            int(synth.get("test_spp", 1)))


def render_pairs(ws: Workspace, threads: int = 2,
                 progress: Callable[[int], None] | None = None) -> PairSet:
    """Pairs of one finished city: base-textured renders and GT renders of the pseudo views.

    Pixels where the mesh is not seen (beyond its edge) are black in both images, so the
    network is neither asked to invent them nor rewarded for copying them.

    Args:
        ws: A scene workspace whose texture stage has run (``texture_base.png``) and that
            holds its synthetic ground truth (``gt/scene.json``).
        threads: Render threads.
        progress: Called with 1 after each view.

    Returns:
        The pairs, one per pseudo view, at the texture stage's pseudo-view size.

    Raises:
        InputError: Missing stage outputs or ground truth.
    """
    from o2g_warp import config as cfgmod
    from o2g_warp.geo import GeoFrame
    from o2g_warp.images import read_image
    from o2g_warp.texture import paint
    from o2g_warp.texture.pipeline import pseudo_cameras
    from o2g_warp.texture.refine import render_views

    for p in (ws.texture_base_image, ws.geometry_atlas):
        if not p.is_file():
            raise InputError(p, "missing: run the chain through the texture stage first")
    configs = {}
    for stage in ("synth", "texture"):
        m = read_manifest(ws.manifest(stage))
        if m is None or not isinstance(m.get("config"), dict):
            raise InputError(ws.manifest(stage), "missing or unreadable: run the chain "
                                                 "through the texture stage first")
        configs[stage] = m["config"]
    tex_cfg = cfgmod.from_mapping(cfgmod.section_class("texture"), configs["texture"],
                                  "texture manifest")
    atlas = paint.load_atlas(ws.geometry_atlas)
    aoi = GeoFrame.load(ws.geo_json).aoi if ws.geo_json.is_file() else None
    cams = pseudo_cameras(atlas, tex_cfg, aoi)
    views = paint.prepare_views(atlas, cams, [None] * len(cams), threads,
                                gain_indices=[-1] * len(cams), source=ws.geometry_atlas)
    base = read_image(ws.texture_base_image)
    renders = render_views(base, views, threads)
    truth, spp = truth_renderer(ws)
    seed = int(configs["synth"]["seed"])
    src, tgt, fac = [], [], []
    for view, img in zip(views, renders, strict=True):
        r = truth.render(view.camera, threads=threads, spp=spp)
        seen = (view.face_id >= 0)[..., None]
        src.append(_u8(np.where(seen, img, 0.0)))
        tgt.append(_u8(np.where(seen, r.rgb, 0.0)))
        fac.append(facade_mask(r.normal, r.depth, view.camera) * seen[..., 0])
        if progress is not None:
            progress(1)
    n = len(src)
    return PairSet(np.stack(tgt), np.stack(src), np.stack(fac).astype(np.uint8),
                   np.full(n, seed, np.int64))


def prepare_pipeline_pairs(cfg: RestorerConfig, data_dir: Path, quiet: bool = False
                           ) -> tuple[PairSet | None, PairSet | None]:
    """Run (or reuse) every pipeline city and its pairs; write the data set's manifest.

    Args:
        cfg: ``pipeline_*`` settings (no cities: nothing to do).
        data_dir: Folder of the caches (the training run's data folder).
        quiet: No progress output.

    Returns:
        train, held-out pair sets (None when ``cfg.pipeline_cities`` is 0).
    """
    from o2g_warp import logs

    train_seeds, held_seeds = pipeline_seeds(cfg)
    if not train_seeds:
        return None, None
    cities: list[dict[str, Any]] = []
    loaded: dict[int, PairSet] = {}
    for seed in train_seeds + held_seeds:
        path = cache_path(data_dir, seed, cfg)
        if not path.is_file():
            root = city_workspace(data_dir, seed, cfg.style)
            if not quiet:
                print(f"o2g train-restorer: pipeline city {seed}: chain "
                      f"({', '.join(CHAIN)}) in {root}", flush=True)
            run_city_chain(root, seed, cfg, quiet=True)
            bar = logs.progress(desc=f"pipeline pairs {seed}", unit="view", enabled=not quiet)
            pairs = render_pairs(Workspace(root), cfg.render_threads, progress=bar.update)
            bar.close()
            pairs.save(path)
        ps = loaded[seed] = PairSet.load(path)
        cities.append({"seed": seed, "split": "train" if seed in train_seeds else "heldout",
                       "file": path.name, "sha256": file_digest(path), "pairs": len(ps),
                       "size": [int(ps.target.shape[2]), int(ps.target.shape[1])]})
    write_json(manifest_path(data_dir), {
        "dataset": "o2g-warp restorer pipeline pairs", "version": DATASET_VERSION,
        "definition": "input: base-textured mesh rendered from the texture stage's pseudo "
                      "drone poses; target: ground-truth render of the same pose; black where "
                      "the mesh is not seen",
        "chain": list(CHAIN), "preset": cfg.pipeline_preset,
        "overrides": chain_overrides(cfg, 0)[1:], "settings_key": settings_key(cfg),
        "cities": cities})

    held = PairSet.concat([loaded[s] for s in held_seeds]) if held_seeds else None
    return PairSet.concat([loaded[s] for s in train_seeds]), held
