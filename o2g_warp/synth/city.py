"""Procedural city: street grid, blocks, buildings of many shapes, trees, water, bridges.

:func:`generate_city` draws the whole layout from one seed before building any geometry,
so the ``full`` and ``reduced`` levels of detail of a seed share the same layout: reduced
drops parapets and rooftop units, uses coarser round footprints and tree crowns, and its
textures are the box-filtered averages of the full patterns (``texture_detail`` 0).

World frame: ENU metres, z up, ground at z = 0; the city covers
``[-extent/2, extent/2]^2`` and a plain ground plane extends far beyond it.
Non-2.5D structures (a bridge over the canal, a skybridge over a street, overhanging
buildings) are listed in :attr:`City.non_25d` so their failure can be measured.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from o2g_warp.synth import materials as M
from o2g_warp.synth.config import check_style

Lod = Literal["full", "reduced"]


@dataclass
class City:
    """Triangle soup of a city with per-face material and object ids.

    Attributes:
        vertices: (3F, 3) float64 world positions (metres); face f uses rows 3f..3f+2.
        faces: (F, 3) int32 vertex indices.
        face_material: (F,) int32 material ids (:data:`o2g_warp.synth.materials.MATERIALS`).
        face_object: (F,) int32 object ids (index into the object arrays).
        corner_uv: (F, 3, 2) float32 material coordinates per face corner (metres).
        object_color: (O, 3) float32 base colour per object (linear RGB).
        object_param: (O, 4) float32 material parameters per object.
        object_kind: O names ("ground", "road", "building", "tree", "bridge", ...).
        seed: Layout seed.
        extent_m: City side (metres).
        lod: Level of detail.
        texture_detail: 1 full procedural textures, 0 box-filtered (reduced).
        buildings: One record per building (id, shape, height_m, center, angle_deg).
        non_25d: Object ids of structures that are not a height field.
        max_height_m: Highest point of the city.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_material: np.ndarray
    face_object: np.ndarray
    corner_uv: np.ndarray
    object_color: np.ndarray
    object_param: np.ndarray
    object_kind: list[str]
    seed: int
    extent_m: float
    lod: str
    texture_detail: float
    buildings: list[dict[str, Any]] = field(default_factory=list)
    non_25d: list[int] = field(default_factory=list)
    max_height_m: float = 0.0

    @property
    def num_faces(self) -> int:
        """Number of triangles."""
        return len(self.faces)

    def to_trimesh(self, merge: bool = True) -> Any:
        """The city as a ``trimesh.Trimesh`` (vertices merged where they coincide).

        Returns:
            The mesh; ``face_attributes`` hold ``material`` and ``object``.
        """
        import trimesh

        mesh = trimesh.Trimesh(self.vertices, self.faces, process=False,
                               face_attributes={"material": self.face_material,
                                                "object": self.face_object})
        if merge:
            mesh.merge_vertices(digits_vertex=5)
        return mesh


def city_from_mesh(vertices: np.ndarray, faces: np.ndarray, material: int | None = None,
                   color: tuple[float, float, float] = (0.6, 0.6, 0.6)) -> City:
    """Wrap an arbitrary triangle mesh as a one-object :class:`City` (tests, custom scenes).

    Args:
        vertices: (V, 3) positions (metres).
        faces: (F, 3) vertex indices.
        material: Material id of every face (default concrete).
        color: Base colour of the single object.

    Returns:
        The city (triangle soup, material coordinates = world xy).
    """
    tris = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]
    b = _Builder()
    obj = b.new_object("mesh", color)
    b.add(tris, tris[..., :2], M.MATERIALS["concrete"] if material is None else material, obj)
    return b.build(seed=0, extent_m=float(np.ptp(tris[..., 0])), lod="full",
                   texture_detail=1.0)


