"""Build a scene workspace from satellite images with RPC cameras (the ``cameras`` stage).

Order of work (every input is read and checked before anything is written, and each
output is written atomically, so a bad file or an interruption leaves no partial scene):

1. Read all camera files (Sat-NeRF JSON in ``rpc_dir``, or GeoTIFF RPC tags when no
   ``rpc_dir`` is given); collect every per-file problem and refuse them together.
2. Local frame: the area of interest is the ground region (at the scene's mid height) seen
   by at least half of the images (at least two where there are two or more); the ENU
   origin is its centre at the median of the images' lowest heights; the UTM zone of that
   centre is the scene's metric CRS.
3. Pinhole fit per image (:mod:`o2g_warp.sat.fit`).
4. Radiometric scaling to 8-bit PNG (:func:`o2g_warp.sat.io.to_display_rgb`).
5. Optional bundle adjustment on tie points (:mod:`o2g_warp.sat.bundle`).
6. Write ``images/``, ``sparse/``, ``geo.json``, ``views.json``, the held-out views in
   ``gt/test/`` and the reports (``cameras/report.json``, a picture, the RPCs as used).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from o2g_warp import colmap_io, logs
from o2g_warp.atomic import atomic_dir, atomic_path, save_image, write_json
from o2g_warp.cameras import PinholeCamera, save_cameras
from o2g_warp.errors import InputError
from o2g_warp.geo import GeoFrame, enu_to_geodetic, geodetic_to_enu, utm_epsg_for
from o2g_warp.sat.bundle import BundleReport, bundle_adjust
from o2g_warp.sat.config import CamerasConfig
from o2g_warp.sat.fit import FitReport, fit_pinhole
from o2g_warp.sat.io import (
    SatImage,
    read_geotiff_rpc,
    read_pixels,
    read_satnerf_json,
    to_display_rgb,
)
from o2g_warp.sat.rpc import RPC_TO_PINHOLE_PX
from o2g_warp.views import ViewMeta, save_views
from o2g_warp.workspace import Workspace

_RASTER_EXT = (".tif", ".tiff", ".ntf", ".jp2")


@dataclass
class CamerasResult:
    """What :func:`build_workspace` produced.

    Attributes:
        frame: The scene's local frame.
        cameras: Final pinhole cameras (sorted by name).
        fits: Per-image fit reports.
        bundle: Bundle adjustment report, or None when it did not run.
        n_points: Tie points written to ``sparse/``.
        views: Per-image metadata as written.
        notes: Messages worth printing.
    """

    frame: GeoFrame
    cameras: list[PinholeCamera]
    fits: list[FitReport]
    bundle: BundleReport | None
    n_points: int
    views: dict[str, ViewMeta]
    notes: list[str] = field(default_factory=list)


# Inputs ------------------------------------------------------------------------------------
def collect_inputs(images_dir: str | os.PathLike[str], rpc_dir: str | os.PathLike[str] | None,
                   alt_margin_m: float = 0.0) -> list[SatImage]:
    """Read every camera of a scene; all problems are reported together.

    Args:
        images_dir: Folder with the images.
        rpc_dir: Folder with Sat-NeRF ``.json`` files, or None to read GeoTIFF RPC tags of
            every raster in ``images_dir``.
        alt_margin_m: Widening of each image's altitude range (metres).

    Returns:
        Images sorted by name.

    Raises:
        InputError: No inputs, or one line per bad file.
    """
    img_dir = Path(images_dir)
    if not img_dir.is_dir():
        raise InputError(img_dir, "images folder not found")
    if rpc_dir is not None:
        rdir = Path(rpc_dir)
        if not rdir.is_dir():
            raise InputError(rdir, "RPC folder not found")
        files = sorted(rdir.glob("*.json"))
        if not files:
            raise InputError(rdir, "no .json RPC files in this folder")
    else:
        files = sorted(p for p in img_dir.iterdir() if p.suffix.lower() in _RASTER_EXT)
        if not files:
            raise InputError(img_dir, "no GeoTIFF images (and no --rpc folder given)")
    sats: list[SatImage] = []
    problems: list[InputError] = []
    for f in files:
        try:
            sats.append(read_satnerf_json(f, img_dir) if rpc_dir is not None
                        else read_geotiff_rpc(f))
        except InputError as e:
            problems.append(e)
    if problems:
        lines = "; ".join(str(e) for e in problems)
        raise InputError(problems[0].path, f"{len(problems)} bad camera file(s): {lines}")
    names = [s.name for s in sats]
    if len(set(names)) != len(names):
        raise InputError(rpc_dir or img_dir, "two camera files name the same image")
    for s in sats:
        s.min_alt -= alt_margin_m
        s.max_alt += alt_margin_m
    return sorted(sats, key=lambda s: s.name)


def read_split(rpc_dir: Path | None, sats: Sequence[SatImage]) -> dict[str, str]:
    """Train/test split from ``train.txt`` / ``test.txt`` beside or above ``rpc_dir``.

    Lines name camera or image files; the stem is what counts. Images listed in neither
    file are "train". Without the files every image is "train".
    """
    split = {s.name: "train" for s in sats}
    if rpc_dir is None:
        return split
    by_stem = {Path(s.name).stem: s.name for s in sats}
    for folder in (rpc_dir, rpc_dir.parent):
        test = folder / "test.txt"
        if test.is_file():
            for line in test.read_text(encoding="utf-8").split():
                stem = Path(line.strip()).stem
                if stem in by_stem:
                    split[by_stem[stem]] = "test"
            break
    return split


# Frame -------------------------------------------------------------------------------------
def _inside(sat: SatImage, lon: np.ndarray, lat: np.ndarray, alt: float) -> np.ndarray:
    col, row = sat.rpc.project(lon, lat, alt)
    return ((col >= -0.5) & (col <= sat.width - 0.5) & (row >= -0.5)
            & (row <= sat.height - 0.5))


def scene_frame(sats: Sequence[SatImage], grid: int = 80) -> GeoFrame:
    """Local frame and area of interest of a set of images (see the module notes).

    Args:
        sats: The images.
        grid: Ground samples per axis used to measure coverage.

    Returns:
        The frame (ENU origin at the AOI centre, UTM EPSG, AOI and z range in metres).

    Raises:
        InputError: When no ground region is seen by enough images.
    """
    z_lo = float(np.median([s.min_alt for s in sats]))
    z_mid = 0.5 * (min(s.min_alt for s in sats) + max(s.max_alt for s in sats))
    lon0, lat0 = zip(*(s.rpc.localize((s.width - 1) / 2, (s.height - 1) / 2, z_mid)
                       for s in sats), strict=True)
    f0 = GeoFrame(float(np.mean(lat0)), float(np.mean(lon0)), z_lo)
    corners = []
    for s in sats:
        c = np.array([-0.5, s.width - 0.5, s.width - 0.5, -0.5])
        r = np.array([-0.5, -0.5, s.height - 0.5, s.height - 0.5])
        for z in (s.min_alt, s.max_alt):
            lon, lat = s.rpc.localize(c, r, z)
            corners.append(geodetic_to_enu(lon, lat, z, f0))
    pts = np.concatenate(corners)
    xs = np.linspace(pts[:, 0].min(), pts[:, 0].max(), grid)
    ys = np.linspace(pts[:, 1].min(), pts[:, 1].max(), grid)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    enu = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z_mid - z_lo)], -1)
    lon, lat, alt = enu_to_geodetic(enu, f0)
    count = np.sum([_inside(s, lon, lat, float(alt.mean())) for s in sats], axis=0)
    need = min(len(sats), max(2, math.ceil(len(sats) / 2))) if len(sats) > 1 else 1
    seen = np.asarray(count >= need)
    if not seen.any():
        raise InputError(None, f"no ground region is seen by {need} of the {len(sats)} "
                               "images: do the RPCs belong to one scene?")
    # Re-centre on the AOI.
    lon_c, lat_c, _ = enu_to_geodetic(
        np.array([[0.5 * (enu[seen, 0].min() + enu[seen, 0].max()),
                   0.5 * (enu[seen, 1].min() + enu[seen, 1].max()), 0.0]]), f0)
    frame = GeoFrame(float(lat_c[0]), float(lon_c[0]), z_lo)
    kept = geodetic_to_enu(lon[seen], lat[seen], alt[seen], frame)
    step = max(xs[1] - xs[0], ys[1] - ys[0])
    frame.aoi = (float(kept[:, 0].min() - step / 2), float(kept[:, 1].min() - step / 2),
                 float(kept[:, 0].max() + step / 2), float(kept[:, 1].max() + step / 2))
    frame.z_range = (float(min(s.min_alt for s in sats) - z_lo),
                     float(max(s.max_alt for s in sats) - z_lo))
    frame.epsg = utm_epsg_for(frame.lat_deg, frame.lon_deg)
    frame.extra = {"source": "o2g cameras", "coverage_images_needed": need,
                   "origin_alt": "median of the images' lowest heights (ellipsoidal)"}
    return frame


def view_geometry(sat: SatImage, cam: PinholeCamera, frame: GeoFrame) -> dict[str, float]:
    """GSD (m/px) and off-nadir angle (degrees) at the AOI centre."""
    lon, lat = frame.lon_deg, frame.lat_deg
    z = frame.alt_m + 0.5 * (frame.z_range[0] + frame.z_range[1])
    c, r = sat.rpc.project(lon, lat, z)
    lo, la = sat.rpc.localize(np.array([c, c + 1, c]), np.array([r, r, r + 1]), z)
    p = geodetic_to_enu(lo, la, z, frame)
    gsd = 0.5 * (np.linalg.norm(p[1] - p[0]) + np.linalg.norm(p[2] - p[0]))
    ray = cam.center - p[0]
    off = math.degrees(math.acos(float(ray[2] / np.linalg.norm(ray))))
    return {"gsd_m": float(gsd), "off_nadir_deg": off}


# Reports -----------------------------------------------------------------------------------
def plot_report(path: Path, fits: Sequence[FitReport], bundle: BundleReport | None,
                errors_before: np.ndarray | None, errors_after: np.ndarray | None) -> None:
    """Picture: fit errors per image and, when run, tie-point errors before/after."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ncol = 2 if bundle is not None and errors_before is not None else 1
    fig, axes = plt.subplots(1, ncol, figsize=(6.5 * ncol, 4.2), squeeze=False)
    ax = axes[0, 0]
    idx = np.arange(len(fits))
    ax.bar(idx - 0.2, [f.mean_px for f in fits], 0.4, label="mean")
    ax.bar(idx + 0.2, [f.max_px for f in fits], 0.4, label="max")
    ax.set_xticks(idx, [Path(f.name).stem[-7:] for f in fits], rotation=90, fontsize=7)
    ax.set_ylabel("pinhole vs RPC (px)")
    ax.set_title("Pinhole fit error over each crop")
    ax.legend()
    if ncol == 2 and errors_before is not None and errors_after is not None:
        ax = axes[0, 1]
        hi = max(float(np.percentile(errors_before, 99)), 1e-3)
        bins = np.linspace(0, hi, 50)
        ax.hist(errors_before, bins, alpha=0.6, label=f"before ({np.mean(errors_before):.2f})")
        ax.hist(errors_after, bins, alpha=0.6, label=f"after ({np.mean(errors_after):.2f})")
        ax.set_xlabel("tie-point reprojection error (px)")
        ax.set_title("Bundle adjustment (mean in legend)")
        ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


