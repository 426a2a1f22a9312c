"""Pictures of the evaluation report: DSM and point-distance maps, test views, stage pictures."""

from __future__ import annotations

from typing import Any

import numpy as np

from o2g_warp import atomic
from o2g_warp.workspace import Workspace


def figures(ws: Workspace, geo_arrays: dict[str, Any] | None,
            shown: dict[str, list[tuple[str, np.ndarray, np.ndarray]]]) -> list[tuple[str, str]]:
    """Draw the report's metric pictures into ``ws.eval_figures_dir``.

    Args:
        ws: The workspace.
        geo_arrays: Arrays of :func:`o2g_warp.eval.geometry.geometry_metrics` (DSMs and their
            error in metres, points and their distances), or None (no geometry scored).
        shown: Per variant, the ``(name, GT image, render)`` triples ((H, W, 3) float in
            [0, 1]) of :func:`o2g_warp.eval.images.image_metrics`.

    Returns:
        ``(title, path relative to the report)`` per picture.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs: list[tuple[str, str]] = []
    fd = ws.eval_figures_dir
    if geo_arrays is not None:
        gt, pr, err = geo_arrays["dsm_gt"], geo_arrays["dsm_pred"], geo_arrays["dsm_err"]
        lo, hi = float(np.nanmin(gt)), float(np.nanmax(gt))
        fig, ax = plt.subplots(1, 3, figsize=(13, 4.2))
        for a, img, title in ((ax[0], gt, "GT DSM (m)"), (ax[1], pr, "mesh DSM (m)")):
            im = a.imshow(img, vmin=lo, vmax=hi, cmap="viridis")
            a.set_title(title)
            fig.colorbar(im, ax=a, fraction=0.046)
        im = ax[2].imshow(err, vmin=-5, vmax=5, cmap="RdBu_r")
        ax[2].set_title("registered error (m)")
        fig.colorbar(im, ax=ax[2], fraction=0.046)
        for a in ax:
            a.set_xticks([])
            a.set_yticks([])
        fig.tight_layout()
        with atomic.atomic_path(fd / "dsm.png") as tmp:
            fig.savefig(tmp, dpi=100)
        plt.close(fig)
        figs.append(("DSM: ground truth, reconstruction, error", "figures/dsm.png"))
    if geo_arrays is not None:
        tau = float(geo_arrays["tau_m"])
        fig, ax = plt.subplots(1, 2, figsize=(11, 5))
        for a, pts, dist, title in ((ax[0], geo_arrays["pred"], geo_arrays["d_pred"],
                                     "reconstruction: distance to GT (m)"),
                                    (ax[1], geo_arrays["gt"], geo_arrays["d_gt"],
                                     "GT: distance to reconstruction (m)")):
            sel = np.random.default_rng(0).permutation(len(pts))[:60000]
            sel = sel[np.argsort(pts[sel, 2])]
            sc = a.scatter(pts[sel, 0], pts[sel, 1], c=dist[sel], s=0.5, vmin=0, vmax=2 * tau,
                           cmap="inferno")
            a.set_aspect("equal")
            a.set_title(title, fontsize=9)
            fig.colorbar(sc, ax=a, fraction=0.046)
        fig.tight_layout()
        with atomic.atomic_path(fd / "points.png") as tmp:
            fig.savefig(tmp, dpi=100)
        plt.close(fig)
        figs.append(("Point distances (accuracy, completeness), top view; colour scale up to "
                     "2 d_tau", "figures/points.png"))
    for variant, items in shown.items():
        if not items:
            continue
        fig, ax = plt.subplots(len(items), 3, figsize=(12, 2.6 * len(items)), squeeze=False)
        for k, (name, ref, img) in enumerate(items):
            ax[k, 0].imshow(ref)
            ax[k, 0].set_title(f"GT {name}", fontsize=8)
            ax[k, 1].imshow(img)
            ax[k, 1].set_title(variant, fontsize=8)
            ax[k, 2].imshow(np.abs(img - ref).mean(-1), vmin=0, vmax=0.5, cmap="magma")
            ax[k, 2].set_title("|error|", fontsize=8)
            for a in ax[k]:
                a.set_xticks([])
                a.set_yticks([])
        fig.tight_layout()
        with atomic.atomic_path(fd / f"views_{variant}.png") as tmp:
            fig.savefig(tmp, dpi=90)
        plt.close(fig)
        figs.append((f"Test views ({variant}): GT, render, error", f"figures/views_{variant}.png"))
    return figs


def restorer_views(ws: Workspace, shown: dict[str, list[tuple[str, np.ndarray, np.ndarray]]]
                   ) -> list[tuple[str, str]]:
    """What the restorer adds, per shown test view: base | restored base | refined | truth.

    The restored base is the texture stage's restorer (the model and tiling of its manifest)
    applied to the base-texture render of the test view: what the network makes of such a
    render, the kind of image the refinement pulls the texture towards. Written as
    ``figures/views_restorer.png``.

    Args:
        ws: The workspace (its texture manifest names the restorer).
        shown: As in :func:`figures`; needs the ``base`` and ``refined`` variants.

    Returns:
        ``(title, path)`` of the picture, or nothing without both variants or a texture
        manifest.
    """
    from o2g_warp.manifest import read_manifest
    from o2g_warp.restorer.runtime import Restorer

    base = {n: (ref, img) for n, ref, img in shown.get("base", [])}
    rows = [(n, base[n][1], img, ref) for n, ref, img in shown.get("refined", []) if n in base]
    manifest = read_manifest(ws.manifest("texture")) if rows else None
    if manifest is None:
        return []
    tex = manifest.get("config", {})
    model = Restorer(tex.get("restorer_model") or None, tile=int(tex.get("restorer_tile", 0)),
                     threads=2)
    restored = [model.restore(b[None].astype(np.float32))[0] for _, b, _, _ in rows]
    tiles = [np.concatenate([b, r, f, t], axis=1)
             for (_, b, f, t), r in zip(rows, restored, strict=True)]
    width = max(x.shape[1] for x in tiles)
    sheet = np.concatenate([np.pad(x, ((0, 4), (0, width - x.shape[1]), (0, 0)),
                                   constant_values=1.0) for x in tiles])
    atomic.save_image(ws.eval_figures_dir / "views_restorer.png", np.clip(sheet, 0.0, 1.0))
    return [("What the restorer adds, per test view: base texture | the restorer on it | "
             "refined texture | ground truth", "figures/views_restorer.png")]


def overview_pictures(ws: Workspace) -> list[tuple[str, str]]:
    """Copy the stages' overview pictures beside the report (so it travels as one folder)."""
    import shutil

    candidates = [
        ("Scene preview (ground truth)", ws.gt_dir / "preview.png", "scene_preview.png"),
        ("Reconstructed mesh", ws.root / "geometry" / "pictures" / "mesh_render.png",
         "mesh_render.png"),
        ("Height error of the mesh", ws.root / "geometry" / "pictures" / "height_error.png",
         "height_error.png"),
        ("Texture atlas", ws.root / "texture" / "pictures" / "atlas.png", "atlas.png"),
        ("Test views rendered by the texture stage",
         ws.root / "texture" / "pictures" / "test_views.png", "texture_test_views.png"),
        ("The exported asset imported in Blender (Cycles)", ws.export_blender_preview,
         "blender_preview.png"),
    ]
    out = []
    for title, src, name in candidates:
        if src.is_file():
            with atomic.atomic_path(ws.eval_figures_dir / name) as tmp:
                shutil.copyfile(src, tmp)
            out.append((title, f"figures/{name}"))
    return out
