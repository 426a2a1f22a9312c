"""Inputs of the MVS stage read from a workspace, with checks that name the bad file.

Only training views take part (``views.json`` split != "test"). Each image must have the
size its camera says; images are resized together with their cameras by
``MVSConfig.image_scale``.

The scene holds cameras and image files, not pixels: each image's header is checked when
the scene is loaded, and its pixels are read from the file whenever a view is needed
(:meth:`ViewFile.read`), one view at a time, so the stage's memory does not grow with the
number of views.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, overload

import numpy as np

from o2g_warp import logs
from o2g_warp.cameras import PinholeCamera
from o2g_warp.errors import InputError
from o2g_warp.geo import GeoFrame
from o2g_warp.workspace import Workspace

_log = logs.get("mvs")


def check_size(path: Path, width: int, height: int, cam: PinholeCamera,
               model: Path | None = None) -> None:
    """Raise unless the image at ``path``, ``width`` x ``height`` pixels, has the size of
    its camera ``cam`` (from the COLMAP model ``model``, named in the error when given).

    Raises:
        InputError: The sizes differ (naming the file).
    """
    if (height, width) != (cam.height, cam.width):
        where = f" in {model}" if model is not None else ""
        raise InputError(path, f"image is {width}x{height} pixels but its camera{where} says "
                               f"{cam.width}x{cam.height}; images and cameras must match")


@dataclass(frozen=True)
class ViewFile:
    """One view's image file and the resolutions the stage reads it at (no pixels held).

    Attributes:
        path: The image file.
        full_camera: Camera at the image's native resolution (the file must have its size).
        camera: Camera at the matched resolution.
        fine_camera: Camera at the refinement resolution (None without refinement).
        scaled: The matched image is a resize of the native one (``image_scale`` != 1).
        fine_scaled: The refinement image is a resize of the native one
            (``refine_scale`` != 1).
    """

    path: Path
    full_camera: PinholeCamera
    camera: PinholeCamera
    fine_camera: PinholeCamera | None = None
    scaled: bool = False
    fine_scaled: bool = False

    @property
    def name(self) -> str:
        """Image name."""
        return self.camera.name

    def read_native(self) -> np.ndarray:
        """(H, W, 3) float32 RGB in [0, 1] at the native resolution, read from the file.

        Raises:
            InputError: Missing, unreadable, or not the size of :attr:`full_camera`.
        """
        from o2g_warp.images import read_image

        img = read_image(self.path)
        check_size(self.path, img.shape[1], img.shape[0], self.full_camera)
        return img

    def matched(self, native: np.ndarray | None = None) -> np.ndarray:
        """(h, w, 3) float32 RGB at the matched resolution (of ``native`` when given, else
        read from the file).
        """
        img = self.read_native() if native is None else native
        return resize(img, self.camera.width, self.camera.height) if self.scaled else img

    def read(self) -> tuple[np.ndarray, np.ndarray | None]:
        """The image at the matched resolution, (h, w, 3) float32 RGB, and at the refinement
        resolution, (hf, wf, 3) float32 RGB or None without refinement; one file read.
        """
        native = self.read_native()
        fine = None
        if self.fine_camera is not None:
            fc = self.fine_camera
            fine = resize(native, fc.width, fc.height) if self.fine_scaled else native
        return self.matched(native), fine

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description without the path (:meth:`from_dict` takes one)."""
        return {"full_camera": self.full_camera.to_dict(), "camera": self.camera.to_dict(),
                "fine_camera": (self.fine_camera.to_dict() if self.fine_camera is not None
                                else None),
                "scaled": self.scaled, "fine_scaled": self.fine_scaled}

    @staticmethod
    def from_dict(d: dict[str, Any], path: Path, source: str | None = None) -> ViewFile:
        """Inverse of :meth:`to_dict` for the image at ``path``; errors name ``source``.

        Raises:
            InputError: ``d`` is not such a description.
        """
        try:
            fine = d["fine_camera"]
            return ViewFile(path, PinholeCamera.from_dict(d["full_camera"], source),
                            PinholeCamera.from_dict(d["camera"], source),
                            PinholeCamera.from_dict(fine, source) if fine else None,
                            bool(d["scaled"]), bool(d["fine_scaled"]))
        except (KeyError, TypeError) as e:
            raise InputError(source, f"not a view file description: {e}") from e