# Geometry builder -------------------------------------------------------------------------------
class _Builder:
    """Collects triangles with material coordinates and ids, in batches."""

    def __init__(self) -> None:
        self.tris: list[np.ndarray] = []
        self.uvs: list[np.ndarray] = []
        self.mats: list[np.ndarray] = []
        self.objs: list[np.ndarray] = []
        self.colors: list[np.ndarray] = []
        self.params: list[np.ndarray] = []
        self.kinds: list[str] = []

    def new_object(self, kind: str, color: Any, param: Any = (0, 0, 0, 0)) -> int:
        self.kinds.append(kind)
        self.colors.append(np.asarray(color, np.float32).reshape(3))
        self.params.append(np.asarray(param, np.float32).reshape(4))
        return len(self.kinds) - 1

    def add(self, tris: np.ndarray, uvs: np.ndarray, mat: int, obj: int) -> None:
        """Add triangles (n, 3, 3) with material coordinates (n, 3, 2)."""
        tris = np.asarray(tris, np.float64).reshape(-1, 3, 3)
        self.tris.append(tris)
        self.uvs.append(np.asarray(uvs, np.float32).reshape(-1, 3, 2))
        self.mats.append(np.full(len(tris), mat, np.int32))
        self.objs.append(np.full(len(tris), obj, np.int32))

    def quads(self, q: np.ndarray, uv: np.ndarray, mat: int, obj: int) -> None:
        """Add quads (n, 4, 3) (corners counter-clockwise seen from the front) as 2 tris."""
        q = np.asarray(q, np.float64).reshape(-1, 4, 3)
        uv = np.asarray(uv, np.float32).reshape(-1, 4, 2)
        idx = np.array([[0, 1, 2], [0, 2, 3]])
        self.add(q[:, idx].reshape(-1, 3, 3), uv[:, idx].reshape(-1, 3, 2), mat, obj)

    def build(self, **meta: Any) -> City:
        tris = np.concatenate(self.tris)
        F = len(tris)
        return City(vertices=tris.reshape(-1, 3),
                    faces=np.arange(3 * F, dtype=np.int32).reshape(F, 3),
                    face_material=np.concatenate(self.mats),
                    face_object=np.concatenate(self.objs),
                    corner_uv=np.concatenate(self.uvs),
                    object_color=np.stack(self.colors), object_param=np.stack(self.params),
                    object_kind=list(self.kinds), max_height_m=float(tris[..., 2].max()),
                    **meta)


@dataclass
class _Frame:
    """Local 2D frame of a building: world = center + rot(angle) @ local."""

    cx: float
    cy: float
    angle: float = 0.0

    def world(self, lx: Any, ly: Any) -> tuple[np.ndarray, np.ndarray]:
        c, s = math.cos(self.angle), math.sin(self.angle)
        lx, ly = np.asarray(lx, np.float64), np.asarray(ly, np.float64)
        return self.cx + c * lx - s * ly, self.cy + s * lx + c * ly


def _wall(b: _Builder, fr: _Frame, a: tuple[float, float], e: tuple[float, float], z0: float,
          z1: float, u0: float, u1: float, mat: int, obj: int) -> None:
    """Vertical quad over the local edge a -> e; outward normal = edge direction turned
    clockwise (so counter-clockwise outlines face outwards).
    """
    ax, ay = fr.world(a[0], a[1])
    ex, ey = fr.world(e[0], e[1])
    q = np.array([[ax, ay, z0], [ex, ey, z0], [ex, ey, z1], [ax, ay, z1]], np.float64)
    uv = np.array([[u0, z0], [u1, z0], [u1, z1], [u0, z1]], np.float32)
    b.quads(q, uv, mat, obj)


def _cap(b: _Builder, fr: _Frame, rect: tuple[float, float, float, float], z: float, up: bool,
         mat: int, obj: int) -> None:
    """Horizontal local rectangle (x0, y0, x1, y1) at height z, facing up or down."""
    x0, y0, x1, y1 = rect
    lx = np.array([x0, x1, x1, x0])
    ly = np.array([y0, y0, y1, y1])
    if not up:
        lx, ly = lx[::-1], ly[::-1]
    wx, wy = fr.world(lx, ly)
    q = np.stack([wx, wy, np.full(4, z)], axis=-1)
    b.quads(q, np.stack([lx, ly], axis=-1), mat, obj)


def _extrude_cells(b: _Builder, fr: _Frame, xs: list[float], ys: list[float], mask: np.ndarray,
                   z0: float, z1: float, wall_mat: int, top_mat: int, obj: int,
                   bottom: bool = False, top: bool = True, parapet: float = 0.0
                   ) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    """Extrude the union of grid cells ``mask[i, j]`` (cell [xs[i], xs[i+1]] x [ys[j], ys[j+1]])
    from z0 to z1. Returns the outline edges (a, e), counter-clockwise.
    """
    nx, ny = mask.shape
    edges = []
    for i in range(nx):
        for j in range(ny):
            if not mask[i, j]:
                continue
            x0, x1, y0, y1 = xs[i], xs[i + 1], ys[j], ys[j + 1]
            if top:
                _cap(b, fr, (x0, y0, x1, y1), z1, True, top_mat, obj)
            if bottom:
                _cap(b, fr, (x0, y0, x1, y1), z0, False, top_mat, obj)
            if i + 1 >= nx or not mask[i + 1, j]:
                edges.append(((x1, y0), (x1, y1)))
            if i == 0 or not mask[i - 1, j]:
                edges.append(((x0, y1), (x0, y0)))
            if j + 1 >= ny or not mask[i, j + 1]:
                edges.append(((x1, y1), (x0, y1)))
            if j == 0 or not mask[i, j - 1]:
                edges.append(((x0, y0), (x1, y0)))
    for a, e in edges:
        vertical = abs(a[0] - e[0]) < 1e-9
        u0, u1 = (a[1], e[1]) if vertical else (a[0], e[0])
        _wall(b, fr, a, e, z0, z1 + parapet, u0, u1, wall_mat, obj)
    if parapet > 0:
        _parapet(b, fr, edges, z1, parapet, obj)
    return edges


