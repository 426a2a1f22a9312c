"""Fusion in tiles of the area of interest: the cloud of :func:`o2g_warp.mvs.fusion.fuse`
without any process holding every depth map's points (``[mvs] fusion_tile_m`` > 0).

Steps 1, 3, 4 and 6 are sets of engine tasks (:mod:`o2g_warp.engine`,
``[mvs] engine``) with an output folder under the work folder and the engine's
``task.json`` marker, so a finished view or tile is skipped on a re-run:

1. ``views/<stem>/`` (:func:`view_task`): one reference view checked against its
   neighbours (:func:`o2g_warp.mvs.fusion.view_points`). Its kept points inside the AOI,
   their colours and their order in the view go to ``points.npz`` in buckets of a fixed
   grid (:data:`BUCKETS_PER_TILE` per tile edge, :func:`write_buckets`), so that a tile
   reads only the buckets near it.
2. Reduce: the smallest coordinates of all views' points are the corner of the voxel grid,
   as in the whole-scene merge (:func:`o2g_warp.mvs.fusion.voxel_merge`). A voxel is owned
   by the tile its lower (x, y) corner lies in: by exactly one.
3. ``merge/<tile>/`` (:func:`merge_task`): a tile reads the points of the voxels it owns
   (buckets of its area plus one voxel) and merges them, every voxel whole and its points
   in the whole-scene order.
4. ``distance/<tile>/`` (:func:`distance_task`): the mean distance of each owned voxel to
   its ``outlier_k`` nearest voxels, among the merged voxels within ``margin_m`` of the
   tile; a voxel whose k-th neighbour may lie beyond is searched again out to that
   neighbour, within the tiles around (:func:`_knn`).
5. Reduce: the tiles' counts, means and sums of squared deviations of those distances give
   the global mean and standard deviation (the pairwise update of Chan, Golub and LeVeque),
   and so the outlier threshold.
6. ``normals/<tile>/`` (:func:`normals_task`): the tile's voxels below the threshold, with
   PCA normals from the kept voxels around them (searched as in step 4).
7. The tiles' voxels, concatenated and sorted by voxel: the whole-scene cloud's order.

A task holds the points of one view, or of one tile's voxels, or the merged voxels of a
tile and its margin (of the tiles around it for the few voxels searched again); the last
step holds the fused cloud. The depth maps may be given as the sweep's files
(:class:`o2g_warp.mvs.tasks.DepthFile`, as the stage does): each is read only to store its
view task's inputs, one at a time.

Equality with the whole-scene fusion: the voxel merge gives the same bits (the same points
summed in the same order per voxel). A voxel's neighbour distances and normal are the same
bits as long as its neighbours lie within what its tile reads (the margin less one voxel,
more away from the tile's border, unbounded beyond the data, the tiles around after a
second search); voxels whose k-th neighbour is farther still (strays: at least a tile
away) are counted (``margin_short`` in the statistics) and may differ. The outlier
threshold adds the tiles' sums instead of NumPy's pairwise sum over all voxels: it can
differ in the last bits (about 1e-16 relative), so a voxel whose mean distance lies within
that of the threshold may be kept on one path and dropped on the other.
"""

from __future__ import annotations

import json
import math
import tempfile
import zipfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from o2g_warp import logs, urls
from o2g_warp.atomic import NPY_READ_LOCK
from o2g_warp.cameras import PinholeCamera
from o2g_warp.engine.dask_engine import EngineConfig, run_tiles
from o2g_warp.engine.tasks import TileResult, TileTask, failures_message, put_input
from o2g_warp.errors import InputError, O2GError
from o2g_warp.mvs.fusion import (
    merge_voxels,
    neighbour_distances,
    normals_at,
    pca_normals,
    view_points,
    voxel_index,
)
from o2g_warp.mvs.planesweep import DepthMap
from o2g_warp.mvs.tasks import AnyDepth, DepthFile, warm_worker, worker_usage
from o2g_warp.pointcloud import PointCloud

_log = logs.get("mvs")

BUCKETS_PER_TILE = 4
"""Buckets of the point files per tile edge: a tile reads at most a bucket more than its
area plus margin on each side."""

VIEW_TASK = "o2g_warp.mvs.tiled_fusion:view_task"
MERGE_TASK = "o2g_warp.mvs.tiled_fusion:merge_task"
DISTANCE_TASK = "o2g_warp.mvs.tiled_fusion:distance_task"
NORMALS_TASK = "o2g_warp.mvs.tiled_fusion:normals_task"
WARMUP = "o2g_warp.mvs.tasks:warm_worker"
POINTS_NPZ = "points.npz"
VOXELS_NPZ = "voxels.npz"
CLOUD_NPZ = "cloud.npz"

AOI = tuple[float, float, float, float]
Box = tuple[float, float, float, float]


class FusionFailures(O2GError):
    """Some views or tiles of the tiled fusion failed; the others finished and were kept.

    Attributes:
        results: Every task's result of the failed step, failed ones included.
    """

    def __init__(self, results: Sequence[TileResult], what: str, names: dict[str, str],
                 step: str) -> None:
        self.results = list(results)
        super().__init__(failures_message(results, what, f"the tiled fusion ({step})", names))


# Grid -------------------------------------------------------------------------------------


def tile_id(ix: int, iy: int) -> str:
    """Id (and folder name) of the fusion tile at grid position ``(ix, iy)``."""
    return f"t{ix}_{iy}"


