"""Sphere, WGS84 ellipsoid, local tangent plane and UTM33: the geodesy the locate pipeline needs.

Modelled on `pyproj.Geod`: small, vectorised functions with the unit in every argument name. Every function
accepts numpy arrays (or scalars) that broadcast against each other and returns arrays; there are no Python
loops over points and no global mutable state (the pyproj `Geod` and `Transformer` objects are built once and
cached; pyproj >= 3.1 makes them thread-safe). Latitudes and longitudes are degrees, azimuths/headings degrees
clockwise from true north, distances metres. Argument order is always latitude before longitude (unlike
pyproj, which takes longitude first).

Three ways to step from a point by a distance and a heading (the first two both take `(lat_deg, lon_deg,
azimuth_deg, distance_m)`, the order of `pyproj.Geod.fwd`'s `(lons, lats, az, dist)` with latitude first):

* `inverse_haversine` - exactly the paper's two equations (Shami et al., "Geolocation Estimation") on a sphere
  of radius R. At 63.43 N it misses the WGS84 answer by 0.246 % of the distance going north and 0.381 % going
  east (19 mm at 5 m, 191 mm at 50 m east), because the ellipsoid's meridian radius M = 6,386,672 m and
  prime-vertical radius N = 6,395,284 m there are both larger than R = 6,371,009 m. Kept to reproduce the
  paper.
* `destination` - the WGS84 geodesic (`pyproj.Geod(ellps="WGS84").fwd`, GeographicLib, nanometre-exact),
  with a fast path: for |distance| <= `LOCAL_STEP_MAX_M` (250 m) at |lat| <= `LOCAL_STEP_MAX_LAT_DEG` (80 deg)
  it uses `destination_local`, whose miss against the geodesic is below 10 um there (0.1 um at 100 m at
  58-71 N).
* `destination_local` / `latlon_from_enu` - a second-order step in the local tangent plane, using M and N at
  the start latitude plus the curvature terms (meridian convergence) of the geodesic's Taylor expansion.
  Dropping the second-order terms (plain dlat = north/M, dlon = east/(N cos lat)) would err 0.65 mm at 50 m
  and 2.6 mm at 100 m at 58-71 N; with them the error is ~1e-7 m at 100 m. About 5x faster than Geod.fwd.

The local tangent-plane coordinates (`enu_from_latlon`, `latlon_from_enu`) are the east/north components of
the geodesic from the origin: east = s sin(azimuth), north = s cos(azimuth) (azimuthal-equidistant-like).
Within 100 m they coincide with the ECEF-rotated ENU plane to < 1e-7 m horizontally (the plane's "up" of a
point on the ellipsoid, -s^2/2R = -0.8 mm at 100 m, is not modelled). `enu_from_latlon` inverts
`latlon_from_enu` by a fixed-point iteration, so the two are exact inverses to float64 rounding of the degrees
(< 1e-9 m for |lon| < 64 deg, Norway included; up to 3e-9 m near +-180 where a longitude's last bit is 3 nm).
Not meant for |lat| > 89 deg or offsets beyond a few km.

Datums: the vehicle's GNSS (RTK via Kartverket's CPOS) delivers ETRS89, which today differs from WGS84 (ITRF)
by about 0.9 m in Norway (plate motion since 1989). We treat every latitude/longitude in this project as
ETRS89, and EPSG:4326 -> EPSG:25833 is PROJ's null "ETRS89 to WGS 84 (1)" step plus the UTM projection, i.e.
the pure projection of the coordinates as given. The sphere/ellipsoid formulas above use the WGS84 ellipsoid,
which differs from ETRS89's GRS80 by 0.1 mm in the semi-minor axis (negligible).
"""

from __future__ import annotations

import functools

import numpy as np
import pyproj

__all__ = [
    "EARTH_RADIUS_M",
    "WGS84_A_M",
    "WGS84_F",
    "LOCAL_STEP_MAX_M",
    "LOCAL_STEP_MAX_LAT_DEG",
    "inverse_haversine",
    "haversine_distance_m",
    "radii_m",
    "destination",
    "destination_local",
    "geodesic_inverse",
    "geodesic_distance_m",
    "enu_from_latlon",
    "latlon_from_enu",
    "utm33_from_latlon",
    "latlon_from_utm33",
    "epsg5973_from_latlon",
    "latlon_from_epsg5973",
]

EARTH_RADIUS_M = 6371008.8  # IUGG mean radius R1 (also the `haversine` package's default, 6371.0088 km)
WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared
_DEG_PER_RAD = 180.0 / np.pi

