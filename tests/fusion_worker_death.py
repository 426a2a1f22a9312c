"""A tiled-fusion merge task that kills its own worker process the first time it runs tile
(1, 2): the engine must survive the lost worker and give the same cloud
(``tests/test_mvs_tiled_fusion.py``). The marker file (``O2G_TEST_DIE_MARKER``) records the
death, so the retry on a fresh worker runs the real merge."""

from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Any

from o2g_warp.mvs import tiled_fusion


def merge_or_die(inputs: dict[str, Path], params: dict[str, Any], out_dir: Path) -> dict:
    """:func:`o2g_warp.mvs.tiled_fusion.merge_task`, but SIGKILL the worker once on (1, 2)."""
    marker = Path(os.environ["O2G_TEST_DIE_MARKER"])
    if list(params["tile"]) == [1, 2] and not marker.exists():
        marker.write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    return tiled_fusion.merge_task(inputs, params, out_dir)
