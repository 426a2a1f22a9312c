"""Base texture: back-projection of the views onto the UV atlas, then optimisation.

1. :func:`backproject`: every texel's surface point is projected into every view; where the
   view's depth buffer says it is visible, the image colour is added with weight
   ``cos(view angle) ** p``. Texels no view sees (and the atlas gutters) are filled by
   push-pull so that bilinear lookups at chart borders stay sensible.
2. :func:`optimise` (:class:`TextureOptimiser`, its settings one :class:`OptimiseSettings`):
   Adam on the texels (and a per-image colour gain and bias) against the views, loss
   ``a * MSE + b * (1 - SSIM)`` over the pixels that see the mesh. The texture lookup runs
   in Warp under a tape (:func:`o2g_warp.texture.raster.texture_torch`, over each view's
   pixels sorted by texel); the loss and SSIM (kornia) run in PyTorch and hand their image
   gradient back to the tape.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import warp as wp

from o2g_warp import logs, warp_util
from o2g_warp.cameras import PinholeCamera
from o2g_warp.errors import InputError
from o2g_warp.kernels import raster as rk
from o2g_warp.texture import raster
from o2g_warp.texture.checkpoint import Checkpoint
from o2g_warp.texture.config import TextureConfig
from o2g_warp.texture.losses import view_loss

__all__ = ["Atlas", "OptimiseSettings", "PaintView", "TextureOptimiser", "backproject",
           "fill_holes", "load_atlas", "optimise", "prepare_views", "view_loss"]


@dataclass
class Atlas:
    """A mesh with its UV atlas.

    Attributes:
        vertices: (V, 3) float64 world positions, metres (split at UV seams).
        faces: (F, 3) int32 indices into ``vertices`` and ``uvs``.
        uvs: (V, 2) float32 texture coordinates in [0, 1], origin bottom-left.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray

    def __post_init__(self) -> None:
        self.validate()

    def validate(self, source: str | os.PathLike[str] | None = None) -> None:
        """Check shapes, index range and UV range.

        Raises:
            InputError: Naming ``source`` and what is wrong.
        """
        v, f, uv = self.vertices, self.faces, self.uvs
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
            raise InputError(source, f"vertices must have shape (V, 3), V > 0; got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise InputError(source, f"faces must have shape (F, 3), F > 0; got {f.shape}")
        if uv.ndim != 2 or uv.shape != (len(v), 2):
            raise InputError(source, f"uvs must have shape ({len(v)}, 2) (one per vertex); "
                                     f"got {uv.shape}")
        if f.min() < 0 or f.max() >= len(v):
            raise InputError(source, f"face indices outside 0..{len(v) - 1}")
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(uv))):
            raise InputError(source, "vertices or uvs contain NaN or Inf")
        if uv.min() < -1e-4 or uv.max() > 1 + 1e-4:
            raise InputError(source, f"uvs outside [0, 1] (range {uv.min():.3f}..{uv.max():.3f})")

    @property
    def face_normals(self) -> np.ndarray:
        """(F, 3) float32 unit face normals (right-handed winding)."""
        p = self.vertices[self.faces]
        n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
        return n.astype(np.float32)


