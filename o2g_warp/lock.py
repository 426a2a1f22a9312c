"""Workspace locks and unfinished-run markers: one writer per stage, no half-finished input.

A stage holds ``WS/.o2g/<stage>.lock`` with ``flock`` while it runs; the file names the
holder (pid, host, start time, command) so that a second run of the same stage can say who
is at work. The kernel drops the lock when its process dies, so a lock left by a killed
run is simply taken over.

From the start of its work until its manifest is written, a stage also keeps
``WS/.o2g/<stage>.unfinished``; a downstream stage that finds it refuses to read the
stage's outputs, which may be a mix of an old and an interrupted new run.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from typing import Any

from o2g_warp.atomic import remove, write_json
from o2g_warp.errors import O2GError
from o2g_warp.workspace import Workspace


class StageBusyError(O2GError):
    """Another process holds the stage's lock."""


def holder_info() -> dict[str, Any]:
    """This process as a lock holder: pid, host, start time (ISO 8601), command line."""
    return {"pid": os.getpid(), "host": socket.gethostname(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "command": " ".join(["o2g", *sys.argv[1:]])[:300]}


def describe(info: dict[str, Any] | None) -> str:
    """A holder in words (``pid 12 on host h since 2026-01-01T10:00:00+0000``)."""
    if not info:
        return "holder unknown"
    return f"pid {info.get('pid', '?')} on host {info.get('host', '?')} since " \
           f"{info.get('started', '?')}"


def _read(path: os.PathLike[str] | str) -> dict[str, Any] | None:
    try:
        with open(path, encoding="utf-8") as f:
            d = json.load(f)
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) else None


def is_locked(ws: Workspace, stage: str) -> bool:
    """Whether a live process holds ``stage``'s lock now."""
    try:
        fd = os.open(ws.lock_file(stage), os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False


@contextlib.contextmanager
def stage_lock(ws: Workspace, stage: str) -> Iterator[None]:
    """Hold ``stage``'s lock on ``ws`` for the duration of the block.

    On a read-only filesystem nothing can write, so the block runs without a lock.

    Args:
        ws: The workspace (its root must exist or be creatable).
        stage: Stage name.

    Raises:
        StageBusyError: Another live process holds the lock; the message names it.
    """
    path = ws.lock_file(stage)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as e:
        if e.errno != errno.EROFS:
            raise
        yield
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise StageBusyError(
                f"{ws.root}: {stage} is already running on this workspace "
                f"({describe(_read(path))}); wait for it to finish or stop it") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(holder_info()) + "\n").encode(), 0)
        yield
    finally:
        os.close(fd)


def mark_unfinished(ws: Workspace, stage: str) -> None:
    """Record that ``stage`` has started changing its outputs."""
    write_json(ws.unfinished_marker(stage), holder_info())


def mark_finished(ws: Workspace, stage: str) -> None:
    """Drop the marker of :func:`mark_unfinished` (call after the manifest is written)."""
    remove(ws.unfinished_marker(stage))


def check_finished(ws: Workspace, stage: str, upstream: tuple[str, ...]) -> None:
    """Refuse to run ``stage`` on outputs of an upstream stage that has not finished.

    Args:
        ws: The workspace.
        stage: The stage about to run.
        upstream: Stages whose outputs it reads.

    Raises:
        O2GError: An upstream stage is running now, or its last run was interrupted or
            failed before writing its manifest.
    """
    for up in upstream:
        marker = ws.unfinished_marker(up)
        if not os.path.lexists(marker):
            continue
        info = _read(marker)
        if is_locked(ws, up):
            raise StageBusyError(f"{ws.stage_dir(up)}: {up} is running now "
                                 f"({describe(_read(ws.lock_file(up)))}); run {stage} "
                                 "after it finished")
        raise O2GError(f"{ws.stage_dir(up)}: the last {up} run ({describe(info)}) did not "
                       f"finish, so its outputs are incomplete; re-run o2g {up} before "
                       f"o2g {stage}")
