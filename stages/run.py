"""o2g run: every stage in order on one workspace, then a summary table.

Synthetic scene (default): synth -> mvs -> geometry -> texture -> export -> eval.
Real scene (``--real DIR`` with ``images/`` and ``rpc_ba/`` or ``rpc_raw/``, as DFC2019
JAX_068): cameras -> mvs -> geometry -> texture -> export -> eval
(:func:`o2g_warp.stages_registry.chain`).
Each stage runs in its own process (so its manifest records its own peak memory), writes
its own ``WS/<stage>/log.txt`` (with the resolved config, which the console does not show
here) and is skipped when its inputs and config are unchanged. ``--quiet`` leaves errors
and the summary table; ``--verbose`` passes on to every stage. Overrides address a stage's table:
``--set geometry.steps=200``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from o2g_warp import config as cfgmod
from o2g_warp import logs, stage_common
from o2g_warp.errors import ConfigError, O2GError
from o2g_warp.stages_registry import SECTIONS, SOURCES, chain
from o2g_warp.workspace import Workspace


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``o2g run``."""
    parser.add_argument("--out", "-o", dest="workspace", type=Path, required=True,
                        help="workspace folder")
    stage_common.add_config_options(parser, set_help="override a stage's config key",
                                    set_metavar="STAGE.KEY=VALUE")
    parser.add_argument("--real", type=Path, default=None, metavar="DIR",
                        help="real scene folder (images/ + rpc_ba/ or rpc_raw/) instead of synth")
    parser.add_argument("--only", default="", help="comma-separated stages to run (default all)")
    parser.add_argument("--force", action="store_true", help="re-run every stage")


def _stage_argv(stage: str, args: argparse.Namespace) -> list[str]:
    ws = str(args.workspace)
    argv = [stage, "--preset", args.preset, "--in-run"]
    if args.quiet:
        argv.append("--quiet")
    elif args.verbose:
        argv.append("--verbose")
    if stage in SOURCES:
        argv += ["--out", ws]
    else:
        argv += ["--workspace", ws]
    if stage == "cameras":
        real: Path = args.real
        rpc = real / "rpc_ba" if (real / "rpc_ba").is_dir() else real / "rpc_raw"
        argv += ["--images", str(real / "images"), "--rpc", str(rpc)]
    if args.config:
        argv += ["--config", args.config]
    for o in args.overrides:
        argv += ["--set", o]
    if args.force:
        argv.append("--force")
    return argv


def _call(cmd: list[str]) -> int:
    """Run one stage process; an interrupt of this process stops the stage the same way
    (SIGTERM, which the stage handles as SIGINT) before it propagates.
    """
    proc = subprocess.Popen(cmd)
    try:
        return proc.wait()
    except BaseException:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        raise


def _summary(ws: Workspace, stages: tuple[str, ...], started: float) -> str:
    rows = [("stage", "wall s", "peak MiB", "status")]
    for st in stages:
        m_path = ws.manifest(st)
        try:
            m = json.loads(m_path.read_text())
            fresh = m_path.stat().st_mtime >= started
            rows.append((st, f"{m.get('wall_s', 0):.1f}", f"{m.get('peak_rss_mb', 0):.0f}",
                         "ran" if fresh else "up to date (skipped)"))
        except (OSError, json.JSONDecodeError):
            rows.append((st, "-", "-", "no manifest"))
    w = [max(len(r[i]) for r in rows) for i in range(4)]
    lines = ["  ".join(c.ljust(w[i]) for i, c in enumerate(r)) for r in rows]
    lines.insert(1, "  ".join("-" * x for x in w))
    try:
        flat = _flatten(json.loads(ws.eval_metrics.read_text()))
    except (OSError, json.JSONDecodeError):
        return "\n".join(lines)
    lines += ["", f"metrics ({ws.eval_metrics}; full report {ws.eval_report_md}):"]
    for key, label in _KEY_METRICS:
        v = flat.get(key)
        if isinstance(v, int | float):
            lines.append(f"  {label:<34s} {v:.4g}")
    for k, v in flat.items():
        if k.startswith("images.") and ".by_altitude." in k and k.endswith(("psnr", "ssim")) \
                and isinstance(v, int | float):
            variant, _, alt, name = k.split(".")[1:5]
            lines.append(f"  {variant + ' ' + name.replace('mean_', '') + ' @' + alt:<34s} "
                         f"{v:.4g}")
    return "\n".join(lines)


_KEY_METRICS = (
    ("geometry.f1_d_tau.f1", "F1 at d_tau"),
    ("geometry.f1_d_tau.precision", "precision at d_tau"),
    ("geometry.f1_d_tau.recall", "recall at d_tau"),
    ("geometry.chamfer_norm", "Chamfer (normalised)"),
    ("geometry.chamfer_m", "Chamfer (m)"),
    ("geometry.dsm.mae", "DSM MAE (m)"),
    ("images.refined.mean_psnr", "PSNR, with restoration (dB)"),
    ("images.refined.mean_ssim", "SSIM, with restoration"),
    ("images.base.mean_psnr", "PSNR, w/o restoration (dB)"),
    ("images.base.mean_ssim", "SSIM, w/o restoration"),
)


def _flatten(d: dict, prefix: str = "") -> dict:
    out: dict = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def main(args: argparse.Namespace) -> int:
    """Run the chain, stopping at the first failing stage."""
    for o in args.overrides:
        head = o.split("=", 1)[0]
        if "." not in head or head.split(".")[0] not in SECTIONS:
            raise ConfigError(f"override {o!r}: o2g run needs STAGE.KEY=VALUE")
    stages = chain("cameras" if args.real is not None else "synth")
    if args.only:
        wanted = [s.strip() for s in args.only.split(",") if s.strip()]
        unknown = [s for s in wanted if s not in stages]
        if unknown:
            raise ConfigError(f"--only: unknown stages {unknown}; chain is {', '.join(stages)}")
        stages = tuple(s for s in stages if s in wanted)
    # Every key of every stage (and of any other stage an override names) is checked now,
    # not when its stage comes up after the earlier ones have run.
    cfgmod.resolve_all(stages, args.preset, args.config, args.overrides)
    ws = Workspace(args.workspace)
    started = time.time()
    for i, stage in enumerate(stages, 1):
        logs.get("run").info(f"\n== [{i}/{len(stages)}] o2g {stage}")
        cmd = [sys.executable, "-m", "o2g_warp.cli", *_stage_argv(stage, args)]
        rc = _call(cmd)
        if rc != 0:
            raise O2GError(f"stage {stage} failed (exit {rc}); fix the cause and re-run: "
                           "finished stages are skipped")
    print("\n" + _summary(ws, stages, started))
    return 0
