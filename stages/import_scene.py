"""o2g import: bring an existing scene into a workspace.

Sources: a COLMAP model folder plus its images (``--colmap MODEL --images DIR``), or a
Skyfall-GS style scene folder (``--skyfall DIR``: images/, transforms_train.json,
transforms_test.json, points3D.txt, masks/). External point clouds standing in for the MVS
stage are taken by ``o2g mvs --points FILE``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from o2g_warp import logs, scene_io
from o2g_warp.errors import ConfigError

_log = logs.get("import")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``o2g import``."""
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--colmap", type=Path, metavar="MODEL", help="COLMAP model folder")
    src.add_argument("--skyfall", type=Path, metavar="DIR", help="Skyfall-GS scene folder")
    parser.add_argument("--images", type=Path, help="image folder of the COLMAP model")
    parser.add_argument("--out", "-o", type=Path, required=True, help="workspace to create")


def main(args: argparse.Namespace) -> int:
    """Import the scene and print what was written."""
    if args.colmap is not None:
        if args.images is None:
            raise ConfigError("--colmap needs --images DIR")
        ws = scene_io.import_colmap(args.colmap, args.images, args.out)
    else:
        ws = scene_io.import_skyfall(args.skyfall, args.out)
    n = len(list(ws.images_dir.iterdir()))
    _log.info(f"o2g import: workspace {ws.root} with {n} images", extra=logs.SUMMARY)
    return 0
