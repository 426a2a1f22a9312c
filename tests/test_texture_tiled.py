"""The texture stage in tiles (``texture.tiles``): crops, sub-meshes, assembly, the seam
measure, and the stage against the whole-scene path on a toy city of four tiles."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from texture_scene_util import city_mesh, smooth_texture, write_texture_workspace

from o2g_warp import cli, urls
from o2g_warp.atomic import save_npz
from o2g_warp.cameras import PinholeCamera
from o2g_warp.geometry.atlas import build_atlas
from o2g_warp.images import read_image
from o2g_warp.texture import paint, raster, tiled
from o2g_warp.workspace import Workspace


def quadrant_atlas() -> tuple[paint.Atlas, np.ndarray]:
    """The toy city charted per quadrant (four tiles), as the geometry stage charts it."""
    m = city_mesh()
    c = m.triangles_center
    ft = (c[:, 0] > 0).astype(np.int32) + 2 * (c[:, 1] > 0).astype(np.int32)
    a = build_atlas(np.asarray(m.vertices), np.asarray(m.faces), ft, texture_size=256,
                    workers=1)
    return paint.Atlas(a.vertices, a.faces, a.uvs), a.face_tile


def sat_cameras(n: int = 5) -> list[PinholeCamera]:
    cams = []
    for i, (az, off) in enumerate([(0, 8), (90, 25), (180, 10), (270, 30), (45, 20)][:n]):
        d = np.array([math.sin(math.radians(az)), math.cos(math.radians(az)), 0.0])
        eye = np.array([0, 0, 300.0]) - 300.0 * math.tan(math.radians(off)) * d
        cams.append(PinholeCamera.look_at(eye, [0, 0, 0], d, 9.0, 160, 160, f"sat_{i}.png"))
    return cams


def oblique_cameras() -> list[PinholeCamera]:
    """Low drone-like views at 30-60 deg from the horizon, whose rays pass over other tiles."""
    cams = []
    for i, (az, el) in enumerate([(0, 30), (120, 45), (240, 60), (60, 35)]):
        d = np.array([math.cos(math.radians(el)) * math.cos(math.radians(az)),
                      math.cos(math.radians(el)) * math.sin(math.radians(az)),
                      math.sin(math.radians(el))])
        cams.append(PinholeCamera.look_at(35.0 * d, [0, 0, 0], [0, 0, 1], 70.0, 128, 128,
                                          f"drone_{i}.png"))
    return cams


@pytest.fixture(scope="module")
def quad() -> tuple[paint.Atlas, np.ndarray]:
    return quadrant_atlas()


def test_crop_camera_sees_the_same_rays() -> None:
    cam = sat_cameras()[1]
    box = (37, 21, 50, 64)
    cc = tiled.crop_camera(cam, box)
    pts = np.random.default_rng(0).uniform(-15, 15, (20, 3))
    a, _ = cam.project(pts)
    b, _ = cc.project(pts)
    np.testing.assert_allclose(b, a - np.array(box[:2], float), atol=1e-9)
    assert (cc.width, cc.height) == (50, 64)


def test_crop_box_holds_the_projected_box() -> None:
    cam = sat_cameras()[3]
    lo, hi = np.array([-10.0, -8.0, 0.0]), np.array([2.0, 5.0, 10.0])
    x0, y0, w, h = tiled.crop_box(cam, lo, hi, pad_px=0)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])
    uv, _ = cam.project(corners)
    assert np.all(uv[:, 0] >= x0) and np.all(uv[:, 0] <= x0 + w)
    assert np.all(uv[:, 1] >= y0) and np.all(uv[:, 1] <= y0 + h)
    off = np.array([1e4, 1e4, 0.0])
    assert tiled.crop_box(cam, lo + off, hi + off, 0) is None  # out of view
    up = np.array([0.0, 0.0, 1e3])
    assert tiled.crop_box(cam, lo + up, hi + up, 0) is None  # behind


def test_sub_mesh_gives_the_whole_mesh_visibility_and_colours(quad) -> None:
    """Per tile and view: the own-face pixels of the cropped sub-mesh raster are exactly the
    tile's pixels of the whole mesh's raster (the occluders are complete), and the window's
    UVs read the same colours as the atlas' UVs."""
    atlas, ft = quad
    size = 256
    tex = smooth_texture(size, seed=2)
    cams = sat_cameras() + oblique_cameras()
    plans = tiled.plan_tiles(atlas, ft, size, cams)
    assert [p.tile for p in plans] == [0, 1, 2, 3]
    # The occluders are a subset: not every other face can hide a tile.
    assert min(len(p.faces) + len(p.occluders) for p in plans) < len(atlas.faces)
    for plan in plans:
        m = tiled.tile_mesh(atlas, plan, size)
        r0, c0, side = plan.window
        win = np.zeros((side, side, 3), np.float32)
        ra, ca = max(r0, 0), max(c0, 0)
        rb, cb = min(r0 + side, size), min(c0 + side, size)
        win[ra - r0:rb - r0, ca - c0:cb - c0] = tex[ra:rb, ca:cb]
        for cam in cams:
            full = raster.rasterize(atlas.vertices, atlas.faces, cam, threads=1)
            box = tiled.crop_box(cam, plan.lo, plan.hi, 4)
            if box is None:
                continue
            x0, y0, w, h = box
            fid = full.face_id[y0:y0 + h, x0:x0 + w]
            mine = (fid >= 0) & (ft[np.maximum(fid, 0)] == plan.tile)
            # Every pixel of the tile in the whole view lies inside the crop.
            whole_mine = (full.face_id >= 0) & (ft[np.maximum(full.face_id, 0)] == plan.tile)
            assert whole_mine.sum() == mine.sum()
            sub = raster.rasterize(m["vertices"], m["faces"], tiled.crop_camera(cam, box),
                                   threads=1)
            own = (sub.face_id >= 0) & m["own"][np.maximum(sub.face_id, 0)]
            np.testing.assert_array_equal(own, mine)
            # The task's raster of its crop is the same, face for face.
            mesh = paint.Atlas(m["vertices"], m["faces"], m["uvs"])
            culled = tiled.rasterize_crop(mesh, m["own"], tiled.crop_camera(cam, box))
            if not own.any():
                assert culled is None
                continue
            assert culled is not None
            np.testing.assert_array_equal(culled[0], np.where(own, sub.face_id, -1))
            np.testing.assert_array_equal(culled[2][own], sub.depth[own])
            uv_full = raster.interpolate(atlas.uvs, atlas.faces, full)[y0:y0 + h, x0:x0 + w]
            uv_win = raster.interpolate(m["uvs"], m["faces"], sub)
            a = raster.texture(tex, uv_full, np.where(mine, 0, -1).astype(np.int32))
            b = raster.texture(win, uv_win, np.where(own, 0, -1).astype(np.int32))
            # float32 UVs in the window's frame move the bilinear weights by rounding.
            np.testing.assert_allclose(b[own], a[own], atol=2e-4)
            # The crop cut from the whole view's raster, as the stage writes it for the
            # pseudo views: the task's own raster, in the sub-mesh's face numbering (a
            # pixel centre on an edge two faces share may go to either).
            view = paint.PaintView(cam.name, cam, np.zeros((cam.height, cam.width, 3),
                                                            np.float32), full.face_id,
                                   raster.interpolate(atlas.uvs, atlas.faces, full),
                                   full.depth)
            cut = tiled.crop_raster(view, plan, size, box)
            np.testing.assert_array_equal(cut["face_id"] >= 0, own)
            assert (cut["face_id"][own] == culled[0][own]).mean() > 0.99
            np.testing.assert_allclose(cut["uv"][own], culled[1][own], atol=2e-5)
            np.testing.assert_array_equal(cut["uv"][~own], 0.0)
            np.testing.assert_allclose(cut["depth"][own], culled[2][own], rtol=1e-5)


