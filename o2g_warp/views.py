"""Per-image metadata (``views.json``): split, sun angles, acquisition date, GSD."""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from o2g_warp.atomic import write_json
from o2g_warp.errors import InputError


@dataclass
class ViewMeta:
    """Metadata of one image.

    Attributes:
        split: "train" (used for reconstruction) or "test" (held out).
        sun_elevation_deg: Sun elevation above the horizon (degrees), if known.
        sun_azimuth_deg: Sun azimuth clockwise from north (degrees), if known.
        date: Acquisition date/time (ISO 8601), if known.
        gsd_m: Ground sampling distance (metres per pixel), if known.
        extra: Anything else (off-nadir angle, sensor, ...).
    """

    split: str = "train"
    sun_elevation_deg: float | None = None
    sun_azimuth_deg: float | None = None
    date: str | None = None
    gsd_m: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def save_views(path: str | os.PathLike[str], views: dict[str, ViewMeta]) -> None:
    """Write ``views.json`` atomically, keyed by image file name."""
    write_json(path, {"views": {k: asdict(v) for k, v in sorted(views.items())}})


def load_views(path: str | os.PathLike[str]) -> dict[str, ViewMeta]:
    """Read ``views.json``; a missing file gives an empty mapping.

    Raises:
        InputError: Malformed file.
    """
    p = Path(path)
    if not p.exists():
        return {}
    try:
        data = json.loads(p.read_text(encoding="utf-8"))["views"]
        return {k: ViewMeta(**v) for k, v in data.items()}
    except (json.JSONDecodeError, KeyError, TypeError, UnicodeDecodeError) as e:
        raise InputError(p, f"malformed views file ({e})") from e
