"""Tiled MVS fusion (``mvs.fusion_tile_m``): the whole-scene cloud bit for bit, finished
views and tiles skipped on a re-run, a failing tile named while the others are kept, and
each tile reading only the points of its own area and margin."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from mvs_scene_util import make_workspace, plane_rig

from o2g_warp import config as cfgmod
from o2g_warp.errors import InputError
from o2g_warp.mvs import pipeline, tiled_fusion
from o2g_warp.mvs.config import MVSConfig
from o2g_warp.mvs.fusion import fuse, view_points, voxel_index
from o2g_warp.mvs.pipeline import MVSResult, run_mvs
from o2g_warp.mvs.tiled_fusion import FusionFailures, FusionGrid, fuse_tiled

AOI = (-15.0, -15.0, 15.0, 15.0)


@pytest.fixture(scope="module")
def rig():
    return plane_rig()


def _cfg(*overrides: str) -> MVSConfig:
    return cfgmod.resolve("mvs", "test", None, list(overrides))


@pytest.fixture(scope="module")
def whole(rig, tmp_path_factory) -> MVSResult:
    cams, imgs = rig
    ws = make_workspace(tmp_path_factory.mktemp("whole") / "ws", cams, imgs)
    return run_mvs(ws, _cfg(), progress=False, write=False)


@pytest.fixture(scope="module")
def inputs(whole):
    """Depth maps, colours, consistency neighbours and fusion options of the rig (as
    :func:`o2g_warp.mvs.pipeline.run_mvs` passes them to the fusion)."""
    maps = whole.depth_maps
    cols = [np.random.default_rng(i).random((*m.depth.shape, 3)).astype(np.float32)
            for i, m in enumerate(maps)]
    nb = {k: [j for j in range(len(maps)) if j != k] for k in range(len(maps))}
    opts = dict(min_consistent=1, max_reproj_px=1.0, max_depth_m=1.5, voxel_m=0.25,
                outlier_k=8, outlier_std=2.5, normal_k=12, aoi=AOI)
    return maps, cols, nb, opts


def _same_cloud(a, b) -> None:
    np.testing.assert_array_equal(a.xyz, b.xyz)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.normals, b.normals)


def _tiled(inputs, work: Path, **kw):
    maps, cols, nb, opts = inputs
    kw = {"tile_m": 8.0, "margin_m": 2.0, **kw}
    return fuse_tiled(maps, cols, nb, **opts, work_dir=work, progress=False, **kw)


def test_config_keys_are_checked() -> None:
    assert MVSConfig().fusion_tile_m == 0.0  # whole-scene fusion stays the default
    with pytest.raises(ValueError, match="fusion_tile_m and fusion_margin_m"):
        MVSConfig(fusion_tile_m=-1.0)
    with pytest.raises(ValueError, match="fusion_tile_m and fusion_margin_m"):
        MVSConfig(fusion_margin_m=-0.5)
    with pytest.raises(ValueError, match="tiny beside"):
        MVSConfig(fusion_tile_m=0.1, fusion_margin_m=4.0)


@pytest.mark.parametrize(("tile_m", "margin_m"), [(8.0, 2.0), (5.0, 0.5), (40.0, 0.0)])
def test_tiled_cloud_is_the_whole_scene_cloud_bit_for_bit(inputs, tmp_path, tile_m,
                                                          margin_m) -> None:
    maps, cols, nb, opts = inputs
    ref, rstats = fuse(maps, cols, nb, **opts)
    cloud, stats = _tiled(inputs, tmp_path, tile_m=tile_m, margin_m=margin_m)
    tiles = stats["fusion_tiles"]
    # A dense plane: the neighbours of all but a few stray voxels lie within what their
    # tile reads (with a 0.5 m margin after the search out into the tiles around); the
    # stray ones (k-th neighbour farther than the tiles around) are counted, and here
    # they too find the same neighbours.
    short = tiles["margin_short_outliers"] + tiles["margin_short_normals"]
    assert short <= 0.01 * len(ref)
    # Same voxels, same sums in the same order, same neighbours: the same bits, in the
    # whole-scene order (voxels sorted by x, y, z index).
    _same_cloud(ref, cloud)
    for key in ("per_view", "consistent_points", "in_aoi", "after_voxel_merge",
                "after_outlier_removal"):
        assert stats[key] == rstats[key], key
    assert rstats["after_outlier_removal"] < rstats["after_voxel_merge"]  # the test bites


def test_stage_with_tiles_writes_the_whole_scene_cloud(rig, whole, tmp_path) -> None:
    cams, imgs = rig
    ws = make_workspace(tmp_path / "ws", cams, imgs)
    res = run_mvs(ws, _cfg("fusion_tile_m=10", "fusion_margin_m=2"), progress=False)
    _same_cloud(whole.cloud, res.cloud)
    assert res.stats["fusion_tiles"]["grid"] == [3, 3]
    assert res.stats["points"] == whole.stats["points"]
    assert not ws.mvs_partial_dir.exists()  # the task folders go with the stage


@pytest.mark.parametrize("engine", ["threads", "inline"])
def test_stage_fuses_tiles_from_the_sweeps_files(rig, whole, tmp_path, monkeypatch,
                                                 engine) -> None:
    from o2g_warp.mvs.tasks import DepthFile

    def whole_map_read(*_args, **_kwargs):
        raise AssertionError("a whole depth map was read into the stage process")

    monkeypatch.setattr(DepthFile, "load", whole_map_read)
    cams, imgs = rig
    ws = make_workspace(tmp_path / "ws", cams, imgs)
    tiles = (f"engine={engine}", "fusion_tile_m=10", "fusion_margin_m=2")
    res = run_mvs(ws, _cfg(*tiles), progress=False)
    _same_cloud(whole.cloud, res.cloud)
    assert all(isinstance(m, DepthFile) and m.path.parent == ws.mvs_depth_dir
               for m in res.depth_maps)
    monkeypatch.undo()
    for got, ref in zip(res.depth_maps, whole.depth_maps, strict=True):
        dm = got.load()
        for k in ("depth", "height", "confidence", "views"):
            np.testing.assert_array_equal(getattr(dm, k), getattr(ref, k), err_msg=k)
    # A re-run with another fusion setting takes the stage's files as they are.
    monkeypatch.setattr(DepthFile, "load", whole_map_read)
    again = run_mvs(ws, _cfg(*tiles, "outlier_std=2.0"), progress=False)
    assert all(v["resumed"] for v in again.stats["planes"].values())
    ref = run_mvs(make_workspace(tmp_path / "ref", cams, imgs), _cfg("outlier_std=2.0"),
                  progress=False, write=False)
    _same_cloud(ref.cloud, again.cloud)
    assert len(again.cloud) != len(res.cloud)


def test_outlier_statistics_reduce_to_the_global_ones() -> None:
    rng = np.random.default_rng(5)
    md = rng.gamma(2.0, 0.3, 100_000) + 50.0  # an offset that plain sums of squares lose
    cuts = np.sort(rng.choice(len(md), 40, replace=False))
    parts = [(len(p), float(p.mean()) if len(p) else 0.0,
              float(((p - p.mean()) ** 2).sum()) if len(p) else 0.0)
             for p in np.split(md, cuts)]
    n, mean, m2 = tiled_fusion._combine(parts)
    # The tiles' sums in another order than NumPy's pairwise ones: the last bits only.
    assert n == len(md)
    assert abs(mean - md.mean()) <= 1e-14 * md.mean()
    assert abs(np.sqrt(m2 / n) - md.std()) <= 1e-12 * md.std()


def _done(work: Path, step: str) -> dict[str, dict]:
    return {p.parent.name: json.loads(p.read_text())
            for p in sorted((work / step).glob("*/task.json"))}


def test_rerun_skips_finished_views_and_tiles(inputs, tmp_path, monkeypatch) -> None:
    first, s1 = _tiled(inputs, tmp_path)
    n_views, n_tiles = len(inputs[0]), s1["fusion_tiles"]["tiles"]
    assert n_tiles == 16
    assert {k: len(_done(tmp_path, k)) for k in ("views", "merge", "distance", "normals")} \
        == {"views": n_views, "merge": n_tiles, "distance": n_tiles, "normals": n_tiles}

    def ran_again(*_args, **_kwargs):
        raise AssertionError("ran again")

    for name in ("view_points", "merge_voxels", "neighbour_distances", "normals_at"):
        monkeypatch.setattr(tiled_fusion, name, ran_again)
    again, s2 = _tiled(inputs, tmp_path)
    _same_cloud(first, again)
    assert s2["fusion_tiles"]["views_resumed"] == n_views
    assert s2["fusion_tiles"]["tiles_resumed"] == 3 * n_tiles
    # Another outlier threshold: views, merges and distances are kept, normals redone.
    with pytest.raises(AssertionError, match="ran again"):
        fuse_tiled(*inputs[:3], **{**inputs[3], "outlier_std": 1.0}, tile_m=8.0,
                   margin_m=2.0, work_dir=tmp_path, progress=False)
    monkeypatch.undo()
    stamps = {k: {t: d["seconds"] for t, d in _done(tmp_path, k).items()}
              for k in ("views", "merge", "distance")}
    _, s3 = fuse_tiled(*inputs[:3], **{**inputs[3], "outlier_std": 1.0}, tile_m=8.0,
                       margin_m=2.0, work_dir=tmp_path, progress=False)
    assert s3["fusion_tiles"]["views_resumed"] == n_views
    assert s3["fusion_tiles"]["tiles_resumed"] == 2 * n_tiles
    assert stamps == {k: {t: d["seconds"] for t, d in _done(tmp_path, k).items()}
                      for k in ("views", "merge", "distance")}
    assert s3["after_outlier_removal"] < s1["after_outlier_removal"]


def test_failing_tile_is_named_and_the_rest_kept(inputs, tmp_path, monkeypatch) -> None:
    real = tiled_fusion.merge_task

    def merge_or_fail(task_inputs, params, out_dir):
        if params["tile"] == [1, 2]:
            raise InputError(task_inputs["v0"], "points unreadable (injected)")
        return real(task_inputs, params, out_dir)

    monkeypatch.setattr(tiled_fusion, "merge_task", merge_or_fail)
    with pytest.raises(FusionFailures) as e:
        _tiled(inputs, tmp_path)
    msg = str(e.value)
    assert "1 of 16 tiles failed in the tiled fusion (merge)" in msg
    assert "tile t1_2: " in msg and "points.npz: points unreadable (injected)" in msg
    assert [r.tile_id for r in e.value.results if r.status == "failed"] == ["t1_2"]
    assert set(_done(tmp_path, "merge")) == {f"t{i}_{j}" for i in range(4)
                                             for j in range(4)} - {"t1_2"}
    # The re-run merges only the tile that failed.
    monkeypatch.setattr(tiled_fusion, "merge_task", real)
    before = _done(tmp_path, "merge")
    cloud, _ = _tiled(inputs, tmp_path)
    after = _done(tmp_path, "merge")
    assert {t for t in after if after[t] != before.get(t)} == {"t1_2"}
    maps, cols, nb, opts = inputs
    _same_cloud(fuse(maps, cols, nb, **opts)[0], cloud)


def test_a_bad_point_file_names_the_view_file_and_tiles(inputs, tmp_path) -> None:
    _tiled(inputs, tmp_path)
    bad = tmp_path / "views" / "view_02" / "points.npz"
    bad.write_bytes(b"not a zip")
    for step in ("merge", "distance", "normals"):
        for d in (tmp_path / step).iterdir():
            (d / "task.json").unlink()
    with pytest.raises(FusionFailures) as e:
        _tiled(inputs, tmp_path)
    msg = str(e.value)
    assert "16 of 16 tiles failed in the tiled fusion (merge)" in msg
    assert f"tile t0_0: {bad}: point buckets unreadable" in msg


def test_each_tile_reads_only_its_area_and_margin(inputs, tmp_path) -> None:
    maps, cols, nb, opts = inputs
    _, stats = _tiled(inputs, tmp_path)
    # Every point in the AOI, as the views keep them (brute force, whole scene).
    pts = []
    for i, dm in enumerate(maps):
        xyz, _, _ = view_points(dm, [maps[j] for j in nb[i]], cols[i], min_consistent=1,
                                max_reproj_px=1.0, max_depth_m=1.5)
        pts.append(xyz)
    xyz = np.concatenate(pts)
    x0, y0, x1, y1 = AOI
    xyz = xyz[(xyz[:, 0] >= x0) & (xyz[:, 0] <= x1) & (xyz[:, 1] >= y0) & (xyz[:, 1] <= y1)]
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    grid = FusionGrid(AOI, 8.0, 2.0, opts["voxel_m"], tuple(lo), tuple(hi[:2]))
    keys = voxel_index(xyz, np.asarray(grid.origin), grid.voxel_m)
    owner = grid.owner(grid.corners(keys))
    merged = {tuple(k) for k in keys}
    vkeys = np.array(sorted(merged))
    b, v = grid.bucket_m, grid.voxel_m
    merge, dist = _done(tmp_path, "merge"), _done(tmp_path, "distance")
    for ix, iy in grid.tiles():
        tid = f"t{ix}_{iy}"
        m = merge[tid]["summary"]
        # Exactly the points of the voxels the tile owns; read: at most a bucket more
        # than its area (plus a voxel) on each side.
        assert m["points"] == int(((owner[:, 0] == ix) & (owner[:, 1] == iy)).sum())
        c = grid.core(ix, iy)
        wide = ((xyz[:, 0] >= c[0] - b) & (xyz[:, 0] <= c[2] + v + b)
                & (xyz[:, 1] >= c[1] - b) & (xyz[:, 1] <= c[3] + v + b))
        assert m["points"] <= m["points_read"] <= int(wide.sum())
        assert m["points_read"] < 0.2 * len(xyz)  # at most (8 + 2 * 2 m)^2 of 30 x 30 m
        # Merged voxels read for the neighbour search: those with their corner within the
        # margin; for a stray voxel's search beyond it, at most those of the tiles around.
        d = dist[tid]["summary"]
        assert d["voxels_read"] == int(grid.inside(vkeys, grid.margin_box(ix, iy)).sum())
        ring = int(grid.inside(vkeys, grid.ring(ix, iy)[1]).sum())
        assert d["voxels_read"] <= d["voxels_read_most"] <= ring
    assert sum(m["summary"]["points"] for m in merge.values()) == len(xyz) == stats["in_aoi"]
    assert stats["fusion_tiles"]["most_points_read"] == max(
        m["summary"]["points_read"] for m in merge.values())


def test_threads_and_process_engines_give_the_same_cloud(inputs, tmp_path) -> None:
    from o2g_warp.engine.dask_engine import EngineConfig

    ref, _ = _tiled(inputs, tmp_path / "inline")
    for engine in ("threads", "process"):
        cfg = EngineConfig(engine=engine, workers=2, warmup=tiled_fusion.WARMUP)
        cloud, _ = _tiled(inputs, tmp_path / engine, engine=cfg)
        _same_cloud(ref, cloud)


def test_a_worker_killed_mid_merge_is_survived(inputs, tmp_path, monkeypatch) -> None:
    """SIGKILL of the process that merges one tile: the pool is rebuilt, the lost tiles run
    again, and the cloud is still the whole-scene one."""
    from o2g_warp.engine.dask_engine import EngineConfig

    marker = tmp_path / "died"
    monkeypatch.setenv("O2G_TEST_DIE_MARKER", str(marker))
    monkeypatch.setattr(tiled_fusion, "MERGE_TASK", "fusion_worker_death:merge_or_die")
    cfg = EngineConfig(engine="process", workers=2, warmup=tiled_fusion.WARMUP)
    cloud, stats = _tiled(inputs, tmp_path / "run", engine=cfg)
    assert marker.is_file() and int(marker.read_text()) > 0  # a worker was killed
    assert len(_done(tmp_path / "run", "merge")) == stats["fusion_tiles"]["tiles"]
    maps, cols, nb, opts = inputs
    _same_cloud(fuse(maps, cols, nb, **opts)[0], cloud)


def test_pipeline_passes_the_tile_settings(rig, tmp_path, monkeypatch) -> None:
    cams, imgs = rig
    ws = make_workspace(tmp_path / "ws", cams, imgs)
    seen = {}
    real = pipeline.fuse_tiled

    def spy(*args, **kwargs):
        seen.update(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(pipeline, "fuse_tiled", spy)
    cfg = replace(_cfg(), fusion_tile_m=12.0, fusion_margin_m=3.0, engine="inline")
    run_mvs(ws, cfg, progress=False, write=False)
    assert seen["tile_m"] == 12.0 and seen["margin_m"] == 3.0
    assert seen["engine"].engine == "inline" and seen["aoi"] == AOI


def test_bucket_reads_hold_the_npy_lock(tmp_path, monkeypatch) -> None:
    """Threads engine: tasks read buckets at once, and numpy parses array headers with
    ``ast``, which CPython 3.11 cannot run in two threads at once; every read holds the
    lock."""
    from o2g_warp import atomic
    from o2g_warp.mvs import tiled_fusion as tf

    path = tmp_path / "points.npz"
    xy = np.array([[0.5, 0.5], [3.5, 0.5], [0.5, 3.5]])
    tf.write_buckets(path, xy, (0.0, 0.0), 2.0, xyz=np.c_[xy, np.zeros(3)])
    held: list[bool] = []
    real = np.lib.npyio.NpzFile.__getitem__

    def spy(self, key):
        held.append(atomic.NPY_READ_LOCK.locked())
        return real(self, key)

    monkeypatch.setattr(np.lib.npyio.NpzFile, "__getitem__", spy)
    got = tf.read_buckets(path, (0, 0, 0, 1), ("xyz",))
    np.testing.assert_array_equal(got["xyz"][:, :2], xy[[0, 2]])
    assert held and all(held)
    assert not atomic.NPY_READ_LOCK.locked()
