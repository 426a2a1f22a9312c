"""MVS reference views as engine tasks: one view's sweep as a pure function, its key and its
saved depth map, and the sweep of all views as tasks of :mod:`o2g_warp.engine`.

:func:`sweep_view` is the per-view work of every path that ``[mvs] engine`` chooses:
"threads" runs it in this process, ``threads`` views at a time
(:func:`o2g_warp.mvs.pipeline.sweep_views`); "dask", "process" and "inline" run
:func:`view_task` once per reference view on the engine (:func:`sweep_views_engine`). Each
sweep reads the images of its reference and neighbours from their files
(:func:`read_view`), so the stage process never holds every view's pixels. A view task's
inputs are the image files and descriptions (``.json``: cameras, resolutions, digest) of the
reference and its neighbours, stored under their content digest in ``<work>/inputs/``; its
output folder ``<work>/views/<stem>/`` holds the view's depth map ``<stem>.npz``
(:func:`save_view`) and the engine's ``task.json`` marker, so a finished view is skipped
on a re-run and a view lost with its worker is swept again elsewhere with the same result.

A view's depth map is addressed by its key (:func:`view_key`): the sweep's settings (the
config less :data:`ENGINE_KEYS`, :data:`NEIGHBOUR_KEYS` and :data:`FUSION_KEYS`), the
names, grey images (:func:`view_digest`, computed one view at a time by
:func:`view_digests`) and cameras of the view and its neighbours, and the scene's height
range. The stage's final depth maps (``mvs/depth/<stem>.npz``) carry it too, so a re-run
after a change of fusion settings loads every view whose key still matches instead of
sweeping it (``reuse`` of :func:`sweep_views_engine` and
:func:`o2g_warp.mvs.pipeline.sweep_views`).
"""

from __future__ import annotations

import functools
import hashlib
import json
import tempfile
import zipfile
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp import config as cfgmod
from o2g_warp import urls
from o2g_warp.atomic import NPY_READ_LOCK, load_keyed_npz, save_npz
from o2g_warp.cameras import PinholeCamera
from o2g_warp.engine.dask_engine import EngineConfig, run_tiles
from o2g_warp.engine.tasks import TileResult, TileTask, failures_message, put_input
from o2g_warp.errors import InputError, O2GError
from o2g_warp.mvs.config import MVSConfig
from o2g_warp.mvs.planesweep import (
    DepthMap,
    PlaneSweep,
    auto_planes,
    refine_depth,
    to_gray,
    with_heights,
)
from o2g_warp.mvs.scene import MVSScene, ViewFile
from o2g_warp.mvs.segments import fit_segment_planes

ENGINE_KEYS = ("threads", "engine", "workers", "scheduler")
"""Config keys that choose how views run, not what they compute (not part of a view's key)."""

NEIGHBOUR_KEYS = ("num_neighbours", "min_angle_deg", "max_angle_deg", "preferred_angle_deg",
                  "min_overlap", "max_incidence_deg")
"""Config keys of the neighbour choice (:func:`o2g_warp.mvs.selection.select_neighbours`).
The sweep does not read them; what they choose, the neighbours' names, images and cameras
in order, is part of a view's key, so a change that leaves a view's neighbours as they were
keeps its depth map."""

FUSION_KEYS = (
    # geometric consistency and the free-space check (fusion.fuse, tiled_fusion)
    "min_consistent", "fill_min_consistent", "consistency_all", "free_space_m",
    "max_conflict_ratio", "keep_unchecked", "max_reproj_px", "max_depth_m",
    # voxel merge, statistical outliers, normals
    "voxel_m", "outlier_k", "outlier_std", "normal_k",
    # tiled fusion
    "fusion_tile_m", "fusion_margin_m",
    # the DSM picture and the learned DSM refinement of the fused cloud
    "dsm_cell_m", "dsm_refine", "dsm_refine_model", "dsm_refine_cell_m", "dsm_refine_band_m",
    "dsm_refine_band_share", "dsm_refine_lower_m", "dsm_refine_edit_m",
    # checks of the stage's result and of an external cloud
    "min_points", "min_external_overlap",
)
"""Config keys that only fusion, the DSM refiner and the stage's output read: a depth map
does not depend on them (not part of a view's key; ``tests/test_mvs_reuse.py`` records the
settings the sweep reads)."""

