"""Workspace integrity: any folder name, no deleting or writing through links out of the
workspace, one writer per stage, no stage reading an unfinished one, clean OS-error exits.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from o2g_warp import atomic, cli, lock, urls
from o2g_warp.geo import GeoFrame
from o2g_warp.pointcloud import PointCloud, write_ply
from o2g_warp.workspace import Workspace

ODD_NAME = "ws dir ü 城市 #%"


# -- the path layer ------------------------------------------------------------------------
_NAME_CHARS = st.characters(blacklist_categories=("Cs",), blacklist_characters="/\x00")


@settings(max_examples=300, deadline=None)
@given(st.lists(st.text(_NAME_CHARS, min_size=1, max_size=12).filter(
    lambda s: s not in (".", "..")), min_size=1, max_size=4))
def test_file_urls_round_trip_any_path(parts: list[str]) -> None:
    path = os.path.join("/", *parts)
    url = urls.path_to_url(path)
    assert url.startswith("file:///") and " " not in url and "#" not in url
    fs, back = urls.url_to_fs(url)
    assert urls.is_local(fs) and back == path
    joined = urls.join_url(url, "a b%#.npz")
    assert urls.url_to_fs(joined)[1] == os.path.join(path, "a b%#.npz")


def test_url_helper_passes_plain_paths_and_other_filesystems_through() -> None:
    fs, p = urls.url_to_fs("/tmp/x%20y")
    assert urls.is_local(fs) and p == "/tmp/x%20y"
    fs, p = urls.url_to_fs("memory://bucket/a b")
    assert not urls.is_local(fs) and p.endswith("bucket/a b")
    assert urls.join_url("memory://b", "x y") == "memory://b/x y"


def _geometry_workspace(root: Path) -> Workspace:
    ws = Workspace(root)
    GeoFrame(aoi=(-20.0, -20.0, 20.0, 20.0), z_range=(-2.0, 15.0)).save(ws.geo_json)
    rng = np.random.default_rng(0)
    xy = rng.uniform(-20, 20, (6000, 2))
    z = np.where((np.abs(xy[:, 0]) < 8) & (np.abs(xy[:, 1]) < 8), 10.0, 1.0)
    write_ply(ws.mvs_points, PointCloud(np.c_[xy, z]))
    return ws


def test_geometry_in_a_folder_with_a_space_writes_into_the_workspace(tmp_path: Path) -> None:
    parent = tmp_path / "p"
    ws = _geometry_workspace(parent / "ws sp")
    argv = ["geometry", "-w", str(ws.root), "--preset", "test", "-q", "--set", "tiles=1",
            "--set", "engine=inline", "--set", "atlas=false"]
    assert cli.main(argv) == 0
    assert sorted(p.name for p in parent.iterdir()) == ["ws sp"]
    tiles = [d for d in ws.geometry_tiles_dir.iterdir() if d.is_dir()]
    assert tiles and all((d / "task.json").is_file() for d in tiles)
    first = ws.geometry_mesh.read_bytes()
    # A changed setting reaches the mesh (the tiles were not written elsewhere).
    assert cli.main([*argv, "--set", "steps=2"]) == 0
    assert ws.geometry_mesh.read_bytes() != first
    assert json.loads(ws.manifest("geometry").read_text())["config"]["steps"] == 2
    assert sorted(p.name for p in parent.iterdir()) == ["ws sp"]


@pytest.mark.slow
def test_test_chain_runs_in_an_odd_folder_name(tmp_path: Path) -> None:
    parent = tmp_path / "outer"
    parent.mkdir()
    root = parent / ODD_NAME
    r = subprocess.run([sys.executable, "-m", "o2g_warp.cli", "run", "--out", str(root),
                        "--preset", "test"], capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    assert [p.name for p in parent.iterdir()] == [ODD_NAME]
    ws = Workspace(root)
    for stage in ("synth", "mvs", "geometry", "texture", "export", "eval"):
        assert ws.manifest(stage).is_file(), stage
    assert ws.export_glb.is_file() and ws.eval_metrics.is_file()
    assert not any(ws.state_dir.glob("*.unfinished"))


# -- links out of the workspace ------------------------------------------------------------
def test_remove_unlinks_a_link_and_keeps_its_target(tmp_path: Path) -> None:
    target = tmp_path / "user"
    target.mkdir()
    (target / "keep.png").write_bytes(b"x")
    link = tmp_path / "link"
    link.symlink_to(target)
    atomic.remove(link)
    assert not os.path.lexists(link) and (target / "keep.png").read_bytes() == b"x"
    tree = tmp_path / "tree"
    tree.mkdir()
    (tree / "inner").symlink_to(target)
    atomic.remove(tree)
    assert not tree.exists() and (target / "keep.png").is_file()
    atomic.remove(tmp_path / "missing")


def test_atomic_dir_replaces_a_link_not_its_target(tmp_path: Path) -> None:
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / "user.txt").write_text("mine")
    out = tmp_path / "ws" / "export"
    out.parent.mkdir()
    out.symlink_to(target)
    for _ in range(2):
        with atomic.atomic_dir(out) as tmp:
            (tmp / "city.glb").write_bytes(b"glb")
    assert out.is_dir() and not out.is_symlink() and (out / "city.glb").is_file()
    assert (target / "user.txt").read_text() == "mine"
    assert sorted(p.name for p in out.parent.iterdir()) == ["export"]


def test_synth_refuses_a_linked_images_folder_and_keeps_its_files(tmp_path: Path,
                                                                   capsys) -> None:
    user = tmp_path / "photos"
    user.mkdir()
    (user / "holiday.png").write_bytes(b"not ours")
    root = tmp_path / "ws"
    root.mkdir()
    (root / "images").symlink_to(user)
    assert cli.main(["synth", "--out", str(root), "--preset", "test", "-q"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "images" in err and "symbolic link" in err
    assert sorted(p.name for p in user.iterdir()) == ["holiday.png"]
    assert (user / "holiday.png").read_bytes() == b"not ours"


def test_a_stage_refuses_its_folder_as_a_link_out_of_the_workspace(tmp_path: Path,
                                                                  capsys) -> None:
    ws = _geometry_workspace(tmp_path / "ws")
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "precious").write_text("x")
    ws.stage_dir("geometry").symlink_to(outside)
    argv = ["geometry", "-w", str(ws.root), "--preset", "test", "-q", "--set", "tiles=1",
            "--set", "engine=inline", "--set", "atlas=false"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "outside the workspace" in err
    assert [p.name for p in outside.iterdir()] == ["precious"]


def test_geometry_replaces_tile_entries_that_are_links(tmp_path: Path) -> None:
    ws = _geometry_workspace(tmp_path / "ws")
    argv = ["geometry", "-w", str(ws.root), "--preset", "test", "-q", "--set", "tiles=1",
            "--set", "engine=inline", "--set", "atlas=false"]
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "precious").write_text("x")
    ws.geometry_tiles_dir.mkdir(parents=True)
    (ws.geometry_tiles_dir / "r0c0").symlink_to(outside)     # the tile's own folder
    (ws.geometry_tiles_dir / "stale").symlink_to(outside)    # a tile of an earlier plan
    assert cli.main(argv) == 0
    assert [p.name for p in outside.iterdir()] == ["precious"]
    entries = list(ws.geometry_tiles_dir.iterdir())
    assert entries and not any(p.is_symlink() for p in entries)


# -- locks and unfinished stages -----------------------------------------------------------
_HOLD = textwrap.dedent("""
    import sys, time
    from o2g_warp import lock
    from o2g_warp.workspace import Workspace
    with lock.stage_lock(Workspace(sys.argv[1]), sys.argv[2]):
        print("held", flush=True)
        time.sleep(120)