def _parapet(b: _Builder, fr: _Frame, edges: list, z1: float, height: float, obj: int,
             thick: float = 0.3) -> None:
    """Inner faces and top strip of a parapet along outline edges (outer faces are the
    extended walls).
    """
    for a, e in edges:
        d = np.subtract(e, a)
        L = float(np.hypot(*d))
        t = d / L
        n_in = np.array([-t[1], t[0]])  # left of a counter-clockwise edge: inside
        ai = np.asarray(a) + n_in * thick - t * thick
        ei = np.asarray(e) + n_in * thick + t * thick
        _wall(b, fr, tuple(ei), tuple(ai), z1, z1 + height, 0.0, L, M.MATERIALS["parapet"], obj)
        corners = [a, e, tuple(np.asarray(e) + n_in * thick), tuple(np.asarray(a) + n_in * thick)]
        lx = np.array([c[0] for c in corners])
        ly = np.array([c[1] for c in corners])
        wx, wy = fr.world(lx, ly)
        q = np.stack([wx, wy, np.full(4, z1 + height)], axis=-1)
        b.quads(q, np.stack([lx, ly], axis=-1), M.MATERIALS["parapet"], obj)


def _box(b: _Builder, fr: _Frame, rect: tuple[float, float, float, float], z0: float, z1: float,
         mat: int, obj: int, bottom: bool = False) -> None:
    x0, y0, x1, y1 = rect
    _extrude_cells(b, fr, [x0, x1], [y0, y1], np.ones((1, 1), bool), z0, z1, mat, mat, obj,
                   bottom=bottom)


def _prism(b: _Builder, fr: _Frame, poly: np.ndarray, z0: float, z1: float, wall_mat: int,
           top_mat: int, obj: int) -> None:
    """Extrude a convex local polygon (n, 2), counter-clockwise; fan-triangulated cap."""
    n = len(poly)
    u = 0.0
    for k in range(n):
        a, e = poly[k], poly[(k + 1) % n]
        L = float(np.hypot(*(e - a)))
        _wall(b, fr, tuple(a), tuple(e), z0, z1, u, u + L, wall_mat, obj)
        u += L
    wx, wy = fr.world(poly[:, 0], poly[:, 1])
    P = np.stack([wx, wy, np.full(n, z1)], axis=-1)
    idx = np.array([[0, k, k + 1] for k in range(1, n - 1)])
    b.add(P[idx], poly[idx], top_mat, obj)


def _pitched_roof(b: _Builder, fr: _Frame, a: float, c: float, z: float, rise: float, hip: bool,
                  obj: int, wall_mat: int) -> None:
    """Gable or hip roof over the local rectangle [-a, a] x [-c, c] (ridge along x, a >= c)."""
    tiles = M.MATERIALS["roof_tiles"]
    r = a - c if hip else a
    zt = z + rise

    def P(lx: float, ly: float, zz: float) -> list[float]:
        wx, wy = fr.world(lx, ly)
        return [float(wx), float(wy), zz]

    slope = math.hypot(c, rise)
    # South (-y) and north (+y) slopes: uv = (along ridge, up the slope).
    b.quads(np.array([[P(-a, -c, z), P(a, -c, z), P(r, 0, zt), P(-r, 0, zt)]]),
            np.array([[-a, 0], [a, 0], [r, slope], [-r, slope]]), tiles, obj)
    b.quads(np.array([[P(a, c, z), P(-a, c, z), P(-r, 0, zt), P(r, 0, zt)]]),
            np.array([[a, 0], [-a, 0], [-r, slope], [r, slope]]), tiles, obj)
    ends = [(P(a, -c, z), P(a, c, z), P(r, 0, zt)), (P(-a, c, z), P(-a, -c, z), P(-r, 0, zt))]
    mat = tiles if hip else wall_mat
    for t in ends:
        uv = [[-c, z], [c, z], [0, zt]] if not hip else [[-c, 0], [c, 0], [0, slope]]
        b.add(np.array([t]), np.array([uv]), mat, obj)


# Layout -----------------------------------------------------------------------------------------
SHAPES = ("rect", "L", "U", "courtyard", "tower", "round", "angled", "gable", "hip", "overhang")
_SHAPE_P = np.array([0.2, 0.12, 0.08, 0.07, 0.1, 0.06, 0.08, 0.13, 0.12, 0.04])

STYLES: dict[str, tuple[tuple[str, ...], tuple[int, ...]]] = {
    "modern": (("rect", "L", "U", "courtyard", "tower", "round", "angled", "overhang"),
               (1, 2, 5, 6)),
    "traditional": (("gable", "hip"), (0, 3, 4, 7)),
}
"""Style families: the building shapes and the facade colours (indices into
``materials.FACADE_COLORS``) a city of one family is built from. ``"all"`` mixes both; a
restorer trained on one family can be tested on a city of the other (nothing of its roofs or
walls seen in training)."""


