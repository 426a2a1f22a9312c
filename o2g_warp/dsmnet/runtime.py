"""Run the height refiner with onnxruntime on the CPU and turn its DSM into a cloud.

:class:`HeightRefiner` opens an ONNX model with the refiner's contract (one float32 input
(N, C, H, W) of :data:`o2g_warp.dsmnet.features.CHANNELS`, one output (N, 1, H, W)), checks
it, and evaluates a feature grid of any size in overlapping tiles blended as the restorer's
(:func:`o2g_warp.restorer.runtime.blend_weights`), so that a city of any area runs in
bounded memory. :func:`refine_cloud` bins a fused cloud, refines its DSM, keeps it near
what many views agree on (:func:`clamp_to_views`) and returns one point per cell at the
refined height, with the colour of the cell's highest point and a normal from the height
gradient.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from o2g_warp.dsmnet.features import (
    CHANNELS,
    HEIGHT_SCALE_M,
    CloudFeatures,
    GridSpec,
    cloud_features,
)
from o2g_warp.errors import InputError
from o2g_warp.pointcloud import PointCloud
from o2g_warp.restorer.runtime import blend_weights, cpu_session, tile_grid

DEFAULT_MODEL: Path = Path(__file__).resolve().parents[1] / "models" / "dsmnet.onnx"
"""The shipped refiner (see ``o2g_warp/models/DSMNET_CARD.md``)."""


class HeightRefiner:
    """An onnxruntime CPU session for a height refiner.

    Args:
        model_path: ONNX file; ``None`` = :data:`DEFAULT_MODEL`.
        tile: Tile side (cells) of grids larger than that.
        overlap: Overlap of neighbouring tiles (cells).
        threads: onnxruntime intra-op threads.

    Raises:
        InputError: A missing or unloadable file, or a model that breaks the contract.
        ValueError: Bad tile, overlap or threads.
    """

    def __init__(self, model_path: str | Path | None = None, tile: int = 512,
                 overlap: int = 96, threads: int = 2) -> None:
        if tile < 1 or overlap < 0 or overlap >= tile or threads < 1:
            raise ValueError(f"need tile >= 1, 0 <= overlap < tile and threads >= 1, got "
                             f"tile={tile}, overlap={overlap}, threads={threads}")
        self.model_path = Path(DEFAULT_MODEL if model_path is None else model_path)
        self.tile, self.overlap = tile, overlap
        if not self.model_path.is_file():
            raise InputError(self.model_path, "height refiner model not found (the shipped "
                                              "one is rebuilt by benchmarks/train_dsmnet.py)")
        self.session = cpu_session(self.model_path, threads)
        ins, outs = self.session.get_inputs(), self.session.get_outputs()
        if len(ins) != 1 or len(outs) != 1:
            raise InputError(self.model_path, f"height refiner contract: expected 1 input and "
                                              f"1 output, got {len(ins)} and {len(outs)}")
        self.input_name = ins[0].name
        shape = ins[0].shape
        if len(shape) != 4 or (isinstance(shape[1], int) and shape[1] != len(CHANNELS)):
            raise InputError(self.model_path, f"height refiner contract: input shape {shape}, "
                                              f"expected (N, {len(CHANNELS)}, H, W)")
        meta = dict(self.session.get_modelmeta().custom_metadata_map)
        if meta.get("o2g.channels", ",".join(CHANNELS)) != ",".join(CHANNELS):
            raise InputError(self.model_path, f"height refiner contract: channels "
                                              f"{meta['o2g.channels']!r}, expected "
                                              f"{','.join(CHANNELS)!r}")
        self.align = max(1, int(meta.get("o2g.align", "16")))
        self.metadata = meta

    def _run(self, x: np.ndarray) -> np.ndarray:
        """(C, h, w) -> (h, w), padding h and w up to the alignment."""
        c, h, w = x.shape
        a = self.align
        ph, pw = -(-h // a) * a, -(-w // a) * a
        xp = np.pad(x, ((0, 0), (0, ph - h), (0, pw - w)), mode="edge")
        y = self.session.run(None, {self.input_name: xp[None].astype(np.float32)})[0]
        y = np.asarray(y)
        if y.shape != (1, 1, ph, pw) or not np.all(np.isfinite(y)):
            raise InputError(self.model_path, f"height refiner returned {y.shape} (finite: "
                                              f"{bool(np.all(np.isfinite(y)))}) for input "
                                              f"{(1, c, ph, pw)}")
        return y[0, 0, :h, :w]

    def predict(self, x: np.ndarray) -> np.ndarray:
        """Normalised heights of a (C, rows, cols) feature grid, (rows, cols) float64."""
        _, rows, cols = x.shape
        gr = tile_grid(rows, self.tile, self.overlap, self.align)
        gc = tile_grid(cols, self.tile, self.overlap, self.align)
        if len(gr.starts) == 1 and len(gc.starts) == 1:
            return self._run(x).astype(np.float64)
        acc = np.zeros((rows, cols))
        wsum = np.zeros((rows, cols))
        for i, r0 in enumerate(gr.starts):
            for j, c0 in enumerate(gc.starts):
                tile = x[:, r0:r0 + gr.size, c0:c0 + gc.size]
                y = self._run(tile)
                h, w = y.shape
                wr = blend_weights(gr.size, self.overlap, i == 0, i == len(gr.starts) - 1)[:h]
                wc = blend_weights(gc.size, self.overlap, j == 0, j == len(gc.starts) - 1)[:w]
                wt = wr[:, None] * wc[None, :]
                acc[r0:r0 + h, c0:c0 + w] += wt * y
                wsum[r0:r0 + h, c0:c0 + w] += wt
        return acc / wsum

    def refine(self, features: CloudFeatures) -> np.ndarray:
        """Refined heights (metres) on the features' grid, (rows, cols) float64."""
        return features.to_heights(self.predict(features.x))


