"""The appearance stage on a workspace: paint, refine, write texture, mesh and renders.

Reads ``geometry/atlas.npz``, the COLMAP model, the training images and ``views.json``;
writes ``texture/texture_base.png`` (satellite views only), ``texture/texture.png``
(after restorer refinement), ``texture/mesh.obj`` + ``.mtl``, the pseudo-view renders and
restored targets (``texture/views/``), the held-out test-view renders
(``texture/test_views/{base,refined}/``), ``texture/metrics.json`` and pictures.
"""

from __future__ import annotations

import contextlib
import gc
import shutil
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from o2g_warp import config as cfgmod
from o2g_warp import logs
from o2g_warp.atomic import save_image, write_json
from o2g_warp.cameras import PinholeCamera, load_cameras
from o2g_warp.errors import InputError
from o2g_warp.manifest import StepTimer, no_timer
from o2g_warp.texture import paint, pictures, raster
from o2g_warp.texture.checkpoint import load_phase, phase_checkpoint, save_phase, stage_key
from o2g_warp.texture.config import TextureConfig
from o2g_warp.texture.pseudo_views import drone_grid, scene_scaled
from o2g_warp.texture.refine import refine
from o2g_warp.workspace import Workspace

_log = logs.get("texture")


def _training_cameras(ws: Workspace) -> list[PinholeCamera]:
    """The COLMAP model's cameras less the held-out test views, at full size.

    Raises:
        InputError: Missing model, or no training view.
    """
    from o2g_warp.colmap_io import read_model
    from o2g_warp.views import load_views

    cams, _, _ = read_model(ws.sparse_dir)
    if ws.views_json.is_file():
        meta = load_views(ws.views_json)
        cams = [c for c in cams if meta.get(c.name) is None or meta[c.name].split != "test"]
    if not cams:
        raise InputError(ws.sparse_dir, "no training cameras in the COLMAP model")
    return cams


def _painted_camera(cam: PinholeCamera, cfg: TextureConfig) -> PinholeCamera:
    """``cam`` scaled so that its longer side is at most ``cfg.sat_max_side`` pixels."""
    f = cfg.sat_max_side / max(cam.width, cam.height) if cfg.sat_max_side > 0 else 1.0
    return cam.scaled(f) if f < 1.0 else cam


def satellite_cameras(ws: Workspace, cfg: TextureConfig) -> list[PinholeCamera]:
    """Training cameras as painted: scaled so that the longer image side is at most
    ``cfg.sat_max_side`` (as :func:`iter_satellite_views` scales their images).

    Raises:
        InputError: Missing model, or no training view.
    """
    return [_painted_camera(c, cfg) for c in _training_cameras(ws)]


def iter_satellite_views(ws: Workspace, cfg: TextureConfig
                         ) -> Iterator[tuple[PinholeCamera, np.ndarray]]:
    """The training views one at a time: (scaled camera, (H, W, 3) float32 image), in the
    order of :func:`satellite_cameras`.

    Raises:
        InputError: Missing model or images, an image whose size is not its camera's, or no
            training view.
    """
    from o2g_warp.images import read_image, resize_box

    for orig in _training_cameras(ws):
        img = read_image(ws.images_dir / orig.name)
        if img.shape[:2] != (orig.height, orig.width):
            raise InputError(ws.images_dir / orig.name, f"image is {img.shape[1]}x"
                                                        f"{img.shape[0]} but its camera is "
                                                        f"{orig.width}x{orig.height}")
        c = _painted_camera(orig, cfg)
        if c is not orig:
            img = resize_box(img, c.width, c.height)
        yield c, img


def load_satellite_views(ws: Workspace, cfg: TextureConfig) -> tuple[list[PinholeCamera],
                                                                     list[np.ndarray]]:
    """Training cameras and images, downscaled to ``cfg.sat_max_side``
    (:func:`iter_satellite_views`, all held at once).

    Raises:
        InputError: Missing model or images, or no training view.
    """
    pairs = list(iter_satellite_views(ws, cfg))
    return [c for c, _ in pairs], [i for _, i in pairs]


