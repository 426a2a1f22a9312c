"""Warp kernels of the triangle rasterizer and texture sampler used by the appearance stage.

Screen space follows :mod:`o2g_warp.cameras`: pixel (x, y) has its centre at (x + 0.5, y + 0.5),
x to the right, y down. Vertices arrive already projected as ``vec3(px, py, z)`` with ``z``
the camera depth (metres); texture-space rasterization passes ``z = 1`` for every vertex.

Visibility is resolved in two passes per triangle (``raster_depth`` then ``raster_face``), and
barycentrics in a per-pixel pass (``raster_bary``). Texture coordinates follow OBJ/glTF-flipped
convention: ``uv = (0, 0)`` is the bottom-left corner of the texture image, so texel row ``r``
covers ``v`` in ``[1 - (r + 1) / H, 1 - r / H]``.

Only ``sample_texture`` is differentiated (w.r.t. the texture and the per-view gain and bias),
by the hand-written adjoint ``sample_texture_backward``, recorded on the tape with
``Tape.record_func``; the rasterization is fixed for a fixed mesh and camera and is not
differentiated. Both texture kernels run over a list of pixels, which the optimiser sorts by
texel so that the reads and the gradient scatter of a 8192^2 texture run along memory.
"""

from __future__ import annotations

import warp as wp

NO_FACE = wp.constant(2147483647)
"""Face-id value of an empty pixel during rasterization (mapped to -1 afterwards)."""

FAR = wp.constant(1.0e30)
"""Initial depth-buffer value."""


@wp.struct
class Camera:
    """A pinhole camera in float32: ``Xc = R X + t``, ``px = fx x/z + skew y/z + cx``."""

    R: wp.mat33
    t: wp.vec3
    center: wp.vec3
    fx: float
    fy: float
    cx: float
    cy: float
    skew: float
    width: int
    height: int


@wp.func
def edge_fn(ax: float, ay: float, bx: float, by: float, px: float, py: float) -> float:
    """Twice the signed area of triangle (a, b, p)."""
    return (bx - ax) * (py - ay) - (by - ay) * (px - ax)


@wp.func
def screen_bary(a: wp.vec3, b: wp.vec3, c: wp.vec3, px: float, py: float) -> wp.vec3:
    """Screen-space barycentrics of point (px, py) in triangle (a, b, c) (x, y used)."""
    area = edge_fn(a[0], a[1], b[0], b[1], c[0], c[1])
    w0 = edge_fn(b[0], b[1], c[0], c[1], px, py) / area
    w1 = edge_fn(c[0], c[1], a[0], a[1], px, py) / area
    return wp.vec3(w0, w1, 1.0 - w0 - w1)


@wp.func
def tri_ok(a: wp.vec3, b: wp.vec3, c: wp.vec3, near: float) -> bool:
    """A triangle is rasterized when all vertices lie beyond ``near`` and it has area."""
    if a[2] <= near or b[2] <= near or c[2] <= near:
        return False
    area = edge_fn(a[0], a[1], b[0], b[1], c[0], c[1])
    return wp.abs(area) > 1.0e-12


@wp.func
def inv_depth(bs: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3) -> float:
    """Perspective-correct inverse depth from screen barycentrics."""
    return bs[0] / a[2] + bs[1] / b[2] + bs[2] / c[2]


@wp.func
def pixel_bbox(a: wp.vec3, b: wp.vec3, c: wp.vec3, w: int, y_lo: int, y_hi: int) -> wp.vec4i:
    """Inclusive pixel range (x0, x1, y0, y1) whose centres may lie in the triangle,
    clipped to columns 0..w-1 and rows y_lo..y_hi-1 (empty when x0 > x1 or y0 > y1).
    """
    big = 1.0e8
    xmin = wp.clamp(wp.min(wp.min(a[0], b[0]), c[0]) - 0.5, -1.0, big)
    xmax = wp.clamp(wp.max(wp.max(a[0], b[0]), c[0]) - 0.5, -1.0, big)
    ymin = wp.clamp(wp.min(wp.min(a[1], b[1]), c[1]) - 0.5, -1.0, big)
    ymax = wp.clamp(wp.max(wp.max(a[1], b[1]), c[1]) - 0.5, -1.0, big)
    return wp.vec4i(wp.max(int(wp.floor(xmin)), 0), wp.min(int(wp.ceil(xmax)), w - 1),
                    wp.max(int(wp.floor(ymin)), y_lo), wp.min(int(wp.ceil(ymax)), y_hi - 1))


