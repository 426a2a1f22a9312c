"""Console output, the workspace log of each stage and progress reporting.

Everything a stage says goes through the ``o2g`` logger (:func:`get`). The console handler
writes the bare message to stderr, as a ``print`` would; its level follows ``--quiet``
(errors and the final summary line only) and ``--verbose`` (debug lines too). While a
stage runs, :class:`StageLog` also appends every record, with a timestamp, to
``WS/<stage>/log.txt``, behind a header line naming the command, the config digest and the
start time, and ends the run's part with a line that says how it ended (finished, failed,
interrupted).

Progress bars are made by :func:`progress` only: a tqdm bar on a terminal, one plain line
per 10 % (or per :data:`PROGRESS_EVERY_S` seconds) elsewhere, so redirected output holds
no carriage returns.
"""

from __future__ import annotations

import hashlib
import json
import logging
import sys
import time
import traceback
from collections.abc import Iterable, Iterator
from pathlib import Path
from types import TracebackType
from typing import Any

from o2g_warp import atomic

ROOT = "o2g"
"""Name of the logger every module logs under."""

QUIET, NORMAL, VERBOSE = logging.ERROR, logging.INFO, logging.DEBUG
"""Console levels of ``--quiet``, the default and ``--verbose``."""

SUMMARY: dict[str, Any] = {"summary": True}
"""``extra=`` of a stage's final summary line (shown on the console even when quiet)."""

FILE_ONLY: dict[str, Any] = {"file_only": True}
"""``extra=`` of a record meant for the workspace log only."""

PROGRESS_EVERY_S = 30.0
"""Longest time between two plain progress lines while a bar advances (seconds)."""

_TIME_FORMAT = "%Y-%m-%d %H:%M:%S"


def get(name: str = "") -> logging.Logger:
    """The ``o2g`` logger, or its child ``o2g.<name>``."""
    return logging.getLogger(f"{ROOT}.{name}" if name else ROOT)


class _Console(logging.Handler):
    """The bare message on the current ``sys.stderr`` (looked up per record, so that a
    replaced stderr, as under pytest, receives it).
    """

    def __init__(self, level: int, summaries: bool) -> None:
        super().__init__(logging.DEBUG)
        self.console_level = level
        self.summaries = summaries

    def emit(self, record: logging.LogRecord) -> None:
        if getattr(record, "file_only", False):
            return
        shown = record.levelno >= self.console_level or (
            self.summaries and getattr(record, "summary", False))
        if not shown:
            return
        msg = record.getMessage()
        if record.name == "py.warnings":
            msg = msg.rstrip("\n")  # formatted by the warnings module with its own newline
        try:
            sys.stderr.write(msg + "\n")
            sys.stderr.flush()
        except (OSError, ValueError):
            pass


class Console:
    """The console handler of one command, installed on the ``o2g`` logger and on Python's
    warnings while in use (a context manager).

    Args:
        level: :data:`QUIET`, :data:`NORMAL` or :data:`VERBOSE`.
        summaries: Show :data:`SUMMARY` records when quiet.
    """

    def __init__(self, level: int = NORMAL, summaries: bool = True) -> None:
        self.handler = _Console(level, summaries)
        self.level = level
        self._saved: tuple[int, bool] | None = None

    def __enter__(self) -> Console:
        logger = get()
        self._saved = (logger.level, logger.propagate)
        logger.addHandler(self.handler)
        logger.setLevel(logging.DEBUG)
        logger.propagate = False
        logging.captureWarnings(True)
        warn = logging.getLogger("py.warnings")
        warn.addHandler(self.handler)
        warn.propagate = False
        return self

    def __exit__(self, *exc: object) -> None:
        logger = get()
        logger.removeHandler(self.handler)
        warn = logging.getLogger("py.warnings")
        warn.removeHandler(self.handler)
        warn.propagate = True
        logging.captureWarnings(False)
        if self._saved is not None:
            logger.setLevel(self._saved[0])
            logger.propagate = self._saved[1]


def console_level() -> int:
    """The console level in force (:data:`NORMAL` when no :class:`Console` is installed)."""
    for h in get().handlers:
        if isinstance(h, _Console):
            return h.console_level
    return NORMAL


def config_digest(config: dict[str, Any]) -> str:
    """Short SHA-256 of a resolved config (as the manifest stores it)."""
    text = json.dumps(config, sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:12]


