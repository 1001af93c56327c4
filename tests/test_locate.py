"""Synthetic exactness of `precise` mode, the known bias of `paper` mode, uncertainty and fusion.

Ground truth is built independently of geoloc.world/project: explicit rotation matrices for the vehicle attitude,
the rig extrinsics and the camera model's own `project`.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from synth import LAT0, LON0, ground_targets, pixels_of_ground_points, synthetic_track

from geoloc import geodesy
from geoloc.locate import Noise, fuse, locate, locate_arrays


@pytest.mark.parametrize("cam_name", ["C3_tricam120", "C1_front60Single", "C2_tricam60"])
def test_precise_recovers_ground_points_to_1mm(rig8, cam_name):
    track = synthetic_track(speed_mps=12.0, heading0_deg=37.0)
    t_frame = np.int64(7_123_456)  # between two fixes
    pose = track.pose_at(np.array([t_frame]))
    lat_a, lon_a, hdg = pose.lat_deg[0], pose.lon_deg[0], pose.heading_deg[0]
    lat, lon = ground_targets(lat_a, lon_a, hdg)
    uv, status = pixels_of_ground_points(rig8, cam_name, lat_a, lon_a, hdg, lat, lon)
    keep = (status == 0) & (uv[:, 1] < 1000)
    assert keep.sum() >= 10
    loc = locate_arrays(rig8, track, cam_name, np.full(keep.sum(), t_frame), uv[keep])
    ok = loc.status == 0
    assert ok.sum() >= 10
    err = geodesy.geodesic_distance_m(loc.lat[ok], loc.lon[ok], lat[keep][ok], lon[keep][ok])
    assert err.max() < 1e-3


def test_precise_applies_pitch_and_roll(rig8):
    from geoloc.track import Track

    t = np.arange(0, 5_000_001, 200_000, dtype=np.int64)
    lat = np.full(t.size, LAT0)
    lon = np.full(t.size, LON0)
    track = Track.from_arrays(t, lat, lon, heading_deg=np.full(t.size, 80.0), pitch_deg=np.full(t.size, 1.5),
                              roll_deg=np.full(t.size, -2.0), speed_mps=np.zeros(t.size))
    tl, tn = ground_targets(LAT0, LON0, 80.0, seed=3)
    uv, status = pixels_of_ground_points(rig8, "C3_tricam120", LAT0, LON0, 80.0, tl, tn, 1.5, -2.0)
    keep = status == 0
    loc = locate_arrays(rig8, track, "C3_tricam120", np.full(keep.sum(), 2_500_000), uv[keep])
    ok = loc.status == 0
    err = geodesy.geodesic_distance_m(loc.lat[ok], loc.lon[ok], tl[keep][ok], tn[keep][ok])
    assert ok.sum() > 10 and err.max() < 1e-3


def test_paper_mode_shows_its_known_bias(rig8):
    track = synthetic_track(speed_mps=0.0, heading0_deg=0.0)
    lat, lon = ground_targets(LAT0, LON0, 0.0, n=80, seed=5)
    uv, status = pixels_of_ground_points(rig8, "C3_tricam120", LAT0, LON0, 0.0, lat, lon)
    keep = (status == 0) & (uv[:, 1] < 1000)
    t = np.full(keep.sum(), 5_000_000)
    precise = locate_arrays(rig8, track, "C3_tricam120", t, uv[keep])
    paper = locate_arrays(rig8, track, "C3_tricam120", t, uv[keep], mode="paper")
    e_precise = geodesy.geodesic_distance_m(precise.lat, precise.lon, lat[keep], lon[keep])
    e_paper = geodesy.geodesic_distance_m(paper.lat, paper.lon, lat[keep], lon[keep])
    assert np.nanmax(e_precise) < 1e-3
    # the paper's slant distance alone overshoots by sqrt(D^2 + h^2) - D and its linear Eq. 1 heading is wrong off
    # axis on a 120 deg f-theta lens: errors of decimetres to metres
    assert np.nanmedian(e_paper) > 0.1
    assert np.nanmax(e_paper) > 1.0
    # on the optical axis row/column the heading is nearly right; the error is then mostly the slant distance
    # and the missing lever arm, which a rig with the GNSS at the rig origin does not have
    assert np.all(np.isfinite(e_paper))


def test_paper_mode_uses_nearest_fix_and_spherical_earth(rig8):
    """Paper mode must equal its closed form: nearest fix + Eq. 1 + slant distance + inverse haversine."""
    track = synthetic_track(speed_mps=15.0, heading0_deg=200.0)
    cam = rig8.camera("C3_tricam120")
    uv = np.array([[960.0, 800.0], [300.0, 760.0], [1500.0, 900.0]])
    t = np.array([1_090_000, 1_110_000, 3_333_333])
    loc = locate_arrays(rig8, track, "C3_tricam120", t, uv, mode="paper")
    idx = np.rint(t / 200_000).astype(int)
    from geoloc.ground import ground_point

    p, _ = ground_point(cam, uv)
    d = np.linalg.norm(p - cam.t_rig_m, axis=1)
    hdg = cam.model.hfov_deg / 1920 * (uv[:, 0] - 960) - cam.yaw_deg + track.heading_deg[idx]
    lat, lon = geodesy.inverse_haversine(track.lat_deg[idx], track.lon_deg[idx], hdg, d, 6371008.8)
    np.testing.assert_allclose(loc.lat, lat, atol=1e-12)
    np.testing.assert_allclose(loc.lon, lon, atol=1e-12)


def test_statuses(rig8):
    track = synthetic_track()
    uv = np.array([[960.0, 100.0], [-5.0, 800.0], [960.0, 1200.0], [960.0, 800.0]])
    t = np.array([1_000_000, 1_000_000, 1_000_000, 99_000_000])
    loc = locate_arrays(rig8, track, "C3_tricam120", t, uv)
    from geoloc.status import names

    assert list(names(loc.status)) == ["above_horizon", "outside_image", "car_mask", "no_pose"]
    assert np.isnan(loc.lat).all()


def test_uncertainty_grows_with_distance_and_matches_monte_carlo(rig8):
    track = synthetic_track(speed_mps=0.0, heading0_deg=0.0)
    near = locate_arrays(rig8, track, "C3_tricam120", [5_000_000], [[960.0, 900.0]])
    far = locate_arrays(rig8, track, "C3_tricam120", [5_000_000], [[960.0, 720.0]])
    assert far.range_m[0] > near.range_m[0]
    assert far.sigma_m[0] > 2 * near.sigma_m[0]
    # Monte Carlo with pixel noise only: the propagated covariance must match the sample covariance
    noise = Noise(pixel_px=1.0, cam_pitch_deg=0.0, cam_yaw_deg=0.0, gnss_m=0.0, latency_ms=0.0)
    rng = np.random.default_rng(0)
    uv0 = np.array([700.0, 760.0])
    samples = uv0 + rng.normal(0, 1.0, (20000, 2))
    mc = locate_arrays(rig8, track, "C3_tricam120", np.full(20000, 5_000_000), samples, noise=noise)
    one = locate_arrays(rig8, track, "C3_tricam120", [5_000_000], [uv0], noise=noise)
    sample_var = np.var(mc.east_m) + np.var(mc.north_m)
    assert one.sigma_m[0] ** 2 == pytest.approx(sample_var, rel=0.1)


def test_latency_shifts_the_estimate_by_speed_times_latency(rig8):
    track = synthetic_track(speed_mps=10.0, heading0_deg=90.0)
    a = locate_arrays(rig8, track, "C3_tricam120", [5_000_000], [[960.0, 800.0]])
    b = locate_arrays(rig8, track, "C3_tricam120", [5_000_000], [[960.0, 800.0]], latency_ms=100.0)
    moved = geodesy.geodesic_distance_m(a.lat, a.lon, b.lat, b.lon)[0]
    assert moved == pytest.approx(1.0, abs=1e-3)


def test_fusion_averages_and_flags_outliers(rig8):
    rng = np.random.default_rng(4)
    n = 30
    e = rng.normal(0, 0.1, n)
    nn = rng.normal(0, 0.1, n)
    e[3] = 5.0  # an outlier
    lat, lon = geodesy.latlon_from_enu(LAT0, LON0, e, nn)
    est = pd.DataFrame({"object_id": ["a"] * n + ["b"], "lat": np.r_[lat, LAT0], "lon": np.r_[lon, LON0],
                        "cov_ee": 0.01, "cov_en": 0.0, "cov_nn": 0.01, "status": "ok"})
    f = fuse(est).set_index("object_id")
    assert f.loc["a", "n_obs"] == n - 1
    assert f.loc["a", "n_outliers"] == 1
    fe, fn = geodesy.enu_from_latlon(LAT0, LON0, f.loc["a", "lat"], f.loc["a", "lon"])
    assert abs(fe - np.delete(e, 3).mean()) < 1e-6 and abs(fn - np.delete(nn, 3).mean()) < 1e-6
    assert f.loc["a", "sigma_m"] == pytest.approx(np.sqrt(2 * 0.01 / (n - 1)), rel=1e-6)
    assert f.loc["a", "status"] == "ok"
    assert f.loc["b", "n_obs"] == 1


def test_locate_dataframe_columns_and_unknown_camera(rig8):
    from geoloc.errors import InputError

    track = synthetic_track()
    clicks = pd.DataFrame({"object_id": ["s1", "s1"], "camera": ["C3_tricam120", "C1_front60Single"],
                           "t_us": [1_000_000, 1_200_000], "u": [960.0, 900.0], "v": [800.0, 800.0]})
    out = locate(rig8, track, clicks)
    assert list(out.columns[:13]) == ["object_id", "camera", "t_us", "u", "v", "lat", "lon", "e_utm33",
                                      "n_utm33", "distance_m", "bearing_deg", "sigma_m", "status"]
    assert (out["status"] == "ok").all()
    clicks.loc[1, "camera"] = "C9_nope"
    with pytest.raises(InputError, match="row 3.*C9_nope"):
        locate(rig8, track, clicks)


def test_precise_uses_the_gnss_lever_arm(tmp_path):
    """With the antenna 0.8 m ahead of and 0.3 m right of the rig origin, precise mode still recovers ground
    points to 1 mm; ignoring the lever arm (the paper) would be off by its length."""
    import json

    from synth import RIG_8CAM

    from geoloc.rig import rig_from_dict

    d = json.loads(RIG_8CAM.read_text())
    for sensor in d["rig"]["sensors"]:
        if sensor["protocol"].startswith("gps"):
            sensor["nominalSensor2Rig_FLU"]["t"] = [0.8, -0.3, 1.6]
    rig = rig_from_dict(d, "lever.json")
    assert np.allclose(rig.gnss_lever_arm_rig_m, [0.8, -0.3, 1.6])
    track = synthetic_track(speed_mps=5.0, heading0_deg=123.0)
    t = np.int64(4_100_000)
    pose = track.pose_at(np.array([t]))
    lat, lon = ground_targets(pose.lat_deg[0], pose.lon_deg[0], pose.heading_deg[0], seed=9)
    uv, status = pixels_of_ground_points(rig, "C3_tricam120", pose.lat_deg[0], pose.lon_deg[0],
                                         pose.heading_deg[0], lat, lon)
    keep = status == 0
    loc = locate_arrays(rig, track, "C3_tricam120", np.full(keep.sum(), t), uv[keep])
    ok = loc.status == 0
    err = geodesy.geodesic_distance_m(loc.lat[ok], loc.lon[ok], lat[keep][ok], lon[keep][ok])
    assert ok.sum() > 10 and err.max() < 1e-3
    rig0 = rig_from_dict(json.loads(RIG_8CAM.read_text()), "nolever.json")
    loc0 = locate_arrays(rig0, track, "C3_tricam120", np.full(keep.sum(), t), uv[keep])
    err0 = geodesy.geodesic_distance_m(loc0.lat[ok], loc0.lon[ok], lat[keep][ok], lon[keep][ok])
    np.testing.assert_allclose(err0, np.hypot(0.8, 0.3), atol=1e-3)


def test_benchmark_inputs_run_in_both_modes(rig8):
    """The benchmark's synthetic inputs work (the benchmark itself is not a test: no timing here)."""
    from benchmarks.locate import make_inputs

    track, t_us, uv = make_inputs(2000)
    for mode in ("precise", "paper"):
        loc = locate_arrays(rig8, track, "C3_tricam120", t_us, uv, mode=mode)
        assert (loc.status == 0).mean() > 0.8


