"""geoloc.geodesy against GeographicLib's test set, an independent sphere formula and pyproj."""

from __future__ import annotations

import gzip

import numpy as np
import pandas as pd
import pyproj
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad
from synth import SHARED

from geoloc import geodesy as g

REF = SHARED / "reference/geodesy"
GEODTEST = REF / "GeodTest-short.dat.gz"
TRONDHEIM = REF / "trondheim_short_direct.csv"
GEOD = pyproj.Geod(ellps="WGS84")
M_PER_DEG = 111_320.0  # metres per degree of arc, near enough to turn degree tolerances into metres

needs_ref = pytest.mark.shared  # fails (never skips) without ../shared: see tests/conftest.py
prop = settings(max_examples=300, deadline=None)

lat_no_pole = st.floats(-85.0, 85.0)
lon_any = st.floats(-180.0, 180.0)
lat_norway = st.floats(58.0, 71.0)
lon_norway = st.floats(4.0, 31.0)
azimuth = st.floats(0.0, 360.0)
short = st.floats(0.0, 100.0)


@pytest.fixture(scope="module")
def geodtest():
    """GeodTest-short rows: lat1 lon1 azi1 lat2 lon2 azi2 s12 a12 m12 S12."""
    with gzip.open(GEODTEST, "rt") as f:
        return np.loadtxt(f)


@pytest.fixture(scope="module")
def trondheim():
    return pd.read_csv(TRONDHEIM)


# ---------------------------------------------------------------------------------------- WGS84 vs GeodTest


@needs_ref
def test_geodtest_subset_is_the_documented_one(geodtest):
    assert geodtest.shape == (10000, 10)
    assert np.sum(geodtest[:, 6] < 1000.0) == 897
    assert np.sum(geodtest[:, 6] < 100.0) == 81


@needs_ref
def test_pyproj_reproduces_geodtest_short_lines_to_10_nm(geodtest):
    r = geodtest[geodtest[:, 6] < 1000.0]
    lon2, lat2, _ = GEOD.fwd(r[:, 1], r[:, 0], r[:, 2], r[:, 6])
    miss = g.geodesic_distance_m(lat2, lon2, r[:, 3], r[:, 4])
    assert miss.max() < 1e-8


@needs_ref
def test_destination_within_1mm_of_geodtest_below_1km(geodtest):
    r = geodtest[geodtest[:, 6] < 1000.0]
    lat2, lon2 = g.destination(r[:, 0], r[:, 1], r[:, 2], r[:, 6])
    miss = g.geodesic_distance_m(lat2, lon2, r[:, 3], r[:, 4])
    assert miss.max() < 1e-3
    # the rows that take the local step are far better than the 1 mm requirement
    local = (r[:, 6] <= g.LOCAL_STEP_MAX_M) & (r[:, 0] <= g.LOCAL_STEP_MAX_LAT_DEG)
    assert local.sum() > 50
    assert miss[local].max() < 1e-5
    assert miss[~local].max() < 1e-8  # pyproj.Geod


@needs_ref
def test_destination_long_lines_go_through_geod(geodtest):
    r = geodtest[:2000]
    lat2, lon2 = g.destination(r[:, 0], r[:, 1], r[:, 2], r[:, 6])
    assert g.geodesic_distance_m(lat2, lon2, r[:, 3], r[:, 4]).max() < 1e-8


@needs_ref
def test_geodesic_inverse_reproduces_geodtest(geodtest):
    r = geodtest[geodtest[:, 6] < 1000.0]
    az, baz, dist = g.geodesic_inverse(r[:, 0], r[:, 1], r[:, 3], r[:, 4])
    assert np.abs(dist - r[:, 6]).max() < 1e-8
    ok = (r[:, 0] < 89.9) & (r[:, 3] < 89.9)  # azimuths are ill-defined at the pole
    assert np.abs((az - r[:, 2] + 180) % 360 - 180)[ok].max() < 1e-7
    assert np.abs((baz - (r[:, 5] + 180) + 180) % 360 - 180)[ok].max() < 1e-7


def test_radii_at_trondheim():
    m, n = g.radii_m(63.43)
    assert m == pytest.approx(6_386_672, abs=1)
    assert n == pytest.approx(6_395_284, abs=1)
    m0, n0 = g.radii_m(0.0)
    assert n0 == pytest.approx(g.WGS84_A_M)
    assert m0 == pytest.approx(g.WGS84_A_M * (1 - g.WGS84_F) ** 2, rel=1e-12)  # a(1-e^2) = b^2/a
    mp, np_ = g.radii_m(90.0)
    assert mp == pytest.approx(np_)


