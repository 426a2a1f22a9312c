"""Loss terms of the geometry optimisation (eqs. A4-A6) over Warp arrays, in few passes.

:func:`mesh_losses` launches the kernels of :mod:`o2g_warp.kernels.mesh_losses` and returns
fresh one-element ``wp.array`` s holding L_H, the Laplacian and the normal TV; called inside a
``wp.Tape`` (or given one) they are differentiable w.r.t. the mesh vertices, through one
hand-written adjoint for the three. The same terms one at a time, from which it was fused,
are the reference (:mod:`o2g_warp.reference.losses`).
"""

from __future__ import annotations

import warp as wp

from o2g_warp import warp_util
from o2g_warp.kernels import heightmap as hk
from o2g_warp.kernels import mesh_losses as mk

TV_EPS = 1.0e-10
"""Added under the square root of the normal TV (keeps the gradient at zero finite)."""


def scalar(requires_grad: bool) -> wp.array:
    """A fresh (1,) float array of zeros for a loss term."""
    return wp.zeros(1, dtype=float, device=warp_util.device(), requires_grad=requires_grad)


def pixel_pass(verts: wp.array, tris: wp.array, face_n: wp.array, top: wp.array,
               target: wp.array, valid: wp.array, num_valid: int, empty_height: float,
               eps: float, want_grad: bool, lh: wp.array, ln: wp.array
               ) -> tuple[wp.array, wp.array]:
    """Launch ``mesh_losses.pixel_losses`` (not recorded on a tape), adding L_H to ``lh`` and
    the normal TV to ``ln``.

    ``top`` holds int64 z-buffer keys or int32 triangle ids (encoded to keys here). With
    ``want_grad`` the pass also yields ``d L_H / d verts`` (V,) and ``d L_Nrm / d face_n``
    (F,), returned as wp.vec3 arrays (empty otherwise).
    """
    device = warp_util.device()
    keys = top
    if top.dtype != wp.int64:
        keys = wp.empty(top.shape, dtype=wp.int64, device=device)
        wp.launch(hk.encode_ids, dim=top.shape, inputs=[top], outputs=[keys], device=device,
                  record_tape=False)
    r = top.shape[0]
    vu = wp.zeros(verts.shape[0] if want_grad else 0, dtype=wp.vec3, device=device)
    fu = wp.zeros(face_n.shape[0] if want_grad else 0, dtype=wp.vec3, device=device)
    wp.launch(mk.pixel_losses, dim=r,
              inputs=[verts, tris, keys, face_n, target, valid, float(empty_height),
                      1.0 / max(int(num_valid), 1), 1.0 / (r * max(r - 1, 1)), float(eps),
                      int(want_grad)], outputs=[lh, ln, vu, fu], device=device,
              record_tape=False)
    return vu, fu


def mesh_losses(verts: wp.array, tris: wp.array, top: wp.array, target: wp.array,
                valid: wp.array, num_valid: int, empty_height: float = -1.0,
                eps: float = TV_EPS, tape: wp.Tape | None = None, lap_sigma: float = 0.0,
                ) -> tuple[wp.array, wp.array, wp.array]:
    """L_H, the uniform Laplacian and the normal TV of a mesh, with one adjoint for the three.

    The values and gradients of ``pixel_losses_mesh`` and ``laplacian_loss`` of
    :mod:`o2g_warp.reference.losses` (equal up to float summation order) with fewer passes:
    one over the triangles forward (face normals and Laplacian sums,
    ``mesh_losses.face_normals_laplacian``), the pixel pass, and backward one pass over the
    vertices and one over the triangles for all three terms.

    Args:
        verts: (V,) wp.vec3 vertices.
        tris: (3F,) wp.int32 indices.
        top: (R, R) int64 z-buffer keys of the top triangle per pixel
            (:func:`raster.top_triangles` with ``decode=False``) or int32 triangle ids.
        target: (R, R) float target heights.
        valid: (R, R) uint8 validity mask.
        num_valid: |Omega|.
        empty_height: Height of uncovered pixels.
        eps: Added under the square root of the TV.
        tape: Record on this tape instead of the active one.
        lap_sigma: Scale of the Laplacian's edge-preserving penalty
            (``kernels.mesh_losses.lap_rho``); 0 = the paper's squares.

    Returns:
        ``(L_H, L_Lap, L_Nrm)``, (1,) float arrays; recorded on the tape when ``verts``
        requires grad.
    """
    device = warp_util.device()
    grad = bool(verts.requires_grad)
    lh, ll, ln = scalar(grad), scalar(grad), scalar(grad)
    nv = verts.shape[0]
    nf = tris.shape[0] // 3
    if nf == 0 or nv == 0:
        return lh, ll, ln
    tape = warp_util.active_tape() if tape is None else tape
    record = grad and tape is not None
    fn = wp.empty(nf, dtype=wp.vec3, device=device)
    count = wp.zeros(nv, dtype=float, device=device)
    nsum = wp.zeros(nv, dtype=wp.vec3, device=device)
    wp.launch(mk.face_normals_laplacian, dim=nf, inputs=[verts, tris],
              outputs=[fn, nsum, count], device=device, record_tape=False)
    s2 = float(lap_sigma) ** 2
    wp.launch(mk.laplacian_loss, dim=nv, inputs=[verts, nsum, count, 1.0 / nv, s2],
              outputs=[ll], device=device, record_tape=False)
    vu, fu = pixel_pass(verts, tris, fn, top, target, valid, num_valid, empty_height, eps,
                        record, lh, ln)
    if record and tape is not None:
        def backward() -> None:
            q = wp.empty(nv, dtype=wp.vec3, device=device)
            wp.launch(mk.mesh_backward_vertices, dim=nv,
                      inputs=[verts, nsum, count, 1.0 / nv, s2, ll.grad, vu, lh.grad],
                      outputs=[verts.grad, q], device=device, record_tape=False)
            wp.launch(mk.mesh_backward_triangles, dim=nf, inputs=[verts, tris, fu, ln.grad, q],
                      outputs=[verts.grad], device=device, record_tape=False)

        tape.record_func(backward, [verts])
    return lh, ll, ln
