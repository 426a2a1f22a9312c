"""RPC model: projection/localisation round trips, derivatives, bad input, rpcm reference."""

from __future__ import annotations

import json
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from o2g_warp.errors import InputError
from o2g_warp.sat.rpc import N_TERMS, RPCModel, monomial_derivatives, monomials

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
JAX = DATA / "jax068"
needs_jax = pytest.mark.skipif(not JAX.is_dir(), reason=f"shared data absent ({JAX})")


def synthetic_rpc(seed: int = 0) -> RPCModel:
    """A smooth RPC with all 20 terms active (row ~ -lat, col ~ lon, small cubic terms)."""
    rng = np.random.default_rng(seed)

    def poly(lin: int, sign: float) -> list[float]:
        c = rng.normal(0, 1e-3, N_TERMS)
        c[lin] = sign * 1.0
        c[3] = 0.05 * sign
        return c.tolist()

    den = lambda: [1.0, *rng.normal(0, 1e-4, N_TERMS - 1).tolist()]  # noqa: E731
    return RPCModel.from_dict({
        "row_offset": 400.0, "row_scale": 410.0, "col_offset": 370.0, "col_scale": 380.0,
        "lat_offset": 30.35, "lat_scale": 0.0027, "lon_offset": -81.66, "lon_scale": 0.0022,
        "alt_offset": -20.0, "alt_scale": 500.0,
        "row_num": poly(2, -1.0), "row_den": den(), "col_num": poly(1, 1.0), "col_den": den()})


def test_monomial_order_and_derivatives_match_finite_differences() -> None:
    L, P, H = np.array([0.3]), np.array([-0.7]), np.array([0.4])
    m = monomials(L, P, H)[:, 0]
    L, P, H = 0.3, -0.7, 0.4
    expected = [1, L, P, H, L * P, L * H, P * H, L * L, P * P, H * H, P * L * H, L ** 3,
                L * P * P, L * H * H, L * L * P, P ** 3, P * H * H, L * L * H, P * P * H, H ** 3]
    np.testing.assert_allclose(m, expected, rtol=0, atol=1e-15)
    L, P, H = np.array([0.3]), np.array([-0.7]), np.array([0.4])
    dL, dP = monomial_derivatives(L, P, H)
    eps = 1e-6
    fd_L = (monomials(L + eps, P, H) - monomials(L - eps, P, H)) / (2 * eps)
    fd_P = (monomials(L, P + eps, H) - monomials(L, P - eps, H)) / (2 * eps)
    np.testing.assert_allclose(dL, fd_L, atol=1e-9)
    np.testing.assert_allclose(dP, fd_P, atol=1e-9)


def test_localize_inverts_project_synthetic() -> None:
    rpc = synthetic_rpc()
    rng = np.random.default_rng(1)
    col = rng.uniform(-10, 760, 500)
    row = rng.uniform(-10, 830, 500)
    alt = rng.uniform(-40, 60, 500)
    lon, lat = rpc.localize(col, row, alt)
    c2, r2 = rpc.project(lon, lat, alt)
    assert np.abs(c2 - col).max() < 1e-6
    assert np.abs(r2 - row).max() < 1e-6
    # And the other way round.
    lo2, la2 = rpc.localize(*rpc.project(lon, lat, alt), alt)
    assert np.abs(lo2 - lon).max() < 1e-11 and np.abs(la2 - lat).max() < 1e-11


def test_projection_matches_hand_evaluation() -> None:
    rpc = synthetic_rpc(3)
    lon, lat, alt = -81.661, 30.351, 12.0
    L = (lon - rpc.lon_offset) / rpc.lon_scale
    P = (lat - rpc.lat_offset) / rpc.lat_scale
    H = (alt - rpc.alt_offset) / rpc.alt_scale
    t = monomials(np.array(L), np.array(P), np.array(H))
    col = (rpc.col_num @ t) / (rpc.col_den @ t) * rpc.col_scale + rpc.col_offset
    row = (rpc.row_num @ t) / (rpc.row_den @ t) * rpc.row_scale + rpc.row_offset
    c, r = rpc.project(lon, lat, alt)
    assert abs(float(c) - float(col)) < 1e-9 and abs(float(r) - float(row)) < 1e-9