def pseudo_cameras(atlas: paint.Atlas, cfg: TextureConfig,
                   aoi: tuple[float, float, float, float] | None = None) -> list[PinholeCamera]:
    """The pseudo drone grid over the mesh's bounding box, clipped to the area of interest
    ``aoi`` = (xmin, ymin, xmax, ymax) when given; altitude and spacing are scaled to the
    scene's extent if the config asks for it.
    """
    v = atlas.vertices
    lo, hi = v[:, :2].min(0), v[:, :2].max(0)
    if aoi is not None:
        clo, chi = np.maximum(lo, aoi[:2]), np.minimum(hi, aoi[2:])
        if np.all(chi > clo):
            lo, hi = clo, chi
    ground = float(np.percentile(v[:, 2], 2.0))
    alt, spacing = cfg.pseudo_altitude_m, cfg.pseudo_spacing_m
    if cfg.pseudo_scale_to_scene:
        alt, spacing = scene_scaled(alt, spacing, float((hi - lo).max()),
                                    cfg.pseudo_reference_extent_m)
    cams = drone_grid((float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1])), ground, alt,
                      cfg.pseudo_pitch_deg, spacing, cfg.pseudo_headings, cfg.pseudo_width,
                      cfg.pseudo_height, cfg.pseudo_fov_deg)
    if 0 < cfg.pseudo_max_views < len(cams):
        keep = np.linspace(0, len(cams) - 1, cfg.pseudo_max_views).round().astype(int)
        cams = [cams[i] for i in sorted(set(keep.tolist()))]
    return cams


def render_test_views(ws: Workspace, atlas: paint.Atlas, textures: dict[str, np.ndarray],
                      cfg: TextureConfig, progress: bool = True) -> dict[str, Any]:
    """Render the held-out test cameras with each texture; score them where GT exists.

    Returns:
        ``{"views": n, "render_s_per_mpix": s, "by_altitude": {alt: {kind: {psnr, ssim,
        psnr_mesh, ssim_mesh}}}, "per_view": [...]}``; empty when no test cameras exist.
        ``alt`` is the nominal altitude in metres (``"20"``), or ``"other"`` for views
        without one (held-out satellite views).
    """
    from o2g_warp import metrics
    from o2g_warp.images import read_image, resize_box

    if not ws.gt_test_cameras.is_file():
        return {}
    cams = load_cameras(ws.gt_test_cameras)
    if cfg.test_view_scale != 1.0:
        cams = [c.scaled(cfg.test_view_scale) for c in cams]
    per_view: list[dict[str, Any]] = []
    grid_rows: list[tuple[str, np.ndarray | None, np.ndarray, np.ndarray]] = []
    t_render, mpix = 0.0, 0.0
    texs = {k: np.ascontiguousarray(t, np.float32) for k, t in textures.items()}

    def one(item: tuple[int, PinholeCamera]) -> dict[str, Any]:
        """Render, save and score one view (in a worker thread); the images are kept only
        for the first views, which the picture shows.
        """
        i, cam = item
        t0 = time.perf_counter()
        r = raster.rasterize(atlas.vertices, atlas.faces, cam, threads=1)
        uv = raster.interpolate(atlas.uvs, atlas.faces, r)
        renders = {k: raster.texture(t, uv, r.face_id) for k, t in texs.items()}
        seconds = time.perf_counter() - t0
        for k, img in renders.items():
            save_image(ws.texture_test_views_dir / k / cam.name, img)
        gt_path = ws.gt_test_images_dir / cam.name
        gt = None
        if gt_path.is_file():
            gt = read_image(gt_path)
            if gt.shape[:2] != (cam.height, cam.width):
                gt = resize_box(gt, cam.width, cam.height)
        alt_m = cam.meta.get("altitude_m")
        # Views without a nominal altitude (held-out satellite views) form one group.
        row: dict[str, Any] = {"name": cam.name,
                               "group": "other" if alt_m is None else f"{float(alt_m):g}",
                               "altitude_m": None if alt_m is None else float(alt_m),
                               "coverage": float(r.mask.mean())}
        if gt is not None:
            for k, img in renders.items():
                smap = metrics.ssim_map(img, gt)
                row[k] = {"psnr": metrics.psnr(img, gt), "ssim": metrics.masked_mean(smap),
                          "psnr_mesh": metrics.psnr(img, gt, r.mask),
                          "ssim_mesh": metrics.masked_mean(smap, r.mask)}
        shown = ((cam.name, gt, renders.get("base"), renders.get("refined")) if i < 4
                 else None)
        return {"row": row, "s": seconds, "mpix": cam.width * cam.height / 1e6,
                "shown": shown}

    # A few views in flight at a time: at 1920 x 1080 each view's renders take 50 MB, and a
    # paper-size test set holds 162 views.
    chunk = 2 * max(1, cfg.threads)
    items = list(enumerate(cams))
    with ThreadPoolExecutor(max(1, cfg.threads)) as ex, \
            logs.progress(total=len(cams), desc="texture: test views", enabled=progress,
                          leave=False) as bar:
        for c0 in range(0, len(items), chunk):
            for res in ex.map(one, items[c0:c0 + chunk]):
                t_render += res["s"]
                mpix += res["mpix"]
                per_view.append(res["row"])
                if res["shown"] is not None:
                    grid_rows.append(res["shown"])
                bar.update()
    by_alt: dict[str, dict[str, dict[str, float]]] = {}
    groups = sorted({r["group"] for r in per_view},
                    key=lambda g: (g == "other", float(g) if g != "other" else 0.0))
    for group in groups:
        rows = [r for r in per_view if r["group"] == group and "base" in r]
        if not rows:
            continue
        by_alt[group] = {k: {m: float(np.nanmean([r[k][m] for r in rows]))
                                  for m in ("psnr", "ssim", "psnr_mesh", "ssim_mesh")}
                              for k in textures}
    if grid_rows:
        pictures.test_view_grid(ws.texture_pictures_dir / "test_views.png", grid_rows)
    return {"views": len(cams), "render_s_per_mpix": t_render / max(mpix, 1e-9) / len(texs),
            "by_altitude": by_alt, "per_view": per_view}


