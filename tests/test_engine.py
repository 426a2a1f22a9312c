"""Tile engine on Dask: same results as inline, skips, failures by id, worker loss."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from o2g_warp.engine.dask_engine import EngineConfig, TileFailures, run_tiles
from o2g_warp.engine.tasks import TileTask, put_input

TESTS = str(Path(__file__).resolve().parent)
if TESTS not in sys.path:
    sys.path.insert(0, TESTS)


def _tasks(root: Path, n: int, sleep: float = 0.0, signal_dir: str = "",
           empty: set[int] = frozenset()) -> list[TileTask]:
    tasks = []
    for i in range(n):
        src = root / "src" / f"{i}.npy"
        src.parent.mkdir(parents=True, exist_ok=True)
        np.save(src, np.zeros(0) if i in empty else np.arange(5.0) + i)
        url = put_input(src, f"file://{root}/inputs")
        tasks.append(TileTask(f"t{i}", "engine_tasks:square_tile", {"data": url},
                              {"tile": i, "sleep": sleep, "signal_dir": signal_dir},
                              f"file://{root}/tiles/t{i}"))
    return tasks


def _outputs(root: Path, n: int) -> list[np.ndarray]:
    return [np.load(root / "tiles" / f"t{i}" / "out.npy") for i in range(n)]


def test_inline_and_local_cluster_agree_and_skip(tmp_path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    ra = run_tiles(_tasks(a, 4), EngineConfig(engine="inline"))
    rb = run_tiles(_tasks(b, 4), EngineConfig(engine="dask", workers=2))
    assert [r.status for r in ra] == ["done"] * 4 == [r.status for r in rb]
    for x, y in zip(_outputs(a, 4), _outputs(b, 4), strict=True):
        assert np.array_equal(x, y)
    again = run_tiles(_tasks(b, 4), EngineConfig(engine="inline"))
    assert [r.status for r in again] == ["skipped"] * 4
    # Inputs are content-addressed: same content, same file.
    assert len(list((a / "inputs").iterdir())) == 4


def test_failing_tile_reported_by_id_rest_kept(tmp_path) -> None:
    with pytest.raises(TileFailures) as e:
        run_tiles(_tasks(tmp_path, 3, empty={1}), EngineConfig(engine="dask", workers=2))
    msg = str(e.value)
    assert "1 of 3 tiles failed" in msg
    assert "tile t1" in msg and "empty array" in msg and ".npy" in msg
    statuses = {r.tile_id: r.status for r in e.value.results}
    assert statuses == {"t0": "done", "t1": "failed", "t2": "done"}
    assert (tmp_path / "tiles" / "t0" / "out.npy").exists()
    assert not (tmp_path / "tiles" / "t1").exists()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_for(pred, timeout: float) -> bool:
    end = time.time() + timeout
    while time.time() < end:
        if pred():
            return True
        time.sleep(0.1)
    return False


def test_worker_killed_mid_tile(tmp_path) -> None:
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([TESTS, os.environ.get("PYTHONPATH", "")]))
    procs: list[subprocess.Popen] = []
    try:
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
             "--port", str(port), "--no-dashboard"], env=env,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        for _ in range(2):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", addr, "--nthreads", "1",
                 "--no-nanny", "--host", "127.0.0.1", "--no-dashboard"], env=env,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        sig = tmp_path / "signals"
        n = 4
        tasks = _tasks(tmp_path / "run", n, sleep=2.0, signal_dir=str(sig))
        worker_pids = {p.pid for p in procs[1:]}
        import threading

        killed: list[int] = []

        def killer() -> None:
            def started() -> list[Path]:
                return list(sig.glob("*.*")) if sig.exists() else []
            if _wait_for(lambda: started() != [], 60):
                pid = int(started()[0].suffix[1:])
                if pid in worker_pids:
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)

        th = threading.Thread(target=killer, daemon=True)
        th.start()
        res = run_tiles(tasks, EngineConfig(engine="dask", scheduler=addr, retries=2))
        th.join(5)
        assert killed, "no worker was killed during a tile"
        assert all(r.status == "done" for r in res)
        assert all(r.worker.split(":")[-1] != str(killed[0]) for r in res)
        clean = tmp_path / "clean"
        run_tiles(_tasks(clean, n), EngineConfig(engine="inline"))
        for x, y in zip(_outputs(tmp_path / "run", n), _outputs(clean, n), strict=True):
            assert np.array_equal(x, y)
        again = run_tiles(tasks, EngineConfig(engine="dask", scheduler=addr))
        assert [r.status for r in again] == ["skipped"] * n
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