def _style_draws(style: str) -> tuple[np.ndarray, tuple[int, ...] | None]:
    """Shape probabilities and facade colour subset of a style (``None``: every colour)."""
    check_style(style)
    if style == "all":
        return _SHAPE_P / _SHAPE_P.sum(), None
    shapes, facades = STYLES[style]
    p = np.where(np.isin(np.array(SHAPES), shapes), _SHAPE_P, 0.0)
    return p / p.sum(), facades


def _axis_intervals(rng: np.random.Generator, extent: float, block_scale: float = 1.0
                    ) -> list[tuple[str, float, float]]:
    """Intervals along one axis: ("road"|"sidewalk"|"block", start, end), covering
    [-extent/2, extent/2], starting and ending with a road; block lengths are drawn from a
    range that grows with the extent, times ``block_scale``.
    """
    block_lo, block_hi = ((14.0, 24.0) if extent < 150 else (30.0, 55.0) if extent < 400
                          else (40.0, 85.0))
    block_lo, block_hi = block_lo * block_scale, block_hi * block_scale
    lengths: list[tuple[str, float]] = []
    total = 0.0
    while True:
        w = float(rng.choice([8.0, 10.0, 14.0])) if extent < 150 else \
            float(rng.choice([10.0, 12.0, 16.0, 22.0]))
        lengths.append(("road", w))
        total += w
        blk = float(rng.uniform(block_lo, block_hi))
        if total + 6 + blk + 8 > extent:
            break
        lengths += [("sidewalk", 3.0), ("block", blk), ("sidewalk", 3.0)]
        total += blk + 6
    scale_blocks = (extent - sum(L for k, L in lengths if k != "block")) / max(
        sum(L for k, L in lengths if k == "block"), 1e-9)
    out = []
    x = -extent / 2
    for k, L in lengths:
        L2 = L * scale_blocks if k == "block" else L
        out.append((k, x, x + L2))
        x += L2
    return out


def _building_params(rng: np.random.Generator, shape: str, extent: float) -> dict[str, Any]:
    """Everything random about one building, drawn in a fixed order (LOD independent)."""
    hmax = 60.0 if extent < 150 else min(140.0, 0.4 * extent)
    h = float(np.clip(rng.lognormal(math.log(13.0), 0.5), 4.0, 45.0))
    if rng.uniform() < 0.07:
        h = float(rng.uniform(0.45, 1.0) * hmax)
    p: dict[str, Any] = {
        "height": h,
        "split": rng.uniform(0.35, 0.65, size=2),
        "arm": float(rng.uniform(0.3, 0.45)),
        "corner": int(rng.integers(4)),
        "tower_frac": rng.uniform(0.35, 0.6, size=2),
        "tower_h": float(rng.uniform(2.0, 4.0) * max(h, 12.0)),
        "podium_h": float(rng.uniform(4.0, 9.0)),
        "angle": float(rng.uniform(15.0, 40.0) * rng.choice([-1, 1])),
        "rise": float(rng.uniform(0.35, 0.7)),
        "parapet": float(rng.uniform(0.6, 1.2)),
        "units": rng.uniform(0.0, 1.0, size=(3, 4)),
        "n_units": int(rng.integers(0, 4)),
        "facade": int(rng.integers(len(M.FACADE_COLORS))),
        "roof": int(rng.integers(5)),  # drawn for layout stability; colours come from the
        "tile": int(rng.integers(3)),  # kernel's per-object hash (roof_color, tile_color)
        "window": (float(rng.uniform(2.4, 4.0)), float(rng.uniform(3.0, 3.8)),
                   float(rng.uniform(0.35, 0.7)), float(rng.uniform(0.4, 0.65))),
        "tint": rng.uniform(0.9, 1.1, size=3),
        "overhang_h": float(rng.uniform(4.0, 7.0)),
    }
    if shape == "tower":
        p["tower_h"] = float(min(p["tower_h"], hmax))
    if shape in ("gable", "hip"):
        p["height"] = float(min(h, 14.0))
    return p


