"""The MVS stage's depth maps as content-addressed outputs: the settings a sweep reads are
exactly those of a view's key, and a re-run loads every view whose key matches a depth map
of the last run instead of sweeping it (threads and engine paths), with the cloud a fresh
run gives bit for bit."""

from __future__ import annotations

import dataclasses
import json
import sys
from dataclasses import replace

import numpy as np
import pytest
from mvs_scene_util import make_workspace, plane_rig

from o2g_warp import config as cfgmod
from o2g_warp.cli import main as cli
from o2g_warp.geometry.carve import load_depth_views
from o2g_warp.mvs import pipeline, tasks
from o2g_warp.mvs.config import MVSConfig
from o2g_warp.mvs.pipeline import MVSResult, run_mvs
from o2g_warp.mvs.scene import load_scene
from o2g_warp.mvs.tasks import ENGINE_KEYS, FUSION_KEYS, NEIGHBOUR_KEYS

FIELDS = {f.name for f in dataclasses.fields(MVSConfig)}

OTHER_VALUES = {
    "min_consistent": 2, "fill_min_consistent": 1, "consistency_all": True,
    "free_space_m": 1.0, "max_conflict_ratio": 1.0, "keep_unchecked": True,
    "max_reproj_px": 2.0, "max_depth_m": 3.0, "voxel_m": 0.3, "outlier_k": 0,
    "outlier_std": 3.0, "normal_k": 8, "fusion_tile_m": 10.0, "fusion_margin_m": 2.0,
    "dsm_cell_m": 1.0, "dsm_refine": True, "dsm_refine_model": "other.onnx",
    "dsm_refine_cell_m": 1.0, "dsm_refine_band_m": 0.5, "dsm_refine_band_share": 0.5,
    "dsm_refine_lower_m": 0.5, "dsm_refine_edit_m": 0.2, "min_points": 10,
    "min_external_overlap": 0.2,
    "num_neighbours": 3, "min_angle_deg": 1.0, "max_angle_deg": 30.0,
    "preferred_angle_deg": 10.0, "min_overlap": 0.5, "max_incidence_deg": 45.0,
}
"""A value other than the default for every key of FUSION_KEYS and NEIGHBOUR_KEYS."""

SWEEP_ALL_ON = dict(
    prefilter_sigma_px=0.5, shift_windows=9, best_k=2, num_planes=96, sgm_paths=8,
    max_volume_mb=4.0, strip_overlap=4, refine=True, refine_scale=1.0, refine_edge_px=2,
    refine_edge_m=0.05, refine_edge_up_ncc=0.99, refine_edge_down_margin=0.01,
    refine_edge_passes=2, refine_keep_coarse=True, refine_sgm_paths=4, segment_planes=True,
    segment_border_px=2, min_views_seen=2, census_weight=0.3, census_radius=2,
    refine_census_weight=0.2)
"""Every switch of the sweep on (refinement with height-jump passes, segment planes, k best
neighbours, shifted windows, row strips, the census cost)."""


@pytest.fixture(scope="module")
def rig():
    return plane_rig()


def _cfg(*overrides: str) -> MVSConfig:
    return cfgmod.resolve("mvs", "test", None, list(overrides))


_reads: set[str] = set()


def _config_internals() -> bool:
    """The attribute read comes from ``dataclasses`` (``replace`` copies every field) or
    from the config's own checks, not from the sweep."""
    caller = sys._getframe(2).f_code
    return caller.co_filename == dataclasses.__file__ or caller.co_name == "__post_init__"


class RecordingConfig(MVSConfig):
    """An MVS config that records every field the code reads (copies made by
    ``dataclasses.replace`` record into the same set)."""

    def __getattribute__(self, name: str):
        if name in FIELDS and not _config_internals():
            _reads.add(name)
        return super().__getattribute__(name)


def test_key_groups_are_config_fields():
    groups = (ENGINE_KEYS, NEIGHBOUR_KEYS, FUSION_KEYS)
    assert all(set(g) <= FIELDS for g in groups)
    assert sum(len(g) for g in groups) == len(set().union(*groups))  # disjoint, no repeats
    sweep = set(tasks.sweep_config(MVSConfig()))
    # The census keys enter a view's key only with the census on: keys of depth maps swept
    # before it existed stay the same.
    assert not sweep & set(tasks.CENSUS_KEYS)
    census = set(tasks.sweep_config(MVSConfig(census_weight=0.3)))
    assert census == sweep | set(tasks.CENSUS_KEYS) == FIELDS - set().union(*groups)
    assert {"ncc_radius", "num_planes", "refine", "segment_planes", "min_confidence",
            "image_scale", "refine_scale", "max_volume_mb"} <= sweep
    assert set(OTHER_VALUES) == set(FUSION_KEYS) | set(NEIGHBOUR_KEYS)
    base = MVSConfig()
    assert all(getattr(base, k) != v for k, v in OTHER_VALUES.items())