# ------------------------------------------------------------------------------------ the local step


def test_destination_local_within_1mm_of_geod_up_to_100m_at_58_to_71N():
    lat, az, d = np.meshgrid(np.arange(58.0, 71.01, 0.5), np.arange(0.0, 360.0, 5.0), [1.0, 10, 50, 100])
    lat, az, d = lat.ravel(), az.ravel(), d.ravel()
    lon = np.full_like(lat, 10.4)
    a = np.radians(az)
    lat2, lon2 = g.destination_local(lat, lon, d * np.sin(a), d * np.cos(a))
    ref_lon, ref_lat, _ = GEOD.fwd(lon, lat, az, d)
    miss = g.geodesic_distance_m(lat2, lon2, ref_lat, ref_lon)
    assert miss.max() < 1e-3  # the requirement
    assert miss.max() < 1e-6  # what the second-order terms actually give (~1e-7 m)


def test_first_order_step_alone_would_not_be_enough():
    """Why destination_local has curvature terms: dlat = n/M, dlon = e/(N cos lat) misses > 1 mm at 100 m."""
    lat, az, d = 71.0, 90.0, 100.0
    m, n = g.radii_m(lat)
    lat1 = lat
    lon1 = 10.0 + np.degrees(d / (n * np.cos(np.radians(lat))))
    ref_lon, ref_lat, _ = GEOD.fwd(10.0, lat, az, d)
    assert g.geodesic_distance_m(lat1, lon1, ref_lat, ref_lon) > 1e-3
    lat2, lon2 = g.destination_local(lat, 10.0, d, 0.0)
    assert g.geodesic_distance_m(lat2, lon2, ref_lat, ref_lon) < 1e-6


@prop
@given(lat_norway, lon_norway, azimuth, short)
def test_destination_local_property(lat, lon, az, d):
    a = np.radians(az)
    lat2, lon2 = g.destination_local(lat, lon, d * np.sin(a), d * np.cos(a))
    ref_lon, ref_lat, _ = GEOD.fwd(lon, lat, az, d)
    assert g.geodesic_distance_m(lat2, lon2, ref_lat, ref_lon) < 1e-6


@prop
@given(lat_no_pole, lon_any, azimuth, st.floats(-1000.0, 1000.0))
def test_destination_matches_geod_anywhere(lat, lon, az, d):
    lat2, lon2 = g.destination(lat, lon, az, d)
    ref_lon, ref_lat, _ = GEOD.fwd(lon, lat, az, d)
    assert -180.0 <= lon2 <= 180.0
    assert g.geodesic_distance_m(lat2, lon2, ref_lat, ref_lon) < 1e-4


def test_destination_switch_and_broadcasting():
    lat = np.array([[63.0], [85.0]])  # (2, 1): one local row, one Geod row (too far north)
    d = np.array([10.0, 100.0, 5000.0])  # (3,): the last one is too long for the local step
    lat2, lon2 = g.destination(lat, 10.0, 45.0, d)
    assert lat2.shape == lon2.shape == (2, 3)
    ref_lon, ref_lat, _ = GEOD.fwd(
        np.full((2, 3), 10.0), np.broadcast_to(lat, (2, 3)), np.full((2, 3), 45.0), np.broadcast_to(d, (2, 3))
    )
    assert g.geodesic_distance_m(lat2, lon2, ref_lat, ref_lon).max() < 1e-6
    # NaN in, NaN out (no exception from pyproj)
    lat3, lon3 = g.destination([63.0, np.nan], [10.0, 10.0], [0.0, 0.0], [1e4, 1e4])
    assert np.isfinite(lat3[0]) and np.isnan(lat3[1]) and np.isnan(lon3[1])


def test_destination_across_the_antimeridian():
    lat2, lon2 = g.destination(60.0, 179.9999, 90.0, 50.0)
    ref_lon, ref_lat, _ = GEOD.fwd(179.9999, 60.0, 90.0, 50.0)
    assert -180 <= lon2 < -179.99
    assert g.geodesic_distance_m(lat2, lon2, ref_lat, ref_lon) < 1e-6
    e, n = g.enu_from_latlon(60.0, 179.9999, lat2, lon2)
    assert e == pytest.approx(50.0, abs=1e-6) and n == pytest.approx(0.0, abs=1e-6)


# ------------------------------------------------------------------------------ local tangent plane (ENU)


