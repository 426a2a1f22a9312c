"""The MVS stage's views as engine tasks: the same depth maps and cloud as the thread path on
every engine, finished views skipped on a re-run, a worker killed mid-view survived, and a
failing view named with its file while the others are kept."""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from mvs_scene_util import make_workspace, plane_rig

from o2g_warp import config as cfgmod
from o2g_warp.cli import main as cli
from o2g_warp.mvs import pipeline, tasks
from o2g_warp.mvs.pipeline import MVSResult, run_mvs
from o2g_warp.mvs.planesweep import PlaneSweep
from o2g_warp.mvs.scene import load_scene
from o2g_warp.urls import url_to_fs
from o2g_warp.workspace import Workspace


@pytest.fixture(scope="module")
def rig():
    return plane_rig()


def _cfg(*overrides: str):
    return cfgmod.resolve("mvs", "test", None, list(overrides))


def _assert_same(a: MVSResult, b: MVSResult) -> None:
    """Bit for bit: every depth-map array, the depth maps' cameras and the fused cloud."""
    assert [m.name for m in a.depth_maps] == [m.name for m in b.depth_maps]
    for x, y in zip(a.depth_maps, b.depth_maps, strict=True):
        for k in ("depth", "height", "confidence", "views"):
            np.testing.assert_array_equal(getattr(x, k), getattr(y, k), err_msg=f"{x.name} {k}")
        assert (x.planar is None) == (y.planar is None)
        np.testing.assert_array_equal(x.camera.K, y.camera.K)
        np.testing.assert_array_equal(x.camera.R, y.camera.R)
        np.testing.assert_array_equal(x.camera.t, y.camera.t)
    np.testing.assert_array_equal(a.cloud.xyz, b.cloud.xyz)
    np.testing.assert_array_equal(a.cloud.rgb, b.cloud.rgb)
    np.testing.assert_array_equal(a.cloud.normals, b.cloud.normals)


@pytest.fixture(scope="module")
def thread_result(rig, tmp_path_factory) -> MVSResult:
    cams, imgs = rig
    ws = make_workspace(tmp_path_factory.mktemp("threads") / "ws", cams, imgs)
    return run_mvs(ws, _cfg(), progress=False)


def test_threads_stay_the_default() -> None:
    for preset in ("test", "demo", "paper"):
        assert cfgmod.resolve("mvs", preset, None, []).engine == "threads"


@pytest.mark.parametrize("engine", ["inline", "process", "dask"])
def test_engine_gives_the_same_depth_maps_and_cloud(engine, rig, thread_result, tmp_path):
    cams, imgs = rig
    ws = make_workspace(tmp_path / "ws", cams, imgs)
    res = run_mvs(ws, _cfg(f"engine={engine}"), progress=False)
    _assert_same(thread_result, res)
    assert res.stats["planes"] == thread_result.stats["planes"]
    if engine == "inline":  # in this process: the stage's own peak covers it
        assert "sweep_workers" not in res.stats
    else:
        assert res.stats["sweep_workers"]["workers_peak_rss_mb"] > 0
    with np.load(ws.mvs_depth_dir / "view_01.npz") as z:
        assert z["depth"].shape == (64, 64)
    assert not ws.mvs_partial_dir.exists()  # task inputs and outputs go with the stage


