"""Neighbour selection for MVS: footprint overlap, triangulation angle, incidence angle.

For a reference view r and a candidate s, the scene point is where r's central ray meets
the mid-height plane of the scene. The pair scores ``overlap * w(angle) * cos(incidence_s)``
with ``w`` a bell around the preferred triangulation angle (narrower below it: small
angles give poor height resolution; wider above it: large angles change appearance).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from o2g_warp.cameras import PinholeCamera
from o2g_warp.mvs.config import MVSConfig


def ray_plane(cam: PinholeCamera, uv: np.ndarray, z: float) -> np.ndarray:
    """World points where the rays of pixels ``uv`` (..., 2) meet the plane ``z``."""
    o, d = cam.pixel_rays(uv)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (z - o[..., 2]) / d[..., 2]
    s = np.where(s > 0, s, np.nan)
    return o + s[..., None] * d


def footprint_overlap(ref: PinholeCamera, src: PinholeCamera, z: float,
                      samples: int = 16) -> float:
    """Fraction of the reference footprint on plane ``z`` that lies inside ``src``'s image.

    Args:
        ref: Reference camera.
        src: Candidate camera.
        z: Plane height (metres).
        samples: Grid samples per image side.

    Returns:
        Fraction in [0, 1].
    """
    us = (np.arange(samples) + 0.5) * ref.width / samples
    vs = (np.arange(samples) + 0.5) * ref.height / samples
    uv = np.stack(np.meshgrid(us, vs), axis=-1).reshape(-1, 2)
    X = ray_plane(ref, uv, z)
    p, depth = src.project(X)
    inside = ((depth > 0) & (p[:, 0] >= 0) & (p[:, 0] < src.width) & (p[:, 1] >= 0)
              & (p[:, 1] < src.height))
    return float(np.mean(inside & np.all(np.isfinite(X), axis=1)))


def incidence_deg(cam: PinholeCamera, point: np.ndarray) -> float:
    """Off-nadir angle (degrees) of the ray from ``point`` (3,) to the camera."""
    v = cam.center - point
    return math.degrees(math.acos(np.clip(v[2] / np.linalg.norm(v), -1.0, 1.0)))


def triangulation_angle_deg(a: PinholeCamera, b: PinholeCamera, point: np.ndarray) -> float:
    """Angle (degrees) at ``point`` (3,) between the rays to the two camera centres."""
    va = a.center - point
    vb = b.center - point
    c = va @ vb / (np.linalg.norm(va) * np.linalg.norm(vb))
    return math.degrees(math.acos(np.clip(c, -1.0, 1.0)))


@dataclass
class PairScore:
    """Why a candidate was or was not chosen.

    Attributes:
        src: Index of the candidate view.
        overlap: Footprint overlap fraction.
        angle_deg: Triangulation angle at the reference's scene centre.
        incidence_deg: Off-nadir angle of the candidate there.
        score: Combined score (0 = unusable).
    """

    src: int
    overlap: float
    angle_deg: float
    incidence_deg: float
    score: float


def score_pair(ref: PinholeCamera, src: PinholeCamera, z_mid: float,
               cfg: MVSConfig, index: int = -1) -> PairScore:
    """Score one (reference, candidate) pair; see the module docstring."""
    centre = ray_plane(ref, np.array([ref.width / 2, ref.height / 2]), z_mid)
    ov = footprint_overlap(ref, src, z_mid)
    if not np.all(np.isfinite(centre)):
        return PairScore(index, ov, float("nan"), float("nan"), 0.0)
    ang = triangulation_angle_deg(ref, src, centre)
    inc = incidence_deg(src, centre)
    score = 0.0
    usable = (ov >= cfg.min_overlap and cfg.min_angle_deg <= ang <= cfg.max_angle_deg
              and inc <= cfg.max_incidence_deg)
    if usable:
        pref = cfg.preferred_angle_deg
        sigma = 0.5 * pref if ang < pref else 1.5 * pref
        score = ov * math.exp(-0.5 * ((ang - pref) / sigma) ** 2) * math.cos(math.radians(inc))
    return PairScore(index, ov, ang, inc, score)


def select_neighbours(cameras: Sequence[PinholeCamera], z_mid: float,
                      cfg: MVSConfig) -> tuple[dict[int, list[int]], dict[int, list[PairScore]]]:
    """Best neighbours of every view.

    Args:
        cameras: All views that take part.
        z_mid: Mid height of the scene (metres).
        cfg: Stage config (``num_neighbours`` and the angle/overlap limits).

    Returns:
        neighbours: view index -> chosen neighbour indices (best first; may be empty).
        scores: view index -> every candidate's :class:`PairScore`.
    """
    neighbours: dict[int, list[int]] = {}
    scores: dict[int, list[PairScore]] = {}
    for r, ref in enumerate(cameras):
        cand = [score_pair(ref, src, z_mid, cfg, s) for s, src in enumerate(cameras) if s != r]
        scores[r] = cand
        good = sorted((c for c in cand if c.score > 0), key=lambda c: -c.score)
        neighbours[r] = [c.src for c in good[: cfg.num_neighbours]]
    return neighbours, scores
