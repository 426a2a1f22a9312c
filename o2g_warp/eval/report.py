"""The evaluation report: Markdown from the metrics, and the same as HTML."""

from __future__ import annotations

import math
from typing import Any


def _fmt(x: Any, nd: int = 3) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) \
        else f"{x:.{nd}f}"


def markdown_report(res: dict[str, Any], figs: list[tuple[str, str]]) -> str:
    """The evaluation report in Markdown.

    Args:
        res: The metrics (``metrics.json``).
        figs: ``(title, relative path)`` of the pictures to show.

    Returns:
        The report text.
    """
    lines = ["# Evaluation report", ""]
    g = res.get("geometry", {})
    if "skipped" in g:
        lines += ["## Geometry", "", f"Skipped: {g['skipped']}", ""]
    else:
        f1 = g["f1_d_tau"]
        lines += ["## Geometry (mesh samples vs GT points)", "",
                  f"Normalisation: the evaluation box mapped to [-1, 1] by its longest "
                  f"half side, {g['normalisation']['scale_m']:.1f} m per unit; d_tau = "
                  f"{f1['d_tau']} units = {f1['tau_m']:.2f} m.", "",
                  "| metric | metres | normalised |", "|---|---|---|",
                  f"| Chamfer (mean of both) | {_fmt(g['chamfer_m'])} | "
                  f"{_fmt(g['chamfer_norm'], 4)} |",
                  f"| accuracy (pred -> GT) | {_fmt(g['accuracy_m'])} | "
                  f"{_fmt(g['accuracy_norm'], 4)} |",
                  f"| completeness (GT -> pred) | {_fmt(g['completeness_m'])} | "
                  f"{_fmt(g['completeness_norm'], 4)} |", "",
                  "| threshold | precision | recall | F1 |", "|---|---|---|---|",
                  f"| d_tau = {f1['d_tau']} ({f1['tau_m']:.2f} m) | {_fmt(f1['precision'])} | "
                  f"{_fmt(f1['recall'])} | {_fmt(f1['f1'])} |"]
        for k, m in g["f1_metric"].items():
            lines.append(f"| {k} | {_fmt(m['precision'])} | {_fmt(m['recall'])} | "
                         f"{_fmt(m['f1'])} |")
        rc = g.get("recall_by_class")
        if rc:
            lines += ["", f"Recall of GT points per class at d_tau ({f1['tau_m']:.2f} m); "
                      "non_25d = bridges, skybridge, overhangs (the 2.5D prior's failure case):",
                      "", "| class | GT points | recall | completeness (m) |", "|---|---|---|---|"]
            for cls, m in rc.items():
                lines.append(f"| {cls} | {m['n']} | {_fmt(m['recall'])} | "
                             f"{_fmt(m['completeness_m'])} |")
        d = g["dsm"]
        lines += ["", "DSM after registration (shift search, median vertical offset, water "
                  "masked):", "",
                  f"MAE {_fmt(d['mae'])} m, RMSE {_fmt(d['rmse'])} m, median |e| "
                  f"{_fmt(d['median_abs'])} m, NMAD {_fmt(d['nmad'])} m, within 1 m "
                  f"{_fmt(d['within_1m'])}, completeness {_fmt(d['completeness'])}, shift "
                  f"{d['shift_m']} m (east, north), vertical offset {_fmt(d['z_offset'])} m.",
                  ""]
        bd = g.get("dsm_breakdown")
        if bd:
            b = bd["buildings"]
            lines += [f"DSM error by class (edge band: within {bd['band_m']:g} m of a building "
                      "outline):", "", "| class | cells | MAE (m) | RMSE (m) | within 1 m | "
                      "share of abs. error |", "|---|---|---|---|---|---|"]
            for cls, m in bd["classes"].items():
                lines.append(f"| {cls} | {m['n']} | {_fmt(m['mae'])} | {_fmt(m['rmse'])} | "
                             f"{_fmt(m['within_1m'])} | {_fmt(m['share_abs'])} |")
            lines += ["", f"Buildings whose roof two training views see: {b['n_eligible']} of "
                      f"{b['n']}; footprint IoU >= {b['iou_ok']}: {b['n_found']}; mean IoU "
                      f"{_fmt(b['mean_iou'])}, worst {_fmt(b['worst_iou'])} (building "
                      f"{b['worst_id']}).", ""]
    dep = res.get("depth", {})
    if dep.get("mesh_mean_mae_m") is not None or dep.get("mvs_mean_mae_m") is not None:
        lines += ["## Depth per training view", "",
                  f"Mean MAE: mesh {_fmt(dep.get('mesh_mean_mae_m'))} m, MVS "
                  f"{_fmt(dep.get('mvs_mean_mae_m'))} m.", ""]
    lines += ["## Novel views (held-out test cameras)", ""]
    for variant, m in res.get("images", {}).items():
        if "skipped" in m:
            lines.append(f"- {variant}: skipped: {m['skipped']}")
        else:
            ff = m.get("full_frame", {})
            lines.append(f"- {variant}: {m['n']} views, PSNR {_fmt(m['mean_psnr'], 2)} dB, "
                         f"SSIM {_fmt(m['mean_ssim'])}"
                         + (f" (full frame: {_fmt(ff.get('mean_psnr'), 2)} dB, "
                            f"{_fmt(ff.get('mean_ssim'))})" if m.get("masked_to_aoi") else "")
                         + (f"; {m['n_excluded']} views excluded" if m.get("n_excluded") else "")
                         + (f"; {m['n_missing']} views missing" if m["n_missing"] else ""))
    if any(m.get("masked_to_aoi") for m in res.get("images", {}).values()):
        lines += ["", "Scores are over the pixels whose ground-truth surface lies inside the "
                  "reconstruction area (geo.json aoi; sky and ground beyond it masked out); "
                  "views that show less than the configured fraction of it are excluded."]
    alts = sorted({a for m in res.get("images", {}).values() for a in m.get("by_altitude", {})})
    if alts:
        lines += ["", "| variant | " + " | ".join(f"PSNR {a} | SSIM {a}" for a in alts) + " |",
                  "|---|" + "---|---|" * len(alts)]
        names = {"refined": "ours (with restoration)", "base": "w/o restoration"}
        for variant, m in res.get("images", {}).items():
            by = m.get("by_altitude", {})
            cells = [f"{_fmt(by.get(a, {}).get('mean_psnr'), 2)} | "
                     f"{_fmt(by.get(a, {}).get('mean_ssim'))}" for a in alts]
            lines.append(f"| {names.get(variant, variant)} | " + " | ".join(cells) + " |")
        lines += ["", "Perceptual proxies (LPIPS weights cannot be had here): GMSD, gradient "
                  "magnitude similarity deviation (lower is better), and multi-scale SSIM "
                  "(higher is better).", "",
                  "| variant | " + " | ".join(f"GMSD {a} | MS-SSIM {a}" for a in alts) + " |",
                  "|---|" + "---|---|" * len(alts)]
        for variant, m in res.get("images", {}).items():
            by = m.get("by_altitude", {})
            cells = [f"{_fmt(by.get(a, {}).get('mean_gmsd'), 4)} | "
                     f"{_fmt(by.get(a, {}).get('mean_ms_ssim'))}" for a in alts]
            lines.append(f"| {names.get(variant, variant)} | " + " | ".join(cells) + " |")
    lines += ["", "LPIPS is not reported: it needs pretrained AlexNet weights, which are not "
              "shipped.", ""]
    pipe = res.get("pipeline", {})
    if pipe:
        lines += ["## Pipeline: time and peak memory per stage", "",
                  "| stage | wall (s) | peak RSS (MiB) | slowest steps |", "|---|---|---|---|"]
        for stage, m in pipe.items():
            steps = sorted(m.get("steps_s", {}).items(), key=lambda kv: -kv[1])[:3]
            lines.append(f"| {stage} | {_fmt(m.get('wall_s'), 1)} | "
                         f"{_fmt(m.get('peak_rss_mb'), 0)} | "
                         + ", ".join(f"{k} {v:.1f} s" for k, v in steps) + " |")
        lines.append("")
    for title, path in figs:
        lines += [f"### {title}", "", f"![{title}]({path})", ""]
    return "\n".join(lines)