def test_cli_scheduler_flag_reaches_the_config(rig, tmp_path, capsys) -> None:
    cams, imgs = rig
    ws = make_workspace(tmp_path / "ws", cams, imgs)
    port = _free_port()  # nothing listens there
    assert cli(["mvs", "-w", str(ws.root), "--preset", "test", "-q", "--scheduler",
                f"tcp://127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err
    assert "no Dask scheduler answers there" in err and str(port) in err


def _scene(ws: Workspace, cfg):
    scene = load_scene(ws, cfg.image_scale, cfg.max_views, None)
    nb, _ = pipeline.neighbours_or_fail(ws, scene, cfg)
    return scene, nb


def test_rerun_skips_finished_views(rig, tmp_path, monkeypatch) -> None:
    cams, imgs = rig
    ws = make_workspace(tmp_path / "ws", cams, imgs)
    cfg = _cfg("engine=inline")
    scene, nb = _scene(ws, cfg)
    work = ws.mvs_partial_dir
    maps1, refs1, info1 = pipeline.sweep_views(scene, nb, cfg, progress=False, resume_dir=work)
    markers = sorted(p.parent.name for p in (work / "views").glob("*/task.json"))
    assert markers == [f"view_0{i}" for i in range(4)] and len(refs1) == 4
    assert not any(v.get("resumed") for v in info1.values())

    def swept_again(*_args, **_kwargs):
        raise AssertionError("swept again")

    monkeypatch.setattr(PlaneSweep, "run", swept_again)
    maps2, refs2, info2 = pipeline.sweep_views(scene, nb, cfg, progress=False,
                                               resume_dir=work)
    assert refs2 == refs1 and all(v["resumed"] for v in info2.values())
    for a, b in zip(maps1, maps2, strict=True):
        np.testing.assert_array_equal(a.height, b.height)
        np.testing.assert_array_equal(a.confidence, b.confidence)
    # How views run is not part of their key: the threads path's own resume files are not
    # these, but a change of workers or engine keeps the engine's finished views.
    again = replace(cfg, engine="inline", workers=5, threads=3)
    _, _, info3 = pipeline.sweep_views(scene, nb, again, progress=False, resume_dir=work)
    assert all(v["resumed"] for v in info3.values())
    # A setting the sweep depends on makes every view new.
    with pytest.raises(AssertionError, match="swept again"):
        pipeline.sweep_views(scene, nb, replace(cfg, ncc_radius=3), progress=False,
                             resume_dir=work)


def test_failing_view_is_named_and_the_rest_kept(rig, tmp_path, monkeypatch) -> None:
    from o2g_warp.atomic import save_image

    cams, imgs = rig
    ws = make_workspace(tmp_path / "ws", cams, imgs)
    cfg = _cfg("engine=inline")
    scene, nb = _scene(ws, cfg)
    work = ws.mvs_partial_dir
    real_run = tasks.run_tiles
    bad: list[Path] = []

    def corrupt_then_run(view_tasks, *args, **kwargs):
        # the image stored for view_03 is not the size of its camera
        url = next(t.inputs["ref_image"] for t in view_tasks if t.tile_id == "view_03")
        path = Path(url_to_fs(url)[1])
        save_image(path, np.zeros((3, 5, 3), np.float32))
        bad.append(path)
        return real_run(view_tasks, *args, **kwargs)

    monkeypatch.setattr(tasks, "run_tiles", corrupt_then_run)
    with pytest.raises(tasks.ViewFailures) as e:
        pipeline.sweep_views(scene, nb, cfg, progress=False, resume_dir=work)
    users = {t.tile_id for t in tasks.view_tasks(scene, nb, cfg, work)[0]
             if any(Path(url_to_fs(u)[1]) == bad[0] for u in t.inputs.values())}
    assert "view_03" in users
    msg = str(e.value)
    assert f"{len(users)} of 4 views failed" in msg and "view view_03.png:" in msg
    assert bad[0].name in msg and "5x3 pixels but its camera says 64x64" in msg
    assert {r.tile_id for r in e.value.results if r.status == "failed"} == users
    kept = {p.parent.name for p in (work / "views").glob("*/task.json")}
    assert kept == {f"view_0{i}" for i in range(4)} - users
    # Without the bad file the re-run sweeps only the views that failed.
    monkeypatch.setattr(tasks, "run_tiles", real_run)
    bad[0].unlink()
    _, _, info = pipeline.sweep_views(scene, nb, cfg, progress=False, resume_dir=work)
    assert {n for n, v in info.items() if not v.get("resumed")} == {f"{u}.png" for u in users}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


SLOW = ("max_planes=192", "px_per_plane=0.15", "sgm_paths=8")
"""Views of about a second each at 160 px (long enough to be killed in)."""


def test_worker_killed_mid_view_on_a_real_cluster(tmp_path) -> None:
    from distributed import Client

    cams, imgs = plane_rig(160)
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler",
                               "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    for _ in range(2):
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_worker", addr, "--nthreads", "1",
             "--no-nanny", "--host", "127.0.0.1", "--no-dashboard"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    killed: list[int] = []
    victims: list[str] = []  # task keys the killed worker was running when it was killed
    try:
        client = Client(addr, timeout="30s")
        client.wait_for_workers(2, timeout=60)
        pids = client.run(os.getpid)

        def killer() -> None:
            end = time.time() + 120
            while time.time() < end and not killed:
                busy = [w for w, keys in client.processing().items() if keys]
                if busy:
                    time.sleep(0.25)  # into the view, past loading its inputs
                    running = client.processing().get(busy[0], ())
                    if running:
                        victims.extend(running)
                        os.kill(pids[busy[0]], signal.SIGKILL)
                        killed.append(pids[busy[0]])
                time.sleep(0.05)

        th = threading.Thread(target=killer, daemon=True)
        th.start()
        ws = make_workspace(tmp_path / "ws", cams, imgs)
        cfg = _cfg("engine=dask", f"scheduler={addr}", *SLOW)
        scene, nb = _scene(ws, cfg)
        work = ws.mvs_partial_dir
        maps, _, _ = pipeline.sweep_views(scene, nb, cfg, progress=False, resume_dir=work)
        th.join(5)
        client.close()
        assert killed and victims, "no worker was killed during a view"
        done = {p.parent.name: json.loads(p.read_text())
                for p in (work / "views").glob("*/task.json")}
        cut = [v for v in done if any(f"tile-{v}-" in k for k in victims)]
        assert cut, (victims, sorted(done))
        assert all(done[v]["worker"].split(":")[-1] != str(killed[0]) for v in cut)
        ref, _, _ = pipeline.sweep_views(scene, nb, replace(cfg, engine="threads"),
                                         progress=False)
        for a, b in zip(ref, maps, strict=True):
            np.testing.assert_array_equal(a.height, b.height)
            np.testing.assert_array_equal(a.confidence, b.confidence)
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()


def test_process_pool_survives_a_killed_worker(tmp_path) -> None:
    cams, imgs = plane_rig(160)
    ws = make_workspace(tmp_path / "ws", cams, imgs)
    cfg = _cfg("engine=process", *SLOW)
    scene, nb = _scene(ws, cfg)
    work = ws.mvs_partial_dir
    killed: list[int] = []
    first_pool: list[str] = []

    def killer() -> None:
        end = time.time() + 120
        while time.time() < end and not killed:
            # once a first view is done, both workers are warm and on the next views
            if any((work / "views").glob("*/task.json")):
                kids = multiprocessing.active_children()
                if kids:
                    first_pool.extend(str(k.pid) for k in kids)
                    os.kill(kids[0].pid, signal.SIGKILL)  # type: ignore[arg-type]
                    killed.append(kids[0].pid)  # type: ignore[arg-type]
            time.sleep(0.05)

    th = threading.Thread(target=killer, daemon=True)
    th.start()
    maps, _, _ = pipeline.sweep_views(scene, nb, cfg, progress=False, resume_dir=work)
    th.join(5)
    assert killed, "no pool worker was killed"
    workers = [json.loads(p.read_text())["worker"].split(":")[-1]
               for p in (work / "views").glob("*/task.json")]
    assert len(workers) == 4
    assert any(w not in first_pool for w in workers)  # unfinished views ran in a fresh pool
    ref, _, _ = pipeline.sweep_views(scene, nb, replace(cfg, engine="threads"), progress=False)
    for a, b in zip(ref, maps, strict=True):
        np.testing.assert_array_equal(a.height, b.height)
        np.testing.assert_array_equal(a.confidence, b.confidence)
