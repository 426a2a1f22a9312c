"""Surface hypotheses, row strips, fine refinement and segment planes of the MVS stage."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from mvs_scene_util import TILTED_PLANE, intersect_plane, tilted_plane_scene
from test_mvs_kernels import DEV, arr, bilinear_ref, rig

from o2g_warp.kernels import stereo as K
from o2g_warp.mvs.config import MVSConfig
from o2g_warp.mvs.planesweep import (
    PlaneSweep,
    Surface,
    auto_planes,
    plane_homographies,
    refine_depth,
    strip_layout,
    strip_overlap_rows,
    surface_homographies,
    to_gray,
    volume_bytes_per_cell,
)
from o2g_warp.mvs.segments import fit_segment_planes, segment_image

PLANE = TILTED_PLANE


@pytest.fixture(scope="module")
def scene():
    cams, imgs = tilted_plane_scene()
    return cams, [to_gray(i) for i in imgs]


def truth(cam):
    uv = np.stack(np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5), -1)
    return intersect_plane(cam, uv, *PLANE)[..., 2]


def test_surface_warp_matches_numpy():
    rng = np.random.default_rng(3)
    ref, src = rig()
    img = rng.random((src.height, src.width)).astype(np.float32)
    gray = rng.random((ref.height, ref.width)).astype(np.float32)
    base = rng.uniform(-4, 6, (ref.height, ref.width))
    offsets = np.array([-1.0, 0.0, 2.5])
    h0 = 1.0
    g0, g1 = surface_homographies(ref, src, h0)
    shape = (3, ref.height, ref.width)
    warped = wp.empty(shape, dtype=float, device=DEV)
    rows = wp.empty(shape, dtype=wp.vec4, device=DEV)
    wp.launch(K.warp_row_sums_surface, dim=shape[:2],
              inputs=[arr(img), wp.mat33d(*g0.ravel()), wp.mat33d(*g1.ravel()),
                      arr(base - h0), arr(offsets), arr(gray), 2, warped, rows], device=DEV)
    got = warped.numpy()
    u, v = np.meshgrid(np.arange(ref.width) + 0.5, np.arange(ref.height) + 0.5)
    for k, off in enumerate(offsets):
        # Per pixel: the plane homography of that pixel's own height.
        z = (base + off).ravel()
        hs = plane_homographies(ref, src, z)
        p = np.einsum("nij,nj->ni", hs, np.c_[u.ravel(), v.ravel(), np.ones(u.size)])
        want = bilinear_ref(img, p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]).reshape(u.shape)
        ok = want >= 0
        assert ok.mean() > 0.3 and (~ok).any()
        np.testing.assert_array_equal(got[k] < 0, ~ok)
        np.testing.assert_allclose(got[k][ok], want[ok], atol=2e-5)


def test_constant_surface_equals_planes(scene):
    cams, grays = scene
    cfg = MVSConfig(sgm_paths=0, ncc_radius=3, min_confidence=-1.0)
    srcs = list(zip(cams[1:], grays[1:], strict=True))
    planes = auto_planes(cams[0], cams[1:], (-6.0, 18.0), cfg)
    base = np.full((80, 80), planes.z0 + 0.3)
    surf = Surface(base=base, z0=-0.3, dz=planes.dz, n=planes.n)
    sweep = PlaneSweep(cams[0], grays[0], cfg)
    c1, _ = sweep.cost_volume(srcs, planes)
    c2, _ = sweep.cost_volume(srcs, surf)
    np.testing.assert_allclose(c2.numpy(), c1.numpy(), atol=2e-4)


def test_strip_layout_and_memory_bound():
    cfg = MVSConfig(max_volume_mb=1024.0, strip_overlap=16, sgm_paths=8, ncc_radius=3)
    core, over = strip_layout(1440, 2560, 256, cfg)
    per_row = 256 * 2560 * volume_bytes_per_cell(cfg)
    assert over == 16 and core >= 8
    assert (core + 2 * over) * per_row <= 1024 * 2**20 < (core + 2 * over + 1) * per_row
    assert strip_layout(100, 50, 16, cfg)[0] == 100  # fits whole
    assert strip_layout(1440, 2560, 256, MVSConfig(max_volume_mb=0.0))[0] == 1440
    with pytest.raises(ValueError, match="max_volume_mb"):
        strip_layout(1440, 2560, 256, MVSConfig(max_volume_mb=256.0))


@pytest.mark.parametrize("sgm_paths", [0, 8])
def test_strips_match_whole_image(scene, sgm_paths):
    cams, grays = scene
    srcs = list(zip(cams[1:], grays[1:], strict=True))
    whole = MVSConfig(sgm_paths=sgm_paths, ncc_radius=3, min_confidence=0.5, max_volume_mb=0)
    planes = auto_planes(cams[0], cams[1:], (-6.0, 18.0), whole)
    per_row = planes.n * 80 * volume_bytes_per_cell(whole)
    # Strips of 10 kept rows + 2 x 12 overlap: 8 strips over the 80 rows.
    strips = MVSConfig(sgm_paths=sgm_paths, ncc_radius=3, min_confidence=0.5,
                       max_volume_mb=34 * per_row / 2**20, strip_overlap=12)
    a = PlaneSweep(cams[0], grays[0], whole).run(srcs, planes)
    sweep = PlaneSweep(cams[0], grays[0], strips)
    b = sweep.run(srcs, planes)
    assert len(sweep.strips) == 8
    if sgm_paths == 0:  # the overlap covers the window: the same up to float32 rounding
        np.testing.assert_allclose(b.height, a.height, atol=1e-4 * planes.dz)
        np.testing.assert_allclose(b.confidence, a.confidence, atol=1e-4)
    else:  # vertical paths restart at strip edges: nearly the same
        d = np.abs(b.height - a.height) / planes.dz
        assert np.nanmean(d < 0.1) > 0.97 and np.nanmax(d) < 0.5
    err = np.abs(b.height - truth(cams[0])) / planes.dz
    assert np.nanmax(err[3:-3, 3:-3]) < 0.5



def test_shifted_windows_in_strips_match_whole_image(scene):
    """Shifted windows reach twice the radius: the strip overlap grows to cover them."""
    cams, grays = scene
    srcs = list(zip(cams[1:], grays[1:], strict=True))
    kw = dict(sgm_paths=0, ncc_radius=3, min_confidence=0.5, shift_windows=9)
    whole = MVSConfig(max_volume_mb=0, **kw)
    assert strip_overlap_rows(MVSConfig(strip_overlap=0, **kw)) == 6
    assert strip_overlap_rows(MVSConfig(strip_overlap=0, ncc_radius=3)) == 3
    planes = auto_planes(cams[0], cams[1:], (-6.0, 18.0), whole)
    per_row = planes.n * 80 * volume_bytes_per_cell(whole)
    assert volume_bytes_per_cell(whole) == volume_bytes_per_cell(MVSConfig(sgm_paths=0)) + 4
    strips = MVSConfig(max_volume_mb=22 * per_row / 2**20, strip_overlap=0, **kw)
    a = PlaneSweep(cams[0], grays[0], whole).run(srcs, planes)
    sweep = PlaneSweep(cams[0], grays[0], strips)
    b = sweep.run(srcs, planes)
    assert len(sweep.strips) == 8
    np.testing.assert_allclose(b.height, a.height, atol=1e-4 * planes.dz)
    np.testing.assert_allclose(b.confidence, a.confidence, atol=1e-4)
    err = np.abs(a.height - truth(cams[0])) / planes.dz
    assert np.isfinite(err).mean() > 0.95 and np.nanmax(err[6:-6, 6:-6]) < 0.5


def _block_scene():
    """Three views of a block (x > 0, 8 m high, wall at x = 0) on flat ground, the roof
    more strongly textured than the ground: cameras, grey images, hit heights."""
    from mvs_scene_util import Texture, satellite_rig

    from o2g_warp.cameras import PinholeCamera

    cams = satellite_rig(n_side=2, size=64, gsd=0.5, altitude=500.0)
    top = Texture(seed=5, cell_m=0.6)
    ground = Texture(seed=6, cell_m=1.5)

    def render(cam: PinholeCamera) -> tuple[np.ndarray, np.ndarray]:
        uv = np.stack(np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5),
                      -1)
        o, d = cam.pixel_rays(uv)
        roof = o + ((8.0 - o[..., 2]) / d[..., 2])[..., None] * d
        low = o + ((0.0 - o[..., 2]) / d[..., 2])[..., None] * d
        on_roof = roof[..., 0] > 0.0
        on_wall = ~on_roof & (low[..., 0] > 0.0)
        wall_z = o[..., 2] - o[..., 0] / d[..., 0] * d[..., 2]
        img = np.where(on_roof, top(roof[..., 0], roof[..., 1]),
                       0.2 + 0.4 * ground(low[..., 0], low[..., 1]))
        img = np.where(on_wall, 0.5 + 0.1 * np.sin(wall_z), img)
        z = np.where(on_roof, 8.0, np.where(on_wall, wall_z, 0.0))
        return np.repeat(img[..., None], 3, -1).astype(np.float32), z

    rendered = [render(c) for c in cams]
    return cams, [to_gray(img) for img, _ in rendered], rendered[0][1]


def test_shifted_windows_do_not_carry_a_step_into_the_low_side():
    """Next to a wall the centred window straddles roof and ground and the stronger roof
    texture wins; a shifted window that stays on the ground matches the ground."""
    cams, grays, z = _block_scene()
    srcs = list(zip(cams[1:], grays[1:], strict=True))
    col = np.arange(cams[0].width)[None].repeat(cams[0].height, 0)
    edge = int(np.argmax(z[0] > 4.0))
    near = (z == 0.0) & (col >= edge - 4)  # ground within 4 px of the wall
    assert near.sum() > 100
    wrong = []
    for n in (1, 9):
        cfg = MVSConfig(sgm_paths=0, ncc_radius=3, min_confidence=-1.0, shift_windows=n,
                        best_k=1)  # the wall hides part of this ground from one view
        planes = auto_planes(cams[0], cams[1:], (-2.0, 10.0), cfg)
        h = PlaneSweep(cams[0], grays[0], cfg).run(srcs, planes).height
        wrong.append(np.mean(np.abs(h[near]) > 2.0))
    assert wrong[0] > 0.2 and wrong[1] < 0.5 * wrong[0]


def _fattened_band(width_px: int):
    """The block scene's reference view swept perfectly except for a band of ``width_px``
    ground pixels next to the wall that carries the roof height.

    Returns:
        cams, grays, sources, hit heights, column index per pixel, wall column, the band,
        the swept depth map and its plane step (metres).
    """
    from o2g_warp.mvs.planesweep import DepthMap, depth_from_height

    cams, grays, z = _block_scene()
    srcs = list(zip(cams[1:], grays[1:], strict=True))
    col = np.arange(cams[0].width)[None].repeat(cams[0].height, 0)
    edge = int(np.argmax(z[0] > 4.0))
    band = (col >= edge - width_px) & (col < edge) & (z == 0.0)
    swept = np.where(band | (z > 4.0), 8.0, 0.0).astype(np.float32)
    coarse = DepthMap("ref", cams[0], depth_from_height(cams[0], swept.astype(np.float64)),
                      swept, np.ones(swept.shape, np.float32), np.ones(swept.shape, np.float32))
    dz = auto_planes(cams[0], cams[1:], (-2.0, 10.0), MVSConfig(ncc_radius=3)).dz
    return cams, grays, srcs, z, col, edge, band, coarse, dz


def _on_ground(height: np.ndarray, mask: np.ndarray) -> float:
    """Share of ``mask`` pixels matched within 0.5 m of the ground (holes count as wrong)."""
    return float(np.mean(np.abs(np.nan_to_num(height[mask], nan=99.0)) < 0.5))


def test_edge_candidates_undo_a_fattened_band():
    """A swept map that carries the roof height 6 px onto the ground: the refinement
    searches one plane step around it and keeps the band wrong; with edge candidates the
    band beyond the fine window's reach of the wall is matched on the ground surface next
    to it, and the roof stays a roof."""
    cams, grays, srcs, z, col, edge, band, coarse, dz = _fattened_band(6)
    cfg = MVSConfig(ncc_radius=3, best_k=1, refine_radius=2, refine_sgm_paths=0,
                    refine_range=1.0, refine_smooth=1, min_confidence=0.3)
    plain = refine_depth(coarse, dz, cams[0], grays[0], srcs, cfg)
    edges = refine_depth(coarse, dz, cams[0], grays[0], srcs,
                         MVSConfig(**{**cfg.__dict__, "refine_edge_px": 8}))
    inner = band & (col < edge - 2)  # the fine window's own reach stays fattened
    inner[:4], inner[-4:] = False, False
    assert _on_ground(plain.height, inner) < 0.1
    assert _on_ground(edges.height, inner) > 0.8
    roof = (z > 7.9) & (col >= edge + 4) & (col < cams[0].width - 4)
    roof[:4], roof[-4:] = False, False
    assert np.mean(np.abs(edges.height[roof] - 8.0) < 0.5) > 0.95
    far = (col < edge - 16) & (z == 0.0)  # no jump nearby: the edge pass leaves it alone
    np.testing.assert_array_equal(edges.height[far], plain.height[far])


def test_a_second_edge_pass_reaches_further_into_a_wide_band():
    """A fattened band twice as wide as ``refine_edge_px``: one pass wins back the part
    next to the ground, the second pass (around what the first matched) the rest."""
    cams, grays, srcs, _, col, edge, band, coarse, dz = _fattened_band(12)
    cfg = MVSConfig(ncc_radius=3, best_k=1, refine_radius=2, refine_sgm_paths=0,
                    refine_range=1.0, refine_smooth=1, min_confidence=0.3, refine_edge_px=5)
    inner = band & (col < edge - 2)
    inner[:4], inner[-4:] = False, False
    share = []
    for passes in (1, 2):
        dm = refine_depth(coarse, dz, cams[0], grays[0], srcs,
                          MVSConfig(**{**cfg.__dict__, "refine_edge_passes": passes}))
        share.append(_on_ground(dm.height, inner))
    assert share[0] < 0.5  # 0.37 when written
    assert share[1] > 0.7  # 0.76


def _stub_edge_pass(monkeypatch, base: np.ndarray, lower_ncc, upper_ncc):
    """A 32 x 32 satellite view whose fine matches are stubbed for ``_edge_candidates``:
    the minimum-filtered base (the ground) matches with ``lower_ncc`` and the maximum-
    filtered one with ``upper_ncc`` (None: no match). Returns ``(make_depth_map, matcher
    factory, hypotheses)``."""
    from mvs_scene_util import satellite_rig

    from o2g_warp.mvs import planesweep as ps

    cam = satellite_rig(n_side=1, size=32, gsd=0.5, altitude=500.0)[0]
    shape = base.shape

    def dm(height, conf):
        height = np.asarray(height, np.float32)
        return ps.DepthMap("v", cam, ps.depth_from_height(cam, height.astype(np.float64)),
                           height, np.asarray(conf, np.float32), np.ones(shape, np.float32))

    def fake_run(self, sources, hyp, name=""):
        ncc = lower_ncc if hyp.base.max() < 1.0 else upper_ncc
        if ncc is None:
            return dm(np.full(shape, np.nan), np.full(shape, -1.0))
        return dm(hyp.base, ncc)

    monkeypatch.setattr(ps.PlaneSweep, "run", fake_run)
    return (dm, lambda cfg: ps.PlaneSweep(cam, np.zeros(shape, np.float32), cfg),
            ps.Surface(base=base, z0=-1.0, dz=0.25, n=9))


def test_edge_upper_candidate_needs_a_weak_match_and_a_good_one_of_its_own(monkeypatch):
    """The selection rule of the upper candidate, with the fine matches stubbed: it is
    tried only where the pixel's own NCC is below ``refine_edge_up_ncc`` and taken only
    where it reaches that NCC itself (a weak match beside a tower keeps its height)."""
    from o2g_warp.mvs import planesweep as ps

    h = w = 32
    base = np.zeros((h, w))
    base[:, 24:] = 40.0  # a tower on the right
    own = np.full((h, w), 0.9, np.float32)
    own[:, 12:24] = 0.3  # weak matches beside it
    up_ncc = np.where(np.arange(h)[:, None] < 16, 0.6, 0.4).repeat(w, 1).astype(np.float32)
    dm, matcher_for, hyp = _stub_edge_pass(monkeypatch, base, None, up_ncc)
    cfg = MVSConfig(refine_edge_px=16, refine_edge_m=1.0, refine_edge_up_ncc=0.5)
    out = ps._edge_candidates(dm(base, own), hyp, matcher_for(cfg), [], cfg)
    weak = own < 0.5
    np.testing.assert_array_equal(out.height[weak & (up_ncc >= 0.5)], 40.0)  # taken
    np.testing.assert_array_equal(out.height[weak & (up_ncc < 0.5)], 0.0)  # too weak itself
    np.testing.assert_array_equal(out.height[~weak], base[~weak])  # well matched: not tried


def _swept(scene):
    """The scene's reference view swept on whole-pixel planes, with the refinement settings
    of the tests below."""
    cams, grays = scene
    srcs = list(zip(cams[1:], grays[1:], strict=True))
    cfg = MVSConfig(px_per_plane=1.0, sgm_paths=8, ncc_radius=3, min_confidence=0.5,
                    refine_radius=3, refine_sgm_paths=0, refine_px_per_step=0.1)
    planes = auto_planes(cams[0], cams[1:], (-6.0, 18.0), cfg)
    return cams, grays, srcs, cfg, planes, PlaneSweep(cams[0], grays[0], cfg).run(srcs, planes)


def test_refinement_keeps_the_swept_height_where_it_cannot_match(scene):
    cams, grays, srcs, cfg, planes, coarse = _swept(scene)
    ref = grays[0].copy()
    ref[30:50, 30:50] = 0.5  # no texture left for the fine window
    patch = np.zeros(ref.shape, bool)
    patch[34:46, 34:46] = True
    drop = refine_depth(coarse, planes.dz, cams[0], ref, srcs, cfg)
    keep = refine_depth(coarse, planes.dz, cams[0], ref, srcs,
                        MVSConfig(**{**cfg.__dict__, "refine_keep_coarse": True}))
    assert np.isnan(drop.height[patch]).all()
    assert np.isfinite(keep.height[patch]).all()
    assert np.nanmax(np.abs(keep.height - truth(cams[0]))[patch]) < 0.5 * planes.dz
    both = np.isfinite(drop.height)
    np.testing.assert_array_equal(keep.height[both], drop.height[both])


def test_refinement_beats_the_plane_step(scene):
    cams, grays, srcs, cfg, planes, coarse = _swept(scene)
    fine = refine_depth(coarse, planes.dz, cams[0], grays[0], srcs, cfg)
    z = truth(cams[0])
    e0 = np.abs(coarse.height - z)[3:-3, 3:-3]
    e1 = np.abs(fine.height - z)[3:-3, 3:-3]
    assert np.isfinite(e1).mean() > 0.95
    assert np.nanmedian(e1) < 0.5 * np.nanmedian(e0)
    assert np.nanmedian(e1) < 0.03 * planes.dz * 2  # a few hundredths of a plane step
    assert np.nanmax(e1) < 0.25 * planes.dz


def test_segment_planes_fill_and_keep():
    rng = np.random.default_rng(0)
    h, w = 60, 80
    gray = np.full((h, w), 0.3)
    gray[10:50, 10:40] = 0.7  # a roof
    gray += rng.normal(0, 0.002, gray.shape)
    _, u = np.mgrid[0:h, 0:w]
    roof = 12.0 + 0.05 * u
    z = np.where(gray > 0.5, roof, 0.0) + rng.normal(0, 0.25, (h, w))
    z[rng.random((h, w)) < 0.4] = np.nan  # holes
    z[30, 25] = 20.0  # a chimney on the roof, far from the plane
    labels = segment_image(gray, 0.01, 40)
    assert labels.max() == 2 and labels[30, 25] != labels[5, 5]
    fit = fit_segment_planes(z, gray, tol_m=1.0)
    assert fit.fitted == 2
    inner = np.zeros((h, w), bool)
    inner[13:47, 13:37] = True
    err = np.abs(fit.height - roof)[inner]
    err[np.ravel_multi_index((30 - 13, 25 - 13), (34, 24))] = 0.0
    assert np.isfinite(fit.height[inner]).all()
    assert np.max(err) < 0.2
    assert fit.height[30, 25] == pytest.approx(20.0)  # kept, not flattened
    ground = labels == labels[5, 5]
    assert np.nanmax(np.abs(fit.height[ground])) < 0.2
    # A segment without enough matched heights stays as it was.
    z2 = z.copy()
    z2[gray > 0.5] = np.nan
    z2[20, 20] = 13.0
    fit2 = fit_segment_planes(z2, gray, tol_m=1.0)
    assert np.isnan(fit2.height[30, 30]) and fit2.fitted == 1


def test_textureless_segment_is_spanned_from_its_border():
    rng = np.random.default_rng(1)
    h, w = 60, 80
    gray = rng.uniform(0.0, 1.0, (h, w))  # textured surroundings: edge pixels
    gray[15:45, 20:60] = 0.5 + rng.normal(0, 0.001, (30, 40))  # a textureless pond
    _, u = np.mgrid[0:h, 0:w]
    plane = 4.0 + 0.02 * u
    z = plane + rng.normal(0, 0.1, (h, w))
    z[15:45, 20:60] = np.nan  # nothing matched inside
    z[rng.random((h, w)) < 0.2] = np.nan
    inside = np.zeros((h, w), bool)
    inside[18:42, 23:57] = True
    assert (segment_image(gray, 0.01, 40)[inside] > 0).all()
    alone = fit_segment_planes(z, gray, tol_m=1.0)
    assert np.isnan(alone.height[inside]).all()  # no interior samples: not filled
    fit = fit_segment_planes(z, gray, tol_m=1.0, border_px=6)
    assert fit.planar[inside].all()
    assert np.abs(fit.height[inside] - plane[inside]).max() < 0.2
    # Border pixels keep their own heights.
    ring = np.isfinite(z) & ~fit.planar
    np.testing.assert_array_equal(fit.height[ring], z[ring].astype(np.float32))


def test_edge_lower_candidate_must_win_by_the_margin(monkeypatch):
    """The selection rule of the lower candidate, with the fine matches stubbed: with
    ``refine_edge_down_margin`` it replaces a match only where its NCC is higher by more
    than the margin (a tiled roof whose ground alias matches a little better stays a roof)."""
    from o2g_warp.mvs import planesweep as ps

    h = w = 32
    base = np.zeros((h, w))
    base[:, 16:] = 12.0  # a roof on the right
    own = np.full((h, w), 0.6, np.float32)
    low_ncc = np.where(np.arange(h)[:, None] < 16, 0.65, 0.9).repeat(w, 1).astype(np.float32)
    dm, matcher_for, hyp = _stub_edge_pass(monkeypatch, base, low_ncc, None)
    for margin, lowered_rows in ((0.0, slice(0, h)), (0.1, slice(16, h))):
        cfg = MVSConfig(refine_edge_px=16, refine_edge_m=1.0, refine_edge_down_margin=margin)
        out = ps._edge_candidates(dm(base, own), hyp, matcher_for(cfg), [], cfg)
        want = base.copy()
        want[lowered_rows, 16:] = 0.0  # taken where the lower NCC wins by the margin
        np.testing.assert_array_equal(out.height, want)
    with pytest.raises(ValueError, match="refine_edge_down_margin"):
        MVSConfig(refine_edge_down_margin=-0.1)


def test_census_cost_in_strips_matches_whole_image_and_finds_the_planes(scene):
    """The census window may reach beyond the NCC window: the strip overlap covers it."""
    cams, grays = scene
    srcs = list(zip(cams[1:], grays[1:], strict=True))
    kw = dict(sgm_paths=0, ncc_radius=3, min_confidence=0.5, census_weight=0.5,
              census_radius=5)
    whole = MVSConfig(max_volume_mb=0, **kw)
    assert strip_overlap_rows(MVSConfig(strip_overlap=0, **kw)) == 5
    assert strip_overlap_rows(MVSConfig(strip_overlap=0, **{**kw, "census_weight": 0.0})) == 3
    planes = auto_planes(cams[0], cams[1:], (-6.0, 18.0), whole)
    per_row = planes.n * 80 * volume_bytes_per_cell(whole)
    strips = MVSConfig(max_volume_mb=20 * per_row / 2**20, strip_overlap=0, **kw)
    a = PlaneSweep(cams[0], grays[0], whole).run(srcs, planes)
    sweep = PlaneSweep(cams[0], grays[0], strips)
    b = sweep.run(srcs, planes)
    assert len(sweep.strips) == 8
    # The same windows, but a strip's homographies are shifted to its first row, so its
    # warped samples round otherwise in float32: a census bit of two nearly equal samples
    # can flip, and the census's steps of 1/n make a few cost minima flat enough for the
    # sub-plane fit to move by a few thousandths of a plane.
    d = np.abs(b.height - a.height) / planes.dz
    assert np.mean(d < 1e-4) > 0.999 and np.nanmax(d) < 0.02
    c = np.abs(b.confidence - a.confidence)
    assert np.mean(c < 1e-4) > 0.999 and np.nanmax(c) < 0.01
    ncc = PlaneSweep(cams[0], grays[0], MVSConfig(max_volume_mb=0, **{**kw, "census_weight": 0.0}))
    assert not np.allclose(ncc.run(srcs, planes).confidence, a.confidence)  # census counted
    err = np.abs(a.height - truth(cams[0])) / planes.dz
    assert np.isfinite(err).mean() > 0.95 and np.nanmax(err[6:-6, 6:-6]) < 0.5