LOCAL_STEP_MAX_M = 250.0  # `destination` uses destination_local up to this |distance| ...
LOCAL_STEP_MAX_LAT_DEG = 80.0  # ... at start latitudes up to this |lat|; pyproj.Geod beyond


# --------------------------------------------------------------------------------------------------- helpers


@functools.lru_cache(maxsize=1)
def _geod() -> pyproj.Geod:
    return pyproj.Geod(ellps="WGS84")


@functools.cache
def _transformer(src: str, dst: str) -> pyproj.Transformer:
    return pyproj.Transformer.from_crs(src, dst, always_xy=True)


def _f64(*arrays):
    """Broadcast the inputs against each other as float64 arrays."""
    return np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in arrays))


def _out(a):
    """Arrays as they are, 0-d results as numpy scalars (like numpy's own ufuncs)."""
    return np.asarray(a)[()]


def _wrap_lon(lon_deg: np.ndarray) -> np.ndarray:
    """Longitudes back into [-180, 180], touching only those outside (so in-range values keep every bit)."""
    lon_deg = np.asarray(lon_deg, dtype=np.float64)
    if np.any(np.abs(lon_deg) > 180.0):
        lon_deg = np.where(
            lon_deg > 180.0, lon_deg - 360.0, np.where(lon_deg < -180.0, lon_deg + 360.0, lon_deg)
        )
    return _out(lon_deg)


# ------------------------------------------------------------------------------------- the paper: a sphere


def inverse_haversine(lat_deg, lon_deg, azimuth_deg, distance_m, radius_m=EARTH_RADIUS_M):
    """The paper's inverse haversine on a sphere of radius `radius_m`, returns (lat_deg, lon_deg).

    phi2 = asin(sin phi1 cos(d/R) + cos phi1 sin(d/R) cos theta)
    lambda2 = lambda1 + atan2(sin theta sin(d/R) cos phi1, cos(d/R) - sin phi1 sin phi2)

    Exactly those two equations, nothing else: the longitude is not wrapped into [-180, 180]. Off from the
    WGS84 answer by ~0.25-0.38 % of the distance in Norway (see the module docstring); use `destination` for
    accurate work.

    >>> lat, lon = inverse_haversine(63.4305, 10.3951, 90.0, 1000.0)  # 1 km due east in Trondheim
    >>> print(f"{lat:.6f} {lon:.6f}")
    63.430499 10.415206
    """
    phi1 = np.radians(lat_deg)
    lam1 = np.radians(lon_deg)
    theta = np.radians(azimuth_deg)
    delta = np.asarray(distance_m, dtype=np.float64) / radius_m
    sin_phi1, cos_phi1 = np.sin(phi1), np.cos(phi1)
    sin_d, cos_d = np.sin(delta), np.cos(delta)
    phi2 = np.arcsin(sin_phi1 * cos_d + cos_phi1 * sin_d * np.cos(theta))
    lam2 = lam1 + np.arctan2(np.sin(theta) * sin_d * cos_phi1, cos_d - sin_phi1 * np.sin(phi2))
    return np.degrees(phi2), np.degrees(lam2)


def haversine_distance_m(lat1_deg, lon1_deg, lat2_deg, lon2_deg, radius_m=EARTH_RADIUS_M):
    """Great-circle distance on a sphere of radius `radius_m` (the haversine formula), metres.

    One degree of latitude on the mean-radius sphere (the WGS84 geodesic says 111469.54 m there):

    >>> print(f"{haversine_distance_m(63.0, 10.0, 64.0, 10.0):.2f}")
    111195.08
    """
    phi1, phi2 = np.radians(lat1_deg), np.radians(lat2_deg)
    dphi = phi2 - phi1
    dlam = np.radians(np.asarray(lon2_deg, dtype=np.float64) - lon1_deg)
    h = np.sin(dphi / 2.0) ** 2 + np.cos(phi1) * np.cos(phi2) * np.sin(dlam / 2.0) ** 2
    return 2.0 * radius_m * np.arcsin(np.sqrt(np.clip(h, 0.0, 1.0)))


# ------------------------------------------------------------------------------------------ WGS84 ellipsoid


def radii_m(lat_deg):
    """WGS84 radii of curvature at `lat_deg`: (M meridian, N prime vertical), metres.

    >>> m, n = radii_m(63.0)
    >>> print(f"{m:.1f} {n:.1f}")
    6386282.6 6395153.5
    """
    s = np.sin(np.radians(lat_deg))
    w2 = 1.0 - _E2 * s * s
    n = WGS84_A_M / np.sqrt(w2)
    m = n * (1.0 - _E2) / w2
    return m, n


