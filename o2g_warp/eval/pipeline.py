"""The eval stage as a library call: every available metric, ``metrics.json`` and the report.

:func:`evaluate` scores what the workspace holds against its ground truth
(:mod:`o2g_warp.eval.geometry`, :mod:`.depth`, :mod:`.images`) and writes
``eval/metrics.json``, ``eval/report.md`` and ``eval/report.html`` with the figures.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from o2g_warp import atomic
from o2g_warp.errors import InputError
from o2g_warp.eval.config import EvalConfig
from o2g_warp.eval.depth import depth_metrics
from o2g_warp.eval.figures import figures, overview_pictures, restorer_views
from o2g_warp.eval.geometry import geometry_metrics, load_meta
from o2g_warp.eval.images import image_metrics
from o2g_warp.eval.report import markdown_report, markdown_to_html
from o2g_warp.workspace import Workspace


def evaluate(ws: Workspace, cfg: EvalConfig) -> dict[str, Any]:
    """Compute all available metrics; write ``eval/metrics.json``, ``report.md`` and
    ``report.html``.

    Args:
        ws: Workspace with ground truth (``o2g synth``).
        cfg: Settings.

    Returns:
        The metrics written to ``metrics.json``.
    """
    geo_arrays = None
    if ws.gt_meta.is_file():
        meta = load_meta(ws)
        res: dict[str, Any] = {"scene": {"preset": meta.get("preset"),
                                         "seed": meta.get("seed"),
                                         "eval_region": meta["eval_region"]}}
        if ws.geometry_mesh.is_file():
            res["geometry"], geo_arrays = geometry_metrics(ws, cfg, meta)
        else:
            res["geometry"] = {"skipped": f"{ws.geometry_mesh} not found (run o2g geometry)"}
        res["depth"] = depth_metrics(ws, geo_arrays["caster"] if geo_arrays else None,
                                     cfg.threads)
    elif ws.gt_test_cameras.is_file():
        # A real scene: held-out views only (no ground-truth geometry).
        res = {"scene": {"real": True},
               "geometry": {"skipped": f"no ground-truth geometry ({ws.gt_meta} absent: a "
                                       "real scene); novel views only"},
               "depth": {}}
    else:
        raise InputError(ws.gt_dir, "no ground truth in this workspace: neither "
                                    "gt/scene.json (o2g synth) nor held-out test views "
                                    "(o2g cameras with a test split)")
    res["images"], shown = image_metrics(ws, cfg)
    res["pipeline"] = pipeline_summary(ws)
    figs = (figures(ws, geo_arrays, shown) + restorer_views(ws, shown)
            + overview_pictures(ws))
    atomic.write_json(ws.eval_metrics, _finite(res))
    md = markdown_report(res, figs)
    atomic.write_text(ws.eval_report_md, md)
    atomic.write_text(ws.eval_report_html, markdown_to_html(md))
    return res


def pipeline_summary(ws: Workspace) -> dict[str, Any]:
    """Wall time, peak memory and step times of every stage that has a manifest."""
    from o2g_warp.manifest import read_manifest
    from o2g_warp.stages_registry import STAGES

    out: dict[str, Any] = {}
    for stage in STAGES:
        if stage == "eval":
            continue
        m = read_manifest(ws.manifest(stage))
        if m is not None:
            out[stage] = {k: m.get(k) for k in ("wall_s", "peak_rss_mb", "steps_s")}
    return out


def _finite(obj: Any) -> Any:
    """Replace non-finite floats by None (strict JSON)."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, float | np.floating) and not math.isfinite(float(obj)):
        return None
    return obj
