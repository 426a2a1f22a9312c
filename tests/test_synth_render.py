"""Renderer and ray-casting kernels against an analytic box scene (NumPy reference)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from o2g_warp.cameras import PinholeCamera
from o2g_warp.synth.city import city_from_mesh, generate_city
from o2g_warp.synth.render import RayCaster, Renderer, SatDegradation

LO = np.array([-5.0, -4.0, 0.0])
HI = np.array([5.0, 4.0, 10.0])


def _box_city():
    box = trimesh.creation.box(bounds=np.stack([LO, HI]))
    return city_from_mesh(box.vertices, box.faces), box


def _slab(origins, dirs):
    """Reference ray/box intersection: entry distance (inf on miss) and entry normal."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (LO - origins) / dirs
        t2 = (HI - origins) / dirs
    tmin = np.minimum(t1, t2)
    tmax = np.maximum(t1, t2)
    tn = tmin.max(-1)
    tf = tmax.min(-1)
    hit = (tn <= tf) & (tf > 0)
    axis = tmin.argmax(-1)
    n = np.zeros_like(dirs)
    idx = np.arange(len(dirs))
    n[idx, axis] = -np.sign(dirs[idx, axis])
    return np.where(hit, tn, np.inf), n


def _reference(cam):
    o, d = cam.pixel_rays()
    t, n = _slab(o.reshape(-1, 3), d.reshape(-1, 3))
    depth = t * (d.reshape(-1, 3) @ cam.forward)
    return depth.reshape(cam.height, cam.width), n.reshape(cam.height, cam.width, 3)


def _edge_band(mask):
    """Pixels next to a silhouette change (a 1-pixel tolerance band)."""
    m = mask.astype(np.int8)
    band = np.zeros_like(mask)
    band[1:] |= m[1:] != m[:-1]
    band[:-1] |= m[1:] != m[:-1]
    band[:, 1:] |= m[:, 1:] != m[:, :-1]
    band[:, :-1] |= m[:, 1:] != m[:, :-1]
    return band


@pytest.mark.parametrize("eye", [(0.3, 0.2, 60.0), (30.0, -40.0, 25.0), (-22.0, 18.0, 6.0)])
def test_box_depth_silhouette_normals(eye):
    city, _ = _box_city()
    r = Renderer(city, shadows=False)
    cam = PinholeCamera.look_at(eye, (0, 0, 5), (0, 0, 1), 40.0, 96, 72)
    out = r.render(cam, threads=2)
    ref_depth, ref_n = _reference(cam)
    ref_mask = np.isfinite(ref_depth)
    mask = np.isfinite(out.depth)
    assert ref_mask.any() and (~ref_mask).any()
    band = _edge_band(ref_mask)
    assert np.array_equal(mask[~band], ref_mask[~band])
    both = mask & ref_mask & ~band
    np.testing.assert_allclose(out.depth[both], ref_depth[both], rtol=2e-5, atol=1e-3)
    np.testing.assert_allclose(out.normal[both], ref_n[both], atol=1e-5)
    assert np.all(out.object_id[~mask] == -1) and np.all(out.object_id[mask] == 0)
    assert np.all(out.material_id[mask] == city.face_material[0])


def test_threads_give_identical_images():
    city = generate_city(3, 80.0)
    r = Renderer(city)
    cam = PinholeCamera.look_at((10, -50, 60), (0, 0, 0), (0, 0, 1), 50.0, 80, 61)
    a = r.render(cam, threads=1, spp=2)
    b = r.render(cam, threads=2, spp=2)
    c = r.render(cam, threads=3, spp=2)
    for x, y in ((a, b), (a, c)):
        assert np.array_equal(x.rgb, y.rgb)
        assert np.array_equal(x.depth, y.depth)
        assert np.array_equal(x.object_id, y.object_id)
        assert np.array_equal(x.material_id, y.material_id)
    assert 0.05 < a.rgb.mean() < 0.95


def test_shadow_darkens_ground_behind_box():
    box = trimesh.creation.box(bounds=[[-2, -2, 0], [2, 2, 6]])
    ground = trimesh.creation.box(bounds=[[-40, -40, -1], [40, 40, 0]])
    mesh = trimesh.util.concatenate([box, ground])
    city = city_from_mesh(mesh.vertices, mesh.faces)
    # Sun from the north-east at 45 deg: the shadow falls to the south-west.
    r = Renderer(city, sun_elevation_deg=45.0, sun_azimuth_deg=45.0)
    cam = PinholeCamera.look_at((0, 0, 80), (0, 0, 0), (0, 1, 0), 40.0, 64, 64)
    img = r.render(cam).rgb.mean(-1)
    uv_sw, _ = cam.project(np.array([[-4.5, -4.5, 0.0]]))
    uv_ne, _ = cam.project(np.array([[4.5, 4.5, 0.0]]))
    sw = img[int(uv_sw[0, 1]), int(uv_sw[0, 0])]
    ne = img[int(uv_ne[0, 1]), int(uv_ne[0, 0])]
    assert sw < 0.8 * ne


