"""The geometry stage as a library call: cloud -> tiles -> optimised Z-SDFs -> one mesh, UVs, DSM.

:func:`run_geometry` reads ``ws.mvs_points`` and ``geo.json`` and writes
``ws.geometry_mesh`` (PLY, world ENU metres, watertight), ``ws.geometry_atlas``,
``ws.geometry_dsm`` (GeoTIFF with a CRS) or ``ws.geometry_dsm_npz`` (without) and pictures.
Tile work units live in ``ws.geometry_tiles_dir`` and are reused when unchanged, so an
interrupted run picks up with the tiles it had finished.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp.engine.arrays import map_arrays
from o2g_warp.errors import InputError
from o2g_warp.eval.config import EvalConfig
from o2g_warp.geo import GeoFrame
from o2g_warp.geometry import dsm as dsm_mod
from o2g_warp.geometry import pictures
from o2g_warp.geometry.atlas import ChartRunner, build_atlas
from o2g_warp.geometry.baselines import compare
from o2g_warp.geometry.carve import views_for
from o2g_warp.geometry.config import GeometryConfig
from o2g_warp.geometry.merge import MergedMesh
from o2g_warp.geometry.reconstruct import engine_config, optimise_and_merge, write_mesh_ply
from o2g_warp.geometry.targets import check_points
from o2g_warp.geometry.tiles import OUTPUT_NPZ
from o2g_warp.manifest import StepTimer, no_timer
from o2g_warp.pointcloud import read_points
from o2g_warp.workspace import Workspace


def load_inputs(ws: Workspace) -> tuple[np.ndarray, GeoFrame]:
    """The MVS points (world metres) and the geo frame, validated.

    Raises:
        InputError: Missing files, empty cloud, NaN coordinates, or no point in the AOI.
    """
    if not ws.mvs_points.is_file():
        raise InputError(ws.mvs_points, "MVS point cloud not found (run `o2g mvs` first)")
    frame = GeoFrame.load(ws.geo_json)
    pc = read_points(ws.mvs_points)
    xyz = check_points(pc.xyz, ws.mvs_points)
    x0, y0, x1, y1 = frame.aoi
    inside = (xyz[:, 0] >= x0) & (xyz[:, 0] <= x1) & (xyz[:, 1] >= y0) & (xyz[:, 1] <= y1)
    if not inside.any():
        lo, hi = xyz.min(0), xyz.max(0)
        raise InputError(ws.mvs_points, f"no point lies inside the AOI {frame.aoi} of "
                                        f"{ws.geo_json.name}: the cloud spans x {lo[0]:.1f}.."
                                        f"{hi[0]:.1f}, y {lo[1]:.1f}..{hi[1]:.1f} m")
    return xyz, frame


def point_height_grid(xyz: np.ndarray, bounds: tuple[float, float, float, float],
                      gsd: float, shape: tuple[int, int]) -> np.ndarray:
    """Max point height per DSM cell (north-up, NaN where no point), for the error map."""
    h, w = shape
    col = np.floor((xyz[:, 0] - bounds[0]) / gsd).astype(np.int64)
    row = np.floor((bounds[3] - xyz[:, 1]) / gsd).astype(np.int64)
    ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    out = np.full(h * w, -np.inf)
    np.maximum.at(out, row[ok] * w + col[ok], xyz[ok, 2])
    out[~np.isfinite(out)] = np.nan
    return out.reshape(h, w)


def _chart_runner(cfg: GeometryConfig, work_dir: Path) -> ChartRunner | None:
    """UV charts of the tile sub-meshes as engine tasks (None: the atlas's own processes)."""
    if cfg.engine == "process":
        return None

    def run(jobs: list[tuple[np.ndarray, np.ndarray, float, int]]) -> list[tuple]:
        calls: list[dict[str, Any]] = [
            {"vertices": v, "faces": f, "tpu": np.float64(t), "padding": np.int64(p)}
            for v, f, t, p in jobs]
        outs = map_arrays("o2g_warp.geometry.atlas:chart_arrays", calls,
                          [f"chart_{i:03d}" for i in range(len(calls))], work_dir,
                          engine_config(cfg), desc="uv charts")
        return [(o["vmap"], o["idx"], o["uv"], int(o["size"][0]), int(o["size"][1]))
                for o in outs]

    return run


def run_geometry(ws: Workspace, cfg: GeometryConfig, progress: bool = True,
                 timer: StepTimer = no_timer) -> dict[str, Any]:
    """Run the whole geometry stage on a workspace.

    Args:
        ws: The workspace.
        cfg: Settings.
        progress: Progress bars on stderr.
        timer: Times the named steps (:data:`o2g_warp.manifest.StepTimer`).

    Returns:
        Summary for the manifest: tile summaries, mesh counts, watertightness, atlas fill,
        DSM path and median height error (metres).
    """
    import trimesh

    with timer("load"):
        xyz, frame = load_inputs(ws)
        views = views_for(ws.mvs_depth_dir, cfg.carve, cfg.carve_min_confidence)
    merged, summaries, dirs = optimise_and_merge(xyz, frame, cfg, ws.geometry_tiles_dir,
                                                 ws.mvs_points, progress, timer, views)
    with timer("write_mesh"):
        write_mesh_ply(ws.geometry_mesh, merged.vertices, merged.faces)
        tm = trimesh.Trimesh(merged.vertices, merged.faces, process=False)
        watertight = bool(tm.is_watertight)
    out: dict[str, Any] = {"tiles": summaries, "carved": views is not None,
                           "vertices": len(merged.vertices),
                           "faces": len(merged.faces), "watertight": watertight,
                           "grid": list(merged.grid_shape)}
    if cfg.atlas:
        with timer("atlas"):
            at = build_atlas(merged.vertices, merged.faces, merged.face_tile,
                             workers=cfg.atlas_workers, hidden=merged.is_bottom,
                             runner=_chart_runner(cfg, ws.root / "geometry" / "atlas_tasks"))
            at.save(str(ws.geometry_atlas))
            out["atlas_vertices"] = len(at.vertices)
            out["atlas_fill"] = round(at.utilization, 4)
    with timer("dsm"):
        out.update(_write_dsm(ws, frame, merged, xyz, cfg))
    with timer("pictures"):
        hist = []
        for d in dirs:
            with np.load(d / OUTPUT_NPZ) as z:
                hist.append((d.name, {k[len("history_"):]: z[k] for k in z.files
                                      if k.startswith("history_")}))
        pictures.save_loss_curves(ws.geometry_pictures_dir / "losses.png", hist)
    return out


def _write_dsm(ws: Workspace, frame: GeoFrame, merged: MergedMesh, xyz: np.ndarray,
               cfg: GeometryConfig) -> dict[str, Any]:
    """DSM file and pictures; height error against the cloud in the ENU frame."""
    from o2g_warp.geo import enu_to_crs

    x0, y0, x1, y1 = frame.aoi
    enu = dsm_mod.rasterize_dsm(merged.vertices, merged.faces, cfg.dsm_gsd_m, (x0, y0, x1, y1))
    info: dict[str, Any] = {}
    if frame.epsg is not None:
        v = enu_to_crs(merged.vertices, frame)
        crs = dsm_mod.rasterize_dsm(v, merged.faces, cfg.dsm_gsd_m)
        dsm_mod.write_geotiff(ws.geometry_dsm, crs, int(frame.epsg))
        info["dsm"] = str(ws.geometry_dsm.relative_to(ws.root))
    else:
        dsm_mod.write_npz(ws.geometry_dsm_npz, enu)
        info["dsm"] = str(ws.geometry_dsm_npz.relative_to(ws.root))
    pts = point_height_grid(xyz, (x0, y0, x1, y1), cfg.dsm_gsd_m, enu.dsm.shape)
    err = np.abs(enu.dsm - pts)
    finite = err[np.isfinite(err)]
    info["median_abs_height_error_m"] = float(np.median(finite)) if finite.size else None
    info["mean_abs_height_error_m"] = float(finite.mean()) if finite.size else None
    pictures.save_mesh_render(ws.geometry_pictures_dir / "mesh_render.png", enu.dsm, enu.gsd)
    pictures.save_error_map(ws.geometry_pictures_dir / "height_error.png", err)
    return info


def run_baselines(ws: Workspace, cfg: GeometryConfig, eval_cfg: EvalConfig,
                  progress: bool = True) -> dict[str, Any]:
    """The ablation table on a workspace whose geometry stage has run (needs ``gt/``).

    Args:
        ws: The workspace.
        cfg: Geometry settings.
        eval_cfg: The eval stage's settings the meshes are scored with.
        progress: Progress bars.

    Returns:
        ``{variant: metrics}`` (see :func:`o2g_warp.geometry.baselines.compare`).
    """
    import trimesh

    xyz, frame = load_inputs(ws)
    mesh = trimesh.load(ws.geometry_mesh, process=False, force="mesh")
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(ws.geometry_mesh, "not a triangle mesh (run o2g geometry first)")
    ours = (np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))
    return compare(ws, cfg, eval_cfg, ours, xyz, frame, progress=progress)
