"""Material ids of the procedural city and colour palettes for its objects.

The ids are the constants of :mod:`o2g_warp.kernels.raytrace`, where the procedural
patterns (window grids, lane markings, paving, roof tiles) are evaluated per ray hit.
"""

from __future__ import annotations

import numpy as np

from o2g_warp.kernels import raytrace as rt

MATERIALS: dict[str, int] = {
    "grass": int(rt.MAT_GRASS), "road": int(rt.MAT_ROAD), "asphalt": int(rt.MAT_ASPHALT),
    "sidewalk": int(rt.MAT_SIDEWALK), "water": int(rt.MAT_WATER), "plaza": int(rt.MAT_PLAZA),
    "facade": int(rt.MAT_FACADE), "roof_flat": int(rt.MAT_ROOF_FLAT),
    "roof_tiles": int(rt.MAT_ROOF_TILES), "metal": int(rt.MAT_METAL), "tree": int(rt.MAT_TREE),
    "trunk": int(rt.MAT_TRUNK), "concrete": int(rt.MAT_CONCRETE),
    "parapet": int(rt.MAT_PARAPET),
}
"""Material name -> id (the value written per pixel in ``material_id``)."""

MATERIAL_NAMES: list[str] = [n for n, _ in sorted(MATERIALS.items(), key=lambda kv: kv[1])]
"""Material id -> name."""

WATER_ID: int = MATERIALS["water"]

FACADE_COLORS = np.array([
    [0.72, 0.66, 0.55], [0.8, 0.78, 0.72], [0.55, 0.55, 0.56], [0.55, 0.3, 0.22],
    [0.62, 0.5, 0.38], [0.42, 0.5, 0.58], [0.85, 0.82, 0.74], [0.68, 0.58, 0.48],
], np.float32)
"""Linear RGB base colours of walls (sandstone, plaster, concrete, brick, ...)."""

TREE_COLORS = np.array([[0.12, 0.28, 0.08], [0.16, 0.32, 0.1], [0.2, 0.3, 0.12]], np.float32)

PLAZA_COLORS = np.array([[0.5, 0.48, 0.45], [0.42, 0.4, 0.38], [0.55, 0.5, 0.42]], np.float32)
