import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from o2g_warp import atomic, manifest
from o2g_warp.errors import InputError
from o2g_warp.geo import GeoFrame
from o2g_warp.images import read_image
from o2g_warp.pointcloud import PointCloud, read_points, write_ply
from o2g_warp.views import ViewMeta, load_views, save_views


def test_atomic_failure_leaves_nothing(tmp_path) -> None:
    target = tmp_path / "out.json"
    with pytest.raises(RuntimeError), atomic.atomic_path(target) as tmp:
        tmp.write_text("partial")
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    atomic.write_json(target, {"a": np.arange(3)})
    assert json.loads(target.read_text()) == {"a": [0, 1, 2]}


def test_atomic_dir_replaces_whole(tmp_path) -> None:
    d = tmp_path / "d"
    with atomic.atomic_dir(d) as tmp:
        (tmp / "a").write_text("1")
    with pytest.raises(ValueError), atomic.atomic_dir(d) as tmp:
        (tmp / "b").write_text("2")
        raise ValueError
    assert [p.name for p in d.iterdir()] == ["a"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]


def test_point_cloud_round_trip(tmp_path) -> None:
    rng = np.random.default_rng(0)
    pc = PointCloud(rng.normal(size=(100, 3)) * 1e3,
                    rng.integers(0, 256, (100, 3)).astype(np.uint8),
                    rng.normal(size=(100, 3)).astype(np.float32))
    write_ply(tmp_path / "p.ply", pc)
    back = read_points(tmp_path / "p.ply")
    assert np.array_equal(back.xyz, pc.xyz) and np.array_equal(back.rgb, pc.rgb)
    assert np.array_equal(back.normals, pc.normals)


def test_las_read(tmp_path) -> None:
    import laspy

    las = laspy.create(point_format=3, file_version="1.2")
    las.header.scales = [0.01, 0.01, 0.01]
    xyz = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.5]])
    las.x, las.y, las.z = xyz.T
    las.red = np.array([65535, 0])
    las.green = np.array([0, 65535])
    las.blue = np.array([0, 0])
    las.write(tmp_path / "a.las")
    pc = read_points(tmp_path / "a.las")
    assert np.allclose(pc.xyz, xyz)
    assert pc.rgb is not None and pc.rgb[0, 0] == 255 and pc.rgb[1, 1] == 255


