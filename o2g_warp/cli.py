"""The ``o2g`` command: one subcommand per stage, each a thin script in ``stages/``.

Errors derived from :class:`o2g_warp.errors.O2GError` are printed as one line and the
process exits with status 2; ``--traceback`` shows the full stack instead.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from o2g_warp import __version__
from o2g_warp.errors import O2GError

COMMANDS: dict[str, tuple[str, str]] = {
    "import": ("import_scene", "bring a COLMAP model or a Skyfall-GS scene into a workspace"),
    "synth": ("synth", "render a procedural city into a workspace (images, cameras, GT)"),
    "cameras": ("cameras", "RPC/pinhole cameras -> local frame, fitted pinholes, COLMAP model"),
    "mvs": ("mvs", "multi-view stereo: per-view depth maps and a fused point cloud"),
    "geometry": ("geometry", "Z-Monotonic SDF per tile with FlexiCubes -> watertight mesh, UVs"),
    "texture": ("texture", "texture by differentiable rendering, refined with the restorer"),
    "export": ("export", "USD stage (usdc/usda/usdz) and glTF/GLB"),
    "eval": ("eval", "metrics against ground truth and a report with pictures"),
    "train-restorer": ("train_restorer", "train the single-step restorer, export to ONNX"),
    "run": ("run", "all stages in order on one workspace"),
}


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="o2g", description="Satellite images to a textured city mesh (USD, glTF).")
    parser.add_argument("--version", action="version", version=f"o2g-warp {__version__}")
    parser.add_argument("--traceback", action="store_true",
                        help="show the full traceback on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module, help_text) in COMMANDS.items():
        mod = importlib.import_module(f"o2g_warp.stages.{module}")
        p = sub.add_parser(name, help=help_text, description=mod.__doc__,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(p)
        p.set_defaults(_module=mod)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``o2g`` console script.

    Args:
        argv: Arguments without the program name (default: ``sys.argv[1:]``).

    Returns:
        The process exit status.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args._module.main(args) or 0)
    except O2GError as e:
        if args.traceback:
            raise
        print(f"o2g {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"o2g {args.command}: interrupted; re-run to continue", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
