"""Run an ONNX restorer with onnxruntime on the CPU: contract checks, tiling, batching.

Any ONNX model with the restorer contract can be used (a larger restorer trained
elsewhere): one input and one output, both float32 (N, 3, H, W) RGB in [0, 1], same shape. The
contract is checked when a model is opened: the declared types and shapes, then a probe
run on a small colour ramp whose output must keep the shape and stay in [0, 1] (within
:data:`PROBE_RANGE`), so that a model that breaks it fails before any work is done.
Large images are cut into overlapping tiles whose outputs are blended with weights that
vanish near tile edges (where zero padding inside the network differs from the whole-image
result) and ramp up linearly across the middle of each overlap, so no seam appears.
Tile offsets are multiples of the model's stride alignment (``o2g.align`` in the ONNX
metadata, 2 ** levels of our U-Net), which keeps strided layers on the same grid as an
untiled run.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from o2g_warp.errors import InputError

if TYPE_CHECKING:
    from onnxruntime import InferenceSession

DEFAULT_MODEL: Path = Path(__file__).resolve().parents[1] / "models" / "restorer.onnx"
"""The shipped restorer (see ``o2g_warp/models/MODEL_CARD.md``)."""

_DEFAULT_ALIGN = 16

PROBE_RANGE = (-0.1, 1.1)
"""Output range the probe run must stay in (RGB in [0, 1] plus a small overshoot)."""

RUN_RANGE = (-0.5, 1.5)
"""Output range every later call must stay in; smaller overshoots are clipped to [0, 1]."""


@dataclass(frozen=True)
class TileGrid:
    """Tile layout along one axis of a (padded) image.

    Attributes:
        starts: Start offset of each tile (pixels).
        size: Tile length (pixels); all tiles have the same length.
        padded: Length of the padded axis the tiles cover exactly.
    """

    starts: tuple[int, ...]
    size: int
    padded: int


def tile_grid(length: int, tile: int, overlap: int, align: int = 1) -> TileGrid:
    """Tiles of one length covering an axis, overlapping by at least ``overlap``.

    Offsets are multiples of ``align``; the axis is padded at its end (``padded >= length``)
    so that every tile has the same size and they can run in one batch.

    Args:
        length: Axis length (pixels), >= 1.
        tile: Tile length; an axis no longer than ``tile`` is one tile of ``length``.
        overlap: Minimum overlap of neighbouring tiles, < ``tile``.
        align: Offset granularity.

    Returns:
        The layout.
    """
    if length <= tile:
        return TileGrid((0,), length, length)
    stride = ((tile - overlap) // align) * align
    if stride <= 0:
        raise ValueError(f"tile {tile} - overlap {overlap} leaves no stride at alignment {align}")
    n = 1 + -(-(length - tile) // stride)
    starts = tuple(i * stride for i in range(n))
    return TileGrid(starts, tile, starts[-1] + tile)


def blend_weights(size: int, overlap: int, first: bool, last: bool) -> np.ndarray:
    """1D blending weight of one tile.

    Zero over the outer quarter of the overlap, a linear ramp over its middle half, one
    inside; no taper on a side that is an image border.

    Args:
        size: Tile length.
        overlap: Overlap between tiles.
        first: The tile starts at the image border.
        last: The tile ends at the image border.

    Returns:
        (size,) float64 weights in [1e-6, 1].
    """
    i = np.arange(size, dtype=np.float64) + 0.5
    w = np.ones(size)
    if overlap > 0:
        margin, ramp = overlap / 4.0, max(overlap / 2.0, 1.0)
        if not first:
            w = np.minimum(w, np.clip((i - margin) / ramp, 0.0, 1.0))
        if not last:
            w = np.minimum(w, np.clip((size - i - margin) / ramp, 0.0, 1.0))
    return np.maximum(w, 1e-6)


def cpu_session(model_path: Path, threads: int) -> InferenceSession:
    """An onnxruntime CPU session that runs ops one after another on ``threads`` threads.

    Raises:
        InputError: The file is not a loadable ONNX model (names it and the first line of
            onnxruntime's message).
    """
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    # No busy-waiting between ops: the pipeline shares the cores with Warp launches.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(str(model_path), so, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own pybind exception types
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(model_path, f"not a loadable ONNX model ({first[:300]})") from e


class Restorer:
    """An onnxruntime CPU session for a restorer model.

    Args:
        model_path: ONNX file; ``None`` = :data:`DEFAULT_MODEL`.
        tile: Tile size (pixels) for images larger than that; 0 disables tiling.
        overlap: Overlap between neighbouring tiles (pixels).
        threads: onnxruntime intra-op threads.
        batch: Tiles or views evaluated per network call.

    Raises:
        InputError: Missing or unreadable file, or a model that breaks the contract.
        ValueError: Bad tile, overlap, threads or batch values.
    """

    def __init__(self, model_path: str | Path | None = None, tile: int = 512,
                 overlap: int = 32, threads: int = 2, batch: int = 4) -> None:
        if tile < 0 or overlap < 0 or (tile and overlap >= tile):
            raise ValueError(f"need 0 <= overlap < tile, got tile={tile}, overlap={overlap}")
        if threads < 1 or batch < 1:
            raise ValueError(f"threads and batch must be >= 1, got {threads}, {batch}")
        self.model_path = Path(DEFAULT_MODEL if model_path is None else model_path)
        self.tile, self.overlap, self.threads, self.batch = tile, overlap, threads, batch
        if not self.model_path.is_file():
            hint = (" (the shipped model; run `o2g train-restorer` to rebuild it)"
                    if self.model_path == DEFAULT_MODEL else "")
            raise InputError(self.model_path, f"restorer model file not found{hint}")
        self.session = cpu_session(self.model_path, threads)
        try:
            self._check_contract()
            meta = self.session.get_modelmeta().custom_metadata_map
        except UnicodeDecodeError:
            raise InputError(self.model_path, "not a loadable ONNX model (names or metadata "
                                              "that are not UTF-8)") from None
        try:
            self.align = max(1, int(meta.get("o2g.align", _DEFAULT_ALIGN)))
        except ValueError:
            self.align = _DEFAULT_ALIGN
        self.metadata: dict[str, str] = dict(meta)
        self._probe()

    def _probe(self) -> None:
        """Run the model once on a colour ramp; refuse a failure, another shape or range."""
        side = self.align * max(1, -(-64 // self.align))
        n = min(self.batch, 2)
        ramp = np.linspace(0.0, 1.0, n * 3 * side * side, dtype=np.float32)
        x = ramp.reshape(n, 3, side, side)
        try:
            y = self.session.run(None, {self.input_name: x})[0]
        except Exception as e:  # onnxruntime raises its own pybind exception types
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise InputError(self.model_path, f"restorer contract: a probe run on float32 "
                                              f"{x.shape} failed ({first[:300]})") from e
        y = np.asarray(y)
        if y.shape != x.shape or y.dtype != np.float32:
            raise InputError(self.model_path, f"restorer contract: the probe run on float32 "
                                              f"{x.shape} returned {y.dtype} {y.shape}")
        lo, hi = PROBE_RANGE
        if not np.all(np.isfinite(y)) or y.min() < lo or y.max() > hi:
            raise InputError(self.model_path, f"restorer contract: the probe run returned "
                                              f"values in [{np.nanmin(y):.3g}, "
                                              f"{np.nanmax(y):.3g}], expected RGB in [0, 1] "
                                              "(an output in 0-255 must be divided by 255 in "
                                              "the graph)")

    def _check_contract(self) -> None:
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if len(inputs) != 1 or len(outputs) != 1:
            raise InputError(self.model_path, f"restorer contract: expected 1 input and 1 output, "
                                              f"got {len(inputs)} and {len(outputs)}")
        for kind, arg in (("input", inputs[0]), ("output", outputs[0])):
            if arg.type != "tensor(float)":
                raise InputError(self.model_path, f"restorer contract: {kind} {arg.name!r} is "
                                                  f"{arg.type}, expected tensor(float) (float32)")
            shape = arg.shape
            if len(shape) != 4:
                raise InputError(self.model_path, f"restorer contract: {kind} {arg.name!r} has "
                                                  f"shape {shape}, expected rank 4 (N, 3, H, W)")
            if isinstance(shape[1], int) and shape[1] != 3:
                raise InputError(self.model_path, f"restorer contract: {kind} {arg.name!r} has "
                                                  f"{shape[1]} channels, expected 3 (RGB)")
            for ax in (2, 3):
                if isinstance(shape[ax], int):
                    raise InputError(self.model_path, f"restorer contract: {kind} {arg.name!r} "
                                                      f"has fixed size {shape}; height and width "
                                                      "must be dynamic")
        self.input_name = inputs[0].name
        n0 = inputs[0].shape[0]
        if isinstance(n0, int):  # a model exported for one view at a time still works
            if n0 != 1:
                raise InputError(self.model_path, f"restorer contract: fixed batch size {n0}; "
                                                  "the batch axis must be dynamic or 1")
            self.batch = 1

    # Evaluation ----------------------------------------------------------------------------
    def run_nchw(self, x: np.ndarray) -> np.ndarray:
        """One network call per chunk of :attr:`batch` images, no tiling.

        Args:
            x: (N, 3, H, W) float32 in [0, 1].

        Returns:
            (N, 3, H, W) float32.

        Raises:
            InputError: When the model returns another shape, non-finite values or values
                outside :data:`RUN_RANGE`.
        """
        out = np.empty_like(x)
        for i in range(0, x.shape[0], self.batch):
            chunk = np.ascontiguousarray(x[i:i + self.batch])
            y = self.session.run(None, {self.input_name: chunk})[0]
            if y.shape != chunk.shape:
                raise InputError(self.model_path, f"restorer contract: output shape {y.shape} "
                                                  f"differs from input shape {chunk.shape}")
            out[i:i + self.batch] = y
        if not np.all(np.isfinite(out)):
            raise InputError(self.model_path, "restorer returned NaN or Inf")
        lo, hi = RUN_RANGE
        if out.size and (out.min() < lo or out.max() > hi):
            raise InputError(self.model_path, f"restorer returned values in "
                                              f"[{out.min():.3g}, {out.max():.3g}], far "
                                              "outside RGB in [0, 1]")
        return out

    def restore(self, images: np.ndarray) -> np.ndarray:
        """Restore views.

        Args:
            images: (N, H, W, 3) or (H, W, 3) float RGB in [0, 1] (values outside are
                clipped).

        Returns:
            float32 array of the input's shape, RGB in [0, 1].

        Raises:
            ValueError: Wrong shape or non-finite values.
        """
        arr = np.asarray(images)
        single = arr.ndim == 3
        if single:
            arr = arr[None]
        if arr.ndim != 4 or arr.shape[-1] != 3 or arr.shape[1] < 1 or arr.shape[2] < 1:
            raise ValueError(f"images must be (N, H, W, 3) or (H, W, 3), got {np.shape(images)}")
        if arr.dtype.kind != "f":
            raise ValueError(f"images must be float in [0, 1], got dtype {arr.dtype}")
        if not np.all(np.isfinite(arr)):
            raise ValueError("images contain NaN or Inf")
        x = np.clip(arr.astype(np.float32), 0.0, 1.0).transpose(0, 3, 1, 2)
        h, w = x.shape[2:]
        if self.tile == 0 or (h <= self.tile and w <= self.tile):
            y = self.run_nchw(np.ascontiguousarray(x))
        else:
            y = self._tiled(x)
        out = np.clip(y, 0.0, 1.0).transpose(0, 2, 3, 1)
        out = np.ascontiguousarray(out, dtype=np.float32)
        return out[0] if single else out

    def _tiled(self, x: np.ndarray) -> np.ndarray:
        n, _, h, w = x.shape
        gy = tile_grid(h, self.tile, self.overlap, self.align)
        gx = tile_grid(w, self.tile, self.overlap, self.align)
        pad = ((0, 0), (0, 0), (0, gy.padded - h), (0, gx.padded - w))
        xp = np.pad(x, pad, mode="reflect" if min(h, w) > 1 else "edge")
        wy = [blend_weights(gy.size, self.overlap, i == 0, i == len(gy.starts) - 1)
              for i in range(len(gy.starts))]
        wx = [blend_weights(gx.size, self.overlap, j == 0, j == len(gx.starts) - 1)
              for j in range(len(gx.starts))]
        acc = np.zeros(xp.shape, np.float64)
        wsum = np.zeros(xp.shape[2:], np.float64)
        jobs = [(b, i, j) for b in range(n) for i in range(len(gy.starts))
                for j in range(len(gx.starts))]
        for k in range(0, len(jobs), self.batch):
            chunk = jobs[k:k + self.batch]
            tiles = np.stack([xp[b, :, gy.starts[i]:gy.starts[i] + gy.size,
                                 gx.starts[j]:gx.starts[j] + gx.size] for b, i, j in chunk])
            res = self.run_nchw(tiles)
            for (b, i, j), r in zip(chunk, res, strict=True):
                wt = np.outer(wy[i], wx[j])
                ys, xs = gy.starts[i], gx.starts[j]
                acc[b, :, ys:ys + gy.size, xs:xs + gx.size] += r * wt
                if b == 0:
                    wsum[ys:ys + gy.size, xs:xs + gx.size] += wt
        out = acc / wsum
        return out[:, :, :h, :w].astype(np.float32)
