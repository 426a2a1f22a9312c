"""Tie points (pycolmap SIFT + exhaustive matching) and bundle adjustment of fitted pinholes.

Pipeline:

1. SIFT features and exhaustive matching with geometric verification (pycolmap, CPU) into
   a temporary COLMAP database; images are downscaled inside the extractor to
   ``sift_max_size`` (keypoints come back in full-resolution pixels, COLMAP convention:
   top-left corner (0, 0), as our pinholes).
2. Tracks: union-find over the verified matches; a track that holds two keypoints of the
   same image is dropped.
3. Triangulation of every track with the current cameras (linear, in a centred and scaled
   frame), observations with a reprojection error above ``max_reproj_px`` are removed.
4. Bundle adjustment (scipy sparse trust-region with a soft-L1 loss of scale 1 px): the
   unknowns are a small rotation per camera and the 3D points. Camera centres and
   intrinsics stay fixed: RPC biases are pointing errors, which a rotation about the
   (well known) satellite position absorbs, and fixing the centres removes the scale
   gauge. The translation gauge (all cameras rotating so that the scene shifts) is fixed by
   asking the rotation corrections to have zero mean.

Errors are reported before and after adjustment over the same observations.
"""

from __future__ import annotations

import contextlib
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from o2g_warp.cameras import PinholeCamera


@dataclass
class Tracks:
    """Tie-point tracks.

    Attributes:
        cam_idx: (M,) int camera index of each observation.
        point_idx: (M,) int track index of each observation.
        uv: (M, 2) float64 pixel of each observation (pinhole convention).
        n_points: Number of tracks.
    """

    cam_idx: np.ndarray
    point_idx: np.ndarray
    uv: np.ndarray
    n_points: int

    def subset(self, keep: np.ndarray, min_len: int = 2) -> tuple[Tracks, np.ndarray]:
        """Observations where ``keep`` is true, tracks shorter than ``min_len`` dropped.

        Returns:
            The new tracks and (n_new,) the old index of each kept track.
        """
        cam, pt, uv = self.cam_idx[keep], self.point_idx[keep], self.uv[keep]
        counts = np.bincount(pt, minlength=self.n_points)
        ok = counts[pt] >= min_len
        cam, pt, uv = cam[ok], pt[ok], uv[ok]
        old = np.unique(pt)
        remap = np.full(self.n_points, -1, np.int64)
        remap[old] = np.arange(len(old))
        return Tracks(cam, remap[pt], uv, len(old)), old


