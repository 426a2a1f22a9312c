"""Points -> tile work units -> optimised tiles -> one merged mesh, for the stage and its ablation.

What the geometry stage (:mod:`o2g_warp.geometry.pipeline`) and the ablation baselines
(:mod:`o2g_warp.geometry.baselines`) share: :func:`optimise_and_merge` writes the tile work
units, runs them (``cfg.engine``: a process pool, a Dask cluster or this process) and merges
the optimised tiles with :func:`merge`, always as one array task of
:mod:`o2g_warp.engine.arrays` (:meth:`TileSpec.to_arrays` in, :meth:`MergedMesh.from_arrays`
out); :func:`write_mesh_ply` writes a mesh.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp.atomic import atomic_path, remove
from o2g_warp.engine.arrays import map_arrays
from o2g_warp.engine.dask_engine import EngineConfig
from o2g_warp.errors import InputError
from o2g_warp.geo import GeoFrame
from o2g_warp.geometry.carve import DepthViews
from o2g_warp.geometry.config import GeometryConfig
from o2g_warp.geometry.merge import MergedMesh
from o2g_warp.geometry.tiles import (
    TileSpec,
    load_tile_output,
    plan_tiles,
    run_tiles,
    run_tiles_engine,
    tiles_for_cell,
    write_tile_input,
)
from o2g_warp.manifest import StepTimer, no_timer

MERGE_TASK = "merge_task"
"""Folder beside the tile folders holding the merge's array task (inputs and result)."""


def engine_config(cfg: GeometryConfig) -> EngineConfig:
    """Engine settings of the stage's non-tile tasks (merge, UV charts): the Dask cluster
    with engine "dask", this process otherwise.
    """
    return EngineConfig(engine="dask" if cfg.engine == "dask" else "inline",
                        scheduler=cfg.scheduler, workers=cfg.workers)


def write_mesh_ply(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write a binary PLY mesh atomically.

    Args:
        path: The ``.ply`` file.
        vertices: (V, 3) world metres.
        faces: (F, 3) vertex indices.
    """
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    with atomic_path(path) as tmp:
        mesh.export(tmp, file_type="ply", encoding="binary")


def merge(specs: Sequence[TileSpec], heights: Sequence[np.ndarray], cfg: GeometryConfig,
          work_dir: Path) -> MergedMesh:
    """Blend the optimised tiles into one watertight mesh (``merge.merge_arrays`` as an
    array task on :func:`engine_config`'s engine; unchanged inputs reuse its result).

    Args:
        specs: The n x n tiles.
        heights: (G, G) optimised normalised heights per tile.
        cfg: Settings (``k``, ``merge_res`` or ``extract_res``, ``tiles`` per axis,
            ``decimate``, ``flat_tol_m``).
        work_dir: Folder of the task.

    Returns:
        The merged mesh.
    """
    call: dict[str, Any] = {**TileSpec.to_arrays(specs), "heights": np.stack(heights),
                            "k": np.float64(cfg.k),
                            "res": np.int64(cfg.merge_res or cfg.extract_res),
                            "n": np.int64(cfg.tiles), "decimate": np.bool_(cfg.decimate),
                            "flat_tol": np.float64(cfg.flat_tol_m)}
    out = map_arrays("o2g_warp.geometry.merge:merge_arrays", [call], ["merge"], work_dir,
                     engine_config(cfg), desc="merge")
    return MergedMesh.from_arrays(out[0])


def optimise_and_merge(xyz: np.ndarray, frame: GeoFrame, cfg: GeometryConfig, tiles_dir: Path,
                       source: Path | None = None, progress: bool = True,
                       timer: StepTimer = no_timer, views: DepthViews | None = None,
                       ) -> tuple[MergedMesh, list[dict], list[Path]]:
    """Tile work units -> optimised tiles (``cfg.workers`` at a time) -> one merged mesh.

    Args:
        xyz: (N, 3) world points.
        frame: Scene frame (aoi, z_range).
        cfg: Settings.
        tiles_dir: Folder of the tile work units (stale tiles in it are removed); the merge
            task goes beside it (:data:`MERGE_TASK`).
        source: The point-cloud file (for messages).
        progress: Progress bars.
        timer: Times the steps ``tile_inputs``, ``optimise`` and ``merge``.
        views: MVS depth maps for ``cfg.carve`` (``geometry.carve.views_for``).

    Returns:
        ``(merged mesh, tile summaries, tile folders)``.

    Raises:
        InputError: A tile's input is bad (the others are run and kept; with one tile, its
            own error).
    """
    cfg = replace(cfg, tiles=tiles_for_cell(frame.aoi, cfg), cell_m=0.0)
    with timer("tile_inputs"):
        tiles = plan_tiles(frame.aoi, frame.z_range, cfg.tiles, cfg.overlap, cfg.z_pad)
        dirs = []
        bad: list[str] = []
        for s in tiles:
            d = tiles_dir / s.tid
            if d.is_symlink():
                remove(d)
            try:
                write_tile_input(d, s, xyz, cfg, source, views)
            except InputError as e:
                if len(tiles) == 1:
                    raise
                bad.append(f"tile {s.tid}: {e.problem}")
                continue
            dirs.append(d)
        for old in tiles_dir.iterdir():
            if old not in dirs and (old.is_dir() or old.is_symlink()):
                remove(old)
    with timer("optimise"):
        if cfg.engine == "process":
            summaries = run_tiles(dirs, workers=cfg.workers, progress=progress)
        else:
            summaries = run_tiles_engine(dirs, cfg.workers, cfg.scheduler,
                                         inline=cfg.engine == "inline")
    if bad:
        raise InputError(source, f"{len(bad)} of {len(tiles)} tiles failed ("
                                 f"{len(dirs)} finished and are kept; a re-run skips them): "
                                 + "; ".join(bad))
    with timer("merge"):
        specs: list[TileSpec] = []
        heights = []
        for d in dirs:
            spec, h = load_tile_output(d)
            specs.append(spec)
            heights.append(h)
        merged = merge(specs, heights, cfg, tiles_dir.parent / MERGE_TASK)
    return merged, summaries, dirs
