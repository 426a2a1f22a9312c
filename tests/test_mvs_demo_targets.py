"""The MVS targets on the synthetic ``demo`` city, end to end (slow: about a minute).

    python -m pytest -q -m slow tests/test_mvs_demo_targets.py
"""

from __future__ import annotations

import pytest

from o2g_warp.cli import main as cli
from o2g_warp.mvs.evaluate import evaluate_synthetic
from o2g_warp.workspace import Workspace


@pytest.mark.slow
def test_demo_mvs_meets_its_targets(tmp_path):
    root = str(tmp_path / "ws")
    assert cli(["synth", "--preset", "demo", "--out", root, "-q"]) == 0
    assert cli(["mvs", "-w", root, "--preset", "demo", "-q"]) == 0
    m = evaluate_synthetic(Workspace(root))
    assert m["median_abs_height_err_gsd"] <= 1.0
    assert m["completeness_observed_1m"] >= 0.8
    assert m["completeness_1m"] <= m["completeness_1m_ceiling"]
    assert m["observed_share"] > 0.6
