"""geoloc.track: validation, pose interpolation, derived heading, nearest fix."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyproj
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geoloc import geodesy
from geoloc.errors import InputError
from geoloc.status import NO_POSE, OK
from geoloc.track import DEFAULT_SIGMA_M, Track, load_track, write_track

GEOD = pyproj.Geod(ellps="WGS84")
LAT0, LON0 = 63.4305, 10.3951
T0 = 1_700_000_000_000_000  # an epoch-like start time in µs


def straight_track(n=51, dt_us=200_000, speed=16.7, az=37.0, **kw):
    """Fixes on one WGS84 geodesic at constant speed (5 Hz by default)."""
    t = T0 + np.arange(n, dtype=np.int64) * dt_us
    d = speed * (t - T0) * 1e-6
    lon, lat, _ = GEOD.fwd(np.full(n, LON0), np.full(n, LAT0), np.full(n, az), d)
    return Track.from_arrays(t, lat, lon, heading_deg=np.full(n, az), **kw)


def write_csv(path, header, rows):
    path.write_text(header + "\n" + "".join(r + "\n" for r in rows))
    return path


GOOD_ROWS = [f"{T0 + i * 200_000},{LAT0 + i * 1e-5:.9f},{LON0:.9f},0.0" for i in range(5)]


# ----------------------------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("header", "rows", "expected"),
    [
        # columns (row 1 = the header)
        (
            "t_us,lon,heading_deg",
            ["1,10,0", "2,10,0"],
            ["row 1", "'lat'", "columns are: t_us, lon, heading_deg"],
        ),
        ("t_us,latitude,lon,heading_deg", GOOD_ROWS, ["row 1", "'latitude'", "'lat'", "columns are"]),
        ("t_us,lat,lon,heading", GOOD_ROWS, ["row 1", "'heading'", "'heading_deg'"]),
        ("t_us,lat,lon,heaidng_deg", GOOD_ROWS, ["row 1", "'heaidng_deg'", "'heading_deg'"]),
        (
            "t_us,lat,lon,heading_deg,Sigma_m",
            [r + ",0.1" for r in GOOD_ROWS],
            ["row 1", "'Sigma_m'", "'sigma_m'"],
        ),
        ("t_us,lat,lat,heading_deg", GOOD_ROWS, ["row 1", "'lat'", "more than once"]),
        # values (first data row = row 2)
        ("t_us,lat,lon,heading_deg", GOOD_ROWS[:2] + ["3,abc,10,0"], ["row 4", "'lat'", "'abc'"]),
        (
            "t_us,lat,lon,heading_deg",
            GOOD_ROWS[:3] + [GOOD_ROWS[3].replace(",0.0", ",nan")],
            ["row 5", "'heading_deg'"],
        ),
        (
            "t_us,lat,lon,heading_deg",
            [GOOD_ROWS[0].replace(f"{LON0:.9f}", "inf")] + GOOD_ROWS[1:],
            ["row 2", "'lon'"],
        ),
        (
            "t_us,lat,lon,heading_deg",
            GOOD_ROWS[:1] + [GOOD_ROWS[1].replace(",0.0", ",")],
            ["row 3", "'heading_deg'"],
        ),
        (
            "t_us,lat,lon,heading_deg,speed_mps",
            [r + ",1" for r in GOOD_ROWS[:4]] + [GOOD_ROWS[4] + ","],
            ["row 6", "'speed_mps'"],
        ),
        ("t_us,lat,lon,heading_deg", ["1.5,63,10,0", "2,63,10,0"], ["row 2", "'t_us'", "whole number"]),
        (
            "t_us,lat,lon,heading_deg",
            [GOOD_ROWS[0], GOOD_ROWS[2], GOOD_ROWS[1]],
            ["row 4", "'t_us'", "unsorted"],
        ),
        (
            "t_us,lat,lon,heading_deg",
            [GOOD_ROWS[0], GOOD_ROWS[1], GOOD_ROWS[1]],
            ["row 4", "'t_us'", "duplicate timestamp", "row 3"],
        ),
        (
            "t_us,lat,lon,heading_deg",
            GOOD_ROWS[:2] + ["8999999999999999,95.0,10,0"],
            ["row 4", "'lat'", "outside"],
        ),
        (
            "t_us,lat,lon,heading_deg",
            GOOD_ROWS + ["8999999999999999,63,-180.5,0"],
            ["row 7", "'lon'", "outside"],
        ),
        (
            "t_us,lat,lon,heading_deg,sigma_m",
            [r + ",0.02" for r in GOOD_ROWS[:2]] + [GOOD_ROWS[2] + ",-1"],
            ["row 4", "'sigma_m'", "negative"],
        ),
        (
            "t_us,lat,lon,heading_deg,heading_source",
            [r + ",measured" for r in GOOD_ROWS[:2]] + [GOOD_ROWS[2] + ",gps"],
            ["row 4", "'heading_source'", "'gps'"],
        ),
        # sizes
        ("t_us,lat,lon,heading_deg", GOOD_ROWS[:1], ["at least 2"]),
        ("t_us,lat,lon,heading_deg", [], ["at least 2"]),
        ("t_us,lat,lon", ["1,63,10", "200001,63,10"], ["heading_deg", "never moves"]),
    ],
)
def test_load_track_rejects_bad_csv(tmp_path, header, rows, expected):
    path = write_csv(tmp_path / "bad_track.csv", header, rows)
    with pytest.raises(InputError) as exc:
        load_track(path)
    msg = str(exc.value)
    assert str(path) in msg
    for part in expected:
        assert part in msg, msg


def test_load_track_missing_and_empty_files(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_track(tmp_path / "nope.csv")
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(InputError, match="empty"):
        load_track(tmp_path / "empty.csv")


def test_unknown_extra_columns_are_allowed(tmp_path):
    path = write_csv(
        tmp_path / "t.csv", "t_us,lat,lon,heading_deg,n_sats,fix_quality", [r + ",12,4" for r in GOOD_ROWS]
    )
    track = load_track(path)
    assert len(track) == 5 and track.columns == ("t_us", "lat", "lon", "heading_deg")


def test_max_gap_must_be_positive():
    with pytest.raises(InputError, match="max_gap_s"):
        straight_track(max_gap_s=0.0)


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        (dict(lat_deg=[63.0, np.nan, 63.0]), ["index 1", "'lat'"]),
        (dict(lon_deg=[10.0, 10.0, 200.0]), ["index 2", "'lon'", "outside"]),
        (dict(t_us=[0, 2, 1]), ["index 2", "unsorted"]),
        (dict(t_us=[0, 1, 1]), ["index 2", "duplicate timestamp"]),
        (dict(t_us=[0.0, 1.5, 3.0]), ["index 1", "whole number"]),
        (dict(heading_deg=[0.0, np.inf, 0.0]), ["index 1", "'heading_deg'"]),
        (dict(speed_mps=[1.0, 2.0]), ["'speed_mps'", "2 values"]),
        (dict(t_us=[0], lat_deg=[63.0], lon_deg=[10.0], heading_deg=[0.0]), ["at least 2"]),
    ],
)
def test_from_arrays_validates_the_same_way(change, expected):
    args = dict(
        t_us=[0, 200_000, 400_000],
        lat_deg=[63.0, 63.00001, 63.00002],
        lon_deg=[10.0] * 3,
        heading_deg=[0.0] * 3,
    )
    args.update(change)
    with pytest.raises(InputError) as exc:
        Track.from_arrays(**args, source="sim")
    msg = str(exc.value)
    assert msg.startswith("sim: ")
    for part in expected:
        assert part in msg, msg


# ------------------------------------------------------------------------------------- round trip, frame


def test_write_and_load_round_trip_is_exact(tmp_path):
    n = 20
    track = straight_track(
        n,
        height_m=np.linspace(40, 41, n),
        speed_mps=np.full(n, 16.7),
        pitch_deg=np.linspace(-1, 1, n),
        roll_deg=np.zeros(n),
        sigma_m=np.full(n, 0.015),
    )
    path = write_track(track, tmp_path / "sub" / "track.csv")
    back = load_track(path)
    assert list(track.to_frame().columns) == [
        "t_us",
        "lat",
        "lon",
        "heading_deg",
        "height_m",
        "speed_mps",
        "pitch_deg",
        "roll_deg",
        "sigma_m",
    ]
    pd.testing.assert_frame_equal(back.to_frame(), track.to_frame())
    assert back.t_us.dtype == np.int64 and back.t_us[0] == T0
    assert not list(tmp_path.glob("sub/.*tmp"))  # atomic write left nothing behind


def test_missing_optional_columns_are_filled_but_not_written():
    track = straight_track(5)
    assert track.columns == ("t_us", "lat", "lon", "heading_deg")
    assert np.all(np.isnan(track.height_m)) and not track.has_height
    assert np.all(track.pitch_deg == 0) and np.all(track.roll_deg == 0)
    assert np.all(track.sigma_m == DEFAULT_SIGMA_M)
    assert np.allclose(track.speed_mps, 16.7, atol=1e-6)  # from the fixes
    assert list(track.to_frame().columns) == ["t_us", "lat", "lon", "heading_deg"]
    with pytest.raises(ValueError):
        track.lat_deg[0] = 0.0  # read-only


def test_heading_source_is_kept(tmp_path):
    rows = [r + f",{'derived' if i % 2 else 'measured'}" for i, r in enumerate(GOOD_ROWS)]
    track = load_track(write_csv(tmp_path / "t.csv", "t_us,lat,lon,heading_deg,heading_source", rows))
    assert list(track.heading_source) == ["measured", "derived", "measured", "derived", "measured"]
    assert track.to_frame().columns[-1] == "heading_source"
    assert track.heading_derived and any("heading_source" in note for note in track.notes)


def test_len_duration_bbox():
    track = straight_track(51)
    assert len(track) == 51
    assert track.duration_s == pytest.approx(10.0)
    e, n = geodesy.utm33_from_latlon(track.lat_deg, track.lon_deg)
    assert track.bbox_utm33() == pytest.approx((e.min(), n.min(), e.max(), n.max()))
    assert track.bbox_utm33(margin_m=25) == pytest.approx((e.min() - 25, n.min() - 25, e.max() + 25, n.max() + 25))


# ---------------------------------------------------------------------------------------- interpolation


def test_interpolation_is_exact_on_a_straight_constant_velocity_track():
    speed, az = 16.7, 37.0
    track = straight_track(51, speed=speed, az=az)
    t_mid = track.t_us[:-1] + 100_000  # the midpoints between fixes
    pose = track.pose_at(t_mid)
    assert np.all(pose.status == OK)
    lon, lat, back = GEOD.fwd(np.full(50, LON0), np.full(50, LAT0), np.full(50, az), speed * (t_mid - T0) * 1e-6)
    assert geodesy.geodesic_distance_m(pose.lat_deg, pose.lon_deg, lat, lon).max() < 1e-6
    assert np.allclose(pose.speed_mps, speed, atol=1e-6)
    # the geodesic's azimuth there (it turns by meridian convergence, 0.0025 deg over this track); the
    # segment's velocity is in the earlier fix's east/north frame, 2.5e-7 rad from the midpoint's
    a = np.radians(back + 180.0)
    assert np.abs(pose.velocity_en_mps - speed * np.stack([np.sin(a), np.cos(a)], axis=1)).max() < 1e-5
    assert np.allclose(pose.heading_deg, az) and np.allclose(pose.yaw_rate_dps, 0.0)
    assert pose.t_us.dtype == np.int64 and np.array_equal(pose.t_us, t_mid)


def test_pose_at_a_fix_is_the_fix():
    track = straight_track(11, height_m=np.arange(11.0), sigma_m=np.linspace(0.01, 0.03, 11))
    pose = track.pose_at(track.t_us)
    assert np.all(pose.status == OK)
    assert np.array_equal(pose.lat_deg[:-1], track.lat_deg[:-1])  # f = 0 exactly
    assert geodesy.geodesic_distance_m(pose.lat_deg, pose.lon_deg, track.lat_deg, track.lon_deg).max() < 1e-9
    assert np.allclose(pose.height_m, track.height_m) and np.allclose(pose.sigma_m, track.sigma_m)


def test_linear_channels_and_defaults():
    t = np.array([0, 1_000_000])
    track = Track.from_arrays(
        t,
        [63.0, 63.0001],
        [10.0, 10.0],
        heading_deg=[0.0, 0.0],
        height_m=[10.0, 12.0],
        pitch_deg=[1.0, 3.0],
        roll_deg=[-2.0, 2.0],
        sigma_m=[0.02, 0.04],
        speed_mps=[10.0, 12.0],
    )
    p = track.pose_at([250_000])
    assert p.height_m[0] == pytest.approx(10.5) and p.pitch_deg[0] == pytest.approx(1.5)
    assert p.roll_deg[0] == pytest.approx(-1.0) and p.sigma_m[0] == pytest.approx(0.025)
    assert p.speed_mps[0] == pytest.approx(10.5)  # from the column, not the displacement (11.1 m/s)
    bare = Track.from_arrays(t, [63.0, 63.0001], [10.0, 10.0], heading_deg=[0.0, 0.0])
    q = bare.pose_at([250_000])
    assert np.isnan(q.height_m[0]) and q.pitch_deg[0] == 0 and q.roll_deg[0] == 0
    assert q.sigma_m[0] == DEFAULT_SIGMA_M
    m, _ = geodesy.radii_m(63.0)
    assert q.speed_mps[0] == pytest.approx(np.radians(1e-4) * m, rel=1e-4)  # fix-to-fix displacement


@pytest.mark.parametrize(
    ("h0", "h1", "mid", "rate"),
    [(359.0, 1.0, 0.0, 2.0), (1.0, 359.0, 0.0, -2.0), (350.0, 10.0, 0.0, 20.0), (90.0, 100.0, 95.0, 10.0)],
)
def test_heading_takes_the_shortest_arc(h0, h1, mid, rate):
    track = Track.from_arrays([0, 1_000_000], [63.0, 63.0001], [10.0, 10.0], heading_deg=[h0, h1])
    p = track.pose_at([500_000, 250_000, 1_000_000])
    assert abs((p.heading_deg[0] - mid + 180) % 360 - 180) < 1e-9
    assert abs((p.heading_deg[1] - (h0 + rate / 4)) % 360) < 1e-9 or abs(p.heading_deg[1] - (h0 + rate / 4)) < 1e-9
    assert np.all((p.heading_deg >= 0) & (p.heading_deg < 360))
    assert p.yaw_rate_dps[0] == pytest.approx(rate)


def test_gap_longer_than_max_gap_is_no_pose():
    t = np.array([0, 200_000, 400_000, 2_400_000, 2_600_000, 3_600_000])  # 2 s gap, then exactly 1 s
    lat = 63.0 + np.arange(6) * 1e-5
    track = Track.from_arrays(t, lat, np.full(6, 10.0), heading_deg=np.zeros(6))
    assert any("gap" in note for note in track.notes)
    q = np.array([300_000, 400_000, 401_000, 1_400_000, 2_399_999, 2_400_000, 3_000_000, 3_600_000])
    p = track.pose_at(q)
    assert list(p.status) == [OK, OK, NO_POSE, NO_POSE, NO_POSE, OK, OK, OK]
    bad = p.status == NO_POSE
    for field in (p.lat_deg, p.lon_deg, p.heading_deg, p.speed_mps, p.sigma_m, p.pitch_deg, p.yaw_rate_dps):
        assert np.all(np.isnan(field[bad])) and np.all(np.isfinite(field[~bad]))
    assert np.all(np.isnan(p.velocity_en_mps[bad]))
    assert p.lat_deg[1] == lat[2]  # on the fix before the gap: that fix, from the segment before
    assert np.isfinite(p.velocity_en_mps[1]).all() and p.velocity_en_mps[1, 1] > 0
    loose = Track.from_arrays(t, lat, np.full(6, 10.0), heading_deg=np.zeros(6), max_gap_s=2.5)
    assert np.all(loose.pose_at(q).status == OK)


def test_outside_the_track_is_no_pose():
    track = straight_track(11)
    q = np.array([track.t_us[0] - 1, track.t_us[0], track.t_us[-1], track.t_us[-1] + 1, T0 - 10**9])
    p = track.pose_at(q)
    assert list(p.status) == [NO_POSE, OK, OK, NO_POSE, NO_POSE]
    assert np.isnan(p.lat_deg[[0, 3, 4]]).all() and np.isfinite(p.lat_deg[[1, 2]]).all()
    assert p.status.dtype == np.uint8


def test_latency_shifts_the_pose_by_speed_times_latency():
    speed = 16.7
    track = straight_track(51, speed=speed)
    t = track.t_us[10:40] + 33_000
    base = track.pose_at(t)
    late = track.pose_at(t, latency_ms=100.0)
    assert np.array_equal(late.t_us, t + 100_000)
    moved = geodesy.geodesic_distance_m(base.lat_deg, base.lon_deg, late.lat_deg, late.lon_deg)
    assert np.allclose(moved, speed * 0.1, atol=1e-6)
    same = track.pose_at(t + 100_000)
    assert np.array_equal(late.lat_deg, same.lat_deg) and np.array_equal(late.lon_deg, same.lon_deg)
    # the fix stamped later describes the car earlier: with latency, the pose is further along the track
    e, n = geodesy.enu_from_latlon(base.lat_deg, base.lon_deg, late.lat_deg, late.lon_deg)
    assert np.all(e * base.velocity_en_mps[:, 0] + n * base.velocity_en_mps[:, 1] > 0)
    # a negative latency and a fractional one
    early = track.pose_at(t, latency_ms=-50.0)
    assert np.allclose(
        geodesy.geodesic_distance_m(base.lat_deg, base.lon_deg, early.lat_deg, early.lon_deg),
        speed * 0.05,
        atol=1e-6,
    )
    frac = track.pose_at(t, latency_ms=0.0005)
    assert frac.t_us.dtype == np.float64 and frac.t_us[0] == pytest.approx(t[0] + 0.5)
    # latency pushing a query past the end gives NO_POSE
    assert track.pose_at([track.t_us[-1]], latency_ms=1.0).status[0] == NO_POSE


def test_pose_at_accepts_scalars_float_times_and_arrays_and_returns_1d():
    track = straight_track(11)
    p = track.pose_at(int(track.t_us[3]))
    assert p.lat_deg.shape == (1,) and len(p) == 1 and p.velocity_en_mps.shape == (1, 2)
    pf = track.pose_at(np.array([float(track.t_us[3])]))
    assert pf.lat_deg[0] == p.lat_deg[0]
    p2 = track.pose_at(track.t_us[:6].reshape(2, 3))
    assert p2.lat_deg.shape == (6,)
    pl = track.pose_at(np.full(3, track.t_us[3]), latency_ms=np.array([0.0, 200.0, 400.0]))
    assert np.allclose(pl.lat_deg, track.lat_deg[3:6], rtol=0, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.integers(1, 300_000), min_size=2, max_size=30), st.integers(0, 2**31))
def test_pose_at_property_fixes_exact_and_between_on_the_chord(dts, seed):
    rng = np.random.default_rng(seed)
    t = T0 + np.concatenate([[0], np.cumsum(dts)])
    n = len(t)
    lat = LAT0 + np.cumsum(rng.normal(0, 2e-5, n))
    lon = LON0 + np.cumsum(rng.normal(0, 4e-5, n))
    track = Track.from_arrays(t, lat, lon, heading_deg=rng.uniform(0, 360, n))
    p = track.pose_at(t)
    assert np.all(p.status == OK)
    assert geodesy.geodesic_distance_m(p.lat_deg, p.lon_deg, lat, lon).max() < 1e-8
    # between fixes: on the chord, at the time fraction of the way
    k = rng.integers(0, n - 1)
    f = rng.uniform()
    q = t[k] + int(f * (t[k + 1] - t[k]))
    f = (q - t[k]) / (t[k + 1] - t[k])
    pq = track.pose_at([q])
    d_all = geodesy.geodesic_distance_m(lat[k], lon[k], lat[k + 1], lon[k + 1])
    d_a = geodesy.geodesic_distance_m(lat[k], lon[k], pq.lat_deg[0], pq.lon_deg[0])
    d_b = geodesy.geodesic_distance_m(pq.lat_deg[0], pq.lon_deg[0], lat[k + 1], lon[k + 1])
    assert d_a == pytest.approx(f * d_all, abs=1e-6) and d_b == pytest.approx((1 - f) * d_all, abs=1e-6)


# --------------------------------------------------------------------------------------- derived heading


def north_then_east_track(with_heading_column=False):
    """Stopped 2 s, north at 10 m/s for 10 s, stopped 4 s, east at 10 m/s for 10 s, stopped 2 s (5 Hz)."""
    v = []
    v += [(0.0, 0.0)] * 10
    v += [(0.0, 10.0)] * 50
    v += [(0.0, 0.0)] * 20
    v += [(10.0, 0.0)] * 50
    v += [(0.0, 0.0)] * 10
    v = np.array(v)
    en = np.vstack([[0.0, 0.0], np.cumsum(v * 0.2, axis=0)])
    t = np.arange(len(en), dtype=np.int64) * 200_000
    lat, lon = geodesy.latlon_from_enu(LAT0, LON0, en[:, 0], en[:, 1])
    return t, lat, lon


def test_heading_is_derived_when_the_column_is_missing(tmp_path):
    t, lat, lon = north_then_east_track()
    path = tmp_path / "noheading.csv"
    pd.DataFrame({"t_us": t, "lat": lat, "lon": lon}).to_csv(path, index=False)
    track = load_track(path)
    assert track.heading_derived
    assert any("derived" in note and "course over ground" in note for note in track.notes)
    h = track.heading_deg
    wrap = lambda a, b: np.abs((a - b + 180) % 360 - 180)  # noqa: E731
    assert wrap(h[:10], 0.0).max() < 0.01  # stopped before the first movement: back-filled
    assert wrap(h[11:60], 0.0).max() < 0.01  # going north
    assert wrap(h[61:80], 0.0).max() < 0.01  # stopped: held
    assert wrap(h[82:130], 90.0).max() < 0.5  # going east (meridian convergence over 500 m: < 0.5 deg)
    assert wrap(h[131:], h[130]).max() < 1e-9  # stopped at the end: held
    assert list(np.unique(track.heading_source)) == ["derived"]
    # written back, the heading and its source survive; the reloaded track still knows it is derived
    out = write_track(track, tmp_path / "out.csv")
    back = load_track(out)
    assert np.allclose(back.heading_deg, track.heading_deg) and back.heading_derived
    assert list(pd.read_csv(out).columns) == ["t_us", "lat", "lon", "heading_deg", "heading_source"]
    # poses on the derived track
    p = track.pose_at(track.t_us[[30, 70, 100]] + 100_000)
    assert wrap(p.heading_deg, np.array([0.0, 0.0, 90.0])).max() < 0.5
    assert p.speed_mps == pytest.approx([10.0, 0.0, 10.0], abs=1e-3)


def test_from_arrays_derives_heading_too():
    t, lat, lon = north_then_east_track()
    track = Track.from_arrays(t, lat, lon)
    assert track.heading_derived and track.notes
    assert abs(track.heading_deg[30]) < 0.01 and abs(track.heading_deg[100] - 90) < 0.5
    measured = Track.from_arrays(t, lat, lon, heading_deg=np.full(len(t), 5.0))
    assert not measured.heading_derived and measured.heading_source is None


# --------------------------------------------------------------------------------------------- nearest fix


def test_nearest_fix():
    track = straight_track(11)  # fixes every 200 ms
    t0 = track.t_us[0]
    q = t0 + np.array([0, 99_999, 100_000, 100_001, 1_950_000, 2_000_000, -1, 2_000_001])
    idx, status = track.nearest_fix(q)
    assert list(idx) == [0, 0, 0, 1, 10, 10, 0, 10]
    assert list(status) == [OK] * 6 + [NO_POSE] * 2
    assert idx.dtype == np.int64 and status.dtype == np.uint8
    idx2, _ = track.nearest_fix(q[:1], latency_ms=400.0)
    assert idx2[0] == 2


def test_nearest_fix_in_a_gap_is_no_pose():
    t = np.array([0, 200_000, 3_200_000, 3_400_000])
    track = Track.from_arrays(t, 63.0 + np.arange(4) * 1e-5, np.full(4, 10.0), heading_deg=np.zeros(4))
    idx, status = track.nearest_fix([100_000, 200_000, 1_000_000, 3_200_000])
    assert list(status) == [OK, OK, NO_POSE, OK]
    assert list(idx) == [0, 1, 1, 2]


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.one_of(st.integers(1, 50), st.integers(100_000, 300_000), st.integers(1, 10**8)), min_size=1, max_size=60
    ),
    st.lists(st.floats(-0.2, 1.2), min_size=1, max_size=50),
)
def test_segment_lookup_equals_binary_search(dts, where):
    """The bucket look-up behind pose_at gives exactly searchsorted's answer, on irregular tracks too."""
    t = np.concatenate([[0], np.cumsum(dts)]).astype(np.int64)
    n = len(t)
    track = Track.from_arrays(t, np.full(n, 63.0), np.full(n, 10.0), heading_deg=np.zeros(n))
    span = float(t[-1])
    rel = np.concatenate([np.array(where) * span, t.astype(float), t[1:] - 0.5, [np.nan]])
    expected = np.clip(np.searchsorted(t.astype(float), rel, side="right") - 1, 0, n - 2)
    expected[-1] = 0  # NaN (NO_POSE anyway)
    assert np.array_equal(track._segment_index(rel), expected)