def _add_building(b: _Builder, fr: _Frame, a: float, c: float, shape: str, p: dict[str, Any],
                  full: bool) -> tuple[int, float]:
    """Build one building in its local frame, footprint within [-a, a] x [-c, c].
    Returns (object id, top height).
    """
    color = np.clip(M.FACADE_COLORS[p["facade"]] * p["tint"], 0, 1)
    obj = b.new_object("building", color, p["window"])
    fac, roof = M.MATERIALS["facade"], M.MATERIALS["roof_flat"]
    h = p["height"]
    par = p["parapet"] if full else 0.0
    roof_rects: list[tuple[tuple[float, float, float, float], float]] = []
    top = h
    if shape in ("rect", "angled"):
        _extrude_cells(b, fr, [-a, a], [-c, c], np.ones((1, 1), bool), 0, h, fac, roof, obj,
                       parapet=par)
        roof_rects.append(((-a, -c, a, c), h))
    elif shape in ("L", "U", "courtyard"):
        sx, sy = p["split"]
        arm = p["arm"]
        if shape == "L":
            xs = [-a, -a + 2 * a * sx, a]
            ys = [-c, -c + 2 * c * sy, c]
            mask = np.ones((2, 2), bool)
            mask[p["corner"] // 2, p["corner"] % 2] = False
        else:
            tx, ty = 2 * a * arm * 0.6, 2 * c * arm * 0.6
            xs = [-a, -a + tx, a - tx, a]
            ys = [-c, -c + ty, c - ty, c]
            mask = np.ones((3, 3), bool)
            mask[1, 1] = False
            if shape == "U":
                mask[1, 2] = False
        _extrude_cells(b, fr, xs, ys, mask, 0, h, fac, roof, obj, parapet=par)
        i, j = np.argwhere(mask)[0]
        roof_rects.append(((xs[i], ys[j], xs[i + 1], ys[j + 1]), h))
    elif shape == "tower":
        ph = p["podium_h"]
        fx, fy = p["tower_frac"]
        _extrude_cells(b, fr, [-a, a], [-c, c], np.ones((1, 1), bool), 0, ph, fac, roof, obj,
                       parapet=par)
        top = p["tower_h"]
        _extrude_cells(b, fr, [-a * fx, a * fx], [-c * fy, c * fy], np.ones((1, 1), bool), ph,
                       top, fac, roof, obj, parapet=par)
        roof_rects.append(((-a * fx, -c * fy, a * fx, c * fy), top))
    elif shape == "round":
        n = 32 if full else 8
        r = min(a, c)
        ang = np.arange(n) * 2 * math.pi / n
        poly = np.stack([r * np.cos(ang), r * np.sin(ang)], axis=-1)
        _prism(b, fr, poly, 0, h, fac, roof, obj)
        roof_rects.append(((-0.5 * r, -0.5 * r, 0.5 * r, 0.5 * r), h))
    elif shape in ("gable", "hip"):
        swap = c > a
        fr2 = _Frame(fr.cx, fr.cy, fr.angle + (math.pi / 2 if swap else 0.0))
        aa, cc = (c, a) if swap else (a, c)
        _extrude_cells(b, fr2, [-aa, aa], [-cc, cc], np.ones((1, 1), bool), 0, h, fac, roof,
                       obj, top=False)
        rise = p["rise"] * cc
        _pitched_roof(b, fr2, aa, cc, h, rise, shape == "hip", obj, fac)
        top = h + rise
    elif shape == "overhang":
        h1 = min(p["overhang_h"], 0.5 * h) if h > 8 else 4.0
        h = max(h, h1 + 4.0)
        top = h
        _extrude_cells(b, fr, [-0.6 * a, 0.6 * a], [-0.6 * c, 0.6 * c], np.ones((1, 1), bool),
                       0, h1, fac, roof, obj, top=False)
        _extrude_cells(b, fr, [-a, a], [-c, c], np.ones((1, 1), bool), h1, h, fac, roof, obj,
                       bottom=True, parapet=par)
        roof_rects.append(((-a, -c, a, c), h))
    else:
        raise ValueError(f"unknown building shape {shape!r}")
    if full:
        metal = M.MATERIALS["metal"]
        unit_obj = b.new_object("rooftop_unit", (0.6, 0.62, 0.63))
        for (x0, y0, x1, y1), z in roof_rects[:1]:
            for k in range(p["n_units"]):
                fx, fy, fs, fh = p["units"][k]
                s = min(1.0 + 3.0 * fs, 0.25 * (x1 - x0), 0.25 * (y1 - y0))
                if s < 0.8:
                    continue
                ux = x0 + 0.5 + s + fx * (x1 - x0 - 2 * s - 1.0)
                uy = y0 + 0.5 + s + fy * (y1 - y0 - 2 * s - 1.0)
                _box(b, fr, (ux - s, uy - s * 0.7, ux + s, uy + s * 0.7), z, z + 1.2 + 2 * fh,
                     metal, unit_obj)
    return obj, top


def _add_tree(b: _Builder, x: float, y: float, r: float, trunk_h: float, tint: int,
              full: bool, sphere_cache: dict[int, Any]) -> None:
    import trimesh

    obj = b.new_object("tree", M.TREE_COLORS[tint])
    fr = _Frame(x, y)
    _box(b, fr, (-0.2, -0.2, 0.2, 0.2), 0.0, trunk_h + 0.5 * r, M.MATERIALS["trunk"], obj)
    sub = 1 if full else 0
    if sub not in sphere_cache:
        sphere_cache[sub] = trimesh.creation.icosphere(subdivisions=sub)
    s = sphere_cache[sub]
    v = s.vertices * np.array([r, r, 0.8 * r]) + np.array([x, y, trunk_h + 0.8 * r])
    tris = v[s.faces]
    b.add(tris, tris[..., :2], M.MATERIALS["tree"], obj)


@dataclass
class _Layout:
    """The street grid and block plan of a city, with the objects of its ground.

    Attributes:
        extent: Side of the city (metres).
        ax: Intervals along x (:func:`_axis_intervals`).
        ay: Intervals along y.
        blocks_y: Indices into ``ay`` of the block intervals.
        canal_col: Index into ``ax`` of the block column that is a canal, or None.
        block_kind: ``(i, j)`` -> "water", "park" or "built".
        ground: Object id of the plain ground.
        road_obj_x: Index into ``ax`` of a road -> its object id; ``road_obj_y`` likewise.
        road_obj_y: Index into ``ay`` of a road -> its object id.
        plaza_obj: ``(i, j)`` -> object id of the block's plaza.
    """

    extent: float
    ax: list[tuple[str, float, float]]
    ay: list[tuple[str, float, float]]
    blocks_y: list[int]
    canal_col: int | None
    block_kind: dict[tuple[int, int], str]
    ground: int
    road_obj_x: dict[int, int]
    road_obj_y: dict[int, int]
    plaza_obj: dict[tuple[int, int], int]


def _plan_layout(b: _Builder, rng: np.random.Generator, E: float, block_scale: float = 1.0
                 ) -> _Layout:
    """Draw the street grid, the canal and each block's kind, and create the ground, road
    and plaza objects (in this order: object ids depend on it).
    """
    ground = b.new_object("ground", (0.3, 0.3, 0.3))
    ax = _axis_intervals(rng, E, block_scale)
    ay = _axis_intervals(rng, E, block_scale)
    blocks_x = [k for k, iv in enumerate(ax) if iv[0] == "block"]
    blocks_y = [k for k, iv in enumerate(ay) if iv[0] == "block"]
    canal_col = (blocks_x[int(rng.integers(1, len(blocks_x) - 1))]
                 if len(blocks_x) >= 3 else None)
    block_kind: dict[tuple[int, int], str] = {}
    for i in blocks_x:
        for j in blocks_y:
            u = rng.uniform()
            block_kind[i, j] = ("water" if i == canal_col else
                                "park" if u < 0.12 else "built")
    plaza_color = {key: int(rng.integers(len(M.PLAZA_COLORS))) for key in block_kind}
    road_obj_x = {k: b.new_object("road", (0.1, 0.1, 0.1), (0.5 * (iv[2] - iv[1]), 0, 0, 0))
                  for k, iv in enumerate(ax) if iv[0] == "road"}
    road_obj_y = {k: b.new_object("road", (0.1, 0.1, 0.1), (0.5 * (iv[2] - iv[1]), 0, 0, 0))
                  for k, iv in enumerate(ay) if iv[0] == "road"}
    plaza_obj = {key: b.new_object("ground", M.PLAZA_COLORS[plaza_color[key]])
                 for key in block_kind}
    return _Layout(E, ax, ay, blocks_y, canal_col, block_kind, ground, road_obj_x, road_obj_y,
                   plaza_obj)


def _add_ground(b: _Builder, lay: _Layout) -> None:
    """Ground cells of the grid (roads, crossings, sidewalks, plazas, parks, the canal) and
    the far ground ring around the city.
    """
    ax, ay, canal_col, ground = lay.ax, lay.ay, lay.canal_col, lay.ground
    for i, (tx, x0, x1) in enumerate(ax):
        for j, (ty, y0, y1) in enumerate(ay):
            q = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], np.float64)
            uv = q[:, :2].copy()
            obj = ground
            if tx == "road" and ty == "road":
                mat = M.MATERIALS["asphalt"]
            elif tx == "road" or ty == "road":
                mat = M.MATERIALS["road"]
                if tx == "road":
                    cx = 0.5 * (x0 + x1)
                    uv = np.stack([q[:, 1], q[:, 0] - cx], axis=-1)
                    obj = lay.road_obj_x[i]
                else:
                    cy = 0.5 * (y0 + y1)
                    uv = np.stack([q[:, 0], q[:, 1] - cy], axis=-1)
                    obj = lay.road_obj_y[j]
                if i == canal_col:
                    mat, obj = M.MATERIALS["water"], ground
            elif tx == "block" and ty == "block":
                kind = lay.block_kind[i, j]
                mat = M.MATERIALS[{"water": "water", "park": "grass", "built": "plaza"}[kind]]
                obj = lay.plaza_obj[i, j] if kind == "built" else ground
            else:
                mat = M.MATERIALS["sidewalk"]
                if i == canal_col and ty == "sidewalk":
                    mat = M.MATERIALS["water"]
            b.quads(q[None], uv[None], mat, obj)
    # Far ground ring around the city.
    E = lay.extent
    R = max(10.0 * E, 8000.0)
    h = E / 2
    ring = [((-R, -R), (R, -R), (R, -h), (-R, -h)), ((-R, h), (R, h), (R, R), (-R, R)),
            ((-R, -h), (-h, -h), (-h, h), (-R, h)), ((h, -h), (R, -h), (R, h), (h, h))]
    for quad in ring:
        q = np.array([[x, y, 0.0] for x, y in quad])
        b.quads(q[None], q[None, :, :2], M.MATERIALS["grass"], ground)