def load_atlas(path: str | os.PathLike[str]) -> Atlas:
    """Read ``geometry/atlas.npz`` (vertices, faces, uvs; other keys ignored).

    Raises:
        InputError: Missing file, missing keys (e.g. a mesh without UVs) or bad shapes.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "mesh atlas not found (run `o2g geometry` first)")
    try:
        with np.load(p) as z:
            keys = set(z.files)
            missing = [k for k in ("vertices", "faces", "uvs") if k not in keys]
            if missing:
                what = "has no UV coordinates" if missing == ["uvs"] else "lacks"
                raise InputError(p, f"mesh atlas {what} {', '.join(missing)}; "
                                    f"found keys {sorted(keys)}")
            v = np.asarray(z["vertices"], np.float64)
            f = np.asarray(z["faces"], np.int64)
            uv = np.asarray(z["uvs"], np.float32)
    except (OSError, ValueError) as e:
        raise InputError(p, f"not a readable .npz ({e})") from e
    atlas = Atlas.__new__(Atlas)
    atlas.vertices, atlas.faces, atlas.uvs = v, f.astype(np.int32), uv
    atlas.validate(p)
    return atlas


@dataclass
class PaintView:
    """One view with its fixed visibility, ready for the texture loss.

    Attributes:
        name: Image name.
        camera: The camera (already scaled to the image size).
        target: (H, W, 3) float32 image to match (may be replaced between rounds).
        face_id: (H, W) int32 visible face, -1 = nothing.
        uv: (H, W, 2) float32 texture coordinates of the visible surface.
        depth: (H, W) float32 camera depth of the visible surface (0 where empty).
        gain_index: Row of the learnable gain/bias, or -1 for identity colour.
        weight: Loss weight of this view.
        loss_mask: Optional (H, W) bool pixels the loss uses (default: :attr:`mask`).
    """

    name: str
    camera: PinholeCamera
    target: np.ndarray
    face_id: np.ndarray
    uv: np.ndarray
    depth: np.ndarray
    gain_index: int = -1
    weight: float = 1.0
    loss_mask: np.ndarray | None = None
    _wp: dict[str, wp.array] = field(default_factory=dict, repr=False)

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool pixels that see the mesh."""
        return self.face_id >= 0

    @property
    def coverage(self) -> float:
        """Fraction of pixels that see the mesh."""
        return float(self.mask.mean())

    def warp_inputs(self) -> tuple[wp.array, wp.array]:
        """The uv and face-id maps as Warp arrays (created once)."""
        if not self._wp:
            dev = warp_util.device()
            # On the CPU device the Warp arrays share the NumPy memory (no copy).
            share = str(dev).startswith("cpu")
            self.uv = np.ascontiguousarray(self.uv, dtype=np.float32)
            self.face_id = np.ascontiguousarray(self.face_id, dtype=np.int32)
            self._wp["uv"] = wp.array(self.uv, dtype=wp.vec2, device=dev, copy=not share)
            self._wp["fid"] = wp.array(self.face_id, dtype=wp.int32, device=dev, copy=not share)
        return self._wp["uv"], self._wp["fid"]

    def texel_pixels(self, tex_shape: tuple[int, ...]) -> wp.array:
        """(P,) int32 Warp array of the pixels that see the mesh, sorted by texel of an
        (Ht, Wt, ...) texture (:func:`o2g_warp.texture.raster.pixel_list`; created once per
        texture size).
        """
        key = f"pix{tex_shape[0]}x{tex_shape[1]}"
        if key not in self._wp:
            pix = raster.pixel_list(self.face_id, (tex_shape[0], tex_shape[1]), self.uv)
            self._wp[key] = wp.array(pix, dtype=wp.int32, device=warp_util.device())
        return self._wp[key]


MIN_COVERAGE = 1e-4
"""Views that see less than this fraction of their pixels are left out of the loss."""