def grid_cloud(features: CloudFeatures, heights: np.ndarray) -> PointCloud:
    """One point per cell at ``heights``, coloured by the cell's highest point.

    Args:
        features: The binned cloud (grid and colours).
        heights: (rows, cols) metres.

    Returns:
        A cloud of rows * cols points with colours and upward-facing normals from the
        height gradient.
    """
    g = features.grid
    x, y = features.grid.centres()
    xyz = np.stack([x.ravel(), y.ravel(), heights.ravel()], axis=1)
    dz_dr, dz_dc = np.gradient(heights, g.cell_m)
    n = np.stack([-dz_dc, dz_dr, np.ones_like(heights)], axis=-1)  # rows run southwards
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return PointCloud(xyz, features.colours, n.reshape(-1, 3).astype(np.float32))


def clamp_to_views(z: np.ndarray, features: CloudFeatures, band_m: float,
                   min_share: float) -> tuple[np.ndarray, np.ndarray]:
    """Keep refined heights near what the views agree on.

    Where the fused cloud fills a cell and at least ``min_share`` of the views' depth maps
    hold a height there, the refined height is clipped to the views' interquartile range
    widened by ``band_m`` on each side. The network, trained on synthetic cities, then
    corrects what the views leave open (holes, cells few views see, cells where they
    disagree) but cannot move a surface that many views put at one height.

    Args:
        z: (rows, cols) refined heights (metres).
        features: The features ``z`` was predicted from.
        band_m: Margin around the interquartile range (metres); < 0 = no clamp.
        min_share: Share of the views a cell needs to be clamped, in [0, 1].

    Returns:
        The clamped heights and the (rows, cols) mask of the cells that moved.
    """
    if band_m < 0:
        return z, np.zeros(z.shape, bool)
    i = {c: k for k, c in enumerate(CHANNELS)}
    x, g = features.x, features.ground
    lo = g + HEIGHT_SCALE_M * x[i["view_q25"]].astype(np.float64) - band_m
    hi = g + HEIGHT_SCALE_M * x[i["view_q75"]].astype(np.float64) + band_m
    held = features.filled & (x[i["view_share"]] >= min_share) & (x[i["view_share"]] > 0)
    out = np.where(held, np.clip(z, lo, hi), z)
    return out, out != z