def _json_safe(obj: Any) -> Any:
    """``obj`` with NaN and infinities replaced by ``None`` (JSON has no such numbers)."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float | np.floating) and not np.isfinite(obj):
        return None
    return obj


def run_texture(ws: Workspace, cfg: TextureConfig, progress: bool = True,
                timer: StepTimer = no_timer) -> dict[str, Any]:
    """Run the whole appearance stage on ``cfg.threads`` cores.

    The parallel work: satellite and pseudo-view rasterization, pseudo-view renders and
    test-view renders (one view per worker thread), the per-view forward/backward of each
    optimisation step (one view per worker) and the restorer's network calls
    (``cfg.threads`` onnxruntime threads). torch runs one intra-op thread per worker for the
    whole stage: its OpenMP pool would otherwise multiply with the worker threads and spin
    on the shared cores.

    Args:
        ws: The workspace.
        cfg: Stage config.
        progress: Progress bars on stderr.
        timer: Times each step (:data:`o2g_warp.manifest.StepTimer`).

    Returns:
        Summary (counts, losses, timings, test-view scores) for the manifest.
    """
    import torch

    old_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _run_texture(ws, cfg, progress, timer)
    finally:
        torch.set_num_threads(old_threads)


class _Phases:
    """``timer`` that first logs ``o2g texture: [k/n] what`` for each phase."""

    def __init__(self, timer: StepTimer, total: int) -> None:
        self.timer = timer
        self.total = total
        self.k = 0

    def __call__(self, name: str, what: str) -> contextlib.AbstractContextManager[Any]:
        self.k += 1
        _log.info(f"o2g texture: [{self.k}/{self.total}] {what}")
        return self.timer(name)


def _aoi(ws: Workspace) -> tuple[float, float, float, float] | None:
    """The workspace's area of interest (``geo.json``), if it has one."""
    if not ws.geo_json.is_file():
        return None
    from o2g_warp.geo import GeoFrame

    return GeoFrame.load(ws.geo_json).aoi