def test_pseudo_crops_hold_the_pixels_that_show_the_tile(quad, tmp_path: Path) -> None:
    """With the view's whole-atlas raster, a view is cropped only for the tiles it shows,
    to the box of their pixels plus the padding, and each crop carries its raster."""
    atlas, ft = quad
    size = 256
    cams = oblique_cameras()
    plans = tiled.plan_tiles(atlas, ft, size, cams)
    views = paint.prepare_views(atlas, cams, [None] * len(cams), threads=1)
    ftile = np.where(tiled.hidden_faces(atlas), -1, ft)
    store = tiled.CropStore(tmp_path)
    try:
        for v in views:
            tile_of = np.where(v.face_id >= 0, ftile[np.maximum(v.face_id, 0)], -1)
            before = {p.tile: len(store.crops.get(("r", p.tile), [])) for p in plans}
            n = tiled.add_view(store, "r", v.camera, v.target, plans, 3, "pseudo", -1,
                               raster_of=v, size=size, pixel_tile=tile_of)
            shown = [p for p in plans if (tile_of == p.tile).any()]
            assert n == len(shown)
            for p in shown:
                vc, url = store.crops[("r", p.tile)][before[p.tile]]
                cam = vc.camera
                ys, xs = np.nonzero(tile_of == p.tile)
                x0, y0 = max(xs.min() - 3, 0), max(ys.min() - 3, 0)
                assert (cam["width"], cam["height"]) == (
                    min(xs.max() + 4, v.camera.width) - x0,
                    min(ys.max() + 4, v.camera.height) - y0)
                with np.load(urls.url_to_path(url)) as z:
                    fid = z["face_id"]
                    assert fid.shape == (cam["height"], cam["width"])
                    assert (fid >= 0).sum() == len(ys)
    finally:
        store.close()