TASK = "o2g_warp.mvs.tasks:view_task"
WARMUP = "o2g_warp.mvs.tasks:warm_worker"


@dataclass(frozen=True)
class ViewImages:
    """One view as the sweep reads it.

    Attributes:
        name: Image name.
        camera: Camera at the matched resolution.
        gray: (H, W) float32 grey image at the matched resolution (prefiltered).
        fine_camera: Camera at the refinement resolution (None without refinement).
        fine_gray: (Hf, Wf) float32 grey image at the refinement resolution, or None.
    """

    name: str
    camera: PinholeCamera
    gray: np.ndarray
    fine_camera: PinholeCamera | None = None
    fine_gray: np.ndarray | None = None


class ViewFailures(O2GError):
    """Some reference views failed; the others finished and were kept.

    Attributes:
        results: Every view task's result, failed ones included (``tile_id`` is the view's
            image stem).
    """

    def __init__(self, results: Sequence[TileResult], names: dict[str, str]) -> None:
        self.results = list(results)
        super().__init__(failures_message(results, "view", "the sweep", names))


def read_view(f: ViewFile, sigma_px: float) -> ViewImages:
    """One view with its grey images, read from its file now.

    Args:
        f: The view's image file.
        sigma_px: Gaussian prefilter of the grey images (pixels; ``prefilter_sigma_px``).

    Returns:
        The view at the matched resolution, and at the refinement resolution when ``f``
        has one.

    Raises:
        InputError: The image is missing, unreadable or not its camera's size.
    """
    rgb, fine = f.read()
    return ViewImages(f.name, f.camera, to_gray(rgb, sigma_px), f.fine_camera,
                      to_gray(fine, sigma_px) if fine is not None else None)


def sweep_view(ref: ViewImages, srcs: Sequence[ViewImages], z_range: tuple[float, float],
               cfg: MVSConfig) -> tuple[DepthMap, dict[str, Any]]:
    """Plane-sweep one reference view against its neighbours (then refine and fill planes as
    ``cfg`` says). Pure: the result depends only on the arguments.

    Args:
        ref: The reference view.
        srcs: Its neighbours.
        z_range: (zmin, zmax) of the scene (metres).
        cfg: Stage config.

    Returns:
        The depth map (at the refinement resolution with ``cfg.refine``) and its plane
        settings and counts for the manifest.
    """
    pairs = [(s.camera, s.gray) for s in srcs]
    planes = auto_planes(ref.camera, [c for c, _ in pairs], z_range, cfg)
    info: dict[str, Any] = {"z0": planes.z0, "dz": planes.dz, "n": planes.n,
                            "neighbours": [s.name for s in srcs]}
    sweep = PlaneSweep(ref.camera, ref.gray, cfg)
    dm = sweep.run(pairs, planes, ref.name)
    info["strips"] = len(sweep.strips)
    fine = cfg.refine and ref.fine_gray is not None
    if fine:
        fsrcs = [(s.fine_camera, s.fine_gray) for s in srcs]
        dm = refine_depth(dm, planes.dz, ref.fine_camera, ref.fine_gray, fsrcs,  # type: ignore[arg-type]
                          cfg)
    if cfg.segment_planes:
        gray = ref.fine_gray if fine else ref.gray
        fit = fit_segment_planes(dm.height, gray, edge=cfg.segment_edge,  # type: ignore[arg-type]
                                 min_size=cfg.segment_min_px,
                                 min_valid=cfg.segment_min_valid, tol_m=cfg.segment_tol_m,
                                 min_inliers=cfg.segment_min_inliers,
                                 border_px=cfg.segment_border_px)
        filled = fit.planar & ~np.isfinite(dm.height)
        info.update(segments=fit.segments, planes_fitted=fit.fitted,
                    planar_px=int(fit.planar.sum()), filled_px=int(filled.sum()))
        dm = with_heights(dm, fit.height, planar=filled)
    return dm, info


