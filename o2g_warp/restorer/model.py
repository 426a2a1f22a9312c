"""Compact single-step restorer: a NAFNet-style U-Net that predicts a residual.

The network maps a degraded render to a restored one in one deterministic evaluation:
``y = clamp(x + f(x), 0, 1)`` for ``x`` float32 NCHW RGB in [0, 1]. Every operation is local
(no global pooling, no attention over the whole image), so the output at a pixel depends on
a bounded neighbourhood only; that is what makes tiled inference agree with whole-image
inference away from tile borders. Any height and width is accepted: stride-2 convolutions
round up (``ceil(H / 2)``) and the decoder resizes to the skip connection's size.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class NetSpec:
    """Shape of the network.

    Attributes:
        width: Channels at full resolution; doubles at each level.
        enc_blocks: Blocks per encoder level (its length is the number of downsamplings).
        mid_blocks: Blocks at the coarsest level.
        dec_blocks: Blocks per decoder level (same length as ``enc_blocks``).
        expand: Channel expansion inside a block (before the gate halves it).
    """

    width: int = 16
    enc_blocks: tuple[int, ...] = (1, 1, 2)
    mid_blocks: int = 2
    dec_blocks: tuple[int, ...] = (1, 1, 1)
    expand: int = 2

    def __post_init__(self) -> None:
        if self.width < 2 or self.width % 2:
            raise ValueError(f"width must be an even number >= 2, got {self.width}")
        if len(self.enc_blocks) != len(self.dec_blocks):
            raise ValueError(f"enc_blocks {self.enc_blocks} and dec_blocks {self.dec_blocks} "
                             "must have the same length")
        if self.expand < 1:
            raise ValueError(f"expand must be >= 1, got {self.expand}")

    @property
    def levels(self) -> int:
        """Number of stride-2 downsamplings."""
        return len(self.enc_blocks)


class LayerNorm2d(nn.Module):
    """Layer norm over channels at each pixel (purely local).

    The channel means are 1x1 convolutions with weights 1/C: on the CPU that is several
    times faster than a strided reduction over dim 1 of an NCHW tensor, forward and backward.

    Args:
        channels: C.
        eps: Added to the variance.
    """

    avg: torch.Tensor

    def __init__(self, channels: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(1, channels, 1, 1))
        self.bias = nn.Parameter(torch.zeros(1, channels, 1, 1))
        self.register_buffer("avg", torch.full((1, channels, 1, 1), 1.0 / channels),
                             persistent=False)
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) -> (B, C, H, W)."""
        xc = x - F.conv2d(x, self.avg)
        var = F.conv2d(xc * xc, self.avg)
        return xc * torch.rsqrt(var + self.eps) * self.weight + self.bias


class SimpleGate(nn.Module):
    """Split channels in two halves and multiply them (NAFNet's activation)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 2C, H, W) -> (B, C, H, W)."""
        a, b = x.chunk(2, dim=1)
        return a * b


