"""Refined vs base texture on a workspace's held-out test views: the issue's target table.

Runs ``o2g texture`` on a workspace (whose geometry stage has run), or with ``--gt-mesh`` on
a copy of it whose ``geometry/atlas.npz`` is the ground-truth mesh unwrapped by xatlas (to
separate appearance from geometry errors), then prints and appends to the results file a
table of PSNR/SSIM per test altitude, base ("w/o Image Restoration Network") vs refined,
with the stage's wall time and step times.

With ``--pseudo-gt`` it instead scores the first refinement round's pseudo-view renders
and restored images (``texture/views/round0``) of a synthetic workspace against ground-truth
renders of the same pseudo cameras (the scene's full-detail city, the test views' sun), over
the pixels that see the area of interest: how far the render and the restored image are from
the truth, split into low frequencies (masked Gaussian, sigma 4 px) and detail, the
regression coefficient of the true error on the restorer's change, and the targets that
``refine_strength`` (and the low-frequency anchor) would make. It prints the table only.

Usage: python benchmarks/texture_targets.py WORKSPACE [--gt-mesh] [--preset demo]
       [--set KEY=VALUE ...] [--out benchmarks/results/texture.md]
       python benchmarks/texture_targets.py WORKSPACE --pseudo-gt [--preset demo]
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


def pseudo_gt_table(ws: Workspace, preset: str, round_dir: str = "round0") -> str:
    """Markdown table: pseudo-view renders, restored images and targets vs ground truth."""
    from o2g_warp import config, metrics
    from o2g_warp.geo import GeoFrame
    from o2g_warp.images import read_image
    from o2g_warp.synth.city import generate_city
    from o2g_warp.synth.render import Renderer
    from o2g_warp.texture import paint
    from o2g_warp.texture.pipeline import pseudo_cameras
    from o2g_warp.texture.refine import make_target, masked_lowpass

    cfg = config.resolve("texture", preset)
    atlas = paint.load_atlas(ws.geometry_atlas)
    aoi = GeoFrame.load(ws.geo_json).aoi
    scene = json.loads(ws.gt_meta.read_text())["config"]
    ren = Renderer(generate_city(scene["seed"], scene["extent_m"], "full"),
                   scene["sun_elevation_deg"], scene["sun_azimuth_deg"])
    rows: dict[str, list[tuple[float, float]]] = {}
    ed = np.zeros(2)
    n = 0
    for cam in pseudo_cameras(atlas, cfg, aoi):
        stem = Path(cam.name).stem
        rp = ws.texture_views_dir / round_dir / f"{stem}_render.png"
        if not rp.is_file():
            continue
        r = read_image(rp)
        t = read_image(ws.texture_views_dir / round_dir / f"{stem}_restored.png")
        g = ren.render(cam, threads=2, spp=2)
        seen = r.sum(-1) > 0
        m = seen & np.isfinite(g.depth) & (g.depth > 0)
        xs, ys = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
        X = cam.unproject(np.stack([xs, ys], -1), np.where(m, g.depth, 1.0))
        m &= ((X[..., 0] >= aoi[0]) & (X[..., 0] <= aoi[2]) & (X[..., 1] >= aoi[1])
              & (X[..., 1] <= aoi[3]))
        if m.sum() < 100:
            continue
        n += 1
        gt = g.rgb
        ed += [float(((gt - r)[m] * (t - r)[m]).sum()), float(((t - r)[m] ** 2).sum())]
        lr, lt, lg = (masked_lowpass(x, m, 4.0) for x in (r, t, gt))
        bands = (("render: low frequencies", lr, lg), ("restored: low frequencies", lt, lg),
                 ("render: detail", r - lr, gt - lg), ("restored: detail", t - lt, gt - lg))
        for name, a, b in bands:
            rows.setdefault(name, []).append((float(((a - b) ** 2)[m].mean()), float("nan")))
        for a in (0.0, 0.2, 0.25, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0):
            for sig in (0.0, 4.0):
                v = make_target(r, t, seen, a, sig)
                key = f"target, strength {a:g}" + (", low-freq anchor 4 px" if sig else "")
                rows.setdefault(key, []).append((float(((v - gt) ** 2)[m].mean()),
                                                 metrics.ssim(v, gt, m)))
    lines = [f"{n} pseudo views; regression coefficient of the true error on the restorer's "
             f"change (MSE-optimal strength): {ed[0] / max(ed[1], 1e-12):.3f}", "",
             "| image vs ground truth | PSNR (dB, of the mean MSE) | SSIM |", "|---|---|---|"]
    for name, v in rows.items():
        a = np.array(v)
        ss = "" if np.isnan(a[:, 1]).all() else f"{np.nanmean(a[:, 1]):.4f}"
        lines.append(f"| {name} | {-10 * np.log10(a[:, 0].mean()):.3f} | {ss} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--gt-mesh", action="store_true")
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/texture.md"))
    ap.add_argument("--pseudo-gt", action="store_true",
                    help="score round-0 pseudo-view renders / restored images against GT")
    ap.add_argument("--no-run", action="store_true",
                    help="only tabulate the workspace's existing texture/metrics.json")
    ap.add_argument("--label", default="reconstructed mesh (geometry stage)",
                    help="what the workspace's mesh is, for the table heading")
    args = ap.parse_args()

    ws = Workspace(args.workspace)
    if args.pseudo_gt:
        print(pseudo_gt_table(ws, args.preset))
        return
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
