"""The MVS stage reads view images lazily: the scene holds cameras and files, each sweep
reads its own views, fusion reads one view's colours at a time, and the result is the one
the stage gave when it held every image (depth maps, keys and cloud bit for bit); a bad
image still fails the stage, named, before any view is swept."""

from __future__ import annotations

import dataclasses
import threading
import weakref

import numpy as np
import pytest
from mvs_scene_util import PLANE, make_workspace, plane_rig

from o2g_warp import config as cfgmod
from o2g_warp import images
from o2g_warp.errors import InputError
from o2g_warp.images import read_image
from o2g_warp.mvs import pipeline, tasks
from o2g_warp.mvs.config import MVSConfig
from o2g_warp.mvs.fusion import fuse
from o2g_warp.mvs.planesweep import PlaneSweep, to_gray
from o2g_warp.mvs.scene import MVSScene, ViewFile, load_scene, resize

RESIZED = ("image_scale=0.5", "refine=true", "refine_scale=0.75", "refine_radius=1")
"""Every resize the stage makes: matched (0.5) and fine (0.75) images from the native
one, and colours of the fine depth maps from the matched image."""


@pytest.fixture(scope="module")
def rig():
    return plane_rig()


def _cfg(*overrides: str) -> MVSConfig:
    return cfgmod.resolve("mvs", "test", None, list(overrides))


def _eager(ws, cfg: MVSConfig) -> tuple[list[tasks.ViewImages], list[np.ndarray]]:
    """Every view as the stage read them when it held all images (the reference): the grey
    views and the matched RGB images, resized from the native file as it did."""
    views, rgbs = [], []
    for cam in load_scene(ws, cfg.image_scale, cfg.max_views, None).full_cameras:
        img = read_image(ws.images_dir / cam.name)
        fine_cam = fine = None
        if cfg.refine:
            fine_cam = cam.scaled(cfg.refine_scale) if cfg.refine_scale != 1.0 else cam
            fine = resize(img, fine_cam.width, fine_cam.height) if fine_cam is not cam else img
        sc = cam.scaled(cfg.image_scale) if cfg.image_scale != 1.0 else cam
        rgb = resize(img, sc.width, sc.height) if cfg.image_scale != 1.0 else img
        views.append(tasks.ViewImages(
            sc.name, sc, to_gray(rgb, cfg.prefilter_sigma_px), fine_cam,
            to_gray(fine, cfg.prefilter_sigma_px) if fine is not None else None))
        rgbs.append(rgb)
    return views, rgbs


def test_the_scene_holds_no_pixels(rig, tmp_path):
    cams, imgs = rig
    ws = make_workspace(tmp_path / "ws", cams, imgs)
    cfg = _cfg(*RESIZED)
    scene = load_scene(ws, cfg.image_scale, 0, cfg.refine_scale)

    def arrays(x) -> bool:
        if isinstance(x, np.ndarray):
            return True
        if isinstance(x, list | tuple):
            return any(arrays(y) for y in x)
        return False

    assert not any(arrays(getattr(scene, f.name)) for f in dataclasses.fields(MVSScene))
    assert not any(f.type == "np.ndarray" for f in dataclasses.fields(ViewFile))
    assert [f.path for f in scene.files] == [ws.images_dir / c.name for c in cams]
    assert scene.image(1).shape == (32, 32, 3)
    matched, fine = scene.files[1].read()
    assert matched.shape == (32, 32, 3) and fine is not None and fine.shape == (48, 48, 3)


def test_lazy_stage_gives_the_eager_depth_maps_keys_and_cloud(rig, tmp_path, monkeypatch):
    cams, imgs = rig
    ws = make_workspace(tmp_path / "ws", cams, imgs)
    cfg = _cfg(*RESIZED)
    fused: dict = {}

    def recording_fuse(maps, colours, neighbours, **options):
        fused.update(maps=maps, neighbours=neighbours, options=options,
                     colours=[np.array(c) for c in colours])
        return fuse(maps, colours, neighbours, **options)

    monkeypatch.setattr(pipeline, "fuse", recording_fuse)
    res = pipeline.run_mvs(ws, cfg, progress=False)
    views, rgbs = _eager(ws, cfg)
    scene = load_scene(ws, cfg.image_scale, cfg.max_views, cfg.refine_scale)
    nb, _ = pipeline.neighbours_or_fail(ws, scene, cfg)
    refs = [i for i in range(len(views)) if nb[i]]
    assert [m.name for m in res.depth_maps] == [views[i].name for i in refs]
    z = scene.geo.z_range
    for i, got in zip(refs, res.depth_maps, strict=True):
        group = [views[j] for j in [i, *nb[i]]]
        key = tasks.view_key(cfg, [v.camera for v in group],
                             [tasks.view_digest(v) for v in group], (float(z[0]), float(z[1])))
        assert res.stats["planes"][got.name]["key"] == key  # the depth caches stay valid
        want, _ = tasks.sweep_view(views[i], group[1:], z, cfg)
        assert got.depth.shape == (48, 48)  # at the refinement resolution
        for k in ("depth", "height", "confidence", "views", "planar"):
            a, b = getattr(got, k), getattr(want, k)
            assert (a is None) == (b is None), k
            if a is not None:
                assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), (got.name, k)
    # Fusion got the eager colours (the matched image resized to each map) ...
    colours = [resize(rgbs[i], 48, 48) for i in refs]
    assert all(a.tobytes() == b.tobytes()
               for a, b in zip(fused["colours"], colours, strict=True))
    # ... and gave the eager cloud.
    want_cloud, _ = fuse(fused["maps"], colours, fused["neighbours"], **fused["options"])
    for k in ("xyz", "rgb", "normals"):
        np.testing.assert_array_equal(getattr(res.cloud, k), getattr(want_cloud, k))


