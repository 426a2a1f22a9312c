"""Refined vs base texture on a workspace's held-out test views: the issue's target table.

Runs ``o2g texture`` on a workspace (whose geometry stage has run), or with ``--gt-mesh`` on
a copy of it whose ``geometry/atlas.npz`` is the ground-truth mesh unwrapped by xatlas (to
separate appearance from geometry errors), then prints and appends to the results file a
table of PSNR/SSIM per test altitude, base ("w/o Image Restoration Network") vs refined,
with the stage's wall time and step times.

Usage: python benchmarks/texture_targets.py WORKSPACE [--gt-mesh] [--preset demo]
       [--set KEY=VALUE ...] [--out benchmarks/results/texture.md]
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np

from o2g_warp import cli
from o2g_warp.atomic import save_npz
from o2g_warp.workspace import Workspace


def gt_mesh_workspace(src: Workspace, dst: Path) -> Workspace:
    """Copy the scene inputs of ``src`` and chart its ground-truth mesh as the atlas."""
    import trimesh
    import xatlas

    ws = Workspace(dst)
    for p in (src.images_dir, src.sparse_dir, src.gt_test_dir):
        if p.exists() and not (ws.root / p.relative_to(src.root)).exists():
            shutil.copytree(p, ws.root / p.relative_to(src.root))
    for p in (src.views_json, src.geo_json):
        if p.exists():
            shutil.copy2(p, ws.root / p.name)
    mesh = trimesh.load(src.gt_mesh, force="mesh", process=False)
    vm, faces, uvs = xatlas.parametrize(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    save_npz(ws.geometry_atlas, vertices=np.asarray(mesh.vertices)[vm],
             faces=faces.astype(np.int32), uvs=uvs.astype(np.float32), vmapping=vm.astype(np.int32),
             face_tile=np.zeros(len(faces), np.int32))
    return ws


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--gt-mesh", action="store_true")
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/texture.md"))
    ap.add_argument("--no-run", action="store_true",
                    help="only tabulate the workspace's existing texture/metrics.json")
    ap.add_argument("--label", default="reconstructed mesh (geometry stage)",
                    help="what the workspace's mesh is, for the table heading")
    args = ap.parse_args()

    ws = Workspace(args.workspace)
    label = args.label
    if args.gt_mesh:
        dst = ws.root.with_name(ws.root.name + "_gtmesh")
        ws = Workspace(dst) if args.no_run else gt_mesh_workspace(ws, dst)
        label = "ground-truth mesh (xatlas UVs)"
    argv = ["texture", "-w", str(ws.root), "--preset", args.preset, "--force", "-q"]
    for o in args.overrides:
        argv += ["--set", o]
    if not args.no_run:
        rc = cli.main(argv)
        if rc != 0:
            raise SystemExit(rc)
    m = json.loads(ws.texture_metrics.read_text())
    man = json.loads(ws.manifest("texture").read_text())
    wall = float(man["wall_s"])

    def num(x: float | None, digits: int) -> str:
        return "n/a" if x is None else f"{x:.{digits}f}"

    cmd = " ".join(["python benchmarks/texture_targets.py", str(args.workspace)]
                   + (["--gt-mesh"] if args.gt_mesh else []) + ["--preset", args.preset]
                   + [f"--set {o}" for o in args.overrides])
    lines = [f"## Targets on `{args.workspace}`: {label}", "",
             f"Command: `{cmd}` ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}); machine "
             "2 cores, 24 GiB, no GPU, shared with other engineers' jobs during the run.", "",
             "| test altitude | variant | PSNR (dB) | SSIM | PSNR on mesh pixels | "
             "SSIM on mesh pixels |", "|---|---|---|---|---|---|"]
    for alt, kinds in m["test_views"].get("by_altitude", {}).items():
        for kind, name in (("base", "w/o restoration (base)"), ("refined", "refined")):
            k = kinds[kind]
            lines.append(f"| {alt} m | {name} | {num(k['psnr'], 2)} | {num(k['ssim'], 4)} | "
                         f"{num(k['psnr_mesh'], 2)} | {num(k['ssim_mesh'], 4)} |")
    steps = man["steps_s"]
    lines += ["", f"Stage wall time {wall:.0f} s (steps: "
              + ", ".join(f"{k} {v:.1f} s" for k, v in steps.items()) + "); "
              f"{m['satellite_views']} satellite views, {m['pseudo_views']} pseudo views, "
              f"texture {m['texture_size']}^2; base step {m['step_s_base']:.3f} s, refine steps "
              + ", ".join(f"{r['step_s']:.3f} s" for r in m["refine_rounds"])
              + f"; test-view render {num(m['test_views'].get('render_s_per_mpix'), 3)}"
              " s per Mpx and texture; restorer "
              f"`{Path(m['restorer']).name}`; restored-vs-render mean abs change per round: "
              + ", ".join(f"{r['restore_change']:.4f}" for r in m["refine_rounds"]) + ".", ""]
    text = "\n".join(lines)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    prev = args.out.read_text() if args.out.exists() else "# Texture stage benchmark\n"
    args.out.write_text(prev + "\n" + text)


if __name__ == "__main__":
    main()
