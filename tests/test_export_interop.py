"""Independent checkers on our export files: pxr's ARKit profile, the Khronos glTF validator."""

from __future__ import annotations

from pathlib import Path

import pytest
from export_util import city_asset
from tools_util import arkit_check, arkit_missing, gltf_validate, gltf_validator_missing

from o2g_warp.export.gltf import write_glb
from o2g_warp.export.usd import write_usd, write_usdz


@pytest.mark.skipif(arkit_missing() is not None, reason=str(arkit_missing()))
def test_usdz_passes_the_arkit_profile(tmp_path: Path) -> None:
    asset, _ = city_asset(tmp_path)
    out = tmp_path / "out"
    write_usd(out / "city.usdc", asset, payloads=True, texture_name="texture.png")
    write_usdz(out / "city.usdc", out / "city.usdz")
    r = arkit_check(out / "city.usdz")
    assert r == {"errors": [], "warnings": [], "failed": []}
    # The checker does look: the Z-up package of the same layer fails it.
    write_usdz(out / "city.usdc", out / "city_z.usdz", up_axis="Z")
    failed = arkit_check(out / "city_z.usdz")["failed"]
    assert any("upAxis" in f for f in failed), failed


@pytest.mark.skipif(gltf_validator_missing() is not None, reason=str(gltf_validator_missing()))
@pytest.mark.parametrize("textured", [True, False])
def test_glb_has_no_validator_errors_or_warnings(tmp_path: Path, textured: bool) -> None:
    asset, vmap = city_asset(tmp_path, textured=textured)
    write_glb(tmp_path / "city.glb", asset, weld=vmap)
    r = gltf_validate(tmp_path / "city.glb")
    issues = r["issues"]
    shown = [(m["code"], m.get("pointer"), m["message"]) for m in issues["messages"]]
    assert (issues["numErrors"], issues["numWarnings"], issues["numHints"]) == (0, 0, 0), shown
    assert r["info"]["resources"] and r["info"]["totalVertexCount"] > 0
