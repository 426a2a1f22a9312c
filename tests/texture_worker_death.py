"""A texture tile task that kills its own worker process the first time it runs tile t2's
first refinement round: the engine must survive the lost worker and give the same texture
(``tests/test_texture_tiled.py``). The marker file (``O2G_TEST_DIE_MARKER``) records the
death, so the retry on a fresh worker runs the real task."""

from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Any

from o2g_warp.texture import tiled


def paint_or_die(inputs: dict[str, Path], params: dict[str, Any], out_dir: Path) -> dict:
    """:func:`o2g_warp.texture.tiled.paint_tile`, but SIGKILL the worker once on t2 in
    round 0."""
    marker = Path(os.environ["O2G_TEST_DIE_MARKER"])
    if params["phase"] == "round0" and out_dir.name.startswith("o2g-t2-") \
            and not marker.exists():
        marker.write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    return tiled.paint_tile(inputs, params, out_dir)
