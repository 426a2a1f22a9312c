"""pxr.UsdValidation on our outputs (zero errors) and on deliberately broken stages."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from export_util import city_asset
from pxr import Usd, UsdGeom, UsdShade

from o2g_warp.errors import InputError
from o2g_warp.export.asset import CityAsset
from o2g_warp.export.usd import write_usd, write_usdz
from o2g_warp.export.usd_validate import check_usd, validate_usd


@pytest.mark.parametrize("payloads", [False, True])
def test_our_outputs_have_zero_errors(tmp_path: Path, payloads: bool) -> None:
    asset, vmap = city_asset(tmp_path)
    out = tmp_path / "out" / "city.usdc"
    write_usd(out, asset, payloads=payloads, weld=vmap)
    z = write_usdz(out, tmp_path / "out" / "city.usdz")
    for path in (out, z):
        rep = validate_usd(path)
        assert len(rep.validators) >= 20
        assert "usdGeomValidators:StageMetadataChecker" in rep.validators
        assert "usdUtilsValidators:MissingReferenceValidator" in rep.validators
        assert rep.errors == [], [str(f) for f in rep.errors]
        assert rep.warnings == [], [str(f) for f in rep.warnings]
        assert check_usd(path).ok


def test_untextured_output_validates(tmp_path: Path) -> None:
    m = trimesh.creation.box((3, 3, 3))
    out = tmp_path / "plain.usda"
    write_usd(out, CityAsset(m.vertices, m.faces.astype(np.int32)))
    assert validate_usd(out).ok


def _names(rep) -> set[str]:
    return {f.name for f in rep.errors}


def test_broken_stage_is_reported(tmp_path: Path) -> None:
    """No defaultPrim, no upAxis/metersPerUnit, nested gprims, a binding without the API."""
    path = tmp_path / "broken.usda"
    stage = Usd.Stage.CreateNew(str(path))
    outer = UsdGeom.Mesh.Define(stage, "/A")
    UsdGeom.Mesh.Define(stage, "/A/B")
    mat = UsdShade.Material.Define(stage, "/M")
    rel = outer.GetPrim().CreateRelationship("material:binding")
    rel.SetTargets([mat.GetPath()])
    stage.Save()
    rep = validate_usd(path)
    names = _names(rep)
    assert {"MissingDefaultPrim", "MissingUpAxisMetadata", "MissingMetersPerUnitMetadata",
            "InvalidNestedGprims"} <= names, names
    assert any(f.validator.startswith("usdShadeValidators") for f in rep.errors)
    nested = next(f for f in rep.errors if f.name == "InvalidNestedGprims")
    assert "/A/B" in nested.sites
    with pytest.raises(InputError, match="USD validation failed") as e:
        check_usd(path)
    assert "broken.usda" in str(e.value)


def test_missing_texture_after_write_is_reported(tmp_path: Path) -> None:
    asset, _ = city_asset(tmp_path)
    out = tmp_path / "out" / "city.usda"
    r = write_usd(out, asset)
    assert validate_usd(out).ok
    r.texture.unlink()
    rep = validate_usd(out)
    assert "UnresolvableDependency" in _names(rep)


def test_wrong_attribute_type_is_reported(tmp_path: Path) -> None:
    path = tmp_path / "typed.usda"
    path.write_text("""#usda 1.0
(
    defaultPrim = "R"
    metersPerUnit = 1
    upAxis = "Z"
)

def Xform "R"
{
    def Mesh "M"
    {
        float[] faceVertexCounts = [3]
        int[] faceVertexIndices = [0, 1, 2]
        point3f[] points = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]
    }
}
""")
    rep = validate_usd(path)
    bad = [f for f in rep.errors if f.validator == "usdValidation:AttributeTypeMismatch"]
    assert bad and "faceVertexCounts" in bad[0].message, rep.findings
    assert any(s.endswith("/R/M.faceVertexCounts") for s in bad[0].sites)


def test_unreadable_file(tmp_path: Path) -> None:
    bad = tmp_path / "junk.usda"
    bad.write_text("#usda 1.0\n(\n  this is not usd\n")
    with pytest.raises(InputError, match=r"junk\.usda"):
        validate_usd(bad)
    with pytest.raises(InputError, match="not found"):
        validate_usd(tmp_path / "none.usdc")
