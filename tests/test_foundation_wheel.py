"""The built wheel installs everything under the o2g_warp namespace."""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                        "--no-build-isolation", "-w", str(out), str(REPO)],
                       capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stderr[-2000:]
    wheels = list(out.glob("o2g_warp-*.whl"))
    assert len(wheels) == 1
    return wheels[0]


def test_wheel_has_no_generic_top_level(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops <= {"o2g_warp"} | {t for t in tops if t.endswith((".dist-info", ".data"))}
    for generic in ("kernels", "export", "stages"):
        assert generic not in tops
        assert f"o2g_warp/{generic}/__init__.py" in names
    assert "o2g_warp/presets/demo.toml" in names
    assert "o2g_warp/cli.py" in names


def test_wheel_holds_every_source_file(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    mapping = {"o2g_warp": "o2g_warp", "kernels": "o2g_warp/kernels",
               "export": "o2g_warp/export", "stages": "o2g_warp/stages"}
    missing = []
    for src, dst in mapping.items():
        for p in (REPO / src).rglob("*.py"):
            rel = p.relative_to(REPO / src).as_posix()
            if "__pycache__" not in rel and f"{dst}/{rel}" not in names:
                missing.append(f"{src}/{rel}")
    assert not missing, f"not in the wheel: {missing}"
