"""o2g run: not built yet in this version."""

from __future__ import annotations

import argparse

from o2g_warp.errors import StageNotBuiltError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of this stage (none until it is built)."""
    parser.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)


def main(args: argparse.Namespace) -> int:
    """Refuse plainly: this stage is not implemented yet."""
    raise StageNotBuiltError("stage 'run' is not built in this version")