def test_raycaster_dsm_and_enclosure():
    _, box = _box_city()
    rc = RayCaster(box.vertices, box.faces)
    z, face = rc.dsm(-8.0, 8.0, 0.5, (32, 32), z_top=100.0)
    xs = -8.0 + (np.arange(32) + 0.5) * 0.5
    ys = 8.0 - (np.arange(32) + 0.5) * 0.5
    X, Y = np.meshgrid(xs, ys)
    inside = (np.abs(X) < 5) & (np.abs(Y) < 4)
    assert np.array_equal(np.isfinite(z), inside)
    np.testing.assert_allclose(z[inside], 10.0, atol=1e-4)
    assert np.all(face[~inside] == -1)
    dirs = np.random.default_rng(0).normal(size=(32, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    pts = np.array([[0.0, 0.0, 5.0], [0.0, 0.0, 10.0]])
    nrm = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    # A point inside the box only sees its back faces; one on the roof sees the sky.
    counts = rc.open_directions(pts, nrm, dirs)
    assert counts[0] == 0 and counts[1] > 0


def test_hit_uv_matches_numpy_barycentrics():
    rng = np.random.default_rng(1)
    tri = np.array([[0.0, 0.0, 0.0], [4.0, 0.5, 0.0], [1.0, 3.0, 0.0]])
    city = city_from_mesh(tri, np.array([[0, 1, 2]]))
    uvs = rng.uniform(-5, 5, size=(1, 3, 2)).astype(np.float32)
    w = rng.dirichlet([1, 1, 1], size=50)
    pts = w @ tri
    rc = RayCaster(city.vertices, city.faces)
    got = rc.hit_uv(uvs, pts + np.array([0, 0, 5]), np.tile([0.0, 0.0, -1.0], (50, 1)))
    np.testing.assert_allclose(got, w @ uvs[0], atol=1e-4)


def test_degradation_is_seeded_and_bounded():
    img = np.random.default_rng(0).uniform(size=(20, 30, 3)).astype(np.float32)
    d = SatDegradation(blur_sigma_px=1.0, haze=0.1, noise_std=0.02)
    a = d.apply(img, np.random.default_rng(5))
    b = d.apply(img, np.random.default_rng(5))
    assert np.array_equal(a, b) and a.min() >= 0 and a.max() <= 1
    assert a.std() < img.std()


def test_cast_rays_matches_slab_reference():
    _, box = _box_city()
    rc = RayCaster(box.vertices, box.faces)
    rng = np.random.default_rng(3)
    origins = rng.uniform(-20, 20, size=(400, 3)) + np.array([0.0, 0.0, 5.0])
    targets = rng.uniform(LO, HI, size=(400, 3))
    dirs = targets - origins
    dirs[::4] = rng.normal(size=(100, 3))  # some rays miss
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    outside = np.any((origins < LO) | (origins > HI), axis=1)
    origins, dirs = origins[outside], dirs[outside]
    t, face, nrm = rc.cast(origins, dirs)
    ref_t, ref_n = _slab(origins, dirs)
    hit = np.isfinite(ref_t)
    assert hit.sum() > 50 and (~hit).sum() > 5
    # Rays grazing an edge may go either way; everything else must agree exactly.
    clear = np.ones(len(t), bool)
    p = origins + dirs * np.where(hit, ref_t, 0)[:, None]
    on_edge = (np.sum(np.isclose(p, LO, atol=1e-3) | np.isclose(p, HI, atol=1e-3), 1) >= 2)
    clear &= ~on_edge
    assert np.array_equal(np.isfinite(t)[clear], hit[clear])
    both = clear & hit
    np.testing.assert_allclose(t[both], ref_t[both], rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(np.abs(nrm[both]), np.abs(ref_n[both]), atol=1e-5)
    assert np.all(face[~np.isfinite(t)] == -1)


def test_reduced_lod_has_smoother_textures():
    cam = PinholeCamera.look_at((5, -45, 40), (0, 0, 8), (0, 0, 1), 50.0, 96, 72)
    imgs = {}
    for lod in ("full", "reduced"):
        imgs[lod] = Renderer(generate_city(2, 80.0, lod), shadows=False).render(cam).rgb
    def detail(img):
        g = img.mean(-1)
        return np.abs(np.diff(g, axis=0)).mean() + np.abs(np.diff(g, axis=1)).mean()
    assert detail(imgs["reduced"]) < 0.9 * detail(imgs["full"])
