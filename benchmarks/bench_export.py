"""Export benchmarks: USD (usdc, payloads, usdz), validation, GLB and Blender import times.

Run: python benchmarks/bench_export.py [--grid 300] [--buildings 40] [--texture 2048] [--tiles 4]
     [--preview]  (also: synthetic city -> export stage -> Blender -> results/export_city.png)
Writes benchmarks/results/export.json and prints a Markdown table. The test city is a
ground grid of ``grid x grid`` quads with ``buildings x buildings`` boxes on it, planar UVs
and a noise texture, split into ``tiles x tiles`` tiles; every figure comes from one run.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from o2g_warp.cameras import PinholeCamera
from o2g_warp.export.asset import CityAsset, corner_normals
from o2g_warp.export.gltf import write_glb
from o2g_warp.export.usd import write_usd, write_usdz
from o2g_warp.export.usd_validate import validate_usd

RESULTS = Path(__file__).resolve().parent / "results"


def city(grid: int, buildings: int, extent: float = 400.0) -> tuple[np.ndarray, np.ndarray]:
    """Ground grid plus boxes: (V, 3) vertices and (F, 3) faces, metres."""
    xs = np.linspace(-extent / 2, extent / 2, grid + 1)
    gx, gy = np.meshgrid(xs, xs)
    gv = np.column_stack([gx.ravel(), gy.ravel(), 0.2 * np.sin(gx.ravel() / 17.0)])
    idx = np.arange((grid + 1) ** 2).reshape(grid + 1, grid + 1)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    gf = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    rng = np.random.default_rng(0)
    parts = [trimesh.Trimesh(gv, gf, process=False)]
    step = extent / buildings
    for i in range(buildings):
        for j in range(buildings):
            h = rng.uniform(6.0, 60.0)
            box = trimesh.creation.box((step * 0.6, step * 0.6, h))
            box.apply_translation((-extent / 2 + (i + 0.5) * step,
                                   -extent / 2 + (j + 0.5) * step, h / 2))
            parts.append(box)
    m = trimesh.util.concatenate(parts)
    return np.asarray(m.vertices), np.asarray(m.faces, np.int32)


def synth_city_preview(out_png: Path, size: tuple[int, int] = (320, 240)) -> dict[str, Any]:
    """Procedural city (reduced LOD, 200 m) with an object-colour texture, exported by the
    stage with the Blender check; the Cycles preview is copied to ``out_png``."""
    import shutil

    from PIL import Image, ImageDraw

    from o2g_warp import config as cfgmod
    from o2g_warp.exporting import export_workspace
    from o2g_warp.geometry.atlas import build_atlas
    from o2g_warp.synth.city import generate_city
    from o2g_warp.workspace import Workspace

    c = generate_city(0, 200.0, "reduced")
    mesh = c.to_trimesh()
    mesh.update_faces((np.abs(mesh.vertices[mesh.faces][..., :2]) <= 110.0).all(axis=(1, 2)))
    mesh.remove_unreferenced_vertices()
    cen = mesh.triangles_center
    ft = (cen[:, 0] > 0).astype(np.int32) + 2 * (cen[:, 1] > 0).astype(np.int32)
    atlas = build_atlas(np.asarray(mesh.vertices), np.asarray(mesh.faces), ft, 512, workers=1)
    obj = {tuple(sorted(f)): o for f, o in zip(np.asarray(mesh.faces),
                                                mesh.face_attributes["object"], strict=True)}
    col = (np.clip(c.object_color, 0, 1) ** (1 / 2.2) * 255).astype(int)
    img = Image.new("RGB", (512, 512), (90, 90, 90))
    draw = ImageDraw.Draw(img)
    for f in atlas.faces:
        o = obj.get(tuple(sorted(atlas.vmapping[f])), 0)
        draw.polygon([(u * 512, (1 - v) * 512) for u, v in atlas.uvs[f]], fill=tuple(col[o]))
    with tempfile.TemporaryDirectory() as tmp:
        ws = Workspace(tmp)
        ws.geometry_atlas.parent.mkdir(parents=True)
        atlas.save(str(ws.geometry_atlas))
        ws.texture_image.parent.mkdir(parents=True)
        img.save(ws.texture_image)
        cfg = cfgmod.resolve("export", "demo", None, [
            "blender_check=true", f"preview_size=[{size[0]}, {size[1]}]",
            "preview_samples=32"])
        t0 = time.perf_counter()
        res = export_workspace(ws, cfg)
        wall = time.perf_counter() - t0
        shutil.copyfile(ws.export_blender_preview, out_png)
    return {"faces": int(res.counts["n_faces"]), "tiles": int(res.counts["n_tiles"]),
            "export_with_blender_check_s": round(wall, 2)}


_CPU: list[float] = []


def timed(fn: Callable[[], Any]) -> tuple[float, Any]:
    """Wall seconds of ``fn()`` and its result; the process CPU seconds go to ``_CPU``."""
    c0, t0 = time.process_time(), time.perf_counter()
    out = fn()
    _CPU.append(time.process_time() - c0)
    return time.perf_counter() - t0, out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--grid", type=int, default=300)
    ap.add_argument("--buildings", type=int, default=40)
    ap.add_argument("--texture", type=int, default=2048)
    ap.add_argument("--tiles", type=int, default=4)
    ap.add_argument("--no-blender", action="store_true")
    ap.add_argument("--preview", action="store_true",
                    help="also render the synthetic-city preview to results/export_city.png")
    a = ap.parse_args()
    from PIL import Image

    v, f = city(a.grid, a.buildings)
    lo, hi = v.min(0), v.max(0)
    uv = ((v[:, :2] - lo[:2]) / (hi[:2] - lo[:2])).astype(np.float32)
    cent = v[f].mean(axis=1)
    ij = np.clip(((cent[:, :2] - lo[:2]) / (hi[:2] - lo[:2]) * a.tiles).astype(int), 0,
                 a.tiles - 1)
    face_tile = (ij[:, 1] * a.tiles + ij[:, 0]).astype(np.int32)
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        rng = np.random.default_rng(1)
        tex = tmp / "tex.png"
        Image.fromarray(rng.integers(0, 255, (a.texture, a.texture, 3), np.uint8)).save(tex)
        cams = [PinholeCamera.look_at((0, -300, 600), (0, 0, 0), (0, 0, 1), 30, 640, 480,
                                      f"c{i}.png") for i in range(8)]
        asset = CityAsset(v, f, uv, face_tile, tex, cams, [])
        n = {"vertices": len(v), "faces": len(f), "tiles": a.tiles ** 2,
             "texture": f"{a.texture}x{a.texture}"}

        def row(name: str, seconds: float, path: Path | None = None, **kw: Any) -> None:
            size = None
            if path is not None:
                files = [path] if path.is_file() else [q for q in path.rglob("*") if q.is_file()]
                size = round(sum(q.stat().st_size for q in files) / 2**20, 2)
            rows.append({"step": name, "seconds": round(seconds, 3),
                         "cpu_s": round(_CPU[-1], 3), "size_mib": size, **kw})
            print(f"{name}: {seconds:.3f} s", flush=True)

        # Warm-up: first pxr / trimesh use loads plugins; keep that out of the figures.
        small = CityAsset(v[:3], np.array([[0, 1, 2]], np.int32))
        write_usd(tmp / "warm" / "w.usdc", small)
        write_glb(tmp / "warm" / "w.glb", small)
        validate_usd(tmp / "warm" / "w.usdc")
        s, _ = timed(lambda: corner_normals(v, f, 40.0))
        row("corner_normals (crease 40 deg)", s)
        s, _ = timed(lambda: write_usd(tmp / "a" / "city.usdc", asset))
        row("write_usd usdc", s, tmp / "a" / "city.usdc")
        s, _ = timed(lambda: write_usd(tmp / "b" / "city.usdc", asset, payloads=True))
        row("write_usd usdc + payload tiles", s, tmp / "b")
        s, _ = timed(lambda: write_usd(tmp / "c" / "city.usda", asset))
        row("write_usd usda", s, tmp / "c" / "city.usda")
        s, _ = timed(lambda: write_usdz(tmp / "b" / "city.usdc", tmp / "city.usdz"))
        row("write_usdz (payload stage)", s, tmp / "city.usdz")
        s, rep = timed(lambda: validate_usd(tmp / "a" / "city.usdc"))
        row("validate usdc (all validators)", s, errors=len(rep.errors))
        s, rep = timed(lambda: validate_usd(tmp / "city.usdz"))
        row("validate usdz", s, errors=len(rep.errors))
        s, g = timed(lambda: write_glb(tmp / "city.glb", asset))
        row("write_glb", s, tmp / "city.glb", glb_vertices=g["n_vertices"])
        if not a.no_blender:
            from o2g_warp import blender_check as bc

            if bc.bpy_available():
                bc.reset()
                s, summ = timed(lambda: bc.import_usd(tmp / "a" / "city.usdc"))
                row("blender import usdc", s, vertices=summ.n_vertices)
                s, summ = timed(lambda: bc.import_glb(tmp / "city.glb"))
                row("blender import glb", s, vertices=summ.n_vertices)
                s, _ = timed(lambda: bc.render_preview(tmp / "prev.png", (160, 120), 8))
                row("blender cycles preview 160x120, 8 spp", s)
    preview = None
    if a.preview:
        preview = synth_city_preview(RESULTS / "export_city.png")
        print(f"preview: {preview}")
    result = {"machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, "
                         f"python {platform.python_version()}",
              "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
              "scene": n, "rows": rows, "preview": preview}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "export.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nscene: {n}\n\n| step | wall s | CPU s | MiB |\n|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r['step']} | {r['seconds']} | {r['cpu_s']} | "
              f"{r['size_mib'] if r['size_mib'] else ''} |")


if __name__ == "__main__":
    main()
