"""geoloc.project's ground figures for the app: the frame's distance rings and the map's camera-view wedge.
(World points -> pixels are tested through the overlays in test_annotator and the simulator's pixels.)"""

from __future__ import annotations

import numpy as np
import pytest

from geoloc import geodesy
from geoloc.project import fov_wedge_latlon, ground_rings_latlon

LAT, LON = 63.4184, 10.4028


def test_ground_rings_are_circles_of_the_given_radii_around_the_point():
    lat, lon = ground_rings_latlon(LAT, LON, (5.0, 10.0, 15.0), step_deg=3.0)
    assert lat.shape == lon.shape == (3, 120)
    for radius_m, la, lo in zip((5.0, 10.0, 15.0), lat, lon, strict=True):
        d = geodesy.geodesic_distance_m(np.full(la.shape, LAT), np.full(la.shape, LON), la, lo)
        np.testing.assert_allclose(d, radius_m, atol=1e-6)
    east, north = geodesy.enu_from_latlon(LAT, LON, lat[1], lon[1])
    az = np.degrees(np.arctan2(east, north)) % 360.0
    np.testing.assert_allclose((az - np.arange(0, 360, 3.0) + 180.0) % 360.0 - 180.0, 0.0, atol=1e-6)


@pytest.mark.parametrize("azimuth_deg", [0.0, 95.0, 350.0])
def test_fov_wedge_spans_the_field_of_view_at_the_range(azimuth_deg):
    lat, lon = fov_wedge_latlon(LAT, LON, azimuth_deg, 120.0, range_m=30.0, step_deg=4.0)
    assert lat.shape == lon.shape == (31,)  # 120 / 4 + 1
    d = geodesy.geodesic_distance_m(np.full(lat.shape, LAT), np.full(lat.shape, LON), lat, lon)
    np.testing.assert_allclose(d, 30.0, atol=1e-6)
    east, north = geodesy.enu_from_latlon(LAT, LON, lat, lon)
    az = np.degrees(np.arctan2(east, north))
    rel = (az - azimuth_deg + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(rel[[0, -1]], [-60.0, 60.0], atol=1e-6)  # left edge first, right edge last
    assert np.all(np.diff(rel) > 0)  # clockwise


def test_fov_wedge_clips_a_degenerate_field_of_view():
    lat, lon = fov_wedge_latlon(LAT, LON, 0.0, 0.0)
    assert lat.shape == (2,) and (lat[0], lon[0]) != (lat[1], lon[1])  # 1 deg, never a zero-width sector
    lat, _ = fov_wedge_latlon(LAT, LON, 0.0, 400.0, step_deg=4.0)
    assert lat.shape == (91,)  # 358 deg, never a full or overlapping circle
