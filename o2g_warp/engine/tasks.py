"""Tile tasks: pure, content-addressed units of work that any worker can run.

A :class:`TileTask` names a function by import path, its input files by URL (files named by
their content digest, see :func:`put_input`), plain parameters, and an output folder URL.
Its key is a digest of all of that, so a finished tile is recognised by the ``task.json``
marker in its output folder carrying the same key, and skipped. Paths go through fsspec:
``file://`` URLs (built by :mod:`o2g_warp.urls`) and plain paths work here; any fsspec
filesystem that all workers can reach (NFS, S3, GCS) works the same way on a cluster.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import json
import os
import shutil
import socket
import tempfile
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import fsspec

from o2g_warp import urls
from o2g_warp.atomic import remove
from o2g_warp.errors import InputError
from o2g_warp.manifest import own_peak_rss_mb

DONE = "task.json"


def _fs(url: str) -> tuple[fsspec.AbstractFileSystem, str]:
    return urls.url_to_fs(url)


def put_input(src: str | os.PathLike[str], store_url: str) -> str:
    """Store a file under its content digest and return its URL.

    Args:
        src: Local file.
        store_url: Folder URL for content-addressed inputs.

    Returns:
        URL ``<store_url>/<sha256>.<suffix>`` (written once; an existing copy is kept).
    """
    h = hashlib.sha256(Path(src).read_bytes()).hexdigest()
    suffix = Path(src).suffix
    fs, root = _fs(store_url)
    dst = f"{root.rstrip('/')}/{h}{suffix}"
    if not fs.exists(dst):
        fs.makedirs(root, exist_ok=True)
        tmp = f"{dst}.tmp-{os.getpid()}"
        fs.put_file(str(src), tmp)
        fs.mv(tmp, dst)
    return urls.join_url(store_url, f"{h}{suffix}")


@dataclass(frozen=True)
class TileTask:
    """One tile's work.

    Attributes:
        tile_id: Unique id within the stage (e.g. ``"r1c2"``).
        func: ``"package.module:function"`` called as
            ``func(inputs: dict[str, Path], params: dict, out_dir: Path) -> dict``.
        inputs: Input name -> URL of a content-addressed file.
        params: JSON-serialisable parameters.
        out_url: Output folder URL of this tile.
    """

    tile_id: str
    func: str
    inputs: dict[str, str]
    params: dict[str, Any]
    out_url: str

    def key(self) -> str:
        """Digest of the function, inputs and parameters (hex, 16 chars)."""
        blob = json.dumps({"func": self.func, "inputs": self.inputs, "params": self.params},
                          sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass
class TileResult:
    """What became of one tile.

    Attributes:
        tile_id: The tile.
        status: "done" (ran now), "skipped" (finished earlier) or "failed".
        seconds: Wall time of the tile function (0 when skipped).
        worker: Host and pid that ran it.
        peak_rss_mb: Peak resident memory of the worker process (MiB).
        summary: The function's returned summary.
        error: One-line reason when failed, naming the tile and the file.
    """

    tile_id: str
    status: str
    seconds: float = 0.0
    worker: str = ""
    peak_rss_mb: float = 0.0
    summary: dict[str, Any] = field(default_factory=dict)
    error: str = ""

    def to_dict(self) -> dict[str, Any]:
        """Plain dict for manifests."""
        return asdict(self)


def read_done(task: TileTask) -> dict[str, Any] | None:
    """The tile's ``task.json`` marker when it carries this task's key, else None."""
    fs, root = _fs(task.out_url)
    marker = f"{root.rstrip('/')}/{DONE}"
    try:
        with fs.open(marker, "r") as f:
            d = json.load(f)
    except (FileNotFoundError, json.JSONDecodeError, OSError):
        return None
    return d if d.get("key") == task.key() else None


def _resolve(name: str) -> Callable[..., dict[str, Any]]:
    mod, _, fn = name.partition(":")
    return getattr(importlib.import_module(mod), fn)  # type: ignore[no-any-return]


@contextlib.contextmanager
def _local_inputs(task: TileTask):  # type: ignore[no-untyped-def]
    tmp = None
    out: dict[str, Path] = {}
    try:
        for name, url in task.inputs.items():
            fs, path = _fs(url)
            if urls.is_local(fs):
                out[name] = Path(path)
            else:
                tmp = tmp or Path(tempfile.mkdtemp(prefix="o2g-in-"))
                out[name] = tmp / Path(path).name
                fs.get_file(path, str(out[name]))
            if not out[name].exists():
                raise InputError(url, f"input {name!r} of tile {task.tile_id} not found")
        yield out
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


def run_tile(task: TileTask) -> TileResult:
    """Run one tile unless its output is already complete.

    The function writes into a fresh temporary folder; only after it returns is the folder
    published to ``out_url`` and the ``task.json`` marker written last. Input problems
    (:class:`InputError`) give a "failed" result (no retry: the input will not change);
    any other exception propagates so that the engine can retry elsewhere.

    Args:
        task: The tile task.

    Returns:
        The tile's result.
    """
    worker = f"{socket.gethostname()}:{os.getpid()}"
    if (done := read_done(task)) is not None:
        return TileResult(task.tile_id, "skipped", worker=worker,
                          summary=done.get("summary", {}))
    fs, root = _fs(task.out_url)
    root = root.rstrip("/")
    tmp = Path(tempfile.mkdtemp(prefix=f"o2g-{task.tile_id}-"))
    try:
        t0 = time.perf_counter()
        with _local_inputs(task) as local:
            try:
                summary = _resolve(task.func)(local, dict(task.params), tmp) or {}
            except InputError as e:
                return TileResult(task.tile_id, "failed", worker=worker,
                                  error=f"tile {task.tile_id}: {e}")
        seconds = time.perf_counter() - t0
        staging = f"{root}.partial-{os.getpid()}"
        _remove(fs, staging)
        fs.makedirs(staging, exist_ok=True)
        for p in sorted(tmp.rglob("*")):
            if p.is_file():
                dst = f"{staging}/{p.relative_to(tmp).as_posix()}"
                fs.makedirs(dst.rsplit("/", 1)[0], exist_ok=True)
                fs.put_file(str(p), dst)
        _remove(fs, root)
        fs.mv(staging, root, recursive=True)
        rss = own_peak_rss_mb()
        record = {"key": task.key(), "tile_id": task.tile_id, "func": task.func,
                  "inputs": task.inputs, "seconds": seconds, "worker": worker,
                  "summary": summary}
        with fs.open(f"{root}/{DONE}.tmp", "w") as f:
            json.dump(record, f, indent=2, default=str)
        fs.mv(f"{root}/{DONE}.tmp", f"{root}/{DONE}")
        return TileResult(task.tile_id, "done", seconds, worker, rss, summary)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _remove(fs: fsspec.AbstractFileSystem, path: str) -> None:
    """Delete ``path`` on ``fs``; locally without following a symbolic link."""
    if urls.is_local(fs):
        remove(path)
    elif fs.exists(path):
        fs.rm(path, recursive=True)


def format_failure(exc: BaseException, task: TileTask) -> str:
    """One-line description of a tile that raised after all retries."""
    last = traceback.format_exception_only(type(exc), exc)[-1].strip()
    return f"tile {task.tile_id}: {last}"


def failures_message(results: Sequence[TileResult], what: str, where: str,
                     names: dict[str, str]) -> str:
    """What failed among ``results``, in one message naming each failed task.

    Args:
        results: Every task's result, failed ones included.
        what: What one task is ("view", "tile").
        where: The step they failed in ("the sweep").
        names: Task id -> the name to report (the id itself where missing).

    Returns:
        ``"<n> of <m> <what>s failed in <where> (<k> finished and are kept; a re-run skips
        them): <what> <name>: <error>; ..."``.
    """
    bad = [r for r in results if r.status == "failed"]
    reasons = [f"{what} {names.get(r.tile_id, r.tile_id)}: "
               + r.error.removeprefix(f"tile {r.tile_id}: ") for r in bad]
    kept = (f" ({len(results) - len(bad)} finished and are kept; a re-run skips them)"
            if len(bad) < len(results) else "")
    return f"{len(bad)} of {len(results)} {what}s failed in {where}{kept}: " + "; ".join(reasons)
