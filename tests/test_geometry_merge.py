"""Tiles merged into one watertight world mesh without seams."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from o2g_warp.geometry.merge import merge_tiles, tile_weights
from o2g_warp.geometry.raster import rasterize_numpy
from o2g_warp.geometry.tiles import plan_tiles

AOI = (-100.0, -60.0, 100.0, 60.0)
ZR = (0.0, 40.0)


def _scene(x, y):
    """Ground at 2 m, a 30 m block straddling the x = 0 seam, a 15 m block across y = 0."""
    z = np.full(np.broadcast(x, y).shape, 2.0)
    z = np.where((x > -30) & (x < 25) & (y > 10) & (y < 45), 30.0, z)
    z = np.where((x > 40) & (x < 80) & (y > -20) & (y < 15), 15.0, z)
    return z


def _tile_heights(spec, g):
    c = -1.0 + (2.0 * np.arange(g) + 1.0) / g
    gx, gy = np.meshgrid(c, c, indexing="ij")
    pts = spec.box.denormalise(np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1))
    zw = _scene(pts[:, 0], pts[:, 1]).reshape(g, g)
    lo, hi = spec.box.lo[2], spec.box.hi[2]
    return (2.0 * (zw - lo) / (hi - lo) - 1.0).astype(np.float32)


def test_weights_are_a_partition_of_unity():
    tiles = plan_tiles(AOI, ZR, 3, 0.2, 0.05)
    x = np.linspace(AOI[0], AOI[2], 301)
    y = np.linspace(AOI[1], AOI[3], 181)
    w = tile_weights(tiles, x, y, 3)
    np.testing.assert_allclose(w.sum(0), 1.0, atol=1e-12)
    assert (w >= 0).all()
    # Each tile's weight vanishes outside its box.
    for t, s in enumerate(tiles):
        out = (x[:, None] < s.box.lo[0]) | (x[:, None] > s.box.hi[0]) | \
              (y[None, :] < s.box.lo[1]) | (y[None, :] > s.box.hi[1])
        assert np.all(w[t][out] == 0)


@pytest.mark.parametrize("overlap", [0.125, 0.0])
def test_merged_mesh_is_watertight_and_seamless(overlap):
    n, g, res = 2, 48, 32
    tiles = plan_tiles(AOI, ZR, n, overlap, 0.05)
    heights = [_tile_heights(s, g) for s in tiles]
    m = merge_tiles(tiles, heights, k=80.0, res=res, n=n)
    mesh = trimesh.Trimesh(m.vertices, m.faces, process=False)
    assert mesh.is_watertight
    assert len(mesh.split(only_watertight=False)) == 1
    # No duplicated vertices anywhere, in particular none along the seams x = 0, y = 0.
    assert len(np.unique(m.vertices.round(6), axis=0)) == len(m.vertices)
    top = m.vertices[:, 2] > m.vertices[:, 2].min() + 1e-3
    on_seam = top & (np.abs(m.vertices[:, 0]) < 1e-6)
    assert on_seam.sum() > 10
    # The bottom cap is a fan over its outline, a small share of the faces.
    assert 0 < m.is_bottom.sum() < 0.05 * len(m.faces)
    # Faces are labelled with all four tiles.
    assert set(np.unique(m.face_tile)) == {0, 1, 2, 3}
    # The top surface follows the scene, including across the seams.
    box = tiles[0].box
    lo = np.array([AOI[0], AOI[1], box.lo[2]])
    hi = np.array([AOI[2], AOI[3], box.hi[2]])
    vn = 2 * (m.vertices - lo) / (hi - lo) - 1
    r = 100
    h, cov = rasterize_numpy(vn, m.faces, r)
    c = -1.0 + (2.0 * np.arange(r) + 1.0) / r
    gx, gy = np.meshgrid(AOI[0] + (c + 1) / 2 * 200, AOI[1] + (c + 1) / 2 * 120, indexing="ij")
    hw = lo[2] + (h + 1) / 2 * (hi[2] - lo[2])
    err = np.abs(hw - _scene(gx, gy))
    assert cov.all()
    cell = 200.0 / (n * res)
    assert np.median(err) < 0.5
    assert np.mean(err < 2 * cell) > 0.9
    # Along the seam columns the error is no worse than elsewhere.
    seam = np.abs(gx) < cell
    flat = np.ones_like(seam)
    for d in (-2 * cell, 0.0, 2 * cell):
        flat &= (_scene(gx + d, gy) == 2.0) & (_scene(gx, gy + d) == 2.0)
    top = (np.abs(gx) < cell) & (_scene(gx, gy) == 30.0) & (_scene(gx, gy + 2 * cell) == 30.0) \
        & (_scene(gx, gy - 2 * cell) == 30.0)
    assert top.sum() > 0 and err[top].max() < 0.5
    assert err[seam & flat].max() < 0.5


def test_naive_marching_cubes_baseline_is_watertight_and_follows_the_target():
    from o2g_warp.geo import GeoFrame
    from o2g_warp.geometry.baselines import naive_mc

    rng = np.random.default_rng(0)
    xy = rng.uniform([AOI[0], AOI[1]], [AOI[2], AOI[3]], (60000, 2))
    pts = np.c_[xy, _scene(xy[:, 0], xy[:, 1])]
    frame = GeoFrame(aoi=AOI, z_range=ZR)
    v, f = naive_mc(pts, frame, 32)
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight
    lo, hi = mesh.bounds
    assert lo[0] == pytest.approx(AOI[0], abs=10) and hi[2] == pytest.approx(30, abs=2)
    from o2g_warp.geometry.dsm import rasterize_dsm

    d = rasterize_dsm(v, f, 2.0, AOI)
    ys = AOI[3] - (np.arange(d.dsm.shape[0]) + 0.5) * 2.0
    xs = AOI[0] + (np.arange(d.dsm.shape[1]) + 0.5) * 2.0
    ref = _scene(xs[None, :], ys[:, None])
    # Flat tops and ground at the target heights; only the stair-stepped outlines differ.
    assert np.mean(np.abs(d.dsm - ref) < 1.0) > 0.85


def test_flat_decimation_keeps_the_mesh_watertight_and_close():
    from scipy.spatial import cKDTree

    from o2g_warp.geometry.atlas import build_atlas
    from o2g_warp.geometry.dsm import rasterize_dsm

    n, g, res, tol = 2, 48, 32, 0.01
    tiles = plan_tiles(AOI, ZR, n, 0.125, 0.05)
    heights = [_tile_heights(s, g) for s in tiles]
    full = merge_tiles(tiles, heights, k=80.0, res=res, n=n)
    dec = merge_tiles(tiles, heights, k=80.0, res=res, n=n, flat_tol=tol)
    mesh = trimesh.Trimesh(dec.vertices, dec.faces, process=False)
    assert mesh.is_watertight and len(mesh.split(only_watertight=False)) == 1
    assert len(dec.faces) < len(full.faces) / 4
    assert mesh.volume == pytest.approx(
        trimesh.Trimesh(full.vertices, full.faces, process=False).volume, rel=1e-4)
    # Distance between the two surfaces, both ways, on dense surface samples.
    ref = trimesh.Trimesh(full.vertices, full.faces, process=False)
    a = trimesh.sample.sample_surface(mesh, 60000, seed=1)[0]
    b = trimesh.sample.sample_surface(ref, 60000, seed=2)[0]
    d_ab = cKDTree(np.vstack([b, full.vertices])).query(a)[0]
    d_ba = cKDTree(np.vstack([a, dec.vertices])).query(b)[0]
    spacing = 0.5 * np.sqrt(ref.area / 60000)  # sampling resolution of the check
    assert max(np.percentile(d_ab, 99.9), np.percentile(d_ba, 99.9)) < tol + 4 * spacing
    # The top surface seen from above stays put; only DSM cells whose centre lies at a
    # facade (a height step) may flip between roof and ground.
    d0 = rasterize_dsm(full.vertices, full.faces, 2.0, AOI).dsm
    d1 = rasterize_dsm(dec.vertices, dec.faces, 2.0, AOI).dsm
    ok = np.isfinite(d0) & np.isfinite(d1)
    assert ok.mean() > 0.99 and np.mean(np.abs(d1 - d0)[ok] < 0.05) > 0.99
    assert dec.is_bottom is not None and dec.is_bottom.sum() > 0
    at = build_atlas(dec.vertices, dec.faces, dec.face_tile, texture_size=256, workers=1,
                     hidden=dec.is_bottom)
    np.testing.assert_array_equal(at.vertices, dec.vertices[at.vmapping])
    assert at.uvs.min() >= 0 and at.uvs.max() <= 1
