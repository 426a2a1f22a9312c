"""Run tile tasks on Dask distributed: a local cluster (one single-threaded worker process
per core) or an existing scheduler (``--scheduler tcp://host:8786``); or, without Dask, in a
local process pool, in a pool of threads of this process or in this process.

A worker lost mid-tile has its task rescheduled by Dask on another worker (the process pool
is restarted and its unfinished tasks submitted again); tiles that fail
for a reason in their input are reported by id while the rest finish and are kept. The
local cluster's scheduler, dashboard and workers listen on 127.0.0.1 only.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import os
import socket
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from o2g_warp import logs
from o2g_warp.engine.tasks import TileResult, TileTask, format_failure, run_tile
from o2g_warp.errors import O2GError

_log = logs.get("geometry")


class TileFailures(O2GError):
    """Some tiles failed; the others finished and were kept.

    Attributes:
        results: Every tile's result, failed ones included.
    """

    def __init__(self, results: Sequence[TileResult]) -> None:
        self.results = list(results)
        bad = [r for r in results if r.status == "failed"]
        super().__init__(f"{len(bad)} of {len(results)} tiles failed: "
                         + "; ".join(r.error for r in bad))


@dataclass
class EngineConfig:
    """How tiles are run.

    Attributes:
        engine: "dask" (local cluster or ``scheduler``), "process" (a local pool of
            ``workers`` processes), "threads" (``workers`` threads of this process, for
            tasks whose heavy parts release the GIL: Warp launches, NumPy, SciPy trees) or
            "inline" (this process, in order; for debugging and reference runs). In this
            process (threads, inline) an unexpected error is not retried: it propagates.
        scheduler: Address of an existing Dask scheduler; empty starts a local cluster.
        workers: Worker processes of the local cluster or pool (one thread each).
        retries: Extra attempts per tile after an unexpected error (or, in the process
            pool, after a worker process died while the tile was pending or running).
        warmup: ``"module:function"`` each worker calls once at start (e.g. to compile
            Warp kernels), or empty.
    """

    engine: str = "dask"
    scheduler: str = ""
    workers: int = 2
    retries: int = 2
    warmup: str = ""


def _warm(name: str) -> None:
    mod, _, fn = name.partition(":")
    getattr(importlib.import_module(mod), fn)()


LOOPBACK = "127.0.0.1"
CONNECT_TIMEOUT_S = 5.0
"""How long a ``tcp://`` scheduler address may take to accept a connection."""


