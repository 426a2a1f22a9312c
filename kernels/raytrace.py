"""Ray casting against a ``wp.Mesh``: shaded camera renders, top-down DSMs, visibility tests.

The renderer shades procedural materials (ids below) from per-face material/object ids and
per-corner material coordinates in metres, lights them with a sun (shadow rays) and a sky
ambient term, and writes colour, camera z-depth, normal and ids per pixel. Kernels know
nothing of cities or files; :mod:`o2g_warp.synth.render` drives them.
"""

from __future__ import annotations

import warp as wp

# Material ids (mirrored by name in o2g_warp.synth.materials).
MAT_GRASS = wp.constant(0)
MAT_ROAD = wp.constant(1)
MAT_ASPHALT = wp.constant(2)
MAT_SIDEWALK = wp.constant(3)
MAT_WATER = wp.constant(4)
MAT_PLAZA = wp.constant(5)
MAT_FACADE = wp.constant(6)
MAT_ROOF_FLAT = wp.constant(7)
MAT_ROOF_TILES = wp.constant(8)
MAT_METAL = wp.constant(9)
MAT_TREE = wp.constant(10)
MAT_TRUNK = wp.constant(11)
MAT_CONCRETE = wp.constant(12)
MAT_PARAPET = wp.constant(13)
NUM_MATERIALS = 14

SKY_ID = wp.constant(-1)
"""Object and material id of pixels whose ray hits nothing."""


@wp.struct
class Camera:
    """Pinhole camera for ray generation.

    Attributes:
        Kinv: Inverse intrinsics (pixels -> normalised camera coordinates).
        Rt: Camera-to-world rotation (transpose of the world-to-camera R).
        center: Camera centre in world metres.
        fwd: Optical axis (camera +z) in world coordinates, unit length.
    """

    Kinv: wp.mat33
    Rt: wp.mat33
    center: wp.vec3
    fwd: wp.vec3


@wp.struct
class Lighting:
    """Lighting and shading settings.

    Attributes:
        sun_dir: Unit vector towards the sun (world).
        sun_color: Sun irradiance colour (linear RGB).
        sky_color: Ambient light from the upper hemisphere (linear RGB).
        bounce_color: Ambient light from below (ground bounce).
        detail: Texture detail in [0, 1]: 1 full procedural patterns, 0 box-filtered.
        shadows: 1 to trace shadow rays, 0 to skip them.
        max_t: Ray length limit (metres).
        eps: Offset of secondary ray origins along the normal (metres).
    """

    sun_dir: wp.vec3
    sun_color: wp.vec3
    sky_color: wp.vec3
    bounce_color: wp.vec3
    detail: float
    shadows: int
    max_t: float
    eps: float


# Procedural helpers ---------------------------------------------------------------------------
@wp.func
def hash01(ix: int, iy: int, seed: int) -> float:
    """Deterministic pseudo-random value in [0, 1) for an integer cell and seed."""
    state = wp.rand_init(seed, ix * 73856093 + iy * 19349663)
    return wp.randf(state)


@wp.func
def fbm(p: wp.vec2, seed: int) -> float:
    """Three octaves of Perlin noise, roughly in [-1, 1]."""
    state = wp.rand_init(seed)
    n = wp.noise(state, p) * 0.55
    n += wp.noise(state, p * 2.03 + wp.vec2(17.1, 3.7)) * 0.3
    n += wp.noise(state, p * 4.11 + wp.vec2(-5.3, 11.9)) * 0.15
    return n


@wp.func
def grid_mask(x: float, period: float, frac: float) -> float:
    """1 inside the first ``frac`` of each period of ``x`` (centred), else 0."""
    f = x / period - wp.floor(x / period)
    lo = 0.5 - 0.5 * frac
    r = 0.0
    if f > lo and f < 1.0 - lo:
        r = 1.0
    return r


