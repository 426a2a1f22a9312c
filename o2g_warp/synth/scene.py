"""Write a synthetic city into a scene workspace, like real data plus ground truth.

Inputs for the pipeline: ``images/`` (8-bit PNG), ``sparse/`` (COLMAP model, PINHOLE),
``geo.json`` (no CRS, AOI and z range), ``views.json`` (split, sun angles, GSD). Ground truth
under ``gt/``: mesh, exterior point cloud of the evaluation region, DSM raster, depth per
training view, test-view images, cameras and depth, per-point object/material labels,
``scene.json`` and a preview picture.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from o2g_warp import atomic, colmap_io, logs
from o2g_warp import config as cfgmod
from o2g_warp.cameras import save_cameras
from o2g_warp.geo import GeoFrame
from o2g_warp.manifest import StepTimer, no_timer
from o2g_warp.pointcloud import PointCloud, write_ply
from o2g_warp.synth import materials as M
from o2g_warp.synth.city import City, generate_city
from o2g_warp.synth.config import SynthConfig
from o2g_warp.synth.groundtruth import exterior_points
from o2g_warp.synth.protocol import fov_from_gsd, satellite_cameras, test_cameras
from o2g_warp.synth.render import RayCaster, Renderer, SatDegradation
from o2g_warp.views import ViewMeta, save_views
from o2g_warp.workspace import Workspace


def _resolve(preset: str | SynthConfig) -> tuple[SynthConfig, str]:
    if isinstance(preset, SynthConfig):
        return preset, "custom"
    return cfgmod.resolve("synth", preset), preset


def sun_angles(cfg: SynthConfig, n: int) -> np.ndarray:
    """Per-view (elevation, azimuth) in degrees, jittered deterministically by the seed.

    Returns:
        (n, 2) float64.
    """
    rng = np.random.default_rng(cfg.seed + 7919)
    j = rng.uniform(-1, 1, size=(n, 2)) * cfg.sun_jitter_deg
    el = np.clip(cfg.sun_elevation_deg + j[:, 0], 5.0, 89.0)
    return np.stack([el, (cfg.sun_azimuth_deg + j[:, 1]) % 360.0], axis=-1)


def gt_dsm(caster: RayCaster, city: City, half: float, gsd: float) -> dict[str, np.ndarray]:
    """GT DSM over ``[-half, half]^2``: first hit from above per cell.

    Returns:
        ``dsm`` (H, W) float32 metres (row 0 north), ``origin`` (x_west, y_north),
        ``gsd``, ``water`` (H, W) bool, ``valid`` (H, W) bool, ``material`` (H, W) int16,
        ``object`` (H, W) int32 (-1 where nothing is hit).
    """
    n = round(2 * half / gsd)
    z, face = caster.dsm(-half, half, gsd, (n, n), z_top=city.max_height_m + 100.0)
    mat = np.where(face >= 0, city.face_material[np.maximum(face, 0)], -1).astype(np.int16)
    return {"dsm": z.astype(np.float32), "origin": np.array([-half, half], np.float64),
            "gsd": np.float64(gsd), "water": mat == M.WATER_ID, "valid": np.isfinite(z),
            "material": mat,
            "object": np.where(face >= 0, city.face_object[np.maximum(face, 0)], -1).astype(
                np.int32)}


def _preview(ws: Workspace, dsm: dict[str, np.ndarray], sat: list[tuple[str, np.ndarray]],
             test: list[tuple[str, np.ndarray]], ids: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = 2 + min(2, len(sat)) + min(2, len(test))
    fig, axes = plt.subplots(1, panels, figsize=(3.6 * panels, 3.6))
    h = dsm["origin"][1]
    ext = (-h, h, -h, h)
    im = axes[0].imshow(dsm["dsm"], extent=ext, cmap="viridis")
    axes[0].set_title("GT DSM (m)")
    fig.colorbar(im, ax=axes[0], fraction=0.046)
    rng = np.random.default_rng(0)
    lut = rng.uniform(0.2, 1.0, size=(int(ids.max()) + 2, 3))
    axes[1].imshow(lut[ids + 1])
    axes[1].set_title("object ids (view 0)")
    k = 2
    for name, img in sat[:2] + test[:2]:
        axes[k].imshow(img)
        axes[k].set_title(name, fontsize=8)
        k += 1
    for a in axes:
        a.set_xticks([])
        a.set_yticks([])
    fig.tight_layout()
    with atomic.atomic_path(ws.gt_preview) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def _remove_stale(folder: Path, keep: set[str]) -> None:
    """Delete files of an earlier run (another preset) that this run did not write.

    ``folder`` must not lead out of the workspace (:meth:`Workspace.check_inside`); a
    stale entry that is a link is removed as a link.
    """
    if folder.is_dir():
        for p in folder.iterdir():
            if (p.is_file() or p.is_symlink()) and p.name not in keep \
                    and not p.name.startswith("."):
                atomic.remove(p)


def write_workspace(preset: str | SynthConfig, out: str | os.PathLike[str],
                    timer: StepTimer = no_timer, progress: bool = True,
                    preset_name: str | None = None) -> Workspace:
    """Generate, render and write a complete synthetic scene workspace.

    Args:
        preset: Preset name (its ``[synth]`` table) or a config.
        out: Workspace folder (created; files are replaced atomically one by one).
        timer: Times the named steps (:data:`o2g_warp.manifest.StepTimer`).
        progress: Show progress bars on stderr.
        preset_name: Name recorded in ``scene.json`` when ``preset`` is a config.

    Returns:
        The workspace.
    """
    cfg, resolved_name = _resolve(preset)
    preset_name = preset_name or resolved_name
    ws = Workspace(out)
    ws.root.mkdir(parents=True, exist_ok=True)
    ws.check_inside(*ws.stage_write_dirs("synth"))
    t0 = time.perf_counter()
    with timer("city"):
        city = generate_city(cfg.seed, cfg.extent_m, cfg.lod, cfg.block_scale,
                             cfg.lot_scale, cfg.style)
        renderer = Renderer(city, cfg.sun_elevation_deg, cfg.sun_azimuth_deg)
    cams = satellite_cameras(cfg)
    suns = sun_angles(cfg, len(cams))
    gains = 1.0 + np.random.default_rng(cfg.seed + 104729).uniform(
        -1, 1, size=(len(cams), 3)) * cfg.gain_jitter
    sat_previews: list[tuple[str, np.ndarray]] = []
    ids0 = np.zeros((1, 1), np.int32)
    with timer("render_train"):
        for k, cam in enumerate(logs.progress(cams, desc="synth: satellite views",
                                              enabled=progress)):
            degrade = (SatDegradation(cfg.blur_sigma_px, cfg.haze, noise_std=cfg.noise_std,
                                      gain=tuple(float(g) for g in gains[k]))  # type: ignore[arg-type]
                       if cfg.degrade else None)
            r = renderer.render(cam, threads=cfg.threads, degrade=degrade,
                                rng_seed=cfg.seed * 100003 + k, spp=cfg.sat_spp,
                                sun_elevation_deg=float(suns[k, 0]),
                                sun_azimuth_deg=float(suns[k, 1]))
            atomic.save_image(ws.images_dir / cam.name, r.rgb)
            atomic.save_npy(ws.gt_depth_dir / f"{Path(cam.name).stem}.npy", r.depth)
            if k < 2:
                sat_previews.append((cam.name, r.rgb))
            if k == 0:
                ids0 = r.object_id
    half = cfg.gt_half_m
    box = (-half, -half, half, half)
    with timer("ground_truth"):
        caster = RayCaster(city.vertices, city.faces)
        rng = np.random.default_rng(cfg.seed + 1)
        surf = exterior_points(caster, city.vertices, city.faces, box, cfg.gt_points_per_m2, rng)
        colors = city.object_color[city.face_object[surf.face]]
        mat = city.face_material[surf.face]
        colors = np.where((mat == M.MATERIALS["grass"])[:, None], (0.2, 0.35, 0.12), colors)
        rgb = (np.clip(colors, 0, 1) * 255 + 0.5).astype(np.uint8)
        write_ply(ws.gt_points, PointCloud(surf.xyz, rgb, surf.normals))
        atomic.save_npz(ws.gt_point_labels, object=city.face_object[surf.face].astype(np.int32),
                        material=mat.astype(np.int16))
        dsm = gt_dsm(caster, city, half, cfg.dsm_gsd_m)
        atomic.save_npz(ws.gt_dsm, **dsm)
        mesh = city.to_trimesh()
        with atomic.atomic_path(ws.gt_mesh) as tmp:
            mesh.export(tmp, file_type="ply")
    tcams = test_cameras(cfg)
    test_previews: list[tuple[str, np.ndarray]] = []
    with timer("render_test"):
        for cam in logs.progress(tcams, desc="synth: test views", enabled=progress):
            r = renderer.render(cam, threads=cfg.threads, spp=cfg.test_spp)
            atomic.save_image(ws.gt_test_images_dir / cam.name, r.rgb)
            atomic.save_npy(ws.gt_test_depth_dir / f"{Path(cam.name).stem}.npy", r.depth)
            if len(test_previews) < 2:
                test_previews.append((cam.name, r.rgb))
        save_cameras(ws.gt_test_cameras, tcams)
    with timer("scene_files"):
        _remove_stale(ws.images_dir, {c.name for c in cams})
        _remove_stale(ws.gt_depth_dir, {f"{Path(c.name).stem}.npy" for c in cams})
        _remove_stale(ws.gt_test_images_dir, {c.name for c in tcams})
        _remove_stale(ws.gt_test_depth_dir, {f"{Path(c.name).stem}.npy" for c in tcams})
        pts, cols = None, None
        if cfg.sparse_points > 0 and len(surf.xyz):
            pick = np.random.default_rng(cfg.seed + 2).choice(
                len(surf.xyz), size=min(cfg.sparse_points, len(surf.xyz)), replace=False)
            pts, cols = surf.xyz[pick], rgb[pick]
        colmap_io.write_model(ws.sparse_dir, cams, pts, cols)
        dsm_valid = dsm["dsm"][dsm["valid"]]
        zmax = float(max(city.max_height_m, dsm_valid.max() if dsm_valid.size else 0.0)) + 5.0
        a = cfg.aoi_half_m
        GeoFrame(lat_deg=cfg.lat_deg, lon_deg=cfg.lon_deg, alt_m=0.0, epsg=None,
                 aoi=(-a, -a, a, a), z_range=(-5.0, zmax),
                 extra={"source": "o2g synth", "preset": preset_name}).save(ws.geo_json)
        views = {c.name: ViewMeta(split="train", sun_elevation_deg=float(suns[k, 0]),
                                  sun_azimuth_deg=float(suns[k, 1]), date=None,
                                  gsd_m=cfg.sat_gsd_m,
                                  extra={"heading": c.meta["heading"],
                                         "off_nadir_deg": cfg.sat_off_nadir_deg,
                                         "colour_gain": [float(g) for g in gains[k]]})
                 for k, c in enumerate(cams)}
        save_views(ws.views_json, views)
        in_box = dsm["dsm"][dsm["valid"]]
        shapes: dict[str, int] = {}
        for bld in city.buildings:
            shapes[bld["shape"]] = shapes.get(bld["shape"], 0) + 1
        meta = {
            "preset": preset_name, "seed": cfg.seed, "lod": cfg.lod, "extent_m": cfg.extent_m,
            "config": asdict(cfg),
            "eval_region": {"xmin": -half, "ymin": -half, "xmax": half, "ymax": half,
                            "zmin": float(in_box.min()) - 1.0 if in_box.size else -1.0,
                            "zmax": float(in_box.max()) + 1.0 if in_box.size else 1.0},
            "normalisation": {
                "definition": "evaluation region mapped to [-1, 1] by its longest horizontal "
                              "half side: x_norm = (x - center) / scale_m",
                "center": [0.0, 0.0, 0.0], "scale_m": half},
            "sat_fov_x_deg": fov_from_gsd(cfg.sat_altitude_m, cfg.sat_width, cfg.sat_gsd_m),
            "counts": {"faces": city.num_faces, "buildings": len(city.buildings),
                       "objects": len(city.object_kind), "train_views": len(cams),
                       "test_views": len(tcams), "gt_points": len(surf.xyz)},
            "building_shapes": shapes,
            "non_25d_objects": [{"id": i, "kind": city.object_kind[i]} for i in city.non_25d],
            "materials": M.MATERIALS,
            "object_kinds": city.object_kind,
            "seconds": round(time.perf_counter() - t0, 2),
        }
        atomic.write_json(ws.gt_meta, meta)
        _preview(ws, dsm, sat_previews, test_previews, ids0)
    return ws
