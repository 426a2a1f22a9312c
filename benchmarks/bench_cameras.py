"""Benchmark of the cameras stage on JAX_068: pinhole fit errors and tie-point figures.

Run from the repository root (needs ../shared/data/jax068)::

    python benchmarks/bench_cameras.py            # prints and writes results/cameras.md

Measures, all in the same run:

1. Pinhole fit vs RPC over each crop (mean / max px on the check grid), rpc_ba and rpc_raw.
2. The 5002 ECEF tie points of ``rpc_ba/pts3d.npy`` projected through the adjusted RPCs and
   through our fitted pinholes (px).
3. Tie-point residuals of the provided adjusted RPCs (pts3d vs their keypoints).
4. Our bundle adjustment starting from ``rpc_raw``: our SIFT tie points before/after, and the
   provided keypoint tracks re-triangulated with (a) pinholes fitted to the raw RPCs, (b) our
   adjusted pinholes, (c) pinholes fitted to the provided adjusted RPCs.
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from o2g_warp.atomic import save_image, write_text
from o2g_warp.geo import ecef_to_enu, ecef_to_geodetic
from o2g_warp.sat import bundle as B
from o2g_warp.sat.config import CamerasConfig
from o2g_warp.sat.fit import fit_pinhole
from o2g_warp.sat.io import read_pixels, read_satnerf_json, to_display_rgb
from o2g_warp.sat.rpc import RPC_TO_PINHOLE_PX
from o2g_warp.sat.scene import scene_frame

ROOT = Path(__file__).resolve().parents[1]
JAX = ROOT.parent / "shared" / "data" / "jax068"


def fmt(d: dict[str, float]) -> str:
    return (f"mean {d['mean']:.3f}, median {d['median']:.3f}, p90 {d['p90']:.3f}, "
            f"max {d['max']:.2f} px (n = {d['count']})")


NOTES_MARK = "## Notes"


def save(path: Path, lines: list[str]) -> None:
    """Write the results, keeping a hand-written ``## Notes`` section of the old file."""
    notes = ""
    if path.is_file():
        old = path.read_text(encoding="utf-8")
        if NOTES_MARK in old:
            notes = "\n" + old[old.index(NOTES_MARK):]
    write_text(path, "\n".join(lines) + "\n" + notes)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-bundle", action="store_true", help="skip part 4 (SIFT + BA)")
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results" /
                    "cameras.md")
    args = ap.parse_args()
    if not JAX.is_dir():
        print(f"JAX_068 not found at {JAX}", file=sys.stderr)
        return 1
    cfg = CamerasConfig()
    lines: list[str] = []

    def out(s: str = "") -> None:
        print(s)
        lines.append(s)

    out("# Cameras stage on JAX_068 (DFC2019, 19 WorldView-3 crops)")
    out()
    out("Command: `python benchmarks/bench_cameras.py` (repository root)")
    out(f"Date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; machine: "
        f"{platform.machine()}, 2 CPU cores, 24 GiB, no GPU, shared with other jobs while "
        "measured (timings are pessimistic).")
    out(f"Settings: CamerasConfig defaults (fit grid {cfg.fit_grid}^2 x {cfg.fit_levels} "
        f"heights; check grid {2 * cfg.fit_grid - 1}^2 x {cfg.fit_levels - 1}, interleaved).")
    out()
    sats = {k: [read_satnerf_json(p, JAX / "images") for p in sorted((JAX / k).glob("*.json"))]
            for k in ("rpc_ba", "rpc_raw")}
    frame = scene_frame(sats["rpc_ba"])
    out(f"Frame: origin lat {frame.lat_deg:.6f}, lon {frame.lon_deg:.6f}, alt "
        f"{frame.alt_m:.1f} m; EPSG {frame.epsg}; AOI {np.round(frame.aoi, 1).tolist()} m.")
    out()
    # 1. Fit errors.
    fits = {}
    out("## 1. Pinhole fit vs RPC over each crop (px)")
    out()
    out("| image | ba mean | ba max | raw mean | raw max | fit time (s) |")
    out("|---|---|---|---|---|---|")
    for k in ("rpc_ba", "rpc_raw"):
        fits[k] = []
        for s in sats[k]:
            t0 = time.perf_counter()
            cam, rep = fit_pinhole(s, frame, cfg.fit_grid, cfg.fit_levels)
            fits[k].append((cam, rep, time.perf_counter() - t0))
    for (c1, r1, t1), (_, r2, _) in zip(fits["rpc_ba"], fits["rpc_raw"], strict=True):
        out(f"| {c1.name} | {r1.mean_px:.4f} | {r1.max_px:.4f} | {r2.mean_px:.4f} | "
            f"{r2.max_px:.4f} | {t1:.2f} |")
    for k in ("rpc_ba", "rpc_raw"):
        m = [r.mean_px for _, r, _ in fits[k]]
        x = [r.max_px for _, r, _ in fits[k]]
        out(f"\n{k}: mean of means {np.mean(m):.4f} px, worst mean {max(m):.4f} px, worst max "
            f"{max(x):.4f} px (targets: < 0.05 and < 0.2 on every crop; EOGS reports ~0.012 "
            "px for an affine approximation).")
    out()
    # 2. pts3d through RPC vs pinhole.
    ecef = np.load(JAX / "rpc_ba" / "pts3d.npy")
    lon, lat, alt = ecef_to_geodetic(ecef)
    enu = ecef_to_enu(ecef, frame)
    worst, allerr = 0.0, []
    for s, (cam, _, _) in zip(sats["rpc_ba"], fits["rpc_ba"], strict=True):
        ids = s.keypoint_ids
        c, r = s.rpc.project(lon[ids], lat[ids], alt[ids])
        uv = cam.project(enu[ids])[0]
        d = np.hypot(uv[:, 0] - c - RPC_TO_PINHOLE_PX, uv[:, 1] - r - RPC_TO_PINHOLE_PX)
        worst = max(worst, float(d.max()))
        allerr.append(d)
    e = np.concatenate(allerr)
    out("## 2. Tie points (pts3d.npy) through adjusted RPCs vs our fitted pinholes")
    out()
    out(f"{len(e)} observations: mean {e.mean():.4f} px, max {worst:.4f} px (target < 0.5).")
    out()
    # 3. Provided BA residuals.
    res = []
    for s in sats["rpc_ba"]:
        c, r = s.rpc.project(lon[s.keypoint_ids], lat[s.keypoint_ids], alt[s.keypoint_ids])
        res.append(np.hypot(c - s.keypoints[:, 0], r - s.keypoints[:, 1]))
    res_a = np.concatenate(res)
    out("## 3. Residuals of the provided adjusted RPCs (pts3d vs their keypoints)")
    out()
    out(fmt(B.error_stats(res_a)))
    out()
    if args.no_bundle:
        save(args.results, lines)
        return 0
    # 4. Our bundle adjustment from the raw RPCs.
    out("## 4. Bundle adjustment from rpc_raw (our SIFT tie points, pycolmap CPU)")
    out()
    raw_cams = [c for c, _, _ in fits["rpc_raw"]]
    with tempfile.TemporaryDirectory() as tmp:
        for s in sats["rpc_raw"]:
            save_image(Path(tmp) / s.name, to_display_rgb(read_pixels(s.image_path))[0])
        t0 = time.perf_counter()
        new, _pts, _tr, rep = B.bundle_adjust(
            raw_cams, Path(tmp), max_size=cfg.sift_max_size, max_features=4000,
            min_track_length=cfg.min_track_length, max_reproj_px=cfg.max_reproj_px,
            max_iter=cfg.ba_iterations, threads=cfg.threads)
        t_ba = time.perf_counter() - t0
    out(f"Settings: SIFT max side {cfg.sift_max_size}, 4000 features, outliers > "
        f"{cfg.max_reproj_px} px removed, {cfg.ba_iterations} LM iterations max.")
    times = {k: round(v, 1) for k, v in rep.times_s.items()}
    out(f"{rep.pairs_verified} verified pairs, {rep.n_points} tie points, "
        f"{rep.n_observations} observations; times {times} s, total {t_ba:.1f} s.")
    out()
    out(f"- before (pinholes fitted to rpc_raw): {fmt(rep.before)}")
    out(f"- after: {fmt(rep.after)}")
    out("- pointing correction per image (px at the tie-point centroid): "
        + ", ".join(f"{Path(k).stem[-7:-4]}: {v:.1f}" for k, v in
                    rep.pointing_correction_px.items()))
    out()
    ba = sats["rpc_ba"]
    ci = np.concatenate([np.full(len(s.keypoint_ids), i) for i, s in enumerate(ba)])
    pi = np.concatenate([s.keypoint_ids for s in ba])
    uv = np.concatenate([s.keypoints for s in ba]) + RPC_TO_PINHOLE_PX
    tracks, _ = B.Tracks(ci, pi, uv, len(ecef)).subset(np.ones(len(ci), bool), 2)
    out("Provided keypoint tracks, re-triangulated with each camera set (same observations):")
    out()
    for label, cams in (("pinholes fitted to rpc_raw", raw_cams),
                        ("our adjusted pinholes (from rpc_raw)", new),
                        ("pinholes fitted to rpc_ba", [c for c, _, _ in fits["rpc_ba"]])):
        P = B.triangulate(cams, tracks)
        out(f"- {label}: {fmt(B.error_stats(B.reprojection_errors(cams, P, tracks)))}")
    out()
    out("Target: residuals after our adjustment within 2x of those of the provided adjusted "
        "RPCs (section 3, and the last line above).")
    save(args.results, lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
