"""o2g config show: every config key of a stage with its value, default and meaning.

The value is the one the stage would run with (dataclass default, then the preset, then
``--config FILE`` and ``--set``); the meaning is the key's line in the config dataclass's
docstring. A key that the preset, the file or ``--set`` changed is marked in the "from"
column. Example::

    o2g config show texture --preset test --set sat_steps=50
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import sys
from typing import Any

from o2g_warp import config as cfgmod
from o2g_warp import stage_common
from o2g_warp.stages_registry import SECTIONS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``show STAGE`` and the config options of a stage."""
    parser.add_argument("action", choices=("show",), help="what to do (show)")
    parser.add_argument("stage", metavar="STAGE",
                        help=f"stage whose config to show ({', '.join(SECTIONS)})")
    stage_common.add_config_options(parser)


def key_rows(section: str, preset: str, config_file: str | None,
             overrides: list[str]) -> list[dict[str, Any]]:
    """One row per key of ``section``: ``key``, ``value``, ``default``, ``source`` (the last
    layer that changed it: ``""``, ``"preset"``, ``"file"`` or ``"--set"``) and ``meaning``.

    Raises:
        ConfigError: Unknown section, preset, key or an ill-typed value.
    """
    cls = cfgmod.section_class(section)
    docs = cfgmod.attribute_docs(cls)
    layers = [("", cfgmod.to_dict(cls())),
              ("preset", cfgmod.to_dict(cfgmod.resolve(section, preset)))]
    if config_file:
        layers.append(("file", cfgmod.to_dict(cfgmod.resolve(section, preset, config_file))))
    if overrides:
        layers.append(("--set", cfgmod.to_dict(
            cfgmod.resolve(section, preset, config_file, overrides))))
    rows = []
    for f in dataclasses.fields(cls):
        source = ""
        for (_, before), (name, after) in itertools.pairwise(layers):
            if after[f.name] != before[f.name]:
                source = name
        rows.append({"key": f.name, "value": layers[-1][1][f.name],
                     "default": layers[0][1][f.name], "source": source,
                     "meaning": docs.get(f.name, "")})
    return rows


def format_rows(section: str, preset: str, rows: list[dict[str, Any]]) -> str:
    """The table :func:`main` prints."""
    table = [("key", "value", "default", "from", "meaning")]
    table += [(r["key"], repr(r["value"]), repr(r["default"]), r["source"], r["meaning"])
              for r in rows]
    width = [max(len(t[i]) for t in table) for i in range(4)]
    lines = [f"[{section}] preset {preset}; 'from' names what changed a key from its default"]
    for t in table:
        lines.append("  ".join(c.ljust(width[i]) for i, c in enumerate(t[:4])) + "  " + t[4])
    return "\n".join(line.rstrip() for line in lines)


def main(args: argparse.Namespace) -> int:
    """Print the table; returns the exit status."""
    rows = key_rows(args.stage, args.preset, args.config, args.overrides)
    print(format_rows(args.stage, args.preset, rows), file=sys.stdout)
    return 0
