"""Small tile functions for the engine tests (importable by worker processes)."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp.errors import InputError


def square_tile(inputs: dict[str, Path], params: dict[str, Any], out_dir: Path) -> dict:
    """Square the input array after an optional pause; note start in a signal folder."""
    sig = params.get("signal_dir")
    if sig:
        Path(sig).mkdir(parents=True, exist_ok=True)
        (Path(sig) / f"{params['tile']}.{os.getpid()}").write_text("started")
    a = np.load(inputs["data"])
    if a.size == 0:
        raise InputError(inputs["data"], "empty array in this tile")
    time.sleep(float(params.get("sleep", 0.0)))
    np.save(out_dir / "out.npy", a * a + params["tile"])
    return {"sum": float((a * a).sum())}
