"""Scene geo-reference (``geo.json``): the local ENU frame and the scene's metric CRS.

The local frame is East-North-Up in metres with its origin at ``(lat_deg, lon_deg, alt_m)``
on the WGS84 ellipsoid. ``epsg`` names a metric CRS for raster output (UTM for real scenes)
or is ``None`` for synthetic scenes, which then live in the ENU frame only.
"""

from __future__ import annotations

import functools
import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp.atomic import write_json
from o2g_warp.errors import InputError


@dataclass
class GeoFrame:
    """Local frame and area of interest of a scene.

    Attributes:
        lat_deg: Origin latitude (degrees, WGS84).
        lon_deg: Origin longitude (degrees, WGS84).
        alt_m: Origin ellipsoidal height (metres).
        epsg: EPSG code of a metric CRS (e.g. 32617 for UTM 17N), or ``None``.
        aoi: (xmin, ymin, xmax, ymax) of the reconstruction area in ENU metres.
        z_range: (zmin, zmax) of the scene in ENU metres.
        extra: Free-form additions (source, notes).
    """

    lat_deg: float = 0.0
    lon_deg: float = 0.0
    alt_m: float = 0.0
    epsg: int | None = None
    aoi: tuple[float, float, float, float] = (-100.0, -100.0, 100.0, 100.0)
    z_range: tuple[float, float] = (-10.0, 100.0)
    extra: dict[str, Any] = field(default_factory=dict)

    def validate(self, source: str | os.PathLike[str] | None = None) -> None:
        """Check ranges and finiteness.

        Raises:
            InputError: Naming ``source`` and the bad value.
        """
        vals = [self.lat_deg, self.lon_deg, self.alt_m, *self.aoi, *self.z_range]
        if not all(math.isfinite(float(v)) for v in vals):
            raise InputError(source, "geo frame contains NaN or Inf")
        if not -90 <= self.lat_deg <= 90 or not -180 <= self.lon_deg <= 360:
            raise InputError(source, f"origin ({self.lat_deg}, {self.lon_deg}) out of range")
        x0, y0, x1, y1 = self.aoi
        if not (x1 > x0 and y1 > y0):
            raise InputError(source, f"aoi {self.aoi} is empty (need xmin<xmax, ymin<ymax)")
        if not self.z_range[1] > self.z_range[0]:
            raise InputError(source, f"z_range {self.z_range} is empty")

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write ``geo.json`` atomically."""
        self.validate(path)
        d = asdict(self)
        d["epsg"] = "none" if self.epsg is None else int(self.epsg)
        write_json(path, d)

    @staticmethod
    def load(path: str | os.PathLike[str]) -> GeoFrame:
        """Read ``geo.json``.

        Raises:
            InputError: Missing or malformed file.
        """
        p = Path(path)
        if not p.is_file():
            raise InputError(p, "geo.json not found")
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
            epsg = d.get("epsg", "none")
            g = GeoFrame(
                lat_deg=float(d["lat_deg"]), lon_deg=float(d["lon_deg"]),
                alt_m=float(d["alt_m"]),
                epsg=None if epsg in (None, "none") else int(epsg),
                aoi=tuple(float(v) for v in d["aoi"]),  # type: ignore[arg-type]
                z_range=tuple(float(v) for v in d["z_range"]),  # type: ignore[arg-type]
                extra=dict(d.get("extra", {})))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise InputError(p, f"not valid JSON ({e})") from e
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(p, f"malformed geo frame ({type(e).__name__}: {e})") from e
        if len(g.aoi) != 4 or len(g.z_range) != 2:
            raise InputError(p, "aoi needs 4 values and z_range 2")
        g.validate(p)
        return g


# Frame transforms (WGS84) ------------------------------------------------------------------
# Geodetic <-> ECEF go through pyproj (EPSG:4979 <-> EPSG:4978); ECEF <-> local ENU is the
# rotation of the tangent plane at the origin, written out here. All float64, metres/degrees.


@functools.cache
def _geodetic_ecef_transformers() -> tuple[Any, Any]:
    from pyproj import Transformer

    fwd = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    inv = Transformer.from_crs("EPSG:4978", "EPSG:4979", always_xy=True)
    return fwd, inv


def geodetic_to_ecef(lon_deg: Any, lat_deg: Any, alt_m: Any) -> np.ndarray:
    """WGS84 geodetic coordinates to Earth-centred Earth-fixed.

    Args:
        lon_deg: (...) longitude (degrees).
        lat_deg: (...) latitude (degrees).
        alt_m: (...) ellipsoidal height (metres).

    Returns:
        (..., 3) ECEF metres.
    """
    lon, lat, alt = np.broadcast_arrays(*(np.asarray(v, np.float64)
                                          for v in (lon_deg, lat_deg, alt_m)))
    x, y, z = _geodetic_ecef_transformers()[0].transform(lon, lat, alt)
    return np.stack([np.asarray(x), np.asarray(y), np.asarray(z)], -1)


def ecef_to_geodetic(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`geodetic_to_ecef`.

    Args:
        xyz: (..., 3) ECEF metres.

    Returns:
        (lon_deg, lat_deg, alt_m), each (...).
    """
    p = np.asarray(xyz, np.float64)
    lon, lat, alt = _geodetic_ecef_transformers()[1].transform(p[..., 0], p[..., 1], p[..., 2])
    return np.asarray(lon), np.asarray(lat), np.asarray(alt)


