"""ONNX writer for the restorer: dynamic batch, height and width; contract in the metadata.

The exported graph takes ``image`` float32 (N, 3, H, W) RGB in [0, 1] and returns
``restored`` of the same shape and range. Metadata properties (``o2g.*``) carry the contract,
the stride alignment the runtime uses for tiling and the network shape.

Exporter: ``torch.onnx.export(..., dynamo=True)`` (the ``torch.export`` path, the supported
one in torch 2.13) is the default; ``"legacy"`` selects the TorchScript exporter, which is
faster to run (well under a second instead of about ten) and gives the same numbers. Both are
tested against PyTorch.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import warnings
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Literal

import onnx
import torch

from o2g_warp.atomic import atomic_path

INPUT_NAME = "image"
OUTPUT_NAME = "restored"
CONTRACT = "input float32 NCHW RGB in [0,1]; output float32 NCHW RGB in [0,1], same shape"
Exporter = Literal["dynamo", "legacy"]


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Silence the exporter's progress prints, warnings and log records."""
    log = logging.getLogger("torch.onnx")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with contextlib.redirect_stdout(io.StringIO()):
                yield
    finally:
        log.setLevel(level)


def export_onnx(model: torch.nn.Module, path: str | os.PathLike[str], *,
                exporter: Exporter = "dynamo", opset: int = 18, align: int = 1,
                metadata: Mapping[str, object] | None = None, channels: int = 3,
                names: tuple[str, str] = (INPUT_NAME, OUTPUT_NAME),
                contract: str = CONTRACT) -> Path:
    """Export a grid-to-grid model to one self-contained ONNX file, atomically.

    Args:
        model: Module mapping (N, channels, H, W) float32 to (N, K, H, W); any H, W (the
            restorer: K = channels = 3).
        path: Target ``.onnx`` path.
        exporter: ``"dynamo"`` or ``"legacy"``.
        opset: ONNX opset version (>= 17).
        align: Tile offsets the model is shift-equivariant for (``2 ** levels`` of a U-Net),
            stored as ``o2g.align``.
        metadata: Extra properties (values are JSON-encoded unless strings).
        channels: Input channels of the example the graph is traced with.
        names: Input and output names.
        contract: The ``o2g.contract`` text.

    Returns:
        The written path.

    Raises:
        ValueError: For an unknown exporter or an opset below 17.
    """
    if exporter not in ("dynamo", "legacy"):
        raise ValueError(f"exporter must be 'dynamo' or 'legacy', got {exporter!r}")
    if opset < 17:
        raise ValueError(f"opset must be >= 17, got {opset}")
    target = Path(path)
    was_training = model.training
    model.eval()
    input_name, output_name = names
    example = torch.rand(1, channels, 64 + 3, 64 + 5, generator=torch.Generator().manual_seed(0))
    try:
        with atomic_path(target) as tmp, _quiet(), torch.no_grad():
            if exporter == "dynamo":
                dims = {0: torch.export.Dim("batch", min=1),
                        2: torch.export.Dim("height", min=2),
                        3: torch.export.Dim("width", min=2)}
                prog = torch.onnx.export(
                    model, (example,), None, dynamo=True, external_data=False,
                    input_names=[input_name], output_names=[output_name],
                    dynamic_shapes=(dims,), opset_version=opset, optimize=True)
                assert prog is not None
                proto = prog.model_proto
            else:
                axes = {0: "batch", 2: "height", 3: "width"}
                torch.onnx.export(
                    model, (example,), str(tmp), dynamo=False, input_names=[input_name],
                    output_names=[output_name], opset_version=opset,
                    dynamic_axes={input_name: axes, output_name: axes})
                proto = onnx.load(str(tmp))
            props = {"o2g.contract": contract, "o2g.align": str(int(align)),
                     "o2g.exporter": exporter}
            for k, v in (metadata or {}).items():
                props[k] = v if isinstance(v, str) else json.dumps(v)
            onnx.helper.set_model_props(proto, props)
            onnx.checker.check_model(proto)
            onnx.save_model(proto, str(tmp))
    finally:
        model.train(was_training)
    return target


def read_metadata(path: str | os.PathLike[str]) -> dict[str, str]:
    """The ``metadata_props`` of an ONNX file (without loading weights into a session)."""
    proto = onnx.load(str(path), load_external_data=False)
    return {p.key: p.value for p in proto.metadata_props}