def _add_non_25d(b: _Builder, rng: np.random.Generator, lay: _Layout) -> list[int]:
    """Bridges over the canal and one skybridge over a street; returns their object ids."""
    ax, ay = lay.ax, lay.ay
    non_25d: list[int] = []
    concrete = M.MATERIALS["concrete"]
    if lay.canal_col is not None:
        _, cx0, cx1 = ax[lay.canal_col]
        for ty, y0, y1 in ay:
            if ty != "road":
                continue
            obj = b.new_object("bridge", (0.55, 0.54, 0.52))
            fr = _Frame(0.0, 0.0)
            _box(b, fr, (cx0 - 1.0, y0 - 3.0, cx1 + 1.0, y1 + 3.0), 1.6, 2.4, concrete, obj,
                 bottom=True)
            non_25d.append(obj)
    sky_i = [k for k, iv in enumerate(ax) if iv[0] == "road"][1:-1]
    sky_pick = int(rng.integers(len(sky_i))) if sky_i else -1
    sky_j = lay.blocks_y[int(rng.integers(len(lay.blocks_y)))]
    sky_z = float(rng.uniform(7.0, 10.0))
    if sky_pick >= 0:
        _, rx0, rx1 = ax[sky_i[sky_pick]]
        _, by0, by1 = ay[sky_j]
        ym = 0.5 * (by0 + by1)
        obj = b.new_object("overpass", (0.6, 0.6, 0.62))
        fr = _Frame(0.0, 0.0)
        _box(b, fr, (rx0 - 3.0, ym - 2.0, rx1 + 3.0, ym + 2.0), sky_z, sky_z + 1.5, concrete,
             obj, bottom=True)
        for px in (rx0 - 2.0, rx1 + 2.0):
            _box(b, fr, (px - 0.4, ym - 0.4, px + 0.4, ym + 0.4), 0.0, sky_z, concrete, obj)
        non_25d.append(obj)
    return non_25d


