"""ONNX export and onnxruntime inference of the restorer (the design card's inference tests)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper
from restorer_util import random_model, smooth_image

from o2g_warp.errors import InputError
from o2g_warp.export.onnx_export import export_onnx as _export
from o2g_warp.export.onnx_export import read_metadata
from o2g_warp.restorer.runtime import DEFAULT_MODEL, Restorer, blend_weights, tile_grid


@pytest.fixture(scope="module")
def model() -> torch.nn.Module:
    return random_model(seed=3, width=8, enc=(1, 1, 1), mid=1)


@pytest.fixture(scope="module")
def onnx_dynamo(model: torch.nn.Module, tmp_path_factory: pytest.TempPathFactory) -> Path:
    # Only slow-marked tests use it (the dynamo exporter takes 10-60 s here).
    return _export(model, tmp_path_factory.mktemp("dyn") / "r.onnx", exporter="dynamo", align=8)


@pytest.fixture(scope="module")
def onnx_legacy(model: torch.nn.Module, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _export(model, tmp_path_factory.mktemp("leg") / "r.onnx", exporter="legacy", align=8)


@pytest.mark.parametrize("which", [pytest.param("onnx_dynamo", marks=pytest.mark.slow),
                                   "onnx_legacy"])
@pytest.mark.parametrize("shape", [(1, 40, 56), (3, 33, 71), (2, 96, 64)])
def test_torch_vs_onnxruntime(which: str, shape: tuple[int, int, int], model: torch.nn.Module,
                              request: pytest.FixtureRequest) -> None:
    path = request.getfixturevalue(which)
    n, h, w = shape
    x = np.stack([smooth_image(10 + i, h, w) for i in range(n)])
    with torch.no_grad():
        ref = model(torch.from_numpy(x).permute(0, 3, 1, 2)).permute(0, 2, 3, 1).numpy()
    out = Restorer(path, tile=0, threads=1).restore(x)
    assert out.shape == x.shape and out.dtype == np.float32
    assert np.abs(out - ref).max() < 1e-4
    # The net is not the identity: the comparison is not trivially satisfied.
    assert np.abs(ref - x).mean() > 1e-3


@pytest.mark.parametrize("which", [pytest.param("onnx_dynamo", marks=pytest.mark.slow),
                                   "onnx_legacy"])
def test_metadata_and_dynamic_axes(which: str, request: pytest.FixtureRequest) -> None:
    onnx_path: Path = request.getfixturevalue(which)
    meta = read_metadata(onnx_path)
    assert meta["o2g.align"] == "8" and "NCHW" in meta["o2g.contract"]
    proto = onnx.load(str(onnx_path))
    dims = proto.graph.input[0].type.tensor_type.shape.dim
    assert dims[1].dim_value == 3
    assert all(d.dim_param for d in (dims[0], dims[2], dims[3]))
    assert onnx_path.stat().st_size < 5e6
    assert not list(onnx_path.parent.glob("*.data")), "weights must be inside the one file"


def test_same_input_twice_identical(onnx_legacy: Path) -> None:
    x = smooth_image(5, 70, 90)
    r = Restorer(onnx_legacy, tile=0, threads=2)
    a, b = r.restore(x), r.restore(x.copy())
    assert np.array_equal(a, b)
    # A fresh session gives the same bytes too.
    assert np.array_equal(a, Restorer(onnx_legacy, tile=0, threads=2).restore(x))


def test_batching_matches_single(onnx_legacy: Path) -> None:
    x = np.stack([smooth_image(20 + i, 48, 64) for i in range(5)])
    batched = Restorer(onnx_legacy, tile=0, batch=3).restore(x)
    single = np.stack([Restorer(onnx_legacy, tile=0, batch=1).restore(im) for im in x])
    assert np.abs(batched - single).max() < 1e-5


def test_tile_grid_covers_and_aligns() -> None:
    for length in (1, 7, 128, 129, 300, 1000):
        g = tile_grid(length, 128, 32, align=8)
        assert g.padded >= length and g.starts[0] == 0
        assert g.starts[-1] + g.size == g.padded
        assert all(s % 8 == 0 for s in g.starts)
        assert all(b - a <= g.size - 32 for a, b in zip(g.starts, g.starts[1:], strict=False))
        assert len(g.starts) == 1 or g.padded - length < g.size
    w = blend_weights(64, 32, first=False, last=False)
    assert w.min() > 0 and w[0] < 1e-3 and w[32] == 1.0
    assert np.all(blend_weights(64, 32, first=True, last=True) == 1.0)


def test_tiled_matches_untiled_without_seams(onnx_legacy: Path) -> None:
    x = smooth_image(7, 260, 300)
    full = Restorer(onnx_legacy, tile=0).restore(x)
    tiled = Restorer(onnx_legacy, tile=96, overlap=32, batch=4).restore(x)
    assert tiled.shape == x.shape
    inner = (slice(16, -16), slice(16, -16))
    diff = np.abs(tiled - full)[inner]
    assert diff.max() < 0.02 and diff.mean() < 2e-3
    assert np.abs(full - x).mean() > 10 * diff.mean()
    # No seams: across every tile border the step in the tiled output is no larger than in
    # the untiled one (plus a small tolerance).
    gx = tile_grid(300, 96, 32, 8)
    for s in gx.starts[1:]:
        for c in range(s, s + 32):
            step_t = np.abs(tiled[16:-16, c] - tiled[16:-16, c - 1]).max()
            step_f = np.abs(full[16:-16, c] - full[16:-16, c - 1]).max()
            assert step_t <= step_f + 0.01


def test_shipped_model_loads_and_runs() -> None:
    assert DEFAULT_MODEL.is_file(), f"shipped model missing at {DEFAULT_MODEL}"
    assert DEFAULT_MODEL.stat().st_size < 8e6
    meta = read_metadata(DEFAULT_MODEL)
    assert "NCHW" in meta["o2g.contract"] and int(meta["o2g.align"]) >= 1
    r = Restorer()
    x = smooth_image(1, 100, 140)
    y = r.restore(x)
    assert y.shape == x.shape and np.isfinite(y).all() and 0 <= y.min() and y.max() <= 1
    assert np.abs(y - x).max() > 0  # the model does something
    tiled = Restorer(tile=64, overlap=32).restore(x)
    assert np.abs(tiled - y)[16:-16, 16:-16].mean() < 5e-3


def test_missing_model_is_clear(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found") as e:
        Restorer(tmp_path / "nope.onnx")
    assert "nope.onnx" in str(e.value)


def test_corrupt_model_is_clear(tmp_path: Path, onnx_legacy: Path) -> None:
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x07garbage" * 100)
    with pytest.raises(InputError, match="not a loadable ONNX model"):
        Restorer(bad)
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(onnx_legacy.read_bytes()[: onnx_legacy.stat().st_size // 2])
    with pytest.raises(InputError, match="not a loadable ONNX model"):
        Restorer(cut)


def _graph_model(path: Path, inputs: list, outputs: list, nodes: list) -> Path:
    g = helper.make_graph(nodes, "g", inputs, outputs)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, str(path))
    return path


def _vi(name: str, elem: int, shape: list) -> onnx.ValueInfoProto:
    return helper.make_tensor_value_info(name, elem, shape)


@pytest.mark.parametrize("case,match", [
    ("two_inputs", "1 input and 1 output"),
    ("int_input", "expected tensor\\(float\\)"),
    ("rank3", "rank 4"),
    ("four_channels", "4 channels"),
    ("fixed_size", "must be dynamic"),
])
def test_wrong_contract_is_clear(tmp_path: Path, case: str, match: str) -> None:
    dyn = ["N", 3, "H", "W"]
    f = TensorProto.FLOAT
    ident = [helper.make_node("Identity", ["x"], ["y"])]
    specs = {
        "two_inputs": ([_vi("x", f, dyn), _vi("z", f, dyn)], [_vi("y", f, dyn)], ident),
        "int_input": ([_vi("x", TensorProto.INT64, dyn)], [_vi("y", TensorProto.INT64, dyn)],
                      ident),
        "rank3": ([_vi("x", f, [3, "H", "W"])], [_vi("y", f, [3, "H", "W"])], ident),
        "four_channels": ([_vi("x", f, ["N", 4, "H", "W"])], [_vi("y", f, ["N", 4, "H", "W"])],
                          ident),
        "fixed_size": ([_vi("x", f, [1, 3, 64, 64])], [_vi("y", f, [1, 3, 64, 64])], ident),
    }
    path = _graph_model(tmp_path / f"{case}.onnx", *specs[case])
    with pytest.raises(InputError, match=match) as e:
        Restorer(path)
    assert str(path) in str(e.value)


def test_fixed_batch_one_model_runs_batched_views(tmp_path: Path) -> None:
    shape = [1, 3, "H", "W"]
    path = _graph_model(tmp_path / "one.onnx", [_vi("x", TensorProto.FLOAT, shape)],
                        [_vi("y", TensorProto.FLOAT, shape)],
                        [helper.make_node("Identity", ["x"], ["y"])])
    x = np.stack([smooth_image(k, 20, 30) for k in range(3)])
    r = Restorer(path, tile=0, batch=4)
    assert r.batch == 1 and np.array_equal(r.restore(x), x)
    fixed3 = _graph_model(tmp_path / "three.onnx", [_vi("x", TensorProto.FLOAT, [3, 3, "H", "W"])],
                          [_vi("y", TensorProto.FLOAT, [3, 3, "H", "W"])],
                          [helper.make_node("Identity", ["x"], ["y"])])
    with pytest.raises(InputError, match="fixed batch size 3"):
        Restorer(fixed3)


def test_shape_changing_model_is_caught_by_the_probe(tmp_path: Path) -> None:
    pool = helper.make_node("AveragePool", ["x"], ["y"], kernel_shape=[2, 2], strides=[2, 2])
    path = _graph_model(tmp_path / "half.onnx", [_vi("x", TensorProto.FLOAT, ["N", 3, "H", "W"])],
                        [_vi("y", TensorProto.FLOAT, ["N", 3, "h", "w"])], [pool])
    with pytest.raises(InputError, match=r"probe run .* returned float32 \(2, 3, 32, 32\)"):
        Restorer(path, tile=0)


def test_bad_images_are_rejected(onnx_legacy: Path) -> None:
    r = Restorer(onnx_legacy)
    with pytest.raises(ValueError, match="\\(N, H, W, 3\\)"):
        r.restore(np.zeros((8, 8, 4), np.float32))
    with pytest.raises(ValueError, match="float"):
        r.restore(np.zeros((8, 8, 3), np.uint8))
    bad = np.zeros((8, 8, 3), np.float32)
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        r.restore(bad)
    with pytest.raises(ValueError, match="overlap"):
        Restorer(onnx_legacy, tile=32, overlap=32)
