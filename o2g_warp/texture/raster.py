"""Small rasterization API over :mod:`o2g_warp.kernels.raster`: rasterize, interpolate, texture.

In the spirit of nvdiffrast's three ops. :func:`rasterize` resolves visibility (face id,
perspective-correct barycentrics, depth) once for a fixed mesh and camera;
:func:`interpolate` blends per-vertex attributes; :func:`texture` and
:func:`texture_torch` do the bilinear lookup. Only the texture lookup is differentiable:
:func:`texture_torch` records the lookup's hand-written adjoint kernel on a ``wp.Tape`` inside
a ``torch.autograd.Function`` so that a loss computed in PyTorch (MSE, SSIM) sends its image
gradient back through the tape to the texels and to the per-view gain and bias.

Conventions: pixel centres at integer + 0.5 (OpenCV/COLMAP), ``uv = (0, 0)`` at the
bottom-left corner of the texture image (OBJ, and glTF after its v flip).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import warp as wp

from o2g_warp import warp_util
from o2g_warp.cameras import PinholeCamera
from o2g_warp.kernels import raster as rk

__all__ = ["Rasterized", "camera_struct", "interpolate", "pixel_list", "rasterize",
           "rasterize_projected", "rasterize_uv", "texture", "texture_torch"]

_TIE_REL = 1e-6


@dataclass
class Rasterized:
    """Visibility of one view.

    Attributes:
        face_id: (H, W) int32 index of the visible face, -1 where nothing is hit.
        bary: (H, W, 3) float32 perspective-correct barycentrics of that face (0 if empty).
        depth: (H, W) float32 camera z of the visible surface in metres (0 if empty).
    """

    face_id: np.ndarray
    bary: np.ndarray
    depth: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool: pixels that see the mesh."""
        return self.face_id >= 0

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return self.face_id.shape  # type: ignore[return-value]


def camera_struct(camera: PinholeCamera) -> Any:
    """The camera as the kernels' float32 :class:`~o2g_warp.kernels.raster.Camera` struct."""
    c = rk.Camera()
    c.R = wp.mat33(*camera.R.astype(np.float32).ravel())
    c.t = wp.vec3(*camera.t.astype(np.float32))
    c.center = wp.vec3(*camera.center.astype(np.float32))
    c.fx, c.fy = float(camera.K[0, 0]), float(camera.K[1, 1])
    c.cx, c.cy, c.skew = float(camera.K[0, 2]), float(camera.K[1, 2]), float(camera.K[0, 1])
    c.width, c.height = int(camera.width), int(camera.height)
    return c


def _faces_wp(faces: np.ndarray) -> wp.array:
    f = np.ascontiguousarray(faces, dtype=np.int32)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {f.shape}")
    return wp.array(f, dtype=wp.vec3i, device=warp_util.device())


