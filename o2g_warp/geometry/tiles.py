"""Tiles: the scene split into N x N self-contained work units, run two at a time.

A tile folder ``ws.geometry_tiles_dir/<tile id>/`` holds everything a worker needs and
everything it produces, so that a cluster scheduler can run ``python -m
o2g_warp.geometry.tiles <tile folder>`` on any machine that has the folder:

- ``input.npz``: ``target`` (R, R) float32 and ``valid`` (R, R) uint8 (eqs. A1-A2 in the
  tile frame), ``box`` (6,) float64 world box ``[xmin, ymin, zmin, xmax, ymax, zmax]`` that
  maps to [-1, 1]^3 per axis, ``core`` (4,) the tile's own xy area without overlap and,
  with ``carve``, ``ceiling`` (G, G) float32 the normalised free-space ceiling at the
  height-grid cell centres (``geometry.carve``);
- ``tile.json``: tile id, grid position and the geometry config the tile runs with;
- ``output.npz`` (written last, atomically): ``heights`` (G, G) float32 normalised, the loss
  ``history`` arrays, ``part_seconds``; ``done.json``: digest of the input it was made from.

A tile whose ``done.json`` matches its input is not run again.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from o2g_warp import logs, urls
from o2g_warp.atomic import save_npz, write_json
from o2g_warp.config import from_mapping, to_dict
from o2g_warp.errors import InputError
from o2g_warp.geometry.carve import DepthViews, column_ceiling
from o2g_warp.geometry.config import GeometryConfig
from o2g_warp.geometry.targets import Box, check_points, height_target

INPUT_NPZ = "input.npz"
TILE_JSON = "tile.json"
OUTPUT_NPZ = "output.npz"
DONE_JSON = "done.json"


def tile_id(ix: int, iy: int) -> str:
    """Id (and folder name) of the tile at grid position ``(ix, iy)``: ``t<ix>_<iy>``."""
    return f"t{ix}_{iy}"


@dataclass(frozen=True)
class TileSpec:
    """One tile of the scene.

    Attributes:
        tid: Tile id, :func:`tile_id` of its grid position.
        ix: Column index along x (0 .. N-1).
        iy: Row index along y.
        core: (xmin, ymin, xmax, ymax) of the tile's own area, world metres.
        box: World box of the tile frame (core plus overlap, scene z range plus padding).
    """

    tid: str
    ix: int
    iy: int
    core: tuple[float, float, float, float]
    box: Box

    @staticmethod
    def to_arrays(specs: Sequence[TileSpec]) -> dict[str, np.ndarray]:
        """Tiles as arrays (for array tasks, :mod:`o2g_warp.engine.arrays`).

        Args:
            specs: T tiles.

        Returns:
            ``boxes`` (T, 6) float64 ``[xmin, ymin, zmin, xmax, ymax, zmax]`` world metres,
            ``cores`` (T, 4) float64 and ``grid_pos`` (T, 2) int64 ``(ix, iy)``.
        """
        return {"boxes": np.array([s.box.to_list() for s in specs], np.float64),
                "cores": np.array([s.core for s in specs], np.float64),
                "grid_pos": np.array([(s.ix, s.iy) for s in specs], np.int64)}

    @staticmethod
    def from_arrays(boxes: np.ndarray, cores: np.ndarray,
                    grid_pos: np.ndarray) -> list[TileSpec]:
        """Inverse of :meth:`to_arrays`.

        Args:
            boxes: (T, 6) tile boxes.
            cores: (T, 4) tile cores.
            grid_pos: (T, 2) grid positions.

        Returns:
            The T tiles.
        """
        return [TileSpec(tile_id(int(ix), int(iy)), int(ix), int(iy),
                         tuple(float(c) for c in core),  # type: ignore[arg-type]
                         Box.from_list(box))
                for box, core, (ix, iy) in zip(boxes, cores, grid_pos, strict=True)]


def tiles_for_cell(aoi: Sequence[float], cfg: GeometryConfig) -> int:
    """Tiles per axis: ``cfg.tiles``, or with ``cfg.cell_m`` the fewest whose extraction
    cells (tile box / ``extract_res``) are no larger than ``cell_m``.

    Args:
        aoi: (xmin, ymin, xmax, ymax) world metres.
        cfg: Settings (``tiles``, ``cell_m``, ``extract_res``, ``overlap``).

    Returns:
        n >= 1.
    """
    if cfg.cell_m <= 0.0:
        return cfg.tiles
    side = max(float(aoi[2]) - float(aoi[0]), float(aoi[3]) - float(aoi[1]))
    core = cfg.cell_m * cfg.extract_res / (1.0 + 2.0 * cfg.overlap)
    return max(1, math.ceil(side / core - 1e-9))


def plan_tiles(aoi: Sequence[float], z_range: Sequence[float], n: int, overlap: float,
               z_pad: float) -> list[TileSpec]:
    """Split the area of interest into n x n tiles.

    Args:
        aoi: (xmin, ymin, xmax, ymax) world metres.
        z_range: (zmin, zmax) world metres.
        n: Tiles per axis.
        overlap: Margin added on every side of a tile, fraction of the core size.
        z_pad: Padding of the z range on both sides, fraction of its extent.

    Returns:
        Tiles in x-major order.
    """
    x0, y0, x1, y1 = map(float, aoi)
    z0, z1 = map(float, z_range)
    if not (x1 > x0 and y1 > y0 and z1 > z0):
        raise InputError(None, f"empty scene bounds aoi={tuple(aoi)} z_range={tuple(z_range)}")
    dz = (z1 - z0) * z_pad
    sx, sy = (x1 - x0) / n, (y1 - y0) / n
    out = []
    for ix in range(n):
        for iy in range(n):
            core = (x0 + ix * sx, y0 + iy * sy, x0 + (ix + 1) * sx, y0 + (iy + 1) * sy)
            mx, my = overlap * sx, overlap * sy
            box = Box((core[0] - mx, core[1] - my, z0 - dz), (core[2] + mx, core[3] + my, z1 + dz))
            out.append(TileSpec(tile_id(ix, iy), ix, iy, core, box))
    return out


def write_tile_input(tile_dir: Path, spec: TileSpec, points_world: np.ndarray,
                     cfg: GeometryConfig, source: str | os.PathLike[str] | None = None,
                     views: DepthViews | None = None) -> None:
    """Write a tile's ``input.npz`` and ``tile.json``.

    Args:
        tile_dir: The tile folder (created).
        spec: The tile.
        points_world: (N, 3) scene points, world metres (those outside the tile are ignored).
        cfg: Geometry settings stored with the tile.
        source: The point-cloud file (for error messages).
        views: MVS depth maps; with ``cfg.carve`` the tile gets their free-space ceiling.

    Raises:
        InputError: No point inside the tile, or bad points.
    """
    pts = spec.box.normalise(check_points(points_world, source))
    lo, hi = np.asarray(spec.box.lo), np.asarray(spec.box.hi)
    sel = np.all((points_world[:, :2] >= lo[:2]) & (points_world[:, :2] <= hi[:2]), axis=1)
    if not sel.any():
        raise InputError(source, f"no point of the cloud lies inside tile {spec.tid} "
                                 f"(x {lo[0]:.1f}..{hi[0]:.1f}, y {lo[1]:.1f}..{hi[1]:.1f} m)")
    target, valid = height_target(pts[sel], cfg.raster_res, source)
    extra: dict[str, np.ndarray] = {}
    if cfg.carve and views is not None:
        extra["ceiling"] = tile_ceiling(spec, cfg, views)
    save_npz(tile_dir / INPUT_NPZ, target=target, valid=valid,
             box=np.asarray(spec.box.to_list()), core=np.asarray(spec.core, np.float64),
             **extra)
    write_json(tile_dir / TILE_JSON, {"tid": spec.tid, "ix": spec.ix, "iy": spec.iy,
                                      "config": tile_config_dict(cfg)})


def tile_ceiling(spec: TileSpec, cfg: GeometryConfig, views: DepthViews) -> np.ndarray:
    """(G, G) float32 normalised free-space ceiling at the tile's height-grid cell centres."""
    g = cfg.grid_res
    c = -1.0 + (2.0 * np.arange(g) + 1.0) / g
    gx, gy = np.meshgrid(c, c, indexing="ij")
    world = spec.box.denormalise(np.stack([gx.ravel(), gy.ravel(), np.zeros(g * g)], 1))
    z = column_ceiling(views, world[:, :2], spec.box.lo[2], spec.box.hi[2], cfg.carve_step_m,
                       cfg.carve_tol_m, cfg.carve_min_views)
    zn = (z - spec.box.center[2]) / spec.box.half[2]
    return np.clip(zn, -1.0, 1.0).reshape(g, g).astype(np.float32)


