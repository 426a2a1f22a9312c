"""Warp ray-traced renders of a :class:`~o2g_warp.synth.city.City` (CPU by default).

One :class:`Renderer` holds the city as a ``wp.Mesh`` (BVH built once) and renders pinhole
cameras: shaded colour (sun with shadow rays, sky ambient, procedural textures), camera
z-depth, normals, object and material ids. Rows are split across threads, one Warp launch
per thread (a CPU launch runs on one core and releases the GIL); pixels do not depend on the
split, so 1 and 2 threads give identical images. Optional satellite degradation (optical
blur, haze, noise) is applied afterwards in NumPy with a seeded generator.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import warp as wp

from o2g_warp import warp_util
from o2g_warp.cameras import PinholeCamera
from o2g_warp.kernels import raytrace as rt
from o2g_warp.synth.city import City


@dataclass
class SatDegradation:
    """Satellite image degradation applied to a clean render.

    Attributes:
        blur_sigma_px: Gaussian PSF sigma (pixels); 0 disables.
        haze: Mix factor towards ``haze_color`` in [0, 1).
        haze_color: Airlight colour (RGB in [0, 1]).
        noise_std: Gaussian noise standard deviation (fraction of full scale).
        gain: Per-channel colour gain (radiometric difference between acquisitions).
    """

    blur_sigma_px: float = 0.6
    haze: float = 0.05
    haze_color: tuple[float, float, float] = (0.78, 0.8, 0.84)
    noise_std: float = 0.01
    gain: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def apply(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Degrade an image.

        Args:
            rgb: (H, W, 3) float32 in [0, 1].
            rng: Noise generator.

        Returns:
            (H, W, 3) float32 in [0, 1].
        """
        from scipy.ndimage import gaussian_filter

        out = np.asarray(rgb, np.float32)
        if self.blur_sigma_px > 0:
            out = gaussian_filter(out, sigma=(self.blur_sigma_px, self.blur_sigma_px, 0),
                                  mode="nearest")
        out = out * np.asarray(self.gain, np.float32)
        if self.haze > 0:
            out = out * (1 - self.haze) + np.asarray(self.haze_color, np.float32) * self.haze
        if self.noise_std > 0:
            out = out + rng.normal(0.0, self.noise_std, out.shape).astype(np.float32)
        return np.clip(out, 0.0, 1.0).astype(np.float32)


@dataclass
class RenderResult:
    """Per-pixel outputs of one render.

    Attributes:
        rgb: (H, W, 3) float32 colour in [0, 1] (gamma 2.2).
        depth: (H, W) float32 camera z of the first hit (metres), ``inf`` for sky.
        normal: (H, W, 3) float32 world unit normal facing the camera (0 for sky).
        object_id: (H, W) int32 object ids (-1 for sky).
        material_id: (H, W) int32 material ids (-1 for sky).
    """

    rgb: np.ndarray
    depth: np.ndarray
    normal: np.ndarray
    object_id: np.ndarray
    material_id: np.ndarray


def sun_direction(elevation_deg: float, azimuth_deg: float) -> np.ndarray:
    """Unit vector towards the sun; azimuth clockwise from north (+y), ENU axes.

    Returns:
        (3,) float64.
    """
    el, az = math.radians(elevation_deg), math.radians(azimuth_deg)
    return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])


def camera_struct(camera: PinholeCamera) -> rt.Camera:
    """Warp camera struct of a pinhole camera."""
    c = rt.Camera()
    c.Kinv = wp.mat33(*np.linalg.inv(camera.K).astype(np.float32).ravel())
    c.Rt = wp.mat33(*camera.R.T.astype(np.float32).ravel())
    c.center = wp.vec3(*camera.center.astype(np.float32))
    c.fwd = wp.vec3(*camera.forward.astype(np.float32))
    return c