def test_the_sweep_reads_only_keyed_settings(rig, tmp_path):
    cams, imgs = rig
    ws = make_workspace(tmp_path / "ws", cams, imgs)
    cfg = RecordingConfig(**{**dataclasses.asdict(_cfg()), **SWEEP_ALL_ON})
    scene = load_scene(ws, 0.75, 0, cfg.refine_scale)
    _reads.clear()
    views = [tasks.read_view(f, cfg.prefilter_sigma_px) for f in scene.files]
    dm, info = tasks.sweep_view(views[0], views[1:], scene.geo.z_range, cfg)
    assert dm.depth.shape == (64, 64) and np.isfinite(dm.height).mean() > 0.5
    assert info["strips"] > 1 and "planes_fitted" in info  # strips and segments ran
    read = set(_reads)
    # The switches were on: their settings were read.
    assert {"prefilter_sigma_px", "shift_windows", "best_k", "refine_radius",
            "refine_edge_m", "refine_edge_down_margin", "refine_edge_up_ncc",
            "refine_edge_passes", "refine_keep_coarse", "segment_border_px",
            "max_volume_mb", "min_views_seen", "census_weight", "census_radius",
            "refine_census_weight"} <= read
    assert not read & set(FUSION_KEYS)
    assert not read & set(NEIGHBOUR_KEYS)
    assert read <= set(tasks.sweep_config(cfg))  # whatever the sweep reads is in the key


def test_view_key_follows_the_sweep_settings_only(rig, tmp_path):
    cams, imgs = rig
    ws = make_workspace(tmp_path / "ws", cams, imgs)
    cfg = _cfg()
    scene = load_scene(ws, cfg.image_scale, cfg.max_views, None)
    views = [tasks.read_view(f, cfg.prefilter_sigma_px) for f in scene.files]
    digests = [tasks.view_digest(v) for v in views]
    cams = [v.camera for v in views]
    z = scene.geo.z_range

    def key(c: MVSConfig) -> str:
        return tasks.view_key(c, cams, digests, z)

    base = key(cfg)
    for name, value in OTHER_VALUES.items():
        assert key(replace(cfg, **{name: value})) == base, name
    assert key(replace(cfg, engine="inline", workers=3, threads=1)) == base
    for change in ({"ncc_radius": 3}, {"num_planes": 16}, {"min_confidence": 0.4},
                   {"refine": True}, {"segment_planes": True}, {"census_weight": 0.3},
                   {"refine_census_weight": 0.3}):
        assert key(replace(cfg, **change)) != base, change
    assert key(replace(cfg, census_radius=5)) == base  # read only with the census on
    on = replace(cfg, census_weight=0.3)
    assert key(replace(on, census_radius=5)) != key(on)
    assert tasks.view_key(cfg, cams[:3], digests[:3], z) != base  # other neighbours


def _same(a: MVSResult, b: MVSResult) -> None:
    """Bit for bit: every depth-map array and the cloud."""
    assert [m.name for m in a.depth_maps] == [m.name for m in b.depth_maps]
    for x, y in zip(a.depth_maps, b.depth_maps, strict=True):
        for k in ("depth", "height", "confidence", "views"):
            np.testing.assert_array_equal(getattr(x, k), getattr(y, k), err_msg=f"{x.name} {k}")
        np.testing.assert_array_equal(x.camera.K, y.camera.K)
    for k in ("xyz", "rgb", "normals"):
        np.testing.assert_array_equal(getattr(a.cloud, k), getattr(b.cloud, k), err_msg=k)