def check_scheduler(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Fail fast when nothing listens at a ``tcp://host:port`` scheduler address (a refused
    connection is retried for ``timeout_s``, for a scheduler that is still starting).

    Other protocols (``tls://``, ``ucx://``) are left to Dask's own connection timeout.

    Args:
        address: The ``--scheduler`` address.
        timeout_s: Seconds to wait for the TCP connection.

    Raises:
        O2GError: The address is malformed or no server accepts a connection.
    """
    rest = address[len("tcp://"):] if address.startswith("tcp://") else address
    if "://" in rest:
        return
    host, sep, port = rest.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise O2GError(f"--scheduler {address!r}: expected tcp://HOST:PORT")
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((host, int(port)), timeout=timeout_s):
                return
        except ConnectionRefusedError:
            if time.monotonic() < deadline:  # a scheduler that is still starting
                time.sleep(0.2)
                continue
            reason = "connection refused"
        except OSError as e:
            reason = "timed out" if isinstance(e, TimeoutError) else (e.strerror or str(e))
        raise O2GError(f"--scheduler {address}: no Dask scheduler answers there ({reason}); "
                       "start one (dask scheduler) or leave --scheduler out for a local "
                       "cluster") from None


@contextlib.contextmanager
def client_for(cfg: EngineConfig) -> Iterator[object]:
    """A connected ``distributed.Client`` (and its local cluster, if one was started)."""
    from distributed import Client, LocalCluster
    from distributed.diagnostics.plugin import WorkerPlugin

    class _Warmup(WorkerPlugin):  # type: ignore[misc]
        def __init__(self, name: str) -> None:
            self.name = name

        def setup(self, worker: object) -> None:
            _warm(self.name)

    cluster = None
    if cfg.scheduler:
        check_scheduler(cfg.scheduler)
        client = Client(cfg.scheduler, timeout="30s")
    else:
        cluster = LocalCluster(n_workers=max(1, cfg.workers), threads_per_worker=1,
                               processes=True, host=LOOPBACK,
                               dashboard_address=f"{LOOPBACK}:0", silence_logs=40)
        client = Client(cluster)
    try:
        link = getattr(client, "dashboard_link", None)
        # The dashboard is served only where bokeh is installed (or by a remote scheduler).
        if link and (cfg.scheduler or importlib.util.find_spec("bokeh") is not None):
            _log.info(f"dask dashboard: {link}")
        if cfg.warmup:
            client.register_plugin(_Warmup(cfg.warmup), name=f"o2g-warmup-{cfg.warmup}")
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _warm_process(name: str) -> None:
    if name:
        _warm(name)


def _run_pool(tasks: Sequence[TileTask], cfg: EngineConfig, results: dict[str, TileResult],
              bar: Any) -> None:
    """Run tasks in a pool of ``cfg.workers`` spawned processes. A worker that dies breaks
    the pool: the tasks not finished then are submitted again to a fresh pool, each at most
    ``cfg.retries`` more times (a finished one is skipped by its ``task.json``).
    """
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool
    from multiprocessing import get_context

    tries = {t.tile_id: 0 for t in tasks}
    todo = list(tasks)
    while todo:
        again: list[TileTask] = []
        with ProcessPoolExecutor(max_workers=max(1, min(cfg.workers, len(todo))),
                                 mp_context=get_context("spawn"), initializer=_warm_process,
                                 initargs=(cfg.warmup,)) as pool:
            futures = {pool.submit(run_tile, t): t for t in todo}
            for fut in as_completed(futures):
                t = futures[fut]
                try:
                    results[t.tile_id] = fut.result()
                except Exception as e:  # the tile's own error, or its worker died
                    tries[t.tile_id] += 1
                    if tries[t.tile_id] <= cfg.retries:
                        again.append(t)
                        continue
                    why = ("its worker process died" if isinstance(e, BrokenProcessPool)
                           else None)
                    results[t.tile_id] = TileResult(
                        t.tile_id, "failed",
                        error=f"tile {t.tile_id}: {why}" if why else format_failure(e, t))
                bar.update()
        if again:
            _log.warning(f"{len(again)} tile(s) are run again after a worker error")
        todo = again


def run_tiles(tasks: Sequence[TileTask], cfg: EngineConfig | None = None,
              desc: str = "tiles", raise_on_failure: bool = True, progress: bool = True,
              unit: str = "tile") -> list[TileResult]:
    """Run tile tasks and return their results in the order given.

    Args:
        tasks: Tasks with unique tile ids.
        cfg: Engine settings (default: local Dask cluster with two workers).
        desc: Label of the progress bar.
        raise_on_failure: Raise :class:`TileFailures` after all tiles ended if any failed.
        progress: Show the progress bar (unless ``O2G_NO_PROGRESS=1``).
        unit: Unit of the progress bar.

    Returns:
        One result per task.
    """
    cfg = cfg or EngineConfig()
    ids = [t.tile_id for t in tasks]
    if len(set(ids)) != len(ids):
        raise ValueError("tile ids must be unique")
    results: dict[str, TileResult] = {}
    bar = logs.progress(total=len(tasks), desc=desc, unit=unit,
                        enabled=progress and bool(tasks)
                        and os.environ.get("O2G_NO_PROGRESS") != "1")
    if cfg.engine == "inline":
        if cfg.warmup:
            _warm(cfg.warmup)
        for t in tasks:
            results[t.tile_id] = run_tile(t)
            bar.update()
    elif cfg.engine == "dask":
        from distributed import as_completed

        with client_for(cfg) as client:
            futures = {client.submit(run_tile, t, key=f"tile-{t.tile_id}-{t.key()}",  # type: ignore[attr-defined]
                                     retries=cfg.retries, pure=False): t for t in tasks}
            for fut in as_completed(list(futures)):
                t = futures[fut]
                try:
                    results[t.tile_id] = fut.result()
                except Exception as e:  # the tile's own error after all retries
                    results[t.tile_id] = TileResult(t.tile_id, "failed",
                                                    error=format_failure(e, t))
                bar.update()
    elif cfg.engine == "threads":
        from concurrent.futures import ThreadPoolExecutor
        from concurrent.futures import as_completed as finished

        if cfg.warmup:
            _warm(cfg.warmup)
        with ThreadPoolExecutor(max_workers=max(1, cfg.workers)) as pool:
            for fut in finished([pool.submit(run_tile, t) for t in tasks]):
                r = fut.result()
                results[r.tile_id] = r
                bar.update()
    elif cfg.engine == "process":
        _run_pool(tasks, cfg, results, bar)
    else:
        raise ValueError(f"unknown engine {cfg.engine!r} (dask, process, threads or inline)")
    bar.close()
    ordered = [results[i] for i in ids]
    if raise_on_failure and any(r.status == "failed" for r in ordered):
        raise TileFailures(ordered)
    return ordered
