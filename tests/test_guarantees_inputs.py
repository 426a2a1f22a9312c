"""What the readers and the config refuse: each bad input is built here, each refusal is one
:class:`InputError` or :class:`ConfigError` naming the file or key, before any work."""

from __future__ import annotations

import json
import os
import pickle
import struct
import time
import zlib
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from onnx import TensorProto, helper
from PIL import Image

from o2g_warp import colmap_io, config, limits
from o2g_warp.cameras import PinholeCamera
from o2g_warp.cli import main as cli
from o2g_warp.errors import ConfigError, InputError
from o2g_warp.images import image_size, read_image
from o2g_warp.pointcloud import read_points, write_ply
from o2g_warp.restorer import runtime
from o2g_warp.restorer.config import RestorerConfig
from o2g_warp.restorer.train import load_checkpoint
from o2g_warp.sat.io import read_satnerf_json
from o2g_warp.sat.rpc import N_TERMS

PROPERTY = {"deadline": None, "suppress_health_check": [HealthCheck.function_scoped_fixture]}
"""Hypothesis settings of the reader properties (files go to the test's tmp_path)."""

# Builders ---------------------------------------------------------------------------------


def png_bytes(w: int = 120, h: int = 100, seed: int = 0) -> bytes:
    """A valid RGB PNG with noisy pixels (so that it does not compress to a few bytes)."""
    import io

    a = np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG")
    return buf.getvalue()


