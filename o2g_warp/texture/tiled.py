"""The appearance stage in tiles: every geometry tile's part of the atlas is painted and
refined as its own engine task, from crops of the views that see it.

The atlas is charted per geometry tile and the tiles' chart packs are shelf-packed into one
square texture (:mod:`o2g_warp.geometry.atlas`), so each tile owns a rectangle of texels. A
tile task (:func:`paint_tile`) holds only what its tile needs:

- its sub-mesh (:func:`tile_mesh`): the tile's own faces, their UVs mapped into a square
  window of the atlas around the tile's rectangle, and the faces of other tiles that can
  hide them from some view (occluders, never painted);
- per view that sees the tile, the crop of the view around the tile's projected bounding
  box (:func:`crop_box`, :func:`crop_camera`) and the crop of the satellite image or of the
  pseudo view's target.

The task back-projects its crops onto the window (base phase) or starts from the window of
the previous phase, optimises the window's texels and one colour gain and bias per
satellite image with :class:`o2g_warp.texture.paint.TextureOptimiser`, the optimiser of the
whole-scene path, and writes the window; the stage pastes the texels each tile owns into the
atlas (:func:`assemble`). Between refinement rounds the stage renders every pseudo view with
the assembled texture, restores it and writes the target's crops per tile, a few views at a
time, so that no process holds every view. Tasks are content-addressed
(:mod:`o2g_warp.engine.tasks`): a re-run skips the tiles and phases that finished.

Where the result differs from the whole-scene path, and why: each tile learns its own gains
and biases; a tile's steps draw from the views that see it, as many per step and SSIM
windows as large as keep each texel's share of the loss per step
(:func:`tile_settings`), but other draws; the SSIM windows end at the tile's crop.
:func:`border_step` measures the colour step across tile borders in rendered views against
the same step in the ground truth.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp import logs, urls
from o2g_warp.atomic import NPY_READ_LOCK, save_npz_raw
from o2g_warp.cameras import PinholeCamera
from o2g_warp.engine.dask_engine import EngineConfig, run_tiles
from o2g_warp.engine.tasks import TileResult, TileTask, failures_message, put_input
from o2g_warp.errors import InputError, O2GError
from o2g_warp.texture import paint, raster
from o2g_warp.texture.config import TextureConfig
from o2g_warp.texture.refine import (
    RefineResult,
    RoundTargets,
    contact_sheet,
    round_settings,
    set_targets,
)

__all__ = ["TilePlan", "ViewCrop", "assemble", "border_step", "crop_box", "crop_camera",
           "hidden_faces", "paint_tile", "plan_tiles", "rasterize_crop", "run_phase",
           "run_tiled", "test_view_seams", "tile_mesh"]

_log = logs.get("texture")

WINDOW_MARGIN_TX = 4
"""Texels between a tile's UV bounding box and the edge of its window (bilinear taps and the
gutter painted around its charts stay inside the window)."""

TILE_SEED_STRIDE = 7919
"""Seed offset per tile id: each tile draws its own view order and SSIM windows."""

TASK_FUNC = "o2g_warp.texture.tiled:paint_tile"
WARMUP = "o2g_warp.texture.tiled:warm_worker"


def warm_worker() -> None:
    """Load the raster kernels once per worker process."""
    import warp as wp

    from o2g_warp import warp_util
    from o2g_warp.kernels import raster as rk

    wp.load_module(rk, device=warp_util.init())


@dataclass(frozen=True)
class TilePlan:
    """One geometry tile's share of the atlas.

    Attributes:
        tile: Geometry tile id (``face_tile``).
        faces: (Fo,) int64 indices of the tile's own (painted) faces in the atlas.
        occluders: (Fc,) int64 indices of other faces that can hide them.
        window: ``(row0, col0, side)``: the square window of texels the task optimises
            (rows from the top of the atlas; inside the atlas).
        lo: (3,) world bounding box minimum of the own faces (metres).
        hi: (3,) world bounding box maximum.
        uv_box: ``(row0, col0, row1, col1)``: the texels the own faces' UVs span (rows
            from the top, ends exclusive; not clipped to the atlas).
    """

    tile: int
    faces: np.ndarray
    occluders: np.ndarray
    window: tuple[int, int, int]
    lo: np.ndarray
    hi: np.ndarray
    uv_box: tuple[int, int, int, int]

    @property
    def name(self) -> str:
        """Task id of the tile (``t<id>``)."""
        return f"t{self.tile}"


def hidden_faces(atlas: paint.Atlas) -> np.ndarray:
    """(F,) bool faces without texture space (all three UVs at the origin: the merged
    mesh's bottom cap, :func:`o2g_warp.geometry.atlas.build_atlas`).
    """
    return np.all(atlas.uvs[atlas.faces] == 0.0, axis=(1, 2))


def _slope(cams: Sequence[PinholeCamera], lo: np.ndarray, hi: np.ndarray) -> float:
    """Largest horizontal run per metre of rise of a ray from the box's floor corners to
    the centre of a camera above it that sees the box (how far sideways an occluder of the
    box can stand per metre it rises above the box's floor).
    """
    corners = np.array([[x, y, lo[2]] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
    best = 0.0
    for c in cams:
        if crop_box(c, lo, hi, 0) is None:
            continue
        d = c.center[None, :] - corners
        rise = np.maximum(d[:, 2], 1e-3)
        best = max(best, float((np.linalg.norm(d[:, :2], axis=1) / rise).max()))
    return best


def plan_tiles(atlas: paint.Atlas, face_tile: np.ndarray, size: int,
               cameras: Sequence[PinholeCamera]) -> list[TilePlan]:
    """Split the atlas by geometry tile.

    A face of another tile is an occluder of a tile when its horizontal distance from the
    tile's bounding box is at most ``(face top - tile floor) * slope``, where ``slope`` is
    the largest horizontal run per metre of rise of a ray from the tile's floor corners to
    any of ``cameras`` that sees the tile: a ray from a point of the tile towards a camera
    has risen above any face further away than that before it gets there.

    Args:
        atlas: The mesh with UVs.
        face_tile: (F,) geometry tile id per face.
        size: Side of the atlas texture (texels).
        cameras: Every camera the tiles are painted from (satellite and pseudo views).

    Returns:
        One :class:`TilePlan` per tile that owns painted faces, by tile id.

    Raises:
        InputError: ``face_tile`` does not match the faces.
    """
    ft = np.asarray(face_tile)
    if ft.shape != (len(atlas.faces),):
        raise InputError(None, f"face_tile has shape {ft.shape}, the atlas has "
                               f"{len(atlas.faces)} faces")
    hid = hidden_faces(atlas)
    tri = atlas.vertices[atlas.faces]
    flo, fhi = tri.min(axis=1), tri.max(axis=1)
    plans = []
    for t in np.unique(ft[~hid]):
        own = np.flatnonzero((ft == t) & ~hid)
        lo, hi = flo[own].min(axis=0), fhi[own].max(axis=0)
        slope = _slope(cameras, lo, hi)
        gap = np.maximum(np.maximum(lo[:2] - fhi[:, :2], flo[:, :2] - hi[:2]), 0.0)
        reach = np.maximum(fhi[:, 2] - lo[2], 0.0) * slope
        occ = np.flatnonzero((np.linalg.norm(gap, axis=1) <= reach + 1e-6) & (ft != t) & ~hid)
        uv = atlas.uvs[atlas.faces[own]].reshape(-1, 2).astype(np.float64)
        col = uv[:, 0] * size
        row = (1.0 - uv[:, 1]) * size
        box = (int(np.floor(row.min())), int(np.floor(col.min())),
               int(np.ceil(row.max())), int(np.ceil(col.max())))
        r0, c0 = box[0] - WINDOW_MARGIN_TX, box[1] - WINDOW_MARGIN_TX
        side = max(box[3] + WINDOW_MARGIN_TX - c0, box[2] + WINDOW_MARGIN_TX - r0, 8)
        # Inside the atlas, so that taps at its edge clamp as they do in the whole atlas.
        side = min(side, size)
        r0, c0 = min(max(r0, 0), size - side), min(max(c0, 0), size - side)
        plans.append(TilePlan(int(t), own, occ, (r0, c0, side), lo, hi, box))
    return plans


def tile_mesh(atlas: paint.Atlas, plan: TilePlan, size: int) -> dict[str, np.ndarray]:
    """The sub-mesh of one tile task, UVs in its window.

    Returns:
        ``vertices`` (V, 3) float64, ``faces`` (F, 3) int32 (own faces first),
        ``uvs`` (V, 2) float32 in the window's [0, 1] (0 on occluder vertices) and
        ``own`` (F,) bool.
    """
    sel = np.concatenate([plan.faces, plan.occluders])
    used, inv = np.unique(atlas.faces[sel], return_inverse=True)
    faces = inv.reshape(-1, 3).astype(np.int32)
    own = np.zeros(len(sel), bool)
    own[:len(plan.faces)] = True
    r0, c0, side = plan.window
    uv = np.zeros((len(used), 2), np.float32)
    ov = np.unique(faces[own])
    full = atlas.uvs[used[ov]].astype(np.float64)
    uv[ov, 0] = (full[:, 0] * size - c0) / side
    uv[ov, 1] = 1.0 - ((1.0 - full[:, 1]) * size - r0) / side
    return {"vertices": atlas.vertices[used], "faces": faces,
            "uvs": np.clip(uv, 0.0, 1.0), "own": own}


def crop_box(cam: PinholeCamera, lo: np.ndarray, hi: np.ndarray,
             pad_px: int) -> tuple[int, int, int, int] | None:
    """Pixel box ``(x0, y0, width, height)`` of ``cam`` that holds the projection of the
    world box ``lo``..``hi``, padded by ``pad_px`` and clipped to the image; the whole
    image when some corners lie behind the camera; None when the box is out of view (or
    wholly behind the camera).
    """
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])
    q = cam.world_to_camera(corners)
    if np.all(q[:, 2] <= 1e-6):
        return None
    if np.any(q[:, 2] <= 1e-6):
        return 0, 0, cam.width, cam.height
    uv, _ = cam.project(corners)
    x0 = max(int(np.floor(uv[:, 0].min())) - pad_px, 0)
    y0 = max(int(np.floor(uv[:, 1].min())) - pad_px, 0)
    x1 = min(int(np.ceil(uv[:, 0].max())) + pad_px, cam.width)
    y1 = min(int(np.ceil(uv[:, 1].max())) + pad_px, cam.height)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1 - x0, y1 - y0


def crop_camera(cam: PinholeCamera, box: tuple[int, int, int, int]) -> PinholeCamera:
    """The camera of the pixel box ``(x0, y0, width, height)`` of ``cam`` (principal point
    shifted; the same rays).
    """
    x0, y0, w, h = box
    k = cam.K.copy()
    k[0, 2] -= x0
    k[1, 2] -= y0
    return PinholeCamera(k, cam.R, cam.t, w, h, cam.name, dict(cam.meta))


@dataclass(frozen=True)
class ViewCrop:
    """One view's crop for one tile, as a task parameter.

    Attributes:
        name: Input name of the crop file in the task (``v<k>``).
        camera: The cropped camera (:meth:`PinholeCamera.to_dict`).
        kind: "sat" (target = image, learnable gain) or "pseudo" (target = restored render).
        gain_index: Row of the satellite gain and bias (-1 for pseudo views).
        full_pixels: Pixels of the whole view the crop was cut from.
        raster: Key of the crop's rasterization (:func:`raster_key`): the first task that
            rasterizes the crop writes ``raster_<key>.npz``, later phases read it (input
            ``r<k>``) instead of rasterizing again. Empty: no cache.
    """

    name: str
    camera: dict[str, Any]
    kind: str
    gain_index: int
    full_pixels: int = 0
    raster: str = ""


def raster_key(mesh_url: str, camera: dict[str, Any]) -> str:
    """Key of one crop's rasterization: the sub-mesh file (content-addressed) and the
    cropped camera; the same in every phase that sees the crop.
    """
    blob = json.dumps({"mesh": mesh_url, "camera": camera}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def _crop_raster(mesh: paint.Atlas, own: np.ndarray, cam: PinholeCamera, vc: ViewCrop,
                 files: dict[str, Path], out_dir: Path | None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """:func:`rasterize_crop`, read from the crop's cached rasterization when the task was
    given one (input ``r<k>``), else computed and written to ``out_dir`` for later phases.
    """
    cached = files.get("r" + vc.name[1:]) if vc.raster else None
    if cached is not None:
        with NPY_READ_LOCK, np.load(cached) as z:
            if not bool(z["seen"]):
                return None
            return (np.asarray(z["face_id"], np.int32), np.asarray(z["uv"], np.float32),
                    np.asarray(z["depth"], np.float32))
    seen = rasterize_crop(mesh, own, cam)
    if vc.raster and out_dir is not None:
        arrays: dict[str, np.ndarray] = {"seen": np.asarray(seen is not None)}
        if seen is not None:
            arrays.update(face_id=seen[0], uv=seen[1], depth=seen[2])
        save_npz_raw(out_dir / f"raster_{vc.raster}.npz", **arrays)
    return seen


def rasterize_crop(mesh: paint.Atlas, own: np.ndarray, cam: PinholeCamera
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Rasterize a tile's sub-mesh in a cropped camera; keep the pixels of its own faces.

    Args:
        mesh: The sub-mesh (UVs in the tile's window).
        own: (F,) bool faces of the tile.
        cam: The cropped camera.

    Returns:
        ``face_id`` (H, W) int32 (sub-mesh faces; -1 where no own face is seen), ``uv``
        (H, W, 2) float32 and ``depth`` (H, W) float32 (of whatever face is nearest), or
        None when no own face is seen.
    """
    r = raster.rasterize(mesh.vertices, mesh.faces, cam, threads=1)
    fid = r.face_id.copy()
    fid[(fid >= 0) & ~own[np.maximum(fid, 0)]] = -1
    if not (fid >= 0).any():
        return None
    return fid.astype(np.int32), raster.interpolate(mesh.uvs, mesh.faces, r), r.depth


def _views_of(mesh: paint.Atlas, own: np.ndarray, crops: Sequence[ViewCrop],
              files: dict[str, Path], sat_weight: float, out_dir: Path | None = None
              ) -> list[paint.PaintView]:
    """Rasterize the sub-mesh in every cropped camera (or take the rasterization the crop
    file carries, or the cached one, :func:`_crop_raster`) and keep the pixels of own
    faces.
    """
    views = []
    for vc in crops:
        cam = PinholeCamera.from_dict(vc.camera, str(files[vc.name]))
        with NPY_READ_LOCK, np.load(files[vc.name]) as z:
            img = np.asarray(z["image"], np.float32)
            lmask = np.asarray(z["loss_mask"], bool) if "loss_mask" in z.files else None
            given, carried = None, "face_id" in z.files
            if carried:
                fid = np.asarray(z["face_id"], np.int32)
                if (fid >= 0).any():
                    given = (fid, np.asarray(z["uv"], np.float32),
                             np.asarray(z["depth"], np.float32))
        if img.shape[:2] != (cam.height, cam.width):
            raise InputError(files[vc.name], f"crop is {img.shape[1]}x{img.shape[0]} but its "
                                             f"camera is {cam.width}x{cam.height}")
        seen = given if carried else _crop_raster(mesh, own, cam, vc, files, out_dir)
        if seen is None:
            continue
        fid, uv, depth = seen
        pseudo = vc.kind == "pseudo"
        views.append(paint.PaintView(cam.name, cam, img, fid, uv, depth,
                                     -1 if pseudo else vc.gain_index,
                                     1.0 if pseudo else sat_weight, lmask))
    return views


def paint_tile(inputs: dict[str, Path], params: dict[str, Any], out_dir: Path
               ) -> dict[str, Any]:
    """Engine task: fit the gains (phase "gains"), paint (phase "base") or refine (phase
    "round<k>") one tile's window.

    Inputs: ``mesh`` (:func:`tile_mesh` arrays), one crop file per view (``image``: the
    crop's (h, w, 3) float32 target; pseudo views also ``loss_mask``), for a refinement
    round ``start``, the previous phase's result, and per crop optionally ``r<k>``, its
    cached rasterization. Params: ``phase``, ``views`` (a list of :class:`ViewCrop`
    dicts), ``n_gains``, ``size`` (window side), ``settings``
    (:class:`o2g_warp.texture.paint.OptimiseSettings` fields), ``sat_weight``, the
    back-projection's ``power``, ``min_cos`` and ``tol_px``, and for the base optionally
    ``gains`` and ``biases`` ((n_gains, 3) lists), the shared colour of each image, which
    the back-projection divides out and the optimiser starts from.

    Writes ``result.npz``: ``texture`` (side, side, 3), ``gains``, ``biases`` (n_gains, 3)
    and ``losses``; phase "gains" writes ``stats`` (:func:`o2g_warp.texture.paint.gain_stats` of the
    back-projection) instead. Every crop it rasterized is written as
    ``raster_<key>.npz`` (:attr:`ViewCrop.raster`).

    Returns:
        Views used, pixels that see the tile, step time (s), last loss.
    """
    with NPY_READ_LOCK, np.load(inputs["mesh"]) as z:
        mesh = paint.Atlas(np.asarray(z["vertices"], np.float64),
                           np.asarray(z["faces"], np.int32), np.asarray(z["uvs"], np.float32))
        own = np.asarray(z["own"], bool)
    crops = [ViewCrop(**v) for v in params["views"]]
    views = _views_of(mesh, own, crops, inputs, float(params["sat_weight"]), out_dir)
    side, n_gains = int(params["size"]), int(params["n_gains"])
    if params["phase"] in ("base", "gains"):
        sat = [v for v in views if v.gain_index >= 0]
        if not sat:
            raise InputError(inputs["mesh"], "no satellite view sees this tile")
        gains = np.asarray(params.get("gains", np.ones((n_gains, 3))), np.float32)
        biases = np.asarray(params.get("biases", np.zeros((n_gains, 3))), np.float32)
        tex, weight = paint.backproject(mesh, sat, side, float(params["power"]),
                                        float(params["min_cos"]), float(params["tol_px"]),
                                        gains=gains, biases=biases, threads=1)
        painted = int((weight > 0).sum())
        if params["phase"] == "gains":
            save_npz_raw(out_dir / "result.npz", stats=paint.gain_stats(tex, sat, n_gains))
            return {"views": len(views), "painted": painted,
                    "pixels": int(sum(int(v.mask.sum()) for v in sat))}
    else:
        with NPY_READ_LOCK, np.load(inputs["start"]) as z:
            tex = np.asarray(z["texture"], np.float32)
            gains = np.asarray(z["gains"], np.float32)
            biases = np.asarray(z["biases"], np.float32)
        painted = 0
    settings = paint.OptimiseSettings(**params["settings"])
    res = paint.optimise(tex, views, settings, gains, biases, progress=False)
    save_npz_raw(out_dir / "result.npz", texture=res.texture, gains=res.gains,
                 biases=res.biases, losses=np.asarray(res.losses, np.float64))
    return {"views": len(views), "pixels": int(sum(int(v.mask.sum()) for v in views)),
            "painted": painted,
            "step_s": res.step_s, "final_loss": res.losses[-1] if res.losses else None}


def assemble(texture: np.ndarray, plans: Sequence[TilePlan], windows: Sequence[np.ndarray],
             owner: np.ndarray) -> np.ndarray:
    """Paste each tile's window into the atlas where the tile owns the texels.

    Args:
        texture: (S, S, 3) float32 atlas the windows go into (a copy is returned).
        plans: The tiles.
        windows: Per tile its (side, side, 3) window.
        owner: (S, S) int32 owning tile per texel (-1: nobody, left as in ``texture``).

    Returns:
        (S, S, 3) float32.
    """
    out = texture.copy()
    size = out.shape[0]
    for plan, win in zip(plans, windows, strict=True):
        r0, c0, side = plan.window
        ra, ca = max(r0, 0), max(c0, 0)
        rb, cb = min(r0 + side, size), min(c0 + side, size)
        if rb <= ra or cb <= ca:
            continue
        mine = owner[ra:rb, ca:cb] == plan.tile
        part = win[ra - r0:rb - r0, ca - c0:cb - c0]
        out[ra:rb, ca:cb][mine] = part[mine]
    return out


def owner_map(atlas: paint.Atlas, face_tile: np.ndarray, plans: Sequence[TilePlan],
              size: int) -> np.ndarray:
    """(S, S) int32 tile that owns each texel: the tile of the face the texel's centre
    falls in, and for texels no face covers (the gutters the bilinear lookups read) the
    tile whose UV box, grown by :data:`WINDOW_MARGIN_TX`, holds it first.
    """
    ur = raster.rasterize_uv(atlas.uvs, atlas.faces, size)
    owner = np.full((size, size), -1, np.int32)
    hit = ur.face_id >= 0
    owner[hit] = np.asarray(face_tile, np.int32)[ur.face_id[hit]]
    hid = hidden_faces(atlas)
    owner[hit & hid[np.maximum(ur.face_id, 0)]] = -1
    m = WINDOW_MARGIN_TX - 1
    for plan in plans:
        r0, c0, r1, c1 = plan.uv_box
        blk = owner[max(r0 - m, 0):min(r1 + m, size), max(c0 - m, 0):min(c1 + m, size)]
        blk[blk < 0] = plan.tile
    return owner


class CropStore:
    """Writes the crop files of the tile tasks, content-addressed in ``<work>/inputs/``,
    and remembers per tile and phase which crops it has.

    Args:
        work: The tiled stage's work folder (``texture/tiles/``).
    """

    def __init__(self, work: Path) -> None:
        self.work = work
        self.store = urls.path_to_url(work / "inputs")
        self.crops: dict[tuple[str, int], list[tuple[ViewCrop, str]]] = {}
        self._tmp = tempfile.TemporaryDirectory(prefix="o2g-texcrop-")

    def put(self, name: str, **arrays: np.ndarray) -> str:
        """Store arrays as one file; returns its URL."""
        p = Path(self._tmp.name) / f"{name}.npz"
        save_npz_raw(p, **arrays)
        url = put_input(p, self.store)
        p.unlink()
        return url

    def add(self, phase: str, tile: int, view: ViewCrop, url: str) -> None:
        """Record one crop of ``tile`` for ``phase`` ("sat" crops serve every phase)."""
        self.crops.setdefault((phase, tile), []).append((view, url))

    def close(self) -> None:
        """Remove the temporary folder."""
        self._tmp.cleanup()


def crop_raster(view: paint.PaintView, plan: TilePlan, size: int,
                box: tuple[int, int, int, int]) -> dict[str, np.ndarray]:
    """A tile's crop of a view rasterized with the whole atlas, as :func:`rasterize_crop`
    gives it for the tile's sub-mesh: face ids of the tile's own faces in the sub-mesh's
    numbering (-1 elsewhere), UVs in the tile's window (0 elsewhere), depth as is.

    Args:
        view: The view rasterized with the whole atlas.
        plan: The tile.
        size: Atlas side (texels).
        box: The crop ``(x0, y0, width, height)``.

    Returns:
        ``face_id`` (h, w) int32, ``uv`` (h, w, 2) float32, ``depth`` (h, w) float32.
    """
    x0, y0, w, h = box
    fid = view.face_id[y0:y0 + h, x0:x0 + w]
    k = np.searchsorted(plan.faces, np.maximum(fid, 0))
    k = np.minimum(k, len(plan.faces) - 1)
    mine = (fid >= 0) & (plan.faces[k] == fid)
    local = np.where(mine, k, -1).astype(np.int32)
    r0, c0, side = plan.window
    full = view.uv[y0:y0 + h, x0:x0 + w].astype(np.float64)
    uv = np.zeros((h, w, 2), np.float32)
    uv[..., 0] = np.where(mine, (full[..., 0] * size - c0) / side, 0.0)
    uv[..., 1] = np.where(mine, 1.0 - ((1.0 - full[..., 1]) * size - r0) / side, 0.0)
    depth = np.ascontiguousarray(view.depth[y0:y0 + h, x0:x0 + w], np.float32)
    return {"face_id": local, "uv": uv, "depth": depth}


def add_view(store: CropStore, phase: str, cam: PinholeCamera, image: np.ndarray,
             plans: Sequence[TilePlan], pad_px: int, kind: str, gain_index: int,
             loss_mask: np.ndarray | None = None, raster_of: paint.PaintView | None = None,
             size: int = 0, pixel_tile: np.ndarray | None = None) -> int:
    """Crop one view for every tile that sees it and store the crops.

    With ``raster_of`` (the view rasterized with the whole atlas of side ``size``) and
    ``pixel_tile`` ((H, W) tile id of the face each pixel sees, -1 none), the view is
    cropped only for the tiles it shows, to the box of the pixels that show the tile
    (padded by ``pad_px``), and each crop carries its rasterization (:func:`crop_raster`),
    so that the task need not rasterize it. Without them, the crop is the projection of
    the tile's bounding box.

    Returns:
        Tiles the view was cropped for.
    """
    n = 0
    for plan in plans:
        box = crop_box(cam, plan.lo, plan.hi, pad_px)
        if box is None:
            continue
        if raster_of is not None and pixel_tile is not None:
            rows = np.flatnonzero((pixel_tile == plan.tile).any(axis=1))
            if not len(rows):
                continue
            cols = np.flatnonzero((pixel_tile[rows[0]:rows[-1] + 1] == plan.tile).any(axis=0))
            bx0, by0 = max(int(cols[0]) - pad_px, 0), max(int(rows[0]) - pad_px, 0)
            bx1 = min(int(cols[-1]) + 1 + pad_px, cam.width)
            by1 = min(int(rows[-1]) + 1 + pad_px, cam.height)
            box = (bx0, by0, bx1 - bx0, by1 - by0)
        x0, y0, w, h = box
        arrays = {"image": np.ascontiguousarray(image[y0:y0 + h, x0:x0 + w], np.float32)}
        if loss_mask is not None:
            arrays["loss_mask"] = np.ascontiguousarray(loss_mask[y0:y0 + h, x0:x0 + w])
        if raster_of is not None:
            arrays.update(crop_raster(raster_of, plan, size, box))
        url = store.put(f"{plan.name}_{kind}_{Path(cam.name).stem}", **arrays)
        k = len(store.crops.get((phase, plan.tile), []))
        store.add(phase, plan.tile, ViewCrop(f"v{k}", crop_camera(cam, box).to_dict(), kind,
                                             gain_index, cam.width * cam.height), url)
        n += 1
    return n


def tile_settings(settings: paint.OptimiseSettings, crops: Sequence[ViewCrop],
                  n_views: int) -> paint.OptimiseSettings:
    """``settings`` for one tile, so that its texels get the loss terms as often per step as
    in the whole-scene path.

    - Views per step: there a step draws ``views_per_step`` of the phase's ``n_views``
      views, here of the tile's ``len(crops)``, so a texel that ``k`` views see gets a
      gradient with probability ``views_per_step * k / n_views`` per step; the tile draws
      ``views_per_step * len(crops) / n_views`` views (rounded, at least one).
    - SSIM window: there each view's random window covers ``ssim_crop^2 / view pixels`` of
      the view, here the same share of the crop (``ssim_crop * sqrt(crop pixels / view
      pixels)``, at least twice the SSIM window).
    """
    if not crops:
        return settings
    vps = max(1, round(settings.views_per_step * len(crops) / max(n_views, len(crops))))
    out = dataclasses.replace(settings, views_per_step=min(vps, settings.views_per_step))
    if settings.ssim_crop <= 0:
        return out
    crop_px = np.mean([c.camera["width"] * c.camera["height"] for c in crops])
    full_px = np.mean([max(c.full_pixels, 1) for c in crops])
    side = round(settings.ssim_crop * float(np.sqrt(min(crop_px / full_px, 1.0))))
    return dataclasses.replace(out, ssim_crop=max(side, 2 * settings.ssim_window))


def run_phase(phase: str, plans: Sequence[TilePlan], mesh_urls: dict[int, str],
              store: CropStore, cfg: TextureConfig, settings_of: Callable[[int],
                                                                         paint.OptimiseSettings],
              n_gains: int, starts: dict[int, str] | None, engine: EngineConfig,
              progress: bool = True, rasters: dict[str, str] | None = None,
              shared: tuple[np.ndarray, np.ndarray] | None = None
              ) -> tuple[list[np.ndarray], list[dict[str, Any]], list[TileResult]]:
    """Run one phase (``"gains"``, ``"base"`` or ``"round<k>"``) of every tile on the engine.

    Args:
        phase: Phase name; the crops are those stored for it (and the satellite crops,
            stored as phase "sat", in every phase unless ``cfg.refine_sat_weight`` is 0
            in a round; "gains" and "base" have only these).
        plans: The tiles.
        mesh_urls: Tile id -> URL of its :func:`tile_mesh` file.
        store: The crops.
        cfg: Stage config (back-projection and satellite weight).
        settings_of: Tile id -> its optimiser settings.
        n_gains: Satellite gain rows.
        starts: Tile id -> URL of the previous phase's ``result.npz`` (rounds).
        engine: Where the tasks run.
        progress: Progress bar.
        rasters: Crop rasterizations of earlier phases (:attr:`ViewCrop.raster` key ->
            URL): the tasks read these instead of rasterizing again, and the ones this
            phase writes are added. None: every task rasterizes its crops.
        shared: The base's shared (gains, biases), each (n_gains, 3); None: ones and zeros.

    Returns:
        Per tile its window, its result arrays (``gains``, ``biases``, ``losses``; for
        phase "gains" only ``stats`` and no window) with the task summary, and the engine
        results.

    Raises:
        O2GError: Naming each tile that failed (finished tiles are kept).
    """
    tasks = []
    base = phase in ("base", "gains")
    used = {"sat"} if base or cfg.refine_sat_weight > 0 else set()
    if not base:
        used.add(phase)
    # The views of the phase as the whole-scene path draws from them.
    n_views = len({(vc.kind, vc.camera["name"]) for (ph, _t), crops in store.crops.items()
                   if ph in used for vc, _ in crops})
    for plan in plans:
        views = list(store.crops.get(("sat", plan.tile), []))
        if not base:
            if cfg.refine_sat_weight <= 0:
                views = []
            views = list(store.crops.get((phase, plan.tile), [])) + views
        inputs = {"mesh": mesh_urls[plan.tile]}
        crops = []
        for k, (vc, url) in enumerate(views):
            inputs[f"v{k}"] = url
            key = raster_key(mesh_urls[plan.tile], vc.camera) if rasters is not None else ""
            if key in (rasters or {}):
                inputs[f"r{k}"] = rasters[key]  # type: ignore[index]
            crops.append(asdict(dataclasses.replace(vc, name=f"v{k}", raster=key)))
        if starts is not None:
            inputs["start"] = starts[plan.tile]
        params = {"phase": phase, "views": crops, "n_gains": n_gains, "size": plan.window[2],
                  "settings": asdict(tile_settings(settings_of(plan.tile),
                                                   [vc for vc, _ in views], n_views)),
                  "sat_weight": 1.0 if base else cfg.refine_sat_weight,
                  "power": cfg.backproject_power, "min_cos": cfg.backproject_min_cos,
                  "tol_px": cfg.visibility_tol_px}
        if shared is not None:
            params.update(gains=shared[0].tolist(), biases=shared[1].tolist())
        out = urls.path_to_url(store.work / phase / plan.name)
        tasks.append(TileTask(plan.name, TASK_FUNC, inputs, params, out))
    results = run_tiles(tasks, engine, desc=f"texture: {phase} tiles", raise_on_failure=False,
                        progress=progress)
    if any(r.status == "failed" for r in results):
        raise O2GError(failures_message(results, "tile", f"the texture's {phase} phase",
                                        {p.name: p.name for p in plans}))
    windows, infos = [], []
    for plan, r in zip(plans, results, strict=True):
        path = store.work / phase / plan.name / "result.npz"
        if rasters is not None:
            for f in sorted(path.parent.glob("raster_*.npz")):
                rasters.setdefault(f.stem.removeprefix("raster_"), urls.path_to_url(f))
        if phase == "gains":
            with NPY_READ_LOCK, np.load(path) as z:
                infos.append({"stats": np.asarray(z["stats"], np.float64),
                              "summary": r.summary})
            continue
        with NPY_READ_LOCK, np.load(path) as z:
            windows.append(np.asarray(z["texture"], np.float32))
            infos.append({"gains": np.asarray(z["gains"], np.float32),
                          "biases": np.asarray(z["biases"], np.float32),
                          "losses": np.asarray(z["losses"], np.float64).tolist(),
                          "path": path, "summary": r.summary})
    return windows, infos, results


def border_step(face_tile_img: np.ndarray, render: np.ndarray, truth: np.ndarray
                ) -> dict[str, float]:
    """Colour step across tile borders in one rendered view against the ground truth.

    For every pair of horizontally or vertically adjacent pixels that see two different
    tiles, the mean absolute colour difference of the render and of the truth; their
    difference is the step the tiling adds (a seam shows as a positive excess).

    Args:
        face_tile_img: (H, W) int tile id per pixel (-1 = empty).
        render: (H, W, 3) float32 render.
        truth: (H, W, 3) float32 ground-truth image.

    Returns:
        ``pairs``, ``render_step``, ``truth_step`` and ``excess`` (colour units in [0, 1];
        NaN when no pair straddles a border).
    """
    steps_r, steps_t = [], []
    for axis in (0, 1):
        a = [slice(None), slice(None)]
        b = [slice(None), slice(None)]
        a[axis], b[axis] = slice(None, -1), slice(1, None)
        ta, tb = face_tile_img[tuple(a)], face_tile_img[tuple(b)]
        m = (ta >= 0) & (tb >= 0) & (ta != tb)
        steps_r.append(np.abs(render[tuple(a)] - render[tuple(b)]).mean(axis=-1)[m])
        steps_t.append(np.abs(truth[tuple(a)] - truth[tuple(b)]).mean(axis=-1)[m])
    r, t = np.concatenate(steps_r), np.concatenate(steps_t)
    if not len(r):
        return {"pairs": 0, "render_step": float("nan"), "truth_step": float("nan"),
                "excess": float("nan")}
    return {"pairs": len(r), "render_step": float(r.mean()),
            "truth_step": float(t.mean()), "excess": float(r.mean() - t.mean())}


def test_view_seams(ws: Any, kind: str = "refined") -> dict[str, float]:
    """:func:`border_step` over a workspace's held-out test views (the stage's renders of
    ``kind``, "base" or "refined", against the ground-truth images), pooled over views.

    Returns:
        ``views`` scored and, when any, ``pairs`` and the pooled ``render_step``,
        ``truth_step`` and ``excess``.
    """
    from o2g_warp.cameras import load_cameras
    from o2g_warp.images import read_image, resize_box

    atlas = paint.load_atlas(ws.geometry_atlas)
    with NPY_READ_LOCK, np.load(ws.geometry_atlas) as z:
        face_tile = np.asarray(z["face_tile"], np.int32)
    rows = []
    for cam in load_cameras(ws.gt_test_cameras):
        render_p = ws.texture_test_views_dir / kind / cam.name
        gt_p = ws.gt_test_images_dir / cam.name
        if not (render_p.is_file() and gt_p.is_file()):
            continue
        render = read_image(render_p)
        scale = render.shape[1] / cam.width
        c = cam.scaled(scale) if scale != 1.0 else cam
        gt = read_image(gt_p)
        if gt.shape[:2] != render.shape[:2]:
            gt = resize_box(gt, render.shape[1], render.shape[0])
        r = raster.rasterize(atlas.vertices, atlas.faces, c, threads=2)
        tile_img = np.where(r.face_id >= 0, face_tile[np.maximum(r.face_id, 0)], -1)
        row = border_step(tile_img, render, gt)
        if row["pairs"] > 0:
            rows.append(row)
    if not rows:
        return {"views": 0}
    w = np.array([r["pairs"] for r in rows], np.float64)
    return {"views": len(rows), "pairs": int(w.sum()),
            **{k: float(np.average([r[k] for r in rows], weights=w))
               for k in ("render_step", "truth_step", "excess")}}


def pseudo_views(atlas: paint.Atlas, cams: Sequence[PinholeCamera], threads: int,
                 cache: Path, mesh_key: str) -> list[paint.PaintView]:
    """The pseudo views of ``cams`` rasterized with the whole atlas, as
    :func:`o2g_warp.texture.paint.prepare_views` gives them, each read from ``cache`` when
    an earlier round wrote it (the poses and the mesh are the same in every round).

    Args:
        atlas: The mesh with UVs.
        cams: Pseudo cameras.
        threads: Concurrent rasterizations.
        cache: Folder of the cached rasterizations.
        mesh_key: Digest of the mesh (part of each file's key).

    Returns:
        The views that see the mesh (at least ``MIN_COVERAGE`` of their pixels), in order.
    """
    def path(cam: PinholeCamera) -> Path:
        return cache / f"{raster_key(mesh_key, cam.to_dict())}.npz"

    missing = [c for c in cams if not path(c).is_file()]
    fresh: dict[Path, paint.PaintView] = {}
    if missing:
        made = paint.prepare_views(atlas, missing, [None] * len(missing), threads,
                                   gain_indices=[-1] * len(missing), min_coverage=0.0)
        cache.mkdir(parents=True, exist_ok=True)
        for cam, v in zip(missing, made, strict=True):
            save_npz_raw(path(cam), face_id=v.face_id, uv=v.uv, depth=v.depth)
            fresh[path(cam)] = v
    views = []
    for cam in cams:
        v = fresh.get(path(cam))
        if v is None:
            with NPY_READ_LOCK, np.load(path(cam)) as z:
                v = paint.PaintView(cam.name, cam, np.zeros((cam.height, cam.width, 3),
                                                            np.float32),
                                    np.asarray(z["face_id"], np.int32),
                                    np.asarray(z["uv"], np.float32),
                                    np.asarray(z["depth"], np.float32), -1)
        if v.coverage >= paint.MIN_COVERAGE:
            views.append(v)
    return views


def iter_chunks(items: Sequence[Any], n: int) -> Iterator[Sequence[Any]]:
    """``items`` in consecutive chunks of ``n``."""
    for i in range(0, len(items), max(1, n)):
        yield items[i:i + n]


def describe(plans: Sequence[TilePlan]) -> str:
    """One line per tile for the log: faces, occluders and window."""
    return "; ".join(f"{p.name}: {len(p.faces)} faces, {len(p.occluders)} occluders, "
                     f"window {p.window[2]}^2" for p in plans)


def plans_summary(plans: Sequence[TilePlan]) -> list[dict[str, Any]]:
    """Per tile: faces, occluders and window (for the manifest)."""
    return [{"tile": p.tile, "faces": len(p.faces), "occluders": len(p.occluders),
             "window": list(p.window)} for p in plans]


@dataclass
class TiledResult:
    """Outcome of :func:`run_tiled`.

    Attributes:
        base: The base texture (satellite views only), as the whole-scene path gives it.
        refined: The refined texture with the rounds' records.
        satellite_views: Satellite views cropped for at least one tile.
        pseudo_views: Pseudo views that see the mesh.
        painted: Texels some satellite view painted, summed over the tiles' windows, as a
            fraction of the atlas (windows overlap a little at their margins).
        tiles: Per tile and phase: status, seconds, worker, peak memory and summary.
        plans: Per tile: faces, occluders and window.
    """

    base: paint.OptimiseResult
    refined: RefineResult
    satellite_views: int
    pseudo_views: int
    painted: float
    tiles: list[dict[str, Any]]
    plans: list[dict[str, Any]]


def engine_config(cfg: TextureConfig) -> tuple[EngineConfig, int]:
    """The tile tasks' engine settings and the optimiser threads of one task (one per task
    where tasks run side by side; ``cfg.threads`` when they run one after another).
    """
    if cfg.engine == "threads":
        return EngineConfig(engine="threads", workers=cfg.threads, warmup=WARMUP), 1
    if cfg.engine == "inline":
        return EngineConfig(engine="inline", warmup=WARMUP), cfg.threads
    return EngineConfig(engine=cfg.engine, workers=cfg.workers, scheduler=cfg.scheduler,
                        warmup=WARMUP), 1


def _round_settings(cfg: TextureConfig, k: int, threads: int, tile: int
                    ) -> paint.OptimiseSettings:
    """Round ``k``'s optimiser settings for ``tile`` (its own seed)."""
    return round_settings(cfg, k, TILE_SEED_STRIDE * tile, threads)


def _mean_gains(infos: Sequence[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """Per satellite image, the tiles' gains and biases averaged with their pixel counts
    as weights (for the summary; each tile keeps its own).
    """
    w = np.array([max(float(i["summary"].get("pixels", 0)), 1.0) for i in infos])
    g = np.stack([i["gains"] for i in infos])
    b = np.stack([i["biases"] for i in infos])
    return ((g * w[:, None, None]).sum(0) / w.sum()).astype(np.float32), \
        ((b * w[:, None, None]).sum(0) / w.sum()).astype(np.float32)


def run_tiled(atlas: paint.Atlas, face_tile: np.ndarray,
              sat_cameras: Sequence[PinholeCamera],
              sat_views: Callable[[], Iterator[tuple[PinholeCamera, np.ndarray]]],
              pseudo_cameras: Sequence[PinholeCamera], restorer: Any, cfg: TextureConfig,
              work: Path, views_dir: Path | None = None, progress: bool = True) -> TiledResult:
    """The base and refinement phases of the texture stage, tile by tile on the engine.

    Args:
        atlas: The mesh with UVs.
        face_tile: (F,) geometry tile id per atlas face.
        sat_cameras: The satellite cameras as painted (scaled); row ``i`` of the gains is
            camera ``i``.
        sat_views: Yields (camera, image) of the satellite views one at a time, in the
            order of ``sat_cameras``.
        pseudo_cameras: The pseudo drone cameras.
        restorer: Has ``restore((N, H, W, 3)) -> same``.
        cfg: Stage config.
        work: Folder of the tasks' inputs and outputs (kept until the stage is done: a
            re-run skips every finished tile and phase).
        views_dir: Where the pseudo views' renders, restored images and targets go.
        progress: Progress bars.

    Returns:
        The :class:`TiledResult`.

    Raises:
        InputError: No satellite view sees the mesh.
        O2GError: Tiles failed (each named).
    """
    size = cfg.texture_size
    plans = plan_tiles(atlas, face_tile, size, [*sat_cameras, *pseudo_cameras])
    _log.info(f"o2g texture: {len(plans)} tiles ({describe(plans)})")
    owner = owner_map(atlas, face_tile, plans, size)
    pixel_face_tile = np.where(hidden_faces(atlas), -1, np.asarray(face_tile, np.int32))
    engine, task_threads = engine_config(cfg)
    store = CropStore(work)
    rasters: dict[str, str] = {}
    records: list[dict[str, Any]] = []

    def record(phase: str, results: Sequence[TileResult]) -> None:
        records.extend({"phase": phase, **r.to_dict()} for r in results)

    try:
        mesh_urls = {p.tile: store.put(f"{p.name}_mesh", **tile_mesh(atlas, p, size))
                     for p in plans}
        digest = hashlib.sha256()
        for a in (atlas.vertices, atlas.faces, atlas.uvs):
            digest.update(np.ascontiguousarray(a).tobytes())
        mesh_key = digest.hexdigest()
        n_sat = 0
        names = {c.name for c in sat_cameras}
        for i, (cam, img) in enumerate(sat_views()):
            if cam.name not in names:
                raise InputError(None, f"satellite view {cam.name!r} has no camera")
            n_sat += add_view(store, "sat", cam, img, plans, cfg.tile_pad_px, "sat", i) > 0
        if not n_sat:
            raise InputError(None, f"none of the {len(sat_cameras)} satellite cameras sees "
                                   "the mesh; check that cameras and mesh share one world frame")
        n_gains = len(sat_cameras)
        shared = None
        if cfg.fits_gains:
            _, infos, results = run_phase("gains", plans, mesh_urls, store, cfg,
                                          lambda t: paint.OptimiseSettings(steps=0, lr=0.0),
                                          n_gains, None, engine, progress, rasters=rasters)
            record("gains", results)
            shared = paint.fit_gains(np.sum([i["stats"] for i in infos], axis=0))
        windows, infos, results = run_phase(
            "base", plans, mesh_urls, store, cfg,
            lambda t: dataclasses.replace(paint.OptimiseSettings.from_config(
                cfg, cfg.sat_steps, cfg.lr, learn_gain=cfg.learns_gains,
                seed=cfg.seed + TILE_SEED_STRIDE * t), threads=task_threads),
            n_gains, None, engine, progress, rasters=rasters, shared=shared)
        record("base", results)
        tex = assemble(np.zeros((size, size, 3), np.float32), plans, windows, owner)
        tex = paint.fill_holes(tex, owner >= 0)
        gains, biases = _mean_gains(infos)
        losses = np.mean([i["losses"] for i in infos], axis=0).tolist()
        base = paint.OptimiseResult(tex, gains, biases, losses,
                                    float(np.mean([r.summary.get("step_s", 0.0)
                                                   for r in results])),
                                    float(sum(r.seconds for r in results)),
                                    all(r.status == "skipped" for r in results))
        painted = float(sum(r.summary.get("painted", 0) for r in results)) / float(size * size)
        ref = RefineResult(tex.copy(), gains.copy(), biases.copy())
        starts = {p.tile: put_input(i["path"], store.store) for p, i in zip(plans, infos,
                                                                            strict=True)}
        n_pseudo = 0
        for k in range(cfg.refine_iterations):
            stats = RoundTargets()
            chunk = 4 * max(1, cfg.threads)
            phase = f"round{k}"
            bar = logs.progress(total=len(pseudo_cameras), desc=f"refine {k + 1}: restore",
                                unit="view", enabled=progress, leave=False)
            seen = 0
            for part_cams in iter_chunks(list(pseudo_cameras), chunk):
                part = pseudo_views(atlas, part_cams, cfg.threads, work / "pseudo", mesh_key)
                if part:
                    set_targets(ref.texture, part, restorer, cfg, k, views_dir, stats)
                for v in part:
                    seen += 1
                    tile_of = np.where(v.face_id >= 0, pixel_face_tile[np.maximum(v.face_id, 0)],
                                       -1)
                    add_view(store, phase, v.camera, v.target, plans, cfg.tile_pad_px,
                             "pseudo", -1, v.loss_mask, raster_of=v, size=size,
                             pixel_tile=tile_of)
                bar.update(len(part_cams))
                del part
            bar.close()
            n_pseudo = seen
            if views_dir is not None:
                contact_sheet(views_dir / f"round{k}_sheet.png", stats.rows)
            windows, infos, results = run_phase(
                phase, plans, mesh_urls, store, cfg,
                functools.partial(_round_settings, cfg, k, task_threads),
                n_gains, starts, engine, progress, rasters=rasters)
            record(phase, results)
            ref.texture = paint.fill_holes(assemble(ref.texture, plans, windows, owner),
                                           owner >= 0)
            ref.gains, ref.biases = _mean_gains(infos)
            round_losses = np.mean([i["losses"] for i in infos], axis=0).tolist()
            ref.losses.extend(round_losses)
            ref.rounds.append({
                "restore_change": float(np.mean(stats.diffs)) if stats.diffs else 0.0,
                "target_change": float(np.mean(stats.tdiffs)) if stats.tdiffs else 0.0,
                "step_s": float(np.mean([r.summary.get("step_s", 0.0) for r in results])),
                "wall_s": float(sum(r.seconds for r in results)),
                "resumed": all(r.status == "skipped" for r in results),
                "final_loss": round_losses[-1] if round_losses else float("nan")})
            starts = {p.tile: put_input(i["path"], store.store)
                      for p, i in zip(plans, infos, strict=True)}
    finally:
        store.close()
    return TiledResult(base, ref, n_sat, n_pseudo, painted, records, plans_summary(plans))