def bound_lowering(z: np.ndarray, features: CloudFeatures, lower_m: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Let the refiner lower a filled cell by at most ``lower_m`` below its highest point.

    The network's largest moves on synthetic cities raise roofs the sweep put at the
    ground; on real scenes its harmful ones lower roofs that many views measured
    (``benchmarks/results/buildings.md``). This bound keeps the first and caps the second.

    Args:
        z: (rows, cols) refined heights (metres).
        features: The features ``z`` was predicted from (``base``: the cells' highest fused
            point, ``filled``: cells holding one).
        lower_m: Largest lowering (metres); < 0 = no bound.

    Returns:
        The bounded heights and the (rows, cols) mask of the cells that moved.
    """
    if lower_m < 0:
        return z, np.zeros(z.shape, bool)
    out = np.where(features.filled, np.maximum(z, features.base - lower_m), z)
    return out, out != z


def edit_cloud(cloud: PointCloud, features: CloudFeatures, heights: np.ndarray,
               tol_m: float) -> tuple[PointCloud, dict[str, int]]:
    """The fused cloud corrected by a refined DSM instead of replaced by it.

    Fused points more than ``tol_m`` above the refined height of their cell go (roof
    heights carried over the ground beside a wall, floaters), and so do those more than
    ``tol_m`` below the lowest refined height of the cell and its 8 neighbours (points under
    a roof, which no wall explains); a point at the refined height is added to each cell
    whose highest remaining point lies more than ``tol_m`` below it or that holds none
    (roofs the sweep put too low, holes). Everything else stays as MVS measured it: walls,
    the sub-cell detail of roofs and ground, colours and normals.

    Args:
        cloud: The fused cloud (with normals; its colours are kept where present).
        features: The binned cloud ``heights`` was predicted from.
        heights: (rows, cols) refined heights (metres).
        tol_m: Tolerance (metres).

    Returns:
        The edited cloud and counts (points dropped, points added).
    """
    g = features.grid
    flat, inside = g.cells(cloud.xyz[:, :2])
    idx = np.flatnonzero(inside)
    top = heights.ravel()
    low = ndimage.minimum_filter(heights, size=3, mode="nearest").ravel()
    z = cloud.xyz[idx, 2]
    keep = np.ones(len(cloud), bool)
    keep[idx[(z > top[flat] + tol_m) | (z < low[flat] - tol_m)]] = False
    kept_flat = flat[keep[idx]]
    zmax = np.full(g.rows * g.cols, -np.inf)
    np.maximum.at(zmax, kept_flat, cloud.xyz[idx[keep[idx]], 2])
    add = np.flatnonzero(zmax < top - tol_m)
    grid = grid_cloud(features, heights)
    sub = keep.nonzero()[0]
    xyz = np.concatenate([cloud.xyz[sub], grid.xyz[add]])
    rgb = None
    if cloud.rgb is not None and grid.rgb is not None:
        rgb = np.concatenate([cloud.rgb[sub], grid.rgb[add]])
    normals = None
    if cloud.normals is not None and grid.normals is not None:
        normals = np.concatenate([cloud.normals[sub], grid.normals[add]]).astype(np.float32)
    return PointCloud(xyz, rgb, normals), {"dropped": int((~keep).sum()),
                                           "added": int(add.size)}


def refine_cloud(cloud: PointCloud, views: Iterable[np.ndarray] | None,
                 aoi: tuple[float, float, float, float], cell_m: float,
                 refiner: HeightRefiner, band_m: float = -1.0, min_share: float = 0.0,
                 edit_tol_m: float = -1.0, lower_m: float = -1.0
                 ) -> tuple[PointCloud, CloudFeatures, dict[str, Any]]:
    """Bin a fused cloud over ``aoi``, refine its DSM and return it as a grid cloud.

    Args:
        cloud: The fused cloud.
        views: Per-view points of the depth maps before fusion (see
            :func:`o2g_warp.dsmnet.features.cloud_features`).
        aoi: (xmin, ymin, xmax, ymax) of the grid (metres).
        cell_m: Cell size (metres).
        refiner: The network.
        band_m: :func:`clamp_to_views` margin (metres; < 0 = no clamp).
        min_share: :func:`clamp_to_views` share of views.
        edit_tol_m: >= 0: return the fused cloud edited by the refined DSM with this
            tolerance (:func:`edit_cloud`) instead of one point per cell.
        lower_m: :func:`bound_lowering` bound (metres; < 0 = none), after the clamp.

    Returns:
        The refined cloud, the features, and figures for the manifest (cells, filled share,
        mean absolute change from the binned DSM over filled cells, metres, the share
        of cells the clamp and the lowering bound moved, and with ``edit_tol_m`` the points
        dropped and added).
    """
    feats = cloud_features(cloud.xyz, cloud.rgb, GridSpec.over(aoi, cell_m), views)
    z, clamped = clamp_to_views(refiner.refine(feats), feats, band_m, min_share)
    z, bounded = bound_lowering(z, feats, lower_m)
    change = np.abs(z - feats.base)[feats.filled]
    stats = {"cells": int(z.size), "cell_m": float(cell_m),
             "filled": float(feats.filled.mean()),
             "mean_change_m": float(change.mean()) if change.size else 0.0,
             "clamped": float(clamped.mean()),
             "lowering_bounded": float(bounded.mean()),
             "model": str(refiner.model_path.name)}
    if edit_tol_m >= 0:
        edited, counts = edit_cloud(cloud, feats, z, edit_tol_m)
        stats.update(counts)
        return edited, feats, stats
    return grid_cloud(feats, z), feats, stats