@wp.func
def roof_color(obj: int) -> wp.vec3:
    """Flat-roof colour of a building: gravel, concrete, bitumen or white membrane."""
    h = hash01(obj, 1, 77)
    c = wp.vec3(0.72, 0.72, 0.7)
    if h < 0.3:
        c = wp.vec3(0.45, 0.45, 0.44)
    elif h < 0.55:
        c = wp.vec3(0.58, 0.57, 0.53)
    elif h < 0.8:
        c = wp.vec3(0.3, 0.31, 0.32)
    return c


@wp.func
def tile_color(obj: int) -> wp.vec3:
    """Pitched-roof colour of a building: terracotta, brown tiles or slate."""
    h = hash01(obj, 2, 78)
    c = wp.vec3(0.3, 0.3, 0.33)
    if h < 0.5:
        c = wp.vec3(0.55, 0.22, 0.14)
    elif h < 0.8:
        c = wp.vec3(0.4, 0.22, 0.15)
    return c


@wp.func
def material_albedo(mat: int, obj: int, uv: wp.vec2, p: wp.vec3, n: wp.vec3,
                    base: wp.vec3, prm: wp.vec4, detail: float) -> wp.vec3:
    """Linear albedo of a surface point.

    Args:
        mat: Material id.
        obj: Object id (seeds per-object variation).
        uv: Material coordinates (metres; meaning depends on the material).
        p: World position (metres).
        n: World normal.
        base: Object base colour.
        prm: Object parameters (material specific).
        detail: 1 full pattern, 0 its area average (reduced level of detail).

    Returns:
        Albedo in [0, 1]^3.
    """
    c = base
    freq = 0.15 + 0.85 * detail
    if mat == MAT_GRASS:
        g = fbm(wp.vec2(p[0], p[1]) * 0.08 * freq, 11) * 0.5 + 0.5
        c = wp.vec3(0.16, 0.3, 0.09) * (0.75 + 0.5 * g)
    elif mat == MAT_ROAD or mat == MAT_ASPHALT:
        g = fbm(wp.vec2(p[0], p[1]) * 0.6 * freq, 23) * 0.5 + 0.5
        c = wp.vec3(0.09, 0.09, 0.095) * (0.85 + 0.3 * g)
        if mat == MAT_ROAD:
            # uv = (along the road, across from its centre line); prm[0] = half width.
            hw = prm[0]
            paint = 0.0
            if wp.abs(uv[1]) < 0.12 and grid_mask(uv[0], 6.0, 0.5) > 0.5:
                paint = 1.0
            if wp.abs(wp.abs(uv[1]) - (hw - 0.5)) < 0.1:
                paint = 1.0
            avg = 0.05
            paint = detail * paint + (1.0 - detail) * avg
            c = c * (1.0 - paint) + wp.vec3(0.8, 0.8, 0.75) * paint
    elif mat == MAT_SIDEWALK:
        tiles = 1.0 - 0.25 * (1.0 - grid_mask(uv[0], 1.0, 0.92) * grid_mask(uv[1], 1.0, 0.92))
        tiles = detail * tiles + (1.0 - detail) * 0.96
        c = wp.vec3(0.45, 0.44, 0.42) * tiles
    elif mat == MAT_WATER:
        g = fbm(wp.vec2(p[0], p[1]) * 0.1 * freq, 5) * 0.5 + 0.5
        c = wp.vec3(0.05, 0.12, 0.18) * (0.85 + 0.3 * g)
    elif mat == MAT_PLAZA:
        g = fbm(wp.vec2(p[0], p[1]) * 0.3 * freq, 31) * 0.5 + 0.5
        joints = 1.0 - 0.2 * (1.0 - grid_mask(uv[0], 2.0, 0.95) * grid_mask(uv[1], 2.0, 0.95))
        joints = detail * joints + (1.0 - detail) * 0.98
        c = base * (0.9 + 0.2 * g) * joints
    elif mat == MAT_FACADE:
        # uv = (along the wall, height above ground); prm = (window pitch, floor height,
        # window width fraction, window height fraction).
        pitch = prm[0]
        floor_h = prm[1]
        col = int(wp.floor(uv[0] / pitch))
        row = int(wp.floor(uv[1] / floor_h))
        win = grid_mask(uv[0], pitch, prm[2]) * grid_mask(uv[1] - 0.15 * floor_h, floor_h, prm[3])
        if row == 0:
            win = grid_mask(uv[0], pitch, 0.85) * grid_mask(uv[1] - 0.1 * floor_h, floor_h, 0.7)
        lit = hash01(col, row, obj)
        glass = wp.vec3(0.07, 0.1, 0.14) + wp.vec3(0.25, 0.2, 0.1) * (1.0 - wp.step(lit - 0.85))
        band = 1.0 - 0.12 * (1.0 - grid_mask(uv[1], floor_h, 0.9))
        wall = base * band
        fine = win
        avg = prm[2] * prm[3]
        w = detail * fine + (1.0 - detail) * avg
        g = fbm(uv * 0.2, obj) * 0.06 * detail
        c = wall * (1.0 - w) + glass * w + wp.vec3(g, g, g)
    elif mat == MAT_ROOF_FLAT:
        c = roof_color(obj)
        g = fbm(wp.vec2(p[0], p[1]) * 0.25 * freq, obj) * 0.5 + 0.5
        stain = fbm(wp.vec2(p[0], p[1]) * 0.05, obj + 7) * 0.5 + 0.5
        c = c * (0.8 + 0.3 * g) * (0.85 + 0.15 * stain)
    elif mat == MAT_ROOF_TILES:
        # uv = (along the ridge, up the slope).
        stripes = 0.8 + 0.2 * grid_mask(uv[1], 0.4, 0.7)
        stripes = detail * stripes + (1.0 - detail) * 0.94
        g = fbm(uv * 0.5 * freq, obj) * 0.5 + 0.5
        c = tile_color(obj) * stripes * (0.85 + 0.3 * g)
    elif mat == MAT_METAL:
        ribs = 0.85 + 0.15 * grid_mask(uv[0], 0.6, 0.5)
        ribs = detail * ribs + (1.0 - detail) * 0.925
        c = base * ribs
    elif mat == MAT_TREE:
        g = fbm(wp.vec2(p[0] + p[2], p[1] - p[2]) * 0.7 * freq, obj) * 0.5 + 0.5
        c = base * (0.6 + 0.8 * g)
    elif mat == MAT_TRUNK:
        c = wp.vec3(0.2, 0.13, 0.08)
    elif mat == MAT_CONCRETE or mat == MAT_PARAPET:
        g = fbm(uv * 0.4 * freq, obj + 3) * 0.5 + 0.5
        c = base * (0.85 + 0.25 * g)
    return wp.vec3(wp.clamp(c[0], 0.0, 1.0), wp.clamp(c[1], 0.0, 1.0), wp.clamp(c[2], 0.0, 1.0))


