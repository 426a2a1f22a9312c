"""What every stage script shares: common options, config resolution, the workspace lock
and the skip / begin / write frame of a stage's work (:func:`run_stage`).
"""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, TypeVar

from o2g_warp import config as cfgmod
from o2g_warp import lock, logs, manifest
from o2g_warp.atomic import remove
from o2g_warp.stages_registry import SOURCES, UPSTREAM
from o2g_warp.workspace import Workspace

T = TypeVar("T")


def add_config_options(parser: argparse.ArgumentParser,
                       set_help: str = "override one config key (repeatable)",
                       set_metavar: str = "KEY=VALUE") -> None:
    """Add ``--preset``, ``--config`` and ``--set`` (the layers of :func:`o2g_warp.config.resolve`).

    Args:
        parser: The subcommand's parser.
        set_help: Help line of ``--set``.
        set_metavar: Metavariable of ``--set`` (``o2g run`` takes ``STAGE.KEY=VALUE``).
    """
    parser.add_argument("--preset", default="demo",
                        help=f"config preset ({', '.join(cfgmod.presets())}); default demo")
    parser.add_argument("--config", default=None, help="TOML file with per-stage tables")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar=set_metavar, help=set_help)


def add_common(parser: argparse.ArgumentParser, workspace_flag: str = "--workspace") -> None:
    """Add ``-w/--workspace`` (or another flag), the config options
    (:func:`add_config_options`) and ``--force`` (``--quiet`` and ``--verbose`` come with
    every subcommand, see :mod:`o2g_warp.cli`).
    """
    if workspace_flag == "--out":
        parser.add_argument("--out", "-o", dest="workspace", required=True, type=Path,
                            help="workspace folder to create or update")
    else:
        parser.add_argument("--workspace", "-w", dest="workspace", required=True, type=Path,
                            help="scene workspace folder")
    add_config_options(parser)
    parser.add_argument("--force", action="store_true",
                        help="run even when inputs and config are unchanged")
    # Set by ``o2g run``: the config print-out (and, when quiet, the stage's summary line)
    # go to the stage's log only.
    parser.add_argument("--in-run", action="store_true", help=argparse.SUPPRESS)


def resolve_config(args: argparse.Namespace, section: str) -> Any:
    """Resolve the stage's config and print it (to the log only under ``o2g run``)."""
    cfg = cfgmod.resolve(section, args.preset, args.config, args.overrides)
    logs.set_config_digest(logs.config_digest(cfgmod.to_dict(cfg)))
    logs.get(section).info(cfgmod.format_config(section, cfg),
                           extra=logs.FILE_ONLY if getattr(args, "in_run", False) else None)
    return cfg


def manifest_config(cfg: Any, also: dict[str, Any] | None = None) -> dict[str, Any]:
    """The config a stage's manifest records: its own keys and, under their section names,
    the configs of the other sections ``also`` names (settings of another stage that its
    outputs depend on).
    """
    return {**cfgmod.to_dict(cfg), **{k: cfgmod.to_dict(v) for k, v in (also or {}).items()}}


def _default_config(cfg: Any, also: dict[str, Any] | None) -> dict[str, Any] | None:
    """:func:`manifest_config` of the same config types at their defaults (None if a type
    cannot be built without arguments).
    """
    try:
        return manifest_config(type(cfg)(), {k: type(v)() for k, v in (also or {}).items()})
    except (TypeError, ValueError):
        return None


def should_skip(ws: Workspace, stage: str, cfg: Any, inputs: Iterable[Path],
                outputs: Iterable[Path], force: bool, also: dict[str, Any] | None = None
                ) -> bool:
    """True (and say so) when the stage's last run matches config (with ``also``, see
    :func:`manifest_config`) and inputs.
    """
    if force:
        return False
    digests = manifest.digest_inputs(list(inputs), ws.root)
    if manifest.up_to_date(ws.manifest(stage), manifest_config(cfg, also), digests, outputs,
                           defaults=_default_config(cfg, also)):
        logs.get(stage).info(f"o2g {stage}: up to date (inputs and config unchanged); "
                             "--force to re-run", extra=logs.SUMMARY)
        return True
    return False


