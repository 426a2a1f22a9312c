"""The eval stage: geometry, DSM, depth and novel-view metrics of a workspace vs its GT.

Geometry: points sampled uniformly by area on ``geometry/mesh.ply`` inside the evaluation box
(from ``gt/scene.json``) against ``gt/points.ply``: Chamfer (metres and normalised units),
precision / recall / F1 at the paper's d_tau = 0.036 normalised units and at metric
thresholds. Normalisation: the evaluation box mapped to [-1, 1] by its longest horizontal
half side (``scale_m`` metres per unit), so d_tau is ``0.036 * scale_m`` metres.
DSM: the mesh rasterised top-down (ray cast) on the GT DSM grid, registered by a horizontal
shift search and a median vertical offset, water masked. Depth: mesh depth per training view
(and MVS depth when present) vs GT depth. Images: PSNR / SSIM of the test-view renders in
``texture/test_views/{refined,base}`` vs ``gt/test/images``, skipped (and said so) when absent.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp import atomic, logs, metrics
from o2g_warp.errors import InputError
from o2g_warp.workspace import Workspace


@dataclass
class EvalConfig:
    """Settings of ``o2g eval``.

    Attributes:
        points_per_m2: Density of points sampled on the reconstructed mesh.
        max_points: Cap on sampled points (each cloud is subsampled to it).
        d_tau: F1 threshold in normalised units (paper: 0.036).
        scale_m: Metres per normalised unit; 0 takes ``scale_m`` of ``gt/scene.json`` (the
            evaluation box's longest half side).
        taus_m: Extra metric F1 thresholds (metres).
        dsm_max_shift_m: Horizontal registration search radius (metres).
        seed: Sampling seed.
        report_views: Number of test views shown in the report.
        min_aoi_fraction: Test views in which less than this fraction of the pixels shows
            the reconstruction area (``geo.json`` aoi) are excluded from the image metrics.
        threads: KD-tree and render threads.
    """

    points_per_m2: float = 4.0
    max_points: int = 2_000_000
    d_tau: float = 0.036
    scale_m: float = 0.0
    taus_m: list[float] = field(default_factory=lambda: [0.5, 1.0, 2.0])
    dsm_max_shift_m: float = 2.0
    seed: int = 0
    report_views: int = 4
    min_aoi_fraction: float = 0.25
    threads: int = 2


def _load_meta(ws: Workspace) -> dict[str, Any]:
    if not ws.gt_meta.is_file():
        raise InputError(ws.gt_meta, "no ground truth in this workspace (run o2g synth)")
    try:
        return json.loads(ws.gt_meta.read_text(encoding="utf-8"))  # type: ignore[no-any-return]
    except json.JSONDecodeError as e:
        raise InputError(ws.gt_meta, f"not valid JSON ({e})") from e


def _load_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as e:
        raise InputError(path, f"cannot read mesh ({e})") from e
    v = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), np.float64)
    f = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), np.int64)
    if len(f) == 0:
        raise InputError(path, "mesh has no faces")
    if not np.all(np.isfinite(v)):
        raise InputError(path, "mesh has NaN or Inf vertices")
    return v, f


def _cap(x: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    return x if len(x) <= n else x[rng.choice(len(x), n, replace=False)]


def geometry_metrics(ws: Workspace, cfg: EvalConfig, meta: dict[str, Any]
                     ) -> tuple[dict[str, Any], dict[str, Any]]:
    """Point-cloud and DSM metrics of ``ws.geometry_mesh``.

    Returns:
        The metrics dict and arrays for the figures (``dsm_gt``, ``dsm_pred``, ``dsm_err``).
    """
    from o2g_warp.pointcloud import read_points
    from o2g_warp.synth.groundtruth import (
        closing_cap,
        face_normals_areas,
        faces_in_box,
        sample_surface,
    )
    from o2g_warp.synth.render import RayCaster

    reg = meta["eval_region"]
    box = (reg["xmin"], reg["ymin"], reg["xmax"], reg["ymax"])
    scale = cfg.scale_m or float(meta.get("normalisation", {}).get(
        "scale_m", metrics.normalisation_scale(box)))
    v, f = _load_mesh(ws.geometry_mesh)
    rng = np.random.default_rng(cfg.seed)
    sub = faces_in_box(v, f, box)
    sub = sub[~closing_cap(v, f[sub])]
    if len(sub) == 0:
        raise InputError(ws.geometry_mesh, f"mesh has no faces inside the evaluation box {box}")
    _, area = face_normals_areas(v, f[sub])
    n = min(round(float(cfg.points_per_m2 * area.sum())), 4 * cfg.max_points)
    pts, _ = sample_surface(v, f, max(n, 1), rng, sub)
    inside = ((pts[:, 0] >= box[0]) & (pts[:, 0] <= box[2]) & (pts[:, 1] >= box[1])
              & (pts[:, 1] <= box[3]) & (pts[:, 2] >= reg["zmin"] - 10.0)
              & (pts[:, 2] <= reg["zmax"] + 10.0))
    pred = _cap(pts[inside], cfg.max_points, rng)
    gt_all = read_points(ws.gt_points).xyz
    keep = (np.sort(rng.choice(len(gt_all), cfg.max_points, replace=False))
            if len(gt_all) > cfg.max_points else np.arange(len(gt_all)))
    gt = gt_all[keep]
    if len(pred) == 0:
        raise InputError(ws.geometry_mesh, "no sampled mesh point lies in the evaluation box")
    d_pred = metrics.nearest_distances(pred, gt, cfg.threads)
    d_gt = metrics.nearest_distances(gt, pred, cfg.threads)
    ch = metrics.chamfer_from_distances(d_pred, d_gt)
    tau_m = cfg.d_tau * scale
    out: dict[str, Any] = {
        "normalisation": {"scale_m": scale,
                          "definition": "evaluation box longest half side" if not cfg.scale_m
                          else "set by eval.scale_m"},
        "n_pred_points": len(pred), "n_gt_points": len(gt),
        "chamfer_m": ch["chamfer"], "accuracy_m": ch["accuracy"],
        "completeness_m": ch["completeness"], "accuracy_median_m": ch["accuracy_median"],
        "completeness_median_m": ch["completeness_median"],
        "chamfer_norm": ch["chamfer"] / scale, "accuracy_norm": ch["accuracy"] / scale,
        "completeness_norm": ch["completeness"] / scale,
        "f1_d_tau": {**metrics.prf_from_distances(d_pred, d_gt, tau_m),
                     "d_tau": cfg.d_tau, "tau_m": tau_m},
        "f1_metric": {f"{t:g}m": metrics.prf_from_distances(d_pred, d_gt, t)
                      for t in cfg.taus_m},
    }
    if ws.gt_point_labels.is_file():
        with np.load(ws.gt_point_labels) as lab:
            obj, mat = lab["object"], lab["material"]
        if len(obj) == len(gt_all):
            out["recall_by_class"] = _class_recall(d_gt, obj[keep], mat[keep], meta, tau_m)
    d = np.load(ws.gt_dsm)
    gsd = float(d["gsd"])
    x0, y0 = (float(x) for x in d["origin"])
    rc = RayCaster(v, f)
    z_top = float(max(v[:, 2].max(), reg["zmax"])) + 100.0
    pred_dsm, _ = rc.dsm(x0, y0, gsd, d["dsm"].shape, z_top=z_top)
    de = metrics.dsm_errors(pred_dsm, d["dsm"], gsd,
                            max_shift_px=round(cfg.dsm_max_shift_m / gsd), valid=d["valid"],
                            water=d["water"])
    err = de.pop("error")
    out["dsm"] = de
    if "material" in d.files and "object" in d.files and meta.get("object_kinds"):
        out["dsm_breakdown"] = dsm_breakdown(ws, meta, d, err)
    return out, {"dsm_gt": d["dsm"], "dsm_pred": pred_dsm, "dsm_err": err, "caster": rc,
                 "pred": pred, "gt": gt, "d_pred": d_pred, "d_gt": d_gt, "tau_m": tau_m}


_CLASSES = {
    "ground": ("grass", "road", "asphalt", "sidewalk", "plaza", "water"),
    "facade": ("facade",),
    "roof": ("roof_flat", "roof_tiles", "parapet", "metal"),
    "vegetation": ("tree", "trunk"),
}


def dsm_breakdown(ws: Workspace, meta: dict[str, Any], gt: Any, err: np.ndarray,
                  band_m: float = 2.0, iou_ok: float = 0.7) -> dict[str, Any]:
    """DSM errors per surface class and building footprints (synthetic workspaces).

    Classes (disjoint): ``edge_band`` (cells within ``band_m`` of a building footprint's
    outline, either side), and away from it ``roof``, ``ground``, ``trees`` and ``other``
    by the GT material of the first hit from above. Buildings are scored by
    :func:`metrics.footprint_ious`; those whose roof cells are at least half seen by two
    training views at a usable stereo angle (``mvs.evaluate.observed_mask``) are the
    eligible ones, and ``found`` counts those with an IoU of ``iou_ok`` or more.

    Args:
        ws: The workspace (GT depth maps for the roof visibility).
        meta: ``gt/scene.json``.
        gt: The GT DSM arrays (``dsm``, ``material``, ``object``, ``origin``, ``gsd``).
        err: (H, W) registered signed error of the reconstructed DSM (metres).
        band_m: Width of the edge band on each side of a footprint outline (metres).
        iou_ok: Footprint IoU a building needs to count as found.

    Returns:
        ``classes`` (see :func:`metrics.dsm_class_errors`) and ``buildings``.
    """
    from scipy import ndimage

    from o2g_warp.mvs.evaluate import observed_mask

    names = meta.get("materials", {})
    kinds = meta["object_kinds"]
    mat, obj, G = gt["material"], gt["object"], np.asarray(gt["dsm"], np.float64)
    gsd = float(gt["gsd"])

    def of(cls: str) -> np.ndarray:
        return np.isin(mat, [names[m] for m in _CLASSES[cls] if m in names])

    bids = [i for i, k in enumerate(kinds) if k == "building"]
    # everything that stands on the ground: buildings, rooftop units, trees, bridges
    elevated = np.isin(obj, [i for i, k in enumerate(kinds) if k not in ("ground", "road")])
    is_b = np.isin(obj, bids)
    dist = np.where(is_b, ndimage.distance_transform_edt(is_b),
                    ndimage.distance_transform_edt(~is_b)) * gsd
    band = dist <= band_m
    ground_m, roof, trees = of("ground"), of("roof"), of("vegetation")
    classes = {"edge_band": band, "roof": roof & ~band, "ground": ground_m & ~band,
               "trees": trees & ~band, "other": ~(band | roof | ground_m | trees)}
    ground = metrics.ground_height(G, ground_m & ~elevated)
    pred = G + np.asarray(err, np.float64)
    ious = metrics.footprint_ious(pred, G, obj, ground, bids, elevated, gsd)
    rr, cc = np.nonzero(is_b)
    x0, y0 = (float(v) for v in gt["origin"])
    xyz = np.stack([x0 + (cc + 0.5) * gsd, y0 - (rr + 0.5) * gsd, G[rr, cc]], 1)
    seen = observed_mask(ws, xyz) if ws.gt_depth_dir.is_dir() else np.ones(len(xyz), bool)
    ids_here = obj[rr, cc]
    rows = []
    for b, m in ious.items():
        share = float(seen[ids_here == b].mean())
        rows.append({"id": b, **m, "roof_observed": share, "eligible": share >= 0.5})
    elig = [r for r in rows if r["eligible"]]
    worst = min(elig, key=lambda r: r["iou"]) if elig else None
    return {"classes": metrics.dsm_class_errors(err, classes), "band_m": band_m,
            "buildings": {"n": len(rows), "n_eligible": len(elig), "iou_ok": iou_ok,
                          "n_found": sum(r["iou"] >= iou_ok for r in elig),
                          "mean_iou": float(np.mean([r["iou"] for r in elig])) if elig
                          else None,
                          "worst_iou": worst["iou"] if worst else None,
                          "worst_id": worst["id"] if worst else None, "per_building": rows}}


def _class_recall(d_gt: np.ndarray, obj: np.ndarray, mat: np.ndarray, meta: dict[str, Any],
                  tau_m: float) -> dict[str, Any]:
    """Recall and completeness of GT points per surface class and for the non-2.5D objects."""
    names = meta.get("materials", {})
    groups: dict[str, np.ndarray] = {}
    for cls, mats in _CLASSES.items():
        ids = [names[m] for m in mats if m in names]
        groups[cls] = np.isin(mat, ids)
    groups["non_25d"] = np.isin(obj, [o["id"] for o in meta.get("non_25d_objects", [])])
    out: dict[str, Any] = {}
    for cls, m in groups.items():
        n = int(m.sum())
        out[cls] = {"n": n, "recall": float(np.mean(d_gt[m] < tau_m)) if n else None,
                    "completeness_m": float(np.mean(d_gt[m])) if n else None}
    return out


def depth_metrics(ws: Workspace, caster: Any | None, threads: int = 1) -> dict[str, Any]:
    """Depth errors per training view: reconstructed mesh depth and, when present, MVS depth.

    Args:
        ws: The workspace.
        caster: Ray caster of the reconstructed mesh, or None (MVS depth only).
        threads: Views scored at once (the ray casts run in Warp, outside the GIL).

    Returns:
        ``{"mesh": {view: errors}, "mvs": {view: errors}, "mesh_mean_mae_m", "mvs_mean_mae_m"}``.
    """
    from concurrent.futures import ThreadPoolExecutor

    from o2g_warp import colmap_io

    if not ws.gt_depth_dir.is_dir() or not ws.sparse_dir.is_dir():
        return {"skipped": "no GT depth or no COLMAP model"}
    cams, _, _ = colmap_io.read_model(ws.sparse_dir)

    def score(cam: Any) -> tuple[str, dict[str, Any] | None, dict[str, Any] | None]:
        stem = Path(cam.name).stem
        gp = ws.gt_depth_dir / f"{stem}.npy"
        if not gp.is_file():
            return cam.name, None, None
        gt = np.load(gp)
        mesh_err = mvs_err = None
        if caster is not None:
            o, dirs = cam.pixel_rays()
            t, _, _ = caster.cast(o.reshape(-1, 3), dirs.reshape(-1, 3))
            z = (t * (dirs.reshape(-1, 3) @ cam.forward)).reshape(gt.shape)
            mesh_err = metrics.depth_errors(z, gt)
        mp = ws.mvs_depth_dir / f"{stem}.npz"
        if mp.is_file():
            with np.load(mp) as d:
                if "depth" in d and d["depth"].shape == gt.shape:
                    mvs_err = metrics.depth_errors(d["depth"], gt)
        return cam.name, mesh_err, mvs_err

    out: dict[str, Any] = {"mesh": {}, "mvs": {}}
    with ThreadPoolExecutor(max_workers=max(1, int(threads))) as pool:
        for name, mesh_err, mvs_err in pool.map(score, cams):
            if mesh_err is not None:
                out["mesh"][name] = mesh_err
            if mvs_err is not None:
                out["mvs"][name] = mvs_err
    for key in ("mesh", "mvs"):
        vals = [m["mae"] for m in out[key].values() if math.isfinite(m["mae"])]
        out[f"{key}_mean_mae_m"] = float(np.mean(vals)) if vals else None
    return out


def image_metrics(ws: Workspace, cfg: EvalConfig
                  ) -> tuple[dict[str, Any], dict[str, list[tuple[str, np.ndarray, np.ndarray]]]]:
    """PSNR / SSIM of test-view renders per variant (``refined``, ``base``)."""
    from o2g_warp.images import read_image

    out: dict[str, Any] = {}
    shown: dict[str, list[tuple[str, np.ndarray, np.ndarray]]] = {}
    gts = sorted(ws.gt_test_images_dir.glob("*.png")) if ws.gt_test_images_dir.is_dir() else []
    masks = _aoi_masks(ws)
    for variant in ("refined", "base"):
        d = ws.texture_test_views_dir / variant
        if not d.is_dir():
            out[variant] = {"skipped": f"{d} not found (run o2g texture)"}
            continue
        per: dict[str, Any] = {}
        shown[variant] = []
        for g in logs.progress(gts, desc=f"eval: {variant} views", leave=False):
            p = d / g.name
            if not p.is_file():
                continue
            ref = read_image(g)
            img = read_image(p)
            matched, factor = _match_size(ref, img.shape)
            if matched is None:
                per[g.name] = {"error": f"render size {img.shape[:2]} is not the GT size "
                                        f"{read_image(g).shape[:2]} divided by an integer"}
                continue
            ref = matched
            smap = metrics.ssim_map(img, ref)  # one map for the full-frame and AOI means
            row: dict[str, Any] = {"psnr_full": metrics.psnr(img, ref),
                                   "ssim_full": metrics.masked_mean(smap),
                                   "gt_downsample": factor}
            m = masks.get(Path(g.name).stem)
            if m is not None:
                m = m.reshape(img.shape[0], factor, img.shape[1], factor).mean(axis=(1, 3)) > 0.5
                row["aoi_fraction"] = float(m.mean())
                if m.mean() < cfg.min_aoi_fraction:
                    row["excluded"] = (f"only {100 * m.mean():.0f} % of the view shows the "
                                       "reconstruction area (< "
                                       f"{100 * cfg.min_aoi_fraction:.0f} %)")
                    per[g.name] = row
                    continue
                row["psnr"], row["ssim"] = metrics.psnr(img, ref, m), metrics.masked_mean(smap, m)
            else:
                row["psnr"], row["ssim"] = row["psnr_full"], row["ssim_full"]
            row["gmsd"], row["ms_ssim"] = metrics.gmsd(img, ref, m), metrics.ms_ssim(img, ref, m)
            per[g.name] = row
            if len(shown[variant]) < cfg.report_views:
                shown[variant].append((g.name, ref, img))
        ok = {k: m for k, m in per.items() if "psnr" in m}
        full = [{"psnr": m["psnr_full"], "ssim": m["ssim_full"]} for m in ok.values()]
        out[variant] = {"views": per, "n": len(ok), "n_missing": len(gts) - len(per),
                        "n_excluded": sum("excluded" in m for m in per.values()),
                        "n_failed": sum("error" in m for m in per.values()),
                        "masked_to_aoi": bool(masks), **_means(ok.values()),
                        "full_frame": _means(full), "by_altitude": _by_altitude(ok)}
    return out, shown


def _aoi_masks(ws: Workspace) -> dict[str, np.ndarray]:
    """Per test view, the pixels whose ground-truth surface lies inside the reconstruction
    area (``geo.json`` aoi), from the GT depth of the test views.

    Test views near the edge of the scene also see ground the satellites' reconstruction
    area does not include; scoring those pixels would measure the scene's extent, not the
    reconstruction. Sky and pixels outside the area are masked out. Empty when the
    workspace has no GT test depth (real scenes: full frames are scored).
    """
    from o2g_warp.cameras import load_cameras
    from o2g_warp.geo import GeoFrame

    if not (ws.gt_test_depth_dir.is_dir() and ws.gt_test_cameras.is_file()
            and ws.geo_json.is_file()):
        return {}
    x0, y0, x1, y1 = GeoFrame.load(ws.geo_json).aoi
    out: dict[str, np.ndarray] = {}
    for cam in load_cameras(ws.gt_test_cameras):
        p = ws.gt_test_depth_dir / f"{Path(cam.name).stem}.npy"
        if not p.is_file():
            continue
        depth = np.load(p).astype(np.float64)
        if depth.shape != (cam.height, cam.width):
            continue
        xs, ys = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
        finite = np.isfinite(depth) & (depth > 0)
        X = cam.unproject(np.stack([xs, ys], -1), np.where(finite, depth, 1.0))
        out[Path(cam.name).stem] = finite & (X[..., 0] >= x0) & (X[..., 0] <= x1) & (
            X[..., 1] >= y0) & (X[..., 1] <= y1)
    return out


def _means(rows: Any) -> dict[str, float | None]:
    rows = list(rows)
    out: dict[str, float | None] = {
        "mean_psnr": float(np.mean([m["psnr"] for m in rows])) if rows else None,
        "mean_ssim": float(np.mean([m["ssim"] for m in rows])) if rows else None}
    for key in ("gmsd", "ms_ssim"):  # perceptual proxies (no LPIPS weights here)
        vals = [m[key] for m in rows if key in m and math.isfinite(m[key])]
        if vals:
            out[f"mean_{key}"] = float(np.mean(vals))
    return out


def _by_altitude(per: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Mean PSNR/SSIM per test altitude, read from view names like ``test_0200m_012.png``."""
    import re

    groups: dict[str, list[dict[str, Any]]] = {}
    for name, m in per.items():
        hit = re.search(r"_(\d+)m_", name)
        groups.setdefault(f"{int(hit.group(1))}m" if hit else "other", []).append(m)
    return {k: {"n": len(v), **_means(v)} for k, v in sorted(groups.items())}


def _match_size(ref: np.ndarray, shape: tuple[int, ...]) -> tuple[np.ndarray | None, int]:
    """Box-downsample the GT image ``ref`` by an integer factor to ``shape``.

    Renders may be made at a fraction of the GT resolution (``texture.test_view_scale``);
    the GT is then averaged over f x f blocks, the way a lower-resolution camera would see it.
    """
    if ref.shape == tuple(shape):
        return ref, 1
    h, w = shape[:2]
    if h == 0 or ref.shape[0] % h or ref.shape[1] % w or ref.shape[0] // h != ref.shape[1] // w:
        return None, 0
    f = ref.shape[0] // h
    return ref.reshape(h, f, w, f, -1).mean(axis=(1, 3)), f


def _figures(ws: Workspace, geo_arrays: dict[str, Any] | None,
             shown: dict[str, list[tuple[str, np.ndarray, np.ndarray]]]) -> list[tuple[str, str]]:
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


def pipeline_summary(ws: Workspace) -> dict[str, Any]:
    """Wall time, peak memory and step times of every stage that has a manifest."""
    from o2g_warp.manifest import read_manifest
    from o2g_warp.workspace import STAGES

    out: dict[str, Any] = {}
    for stage in STAGES:
        if stage == "eval":
            continue
        m = read_manifest(ws.stage_dir(stage))
        if m is not None:
            out[stage] = {k: m.get(k) for k in ("wall_s", "peak_rss_mb", "steps_s")}
    return out


def _overview_pictures(ws: Workspace) -> list[tuple[str, str]]:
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


def _fmt(x: Any, nd: int = 3) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) \
        else f"{x:.{nd}f}"


def _report(res: dict[str, Any], figs: list[tuple[str, str]]) -> str:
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
        meta = _load_meta(ws)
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
    figs = _figures(ws, geo_arrays, shown) + _overview_pictures(ws)
    atomic.write_json(ws.eval_metrics, _finite(res))
    md = _report(res, figs)
    atomic.write_text(ws.eval_report_md, md)
    atomic.write_text(ws.eval_report_html, markdown_to_html(md))
    return res


def _finite(obj: Any) -> Any:
    """Replace non-finite floats by None (strict JSON)."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, float | np.floating) and not math.isfinite(float(obj)):
        return None
    return obj