def test_assemble_restores_the_owned_texels(quad) -> None:
    atlas, ft = quad
    size = 256
    tex = smooth_texture(size, seed=5)
    plans = tiled.plan_tiles(atlas, ft, size, sat_cameras())
    owner = tiled.owner_map(atlas, ft, plans, size)
    # Every texel a visible face covers is owned by that face's tile.
    ur = raster.rasterize_uv(atlas.uvs, atlas.faces, size)
    hit = ur.face_id >= 0
    np.testing.assert_array_equal(owner[hit], ft[ur.face_id[hit]])
    windows = []
    for p in plans:
        r0, c0, side = p.window
        w = np.full((side, side, 3), -1.0, np.float32)
        ra, ca = max(r0, 0), max(c0, 0)
        rb, cb = min(r0 + side, size), min(c0 + side, size)
        w[ra - r0:rb - r0, ca - c0:cb - c0] = tex[ra:rb, ca:cb]
        windows.append(w)
    out = tiled.assemble(np.zeros_like(tex), plans, windows, owner)
    np.testing.assert_array_equal(out[owner >= 0], tex[owner >= 0])
    assert np.all(out[owner < 0] == 0.0)


def test_border_step_against_a_loop() -> None:
    rng = np.random.default_rng(1)
    tiles = rng.integers(-1, 3, (9, 11))
    a, b = rng.random((9, 11, 3)), rng.random((9, 11, 3))
    rs, ts = [], []
    for y in range(9):
        for x in range(11):
            for dy, dx in ((0, 1), (1, 0)):
                yy, xx = y + dy, x + dx
                if yy < 9 and xx < 11 and tiles[y, x] >= 0 and tiles[yy, xx] >= 0 \
                        and tiles[y, x] != tiles[yy, xx]:
                    rs.append(np.abs(a[y, x] - a[yy, xx]).mean())
                    ts.append(np.abs(b[y, x] - b[yy, xx]).mean())
    got = tiled.border_step(tiles, a, b)
    assert got["pairs"] == len(rs)
    assert got["render_step"] == pytest.approx(np.mean(rs))
    assert got["excess"] == pytest.approx(np.mean(rs) - np.mean(ts))
    assert tiled.border_step(np.zeros((4, 4), int), a[:4, :4], b[:4, :4])["pairs"] == 0


