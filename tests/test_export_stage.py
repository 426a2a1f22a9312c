"""`o2g export` on a workspace: outputs, manifest, skipping, untextured, failures."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from export_util import make_workspace

from o2g_warp import config as cfgmod
from o2g_warp.cli import main as cli
from o2g_warp.errors import ConfigError, InputError
from o2g_warp.export.usd import read_usd
from o2g_warp.export.usd_validate import validate_usd
from o2g_warp.exporting import export_workspace
from o2g_warp.workspace import Workspace


def _run(ws: Path, *extra: str) -> int:
    return cli(["export", "-w", str(ws), "--preset", "test", "-q", *extra])


def test_stage_writes_validated_outputs(tmp_path: Path, capsys) -> None:
    root = make_workspace(tmp_path / "ws")
    ws = Workspace(root)
    assert _run(root) == 0
    for p in (ws.export_usd("usdc"), ws.export_usd("usdz"), ws.export_glb, ws.export_texture,
              ws.export_validation, ws.manifest("export")):
        assert p.is_file(), p
    assert validate_usd(ws.export_usd("usdc")).ok
    data = read_usd(ws.export_usd("usdc"))
    assert sorted(data.tiles) == ["tile_0000", "tile_0001"]
    assert len(data.cameras) == 3
    assert Path(data.texture_files[0]) == ws.export_texture
    m = json.loads(ws.manifest("export").read_text())
    assert m["extra"]["counts"]["n_tiles"] == 2
    assert m["extra"]["validation"]["city.usdc"]["errors"] == []
    assert {"gather", "write_usdc", "write_usdz", "validate", "write_glb"} <= set(m["steps_s"])
    assert "o2g export: 2 tiles" in capsys.readouterr().err
    # Unchanged inputs: skipped; forced: runs again.
    assert _run(root) == 0
    assert "up to date" in capsys.readouterr().err
    assert _run(root, "--force") == 0
    assert "up to date" not in capsys.readouterr().err
    leftovers = [p.name for p in ws.root.iterdir() if p.name.startswith(".")]
    assert leftovers == [".o2g"]  # stage locks only
    assert not any(ws.state_dir.glob("*.unfinished"))
    mask = os.umask(0)
    os.umask(mask)
    assert ws.export_dir.stat().st_mode & 0o777 == 0o777 & ~mask
    assert ws.export_glb.stat().st_mode & 0o777 == 0o666 & ~mask


def test_payload_option_and_usda(tmp_path: Path) -> None:
    root = make_workspace(tmp_path / "ws")
    ws = Workspace(root)
    assert _run(root, "--set", "payloads=true", "--set",
                'formats=["usda", "usdz"]') == 0
    assert ws.export_usd("usda").read_text().startswith("#usda")
    assert sorted(p.name for p in ws.export_tiles_dir.iterdir()) == [
        "tile_0000.usda", "tile_0001.usda"]
    assert not ws.export_glb.exists()
    assert validate_usd(ws.export_usd("usdz")).ok


def test_untextured_mesh_ply(tmp_path: Path, capsys) -> None:
    root = make_workspace(tmp_path / "ws", textured=False, atlas=False)
    ws = Workspace(root)
    assert _run(root) == 0
    assert "untextured" in capsys.readouterr().err
    data = read_usd(ws.export_usd("usdc"))
    assert data.texture_files == []
    (_, faces, st), = data.tiles.values()
    assert st is None and len(faces) == 36
    assert not ws.export_texture.exists()


def test_required_texture_missing_keeps_previous_export(tmp_path: Path) -> None:
    root = make_workspace(tmp_path / "ws")
    ws = Workspace(root)
    assert _run(root) == 0
    before = ws.export_usd("usdc").read_bytes()
    ws.texture_image.unlink()
    cfg = cfgmod.resolve("export", "test", None, ["texture=refined"])
    with pytest.raises(InputError, match="texture file not found") as e:
        export_workspace(ws, cfg)
    assert "texture.png" in str(e.value)
    assert ws.export_usd("usdc").read_bytes() == before
    assert _run(root, "--set", "texture=refined") == 2  # the CLI's one-line error


def test_nan_atlas_fails_without_partial_output(tmp_path: Path) -> None:
    root = make_workspace(tmp_path / "ws")
    ws = Workspace(root)
    with np.load(ws.geometry_atlas) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["vertices"][3] = np.nan
    np.savez(ws.geometry_atlas, **arrays)
    with pytest.raises(InputError, match=r"atlas\.npz.*NaN"):
        export_workspace(ws, cfgmod.resolve("export", "test"))
    assert not ws.export_dir.exists()
    assert [p.name for p in ws.root.iterdir() if p.name.startswith(".")] == []


def test_validation_error_fails_stage(tmp_path: Path, monkeypatch) -> None:
    root = make_workspace(tmp_path / "ws")
    ws = Workspace(root)
    from o2g_warp.export import usd as usd_mod

    real = usd_mod._set_layer_metadata

    def no_up_axis(stage, name, geo):
        real(stage, name, geo)
        stage.ClearMetadata("upAxis")

    monkeypatch.setattr(usd_mod, "_set_layer_metadata", no_up_axis)
    with pytest.raises(InputError, match="MissingUpAxisMetadata"):
        export_workspace(ws, cfgmod.resolve("export", "test"))
    assert not ws.export_dir.exists()


def test_unwritable_workspace(tmp_path: Path) -> None:
    root = make_workspace(tmp_path / "ws")
    ws = Workspace(root)
    ws.export_dir.write_text("a file where the export folder should be")
    with pytest.raises(InputError, match="not a folder"):
        export_workspace(ws, cfgmod.resolve("export", "test"))
    assert ws.export_dir.read_text().startswith("a file")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_workspace(tmp_path: Path) -> None:
    root = make_workspace(tmp_path / "ws")
    ws = Workspace(root)
    root.chmod(0o555)
    try:
        with pytest.raises(InputError, match="not writable"):
            export_workspace(ws, cfgmod.resolve("export", "test"))
    finally:
        root.chmod(0o755)
    assert not ws.export_dir.exists()


def test_no_mesh_is_a_clear_error(tmp_path: Path) -> None:
    ws = Workspace(tmp_path / "empty")
    with pytest.raises(InputError, match="no mesh to export"):
        export_workspace(ws, cfgmod.resolve("export", "test"))


def test_config_checks() -> None:
    with pytest.raises(ConfigError, match="formats"):
        cfgmod.resolve("export", "test", None, ['formats=["fbx"]'])
    with pytest.raises(ConfigError, match="raster_gsd_m"):
        cfgmod.resolve("export", "test", None, ["raster_gsd_m=0"])
    with pytest.raises(ConfigError, match="crease_deg"):
        cfgmod.resolve("export", "test", None, ["crease_deg=200"])
    for preset in cfgmod.presets():
        assert cfgmod.resolve("export", preset).validate is True


def test_interrupted_export_leaves_only_its_log_and_reruns(tmp_path: Path, monkeypatch) -> None:
    root = make_workspace(tmp_path / "ws")
    ws = Workspace(root)
    from o2g_warp.export import gltf

    real = gltf.write_glb

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(gltf, "write_glb", interrupted)
    assert _run(root) == 130
    # Only the stage's log is left, and it says how the run ended.
    assert [p.name for p in ws.export_dir.iterdir()] == ["log.txt"]
    assert "interrupted (SIGINT)" in ws.stage_log("export").read_text(encoding="utf-8")
    assert [p.name for p in ws.root.iterdir() if p.name.startswith(".")] == [".o2g"]
    assert ws.unfinished_marker("export").is_file()  # the interrupted run is on record
    monkeypatch.setattr(gltf, "write_glb", real)
    assert _run(root, "--set", "export.payloads=true") == 0  # dotted form, as o2g run passes
    assert ws.export_glb.is_file() and ws.export_tiles_dir.is_dir()
