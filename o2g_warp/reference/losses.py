"""The geometry loss terms (eqs. A4-A6) one at a time: the reference of the fused
:func:`o2g_warp.geometry.losses.mesh_losses`, for tests.

Each function launches its kernels from :mod:`o2g_warp.kernels.mesh_losses` and
:mod:`o2g_warp.kernels.heightmap` and returns a fresh one-element ``wp.array`` holding the
term; called inside a ``wp.Tape`` the terms are differentiable w.r.t. the rendered heights,
normals and mesh vertices (the Laplacian and :func:`pixel_losses_mesh` with hand-written
adjoints, the others by Warp's own).
"""

from __future__ import annotations

import warp as wp

from o2g_warp import warp_util
from o2g_warp.geometry.losses import TV_EPS, pixel_pass, scalar
from o2g_warp.kernels import heightmap as hk
from o2g_warp.kernels import mesh_losses as mk


def height_loss(pred: wp.array, target: wp.array, valid: wp.array, num_valid: int) -> wp.array:
    """L_H (eq. A4): mean |pred - target| over valid cells.

    Args:
        pred: (R, R) float rendered heights.
        target: (R, R) float target heights.
        valid: (R, R) uint8 validity mask of the target.
        num_valid: |Omega| (number of valid cells, > 0).

    Returns:
        (1,) float array.
    """
    loss = scalar(pred.requires_grad)
    wp.launch(mk.height_l1, dim=pred.shape,
              inputs=[pred, target, valid, 1.0 / max(int(num_valid), 1)], outputs=[loss],
              device=warp_util.device())
    return loss


def laplacian_loss(verts: wp.array, tris: wp.array, tape: wp.Tape | None = None,
                   sigma: float = 0.0) -> wp.array:
    """Uniform Laplacian (eq. A5): mean squared distance of a vertex to its 1-ring mean.

    Args:
        verts: (V,) wp.vec3 vertices.
        tris: (3F,) wp.int32 indices.
        tape: Record on this tape instead of the active one.
        sigma: Scale of the edge-preserving (Cauchy) penalty of the distance, same units as
            the vertices (``kernels.mesh_losses.lap_rho``); 0 = the paper's squares.

    Returns:
        (1,) float array; recorded on the tape (with a hand-written adjoint) when ``verts``
        requires grad.
    """
    device = warp_util.device()
    n = verts.shape[0]
    loss = scalar(verts.requires_grad)
    if n == 0 or tris.shape[0] == 0:
        return loss
    nf = tris.shape[0] // 3
    count = wp.zeros(n, dtype=float, device=device)
    nsum = wp.zeros(n, dtype=wp.vec3, device=device)
    wp.launch(mk.laplacian_accumulate, dim=nf, inputs=[verts, tris], outputs=[nsum, count],
              device=device, record_tape=False)
    s2 = float(sigma) ** 2
    wp.launch(mk.laplacian_loss, dim=n, inputs=[verts, nsum, count, 1.0 / n, s2],
              outputs=[loss], device=device, record_tape=False)
    tape = warp_util.active_tape() if tape is None else tape
    if verts.requires_grad and tape is not None:
        def backward() -> None:
            q = wp.empty(n, dtype=wp.vec3, device=device)
            wp.launch(mk.laplacian_backward_vertices, dim=n,
                      inputs=[verts, nsum, count, 1.0 / n, s2, loss.grad],
                      outputs=[verts.grad, q], device=device, record_tape=False)
            wp.launch(mk.laplacian_backward_triangles, dim=nf, inputs=[tris, q],
                      outputs=[verts.grad], device=device, record_tape=False)

        tape.record_func(backward, [verts])
    return loss


def normal_tv_loss(normal: wp.array, tri_id: wp.array, eps: float = TV_EPS) -> wp.array:
    """Normal-map total variation (eq. A6) over covered neighbouring pixel pairs.

    Args:
        normal: (R, R) wp.vec3 unit normals.
        tri_id: (R, R) int32 triangle per pixel (-1 = uncovered).
        eps: Added under the square root.

    Returns:
        (1,) float array.
    """
    r = normal.shape[0]
    loss = scalar(normal.requires_grad)
    wp.launch(mk.normal_tv, dim=normal.shape,
              inputs=[normal, tri_id, 1.0 / (r * max(r - 1, 1)), float(eps)], outputs=[loss],
              device=warp_util.device())
    return loss