ENGINE_KEYS = ("workers", "engine", "scheduler")
"""Config keys that choose how tiles run, not what they compute (not part of a tile)."""


def tile_config_dict(cfg: GeometryConfig) -> dict:
    """The config a tile is computed with, without the keys of :data:`ENGINE_KEYS`."""
    return {k: v for k, v in to_dict(cfg).items() if k not in ENGINE_KEYS}


def _input_digest(tile_dir: Path) -> str:
    h = hashlib.sha256()
    for name in (INPUT_NPZ, TILE_JSON):
        h.update((tile_dir / name).read_bytes())
    return h.hexdigest()


def load_tile_config(tile_dir: Path) -> tuple[dict, GeometryConfig]:
    """``tile.json`` contents and its config."""
    p = tile_dir / TILE_JSON
    if not p.is_file():
        raise InputError(p, "tile description missing (write the tile input first)")
    meta = json.loads(p.read_text(encoding="utf-8"))
    return meta, from_mapping(GeometryConfig, meta["config"], "geometry")


def tile_done(tile_dir: Path) -> bool:
    """Whether the tile's output exists and was made from its current input."""
    done = tile_dir / DONE_JSON
    if not (done.is_file() and (tile_dir / OUTPUT_NPZ).is_file()):
        return False
    try:
        return bool(json.loads(done.read_text())["input_sha256"] == _input_digest(tile_dir))
    except (OSError, KeyError, json.JSONDecodeError):
        return False


