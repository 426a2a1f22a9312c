"""Scene geo-reference (``geo.json``): the local ENU frame and the scene's metric CRS.

The local frame is East-North-Up in metres with its origin at ``(lat_deg, lon_deg, alt_m)``
on the WGS84 ellipsoid. ``epsg`` names a metric CRS for raster output (UTM for real scenes)
or is ``None`` for synthetic scenes, which then live in the ENU frame only.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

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
