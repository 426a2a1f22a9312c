"""The geometry stage's tiles through the Dask engine: same mesh as the process pool, skips
on re-run, a failing tile reported by id, a worker killed mid-tile on a real cluster."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from o2g_warp import config as cfgmod
from o2g_warp.errors import InputError
from o2g_warp.geo import GeoFrame
from o2g_warp.geometry.pipeline import run_geometry
from o2g_warp.pointcloud import PointCloud, write_ply
from o2g_warp.workspace import Workspace


def _scene(root, hole: bool = False) -> Workspace:
    ws = Workspace(root)
    rng = np.random.default_rng(0)
    xy = rng.uniform(-30, 30, (30000, 2))
    z = np.where((np.abs(xy[:, 0] + 12) < 7) & (np.abs(xy[:, 1] - 10) < 6), 18.0, 0.0)
    z = np.where((np.abs(xy[:, 0] - 12) < 6) & (np.abs(xy[:, 1] + 9) < 8), 11.0, z)
    keep = ~((xy[:, 0] > 0) & (xy[:, 1] > 0)) if hole else np.ones(len(xy), bool)
    write_ply(ws.mvs_points, PointCloud(np.column_stack([xy, z])[keep]))
    GeoFrame(aoi=(-30, -30, 30, 30), z_range=(-2, 22)).save(ws.geo_json)
    return ws


def _cfg(**kw):
    base = cfgmod.resolve("geometry", "test", None, ["steps=12", "atlas=false", "overlap=0.0"])
    return replace(base, **kw)


def _mesh(ws: Workspace) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    m = trimesh.load(ws.geometry_mesh, process=False, force="mesh")
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_engine_gives_the_same_mesh_and_skips(tmp_path) -> None:
    a, b = _scene(tmp_path / "a"), _scene(tmp_path / "b")
    run_geometry(a, _cfg(engine="process", atlas=True), progress=False)
    res = run_geometry(b, _cfg(engine="dask", atlas=True), progress=False)
    va, fa = _mesh(a)
    vb, fb = _mesh(b)
    assert np.array_equal(fa, fb) and np.array_equal(va, vb)  # bit for bit
    # The merge and the UV charts of each tile ran as engine tasks too, with the same result.
    assert (b.root / "geometry" / "merge_task" / "merge" / "task.json").is_file()
    assert len(list((b.root / "geometry" / "atlas_tasks").glob("chart_*/task.json"))) == 4
    with np.load(a.geometry_atlas) as za, np.load(b.geometry_atlas) as zb:
        assert all(np.array_equal(za[k], zb[k]) for k in za.files)
    assert not any(t["skipped"] for t in res["tiles"])
    assert len({t["worker"] for t in res["tiles"]}) == 2  # both local workers took tiles
    again = run_geometry(b, _cfg(engine="dask", atlas=True), progress=False)
    assert all(t["skipped"] for t in again["tiles"])
    assert np.array_equal(_mesh(b)[0], vb)


def test_tile_without_points_is_named_and_the_rest_kept(tmp_path) -> None:
    ws = _scene(tmp_path / "ws", hole=True)
    with pytest.raises(InputError) as e:
        run_geometry(ws, _cfg(engine="dask"), progress=False)
    msg = str(e.value)
    assert "1 of 4 tiles failed" in msg and "tile t1_1" in msg and "points.ply" in msg
    done = sorted(p.parent.name for p in ws.geometry_tiles_dir.glob("*/output.npz"))
    assert done == ["t0_0", "t0_1", "t1_0"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_worker_killed_mid_tile_on_a_real_cluster(tmp_path) -> None:
    from distributed import Client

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
        cfg = _cfg(engine="dask", scheduler=addr, steps=120)
        client = Client(addr, timeout="30s")
        client.wait_for_workers(2, timeout=60)
        pids = client.run(os.getpid)

        def killer() -> None:
            end = time.time() + 120
            while time.time() < end and not killed:
                busy = [w for w, keys in client.processing().items() if keys]
                if busy:
                    time.sleep(0.5)  # into the tile, past loading
                    # a short tile may have finished meanwhile (its result stands): kill
                    # only a worker that is running one now, and remember which
                    running = client.processing().get(busy[0], ())
                    if running:
                        victims.extend(running)
                        pid = pids[busy[0]]
                        os.kill(pid, signal.SIGKILL)
                        killed.append(pid)
                time.sleep(0.05)

        th = threading.Thread(target=killer, daemon=True)
        th.start()
        ws = _scene(tmp_path / "ws")
        res = run_geometry(ws, cfg, progress=False)
        th.join(5)
        client.close()
        assert killed and victims, "no worker was killed during a tile"
        cut = [t for t in res["tiles"] if any(f"tile-{t['tid']}-" in k for k in victims)]
        assert cut, (victims, [t["tid"] for t in res["tiles"]])
        assert all(t["worker"].split(":")[-1] != str(killed[0]) for t in cut)
        clean = _scene(tmp_path / "clean")
        run_geometry(clean, replace(cfg, engine="inline", scheduler=""), progress=False)
        v1, f1 = _mesh(ws)
        v2, f2 = _mesh(clean)
        assert np.array_equal(f1, f2) and np.array_equal(v1, v2)
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