def local_step_terms(lat0_deg):
    """Per-origin coefficients of the second-order geodesic step (see `destination_local`).

    dphi = n/M - kee e^2 - knn n^2,   dlam = e (1/(N cos phi) + ken n)   (radians)

    Precomputed once per origin, they give the very step `destination_local` computes:

    >>> terms = local_step_terms(63.4305)
    >>> destination_local(63.4305, 10.3951, 30.0, 40.0, terms) == destination_local(63.4305, 10.3951, 30.0, 40.0)
    True
    """
    phi = np.radians(lat0_deg)
    s, c = np.sin(phi), np.cos(phi)
    w2 = 1.0 - _E2 * s * s
    n_rad = WGS84_A_M / np.sqrt(w2)
    m_rad = n_rad * (1.0 - _E2) / w2
    t = s / c
    inv_m = 1.0 / m_rad
    inv_nc = 1.0 / (n_rad * c)
    g = _E2 * s * c / w2  # M'/M / 3 = N'/N
    kee = 0.5 * t * inv_m / n_rad  # meridian convergence: going east on a geodesic loses latitude
    knn = 1.5 * g * inv_m * inv_m  # M'/(2 M^3): M grows with latitude
    # d/ds of sin(a)/(N cos phi) along the geodesic: azimuth change (tan phi / N) and d(1/(N cos phi))/dphi
    ken = 0.5 * (t * inv_nc / n_rad + (s - g * c) * inv_nc * inv_m / c)
    return inv_m, inv_nc, kee, knn, ken


def destination_local(lat_deg, lon_deg, east_m, north_m, terms=None):
    """Step (east_m, north_m) in the local tangent plane at (lat_deg, lon_deg), returns (lat_deg, lon_deg).

    The geodesic of length s = hypot(east, north) and azimuth atan2(east, north), expanded to second order in
    s/R: dlat = north/M - east^2 tan(phi)/(2MN) - north^2 M'/(2M^3), dlon = east/(N cos phi) +
    east*north*(tan(phi)/(N^2 cos phi) + (N sin phi - N' cos phi)/(M N^2 cos^2 phi))/2, with M, N = `radii_m`
    at the start latitude. Miss against pyproj.Geod.fwd: ~1e-7 m at 100 m (58-71 N), ~1e-6 m at 250 m,
    growing as s^3 / cos^2(lat). Longitudes are returned in [-180, 180].

    `terms` may carry `local_step_terms(lat0)` precomputed for a nearby latitude (e.g. the GNSS fix before an
    interpolated pose): with fixes 3 m apart the step then changes by < 0.05 mm at 25 m (mostly in longitude,
    relative error tan(lat) * dlat).

    >>> lat, lon = destination_local(63.4305, 10.3951, 30.0, 40.0)  # 30 m east, 40 m north
    >>> print(f"{lat:.9f} {lon:.9f}")
    63.430858845 10.395700907
    >>> east, north = enu_from_latlon(63.4305, 10.3951, lat, lon)  # the exact inverse
    >>> print(f"{east:.9f} {north:.9f}")
    30.000000000 40.000000000
    """
    lat, lon, e, n = _f64(lat_deg, lon_deg, east_m, north_m)
    return _local_step(lat, lon, e, n, local_step_terms(lat) if terms is None else terms)


def _local_step(lat, lon, e, n, terms):
    """destination_local with the per-origin `terms` (from `local_step_terms(lat)`) precomputed, e.g. per fix."""
    inv_m, inv_nc, kee, knn, ken = terms
    dphi = n * (inv_m - knn * n) - kee * (e * e)
    dlam = e * (inv_nc + ken * n)
    return lat + dphi * _DEG_PER_RAD, _wrap_lon(lon + dlam * _DEG_PER_RAD)


def latlon_from_enu(lat0_deg, lon0_deg, east_m, north_m):
    """Local tangent-plane (east_m, north_m) at origin (lat0, lon0) -> (lat_deg, lon_deg).

    The same map as `destination_local`; `enu_from_latlon` is its exact inverse.

    >>> lat, lon = latlon_from_enu(63.4305, 10.3951, 30.0, 40.0)
    >>> print(f"{lat:.9f} {lon:.9f}")
    63.430858845 10.395700907
    """
    return destination_local(lat0_deg, lon0_deg, east_m, north_m)