def test_point_cloud_errors(tmp_path) -> None:
    with pytest.raises(InputError, match="not found"):
        read_points(tmp_path / "none.ply")
    with pytest.raises(InputError, match="empty"):
        write_ply(tmp_path / "e.ply", PointCloud(np.zeros((0, 3))))
    assert not (tmp_path / "e.ply").exists()
    with pytest.raises(InputError, match="NaN"):
        write_ply(tmp_path / "n.ply", PointCloud(np.array([[0, 0, np.nan]])))
    write_ply(tmp_path / "t.ply", PointCloud(np.ones((50, 3))))
    raw = (tmp_path / "t.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(InputError, match=r"t\.ply"):
        read_points(tmp_path / "t.ply")
    (tmp_path / "x.xyz").write_text("1 2 3")
    with pytest.raises(InputError, match="unsupported"):
        read_points(tmp_path / "x.xyz")


@settings(max_examples=60, deadline=None)
@given(st.binary(max_size=400))
def test_ply_parser_on_garbage(tmp_path_factory, data: bytes) -> None:
    p = tmp_path_factory.mktemp("g") / "g.ply"
    p.write_bytes(b"ply\nformat binary_little_endian 1.0\n" + data)
    try:
        read_points(p)
    except InputError as e:
        assert "g.ply" in str(e)


def test_geo_frame(tmp_path) -> None:
    g = GeoFrame(30.3, -81.7, 5.0, 32617, (-1, -2, 3, 4), (0, 50))
    g.save(tmp_path / "geo.json")
    assert GeoFrame.load(tmp_path / "geo.json") == g
    with pytest.raises(InputError, match="aoi"):
        GeoFrame(aoi=(1, 0, 0, 1)).save(tmp_path / "bad.json")
    assert not (tmp_path / "bad.json").exists()
    (tmp_path / "m.json").write_text('{"lat_deg": 1}')
    with pytest.raises(InputError, match=r"m\.json"):
        GeoFrame.load(tmp_path / "m.json")


def test_views(tmp_path) -> None:
    v = {"a.png": ViewMeta("train", 45.0, 120.0, "2015-01-01", 0.3, {"k": 1})}
    save_views(tmp_path / "v.json", v)
    assert load_views(tmp_path / "v.json") == v
    (tmp_path / "b.json").write_text('{"views": {"a": {"bogus": 1}}}')
    with pytest.raises(InputError, match=r"b\.json"):
        load_views(tmp_path / "b.json")


def test_read_image_depths(tmp_path) -> None:
    from PIL import Image

    Image.fromarray(np.full((4, 5), 65535, np.uint16)).save(tmp_path / "a.png")
    im = read_image(tmp_path / "a.png")
    assert im.shape == (4, 5, 3) and im.dtype == np.float32 and np.allclose(im, 1)
    (tmp_path / "b.png").write_bytes(b"\x89PNG broken")
    with pytest.raises(InputError, match=r"b\.png"):
        read_image(tmp_path / "b.png")


def test_manifest_skip_logic(tmp_path) -> None:
    inp = tmp_path / "in.txt"
    inp.write_text("x")
    out = tmp_path / "stage"
    path = out / "manifest.json"
    rec = manifest.begin("mvs", path, {"a": 1}, [inp], tmp_path)
    with rec.step("work"):
        (out / "result").parent.mkdir(parents=True, exist_ok=True)
        (out / "result").write_text("r")
    rec.write()
    digests = manifest.digest_inputs([inp], tmp_path)
    assert manifest.up_to_date(path, {"a": 1}, digests, [out / "result"])
    assert not manifest.up_to_date(path, {"a": 2}, digests, [out / "result"])
    inp.write_text("y")
    assert not manifest.up_to_date(path, {"a": 1}, manifest.digest_inputs([inp], tmp_path))
    m = manifest.read_manifest(path)
    assert m is not None and "work" in m["steps_s"] and m["versions"]["warp-lang"]
    # A setting added since the run, at its default, keeps the run up to date (also in a
    # nested section); a value other than its default does not.
    inp.write_text("x")
    d = manifest.digest_inputs([inp], tmp_path)
    defaults = {"a": 0, "new": 1.0, "sec": {"b": 0, "added": "z"}}
    assert not manifest.up_to_date(path, {"a": 1, "new": 1.0}, d)
    assert manifest.up_to_date(path, {"a": 1, "new": 1.0}, d, defaults=defaults)
    assert not manifest.up_to_date(path, {"a": 1, "new": 2.0}, d, defaults=defaults)
    assert not manifest.up_to_date(path, {"a": 2, "new": 1.0}, d, defaults=defaults)


def test_manifest_records_the_stage_process_peak_apart_from_its_children(tmp_path) -> None:
    import subprocess
    import sys

    # A child that touches ~200 MiB: its peak is the children's, not the stage process's.
    subprocess.run([sys.executable, "-c", "b = bytearray(200 * 2**20); b[::4096] = b'x' * "
                    "len(b[::4096])"], check=True)
    path = manifest.begin("mvs", tmp_path / "manifest.json", {}, [], tmp_path).write()
    m = manifest.read_manifest(path)
    assert m is not None
    own, children = m["peak_rss_self_mb"], m["peak_rss_children_mb"]
    assert children >= 200 and own > 0
    assert m["peak_rss_mb"] == max(own, children)
    # the manifest rounds to 0.1 MiB; the peak only grows since
    assert manifest.peak_rss_split_mb()[0] >= own - 0.05


@pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="needs /proc (Linux)")
def test_a_spawned_worker_reports_its_own_peak_not_its_parents() -> None:
    """ru_maxrss keeps the high-water mark from before execve, so a worker spawned by a big
    process reads that process's memory; own_peak_rss_mb reads the worker's own."""
    import multiprocessing
    import resource

    big = bytearray(400 * 2**20)
    big[::4096] = b"x" * len(big[::4096])
    parent = manifest.own_peak_rss_mb()
    assert parent >= 400
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        own = pool.apply(manifest.own_peak_rss_mb)
        inherited = pool.apply(resource.getrusage, (resource.RUSAGE_SELF,)).ru_maxrss / 1024
    assert own < parent - 300, (own, parent)
    assert inherited >= parent - 50  # the figure the task records used to carry
    del big


def test_a_new_default_setting_keeps_a_finished_stage_up_to_date(tmp_path) -> None:
    from dataclasses import dataclass

    from o2g_warp.stage_common import should_skip
    from o2g_warp.workspace import Workspace

    @dataclass
    class Old:
        a: int = 1

    @dataclass
    class New:
        a: int = 1
        added: float = 0.5

    ws = Workspace(tmp_path / "ws")
    ws.root.mkdir()
    inp = ws.root / "in.txt"
    inp.write_text("x")
    out = ws.root / "out.txt"
    out.write_text("y")
    rec = manifest.begin("mvs", ws.manifest("mvs"), dict(a=1), [inp], ws.root)
    rec.write()
    assert should_skip(ws, "mvs", Old(), [inp], [out], force=False)
    assert should_skip(ws, "mvs", New(), [inp], [out], force=False)
    assert not should_skip(ws, "mvs", New(added=2.0), [inp], [out], force=False)


def test_atomic_outputs_get_default_permissions(tmp_path) -> None:
    import os

    mask = os.umask(0o022)
    try:
        atomic.write_text(tmp_path / "a.txt", "x")
        with atomic.atomic_dir(tmp_path / "d") as d:
            (d / "f").write_text("y")
    finally:
        os.umask(mask)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "d").stat().st_mode & 0o777 == 0o755
