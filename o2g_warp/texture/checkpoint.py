"""Resume points of the texture stage: an interrupted run continues where it stopped.

At paper size (8192^2 atlas) the texture stage runs for hours, longer than one sitting on a
shared machine. Two kinds of file live in ``texture/partial/`` while the stage runs:

- **phase results** (``base.npz``, ``round<k>.npz``): the texture, gains, biases and losses
  at the end of the base optimisation and of each refinement round;
- **optimiser checkpoints** (``<phase>_ckpt.npz``): the full state inside a phase (texels,
  gains, biases, both Adam moments and step counts, the view-order generator and the views
  still queued in this epoch), written every ``checkpoint_s`` seconds of wall time.

Every file carries a key of what its numbers depend on (config without the thread count,
atlas, satellite images, cameras, restorer); a file with another key is ignored. Resuming
from a checkpoint with the same thread count gives the same texels bit for bit as an
uninterrupted run (tested); with another thread count the gradients of a step are summed
in another order, so the texels agree only to rounding.
The folder is removed when the stage has written its outputs.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from o2g_warp.atomic import load_keyed_npz, save_npz_raw
from o2g_warp.manifest import file_digest

__all__ = ["Checkpoint", "load_phase", "phase_checkpoint", "save_phase", "stage_key"]


def stage_key(config: dict[str, Any], files: list[Path]) -> str:
    """Key of a texture run: the config (minus ``threads`` and ``checkpoint_s``, which do
    not change the numbers) and the content of its input files.
    """
    conf = {k: v for k, v in config.items() if k not in ("threads", "checkpoint_s")}
    blob = {"config": conf, "files": [[p.name, file_digest(p)] for p in files]}
    return hashlib.sha256(json.dumps(blob, sort_keys=True, default=str).encode()).hexdigest()


def phase_checkpoint(folder: Path, phase: str, key: str, every_s: float) -> Checkpoint:
    """The optimiser checkpoint of ``phase`` (``<folder>/<phase>_ckpt.npz``)."""
    return Checkpoint(folder / f"{phase}_ckpt.npz", key, every_s)


def save_phase(folder: Path, phase: str, key: str, texture: np.ndarray, gains: np.ndarray,
               biases: np.ndarray, losses: list[float], info: dict[str, Any]) -> None:
    """Write one finished phase as ``<folder>/<phase>.npz`` (uncompressed: float texels
    compress poorly) and remove its optimiser checkpoint, which it supersedes.

    Args:
        folder: The resume folder (``texture/partial/``).
        phase: ``base`` or ``round<k>``.
        key: :func:`stage_key` of the run.
        texture: (S, S, 3) float32 texels.
        gains: (N, 3) per-image gains.
        biases: (N, 3) per-image biases.
        losses: Loss per step of the phase.
        info: JSON-serialisable extras (step time, round statistics).
    """
    save_npz_raw(folder / f"{phase}.npz", key=np.array(key), texture=texture, gains=gains,
                 biases=biases, losses=np.asarray(losses, np.float64),
                 info=np.array(json.dumps(info, default=float)))
    (folder / f"{phase}_ckpt.npz").unlink(missing_ok=True)


def load_phase(folder: Path, phase: str, key: str) -> dict[str, Any] | None:
    """A phase written by :func:`save_phase` with this key, else None (missing, another
    key, unreadable).
    """
    z = load_keyed_npz(folder / f"{phase}.npz", key)
    if z is None:
        return None
    try:
        return {"texture": z["texture"].astype(np.float32), "gains": z["gains"],
                "biases": z["biases"], "losses": z["losses"].tolist(),
                "info": json.loads(str(z["info"]))}
    except (KeyError, ValueError):
        return None


@dataclass
class Checkpoint:
    """Where and how often :func:`o2g_warp.texture.paint.optimise` saves its state.

    Attributes:
        path: ``.npz`` file of this phase's checkpoint.
        key: Stage key; a file with another key is not resumed from.
        every_s: Wall seconds between saves (0 = after every step).
    """

    path: Path
    key: str
    every_s: float = 600.0

    def save(self, step: int, params: list[torch.Tensor], opt: torch.optim.Optimizer,
             rng: np.random.Generator, order: list[int], losses: list[float],
             elapsed_s: float = 0.0) -> None:
        """Write the state after ``step`` steps (atomically, uncompressed); ``elapsed_s``
        is the phase's wall time so far, over all parts of an interrupted run.
        """
        arrays: dict[str, np.ndarray] = {
            f"param{i}": p.detach().numpy() for i, p in enumerate(params)}
        sd = opt.state_dict()
        for pid, st in sd["state"].items():
            for name, val in st.items():
                arrays[f"opt{pid}_{name}"] = torch.as_tensor(val).detach().numpy()
        meta = {"step": step, "order": [int(i) for i in order], "elapsed_s": float(elapsed_s),
                "rng": rng.bit_generator.state, "groups": sd["param_groups"],
                "state_keys": {str(pid): list(st) for pid, st in sd["state"].items()}}
        save_npz_raw(self.path, key=np.array(self.key), meta=np.array(json.dumps(meta)),
                     losses=np.asarray(losses, np.float64), **arrays)

    def load(self, params: list[torch.Tensor], opt: torch.optim.Optimizer,
             rng: np.random.Generator) -> tuple[int, list[int], list[float], float] | None:
        """Restore the state in place; returns (steps done, queued views, losses, wall
        seconds so far), or None when there is no checkpoint with this key (then nothing is
        changed).
        """
        z = load_keyed_npz(self.path, self.key)
        if z is None:
            return None
        try:
            meta = json.loads(str(z["meta"]))
            values = [z[f"param{i}"] for i in range(len(params))]
            state = {int(pid): {name: torch.from_numpy(z[f"opt{pid}_{name}"])
                                for name in names}
                     for pid, names in meta["state_keys"].items()}
            losses = z["losses"].tolist()
        except (KeyError, ValueError):
            return None
        if any(v.shape != tuple(p.shape) for v, p in zip(values, params, strict=True)):
            return None
        with torch.no_grad():
            for p, v in zip(params, values, strict=True):
                p.copy_(torch.from_numpy(v))
        opt.load_state_dict({"state": state, "param_groups": meta["groups"]})
        rng.bit_generator.state = meta["rng"]
        return (int(meta["step"]), [int(i) for i in meta["order"]], losses,
                float(meta.get("elapsed_s", 0.0)))