@dataclass
class _Painted:
    """What the base and refinement phases give the rest of the stage.

    Attributes:
        base: The base optimisation.
        refined: The refinement.
        cameras: Training cameras in the model.
        satellite_views: Those that see the mesh.
        pseudo_views: Pseudo views that see the mesh.
        painted: Fraction of texels some satellite view painted.
        tiled: The tiles' plans and task records (``texture.tiles``), else None.
    """

    base: paint.OptimiseResult
    refined: Any
    cameras: int
    satellite_views: int
    pseudo_views: int
    painted: float
    tiled: dict[str, Any] | None = None


def _whole_phases(ws: Workspace, cfg: TextureConfig, atlas: paint.Atlas, restorer: Any,
                  progress: bool, phase: _Phases) -> _Painted:
    """Base and refinement over the whole scene in this process."""
    with phase("rasterize_satellite", "read and rasterize the satellite views"):
        cams, imgs = load_satellite_views(ws, cfg)
        sat = paint.prepare_views(atlas, cams, imgs, cfg.threads, source=ws.sparse_dir)
    with phase("backproject", f"back-project into a {cfg.texture_size}^2 texture"):
        tex0, weight = paint.backproject(atlas, sat, cfg.texture_size, cfg.backproject_power,
                                         cfg.backproject_min_cos, cfg.visibility_tol_px,
                                         threads=cfg.threads)
        gains = biases = None
        if cfg.fits_gains:
            gains, biases = paint.fit_gains(paint.gain_stats(tex0, sat, len(cams)))
            tex0, weight = paint.backproject(atlas, sat, cfg.texture_size,
                                             cfg.backproject_power, cfg.backproject_min_cos,
                                             cfg.visibility_tol_px, gains, biases,
                                             threads=cfg.threads)
    partial = ws.texture_partial_dir
    key = stage_key(cfgmod.to_dict(cfg),
                    [ws.geometry_atlas, restorer.model_path,
                     *[ws.images_dir / c.name for c in cams],
                     *sorted(p for p in ws.sparse_dir.iterdir() if p.is_file())])
    with phase("optimise_base", f"base texture: {cfg.sat_steps} steps"):
        done = load_phase(partial, "base", key)
        if done is None:
            settings = paint.OptimiseSettings.from_config(
                cfg, cfg.sat_steps, cfg.lr, learn_gain=cfg.learns_gains, seed=cfg.seed)
            base = paint.optimise(
                tex0, sat, settings, gains, biases, desc="texture: base", progress=progress,
                checkpoint=phase_checkpoint(partial, "base", key, cfg.checkpoint_s))
            save_phase(partial, "base", key, base.texture, base.gains, base.biases,
                       base.losses, {"step_s": base.step_s, "wall_s": base.wall_s,
                                     "resumed": base.resumed})
        else:
            info = done["info"]
            base = paint.OptimiseResult(done["texture"], done["gains"], done["biases"],
                                        done["losses"], float(info["step_s"]),
                                        float(info.get("wall_s", 0.0)), True)
        save_image(ws.texture_base_image, base.texture)
    with phase("rasterize_pseudo", "rasterize the pseudo drone views"):
        pcams = pseudo_cameras(atlas, cfg, _aoi(ws))
        pseudo = paint.prepare_views(atlas, pcams, [None] * len(pcams), cfg.threads,
                                     gain_indices=[-1] * len(pcams), source=ws.geometry_atlas)
    with phase("refine", f"refine: {cfg.refine_iterations} rounds of "
                                 f"{cfg.refine_steps} steps"):
        ref = refine(base.texture, sat, pseudo, restorer, cfg, base.gains, base.biases,
                     out_dir=ws.texture_views_dir, progress=progress, resume=(partial, key))
        save_image(ws.texture_image, ref.texture)
    # The prepared satellite and pseudo views (several GB at paper size) are done with.
    n_sat, n_pseudo = len(sat), len(pseudo)
    painted = float((weight > 0).mean())
    del sat, pseudo, tex0, weight
    gc.collect()
    return _Painted(base, ref, len(cams), n_sat, n_pseudo, painted)


