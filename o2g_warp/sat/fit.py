"""Pinhole approximation of an RPC camera over a scene volume (like SatelliteSfM).

Steps, all float64:

1. Sample the crop: a regular grid of pixels over the whole image (corners included) at
   several heights between the scene's altitude bounds; localise each with the RPC and
   convert to local ENU metres.
2. DLT: a 3x4 projection matrix by SVD, in Hartley-normalised coordinates (points and
   pixels centred and scaled to unit RMS distance). This handles the focal length of
   about 1e6 px that a satellite 600+ km away needs.
3. Decompose into K (upper triangular), R, t (RQ decomposition), then refine a skew-free
   pinhole (fx, fy, cx, cy, R, camera centre) by Levenberg-Marquardt on the pixel residuals,
   still in normalised coordinates. The skew is absorbed by the rotation and an off-centre
   principal point; COLMAP's PINHOLE model cannot hold skew.

The fit is judged on a *separate*, denser check grid (pixel centres offset by half a grid
step from the fitting grid, heights in between too): mean and max reprojection error
against the RPC over the crop.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from o2g_warp.cameras import PinholeCamera
from o2g_warp.geo import GeoFrame, geodetic_to_enu
from o2g_warp.sat.io import SatImage
from o2g_warp.sat.rpc import RPC_TO_PINHOLE_PX


@dataclass
class FitReport:
    """Fit quality of one image (pixels).

    Attributes:
        name: Image name.
        mean_px: Mean reprojection error on the check grid.
        max_px: Maximum reprojection error on the check grid.
        rms_px: RMS error on the check grid.
        dlt_mean_px: Mean error of the DLT camera (with skew) on the check grid.
        n_fit: Points used for fitting.
        n_check: Points used for checking.
        skew_dlt: Skew of the DLT intrinsics (pixels), before it was removed.
    """

    name: str
    mean_px: float
    max_px: float
    rms_px: float
    dlt_mean_px: float
    n_fit: int
    n_check: int
    skew_dlt: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return dict(self.__dict__)


def sample_correspondences(sat: SatImage, frame: GeoFrame, n_xy: int, n_z: int,
                           offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """3D-2D correspondences of the RPC over the crop.

    Args:
        sat: The image (its RPC and altitude range).
        frame: Local frame the points are expressed in.
        n_xy: Grid points along each image axis.
        n_z: Height levels between ``sat.min_alt`` and ``sat.max_alt``.
        offset: Fraction of a grid step to shift the grid by (0.5 gives a check grid
            interleaved with the fitting grid; it then has ``n - 1`` points per axis).

    Returns:
        X: (N, 3) ENU metres.
        uv: (N, 2) pinhole pixel coordinates (top-left corner = (0, 0)).
    """
    def axis(n: int, size: int) -> np.ndarray:
        t = np.linspace(0.0, 1.0, n)
        if offset:
            t = (t[:-1] + offset * (t[1] - t[0]))
        return t * size

    u = axis(n_xy, sat.width)
    v = axis(n_xy, sat.height)
    tz = np.linspace(0.0, 1.0, n_z)
    if offset:
        tz = tz[:-1] + offset * (tz[1] - tz[0])
    z = sat.min_alt + tz * (sat.max_alt - sat.min_alt)
    U, V, Z = np.meshgrid(u, v, z, indexing="ij")
    U, V, Z = U.ravel(), V.ravel(), Z.ravel()
    lon, lat = sat.rpc.localize(U - RPC_TO_PINHOLE_PX, V - RPC_TO_PINHOLE_PX, Z)
    return geodetic_to_enu(lon, lat, Z, frame), np.stack([U, V], -1)


def _normaliser(x: np.ndarray) -> np.ndarray:
    """Similarity that centres ``x`` (N, d) and scales its RMS distance to sqrt(d)."""
    d = x.shape[1]
    c = x.mean(0)
    s = np.sqrt(d) / np.sqrt(((x - c) ** 2).sum(1).mean())
    T = np.eye(d + 1)
    T[:d, :d] *= s
    T[:d, d] = -s * c
    return T


def dlt(X: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Projection matrix by the normalised direct linear transform.

    Args:
        X: (N, 3) world points, N >= 6, not coplanar.
        uv: (N, 2) pixels.

    Returns:
        (3, 4) P with ``uv ~ P [X; 1]``.
    """
    Tx, Tu = _normaliser(X), _normaliser(uv)
    Xn = (np.c_[X, np.ones(len(X))] @ Tx.T)
    un = (np.c_[uv, np.ones(len(uv))] @ Tu.T)[:, :2]
    n = len(X)
    A = np.zeros((2 * n, 12))
    A[0::2, 0:4] = Xn
    A[0::2, 8:12] = -un[:, :1] * Xn
    A[1::2, 4:8] = Xn
    A[1::2, 8:12] = -un[:, 1:2] * Xn
    # Same null vector as the SVD of A, from the 12 x 12 triangular factor (faster).
    _, _, vt = np.linalg.svd(np.linalg.qr(A, mode="r"))
    Pn = vt[-1].reshape(3, 4)
    return np.linalg.inv(Tu) @ Pn @ Tx