def enu_from_latlon(lat0_deg, lon0_deg, lat_deg, lon_deg):
    """(lat_deg, lon_deg) -> (east_m, north_m) in the local tangent plane at origin (lat0, lon0).

    Inverts `latlon_from_enu` by fixed-point iteration (each step gains a factor ~s/R, i.e. ~1e-5 at 100 m),
    so latlon_from_enu(enu_from_latlon(p)) == p to float64 rounding (< 1e-9 m in Norway). Accurate to ~1e-7 m
    against the WGS84 geodesic within 100 m (see `destination_local`). Longitude differences wrap across 180.

    >>> east, north = enu_from_latlon(0.0, 179.9999, 0.0, -179.9999)  # across the antimeridian: 0.0002 deg east
    >>> print(f"{east:.3f} {north:.3f}")
    22.264 0.000
    """
    lat0, lon0, lat, lon = _f64(lat0_deg, lon0_deg, lat_deg, lon_deg)
    inv_m, inv_nc, kee, knn, ken = local_step_terms(lat0)
    dphi = np.radians(lat - lat0)
    dlam = np.radians(_wrap_lon(lon - lon0))
    m_rad = 1.0 / inv_m
    n = dphi * m_rad
    e = dlam / inv_nc
    for _ in range(12):
        n_new = (dphi + kee * e * e + knn * n * n) * m_rad
        e_new = dlam / (inv_nc + ken * n_new)
        change = np.fmax.reduce(np.abs(n_new - n) + np.abs(e_new - e), axis=None, initial=0.0)  # ignores NaN
        n, e = n_new, e_new
        if change <= 1e-12:
            break
    return e, n


def destination(lat_deg, lon_deg, azimuth_deg, distance_m):
    """WGS84 geodesic from (lat_deg, lon_deg) along `azimuth_deg` for `distance_m` -> (lat_deg, lon_deg).

    Points with |distance_m| <= LOCAL_STEP_MAX_M (250 m) and |lat| <= LOCAL_STEP_MAX_LAT_DEG (80 deg) take the
    fast `destination_local` step (miss < 10 um there, ~0.1 um at 100 m); all others go through
    pyproj.Geod(ellps="WGS84").fwd (GeographicLib, exact to ~10 nm at any distance). Negative distances step
    backwards. Longitudes are returned in [-180, 180].

    Either way the geodesic back (`geodesic_inverse`) finds the azimuth and the distance again:

    >>> for distance_m in (50.0, 5000.0):  # the local step, then pyproj
    ...     lat, lon = destination(63.4305, 10.3951, 30.0, distance_m)
    ...     az, back_az, d = geodesic_inverse(63.4305, 10.3951, lat, lon)
    ...     print(f"{az:.6f} {d:.6f}")
    30.000000 50.000000
    30.000000 5000.000000
    """
    lat, lon, az, dist = _f64(lat_deg, lon_deg, azimuth_deg, distance_m)
    local = (np.abs(dist) <= LOCAL_STEP_MAX_M) & (np.abs(lat) <= LOCAL_STEP_MAX_LAT_DEG)
    if local.all():
        a = np.radians(az)
        return destination_local(lat, lon, dist * np.sin(a), dist * np.cos(a))
    lat2 = np.full(lat.shape, np.nan)
    lon2 = np.full(lat.shape, np.nan)
    if local.any():
        a = np.radians(az[local])
        d = dist[local]
        lat2[local], lon2[local] = destination_local(lat[local], lon[local], d * np.sin(a), d * np.cos(a))
    far = ~local & np.isfinite(lat) & np.isfinite(lon) & np.isfinite(az) & np.isfinite(dist)
    if far.any():
        lon2[far], lat2[far], _ = _geod().fwd(lon[far], lat[far], az[far], dist[far])
    return _out(lat2), _out(lon2)


def geodesic_inverse(lat1_deg, lon1_deg, lat2_deg, lon2_deg):
    """WGS84 inverse problem (pyproj.Geod.inv): (azimuth_deg at 1 towards 2, back_azimuth_deg at 2 towards 1,
    distance_m). Azimuths in (-180, 180].

    >>> az, back_az, d = geodesic_inverse(63.0, 10.0, 64.0, 10.0)  # due north along a meridian
    >>> print(f"{az:.1f} {back_az:.1f} {d:.2f}")
    0.0 180.0 111469.54
    """
    lat1, lon1, lat2, lon2 = _f64(lat1_deg, lon1_deg, lat2_deg, lon2_deg)
    shape = lat1.shape
    az, baz, dist = _geod().inv(lon1.ravel(), lat1.ravel(), lon2.ravel(), lat2.ravel())
    return _out(np.reshape(az, shape)), _out(np.reshape(baz, shape)), _out(np.reshape(dist, shape))