def png_header_only(w: int, h: int) -> bytes:
    """A PNG whose header claims ``w`` x ``h`` RGB pixels, with almost no data."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b""))


def las_bytes(tmp: Path, n: int = 40) -> bytes:
    import laspy

    h = laspy.LasHeader(point_format=2, version="1.2")
    h.scales, h.offsets = [0.01] * 3, [0.0] * 3
    las = laspy.LasData(h)
    rng = np.random.default_rng(0)
    las.x, las.y, las.z = rng.uniform(0, 10, n), rng.uniform(0, 10, n), rng.uniform(0, 2, n)
    las.write(tmp / "seed.las")
    return (tmp / "seed.las").read_bytes()


def satnerf_dict(width: object = 64, height: object = 48) -> dict:
    rpc = {k: 1.0 for k in ("row_offset", "row_scale", "col_offset", "col_scale", "lat_offset",
                            "lat_scale", "lon_offset", "lon_scale", "alt_offset", "alt_scale")}
    for k in ("row_num", "row_den", "col_num", "col_den"):
        rpc[k] = [1.0] + [0.0] * (N_TERMS - 1)
    return {"img": "a.png", "width": width, "height": height, "rpc": rpc}


def small_model(tmp: Path) -> Path:
    cams = [PinholeCamera(np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]]), np.eye(3),
                          np.array([i, 0.0, 50.0]), 64, 48, f"v{i}.png") for i in range(2)]
    colmap_io.write_model(tmp / "model", cams, np.random.default_rng(0).normal(size=(6, 3)))
    return tmp / "model"


def onnx_graph(path: Path, nodes: list, inits: list | None = None,
               shape: list | None = None) -> Path:
    shape = shape or ["N", 3, "H", "W"]
    vi = helper.make_tensor_value_info
    g = helper.make_graph(nodes, "g", [vi("x", TensorProto.FLOAT, shape)],
                          [vi("y", TensorProto.FLOAT, shape)], initializer=inits or [])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, str(path))
    return path


# Images -----------------------------------------------------------------------------------


def test_truncated_png_is_refused_not_zero_filled(tmp_path: Path) -> None:
    f = tmp_path / "view.png"
    f.write_bytes(png_bytes()[:3000])
    with pytest.raises(InputError, match="truncated or corrupt image") as e:
        read_image(f)
    assert "view.png" in str(e.value)


def test_import_decodes_every_image(tmp_path: Path) -> None:
    model = small_model(tmp_path)
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    (imgs / "v0.png").write_bytes(png_bytes(64, 48))
    (imgs / "v1.png").write_bytes(png_bytes(64, 48)[:1500])
    with pytest.raises(InputError, match="truncated") as e:
        colmap_io_import(model, imgs, tmp_path / "ws")
    assert "v1.png" in str(e.value) and not (tmp_path / "ws" / "images").exists()


def colmap_io_import(model: Path, imgs: Path, ws: Path) -> None:
    from o2g_warp import scene_io

    scene_io.import_colmap(model, imgs, ws)


def test_png_claiming_30000_squared_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "bomb.png"
    f.write_bytes(png_header_only(30000, 30000))
    for reader in (read_image, image_size):
        with pytest.raises(InputError, match="too many pixels") as e:
            reader(f)
        assert "bomb.png" in str(e.value)


def test_image_beyond_the_machines_memory_is_refused(tmp_path: Path, monkeypatch) -> None:
    f = tmp_path / "big.png"
    f.write_bytes(png_header_only(2000, 1000))
    monkeypatch.setattr(limits, "machine_memory_bytes", lambda: 64 * 1_000_000)
    with pytest.raises(InputError, match=r"2000x1000 pixels, more than the 1000000"):
        read_image(f)
    monkeypatch.setattr(limits, "machine_memory_bytes", lambda: 64 * 3_000_000)
    with pytest.raises(InputError, match="truncated"):  # passes the size check, then decodes
        read_image(f)


@settings(max_examples=60, **PROPERTY)
@given(data=st.binary(max_size=400), cut=st.integers(0, 4000))
def test_image_reader_property(tmp_path: Path, data: bytes, cut: int) -> None:
    f = tmp_path / "x.png"
    valid = png_bytes(40, 30)
    f.write_bytes(valid[:cut] + data)
    try:
        out = read_image(f)
    except InputError as e:
        assert "x.png" in str(e)
    else:
        assert out.shape == (30, 40, 3) and out.dtype == np.float32


# Point clouds -----------------------------------------------------------------------------


def test_ascii_ply_with_faces_reads_like_binary(tmp_path: Path) -> None:
    f = tmp_path / "a.ply"
    f.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty double x\n"
                 "property double y\nproperty double z\nproperty float nx\nproperty float ny\n"
                 "property float nz\nelement face 1\nproperty list uchar int vertex_indices\n"
                 "end_header\n0 0 0 0 0 1\n1.5 0 0 0 0 1\r\n0 2 0.25 0 1 0\n3 0 1 2\n")
    pc = read_points(f)
    assert np.array_equal(pc.xyz, [[0, 0, 0], [1.5, 0, 0], [0, 2, 0.25]])
    assert pc.rgb is None and pc.normals is not None and pc.normals[2, 1] == 1.0
    b = tmp_path / "b.ply"
    write_ply(b, pc)
    assert np.array_equal(read_points(b).xyz, pc.xyz)


@pytest.mark.parametrize("text, match", [
    ("ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\n"
     "property float y\nproperty float z\nend_header\n", "point cloud is empty"),
    ("", "does not start with 'ply'"),
    ("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
     "property float z\nend_header\n1 2 3\n", "does not hold 3 values"),
    ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
     "property float z\nend_header\n1 2 zz\n", "not a number"),
    ("ply\nformat binary_little_endian 1.0\nelement vertex 99999999999999\nproperty float x\n"
     "property float y\nproperty float z\nend_header\n", "more than this machine holds"),
    ("ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\n"
     "property float y\nproperty float z\nend_header\n" + "\0" * 100, "truncated"),
    ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
     "end_header\n1 2\n", "lack x, y or z"),
    ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n", "no 'end_header'"),
])
def test_bad_ply_is_refused(tmp_path: Path, text: str, match: str) -> None:
    f = tmp_path / "c.ply"
    f.write_bytes(text.encode())
    with pytest.raises(InputError, match=match) as e:
        read_points(f)
    assert "c.ply" in str(e.value)


def test_las_with_random_bytes_is_refused_at_once(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    f = tmp_path / "g.las"
    for _ in range(20):
        f.write_bytes(b"LASF" + rng.bytes(400))
        t = time.perf_counter()
        with pytest.raises(InputError, match=r"g\.las"):
            read_points(f)
        assert time.perf_counter() - t < 1.0


def test_las_header_checks(tmp_path: Path) -> None:
    seed = las_bytes(tmp_path)
    good = tmp_path / "ok.las"
    good.write_bytes(seed)
    assert len(read_points(good)) == 40
    cases = {
        "truncated": (seed[:-25], "truncated"),
        "points": (seed[:107] + struct.pack("<I", 10**9) + seed[111:], "claims 1000000000"),
        "vlrs": (seed[:100] + struct.pack("<I", 10**6) + seed[104:], "VLRs"),
        "scale": (seed[:131] + struct.pack("<d", float("nan")) + seed[139:], "scale factors"),
        "format": (seed[:104] + bytes([37]) + seed[105:], "point format"),
    }
    for name, (data, match) in cases.items():
        f = tmp_path / f"{name}.las"
        f.write_bytes(data)
        with pytest.raises(InputError, match=match):
            read_points(f)


@settings(max_examples=80, **PROPERTY)
@given(pos=st.integers(0, 400), data=st.binary(min_size=1, max_size=16))
def test_las_reader_property(tmp_path: Path, pos: int, data: bytes) -> None:
    seed = las_bytes(tmp_path)
    f = tmp_path / "m.las"
    f.write_bytes(seed[:pos] + data + seed[pos + len(data):])
    try:
        pc = read_points(f)
    except InputError as e:
        assert "m.las" in str(e)
    else:
        assert np.all(np.isfinite(pc.xyz)) and len(pc) > 0


@settings(max_examples=80, **PROPERTY)
@given(data=st.binary(max_size=300), n=st.integers(0, 2**40))
def test_ply_reader_property(tmp_path: Path, data: bytes, n: int) -> None:
    f = tmp_path / "h.ply"
    for fmt in ("ascii", "binary_little_endian"):
        f.write_bytes(f"ply\nformat {fmt} 1.0\nelement vertex {n}\nproperty float x\n"
                      "property float y\nproperty float z\nend_header\n".encode() + data)
        try:
            pc = read_points(f)
        except InputError as e:
            assert "h.ply" in str(e)
        else:
            assert len(pc) == n and np.all(np.isfinite(pc.xyz))


# RPC and COLMAP ---------------------------------------------------------------------------


@pytest.mark.parametrize("field, value", [("width", "wide"), ("height", [48]), ("width", 64.5),
                                          ("width", 10**400), ("img", "../a.png")],
                         ids=["word", "list", "fraction", "huge", "path"])
def test_bad_satnerf_fields_are_refused(tmp_path: Path, field: str, value: object) -> None:
    Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(tmp_path / "a.png")
    d = satnerf_dict()
    d[field] = value
    f = tmp_path / "a.json"
    f.write_text(json.dumps(d) if value != 10**400 else json.dumps(d).replace(
        '"width": ' + str(10**400), '"width": 1' + "0" * 400))
    with pytest.raises(InputError) as e:
        read_satnerf_json(f, tmp_path)
    assert "a.json" in str(e.value) and repr(field) in str(e.value)


json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats()
                           | st.text(max_size=8),
                           lambda c: st.lists(c, max_size=4) | st.dictionaries(
                               st.text(max_size=6), c, max_size=4), max_leaves=12)


@settings(max_examples=100, **PROPERTY)
@given(key=st.sampled_from(["width", "height", "img", "min_alt", "max_alt", "sun_elevation",
                            "acquisition_date", "keypoints", "rpc"]), value=json_values)
def test_satnerf_reader_property(tmp_path: Path, key: str, value: object) -> None:
    Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(tmp_path / "a.png")
    d = satnerf_dict()
    d[key] = value
    f = tmp_path / "a.json"
    f.write_text(json.dumps(d))
    try:
        read_satnerf_json(f, tmp_path)
    except InputError as e:
        assert str(tmp_path) in str(e)


def test_corrupt_colmap_binary_is_refused(tmp_path: Path) -> None:
    model = small_model(tmp_path)
    assert len(colmap_io.read_model(model)[0]) == 2
    images = (model / "images.bin").read_bytes()
    end = images.index(b"\0", 8 + 64)
    cases = {
        "images.bin": (images[:end + 1] + struct.pack("<Q", 2**40) + images[end + 9:],
                       "claims 1099511627776 2D points"),
        "cameras.bin": ((model / "cameras.bin").read_bytes()[:12] + struct.pack("<i", 99)
                        + (model / "cameras.bin").read_bytes()[16:], "unknown model id 99"),
        "points3D.bin": ((model / "points3D.bin").read_bytes() + b"\0\0\0", "3 bytes follow"),
    }
    for name, (data, match) in cases.items():
        bad = tmp_path / f"bad_{name}"
        bad.mkdir()
        for f in model.iterdir():
            (bad / f.name).write_bytes(data if f.name == name else f.read_bytes())
        with pytest.raises(InputError, match=match) as e:
            colmap_io.read_model(bad)
        assert name in str(e.value)


# ONNX restorer and training checkpoint ----------------------------------------------------


def test_restorer_needing_one_channel_fails_the_probe(tmp_path: Path) -> None:
    w = helper.make_tensor("w", TensorProto.FLOAT, [3, 1, 1, 1], [1.0, 1.0, 1.0])
    path = onnx_graph(tmp_path / "grey.onnx", [helper.make_node("Conv", ["x", "w"], ["y"])], [w],
                      shape=["N", "C", "H", "W"])
    with pytest.raises(InputError, match="probe run on float32") as e:
        runtime.Restorer(path, tile=0)
    assert "grey.onnx" in str(e.value)


def test_restorer_output_in_0_255_is_refused(tmp_path: Path, monkeypatch) -> None:
    k = helper.make_tensor("k", TensorProto.FLOAT, [], [255.0])
    path = onnx_graph(tmp_path / "u8.onnx", [helper.make_node("Mul", ["x", "k"], ["y"])], [k])
    with pytest.raises(InputError, match="expected RGB in \\[0, 1\\]"):
        runtime.Restorer(path, tile=0)
    # Past the probe, a call whose output leaves RUN_RANGE is refused too, not clipped.
    monkeypatch.setattr(runtime.Restorer, "_probe", lambda self: None)
    r = runtime.Restorer(path, tile=0)
    with pytest.raises(InputError, match="far outside RGB"):
        r.restore(np.full((16, 16, 3), 0.5, np.float32))
    ident = onnx_graph(tmp_path / "id.onnx", [helper.make_node("Identity", ["x"], ["y"])])
    x = np.random.default_rng(0).random((16, 16, 3), dtype=np.float32)
    assert np.array_equal(runtime.Restorer(ident, tile=0).restore(x), x)


def test_texture_stage_refuses_a_bad_restorer_before_the_base_phase(tmp_path: Path,
                                                                    monkeypatch) -> None:
    from o2g_warp.texture import paint, pipeline
    from o2g_warp.texture.config import TextureConfig
    from o2g_warp.workspace import Workspace

    k = helper.make_tensor("k", TensorProto.FLOAT, [], [255.0])
    bad = onnx_graph(tmp_path / "u8.onnx", [helper.make_node("Mul", ["x", "k"], ["y"])], [k])
    reached: list[str] = []
    monkeypatch.setattr(paint, "load_atlas", lambda p: reached.append("load") or None)
    monkeypatch.setattr(pipeline, "load_satellite_views", lambda ws, cfg: ([], []))
    monkeypatch.setattr(paint, "prepare_views", lambda *a, **k: reached.append("work"))
    ws = Workspace(tmp_path / "ws")
    with pytest.raises(InputError, match=r"u8\.onnx"):
        pipeline.run_texture(ws, TextureConfig(restorer_model=str(bad)), progress=False)
    assert reached == ["load"] and not ws.texture_base_image.exists()


class _Marker:
    def __reduce__(self):
        return (os.mkdir, (str(MARKER),))


MARKER = Path("/nonexistent")


def test_crafted_checkpoint_pickle_does_not_run(tmp_path: Path, capsys) -> None:
    global MARKER
    MARKER = tmp_path / "code_ran"
    f = tmp_path / "checkpoint.pt"
    torch.save({"cfg": None, "payload": _Marker()}, f)
    model = torch.nn.Linear(2, 2)
    opt = torch.optim.SGD(model.parameters(), 0.1)
    assert load_checkpoint(f, model, opt, torch.Generator(), RestorerConfig()) is None
    assert not MARKER.exists()
    assert "checkpoint discarded" in capsys.readouterr().err
    with open(f, "wb") as fh:  # a plain pickle, not torch's zip container
        pickle.dump(_Marker(), fh)
    assert load_checkpoint(f, model, opt, torch.Generator(), RestorerConfig()) is None
    assert not MARKER.exists()


# Config values ----------------------------------------------------------------------------


@pytest.mark.parametrize("stage, setting, match", [
    ("geometry", "lr=nan", "geometry.lr: expected a finite number"),
    ("geometry", "k=inf", "geometry.k: expected a finite number"),
    ("geometry", "k=-inf", "geometry.k: expected a finite number"),
    ("texture", "texture_size=1000000000000", "texture: texture_size"),
    ("synth", "sat_width=1000000000", "synth: sat_width"),
    ("geometry", "grid_res=1000000", "geometry: grid_res"),
    ("geometry", "tiles=1000000000000", "geometry: tiles"),
    ("geometry", "seed=100000000000000000000", "does not fit in 64 bits"),
    ("mvs", "geometry.stepz=3", "unknown config key geometry.stepz"),
])
def test_bad_config_values_one_line_nothing_written(tmp_path: Path, capsys, stage: str,
                                                    setting: str, match: str) -> None:
    ws = tmp_path / "ws"
    flag = "--out" if stage == "synth" else "-w"
    t = time.perf_counter()
    assert cli([stage, flag, str(ws), "--preset", "test", "-q", "--set", setting]) == 2
    assert time.perf_counter() - t < 10.0
    err = capsys.readouterr().err.strip()
    assert match in err and err.count("\n") == 0 and "Traceback" not in err
    assert not ws.exists()


def test_memory_bound_follows_the_machine(monkeypatch) -> None:
    monkeypatch.setattr(limits, "machine_memory_bytes", lambda: 2**30)
    # 4 float32 RGB copies of a 4096^2 atlas: 768 MiB fits 1 GiB; 8192^2 (3 GiB) does not.
    assert config.resolve("texture", "test", None, ["texture_size=4096"]).texture_size == 4096
    with pytest.raises(ConfigError, match=r"would need 3 GiB, more than this machine's 1 GiB"):
        config.resolve("texture", "test", None, ["texture_size=8192"])


def test_run_checks_every_stage_before_the_first(tmp_path: Path, capsys) -> None:
    ws = tmp_path / "ws"
    assert cli(["run", "--out", str(ws), "--preset", "test", "--set", "geometry.stepz=3"]) == 2
    err = capsys.readouterr().err
    assert "unknown config key geometry.stepz" in err and "[1/6]" not in err
    assert not ws.exists()
    assert cli(["run", "--out", str(ws), "--preset", "test", "--only", "synth",
                "--set", "texture.lr=nan"]) == 2
    assert "texture.lr" in capsys.readouterr().err and not ws.exists()


def test_colmap_camera_size_and_image_names_are_checked(tmp_path: Path) -> None:
    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    for name, w, h, match in (("../v.png", 64, 48, "relative path inside"),
                              ("v.png", 2_000_000, 2_000_000, "more than this machine")):
        colmap_io.write_model(tmp_path / name.strip("./"), [PinholeCamera(
            K, np.eye(3), np.array([0.0, 0.0, 50.0]), w, h, name)])
        with pytest.raises(InputError, match=match):
            colmap_io.read_model(tmp_path / name.strip("./"))