def test_tile_settings_keep_the_per_texel_rates() -> None:
    s = paint.OptimiseSettings(steps=1, ssim_crop=256, ssim_window=11, views_per_step=2)
    cam = {"width": 200, "height": 200}
    crops = [tiled.ViewCrop(f"v{k}", cam, "sat", k, 400 * 400) for k in range(4)]
    t = tiled.tile_settings(s, crops, 4)
    assert t.ssim_crop == 128 and t.views_per_step == 2  # a quarter of the pixels
    assert tiled.tile_settings(s, crops, 8).views_per_step == 1  # half the views see it
    assert tiled.tile_settings(s, crops[:1], 100).views_per_step == 1  # at least one
    tiny = [tiled.ViewCrop("v0", {"width": 10, "height": 10}, "sat", 0, 400 * 400)]
    assert tiled.tile_settings(s, tiny, 1).ssim_crop == 22  # at least two SSIM windows
    no_ssim = paint.OptimiseSettings(steps=1, ssim_crop=0)
    assert tiled.tile_settings(no_ssim, crops, 4).ssim_crop == 0


@pytest.fixture(scope="module")
def quad_ws(tmp_path_factory: pytest.TempPathFactory, quad) -> tuple[Workspace, Path]:
    """A workspace of the four-tile toy city with satellite images and test views."""
    atlas, ft = quad
    return write_texture_workspace(tmp_path_factory.mktemp("quad"), atlas, ft, sat_cameras())


def _run(ws0: Workspace, model: Path, dst: Path, *sets: str) -> Workspace:
    shutil.copytree(ws0.root, dst, ignore=shutil.ignore_patterns("texture"))
    argv = ["texture", "-w", str(dst), "--preset", "test", "-q",
            "--set", f'restorer_model="{model}"', *[a for s in sets for a in ("--set", s)]]
    assert cli.main(argv) == 0
    return Workspace(dst)


def _scores(ws: Workspace) -> dict[str, float]:
    m = json.loads(ws.texture_metrics.read_text())["test_views"]["by_altitude"]
    return {f"{alt}/{kind}": m[alt][kind]["psnr_mesh"] for alt in m for kind in m[alt]}


def test_tiled_stage_matches_the_whole_scene(quad_ws, tmp_path: Path) -> None:
    """Tiles on threads against the whole-scene path, both with the fitted gains: the same
    test-view scores within 0.3 dB (per-tile view draws and SSIM windows that end at the
    crop are the differences); the outputs and the per-tile records are written; no seam
    above the whole-scene path's own step at the tile borders (which exist there too: the
    atlas is charted per tile)."""
    ws0, model = quad_ws
    whole = _run(ws0, model, tmp_path / "whole")
    tiles = _run(ws0, model, tmp_path / "tiles", "tiles=true")
    for p in (tiles.texture_image, tiles.texture_base_image, tiles.texture_mesh):
        assert p.is_file(), p
    assert not tiles.texture_partial_dir.exists()
    a, b = _scores(whole), _scores(tiles)
    assert a.keys() == b.keys()
    for k in a:
        assert abs(a[k] - b[k]) < 0.3, (k, a[k], b[k])
    m = json.loads(tiles.texture_metrics.read_text())
    assert len(m["tiled"]["tiles"]) == 4
    phases = {(t["phase"], t["tile_id"]) for t in m["tiled"]["tasks"]}
    assert phases == {(ph, f"t{i}") for ph in ("gains", "base", "round0", "round1")
                      for i in range(4)}
    assert m["satellite_views"] == 5 and m["pseudo_views"] == 4
    sw, st = tiled.test_view_seams(whole), tiled.test_view_seams(tiles)
    assert sw["views"] == st["views"] == 4 and st["pairs"] == sw["pairs"] > 50
    assert st["excess"] < sw["excess"] + 0.01, (sw, st)


