"""Depth-map filtering and fusion into one coloured point cloud with normals.

1. Geometric consistency: a pixel survives when at least ``min_consistent`` other depth
   maps agree (forward-backward reprojection, :func:`o2g_warp.kernels.stereo.depth_consistency`);
   its point becomes the mean of its own and the agreeing views' points. Pixels whose
   height is a segment-plane hole fill (``DepthMap.planar``) can be held to a stricter
   ``fill_min_consistent``: a plane extrapolated into a textureless segment is only kept
   where other views' depth maps put the surface at the same place.
   Optionally (``free_space_m`` > 0) a free-space check on top: a pixel whose point lies
   in front of the surface another depth map sees there (that view saw through the place
   where the point would be, :func:`o2g_warp.kernels.stereo.depth_visibility`) conflicts
   with it; pixels with more than ``max_conflict_ratio`` conflicts per agreeing map are
   dropped. Wrong matches of one pair (a moving shadow edge, a window fattened onto the
   neighbouring roof) agree with that pair's other map but float above the ground the
   remaining views see. With ``keep_unchecked``, pixels that no other map can check
   (their point projects outside it or onto its holes) are kept without support.
2. Voxel merge: points in one voxel are averaged (position, colour).
3. Statistical outlier removal on the mean distance to the k nearest neighbours.
4. PCA normals, oriented up (towards the sky, where satellites look from).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import warp as wp
from scipy.spatial import cKDTree

from o2g_warp import warp_util
from o2g_warp.cameras import PinholeCamera
from o2g_warp.kernels import stereo as K
from o2g_warp.mvs.planesweep import DepthMap, ray_matrix
from o2g_warp.pointcloud import PointCloud


def consistency(ref: DepthMap, others: Sequence[DepthMap], max_reproj_px: float,
                max_depth_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Count the depth maps that agree with each reference pixel.

    Args:
        ref: Reference depth map.
        others: Depth maps to check against (any resolution).
        max_reproj_px: Round-trip reprojection bound (reference pixels).
        max_depth_m: Depth agreement bound along the other view's ray (metres).

    Returns:
        count: (H, W) int32 number of agreeing maps.
        mean_xyz: (H, W, 3) float64 mean of the reference point and the agreeing points
            (NaN where the reference pixel is invalid).
    """
    warp_util.init()
    dev = warp_util.device()
    h, w = ref.depth.shape
    count = wp.zeros((h, w), dtype=float, device=dev)
    xyz_sum = wp.zeros((h, w), dtype=wp.vec3d, device=dev)

    def cam_args(c: PinholeCamera) -> list[object]:
        return [wp.mat33d(*ray_matrix(c).ravel()), wp.vec3d(*c.center),
                wp.mat33d(*(c.K @ c.R).ravel()), wp.vec3d(*(c.K @ c.t))]

    def depth_arr(dm: DepthMap) -> wp.array:
        return wp.array(np.ascontiguousarray(dm.depth, np.float64), dtype=wp.float64, device=dev)

    ref_depth = depth_arr(ref)
    for o in others:
        wp.launch(K.depth_consistency, dim=(h, w),
                  inputs=[ref_depth, *cam_args(ref.camera), depth_arr(o), *cam_args(o.camera),
                          float(max_reproj_px), float(max_depth_m), count, xyz_sum],
                  device=dev)
    n = count.numpy()
    own = ref.points()
    mean = (own + xyz_sum.numpy()) / (1.0 + n)[..., None]
    return n.astype(np.int32), mean