@wp.kernel
def raster_depth(proj: wp.array(dtype=wp.vec3), faces: wp.array(dtype=wp.vec3i),
                 near: float, y_lo: int, y_hi: int, depth: wp.array2d(dtype=float)):
    """Pass 1, one thread per face: minimum depth per covered pixel (rows y_lo..y_hi-1)."""
    f = wp.tid()
    fi = faces[f]
    a = proj[fi[0]]
    b = proj[fi[1]]
    c = proj[fi[2]]
    if not tri_ok(a, b, c, near):
        return
    bb = pixel_bbox(a, b, c, depth.shape[1], y_lo, y_hi)
    for y in range(bb[2], bb[3] + 1):
        for x in range(bb[0], bb[1] + 1):
            bs = screen_bary(a, b, c, float(x) + 0.5, float(y) + 0.5)
            if bs[0] >= 0.0 and bs[1] >= 0.0 and bs[2] >= 0.0:
                z = 1.0 / inv_depth(bs, a, b, c)
                wp.atomic_min(depth, y, x, z)


@wp.kernel
def raster_face(proj: wp.array(dtype=wp.vec3), faces: wp.array(dtype=wp.vec3i),
                near: float, y_lo: int, y_hi: int, rel_tol: float,
                depth: wp.array2d(dtype=float), face_id: wp.array2d(dtype=wp.int32)):
    """Pass 2, one thread per face: the face at the minimum depth claims the pixel.

    Faces within ``rel_tol`` of the minimum (shared edges) tie; the lowest id wins.
    """
    f = wp.tid()
    fi = faces[f]
    a = proj[fi[0]]
    b = proj[fi[1]]
    c = proj[fi[2]]
    if not tri_ok(a, b, c, near):
        return
    bb = pixel_bbox(a, b, c, depth.shape[1], y_lo, y_hi)
    for y in range(bb[2], bb[3] + 1):
        for x in range(bb[0], bb[1] + 1):
            bs = screen_bary(a, b, c, float(x) + 0.5, float(y) + 0.5)
            if bs[0] >= 0.0 and bs[1] >= 0.0 and bs[2] >= 0.0:
                z = 1.0 / inv_depth(bs, a, b, c)
                if z <= depth[y, x] * (1.0 + rel_tol):
                    wp.atomic_min(face_id, y, x, f)


@wp.kernel
def raster_bary(proj: wp.array(dtype=wp.vec3), faces: wp.array(dtype=wp.vec3i),
                face_id: wp.array2d(dtype=wp.int32), bary: wp.array2d(dtype=wp.vec3),
                depth: wp.array2d(dtype=float)):
    """Pass 3, one thread per pixel: perspective-correct barycentrics and depth of the
    visible face; empty pixels get face id -1, zero barycentrics and depth 0.
    """
    y, x = wp.tid()
    f = face_id[y, x]
    if f == NO_FACE:
        face_id[y, x] = -1
        bary[y, x] = wp.vec3(0.0)
        depth[y, x] = 0.0
        return
    fi = faces[f]
    a = proj[fi[0]]
    b = proj[fi[1]]
    c = proj[fi[2]]
    bs = screen_bary(a, b, c, float(x) + 0.5, float(y) + 0.5)
    iz = inv_depth(bs, a, b, c)
    bary[y, x] = wp.vec3(bs[0] / a[2] / iz, bs[1] / b[2] / iz, bs[2] / c[2] / iz)
    depth[y, x] = 1.0 / iz