@wp.func
def sky_radiance(d: wp.vec3) -> wp.vec3:
    """Colour of a ray that leaves the scene (simple vertical gradient)."""
    t = wp.clamp(d[2], 0.0, 1.0)
    return wp.vec3(0.75, 0.82, 0.9) * (1.0 - t) + wp.vec3(0.35, 0.55, 0.85) * t


@wp.func
def pixel_ray(cam: Camera, px: float, py: float) -> wp.vec3:
    """Unit world direction through the continuous pixel position (px, py)."""
    dc = cam.Kinv * wp.vec3(px, py, 1.0)
    return wp.normalize(cam.Rt * dc)


@wp.func
def shade_ray(mesh: wp.uint64, o: wp.vec3, d: wp.vec3, face_mat: wp.array(dtype=wp.int32),
              face_obj: wp.array(dtype=wp.int32), corner_uv: wp.array(dtype=wp.vec2),
              obj_color: wp.array(dtype=wp.vec3), obj_param: wp.array(dtype=wp.vec4),
              light: Lighting) -> wp.vec4:
    """Radiance along one ray (rgb) and the hit distance (w; -1 for a miss)."""
    q = wp.mesh_query_ray(mesh, o, d, light.max_t)
    if not q.result:
        s = sky_radiance(d)
        return wp.vec4(s[0], s[1], s[2], -1.0)
    f = q.face
    n = wp.normalize(q.normal)
    if wp.dot(n, d) > 0.0:
        n = -n
    p = o + d * q.t
    w2 = 1.0 - q.u - q.v
    uv = corner_uv[3 * f] * q.u + corner_uv[3 * f + 1] * q.v + corner_uv[3 * f + 2] * w2
    obj = face_obj[f]
    alb = material_albedo(face_mat[f], obj, uv, p, n, obj_color[obj], obj_param[obj],
                          light.detail)
    ndl = wp.max(wp.dot(n, light.sun_dir), 0.0)
    vis = 1.0
    if light.shadows != 0 and ndl > 0.0:
        qs = wp.mesh_query_ray(mesh, p + n * light.eps, light.sun_dir, light.max_t)
        if qs.result:
            vis = 0.0
    amb = light.sky_color * (0.5 + 0.5 * n[2]) + light.bounce_color * (0.5 - 0.5 * n[2])
    e = light.sun_color * (ndl * vis) + amb
    c = wp.cw_mul(alb, e)
    return wp.vec4(c[0], c[1], c[2], q.t)


