"""The restorer network: shapes, range, determinism, locality, shift equivariance, gradients."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from restorer_util import random_model

from o2g_warp.restorer.model import (
    LayerNorm2d,
    NetSpec,
    build_model,
    count_parameters,
    spec_from_dict,
)


@pytest.mark.parametrize("shape", [(1, 3, 1, 1), (2, 3, 17, 31), (1, 3, 64, 48)])
def test_any_size_and_range(shape: tuple[int, ...]) -> None:
    m = random_model(seed=1, width=8, enc=(1, 1, 1))
    x = torch.rand(shape, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        y = m(x)
    assert y.shape == x.shape and y.dtype == torch.float32
    assert float(y.min()) >= 0.0 and float(y.max()) <= 1.0
    assert float((y - x).abs().mean()) > 1e-3


def test_default_spec_is_compact_and_reproducible() -> None:
    a, b = build_model(seed=4), build_model(seed=4)
    assert 100_000 < count_parameters(a) < 1_000_000  # a few MB of float32 at most
    for pa, pb in zip(a.state_dict().values(), b.state_dict().values(), strict=True):
        assert torch.equal(pa, pb)
    c = build_model(seed=5)
    assert not torch.equal(a.intro.weight, c.intro.weight)
    # Building a model leaves the global RNG alone.
    torch.manual_seed(0)
    r0 = torch.rand(1)
    torch.manual_seed(0)
    build_model(seed=9)
    assert torch.equal(torch.rand(1), r0)


def test_untrained_blocks_are_identity() -> None:
    """Zero-initialised residual scales: blocks pass their input through at the start."""
    m = build_model(NetSpec(width=8, enc_blocks=(1,), mid_blocks=1, dec_blocks=(1,)))
    blk = m.middle[0]
    h = torch.randn(2, 16, 5, 7)
    with torch.no_grad():
        assert torch.equal(blk(h), h)


def test_layer_norm_matches_reference() -> None:
    ln = LayerNorm2d(6)
    with torch.no_grad():
        ln.weight.copy_(torch.randn(1, 6, 1, 1))
        ln.bias.copy_(torch.randn(1, 6, 1, 1))
    x = torch.randn(3, 6, 9, 11) * 3 + 1
    ref = F.layer_norm(x.permute(0, 2, 3, 1), (6,), ln.weight.flatten(), ln.bias.flatten(),
                       eps=ln.eps).permute(0, 3, 1, 2)
    assert torch.allclose(ln(x), ref, atol=1e-5)


def test_deterministic_forward() -> None:
    m = random_model(seed=2)
    x = torch.rand(2, 3, 40, 52)
    with torch.no_grad():
        assert torch.equal(m(x), m(x.clone()))


def test_output_is_local() -> None:
    """A far-away change leaves the output untouched: no global operation in the net."""
    m = random_model(seed=3, width=8, enc=(1, 1))
    x = torch.rand(1, 3, 32, 256, generator=torch.Generator().manual_seed(1))
    x2 = x.clone()
    x2[..., 200:] = torch.rand(1, 3, 32, 56)
    with torch.no_grad():
        y, y2 = m(x), m(x2)
    assert torch.equal(y[..., :64], y2[..., :64])
    assert not torch.equal(y[..., 200:], y2[..., 200:])


def test_shift_equivariant_at_alignment() -> None:
    """Cropping at a multiple of 2 ** levels gives the same interior output (tiling relies
    on it); an odd shift does not."""
    m = random_model(seed=4, width=8, enc=(1, 1, 1))
    x = torch.rand(1, 3, 48, 160, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        full = m(x)
        aligned = m(x[..., 8:])
        odd = m(x[..., 5:])
    inner = slice(40, 100)
    d_al = (full[..., inner] - aligned[..., slice(inner.start - 8, inner.stop - 8)]).abs().max()
    d_odd = (full[..., inner] - odd[..., slice(inner.start - 5, inner.stop - 5)]).abs().max()
    assert float(d_al) < 1e-5
    assert float(d_odd) > 1e-4


def test_gradient_matches_finite_differences() -> None:
    m = random_model(seed=5, width=4, enc=(1,), mid=1).double()
    x = torch.rand(1, 3, 4, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    probe = torch.randn(1, 3, 4, 5, dtype=torch.float64)

    def g(xx: torch.Tensor) -> torch.Tensor:  # a scalar: one backward pass per check
        return (m.residual(xx) * probe).sum()

    assert torch.autograd.gradcheck(g, (x.requires_grad_(True),), eps=1e-6, atol=1e-6)

    def f(wt: torch.Tensor) -> torch.Tensor:
        out = torch.func.functional_call(m, {"ending.weight": wt}, (x.detach(),), strict=False)
        return (out * probe).sum()

    w = m.ending.weight.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f, (w,), eps=1e-6, atol=1e-6)


def test_spec_round_trip_and_validation() -> None:
    import dataclasses

    s = NetSpec(width=12, enc_blocks=(1, 2), mid_blocks=3, dec_blocks=(2, 1))
    assert spec_from_dict(dataclasses.asdict(s)) == s
    assert s.levels == 2
    with pytest.raises(ValueError, match="same length"):
        NetSpec(enc_blocks=(1, 1), dec_blocks=(1,))
    with pytest.raises(ValueError, match="even"):
        NetSpec(width=7)
