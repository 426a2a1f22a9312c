"""Vectorised PyTorch twin of the plane-sweep NCC cost (tests and benchmark reference).

Same definition as :func:`o2g_warp.kernels.stereo.warp_planes` followed by
:func:`o2g_warp.kernels.stereo.ncc_cost`: bilinear warp through one homography per plane,
window clipped at the image border, NO_COST (-1) for windows with a sample outside the
source or a standard deviation below ``min_std``, else ``1 - NCC``.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def warp_planes_torch(src: torch.Tensor, homographies: torch.Tensor, height: int,
                      width: int) -> torch.Tensor:
    """Warp a source image onto the reference grid for every plane.

    Args:
        src: (Hs, Ws) float32 source intensities.
        homographies: (D, 3, 3) reference pixel -> source pixel (continuous coordinates).
        height: Reference height H.
        width: Reference width W.

    Returns:
        (D, H, W) float32 warped intensities, -1 outside the source's pixel centres.
    """
    hs, ws = src.shape
    d = homographies.shape[0]
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float32) + 0.5,
                          torch.arange(width, dtype=torch.float32) + 0.5, indexing="ij")
    p = torch.stack([u, v, torch.ones_like(u)], dim=-1).reshape(-1, 3)
    q = torch.einsum("dij,nj->dni", homographies.float(), p)
    w = q[..., 2]
    x = q[..., 0] / w
    y = q[..., 1] / w
    ok = (w > 1e-12) & (x >= 0.5) & (y >= 0.5) & (x <= ws - 0.5) & (y <= hs - 0.5)
    grid = torch.stack([2.0 * x / ws - 1.0, 2.0 * y / hs - 1.0], dim=-1).reshape(
        d, height, width, 2)
    img = src.float()[None, None].expand(d, 1, hs, ws)
    out = F.grid_sample(img, grid, mode="bilinear", padding_mode="border",
                        align_corners=False)[:, 0]
    return torch.where(ok.reshape(d, height, width), out, torch.full_like(out, -1.0))


def ncc_cost_torch(ref: torch.Tensor, warped: torch.Tensor, radius: int,
                   min_std: float) -> torch.Tensor:
    """Windowed ``1 - NCC`` of warped planes against the reference.

    Args:
        ref: (H, W) reference intensities.
        warped: (D, H, W) warped source, -1 where invalid.
        radius: Window half size.
        min_std: Untextured threshold on either window's standard deviation.

    Returns:
        (D, H, W) cost in [0, 2], -1 where undefined.
    """
    k = 2 * radius + 1

    def box(x: torch.Tensor) -> torch.Tensor:
        return F.avg_pool2d(x[:, None], k, stride=1, padding=radius,
                            count_include_pad=False)[:, 0]

    a = ref.float()[None]
    bad = box((warped < 0).float()) > 0
    b = warped.clamp_min(0.0)
    ma, mb = box(a), box(b)
    sa = (box(a * a) - ma * ma).clamp_min(0.0).sqrt()
    sb = (box(b * b) - mb * mb).clamp_min(0.0).sqrt()
    cov = box(a * b) - ma * mb
    ncc = (cov / (sa * sb).clamp_min(1e-12)).clamp(-1.0, 1.0)
    undefined = bad | (sa < min_std) | (sb < min_std)
    return torch.where(undefined, torch.full_like(ncc, -1.0), 1.0 - ncc)


def plane_cost_torch(ref: np.ndarray, src: np.ndarray, homographies: np.ndarray, radius: int,
                     min_std: float) -> np.ndarray:
    """NumPy in, NumPy out: warp then NCC cost, (D, H, W) float32."""
    r = torch.from_numpy(np.ascontiguousarray(ref, np.float32))
    s = torch.from_numpy(np.ascontiguousarray(src, np.float32))
    h = torch.from_numpy(np.ascontiguousarray(homographies, np.float32))
    with torch.no_grad():
        w = warp_planes_torch(s, h, r.shape[0], r.shape[1])
        return ncc_cost_torch(r, w, radius, min_std).numpy()