def _add_blocks(b: _Builder, rng: np.random.Generator, lay: _Layout, full: bool,
                spheres: dict[int, Any], non_25d: list[int],
                draws: tuple[np.ndarray, tuple[int, ...] | None], lot_scale: float = 1.0
                ) -> list[dict[str, Any]]:
    """Trees of the parks, and the lots of the built blocks: a building each (the first one
    not left empty overhangs, unless the style has no overhangs) or, on an empty or too
    small lot, trees. ``draws`` (:func:`_style_draws` of the city's style) changes which
    shape and facade colour each draw picks, not the number of draws, so the layout stays
    that of the seed.

    Returns:
        One record per building (id, shape, height, centre, angle); overhanging buildings
        are appended to ``non_25d``.
    """
    ax, ay, E = lay.ax, lay.ay, lay.extent
    buildings: list[dict[str, Any]] = []
    shape_p, facades = draws
    forced_overhang = bool(shape_p[SHAPES.index("overhang")] > 0)
    for (i, j), kind in lay.block_kind.items():
        _, x0, x1 = ax[i]
        _, y0, y1 = ay[j]
        if kind == "water":
            continue
        if kind == "park":
            n = max(2, int((x1 - x0) * (y1 - y0) / 90.0))
            pts = rng.uniform([x0 + 3, y0 + 3], [x1 - 3, y1 - 3], size=(n, 2))
            rad = rng.uniform(2.0, 4.0, size=n)
            th = rng.uniform(2.0, 3.5, size=n)
            tint = rng.integers(len(M.TREE_COLORS), size=n)
            for k in range(n):
                _add_tree(b, pts[k, 0], pts[k, 1], rad[k], th[k], int(tint[k]), full, spheres)
            continue
        lot = lot_scale * float(rng.uniform(11.0, 18.0) if E < 150 else
                                rng.uniform(16.0, 28.0) if E < 400 else rng.uniform(22.0, 40.0))
        nlx = max(1, round((x1 - x0) / lot))
        nly = max(1, round((y1 - y0) / lot))
        for lx in range(nlx):
            for ly in range(nly):
                lx0 = x0 + (x1 - x0) * lx / nlx
                lx1 = x0 + (x1 - x0) * (lx + 1) / nlx
                ly0 = y0 + (y1 - y0) * ly / nly
                ly1 = y0 + (y1 - y0) * (ly + 1) / nly
                setback = float(rng.uniform(1.5, 3.5))
                shape = str(rng.choice(SHAPES, p=shape_p))
                empty = rng.uniform() < 0.08
                if forced_overhang and not empty:
                    shape, forced_overhang = "overhang", False
                p = _building_params(rng, shape, E)
                if facades is not None:
                    p["facade"] = facades[p["facade"] % len(facades)]
                tree_n = int(rng.integers(0, 3))
                tree_pts = rng.uniform(0, 1, size=(3, 2))
                a = 0.5 * (lx1 - lx0) - setback
                c = 0.5 * (ly1 - ly0) - setback
                cx, cy = 0.5 * (lx0 + lx1), 0.5 * (ly0 + ly1)
                if empty or a < 3 or c < 3:
                    for k in range(tree_n + 1):
                        tx_, ty_ = tree_pts[k % 3]
                        _add_tree(b, lx0 + 2 + tx_ * (lx1 - lx0 - 4),
                                  ly0 + 2 + ty_ * (ly1 - ly0 - 4), 2.5, 2.5, 0, full, spheres)
                    continue
                angle = 0.0
                if shape == "angled":
                    angle = math.radians(p["angle"])
                    shrink = abs(math.cos(angle)) + abs(math.sin(angle))
                    a, c = a / shrink, c / shrink
                fr = _Frame(cx, cy, angle)
                obj, top = _add_building(b, fr, a, c, shape, p, full)
                rec = {"id": obj, "shape": shape, "height_m": round(top, 3),
                       "center": [round(cx, 3), round(cy, 3)],
                       "angle_deg": round(math.degrees(angle), 3)}
                buildings.append(rec)
                if shape == "overhang":
                    non_25d.append(obj)
    return buildings