class _File(logging.Handler):
    """Timestamped records appended to a log file, one open-append-close per record, so
    that a file moved with its folder (an atomic folder replace) is followed.
    """

    def __init__(self, path: Path, level: int) -> None:
        super().__init__(level)
        self.path = path
        self.buffer: list[str] | None = []
        self.failed: OSError | None = None
        self.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(message)s",
                                            _TIME_FORMAT))

    def write(self, text: str) -> None:
        if self.failed is not None:
            return
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "a", encoding="utf-8") as f:
                f.write(text)
        except OSError as e:
            self.failed = e

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = self.format(record).rstrip("\n") + "\n"
        except Exception:
            text = f"unformattable log record {record.msg!r}\n"
        if self.buffer is not None:
            self.buffer.append(text)
        else:
            self.write(text)


class StageLog:
    """The part of ``WS/<stage>/log.txt`` one command run appends (a context manager).

    Records are held back until :meth:`start` (called when the stage starts changing its
    outputs) writes the header line ``==== o2g <command> | config <digest> | started
    <time>`` and them after it. A run that ends before that (up to date, refused by a busy
    or unfinished upstream stage, a config error) writes its log only where the stage
    folder exists (digest ``-`` when no config was resolved), and creates no folder. On
    exit the run's last line says how it ended; an unexpected error adds its traceback.

    Args:
        path: The log file, or ``None`` for a run that writes no log.
        command: The command line to name in the header.
        level: Lowest level written (:data:`NORMAL`, or :data:`VERBOSE` for debug lines).
    """

    def __init__(self, path: Path | None, command: str, level: int = NORMAL) -> None:
        self.path = path
        self.command = command
        self.started = time.time()
        self.outcome: str | None = None
        self.digest = "-"
        self.handler = _File(path, min(level, NORMAL)) if path is not None else None

    def __enter__(self) -> StageLog:
        if self.handler is not None:
            get().addHandler(self.handler)
            logging.getLogger("py.warnings").addHandler(self.handler)
            _current.append(self)
        return self

    def start(self) -> None:
        """Write the header and the records held back so far (once per run)."""
        h = self.handler
        if h is None or h.buffer is None:
            return
        assert self.path is not None
        atomic.keep_on_replace(self.path)
        when = time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(self.started))
        head = time.strftime(_TIME_FORMAT, time.localtime(self.started))
        held, h.buffer = h.buffer, None
        h.write(f"{head} ==== {self.command} | config {self.digest} | started {when}\n"
                + "".join(held))

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        h = self.handler
        if h is None:
            return
        if h.buffer is not None and self.path is not None and self.path.parent.is_dir():
            self.start()
        try:
            if h.buffer is None:
                seconds = time.time() - self.started
                outcome = self.outcome
                if outcome is None and exc is not None:
                    lines = traceback.format_exception(exc_type, exc, tb)
                    outcome = (f"failed: {type(exc).__name__}: {exc}\n"
                               + "".join(lines).rstrip())
                level = logging.INFO if outcome is None else logging.ERROR
                get().log(level, f"{outcome or 'finished'} ({seconds:.1f} s)", extra=FILE_ONLY)
                if h.failed is not None and exc is None and self.outcome is None:
                    get().warning(f"o2g: could not write the log {self.path} ({h.failed})")
        finally:
            get().removeHandler(h)
            logging.getLogger("py.warnings").removeHandler(h)
            _current.remove(self)
            if self.path is not None:
                atomic.release_on_replace(self.path)


_current: list[StageLog] = []


def set_config_digest(digest: str) -> None:
    """Give the innermost open :class:`StageLog` its config digest (:func:`config_digest`)
    for the header (no-op outside one).
    """
    if _current:
        _current[-1].digest = digest


def start_stage_log() -> None:
    """Start the innermost open :class:`StageLog` (no-op outside one)."""
    if _current:
        _current[-1].start()


def set_outcome(text: str) -> None:
    """Say how the run of the innermost open :class:`StageLog` ended (e.g. ``"failed:
    ..."``); without it the run counts as finished, or failed with the exception that
    ended it.
    """
    if _current:
        _current[-1].outcome = text


