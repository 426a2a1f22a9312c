"""Free-space ceilings of height columns from the MVS depth maps.

Where the fused cloud has a hole (a cell no consistent point fell in), the depth maps of
the single views often still say something: a view that sees the ground beside a wall sees
past every point of that column above the ground. The ceiling of a column is the highest
point that too few views see past (``kernels.carve.column_ceiling``); the geometry stage
starts hole cells no higher than it, so a hole beside a building becomes ground where a
view saw the ground, and stays roof where every view saw the roof.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp

from o2g_warp import logs, warp_util
from o2g_warp.errors import InputError


@dataclass
class DepthViews:
    """Depth maps with their pinhole cameras, stacked for the carving kernel.

    Attributes:
        proj: (V, 3, 3) float32 ``K R``.
        proj_t: (V, 3) float32 ``K t``.
        depth: (V, H, W) float32 camera-z depth (metres), 0 where none; padded with 0 to
            the largest view.
        sizes: (V, 2) int32 width, height of each view.
    """

    proj: np.ndarray
    proj_t: np.ndarray
    depth: np.ndarray
    sizes: np.ndarray


def load_depth_views(folder: Path, min_confidence: float = 0.3) -> DepthViews | None:
    """Read the MVS depth maps (``mvs/depth/*.npz``: K, R, t, depth, confidence).

    Args:
        folder: The depth-map folder.
        min_confidence: Pixels whose matching confidence is below this carve nothing.

    Returns:
        The stacked views, or None when the folder holds no depth map.

    Raises:
        InputError: A depth map lacks a field or its arrays disagree in size.
    """
    files = sorted(folder.glob("*.npz")) if folder.is_dir() else []
    if not files:
        return None
    proj, proj_t, depths = [], [], []
    for f in files:
        with np.load(f) as d:
            missing = [k for k in ("K", "R", "t", "depth") if k not in d.files]
            if missing:
                raise InputError(f, f"depth map lacks {', '.join(missing)}")
            K, R, t = (np.asarray(d[k], np.float64) for k in ("K", "R", "t"))
            dep = np.asarray(d["depth"], np.float32)
            if "confidence" in d.files:
                conf = d["confidence"]
                if conf.shape != dep.shape:
                    raise InputError(f, f"confidence {conf.shape} and depth {dep.shape} differ")
                dep = np.where(conf >= min_confidence, dep, 0.0).astype(np.float32)
        if K.shape != (3, 3) or R.shape != (3, 3) or t.shape != (3,) or dep.ndim != 2:
            raise InputError(f, "depth map camera or depth array has the wrong shape")
        proj.append(K @ R)
        proj_t.append(K @ t)
        depths.append(np.where(np.isfinite(dep), dep, 0.0))
    hmax = max(d.shape[0] for d in depths)
    wmax = max(d.shape[1] for d in depths)
    stack = np.zeros((len(depths), hmax, wmax), np.float32)
    for k, d in enumerate(depths):
        stack[k, :d.shape[0], :d.shape[1]] = d
    return DepthViews(np.asarray(proj, np.float32), np.asarray(proj_t, np.float32), stack,
                      np.asarray([(d.shape[1], d.shape[0]) for d in depths], np.int32))


def column_ceiling(views: DepthViews, xy: np.ndarray, z_lo: float, z_hi: float,
                   dz: float = 0.5, tol: float = 1.0, min_views: int = 1) -> np.ndarray:
    """Free-space ceiling of each column (``kernels.carve.column_ceiling``).

    Args:
        views: The depth maps.
        xy: (M, 2) column positions (world metres).
        z_lo: Lowest level (metres).
        z_hi: Highest level (metres).
        dz: Level spacing (metres).
        tol: A view must see past a point by this many metres to carve it.
        min_views: Views needed to carve a point.

    Returns:
        (M,) float64 ceilings (metres), within ``[z_lo, z_hi]``.
    """
    from o2g_warp.kernels import carve

    if not (dz > 0 and z_hi >= z_lo and tol >= 0 and min_views >= 1):
        raise ValueError(f"bad carving settings: dz {dz}, z {z_lo}..{z_hi}, tol {tol}, "
                         f"min_views {min_views}")
    pts = np.ascontiguousarray(np.asarray(xy, np.float32).reshape(-1, 2))
    if len(pts) == 0:
        return np.zeros(0)
    warp_util.init()
    device = warp_util.device()
    levels = int(np.floor((z_hi - z_lo) / dz)) + 1
    out = wp.zeros(len(pts), dtype=float, device=device)
    wp.launch(carve.column_ceiling, dim=len(pts),
              inputs=[wp.array(pts, dtype=wp.vec2, device=device), float(z_hi), float(dz),
                      levels, wp.array(views.proj, dtype=wp.mat33, device=device),
                      wp.array(views.proj_t, dtype=wp.vec3, device=device),
                      wp.array(views.depth, dtype=float, device=device),
                      wp.array(views.sizes, dtype=wp.vec2i, device=device), float(tol),
                      int(min_views)],
              outputs=[out], device=device)
    return out.numpy().astype(np.float64)


def views_for(folder: Path, carve: bool, min_confidence: float) -> DepthViews | None:
    """The depth maps the geometry stage carves with, or None when carving is off.

    With ``carve`` on and no depth map in ``folder`` (a cloud given by ``o2g mvs --points``)
    a line on stderr says that holes are filled without the ceiling.
    """
    if not carve:
        return None
    views = load_depth_views(folder, min_confidence)
    if views is None:
        logs.get("geometry").warning(f"o2g geometry: no depth maps in {folder}: holes of the "
                                     "height target are filled without the free-space "
                                     "ceiling (carve)")
    return views