def run_tile(tile_dir: str | os.PathLike[str], progress: bool = False) -> dict:
    """Optimise one tile from its folder and write ``output.npz`` and ``done.json``.

    Args:
        tile_dir: The tile folder.
        progress: Show a progress bar.

    Returns:
        A summary: tid, seconds, final loss terms, per-part seconds, ``skipped``.
    """
    from o2g_warp.geometry.optimize import TileOptimizer

    d = Path(tile_dir)
    meta, cfg = load_tile_config(d)
    if tile_done(d):
        done = json.loads((d / DONE_JSON).read_text())
        return {**done["summary"], "skipped": True}
    with np.load(d / INPUT_NPZ) as z:
        target, valid, box = z["target"], z["valid"], z["box"]
        ceiling = z["ceiling"] if "ceiling" in z.files else None
    if not np.all(np.isfinite(target)):
        raise InputError(d / INPUT_NPZ, "height target contains NaN heights")
    opt = TileOptimizer(cfg, target, valid, cell_m=float(box[3] - box[0]) / cfg.grid_res,
                        ceiling=ceiling)
    res = opt.run(progress=progress, desc=meta["tid"])
    hist = {f"history_{k}": np.asarray(v, np.float64) for k, v in res.history.items()}
    save_npz(d / OUTPUT_NPZ, heights=res.heights, **hist,
             part_seconds=np.asarray([res.part_seconds[k] for k in sorted(res.part_seconds)]),
             part_names=np.asarray(sorted(res.part_seconds)))
    final = {k: (v[-1] if v else None) for k, v in res.history.items() if k != "step"}
    summary = {"tid": meta["tid"], "seconds": round(res.seconds, 3), "steps": opt.steps_done,
               "final": final, "part_seconds": {k: round(v, 3) for k, v in
                                                res.part_seconds.items()}}
    write_json(d / DONE_JSON, {"input_sha256": _input_digest(d), "summary": summary})
    return {**summary, "skipped": False}


def _worker(tile_dir: str) -> dict:
    return run_tile(tile_dir)


def run_tiles(tile_dirs: Sequence[Path], workers: int = 2, progress: bool = True) -> list[dict]:
    """Run tiles, ``workers`` at a time in separate processes (one core each).

    Args:
        tile_dirs: Tile folders.
        workers: Processes; 1 runs in this process.
        progress: Show a bar over tiles.

    Returns:
        Summaries in the order of ``tile_dirs``.
    """
    todo = [str(d) for d in tile_dirs]
    if workers <= 1 or len(todo) <= 1:
        return [run_tile(d, progress=progress) for d in todo]
    out: dict[str, dict] = {}
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as ex:
        futs = {ex.submit(_worker, d): d for d in todo}
        with logs.progress(total=len(todo), desc="tiles", enabled=progress) as bar:
            from concurrent.futures import as_completed

            for f in as_completed(futs):
                out[futs[f]] = f.result()
                bar.update(1)
    return [out[d] for d in todo]


