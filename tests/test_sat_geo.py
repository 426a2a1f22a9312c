"""Frame transforms added to o2g_warp.geo: geodetic <-> ECEF <-> ENU, UTM zones."""

from __future__ import annotations

import numpy as np
import pytest

from o2g_warp.geo import (
    GeoFrame,
    ecef_to_enu,
    ecef_to_geodetic,
    enu_rotation,
    enu_to_crs,
    enu_to_ecef,
    enu_to_geodetic,
    geodetic_to_ecef,
    geodetic_to_enu,
    utm_epsg_for,
)

A_WGS84 = 6378137.0
B_WGS84 = 6356752.314245


def test_ecef_known_values() -> None:
    np.testing.assert_allclose(geodetic_to_ecef(0.0, 0.0, 0.0), [A_WGS84, 0, 0], atol=1e-6)
    np.testing.assert_allclose(geodetic_to_ecef(90.0, 0.0, 100.0), [0, A_WGS84 + 100, 0],
                               atol=1e-6)
    np.testing.assert_allclose(geodetic_to_ecef(0.0, 90.0, 0.0), [0, 0, B_WGS84], atol=1e-3)


def test_geodetic_ecef_round_trip() -> None:
    rng = np.random.default_rng(0)
    lon, lat, alt = rng.uniform(-180, 180, 50), rng.uniform(-85, 85, 50), rng.uniform(-50, 3e3, 50)
    lo, la, al = ecef_to_geodetic(geodetic_to_ecef(lon, lat, alt))
    assert np.abs(lo - lon).max() < 1e-9 and np.abs(la - lat).max() < 1e-9
    assert np.abs(al - alt).max() < 1e-6


def test_enu_axes_and_round_trip() -> None:
    frame = GeoFrame(30.3488, -81.6637, -27.0)
    R = enu_rotation(frame.lat_deg, frame.lon_deg)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-15)
    assert np.linalg.det(R) > 0
    np.testing.assert_allclose(geodetic_to_enu(frame.lon_deg, frame.lat_deg, frame.alt_m, frame),
                               [0, 0, 0], atol=1e-6)
    # Up is up: +10 m height is +10 m z; a point north has y > 0 and x ~ 0.
    np.testing.assert_allclose(geodetic_to_enu(frame.lon_deg, frame.lat_deg, -17.0, frame),
                               [0, 0, 10], atol=1e-6)
    north = geodetic_to_enu(frame.lon_deg, frame.lat_deg + 1e-3, frame.alt_m, frame)
    assert north[1] == pytest.approx(110.86, abs=0.05) and abs(north[0]) < 1e-6
    east = geodetic_to_enu(frame.lon_deg + 1e-3, frame.lat_deg, frame.alt_m, frame)
    assert east[0] == pytest.approx(96.15, abs=0.05) and abs(east[1]) < 1e-3
    pts = np.random.default_rng(1).uniform(-500, 500, (20, 3))
    np.testing.assert_allclose(ecef_to_enu(enu_to_ecef(pts, frame), frame), pts, atol=1e-8)
    lo, la, al = enu_to_geodetic(pts, frame)
    np.testing.assert_allclose(geodetic_to_enu(lo, la, al, frame), pts, atol=1e-6)


def test_utm_zone_and_projection() -> None:
    assert utm_epsg_for(30.35, -81.66) == 32617
    assert utm_epsg_for(-21.23, 55.71) == 32740
    assert utm_epsg_for(48.85, 2.35) == 32631
    with pytest.raises(ValueError):
        utm_epsg_for(89.0, 0.0)
    frame = GeoFrame(30.3488, -81.6637, -27.0, epsg=32617)
    en = enu_to_crs(np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]]), frame)
    # UTM distances near the centre of a zone differ from ground distances by < 0.1 %.
    assert np.linalg.norm(en[1, :2] - en[0, :2]) == pytest.approx(100.0, rel=1e-3)
    assert en[0, 2] == pytest.approx(-27.0, abs=1e-6)
    with pytest.raises(ValueError):
        enu_to_crs(np.zeros((1, 3)), GeoFrame())
