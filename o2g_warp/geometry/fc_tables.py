"""Dual-marching-cubes lookup tables for FlexiCubes, generated here from the cube configurations.

Cube conventions (local to one cube; ``kernels/flexicubes.py`` uses the same):

* Corner ``l = 4 dx + 2 dy + dz`` sits at offset ``(dx, dy, dz)`` (z fastest, as the grid).
* Edge ``e = 4 axis + m`` runs along ``axis`` (0 = x, 1 = y, 2 = z) from its lower corner to
  its upper corner; ``m = 2 p + q`` where ``(p, q)`` are the offsets along the two other axes
  in increasing axis order (x edge: (dy, dz); y edge: (dx, dz); z edge: (dx, dy)).
* Configuration ``c`` has bit ``l`` set when corner ``l`` is *inside* (``s < 0``).

A cube's crossing edges (endpoints on different sides) are grouped into *patches*: two
crossing edges of one face are linked when the marching-cubes contour of that face joins them.
A face with two crossings joins them; an ambiguous face (four crossings, inside corners on a
diagonal) is resolved by one face-local rule, *inside corners are separated* (each inside
corner's two face edges are linked). Because the rule only reads the face's own four signs,
the two cubes sharing a face always resolve it the same way, and the dual mesh closes.
Each patch becomes one dual vertex of the cube.

Tables (``build_tables()``, cached in ``TABLES``):

* ``edge_patch (256, 12) int32``: patch of each edge, -1 when the edge does not cross.
* ``num_patches (256,) int32``: dual vertices of each configuration (0 .. 4).
* ``double_face (256,) bool``: configurations where one patch meets an ambiguous face twice;
  around such a cube an edge of the dual mesh is shared by four faces when the cube across
  that face does the same. For a z-monotone field the ambiguous face can only be a cube's
  top face (an L-shaped solid below, e.g. at a building corner), and the cube above always
  keeps the two segments apart, so every dual edge keeps two faces (the shared dual vertex
  may be a non-manifold *vertex*). Checked in the tests.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

CORNERS = np.array([[(l >> 2) & 1, (l >> 1) & 1, l & 1] for l in range(8)], dtype=np.int32)
"""``(8, 3)`` offsets ``(dx, dy, dz)`` of each local corner."""


def _edge_corners() -> np.ndarray:
    out = np.zeros((12, 2), dtype=np.int32)
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        for m in range(4):
            off = [0, 0, 0]
            off[others[0]] = m >> 1
            off[others[1]] = m & 1
            lo = 4 * off[0] + 2 * off[1] + off[2]
            off[axis] = 1
            hi = 4 * off[0] + 2 * off[1] + off[2]
            out[4 * axis + m] = (lo, hi)
    return out


EDGE_CORNERS = _edge_corners()
"""``(12, 2)`` local corners (lower, upper) of each edge."""


def _faces() -> list[tuple[list[int], list[int]]]:
    """The 6 faces as (corners, edges) in cyclic order around the face."""
    faces = []
    for axis in range(3):
        for side in (0, 1):
            corners = [l for l in range(8) if CORNERS[l, axis] == side]
            edges = [e for e in range(12)
                     if all(CORNERS[c, axis] == side for c in EDGE_CORNERS[e])]
            faces.append((corners, edges))
    return faces


FACES = _faces()
"""``[(corners (4,), edges (4,))] * 6``: faces x-, x+, y-, y+, z-, z+."""


def face_links(config: int) -> list[tuple[int, int, int]]:
    """Contour segments on the cube faces for one configuration.

    Args:
        config: 8-bit inside mask.

    Returns:
        ``[(edge_a, edge_b, face)]``: each crossing edge appears in exactly two segments (one
        per face it lies on).
    """
    inside = [(config >> l) & 1 for l in range(8)]
    crossing = [inside[a] != inside[b] for a, b in EDGE_CORNERS]
    links = []
    for f, (corners, edges) in enumerate(FACES):
        cross = [e for e in edges if crossing[e]]
        if len(cross) == 2:
            links.append((cross[0], cross[1], f))
        elif len(cross) == 4:
            for c in corners:
                if inside[c]:
                    inc = [e for e in edges if c in EDGE_CORNERS[e]]
                    links.append((inc[0], inc[1], f))
    return links


@dataclass(frozen=True)
class Tables:
    """The generated tables (see the module docstring)."""

    edge_patch: np.ndarray
    num_patches: np.ndarray
    double_face: np.ndarray


@functools.cache
def build_tables() -> Tables:
    """Generate the DMC tables for all 256 configurations (union-find over face links)."""
    edge_patch = np.full((256, 12), -1, dtype=np.int32)
    num_patches = np.zeros(256, dtype=np.int32)
    double_face = np.zeros(256, dtype=bool)
    for c in range(256):
        inside = [(c >> l) & 1 for l in range(8)]
        crossing = [inside[a] != inside[b] for a, b in EDGE_CORNERS]
        parent = list(range(12))

        def find(e: int, parent: list[int] = parent) -> int:
            while parent[e] != e:
                parent[e] = parent[parent[e]]
                e = parent[e]
            return e

        links = face_links(c)
        for a, b, _ in links:
            ra, rb = find(a), find(b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
        roots: dict[int, int] = {}
        for e in range(12):
            if crossing[e]:
                r = find(e)
                if r not in roots:
                    roots[r] = len(roots)
                edge_patch[c, e] = roots[r]
        num_patches[c] = len(roots)
        seen: dict[tuple[int, int], int] = {}
        for a, _, f in links:
            if len([e for e in FACES[f][1] if crossing[e]]) == 4:
                key = (int(edge_patch[c, a]), f)
                seen[key] = seen.get(key, 0) + 1
        double_face[c] = any(n > 1 for n in seen.values())
    return Tables(edge_patch=edge_patch, num_patches=num_patches, double_face=double_face)


def rotations() -> list[np.ndarray]:
    """The 24 proper rotations of the cube as corner permutations ``perm[l] = l'``."""
    mats = []
    for perm in ([0, 1, 2], [1, 2, 0], [2, 0, 1], [0, 2, 1], [2, 1, 0], [1, 0, 2]):
        for signs in np.ndindex(2, 2, 2):
            m = np.zeros((3, 3), dtype=np.int32)
            for r in range(3):
                m[r, perm[r]] = 1 - 2 * signs[r]
            if round(np.linalg.det(m)) == 1:
                mats.append(m)
    out = []
    for m in mats:
        p = np.zeros(8, dtype=np.int32)
        for l in range(8):
            q = m @ (2 * CORNERS[l] - 1)
            d = (q + 1) // 2
            p[l] = 4 * d[0] + 2 * d[1] + d[2]
        out.append(p)
    return out