class Count:
    """Counts the views swept by the threads path, or submitted as engine tasks."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.swept: list[str] = []
        real_sweep, real_run = pipeline.sweep_view, tasks.run_tiles

        def sweep(ref, *args, **kwargs):
            self.swept.append(ref.name)
            return real_sweep(ref, *args, **kwargs)

        def run(view_tasks, *args, **kwargs):
            self.swept.extend(f"{t.tile_id}.png" for t in view_tasks)
            return real_run(view_tasks, *args, **kwargs)

        monkeypatch.setattr(pipeline, "sweep_view", sweep)
        monkeypatch.setattr(tasks, "run_tiles", run)

    def take(self) -> list[str]:
        out, self.swept = sorted(self.swept), []
        return out


ALL = [f"view_0{i}.png" for i in range(4)]


@pytest.mark.parametrize("engine", ["threads", "inline"])
def test_rerun_sweeps_only_views_whose_key_changed(engine, rig, tmp_path, monkeypatch):
    cams, imgs = rig
    ws = make_workspace(tmp_path / "ws", cams, imgs)
    count = Count(monkeypatch)
    first = run_mvs(ws, _cfg(f"engine={engine}"), progress=False)
    assert count.take() == ALL
    with np.load(ws.mvs_depth_dir / "view_01.npz") as z:
        assert str(z["key"]) == first.stats["planes"]["view_01.png"]["key"]
        assert {"K", "R", "t", "size", "depth", "height", "confidence", "views",
                "camera", "info"} <= set(z.files)
        assert json.loads(str(z["info"]))["neighbours"] == \
            first.stats["planes"]["view_01.png"]["neighbours"]

    # A fusion setting: no view is swept, the cloud is a fresh run's with that setting.
    fusion = (f"engine={engine}", "min_consistent=2", "voxel_m=0.3", "outlier_std=2.0")
    again = run_mvs(ws, _cfg(*fusion), progress=False)
    assert count.take() == []
    assert all(v["resumed"] for v in again.stats["planes"].values())
    fresh = run_mvs(make_workspace(tmp_path / "fresh", cams, imgs), _cfg(*fusion),
                    progress=False)
    assert count.take() == ALL
    _same(again, fresh)
    assert len(again.cloud) != len(first.cloud)  # the setting did change the fusion

    # One depth map gone, another of an older layout (no key): those two are swept.
    (ws.mvs_depth_dir / "view_02.npz").unlink()
    with np.load(ws.mvs_depth_dir / "view_03.npz") as z:
        old = {k: z[k] for k in ("K", "R", "t", "size", "depth", "height", "confidence",
                                 "views")}
    np.savez_compressed(ws.mvs_depth_dir / "view_03.npz", **old)
    part = run_mvs(ws, _cfg(*fusion), progress=False)
    assert count.take() == ["view_02.png", "view_03.png"]
    assert {n for n, v in part.stats["planes"].items() if v.get("resumed")} == \
        {"view_00.png", "view_01.png"}
    _same(part, fresh)

    # A sweep setting: every view is swept again.
    run_mvs(ws, _cfg(*fusion, "ncc_radius=3"), progress=False)
    assert count.take() == ALL
    assert not ws.mvs_partial_dir.exists()


def test_engine_reuses_the_threads_depth_maps_without_a_pool(rig, tmp_path, monkeypatch):
    cams, imgs = rig
    ws = make_workspace(tmp_path / "ws", cams, imgs)
    first = run_mvs(ws, _cfg(), progress=False)
    count = Count(monkeypatch)
    again = run_mvs(ws, _cfg("engine=process"), progress=False)
    assert count.take() == []  # no task submitted, no process pool started
    assert all(v["resumed"] for v in again.stats["planes"].values())
    _same(first, again)


def test_stage_rerun_after_a_fusion_change_resumes_every_view(rig, tmp_path):
    cams, imgs = rig
    ws = make_workspace(tmp_path / "ws", cams, imgs)
    assert cli(["mvs", "-w", str(ws.root), "--preset", "test", "-q"]) == 0
    first = json.loads(ws.manifest("mvs").read_text())["extra"]["planes"]
    assert not any(v.get("resumed") for v in first.values())
    assert cli(["mvs", "-w", str(ws.root), "--preset", "test", "-q", "--set",
                "outlier_std=2.0"]) == 0
    planes = json.loads(ws.manifest("mvs").read_text())["extra"]["planes"]
    assert set(planes) == set(ALL) and all(v["resumed"] for v in planes.values())
    assert {n: v["key"] for n, v in planes.items()} == {n: v["key"] for n, v in first.items()}
    # The readers of the depth maps take the keyed files: geometry's carving and
    # ``o2g mvs --depths`` (here on the stage's own output).
    views = load_depth_views(ws.mvs_depth_dir)
    assert views is not None and views.depth.shape == (4, 64, 64)
    assert cli(["mvs", "-w", str(ws.root), "--preset", "test", "-q", "--force",
                "--depths", str(ws.mvs_depth_dir)]) == 0
    with np.load(ws.mvs_depth_dir / "view_00.npz") as z:
        assert "key" not in z.files and z["depth"].shape == (64, 64)