# Main --------------------------------------------------------------------------------------
def wants_bundle(cfg: CamerasConfig, sats: Sequence[SatImage]) -> bool:
    """Whether to adjust: "on"/"off", or "auto" = when the RPCs look unadjusted.

    Sat-NeRF files that carry ``keypoints`` come from a bundle adjustment already; files
    without them, and GeoTIFF vendor tags, are taken as raw.
    """
    if cfg.bundle != "auto":
        return cfg.bundle == "on"
    return not all(s.keypoints is not None for s in sats)


def build_workspace(images_dir: str | os.PathLike[str],
                    rpc_dir: str | os.PathLike[str] | None, ws: Workspace,
                    cfg: CamerasConfig, progress: bool = True) -> CamerasResult:
    """Run the whole stage (see the module notes).

    Args:
        images_dir: Source images.
        rpc_dir: Sat-NeRF JSON folder, or None for GeoTIFF RPC tags.
        ws: Target workspace (created if missing).
        cfg: Stage settings.
        progress: Show progress bars.

    Returns:
        What was produced.

    Raises:
        InputError: Bad inputs (nothing is written then) or a camera that an RPC does not
            fit within ``cfg.max_fit_mean_px``.
    """
    rdir = None if rpc_dir is None else Path(rpc_dir)
    sats = collect_inputs(images_dir, rdir, cfg.alt_margin_m)
    try:
        frame = scene_frame(sats)
    except ValueError as e:
        raise InputError(rdir or Path(images_dir),
                         f"cannot place the images on the ground ({e})") from e
    notes: list[str] = []
    cams, fits = _fit_all(sats, frame, cfg, progress)
    images: dict[str, np.ndarray] = {}
    radiometry: dict[str, dict[str, Any]] = {}
    for s in logs.progress(sats, desc="radiometry", enabled=progress, leave=False):
        rgb, info = to_display_rgb(read_pixels(s.image_path), cfg.radiometry_percentiles,
                                   s.image_path)
        if rgb.shape[:2] != (s.height, s.width):
            raise InputError(s.image_path, f"image is {rgb.shape[1]}x{rgb.shape[0]}, its RPC "
                                           f"file says {s.width}x{s.height}")
        images[s.name] = rgb
        radiometry[s.name] = info
    split = (read_split(rdir, sats) if cfg.split == "files"
             else {sat.name: "train" for sat in sats})
    bundle_rep: BundleReport | None = None
    points = np.zeros((0, 3))
    colors = np.zeros((0, 3), np.uint8)
    e_before = e_after = None
    ws.root.mkdir(parents=True, exist_ok=True)
    with atomic_dir(ws.images_dir) as tmp_images:
        for name, rgb in images.items():
            save_image(tmp_images / name, rgb)
        if wants_bundle(cfg, sats) and len(sats) >= 2:
            from o2g_warp.sat.bundle import match_images

            matched = match_images(tmp_images, [c.name for c in cams], cfg.sift_max_size,
                                   cfg.sift_max_features, cfg.threads)

            def run_ba(cams_in: list[PinholeCamera]) -> Any:
                return bundle_adjust(
                    cams_in, tmp_images, min_track_length=cfg.min_track_length,
                    max_reproj_px=cfg.max_reproj_px, max_iter=cfg.ba_iterations,
                    threads=cfg.threads, matched=matched)

            cams_ba, points, tracks, bundle_rep = run_ba(cams)
            loose = [s for s in sats if s.extra.get("alt_range_source") == "rpc_box"]
            if cfg.alt_from_tie_points and loose and bundle_rep.n_points >= 20:
                lo, hi = (float(v) + frame.alt_m
                          for v in np.percentile(points[:, 2], [0.5, 99.5]))
                pad = 0.2 * (hi - lo) + 10.0
                for s in loose:
                    s.min_alt, s.max_alt = max(s.min_alt, lo - pad), min(s.max_alt, hi + pad)
                notes.append(f"altitude range of {len(loose)} image(s) taken from the tie "
                             f"points: [{lo - pad:.0f}, {hi + pad:.0f}] m (was the RPC box)")
                frame = scene_frame(sats)
                cams, fits = _fit_all(sats, frame, cfg, progress)
                cams_ba, points, tracks, bundle_rep = run_ba(cams)
            cams = cams_ba
            if bundle_rep.n_points:
                colors = _point_colors(images, cams, points, tracks)
                e_before, e_after = bundle_rep.errors_before, bundle_rep.errors_after
            else:
                notes.append("bundle adjustment found no tie points; fitted cameras kept")
        if bundle_rep is None and rdir is not None:
            points, colors = provided_tie_points(rdir, sats, cams, frame, images)
            if len(points):
                notes.append(f"sparse/ holds the {len(points)} tie points of "
                             f"{rdir / 'pts3d.npy'}")
        colmap_io.write_model(ws.sparse_dir, cams, points if len(points) else None,
                              colors if len(points) else None)
    frame.save(ws.geo_json)
    views: dict[str, ViewMeta] = {}
    for s, cam, fit in zip(sats, cams, fits, strict=True):
        geom = view_geometry(s, cam, frame)
        views[s.name] = ViewMeta(
            split=split[s.name], sun_elevation_deg=s.sun_elevation_deg,
            sun_azimuth_deg=s.sun_azimuth_deg, date=s.date, gsd_m=geom["gsd_m"],
            extra={"off_nadir_deg": geom["off_nadir_deg"], "fit_mean_px": fit.mean_px,
                   "fit_max_px": fit.max_px, "radiometry": radiometry[s.name],
                   "source_image": str(s.image_path.resolve()), **s.extra})
    save_views(ws.views_json, views)
    test = [c for c in cams if split[c.name] == "test"]
    if test:
        with atomic_dir(ws.gt_test_images_dir) as tmp_test:
            for c in test:
                save_image(tmp_test / c.name, images[c.name])
        save_cameras(ws.gt_test_cameras, test)
    _write_reports(ws, sats, fits, bundle_rep, frame, e_before, e_after)
    return CamerasResult(frame, cams, fits, bundle_rep, len(points), views, notes)