def decompose(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split P into K (positive diagonal, K[2,2] = 1), a proper rotation R and t.

    Args:
        P: (3, 4) projection matrix.

    Returns:
        K (3, 3), R (3, 3), t (3,) with P ~ K [R | t] and points in front having z > 0
        when P's scale sign is chosen so that det(M) > 0.
    """
    if np.linalg.det(P[:, :3]) < 0:
        P = -P
    M = P[:, :3]
    # RQ via QR of the row-reversed transpose.
    flip = np.eye(3)[::-1]
    q, r = np.linalg.qr((flip @ M).T)
    K = flip @ r.T @ flip
    R = flip @ q.T
    S = np.diag(np.sign(np.diag(K)))
    K, R = K @ S, S @ R
    t = np.linalg.solve(K, P[:, 3])
    scale = K[2, 2]
    return K / scale, R, t


def project(K: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(N, 2) pixels of (N, 3) points through K [R | t]."""
    xc = X @ R.T + t
    uvw = xc @ K.T
    return uvw[:, :2] / uvw[:, 2:3]


def refine_pinhole(K0: np.ndarray, R0: np.ndarray, t0: np.ndarray, X: np.ndarray,
                   uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Skew-free pinhole refined by Levenberg-Marquardt from an initial K, R, t.

    Parameters are solved in a normalised frame: world points centred on their mean and
    scaled to unit RMS radius, pixels centred on the image points' mean and scaled likewise.
    In that frame the camera centre sits ~1e3-1e4 units away and the focal length is of
    the same order, which keeps the normal equations well conditioned in float64.

    Args:
        K0: (3, 3) initial intrinsics (skew is dropped).
        R0: (3, 3) initial rotation.
        t0: (3,) initial translation.
        X: (N, 3) world points.
        uv: (N, 2) target pixels.

    Returns:
        K (3, 3) without skew, R (3, 3), t (3,).
    """
    cx_, sx = X.mean(0), 1.0 / np.sqrt(((X - X.mean(0)) ** 2).sum(1).mean())
    cu, su = uv.mean(0), 1.0 / np.sqrt(((uv - uv.mean(0)) ** 2).sum(1).mean())
    Xn = (X - cx_) * sx
    un = (uv - cu) * su
    # Camera in the normalised frames: world X = Xn / sx + cx_, pixel u = un / su + cu.
    C0 = (-R0.T @ t0 - cx_) * sx
    k0 = np.array([K0[0, 0] * su, K0[1, 1] * su, (K0[0, 2] - cu[0]) * su,
                   (K0[1, 2] - cu[1]) * su])
    d0 = float(np.linalg.norm(C0))

    def unpack(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        R = Rotation.from_rotvec(p[4:7]).as_matrix() @ R0
        C = C0 + p[7:10] * d0 * 1e-3
        return p[:4], R, C

    def residual(p: np.ndarray) -> np.ndarray:
        k, R, C = unpack(p)
        xc = (Xn - C) @ R.T
        u = k[0] * xc[:, 0] / xc[:, 2] + k[2]
        v = k[1] * xc[:, 1] / xc[:, 2] + k[3]
        return np.concatenate([u - un[:, 0], v - un[:, 1]])

    p0 = np.concatenate([k0, np.zeros(6)])
    sol = least_squares(residual, p0, method="lm", x_scale="jac", xtol=1e-14, ftol=1e-14,
                        gtol=1e-14, max_nfev=1000)
    k, R, Cn = unpack(sol.x)
    fx, fy = k[0] / su, k[1] / su
    cx, cy = k[2] / su + cu[0], k[3] / su + cu[1]
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    # Re-orthonormalise (rotvec products stay orthogonal to ~1e-16 already).
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    C = Cn / sx + cx_
    return K, R, -R @ C


def fit_pinhole(sat: SatImage, frame: GeoFrame, n_xy: int = 21, n_z: int = 11
                ) -> tuple[PinholeCamera, FitReport]:
    """Fit a skew-free pinhole camera to an image's RPC over the crop.

    Args:
        sat: The image.
        frame: Local ENU frame of the scene.
        n_xy: Fitting grid points per image axis.
        n_z: Fitting height levels.

    Returns:
        camera: The pinhole (``name`` = ``sat.name``; pixel convention of
            :mod:`o2g_warp.cameras`).
        report: Errors on an interleaved check grid.
    """
    X, uv = sample_correspondences(sat, frame, n_xy, n_z)
    Xc, uvc = sample_correspondences(sat, frame, 2 * n_xy, max(n_z, 3), offset=0.5)
    P = dlt(X, uv)
    K0, R0, t0 = decompose(P)
    e_dlt = np.linalg.norm(project(K0, R0, t0, Xc) - uvc, axis=1)
    K, R, t = refine_pinhole(K0, R0, t0, X, uv)
    err = np.linalg.norm(project(K, R, t, Xc) - uvc, axis=1)
    cam = PinholeCamera(K, R, t, sat.width, sat.height, sat.name)
    rep = FitReport(name=sat.name, mean_px=float(err.mean()), max_px=float(err.max()),
                    rms_px=float(np.sqrt((err ** 2).mean())), dlt_mean_px=float(e_dlt.mean()),
                    n_fit=len(X), n_check=len(Xc), skew_dlt=float(K0[0, 1]))
    return cam, rep