class Renderer:
    """Ray tracer of one city.

    Args:
        city: The city to render.
        sun_elevation_deg: Default sun elevation.
        sun_azimuth_deg: Default sun azimuth (clockwise from north).
        shadows: Trace shadow rays.
        device: Warp device (default :func:`o2g_warp.warp_util.device`).
    """

    def __init__(self, city: City, sun_elevation_deg: float = 55.0,
                 sun_azimuth_deg: float = 150.0, shadows: bool = True,
                 device: str | None = None) -> None:
        warp_util.init()
        self.city = city
        self.device = device or warp_util.device()
        self.sun_elevation_deg = float(sun_elevation_deg)
        self.sun_azimuth_deg = float(sun_azimuth_deg)
        self.shadows = bool(shadows)
        d = self.device
        self.points = wp.array(city.vertices.astype(np.float32), dtype=wp.vec3, device=d)
        self.indices = wp.array(city.faces.astype(np.int32).ravel(), dtype=wp.int32, device=d)
        self.mesh = wp.Mesh(points=self.points, indices=self.indices)
        self.face_mat = wp.array(city.face_material.astype(np.int32), dtype=wp.int32, device=d)
        self.face_obj = wp.array(city.face_object.astype(np.int32), dtype=wp.int32, device=d)
        self.corner_uv = wp.array(city.corner_uv.reshape(-1, 2).astype(np.float32),
                                  dtype=wp.vec2, device=d)
        self.obj_color = wp.array(city.object_color.astype(np.float32), dtype=wp.vec3, device=d)
        self.obj_param = wp.array(city.object_param.astype(np.float32), dtype=wp.vec4, device=d)
        wp.load_module(rt, device=d)

    def lighting(self, sun_elevation_deg: float | None = None,
                 sun_azimuth_deg: float | None = None) -> rt.Lighting:
        """Lighting struct for the given (or default) sun angles."""
        el = self.sun_elevation_deg if sun_elevation_deg is None else sun_elevation_deg
        az = self.sun_azimuth_deg if sun_azimuth_deg is None else sun_azimuth_deg
        L = rt.Lighting()
        L.sun_dir = wp.vec3(*sun_direction(el, az).astype(np.float32))
        L.sun_color = wp.vec3(1.05, 1.0, 0.92)
        L.sky_color = wp.vec3(0.28, 0.32, 0.38)
        L.bounce_color = wp.vec3(0.08, 0.08, 0.07)
        L.detail = float(self.city.texture_detail)
        L.shadows = 1 if self.shadows else 0
        L.max_t = 1.0e6
        L.eps = 0.02
        return L

    def render(self, camera: PinholeCamera, threads: int = 2,
               degrade: SatDegradation | None = None, rng_seed: int = 0, *, spp: int = 1,
               sun_elevation_deg: float | None = None,
               sun_azimuth_deg: float | None = None) -> RenderResult:
        """Render one camera.

        Args:
            camera: Pinhole camera (OpenCV axes, metres).
            threads: Number of row bands rendered concurrently (>= 1).
            degrade: Satellite degradation for ``rgb`` (depth and ids stay clean).
            rng_seed: Seed of the degradation noise.
            spp: Colour samples per pixel along each axis (spp**2 rays per pixel).
            sun_elevation_deg: Override of the renderer's sun elevation.
            sun_azimuth_deg: Override of the renderer's sun azimuth.

        Returns:
            The per-pixel outputs.
        """
        if threads < 1 or spp < 1:
            raise ValueError(f"threads ({threads}) and spp ({spp}) must be >= 1")
        W, H = camera.width, camera.height
        cam = camera_struct(camera)
        light = self.lighting(sun_elevation_deg, sun_azimuth_deg)
        bands = np.linspace(0, H, min(threads, H) + 1).round().astype(int)
        d = self.device

        def run(k: int) -> tuple[np.ndarray, ...]:
            r0, r1 = int(bands[k]), int(bands[k + 1])
            n = (r1 - r0) * W
            rgb = wp.empty(n, dtype=wp.vec3, device=d)
            depth = wp.empty(n, dtype=wp.float32, device=d)
            nrm = wp.empty(n, dtype=wp.vec3, device=d)
            obj = wp.empty(n, dtype=wp.int32, device=d)
            mat = wp.empty(n, dtype=wp.int32, device=d)
            if n > 0:
                wp.launch(rt.render_kernel, dim=n, device=d,
                          inputs=[self.mesh.id, self.face_mat, self.face_obj, self.corner_uv,
                                  self.obj_color, self.obj_param, cam, light, r0, W, int(spp)],
                          outputs=[rgb, depth, nrm, obj, mat])
                wp.synchronize_device(d)
            return rgb.numpy(), depth.numpy(), nrm.numpy(), obj.numpy(), mat.numpy()

        nb = len(bands) - 1
        if nb == 1:
            parts = [run(0)]
        else:
            with ThreadPoolExecutor(max_workers=nb) as ex:
                parts = list(ex.map(run, range(nb)))
        rgb, depth, nrm, obj, mat = (np.concatenate([p[i] for p in parts]) for i in range(5))
        out = RenderResult(rgb=rgb.reshape(H, W, 3).astype(np.float32),
                           depth=depth.reshape(H, W).astype(np.float32),
                           normal=nrm.reshape(H, W, 3).astype(np.float32),
                           object_id=obj.reshape(H, W).astype(np.int32),
                           material_id=mat.reshape(H, W).astype(np.int32))
        if degrade is not None:
            out.rgb = degrade.apply(out.rgb, np.random.default_rng(rng_seed))
        return out