@prop
@given(lat_no_pole, st.floats(-64.0, 64.0), st.floats(-100.0, 100.0), st.floats(-100.0, 100.0))
def test_enu_round_trip_is_exact(lat0, lon0, e, n):
    lat, lon = g.latlon_from_enu(lat0, lon0, e, n)
    e2, n2 = g.enu_from_latlon(lat0, lon0, lat, lon)
    assert abs(e2 - e) < 1e-9 and abs(n2 - n) < 1e-9
    lat3, lon3 = g.latlon_from_enu(lat0, lon0, e2, n2)
    assert abs(lat3 - lat) * M_PER_DEG < 1e-9
    assert abs(lon3 - lon) * M_PER_DEG * np.cos(np.radians(lat)) < 1e-9


@prop
@given(lat_no_pole, lon_any, st.floats(-100.0, 100.0), st.floats(-100.0, 100.0))
def test_enu_round_trip_anywhere_to_float64_rounding(lat0, lon0, e, n):
    """Beyond |lon| = 64 deg one unit in the last place of a float64 longitude is > 1 nm (3 nm at 180)."""
    lat, lon = g.latlon_from_enu(lat0, lon0, e, n)
    e2, n2 = g.enu_from_latlon(lat0, lon0, lat, lon)
    assert abs(e2 - e) < 5e-9 and abs(n2 - n) < 5e-9


def test_enu_round_trip_vectorised_and_consistent_with_destination_local():
    rng = np.random.default_rng(5)
    lat0 = rng.uniform(58, 71, 100_000)
    lon0 = rng.uniform(4, 31, 100_000)
    e, n = rng.uniform(-100, 100, (2, 100_000))
    lat, lon = g.latlon_from_enu(lat0, lon0, e, n)
    lat_d, lon_d = g.destination_local(lat0, lon0, e, n)
    assert np.array_equal(lat, lat_d) and np.array_equal(lon, lon_d)
    e2, n2 = g.enu_from_latlon(lat0, lon0, lat, lon)
    assert np.abs(e2 - e).max() < 1e-9 and np.abs(n2 - n).max() < 1e-9
    # and the other way round, starting from points on the ellipsoid
    e3, n3 = g.enu_from_latlon(lat0, lon0, lat + 1e-4, lon - 1e-4)
    lat4, lon4 = g.latlon_from_enu(lat0, lon0, e3, n3)
    assert np.abs(lat4 - (lat + 1e-4)).max() * M_PER_DEG < 1e-9
    assert np.abs(lon4 - (lon - 1e-4)).max() * M_PER_DEG < 1e-9


def test_enu_matches_geodesic_components_within_100m():
    lat0, az, d = np.meshgrid(np.arange(58.0, 71.1, 1.0), np.arange(0.0, 360.0, 10.0), [5.0, 50.0, 100.0])
    lat0, az, d = lat0.ravel(), az.ravel(), d.ravel()
    lon0 = np.full_like(lat0, 10.0)
    lon, lat, _ = GEOD.fwd(lon0, lat0, az, d)
    e, n = g.enu_from_latlon(lat0, lon0, lat, lon)
    a = np.radians(az)
    assert np.hypot(e - d * np.sin(a), n - d * np.cos(a)).max() < 1e-6


def test_enu_close_to_ecef_tangent_plane():
    """Within 100 m our plane agrees with the ECEF-rotated ENU plane to < 1e-7 m horizontally."""
    lat0, lon0 = 63.43, 10.39
    ecef = pyproj.Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    az = np.arange(0.0, 360.0, 15.0)
    lon, lat, _ = GEOD.fwd(np.full_like(az, lon0), np.full_like(az, lat0), az, np.full_like(az, 100.0))
    x0 = np.array(ecef.transform(lon0, lat0, 0.0))
    x = np.array(ecef.transform(lon, lat, np.zeros_like(lon))) - x0[:, None]
    p, q = np.radians(lat0), np.radians(lon0)
    east = np.array([-np.sin(q), np.cos(q), 0.0])
    north = np.array([-np.sin(p) * np.cos(q), -np.sin(p) * np.sin(q), np.cos(p)])
    e, n = g.enu_from_latlon(lat0, lon0, lat, lon)
    assert np.abs(east @ x - e).max() < 2e-7
    assert np.abs(north @ x - n).max() < 2e-7


def test_enu_broadcasts_one_origin_over_many_points():
    lat, lon = g.latlon_from_enu(63.0, 10.0, np.arange(5.0), np.zeros(5))
    assert lat.shape == (5,)
    e, n = g.enu_from_latlon(63.0, 10.0, lat, lon)
    assert np.allclose(e, np.arange(5.0), atol=1e-9) and np.allclose(n, 0, atol=1e-9)


# ---------------------------------------------------------------------------------- the paper's sphere