def _tiled_phases(ws: Workspace, cfg: TextureConfig, atlas: paint.Atlas, restorer: Any,
                  progress: bool, phase: _Phases) -> _Painted:
    """Base and refinement tile by tile on the engine (:mod:`o2g_warp.texture.tiled`)."""
    from o2g_warp.texture import tiled

    with np.load(ws.geometry_atlas) as z:
        if "face_tile" not in z.files:
            raise InputError(ws.geometry_atlas, "the atlas has no face_tile array, which "
                                                "texture.tiles needs (re-run `o2g geometry`)")
        face_tile = np.asarray(z["face_tile"], np.int32)
    cams = satellite_cameras(ws, cfg)
    pcams = pseudo_cameras(atlas, cfg, _aoi(ws))
    with phase("optimise_base", f"base texture and {cfg.refine_iterations} refinement rounds "
                                "tile by tile"):
        res = tiled.run_tiled(atlas, face_tile, cams, lambda: iter_satellite_views(ws, cfg),
                              pcams, restorer, cfg, ws.texture_partial_dir / "tiles",
                              views_dir=ws.texture_views_dir, progress=progress)
        save_image(ws.texture_base_image, res.base.texture)
        save_image(ws.texture_image, res.refined.texture)
    return _Painted(res.base, res.refined, len(cams), res.satellite_views, res.pseudo_views,
                    res.painted, {"tiles": res.plans, "tasks": res.tiles})


def _run_texture(ws: Workspace, cfg: TextureConfig, progress: bool,
                 timer: StepTimer) -> dict[str, Any]:
    from o2g_warp.export.obj import write_obj
    from o2g_warp.restorer.runtime import Restorer

    t_start = time.perf_counter()
    phase = _Phases(timer, 5 if cfg.tiles else 9)
    with phase("load", "load the atlas and restorer"):
        atlas = paint.load_atlas(ws.geometry_atlas)
        restorer = Restorer(cfg.restorer_model or None, tile=cfg.restorer_tile,
                            overlap=cfg.restorer_overlap, threads=cfg.threads)
    done = (_tiled_phases if cfg.tiles else _whole_phases)(ws, cfg, atlas, restorer, progress,
                                                           phase)
    base, ref = done.base, done.refined
    with phase("write_mesh", f"write {ws.texture_mesh.name}"):
        write_obj(ws.texture_mesh, ws.texture_mtl, atlas.vertices, atlas.faces, atlas.uvs,
                  ws.texture_image.name)
    with phase("test_views", "render the test views"):
        tests = render_test_views(ws, atlas, {"base": base.texture, "refined": ref.texture},
                                  cfg, progress)
    with phase("pictures", "pictures"):
        pictures.atlas_pair(ws.texture_pictures_dir / "atlas.png", base.texture, ref.texture)
        pictures.loss_curves(ws.texture_pictures_dir / "loss.png",
                             {"base (satellite)": base.losses,
                              **{f"refine {k + 1}": ref.losses[k * cfg.refine_steps:
                                                               (k + 1) * cfg.refine_steps]
                                 for k in range(cfg.refine_iterations)}})
    summary: dict[str, Any] = {
        "satellite_views": done.satellite_views,
        "satellite_views_dropped": done.cameras - done.satellite_views,
        "pseudo_views": done.pseudo_views, "texture_size": cfg.texture_size,
        "texels_painted": done.painted,
        "base_loss": [base.losses[0], base.losses[-1]] if base.losses else [],
        "step_s_base": base.step_s, "refine_rounds": ref.rounds,
        # Optimisation wall time per phase over all parts of an interrupted run, and
        # whether any phase came (wholly or partly) from texture/partial/.
        "phase_wall_s": {"base": base.wall_s,
                         **{f"refine {k + 1}": r.get("wall_s", 0.0)
                            for k, r in enumerate(ref.rounds)}},
        "resumed": base.resumed or any(r.get("resumed", False) for r in ref.rounds),
        "gains": base.gains.tolist(), "biases": base.biases.tolist(),
        "restorer": str(restorer.model_path),
        "test_views": {k: v for k, v in tests.items() if k != "per_view"},
        "wall_s": time.perf_counter() - t_start,
    }
    if done.tiled is not None:
        summary["tiled"] = done.tiled
    summary = _json_safe(summary)
    write_json(ws.texture_metrics, {**summary,
                                    "per_view": _json_safe(tests.get("per_view", []))})
    shutil.rmtree(ws.texture_partial_dir, ignore_errors=True)
    return summary