def provided_tie_points(rpc_dir: Path, sats: Sequence[SatImage],
                        cams: Sequence[PinholeCamera], frame: GeoFrame,
                        images: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Tie points that came with adjusted Sat-NeRF cameras (``pts3d.npy``, ECEF metres).

    Returns:
        points: (N, 3) ENU metres of the points observed by at least one image (empty when
            the file is absent or no image has keypoints).
        colors: (N, 3) uint8 mean colour over the keypoint observations.

    Raises:
        InputError: Malformed ``pts3d.npy`` or keypoint indices out of range.
    """
    from o2g_warp.geo import ecef_to_enu
    from o2g_warp.sat.bundle import Tracks

    path = rpc_dir / "pts3d.npy"
    if not path.is_file() or not any(s.keypoints is not None for s in sats):
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    try:
        ecef = np.load(path).astype(np.float64)
    except (OSError, ValueError) as e:
        raise InputError(path, f"cannot read tie points ({e})") from e
    if ecef.ndim != 2 or ecef.shape[1] != 3 or not np.all(np.isfinite(ecef)):
        raise InputError(path, f"expected a finite (N, 3) array, got shape {ecef.shape}")
    cam_idx, pt_idx, uv = [], [], []
    for i, s in enumerate(sats):
        if s.keypoints is None or s.keypoint_ids is None:
            continue
        if len(s.keypoint_ids) and (s.keypoint_ids.min() < 0
                                    or s.keypoint_ids.max() >= len(ecef)):
            raise InputError(s.rpc_path, f"keypoint index out of range for {path.name} "
                                         f"({len(ecef)} points)")
        cam_idx.append(np.full(len(s.keypoint_ids), i))
        pt_idx.append(s.keypoint_ids)
        uv.append(s.keypoints + RPC_TO_PINHOLE_PX)
    tr = Tracks(np.concatenate(cam_idx), np.concatenate(pt_idx), np.concatenate(uv),
                len(ecef))
    tr, old = tr.subset(np.ones(len(tr.cam_idx), bool), min_len=1)
    points = ecef_to_enu(ecef[old], frame)
    return points, _point_colors(images, cams, points, tr)


def _fit_all(sats: Sequence[SatImage], frame: GeoFrame, cfg: CamerasConfig, progress: bool
             ) -> tuple[list[PinholeCamera], list[FitReport]]:
    """Fit every image (2 threads), refusing cameras the RPC does not fit well enough."""
    from concurrent.futures import ThreadPoolExecutor

    def fit_one(sat: SatImage) -> tuple[PinholeCamera, FitReport]:
        try:
            return fit_pinhole(sat, frame, cfg.fit_grid, cfg.fit_levels)
        except (ValueError, np.linalg.LinAlgError) as e:
            raise InputError(sat.rpc_path, f"cannot fit a pinhole to this RPC ({e})") from e

    with ThreadPoolExecutor(max(1, cfg.threads)) as pool:
        fitted = list(logs.progress(pool.map(fit_one, sats), total=len(sats), desc="fit pinholes",
                           enabled=progress, leave=False))
    cams, fits = [], []
    for s, (cam, rep) in zip(sats, fitted, strict=True):
        if not rep.mean_px <= cfg.max_fit_mean_px:
            raise InputError(s.rpc_path, f"pinhole fit error {rep.mean_px:.3f} px exceeds "
                                         f"max_fit_mean_px = {cfg.max_fit_mean_px}")
        cams.append(cam)
        fits.append(rep)
    return cams, fits


def _point_colors(images: dict[str, np.ndarray], cams: Sequence[PinholeCamera],
                  points: np.ndarray, tracks: Any) -> np.ndarray:
    """(N, 3) uint8 mean colour of each tie point over its observations."""
    acc = np.zeros((len(points), 3))
    cnt = np.zeros(len(points))
    for i, c in enumerate(cams):
        sel = tracks.cam_idx == i
        img = images[c.name]
        uv = np.floor(tracks.uv[sel]).astype(int)
        u = np.clip(uv[:, 0], 0, img.shape[1] - 1)
        v = np.clip(uv[:, 1], 0, img.shape[0] - 1)
        np.add.at(acc, tracks.point_idx[sel], img[v, u])
        np.add.at(cnt, tracks.point_idx[sel], 1)
    return (np.clip(acc / np.maximum(cnt, 1)[:, None], 0, 1) * 255 + 0.5).astype(np.uint8)


def _write_reports(ws: Workspace, sats: Sequence[SatImage], fits: Sequence[FitReport],
                   bundle: BundleReport | None, frame: GeoFrame,
                   e_before: np.ndarray | None, e_after: np.ndarray | None) -> None:
    fit_list = [f.to_dict() for f in fits]
    report: dict[str, Any] = {
        "frame": asdict(frame),
        "pixel_convention": f"pinhole pixel = RPC (col, row) + {RPC_TO_PINHOLE_PX}",
        "fit": {"per_image": fit_list,
                "mean_of_means_px": float(np.mean([f.mean_px for f in fits])),
                "worst_mean_px": float(max(f.mean_px for f in fits)),
                "worst_max_px": float(max(f.max_px for f in fits))},
        "bundle": None if bundle is None else bundle.to_dict(),
    }
    write_json(ws.cameras_report, report)
    for s in sats:
        write_json(ws.cameras_rpc_dir / f"{Path(s.name).stem}.json", {
            "img": s.name, "width": s.width, "height": s.height, "min_alt": s.min_alt,
            "max_alt": s.max_alt, "rpc": s.rpc.to_dict(),
            "note": "RPC in the pixel frame of images/<img> (RPC convention); before "
                    "bundle adjustment"})
    plot_report(ws.cameras_fit_png, fits, bundle, e_before, e_after)