def enu_rotation(lat_deg: float, lon_deg: float) -> np.ndarray:
    """(3, 3) rotation whose rows are the East, North and Up unit vectors in ECEF."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sl, cl, sp, cp = math.sin(lon), math.cos(lon), math.sin(lat), math.cos(lat)
    return np.array([[-sl, cl, 0.0],
                     [-sp * cl, -sp * sl, cp],
                     [cp * cl, cp * sl, sp]])


def ecef_to_enu(xyz: np.ndarray, frame: GeoFrame) -> np.ndarray:
    """ECEF points to the frame's local ENU coordinates.

    Args:
        xyz: (..., 3) ECEF metres.
        frame: Origin of the local frame.

    Returns:
        (..., 3) ENU metres (x east, y north, z up).
    """
    origin = geodetic_to_ecef(frame.lon_deg, frame.lat_deg, frame.alt_m)
    return (np.asarray(xyz, np.float64) - origin) @ enu_rotation(frame.lat_deg,
                                                                 frame.lon_deg).T


def enu_to_ecef(enu: np.ndarray, frame: GeoFrame) -> np.ndarray:
    """Inverse of :func:`ecef_to_enu`: (..., 3) ENU metres to (..., 3) ECEF metres."""
    origin = geodetic_to_ecef(frame.lon_deg, frame.lat_deg, frame.alt_m)
    return np.asarray(enu, np.float64) @ enu_rotation(frame.lat_deg, frame.lon_deg) + origin


def geodetic_to_enu(lon_deg: Any, lat_deg: Any, alt_m: Any, frame: GeoFrame) -> np.ndarray:
    """Geodetic (degrees, metres) to (..., 3) local ENU metres."""
    return ecef_to_enu(geodetic_to_ecef(lon_deg, lat_deg, alt_m), frame)


def enu_to_geodetic(enu: np.ndarray, frame: GeoFrame
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(..., 3) local ENU metres to (lon_deg, lat_deg, alt_m), each (...)."""
    return ecef_to_geodetic(enu_to_ecef(enu, frame))


def utm_epsg_for(lat_deg: float, lon_deg: float) -> int:
    """EPSG code of the WGS84 UTM zone holding a point (326xx north, 327xx south).

    The Norway and Svalbard exceptions are ignored: a zone off by one is still a valid
    metric CRS for DSM output.
    """
    if not -80.0 <= lat_deg <= 84.0:
        raise ValueError(f"latitude {lat_deg} is outside the UTM range [-80, 84]")
    zone = math.floor((lon_deg + 180.0) / 6.0) % 60 + 1
    return (32600 if lat_deg >= 0 else 32700) + zone


def enu_to_crs(enu: np.ndarray, frame: GeoFrame, epsg: int | None = None) -> np.ndarray:
    """Local ENU points to a metric CRS (default: the frame's EPSG) with ellipsoidal height.

    Args:
        enu: (..., 3) ENU metres.
        frame: The local frame.
        epsg: Target CRS; ``None`` uses ``frame.epsg``.

    Returns:
        (..., 3) easting, northing, ellipsoidal height (metres).

    Raises:
        ValueError: When neither ``epsg`` nor ``frame.epsg`` is set.
    """
    from pyproj import Transformer

    code = frame.epsg if epsg is None else epsg
    if code is None:
        raise ValueError("the frame has no CRS (synthetic scene); pass epsg")
    lon, lat, alt = enu_to_geodetic(enu, frame)
    tr = Transformer.from_crs("EPSG:4979", f"EPSG:{int(code)}", always_xy=True)
    e, n = tr.transform(lon, lat)
    return np.stack([np.asarray(e), np.asarray(n), alt], -1)


# Coordinate reference systems of the outputs ------------------------------------------------
LOCAL_CRS_NAME = "o2g local ENU (synthetic scene)"
"""Name of the engineering CRS that synthetic scenes are written in."""


def is_georeferenced(frame: GeoFrame | None) -> bool:
    """Whether the frame is placed on the Earth (a real scene with a metric CRS).

    Synthetic scenes have no CRS; their ENU origin (0, 0, 0) is no place on the globe.
    """
    return frame is not None and frame.epsg is not None


def local_crs_wkt() -> str:
    """WKT (OGC WKT 1, which GDAL writes into GeoTIFF and LAS) of the local engineering
    CRS of synthetic scenes: x east, y north, metres, not tied to the Earth.
    """
    return (f'LOCAL_CS["{LOCAL_CRS_NAME}",LOCAL_DATUM["o2g synthetic scene",0],'
            'UNIT["metre",1,AUTHORITY["EPSG","9001"]],AXIS["Easting",EAST],'
            'AXIS["Northing",NORTH]]')


def horizontal_crs_wkt(frame: GeoFrame | None) -> str:
    """WKT of the frame's metric CRS (``EPSG:epsg``), or :func:`local_crs_wkt`."""
    if not is_georeferenced(frame):
        return local_crs_wkt()
    from pyproj import CRS

    assert frame is not None and frame.epsg is not None
    return str(CRS.from_epsg(int(frame.epsg)).to_wkt("WKT1_GDAL"))


def enu_to_ecef_matrix(frame: GeoFrame) -> np.ndarray:
    """(4, 4) column-vector matrix taking local ENU metres to ECEF (EPSG:4978) metres.

    ``ecef = M @ [e, n, u, 1]``: the columns of the rotation are the East, North and Up
    unit vectors at the origin, the translation is the origin's ECEF position.
    """
    m = np.eye(4)
    m[:3, :3] = enu_rotation(frame.lat_deg, frame.lon_deg).T
    m[:3, 3] = geodetic_to_ecef(frame.lon_deg, frame.lat_deg, frame.alt_m)
    return m