class LiveImages:
    """Counts the images :func:`o2g_warp.images.read_image` returned that are still alive."""

    def __init__(self) -> None:
        self.live = self.most = self.reads = 0
        self._lock = threading.Lock()

    def _gone(self) -> None:
        with self._lock:
            self.live -= 1

    def read(self, path):
        img = read_image(path)
        with self._lock:
            self.live += 1
            self.reads += 1
            self.most = max(self.most, self.live)
        weakref.finalize(img, self._gone)
        return img


@pytest.mark.parametrize("overrides", [(), RESIZED, ("fusion_tile_m=12",)],
                         ids=["native", "resized", "tiled"])
def test_the_stage_never_holds_every_image(rig, tmp_path, monkeypatch, overrides):
    cams, imgs = rig
    ws = make_workspace(tmp_path / "ws", cams, imgs)
    cfg = _cfg("threads=2", *overrides)
    count = LiveImages()
    monkeypatch.setattr(images, "read_image", count.read)
    res = pipeline.run_mvs(ws, cfg, progress=False)
    assert len(res.depth_maps) == len(cams) == 4
    # Keys (once per view), sweeps (each view with its neighbours), colours (once per map).
    assert count.reads >= 2 * len(cams)
    assert 1 <= count.most <= cfg.threads < len(cams)
    assert count.live == 0


def test_external_cloud_colours_are_read_one_view_at_a_time(rig, tmp_path, monkeypatch):
    from o2g_warp.pointcloud import PointCloud, write_ply

    cams, imgs = rig
    ws = make_workspace(tmp_path / "ws", cams, imgs)
    g = np.linspace(-10, 10, 30)
    x, y = np.meshgrid(g, g)
    xyz = np.stack([x.ravel(), y.ravel(), PLANE[0] * x.ravel() + PLANE[1] * y.ravel()
                    + PLANE[2]], 1)
    write_ply(tmp_path / "cloud.ply", PointCloud(xyz))
    count = LiveImages()
    monkeypatch.setattr(images, "read_image", count.read)
    res = pipeline.run_mvs(ws, _cfg("min_points=10"), points=tmp_path / "cloud.ply",
                           progress=False)
    assert res.cloud.rgb is not None and len(res.cloud) > 10
    # Each image read once; the loop drops one image when it binds the next.
    assert count.reads == len(cams) and count.most <= 2 < len(cams)


def _truncate(path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


@pytest.mark.parametrize("engine", ["threads", "inline"])
@pytest.mark.parametrize("damage", ["missing", "truncated", "size"])
def test_a_bad_image_is_named_before_any_view_is_swept(rig, tmp_path, monkeypatch, engine,
                                                       damage):
    from o2g_warp.atomic import save_image

    cams, imgs = rig
    ws = make_workspace(tmp_path / "ws", cams, imgs)
    bad = ws.images_dir / cams[2].name
    if damage == "missing":
        bad.unlink()
    elif damage == "truncated":
        _truncate(bad)  # the header reads; the pixels do not
        assert images.image_size(bad) == (64, 64)
    else:
        save_image(bad, imgs[2][:50])

    def swept(*_args, **_kwargs):
        raise AssertionError("a view was swept")

    monkeypatch.setattr(PlaneSweep, "run", swept)
    with pytest.raises(InputError) as e:
        pipeline.run_mvs(ws, _cfg(f"engine={engine}"), progress=False)
    assert str(bad) in str(e.value)
    assert {"missing": "not found", "truncated": "truncated",
            "size": "64x50 pixels but its camera"}[damage] in str(e.value)
    assert not ws.mvs_points.exists()


def test_shared_views_are_read_once_while_held_and_dropped_after(rig, tmp_path):
    cams, imgs = rig
    ws = make_workspace(tmp_path / "ws", cams, imgs)
    cfg = _cfg()
    scene = load_scene(ws)
    reads: list[int] = []

    def read(j: int) -> tasks.ViewImages:
        reads.append(j)
        return tasks.read_view(scene.files[j], cfg.prefilter_sigma_px)

    shared = pipeline.SharedViews(read)
    with shared.hold([0, 1]) as a, shared.hold([1, 2]) as b:
        assert a[1] is b[0] and len(shared) == 3
    assert len(shared) == 0 and sorted(reads) == [0, 1, 2]
    with shared.hold([1]):
        pass
    assert sorted(reads) == [0, 1, 1, 2]  # read again once nobody held it


def test_a_worker_refuses_an_image_other_than_the_one_keyed(rig, tmp_path, monkeypatch):
    from o2g_warp.atomic import save_image
    from o2g_warp.urls import url_to_fs

    cams, imgs = rig
    ws = make_workspace(tmp_path / "ws", cams, imgs)
    cfg = _cfg("engine=inline")
    scene = load_scene(ws)
    nb, _ = pipeline.neighbours_or_fail(ws, scene, cfg)
    real_run = tasks.run_tiles

    def swap_then_run(view_tasks, *args, **kwargs):
        url = next(t.inputs["ref_image"] for t in view_tasks if t.tile_id == "view_01")
        save_image(url_to_fs(url)[1], imgs[1] * 0.5)  # the right size, other pixels
        return real_run(view_tasks, *args, **kwargs)

    monkeypatch.setattr(tasks, "run_tiles", swap_then_run)
    with pytest.raises(tasks.ViewFailures, match="differ from those the stage keyed"):
        pipeline.sweep_views(scene, nb, cfg, progress=False, resume_dir=tmp_path / "work")