def prepare_views(atlas: Atlas, cameras: Sequence[PinholeCamera],
                  images: Sequence[np.ndarray | None], threads: int = 2,
                  gain_indices: Sequence[int] | None = None,
                  source: str | os.PathLike[str] | None = None,
                  min_coverage: float = MIN_COVERAGE) -> list[PaintView]:
    """Rasterize the atlas in every camera (two cameras at a time).

    Args:
        atlas: The mesh with UVs.
        cameras: One camera per image; its size must match the image.
        images: (H, W, 3) float32 targets, or ``None`` (pseudo views, filled later).
        threads: Concurrent rasterizations.
        gain_indices: Per view, the row of the learnable gain (-1 = identity); default
            ``range(len(cameras))``.
        source: Name for error messages (e.g. the COLMAP model folder).
        min_coverage: Views seeing less than this fraction of pixels are dropped.

    Returns:
        The views that see the mesh, in input order.

    Raises:
        InputError: Image/camera size mismatch, or no camera sees the mesh.
    """
    if len(cameras) != len(images):
        raise ValueError(f"{len(cameras)} cameras but {len(images)} images")
    gidx = list(range(len(cameras))) if gain_indices is None else list(gain_indices)
    for cam, img in zip(cameras, images, strict=True):
        if img is not None and img.shape[:2] != (cam.height, cam.width):
            raise InputError(source, f"image {cam.name!r} is {img.shape[1]}x{img.shape[0]} "
                                     f"but its camera is {cam.width}x{cam.height}")

    def one(i: int) -> PaintView:
        cam = cameras[i]
        r = raster.rasterize(atlas.vertices, atlas.faces, cam, threads=1)
        uv = raster.interpolate(atlas.uvs, atlas.faces, r)
        img = images[i]
        tgt = np.zeros((cam.height, cam.width, 3), np.float32) if img is None else img
        return PaintView(cam.name, cam, np.asarray(tgt, np.float32), r.face_id, uv, r.depth,
                         gidx[i])

    warp_util.init()
    with ThreadPoolExecutor(max(1, threads)) as ex:
        views = list(ex.map(one, range(len(cameras))))
    kept = [v for v in views if v.coverage >= min_coverage]
    if not kept:
        names = ", ".join(c.name for c in cameras[:5])
        raise InputError(source, f"none of the {len(cameras)} cameras ({names}"
                                 f"{', ...' if len(cameras) > 5 else ''}) sees the mesh; "
                                 "check that cameras and mesh share one world frame")
    return kept