@contextlib.contextmanager
def guarded(ws: Workspace, stage: str) -> Iterator[None]:
    """Hold ``stage``'s workspace lock and check its upstream stages finished.

    A stage that needs an existing workspace and does not find its folder runs unguarded,
    so that it reports the missing inputs itself (nothing is created).

    Args:
        ws: The workspace.
        stage: The stage about to run.

    Raises:
        o2g_warp.lock.StageBusyError: The stage runs elsewhere on this workspace.
        O2GError: An upstream stage has not finished.
    """
    created = not ws.root.exists()
    try:
        if not ws.root.is_dir() and stage not in SOURCES:
            yield
        else:
            with lock.stage_lock(ws, stage):
                lock.check_finished(ws, stage, UPSTREAM.get(stage, ()))
                yield
    finally:
        # a stage that stopped before writing anything (a refused config, a workspace path
        # that holds no workspace) leaves no folder with only its lock or unfinished marker
        if created and ws.root.is_dir() and _holds_no_output(ws.root):
            remove(ws.root)


def _holds_no_output(root: Path) -> bool:
    """Whether ``root`` holds no file outside its ``.o2g`` state folder (empty folders
    aside).
    """
    for p in root.iterdir():
        if p.name == ".o2g":
            continue
        if p.is_symlink() or not p.is_dir() or any(q.is_file() or q.is_symlink()
                                                   for q in p.rglob("*")):
            return False
    return True


def begin(ws: Workspace, stage: str, cfg: Any, inputs: Iterable[Path],
          also: dict[str, Any] | None = None) -> manifest.StageRecord:
    """Start the work of a stage that is not up to date.

    Refuses folders that lead out of the workspace, creates the stage's folder, starts the
    stage's log (:class:`o2g_warp.logs.StageLog`), deletes the stage's old manifest (it no longer
    describes the outputs about to change) and marks the stage unfinished until
    :meth:`o2g_warp.manifest.StageRecord.write` writes the new manifest.

    Args:
        ws: The workspace.
        stage: Stage name.
        cfg: The stage's resolved config (dataclass).
        inputs: Input files and folders (digested now).
        also: Configs of other sections its outputs depend on (:func:`manifest_config`).

    Returns:
        The record to time steps with and write at the end.

    Raises:
        InputError: A folder the stage writes into is a link out of the workspace or a file.
    """
    ws.check_inside(*ws.stage_write_dirs(stage))
    ws.stage_dir(stage).mkdir(parents=True, exist_ok=True)
    logs.start_stage_log()
    lock.mark_unfinished(ws, stage)
    remove(ws.manifest(stage))
    rec = manifest.begin(stage, ws.manifest(stage), manifest_config(cfg, also), inputs,
                         ws.root)
    rec.marker = ws.unfinished_marker(stage)
    return rec


def run_stage(ws: Workspace, stage: str, cfg: Any, inputs: Iterable[Path],
              outputs: Iterable[Path], force: bool,
              work: Callable[[manifest.StageRecord], T],
              also: dict[str, Any] | None = None) -> T | None:
    """The frame of a stage's work: skip it when up to date, else begin, work, write.

    Args:
        ws: The workspace.
        stage: Stage name.
        cfg: The stage's resolved config (dataclass).
        inputs: Files and folders it reads (digested; those that do not exist are left out).
        outputs: Files whose absence makes it run again.
        force: Run even when config and inputs are unchanged.
        work: Does the stage's work given the record (:meth:`~o2g_warp.manifest.StageRecord.step`
            as the step timer; what the manifest keeps goes into its ``extra``); the manifest
            is written when it returns.
        also: Configs of other sections its outputs depend on, by section name
            (:func:`manifest_config`).

    Returns:
        What ``work`` returned, or ``None`` when the stage was up to date (and said so).
    """
    present = [p for p in inputs if p.exists()]
    if should_skip(ws, stage, cfg, present, outputs, force, also):
        return None
    rec = begin(ws, stage, cfg, present, also)
    result = work(rec)
    rec.write()
    return result