def test_engines_agree_and_a_rerun_skips_finished_tiles(quad_ws, tmp_path: Path,
                                                         monkeypatch) -> None:
    """One optimiser thread per task: threads and process engines give the same texels bit
    for bit. A run stopped in the second round keeps its finished tasks, and the re-run
    skips them and ends with the same texture."""
    ws0, model = quad_ws
    a = _run(ws0, model, tmp_path / "threads", "tiles=true", "engine=threads")
    b = _run(ws0, model, tmp_path / "process", "tiles=true", "engine=process", "workers=2")
    np.testing.assert_array_equal(read_image(a.texture_image), read_image(b.texture_image))

    real = tiled.run_phase

    class Stop(Exception):
        pass

    def stop_at_round1(phase, *args, **kw):
        if phase == "round1":
            raise Stop
        return real(phase, *args, **kw)

    monkeypatch.setattr(tiled, "run_phase", stop_at_round1)
    dst = tmp_path / "stopped"
    shutil.copytree(ws0.root, dst, ignore=shutil.ignore_patterns("texture"))
    argv = ["texture", "-w", str(dst), "--preset", "test", "-q",
            "--set", f'restorer_model="{model}"', "--set", "tiles=true"]
    with pytest.raises(Stop):
        cli.main(argv)
    ws = Workspace(dst)
    done = sorted(p.parent.name for p in (ws.texture_partial_dir / "tiles").glob("*/*/task.json"))
    assert done == [f"t{i}" for i in range(4) for _ in range(3)]
    monkeypatch.setattr(tiled, "run_phase", real)
    assert cli.main(argv) == 0
    m = json.loads(ws.texture_metrics.read_text())
    status = {(t["phase"], t["status"]) for t in m["tiled"]["tasks"]}
    assert status == {("gains", "skipped"), ("base", "skipped"), ("round0", "skipped"),
                      ("round1", "done")}
    np.testing.assert_array_equal(read_image(ws.texture_image), read_image(a.texture_image))


def test_fit_gains_is_the_least_squares_line() -> None:
    """Summed sums of several parts give np.polyfit's line per image and channel; an image
    with too few pixels keeps gain 1, bias 0; gains are clamped like the optimiser's."""
    rng = np.random.default_rng(3)
    stats = np.zeros((3, 3, 5))
    want = np.zeros((2, 3, 2))
    for i in range(2):
        x = rng.uniform(0.1, 0.9, (500, 3))
        y = (0.8 + 0.2 * i) * x + 0.05 * i + rng.normal(0, 0.02, x.shape)
        for part in (slice(0, 200), slice(200, 500)):
            xs, ys = x[part], y[part]
            stats[i] += np.stack([np.full(3, len(xs)), xs.sum(0), ys.sum(0),
                                  (xs * xs).sum(0), (xs * ys).sum(0)], axis=-1)
        want[i] = [np.polyfit(x[:, c], y[:, c], 1) for c in range(3)]
    stats[2] = [10, 5, 5, 3, 3]
    g, b = paint.fit_gains(stats)
    np.testing.assert_allclose(g[:2], want[..., 0], atol=1e-5)
    np.testing.assert_allclose(b[:2], want[..., 1], atol=1e-5)
    assert (g[2] == 1).all() and (b[2] == 0).all()
    steep = np.array([[[100, 10, 80, 2, 16]] * 3])  # y = 8 x
    assert paint.fit_gains(steep)[0].max() == 5.0


def test_gain_stats_recover_each_views_gain(quad) -> None:
    """Views whose images are ``g * render + b`` of a texture give back g and b."""
    atlas, _ = quad
    tex = smooth_texture(256, seed=2, cells=16)
    views = paint.prepare_views(atlas, sat_cameras(3), [None] * 3, threads=1)
    gb = [(0.9, 0.02), (1.1, -0.03), (1.0, 0.0)]
    for v, (g, b) in zip(views, gb, strict=True):
        v.target = (g * paint.render_view(tex, v) + b).astype(np.float32)
    stats = paint.gain_stats(tex, views, 3)
    assert (stats[:, :, 0] == [[v.mask.sum()] * 3 for v in views]).all()
    g, b = paint.fit_gains(stats)
    np.testing.assert_allclose(g, [[x] * 3 for x, _ in gb], atol=1e-4)
    np.testing.assert_allclose(b, [[y] * 3 for _, y in gb], atol=1e-4)


