"""Stage logs, progress output, --quiet/--verbose and ``o2g config show``."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

from o2g_warp import atomic, cli, logs
from o2g_warp import config as cfgmod
from o2g_warp.workspace import Workspace

STAMP = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d ")


def _runs(log: Path) -> list[list[str]]:
    """The log's lines grouped by run (each group starts with its header)."""
    runs: list[list[str]] = []
    for line in log.read_text(encoding="utf-8").splitlines():
        if " ==== o2g " in line:
            runs.append([])
        runs[-1].append(line)
    return runs


def test_a_stage_appends_its_log_and_the_console_stays_plain(tmp_path: Path, capsys) -> None:
    root = tmp_path / "ws"
    argv = ["synth", "--out", str(root), "--preset", "test"]
    assert cli.main([*argv, "--verbose"]) == 0
    err = capsys.readouterr().err
    assert "o2g synth: " in err and "[synth]" in err
    assert "step render_train:" in err  # --verbose after the subcommand: debug lines
    assert not any(STAMP.match(line) for line in err.splitlines())
    assert "\r" not in err  # stderr is not a terminal under pytest
    assert cli.main(["-q", *argv]) == 0  # up to date; --quiet before the subcommand
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "up to date" in err[0]

    log = Workspace(root).stage_log("synth")
    runs = _runs(log)
    assert len(runs) == 2
    digest = logs.config_digest(cfgmod.to_dict(cfgmod.resolve("synth", "test")))
    for run in runs:
        head = run[0]
        assert STAMP.match(head) and re.search(r"==== o2g (-q )?synth --out", head)
        assert f"| config {digest} |" in head and "| started 20" in head
        assert all(STAMP.match(line) for line in run if not line.startswith(
            tuple("abcdefghijklmnopqrstuvwxyz_")))  # config lines continue a record
    first, second = ("\n".join(r) for r in runs)
    assert "[synth]" in first and "preset = " not in first.split("[synth]")[0]
    assert "synth: test views: 9/9" in first and "step render_train:" in first
    assert re.search(r"INFO +o2g synth: .* satellite views", first)
    assert re.search(r"INFO +finished \(\d+\.\d s\)$", first)
    assert "up to date" in second and re.search(r"INFO +finished", second)