@wp.kernel
def interpolate_attr(attr: wp.array2d(dtype=float), faces: wp.array(dtype=wp.vec3i),
                     face_id: wp.array2d(dtype=wp.int32), bary: wp.array2d(dtype=wp.vec3),
                     out: wp.array3d(dtype=float)):
    """Per pixel and channel: barycentric blend of per-vertex attributes ``attr`` (V, C)
    into ``out`` (H, W, C); empty pixels get 0.
    """
    y, x, ch = wp.tid()
    f = face_id[y, x]
    if f < 0:
        out[y, x, ch] = 0.0
        return
    fi = faces[f]
    bs = bary[y, x]
    out[y, x, ch] = bs[0] * attr[fi[0], ch] + bs[1] * attr[fi[1], ch] + bs[2] * attr[fi[2], ch]


@wp.kernel
def sample_texture(tex: wp.array2d(dtype=wp.vec3), uv: wp.array2d(dtype=wp.vec2),
                   pixels: wp.array(dtype=wp.int32), gain: wp.array(dtype=wp.vec3),
                   bias: wp.array(dtype=wp.vec3), view: int, out: wp.array2d(dtype=wp.vec3)):
    """``out = gain[view] * bilinear(tex, uv) + bias[view]`` at the listed pixels.

    Launch dim (P,). ``pixels`` holds flat indices ``y * W + x`` of the pixels that see a
    face, in any order; listed in texel order, the texture reads run along memory. Pixels
    not listed are left as they are (the caller zeroes ``out``).
    """
    k = wp.tid()
    q = pixels[k]
    y = q // uv.shape[1]
    x = q - y * uv.shape[1]
    p = uv[y, x]
    out[y, x] = wp.cw_mul(gain[view], bilinear(tex, p[0], p[1])) + bias[view]


@wp.kernel
def sample_texture_backward(tex: wp.array2d(dtype=wp.vec3), uv: wp.array2d(dtype=wp.vec2),
                            pixels: wp.array(dtype=wp.int32), gain: wp.array(dtype=wp.vec3),
                            view: int, grad_out: wp.array2d(dtype=wp.vec3),
                            tex_grad: wp.array2d(dtype=wp.vec3),
                            gain_grad: wp.array(dtype=wp.vec3),
                            bias_grad: wp.array(dtype=wp.vec3)):
    """Adjoint of :func:`sample_texture`: per listed pixel, ``gain * grad_out`` is added to
    the four bilinear taps of ``tex_grad``, ``grad_out * bilinear(tex)`` to
    ``gain_grad[view]`` and ``grad_out`` to ``bias_grad[view]``. Launch dim (P,).
    """
    k = wp.tid()
    q = pixels[k]
    y = q // uv.shape[1]
    x = q - y * uv.shape[1]
    g = grad_out[y, x]
    p = uv[y, x]
    x0, x1, y0, y1, ax, ay = bilinear_taps(tex.shape[0], tex.shape[1], p[0] * float(tex.shape[1]),
                                           (1.0 - p[1]) * float(tex.shape[0]))
    t00 = tex[y0, x0]
    t01 = tex[y0, x1]
    t10 = tex[y1, x0]
    t11 = tex[y1, x1]
    c = (1.0 - ay) * ((1.0 - ax) * t00 + ax * t01) + ay * ((1.0 - ax) * t10 + ax * t11)
    wp.atomic_add(gain_grad, view, wp.cw_mul(g, c))
    wp.atomic_add(bias_grad, view, g)
    gt = wp.cw_mul(gain[view], g)
    wp.atomic_add(tex_grad, y0, x0, ((1.0 - ax) * (1.0 - ay)) * gt)
    wp.atomic_add(tex_grad, y0, x1, (ax * (1.0 - ay)) * gt)
    wp.atomic_add(tex_grad, y1, x0, ((1.0 - ax) * ay) * gt)
    wp.atomic_add(tex_grad, y1, x1, (ax * ay) * gt)


@wp.func
def project(cam: Camera, X: wp.vec3) -> wp.vec3:
    """World point -> (px, py, z)."""
    q = cam.R * X + cam.t
    iz = 1.0 / q[2]
    return wp.vec3(cam.fx * q[0] * iz + cam.skew * q[1] * iz + cam.cx, cam.fy * q[1] * iz + cam.cy,
                   q[2])