def _rotate_on_sphere(lat_deg, lon_deg, distance_m, heading_deg, radius_m):
    """Independent closed form: move the unit vector along the great circle with the given heading."""
    p, q = np.radians(lat_deg), np.radians(lon_deg)
    th = np.radians(heading_deg)
    delta = distance_m / radius_m
    up = np.array([np.cos(p) * np.cos(q), np.cos(p) * np.sin(q), np.sin(p)])
    north = np.array([-np.sin(p) * np.cos(q), -np.sin(p) * np.sin(q), np.cos(p)])
    east = np.array([-np.sin(q), np.cos(q), 0.0 * q])
    direction = np.cos(th) * north + np.sin(th) * east
    v = np.cos(delta) * up + np.sin(delta) * direction
    return np.degrees(np.arctan2(v[2], np.hypot(v[0], v[1]))), np.degrees(np.arctan2(v[1], v[0]))


def _dlon(a, b):
    return (np.asarray(a) - b + 180.0) % 360.0 - 180.0


@prop
@given(st.floats(-80.0, 80.0), lon_any, st.floats(0.0, 100_000.0), azimuth)
def test_inverse_haversine_matches_vector_rotation(lat, lon, d, heading):
    lat2, lon2 = g.inverse_haversine(lat, lon, heading, d)
    ref_lat, ref_lon = _rotate_on_sphere(lat, lon, d, heading, g.EARTH_RADIUS_M)
    assert abs(lat2 - ref_lat) < 1e-9
    assert abs(_dlon(lon2, ref_lon)) < 1e-9


def test_inverse_haversine_vectorised_matches_vector_rotation():
    lat, lon, d, th = np.meshgrid(
        np.arange(-80.0, 81, 10), [-170.0, 10.4], [1.0, 50.0, 1e4], np.arange(0, 360, 30.0)
    )
    lat2, lon2 = g.inverse_haversine(lat, lon, th, d, radius_m=6_371_000.0)
    ref_lat, ref_lon = _rotate_on_sphere(lat, lon, d, th, 6_371_000.0)
    assert lat2.shape == lat.shape
    assert np.abs(lat2 - ref_lat).max() < 1e-9
    assert np.abs(_dlon(lon2, ref_lon)).max() < 1e-9


def test_inverse_haversine_is_exactly_the_papers_equations():
    """No longitude wrapping or other extras: lambda2 = lambda1 + atan2(...) even past 180."""
    lat2, lon2 = g.inverse_haversine(0.0, 179.9999, 90.0, 100.0)
    assert lon2 > 180.0
    assert lat2 == pytest.approx(0.0, abs=1e-12)


@prop
@given(lat_no_pole, lon_any, st.floats(0.0, 1e6), azimuth)
def test_haversine_distance_inverts_inverse_haversine(lat, lon, d, heading):
    lat2, lon2 = g.inverse_haversine(lat, lon, heading, d)
    assert g.haversine_distance_m(lat, lon, lat2, lon2) == pytest.approx(d, abs=1e-6)


@needs_ref
def test_trondheim_table_sphere_and_wgs84(trondheim):
    t = trondheim
    assert len(t) == 144
    lat2, lon2 = g.inverse_haversine(t.lat1_deg, t.lon1_deg, t.azi1_deg, t.s12_m)
    assert np.abs(lat2 - t.lat2_sphere_deg).max() < 1e-9  # haversine 2.9.0, R = 6371.0088 km
    assert np.abs(lon2 - t.lon2_sphere_deg).max() < 1e-9
    wlat, wlon = g.destination(t.lat1_deg, t.lon1_deg, t.azi1_deg, t.s12_m)
    assert np.abs(wlat - t.lat2_wgs84_deg).max() < 1e-11  # geographiclib, 12 decimals in the table
    assert np.abs(wlon - t.lon2_wgs84_deg).max() < 1e-11
    miss = g.geodesic_distance_m(lat2, lon2, wlat, wlon)
    assert np.abs(miss - t.sphere_minus_wgs84_m).max() < 1e-5


@needs_ref
def test_sphere_error_is_0p25_to_0p38_percent_at_trondheim(trondheim):
    t = trondheim
    lat2, lon2 = g.inverse_haversine(t.lat1_deg, t.lon1_deg, t.azi1_deg, t.s12_m)
    wlat, wlon = g.destination(t.lat1_deg, t.lon1_deg, t.azi1_deg, t.s12_m)
    pct = 100 * g.geodesic_distance_m(lat2, lon2, wlat, wlon) / t.s12_m
    assert pct.min() > 0.245 and pct.max() < 0.382
    north = t.azi1_deg.isin([0, 180])
    east = t.azi1_deg.isin([90, 270])
    assert np.allclose(pct[north], 0.246, atol=0.001)
    assert np.allclose(pct[east], 0.381, atol=0.001)
    # and that is just M/R - 1 and N/R - 1
    m, n = g.radii_m(63.4305)
    assert 100 * (m / g.EARTH_RADIUS_M - 1) == pytest.approx(0.246, abs=0.001)
    assert 100 * (n / g.EARTH_RADIUS_M - 1) == pytest.approx(0.381, abs=0.001)
    # in metres, as in the notes: 19 mm at 5 m, 191 mm at 50 m (east)
    assert miss_at(t, 5, 90) == pytest.approx(0.019, abs=0.001)
    assert miss_at(t, 50, 90) == pytest.approx(0.191, abs=0.001)