def test_a_failing_stage_leaves_a_log_that_says_so(tmp_path: Path, capsys) -> None:
    root = tmp_path / "ws"
    (root / "mvs").mkdir(parents=True)
    assert cli.main(["mvs", "-w", str(root), "--preset", "test", "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("o2g mvs: error: ")
    text = Workspace(root).stage_log("mvs").read_text(encoding="utf-8")
    assert "==== o2g mvs -w" in text and "ERROR   o2g mvs: error: " in text
    assert re.search(r"ERROR +failed \(exit 2\) \(\d+\.\d s\)\n$", text)
    # A config error in the existing folder is logged too (no digest: none was resolved).
    assert cli.main(["mvs", "-w", str(root), "--preset", "test", "--set", "bogus=1"]) == 2
    last = _runs(Workspace(root).stage_log("mvs"))[-1]
    assert "| config - |" in last[0] and "unknown config key mvs.bogus" in "\n".join(last)
    assert "failed (exit 2)" in last[-1]


def test_a_stage_needing_a_missing_workspace_writes_no_log(tmp_path: Path) -> None:
    ws = Workspace(tmp_path / "none")
    assert cli.main(["mvs", "-w", str(ws.root), "--preset", "test", "-q"]) == 2
    assert not ws.stage_dir("mvs").exists()


@pytest.mark.parametrize("exc, ending", [(KeyboardInterrupt, "interrupted (SIGINT)"),
                                         (cli.Terminated, "terminated (SIGTERM)"),
                                         (RuntimeError, "failed: RuntimeError: boom")])
def test_an_interrupted_or_crashed_stage_says_so_in_its_log(tmp_path: Path, monkeypatch,
                                                           exc: type, ending: str) -> None:
    from o2g_warp.synth import scene

    def broken(*a: object, **k: object) -> None:
        raise exc("boom")

    monkeypatch.setattr(scene, "write_workspace", broken)
    root = tmp_path / "ws"
    argv = ["synth", "--out", str(root), "--preset", "test", "-q"]
    if exc is RuntimeError:
        with pytest.raises(RuntimeError):
            cli.main(argv)
    else:
        assert cli.main(argv) in (130, 143)
    text = Workspace(root).stage_log("synth").read_text(encoding="utf-8")
    assert ending in text
    if exc is RuntimeError:
        assert "Traceback (most recent call last)" in text and "in broken" in text


def test_the_log_moves_with_a_replaced_folder(tmp_path: Path) -> None:
    folder = tmp_path / "export"
    folder.mkdir()
    log = folder / "log.txt"
    log.write_text("before\n")
    (folder / "old.glb").write_bytes(b"x")
    atomic.keep_on_replace(log)
    try:
        with atomic.atomic_dir(folder) as tmp:
            (tmp / "city.glb").write_bytes(b"glb")
    finally:
        atomic.release_on_replace(log)
    assert sorted(p.name for p in folder.iterdir()) == ["city.glb", "log.txt"]
    assert log.read_text() == "before\n"
    with atomic.atomic_dir(folder) as tmp:  # released: not carried any more
        (tmp / "city.glb").write_bytes(b"glb")
    assert sorted(p.name for p in folder.iterdir()) == ["city.glb"]


def test_progress_off_a_terminal_is_plain_lines(capsys) -> None:
    with logs.Console(logs.NORMAL):
        for _ in logs.progress(range(25), desc="work", unit="step"):
            pass
        bar = logs.PlainProgress(total=None, desc="open-ended", every_s=0.0)
        bar.update(3)
        bar.close()
        with logs.progress(total=4, desc="hidden", enabled=False) as quiet_bar:
            quiet_bar.update(4)
    err = capsys.readouterr().err
    assert "\r" not in err
    lines = err.splitlines()
    work = [line for line in lines if line.startswith("work:")]
    assert len(work) == 10  # one line per 10 %
    assert work[0].startswith("work: 3/25 step (12 %)") and work[-1].startswith("work: 25/25")
    assert [line for line in lines if line.startswith("open-ended")] == [
        lines[-1]] and lines[-1].startswith("open-ended: 3 it")
    assert not any(line.startswith("hidden") for line in lines)


def test_progress_on_a_terminal_is_a_bar_and_its_end_is_logged(tmp_path: Path, monkeypatch,
                                                               capsys) -> None:
    monkeypatch.setattr(logs, "_stderr_is_terminal", lambda: True)
    log = tmp_path / "stage" / "log.txt"
    with logs.Console(logs.NORMAL), logs.StageLog(log, "o2g test") as sl:
        sl.start()
        for _ in logs.progress(range(5), desc="bar"):
            pass
    assert "\r" in capsys.readouterr().err  # tqdm's own redraws
    text = log.read_text()
    assert "\r" not in text and re.search(r"INFO +bar: 5/5 it, \d+ s\n", text)


def test_quiet_hides_all_but_errors_and_the_summary(capsys) -> None:
    with logs.Console(logs.QUIET):
        log = logs.get("x")
        log.info("chatter")
        log.warning("a warning")
        log.debug("detail")
        log.info("the summary", extra=logs.SUMMARY)
        log.error("an error")
        for _ in logs.progress(range(3), desc="bar"):
            pass
    assert capsys.readouterr().err.splitlines() == ["the summary", "an error"]


def test_quiet_and_verbose_together_are_refused(capsys) -> None:
    with pytest.raises(SystemExit) as e:
        cli.main(["config", "show", "mvs", "-q", "-v"])
    assert e.value.code == 2
    assert "exclude each other" in capsys.readouterr().err


def test_run_quiet_prints_only_the_summary_table(tmp_path: Path, capfd) -> None:
    root = tmp_path / "ws"
    assert cli.main(["run", "--out", str(root), "--preset", "test", "--only", "synth",
                     "--quiet"]) == 0
    out, err = capfd.readouterr()
    assert err.strip() == ""
    assert re.search(r"^synth +[\d.]+ +\d+ +ran *$", out, re.M)
    text = Workspace(root).stage_log("synth").read_text()
    assert "[synth]" in text and "o2g synth: " in text  # the log keeps what was hidden


def test_config_show_lists_every_key_with_default_source_and_meaning(capsys) -> None:
    assert cli.main(["config", "show", "texture", "--preset", "test",
                     "--set", "sat_steps=7", "-q"]) == 0
    out = capsys.readouterr().out.splitlines()
    rows = {line.split()[0]: line for line in out[2:]}
    keys = [f.name for f in cfgmod.dataclasses.fields(cfgmod.section_class("texture"))]
    assert list(rows) == keys
    assert re.match(r"sat_steps +7 +200 +--set +Optimisation steps of the base texture",
                    rows["sat_steps"])
    assert re.match(r"texture_size +128 +2048 +preset +Side of the square texture atlas",
                    rows["texture_size"])
    assert re.match(r"lr +0\.01 +0\.01 +Adam learning rate", rows["lr"])


@pytest.mark.parametrize("section", list(cfgmod.SECTIONS))
def test_every_config_key_has_a_meaning(section: str) -> None:
    cls = cfgmod.section_class(section)
    docs = cfgmod.attribute_docs(cls)
    for f in cfgmod.dataclasses.fields(cls):
        assert docs.get(f.name), f"{section}.{f.name} has no line in the Attributes section"
        assert "\n" not in docs[f.name]


def test_config_show_of_an_unknown_stage_is_one_line(capsys) -> None:
    assert cli.main(["config", "show", "nonsense"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown config section 'nonsense'" in err[0]


def test_first_sentence_keeps_abbreviations() -> None:
    assert cfgmod._first_sentence("Foo, e.g. bar. Second one.") == "Foo, e.g. bar."
    assert cfgmod._first_sentence("No end") == "No end"
    assert sys.modules["o2g_warp.config"] is cfgmod


def test_warnings_reach_the_console_unchanged_and_the_log(tmp_path: Path, capsys) -> None:
    import warnings

    log = tmp_path / "stage" / "log.txt"
    with logs.Console(logs.NORMAL), logs.StageLog(log, "o2g test") as sl:
        sl.start()
        warnings.warn("careful", UserWarning, stacklevel=1)
    err = capsys.readouterr().err
    assert re.fullmatch(r"\S+:\d+: UserWarning: careful\n(  .*\n)?", err)
    text = log.read_text()
    assert re.search(r"WARNING +\S+:\d+: UserWarning: careful\n", text)
    assert "\n\n" not in text
