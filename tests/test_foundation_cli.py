import subprocess
import sys

import pytest

from o2g_warp.cli import COMMANDS, main


def test_top_level_help() -> None:
    r = subprocess.run([sys.executable, "-m", "o2g_warp.cli", "--help"], capture_output=True,
                       text=True, check=False)
    assert r.returncode == 0
    for name in COMMANDS:
        assert name in r.stdout


@pytest.mark.parametrize("name", list(COMMANDS))
def test_stage_help(name: str, capsys) -> None:
    with pytest.raises(SystemExit) as e:
        main([name, "--help"])
    assert e.value.code == 0
    assert "usage: o2g" in capsys.readouterr().out


def test_error_is_one_line_and_nonzero(tmp_path, capsys) -> None:
    rc = main(["import", "--skyfall", str(tmp_path / "missing"), "--out", str(tmp_path / "ws")])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "transforms_train.json" in err[0]