def markdown_to_html(md: str, title: str = "Evaluation report") -> str:
    """HTML of the Markdown subset the report uses (headings, tables, lists, images)."""
    import html
    import re

    out = ["<!DOCTYPE html>", f"<html><head><meta charset='utf-8'><title>{html.escape(title)}"
           "</title><style>body{font-family:sans-serif;max-width:70em;margin:2em auto}"
           "table{border-collapse:collapse}td,th{border:1px solid #999;padding:2px 8px}"
           "img{max-width:100%}</style></head><body>"]
    table: list[list[str]] = []
    in_list = False

    def inline(t: str) -> str:
        t = html.escape(t)
        return re.sub(r"`([^`]+)`", r"<code>\1</code>", t)

    def flush() -> None:
        nonlocal table
        if table:
            out.append("<table>")
            for k, row in enumerate(table):
                tag = "th" if k == 0 else "td"
                out.append("<tr>" + "".join(f"<{tag}>{inline(c)}</{tag}>" for c in row)
                           + "</tr>")
            out.append("</table>")
            table = []

    for line in md.splitlines():
        s = line.strip()
        if s.startswith("|"):
            cells = [c.strip() for c in s.strip("|").split("|")]
            if not all(set(c) <= set("-:") for c in cells):
                table.append(cells)
            continue
        flush()
        if in_list and not s.startswith("- "):
            out.append("</ul>")
            in_list = False
        m = re.match(r"!\[(.*)\]\((.*)\)", s)
        if m:
            out.append(f"<p><img alt='{html.escape(m[1])}' src='{html.escape(m[2])}'></p>")
        elif s.startswith("#"):
            level = len(s) - len(s.lstrip("#"))
            out.append(f"<h{level}>{inline(s[level:].strip())}</h{level}>")
        elif s.startswith("- "):
            if not in_list:
                out.append("<ul>")
                in_list = True
            out.append(f"<li>{inline(s[2:])}</li>")
        elif s:
            out.append(f"<p>{inline(s)}</p>")
    flush()
    if in_list:
        out.append("</ul>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"
