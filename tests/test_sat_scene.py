"""The cameras stage end to end: workspace contents, skipping, bad input, GeoTIFF path."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from o2g_warp import colmap_io
from o2g_warp.cli import main as cli_main
from o2g_warp.geo import GeoFrame
from o2g_warp.views import load_views
from o2g_warp.workspace import Workspace

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
JAX = DATA / "jax068"
PLEIADES = DATA / "pleiades_pair"
needs_jax = pytest.mark.skipif(not JAX.is_dir(), reason=f"shared data absent ({JAX})")
needs_pleiades = pytest.mark.skipif(not PLEIADES.is_dir(),
                                    reason=f"shared data absent ({PLEIADES})")
NAMES = ["JAX_068_004_RGB", "JAX_068_011_RGB", "JAX_068_013_RGB"]


def _small_jax(tmp_path: Path) -> Path:
    """Three adjusted JAX cameras (one of them in the test split) with their tie points."""
    rdir = tmp_path / "rpc"
    rdir.mkdir()
    for n in NAMES:
        shutil.copy(JAX / "rpc_ba" / f"{n}.json", rdir)
    shutil.copy(JAX / "rpc_ba" / "pts3d.npy", rdir)
    (tmp_path / "test.txt").write_text("JAX_068_013_RGB.json\n")
    return rdir


@needs_jax
@pytest.mark.shared_data
def test_stage_writes_a_workspace_mvs_can_read(tmp_path: Path) -> None:
    rdir = _small_jax(tmp_path)
    out = tmp_path / "ws"
    args = ["cameras", "--images", str(JAX / "images"), "--rpc", str(rdir), "--out", str(out),
            "--preset", "test", "-q"]
    assert cli_main(args) == 0
    ws = Workspace(out)
    frame = GeoFrame.load(ws.geo_json)
    assert frame.epsg == 32617
    assert frame.z_range == (0.0, 57.0) and frame.alt_m == -27.0
    x0, y0, x1, y1 = frame.aoi
    assert 150 < x1 - x0 < 400 and 150 < y1 - y0 < 400 and abs(x0 + x1) < 10
    cams, pts, cols = colmap_io.read_model(ws.sparse_dir)
    assert [c.name for c in cams] == [f"{n}.png" for n in NAMES]
    from PIL import Image

    for c in cams:
        with Image.open(ws.images_dir / c.name) as im:
            assert im.mode == "RGB" and im.size == (c.width, c.height)
        assert c.fx > 1e5 and c.K[0, 1] == 0
    # Tie points of pts3d.npy, in ENU metres inside the scene volume, seen by the cameras.
    assert len(pts) > 500 and cols.dtype == np.uint8
    assert np.median(pts[:, 2]) > frame.z_range[0] - 5 and np.median(pts[:, 2]) < 40
    uv, z = cams[0].project(pts)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < cams[0].width) & (z > 0)
    assert inside.mean() > 0.3
    views = load_views(ws.views_json)
    assert views["JAX_068_013_RGB.png"].split == "test"
    assert views["JAX_068_004_RGB.png"].split == "train"
    v = views["JAX_068_004_RGB.png"]
    assert v.sun_elevation_deg is not None and v.date is not None and v.date.startswith("20")
    assert 0.25 < v.gsd_m < 0.5 and 0 <= v.extra["off_nadir_deg"] < 60
    assert (ws.gt_test_images_dir / "JAX_068_013_RGB.png").is_file()
    report = json.loads(ws.cameras_report.read_text())
    assert report["fit"]["worst_mean_px"] < 0.05 and report["bundle"] is None
    assert ws.cameras_fit_png.is_file() and len(list(ws.cameras_rpc_dir.glob("*.json"))) == 3
    assert ws.manifest("cameras").is_file()
    # Unchanged inputs and config: skipped (the manifest stays as it was).
    stamp = ws.manifest("cameras").stat().st_mtime_ns
    assert cli_main(args) == 0
    assert ws.manifest("cameras").stat().st_mtime_ns == stamp


@needs_jax
@pytest.mark.shared_data
def test_bad_file_means_nothing_written(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    rdir = _small_jax(tmp_path)
    d = json.loads((rdir / f"{NAMES[1]}.json").read_text())
    d["rpc"]["row_num"] = d["rpc"]["row_num"][:19]
    (rdir / f"{NAMES[1]}.json").write_text(json.dumps(d))
    d = json.loads((rdir / f"{NAMES[2]}.json").read_text())
    d["width"] = 10
    (rdir / f"{NAMES[2]}.json").write_text(json.dumps(d))
    out = tmp_path / "ws"
    rc = cli_main(["cameras", "--images", str(JAX / "images"), "--rpc", str(rdir), "--out",
                   str(out), "--preset", "test", "-q"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "2 bad camera file(s)" in err and "19 coefficients" in err
    assert f"{NAMES[2]}.json" in err and "width 10 disagrees" in err
    assert not (out / "images").exists() and not (out / "sparse").exists()
    assert not (out / "geo.json").exists()


@needs_pleiades
@pytest.mark.shared_data
def test_geotiff_rpc_scene(tmp_path: Path) -> None:
    out = tmp_path / "ws"
    # GeoTIFF vendor RPCs count as raw: bundle adjustment runs ("auto").
    assert cli_main(["cameras", "--images", str(PLEIADES), "--out", str(out), "--preset",
                     "test", "-q"]) == 0
    ws = Workspace(out)
    frame = GeoFrame.load(ws.geo_json)
    assert frame.epsg == 32740  # La Reunion, UTM 40S
    cams, _, _ = colmap_io.read_model(ws.sparse_dir)
    assert [c.name for c in cams] == ["img_01.png", "img_02.png"]
    views = load_views(ws.views_json)
    assert views["img_01.png"].extra["radiometry"]["scaling"] == "percentile"
    report = json.loads(ws.cameras_report.read_text())
    # The RPC height box spans 2.6 km; after a first adjustment the tie points narrow it to
    # the terrain (~2.4-2.5 km), the fit is redone and is then as tight as on JAX.
    assert frame.z_range[1] - frame.z_range[0] < 400
    assert 2000 < frame.alt_m < 2600
    assert report["fit"]["worst_mean_px"] < 0.05
    b = report["bundle"]
    assert b["n_points"] > 200
    assert b["before"]["mean"] > 5 and b["after"]["mean"] < 0.5
    _, pts, _ = colmap_io.read_model(ws.sparse_dir)
    assert len(pts) == b["n_points"]


def test_wants_bundle_auto_rule() -> None:
    from o2g_warp.sat.config import CamerasConfig
    from o2g_warp.sat.io import SatImage
    from o2g_warp.sat.scene import wants_bundle

    def sat(kp: bool) -> SatImage:
        return SatImage("a.png", Path("a.tif"), None, 10, 10, 0.0, 1.0,  # type: ignore[arg-type]
                        keypoints=np.zeros((1, 2)) if kp else None)

    auto = CamerasConfig(bundle="auto")
    assert not wants_bundle(auto, [sat(True), sat(True)])   # adjusted files: keep them
    assert wants_bundle(auto, [sat(True), sat(False)])      # any raw file: adjust
    assert wants_bundle(CamerasConfig(bundle="on"), [sat(True)])
    assert not wants_bundle(CamerasConfig(bundle="off"), [sat(False)])