@dataclass
class BundleReport:
    """Tie-point statistics (pixels) before and after adjustment.

    Attributes:
        n_points: Tracks kept.
        n_observations: Observations kept.
        before: mean / median / p90 / max reprojection error with the fitted cameras.
        after: The same after adjustment.
        pointing_correction_px: Per camera, how far the adjustment moved the projection of
            the tie points' centroid (pixels): the image-space size of the correction.
        errors_before: (M,) per-observation errors before (not serialised).
        errors_after: (M,) per-observation errors after (not serialised).
        pairs_verified: Image pairs with verified matches.
        times_s: Wall time per step.
    """

    n_points: int = 0
    n_observations: int = 0
    before: dict[str, float] = field(default_factory=dict)
    after: dict[str, float] = field(default_factory=dict)
    pointing_correction_px: dict[str, float] = field(default_factory=dict)
    pairs_verified: int = 0
    times_s: dict[str, float] = field(default_factory=dict)
    errors_before: np.ndarray | None = field(default=None, repr=False)
    errors_after: np.ndarray | None = field(default=None, repr=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (without the per-observation arrays)."""
        return {k: v for k, v in self.__dict__.items()
                if k not in ("errors_before", "errors_after")}


def error_stats(err: np.ndarray) -> dict[str, float]:
    """mean, median, p90, max and count of a (M,) error array (pixels); only the count
    when it is empty.
    """
    if len(err) == 0:
        return {"count": 0}
    return {"mean": float(err.mean()), "median": float(np.median(err)),
            "p90": float(np.percentile(err, 90)), "max": float(err.max()),
            "count": len(err)}


# Matching ----------------------------------------------------------------------------------
def match_images(image_dir: Path, names: Sequence[str], max_size: int, max_features: int,
                 threads: int) -> tuple[list[np.ndarray], list[tuple[int, int, np.ndarray]]]:
    """SIFT keypoints and verified matches of images.

    Args:
        image_dir: Folder with the images.
        names: File names (order defines image indices).
        max_size: Longest side the extractor downscales to.
        max_features: Features per image.
        threads: Threads for extraction and matching.

    Returns:
        keypoints: Per image (K_i, 2) float64 pixels (top-left corner = (0, 0)).
        matches: (i, j, (P, 2) int keypoint indices) per verified pair.
    """
    import pycolmap

    with tempfile.TemporaryDirectory(prefix="o2g_sift_") as tmp:
        db_path = Path(tmp) / "database.db"
        ext = pycolmap.FeatureExtractionOptions()
        ext.max_image_size = int(max_size)
        ext.num_threads = int(threads)
        ext.use_gpu = False
        ext.sift.max_num_features = int(max_features)
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "PINHOLE"
        with _quiet_glog():
            pycolmap.extract_features(db_path, image_dir, image_names=list(names),
                                      camera_mode=pycolmap.CameraMode.PER_IMAGE,
                                      reader_options=reader, extraction_options=ext,
                                      device=pycolmap.Device.cpu)
            mopt = pycolmap.FeatureMatchingOptions()
            mopt.num_threads = int(threads)
            mopt.use_gpu = False
            vopt = pycolmap.TwoViewGeometryOptions()
            vopt.detect_watermark = False
            vopt.ransac.max_error = 2.0
            pycolmap.match_exhaustive(db_path, matching_options=mopt, verification_options=vopt,
                                      device=pycolmap.Device.cpu)
        db = pycolmap.Database.open(db_path)
        try:
            id_of = {im.name: im.image_id for im in db.read_all_images()}
            index_of = {id_of[n]: i for i, n in enumerate(names)}
            kps = [np.asarray(db.read_keypoints(id_of[n]), np.float64)[:, :2] for n in names]
            pair_ids, geoms = db.read_two_view_geometries()
            matches = []
            for pid, g in zip(pair_ids, geoms, strict=True):
                m = np.asarray(g.inlier_matches, np.int64).reshape(-1, 2)
                if len(m) == 0:
                    continue
                a, b = pycolmap.pair_id_to_image_pair(pid)
                matches.append((index_of[a], index_of[b], m))
        finally:
            db.close()
    return kps, matches


@contextlib.contextmanager
def _quiet_glog() -> Any:
    """Silence COLMAP's glog INFO lines where pycolmap allows it."""
    import pycolmap

    logging = getattr(pycolmap, "logging", None)
    old = None
    if logging is not None and hasattr(logging, "minloglevel"):
        old = logging.minloglevel
        logging.minloglevel = 2
    try:
        yield
    finally:
        if old is not None and logging is not None:
            logging.minloglevel = old


def build_tracks(keypoints: Sequence[np.ndarray],
                 matches: Sequence[tuple[int, int, np.ndarray]]) -> Tracks:
    """Tracks from pairwise matches (connected components of the match graph).

    Args:
        keypoints: Per image (K_i, 2) pixels.
        matches: (i, j, (P, 2) keypoint indices) per pair.

    Returns:
        Tracks (inconsistent ones, with two keypoints in one image, removed).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    offsets = np.concatenate([[0], np.cumsum([len(k) for k in keypoints])]).astype(np.int64)
    n = int(offsets[-1])
    if not matches or n == 0:
        return Tracks(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)), 0)
    src = np.concatenate([offsets[i] + m[:, 0] for i, _, m in matches])
    dst = np.concatenate([offsets[j] + m[:, 1] for _, j, m in matches])
    graph = coo_matrix((np.ones(len(src), np.int8), (src, dst)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    nodes = np.unique(np.concatenate([src, dst]))
    cam = np.searchsorted(offsets, nodes, side="right") - 1
    uniq, pt = np.unique(label[nodes], return_inverse=True)
    # Drop tracks with two observations in one image.
    key = pt * len(keypoints) + cam
    _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    bad_tracks = np.unique(pt[cnt[inv] > 1])
    keep = ~np.isin(pt, bad_tracks)
    uv = np.concatenate(keypoints)[nodes]
    tr = Tracks(cam[keep], pt[keep], uv[keep], len(uniq))
    return tr.subset(np.ones(len(tr.cam_idx), bool))[0]


# Geometry ----------------------------------------------------------------------------------
def triangulate(cams: Sequence[PinholeCamera], tracks: Tracks) -> np.ndarray:
    """Linear multi-view triangulation of every track.

    Works in a frame centred on the cameras' look-at region and scaled to unit size, so the
    equations (which mix 1e6 px focal lengths and 1e5 m distances) stay well conditioned.

    Args:
        cams: Cameras.
        tracks: Observations.

    Returns:
        (n_points, 3) world points.
    """
    Ps = np.stack([c.P for c in cams])
    Ps = Ps / np.linalg.norm(Ps[:, 2, :3], axis=1)[:, None, None]
    # Normalise: centre on the point nearest to all image-centre rays, 1 unit = 1 km.
    unit = 1000.0
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c in cams:
        d = c.R.T @ np.linalg.solve(c.K, np.array([c.width / 2, c.height / 2, 1.0]))
        d /= np.linalg.norm(d)
        M = np.eye(3) - np.outer(d, d)
        A += M
        b += M @ c.center
    shift = np.linalg.lstsq(A, b, rcond=None)[0]
    T = np.eye(4)
    T[:3, :3] *= unit
    T[:3, 3] = shift
    Pn = Ps @ T  # maps normalised points to pixels
    rows_u = Pn[tracks.cam_idx, 0] - tracks.uv[:, :1] * Pn[tracks.cam_idx, 2]
    rows_v = Pn[tracks.cam_idx, 1] - tracks.uv[:, 1:2] * Pn[tracks.cam_idx, 2]
    out = np.zeros((tracks.n_points, 3))
    order = np.argsort(tracks.point_idx, kind="stable")
    bounds = np.searchsorted(tracks.point_idx[order], np.arange(tracks.n_points + 1))
    for k in range(tracks.n_points):
        sel = order[bounds[k]:bounds[k + 1]]
        A = np.concatenate([rows_u[sel], rows_v[sel]])
        A = A / np.linalg.norm(A, axis=1, keepdims=True)
        _, _, vt = np.linalg.svd(A)
        h = vt[-1]
        out[k] = h[:3] / h[3]
    return refine_points(cams, out * unit + shift, tracks)


def refine_points(cams: Sequence[PinholeCamera], points: np.ndarray, tracks: Tracks,
                  iterations: int = 3) -> np.ndarray:
    """Gauss-Newton on the pixel error of each point with the cameras fixed.

    Args:
        cams: Cameras.
        points: (n_points, 3) initial points.
        tracks: Observations.
        iterations: Gauss-Newton steps.

    Returns:
        (n_points, 3) refined points.
    """
    Ks = np.stack([c.K for c in cams])[tracks.cam_idx]
    Rs = np.stack([c.R for c in cams])[tracks.cam_idx]
    ts = np.stack([c.t for c in cams])[tracks.cam_idx]
    KR = Ks @ Rs
    Kt = np.einsum("mij,mj->mi", Ks, ts)
    X = points.copy()
    for _ in range(iterations):
        h = np.einsum("mij,mj->mi", KR, X[tracks.point_idx]) + Kt
        uv = h[:, :2] / h[:, 2:3]
        r = uv - tracks.uv
        # d(uv)/dX = (KR[:2] - uv KR[2]) / h_z
        J = (KR[:, :2, :] - uv[:, :, None] * KR[:, 2:3, :]) / h[:, 2, None, None]
        JTJ = np.zeros((tracks.n_points, 3, 3))
        JTr = np.zeros((tracks.n_points, 3))
        np.add.at(JTJ, tracks.point_idx, np.einsum("mki,mkj->mij", J, J))
        np.add.at(JTr, tracks.point_idx, np.einsum("mki,mk->mi", J, r))
        X = X - np.linalg.solve(JTJ + 1e-12 * np.eye(3), JTr[..., None])[..., 0]
    return X


def reprojection_errors(cams: Sequence[PinholeCamera], points: np.ndarray,
                        tracks: Tracks) -> np.ndarray:
    """(M,) pixel distance of every observation to its point's projection."""
    err = np.empty(len(tracks.cam_idx))
    for i, c in enumerate(cams):
        sel = tracks.cam_idx == i
        if sel.any():
            err[sel] = np.linalg.norm(c.project(points[tracks.point_idx[sel]])[0]
                                      - tracks.uv[sel], axis=1)
    return err


def _huber_weights(r: np.ndarray, delta: float) -> np.ndarray:
    """(M,) IRLS weights of 2D residuals (M, 2) for a Huber loss on their norm."""
    n = np.linalg.norm(r, axis=1)
    return np.where(n <= delta, 1.0, delta / np.maximum(n, 1e-300))


def _huber_cost(r: np.ndarray, delta: float) -> float:
    n = np.linalg.norm(r, axis=1)
    return float(np.where(n <= delta, 0.5 * n * n, delta * (n - 0.5 * delta)).sum())


def _skew(v: np.ndarray) -> np.ndarray:
    """(M, 3, 3) cross-product matrices of (M, 3) vectors."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], -1),
                     np.stack([v[:, 2], z, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], z], -1)], 1)


def _project_obs(Ks: np.ndarray, R: np.ndarray, Cs: np.ndarray, X: np.ndarray,
                 ci: np.ndarray, pi: np.ndarray, obs: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals of observations.

    Args:
        Ks: (C, 3, 3) intrinsics.
        R: (C, 3, 3) rotations.
        Cs: (C, 3) camera centres.
        X: (P, 3) points.
        ci: (M,) camera of each observation.
        pi: (M,) point of each observation.
        obs: (M, 2) observed pixels.

    Returns:
        r: (M, 2) projected minus observed pixels.
        y: (M, 3) points in camera axes (before K).
        h: (M, 3) homogeneous pixels ``K y``.
    """
    y = np.einsum("mij,mj->mi", R[ci], X[pi] - Cs[ci])
    h = np.einsum("mij,mj->mi", Ks[ci], y)
    return h[:, :2] / h[:, 2:3] - obs, y, h


def _jacobians(Ks: np.ndarray, R: np.ndarray, ci: np.ndarray, y: np.ndarray, h: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Analytic Jacobians of :func:`_project_obs` residuals.

    Args:
        Ks: (C, 3, 3) intrinsics.
        R: (C, 3, 3) rotations.
        ci: (M,) camera of each observation.
        y: (M, 3) from :func:`_project_obs`.
        h: (M, 3) from :func:`_project_obs`.

    Returns:
        Jc: (M, 2, 3) d(pixel) / d(rotation update dw), with ``R <- exp(dw) R``.
        Jp: (M, 2, 3) d(pixel) / d(point).
    """
    inv_z = 1.0 / h[:, 2]
    Dh = np.zeros((len(ci), 2, 3))
    Dh[:, 0, 0] = inv_z
    Dh[:, 1, 1] = inv_z
    Dh[:, :, 2] = -h[:, :2] * (inv_z ** 2)[:, None]
    Juv = Dh @ Ks[ci]
    return Juv @ -_skew(y), Juv @ R[ci]


def adjust(cams: Sequence[PinholeCamera], points: np.ndarray, tracks: Tracks,
           max_iter: int = 100, huber_px: float = 1.0, pointing_sigma_px: float = 10.0
           ) -> tuple[list[PinholeCamera], np.ndarray, np.ndarray]:
    """Bundle adjustment of camera rotations and points (see the module notes).

    Levenberg-Marquardt with analytic Jacobians, a Huber loss (IRLS) and the Schur
    complement: the reduced system has 3 unknowns per camera, each point is a 3x3 block.
    Rotation updates are left-multiplied: ``R <- exp(dw) R``.

    Args:
        cams: Initial cameras.
        points: (n_points, 3) initial points (world metres).
        tracks: Observations (each point seen at most once per camera).
        max_iter: LM iteration limit.
        huber_px: Huber loss scale (pixels).
        pointing_sigma_px: Prior on each camera's pointing: the image position of the
            tie points' initial centroid may move by about this much (pixels). It fixes
            the gauge (a shift of the whole scene that all cameras follow) and keeps the
            scene where the RPCs put it, while the few-pixel RPC biases stay cheap.

    Returns:
        cameras: Adjusted cameras (same K and centres, new R and t).
        points: (n_points, 3) adjusted points.
        rotvecs: (n_cams, 3) total rotation corrections (radians).
    """
    n_c, n_p = len(cams), tracks.n_points
    ci, pi, obs = tracks.cam_idx, tracks.point_idx, tracks.uv
    centre = points.mean(0)
    Ks = np.stack([c.K for c in cams])
    Cs = np.stack([c.center for c in cams]) - centre
    R = np.stack([c.R for c in cams])
    X = points - centre
    w_total = np.zeros((n_c, 3))
    cams_idx = np.arange(n_c)
    X_anchor = np.zeros((1, 3))
    anchor_idx = np.zeros(n_c, np.int64)
    uv_anchor0 = _project_obs(Ks, R, Cs, X_anchor, cams_idx, anchor_idx, np.zeros((n_c, 2)))[0]

    # Observations grouped by track length for the Schur complement's pair products.
    order = np.argsort(pi, kind="stable")
    lengths = np.bincount(pi, minlength=n_p)
    groups: list[np.ndarray] = []
    start = np.concatenate([[0], np.cumsum(lengths)])
    for L in np.unique(lengths[lengths > 0]):
        js = np.nonzero(lengths == L)[0]
        groups.append(order[start[js][:, None] + np.arange(L)[None, :]])

    def residuals(R_: np.ndarray, X_: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                           np.ndarray]:
        return _project_obs(Ks, R_, Cs, X_, ci, pi, obs)

    def prior(R_: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        g, y0, h0 = _project_obs(Ks, R_, Cs, X_anchor, cams_idx, anchor_idx, uv_anchor0)
        return g / pointing_sigma_px, y0, h0

    def total_cost(r: np.ndarray, R_: np.ndarray) -> float:
        g = prior(R_)[0]
        return _huber_cost(r, huber_px) + 0.5 * float((g * g).sum())

    r, y, h = residuals(R, X)
    cost = total_cost(r, R)
    mu = 1e-4
    for _ in range(max_iter):
        wt = _huber_weights(r, huber_px)
        Jc, Jp = _jacobians(Ks, R, ci, y, h)
        wr = wt[:, None] * r
        U = np.zeros((n_c, 3, 3))
        V = np.zeros((n_p, 3, 3))
        bc = np.zeros((n_c, 3))
        bp = np.zeros((n_p, 3))
        np.add.at(U, ci, np.einsum("mki,m,mkj->mij", Jc, wt, Jc))
        np.add.at(V, pi, np.einsum("mki,m,mkj->mij", Jp, wt, Jp))
        np.add.at(bc, ci, -np.einsum("mki,mk->mi", Jc, wr))
        np.add.at(bp, pi, -np.einsum("mki,mk->mi", Jp, wr))
        Wm = np.einsum("mki,m,mkj->mij", Jc, wt, Jp)   # per observation (3 cam x 3 pt)
        # Pointing prior, one 2-vector per camera.
        g0, y0, h0 = prior(R)
        G = _jacobians(Ks, R, cams_idx, y0, h0)[0] / pointing_sigma_px
        U += np.einsum("cki,ckj->cij", G, G)
        bc -= np.einsum("cki,ck->ci", G, g0)
        improved = False
        for _try in range(10):
            Vd = V + mu * (np.einsum("pii->pi", V)[:, :, None] * np.eye(3) + 1e-9 * np.eye(3))
            Vinv = np.linalg.inv(Vd)
            Ud = U + mu * (np.einsum("cii->ci", U)[:, :, None] * np.eye(3))
            S = np.zeros((3 * n_c, 3 * n_c))
            for cidx in range(n_c):
                S[3 * cidx:3 * cidx + 3, 3 * cidx:3 * cidx + 3] += Ud[cidx]
            rhs = bc.ravel().copy()
            WVinv = np.einsum("mij,mjk->mik", Wm, Vinv[pi])     # (M, 3, 3)
            rhs_red = np.zeros((n_c, 3))
            np.add.at(rhs_red, ci, -np.einsum("mij,mj->mi", WVinv, bp[pi]))
            rhs = rhs + rhs_red.ravel()
            for g in groups:
                A = WVinv[g]                    # (n, L, 3, 3)
                B = Wm[g]                       # (n, L, 3, 3)
                prod = np.einsum("nlij,nmkj->nlmik", A, B)   # W_a V^-1 W_b^T
                ca = ci[g]
                L = g.shape[1]
                ia = np.repeat(ca[:, :, None], L, 2)
                ib = np.repeat(ca[:, None, :], L, 1)
                blocks = prod.reshape(-1, 3, 3)
                flat = np.zeros((n_c, n_c, 3, 3))
                np.add.at(flat, (ia.ravel(), ib.ravel()), blocks)
                S -= flat.transpose(0, 2, 1, 3).reshape(3 * n_c, 3 * n_c)
            try:
                dc = np.linalg.solve(S, rhs).reshape(n_c, 3)
            except np.linalg.LinAlgError:
                mu *= 10
                continue
            t = bp.copy()
            np.add.at(t, pi, -np.einsum("mji,mj->mi", Wm, dc[ci]))
            dp = np.einsum("pij,pj->pi", Vinv, t)
            R_new = Rotation.from_rotvec(dc).as_matrix() @ R
            X_new = X + dp
            w_new = w_total + dc
            r_new, y_new, h_new = residuals(R_new, X_new)
            c_new = total_cost(r_new, R_new)
            if c_new < cost:
                rel = (cost - c_new) / max(cost, 1e-300)
                R, X, w_total, r, y, h, cost = R_new, X_new, w_new, r_new, y_new, h_new, c_new
                mu = max(mu / 3, 1e-12)
                improved = True
                break
            mu *= 4
        if not improved or rel < 1e-7:
            break
    out = []
    for i, c in enumerate(cams):
        U_, _, Vt = np.linalg.svd(R[i])
        Ri = U_ @ Vt
        out.append(PinholeCamera(c.K, Ri, -Ri @ c.center, c.width, c.height, c.name,
                                 dict(c.meta)))
    return out, X + centre, w_total


def bundle_adjust(cams: Sequence[PinholeCamera], image_dir: Path, *, max_size: int = 1000,
                  max_features: int = 8000, min_track_length: int = 2,
                  max_reproj_px: float = 4.0, max_iter: int = 100, threads: int = 2,
                  matched: tuple[list[np.ndarray], list[tuple[int, int, np.ndarray]]]
                  | None = None,
                  ) -> tuple[list[PinholeCamera], np.ndarray, Tracks, BundleReport]:
    """Tie points and bundle adjustment for a set of fitted cameras.

    Args:
        cams: Fitted cameras; ``name`` is the image file in ``image_dir``.
        image_dir: Folder with the (8-bit) images.
        max_size: Longest side for SIFT.
        max_features: SIFT features per image.
        min_track_length: Shortest track kept.
        max_reproj_px: Outlier threshold (pixels) before and after adjustment.
        max_iter: Solver iterations.
        threads: Threads for SIFT and matching.
        matched: Output of :func:`match_images` for these images, to skip matching.

    Returns:
        cameras: Adjusted cameras.
        points: (N, 3) tie points (world metres).
        tracks: Their observations.
        report: Statistics before and after.
    """
    import time

    rep = BundleReport()
    t0 = time.perf_counter()
    kps, matches = matched if matched is not None else match_images(
        image_dir, [c.name for c in cams], max_size, max_features, threads)
    rep.pairs_verified = len(matches)
    tracks = build_tracks(kps, matches)
    rep.times_s["match"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    min_len = max(2, min_track_length)
    if tracks.n_points == 0:
        return list(cams), np.zeros((0, 3)), tracks, rep
    pts = triangulate(cams, tracks)
    err = reprojection_errors(cams, pts, tracks)
    # First filter on a generous threshold: raw cameras may be off by tens of pixels,
    # which shows as a large error common to most tie points, so the gate follows the
    # median. Then re-triangulate.
    gate = max(4 * max_reproj_px, 3 * float(np.median(err)))
    tracks, _ = tracks.subset(err < gate, min_len)
    if tracks.n_points == 0:
        return list(cams), np.zeros((0, 3)), tracks, rep
    pts = triangulate(cams, tracks)
    err = reprojection_errors(cams, pts, tracks)
    rep.times_s["triangulate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    new_cams, new_pts, _ = adjust(cams, pts, tracks, max_iter)
    err_after = reprojection_errors(new_cams, new_pts, tracks)
    keep = err_after < max_reproj_px
    final, _ = tracks.subset(keep, min_len)
    if final.n_points == 0:
        return list(cams), np.zeros((0, 3)), final, rep
    new_pts = triangulate(new_cams, final)
    rep.times_s["adjust"] = time.perf_counter() - t0
    # Statistics over the same final observations, before and after.
    pts_before = triangulate(cams, final)
    rep.errors_before = reprojection_errors(cams, pts_before, final)
    rep.errors_after = reprojection_errors(new_cams, new_pts, final)
    rep.before = error_stats(rep.errors_before)
    rep.after = error_stats(rep.errors_after)
    rep.n_points, rep.n_observations = final.n_points, len(final.cam_idx)
    mid = new_pts.mean(0)
    rep.pointing_correction_px = {
        c.name: float(np.linalg.norm(n.project(mid)[0] - c.project(mid)[0]))
        for c, n in zip(cams, new_cams, strict=True)}
    return new_cams, new_pts, final, rep