# -- progress ------------------------------------------------------------------------------
class PlainProgress:
    """A progress counter that logs one line per 10 % (and at least one per
    :data:`PROGRESS_EVERY_S` seconds while it advances), never a carriage return.

    Offers the part of tqdm's interface the stages use: iteration, ``update``,
    ``set_postfix``, ``close`` and use as a context manager.

    Args:
        iterable: Items to yield while counting (optional).
        total: Number of items expected (from ``iterable`` when it has a length).
        desc: What is counted, at the start of each line.
        unit: Unit name shown after the counts.
        initial: Count to start from (a resumed run).
        enabled: Log lines at all.
        console: Show the lines on the console too (else the workspace log only).
        every_s: Longest time between two lines while the count advances.
    """

    def __init__(self, iterable: Iterable[Any] | None = None, total: int | None = None,
                 desc: str = "", unit: str = "it", initial: int = 0, enabled: bool = True,
                 console: bool = True, every_s: float = PROGRESS_EVERY_S) -> None:
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)  # type: ignore[arg-type]
        self.iterable = iterable
        self.total = total
        self.desc = desc
        self.unit = unit
        self.n = initial
        self.enabled = enabled
        self.extra = None if console else FILE_ONLY
        self.every_s = every_s
        self.postfix = ""
        self.t0 = self.t_line = time.perf_counter()
        self._decile = self._decile_of(initial)
        self._logged_n = initial
        self.closed = False

    def _decile_of(self, n: int) -> int:
        return int(10 * n / self.total) if self.total else 0

    def __iter__(self) -> Iterator[Any]:
        if self.iterable is None:
            raise TypeError("PlainProgress made without an iterable")
        try:
            for item in self.iterable:
                yield item
                self.update()
        finally:
            self.close()

    def __enter__(self) -> PlainProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def set_postfix(self, **values: Any) -> None:
        """Values shown at the end of the next lines (``loss=0.0123``)."""
        self.postfix = ", ".join(f"{k}={v}" for k, v in values.items())

    def update(self, n: int = 1) -> None:
        """Count ``n`` more items; log a line if a tenth was completed or time has passed."""
        self.n += n
        now = time.perf_counter()
        decile = self._decile_of(self.n)
        if decile > self._decile or now - self.t_line >= self.every_s:
            self._decile = decile
            self._line(now)

    def line(self) -> str:
        """The current progress line."""
        elapsed = time.perf_counter() - self.t0
        count = f"{self.n}/{self.total}" if self.total else f"{self.n}"
        pct = f" ({100 * self.n / self.total:.0f} %)" if self.total else ""
        text = f"{self.desc}: {count} {self.unit}{pct}, {elapsed:.0f} s"
        return f"{text}, {self.postfix}" if self.postfix else text

    def _line(self, now: float) -> None:
        self.t_line = now
        self._logged_n = self.n
        if self.enabled:
            get("progress").info(self.line(), extra=self.extra)

    def close(self) -> None:
        """Log the last line if the count moved since the previous one."""
        if self.closed:
            return
        self.closed = True
        if self.n != self._logged_n:
            self._line(time.perf_counter())


class _Tqdm:
    """A tqdm bar on the terminal whose last state also goes to the workspace log."""

    def __init__(self, bar: Any, desc: str, unit: str) -> None:
        self.bar = bar
        self.desc = desc
        self.unit = unit
        self.t0 = time.perf_counter()
        self.closed = False

    def __iter__(self) -> Iterator[Any]:
        try:
            yield from self.bar
        finally:
            self.close()

    def __enter__(self) -> _Tqdm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def update(self, n: int = 1) -> None:
        """Count ``n`` more items."""
        self.bar.update(n)

    def set_postfix(self, **values: Any) -> None:
        """Values shown at the end of the bar."""
        self.bar.set_postfix(**values)

    def close(self) -> None:
        """Close the bar and log its final count (to the workspace log only)."""
        if self.closed:
            return
        self.closed = True
        n, total = self.bar.n, self.bar.total
        self.bar.close()
        count = f"{n}/{total}" if total else f"{n}"
        get("progress").info(f"{self.desc}: {count} {self.unit}, "
                             f"{time.perf_counter() - self.t0:.0f} s", extra=FILE_ONLY)


def progress(iterable: Iterable[Any] | None = None, *, total: int | None = None,
             desc: str = "", unit: str = "it", initial: int = 0, enabled: bool = True,
             leave: bool = True) -> Any:
    """A progress bar: tqdm on a terminal, :class:`PlainProgress` lines otherwise.

    A bar is shown only when ``enabled`` and the console is not quiet; the workspace log
    gets the plain lines (or the bar's final count) either way.

    Args:
        iterable: Items to count while iterating (optional; use ``update`` otherwise).
        total: Number of items expected.
        desc: What is counted.
        unit: Unit name.
        initial: Count to start from.
        enabled: Show progress on the console at all.
        leave: Keep the finished tqdm bar on the terminal.

    Returns:
        An object with tqdm's ``update``, ``set_postfix``, ``close``, iteration and
        context-manager use.
    """
    shown = enabled and console_level() <= NORMAL
    if shown and _stderr_is_terminal():
        from tqdm import tqdm

        bar = tqdm(iterable, total=total, desc=desc, unit=unit, initial=initial,
                   leave=leave, file=sys.stderr, dynamic_ncols=True)
        return _Tqdm(bar, desc, unit)
    return PlainProgress(iterable, total, desc, unit, initial, enabled=shown or bool(_current),
                         console=shown)


def _stderr_is_terminal() -> bool:
    try:
        return bool(sys.stderr.isatty())
    except (AttributeError, ValueError):
        return False
