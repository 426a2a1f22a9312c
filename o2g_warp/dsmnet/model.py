"""The height refiner network: a U-Net of gated blocks that corrects a binned MVS DSM.

Input: (B, C, H, W) float32 feature grids (:data:`o2g_warp.dsmnet.features.CHANNELS`);
output: (B, 1, H, W) float32 heights above the local ground in units of
:data:`o2g_warp.dsmnet.features.HEIGHT_SCALE_M`, predicted as a correction of the highest-
point channel (channel 0), so that an untrained network returns its input DSM. The first
layer folds 2 x 2 cells into channels and the last unfolds them (pixel unshuffle and
shuffle), so the blocks run at half the grid's resolution at a quarter of the cost while
the output keeps every cell. Every operation is local, so tiled inference matches
whole-grid inference away from tile borders; any H, W is accepted.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from o2g_warp.dsmnet.features import CHANNELS
from o2g_warp.restorer.model import NAFUNet


@dataclass(frozen=True)
class HeightNetSpec:
    """Shape of the network.

    Attributes:
        width: Channels at full resolution; doubles at each level.
        enc_blocks: Blocks per encoder level (its length is the number of downsamplings).
        mid_blocks: Blocks at the coarsest level.
        dec_blocks: Blocks per decoder level (same length as ``enc_blocks``).
        in_channels: Input channels.
    """

    width: int = 16
    enc_blocks: tuple[int, ...] = (1, 1, 2, 2)
    mid_blocks: int = 2
    dec_blocks: tuple[int, ...] = (1, 1, 1, 1)
    in_channels: int = len(CHANNELS)

    def __post_init__(self) -> None:
        if self.width < 2 or self.width % 2:
            raise ValueError(f"width must be an even number >= 2, got {self.width}")
        if len(self.enc_blocks) != len(self.dec_blocks):
            raise ValueError(f"enc_blocks {self.enc_blocks} and dec_blocks {self.dec_blocks} "
                             "must have the same length")

    @property
    def align(self) -> int:
        """Grid sizes that are multiples of this keep strided layers aligned."""
        return 2 ** (len(self.enc_blocks) + 1)


class HeightNet(NAFUNet):
    """Residual U-Net over feature grids.

    Args:
        spec: Network shape.
    """

    def __init__(self, spec: HeightNetSpec | None = None) -> None:
        super().__init__()
        self.spec = spec = spec or HeightNetSpec()
        w = spec.width
        self.fold = nn.PixelUnshuffle(2)
        self.intro = nn.Conv2d(4 * spec.in_channels, w, 3, padding=1)
        self._build_levels(w, spec.enc_blocks, spec.mid_blocks, spec.dec_blocks)
        self.ending = nn.Conv2d(w, 4, 3, padding=1)
        self.unfold = nn.PixelShuffle(2)
        assert self.ending.bias is not None
        nn.init.zeros_(self.ending.weight)
        nn.init.zeros_(self.ending.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) features -> (B, 1, H, W) normalised heights."""
        rows, cols = x.shape[-2:]
        xp = F.pad(x, (0, cols % 2, 0, rows % 2), mode="replicate")
        h = self._levels(self.intro(self.fold(xp)))
        return x[:, :1] + self.unfold(self.ending(h))[..., :rows, :cols]


def build_model(spec: HeightNetSpec | None = None, seed: int = 0) -> HeightNet:
    """A freshly initialised network with reproducible weights (eval mode)."""
    state = torch.random.get_rng_state()
    try:
        torch.manual_seed(seed)
        model = HeightNet(spec)
    finally:
        torch.random.set_rng_state(state)
    return model.eval()
