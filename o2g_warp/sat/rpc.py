"""Rational polynomial camera (RPC) models: projection and iterative localisation, float64.

An RPC maps geodetic coordinates (longitude, latitude in degrees, ellipsoidal height in
metres, WGS84) to image coordinates (column, row) in pixels::

    P = (lat - lat_offset) / lat_scale,  L = (lon - lon_offset) / lon_scale,
    H = (alt - alt_offset) / alt_scale
    row = row_scale * num_r(L, P, H) / den_r(L, P, H) + row_offset
    col = col_scale * num_c(L, P, H) / den_c(L, P, H) + col_offset

Each polynomial has the 20 cubic terms in the RPC00B order (NITF STDI-0002, also used by
GDAL, rpcm and the Sat-NeRF JSON files)::

    1, L, P, H, LP, LH, PH, L^2, P^2, H^2, PLH, L^3, LP^2, LH^2, L^2P, P^3, PH^2, L^2H,
    P^2H, H^3

Pixel convention: RPC image coordinate (0, 0) is the *centre* of the top-left pixel. The
pinhole cameras of this project put (0, 0) at the top-left *corner* (COLMAP), so a pinhole
pixel is the RPC pixel plus :data:`RPC_TO_PINHOLE_PX` in both axes.

This is our own implementation (no rpcm at run time); ``tests/test_sat_rpc.py`` compares it
with rpcm where rpcm can be imported.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from o2g_warp.errors import InputError

RPC_TO_PINHOLE_PX = 0.5
"""Add to RPC (column, row) to get pinhole/COLMAP pixel coordinates."""

N_TERMS = 20

_SCALARS = ("row_offset", "row_scale", "col_offset", "col_scale", "lat_offset", "lat_scale",
            "lon_offset", "lon_scale", "alt_offset", "alt_scale")
_POLYS = ("row_num", "row_den", "col_num", "col_den")


def monomials(L: np.ndarray, P: np.ndarray, H: np.ndarray) -> np.ndarray:
    """The 20 RPC00B terms of normalised coordinates.

    Args:
        L: (...) normalised longitude.
        P: (...) normalised latitude.
        H: (...) normalised height.

    Returns:
        (20, ...) terms in RPC00B order.
    """
    one = np.ones_like(L)
    return np.stack([
        one, L, P, H, L * P, L * H, P * H, L * L, P * P, H * H,
        P * L * H, L ** 3, L * P * P, L * H * H, L * L * P, P ** 3, P * H * H, L * L * H,
        P * P * H, H ** 3])


def monomial_derivatives(L: np.ndarray, P: np.ndarray, H: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Derivatives of :func:`monomials` with respect to L and P.

    Args:
        L: (...) normalised longitude.
        P: (...) normalised latitude.
        H: (...) normalised height.

    Returns:
        (dL, dP): each (20, ...).
    """
    z = np.zeros_like(L)
    one = np.ones_like(L)
    dL = np.stack([
        z, one, z, z, P, H, z, 2 * L, z, z,
        P * H, 3 * L * L, P * P, H * H, 2 * L * P, z, z, 2 * L * H, z, z])
    dP = np.stack([
        z, z, one, z, L, z, H, z, 2 * P, z,
        L * H, z, 2 * L * P, z, L * L, 3 * P * P, H * H, z, 2 * P * H, z])
    return dL, dP


def _as_float(d: Mapping[str, Any], key: str, source: str | None) -> float:
    try:
        v = float(d[key])
    except KeyError:
        raise InputError(source, f"RPC lacks {key!r}") from None
    except (TypeError, ValueError, OverflowError):
        raise InputError(source, f"RPC {key!r} is not a number: {str(d[key])[:40]!r}") from None
    if not math.isfinite(v):
        raise InputError(source, f"RPC {key!r} is NaN or infinite")
    return v