def test_fusion_never_drops_every_observation_of_an_object():
    # three observations far apart: each is an "outlier" against their mean; the object must keep them
    e = np.array([0.0, 3.0, -3.0])
    n = np.array([3.0, -2.0, -2.0])
    lat, lon = geodesy.latlon_from_enu(LAT0, LON0, e, n)
    est = pd.DataFrame({"object_id": "a", "lat": lat, "lon": lon, "cov_ee": 0.01, "cov_en": 0.0, "cov_nn": 0.01,
                        "status": "ok"})
    f = fuse(est).set_index("object_id")
    assert f.loc["a", "n_obs"] == 3 and f.loc["a", "n_outliers"] == 0
    assert f.loc["a", "status"] == "inconsistent"
    assert np.isfinite(f.loc["a", "lat"])


def test_nan_and_far_off_pixels_get_a_status_not_a_crash(rig8):
    track = synthetic_track()
    uv = np.array([[np.nan, 800.0], [960.0, np.nan], [1e12, -1e12], [np.inf, 5.0]])
    for mode in ("precise", "paper"):
        loc = locate_arrays(rig8, track, "C3_tricam120", np.full(4, 1_000_000), uv, mode=mode)
        assert (loc.status == 1).all()  # outside_image
        assert np.isnan(loc.lat).all()