def test_shared_gains_are_one_set_for_every_tile(quad_ws, tmp_path: Path, monkeypatch) -> None:
    """gains = fit: every tile's base and rounds hold the same gains, which follow the
    images' own gains (0.9 + 0.05 k); gains = learn: each tile learns its own."""
    ws0, model = quad_ws
    real = tiled.run_phase
    seen: dict[str, list[np.ndarray]] = {}

    def spy(phase, *args, **kw):
        out = real(phase, *args, **kw)
        if phase != "gains":
            seen[phase] = [i["gains"] for i in out[1]]
        return out

    monkeypatch.setattr(tiled, "run_phase", spy)
    _run(ws0, model, tmp_path / "shared", "tiles=true")
    for phase in ("base", "round0", "round1"):
        for g in seen[phase][1:]:
            np.testing.assert_array_equal(g, seen[phase][0])
    g = seen["base"][0].mean(1)
    np.testing.assert_allclose(g / g[0], [(0.9 + 0.05 * k) / 0.9 for k in range(5)],
                               rtol=0.03)
    _run(ws0, model, tmp_path / "per_tile", "tiles=true", "gains=learn")
    assert not np.array_equal(seen["base"][0], seen["base"][1])


def test_cached_rasters_change_nothing(quad_ws, tmp_path: Path, monkeypatch) -> None:
    """The crops' and pseudo views' rasterizations are made once and read in later
    phases; the texture is the same bit for bit as with every phase rasterizing the
    satellite crops anew."""
    ws0, model = quad_ws
    calls: dict[str, int] = {"crop": 0, "pseudo": 0}
    real_crop, real_prep, real_phase = tiled.rasterize_crop, paint.prepare_views, tiled.run_phase

    def crop(*a, **kw):
        calls["crop"] += 1
        return real_crop(*a, **kw)

    def prep(atlas, cams, *a, **kw):
        calls["pseudo"] += len(cams)
        return real_prep(atlas, cams, *a, **kw)

    monkeypatch.setattr(tiled, "rasterize_crop", crop)
    monkeypatch.setattr(paint, "prepare_views", prep)
    cached = _run(ws0, model, tmp_path / "cached", "tiles=true", "gains=learn")
    once = dict(calls)
    # The pseudo views are rasterized in round 0 only, and their crops carry their share
    # of that raster; the satellite crops are rasterized by the base tasks only.
    assert once["pseudo"] == 4 and once["crop"] > 0
    calls.update(crop=0, pseudo=0)
    monkeypatch.setattr(tiled, "run_phase", lambda *a, **kw: real_phase(
        *a, **{**kw, "rasters": None}))
    fresh = _run(ws0, model, tmp_path / "fresh", "tiles=true", "gains=learn")
    assert calls["crop"] == 3 * once["crop"]  # base and both rounds, without the cache
    np.testing.assert_array_equal(read_image(cached.texture_image), read_image(fresh.texture_image))


def test_a_worker_killed_mid_tile_is_survived(quad_ws, tmp_path: Path, monkeypatch) -> None:
    ws0, model = quad_ws
    marker = tmp_path / "died"
    monkeypatch.setenv("O2G_TEST_DIE_MARKER", str(marker))
    monkeypatch.setattr(tiled, "TASK_FUNC", "texture_worker_death:paint_or_die")
    ws = _run(ws0, model, tmp_path / "run", "tiles=true", "engine=process", "workers=2")
    assert marker.is_file() and int(marker.read_text()) > 0
    ref = _run(ws0, model, tmp_path / "ref", "tiles=true", "engine=threads")
    np.testing.assert_array_equal(read_image(ws.texture_image), read_image(ref.texture_image))


def test_atlas_without_face_tile_is_refused(quad_ws, tmp_path: Path, capsys) -> None:
    ws0, model = quad_ws
    dst = tmp_path / "noft"
    shutil.copytree(ws0.root, dst, ignore=shutil.ignore_patterns("texture"))
    ws = Workspace(dst)
    with np.load(ws.geometry_atlas) as z:
        arrays = {k: z[k] for k in z.files if k != "face_tile"}
    save_npz(ws.geometry_atlas, **arrays)
    argv = ["texture", "-w", str(dst), "--preset", "test", "-q",
            "--set", f'restorer_model="{model}"', "--set", "tiles=true"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "atlas.npz" in err and "face_tile" in err
