"""The whole chain on the tiny ``test`` preset: synth -> mvs -> geometry -> texture -> export
-> eval, then a second run that skips every stage."""

from __future__ import annotations

import json
import subprocess
import sys
import time

from o2g_warp.workspace import Workspace


def test_run_test_preset(tmp_path) -> None:
    ws = Workspace(tmp_path / "ws")
    cmd = [sys.executable, "-m", "o2g_warp.cli", "run", "--out", str(ws.root), "--preset", "test"]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr[-4000:]
    for stage in ("synth", "mvs", "geometry", "texture", "export", "eval"):
        m = json.loads(ws.manifest(stage).read_text())
        assert m["wall_s"] < 60, f"{stage} took {m['wall_s']} s on the test preset"
    assert ws.export_usd("usdc").is_file() and ws.export_glb.is_file()
    metrics = json.loads(ws.eval_metrics.read_text())
    assert metrics
    report = ws.eval_report_md.read_text()
    assert "Pipeline: time and peak memory per stage" in report
    assert "w/o restoration" in report and ws.eval_report_html.is_file()
    assert (ws.eval_figures_dir / "mesh_render.png").is_file()
    assert metrics["images"]["refined"]["n"] > 0 and metrics["images"]["base"]["n"] > 0
    assert "stage" in r.stdout and "peak MiB" in r.stdout
    r2 = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert r2.returncode == 0, r2.stderr[-4000:]
    assert r2.stdout.count("up to date (skipped)") == 6, r2.stdout
    assert wall < 6 * 60