def visibility(ref: DepthMap, others: Sequence[DepthMap], free_space_m: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """Count the depth maps that see through each reference pixel's point.

    Args:
        ref: Reference depth map.
        others: Depth maps to check against (any resolution).
        free_space_m: Margin (metres, along the other view's axis) by which the point must
            lie in front of the other map's nearest surface (3 x 3 pixels) to conflict.

    Returns:
        conflicts: (H, W) int32 maps the point conflicts with.
        seen: (H, W) int32 maps holding a depth where the point projects (3 x 3 pixels).
    """
    warp_util.init()
    dev = warp_util.device()
    h, w = ref.depth.shape
    conflicts = wp.zeros((h, w), dtype=float, device=dev)
    seen = wp.zeros((h, w), dtype=float, device=dev)
    ref_depth = wp.array(np.ascontiguousarray(ref.depth, np.float64), dtype=wp.float64,
                         device=dev)
    rays = wp.mat33d(*ray_matrix(ref.camera).ravel())
    centre = wp.vec3d(*ref.camera.center)
    for o in others:
        c = o.camera
        wp.launch(K.depth_visibility, dim=(h, w),
                  inputs=[ref_depth, rays, centre,
                          wp.array(np.ascontiguousarray(o.depth, np.float64), dtype=wp.float64,
                                   device=dev),
                          wp.mat33d(*(c.K @ c.R).ravel()), wp.vec3d(*(c.K @ c.t)),
                          float(free_space_m), conflicts, seen],
                  device=dev)
    return conflicts.numpy().astype(np.int32), seen.numpy().astype(np.int32)


def voxel_index(xyz: np.ndarray, origin: np.ndarray, voxel_m: float) -> np.ndarray:
    """Integer voxel coordinates of points on the grid with a corner at ``origin``.

    Args:
        xyz: (N, 3) float64 points (metres).
        origin: (3,) float64 grid corner (metres).
        voxel_m: Voxel edge (metres), > 0.

    Returns:
        (N, 3) int64 ``floor((xyz - origin) / voxel_m)``.
    """
    return np.floor((xyz - origin) / voxel_m).astype(np.int64)


def merge_voxels(xyz: np.ndarray, rgb: np.ndarray, keys: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Average the points (and colours) of each voxel, voxels in lexicographic order.

    Each voxel's sums run over its points in the order given, so the same points in the
    same order give the same bits wherever they are merged.

    Args:
        xyz: (N, 3) float64 points (metres), N >= 1.
        rgb: (N, C) float colours.
        keys: (N, 3) int64 voxel coordinates (:func:`voxel_index`).

    Returns:
        xyz (M, 3) float64, rgb (M, C) float64, support (M,) int points per voxel and the
        (M, 3) int64 voxel coordinates, sorted by (x, y, z) coordinate.
    """
    lo = keys.min(axis=0)
    rel = keys - lo if lo.any() else keys
    # One int64 per voxel, x major: the same voxels in the same (lexicographic) order as a
    # row-wise unique of the (N, 3) keys, with a fraction of its memory and time.
    span = rel.max(axis=0) + 1
    if float(span[0]) * float(span[1]) * float(span[2]) < 2.0**62:
        flat = (rel[:, 0] * span[1] + rel[:, 1]) * span[2] + rel[:, 2]
        del rel
        uniq, inv, cnt = np.unique(flat, return_inverse=True, return_counts=True)
        del flat
        out_keys = np.stack([uniq // (span[1] * span[2]), (uniq // span[2]) % span[1],
                             uniq % span[2]], 1) + lo
    else:
        out_keys, inv, cnt = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    m = len(cnt)
    out_xyz = np.stack([np.bincount(inv, weights=xyz[:, c], minlength=m) for c in range(3)], 1)
    out_rgb = np.stack([np.bincount(inv, weights=rgb[:, c], minlength=m)
                        for c in range(rgb.shape[1])], 1)
    return out_xyz / cnt[:, None], out_rgb / cnt[:, None], cnt, out_keys


def voxel_merge(xyz: np.ndarray, rgb: np.ndarray, voxel_m: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Average points (and colours) that fall into the same voxel.

    The grid has a corner at the smallest coordinates of the points.

    Args:
        xyz: (N, 3) float64 points (metres).
        rgb: (N, 3) float colours in [0, 1].
        voxel_m: Voxel edge (metres); <= 0 keeps every point.

    Returns:
        xyz (M, 3) float64, rgb (M, 3) float64, support (M,) int points per voxel.
    """
    if voxel_m <= 0 or len(xyz) == 0:
        return xyz, np.asarray(rgb, np.float64), np.ones(len(xyz), np.int64)
    out_xyz, out_rgb, cnt, _ = merge_voxels(xyz, rgb, voxel_index(xyz, xyz.min(axis=0),
                                                                   voxel_m))
    return out_xyz, out_rgb, cnt


def neighbour_distances(tree: cKDTree, query: np.ndarray, k: int) -> np.ndarray:
    """Distances from each query point to its ``k + 1`` nearest points of a tree (the query
    points themselves among them, at distance 0).

    Args:
        tree: Tree of the (N, 3) points searched.
        query: (M, 3) points, each also a point of the tree.
        k: Neighbours besides the point itself.

    Returns:
        (M, k + 1) float64 distances (metres), ascending; ``inf`` past the tree's N points.
    """
    dist, _ = tree.query(query, k=k + 1, workers=2)
    return np.asarray(dist, np.float64).reshape(len(query), k + 1)


def statistical_outliers(xyz: np.ndarray, k: int, std_ratio: float) -> np.ndarray:
    """Mask of inliers: mean distance to the k nearest neighbours <= mean + ratio * std.

    Args:
        xyz: (N, 3) points.
        k: Neighbours (excluding the point itself); 0 keeps every point.
        std_ratio: Threshold in standard deviations of the mean-distance distribution.

    Returns:
        (N,) bool, True for points to keep.
    """
    n = len(xyz)
    if k <= 0 or n <= k + 1:
        return np.ones(n, bool)
    md = neighbour_distances(cKDTree(xyz), xyz, k)[:, 1:].mean(axis=1)
    return md <= md.mean() + std_ratio * md.std()


def normals_at(tree: cKDTree, xyz: np.ndarray, query: np.ndarray, k: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """Unit PCA normals at query points from their k nearest points of a tree.

    Args:
        tree: Tree of ``xyz``.
        xyz: (N, 3) points searched, N >= k.
        query: (M, 3) points to compute normals at.
        k: Neighbourhood size (including the point, when it is one of ``xyz``), >= 2.

    Returns:
        normals: (M, 3) float32 with non-negative z (facing the sky).
        reach: (M,) float64 distance to the k-th neighbour (metres).
    """
    out = np.zeros((len(query), 3), np.float32)
    reach = np.zeros(len(query))
    for s in range(0, len(query), 200_000):
        chunk = query[s:s + 200_000]
        dist, idx = tree.query(chunk, k=k, workers=2)
        nb = xyz[idx] - xyz[idx].mean(axis=1, keepdims=True)
        cov = np.einsum("nki,nkj->nij", nb, nb)
        _, vecs = np.linalg.eigh(cov)
        nrm = vecs[:, :, 0]
        nrm *= np.where(nrm[:, 2:3] < 0, -1.0, 1.0)
        out[s:s + len(chunk)] = nrm
        reach[s:s + len(chunk)] = dist[:, -1]
    return out, reach


def pca_normals(xyz: np.ndarray, k: int) -> np.ndarray:
    """Unit normals from the smallest principal axis of the k nearest neighbours.

    Args:
        xyz: (N, 3) points.
        k: Neighbourhood size (including the point).

    Returns:
        (N, 3) float32 normals with non-negative z (facing the sky).
    """
    n = len(xyz)
    if n < 3:
        out = np.zeros((n, 3), np.float32)
        out[:, 2] = 1.0
        return out
    return normals_at(cKDTree(xyz), xyz, xyz, min(k, n))[0]


def view_points(ref: DepthMap, others: Sequence[DepthMap], colour: np.ndarray, *,
                min_consistent: int, max_reproj_px: float, max_depth_m: float,
                fill_min_consistent: int = 0, free_space_m: float = 0.0,
                max_conflict_ratio: float = 0.5, keep_unchecked: bool = False
                ) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Step 1 of fusion for one reference view: the points its neighbours confirm.

    Args:
        ref: The reference depth map.
        others: The depth maps it is checked against.
        colour: (H, W, 3) float RGB of the reference view at the depth map's size.
        min_consistent: Agreeing maps a pixel needs (0 = keep every valid pixel).
        max_reproj_px: Consistency reprojection bound (pixels).
        max_depth_m: Consistency depth bound (metres).
        fill_min_consistent: Agreeing maps a plane-filled pixel needs (0 = as the others).
        free_space_m: Free-space margin (metres; 0 = no free-space check).
        max_conflict_ratio: Conflicting maps allowed per agreeing map.
        keep_unchecked: Keep pixels no other map can check.
        See :func:`fuse` for the details.

    Returns:
        xyz: (N, 3) float64 kept points (metres), in pixel (row-major) order.
        rgb: (N, 3) float32 their colours.
        stats: ``valid``, ``consistent`` (and ``planar_kept`` with plane fills) pixels.
    """
    valid = ref.depth > 0
    if min_consistent > 0:
        n, mean = consistency(ref, others, max_reproj_px, max_depth_m)
        need = np.full(valid.shape, min_consistent, np.int32)
        if fill_min_consistent > 0 and ref.planar is not None:
            need[ref.planar] = fill_min_consistent
        keep = valid & (n >= need)
        if free_space_m > 0 or keep_unchecked:
            clash, seen = visibility(ref, others, free_space_m)
            if free_space_m > 0:
                keep &= clash <= max_conflict_ratio * n
            if keep_unchecked:
                keep |= valid & (seen == 0)
    else:
        mean, keep = ref.points(), valid
    keep &= np.all(np.isfinite(mean), axis=-1)
    stats = {"valid": int(valid.sum()), "consistent": int(keep.sum())}
    if ref.planar is not None:
        stats["planar_kept"] = int((keep & ref.planar).sum())
    # float32 is the images' own precision; the merge sums in float64.
    return mean[keep], np.asarray(colour, np.float32)[keep], stats


def fuse(depth_maps: Sequence[DepthMap], colours: Sequence[np.ndarray],
         neighbours: dict[int, list[int]], *, min_consistent: int, max_reproj_px: float,
         max_depth_m: float, voxel_m: float, outlier_k: int, outlier_std: float,
         normal_k: int, aoi: tuple[float, float, float, float] | None = None,
         fill_min_consistent: int = 0, free_space_m: float = 0.0,
         max_conflict_ratio: float = 0.5, keep_unchecked: bool = False
         ) -> tuple[PointCloud, dict[str, object]]:
    """Fuse depth maps into one cloud.

    Args:
        depth_maps: One per reference view.
        colours: (H, W, 3) float RGB of each depth map's view, at the depth map's size
            (each indexed once, in order: a lazy sequence reads one view at a time).
        neighbours: Index -> indices of the depth maps to check consistency against.
        min_consistent: Agreeing maps a pixel needs.
        max_reproj_px: Consistency reprojection bound (pixels).
        max_depth_m: Consistency depth bound (metres).
        voxel_m: Voxel size of the merge (metres).
        outlier_k: Neighbours of the outlier test (0 = off).
        outlier_std: Outlier threshold (standard deviations).
        normal_k: Neighbours of the PCA normals.
        aoi: Optional (xmin, ymin, xmax, ymax) crop in world metres.
        fill_min_consistent: Agreeing maps a plane-filled pixel (``DepthMap.planar``)
            needs; 0 = the same as ``min_consistent``. Ignored when ``min_consistent``
            is 0 (no consistency check at all).
        free_space_m: Free-space margin of :func:`visibility` (metres; 0 = no free-space
            check).
        max_conflict_ratio: With the free-space check: a pixel is kept only with at most
            this many conflicting maps per agreeing map.
        keep_unchecked: Also keep pixels that no other map can check (no depth within
            3 x 3 pixels of where their point projects, or outside every other map).
        These three apply only with ``min_consistent`` > 0.

    Returns:
        The cloud (colours uint8, normals float32) and statistics per step.
    """
    pts: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    per_view: dict[str, dict[str, int]] = {}
    for i, dm in enumerate(depth_maps):
        others = [depth_maps[j] for j in neighbours.get(i, []) if j != i]
        xyz_i, rgb_i, per_view[dm.name] = view_points(
            dm, others, colours[i], min_consistent=min_consistent,
            max_reproj_px=max_reproj_px, max_depth_m=max_depth_m,
            fill_min_consistent=fill_min_consistent, free_space_m=free_space_m,
            max_conflict_ratio=max_conflict_ratio, keep_unchecked=keep_unchecked)
        pts.append(xyz_i)
        cols.append(rgb_i)
    xyz = np.concatenate(pts) if pts else np.zeros((0, 3))
    rgb = np.concatenate(cols) if cols else np.zeros((0, 3), np.float32)
    del pts, cols
    stats: dict[str, object] = {"per_view": per_view, "consistent_points": len(xyz)}
    if aoi is not None and len(xyz):
        x0, y0, x1, y1 = aoi
        inside = ((xyz[:, 0] >= x0) & (xyz[:, 0] <= x1) & (xyz[:, 1] >= y0)
                  & (xyz[:, 1] <= y1))
        xyz, rgb = xyz[inside], rgb[inside]
    stats["in_aoi"] = len(xyz)
    xyz, rgb, _ = voxel_merge(xyz, rgb, voxel_m)
    stats["after_voxel_merge"] = len(xyz)
    keep = statistical_outliers(xyz, outlier_k, outlier_std)
    xyz, rgb = xyz[keep], rgb[keep]
    stats["after_outlier_removal"] = len(xyz)
    normals = pca_normals(xyz, normal_k)
    rgb8 = np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)
    return PointCloud(xyz=xyz.astype(np.float64), rgb=rgb8, normals=normals), stats