@dataclass(frozen=True)
class FusionGrid:
    """Tiles over the area of interest and the voxel grid of the merge.

    Tile ``(ix, iy)`` covers ``[xmin + ix * tile_m, xmin + (ix + 1) * tile_m)`` along x
    (likewise y; the last tile reaches the AOI's edge). It owns the voxels whose lower
    (x, y) corner lies in it (:meth:`owner`) and reads the merged voxels whose corner lies
    within ``margin_m`` of it (:meth:`margin_box`).

    Attributes:
        aoi: (xmin, ymin, xmax, ymax) world metres.
        tile_m: Tile edge (metres).
        margin_m: Margin read around a tile (metres).
        voxel_m: Voxel edge (metres).
        origin: (x, y, z) corner of the voxel grid: the smallest coordinates of all points
            (metres).
        top: (x, y) largest coordinates of all points (metres).
    """

    aoi: AOI
    tile_m: float
    margin_m: float
    voxel_m: float
    origin: tuple[float, float, float]
    top: tuple[float, float]

    @property
    def shape(self) -> tuple[int, int]:
        """Tiles along x and y."""
        x0, y0, x1, y1 = self.aoi
        return (max(1, math.ceil((x1 - x0) / self.tile_m)),
                max(1, math.ceil((y1 - y0) / self.tile_m)))

    @property
    def bucket_m(self) -> float:
        """Bucket edge of the point files (metres)."""
        return self.tile_m / BUCKETS_PER_TILE

    def tiles(self) -> list[tuple[int, int]]:
        """Grid positions, x major."""
        nx, ny = self.shape
        return [(ix, iy) for ix in range(nx) for iy in range(ny)]

    def core(self, ix: int, iy: int) -> AOI:
        """(xmin, ymin, xmax, ymax) of a tile's own area (metres)."""
        x0, y0 = self.aoi[0], self.aoi[1]
        t = self.tile_m
        return (x0 + ix * t, y0 + iy * t, x0 + (ix + 1) * t, y0 + (iy + 1) * t)

    def corners(self, keys: np.ndarray) -> np.ndarray:
        """(N, 2) float64 lower (x, y) corners of voxels given by (N, 3) int64 keys."""
        return np.asarray(self.origin[:2], np.float64) + keys[:, :2] * self.voxel_m

    def owner(self, corners: np.ndarray) -> np.ndarray:
        """(N, 2) int64 grid position of the tile owning each voxel corner."""
        nx, ny = self.shape
        pos = np.floor((corners - np.asarray(self.aoi[:2])) / self.tile_m).astype(np.int64)
        return np.clip(pos, 0, np.array([nx - 1, ny - 1]))

    def ring(self, ix: int, iy: int) -> tuple[list[tuple[int, int]], Box]:
        """The tiles a tile reads merged voxels from: those within the margin (at least the
        eight around it), and their joint area.

        Args:
            ix: Tile column.
            iy: Tile row.

        Returns:
            Grid positions (x major) and the (xmin, ymin, xmax, ymax) box their voxel
            corners lie in (metres).
        """
        r = max(1, math.ceil((self.margin_m + self.voxel_m) / self.tile_m))
        nx, ny = self.shape
        xs = range(max(0, ix - r), min(nx, ix + r + 1))
        ys = range(max(0, iy - r), min(ny, iy + r + 1))
        lo, hi = self.core(xs[0], ys[0]), self.core(xs[-1], ys[-1])
        return [(jx, jy) for jx in xs for jy in ys], (lo[0], lo[1], hi[2], hi[3])

    def margin_box(self, ix: int, iy: int) -> Box:
        """A tile's area grown by the margin (metres)."""
        x0, y0, x1, y1 = self.core(ix, iy)
        m = self.margin_m
        return (x0 - m, y0 - m, x1 + m, y1 + m)

    def owned(self, keys: np.ndarray, ix: int, iy: int) -> np.ndarray:
        """(N,) bool: voxels (N, 3) int64 keys that tile ``(ix, iy)`` owns."""
        o = self.owner(self.corners(keys))
        return (o[:, 0] == ix) & (o[:, 1] == iy)

    def inside(self, keys: np.ndarray, box: Box) -> np.ndarray:
        """(N,) bool: voxels whose lower corner lies in a closed box (metres)."""
        c = self.corners(keys)
        return (c[:, 0] >= box[0]) & (c[:, 0] <= box[2]) & (c[:, 1] >= box[1]) & (
            c[:, 1] <= box[3])

    def reach(self, xy: np.ndarray, box: Box) -> np.ndarray:
        """Radius around each point within which every voxel has its corner in ``box``.

        A voxel with its corner outside the box has its points beyond the box, or within
        one voxel of its lower edges; no side counts past the points' extent (``origin``,
        ``top``), where there are none.

        Args:
            xy: (N, 2) points (metres).
            box: (xmin, ymin, xmax, ymax) of the voxel corners read (metres).

        Returns:
            (N,) float64 radius (metres; ``inf`` where no side limits it).
        """
        x0, y0, x1, y1 = box
        v = self.voxel_m
        out = np.full(len(xy), np.inf)
        if x0 > self.origin[0]:
            out = np.minimum(out, xy[:, 0] - (x0 + v))
        if y0 > self.origin[1]:
            out = np.minimum(out, xy[:, 1] - (y0 + v))
        if x1 < self.top[0]:
            out = np.minimum(out, x1 - xy[:, 0])
        if y1 < self.top[1]:
            out = np.minimum(out, y1 - xy[:, 1])
        return out

    def buckets(self, box: Box, pad: float = 0.0) -> tuple[int, int, int, int]:
        """Inclusive bucket range (bx0, by0, bx1, by1) of the points of a box grown by
        ``pad`` (metres) and by a rounding allowance.
        """
        pad += 1e-6 * max(1.0, self.tile_m)
        b = self.bucket_m
        ax, ay = self.aoi[0], self.aoi[1]
        return (math.floor((box[0] - pad - ax) / b), math.floor((box[1] - pad - ay) / b),
                math.floor((box[2] + pad - ax) / b), math.floor((box[3] + pad - ay) / b))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (task parameters)."""
        return asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> FusionGrid:
        """Inverse of :meth:`to_dict`."""
        return FusionGrid(tuple(float(a) for a in d["aoi"]),  # type: ignore[arg-type]
                          float(d["tile_m"]), float(d["margin_m"]), float(d["voxel_m"]),
                          tuple(float(a) for a in d["origin"]),  # type: ignore[arg-type]
                          tuple(float(a) for a in d["top"]))  # type: ignore[arg-type]


# Bucketed point files ---------------------------------------------------------------------


def write_buckets(path: Path, xy: np.ndarray, corner: tuple[float, float], bucket_m: float,
                  **arrays: np.ndarray) -> None:
    """Write per-point arrays grouped by square buckets of their (x, y) position.

    Each bucket's arrays are members of their own (``<name><j>``, uncompressed), so that
    :func:`read_buckets` loads only the buckets asked for. Points keep their order within a
    bucket.

    Args:
        path: The ``.npz`` to write.
        xy: (N, 2) float64 positions (metres) that choose the bucket.
        corner: (x, y) corner of the bucket grid (metres).
        bucket_m: Bucket edge (metres).
        **arrays: (N, ...) arrays to store.
    """
    b = np.floor((xy - np.asarray(corner)) / bucket_m).astype(np.int64).reshape(-1, 2)
    order = np.lexsort((b[:, 1], b[:, 0]))
    members: dict[str, np.ndarray] = {f"{k}_empty": a[:0] for k, a in arrays.items()}
    if len(b):
        ub, start, cnt = np.unique(b[order], axis=0, return_index=True, return_counts=True)
    else:
        ub, start, cnt = np.zeros((0, 2), np.int64), np.zeros(0, int), np.zeros(0, int)
    members["buckets"] = ub.astype(np.int64)
    members["counts"] = cnt.astype(np.int64)
    for j, (s, c) in enumerate(zip(start, cnt, strict=True)):
        sel = order[s:s + c]
        for k, a in arrays.items():
            members[f"{k}{j}"] = a[sel]
    with open(path, "wb") as f:
        np.savez(f, **members)  # type: ignore[arg-type]


def read_buckets(path: Path, box: tuple[int, int, int, int], names: Sequence[str]
                 ) -> dict[str, np.ndarray]:
    """The arrays of the buckets in a range, from a file of :func:`write_buckets`.

    Args:
        path: The ``.npz``.
        box: Inclusive bucket range (bx0, by0, bx1, by1).
        names: Arrays to read.

    Returns:
        Each name's arrays of the buckets in the range, concatenated in bucket order.

    Raises:
        InputError: The file is missing, unreadable or lacks an array.
    """
    bx0, by0, bx1, by1 = box
    try:
        with NPY_READ_LOCK, np.load(path, allow_pickle=False) as z:
            ub = z["buckets"]
            sel = np.flatnonzero((ub[:, 0] >= bx0) & (ub[:, 0] <= bx1) & (ub[:, 1] >= by0)
                                 & (ub[:, 1] <= by1))
            return {k: np.concatenate([z[f"{k}_empty"], *(z[f"{k}{j}"] for j in sel)])
                    for k in names}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        raise InputError(path, f"point buckets unreadable: {e}") from e


# Engine tasks -----------------------------------------------------------------------------


def _read_map(inputs: dict[str, Path], role: str) -> DepthMap:
    """The depth map ``role`` ("ref", "nb0", ...) of a view task from its input files.

    Fusion reads a map's camera, depth and plane fills only; the other arrays are empty.
    """
    meta_path = inputs[f"{role}_meta"]
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        cam = PinholeCamera.from_dict(meta["camera"], str(meta_path))
        name = str(meta["name"])
    except (OSError, KeyError, TypeError, json.JSONDecodeError) as e:
        raise InputError(meta_path, f"not a depth map description: {e}") from e

    def array(key: str, dtype: type, shape: tuple[int, ...]) -> np.ndarray:
        p = inputs[key]
        try:
            with NPY_READ_LOCK:
                a = np.load(p, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise InputError(p, f"{key} of view {name} unreadable: {e}") from e
        if a.dtype != dtype or a.shape != shape:
            raise InputError(p, f"{key} of view {name} is {a.dtype} {a.shape}, expected "
                                f"{np.dtype(dtype)} {shape}")
        return a

    hw = (cam.height, cam.width)
    depth = array(f"{role}_depth", np.float64, hw)
    planar = array(f"{role}_planar", np.bool_, hw) if f"{role}_planar" in inputs else None
    empty = np.zeros((0, 0), np.float32)
    return DepthMap(name, cam, depth, empty, empty, empty, planar)


def view_task(inputs: dict[str, Path], params: dict[str, Any], out_dir: Path) -> dict:
    """Engine task: one reference view's consistent points inside the AOI, in buckets.

    Args:
        inputs: ``ref_meta`` / ``nb<k>_meta`` (JSON: name, camera), ``ref_depth`` /
            ``nb<k>_depth`` ((H, W) float64 ``.npy``), optional ``*_planar`` ((H, W) bool)
            for ``k < params["others"]``, and ``ref_colour`` ((H, W, 3) float32).
        params: ``options`` (keywords of :func:`o2g_warp.mvs.fusion.view_points`), ``aoi``
            (metres), ``bucket_m`` (metres) and ``others`` (number of maps checked against).
        out_dir: Fresh output folder; receives ``points.npz`` (:func:`write_buckets` of
            ``xyz`` (N, 3) float64, ``rgb`` (N, 3) float32 and ``idx`` (N,) int64, the
            point's place among the view's kept points).

    Returns:
        ``stats`` (as :func:`o2g_warp.mvs.fusion.view_points`), ``consistent`` and
        ``in_aoi`` point counts, and ``lo`` / ``hi`` (3,) extent of the points in the AOI
        (None without any).
    """
    ref = _read_map(inputs, "ref")
    others = [_read_map(inputs, f"nb{k}") for k in range(int(params["others"]))]
    colour_path = inputs["ref_colour"]
    try:
        with NPY_READ_LOCK:
            colour = np.load(colour_path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise InputError(colour_path, f"colours of view {ref.name} unreadable: {e}") from e
    if colour.shape != (*ref.depth.shape, 3):
        raise InputError(colour_path, f"colours of view {ref.name} are {colour.shape}, its "
                                      f"depth map {ref.depth.shape}")
    warm_worker()  # cheap once loaded; an inline engine has no worker start
    xyz, rgb, stats = view_points(ref, others, colour, **params["options"])
    x0, y0, x1, y1 = params["aoi"]
    inside = ((xyz[:, 0] >= x0) & (xyz[:, 0] <= x1) & (xyz[:, 1] >= y0) & (xyz[:, 1] <= y1))
    consistent = len(xyz)
    xyz, rgb = xyz[inside], rgb[inside]
    write_buckets(out_dir / POINTS_NPZ, xyz[:, :2], (float(x0), float(y0)),
                  float(params["bucket_m"]), xyz=xyz, rgb=rgb,
                  idx=np.arange(len(xyz), dtype=np.int64))
    lo = xyz.min(axis=0).tolist() if len(xyz) else None
    hi = xyz.max(axis=0).tolist() if len(xyz) else None
    return {"stats": stats, "consistent": consistent, "in_aoi": len(xyz), "lo": lo, "hi": hi}


def merge_task(inputs: dict[str, Path], params: dict[str, Any], out_dir: Path) -> dict:
    """Engine task: the voxel merge of the voxels one tile owns.

    Args:
        inputs: ``v<k>``: the ``points.npz`` of each view with points in the tile, in the
            views' order.
        params: ``grid`` (:meth:`FusionGrid.to_dict`), ``tile`` [ix, iy] and ``views`` (the
            view tasks' keys: the inputs' content).
        out_dir: Fresh output folder; receives ``voxels.npz`` (:func:`write_buckets`, by
            voxel corner, of ``xyz`` (M, 3) float64, ``rgb`` (M, 3) float64 and ``keys``
            (M, 3) int64).

    Returns:
        ``points_read`` from the buckets, ``points`` of the owned voxels, ``voxels``.
    """
    grid = FusionGrid.from_dict(params["grid"])
    ix, iy = (int(a) for a in params["tile"])
    box = grid.buckets(grid.core(ix, iy), grid.voxel_m)  # a voxel's points: corner + v
    xyz_parts, rgb_parts = [], []
    read = 0
    for name in sorted(inputs, key=lambda s: int(s[1:])):
        got = read_buckets(inputs[name], box, ("xyz", "rgb", "idx"))
        read += len(got["idx"])
        keys = voxel_index(got["xyz"], np.asarray(grid.origin, np.float64), grid.voxel_m)
        mine = grid.owned(keys, ix, iy)
        order = np.argsort(got["idx"][mine], kind="stable")  # the view's own point order
        xyz_parts.append(got["xyz"][mine][order])
        rgb_parts.append(got["rgb"][mine][order])
    xyz = np.concatenate([np.zeros((0, 3)), *xyz_parts])
    rgb = np.concatenate([np.zeros((0, 3), np.float32), *rgb_parts])
    del xyz_parts, rgb_parts
    if len(xyz):
        vxyz, vrgb, _, vkeys = merge_voxels(
            xyz, rgb, voxel_index(xyz, np.asarray(grid.origin, np.float64), grid.voxel_m))
    else:
        vxyz, vrgb, vkeys = np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    write_buckets(out_dir / VOXELS_NPZ, grid.corners(vkeys), grid.aoi[:2], grid.bucket_m,
                  xyz=vxyz, rgb=vrgb, keys=vkeys)
    return {"points_read": read, "points": len(xyz), "voxels": len(vkeys)}


def _gather(inputs: dict[str, Path], grid: FusionGrid, box: Box, names: Sequence[str]
            ) -> dict[str, np.ndarray]:
    """The voxels of files of :func:`merge_task` / :func:`distance_task` with their corner
    in ``box``, in the inputs' order (``m0``, ``m1``, ...).
    """
    buckets = grid.buckets(box)
    parts = [read_buckets(inputs[n], buckets, names)
             for n in sorted(inputs, key=lambda s: int(s[1:]))]
    got = {k: np.concatenate([p[k] for p in parts]) for k in names}
    sel = grid.inside(got["keys"], box)
    return {k: a[sel] for k, a in got.items()}


def _knn(grid: FusionGrid, inputs: dict[str, Path], names: Sequence[str], ix: int, iy: int,
         k: int, search: Any, pick: Any = None
         ) -> tuple[dict[str, np.ndarray], np.ndarray, Any, int, int]:
    """Neighbour search of a tile's voxels among those within the margin, searched again
    in the tiles around for the voxels whose k-th neighbour may lie beyond the margin.

    Args:
        grid: The grid.
        inputs: ``m<k>`` files of the tile and the tiles around it (:meth:`FusionGrid.ring`).
        names: Arrays to read (``keys`` and ``xyz`` among them).
        ix: Tile column.
        iy: Tile row.
        k: Neighbours searched (the point itself included).
        search: ``search(points, query, k) -> (result, kth)``: a result per query point
            (first axis) and the distance to its k-th neighbour (metres); ``points`` are
            the voxels read (a dict of ``names``).
        pick: ``pick(points) -> (N,) bool``: the voxels that take part (None: all).

    Returns:
        The tile's voxels that take part (dict of ``names``), which of them may have
        missed a neighbour ((M,) bool), the search results, and the voxels read within
        the margin and at most.
    """
    def gather(box: Box) -> dict[str, np.ndarray]:
        got = _gather(inputs, grid, box, names)
        if pick is None:
            return got
        sel = pick(got)
        return {n: a[sel] for n, a in got.items()}

    box = grid.margin_box(ix, iy)
    got = gather(box)
    mine = grid.owned(got["keys"], ix, iy)
    own = {n: a[mine] for n, a in got.items()}
    result, kth = search(got, own["xyz"], k)
    short = kth > grid.reach(own["xyz"][:, :2], box)
    far = np.flatnonzero(short)
    first = most = len(got["keys"])
    del got
    if len(far):
        # The k-th neighbour found bounds the true ones: search again out to it (voxel
        # corners up to a voxel below), as far as the tiles around reach.
        ring = grid.ring(ix, iy)[1]
        p, d = own["xyz"][far, :2], np.minimum(kth[far], 1e30)[:, None]
        want = (*(np.min(p - d, axis=0) - grid.voxel_m), *np.max(p + d, axis=0))
        wide = (max(ring[0], min(box[0], want[0])), max(ring[1], min(box[1], want[1])),
                min(ring[2], max(box[2], want[2])), min(ring[3], max(box[3], want[3])))
        more = gather(wide)
        most = len(more["keys"])
        again, kth2 = search(more, own["xyz"][far], k)
        del more
        result[far] = again
        short[far] = kth2 > grid.reach(p, wide)
    return own, short, result, first, most


def distance_task(inputs: dict[str, Path], params: dict[str, Any], out_dir: Path) -> dict:
    """Engine task: mean distance of a tile's voxels to their ``outlier_k`` nearest voxels.

    Args:
        inputs: ``m<k>``: the ``voxels.npz`` of :func:`merge_task` of the tile and of the
            tiles around it (:meth:`FusionGrid.ring`).
        params: ``grid`` (:meth:`FusionGrid.to_dict`), ``tile`` [ix, iy], ``outlier_k`` and
            ``merges`` (the merge tasks' keys: the inputs' content).
        out_dir: Fresh output folder; receives ``voxels.npz`` (:func:`write_buckets`) with
            the tile's voxels as merged and ``md`` (M,) float64 mean distance (metres; 0
            with ``outlier_k`` 0).

    Returns:
        ``md`` [n, mean, sum of squared deviations] of the mean distances, the voxels read
        (``voxels_read``: within the margin; ``voxels_read_most``: with the search beyond
        it) and ``margin_short`` (voxels whose k-th neighbour may lie beyond what was read).
    """
    grid = FusionGrid.from_dict(params["grid"])
    ix, iy = (int(a) for a in params["tile"])
    k = int(params["outlier_k"])

    def search(pts: dict[str, np.ndarray], query: np.ndarray, kk: int
               ) -> tuple[np.ndarray, np.ndarray]:
        if kk <= 0 or len(query) == 0:
            return np.zeros((len(query), 1)), np.zeros(len(query))
        dist = neighbour_distances(cKDTree(pts["xyz"]), query, kk)
        return dist, dist[:, -1]

    own, short, dist, first, most = _knn(grid, inputs, ("xyz", "rgb", "keys"), ix, iy, k,
                                         search)
    if k > 0 and len(dist):
        # Neighbours missing altogether (fewer voxels than k + 1 in reach) count as 0.
        md = np.where(np.isfinite(dist), dist, 0.0)[:, 1:].mean(axis=1)
    else:
        md = np.zeros(len(own["keys"]))
    mean = float(md.mean()) if len(md) else 0.0
    m2 = float(((md - mean) ** 2).sum())
    write_buckets(out_dir / VOXELS_NPZ, grid.corners(own["keys"]), grid.aoi[:2],
                  grid.bucket_m, **own, md=md)
    return {"md": [len(md), mean, m2], "voxels_read": first, "voxels_read_most": most,
            "margin_short": int(short.sum()) if k > 0 else 0}


def normals_task(inputs: dict[str, Path], params: dict[str, Any], out_dir: Path) -> dict:
    """Engine task: drop one tile's outliers and compute its voxels' normals.

    Args:
        inputs: ``m<k>``: the ``voxels.npz`` of :func:`distance_task` of the tile and of
            the tiles around it (:meth:`FusionGrid.ring`).
        params: ``grid`` (:meth:`FusionGrid.to_dict`), ``tile`` [ix, iy], ``threshold``
            (largest kept mean neighbour distance, metres; None keeps every voxel),
            ``normal_k`` and ``distances`` (the distance tasks' keys: the inputs' content).
        out_dir: Fresh output folder; receives ``cloud.npz`` with ``xyz`` (P, 3) float64,
            ``rgb`` (P, 3) float64, ``normals`` (P, 3) float32 and ``keys`` (P, 3) int64 of
            the tile's kept voxels.

    Returns:
        ``kept`` voxels, the voxels read (``voxels_read``: kept ones within the margin;
        ``voxels_read_most``: with the search beyond it) and ``margin_short`` (kept voxels
        whose k-th neighbour may lie beyond what was read).
    """
    grid = FusionGrid.from_dict(params["grid"])
    ix, iy = (int(a) for a in params["tile"])
    k = int(params["normal_k"])
    thr = params["threshold"]

    def search(pts: dict[str, np.ndarray], query: np.ndarray, kk: int
               ) -> tuple[np.ndarray, np.ndarray]:
        xyz = pts["xyz"]
        if len(query) == 0 or len(xyz) < max(3, kk):  # too few: see fuse_tiled
            up = np.zeros((len(query), 3), np.float32)
            up[:, 2] = 1.0
            return up, np.full(len(query), np.inf)
        return normals_at(cKDTree(xyz), xyz, query, kk)

    def inliers(pts: dict[str, np.ndarray]) -> np.ndarray:
        return pts["md"] <= float(thr)  # type: ignore[arg-type]

    own, short, normals, first, most = _knn(grid, inputs, ("xyz", "rgb", "keys", "md"), ix,
                                            iy, k, search, None if thr is None else inliers)
    with open(out_dir / CLOUD_NPZ, "wb") as f:
        np.savez(f, xyz=own["xyz"], rgb=own["rgb"], normals=normals, keys=own["keys"])
    return {"kept": len(own["keys"]), "voxels_read": first, "voxels_read_most": most,
            "margin_short": int(short.sum())}


# Orchestration ----------------------------------------------------------------------------


def _run(tasks: list[TileTask], engine: EngineConfig, what: str, names: dict[str, str],
         progress: bool, step: str = "views") -> list[TileResult]:
    results = run_tiles(tasks, engine, desc=f"o2g mvs: fusion {step}",
                        raise_on_failure=False, progress=progress, unit=what)
    if any(r.status == "failed" for r in results):
        raise FusionFailures(results, what, names, step)
    return results


def _store_map(dm: AnyDepth, colour: np.ndarray | None, tmp: Path, store: str
               ) -> dict[str, str]:
    """Input URLs (``meta``, ``depth``, ``planar``, ``colour``) of one depth map (of a
    :class:`o2g_warp.mvs.tasks.DepthFile`, its depth and plane fills are read here).
    """
    stem = Path(dm.name).stem
    meta = {"name": dm.name, "camera": dm.camera.to_dict()}
    (tmp / f"{stem}.json").write_text(json.dumps(meta, sort_keys=True), encoding="utf-8")
    if isinstance(dm, DepthFile):
        got = dm.arrays("depth", "planar")
        if "depth" not in got:
            raise InputError(dm.path, f"depth map of view {dm.name} lacks 'depth'")
        depth, planar = got["depth"], got.get("planar")
    else:
        depth, planar = dm.depth, dm.planar
    files = {"meta": tmp / f"{stem}.json", "depth": tmp / f"{stem}_depth.npy"}
    np.save(files["depth"], np.ascontiguousarray(depth, np.float64))
    if planar is not None:
        files["planar"] = tmp / f"{stem}_planar.npy"
        np.save(files["planar"], np.ascontiguousarray(planar, np.bool_))
    if colour is not None:
        files["colour"] = tmp / f"{stem}_colour.npy"
        np.save(files["colour"], np.ascontiguousarray(colour, np.float32))
    return {kind: put_input(p, store) for kind, p in files.items()}


def view_tasks(depth_maps: Sequence[AnyDepth], colours: Sequence[np.ndarray],
               neighbours: dict[int, list[int]], options: dict[str, Any], aoi: AOI,
               bucket_m: float, work_dir: Path) -> list[TileTask]:
    """One engine task per depth map (:func:`view_task`), inputs stored by content.

    Args:
        depth_maps: The depth maps, in fusion order (in memory or as their files, read
            one at a time).
        colours: (H, W, 3) float RGB of each map's view at the map's size (each indexed
            once, in order: a lazy sequence reads one view at a time).
        neighbours: Index -> indices of the maps each is checked against.
        options: Keywords of :func:`o2g_warp.mvs.fusion.view_points`.
        aoi: (xmin, ymin, xmax, ymax) crop (metres).
        bucket_m: Bucket edge of the point files (metres).
        work_dir: Folder of the inputs (``inputs/``) and outputs (``views/<stem>/``).

    Returns:
        The tasks, in the maps' order.
    """
    work_dir.mkdir(parents=True, exist_ok=True)
    store = urls.path_to_url((work_dir / "inputs").resolve())
    with tempfile.TemporaryDirectory(dir=work_dir, prefix="staging-") as tmp:
        stored = [_store_map(dm, colours[i], Path(tmp), store)
                  for i, dm in enumerate(depth_maps)]
    tasks = []
    for i, dm in enumerate(depth_maps):
        others = [j for j in neighbours.get(i, []) if j != i]
        inputs = {f"ref_{kind}": url for kind, url in stored[i].items()}
        for k, j in enumerate(others):
            inputs.update({f"nb{k}_{kind}": url for kind, url in stored[j].items()
                           if kind != "colour"})
        params = {"options": options, "aoi": list(aoi), "bucket_m": bucket_m,
                  "others": len(others)}
        stem = Path(dm.name).stem
        out = urls.path_to_url((work_dir / "views" / stem).resolve())
        tasks.append(TileTask(stem, VIEW_TASK, inputs, params, out))
    return tasks


def _boxes_meet(a: Sequence[float], b: Sequence[float]) -> bool:
    return a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3]


def _combine(parts: Sequence[Sequence[float]]) -> tuple[int, float, float]:
    """Count, mean and sum of squared deviations of the union of groups given as such."""
    n, mean, m2 = 0, 0.0, 0.0
    for nb, mb, m2b in parts:
        nb = int(nb)
        if nb == 0:
            continue
        tot = n + nb
        delta = float(mb) - mean
        mean += delta * nb / tot
        m2 += float(m2b) + delta * delta * n * nb / tot
        n = tot
    return n, mean, m2


def fuse_tiled(depth_maps: Sequence[AnyDepth], colours: Sequence[np.ndarray],
               neighbours: dict[int, list[int]], *, min_consistent: int,
               max_reproj_px: float, max_depth_m: float, voxel_m: float, outlier_k: int,
               outlier_std: float, normal_k: int, aoi: AOI, tile_m: float, margin_m: float,
               work_dir: Path, engine: EngineConfig | None = None,
               fill_min_consistent: int = 0, free_space_m: float = 0.0,
               max_conflict_ratio: float = 0.5, keep_unchecked: bool = False,
               progress: bool = True) -> tuple[PointCloud, dict[str, object]]:
    """Fuse depth maps into one cloud, tile by tile (the steps in the module's docstring).

    Args:
        depth_maps: One per reference view, in memory or as its file
            (:class:`o2g_warp.mvs.tasks.DepthFile`: read one at a time to store the view
            tasks' inputs, never all at once).
        colours: (H, W, 3) float RGB of each depth map's view, at the depth map's size
            (each indexed once: see :func:`view_tasks`).
        neighbours: Index -> indices of the depth maps to check consistency against.
        min_consistent: Agreeing maps a pixel needs.
        max_reproj_px: Consistency reprojection bound (pixels).
        max_depth_m: Consistency depth bound (metres).
        voxel_m: Voxel size of the merge (metres), > 0.
        outlier_k: Neighbours of the outlier test (0 = off).
        outlier_std: Outlier threshold (standard deviations).
        normal_k: Neighbours of the PCA normals.
        aoi: (xmin, ymin, xmax, ymax) crop and tiled area (world metres).
        tile_m: Tile edge (metres), > 0.
        margin_m: Margin each tile reads around itself (metres); neighbours within it less
            one voxel are exact.
        work_dir: Task inputs and outputs (``inputs/``, ``views/``, ``merge/``,
            ``normals/``); finished tasks found there are not run again.
        engine: How the tasks run (default: inline, in this process).
        fill_min_consistent: As :func:`o2g_warp.mvs.fusion.fuse`.
        free_space_m: As :func:`o2g_warp.mvs.fusion.fuse`.
        max_conflict_ratio: As :func:`o2g_warp.mvs.fusion.fuse`.
        keep_unchecked: As :func:`o2g_warp.mvs.fusion.fuse`.
        progress: Show progress bars.

    Returns:
        The cloud (colours uint8, normals float32) in the order of
        :func:`o2g_warp.mvs.fusion.fuse`, and its statistics plus ``fusion_tiles``
        (grid, per-step counts, ``margin_short`` voxels, the most points a tile read).

    Raises:
        FusionFailures: Some views or tiles failed (named, with the reason); the others
            are kept for a re-run.
    """
    if voxel_m <= 0 or tile_m <= 0 or margin_m < 0:
        raise ValueError(f"tiled fusion needs voxel_m > 0, tile_m > 0 and margin_m >= 0, "
                         f"got {voxel_m}, {tile_m}, {margin_m}")
    engine = engine or EngineConfig(engine="inline", warmup=WARMUP)
    work_dir = Path(work_dir)
    aoi = tuple(float(a) for a in aoi)  # type: ignore[assignment]
    options = {"min_consistent": min_consistent, "max_reproj_px": max_reproj_px,
               "max_depth_m": max_depth_m, "fill_min_consistent": fill_min_consistent,
               "free_space_m": free_space_m, "max_conflict_ratio": max_conflict_ratio,
               "keep_unchecked": keep_unchecked}
    vtasks = view_tasks(depth_maps, colours, neighbours, options, aoi,
                        tile_m / BUCKETS_PER_TILE, work_dir)
    names = {t.tile_id: dm.name for t, dm in zip(vtasks, depth_maps, strict=True)}
    vres = _run(vtasks, engine, "view", names, progress, "views")
    vsum = [r.summary for r in vres]
    stats: dict[str, object] = {"per_view": {dm.name: s["stats"] for dm, s in
                                             zip(depth_maps, vsum, strict=True)},
                                "consistent_points": sum(int(s["consistent"]) for s in vsum),
                                "in_aoi": sum(int(s["in_aoi"]) for s in vsum)}
    tiles_info: dict[str, Any] = {"tile_m": tile_m, "margin_m": margin_m,
                                  "views_resumed": sum(r.status == "skipped" for r in vres)}
    stats["fusion_tiles"] = tiles_info
    filled = [s for s in vsum if s["lo"] is not None]
    if not filled:
        stats.update(after_voxel_merge=0, after_outlier_removal=0)
        return PointCloud(np.zeros((0, 3)), np.zeros((0, 3), np.uint8),
                          np.zeros((0, 3), np.float32)), stats
    lo = np.min([s["lo"] for s in filled], axis=0)
    hi = np.max([s["hi"] for s in filled], axis=0)
    grid = FusionGrid(aoi, float(tile_m), float(margin_m), float(voxel_m),  # type: ignore[arg-type]
                      (float(lo[0]), float(lo[1]), float(lo[2])), (float(hi[0]), float(hi[1])))
    tiles = grid.tiles()
    tids = [tile_id(ix, iy) for ix, iy in tiles]
    tiles_info.update(grid=list(grid.shape), tiles=len(tiles))

    def out(step: str, tid: str, name: str = "") -> str:
        return urls.path_to_url((work_dir / step / tid / name).resolve()).rstrip("/")

    # Merge: the points of a tile's own voxels (corner in the tile, points within a voxel).
    mtasks = []
    for (ix, iy), tid in zip(tiles, tids, strict=True):
        c = grid.core(ix, iy)
        area = (c[0], c[1], c[2] + voxel_m, c[3] + voxel_m)
        use = [j for j, s in enumerate(vsum)
               if s["lo"] is not None and _boxes_meet(area, (*s["lo"][:2], *s["hi"][:2]))]
        params = {"grid": grid.to_dict(), "tile": [ix, iy],
                  "views": [vtasks[j].key() for j in use]}
        mtasks.append(TileTask(tid, MERGE_TASK, {f"v{n}": out("views", vtasks[j].tile_id,
                                                              POINTS_NPZ)
                                                  for n, j in enumerate(use)},
                               params, out("merge", tid)))
    mres = _run(mtasks, engine, "tile", {}, progress, "merge")
    pos = {t: u for u, t in enumerate(tiles)}

    def ring_tasks(step: str, func: str, prev: list[TileTask], extra: dict[str, Any]
                   ) -> list[TileTask]:
        made = []
        for (ix, iy), tid in zip(tiles, tids, strict=True):
            near = [pos[t] for t in grid.ring(ix, iy)[0]]
            prev_step = "merge" if step == "distance" else "distance"
            inputs = {f"m{n}": out(prev_step, tids[u], VOXELS_NPZ) for n, u in enumerate(near)}
            params = {"grid": grid.to_dict(), "tile": [ix, iy], **extra,
                      "inputs": [prev[u].key() for u in near]}
            made.append(TileTask(tid, func, inputs, params, out(step, tid)))
        return made

    # Distances of each voxel to its outlier_k nearest; their mean and spread over all.
    dtasks = ring_tasks("distance", DISTANCE_TASK, mtasks, {"outlier_k": outlier_k})
    dres = _run(dtasks, engine, "tile", {}, progress, "distance")
    dsum = [r.summary for r in dres]
    n_vox, mean, m2 = _combine([s["md"] for s in dsum])
    stats["after_voxel_merge"] = n_vox
    threshold = None
    if outlier_k > 0 and n_vox > outlier_k + 1:
        threshold = mean + outlier_std * math.sqrt(m2 / n_vox)
    # Outliers dropped, normals of the rest.
    ntasks = ring_tasks("normals", NORMALS_TASK, dtasks,
                        {"threshold": threshold, "normal_k": normal_k})
    nres = _run(ntasks, engine, "tile", {}, progress, "normals")
    nsum = [r.summary for r in nres]
    parts: dict[str, list[np.ndarray]] = {"xyz": [], "rgb": [], "normals": [], "keys": []}
    for tid in tids:
        path = work_dir / "normals" / tid / CLOUD_NPZ
        try:
            with NPY_READ_LOCK, np.load(path, allow_pickle=False) as z:
                for name, lst in parts.items():
                    lst.append(z[name])
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as e:
            raise InputError(path, f"output of fusion tile {tid} unreadable: {e}") from e
    keys = np.concatenate(parts.pop("keys"))
    order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))  # the whole-scene merge's order
    del keys
    xyz = np.concatenate(parts.pop("xyz"))[order]
    rgb = np.concatenate(parts.pop("rgb"))[order]
    normals = np.concatenate(parts.pop("normals"))[order]
    short_n = sum(int(s["margin_short"]) for s in nsum)
    if len(xyz) < max(3, normal_k):
        normals = pca_normals(xyz, normal_k)  # a handful of points: as the whole scene
        short_n = 0
    stats["after_outlier_removal"] = len(xyz)
    short_md = sum(int(s["margin_short"]) for s in dsum)
    msum = [r.summary for r in mres]
    tiles_info.update(
        threshold_m=threshold,
        tiles_resumed=sum(r.status == "skipped" for r in mres + dres + nres),
        most_points_read=max(int(s["points_read"]) for s in msum),
        most_points=max(int(s["points"]) for s in msum),
        most_voxels_read=max(max(int(s["voxels_read_most"]) for s in dsum),
                             max(int(s["voxels_read_most"]) for s in nsum)),
        margin_short_outliers=short_md, margin_short_normals=short_n,
        seconds={"views": sum(r.seconds for r in vres), "merge": sum(r.seconds for r in mres),
                 "distance": sum(r.seconds for r in dres),
                 "normals": sum(r.seconds for r in nres)},
        **worker_usage(vres + mres + dres + nres, engine.engine))
    if short_md or short_n:
        _log.warning(f"o2g mvs: warning: {short_md + short_n} fused voxels may have "
                     "neighbours beyond the fusion tiles read (outlier test "
                     f"{short_md}, normals {short_n}); theirs may differ from whole-scene "
                     "fusion (raise mvs.fusion_margin_m or mvs.fusion_tile_m)")
    rgb8 = np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)
    return PointCloud(xyz=xyz.astype(np.float64), rgb=rgb8, normals=normals), stats