def engine_tile(inputs: dict[str, Path], params: dict, out_dir: Path) -> dict:
    """Tile task for :mod:`o2g_warp.engine`: one tile from its content-addressed inputs.

    Args:
        inputs: ``input`` (the tile's ``input.npz``) and ``tile`` (its ``tile.json``).
        params: Unused (everything is in the inputs).
        out_dir: Fresh folder that becomes the tile folder.

    Returns:
        The tile summary of :func:`run_tile`.
    """
    import shutil

    shutil.copyfile(inputs["input"], out_dir / INPUT_NPZ)
    shutil.copyfile(inputs["tile"], out_dir / TILE_JSON)
    return run_tile(out_dir)


def warm_worker() -> None:
    """Load the geometry kernel modules once per worker process (not once per tile)."""
    import warp as wp

    from o2g_warp.kernels import flexicubes, heightmap, mesh_losses, optim, zsdf
    from o2g_warp.warp_util import init

    device = init()
    for mod in (flexicubes, heightmap, mesh_losses, optim, zsdf):
        wp.load_module(mod, device=device)


def run_tiles_engine(tile_dirs: Sequence[Path], workers: int = 2, scheduler: str = "",
                     inline: bool = False) -> list[dict]:
    """Run tile folders as engine tasks (Dask distributed, or inline).

    Each tile's input files are stored under their content digest in ``tile_inputs/``
    beside the tile folders; the tile folder is the task's output, published atomically.
    Tiles that fail for a reason in their input are reported by id after the others
    finished (:class:`o2g_warp.engine.dask_engine.TileFailures`).

    Args:
        tile_dirs: Tile folders with their inputs written.
        workers: Local worker processes (ignored with ``scheduler``).
        scheduler: Address of a running Dask scheduler, or empty for a local cluster.
        inline: Run in this process instead (reference runs).

    Returns:
        Summaries in the order of ``tile_dirs``, with ``worker`` and ``peak_rss_mb``.
    """
    from o2g_warp.engine.dask_engine import EngineConfig
    from o2g_warp.engine.dask_engine import run_tiles as run_engine
    from o2g_warp.engine.tasks import TileTask, put_input

    tasks = []
    for d in map(Path, tile_dirs):
        store = urls.path_to_url((d.parent.parent / "tile_inputs").resolve())
        inputs = {"input": put_input(d / INPUT_NPZ, store), "tile": put_input(d / TILE_JSON,
                                                                            store)}
        tasks.append(TileTask(d.name, "o2g_warp.geometry.tiles:engine_tile", inputs, {},
                              urls.path_to_url(d.resolve())))
    cfg = EngineConfig(engine="inline" if inline else "dask", scheduler=scheduler,
                       workers=workers, warmup="o2g_warp.geometry.tiles:warm_worker")
    out = []
    for r in run_engine(tasks, cfg, desc="tiles"):
        out.append({**r.summary, "skipped": r.status == "skipped", "worker": r.worker,
                    "peak_rss_mb": round(r.peak_rss_mb, 1)})
    return out


def load_tile_output(tile_dir: Path) -> tuple[TileSpec, np.ndarray]:
    """A finished tile's spec and optimised heights.

    Raises:
        InputError: Missing output or NaN heights.
    """
    meta, _ = load_tile_config(tile_dir)
    p = tile_dir / OUTPUT_NPZ
    if not p.is_file():
        raise InputError(p, "tile output missing (run the tile first)")
    with np.load(tile_dir / INPUT_NPZ) as z:
        box = Box.from_list(z["box"])
        core = tuple(float(c) for c in z["core"])
    with np.load(p) as z:
        heights = z["heights"]
    if not np.all(np.isfinite(heights)):
        raise InputError(p, "tile heights contain NaN or Inf")
    spec = TileSpec(meta["tid"], int(meta["ix"]), int(meta["iy"]), core, box)  # type: ignore[arg-type]
    return spec, heights


def main(argv: Sequence[str] | None = None) -> int:
    """Run tile folders given on the command line (for a cluster scheduler)."""
    ap = argparse.ArgumentParser(prog="python -m o2g_warp.geometry.tiles",
                                 description="Optimise geometry tile work units.")
    ap.add_argument("tile_dirs", nargs="+", type=Path)
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args(argv)
    for s in run_tiles(args.tile_dirs, args.workers):
        print(json.dumps(s), file=sys.stdout)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
