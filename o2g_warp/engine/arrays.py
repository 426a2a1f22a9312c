"""Array tasks: run a function of NumPy arrays as engine tasks (inputs and results as .npz).

For per-tile work that is not a whole tile folder (the UV charts of each tile's sub-mesh,
the merge of all tiles): each call's arrays are stored under their content digest, so the
same call is found finished and skipped on a re-run, exactly like a tile.
"""

from __future__ import annotations

import importlib
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp import urls
from o2g_warp.engine.dask_engine import EngineConfig, run_tiles
from o2g_warp.engine.tasks import TileTask, put_input

RESULT = "result.npz"


def array_task(inputs: dict[str, Path], params: dict[str, Any], out_dir: Path) -> dict:
    """Engine task: ``params["func"](**arrays, **params["kwargs"])`` -> ``result.npz``.

    Args:
        inputs: ``arrays``: an ``.npz`` of the keyword arrays.
        params: ``func`` (``"module:function"`` returning a dict of arrays) and ``kwargs``.
        out_dir: Output folder.

    Returns:
        The result's keys and shapes.
    """
    mod, _, fn = str(params["func"]).partition(":")
    func = getattr(importlib.import_module(mod), fn)
    with np.load(inputs["arrays"], allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    result = func(**arrays, **params.get("kwargs", {}))
    with open(out_dir / RESULT, "wb") as f:
        np.savez(f, **result)
    return {k: list(np.shape(v)) for k, v in result.items()}


def map_arrays(func: str, calls: Sequence[dict[str, Any]], ids: Sequence[str],
               work_dir: Path, cfg: EngineConfig, kwargs: dict[str, Any] | None = None,
               desc: str = "tasks") -> list[dict[str, np.ndarray]]:
    """Run ``func`` once per call on the engine and return the results in order.

    Args:
        func: ``"module:function"`` taking the arrays as keywords, returning a dict of arrays.
        calls: Keyword arrays of each call.
        ids: Task id of each call (unique; also the output folder name).
        work_dir: Folder for the content-addressed inputs and the task outputs.
        cfg: Engine settings.
        kwargs: Extra JSON-serialisable keywords for every call.
        desc: Progress-bar label.

    Returns:
        Each call's result arrays.
    """
    work_dir.mkdir(parents=True, exist_ok=True)
    store = urls.path_to_url((work_dir / "inputs").resolve())
    tasks = []
    with tempfile.TemporaryDirectory(dir=work_dir) as tmp:
        for tid, arrays in zip(ids, calls, strict=True):
            p = Path(tmp) / f"{tid}.npz"
            with open(p, "wb") as f:
                np.savez(f, **arrays)  # type: ignore[arg-type]
            url = put_input(p, store)
            tasks.append(TileTask(tid, "o2g_warp.engine.arrays:array_task", {"arrays": url},
                                  {"func": func, "kwargs": kwargs or {}},
                                  urls.path_to_url((work_dir / tid).resolve())))
    run_tiles(tasks, cfg, desc=desc)
    out = []
    for tid in ids:
        with np.load(work_dir / tid / RESULT, allow_pickle=False) as z:
            out.append({k: z[k] for k in z.files})
    return out