def fill_holes(texture: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Push-pull fill: texels with ``valid == False`` get colours from coarser averages.

    Args:
        texture: (H, W, C) float32.
        valid: (H, W) bool texels holding a colour.

    Returns:
        (H, W, C) float32; valid texels unchanged.
    """
    if valid.all():
        return texture.copy()
    if not valid.any():
        return np.full_like(texture, 0.5)
    pyr: list[tuple[np.ndarray, np.ndarray]] = []
    c = texture * valid[..., None]
    w = valid.astype(np.float32)
    while True:
        pyr.append((c, w))
        h, wd = w.shape
        if h == 1 and wd == 1:
            break
        ph, pw = h + (h % 2), wd + (wd % 2)
        c2 = np.zeros((ph, pw, c.shape[2]), np.float32)
        w2 = np.zeros((ph, pw), np.float32)
        c2[:h, :wd], w2[:h, :wd] = c, w
        c = c2.reshape(ph // 2, 2, pw // 2, 2, -1).sum(axis=(1, 3))
        w = w2.reshape(ph // 2, 2, pw // 2, 2).sum(axis=(1, 3))
    c, w = pyr[-1]
    filled = c / np.maximum(w, 1e-12)[..., None]
    for c, w in reversed(pyr[:-1]):
        h, wd = w.shape
        up = np.repeat(np.repeat(filled, 2, axis=0), 2, axis=1)[:h, :wd]
        mean = c / np.maximum(w, 1e-12)[..., None]
        filled = np.where((w > 0)[..., None], mean, up).astype(np.float32)
    return np.where(valid[..., None], texture, filled).astype(np.float32)


def backproject(atlas: Atlas, views: Sequence[PaintView], size: int, power: float = 2.0,
                min_cos: float = 0.05, tol_px: float = 2.0,
                gains: np.ndarray | None = None, biases: np.ndarray | None = None,
                threads: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Visibility-aware, view-angle-weighted back-projection of the views onto the atlas.

    Each view is painted by ``threads`` launches over bands of texel rows at once (each
    texel belongs to one band, so the sums are those of one launch).

    Args:
        atlas: Mesh with UVs.
        views: Views with images and rasterized depth.
        size: Texture side length (texels).
        power: Weight exponent of the view-angle cosine.
        min_cos: Views at a cosine below this do not paint.
        tol_px: Depth-test tolerance in pixel footprints.
        gains: Optional (N, 3) per gain index; colours are divided by it before painting.
        biases: Optional (N, 3) subtracted before the division.
        threads: Row bands painted at once (one core each).

    Returns:
        texture: (size, size, 3) float32 in [0, 1], holes filled.
        weight: (size, size) float32 summed weights (0 = no view painted the texel).
    """
    warp_util.init()
    dev = warp_util.device()
    ur = raster.rasterize_uv(atlas.uvs, atlas.faces, size)
    pos = raster.interpolate(atlas.vertices, atlas.faces, ur)
    nrm = np.zeros((size, size, 3), np.float32)
    hit = ur.face_id >= 0
    nrm[hit] = atlas.face_normals[ur.face_id[hit]]
    pos_w = wp.array(pos, dtype=wp.vec3, device=dev)
    nrm_w = wp.array(nrm, dtype=wp.vec3, device=dev)
    tf_w = wp.array(ur.face_id, dtype=wp.int32, device=dev)
    acc = wp.zeros((size, size), dtype=wp.vec3, device=dev)
    wsum = wp.zeros((size, size), dtype=float, device=dev)
    bands = np.linspace(0, size, max(1, min(threads, size)) + 1).round().astype(int)
    with ThreadPoolExecutor(len(bands) - 1) as ex:
        for v in views:
            img = v.target
            if v.gain_index >= 0 and gains is not None and biases is not None:
                img = (img - biases[v.gain_index]) / np.maximum(gains[v.gain_index], 1e-3)
            args = [raster.camera_struct(v.camera), pos_w, nrm_w, tf_w,
                    wp.array(np.ascontiguousarray(img, np.float32), dtype=wp.vec3, device=dev),
                    wp.array(v.face_id, dtype=wp.int32, device=dev),
                    wp.array(v.depth, dtype=float, device=dev),
                    float(min_cos), float(power), float(tol_px)]

            def band(k: int, args: list[object] = args) -> None:
                r0, r1 = int(bands[k]), int(bands[k + 1])
                wp.launch(rk.backproject, dim=(r1 - r0, size), inputs=[*args, r0, acc, wsum],
                          device=dev)

            list(ex.map(band, range(len(bands) - 1)))
    weight = wsum.numpy()
    tex = acc.numpy() / np.maximum(weight, 1e-12)[..., None]
    tex = fill_holes(np.clip(tex, 0.0, 1.0).astype(np.float32), weight > 0)
    return tex, weight


@dataclass
class OptimiseResult:
    """Outcome of :func:`optimise`.

    Attributes:
        texture: (S, S, 3) float32 in [0, 1].
        gains: (N, 3) per-image gains.
        biases: (N, 3) per-image biases.
        losses: Mean loss per step.
        step_s: Mean wall time per step (s).
        wall_s: Wall time of the whole optimisation (s), over all parts when it was
            resumed from a checkpoint.
        resumed: Whether it started from a checkpoint.
    """

    texture: np.ndarray
    gains: np.ndarray
    biases: np.ndarray
    losses: list[float]
    step_s: float
    wall_s: float = 0.0
    resumed: bool = False


def _adam(groups: list[dict[str, object]]) -> torch.optim.Adam:
    """Adam over parameter groups; the fused CPU kernel (one pass over the texels, about a
    third of the element-wise implementation's time at 1024^2 x 3) where torch has it.
    """
    try:
        return torch.optim.Adam(groups, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(groups)


@dataclass(frozen=True)
class OptimiseSettings:
    """Settings of one texture optimisation (:class:`TextureOptimiser`).

    Attributes:
        steps: Number of Adam steps.
        lr: Texel learning rate (colour units per step).
        learn_gain: Optimise the per-image gain and bias.
        gain_lr: Their learning rate.
        gain_reg: Weight of ``|gain - 1|^2 + |bias|^2`` (removes the texture/gain ambiguity).
        views_per_step: Views whose losses are summed per step.
        mse_weight: Weight of the masked MSE term (:func:`view_loss`).
        ssim_weight: Weight of the ``1 - SSIM`` term (:func:`view_loss`).
        ssim_window: SSIM Gaussian window size (pixels, odd).
        ssim_crop: Side of the random window (centred on a pixel that sees the mesh) the
            SSIM term uses per view and step; 0 = whole image.
        threads: Worker threads (one view each at a time, one torch thread each).
        seed: Seed of the view order and the SSIM windows.
    """

    steps: int
    lr: float = 0.01
    learn_gain: bool = True
    gain_lr: float = 0.002
    gain_reg: float = 0.01
    views_per_step: int = 2
    mse_weight: float = 1.0
    ssim_weight: float = 0.2
    ssim_window: int = 11
    ssim_crop: int = 256
    threads: int = 2
    seed: int = 0

    @classmethod
    def from_config(cls, cfg: TextureConfig, steps: int, lr: float, learn_gain: bool,
                    seed: int, ssim_weight: float | None = None) -> OptimiseSettings:
        """The settings of one phase of the stage: ``cfg``'s loss, gain and view settings
        with the phase's own step count, texel learning rate, gain learning and seed (and
        SSIM weight, when given).
        """
        return cls(steps=steps, lr=lr, learn_gain=learn_gain, gain_lr=cfg.gain_lr,
                   gain_reg=cfg.gain_reg, views_per_step=cfg.views_per_step,
                   mse_weight=cfg.mse_weight,
                   ssim_weight=cfg.ssim_weight if ssim_weight is None else ssim_weight,
                   ssim_window=cfg.ssim_window, ssim_crop=cfg.ssim_crop, threads=cfg.threads,
                   seed=seed)


Crop = tuple[int, int, int, int] | None
"""``(y0, x0, height, width)`` of the SSIM window of one view and step, or None (whole view)."""


class TextureOptimiser:
    """Adam on the texels (and a per-image colour gain and bias) against the views.

    Each step draws ``views_per_step`` views (a fresh shuffle per epoch), computes each
    view's loss and gradient in one of ``threads`` worker threads (the Warp launches and
    torch kernels release the GIL; each worker uses one torch thread), sums the weighted
    gradients and takes one (fused) Adam step; texels are clamped to [0, 1].

    Args:
        settings: The optimisation's settings.
        texture: (S, S, 3) float32 start texture.
        views: Views with targets; ``gain_index`` -1 means identity colour.
        gains: (N, 3) start gains (default ones) for N = max gain index + 1.
        biases: (N, 3) start biases (default zeros).
        checkpoint: Save the whole state there every ``checkpoint.every_s`` seconds, and
            start from it when it exists with the same key (the result is then the same
            as an uninterrupted run's).
    """

    def __init__(self, settings: OptimiseSettings, texture: np.ndarray,
                 views: Sequence[PaintView], gains: np.ndarray | None = None,
                 biases: np.ndarray | None = None, checkpoint: Checkpoint | None = None) -> None:
        s = self.settings = settings
        self.views = views
        self.checkpoint = checkpoint
        n_gain = max([v.gain_index for v in views] + [-1]) + 1
        g0 = np.ones((max(n_gain, 1), 3), np.float32) if gains is None else gains
        b0 = np.zeros((max(n_gain, 1), 3), np.float32) if biases is None else biases
        self.tex = torch.tensor(texture, dtype=torch.float32, requires_grad=True)
        self.gain = torch.tensor(g0, dtype=torch.float32,
                                 requires_grad=s.learn_gain and n_gain > 0)
        self.bias = torch.tensor(b0, dtype=torch.float32,
                                 requires_grad=s.learn_gain and n_gain > 0)
        self.ident_g, self.ident_b = torch.ones(1, 3), torch.zeros(1, 3)
        groups = [{"params": [self.tex], "lr": s.lr}]
        if self.gain.requires_grad:
            groups.append({"params": [self.gain, self.bias], "lr": s.gain_lr})
        self.opt = _adam(groups)
        self.rng = np.random.default_rng(s.seed)
        masks = [v.mask if v.loss_mask is None else v.loss_mask & v.mask for v in views]
        # Masks stay bool (1 byte per pixel) and become float per use: at paper size the
        # float copies of all views' masks would hold about 1 GB.
        self.cached = [(torch.from_numpy(np.ascontiguousarray(v.target, np.float32)),
                        torch.from_numpy(np.ascontiguousarray(m)))
                       for v, m in zip(views, masks, strict=True)]
        hit_pixels = [np.nonzero(m[::8, ::8]) for m in masks]
        self.hit_pixels = [(ys * 8, xs * 8) for ys, xs in hit_pixels]
        self.order: list[int] = []
        self.losses: list[float] = []
        self.start, self.prior_s = 0, 0.0
        if checkpoint is not None:
            state = checkpoint.load([self.tex, self.gain, self.bias], self.opt, self.rng)
            if state is not None:
                self.start, self.order, self.losses, self.prior_s = state
        # The texture gradient of the views of one step lands in ``nbuf`` texture-sized
        # buffers (the first is ``tex.grad``), one per worker, each filled by its share of
        # the views in a fixed order: no texture-sized allocation per view, and a
        # deterministic sum.
        self.nbuf = max(1, min(s.threads, s.views_per_step, len(views)))
        self.tex.grad = torch.zeros_like(self.tex)
        self.bufs = [self.tex.grad] + [torch.zeros_like(self.tex) for _ in range(self.nbuf - 1)]

    def _pick_crop(self, i: int) -> Crop:
        """The SSIM window of view ``i`` for this step (draws from the seeded generator)."""
        v = self.views[i]
        crop = self.settings.ssim_crop
        h, w = v.face_id.shape
        if crop <= 0 or (h <= crop and w <= crop):
            return None
        ys, xs = self.hit_pixels[i]
        k = int(self.rng.integers(len(ys))) if len(ys) else 0
        ch, cw = min(crop, h), min(crop, w)
        cy = int(ys[k]) if len(ys) else h // 2
        cx = int(xs[k]) if len(xs) else w // 2
        y0 = min(max(cy - ch // 2, 0), h - ch)
        x0 = min(max(cx - cw // 2, 0), w - cw)
        return (y0, x0, ch, cw)

    def _grads_of(self, jobs: list[tuple[int, Crop]], buf: torch.Tensor
                  ) -> list[tuple[float, list[torch.Tensor | None]]]:
        """Loss of each ``(view, crop)`` job; the texture gradient is added into ``buf``,
        the gain and bias gradients are returned with the loss.
        """
        s = self.settings
        tex, gain, bias = self.tex, self.gain, self.bias
        out: list[tuple[float, list[torch.Tensor | None]]] = []
        for i, crop in jobs:
            v = self.views[i]
            uv_w, fid_w = v.warp_inputs()
            pix = v.texel_pixels(tex.shape)
            if v.gain_index >= 0:
                pred = raster.texture_torch(tex, gain, bias, v.gain_index, uv_w, fid_w, buf, pix)
            else:
                pred = raster.texture_torch(tex, self.ident_g, self.ident_b, 0, uv_w, fid_w, buf,
                                            pix)
            tgt, mb = self.cached[i]
            m = mb.to(torch.float32)
            loss = v.weight * view_loss(pred, tgt, m, s.mse_weight, s.ssim_weight, s.ssim_window,
                                        crop)
            wrt = [tex] + ([gain, bias] if gain.requires_grad else [])
            # The texture's gradient is ``buf`` itself (the lookup's adjoint adds into it);
            # only the gain and bias gradients are taken from the result.
            gr = torch.autograd.grad(loss, wrt, allow_unused=True)
            out.append((float(loss.detach()), list(gr[1:])))
        return out

    def _update(self, shares: list[list[tuple[float, list[torch.Tensor | None]]]],
                n_jobs: int) -> float:
        """Sum the workers' gradients, take the Adam step and clamp; returns the summed loss.

        The texture-sized element-wise work (gradient sum, Adam, clamp, clearing) is
        memory-bound; the workers are idle now, so torch takes all the threads.
        """
        s = self.settings
        tex, gain, bias = self.tex, self.gain, self.bias
        assert tex.grad is not None
        torch.set_num_threads(max(1, s.threads))
        try:
            for b in self.bufs[1:]:
                tex.grad.add_(b)
                b.zero_()
            for p in (gain, bias):
                if p.grad is not None:
                    p.grad.zero_()
            total = 0.0
            small = [gain, bias] if gain.requires_grad else []
            for loss_v, gr in (shares[j % self.nbuf][j // self.nbuf] for j in range(n_jobs)):
                total += loss_v
                for p, g in zip(small, gr, strict=True):
                    if g is not None:
                        if p.grad is None:
                            p.grad = g.clone()
                        else:
                            p.grad.add_(g)
            if gain.requires_grad and s.gain_reg > 0:
                reg = s.gain_reg * (((gain - 1.0) ** 2).mean() + (bias ** 2).mean())
                reg.backward()
            self.opt.step()
            with torch.no_grad():
                tex.clamp_(0.0, 1.0)
                if gain.requires_grad:
                    gain.clamp_(0.2, 5.0)
            tex.grad.zero_()
        finally:
            torch.set_num_threads(1)
        return total

    def run(self, desc: str = "texture", progress: bool = True,
            callback: Callable[[int, float], None] | None = None) -> OptimiseResult:
        """Take the remaining steps (all of them unless resumed from the checkpoint).

        Args:
            desc: Progress-bar label.
            progress: Show a progress bar (stderr).
            callback: Called as ``callback(step, loss)`` after each step.

        Returns:
            The :class:`OptimiseResult`.
        """
        import time

        s, views, checkpoint = self.settings, self.views, self.checkpoint
        steps, start = s.steps, self.start
        # One torch thread per worker while the views' gradients run, so that ``threads`` is
        # the number of cores the step uses.
        old_threads = torch.get_num_threads()
        torch.set_num_threads(1)
        t0 = t_saved = time.perf_counter()
        try:
            with ThreadPoolExecutor(max(1, s.threads)) as ex:
                bar = logs.progress(range(start, steps), desc=desc, unit="step",
                                    enabled=progress, leave=False, initial=start, total=steps)
                for step in bar:
                    batch = []
                    for _ in range(min(s.views_per_step, len(views))):
                        if not self.order:
                            self.order = list(self.rng.permutation(len(views)))
                        batch.append(self.order.pop())
                    jobs = [(i, self._pick_crop(i)) for i in batch]
                    shares = list(ex.map(self._grads_of,
                                         [jobs[b::self.nbuf] for b in range(self.nbuf)],
                                         self.bufs))
                    total = self._update(shares, len(jobs))
                    self.losses.append(total / max(len(batch), 1))
                    if progress and step % 10 == 0:
                        bar.set_postfix(loss=f"{self.losses[-1]:.4f}")
                    if (checkpoint is not None and step + 1 < steps
                            and time.perf_counter() - t_saved >= checkpoint.every_s):
                        checkpoint.save(step + 1, [self.tex, self.gain, self.bias], self.opt,
                                        self.rng, self.order, self.losses,
                                        self.prior_s + time.perf_counter() - t0)
                        t_saved = time.perf_counter()
                    if callback is not None:
                        callback(step, self.losses[-1])
        finally:
            torch.set_num_threads(old_threads)
        run_s = time.perf_counter() - t0
        return OptimiseResult(self.tex.detach().numpy().copy(),
                              self.gain.detach().numpy().copy(),
                              self.bias.detach().numpy().copy(), self.losses,
                              run_s / max(steps - start, 1), self.prior_s + run_s, start > 0)


def optimise(texture: np.ndarray, views: Sequence[PaintView], settings: OptimiseSettings,
             gains: np.ndarray | None = None, biases: np.ndarray | None = None,
             desc: str = "texture", progress: bool = True,
             callback: Callable[[int, float], None] | None = None,
             checkpoint: Checkpoint | None = None) -> OptimiseResult:
    """Optimise the texture (and per-image gain/bias) against the views with Adam.

    :class:`TextureOptimiser` built and run in one call; the arguments are theirs.

    Returns:
        The :class:`OptimiseResult`.
    """
    return TextureOptimiser(settings, texture, views, gains, biases, checkpoint).run(
        desc, progress, callback)


def render_view(texture: np.ndarray, view: PaintView, gain: np.ndarray | None = None,
                bias: np.ndarray | None = None) -> np.ndarray:
    """Render one prepared view with ``texture`` (identity colour unless given).

    Returns:
        (H, W, 3) float32 image; 0 where the mesh is not seen.
    """
    uv_w, fid_w = view.warp_inputs()
    g = torch.ones(1, 3) if gain is None else torch.as_tensor(gain, dtype=torch.float32).view(1, 3)
    b = torch.zeros(1, 3) if bias is None else torch.as_tensor(bias, dtype=torch.float32).view(1, 3)
    with torch.no_grad():
        out = raster.texture_torch(torch.from_numpy(np.ascontiguousarray(texture, np.float32)),
                                   g, b, 0, uv_w, fid_w, pixels=view.texel_pixels(texture.shape))
    return out.numpy()


def gain_stats(texture: np.ndarray, views: Sequence[PaintView], n_gains: int
               ) -> np.ndarray:
    """Sums for a least-squares fit of each satellite image on a texture,
    ``image ~ gain * render + bias`` per channel, over the pixels that see the mesh.

    Args:
        texture: (S, S, 3) float32 texture the views are rendered with.
        views: Prepared views (those with ``gain_index`` < 0 are left out).
        n_gains: Gain rows.

    Returns:
        (n_gains, 3, 5) float64: pixel count and the sums of x, y, x^2 and x y (x the
        render, y the image); sums over tiles add up.
    """
    out = np.zeros((n_gains, 3, 5), np.float64)
    for v in views:
        if v.gain_index < 0:
            continue
        m = v.mask if v.loss_mask is None else v.mask & v.loss_mask
        x = render_view(texture, v)[m].astype(np.float64)
        y = np.asarray(v.target, np.float64)[m]
        out[v.gain_index] += np.stack([np.full(3, float(len(x))), x.sum(0), y.sum(0),
                                       (x * x).sum(0), (x * y).sum(0)], axis=-1)
    return out


def fit_gains(stats: np.ndarray, min_pixels: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Per image and channel the least-squares gain and bias of :func:`gain_stats` sums.

    Args:
        stats: (N, 3, 5) summed over tiles.
        min_pixels: Images seen by fewer pixels keep gain 1 and bias 0.

    Returns:
        gains, biases: (N, 3) float32; the gains clamped to the optimiser's [0.2, 5].
    """
    n, sx, sy, sxx, sxy = np.moveaxis(stats, -1, 0)
    ok = n >= min_pixels
    nn = np.maximum(n, 1.0)
    var = sxx / nn - (sx / nn) ** 2
    cov = sxy / nn - (sx / nn) * (sy / nn)
    ok &= var > 1e-8
    g = np.where(ok, cov / np.where(ok, var, 1.0), 1.0)
    g = np.clip(g, 0.2, 5.0)
    b = np.where(ok, (sy - g * sx) / nn, 0.0)
    return g.astype(np.float32), b.astype(np.float32)


def psnr(img: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None) -> float:
    """PSNR in dB of ``img`` against ``ref`` (values in [0, 1]), over ``mask`` if given."""
    d = (np.asarray(img, np.float64) - np.asarray(ref, np.float64)) ** 2
    mse = float(d[mask].mean()) if mask is not None else float(d.mean())
    return math.inf if mse == 0 else -10.0 * math.log10(mse)
