"""Pinhole cameras in the OpenCV convention (x right, y down, z forward), float64.

A world point X maps to camera coordinates ``Xc = R @ X + t`` and to pixels
``u = K @ Xc / Xc_z``. Pixel centres are at integer coordinates + 0.5 in the continuous
frame used here (COLMAP's convention: the top-left corner of the image is (0, 0)).
Conversions to and from NeRF-style frames (OpenGL camera axes, camera-to-world) live here;
pycolmap conversions are in :mod:`o2g_warp.colmap_io`.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp.atomic import write_json
from o2g_warp.errors import InputError

_CV_TO_GL = np.diag([1.0, -1.0, -1.0])


def _check_finite(name: str, value: np.ndarray, source: str | None) -> None:
    if not np.all(np.isfinite(value)):
        raise InputError(source, f"camera {name} contains NaN or Inf")


@dataclass
class PinholeCamera:
    """A calibrated pinhole camera.

    Attributes:
        K: (3, 3) intrinsics in pixels (fx, fy, cx, cy; zero skew expected but not required).
        R: (3, 3) world-to-camera rotation.
        t: (3,) world-to-camera translation (metres).
        width: Image width in pixels.
        height: Image height in pixels.
        name: Image file name this camera belongs to.
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    name: str = ""
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)
        self.width = int(self.width)
        self.height = int(self.height)
        self.validate()

    def validate(self, source: str | None = None) -> None:
        """Check finiteness, a proper rotation and a positive image size.

        Args:
            source: File name to put in the error message.

        Raises:
            InputError: Naming ``source`` and the problem.
        """
        for nm, v in (("K", self.K), ("R", self.R), ("t", self.t)):
            _check_finite(nm, v, source)
        if self.width <= 0 or self.height <= 0:
            raise InputError(source, f"camera {self.name!r} has image size "
                                     f"{self.width}x{self.height}")
        if self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            raise InputError(source, f"camera {self.name!r} has non-positive focal length")
        err = np.abs(self.R @ self.R.T - np.eye(3)).max()
        det = float(np.linalg.det(self.R))
        if err > 1e-6 or det < 0:
            raise InputError(source, f"camera {self.name!r}: R is not a rotation "
                                     f"(|R R^T - I| = {err:.2e}, det = {det:.3f})")

    # Basic quantities --------------------------------------------------------------------
    @property
    def fx(self) -> float:
        """Focal length along x (pixels)."""
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        """Focal length along y (pixels)."""
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        """Principal point x (pixels)."""
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        """Principal point y (pixels)."""
        return float(self.K[1, 2])

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates, ``-R^T t``."""
        return -self.R.T @ self.t

    @property
    def forward(self) -> np.ndarray:
        """(3,) unit viewing direction (camera +z) in world coordinates."""
        return self.R[2].copy()

    @property
    def P(self) -> np.ndarray:
        """(3, 4) projection matrix ``K [R | t]``."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    def world_to_camera(self, X: np.ndarray) -> np.ndarray:
        """Transform points to camera coordinates.

        Args:
            X: (..., 3) world points.

        Returns:
            (..., 3) camera-frame points.
        """
        return np.asarray(X, np.float64) @ self.R.T + self.t

    def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points to pixels.

        Args:
            X: (..., 3) world points (metres).

        Returns:
            uv: (..., 2) pixel coordinates (x, y).
            depth: (...,) z in the camera frame (metres); <= 0 is behind the camera.
        """
        Xc = self.world_to_camera(X)
        z = Xc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = Xc[..., 0] / z
            y = Xc[..., 1] / z
        u = self.K[0, 0] * x + self.K[0, 1] * y + self.K[0, 2]
        v = self.K[1, 1] * y + self.K[1, 2]
        return np.stack([u, v], axis=-1), z

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Lift pixels with z-depth to world points (inverse of :meth:`project`).

        Args:
            uv: (..., 2) pixel coordinates.
            depth: (...,) z in the camera frame (metres).

        Returns:
            (..., 3) world points.
        """
        uv = np.asarray(uv, np.float64)
        d = np.asarray(depth, np.float64)
        y = (uv[..., 1] - self.K[1, 2]) / self.K[1, 1]
        x = (uv[..., 0] - self.K[0, 2] - self.K[0, 1] * y) / self.K[0, 0]
        Xc = np.stack([x * d, y * d, d], axis=-1)
        return (Xc - self.t) @ self.R

    def pixel_rays(self, uv: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """World-space rays through pixels.

        Args:
            uv: (..., 2) pixel coordinates; default: all pixel centres, shape (H, W, 2).

        Returns:
            origins: (..., 3) ray origins (the camera centre).
            dirs: (..., 3) unit directions.
        """
        if uv is None:
            xs = np.arange(self.width) + 0.5
            ys = np.arange(self.height) + 0.5
            uv = np.stack(np.meshgrid(xs, ys), axis=-1)
        pts = self.unproject(uv, np.ones(np.shape(uv)[:-1]))
        c = self.center
        d = pts - c
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return np.broadcast_to(c, d.shape).copy(), d

    def fov_deg(self) -> tuple[float, float]:
        """Horizontal and vertical field of view in degrees."""
        return (math.degrees(2 * math.atan(self.width / (2 * self.fx))),
                math.degrees(2 * math.atan(self.height / (2 * self.fy))))

    def scaled(self, factor: float) -> PinholeCamera:
        """The same camera for an image resized by ``factor`` (both axes)."""
        S = np.diag([factor, factor, 1.0])
        return PinholeCamera(S @ self.K, self.R, self.t, round(self.width * factor),
                             round(self.height * factor), self.name, dict(self.meta))

    # Construction ------------------------------------------------------------------------
    @staticmethod
    def look_at(eye: Sequence[float], target: Sequence[float], up: Sequence[float],
                fov_x_deg: float, width: int, height: int, name: str = "") -> PinholeCamera:
        """Camera at ``eye`` looking at ``target`` with square pixels.

        Args:
            eye: (3,) camera centre.
            target: (3,) point on the optical axis.
            up: (3,) world direction that appears as image "up".
            fov_x_deg: Horizontal field of view (degrees).
            width: Image width (pixels).
            height: Image height (pixels).
            name: Image name.

        Returns:
            The camera.
        """
        eye_a = np.asarray(eye, np.float64)
        fwd = np.asarray(target, np.float64) - eye_a
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, np.asarray(up, np.float64))
        if np.linalg.norm(right) < 1e-12:
            raise ValueError("look_at: up is parallel to the viewing direction")
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        R = np.stack([right, down, fwd])
        f = width / (2 * math.tan(math.radians(fov_x_deg) / 2))
        K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
        return PinholeCamera(K, R, -R @ eye_a, width, height, name)

    # NeRF frames -------------------------------------------------------------------------
    def to_nerf_frame(self) -> dict[str, Any]:
        """NeRF-style frame: ``fl_x, fl_y, cx, cy, w, h`` and a camera-to-world
        ``transform_matrix`` with OpenGL camera axes (x right, y up, z backward).
        """
        c2w = np.eye(4)
        c2w[:3, :3] = self.R.T @ _CV_TO_GL
        c2w[:3, 3] = self.center
        return {"file_path": self.name, "fl_x": self.fx, "fl_y": self.fy, "cx": self.cx,
                "cy": self.cy, "w": self.width, "h": self.height,
                "transform_matrix": c2w.tolist()}

    @staticmethod
    def from_nerf_frame(frame: dict[str, Any], defaults: dict[str, Any] | None = None,
                        source: str | None = None) -> PinholeCamera:
        """Inverse of :meth:`to_nerf_frame`.

        Args:
            frame: One entry of ``frames``.
            defaults: File-level intrinsics (``fl_x``, ``w``, ...) used when the frame
                lacks them.
            source: File name for error messages.

        Returns:
            The camera.

        Raises:
            InputError: Missing keys, wrong shapes or non-finite values.
        """
        d = dict(defaults or {})
        d.update(frame)
        try:
            c2w = np.asarray(d["transform_matrix"], dtype=np.float64)
            w, h = int(d["w"]), int(d["h"])
            fx = float(d["fl_x"])
            fy = float(d.get("fl_y", fx))
            cx = float(d.get("cx", w / 2))
            cy = float(d.get("cy", h / 2))
        except KeyError as e:
            raise InputError(source, f"frame {d.get('file_path', '?')!r} lacks key {e}") from e
        except (TypeError, ValueError) as e:
            raise InputError(source, f"frame {d.get('file_path', '?')!r}: {e}") from e
        if c2w.shape not in ((4, 4), (3, 4)):
            raise InputError(source, f"transform_matrix has shape {c2w.shape}, expected 4x4")
        _check_finite("transform_matrix", c2w, source)
        Rc2w = c2w[:3, :3] @ _CV_TO_GL
        R = Rc2w.T
        t = -R @ c2w[:3, 3]
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        cam = PinholeCamera.__new__(PinholeCamera)
        cam.K, cam.R, cam.t, cam.width, cam.height = K, R, t, w, h
        cam.name, cam.meta = str(d.get("file_path", "")), {}
        cam.validate(source)
        return cam

    # Plain dicts -------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (``K``, ``R``, ``t``, ``width``, ``height``, ``name``, ``meta``)."""
        return {"name": self.name, "width": self.width, "height": self.height,
                "K": self.K.tolist(), "R": self.R.tolist(), "t": self.t.tolist(),
                "meta": self.meta}

    @staticmethod
    def from_dict(d: dict[str, Any], source: str | None = None) -> PinholeCamera:
        """Inverse of :meth:`to_dict`; errors name ``source``."""
        try:
            cam = PinholeCamera.__new__(PinholeCamera)
            cam.K = np.asarray(d["K"], np.float64).reshape(3, 3)
            cam.R = np.asarray(d["R"], np.float64).reshape(3, 3)
            cam.t = np.asarray(d["t"], np.float64).reshape(3)
            cam.width, cam.height = int(d["width"]), int(d["height"])
            cam.name, cam.meta = str(d.get("name", "")), dict(d.get("meta", {}))
        except KeyError as e:
            raise InputError(source, f"camera lacks key {e}") from e
        except (TypeError, ValueError) as e:
            raise InputError(source, f"malformed camera: {e}") from e
        cam.validate(source)
        return cam


def save_cameras(path: str | os.PathLike[str], cameras: Sequence[PinholeCamera]) -> None:
    """Write cameras as JSON (``{"cameras": [...]}``) atomically."""
    write_json(path, {"cameras": [c.to_dict() for c in cameras]})


def load_cameras(path: str | os.PathLike[str]) -> list[PinholeCamera]:
    """Read cameras written by :func:`save_cameras`.

    Raises:
        InputError: Missing, truncated or malformed file.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "camera file not found")
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
        items = data["cameras"]
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(p, f"not valid JSON ({e})") from e
    except (KeyError, TypeError) as e:
        raise InputError(p, "expected an object with a 'cameras' list") from e
    if not isinstance(items, list):
        raise InputError(p, "'cameras' is not a list")
    return [PinholeCamera.from_dict(d, str(p)) for d in items]