""")


def _hold_lock(root: Path, stage: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, "-c", _HOLD, str(root), stage],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_writer_of_a_stage_is_refused_naming_the_holder(tmp_path: Path,
                                                                capsys) -> None:
    ws = _geometry_workspace(tmp_path / "ws")
    argv = ["geometry", "-w", str(ws.root), "--preset", "test", "-q", "--set", "tiles=1",
            "--set", "engine=inline", "--set", "atlas=false"]
    proc = _hold_lock(ws.root, "geometry")
    try:
        assert lock.is_locked(ws, "geometry")
        assert cli.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1
        assert f"pid {proc.pid}" in err and "already running" in err and "since" in err
        assert not ws.geometry_mesh.exists()
    finally:
        proc.kill()
        proc.wait()
    # The killed holder's lock is taken over.
    assert not lock.is_locked(ws, "geometry")
    assert cli.main(argv) == 0 and ws.geometry_mesh.is_file()
    assert json.loads(ws.lock_file("geometry").read_text())["pid"] == os.getpid()


def test_a_stale_lock_file_of_a_dead_process_is_taken_over(tmp_path: Path) -> None:
    ws = _geometry_workspace(tmp_path / "ws")
    ws.state_dir.mkdir()
    ws.lock_file("geometry").write_text(json.dumps({"pid": 999999, "host": "gone",
                                                    "started": "2000-01-01T00:00:00"}))
    argv = ["geometry", "-w", str(ws.root), "--preset", "test", "-q", "--set", "tiles=1",
            "--set", "engine=inline", "--set", "atlas=false"]
    assert cli.main(argv) == 0 and ws.geometry_mesh.is_file()


def test_a_stage_killed_mid_run_is_refused_downstream_until_it_finishes(
        tmp_path: Path, capsys) -> None:
    ws = _geometry_workspace(tmp_path / "ws")
    argv = ["geometry", "-w", str(ws.root), "--preset", "test", "-q", "--set", "tiles=1",
            "--set", "engine=inline", "--set", "atlas=false"]
    assert cli.main(argv) == 0
    capsys.readouterr()
    # What a kill -9 after the start of the work leaves: the marker, no manifest.
    lock.mark_unfinished(ws, "texture")
    ws.stage_dir("texture").mkdir()
    (ws.texture_base_image).write_bytes(b"half")
    assert cli.main(["export", "-w", str(ws.root), "--preset", "test", "-q"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "did not finish" in err and "o2g texture" in err
    assert not ws.export_dir.exists()
    # While the upstream stage runs, the message says so.
    proc = _hold_lock(ws.root, "texture")
    try:
        assert cli.main(["export", "-w", str(ws.root), "--preset", "test", "-q"]) == 2
        assert "running now" in capsys.readouterr().err
    finally:
        proc.kill()
        proc.wait()
    lock.mark_finished(ws, "texture")
    assert not ws.unfinished_marker("texture").exists()


def test_begin_drops_the_old_manifest_and_write_clears_the_marker(tmp_path: Path) -> None:
    from o2g_warp import stage_common
    from o2g_warp.geometry.config import GeometryConfig

    ws = _geometry_workspace(tmp_path / "ws")
    ws.stage_dir("geometry").mkdir()
    ws.manifest("geometry").write_text("{}")
    rec = stage_common.begin(ws, "geometry", GeometryConfig(), [ws.mvs_points])
    assert not ws.manifest("geometry").exists()
    assert json.loads(ws.unfinished_marker("geometry").read_text())["pid"] == os.getpid()
    rec.write()
    assert ws.manifest("geometry").is_file() and not ws.unfinished_marker("geometry").exists()


# -- OS errors -----------------------------------------------------------------------------
def _tmp_leftovers(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if ".tmp" in p.name]


@pytest.mark.parametrize("code", [errno.EROFS, errno.ENOSPC])
def test_os_errors_at_the_write_layer_end_as_one_line(tmp_path: Path, monkeypatch, capsys,
                                                      code: int) -> None:
    ws = _geometry_workspace(tmp_path / "ws")

    def fail(tmp: Path, target: Path) -> None:
        raise OSError(code, os.strerror(code), str(target))

    monkeypatch.setattr(atomic, "_commit", fail)
    argv = ["geometry", "-w", str(ws.root), "--preset", "test", "-q", "--set", "tiles=1",
            "--set", "engine=inline", "--set", "atlas=false"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("o2g geometry: error: ")
    assert str(ws.root) in err and os.strerror(code) in err
    assert not ws.manifest("geometry").exists() and not ws.geometry_mesh.exists()
    assert _tmp_leftovers(ws.root) == []


def test_a_file_where_a_stage_folder_belongs_ends_as_one_line(tmp_path: Path,
                                                             capsys) -> None:
    ws = _geometry_workspace(tmp_path / "ws")
    ws.stage_dir("geometry").write_text("not a folder")
    argv = ["geometry", "-w", str(ws.root), "--preset", "test", "-q", "--set", "tiles=1",
            "--set", "engine=inline"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert f"{ws.stage_dir('geometry')}: is a file where a folder is expected" in err


def test_an_os_error_without_a_guard_names_the_blocking_file(tmp_path: Path) -> None:
    blocker = tmp_path / "a"
    blocker.write_text("x")
    try:
        (blocker / "b" / "c").mkdir(parents=True)
    except OSError as e:
        line = cli.describe_os_error(e)
    assert line == f"{blocker}: is a file where a folder is expected; move it away"
    e2 = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp_path / "x.npz"))
    assert cli.describe_os_error(e2).startswith(f"{tmp_path / 'x.npz'}: ")


def test_sigterm_ends_a_stage_with_one_line_and_no_partial_files(tmp_path: Path) -> None:
    root = tmp_path / "ws"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "o2g_warp.cli", "synth", "--out",
                             str(root), "--preset", "test", "-q"],
                            stderr=subprocess.PIPE, text=True, env=env)
    deadline = time.time() + 120
    while not (root / "images").is_dir() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    if proc.returncode == 0:
        pytest.skip("synth finished before the signal arrived")
    assert proc.returncode == 128 + signal.SIGTERM, err
    lines = [ln for ln in err.splitlines() if ln.strip() and "\r" not in ln
             and not ln.startswith("synth:")]
    assert lines == ["o2g synth: terminated; re-run to continue"], err
    assert "Traceback" not in err
    assert _tmp_leftovers(root) == []
    assert not Workspace(root).manifest("synth").exists()
    assert Workspace(root).unfinished_marker("synth").exists()


@pytest.fixture(scope="module")
def synth_ws(tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    root = tmp_path_factory.mktemp("synth") / "ws"
    assert cli.main(["synth", "--out", str(root), "--preset", "test", "-q"]) == 0
    return Workspace(root)


@pytest.mark.parametrize("stage", ["mvs", "eval"])
def test_a_read_only_workspace_ends_the_stage_as_one_line(synth_ws: Workspace, stage: str,
                                                          monkeypatch, capsys) -> None:
    def fail(tmp: Path, target: Path) -> None:
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(target))

    monkeypatch.setattr(atomic, "_commit", fail)
    capsys.readouterr()
    assert cli.main([stage, "-w", str(synth_ws.root), "--preset", "test", "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"o2g {stage}: error: {synth_ws.root}")
    assert "read-only" in err
    assert not synth_ws.manifest(stage).exists()
    assert _tmp_leftovers(synth_ws.root) == []


# -- the Dask engine -----------------------------------------------------------------------
def test_an_unreachable_scheduler_fails_fast_with_one_line(tmp_path: Path, capsys) -> None:
    ws = _geometry_workspace(tmp_path / "ws")
    t0 = time.perf_counter()
    rc = cli.main(["geometry", "-w", str(ws.root), "--preset", "test", "-q",
                   "--scheduler", "tcp://127.0.0.1:1"])
    assert rc == 2 and time.perf_counter() - t0 < 10
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "tcp://127.0.0.1:1" in err
    assert "no Dask scheduler answers" in err
    assert not ws.stage_dir("geometry").exists()


def test_a_malformed_scheduler_address_is_refused() -> None:
    from o2g_warp.engine.dask_engine import check_scheduler
    from o2g_warp.errors import O2GError

    for bad in ("tcp://nohost", "tcp://:8786", "tcp://h:99999", "h:port"):
        with pytest.raises(O2GError, match="expected tcp://HOST:PORT"):
            check_scheduler(bad)


def test_the_local_cluster_listens_on_loopback_only() -> None:
    from o2g_warp.engine.dask_engine import EngineConfig, client_for

    with client_for(EngineConfig(workers=1)) as client:
        info = client.scheduler_info()  # type: ignore[attr-defined]
        addresses = [info["address"], *info["workers"]]
        assert all(a.startswith("tcp://127.0.0.1:") for a in addresses), addresses
        dashboard = client.cluster.scheduler.http_server  # type: ignore[attr-defined]
        hosts = {s.getsockname()[0] for s in dashboard._sockets.values()}
        assert hosts == {"127.0.0.1"}, hosts


def test_traceback_is_accepted_before_and_after_the_subcommand(tmp_path: Path) -> None:
    from o2g_warp.errors import O2GError

    argv = ["geometry", "-w", str(tmp_path), "--preset", "test", "-q",
            "--scheduler", "tcp://127.0.0.1:1"]
    assert cli.main(argv) == 2
    for full in (["--traceback", *argv], [*argv, "--traceback"]):
        with pytest.raises(O2GError, match="no Dask scheduler answers"):
            cli.main(full)


def _fail_commits(monkeypatch, code: int) -> None:
    def fail(tmp: Path, target: Path) -> None:
        raise OSError(code, os.strerror(code), str(target))

    monkeypatch.setattr(atomic, "_commit", fail)


def test_a_full_disk_in_mvs_ends_as_one_line(synth_ws: Workspace, monkeypatch,
                                             capsys) -> None:
    _fail_commits(monkeypatch, errno.ENOSPC)
    capsys.readouterr()
    assert cli.main(["mvs", "-w", str(synth_ws.root), "--preset", "test", "-q", "--force"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"o2g mvs: error: {synth_ws.root}")
    assert os.strerror(errno.ENOSPC) in err and "free some space" in err
    assert not synth_ws.manifest("mvs").exists() and not synth_ws.mvs_points.exists()
    assert _tmp_leftovers(synth_ws.root) == []


def test_a_read_only_workspace_ends_the_texture_stage_as_one_line(tmp_path: Path,
                                                                  monkeypatch,
                                                                  capsys) -> None:
    root = tmp_path / "ws"
    for argv in (["synth", "--out", str(root)], ["mvs", "-w", str(root)],
                 ["geometry", "-w", str(root), "--set", "engine=inline"]):
        assert cli.main([*argv, "--preset", "test", "-q"]) == 0
    ws = Workspace(root)
    _fail_commits(monkeypatch, errno.EROFS)
    capsys.readouterr()
    assert cli.main(["texture", "-w", str(root), "--preset", "test", "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"o2g texture: error: {root}") and "read-only" in err
    assert not ws.manifest("texture").exists()
    assert _tmp_leftovers(root) == []


@pytest.mark.parametrize("stage", ["mvs", "geometry", "texture", "export", "eval"])
def test_a_stage_on_a_missing_workspace_leaves_no_folder(tmp_path: Path, stage: str,
                                                          capsys) -> None:
    root = tmp_path / "nowhere"
    assert cli.main([stage, "-w", str(root), "--preset", "test", "-q"]) == 2
    assert str(root) in capsys.readouterr().err
    assert not root.exists()