class RayCaster:
    """First-hit queries against an arbitrary triangle mesh (GT DSMs, visibility).

    Args:
        vertices: (V, 3) world positions (metres).
        faces: (F, 3) vertex indices.
        device: Warp device (default :func:`o2g_warp.warp_util.device`).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, device: str | None = None
                 ) -> None:
        warp_util.init()
        self.device = device or warp_util.device()
        v = np.asarray(vertices, np.float32).reshape(-1, 3)
        f = np.asarray(faces, np.int32).reshape(-1, 3)
        if len(f) == 0:
            raise ValueError("RayCaster needs at least one face")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError("face indices out of range")
        self.points = wp.array(v, dtype=wp.vec3, device=self.device)
        self.indices = wp.array(f.ravel(), dtype=wp.int32, device=self.device)
        self.mesh = wp.Mesh(points=self.points, indices=self.indices)

    def cast(self, origins: np.ndarray, dirs: np.ndarray, max_t: float = 1e6
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First hits of rays.

        Args:
            origins: (N, 3) ray origins.
            dirs: (N, 3) directions (normalised inside).
            max_t: Ray length limit (metres).

        Returns:
            t: (N,) float32 hit distance along the unit direction (``inf`` on a miss).
            face: (N,) int32 face index (-1 on a miss).
            normal: (N, 3) float32 unit geometric normal of the hit face.
        """
        o = np.ascontiguousarray(origins, np.float32).reshape(-1, 3)
        dd = np.ascontiguousarray(dirs, np.float32).reshape(-1, 3)
        n = len(o)
        d = self.device
        t = wp.empty(n, dtype=wp.float32, device=d)
        f = wp.empty(n, dtype=wp.int32, device=d)
        nrm = wp.empty(n, dtype=wp.vec3, device=d)
        if n:
            wp.launch(rt.cast_rays_kernel, dim=n, device=d,
                      inputs=[self.mesh.id, wp.array(o, dtype=wp.vec3, device=d),
                              wp.array(dd, dtype=wp.vec3, device=d), float(max_t)],
                      outputs=[t, f, nrm])
        return t.numpy(), f.numpy(), nrm.numpy()

    def hit_uv(self, corner_uv: np.ndarray, origins: np.ndarray, dirs: np.ndarray,
               max_t: float = 1e6) -> np.ndarray:
        """Per-corner attributes interpolated at the first hit, as the renderer does.

        Args:
            corner_uv: (F, 3, 2) attribute per face corner.
            origins: (N, 3) ray origins.
            dirs: (N, 3) directions.
            max_t: Ray length limit.

        Returns:
            (N, 2) float32 interpolated attributes (NaN on a miss).
        """
        d = self.device
        n = len(origins)
        out = wp.empty(n, dtype=wp.vec2, device=d)
        wp.launch(rt.hit_uv_kernel, dim=n, device=d,
                  inputs=[self.mesh.id,
                          wp.array(np.asarray(corner_uv, np.float32).reshape(-1, 2),
                                   dtype=wp.vec2, device=d),
                          wp.array(np.asarray(origins, np.float32), dtype=wp.vec3, device=d),
                          wp.array(np.asarray(dirs, np.float32), dtype=wp.vec3, device=d),
                          float(max_t)], outputs=[out])
        return out.numpy()

    def dsm(self, x0: float, y_top: float, gsd: float, shape: tuple[int, int],
            z_top: float = 1.0e4) -> tuple[np.ndarray, np.ndarray]:
        """Top-down first-hit heights on a north-up raster.

        Args:
            x0: West edge of the raster (metres).
            y_top: North edge of the raster (metres).
            gsd: Cell size (metres).
            shape: (rows, cols).
            z_top: Height the vertical rays start from.

        Returns:
            z: (rows, cols) float32 heights (NaN where nothing is hit).
            face: (rows, cols) int32 hit face (-1 where nothing is hit).
        """
        rows, cols = shape
        d = self.device
        z = wp.empty(rows * cols, dtype=wp.float32, device=d)
        f = wp.empty(rows * cols, dtype=wp.int32, device=d)
        wp.launch(rt.dsm_kernel, dim=rows * cols, device=d,
                  inputs=[self.mesh.id, float(x0), float(y_top), float(gsd), int(cols),
                          float(z_top), float(2 * z_top + 1e4)], outputs=[z, f])
        return z.numpy().reshape(rows, cols), f.numpy().reshape(rows, cols)

    def open_directions(self, points: np.ndarray, normals: np.ndarray, dirs: np.ndarray,
                        eps: float = 0.05, max_t: float = 1e5) -> np.ndarray:
        """How many of ``dirs`` (in each normal's hemisphere) see open sky from each point.

        Args:
            points: (N, 3) surface points.
            normals: (N, 3) outward unit normals.
            dirs: (K, 3) unit test directions.
            eps: Offset of ray origins along the normal (metres).
            max_t: Ray length limit.

        Returns:
            (N,) int32 counts; 0 for points enclosed by geometry.
        """
        d = self.device
        n = len(points)
        out = wp.empty(n, dtype=wp.int32, device=d)
        if n:
            wp.launch(rt.escape_kernel, dim=n, device=d,
                      inputs=[self.mesh.id,
                              wp.array(np.asarray(points, np.float32), dtype=wp.vec3, device=d),
                              wp.array(np.asarray(normals, np.float32), dtype=wp.vec3, device=d),
                              wp.array(np.asarray(dirs, np.float32), dtype=wp.vec3, device=d),
                              float(eps), float(max_t)], outputs=[out])
        return out.numpy()
