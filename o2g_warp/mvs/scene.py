"""Inputs of the MVS stage read from a workspace, with checks that name the bad file.

Only training views take part (``views.json`` split != "test"). Each image must have the
size its camera says; images are resized together with their cameras by
``MVSConfig.image_scale``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from o2g_warp import logs
from o2g_warp.cameras import PinholeCamera
from o2g_warp.errors import InputError
from o2g_warp.geo import GeoFrame
from o2g_warp.workspace import Workspace

_log = logs.get("mvs")


@dataclass
class MVSScene:
    """Views ready for matching.

    Attributes:
        cameras: Cameras at the matched resolution.
        images: (H, W, 3) float32 RGB per camera, at the matched resolution.
        geo: The scene frame (aoi and z_range in ENU metres).
        full_cameras: The cameras at the images' native resolution.
        fine_cameras: Cameras at the refinement resolution (empty without refinement).
        fine_images: (H, W, 3) float32 RGB at the refinement resolution.
        warnings: Non-fatal problems found while loading.
    """

    cameras: list[PinholeCamera]
    images: list[np.ndarray]
    geo: GeoFrame
    full_cameras: list[PinholeCamera] = field(default_factory=list)
    fine_cameras: list[PinholeCamera] = field(default_factory=list)
    fine_images: list[np.ndarray] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def names(self) -> list[str]:
        """Image names."""
        return [c.name for c in self.cameras]

    def gsd_m(self) -> float:
        """Median ground sampling distance at the matched resolution (metres per pixel)."""
        z = 0.5 * (self.geo.z_range[0] + self.geo.z_range[1])
        g = [abs(c.center[2] - z) / np.sqrt(c.fx * c.fy) for c in self.cameras]
        return float(np.median(g))


def resize(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """Antialiased bilinear resize of (H, W, C) float32 to (height, width, C)."""
    import torch

    t = torch.from_numpy(np.ascontiguousarray(image, np.float32)).permute(2, 0, 1)[None]
    out = torch.nn.functional.interpolate(t, size=(height, width), mode="bilinear",
                                          antialias=True, align_corners=False)
    return np.ascontiguousarray(out[0].permute(1, 2, 0).numpy())


def scene_frame(ws: Workspace, cameras: list[PinholeCamera], points: np.ndarray) -> GeoFrame:
    """``geo.json`` when present; else a frame from the sparse points (with a warning)."""
    if ws.geo_json.is_file():
        return GeoFrame.load(ws.geo_json)
    if len(points) < 10:
        raise InputError(ws.geo_json, "geo.json missing and the sparse model has too few "
                                      "points to bound the height sweep")
    lo = np.percentile(points, 2, axis=0)
    hi = np.percentile(points, 98, axis=0)
    _log.warning(f"o2g mvs: warning: {ws.geo_json} missing; aoi and z_range from sparse points")
    return GeoFrame(aoi=(lo[0], lo[1], hi[0], hi[1]), z_range=(lo[2], hi[2]))


def load_scene(ws: Workspace, image_scale: float = 1.0, max_views: int = 0,
               fine_scale: float | None = None) -> MVSScene:
    """Read cameras, training images and the frame of a workspace.

    Args:
        ws: The workspace.
        image_scale: Resize factor for images and cameras.
        max_views: Keep at most this many views (0 = all), spread evenly over the names.
        fine_scale: Also keep the images at this resize factor (refinement), if given.

    Returns:
        The scene.

    Raises:
        InputError: Missing model or image, fewer than two training views, an image whose
            size differs from its camera.
    """
    from o2g_warp.colmap_io import read_model
    from o2g_warp.images import read_image
    from o2g_warp.views import load_views

    cams, pts, _ = read_model(ws.sparse_dir)
    meta = load_views(ws.views_json)
    train = [c for c in cams if meta.get(c.name) is None or meta[c.name].split != "test"]
    if len(train) < 2:
        raise InputError(ws.sparse_dir, f"the scene has {len(train)} training image(s); "
                                        "multi-view stereo needs at least 2 overlapping views")
    if max_views and len(train) > max_views:
        pick = np.linspace(0, len(train) - 1, max_views).round().astype(int)
        train = [train[i] for i in sorted(set(pick.tolist()))]
    geo = scene_frame(ws, cams, pts)
    cameras, images, fine_cams, fine_imgs = [], [], [], []
    for cam in train:
        path = ws.images_dir / cam.name
        img = read_image(path)
        if img.shape[:2] != (cam.height, cam.width):
            raise InputError(path, f"image is {img.shape[1]}x{img.shape[0]} pixels but its "
                                   f"camera in {ws.sparse_dir} says {cam.width}x{cam.height}; "
                                   "images and cameras must match")
        if fine_scale is not None:
            fc = cam.scaled(fine_scale) if fine_scale != 1.0 else cam
            fine_cams.append(fc)
            fine_imgs.append(resize(img, fc.width, fc.height) if fc is not cam else img)
        if image_scale != 1.0:
            sc = cam.scaled(image_scale)
            img = resize(img, sc.width, sc.height)
        else:
            sc = cam
        cameras.append(sc)
        images.append(img)
    return MVSScene(cameras, images, geo, full_cameras=list(train), fine_cameras=fine_cams,
                    fine_images=fine_imgs)