def _digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def view_digest(v: ViewImages) -> str:
    """Digest of a view's grey images (both resolutions)."""
    return _digest(v.gray) + (_digest(v.fine_gray) if v.fine_gray is not None else "")


CENSUS_KEYS = ("census_weight", "census_radius", "refine_census_weight")
"""Sweep keys read only with a census cost (``census_weight`` or ``refine_census_weight``
> 0): left out of a view's key otherwise, so that depth maps swept before the census
existed keep their keys."""

_NOT_SWEPT = frozenset((*ENGINE_KEYS, *NEIGHBOUR_KEYS, *FUSION_KEYS))


def sweep_config(cfg: MVSConfig) -> dict[str, Any]:
    """The config a view is swept with: without the keys of :data:`ENGINE_KEYS`,
    :data:`NEIGHBOUR_KEYS` and :data:`FUSION_KEYS` (a task's worker takes their defaults,
    which the sweep does not read), nor :data:`CENSUS_KEYS` while the census is off.
    """
    out = {k: v for k, v in cfgmod.to_dict(cfg).items() if k not in _NOT_SWEPT}
    if cfg.census_weight == 0 and cfg.refine_census_weight == 0:
        for k in CENSUS_KEYS:
            out.pop(k)
    return out


@functools.cache
def _sweep_software() -> dict[str, str]:
    """Versions of the packages a depth map's numbers come from (part of its key: a stage's
    depth maps outlive the run, an upgrade sweeps again).
    """
    out = {}
    for name in ("o2g-warp", "warp-lang", "numpy", "scipy"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def view_key(cfg: MVSConfig, cameras: Sequence[PinholeCamera], digests: Sequence[str],
             z_range: tuple[float, float]) -> str:
    """Key of one view's sweep: everything its depth map depends on (not how it is run, nor
    the settings of neighbour choice and fusion), and the versions of the packages that
    compute it.

    Args:
        cfg: Stage config.
        cameras: Cameras (at the matched resolution) of the reference view, then of its
            neighbours; their names are the views'.
        digests: :func:`view_digest` of each of the views.
        z_range: The scene's (zmin, zmax) (metres).

    Returns:
        Hex SHA-256.
    """
    blob = {"config": sweep_config(cfg), "views": [c.name for c in cameras],
            "images": list(digests), "cameras": [c.to_dict() for c in cameras],
            "z_range": list(z_range), "software": _sweep_software()}
    return hashlib.sha256(json.dumps(blob, sort_keys=True, default=str).encode()).hexdigest()


def view_digests(scene: MVSScene, indices: Sequence[int], cfg: MVSConfig
                 ) -> dict[int, str]:
    """:func:`view_digest` of the views ``indices``, each read from its file
    (:func:`read_view`) and dropped before the next: ``cfg.threads`` views at a time.

    Raises:
        InputError: An image is missing, unreadable or not its camera's size (before any
            view is swept).
    """
    def one(j: int) -> str:
        return view_digest(read_view(scene.files[j], cfg.prefilter_sigma_px))

    with ThreadPoolExecutor(max_workers=max(1, cfg.threads)) as pool:
        return dict(zip(indices, pool.map(one, indices), strict=True))


def view_keys(scene: MVSScene, neighbours: dict[int, list[int]], cfg: MVSConfig
              ) -> tuple[dict[int, str], dict[int, str]]:
    """:func:`view_key` of every reference view (a view with neighbours).

    Args:
        scene: The scene (each used view's image is read once, :func:`view_digests`).
        neighbours: Neighbour indices per view.
        cfg: Stage config.

    Returns:
        Scene index -> key of each reference view, in index order, and scene index ->
        :func:`view_digest` of each view a reference view uses (itself, its neighbours).
    """
    refs = [i for i in range(len(scene.cameras)) if neighbours[i]]
    used = sorted({j for i in refs for j in [i, *neighbours[i]]})
    digests = view_digests(scene, used, cfg)
    z = (float(scene.geo.z_range[0]), float(scene.geo.z_range[1]))
    keys = {i: view_key(cfg, [scene.cameras[j] for j in [i, *neighbours[i]]],
                        [digests[j] for j in [i, *neighbours[i]]], z) for i in refs}
    return keys, digests


def depth_arrays(dm: DepthMap) -> dict[str, np.ndarray]:
    """The per-pixel arrays of a depth map as saved in its ``.npz``."""
    arrays = {"depth": dm.depth, "height": dm.height, "confidence": dm.confidence,
              "views": dm.views}
    if dm.planar is not None:
        arrays["planar"] = dm.planar
    return arrays


def camera_arrays(dm: DepthMap) -> dict[str, np.ndarray]:
    """The camera of a depth map as the readers of ``mvs/depth/*.npz`` take it: ``K`` (3, 3),
    ``R`` (3, 3), ``t`` (3,) (metres) and ``size`` (width, height) in pixels of the map.
    """
    c = dm.camera
    return {"K": c.K, "R": c.R, "t": c.t, "size": np.array([c.width, c.height])}


def save_view(folder: Path, dm: DepthMap, key: str, info: dict[str, Any]) -> None:
    """Write a swept view as ``<folder>/<stem>.npz`` (atomically): its key, info and camera
    (JSON, what :func:`load_view` reads), the camera as arrays (:func:`camera_arrays`) and
    the per-pixel arrays (:func:`depth_arrays`). The stage's final depth maps have this
    layout too.
    """
    save_npz(folder / f"{Path(dm.name).stem}.npz", key=np.array(key),
             info=np.array(json.dumps(info, default=float)),
             camera=np.array(json.dumps(dm.camera.to_dict())), **camera_arrays(dm),
             **depth_arrays(dm))


def load_view(folder: Path, name: str, key: str) -> tuple[DepthMap, dict[str, Any]] | None:
    """A view saved by :func:`save_view` with this key, or None (missing, other key, or an
    older layout: then the view is swept again).
    """
    z = load_keyed_npz(folder / f"{Path(name).stem}.npz", key)
    if z is None:
        return None
    try:
        cam = PinholeCamera.from_dict(json.loads(str(z["camera"])))
        dm = DepthMap(name, cam, z["depth"], z["height"], z["confidence"], z["views"],
                      z.get("planar"))
        return dm, json.loads(str(z["info"]))
    except (KeyError, ValueError, InputError):
        return None


@dataclass(frozen=True)
class DepthFile:
    """A depth map saved by :func:`save_view`, read only where needed: the tiled fusion
    stages one map at a time, so the stage process need not hold every view's arrays.

    Attributes:
        path: The ``.npz``.
        name: Image name of the view.
        camera: The map's camera (its width and height are the map's).
    """

    path: Path
    name: str
    camera: PinholeCamera

    def arrays(self, *names: str) -> dict[str, np.ndarray]:
        """The named arrays of the file, those it lacks left out.

        Raises:
            InputError: The file is gone or unreadable.
        """
        try:
            with NPY_READ_LOCK, np.load(self.path, allow_pickle=False) as z:
                return {n: z[n] for n in names if n in z.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
            raise InputError(self.path, f"depth map of view {self.name} unreadable: {e}") from e

    def load(self) -> DepthMap:
        """The whole depth map."""
        a = self.arrays("depth", "height", "confidence", "views", "planar")
        missing = {"depth", "height", "confidence", "views"} - set(a)
        if missing:
            raise InputError(self.path, f"depth map of view {self.name} lacks "
                                        f"{', '.join(sorted(missing))}")
        return DepthMap(self.name, self.camera, a["depth"], a["height"], a["confidence"],
                        a["views"], a.get("planar"))


AnyDepth = DepthMap | DepthFile
"""A depth map in memory or in its file."""


def as_depth_map(m: AnyDepth) -> DepthMap:
    """``m`` in memory (a :class:`DepthFile` is read)."""
    return m.load() if isinstance(m, DepthFile) else m


def peek_view(folder: Path, name: str, key: str) -> tuple[DepthFile, dict[str, Any]] | None:
    """As :func:`load_view`, but only the key, info and camera are read: the view's file
    and info, or None.
    """
    path = folder / f"{Path(name).stem}.npz"
    if not path.is_file():
        return None
    try:
        with NPY_READ_LOCK, np.load(path, allow_pickle=False) as z:
            if str(z["key"]) != key or not {"depth", "height", "confidence",
                                            "views"} <= set(z.files):
                return None
            cam = PinholeCamera.from_dict(json.loads(str(z["camera"])))
            info = json.loads(str(z["info"]))
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile, InputError):
        return None
    return DepthFile(path, name, cam), info


def find_view(folders: Sequence[Path], name: str, key: str, as_file: bool = False
              ) -> tuple[AnyDepth, dict[str, Any]] | None:
    """:func:`load_view` (with ``as_file``: :func:`peek_view`) from the first of
    ``folders`` that holds the view with this key.
    """
    for folder in folders:
        done = peek_view(folder, name, key) if as_file else load_view(folder, name, key)
        if done is not None:
            return done
    return None


# Engine tasks -----------------------------------------------------------------------------


def warm_worker() -> None:
    """Load the stereo kernels once per worker process (not once per view)."""
    import warp as wp

    from o2g_warp import warp_util
    from o2g_warp.kernels import stereo

    wp.load_module(stereo, device=warp_util.init())


def _read_view(inputs: dict[str, Path], role: str, sigma_px: float) -> ViewImages:
    """The view ``role`` ("ref", "src0", ...) of a task, read from its image file and
    checked against the digest its key was made of.

    Raises:
        InputError: A bad description or image, or grey images other than those the stage
            keyed (the worker's software resizes or filters differently).
    """
    meta_path = inputs[f"{role}_view"]
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        name, digest = str(meta["name"]), str(meta["digest"])
        f = ViewFile.from_dict(meta["file"], inputs[f"{role}_image"], str(meta_path))
    except (OSError, KeyError, TypeError, json.JSONDecodeError) as e:
        raise InputError(meta_path, f"not a view description: {e}") from e
    v = read_view(f, sigma_px)
    if v.name != name or view_digest(v) != digest:
        raise InputError(f.path, f"grey images of view {name} differ from those the stage "
                                 "keyed it by; do the stage and the worker run the same "
                                 "software?")
    return v


def view_task(inputs: dict[str, Path], params: dict[str, Any], out_dir: Path) -> dict:
    """Engine task: sweep one reference view and write its depth map.

    Args:
        inputs: ``ref_view`` / ``src<k>_view`` (JSON: name, :func:`view_digest` and the
            :meth:`o2g_warp.mvs.scene.ViewFile.to_dict` description) and ``ref_image`` /
            ``src<k>_image`` (the image file), for ``k < params["sources"]``.
        params: ``config`` (:func:`sweep_config`), ``z_range`` (metres), ``sources`` (number
            of neighbours) and ``key`` (:func:`view_key`, saved with the depth map).
        out_dir: Fresh output folder; receives ``<stem>.npz`` (:func:`save_view`).

    Returns:
        The view's plane settings and counts (as :func:`sweep_view`).
    """
    cfg = cfgmod.from_mapping(MVSConfig, params["config"], "mvs")
    ref = _read_view(inputs, "ref", cfg.prefilter_sigma_px)
    srcs = [_read_view(inputs, f"src{k}", cfg.prefilter_sigma_px)
            for k in range(int(params["sources"]))]
    warm_worker()  # cheap once loaded; an inline engine has no worker start
    z0, z1 = params["z_range"]
    dm, info = sweep_view(ref, srcs, (float(z0), float(z1)), cfg)
    save_view(out_dir, dm, str(params["key"]), info)
    return json.loads(json.dumps(info, default=float))  # type: ignore[no-any-return]


def worker_usage(results: Sequence[TileResult], engine: str) -> dict[str, Any]:
    """Peak resident memory of the worker processes that ran ``results``.

    Args:
        results: Engine results (tasks skipped as finished earlier are left out).
        engine: The engine that ran them: "threads" and "inline" tasks run in this process,
            whose own peak the stage's manifest records; they give no figures.

    Returns:
        ``workers_peak_rss_mb`` (MiB, the largest worker's) and ``workers`` (distinct
        processes), or an empty dict without worker processes.
    """
    ran = [r for r in results if r.status != "skipped" and r.worker]
    if engine in ("threads", "inline") or not ran:
        return {}
    return {"workers_peak_rss_mb": round(max(r.peak_rss_mb for r in ran), 1),
            "workers": len({r.worker for r in ran})}


def engine_config(cfg: MVSConfig) -> EngineConfig:
    """Engine settings of the view tasks (``engine``, ``workers``, ``scheduler``)."""
    return EngineConfig(engine=cfg.engine, scheduler=cfg.scheduler, workers=cfg.workers,
                        warmup=WARMUP)


def fusion_engine_config(cfg: MVSConfig) -> EngineConfig:
    """Engine settings of the tiled fusion's tasks (:mod:`o2g_warp.mvs.tiled_fusion`): as
    :func:`engine_config`, and with engine "threads" ``threads`` tasks at a time in this
    process.
    """
    if cfg.engine == "threads":
        return EngineConfig(engine="threads", workers=cfg.threads, warmup=WARMUP)
    return engine_config(cfg)


def _store_view(f: ViewFile, digest: str, tmp: Path, store: str) -> dict[str, str]:
    """Input URLs (``view``, ``image``) of one view, stored by content digest (the image
    file is copied as it is).
    """
    stem = Path(f.name).stem
    meta = {"name": f.name, "digest": digest, "file": f.to_dict()}
    (tmp / f"{stem}.json").write_text(json.dumps(meta, sort_keys=True), encoding="utf-8")
    return {"view": put_input(tmp / f"{stem}.json", store),
            "image": put_input(f.path, store)}


def view_tasks(scene: MVSScene, neighbours: dict[int, list[int]], cfg: MVSConfig,
               work_dir: Path) -> tuple[list[TileTask], list[int], list[str]]:
    """One engine task per reference view (a view with neighbours), inputs stored.

    Args:
        scene: The loaded scene.
        neighbours: Neighbour indices per view.
        cfg: Stage config.
        work_dir: Folder of the inputs (``inputs/``) and the outputs (``views/<stem>/``).

    Returns:
        The tasks, the scene index of each and each one's :func:`view_key`.
    """
    keys, digests = view_keys(scene, neighbours, cfg)
    tasks = _tasks(scene, neighbours, keys, digests, cfg, work_dir)
    return tasks, list(keys), list(keys.values())


def _tasks(scene: MVSScene, neighbours: dict[int, list[int]], keys: dict[int, str],
           digests: dict[int, str], cfg: MVSConfig, work_dir: Path) -> list[TileTask]:
    """The engine tasks of the reference views ``keys`` names (scene index -> key), with
    the inputs of those views and their neighbours stored (none when ``keys`` is empty;
    ``digests``: scene index -> :func:`view_digest` of each view they use).
    """
    if not keys:
        return []
    used = sorted({j for i in keys for j in [i, *neighbours[i]]})
    work_dir.mkdir(parents=True, exist_ok=True)
    store = urls.path_to_url((work_dir / "inputs").resolve())
    with tempfile.TemporaryDirectory(dir=work_dir, prefix="staging-") as tmp:
        stored = {j: _store_view(scene.files[j], digests[j], Path(tmp), store)
                  for j in used}
    z = [float(scene.geo.z_range[0]), float(scene.geo.z_range[1])]
    config = sweep_config(cfg)
    tasks = []
    for i, key in keys.items():
        group = [i, *neighbours[i]]
        inputs = {}
        for role, j in zip(["ref", *(f"src{k}" for k in range(len(group) - 1))], group,
                           strict=True):
            inputs.update({f"{role}_{kind}": url for kind, url in stored[j].items()})
        params = {"config": config, "z_range": z, "sources": len(group) - 1, "key": key}
        stem = Path(scene.names[i]).stem
        out = urls.path_to_url((work_dir / "views" / stem).resolve())
        tasks.append(TileTask(stem, TASK, inputs, params, out))
    return tasks


def sweep_views_engine(scene: MVSScene, neighbours: dict[int, list[int]], cfg: MVSConfig,
                       work_dir: Path, progress: bool = True, reuse: Sequence[Path] = (),
                       as_files: bool = False, usage: dict[str, Any] | None = None
                       ) -> tuple[list[AnyDepth], list[int], dict[str, Any]]:
    """Plane-sweep every view that has neighbours as engine tasks (``cfg.engine``).

    Args:
        scene: The loaded scene.
        neighbours: Neighbour indices per view.
        cfg: Stage config (``engine`` "dask", "process" or "inline").
        work_dir: Task inputs and outputs (on a filesystem every worker mounts at the same
            path when the cluster is remote); finished views found there are not swept
            again.
        progress: Show a progress bar.
        reuse: Folders of depth maps in :func:`save_view`'s layout (the stage's last
            output); a view whose key matches a map there is loaded and no task is
            submitted for it (no engine is started when every view matches).
        as_files: Give each depth map as its file (:class:`DepthFile`, in ``work_dir`` or
            ``reuse``), not read into memory.
        usage: When given, receives the tasks' resources (:func:`worker_usage`).

    Returns:
        Depth maps, the scene index of each, and plane settings per view (with its
        ``key``; ``resumed`` for views finished by an earlier run), as
        :func:`o2g_warp.mvs.pipeline.sweep_views`.

    Raises:
        ViewFailures: Some views failed (named, with the reason); the others are kept.
    """
    keys, digests = view_keys(scene, neighbours, cfg)
    done: dict[int, tuple[AnyDepth, dict[str, Any]]] = {}
    for i, key in keys.items():
        hit = find_view(reuse, scene.names[i], key, as_file=as_files)
        if hit is not None:
            done[i] = (hit[0], {**hit[1], "resumed": True})
    todo = {i: key for i, key in keys.items() if i not in done}
    tasks = _tasks(scene, neighbours, todo, digests, cfg, work_dir)
    results: list[TileResult] = []
    if tasks:
        results = run_tiles(tasks, engine_config(cfg), desc="o2g mvs: sweep",
                            raise_on_failure=False, progress=progress, unit="view")
    if usage is not None:
        usage.update(worker_usage(results, cfg.engine))
    if any(r.status == "failed" for r in results):
        raise ViewFailures(results, {t.tile_id: scene.names[i]
                                     for t, i in zip(tasks, todo, strict=True)})
    for t, i, r in zip(tasks, todo, results, strict=True):
        folder = work_dir / "views" / t.tile_id
        got = find_view([folder], scene.names[i], todo[i], as_file=as_files)
        if got is None:
            raise InputError(folder / f"{t.tile_id}.npz", f"depth map of view {scene.names[i]} "
                             "missing or from other inputs after its task finished")
        done[i] = (got[0], {**got[1], "resumed": True} if r.status == "skipped" else got[1])
    planes_info = {scene.names[i]: {**done[i][1], "key": key} for i, key in keys.items()}
    return [done[i][0] for i in keys], list(keys), planes_info
