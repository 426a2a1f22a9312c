"""In-pipeline gain of a restorer: the texture stage's refinement, base vs refined test views.

For every (model, strength) pair the texture stage runs again on a copy of a workspace whose
geometry is done (``--set restorer_model=M --set refine_strength=S``), then the eval stage;
the table gives the base and refined PSNR / SSIM on the held-out views (per altitude on
synthetic scenes, the held-out satellite views on real ones) and the gain. All rows come
from one run, so they share the machine's load.

    python benchmarks/bench_refine.py --ws ws-demo --preset demo \\
        --model o2g_warp/models/restorer.onnx --model NEW.onnx --strength 0.25 --strength 1 \\
        --out benchmarks/results/refine_demo.md

``--model oracle`` refines towards the ground-truth renders of the pseudo views instead
(synthetic workspaces; :mod:`oracle_texture`): the ceiling any restorer could reach.
``--variant "NAME=key=value,key=value"`` adds rows with further texture settings (each variant
runs with every model and strength); ``--set key=value`` applies to every row.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
from pathlib import Path
from typing import Any

from bench_buildings import copy_workspace, o2g, write_results

KEEP = ("images", "sparse", "gt", "mvs", "geometry", "geo.json", "views.json", "synth",
        "cameras")
"""What a texture-and-eval copy of a workspace needs."""

ORACLE = "oracle"
"""``--model`` value of the oracle restorer (the truth of every pseudo view)."""


def _scores(block: dict[str, Any]) -> dict[str, tuple[float, float, float]]:
    """(PSNR, SSIM, GMSD) per altitude, or over the held-out views of a real scene."""
    by = block.get("by_altitude")
    if by:
        return {k: (v["mean_psnr"], v["mean_ssim"], v["mean_gmsd"])
                for k, v in sorted(by.items())}
    return {"held-out": (block["mean_psnr"], block["mean_ssim"], block["mean_gmsd"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ws", required=True, type=Path, help="workspace with geometry done")
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--model", action="append", required=True,
                    help=f"restorer ONNX file, or {ORACLE!r} (the pseudo views' truth)")
    ap.add_argument("--strength", action="append", type=float, required=True)
    ap.add_argument("--out", required=True, type=Path, help="Markdown results file")
    ap.add_argument("--set", action="append", default=[], dest="sets",
                    help="texture KEY=VALUE for every row")
    ap.add_argument("--variant", action="append", default=[],
                    help="NAME=KEY=VALUE[,KEY=VALUE]: extra rows with these texture settings")
    a = ap.parse_args()
    variants: list[tuple[str, list[str]]] = [("", [])]
    for v in a.variant:
        name, sep, kvs = v.partition("=")
        if not sep or not name or any("=" not in kv for kv in kvs.split(",")):
            ap.error(f"--variant {v!r}: expected NAME=KEY=VALUE[,KEY=VALUE]")
        variants.append((name, kvs.split(",")))
    load0 = os.getloadavg()
    rows = []
    base: dict[str, tuple[float, float, float]] | None = None
    for (mi, model), s, (vi, (vname, vsets)) in itertools.product(
            enumerate(a.model), a.strength, enumerate(variants)):
        w = Path(f"{a.ws}-refine{mi}-{s:g}" + (f"-v{vi}" if vi else ""))
        copy_workspace(a.ws, w, KEEP)
        extra = [x for kv in [*a.sets, *vsets] for x in ("--set", kv)]
        oracle = model == ORACLE
        model_set = [] if oracle else ["--set", f"restorer_model={Path(model).resolve()}"]
        t = o2g("texture", "-w", str(w), "--preset", a.preset, "--force", "-q", *model_set,
                "--set", f"refine_strength={s}", *extra,
                script=Path(__file__).with_name("oracle_texture.py") if oracle else None)
        o2g("eval", "-w", str(w), "--preset", a.preset, "--force", "-q")
        img = json.loads((w / "eval" / "metrics.json").read_text())["images"]
        base = _scores(img["base"])
        rows.append({"model": model, "strength": s, "variant": vname, "sets": vsets,
                     "refined": _scores(img["refined"]), "base": base,
                     "texture_s": round(t, 1)})
    assert base is not None
    base = rows[0]["base"]
    keys = list(base)
    names = [Path(m).name for m in a.model]
    label = {m: n if names.count(n) == 1 else m for m, n in zip(a.model, names, strict=True)}
    head = ["restorer", "strength", "variant", *[f"{k} PSNR / SSIM / GMSD" for k in keys],
            *[f"gain {k} dB / SSIM / GMSD" for k in keys], "texture stage (s)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines.append("| (base, no refinement) | | | " + " | ".join(
        f"{base[k][0]:.2f} / {base[k][1]:.3f} / {base[k][2]:.4f}" for k in keys) + " |"
        + " |" * len(keys) + " |")
    for r in rows:
        ref, b = r["refined"], r["base"]
        lines.append("| " + " | ".join([
            label[r["model"]], f"{r['strength']:g}",
            (f"{r['variant']} ({', '.join(r['sets'])})" if r["variant"] else "")
            + (" (own base: " + ", ".join(f"{b[k][0]:.2f} / {b[k][1]:.3f}" for k in keys) + ")"
               if b != base else ""),
            *[f"{ref[k][0]:.2f} / {ref[k][1]:.3f} / {ref[k][2]:.4f}" for k in keys],
            *[f"{ref[k][0] - b[k][0]:+.2f} / {ref[k][1] - b[k][1]:+.3f} / "
              f"{ref[k][2] - b[k][2]:+.4f}" for k in keys],
            f"{r['texture_s']:.0f}"]) + " |")
    cmd = " ".join(["python", "benchmarks/bench_refine.py", "--ws", str(a.ws), "--preset",
                    a.preset, *[f"--model {m}" for m in a.model],
                    *[f"--strength {s:g}" for s in a.strength],
                    *[f"--set {kv}" for kv in a.sets],
                    *[f'--variant "{v}"' for v in a.variant], "--out", str(a.out)])
    write_results(a.out, f"In-pipeline restorer gain, preset `{a.preset}`", cmd, load0,
                  ["Test-view scores over the pixels that show the reconstruction area (o2g "
                   "eval); GMSD is lower for closer gradients (the perceptual proxy); the base "
                   "texture is the same in every row.", "", *lines], rows)

if __name__ == "__main__":
    main()