def _add_street_trees(b: _Builder, rng: np.random.Generator, lay: _Layout, full: bool,
                      spheres: dict[int, Any]) -> None:
    """Street trees along the sidewalks of x-running roads (none on crossings or the canal)."""
    ax, E, canal_col = lay.ax, lay.extent, lay.canal_col
    for ty, y0, y1 in lay.ay:
        if ty != "sidewalk":
            continue
        xs = np.arange(-E / 2 + 6.0, E / 2 - 6.0, 11.0)
        keep = rng.uniform(size=len(xs)) < 0.45
        for x in xs[keep]:
            if any(iv[0] == "road" and iv[1] - 1 < x < iv[2] + 1 for iv in ax):
                continue
            if canal_col is not None and ax[canal_col][1] - 1 < x < ax[canal_col][2] + 1:
                continue
            _add_tree(b, float(x), 0.5 * (y0 + y1), 1.8, 2.5, 1, full, spheres)


def generate_city(seed: int, extent_m: float, lod: Lod = "full", block_scale: float = 1.0,
                  lot_scale: float = 1.0, style: str = "all") -> City:
    """Generate a procedural city.

    Its parts, in the order they draw from the seed's generator (which fixes the layout):
    the plan (:func:`_plan_layout`), the ground (:func:`_add_ground`), the non-2.5D
    structures (:func:`_add_non_25d`), the blocks' buildings and trees (:func:`_add_blocks`)
    and the street trees (:func:`_add_street_trees`).

    Args:
        seed: Layout seed; the same seed gives the same layout at both levels of detail.
        extent_m: Side of the square city (metres), centred on the origin; >= 40.
        lod: "full" or "reduced" (simplified geometry, box-filtered textures).
        block_scale: Factor on the drawn block sizes (between streets).
        lot_scale: Factor on the drawn lot sizes (one building each). Both at 1 keep the
            layout of every seed as it was; ``block_scale=2, lot_scale=3`` gives the large
            blocks and buildings (35-100 m) of a downtown or an industrial area.
        style: ``"all"`` (every shape and facade colour, the layout of every seed as it
            was) or a family of :data:`STYLES`: only its building shapes and colours.

    Returns:
        The city mesh with ids and material coordinates.

    Raises:
        ValueError: Unknown ``lod`` or ``style``, a city smaller than 40 m or a scale <= 0.
    """
    draws = _style_draws(style)
    if lod not in ("full", "reduced"):
        raise ValueError(f"lod must be 'full' or 'reduced', got {lod!r}")
    if not (block_scale > 0 and lot_scale > 0):
        raise ValueError(f"block_scale and lot_scale must be > 0, got {block_scale}, "
                         f"{lot_scale}")
    if extent_m < 40:
        raise ValueError(f"extent_m {extent_m} too small (need >= 40 m)")
    full = lod == "full"
    rng = np.random.default_rng(seed)
    b = _Builder()
    E = float(extent_m)
    lay = _plan_layout(b, rng, E, block_scale)
    _add_ground(b, lay)
    non_25d = _add_non_25d(b, rng, lay)
    spheres: dict[int, Any] = {}
    buildings = _add_blocks(b, rng, lay, full, spheres, non_25d, draws, lot_scale)
    _add_street_trees(b, rng, lay, full, spheres)
    return b.build(seed=int(seed), extent_m=E, lod=lod, texture_detail=1.0 if full else 0.0,
                   buildings=buildings, non_25d=non_25d)