# Kernels ----------------------------------------------------------------------------------------
@wp.kernel
def render_kernel(mesh: wp.uint64, face_mat: wp.array(dtype=wp.int32),
                  face_obj: wp.array(dtype=wp.int32), corner_uv: wp.array(dtype=wp.vec2),
                  obj_color: wp.array(dtype=wp.vec3), obj_param: wp.array(dtype=wp.vec4),
                  cam: Camera, light: Lighting, row0: int, width: int, spp_side: int,
                  out_rgb: wp.array(dtype=wp.vec3), out_depth: wp.array(dtype=wp.float32),
                  out_normal: wp.array(dtype=wp.vec3), out_obj: wp.array(dtype=wp.int32),
                  out_mat: wp.array(dtype=wp.int32)):
    """Render rows ``row0 ..`` of an image; thread i is pixel (row0 + i // width, i % width).

    Colour averages ``spp_side**2`` stratified samples (linear light, then gamma 2.2);
    depth, normal and ids come from the ray through the pixel centre. Depth is the camera
    z of the hit (metres), ``inf`` for a miss.
    """
    i = wp.tid()
    y = row0 + i // width
    x = i % width
    acc = wp.vec3(0.0, 0.0, 0.0)
    inv = 1.0 / float(spp_side)
    for sy in range(spp_side):
        for sx in range(spp_side):
            px = float(x) + (float(sx) + 0.5) * inv
            py = float(y) + (float(sy) + 0.5) * inv
            d = pixel_ray(cam, px, py)
            r = shade_ray(mesh, cam.center, d, face_mat, face_obj, corner_uv, obj_color,
                          obj_param, light)
            acc += wp.vec3(r[0], r[1], r[2])
    acc = acc * (inv * inv)
    g = 1.0 / 2.2
    out_rgb[i] = wp.vec3(wp.pow(wp.clamp(acc[0], 0.0, 1.0), g),
                         wp.pow(wp.clamp(acc[1], 0.0, 1.0), g),
                         wp.pow(wp.clamp(acc[2], 0.0, 1.0), g))
    d0 = pixel_ray(cam, float(x) + 0.5, float(y) + 0.5)
    q = wp.mesh_query_ray(mesh, cam.center, d0, light.max_t)
    if q.result:
        n = wp.normalize(q.normal)
        if wp.dot(n, d0) > 0.0:
            n = -n
        out_depth[i] = q.t * wp.dot(d0, cam.fwd)
        out_normal[i] = n
        out_obj[i] = face_obj[q.face]
        out_mat[i] = face_mat[q.face]
    else:
        out_depth[i] = wp.inf
        out_normal[i] = wp.vec3(0.0, 0.0, 0.0)
        out_obj[i] = SKY_ID
        out_mat[i] = SKY_ID


