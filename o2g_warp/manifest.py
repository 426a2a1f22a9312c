"""Stage manifests: what a stage ran with and whether it must run again; the step timer.

A stage's manifest (``Workspace.manifest(stage)``) is written last, atomically, after all its
outputs. It holds the resolved config, a SHA-256 digest of every input file, software
versions and wall time per step. A stage whose manifest matches the current config and input
digests is skipped unless forced; a stage interrupted before its manifest was written runs
again from the start. Steps are timed by a :data:`StepTimer` (:meth:`StageRecord.step`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import platform
import resource
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

from o2g_warp import logs
from o2g_warp.atomic import remove, write_json

StepTimer = Callable[[str], AbstractContextManager[Any]]
"""Times named steps: ``with timer("name"):`` around each (:meth:`StageRecord.step` is one).
Library calls that a stage makes take it as their ``timer`` keyword."""


def no_timer(name: str) -> AbstractContextManager[Any]:
    """The :data:`StepTimer` that times nothing (the default of library calls)."""
    return contextlib.nullcontext()


_VERSIONED = ("o2g-warp", "warp-lang", "numpy", "torch", "onnxruntime", "trimesh", "xatlas",
              "usd-core", "pycolmap", "kornia")


def software_versions() -> dict[str, str]:
    """Versions of Python and the packages that shape results."""
    out = {"python": platform.python_version()}
    for name in _VERSIONED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def file_digest(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    """SHA-256 of a file, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def digest_inputs(paths: Iterable[str | os.PathLike[str]], root: Path) -> dict[str, str]:
    """Digests of files and of every file under folders, keyed by path relative to ``root``."""
    out: dict[str, str] = {}
    for p in map(Path, paths):
        files = sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else [p]
        for q in files:
            if q.name.startswith("."):
                continue
            try:
                key = str(q.resolve().relative_to(root))
            except ValueError:
                key = str(q.resolve())
            out[key] = file_digest(q) if q.exists() else "missing"
    return out


def own_peak_rss_mb() -> float:
    """Peak resident memory of this process's own address space (MiB).

    On Linux this is ``VmHWM`` of ``/proc/self/status``. ``ru_maxrss`` of ``RUSAGE_SELF``
    is not: it keeps the high-water mark from before the last ``execve``, so a spawned
    worker reports at least its parent's resident memory at the time it was started (a
    worker of a 1.6 GB stage reads 1.6 GB however little it holds). Elsewhere it falls
    back to ``ru_maxrss``.
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return _maxrss_mb(resource.RUSAGE_SELF)


def _maxrss_mb(who: int) -> float:
    """``ru_maxrss`` of ``who`` in MiB (kilobytes on Linux, bytes on macOS)."""
    kb = resource.getrusage(who).ru_maxrss
    return kb / 1024.0 if sys.platform != "darwin" else kb / (1024.0 * 1024.0)


def peak_rss_split_mb() -> tuple[float, float]:
    """Peak resident memory of this process alone (:func:`own_peak_rss_mb`), and of the
    largest of its finished (waited-for) child processes, e.g. engine workers (MiB; 0
    without children).

    ``ru_maxrss`` of ``RUSAGE_CHILDREN`` is the largest single descendant's peak, not a
    sum, and a spawned child's figure includes this process's resident memory when it was
    started (see :func:`own_peak_rss_mb`); the engines report each worker's own peak in
    their task records.
    """
    return own_peak_rss_mb(), _maxrss_mb(resource.RUSAGE_CHILDREN)


def peak_rss_mb() -> float:
    """Peak resident memory of this process and its finished children (MiB): the larger
    of the two figures of :func:`peak_rss_split_mb`.
    """
    return max(peak_rss_split_mb())


@dataclass
class StageRecord:
    """A stage run being recorded.

    Attributes:
        stage: Stage name.
        path: The manifest file to write.
        config: Resolved config as a plain dict.
        inputs: Input digests.
        steps: Wall time (s) per named step.
        extra: Results worth keeping (counts, metrics).
        marker: File that says the stage has not finished; deleted once the manifest
            is written.
    """

    stage: str
    path: Path
    config: dict[str, Any]
    inputs: dict[str, str]
    steps: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    started: float = field(default_factory=time.time)
    marker: Path | None = None

    @contextlib.contextmanager
    def step(self, name: str) -> Iterator[None]:
        """Time a named step (a debug line gives its time)."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            seconds = time.perf_counter() - t0
            self.steps[name] = self.steps.get(name, 0.0) + seconds
            logs.get(self.stage).debug(f"o2g {self.stage}: step {name}: {seconds:.2f} s")

    def write(self) -> Path:
        """Write the manifest (call after all outputs exist).

        Its memory figures (MiB): ``peak_rss_mb``, the larger of ``peak_rss_self_mb`` (the
        stage process alone) and ``peak_rss_children_mb`` (its largest finished child
        process, such as an engine worker; :func:`peak_rss_split_mb`).
        """
        own, children = peak_rss_split_mb()
        write_json(self.path, {
            "stage": self.stage,
            "config": self.config,
            "inputs": self.inputs,
            "versions": software_versions(),
            "steps_s": {k: round(v, 4) for k, v in self.steps.items()},
            "wall_s": round(time.time() - self.started, 3),
            "peak_rss_mb": round(max(own, children), 1),
            "peak_rss_self_mb": round(own, 1),
            "peak_rss_children_mb": round(children, 1),
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "extra": self.extra,
        })
        if self.marker is not None:
            remove(self.marker)
        return self.path


def read_manifest(path: Path) -> dict[str, Any] | None:
    """A manifest (``Workspace.manifest(stage)``), or ``None`` when missing or unreadable."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))  # type: ignore[no-any-return]
    except (OSError, json.JSONDecodeError):
        return None


def _normalise(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=str))


def _fill_new_defaults(recorded: Any, current: Any, defaults: Any) -> Any:
    """``recorded`` with each key it lacks and ``current`` holds at its default added.

    A setting added to the software after a run, left at its default, changes nothing that
    run did; such keys must not make the run look out of date.
    """
    if not (isinstance(recorded, dict) and isinstance(current, dict)
            and isinstance(defaults, dict)):
        return recorded
    out = dict(recorded)
    for k, v in current.items():
        if k not in out:
            if k in defaults and defaults[k] == v:
                out[k] = v
        else:
            out[k] = _fill_new_defaults(out[k], v, defaults.get(k))
    return out


def up_to_date(path: Path, config: dict[str, Any], inputs: dict[str, str],
               outputs: Iterable[Path] = (), defaults: dict[str, Any] | None = None) -> bool:
    """Whether the manifest at ``path`` records a finished run with the same config and
    inputs, and its outputs remain.

    Args:
        path: The manifest.
        config: The config of the run about to start.
        inputs: Digests of its inputs.
        outputs: Files that must still exist.
        defaults: The config's default values (same layout): a key the recorded run lacks
            counts as recorded when its value is the default (a setting added since).
    """
    m = read_manifest(path)
    if m is None:
        return False
    current = _normalise(config)
    recorded = m.get("config")
    if defaults is not None:
        recorded = _fill_new_defaults(recorded, current, _normalise(defaults))
    if recorded != current or m.get("inputs") != _normalise(inputs):
        return False
    return all(Path(o).exists() for o in outputs)


def begin(stage: str, path: Path, config: dict[str, Any],
          input_paths: Iterable[str | os.PathLike[str]], root: Path) -> StageRecord:
    """Start recording a stage run whose manifest goes to ``path`` (digests its inputs now)."""
    return StageRecord(stage, path, _normalise(config), digest_inputs(input_paths, root))
