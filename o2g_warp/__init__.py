"""o2g-warp: satellite images to a watertight, textured city mesh as USD and glTF.

Stages (each reads and writes one scene workspace, see :mod:`o2g_warp.workspace`):
synth, cameras, mvs, geometry, texture, export, eval, plus train-restorer.
"""

from o2g_warp.errors import ConfigError, InputError, O2GError, StageNotBuiltError

__version__ = "0.1.0"

__all__ = ["ConfigError", "InputError", "O2GError", "StageNotBuiltError", "__version__"]