@wp.kernel
def cast_rays_kernel(mesh: wp.uint64, origins: wp.array(dtype=wp.vec3),
                     dirs: wp.array(dtype=wp.vec3), max_t: float,
                     out_t: wp.array(dtype=wp.float32), out_face: wp.array(dtype=wp.int32),
                     out_normal: wp.array(dtype=wp.vec3)):
    """First hit of each ray: distance (``inf`` on a miss), face (-1) and unit face normal."""
    i = wp.tid()
    q = wp.mesh_query_ray(mesh, origins[i], wp.normalize(dirs[i]), max_t)
    if q.result:
        out_t[i] = q.t
        out_face[i] = q.face
        out_normal[i] = wp.normalize(q.normal)
    else:
        out_t[i] = wp.inf
        out_face[i] = -1
        out_normal[i] = wp.vec3(0.0, 0.0, 0.0)


@wp.kernel
def dsm_kernel(mesh: wp.uint64, x0: float, y0: float, gsd: float, nx: int, z_top: float,
               max_t: float, out_z: wp.array(dtype=wp.float32),
               out_face: wp.array(dtype=wp.int32)):
    """Top-down first-hit height per DSM cell; cell (r, c) centre is
    (x0 + (c + 0.5) gsd, y0 - (r + 0.5) gsd), row 0 at the north edge. NaN where no hit.
    """
    i = wp.tid()
    r = i // nx
    c = i % nx
    o = wp.vec3(x0 + (float(c) + 0.5) * gsd, y0 - (float(r) + 0.5) * gsd, z_top)
    q = wp.mesh_query_ray(mesh, o, wp.vec3(0.0, 0.0, -1.0), max_t)
    if q.result:
        out_z[i] = z_top - q.t
        out_face[i] = q.face
    else:
        out_z[i] = wp.nan
        out_face[i] = -1


@wp.kernel
def escape_kernel(mesh: wp.uint64, points: wp.array(dtype=wp.vec3),
                  normals: wp.array(dtype=wp.vec3), dirs: wp.array(dtype=wp.vec3),
                  eps: float, max_t: float, out_open: wp.array(dtype=wp.int32)):
    """Count the directions (of ``dirs``, in the normal's hemisphere) along which a point
    sees open sky or the front side of a surface. Points enclosed by a closed, outward
    oriented solid only see back faces and get 0.
    """
    i = wp.tid()
    n = normals[i]
    o = points[i] + n * eps
    count = int(0)  # noqa: UP018, RUF046 (a mutable Warp loop variable)
    for k in range(dirs.shape[0]):
        d = dirs[k]
        if wp.dot(d, n) > 0.0:
            q = wp.mesh_query_ray(mesh, o, d, max_t)
            if not q.result:
                count += 1
            elif wp.dot(q.normal, d) < 0.0:
                count += 1
    out_open[i] = count


@wp.kernel
def hit_uv_kernel(mesh: wp.uint64, corner_uv: wp.array(dtype=wp.vec2),
                  origins: wp.array(dtype=wp.vec3), dirs: wp.array(dtype=wp.vec3), max_t: float,
                  out_uv: wp.array(dtype=wp.vec2)):
    """Material coordinates interpolated at the first hit (the renderer's convention:
    corner 0 weight u, corner 1 weight v, corner 2 weight 1 - u - v); NaN on a miss.
    """
    i = wp.tid()
    q = wp.mesh_query_ray(mesh, origins[i], wp.normalize(dirs[i]), max_t)
    if q.result:
        f = q.face
        out_uv[i] = (corner_uv[3 * f] * q.u + corner_uv[3 * f + 1] * q.v
                     + corner_uv[3 * f + 2] * (1.0 - q.u - q.v))
    else:
        out_uv[i] = wp.vec2(wp.nan, wp.nan)
