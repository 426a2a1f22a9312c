"""The ``o2g`` command: one subcommand per entry of :mod:`o2g_warp.stages_registry`, each a
thin script in ``stages/``.

Errors derived from :class:`o2g_warp.errors.O2GError` and operating-system errors (a
read-only or full disk, a file where a folder belongs) are printed as one line naming the
path, and the process exits with status 2; ``--traceback`` (before or after the subcommand)
shows the full stack instead. ``--quiet`` (errors and the final summary line only) and
``--verbose`` (debug lines too) set the console level, before or after the subcommand; a
stage also appends what it says to ``WS/<stage>/log.txt`` (:mod:`o2g_warp.logs`).
SIGTERM is handled as SIGINT: the stage stops where it is, its atomic writes leave no
partial file, and a re-run continues.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import importlib
import os
import shlex
import signal
import sys
from collections.abc import Sequence
from types import FrameType
from typing import Any

from o2g_warp import __version__, logs
from o2g_warp.errors import O2GError
from o2g_warp.stages_registry import BY_NAME, SOURCES, STAGES

COMMANDS: dict[str, tuple[str, str]] = {c.name: (c.module, c.help) for c in BY_NAME.values()}
"""Subcommand -> (its module under ``o2g_warp.stages``, its help line)."""


def _add_global(parser: argparse.ArgumentParser, top: bool) -> None:
    """Options accepted before and after the subcommand (after it they win)."""
    default: Any = False if top else argparse.SUPPRESS
    parser.add_argument("--traceback", action="store_true", default=default,
                        help="show the full traceback on errors")
    parser.add_argument("--quiet", "-q", action="store_true", default=default,
                        help="errors and the final summary line only")
    parser.add_argument("--verbose", "-v", action="store_true", default=default,
                        help="debug lines too (e.g. the time of each step)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="o2g", description="Satellite images to a textured city mesh (USD, glTF).")
    parser.add_argument("--version", action="version", version=f"o2g-warp {__version__}")
    _add_global(parser, top=True)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module, help_text) in COMMANDS.items():
        mod = importlib.import_module(f"o2g_warp.stages.{module}")
        p = sub.add_parser(name, help=help_text, description=mod.__doc__,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(p)
        _add_global(p, top=False)
        p.set_defaults(_module=mod)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``o2g`` console script.

    Args:
        argv: Arguments without the program name (default: ``sys.argv[1:]``).

    Returns:
        The process exit status.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.quiet and args.verbose:
        parser.error("--quiet and --verbose exclude each other")
    level = logs.QUIET if args.quiet else logs.VERBOSE if args.verbose else logs.NORMAL
    in_run = getattr(args, "in_run", False)
    command = "o2g " + shlex.join(argv)
    with logs.Console(level, summaries=not in_run), \
            logs.StageLog(stage_log_path(args), command, level):
        return _main(args)


def _main(args: argparse.Namespace) -> int:
    log = logs.get()
    previous = _install_sigterm()
    try:
        with _guard(args):
            return int(args._module.main(args) or 0)
    except O2GError as e:
        if args.traceback:
            raise
        log.error(f"o2g {args.command}: error: {e}")
        logs.set_outcome("failed (exit 2)")
        return 2
    except OSError as e:
        if args.traceback:
            raise
        log.error(f"o2g {args.command}: error: {describe_os_error(e)}")
        logs.set_outcome("failed (exit 2)")
        return 2
    except Terminated:
        log.error(f"o2g {args.command}: terminated; re-run to continue")
        logs.set_outcome("terminated (SIGTERM)")
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        log.error(f"o2g {args.command}: interrupted; re-run to continue")
        logs.set_outcome("interrupted (SIGINT)")
        return 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def stage_log_path(args: argparse.Namespace) -> Any:
    """``WS/<stage>/log.txt`` of a stage subcommand, or ``None``: for other commands, for a
    workspace that does not exist (unless the stage creates it) and for a stage folder that
    is a link out of the workspace or a file.
    """
    from o2g_warp.workspace import Workspace

    if args.command not in STAGES or getattr(args, "workspace", None) is None:
        return None
    ws = Workspace(args.workspace)
    if not ws.root.is_dir() and args.command not in SOURCES:
        return None
    try:
        ws.check_inside(ws.stage_dir(args.command))
    except O2GError:
        return None
    return ws.stage_log(args.command)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like SIGINT's KeyboardInterrupt."""


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    raise Terminated


def _install_sigterm() -> Any:
    """Handle SIGTERM as an interrupt; returns the previous handler (None off the main
    thread, where signals cannot be handled).
    """
    try:
        return signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:
        return None


def _guard(args: argparse.Namespace) -> Any:
    """The workspace lock and upstream check of a stage subcommand (nothing for others)."""
    from o2g_warp import stage_common
    from o2g_warp.workspace import Workspace

    if args.command not in STAGES or getattr(args, "workspace", None) is None:
        return contextlib.nullcontext()
    return stage_common.guarded(Workspace(args.workspace), args.command)


def _file_in_the_way(path: str) -> str | None:
    """``path`` or the nearest of its parents that exists and is not a folder."""
    cur = os.path.abspath(path)
    while True:
        if os.path.lexists(cur):
            return None if os.path.isdir(cur) else cur
        parent = os.path.dirname(cur)
        if parent == cur:
            return None
        cur = parent


def describe_os_error(e: OSError) -> str:
    """One line for an operating-system error: the path, then what is wrong with it.

    Args:
        e: The error.

    Returns:
        ``"<path>: <problem>"`` (or the error's own text when it names no path).
    """
    path = e.filename if e.filename is not None else e.filename2
    problem = e.strerror or str(e)
    hints = {errno.EROFS: "the workspace is on a read-only filesystem",
             errno.ENOSPC: "free some space and re-run",
             errno.EDQUOT: "free some space and re-run",
             errno.EACCES: "check the folder's permissions",
             errno.EPERM: "check the folder's permissions"}
    if e.errno in (errno.ENOTDIR, errno.EEXIST) and path is not None:
        blocker = _file_in_the_way(os.fsdecode(path))
        if blocker is not None:
            return f"{blocker}: is a file where a folder is expected; move it away"
    elif e.errno in hints:
        problem += f" ({hints[e.errno]})"
    if path is None:
        return problem
    return f"{os.fsdecode(path)}: {problem}"


if __name__ == "__main__":
    sys.exit(main())