def _as_poly(d: Mapping[str, Any], key: str, source: str | None) -> np.ndarray:
    if key not in d:
        raise InputError(source, f"RPC lacks the {key!r} coefficients")
    try:
        a = np.asarray(d[key], dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise InputError(source, f"RPC {key!r} coefficients are not numbers") from None
    if a.shape != (N_TERMS,):
        raise InputError(source, f"RPC {key!r} has {a.size} coefficients, expected {N_TERMS}")
    if not np.all(np.isfinite(a)):
        raise InputError(source, f"RPC {key!r} coefficients contain NaN or Inf")
    return a


@dataclass(frozen=True)
class RPCModel:
    """An RPC camera (forward model only; localisation is iterative).

    Attributes:
        row_num, row_den, col_num, col_den: (20,) float64 coefficients, RPC00B order.
        row_offset, row_scale, col_offset, col_scale: Image normalisation (pixels).
        lat_offset, lat_scale, lon_offset, lon_scale: Ground normalisation (degrees).
        alt_offset, alt_scale: Height normalisation (metres).
    """

    row_num: np.ndarray
    row_den: np.ndarray
    col_num: np.ndarray
    col_den: np.ndarray
    row_offset: float
    row_scale: float
    col_offset: float
    col_scale: float
    lat_offset: float
    lat_scale: float
    lon_offset: float
    lon_scale: float
    alt_offset: float
    alt_scale: float

    # Construction ------------------------------------------------------------------------
    @staticmethod
    def from_dict(d: Mapping[str, Any], source: str | None = None) -> RPCModel:
        """Build from the Sat-NeRF ``rpc`` object (keys as the attribute names).

        Args:
            d: Mapping with the ten offsets/scales and four 20-element lists.
            source: File name for error messages.

        Returns:
            The model.

        Raises:
            InputError: Missing or extra coefficients, zero scales, NaNs.
        """
        if not isinstance(d, Mapping):
            raise InputError(source, "RPC is not an object")
        kw: dict[str, Any] = {k: _as_float(d, k, source) for k in _SCALARS}
        kw.update({k: _as_poly(d, k, source) for k in _POLYS})
        model = RPCModel(**kw)
        model.validate(source)
        return model

    @staticmethod
    def from_gdal(rpcs: Any, source: str | None = None) -> RPCModel:
        """Build from GDAL RPC metadata (a ``rasterio.rpc.RPC`` or its ``to_dict()``).

        Args:
            rpcs: Object with GDAL names (``line_off``, ``samp_num_coeff``, ...).
            source: File name for error messages.

        Returns:
            The model.

        Raises:
            InputError: Missing or malformed tags.
        """
        g = rpcs.to_dict() if hasattr(rpcs, "to_dict") else dict(rpcs)
        names = {"row_offset": "line_off", "row_scale": "line_scale",
                 "col_offset": "samp_off", "col_scale": "samp_scale",
                 "lat_offset": "lat_off", "lat_scale": "lat_scale",
                 "lon_offset": "long_off", "lon_scale": "long_scale",
                 "alt_offset": "height_off", "alt_scale": "height_scale",
                 "row_num": "line_num_coeff", "row_den": "line_den_coeff",
                 "col_num": "samp_num_coeff", "col_den": "samp_den_coeff"}
        missing = [v for v in names.values() if v not in g]
        if missing:
            raise InputError(source, f"RPC tags lack {', '.join(missing)}")
        return RPCModel.from_dict({k: g[v] for k, v in names.items()}, source)

    def to_dict(self) -> dict[str, Any]:
        """Sat-NeRF ``rpc`` object (inverse of :meth:`from_dict`)."""
        out: dict[str, Any] = {k: float(getattr(self, k)) for k in _SCALARS}
        out.update({k: getattr(self, k).tolist() for k in _POLYS})
        return out

    def validate(self, source: str | None = None) -> None:
        """Check scales and denominators.

        Raises:
            InputError: A zero scale or a zero constant denominator term.
        """
        for k in ("row_scale", "col_scale", "lat_scale", "lon_scale", "alt_scale"):
            if getattr(self, k) == 0.0:
                raise InputError(source, f"RPC {k!r} is zero")
        for k in ("row_den", "col_den"):
            if getattr(self, k)[0] == 0.0:
                raise InputError(source, f"RPC {k!r} has a zero constant term")

    def shifted(self, d_col: float, d_row: float) -> RPCModel:
        """The same model with image coordinates translated (e.g. for a crop).

        Args:
            d_col: Added to every projected column (pixels).
            d_row: Added to every projected row (pixels).

        Returns:
            A new model.
        """
        kw = {k: getattr(self, k) for k in (*_SCALARS, *_POLYS)}
        kw["col_offset"] += d_col
        kw["row_offset"] += d_row
        return RPCModel(**kw)

    # Normalisation -----------------------------------------------------------------------
    def _normalise_ground(self, lon: Any, lat: Any, alt: Any
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        lon_a, lat_a, alt_a = np.broadcast_arrays(np.asarray(lon, np.float64),
                                                  np.asarray(lat, np.float64),
                                                  np.asarray(alt, np.float64))
        return ((lon_a - self.lon_offset) / self.lon_scale,
                (lat_a - self.lat_offset) / self.lat_scale,
                (alt_a - self.alt_offset) / self.alt_scale)

    # Projection --------------------------------------------------------------------------
    def project(self, lon: Any, lat: Any, alt: Any) -> tuple[np.ndarray, np.ndarray]:
        """Project ground points to the image.

        Args:
            lon: (...) longitude (degrees).
            lat: (...) latitude (degrees).
            alt: (...) ellipsoidal height (metres); broadcast with lon and lat.

        Returns:
            (col, row): each (...) float64, RPC pixel convention.
        """
        L, P, H = self._normalise_ground(lon, lat, alt)
        m = monomials(L, P, H)
        col = np.tensordot(self.col_num, m, 1) / np.tensordot(self.col_den, m, 1)
        row = np.tensordot(self.row_num, m, 1) / np.tensordot(self.row_den, m, 1)
        return col * self.col_scale + self.col_offset, row * self.row_scale + self.row_offset

    def _normalised_image_and_jacobian(self, L: np.ndarray, P: np.ndarray, H: np.ndarray
                                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Normalised (c, r) and d(c, r)/d(L, P) as (..., 2) and (..., 2, 2)."""
        m = monomials(L, P, H)
        dL, dP = monomial_derivatives(L, P, H)
        out = []
        jac = []
        for num, den in ((self.col_num, self.col_den), (self.row_num, self.row_den)):
            n, d = np.tensordot(num, m, 1), np.tensordot(den, m, 1)
            v = n / d
            out.append(v)
            jac.append([(np.tensordot(num, dL, 1) - v * np.tensordot(den, dL, 1)) / d,
                        (np.tensordot(num, dP, 1) - v * np.tensordot(den, dP, 1)) / d])
        J = np.stack([np.stack(jac[0], -1), np.stack(jac[1], -1)], -2)
        return np.stack(out, -1), J, m

    def localize(self, col: Any, row: Any, alt: Any, tol_px: float = 1e-10,
                 max_iter: int = 30) -> tuple[np.ndarray, np.ndarray]:
        """Ground position of image points at given heights (Newton iteration).

        Args:
            col: (...) column (RPC pixels).
            row: (...) row (RPC pixels).
            alt: (...) ellipsoidal height (metres); broadcast with col and row.
            tol_px: Stop when every point's image residual is below this (pixels).
            max_iter: Iteration limit.

        Returns:
            (lon, lat): each (...) float64 degrees.

        Raises:
            ValueError: When the iteration does not converge (point far outside the
                model's domain).
        """
        c_a, r_a, h_a = np.broadcast_arrays(np.asarray(col, np.float64),
                                            np.asarray(row, np.float64),
                                            np.asarray(alt, np.float64))
        target = np.stack([(c_a - self.col_offset) / self.col_scale,
                           (r_a - self.row_offset) / self.row_scale], -1)
        H = (h_a - self.alt_offset) / self.alt_scale
        L = np.zeros_like(H)
        P = np.zeros_like(H)
        scale = np.array([abs(self.col_scale), abs(self.row_scale)])
        for _ in range(max_iter):
            val, J, _m = self._normalised_image_and_jacobian(L, P, H)
            res = target - val
            if np.all(np.abs(res) * scale < tol_px):
                break
            step = np.linalg.solve(J, res[..., None])[..., 0]
            L = L + step[..., 0]
            P = P + step[..., 1]
        else:
            val, _, _ = self._normalised_image_and_jacobian(L, P, H)
            worst = float(np.max(np.abs(target - val) * scale))
            if not worst < max(tol_px, 1e-6):
                raise ValueError(f"RPC localisation did not converge (residual {worst:.3g} px)")
        return L * self.lon_scale + self.lon_offset, P * self.lat_scale + self.lat_offset

    def image_domain(self) -> tuple[float, float, float, float]:
        """(col_min, row_min, col_max, row_max) of the model's normalisation box (pixels)."""
        return (self.col_offset - abs(self.col_scale), self.row_offset - abs(self.row_scale),
                self.col_offset + abs(self.col_scale), self.row_offset + abs(self.row_scale))