def project_vertices(vertices: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """Project world vertices to screen space.

    Args:
        vertices: (V, 3) world points, metres.
        camera: The camera.

    Returns:
        (V, 3) float32 ``(px, py, z)``: pixel coordinates and camera depth in metres
        (z <= 0 behind the camera, then px = py = 0).
    """
    dev = warp_util.device()
    v = np.ascontiguousarray(vertices, dtype=np.float32)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {v.shape}")
    vw = wp.array(v, dtype=wp.vec3, device=dev)
    out = wp.empty(len(v), dtype=wp.vec3, device=dev)
    wp.launch(rk.project_vertices, dim=len(v), inputs=[camera_struct(camera), vw, out],
              device=dev)
    return out.numpy()


def rasterize_projected(proj: np.ndarray, faces: np.ndarray, height: int, width: int,
                        near: float = 1e-3, threads: int = 2) -> Rasterized:
    """Rasterize triangles given in screen space.

    Args:
        proj: (V, 3) float32 ``(px, py, z)``; z is the depth used for visibility and
            perspective correction (pass 1 everywhere for an orthographic/UV raster).
        faces: (F, 3) int vertex indices.
        height: Image height (pixels).
        width: Image width (pixels).
        near: Faces with a vertex at ``z <= near`` are dropped (no clipping).
        threads: Row bands rasterized concurrently (each launch uses one core).

    Returns:
        The :class:`Rasterized` visibility.
    """
    warp_util.init()
    dev = warp_util.device()
    pw = wp.array(np.ascontiguousarray(proj, dtype=np.float32), dtype=wp.vec3, device=dev)
    fw = _faces_wp(faces)
    depth = wp.full((height, width), rk.FAR, dtype=float, device=dev)
    face_id = wp.full((height, width), rk.NO_FACE, dtype=wp.int32, device=dev)
    bary = wp.empty((height, width), dtype=wp.vec3, device=dev)
    nf = fw.shape[0]
    if nf:
        bands = max(1, min(int(threads), height))
        edges = np.linspace(0, height, bands + 1).round().astype(int)

        def band(i: int) -> None:
            lo, hi = int(edges[i]), int(edges[i + 1])
            wp.launch(rk.raster_depth, dim=nf, inputs=[pw, fw, near, lo, hi, depth], device=dev)
            wp.launch(rk.raster_face, dim=nf,
                      inputs=[pw, fw, near, lo, hi, _TIE_REL, depth, face_id], device=dev)

        if bands == 1:
            band(0)
        else:
            with ThreadPoolExecutor(bands) as ex:
                list(ex.map(band, range(bands)))
    wp.launch(rk.raster_bary, dim=(height, width), inputs=[pw, fw, face_id, bary, depth],
              device=dev)
    return Rasterized(face_id.numpy(), bary.numpy(), depth.numpy())


def rasterize(vertices: np.ndarray, faces: np.ndarray, camera: PinholeCamera,
              near: float = 1e-3, threads: int = 2) -> Rasterized:
    """Rasterize a mesh seen by a pinhole camera (depth-buffer visibility).

    Args:
        vertices: (V, 3) world vertices, metres.
        faces: (F, 3) int vertex indices.
        camera: The camera (image size from ``camera.width``/``height``).
        near: Near distance in metres; faces with a vertex closer are dropped.
        threads: Row bands rasterized concurrently.

    Returns:
        The :class:`Rasterized` visibility, (H, W) = (camera.height, camera.width).
    """
    proj = project_vertices(vertices, camera)
    return rasterize_projected(proj, faces, camera.height, camera.width, near, threads)


def rasterize_uv(uvs: np.ndarray, faces: np.ndarray, size: int, threads: int = 2) -> Rasterized:
    """Rasterize the UV layout into the texture grid (which face covers each texel).

    Args:
        uvs: (V, 2) texture coordinates in [0, 1], origin bottom-left.
        faces: (F, 3) int indices into ``uvs``.
        size: Texture side length (texels).
        threads: Row bands rasterized concurrently.

    Returns:
        :class:`Rasterized` of shape (size, size); ``bary`` are affine in uv.
    """
    uv = np.asarray(uvs, dtype=np.float64)
    proj = np.stack([uv[:, 0] * size, (1.0 - uv[:, 1]) * size, np.ones(len(uv))], axis=1)
    return rasterize_projected(proj.astype(np.float32), faces, size, size, near=0.5,
                               threads=threads)


def interpolate(attr: np.ndarray, faces: np.ndarray, rast: Rasterized) -> np.ndarray:
    """Blend per-vertex attributes with the rasterized barycentrics.

    Args:
        attr: (V, C) per-vertex values (uv, normals, positions...).
        faces: (F, 3) the faces used for ``rast``.
        rast: Output of :func:`rasterize`.

    Returns:
        (H, W, C) float32; 0 where no face is visible.
    """
    warp_util.init()
    dev = warp_util.device()
    a = np.ascontiguousarray(attr, dtype=np.float32)
    if a.ndim == 1:
        a = a[:, None]
    h, w = rast.shape
    out = wp.empty((h, w, a.shape[1]), dtype=float, device=dev)
    wp.launch(rk.interpolate_attr, dim=(h, w, a.shape[1]),
              inputs=[wp.array(a, dtype=float, device=dev), _faces_wp(faces),
                      wp.array(rast.face_id, dtype=wp.int32, device=dev),
                      wp.array(rast.bary, dtype=wp.vec3, device=dev), out], device=dev)
    return out.numpy()


def texture(tex: np.ndarray, uv: np.ndarray, face_id: np.ndarray,
            gain: np.ndarray | None = None, bias: np.ndarray | None = None) -> np.ndarray:
    """Bilinear texture lookup (forward only).

    Args:
        tex: (Ht, Wt, 3) float32 texture, row 0 at the top (v = 1).
        uv: (H, W, 2) texture coordinates per pixel.
        face_id: (H, W) int32; pixels with -1 get 0.
        gain: Optional (3,) colour gain applied after the lookup.
        bias: Optional (3,) colour bias added after the gain.

    Returns:
        (H, W, 3) float32 colours.
    """
    t = torch.from_numpy(np.ascontiguousarray(tex, dtype=np.float32))
    g = torch.ones(1, 3) if gain is None else torch.as_tensor(gain, dtype=torch.float32).view(1, 3)
    b = torch.zeros(1, 3) if bias is None else torch.as_tensor(bias, dtype=torch.float32).view(1, 3)
    with torch.no_grad():
        out = texture_torch(t, g, b, 0, uv, face_id)
    return out.numpy()


def pixel_list(face_id: np.ndarray, tex_shape: tuple[int, int] | None = None,
               uv: np.ndarray | None = None) -> np.ndarray:
    """Flat indices ``y * W + x`` of the pixels that see a face, for the texture kernels.

    Args:
        face_id: (H, W) int32 face ids, -1 = empty.
        tex_shape: With ``uv``: sort the pixels by the texel of their first bilinear tap in
            an (Ht, Wt) texture, so that the texture reads and the gradient scatter run
            along memory (about 3x faster at 8192^2 than image order).
        uv: (H, W, 2) texture coordinates, needed for the sort.

    Returns:
        (P,) int32.
    """
    pix = np.flatnonzero(np.asarray(face_id).ravel() >= 0)
    if tex_shape is not None and uv is not None and len(pix):
        ht, wt = tex_shape
        q = np.asarray(uv, np.float32).reshape(-1, 2)[pix]
        x0 = np.clip(np.floor(q[:, 0] * np.float32(wt) - np.float32(0.5)), 0, wt - 1)
        y0 = np.clip(np.floor((np.float32(1) - q[:, 1]) * np.float32(ht) - np.float32(0.5)),
                     0, ht - 1)
        pix = pix[np.argsort(y0.astype(np.int64) * wt + x0.astype(np.int64), kind="stable")]
    return pix.astype(np.int32)


class _TextureFn(torch.autograd.Function):
    """Texture lookup; its backward runs the hand-written adjoint kernel through a
    ``wp.Tape`` (recorded with ``Tape.record_func``).
    """

    @staticmethod
    def forward(ctx: Any, tex: torch.Tensor, gain: torch.Tensor, bias: torch.Tensor,
                view: int, uv_w: wp.array, pix_w: wp.array,
                tex_grad: torch.Tensor | None) -> torch.Tensor:
        dev = warp_util.device()
        h, w = uv_w.shape
        need_grad = any(ctx.needs_input_grad[:3])
        tex_d, gain_d, bias_d = tex.detach(), gain.detach(), bias.detach()
        if need_grad:
            grads = (torch.zeros_like(tex_d) if tex_grad is None else tex_grad,
                     torch.zeros_like(gain_d), torch.zeros_like(bias_d))
            tw = wp.from_torch(tex_d, dtype=wp.vec3, requires_grad=True, grad=grads[0])
            gw = wp.from_torch(gain_d, dtype=wp.vec3, requires_grad=True, grad=grads[1])
            bw = wp.from_torch(bias_d, dtype=wp.vec3, requires_grad=True, grad=grads[2])
        else:
            tw = wp.from_torch(tex_d, dtype=wp.vec3)
            gw = wp.from_torch(gain_d, dtype=wp.vec3)
            bw = wp.from_torch(bias_d, dtype=wp.vec3)
        out = wp.zeros((h, w), dtype=wp.vec3, device=dev, requires_grad=need_grad)
        wp.launch(rk.sample_texture, dim=pix_w.shape[0],
                  inputs=[tw, uv_w, pix_w, gw, bw, int(view)], outputs=[out], device=dev,
                  record_tape=False)
        if need_grad:
            # Warp allows one active ``with tape`` per process; views run in worker threads,
            # so each records on its own tape explicitly.
            tape = wp.Tape()

            def adjoint() -> None:
                wp.launch(rk.sample_texture_backward, dim=pix_w.shape[0],
                          inputs=[tw, uv_w, pix_w, gw, int(view), out.grad],
                          outputs=[tw.grad, gw.grad, bw.grad], device=dev, record_tape=False)

            tape.record_func(adjoint, [tw, gw, bw])
            ctx.tape, ctx.out, ctx.grads = tape, out, grads
            ctx.keep = (tw, gw, bw, uv_w, pix_w, tex_d, gain_d, bias_d)
        return wp.to_torch(out).clone()

    @staticmethod
    def backward(ctx: Any, grad_out: torch.Tensor) -> tuple[Any, ...]:
        g = wp.from_torch(grad_out.contiguous(), dtype=wp.vec3)
        ctx.tape.backward(grads={ctx.out: g})
        tex_g, gain_g, bias_g = ctx.grads
        # Drop the tape without Tape.reset(): that would zero the gradients handed back.
        ctx.tape = ctx.out = ctx.keep = None
        return tex_g, gain_g, bias_g, None, None, None, None


def texture_torch(tex: torch.Tensor, gain: torch.Tensor, bias: torch.Tensor, view: int,
                  uv: np.ndarray | wp.array, face_id: np.ndarray | wp.array,
                  tex_grad: torch.Tensor | None = None,
                  pixels: np.ndarray | wp.array | None = None) -> torch.Tensor:
    """Differentiable bilinear lookup with per-view colour: ``gain[view] * tex(uv) + bias[view]``.

    Args:
        tex: (Ht, Wt, 3) float32 texture (CPU tensor; may require grad).
        gain: (N, 3) per-view gains.
        bias: (N, 3) per-view biases.
        view: Row of ``gain``/``bias`` to use.
        uv: (H, W, 2) texture coordinates (NumPy or a Warp ``vec2`` array).
        face_id: (H, W) int32 face ids, -1 = empty (NumPy or Warp array); not read when
            ``pixels`` is given.
        tex_grad: Optional (Ht, Wt, 3) float32 contiguous buffer the texture gradient is
            added into (and handed back as the gradient) instead of a fresh zeroed tensor:
            an optimiser that keeps one per worker saves allocating and page-faulting a
            texture-sized array per view (800 MB at 8192^2). The caller zeroes it.
        pixels: Optional (P,) int32 :func:`pixel_list` of the pixels that see a face (the
            texel-sorted list of a prepared view); default: computed from ``face_id``.

    Returns:
        (H, W, 3) float32 image; 0 at empty pixels.
    """
    warp_util.init()
    dev = warp_util.device()
    if tex.ndim != 3 or tex.shape[2] != 3:
        raise ValueError(f"texture must have shape (Ht, Wt, 3), got {tuple(tex.shape)}")
    if tex_grad is not None and (tex_grad.shape != tex.shape or tex_grad.dtype != torch.float32
                                 or not tex_grad.is_contiguous()):
        raise ValueError(f"tex_grad must be a contiguous float32 {tuple(tex.shape)} tensor")
    uv_w = uv if isinstance(uv, wp.array) else wp.array(
        np.ascontiguousarray(uv, dtype=np.float32), dtype=wp.vec2, device=dev)
    if pixels is None:
        fid = face_id.numpy() if isinstance(face_id, wp.array) else np.asarray(face_id)
        if fid.shape != tuple(uv_w.shape):
            raise ValueError(f"face_id {fid.shape} and uv {tuple(uv_w.shape)} differ in size")
        pixels = pixel_list(fid)
    pix_w = pixels if isinstance(pixels, wp.array) else wp.array(
        np.ascontiguousarray(pixels, dtype=np.int32), dtype=wp.int32, device=dev)
    return _TextureFn.apply(tex.contiguous(), gain.contiguous(), bias.contiguous(), int(view),
                            uv_w, pix_w, tex_grad)  # type: ignore[no-any-return]
