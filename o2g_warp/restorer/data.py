"""Paired training data of the restorer: oblique renders at two levels of detail + degradations.

A pair is (input, target) from one camera: the target is the full-detail render of a
procedural city, the input the reduced-detail render of the same city, further degraded the
way a texture painted from near-nadir satellite views looks from a low, oblique viewpoint:
lost resolution (blur, down/up-sampling), facades smeared along the vertical, per-view colour
shifts, seams between texture patches, sensor noise. Renders are cached per city; the
degradations are random per sample and applied on the fly (batched in PyTorch), except for
the held-out set, which is degraded once with a fixed seed.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from o2g_warp.atomic import save_npz
from o2g_warp.cameras import PinholeCamera
from o2g_warp.errors import InputError
from o2g_warp.restorer.config import RestorerConfig


@dataclass
class PairSet:
    """Rendered pairs (before degradation).

    Attributes:
        target: (N, H, W, 3) uint8 full-detail renders.
        source: (N, H, W, 3) uint8 reduced-detail renders.
        facade: (N, H, W) uint8, 1 where the surface is near-vertical (a facade).
        city: (N,) int64 city seed of each pair.
    """

    target: np.ndarray
    source: np.ndarray
    facade: np.ndarray
    city: np.ndarray

    def __len__(self) -> int:
        return int(self.target.shape[0])

    @staticmethod
    def concat(parts: list[PairSet]) -> PairSet:
        """Stack several sets."""
        if not parts:
            raise ValueError("no pair sets to concatenate")
        return PairSet(*(np.concatenate([getattr(p, f) for p in parts])
                         for f in ("target", "source", "facade", "city")))

    def save(self, path: Path) -> None:
        """Write as a compressed ``.npz`` atomically."""
        save_npz(path, target=self.target, source=self.source, facade=self.facade,
                 city=self.city)

    @staticmethod
    def load(path: Path) -> PairSet:
        """Read a set written by :meth:`save`.

        Raises:
            InputError: Missing, corrupt or inconsistent file.
        """
        try:
            with np.load(path) as z:
                ps = PairSet(z["target"], z["source"], z["facade"], z["city"])
        except (OSError, KeyError, ValueError) as e:
            raise InputError(path, f"unreadable pair cache ({e})") from e
        n = len(ps)
        if ps.source.shape != ps.target.shape or ps.facade.shape != ps.target.shape[:3] \
                or ps.city.shape != (n,) or ps.target.ndim != 4 or ps.target.shape[-1] != 3:
            raise InputError(path, "pair cache arrays have inconsistent shapes")
        return ps


# Cameras -----------------------------------------------------------------------------------
def oblique_cameras(cfg: RestorerConfig, city_seed: int) -> list[PinholeCamera]:
    """Random low-altitude oblique cameras over one city.

    Height ``U(altitude_m) * extent_m / reference_extent_m``, pitch ``U(pitch_deg)`` below
    the horizon, any heading, looking at a point of the central 60 % of the city at z = 0.

    Args:
        cfg: Stage config.
        city_seed: Seed of the city (also seeds the cameras).

    Returns:
        ``views_per_city`` cameras of ``cfg.width`` x ``cfg.height`` pixels.
    """
    rng = np.random.default_rng([city_seed, 7])
    scale = cfg.extent_m / cfg.reference_extent_m
    cams = []
    for k in range(cfg.views_per_city):
        alt = rng.uniform(*cfg.altitude_m) * scale
        pitch = math.radians(rng.uniform(*cfg.pitch_deg))
        heading = rng.uniform(0.0, 2.0 * math.pi)
        target = np.array([*rng.uniform(-0.3, 0.3, 2) * cfg.extent_m, 0.0])
        horiz = np.array([math.cos(heading), math.sin(heading), 0.0])
        direction = horiz * math.cos(pitch) - np.array([0.0, 0.0, math.sin(pitch)])
        eye = target - direction * (alt / math.sin(pitch))
        cams.append(PinholeCamera.look_at(eye.tolist(), target.tolist(), (0.0, 0.0, 1.0),
                                          cfg.fov_deg,
                                          cfg.width, cfg.height, f"c{city_seed}_{k:03d}"))
    return cams


def _to_u8(img: np.ndarray) -> np.ndarray:
    return (np.clip(np.nan_to_num(img), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def render_city_pairs(cfg: RestorerConfig, city_seed: int,
                      progress: Callable[[int], None] | None = None) -> PairSet:
    """Render the pairs of one city with the synthetic benchmark's renderer.

    Args:
        cfg: Stage config.
        city_seed: City seed (``>= 10_000`` keeps it apart from benchmark scenes).
        progress: Called with 1 after each view.

    Returns:
        The city's pairs.
    """
    from o2g_warp.synth.city import generate_city
    from o2g_warp.synth.render import Renderer

    full = Renderer(generate_city(city_seed, cfg.extent_m, lod="full", style=cfg.style))
    reduced = Renderer(generate_city(city_seed, cfg.extent_m, lod="reduced", style=cfg.style))
    tgt, src, fac = [], [], []
    for cam in oblique_cameras(cfg, city_seed):
        hi = full.render(cam, threads=cfg.render_threads)
        lo = reduced.render(cam, threads=cfg.render_threads)
        tgt.append(_to_u8(hi.rgb))
        src.append(_to_u8(lo.rgb))
        fac.append(facade_mask(lo.normal, lo.depth, cam))
        if progress is not None:
            progress(1)
    n = len(tgt)
    return PairSet(np.stack(tgt), np.stack(src), np.stack(fac),
                   np.full(n, city_seed, np.int64))


def facade_mask(normal: np.ndarray, depth: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """Pixels on near-vertical surfaces (facades).

    Args:
        normal: (H, W, 3) unit normals in world coordinates (ENU, z up).
        depth: (H, W) camera depth (metres), inf for sky.
        camera: Unused except for its size check.

    Returns:
        (H, W) uint8, 1 on facades.
    """
    if normal.shape[:2] != (camera.height, camera.width):
        raise ValueError(f"normal map {normal.shape} does not match camera "
                         f"{camera.width}x{camera.height}")
    vertical = np.abs(np.nan_to_num(normal[..., 2])) < 0.5
    return (vertical & np.isfinite(depth)).astype(np.uint8)


# Degradations ------------------------------------------------------------------------------
def _gauss_kernel1d(sigma: torch.Tensor, radius: int) -> torch.Tensor:
    """(B,) sigmas -> (B, 2 r + 1) normalised Gaussian kernels."""
    x = torch.arange(-radius, radius + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (x[None] / sigma[:, None].clamp_min(1e-3)) ** 2)
    return k / k.sum(dim=1, keepdim=True)


def _sep_conv(img: torch.Tensor, kx: torch.Tensor, ky: torch.Tensor) -> torch.Tensor:
    """Per-sample separable filter: img (B, C, H, W), kx/ky (B, K), replicate borders."""
    b, c, h, w = img.shape
    r = kx.shape[1] // 2
    x = F.pad(img.reshape(1, b * c, h, w), (r, r, r, r), mode="replicate")
    kxw = kx.repeat_interleave(c, 0)[:, None, None, :]
    kyw = ky.repeat_interleave(c, 0)[:, None, :, None]
    x = F.conv2d(x, kxw, groups=b * c)
    x = F.conv2d(x, kyw, groups=b * c)
    return x.reshape(b, c, h, w)


def smear_vertical(x: torch.Tensor, mask: torch.Tensor, lengths: torch.Tensor,
                   lmax: int) -> torch.Tensor:
    """Vertical box filter (a facade texture stretched along the vertical), on masked pixels.

    Args:
        x: (B, C, H, W) images.
        mask: (B, 1, H, W) weights in [0, 1] (1 = replace by the smeared value).
        lengths: (B,) box lengths in pixels (odd lengths are exact; even ones use
            ``2 * (L // 2) + 1`` taps).
        lmax: Largest length (sets the kernel size).

    Returns:
        (B, C, H, W) images; borders replicate.
    """
    b = x.shape[0]
    taps = torch.arange(-(lmax // 2), lmax // 2 + 1)
    box = (taps[None].abs() <= lengths[:, None] // 2).float()
    box = box / box.sum(dim=1, keepdim=True)
    ident = (taps == 0).float()[None].expand(b, -1)
    return x + mask * (_sep_conv(x, ident, box) - x)


def gaussian_blur(x: torch.Tensor, sigma: torch.Tensor, radius: int) -> torch.Tensor:
    """Per-sample separable Gaussian blur with replicated borders.

    Args:
        x: (B, C, H, W) images.
        sigma: (B,) standard deviations (pixels).
        radius: Kernel radius (pixels); the kernel has ``2 * radius + 1`` taps.

    Returns:
        (B, C, H, W) blurred images.
    """
    k = _gauss_kernel1d(sigma, radius)
    return _sep_conv(x, k, k)


def colour_transform(x: torch.Tensor, gain: torch.Tensor, bias: torch.Tensor,
                     gamma: torch.Tensor) -> torch.Tensor:
    """``gain * clamp(x, 0, 1) ** gamma + bias`` per sample and channel.

    Args:
        x: (B, 3, H, W) images.
        gain: (B, 3) gains.
        bias: (B, 3) offsets.
        gamma: (B, 1) exponents.

    Returns:
        (B, 3, H, W), not clamped.
    """
    return x.clamp(0.0, 1.0) ** gamma[:, :, None, None] * gain[:, :, None, None] \
        + bias[:, :, None, None]


def _uniform(gen: torch.Generator, n: int, lo: float, hi: float) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=gen)


def degrade(source: torch.Tensor, facade: torch.Tensor, cfg: RestorerConfig,
            gen: torch.Generator) -> torch.Tensor:
    """Degrade reduced-detail renders like satellite-painted textures seen from low altitude.

    Args:
        source: (B, 3, H, W) float32 in [0, 1].
        facade: (B, 1, H, W) float32 facade mask in {0, 1}.
        cfg: Ranges of the degradations.
        gen: Random generator (fixes every random choice).

    Returns:
        (B, 3, H, W) float32 in [0, 1].
    """
    if source.ndim != 4 or source.shape[1] != 3:
        raise ValueError(f"source must be (B, 3, H, W), got {tuple(source.shape)}")
    if facade.shape != (source.shape[0], 1, *source.shape[2:]):
        raise ValueError(f"facade must be (B, 1, H, W) like source, got {tuple(facade.shape)}")
    b, _, h, w = source.shape
    x = source
    # Smeared facades: a vertical box filter, blended in on facade pixels.
    lmax = cfg.smear_len[1]
    if cfg.smear_prob > 0 and lmax > 1:
        lengths = torch.randint(cfg.smear_len[0], lmax + 1, (b,), generator=gen)
        on = (torch.rand(b, generator=gen) < cfg.smear_prob).float()[:, None, None, None]
        x = smear_vertical(x, facade * on, lengths, lmax)
    # Lost resolution: down/up-sampling by 1..3 or a Gaussian blur, per sample.
    lo_s, hi_s = cfg.blur_sigma
    sig = _uniform(gen, b, lo_s, hi_s)
    blurred = gaussian_blur(x, sig, max(1, math.ceil(3 * hi_s)))
    factor = float(_uniform(gen, 1, 1.0, 3.0))
    small = F.interpolate(x, scale_factor=1.0 / factor, mode="area", recompute_scale_factor=True)
    resampled = F.interpolate(small, size=(h, w), mode="bilinear", align_corners=False)
    use_resample = (torch.rand(b, generator=gen) < 0.4).float()[:, None, None, None]
    x = blurred + use_resample * (resampled - blurred)
    # Seams: colour steps across random lines (patch borders of a painted atlas).
    if cfg.seam_prob > 0:
        yy, xx = torch.meshgrid(torch.arange(h, dtype=torch.float32),
                                torch.arange(w, dtype=torch.float32), indexing="ij")
        for _ in range(2):
            ang = _uniform(gen, b, 0.0, math.pi)[:, None, None]
            px = _uniform(gen, b, 0.2, 0.8)[:, None, None] * w
            py = _uniform(gen, b, 0.2, 0.8)[:, None, None] * h
            side = ((xx - px) * torch.cos(ang) + (yy - py) * torch.sin(ang) > 0).float()
            delta = (torch.rand(b, 3, generator=gen) - 0.5) * 2.0 * cfg.color_shift
            on = (torch.rand(b, generator=gen) < cfg.seam_prob).float()[:, None]
            x = x + (on * delta)[:, :, None, None] * side[:, None]
    # Per-view colour shift: gain, bias, gamma.
    c = cfg.color_shift
    gain = 1.0 + (torch.rand(b, 3, generator=gen) - 0.5) * 2.0 * c
    bias = (torch.rand(b, 3, generator=gen) - 0.5) * c
    gamma = 1.0 + (torch.rand(b, 1, generator=gen) - 0.5) * 2.0 * c
    x = colour_transform(x, gain, bias, gamma)
    noise = torch.randn(x.shape, generator=gen) * (torch.rand(b, generator=gen) * cfg.noise_sigma
                                                   )[:, None, None, None]
    return (x + noise).clamp(0.0, 1.0)


# Batches -----------------------------------------------------------------------------------
def to_tensor(u8: np.ndarray) -> torch.Tensor:
    """(N, H, W, 3) uint8 -> (N, 3, H, W) float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(u8)).permute(0, 3, 1, 2).float() / 255.0


def random_crops(pairs: PairSet, cfg: RestorerConfig, gen: torch.Generator,
                 count: int | None = None, degrade_inputs: bool = True
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """One training batch: random crops (with flips) degraded on the fly.

    Args:
        pairs: Training pairs.
        cfg: ``batch_size``, ``crop`` and degradation ranges.
        gen: Random generator.
        count: Crops to draw (default ``cfg.batch_size``).
        degrade_inputs: Degrade the sources (hand-made pairs); False for sources that are
            degraded already (pipeline pairs).

    Returns:
        inputs, targets: (B, 3, crop, crop) float32 in [0, 1].
    """
    n, h, w, _ = pairs.target.shape
    s = cfg.crop
    b = cfg.batch_size if count is None else count
    idx = torch.randint(0, n, (b,), generator=gen).numpy()
    ys = torch.randint(0, h - s + 1, (b,), generator=gen).numpy()
    xs = torch.randint(0, w - s + 1, (b,), generator=gen).numpy()
    flip = (torch.rand(b, generator=gen) < 0.5).numpy()
    tg, sr, fc = [], [], []
    for i, y, x, f in zip(idx, ys, xs, flip, strict=True):
        sl = (i, slice(y, y + s), slice(x, x + s))
        t, so, fa = pairs.target[sl], pairs.source[sl], pairs.facade[sl]
        if f:  # horizontal flips only: vertical keeps the sky up and the smear vertical
            t, so, fa = t[:, ::-1], so[:, ::-1], fa[:, ::-1]
        tg.append(t)
        sr.append(so)
        fc.append(fa)
    target = to_tensor(np.stack(tg))
    source = to_tensor(np.stack(sr))
    facade = torch.from_numpy(np.stack(fc).astype(np.float32))[:, None]
    if not degrade_inputs:
        return source, target
    return degrade(source, facade, cfg, gen), target


def heldout_inputs(pairs: PairSet, cfg: RestorerConfig, seed: int = 12345
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Whole held-out images degraded once with a fixed seed.

    Returns:
        inputs, targets: (N, 3, H, W) float32 in [0, 1].
    """
    gen = torch.Generator().manual_seed(seed)
    src = to_tensor(pairs.source)
    fac = torch.from_numpy(pairs.facade.astype(np.float32))[:, None]
    ins = torch.cat([degrade(src[i:i + 4], fac[i:i + 4], cfg, gen)
                     for i in range(0, len(pairs), 4)])
    return ins, to_tensor(pairs.target)


def city_seeds(cfg: RestorerConfig) -> tuple[list[int], list[int]]:
    """Seeds of the training and held-out cities."""
    train = [cfg.seed_base + i for i in range(cfg.n_cities)]
    held = [cfg.seed_base + cfg.n_cities + i for i in range(cfg.n_heldout_cities)]
    return train, held


def render_key(cfg: RestorerConfig) -> str:
    """Short digest of the config fields that shape the renders (part of cache names)."""
    fields: tuple[object, ...] = (cfg.extent_m, cfg.altitude_m, cfg.reference_extent_m,
                                  cfg.pitch_deg, cfg.fov_deg, cfg.width, cfg.height,
                                  cfg.views_per_city)
    if cfg.style != "all":  # the caches of every earlier run keep their names
        fields = (*fields, cfg.style)
    return hashlib.sha1(json.dumps([list(f) if isinstance(f, tuple) else f for f in fields]
                                   ).encode()).hexdigest()[:10]


def iter_city_caches(data_dir: Path, seeds: list[int], cfg: RestorerConfig
                     ) -> Iterator[tuple[int, Path]]:
    """``(seed, cache path)`` of each city, in order; renders of another config get other
    names, so a changed config never reuses stale pairs.
    """
    key = render_key(cfg)
    for s in seeds:
        yield s, data_dir / f"city_{s}_{key}.npz"