@wp.kernel
def project_vertices(cam: Camera, verts: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.vec3)):
    """Project world vertices to (px, py, z); vertices behind the camera keep z <= 0."""
    i = wp.tid()
    X = verts[i]
    q = cam.R * X + cam.t
    if q[2] <= 0.0:
        out[i] = wp.vec3(0.0, 0.0, q[2])
        return
    out[i] = project(cam, X)


@wp.func
def bilinear_taps(h: int, w: int, px: float, py: float):
    """The four taps of a bilinear lookup at continuous pixel coordinates (centres at
    +0.5) in an ``h`` x ``w`` image, clamped to the edge: ``x0, x1, y0, y1`` and the
    weights ``ax, ay`` of ``x1`` and ``y1``.
    """
    fx = px - 0.5
    fy = py - 0.5
    x0f = wp.floor(fx)
    y0f = wp.floor(fy)
    ax = fx - x0f
    ay = fy - y0f
    x0 = wp.clamp(int(x0f), 0, w - 1)
    x1 = wp.clamp(int(x0f) + 1, 0, w - 1)
    y0 = wp.clamp(int(y0f), 0, h - 1)
    y1 = wp.clamp(int(y0f) + 1, 0, h - 1)
    return x0, x1, y0, y1, ax, ay


@wp.func
def bilinear_img(img: wp.array2d(dtype=wp.vec3), px: float, py: float) -> wp.vec3:
    """Bilinear image lookup at continuous pixel coordinates (centres at +0.5)."""
    x0, x1, y0, y1, ax, ay = bilinear_taps(img.shape[0], img.shape[1], px, py)
    top = (1.0 - ax) * img[y0, x0] + ax * img[y0, x1]
    bot = (1.0 - ax) * img[y1, x0] + ax * img[y1, x1]
    return (1.0 - ay) * top + ay * bot


@wp.func
def bilinear(tex: wp.array2d(dtype=wp.vec3), u: float, v: float) -> wp.vec3:
    """Bilinear lookup with clamp-to-edge at ``uv`` (``v`` up, origin bottom-left)."""
    return bilinear_img(tex, u * float(tex.shape[1]), (1.0 - v) * float(tex.shape[0]))


@wp.kernel
def backproject(cam: Camera, pos: wp.array2d(dtype=wp.vec3), nrm: wp.array2d(dtype=wp.vec3),
                texel_face: wp.array2d(dtype=wp.int32), image: wp.array2d(dtype=wp.vec3),
                view_face: wp.array2d(dtype=wp.int32), view_depth: wp.array2d(dtype=float),
                min_cos: float, power: float, tol_px: float, row0: int,
                acc: wp.array2d(dtype=wp.vec3), wsum: wp.array2d(dtype=float)):
    """Per texel: add the image colour seen at the texel's surface point, weighted by
    ``cos(view angle) ** power``, when the point is in view and not occluded.

    The point is visible when its depth is within ``tol_px`` pixel footprints (divided by
    the cosine, for grazing views) of the view's depth buffer at its pixel. Launch dim
    (rows, W) over texel rows ``row0 ..`` (bands of rows can run in separate threads).
    """
    rr, s = wp.tid()
    r = rr + row0
    if texel_face[r, s] < 0:
        return
    X = pos[r, s]
    n = nrm[r, s]
    to_cam = cam.center - X
    dist = wp.length(to_cam)
    if dist <= 0.0:
        return
    cosv = wp.dot(n, to_cam) / dist
    if cosv < min_cos:
        return
    q = cam.R * X + cam.t
    if q[2] <= 0.0:
        return
    p = project(cam, X)
    xi = int(wp.floor(p[0]))
    yi = int(wp.floor(p[1]))
    if xi < 0 or yi < 0 or xi >= cam.width or yi >= cam.height:
        return
    if view_face[yi, xi] < 0:
        return
    tol = tol_px * q[2] / cam.fx / wp.max(cosv, 0.1)
    if q[2] > view_depth[yi, xi] + tol:
        return
    wgt = wp.pow(cosv, power)
    acc[r, s] = acc[r, s] + wgt * bilinear_img(image, p[0], p[1])
    wsum[r, s] = wsum[r, s] + wgt
