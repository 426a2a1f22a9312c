"""UV atlas: per-tile charts packed into one atlas, consistent with the merged mesh."""

from __future__ import annotations

import numpy as np

from o2g_warp.geometry.atlas import build_atlas
from o2g_warp.geometry.merge import merge_tiles
from o2g_warp.geometry.tiles import plan_tiles


def _merged():
    aoi, zr, n, g = (-50.0, -50.0, 50.0, 50.0), (0.0, 30.0), 2, 32
    tiles = plan_tiles(aoi, zr, n, 0.125, 0.05)
    hs = []
    for s in tiles:
        c = -1.0 + (2.0 * np.arange(g) + 1.0) / g
        gx, gy = np.meshgrid(c, c, indexing="ij")
        w = s.box.denormalise(np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1))
        z = np.where((np.abs(w[:, 0] - 5) < 20) & (np.abs(w[:, 1] + 3) < 15), 25.0, 1.0)
        lo, hi = s.box.lo[2], s.box.hi[2]
        hs.append((2 * (z.reshape(g, g) - lo) / (hi - lo) - 1).astype(np.float32))
    return merge_tiles(tiles, hs, 80.0, 16, n)


def _uv_area(uv, f):
    a, b, c = uv[f[:, 0]], uv[f[:, 1]], uv[f[:, 2]]
    ab, ac = b - a, c - a
    return 0.5 * (ab[:, 0] * ac[:, 1] - ab[:, 1] * ac[:, 0])


def test_atlas_matches_mesh_and_charts_do_not_overlap():
    m = _merged()
    at = build_atlas(m.vertices, m.faces, m.face_tile, texture_size=512, workers=2,
                     hidden=m.is_bottom)
    nh = int(m.is_bottom.sum())
    assert nh > 0 and np.all(at.uvs[at.faces[-nh:]] == 0)
    assert at.uvs.dtype == np.float32 and at.faces.dtype == np.int32
    assert at.uvs.min() >= 0 and at.uvs.max() <= 1
    np.testing.assert_array_equal(at.vertices, m.vertices[at.vmapping])
    # Same triangles as the merged mesh (as sets of original vertex ids).
    a = {tuple(sorted(t)) for t in at.vmapping[at.faces].tolist()}
    b = {tuple(sorted(t)) for t in m.faces.tolist()}
    assert a == b and len(at.faces) == len(m.faces)
    assert set(np.unique(at.face_tile)) == set(np.unique(m.face_tile))
    # Non-degenerate charts whose total area fits in the unit square.
    area = np.abs(_uv_area(at.uvs, at.faces[:-nh]))
    assert (area > 0).mean() > 0.99
    assert 0.2 < area.sum() <= 1.0
    # Overlap check: rasterise triangle centroids' texels; distinct faces rarely share one.
    res = 2048
    cen = at.uvs[at.faces[:-nh]].mean(1)
    cells = (np.floor(cen[:, 0] * res) * res + np.floor(cen[:, 1] * res)).astype(np.int64)
    assert len(np.unique(cells)) > 0.97 * len(cells)
    # Tiles occupy disjoint rectangles of the atlas.
    boxes = []
    shown = np.arange(len(at.faces)) < len(at.faces) - nh
    for t in np.unique(at.face_tile):
        uv = at.uvs[at.faces[(at.face_tile == t) & shown].reshape(-1)]
        boxes.append((*uv.min(0), *uv.max(0)))
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            x0, y0, x1, y1 = boxes[i]
            u0, v0, u1, v1 = boxes[j]
            assert x1 <= u0 + 1e-6 or u1 <= x0 + 1e-6 or y1 <= v0 + 1e-6 or v1 <= y0 + 1e-6