def test_shifted_moves_pixels_only() -> None:
    rpc = synthetic_rpc()
    c0, r0 = rpc.project(-81.66, 30.35, 0.0)
    c1, r1 = rpc.shifted(-5.5, 2.25).project(-81.66, 30.35, 0.0)
    assert abs(c1 - c0 + 5.5) < 1e-9 and abs(r1 - r0 - 2.25) < 1e-9


def test_to_dict_round_trip() -> None:
    rpc = synthetic_rpc()
    back = RPCModel.from_dict(json.loads(json.dumps(rpc.to_dict())))
    assert np.array_equal(back.row_num, rpc.row_num) and back.alt_scale == rpc.alt_scale


@pytest.mark.parametrize("change, message", [
    (lambda d: d.pop("col_den"), "lacks the 'col_den'"),
    (lambda d: d["row_num"].append(0.0), "21 coefficients"),
    (lambda d: d["row_num"].pop(), "19 coefficients"),
    (lambda d: d.update(lat_scale=0.0), "'lat_scale' is zero"),
    (lambda d: d.update(alt_offset=float("nan")), "NaN"),
    (lambda d: d["col_num"].__setitem__(4, float("nan")), "NaN"),
    (lambda d: d.pop("row_offset"), "lacks 'row_offset'"),
    (lambda d: d.update(lon_scale="abc"), "not a number"),
])
def test_bad_coefficients_are_refused(change, message) -> None:  # type: ignore[no-untyped-def]
    d = synthetic_rpc().to_dict()
    change(d)
    with pytest.raises(InputError, match=message) as e:
        RPCModel.from_dict(d, "cam.json")
    assert e.value.path == "cam.json"


def _load_rpcm():  # type: ignore[no-untyped-def]
    """rpcm's model module, reference only (its srtm4 dependency is not needed for it)."""
    pytest.importorskip("geojson", reason="rpcm needs geojson (pip install geojson)")
    sys.modules.setdefault("srtm4", types.ModuleType("srtm4"))
    return pytest.importorskip("rpcm.rpc_model", reason="rpcm not installed")


@needs_jax
@pytest.mark.shared_data
@pytest.mark.parametrize("folder", ["rpc_ba", "rpc_raw"])
def test_against_rpcm_on_jax(folder: str) -> None:
    rpcm = _load_rpcm()
    for path in sorted((JAX / folder).glob("*.json"))[:4]:
        d = json.loads(path.read_text())
        ours = RPCModel.from_dict(d["rpc"], str(path))
        ref = rpcm.RPCModel(d["rpc"], dict_format="rpcm")
        rng = np.random.default_rng(0)
        col = rng.uniform(0, d["width"], 200)
        row = rng.uniform(0, d["height"], 200)
        alt = rng.uniform(d["min_alt"], d["max_alt"], 200)
        lon, lat = ours.localize(col, row, alt)
        lon_r, lat_r = ref.localization(col, row, alt)
        # rpcm iterates to ~1e-? deg; both must agree to far below a pixel (1 px ~ 3e-6 deg).
        assert np.abs(lon - lon_r).max() < 1e-9 and np.abs(lat - lat_r).max() < 1e-9
        c, r = ours.project(lon, lat, alt)
        c_r, r_r = ref.projection(lon, lat, alt)
        assert np.abs(c - c_r).max() < 1e-8 and np.abs(r - r_r).max() < 1e-8
        assert np.abs(c - col).max() < 1e-6 and np.abs(r - row).max() < 1e-6


@needs_jax
@pytest.mark.shared_data
def test_round_trip_on_every_jax_crop() -> None:
    for path in sorted((JAX / "rpc_ba").glob("*.json")):
        d = json.loads(path.read_text())
        rpc = RPCModel.from_dict(d["rpc"], str(path))
        u, v, z = np.meshgrid(np.linspace(0, d["width"], 9), np.linspace(0, d["height"], 9),
                              np.linspace(d["min_alt"], d["max_alt"], 3))
        lon, lat = rpc.localize(u, v, z)
        c, r = rpc.project(lon, lat, z)
        assert np.abs(c - u).max() < 1e-6 and np.abs(r - v).max() < 1e-6, path.name