class LazyImages(Sequence[np.ndarray]):
    """A sequence of images each read when indexed (nothing is kept between reads).

    Args:
        n: Number of images.
        read: Index -> image, e.g. (H, W, 3) float32 RGB.
    """

    def __init__(self, n: int, read: Callable[[int], np.ndarray]) -> None:
        self._n = n
        self._read = read

    def __len__(self) -> int:
        return self._n

    @overload
    def __getitem__(self, i: int) -> np.ndarray: ...

    @overload
    def __getitem__(self, i: slice) -> list[np.ndarray]: ...

    def __getitem__(self, i: int | slice) -> np.ndarray | list[np.ndarray]:
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(self._n))]
        if not -self._n <= i < self._n:
            raise IndexError(i)
        return self._read(i % self._n)

    def __iter__(self) -> Iterator[np.ndarray]:
        return (self._read(k) for k in range(self._n))


@dataclass
class MVSScene:
    """Views ready for matching: cameras and image files; pixels are read per view when
    needed (:meth:`image`, :meth:`ViewFile.read`).

    Attributes:
        cameras: Cameras at the matched resolution.
        files: The image file of each camera (sizes checked when loaded).
        geo: The scene frame (aoi and z_range in ENU metres).
        full_cameras: The cameras at the images' native resolution.
        fine_cameras: Cameras at the refinement resolution (empty without refinement).
        warnings: Non-fatal problems found while loading.
    """

    cameras: list[PinholeCamera]
    files: list[ViewFile]
    geo: GeoFrame
    full_cameras: list[PinholeCamera] = field(default_factory=list)
    fine_cameras: list[PinholeCamera] = field(default_factory=list)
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

    def image(self, i: int) -> np.ndarray:
        """(h, w, 3) float32 RGB of view ``i`` at the matched resolution, read now."""
        return self.files[i].matched()

    def colour(self, i: int, width: int, height: int) -> np.ndarray:
        """(height, width, 3) float32 RGB of view ``i``: the matched image, resized when its
        size differs (a depth map at the refinement resolution), read now.
        """
        img = self.image(i)
        return resize(img, width, height) if img.shape[:2] != (height, width) else img

    def images(self) -> LazyImages:
        """Every view's :meth:`image`, each read when indexed."""
        return LazyImages(len(self.files), self.image)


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
    """Read cameras, the training images' headers and the frame of a workspace (the
    images' pixels are read when a view is used: :class:`ViewFile`).

    Args:
        ws: The workspace.
        image_scale: Resize factor for images and cameras.
        max_views: Keep at most this many views (0 = all), spread evenly over the names.
        fine_scale: Also read the images at this resize factor (refinement), if given.

    Returns:
        The scene.

    Raises:
        InputError: Missing model or image, fewer than two training views, an image whose
            header is unreadable or whose size differs from its camera.
    """
    from o2g_warp.colmap_io import read_model
    from o2g_warp.images import image_size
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
    cameras, files, fine_cams = [], [], []
    for cam in train:
        path = ws.images_dir / cam.name
        check_size(path, *image_size(path), cam, ws.sparse_dir)
        fc = None
        if fine_scale is not None:
            fc = cam.scaled(fine_scale) if fine_scale != 1.0 else cam
            fine_cams.append(fc)
        sc = cam.scaled(image_scale) if image_scale != 1.0 else cam
        cameras.append(sc)
        files.append(ViewFile(path, cam, sc, fc, scaled=image_scale != 1.0,
                              fine_scaled=fine_scale is not None and fine_scale != 1.0))
    return MVSScene(cameras, files, geo, full_cameras=list(train), fine_cameras=fine_cams)