def miss_at(t, s12, azi):
    row = t[(t.s12_m == s12) & (t.azi1_deg == azi)].iloc[0]
    lat2, lon2 = g.inverse_haversine(row.lat1_deg, row.lon1_deg, row.azi1_deg, row.s12_m)
    wlat, wlon = g.destination(row.lat1_deg, row.lon1_deg, row.azi1_deg, row.s12_m)
    return g.geodesic_distance_m(lat2, lon2, wlat, wlon)


# ---------------------------------------------------------------------------------------- projections


@prop
@given(st.floats(58.0, 71.5), st.floats(4.0, 31.5))
def test_utm33_round_trip(lat, lon):
    e, n = g.utm33_from_latlon(lat, lon)
    lat2, lon2 = g.latlon_from_utm33(e, n)
    assert abs(lat2 - lat) < 1e-9 and abs(lon2 - lon) < 1e-9
    e2, n2 = g.utm33_from_latlon(lat2, lon2)
    assert abs(e2 - e) < 1e-6 and abs(n2 - n) < 1e-6


def test_utm33_vectorised_round_trip_and_shape():
    lat, lon = np.meshgrid(np.linspace(58, 71, 14), np.linspace(4, 31, 10))
    e, n = g.utm33_from_latlon(lat, lon)
    assert e.shape == lat.shape
    lat2, lon2 = g.latlon_from_utm33(e, n)
    assert np.abs(lat2 - lat).max() < 1e-9 and np.abs(lon2 - lon).max() < 1e-9


def test_utm33_on_the_central_meridian_is_the_scaled_meridian_arc():
    """Independent check of the projection: at 15 E, E = 500 km and N = 0.9996 * meridian arc (GRS80)."""
    a, f = 6378137.0, 1 / 298.257222101
    e2 = f * (2 - f)
    for lat in (0.0, 58.0, 63.4305, 71.0):
        arc, _ = quad(
            lambda p: a * (1 - e2) / (1 - e2 * np.sin(p) ** 2) ** 1.5, 0.0, np.radians(lat), epsabs=1e-9
        )
        e, n = g.utm33_from_latlon(lat, 15.0)
        assert e == pytest.approx(500_000.0, abs=1e-6)
        assert n == pytest.approx(0.9996 * arc, abs=1e-4)


def test_wgs84_is_taken_as_etrs89():
    """EPSG:4326 -> 25833 is the pure UTM projection of the coordinates (PROJ's null ETRS89-WGS84 step)."""
    lat, lon = np.array([58.5, 63.4305, 70.9]), np.array([5.7, 10.3951, 25.8])
    pure = pyproj.Transformer.from_crs("EPSG:4258", "EPSG:25833", always_xy=True)
    e0, n0 = pure.transform(lon, lat)
    e, n = g.utm33_from_latlon(lat, lon)
    assert np.abs(e - e0).max() < 1e-9 and np.abs(n - n0).max() < 1e-9


def test_epsg5973_is_utm33_with_heights_passed_through():
    assert pyproj.CRS("EPSG:5973").sub_crs_list[0] == pyproj.CRS("EPSG:25833")
    lat, lon, h = np.array([63.43, 63.44]), np.array([10.39, 10.40]), np.array([12.5, -3.0])
    e, n, h2 = g.epsg5973_from_latlon(lat, lon, h)
    e0, n0 = g.utm33_from_latlon(lat, lon)
    assert np.array_equal(e, e0) and np.array_equal(n, n0) and np.array_equal(h2, h)
    lat2, lon2, h3 = g.latlon_from_epsg5973(e, n, h2)
    assert np.abs(lat2 - lat).max() < 1e-9 and np.abs(lon2 - lon).max() < 1e-9
    assert np.array_equal(h3, h)
    _, _, hb = g.latlon_from_epsg5973(e, n, 7.0)  # a scalar height broadcasts
    assert hb.shape == (2,) and np.all(hb == 7.0)
