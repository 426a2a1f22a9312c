"""Ground truth of a synthetic scene: exterior surface points, DSM raster, sampling helpers.

GT points are sampled uniformly by area on the city mesh inside the evaluation box and kept
only where the surface is exterior (along some direction of the normal's hemisphere it sees
the sky or the front side of another surface; a point enclosed by a closed, outward
oriented solid sees only back faces): ground under buildings, roofs hidden under towers and
faces inside overlapping boxes are dropped, while facades, courtyards, the ground under
bridges and the undersides of overhangs stay.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from o2g_warp.synth.render import RayCaster


def sphere_directions(n: int = 64) -> np.ndarray:
    """Fibonacci directions over the unit sphere.

    Returns:
        (n, 3) float64 unit vectors.
    """
    k = np.arange(n) + 0.5
    z = -1 + 2 * k / n
    phi = k * math.pi * (3 - math.sqrt(5))
    r = np.sqrt(1 - z**2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def face_normals_areas(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (F, 3) and areas (F,) of triangles (right-hand rule)."""
    tri = np.asarray(vertices, np.float64)[faces]
    cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.linalg.norm(cr, axis=1)
    n = cr / np.maximum(area2, 1e-30)[:, None]
    return n, 0.5 * area2


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int,
                   rng: np.random.Generator, face_subset: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Points uniform by area on a triangle mesh.

    Args:
        vertices: (V, 3) positions.
        faces: (F, 3) indices.
        count: Number of points.
        rng: Random generator.
        face_subset: Optional (K,) face indices to sample from.

    Returns:
        points: (count, 3) float64.
        face: (count,) int64 face of each point.
    """
    idx = np.arange(len(faces)) if face_subset is None else np.asarray(face_subset)
    _, area = face_normals_areas(vertices, faces[idx])
    if count <= 0 or area.sum() <= 0:
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    pick = rng.choice(len(idx), size=count, p=area / area.sum())
    r1 = np.sqrt(rng.uniform(size=count))
    r2 = rng.uniform(size=count)
    tri = np.asarray(vertices, np.float64)[faces[idx[pick]]]
    pts = ((1 - r1)[:, None] * tri[:, 0] + (r1 * (1 - r2))[:, None] * tri[:, 1]
           + (r1 * r2)[:, None] * tri[:, 2])
    return pts, idx[pick].astype(np.int64)


def faces_in_box(vertices: np.ndarray, faces: np.ndarray, box: tuple[float, float, float, float]
                 ) -> np.ndarray:
    """Indices of faces whose xy bounding box overlaps ``box`` = (xmin, ymin, xmax, ymax)."""
    tri = np.asarray(vertices)[faces]
    lo, hi = tri[..., :2].min(1), tri[..., :2].max(1)
    ok = (hi[:, 0] > box[0]) & (lo[:, 0] < box[2]) & (hi[:, 1] > box[1]) & (lo[:, 1] < box[3])
    return np.nonzero(ok)[0]


def closing_cap(vertices: np.ndarray, faces: np.ndarray, tol_m: float = 0.01) -> np.ndarray:
    """Mask of the faces of a closed solid's bottom cap.

    A reconstructed 2.5D city is closed underneath by a flat, downward-facing cap at the
    floor of its grid. No camera sees it and the ground truth holds no point on it, so the
    evaluations sample reconstructions without it. The cap is every face that faces
    straight down and lies within ``tol_m`` of the mesh's lowest vertex; the underside of
    anything above the floor (a bridge deck, an overhang) is kept.

    Args:
        vertices: (V, 3) positions (metres).
        faces: (F, 3) vertex indices, counter-clockwise seen from outside.
        tol_m: Height tolerance above the lowest vertex (metres).

    Returns:
        (F,) bool, True on the cap.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if len(f) == 0:
        return np.zeros(0, bool)
    n, _ = face_normals_areas(v, f)
    floor = float(v[:, 2].min())
    return (n[:, 2] < -0.999) & (v[f][..., 2].max(1) <= floor + tol_m)


@dataclass
class SurfaceSample:
    """Exterior surface points of a mesh.

    Attributes:
        xyz: (N, 3) float64 positions (metres).
        normals: (N, 3) float32 outward unit normals.
        face: (N,) int64 source face.
    """

    xyz: np.ndarray
    normals: np.ndarray
    face: np.ndarray


def exterior_points(caster: RayCaster, vertices: np.ndarray, faces: np.ndarray,
                    box: tuple[float, float, float, float], density_per_m2: float,
                    rng: np.random.Generator, n_dirs: int = 64) -> SurfaceSample:
    """Sample exterior surface points inside the xy ``box``.

    Args:
        caster: Ray caster built on the same mesh.
        vertices: (V, 3) positions.
        faces: (F, 3) indices (outward-facing, counter-clockwise).
        box: (xmin, ymin, xmax, ymax) metres.
        density_per_m2: Points per square metre before the exterior filter.
        rng: Random generator.
        n_dirs: Hemisphere directions tested per point.

    Returns:
        The kept points.
    """
    sub = faces_in_box(vertices, faces, box)
    _, area = face_normals_areas(vertices, faces[sub])
    count = round(float(density_per_m2 * area.sum()))
    pts, face = sample_surface(vertices, faces, count, rng, sub)
    inside = ((pts[:, 0] >= box[0]) & (pts[:, 0] <= box[2]) & (pts[:, 1] >= box[1])
              & (pts[:, 1] <= box[3]))
    pts, face = pts[inside], face[inside]
    fn, _ = face_normals_areas(vertices, faces[face])
    open_count = caster.open_directions(pts, fn, sphere_directions(n_dirs))
    keep = open_count > 0
    return SurfaceSample(pts[keep], fn[keep].astype(np.float32), face[keep])