def geodesic_distance_m(lat1_deg, lon1_deg, lat2_deg, lon2_deg):
    """WGS84 geodesic distance between two points, metres (the paper's error measure, via pyproj.Geod).

    Vectorised like every function here: arrays in, arrays out.

    >>> d = geodesic_distance_m(np.array([63.0, 63.0]), np.array([10.0, 10.0]), np.array([64.0, 63.0]),
    ...                         np.array([10.0, 11.0]))
    >>> print(np.round(d, 2))
    [111469.54  50672.31]
    """
    return geodesic_inverse(lat1_deg, lon1_deg, lat2_deg, lon2_deg)[2]


# ------------------------------------------------------------------------------------------------ projections


def _transform(src: str, dst: str, x, y):
    x, y = _f64(x, y)
    shape = x.shape
    if x.size == 1:  # pyproj < 3.7.1 takes one point as a scalar and numpy >= 1.25 warns on (1,) arrays there
        xx, yy = _transformer(src, dst).transform(float(x.reshape(-1)[0]), float(y.reshape(-1)[0]))
        xx, yy = np.array([xx]), np.array([yy])
    else:
        xx, yy = _transformer(src, dst).transform(x.ravel(), y.ravel())
    return _out(np.reshape(xx, shape)), _out(np.reshape(yy, shape))


def utm33_from_latlon(lat_deg, lon_deg):
    """EPSG:4326 (taken as ETRS89, see the module docstring) -> EPSG:25833: (e_utm33, n_utm33) in metres.

    >>> e, n = utm33_from_latlon(63.4305, 10.3951)
    >>> print(f"{e:.3f} {n:.3f}")
    270340.023 7041816.280
    >>> lat, lon = latlon_from_utm33(e, n)  # and back
    >>> print(f"{lat:.7f} {lon:.7f}")
    63.4305000 10.3951000
    """
    return _transform("EPSG:4326", "EPSG:25833", lon_deg, lat_deg)


def latlon_from_utm33(e_utm33, n_utm33):
    """EPSG:25833 (ETRS89 / UTM zone 33N; CPOS truth) -> (lat_deg, lon_deg) in EPSG:4326 (= ETRS89 here)."""
    lon, lat = _transform("EPSG:25833", "EPSG:4326", e_utm33, n_utm33)
    return lat, lon


def latlon_from_crs(crs: str, x, y):
    """Horizontal coordinates (x, y) in any projected CRS pyproj knows ("EPSG:25832", ...) -> (lat_deg, lon_deg).

    pyproj's own error (`pyproj.exceptions.CRSError`) is raised for a CRS it does not know.

    >>> lat, lon = latlon_from_crs("EPSG:25832", 569618.629, 7034313.849)  # UTM zone 32, as Vegbilder may give
    >>> print(f"{lat:.6f} {lon:.6f}")
    63.430500 10.395100
    """
    lon, lat = _transform(crs, "EPSG:4326", x, y)
    return lat, lon


def epsg5973_from_latlon(lat_deg, lon_deg, height_m):
    """(lat_deg, lon_deg, height_m) -> EPSG:5973 (NVDB: ETRS89 / UTM 33N + NN2000 height): (e, n, height_m).

    Horizontally EPSG:5973 is EPSG:25833. The height is passed through unchanged: no geoid model is applied,
    so it is NN2000 only if the input height already is (ellipsoidal and NN2000 heights differ by the geoid
    undulation, ~40 m in Norway).

    >>> e, n, h = epsg5973_from_latlon(63.4305, 10.3951, 12.5)
    >>> print(f"{e:.3f} {n:.3f} {h:.3f}")
    270340.023 7041816.280 12.500
    >>> lat, lon, h = latlon_from_epsg5973(e, n, h)
    >>> print(f"{lat:.7f} {lon:.7f} {h:.3f}")
    63.4305000 10.3951000 12.500
    """
    e, n = utm33_from_latlon(lat_deg, lon_deg)
    return e, n, _out(np.broadcast_to(np.asarray(height_m, dtype=np.float64), np.shape(e)).copy())


def latlon_from_epsg5973(e_utm33, n_utm33, height_m):
    """EPSG:5973 (e, n, NN2000 height) -> (lat_deg, lon_deg, height_m); the height is passed through."""
    lat, lon = latlon_from_utm33(e_utm33, n_utm33)
    return lat, lon, _out(np.broadcast_to(np.asarray(height_m, dtype=np.float64), np.shape(lat)).copy())
