"""A tile function that replays a recorded tile duration (for scheduling-overhead benchmarks)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any


def replay_tile(inputs: dict[str, Path], params: dict[str, Any], out_dir: Path) -> dict:
    """Sleep ``params["seconds"]`` and write a one-line result file.

    Args:
        inputs: Unused (replayed tiles have no inputs).
        params: ``seconds`` (float): the recorded tile duration to replay.
        out_dir: Output folder.

    Returns:
        ``{"seconds": ...}``.
    """
    s = float(params["seconds"])
    time.sleep(s)
    (out_dir / "replayed.txt").write_text(f"{s}\n")
    return {"seconds": s}
