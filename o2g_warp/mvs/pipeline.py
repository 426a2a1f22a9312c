"""The MVS stage as a library call: views -> depth maps -> fused cloud -> files.

``run_mvs(ws, cfg)`` selects neighbours, sweeps each reference view (two at a time in
threads: a Warp CPU launch runs on one core and releases the GIL; or one engine task per
view, :mod:`o2g_warp.mvs.tasks`, as ``engine`` says), fuses the depth maps (the whole
scene at once, or in tiles of the AOI as engine tasks: :mod:`o2g_warp.mvs.tiled_fusion`)
and writes ``ws.mvs_depth_dir``, ``ws.mvs_points`` and ``ws.mvs_dsm_png``. An external
cloud (``points``) or external depth maps (``depths``) replace the sweep.

The stage holds no view's pixels for long: a sweep reads its reference view and
neighbours from their files (views shared by the sweeps in flight are read once), and
fusion reads each view's colours when it takes up that view's depth map.

The depth maps in ``ws.mvs_depth_dir`` carry their view's key
(:func:`o2g_warp.mvs.tasks.view_key`): a re-run, for instance after a change of a fusion
setting (:data:`o2g_warp.mvs.tasks.FUSION_KEYS`), loads every view whose key matches
instead of sweeping it again, before the folder is replaced by the new maps.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import warp as wp

from o2g_warp import logs, warp_util
from o2g_warp.atomic import atomic_dir
from o2g_warp.errors import InputError
from o2g_warp.kernels import stereo as stereo_kernels
from o2g_warp.manifest import StepTimer, no_timer
from o2g_warp.mvs import external
from o2g_warp.mvs.config import MVSConfig
from o2g_warp.mvs.fusion import fuse, pca_normals, statistical_outliers
from o2g_warp.mvs.pictures import rasterize_dsm, save_dsm_png
from o2g_warp.mvs.planesweep import DepthMap
from o2g_warp.mvs.scene import LazyImages, MVSScene, load_scene
from o2g_warp.mvs.selection import PairScore, select_neighbours
from o2g_warp.mvs.tasks import (
    AnyDepth,
    DepthFile,
    ViewImages,
    as_depth_map,
    camera_arrays,
    depth_arrays,
    find_view,
    fusion_engine_config,
    read_view,
    save_view,
    sweep_view,
    sweep_views_engine,
    view_keys,
)
from o2g_warp.mvs.tiled_fusion import fuse_tiled
from o2g_warp.pointcloud import PointCloud, write_ply
from o2g_warp.workspace import Workspace

_log = logs.get("mvs")


@dataclass
class MVSResult:
    """What the stage produced.

    Attributes:
        cloud: The fused cloud.
        depth_maps: Per-view depth maps (empty for an external cloud); with the tiled
            fusion of a written run, the files in ``ws.mvs_depth_dir``
            (:class:`o2g_warp.mvs.tasks.DepthFile`, ``load()`` reads one).
        stats: Counts, plane settings and neighbour choices for the manifest.
        fused: The fused cloud before the learned DSM refinement (None without it).
    """

    cloud: PointCloud
    depth_maps: list[AnyDepth] = field(default_factory=list)
    stats: dict[str, Any] = field(default_factory=dict)
    fused: PointCloud | None = None


def _describe_pairs(scene: MVSScene, scores: dict[int, list[PairScore]]) -> str:
    best = max((s for v in scores.values() for s in v), key=lambda s: s.overlap, default=None)
    if best is None:
        return "no candidate pairs"
    return (f"largest footprint overlap of any pair is {100 * best.overlap:.0f}% "
            f"(triangulation angle {best.angle_deg:.1f} deg)")


def neighbours_or_fail(ws: Workspace, scene: MVSScene, cfg: MVSConfig
                       ) -> tuple[dict[int, list[int]], dict[int, list[PairScore]]]:
    """Neighbour choice; an error naming the cause when no two views can be matched."""
    z_mid = 0.5 * (scene.geo.z_range[0] + scene.geo.z_range[1])
    neighbours, scores = select_neighbours(scene.cameras, z_mid, cfg)
    if not any(neighbours.values()):
        raise InputError(ws.sparse_dir, "no two views overlap enough for stereo (need "
                                        f"{100 * cfg.min_overlap:.0f}% footprint overlap and "
                                        f"a {cfg.min_angle_deg:g}-{cfg.max_angle_deg:g} deg "
                                        f"triangulation angle); {_describe_pairs(scene, scores)}")
    lonely = [scene.names[i] for i, n in neighbours.items() if not n]
    if lonely:
        msg = (f"{len(lonely)} view(s) have no usable neighbour and are not used as "
               f"reference: {', '.join(lonely[:5])}")
        scene.warnings.append(msg)
        _log.warning(f"o2g mvs: warning: {msg}")
    return neighbours, scores


class SharedViews:
    """Views read from their files for the sweeps in flight: a view is read once while
    any sweep holds it and dropped when the last lets go, so at most the views of the
    sweeps running at once are in memory.

    Args:
        read: Scene index -> the view (:func:`o2g_warp.mvs.tasks.read_view`).
    """

    @dataclass
    class _Held:
        users: int = 0
        view: ViewImages | None = None
        lock: threading.Lock = field(default_factory=threading.Lock)

    def __init__(self, read: Callable[[int], ViewImages]) -> None:
        self._read = read
        self._lock = threading.Lock()
        self._held: dict[int, SharedViews._Held] = {}

    def __len__(self) -> int:
        """Views held now."""
        with self._lock:
            return len(self._held)

    @contextlib.contextmanager
    def hold(self, indices: Sequence[int]) -> Iterator[list[ViewImages]]:
        """The views ``indices`` (distinct scene indices), read unless another sweep holds
        them, for the duration of the block.

        Raises:
            InputError: An image is missing or unreadable.
        """
        with self._lock:
            held = [self._held.setdefault(j, SharedViews._Held()) for j in indices]
            for h in held:
                h.users += 1
        try:
            views = []
            for j, h in zip(indices, held, strict=True):
                with h.lock:
                    if h.view is None:
                        h.view = self._read(j)
                views.append(h.view)
            yield views
        finally:
            with self._lock:
                for j, h in zip(indices, held, strict=True):
                    h.users -= 1
                    if h.users == 0:
                        del self._held[j]


def sweep_views(scene: MVSScene, neighbours: dict[int, list[int]], cfg: MVSConfig,
                progress: bool = True, resume_dir: Path | None = None,
                reuse: Sequence[Path] = (), as_files: bool = False,
                usage: dict[str, Any] | None = None
                ) -> tuple[list[AnyDepth], list[int], dict[str, Any]]:
    """Plane-sweep every view that has neighbours (:func:`o2g_warp.mvs.tasks.sweep_view`):
    ``cfg.threads`` views at a time in this process (``cfg.engine`` "threads"), or as one
    engine task per view (:func:`o2g_warp.mvs.tasks.sweep_views_engine`). Every image a
    reference view uses is read once first for the views' keys
    (:func:`o2g_warp.mvs.tasks.view_keys`): a bad image fails the stage before any sweep;
    each sweep then reads its views again (:class:`SharedViews`).

    Args:
        scene: The loaded scene.
        neighbours: Neighbour indices per view.
        cfg: Stage config.
        progress: Show a progress bar.
        resume_dir: When given, each finished view's depth map is saved there with a key of
            everything it depends on, and views whose saved key matches are loaded instead
            of swept again (an interrupted run resumes view by view). The engine keeps its
            task inputs and outputs there (in a temporary folder when None).
        reuse: Further folders of keyed depth maps (:func:`o2g_warp.mvs.tasks.save_view`'s
            layout: the stage's last ``ws.mvs_depth_dir``), only read: a view whose key
            matches a map there is loaded, not swept.
        as_files: With ``resume_dir``: give each depth map as its saved file
            (:class:`o2g_warp.mvs.tasks.DepthFile`, in ``resume_dir`` or ``reuse``), not
            held in memory (for the tiled fusion, which reads one map at a time).
        usage: When given, receives the worker processes' peak memory of an engine with
            workers (:func:`o2g_warp.mvs.tasks.worker_usage`).

    Returns:
        depth maps, the scene index of each, and plane settings per view (with the view's
        ``key``, and ``resumed`` for a view loaded instead of swept).
    """
    as_files = as_files and resume_dir is not None
    if cfg.engine != "threads":
        if resume_dir is not None:
            return sweep_views_engine(scene, neighbours, cfg, resume_dir, progress, reuse,
                                      as_files, usage)
        with tempfile.TemporaryDirectory(prefix="o2g-mvs-") as tmp:
            return sweep_views_engine(scene, neighbours, cfg, Path(tmp), progress, reuse,
                                      usage=usage)
    keys, _ = view_keys(scene, neighbours, cfg)
    shared = SharedViews(lambda j: read_view(scene.files[j], cfg.prefilter_sigma_px))
    folders = [*([resume_dir] if resume_dir is not None else []), *reuse]
    planes_info: dict[str, Any] = {}

    def swept(i: int) -> tuple[DepthMap, dict[str, Any]]:
        with shared.hold([i, *neighbours[i]]) as (ref, *srcs):
            return sweep_view(ref, srcs, scene.geo.z_range, cfg)

    def one(i: int) -> AnyDepth:
        name = scene.names[i]
        done = find_view(folders, name, keys[i], as_file=as_files)
        if done is not None:
            planes_info[name] = {**done[1], "key": keys[i], "resumed": True}
            return done[0]
        dm, info = swept(i)
        planes_info[name] = {**info, "key": keys[i]}
        if resume_dir is not None:
            save_view(resume_dir, dm, keys[i], info)
            if as_files:
                return DepthFile(resume_dir / f"{Path(name).stem}.npz", name, dm.camera)
        return dm

    refs = list(keys)
    warp_util.init()
    wp.load_module(stereo_kernels, device=warp_util.device())
    with ThreadPoolExecutor(max_workers=cfg.threads) as pool:
        maps = list(logs.progress(pool.map(one, refs), total=len(refs), desc="o2g mvs: sweep",
                                  unit="view", enabled=progress))
    return maps, refs, planes_info


def _consistency_neighbours(refs: list[int], neighbours: dict[int, list[int]],
                            every_view: bool = False) -> dict[int, list[int]]:
    """Depth maps (indices into ``refs``) each map is checked against in fusion: its
    matching neighbours and the views that matched against it, or with ``every_view``
    all other maps.
    """
    if every_view:
        return {k: [j for j in range(len(refs)) if j != k] for k in range(len(refs))}
    pos = {s: k for k, s in enumerate(refs)}
    out: dict[int, list[int]] = {}
    for k, s in enumerate(refs):
        nb = {pos[j] for j in neighbours.get(s, []) if j in pos}
        nb |= {pos[t] for t in refs if s in neighbours.get(t, [])}
        nb.discard(k)
        out[k] = sorted(nb)
    return out


def _voxel(cfg: MVSConfig, scene: MVSScene) -> float:
    return cfg.voxel_m if cfg.voxel_m > 0 else 0.5 * scene.gsd_m()


def write_outputs(ws: Workspace, result: MVSResult, scene: MVSScene, cfg: MVSConfig) -> None:
    """Write depth maps (folder replaced as a whole), ``points.ply`` and ``dsm.png``.

    A swept depth map is written with its key, plane settings and camera
    (:func:`o2g_warp.mvs.tasks.save_view`) so that a later run can take it up (a map given
    as its file is copied; ``result.depth_maps`` then names the copy); an external one
    (``--depths``) with its camera and per-pixel arrays only.
    """
    if result.depth_maps:
        planes = result.stats.get("planes", {})
        with atomic_dir(ws.mvs_depth_dir) as tmp:
            for dm in result.depth_maps:
                if isinstance(dm, DepthFile):
                    shutil.copyfile(dm.path, tmp / dm.path.name)
                    continue
                info = dict(planes.get(dm.name, {}))
                key = info.pop("key", None)
                info.pop("resumed", None)
                if key is not None:
                    save_view(tmp, dm, str(key), info)
                else:
                    arrays = {**camera_arrays(dm), **depth_arrays(dm)}
                    path = tmp / f"{Path(dm.name).stem}.npz"
                    np.savez_compressed(path, **arrays)  # type: ignore[arg-type]
        result.depth_maps = [replace(dm, path=ws.mvs_depth_dir / dm.path.name)
                             if isinstance(dm, DepthFile) else dm for dm in result.depth_maps]
    write_ply(ws.mvs_points, result.cloud)
    if result.fused is not None:
        write_ply(ws.mvs_points_fused, result.fused)
    else:
        ws.mvs_points_fused.unlink(missing_ok=True)
    cell = cfg.dsm_cell_m if cfg.dsm_cell_m > 0 else scene.gsd_m()
    dsm, ortho = rasterize_dsm(result.cloud.xyz, scene.geo.aoi, cell, result.cloud.rgb)
    result.stats["dsm_cell_m"] = cell
    result.stats["dsm_fill"] = float(np.isfinite(dsm).mean())
    what = "refined DSM of the fused MVS cloud" if result.fused is not None else "fused MVS cloud"
    save_dsm_png(ws.mvs_dsm_png, dsm, scene.geo.aoi, ortho,
                 title=f"{ws.root.name}: {what}, {len(result.cloud)} points")


def refine_fused(cloud: PointCloud, maps: Sequence[AnyDepth],
                 aoi: tuple[float, float, float, float], cfg: MVSConfig
                 ) -> tuple[PointCloud, dict[str, Any]]:
    """The learned DSM refinement of a fused cloud (``cfg.dsm_refine``), as a grid cloud.

    Args:
        cloud: The fused cloud.
        maps: The depth maps it was fused from (their points are binned one view at a time;
            a map given as its file is read then).
        aoi: Area of the refined grid (metres).
        cfg: Stage config.

    Returns:
        One point per cell of ``cfg.dsm_refine_cell_m`` over ``aoi``, and manifest figures.
    """
    from o2g_warp.dsmnet.runtime import HeightRefiner, refine_cloud

    refiner = HeightRefiner(cfg.dsm_refine_model or None, threads=cfg.threads)
    trained = refiner.metadata.get("o2g.cell_m")
    if trained is not None and abs(float(trained) - cfg.dsm_refine_cell_m) > 1e-6:
        _log.warning("o2g mvs: warning: the height refiner %s was trained at %s m cells, "
                     "used at %g m", refiner.model_path, trained, cfg.dsm_refine_cell_m)
    views = (as_depth_map(dm).points().reshape(-1, 3) for dm in maps)
    grid_pc, _, rstats = refine_cloud(cloud, views, aoi, cfg.dsm_refine_cell_m, refiner,
                                      cfg.dsm_refine_band_m, cfg.dsm_refine_band_share,
                                      cfg.dsm_refine_edit_m, cfg.dsm_refine_lower_m)
    return grid_pc, rstats


def fuse_in_tiles(maps: Sequence[AnyDepth], colours: Sequence[np.ndarray],
                  neighbours: dict[int, list[int]], options: dict[str, Any], cfg: MVSConfig,
                  resume_dir: Path | None, progress: bool = True
                  ) -> tuple[PointCloud, dict[str, object]]:
    """Tiled fusion (:func:`o2g_warp.mvs.tiled_fusion.fuse_tiled`) of ``cfg.fusion_tile_m``
    tiles on the stage's engine.

    Args:
        maps: The depth maps (in memory or as their files, read one at a time).
        colours: (H, W, 3) float RGB of each map's view at the map's size (read one at a
            time, e.g. :func:`map_colours`).
        neighbours: Index -> indices of the maps each is checked against.
        options: Keywords of :func:`o2g_warp.mvs.fusion.fuse`.
        cfg: Stage config.
        resume_dir: The stage's resume folder: the tasks work in its ``fusion/`` and a
            re-run skips the finished ones; None works in a temporary folder.
        progress: Show progress bars.

    Returns:
        The cloud and its statistics, as :func:`o2g_warp.mvs.fusion.fuse`.
    """
    kw: dict[str, Any] = dict(options, tile_m=cfg.fusion_tile_m, margin_m=cfg.fusion_margin_m,
                              engine=fusion_engine_config(cfg), progress=progress)
    if resume_dir is not None:
        return fuse_tiled(maps, colours, neighbours, work_dir=resume_dir / "fusion", **kw)
    with tempfile.TemporaryDirectory(prefix="o2g-fusion-") as tmp:
        return fuse_tiled(maps, colours, neighbours, work_dir=Path(tmp), **kw)


def map_colours(scene: MVSScene, refs: Sequence[int], maps: Sequence[AnyDepth]
                ) -> LazyImages:
    """The colours fusion takes for each depth map, each read from its view's file when
    indexed: (H, W, 3) float32 RGB of view ``refs[k]`` at the size of ``maps[k]`` (the
    matched image, resized for a map at another resolution).
    """
    def colour(k: int) -> np.ndarray:
        cam = maps[k].camera
        return scene.colour(refs[k], cam.width, cam.height)

    return LazyImages(len(maps), colour)


def run_mvs(ws: Workspace, cfg: MVSConfig, points: str | os.PathLike[str] | None = None,
            depths: str | os.PathLike[str] | None = None, progress: bool = True,
            write: bool = True,
            timer: StepTimer = no_timer) -> MVSResult:
    """Run the stage.

    Args:
        ws: Scene workspace.
        cfg: Stage config.
        points: External cloud (PLY/LAS/LAZ, scene ENU metres) to use instead of our MVS.
        depths: Folder of external depth maps (``<image stem>.npz``) to fuse instead.
        progress: Show progress bars.
        write: Write the outputs (else only return them).
        timer: Times each phase (:data:`o2g_warp.manifest.StepTimer`).

    Returns:
        The result; its ``stats`` go into the manifest.

    Raises:
        InputError: Bad inputs (see :mod:`o2g_warp.mvs.scene`, :mod:`.external`), no
            overlapping views, or a fused cloud with fewer than ``cfg.min_points`` points.
    """
    if points is not None and depths is not None:
        raise InputError(None, "give either --points or --depths, not both")
    with timer("load"):
        fine = cfg.refine_scale if cfg.refine and points is None and depths is None else None
        scene = load_scene(ws, cfg.image_scale, cfg.max_views, fine)
    stats: dict[str, Any] = {"views": scene.names, "gsd_m": scene.gsd_m()}
    maps: list[AnyDepth] = []
    if points is not None:
        pc = external.load_points(points, scene.cameras, scene.images(),
                                  cfg.min_external_overlap)
        keep = statistical_outliers(pc.xyz, cfg.outlier_k, cfg.outlier_std)
        pc = pc.subset(keep)
        if pc.normals is None:
            pc.normals = pca_normals(pc.xyz, cfg.normal_k)
        stats.update(source=str(points), after_outlier_removal=len(pc))
        cloud = pc
    else:
        if depths is not None:
            maps = list(external.load_depths(depths, scene.full_cameras))
            by_name = {n: i for i, n in enumerate(scene.names)}
            refs = [by_name[m.name] for m in maps]
            cams = [m.camera for m in maps]
            z_mid = 0.5 * (scene.geo.z_range[0] + scene.geo.z_range[1])
            nb, _ = select_neighbours(cams, z_mid, cfg)
            neighbours = {refs[k]: [refs[j] for j in v] for k, v in nb.items()}
            stats["source"] = str(depths)
        else:
            neighbours, _ = neighbours_or_fail(ws, scene, cfg)
            usage: dict[str, Any] = {}
            with timer("sweep"):
                # Tiled fusion reads one depth map at a time: the sweep gives their files.
                maps, refs, planes = sweep_views(
                    scene, neighbours, cfg, progress, ws.mvs_partial_dir if write else None,
                    reuse=[ws.mvs_depth_dir] if write else [], as_files=cfg.fusion_tile_m > 0,
                    usage=usage)
            stats["planes"] = planes
            if usage:
                stats["sweep_workers"] = usage
        colours = map_colours(scene, refs, maps)
        min_consistent = cfg.min_consistent
        if len(maps) < 2 and min_consistent > 0:
            _log.warning("o2g mvs: warning: one depth map only; geometric consistency skipped")
            min_consistent = 0
        options: dict[str, Any] = dict(
            min_consistent=min_consistent, max_reproj_px=cfg.max_reproj_px,
            max_depth_m=cfg.max_depth_m, voxel_m=_voxel(cfg, scene), outlier_k=cfg.outlier_k,
            outlier_std=cfg.outlier_std, normal_k=cfg.normal_k, aoi=scene.geo.aoi,
            fill_min_consistent=cfg.fill_min_consistent, free_space_m=cfg.free_space_m,
            max_conflict_ratio=cfg.max_conflict_ratio, keep_unchecked=cfg.keep_unchecked)
        nb = _consistency_neighbours(refs, neighbours, cfg.consistency_all)
        with timer("fusion"):
            if cfg.fusion_tile_m > 0:
                cloud, fstats = fuse_in_tiles(maps, colours, nb, options, cfg,
                                              ws.mvs_partial_dir if write else None, progress)
            else:
                cloud, fstats = fuse([as_depth_map(m) for m in maps], colours, nb, **options)
        stats.update(fstats)
    fused = None
    if cfg.dsm_refine and points is None and len(cloud) >= cfg.min_points:
        with timer("dsm refine"):
            fused = cloud
            cloud, stats["dsm_refine"] = refine_fused(cloud, maps, scene.geo.aoi, cfg)
    if len(cloud) < cfg.min_points and points is not None:
        raise InputError(points, f"{len(cloud)} points are left after dropping those outside "
                                 f"every image and the outliers (< min_points "
                                 f"{cfg.min_points}); is the cloud in the scene's frame?")
    if len(cloud) < cfg.min_points:
        raise InputError(depths if depths is not None else ws.sparse_dir,
                         f"the fused cloud has {len(cloud)} points (< min_points "
                         f"{cfg.min_points}); the views may not overlap, the z_range of "
                         "geo.json may miss the scene, or the images may be untextured")
    stats["points"] = len(cloud)
    stats["warnings"] = scene.warnings
    result = MVSResult(cloud, maps, stats, fused)
    if write:
        with timer("write"):
            write_outputs(ws, result, scene, cfg)
        shutil.rmtree(ws.mvs_partial_dir, ignore_errors=True)
    return result
