"""Training pairs of the height refiner: a synthetic city's MVS cloud and its true DSM.

A training city is a workspace after ``o2g synth`` and ``o2g mvs`` with the refinement off
(seeds disjoint from every benchmark scene, see :class:`o2g_warp.dsmnet.config.DSMNetConfig`):
the fused cloud ``mvs/points.ply`` and the depth maps ``mvs/depth/*.npz``, binned onto the
grid of the ground-truth DSM ``gt/dsm.npz``, give the input, the true DSM the target. Pairs
are cached per workspace in ``dsmnet_pair.npz`` with a key of the files' digests, so a
changed cloud is binned again.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from o2g_warp.atomic import load_keyed_npz, save_npz
from o2g_warp.cameras import PinholeCamera
from o2g_warp.dsmnet.features import HEIGHT_SCALE_M, CloudFeatures, GridSpec, cloud_features
from o2g_warp.errors import InputError
from o2g_warp.manifest import file_digest
from o2g_warp.mvs.planesweep import pixel_points
from o2g_warp.pointcloud import read_points

PAIR_FILE = "dsmnet_pair.npz"
FEATURES_VERSION = 3
"""Bumped whenever the features change, so cached pairs are binned again."""


@dataclass
class Pair:
    """One city's input and target.

    Attributes:
        x: (C, H, W) float32 features.
        target: (H, W) float32 true heights above the features' ground, normalised.
        valid: (H, W) bool cells with a true height.
        name: Where it came from.
    """

    x: np.ndarray
    target: np.ndarray
    valid: np.ndarray
    name: str


def gt_grid(gt_dsm: Path) -> tuple[GridSpec, np.ndarray, np.ndarray]:
    """The grid, heights and validity of a ground-truth ``dsm.npz``.

    Raises:
        InputError: Missing file or arrays.
    """
    if not gt_dsm.is_file():
        raise InputError(gt_dsm, "ground-truth DSM not found (run `o2g synth` first)")
    with np.load(gt_dsm) as z:
        try:
            dsm, valid = z["dsm"].astype(np.float64), z["valid"].astype(bool)
            origin, gsd = z["origin"], float(z["gsd"])
        except KeyError as e:
            raise InputError(gt_dsm, f"missing array {e} (expected dsm, valid, origin, gsd)"
                             ) from None
    grid = GridSpec(float(origin[0]), float(origin[1]), gsd, dsm.shape[0], dsm.shape[1])
    return grid, dsm, valid & np.isfinite(dsm)


def depth_folder_points(folder: Path) -> Iterator[np.ndarray]:
    """World points of each depth map of an ``mvs/depth`` folder, one view at a time.

    Yields:
        (H * W, 3) float64 points (NaN where the map has no depth).

    Raises:
        InputError: A map that lacks its camera or depth, or has the wrong shapes.
    """
    for f in sorted(folder.glob("*.npz")):
        with np.load(f) as d:
            missing = [k for k in ("K", "R", "t", "depth") if k not in d.files]
            if missing:
                raise InputError(f, f"depth map lacks {', '.join(missing)}")
            depth = np.asarray(d["depth"], np.float64)
            try:
                cam = PinholeCamera(d["K"], d["R"], d["t"], depth.shape[1], depth.shape[0])
            except ValueError as e:
                raise InputError(f, f"depth map camera: {e}") from None
        yield pixel_points(cam, depth).reshape(-1, 3)


def make_pair(features: CloudFeatures, dsm: np.ndarray, valid: np.ndarray, name: str) -> Pair:
    """Pair features with the true DSM on the same grid."""
    t = np.where(valid, (dsm - features.ground) / HEIGHT_SCALE_M, 0.0).astype(np.float32)
    return Pair(features.x, t, valid, name)


def load_pair(workspace: str | Path) -> Pair:
    """The cached or freshly binned pair of one training workspace.

    Raises:
        InputError: A missing or unreadable cloud or DSM.
    """
    ws = Path(workspace)
    points, gt_dsm = ws / "mvs" / "points.ply", ws / "gt" / "dsm.npz"
    depth = ws / "mvs" / "depth"
    if not points.is_file():
        raise InputError(points, "MVS cloud of a training city not found (run `o2g mvs`)")
    maps = sorted(depth.glob("*.npz"))
    if not maps:
        raise InputError(depth, "no depth maps in a training city (run `o2g mvs`)")
    key = ":".join(file_digest(p) for p in [points, gt_dsm, *maps]) + f":{FEATURES_VERSION}"
    cached = load_keyed_npz(ws / PAIR_FILE, key)
    if cached is not None:
        return Pair(cached["x"], cached["target"], cached["valid"].astype(bool), str(ws))
    grid, dsm, valid = gt_grid(gt_dsm)
    pc = read_points(points)
    feats = cloud_features(pc.xyz, pc.rgb, grid, depth_folder_points(depth))
    pair = make_pair(feats, dsm, valid, str(ws))
    save_npz(ws / PAIR_FILE, key=np.array(key), x=pair.x, target=pair.target,
             valid=pair.valid)
    return pair


def random_crops(pairs: list[Pair], n: int, size: int, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A batch of random crops with random flips and quarter turns.

    Args:
        pairs: Cities to draw from.
        n: Batch size.
        size: Crop side (cells), at most the smallest city side.
        rng: Random source.

    Returns:
        x (n, C, size, size) float32, target (n, 1, size, size) float32,
        valid (n, 1, size, size) float32.
    """
    xs, ts, vs = [], [], []
    for _ in range(n):
        p = pairs[int(rng.integers(len(pairs)))]
        _, h, w = p.x.shape
        if h < size or w < size:
            raise ValueError(f"crop {size} larger than city {p.name} ({h} x {w})")
        r, c = int(rng.integers(h - size + 1)), int(rng.integers(w - size + 1))
        x = p.x[:, r:r + size, c:c + size]
        t = p.target[None, r:r + size, c:c + size]
        v = p.valid[None, r:r + size, c:c + size].astype(np.float32)
        k = int(rng.integers(4))
        flip = bool(rng.integers(2))
        out = []
        for a in (x, t, v):
            a = np.rot90(a, k, axes=(1, 2))
            out.append(a[:, :, ::-1] if flip else a)
        xs.append(out[0])
        ts.append(out[1])
        vs.append(out[2])
    return (np.ascontiguousarray(np.stack(xs)), np.ascontiguousarray(np.stack(ts)),
            np.ascontiguousarray(np.stack(vs)))