class NAFBlock(nn.Module):
    """Gated depthwise-conv block followed by a gated feed-forward, both residual.

    The global channel attention of NAFNet is left out on purpose (it would make the output
    depend on the whole image and break tiling).

    Args:
        c: Channels in and out.
        expand: Channel expansion before the gate.
    """

    def __init__(self, c: int, expand: int = 2) -> None:
        super().__init__()
        e = c * expand
        self.norm1 = LayerNorm2d(c)
        self.pw1 = nn.Conv2d(c, e, 1)
        self.dw = nn.Conv2d(e, e, 3, padding=1, groups=e)
        self.pw2 = nn.Conv2d(e // 2, c, 1)
        self.norm2 = LayerNorm2d(c)
        self.ff1 = nn.Conv2d(c, e, 1)
        self.ff2 = nn.Conv2d(e // 2, c, 1)
        self.gate = SimpleGate()
        # Residual scales start at zero: an untrained block is the identity.
        self.beta = nn.Parameter(torch.zeros(1, c, 1, 1))
        self.gamma = nn.Parameter(torch.zeros(1, c, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) -> (B, C, H, W)."""
        y = self.pw2(self.gate(self.dw(self.pw1(self.norm1(x)))))
        x = x + self.beta * y
        y = self.ff2(self.gate(self.ff1(self.norm2(x))))
        return x + self.gamma * y


class NAFUNet(nn.Module):
    """The encoder, middle and decoder levels of a U-Net of :class:`NAFBlock` s.

    Subclasses add their own first and last layers and call :meth:`_build_levels` in their
    constructor and :meth:`_levels` in their forward pass (the levels are attributes of the
    subclass, so their parameter names do not depend on this split).
    """

    encoders: nn.ModuleList
    downs: nn.ModuleList
    middle: nn.Sequential
    ups: nn.ModuleList
    decoders: nn.ModuleList

    def _build_levels(self, width: int, enc_blocks: Sequence[int], mid_blocks: int,
                      dec_blocks: Sequence[int], expand: int = 2) -> None:
        """Levels from ``width`` channels at full resolution, doubling per stride-2 level."""
        self.encoders = nn.ModuleList()
        self.downs = nn.ModuleList()
        chans: list[int] = []
        c = width
        for n in enc_blocks:
            self.encoders.append(nn.Sequential(*[NAFBlock(c, expand) for _ in range(n)]))
            chans.append(c)
            self.downs.append(nn.Conv2d(c, 2 * c, 3, stride=2, padding=1))
            c *= 2
        self.middle = nn.Sequential(*[NAFBlock(c, expand) for _ in range(mid_blocks)])
        self.ups = nn.ModuleList()
        self.decoders = nn.ModuleList()
        for n, skip_c in zip(reversed(dec_blocks), reversed(chans), strict=True):
            self.ups.append(nn.Conv2d(c, skip_c, 1))
            self.decoders.append(nn.Sequential(*[NAFBlock(skip_c, expand) for _ in range(n)]))
            c = skip_c

    def _levels(self, h: torch.Tensor) -> torch.Tensor:
        """(B, width, H, W) -> (B, width, H, W) through every level and skip connection."""
        skips: list[torch.Tensor] = []
        for enc, down in zip(self.encoders, self.downs, strict=True):
            h = enc(h)
            skips.append(h)
            h = down(h)
        h = self.middle(h)
        for up, dec, skip in zip(self.ups, self.decoders, reversed(skips), strict=True):
            h = F.interpolate(up(h), size=skip.shape[-2:], mode="bilinear", align_corners=False)
            h = dec(h + skip)
        return h


class RestorerNet(NAFUNet):
    """Residual U-Net of :class:`NAFBlock` levels.

    Args:
        spec: Network shape.

    Input and output: (B, 3, H, W) float32 RGB in [0, 1], any H, W >= 1.
    """

    def __init__(self, spec: NetSpec | None = None) -> None:
        super().__init__()
        self.spec = spec = spec or NetSpec()
        w = spec.width
        self.intro = nn.Conv2d(3, w, 3, padding=1)
        self._build_levels(w, spec.enc_blocks, spec.mid_blocks, spec.dec_blocks, spec.expand)
        self.ending = nn.Conv2d(w, 3, 3, padding=1)

    def residual(self, x: torch.Tensor) -> torch.Tensor:
        """The predicted correction f(x), (B, 3, H, W), unbounded."""
        return self.ending(self._levels(self.intro(x)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Restore a batch.

        Args:
            x: (B, 3, H, W) float32 RGB in [0, 1].

        Returns:
            (B, 3, H, W) float32 RGB in [0, 1].
        """
        return torch.clamp(x + self.residual(x), 0.0, 1.0)


def build_model(spec: NetSpec | None = None, seed: int = 0) -> RestorerNet:
    """A freshly initialised network with reproducible weights.

    Args:
        spec: Network shape (default :class:`NetSpec`).
        seed: Seed of the weight initialisation.

    Returns:
        The model in eval mode.
    """
    gen_state = torch.random.get_rng_state()
    try:
        torch.manual_seed(seed)
        model = RestorerNet(spec)
    finally:
        torch.random.set_rng_state(gen_state)
    return model.eval()


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def spec_from_dict(d: dict[str, object]) -> NetSpec:
    """Inverse of ``dataclasses.asdict(spec)`` (lists become tuples)."""
    enc = d.get("enc_blocks", NetSpec.enc_blocks)
    dec = d.get("dec_blocks", NetSpec.dec_blocks)
    assert isinstance(enc, Sequence) and isinstance(dec, Sequence)
    return NetSpec(width=int(d.get("width", NetSpec.width)),  # type: ignore[call-overload]
                   enc_blocks=tuple(int(v) for v in enc),
                   mid_blocks=int(d.get("mid_blocks", NetSpec.mid_blocks)),  # type: ignore[call-overload]
                   dec_blocks=tuple(int(v) for v in dec),
                   expand=int(d.get("expand", NetSpec.expand)))  # type: ignore[call-overload]