def test_ellipse_outline_lies_on_the_k_sigma_ellipse_and_k95_holds_95_percent():
    from scipy.stats import chi2

    from geoloc.locate import K95, ellipse_axes, ellipse_outline_enu

    assert K95 == pytest.approx(np.sqrt(chi2.ppf(0.95, 2)), abs=1e-4)
    cov = np.array([[0.09, 0.05], [0.05, 0.04]])  # tilted, elongated
    east, north = ellipse_outline_enu(cov[0, 0], cov[0, 1], cov[1, 1])
    assert east.shape == north.shape == (48,)
    d = np.stack([east, north], axis=1)
    mahalanobis2 = np.einsum("ij,jk,ik->i", d, np.linalg.inv(cov), d)
    np.testing.assert_allclose(mahalanobis2, K95**2, rtol=1e-12)
    major, minor, az = ellipse_axes(cov[0, 0], cov[0, 1], cov[1, 1])
    assert np.hypot(east[0], north[0]) == pytest.approx(K95 * major)  # starts at the end of the major axis
    assert np.degrees(np.arctan2(east[0], north[0])) % 180.0 == pytest.approx(az)
    assert np.hypot(east, north).min() == pytest.approx(K95 * minor, rel=0.01)
    # one call for many covariances gives the same outlines as one call each
    ee, en, nn = np.array([0.09, 0.01]), np.array([0.05, 0.0]), np.array([0.04, 0.25])
    e2, n2 = ellipse_outline_enu(ee, en, nn, k=1.0, n=12)
    assert e2.shape == (2, 12)
    for i in range(2):
        e1, n1 = ellipse_outline_enu(ee[i], en[i], nn[i], k=1.0, n=12)
        np.testing.assert_array_equal(e2[i], e1)
        np.testing.assert_array_equal(n2[i], n1)
    # a round 1-sigma = 0.5 m covariance: a circle of 0.5 m
    e3, n3 = ellipse_outline_enu(0.25, 0.0, 0.25, k=1.0)
    np.testing.assert_allclose(np.hypot(e3, n3), 0.5)
