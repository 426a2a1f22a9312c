"""Image losses of the texture optimisation: masked MSE and a separable-Gaussian SSIM.

The SSIM follows Wang et al. 2004 (Gaussian window, sigma 1.5, C1 = (0.01 L)^2,
C2 = (0.03 L)^2) with reflect padding ("same" size) and agrees with ``kornia.metrics.ssim``;
the five local moments are filtered in one grouped, separable convolution, about ten times
cheaper than kornia's dense 2-D filter on the CPU. It runs in PyTorch; its gradient flows to
the rendered image and from there into the Warp tape of the texture lookup.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F

__all__ = ["gaussian_1d", "ssim_map", "view_loss"]


@functools.cache
def gaussian_1d(window: int, sigma: float = 1.5) -> torch.Tensor:
    """(window,) normalised Gaussian taps."""
    x = torch.arange(window, dtype=torch.float32) - (window - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def ssim_map(a: torch.Tensor, b: torch.Tensor, window: int = 11,
             max_val: float = 1.0) -> torch.Tensor:
    """Per-pixel SSIM.

    Args:
        a: (B, C, H, W) images.
        b: (B, C, H, W) images.
        window: Odd Gaussian window size (pixels).
        max_val: Dynamic range L.

    Returns:
        (B, C, H, W) SSIM map.
    """
    if a.shape != b.shape or a.ndim != 4:
        raise ValueError(f"expected two (B, C, H, W) tensors of one shape, got "
                         f"{tuple(a.shape)} and {tuple(b.shape)}")
    c = a.shape[1]
    g = gaussian_1d(window).to(a.dtype)
    stack = torch.cat([a, b, a * a, b * b, a * b], dim=1)
    n = stack.shape[1]
    kx = g.view(1, 1, 1, window).expand(n, 1, 1, window)
    ky = g.view(1, 1, window, 1).expand(n, 1, window, 1)
    pad = window // 2
    f = F.conv2d(F.pad(stack, (pad, pad, 0, 0), mode="reflect"), kx, groups=n)
    f = F.conv2d(F.pad(f, (0, 0, pad, pad), mode="reflect"), ky, groups=n)
    mu_a, mu_b, aa, bb, ab = torch.split(f, c, dim=1)
    c1, c2 = (0.01 * max_val) ** 2, (0.03 * max_val) ** 2
    va = aa - mu_a * mu_a
    vb = bb - mu_b * mu_b
    cov = ab - mu_a * mu_b
    num = (2 * mu_a * mu_b + c1) * (2 * cov + c2)
    den = (mu_a * mu_a + mu_b * mu_b + c1) * (va + vb + c2)
    return num / den


def view_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
              mse_weight: float = 1.0, ssim_weight: float = 0.2,
              window: int = 11, crop: tuple[int, int, int, int] | None = None) -> torch.Tensor:
    """Masked ``mse_weight * MSE + ssim_weight * (1 - SSIM)`` of one image.

    Pixels outside the mask are zeroed in the target (the render is 0 there already), so
    windows at the silhouette compare like with like.

    Args:
        pred: (H, W, 3) rendered image (0 outside the mask).
        target: (H, W, 3) target image.
        mask: (H, W) float 0/1 pixels that see the mesh.
        mse_weight: MSE weight.
        ssim_weight: ``1 - SSIM`` weight.
        window: SSIM window (pixels, odd).
        crop: Optional ``(y0, x0, h, w)``: the SSIM term is computed on this window only
            (the MSE always on the whole image); a random crop per step keeps the SSIM's
            cost bounded on large views.

    Returns:
        Scalar loss.
    """
    m = mask[..., None]
    n = mask.sum().clamp_min(1.0) * 3.0
    t = target * m
    loss = mse_weight * (((pred - t) ** 2) * m).sum() / n
    if ssim_weight > 0:
        p, tc, mc = pred, t, m
        if crop is not None:
            y0, x0, h, w = crop
            p, tc, mc = (a[y0:y0 + h, x0:x0 + w] for a in (pred, t, m))
        if min(mc.shape[:2]) >= window:
            nc = mc.sum().clamp_min(1.0) * 3.0
            smap = ssim_map(p.permute(2, 0, 1)[None], tc.permute(2, 0, 1)[None], window)
            loss = loss + ssim_weight * (1.0 - (smap[0].permute(1, 2, 0) * mc).sum() / nc)
    return loss
