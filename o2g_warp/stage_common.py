"""What every stage script shares: common options, config resolution, skip logic."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from o2g_warp import config as cfgmod
from o2g_warp import manifest
from o2g_warp.workspace import Workspace


def add_common(parser: argparse.ArgumentParser, workspace_flag: str = "--workspace") -> None:
    """Add ``-w/--workspace`` (or another flag), ``--preset``, ``--config``, ``--set``,
    ``--force`` and ``--quiet``.
    """
    if workspace_flag == "--out":
        parser.add_argument("--out", "-o", dest="workspace", required=True, type=Path,
                            help="workspace folder to create or update")
    else:
        parser.add_argument("--workspace", "-w", dest="workspace", required=True, type=Path,
                            help="scene workspace folder")
    parser.add_argument("--preset", default="demo",
                        help=f"config preset ({', '.join(cfgmod.presets())}); default demo")
    parser.add_argument("--config", default=None, help="TOML file with per-stage tables")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="override one config key (repeatable)")
    parser.add_argument("--force", action="store_true",
                        help="run even when inputs and config are unchanged")
    parser.add_argument("--quiet", "-q", action="store_true", help="no config print-out")


def resolve_config(args: argparse.Namespace, section: str) -> Any:
    """Resolve and print the stage's config."""
    cfg = cfgmod.resolve(section, args.preset, args.config, args.overrides)
    if not getattr(args, "quiet", False):
        print(cfgmod.format_config(section, cfg), file=sys.stderr)
    return cfg


def should_skip(ws: Workspace, stage: str, cfg: Any, inputs: Iterable[Path],
                outputs: Iterable[Path], force: bool) -> bool:
    """True (and say so) when the stage's last run matches config and inputs."""
    if force:
        return False
    digests = manifest.digest_inputs(list(inputs), ws.root)
    if manifest.up_to_date(ws.stage_dir(stage), cfgmod.to_dict(cfg), digests, outputs):
        print(f"o2g {stage}: up to date (inputs and config unchanged); --force to re-run",
              file=sys.stderr)
        return True
    return False