def height_loss_mesh(verts: wp.array, tris: wp.array, tri_id: wp.array, target: wp.array,
                     valid: wp.array, num_valid: int, empty_height: float = -1.0) -> wp.array:
    """L_H (eq. A4) evaluated straight from the mesh and the per-pixel top triangles.

    Same value and gradient as rendering the height map and calling :func:`height_loss`,
    without the height map on the tape (one per-pixel kernel instead of two).

    Args:
        verts: (V,) wp.vec3 vertices.
        tris: (3F,) wp.int32 indices.
        tri_id: (R, R) int32 top triangle per pixel (:func:`raster.top_triangles`).
        target: (R, R) float target heights.
        valid: (R, R) uint8 validity mask.
        num_valid: |Omega|.
        empty_height: Height of uncovered pixels.

    Returns:
        (1,) float array.
    """
    loss = scalar(verts.requires_grad)
    wp.launch(hk.height_l1_fused, dim=tri_id.shape,
              inputs=[verts, tris, tri_id, target, valid, tri_id.shape[0], float(empty_height),
                      1.0 / max(int(num_valid), 1)], outputs=[loss], device=warp_util.device())
    return loss


def normal_tv_loss_mesh(verts: wp.array, tris: wp.array, tri_id: wp.array,
                        eps: float = TV_EPS) -> wp.array:
    """Normal TV (eq. A6) of the rendered normal map, computed from face normals.

    Equals :func:`normal_tv_loss` on the rendered normal map minus ``sqrt(eps)`` per pair of
    pixels inside one triangle (a constant); the gradient is the same.

    Args:
        verts: (V,) wp.vec3 vertices.
        tris: (3F,) wp.int32 indices.
        tri_id: (R, R) int32 top triangle per pixel.
        eps: Added under the square root.

    Returns:
        (1,) float array.
    """
    device = warp_util.device()
    nf = tris.shape[0] // 3
    loss = scalar(verts.requires_grad)
    if nf == 0:
        return loss
    fn = wp.zeros(nf, dtype=wp.vec3, device=device, requires_grad=verts.requires_grad)
    wp.launch(hk.face_normals, dim=nf, inputs=[verts, tris], outputs=[fn], device=device)
    r = tri_id.shape[0]
    wp.launch(mk.normal_tv_faces, dim=tri_id.shape,
              inputs=[fn, tri_id, 1.0 / (r * max(r - 1, 1)), float(eps)], outputs=[loss],
              device=device)
    return loss


def pixel_losses_mesh(verts: wp.array, tris: wp.array, top: wp.array, target: wp.array,
                      valid: wp.array, num_valid: int, empty_height: float = -1.0,
                      eps: float = TV_EPS, tape: wp.Tape | None = None,
                      ) -> tuple[wp.array, wp.array]:
    """L_H and the normal TV, and their gradients, in one pass over the pixels.

    Same values and gradients as :func:`height_loss_mesh` and :func:`normal_tv_loss_mesh`
    (up to float summation order), at a fraction of their cost: one read of the triangle ids,
    which also yields the gradients (the tape's backward only scales them).

    Args:
        verts: (V,) wp.vec3 vertices.
        tris: (3F,) wp.int32 indices.
        top: (R, R) top triangle per pixel (:func:`raster.top_triangles`): int32 ids, or
            the int64 z-buffer keys (``decode=False``), which the kernel decodes itself.
        target: (R, R) float target heights.
        valid: (R, R) uint8 validity mask.
        num_valid: |Omega|.
        empty_height: Height of uncovered pixels.
        eps: Added under the square root of the TV.
        tape: Record on this tape instead of the active one.

    Returns:
        ``(L_H, L_Nrm)``, (1,) float arrays; recorded on the tape when ``verts`` requires grad.
    """
    device = warp_util.device()
    grad = bool(verts.requires_grad)
    lh = scalar(grad)
    ln = scalar(grad)
    nf = tris.shape[0] // 3
    if nf == 0:
        return lh, ln
    tape = warp_util.active_tape() if tape is None else tape
    fn = wp.empty(nf, dtype=wp.vec3, device=device)
    wp.launch(hk.face_normals, dim=nf, inputs=[verts, tris], outputs=[fn], device=device,
              record_tape=False)
    record = grad and tape is not None
    # the face normals' adjoint is hand-written too, and skips the faces no pixel pair saw
    vu, fu = pixel_pass(verts, tris, fn, top, target, valid, num_valid, empty_height, eps,
                        record, lh, ln)
    if record and tape is not None:
        def backward() -> None:
            wp.launch(mk.add_scaled_vec3, dim=vu.shape[0], inputs=[vu, lh.grad],
                      outputs=[verts.grad], device=device, record_tape=False)
            wp.launch(hk.face_normals_backward, dim=nf, inputs=[verts, tris, fu, ln.grad],
                      outputs=[verts.grad], device=device, record_tape=False)

        tape.record_func(backward, [verts])
    return lh, ln
