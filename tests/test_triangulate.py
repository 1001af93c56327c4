"""The 3D estimate of an object from all its observations (geoloc.triangulate).

Observations are made with geoloc.project.world_to_pixel (the forward model) on synthetic tracks through the real
NAPLab rig; the estimator inverts it through its own least-squares fit.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from synth import LAT0, LON0, synthetic_track

from geoloc import geodesy
from geoloc.errors import InputError
from geoloc.locate import Noise, fuse, locate, locate_arrays
from geoloc.project import world_to_pixel
from geoloc.track import Track
from geoloc.triangulate import fuse_3d, rig_origin_height_m, triangulate
from geoloc.world import rig_to_level

CAM = "C3_tricam120"
EXACT = Noise.zero(pixel_px=0.01)  # exact clicks
PIXELS_ONLY = Noise.zero(pixel_px=1.0)
FRAMES_US = np.arange(5_000_000, 6_500_000, 300_000)  # five frames 0.3 s apart


def point_ahead(track, t_us, fwd_m, left_m):
    """lat, lon of a point fwd_m ahead and left_m left of the GNSS antenna at time t_us."""
    pose = track.pose_at(np.array([t_us]))
    h = np.radians(pose.heading_deg[0])
    e = fwd_m * np.sin(h) - left_m * np.cos(h)
    n = fwd_m * np.cos(h) + left_m * np.sin(h)
    return geodesy.latlon_from_enu(pose.lat_deg[0], pose.lon_deg[0], e, n)


def clicks_of(rig, track, lat, lon, height_m, frames_us=FRAMES_US, object_id="o"):
    """Exact clicks on a point at `height_m` (the track's height system) in every frame of `frames_us`."""
    pose = track.pose_at(frames_us)
    z = height_m - rig_origin_height_m(rig, pose, track.has_height)  # above the rig's ground at each pose
    n = len(frames_us)
    uv, status, _ = world_to_pixel(rig, track, CAM, frames_us, np.full(n, lat), np.full(n, lon), z)
    assert (status == 0).all()
    return pd.DataFrame({"object_id": object_id, "camera": CAM, "t_us": frames_us, "u": uv[:, 0], "v": uv[:, 1]})


def horizontal_error_m(row, lat, lon):
    e, n = geodesy.enu_from_latlon(lat, lon, row["lat"], row["lon"])
    return float(np.hypot(e, n))


@pytest.mark.parametrize("dz_m", [-1.0, 0.7])
def test_points_off_the_road_come_back_within_5mm_where_the_ground_plane_misses(rig8, dz_m):
    track = synthetic_track(speed_mps=10.0, heading0_deg=30.0)
    lat, lon = point_ahead(track, FRAMES_US[0], 20.0, -4.0)
    clicks = clicks_of(rig8, track, lat, lon, dz_m)
    est = locate(rig8, track, clicks, noise=EXACT)
    row = fuse_3d(rig8, track, est, method="3d", noise=EXACT).iloc[0]
    assert row["method"] == "3d" and row["status"] == "ok" and row["n_obs"] == len(FRAMES_US)
    assert horizontal_error_m(row, lat, lon) < 0.005
    assert row["height_m"] == pytest.approx(dz_m, abs=0.005)
    assert row["height_above_road_m"] == pytest.approx(dz_m, abs=0.005)
    assert row["parallax_deg"] > 10.0
    ground = fuse_3d(rig8, track, est, method="ground").iloc[0]
    assert ground["method"] == "ground" and horizontal_error_m(ground, lat, lon) > 2.0


@pytest.mark.parametrize("dz_m", [-1.0, 0.7])
def test_ground_plane_range_is_scaled_by_camera_height_over_height_plus_depth(rig8, dz_m):
    track = synthetic_track(speed_mps=10.0, heading0_deg=30.0)
    lat, lon = point_ahead(track, FRAMES_US[0], 20.0, -4.0)
    clicks = clicks_of(rig8, track, lat, lon, dz_m)
    loc = locate_arrays(rig8, track, CAM, clicks["t_us"], clicks[["u", "v"]].to_numpy())
    _, _, true_range_m = world_to_pixel(rig8, track, CAM, FRAMES_US, np.full(5, lat), np.full(5, lon), dz_m)
    h_cam = rig8.camera(CAM).t_rig_m[2]
    ok = loc.status == 0
    assert ok.sum() >= 3
    np.testing.assert_allclose(loc.range_m[ok], true_range_m[ok] * h_cam / (h_cam - dz_m), rtol=1e-6)


def test_one_observation_is_the_ground_plane_estimate(rig8):
    track = synthetic_track(speed_mps=10.0, heading0_deg=30.0)
    lat, lon = point_ahead(track, FRAMES_US[0], 22.0, 3.0)
    clicks = clicks_of(rig8, track, lat, lon, -0.8).iloc[:1]
    loc = locate_arrays(rig8, track, CAM, clicks["t_us"], clicks[["u", "v"]].to_numpy())
    tri = triangulate(rig8, track, [0], CAM, clicks["t_us"], clicks[["u", "v"]].to_numpy(), loc.lat, loc.lon)
    assert tri.n_obs[0] == 1 and tri.converged[0]
    e, n = geodesy.enu_from_latlon(loc.lat[0], loc.lon[0], tri.lat_deg[0], tri.lon_deg[0])
    assert np.hypot(e, n) < 1e-6 and abs(tri.height_above_road_m[0]) < 1e-6
    row = fuse_3d(rig8, track, locate(rig8, track, clicks), method="3d").iloc[0]
    assert row["method"] == "ground" and "one observation" in row["note"]
    assert row["lat"] == loc.lat[0] and row["lon"] == loc.lon[0]


@pytest.mark.parametrize("method", ["auto", "3d"])
def test_clicks_from_one_position_fall_back_to_the_ground_plane_and_say_so(rig8, method):
    track = synthetic_track(speed_mps=0.0, heading0_deg=30.0)  # parked: every frame from the same place
    lat, lon = point_ahead(track, FRAMES_US[0], 22.0, 3.0)
    clicks = clicks_of(rig8, track, lat, lon, -0.8)
    est = locate(rig8, track, clicks)
    row = fuse_3d(rig8, track, est, method=method).iloc[0]
    assert row["parallax_deg"] < 1e-3
    assert row["method"] == "ground" and "parallax" in row["note"] and "ground plane" in row["note"]
    assert row["height_above_road_m"] == 0.0


@pytest.mark.parametrize("method", ["auto", "3d"])
def test_stored_estimates_far_from_where_their_pixels_look_are_no_error(rig8, method):
    """Estimates kept from other settings or another calibration (a CLI report does not recompute them) can lie
    where the clicks' pixels do not see: no observation projects from the fit's start, the normal matrix is all
    zeros, and inverting it raised LinAlgError. The ground plane stands."""
    track = synthetic_track(speed_mps=10.0, heading0_deg=30.0)
    lat, lon = point_ahead(track, FRAMES_US[0], 12.0, 3.0)
    clicks = pd.concat([clicks_of(rig8, track, lat, lon, 0.0, frames_us=FRAMES_US[:1])] * 5, ignore_index=True)
    clicks["u"] += np.arange(5.0)
    est = locate(rig8, track, clicks)
    est["lat"] -= 0.005  # 550 m south of the drive
    row = fuse_3d(rig8, track, est, method=method).iloc[0]
    assert row["method"] == "ground" and np.isfinite(row["lat"])


def test_auto_takes_3d_only_from_3_degrees_of_parallax(rig8):
    track = synthetic_track(speed_mps=10.0, heading0_deg=30.0)
    lat, lon = point_ahead(track, FRAMES_US[0], 60.0, -1.0)  # far and nearly straight ahead: little parallax
    clicks = clicks_of(rig8, track, lat, lon, -0.5, frames_us=FRAMES_US[:2])
    row = fuse_3d(rig8, track, locate(rig8, track, clicks), method="auto").iloc[0]
    assert 0.05 < row["parallax_deg"] < 3.0
    assert row["method"] == "ground" and "< 3 deg" in row["note"]
    row3d = fuse_3d(rig8, track, locate(rig8, track, clicks), method="3d").iloc[0]
    assert "deg" not in row3d["note"]  # `3d` has no parallax threshold (beyond degenerate rays) ...
    # ... but at 60 m with 2 clicks the rays cannot tell 0.5 m of height: the road surface is the likelier
    # component of the prior and the ground plane agrees, so the ground plane's estimate is kept, saying why
    assert row3d["method"] == "3d" or "ground plane agrees" in row3d["note"]


def test_covariance_matches_the_spread_of_500_noisy_repetitions(rig8):
    """500 objects, each a point whose height above the road is drawn from a single 0.5 m soft prior (the
    estimator with one prior component, `on_road_sigma_m=None`), clicked with 1 px noise: the spread of the errors
    is the posterior covariance the fit reports."""
    rng = np.random.default_rng(7)
    track = synthetic_track(speed_mps=10.0, heading0_deg=30.0)
    lat, lon = point_ahead(track, FRAMES_US[0], 18.0, -4.0)
    m = 500
    dz = rng.normal(0.0, 0.5, m)
    frames = FRAMES_US[:4]
    tables = []
    for k in range(m):
        c = clicks_of(rig8, track, lat, lon, dz[k], frames_us=frames, object_id=f"o{k}")
        c[["u", "v"]] += rng.normal(0.0, 1.0, (len(c), 2))
        tables.append(c)
    clicks = pd.concat(tables, ignore_index=True)
    fused = fuse_3d(rig8, track, locate(rig8, track, clicks, noise=PIXELS_ONLY), method="3d", noise=PIXELS_ONLY,
                    road_sigma_m=0.5, on_road_sigma_m=None)
    assert (fused["method"] == "3d").all()
    e, n = geodesy.enu_from_latlon(lat, lon, fused["lat"].to_numpy(), fused["lon"].to_numpy())
    err = np.column_stack([e, n, fused["height_m"].to_numpy() - dz])
    spread = np.sqrt(np.diag(np.cov(err.T)))
    predicted = np.sqrt([fused["cov_ee"].mean(), fused["cov_nn"].mean(), (fused["sigma_height_m"] ** 2).mean()])
    np.testing.assert_allclose(spread, predicted, rtol=0.2)
    assert np.abs(err.mean(axis=0)).max() < 3 * spread.max() / np.sqrt(m) + 1e-3


def hilly_track(duration_s=20.0, speed_mps=12.0, heading_deg=30.0):
    """A straight drive over a crest and a sag: height, pitch (nose up uphill) and roll (banking) all vary."""
    t_s = np.arange(0, duration_s + 1e-9, 0.2)
    s = speed_mps * t_s
    wave = 2 * np.pi / 120.0
    height_m = 100.0 + 1.5 * np.sin(wave * s)  # grade up to 1.5 * 2 pi / 120 = 7.9 %
    grade = 1.5 * wave * np.cos(wave * s)
    pitch_deg = -np.degrees(np.arctan(grade))  # positive pitch is nose down
    roll_deg = 2.5 * np.sin(wave * s + 1.0)
    h = np.radians(heading_deg)
    lat, lon = geodesy.latlon_from_enu(LAT0, LON0, s * np.sin(h), s * np.cos(h))
    return Track.from_arrays((t_s * 1e6).astype(np.int64), lat, lon, heading_deg=np.full(len(s), heading_deg),
                             height_m=height_m, speed_mps=np.full(len(s), speed_mps), pitch_deg=pitch_deg,
                             roll_deg=roll_deg)


@pytest.mark.parametrize("dz_m", [-1.0, 0.0, 0.7])
def test_hilly_banked_track_heights_in_the_track_height_system(rig8, dz_m):
    track = hilly_track()
    lat, lon = point_ahead(track, FRAMES_US[0], 20.0, -4.0)
    near = track.pose_at(FRAMES_US[-1:] + 1_000_000)  # about where the car passes the point
    height_m = float(near.height_m[0]) + dz_m
    clicks = clicks_of(rig8, track, lat, lon, height_m)
    est = locate(rig8, track, clicks, noise=EXACT)
    row = fuse_3d(rig8, track, est, method="3d", noise=EXACT).iloc[0]
    assert row["method"] == "3d"
    assert horizontal_error_m(row, lat, lon) < 0.005
    assert row["height_m"] == pytest.approx(height_m, abs=0.005)
    ground = fuse_3d(rig8, track, est, method="ground").iloc[0]
    assert ground["height_above_road_m"] == 0.0 and 95.0 < ground["height_m"] < 105.0


def test_planar_inclined_road_height_above_road_is_exact(rig8):
    """On a constant 6 % grade with constant banking, every pose's tilted ground plane is the road itself."""
    grade, roll_deg, heading = 0.06, 2.0, 30.0
    pitch_deg = -np.degrees(np.arctan(grade))
    t_s = np.arange(0, 20.0 + 1e-9, 0.2)
    s = 10.0 * t_s
    lever = np.asarray(rig8.gnss_lever_arm_rig_m, float)
    lz = rig_to_level(lever[0], lever[1], lever[2], pitch_deg, roll_deg)[2]
    h = np.radians(heading)
    lat, lon = geodesy.latlon_from_enu(LAT0, LON0, s * np.sin(h), s * np.cos(h))
    n = len(s)
    track = Track.from_arrays((t_s * 1e6).astype(np.int64), lat, lon, heading_deg=np.full(n, heading),
                              height_m=50.0 + grade * s + lz, pitch_deg=np.full(n, pitch_deg),
                              roll_deg=np.full(n, roll_deg))
    # a point 3 m to the side of the road ahead: the road plane's height there plus dz
    pose = track.pose_at(FRAMES_US[:1])
    fwd, left, dz = 18.0, 3.0, -0.6
    p_level = rig_to_level(fwd - lever[0], left - lever[1], 0.0, pitch_deg, roll_deg)  # a rig-plane point
    lat_p, lon_p = point_ahead(track, FRAMES_US[0], p_level[0], p_level[1])
    road_u = float(pose.height_m[0]) - lz + p_level[2] + rig_to_level(lever[0], lever[1], 0.0, pitch_deg,
                                                                       roll_deg)[2]
    clicks = clicks_of(rig8, track, lat_p, lon_p, road_u + dz)
    row = fuse_3d(rig8, track, locate(rig8, track, clicks, noise=EXACT), method="3d", noise=EXACT).iloc[0]
    assert row["height_above_road_m"] == pytest.approx(dz, abs=0.005)
    assert row["height_m"] == pytest.approx(road_u + dz, abs=0.005)


def test_ground_and_3d_disagreement_is_flagged(rig8):
    track = synthetic_track(speed_mps=10.0, heading0_deg=30.0)
    lat, lon = point_ahead(track, FRAMES_US[0], 20.0, -4.0)
    off = fuse_3d(rig8, track, locate(rig8, track, clicks_of(rig8, track, lat, lon, -1.0))).iloc[0]
    on = fuse_3d(rig8, track, locate(rig8, track, clicks_of(rig8, track, lat, lon, 0.0))).iloc[0]
    assert off["ground_3d_flag"] and off["ground_3d_sigmas"] > 3.0
    assert not on["ground_3d_flag"] and on["ground_3d_sigmas"] < 0.1


def test_bad_method_and_paper_mode_3d_are_input_errors(rig8):
    track = synthetic_track()
    lat, lon = point_ahead(track, FRAMES_US[0], 22.0, 3.0)
    clicks = clicks_of(rig8, track, lat, lon, 0.0)
    with pytest.raises(InputError, match="unknown method"):
        fuse_3d(rig8, track, locate(rig8, track, clicks), method="stereo")
    with pytest.raises(InputError, match="precise"):
        fuse_3d(rig8, track, locate(rig8, track, clicks, mode="paper"), method="3d")
    with pytest.raises(InputError, match="road_sigma_m"):
        triangulate(rig8, track, [0], CAM, clicks["t_us"][:1], clicks[["u", "v"]].to_numpy()[:1], [lat], [lon],
                    road_sigma_m=0.0)


def test_auto_keeps_the_road_plane_unless_the_clicks_contradict_it_or_beat_it(rig8):
    """With parallax to spare, `auto` still takes the ground plane for a base on the road (the likelier prior
    component, and the ground plane agrees), and takes the 3D point for a base 1 m down in a ditch (the
    disagreement flag)."""
    track = synthetic_track(speed_mps=10.0, heading0_deg=30.0)
    lat, lon = point_ahead(track, FRAMES_US[0], 20.0, -4.0)
    two = FRAMES_US[[0, 2]]
    on = fuse_3d(rig8, track, locate(rig8, track, clicks_of(rig8, track, lat, lon, 0.0, frames_us=two)),
                 method="auto").iloc[0]
    assert on["parallax_deg"] >= 3.0 and on["method"] == "ground" and "ground plane agrees" in on["note"]
    ditch = fuse_3d(rig8, track, locate(rig8, track, clicks_of(rig8, track, lat, lon, -1.0)), method="auto").iloc[0]
    assert ditch["method"] == "3d" and ditch["ground_3d_flag"]
    assert ditch["height_above_road_m"] == pytest.approx(-1.0, abs=0.1)


def test_the_two_component_prior_keeps_road_bases_on_the_ground_plane_and_frees_the_others(rig8):
    """The default prior has two components: on the road surface (1 cm) or off it (1 m). A base on the road comes
    out as the ground-plane estimate itself; one 0.8 m down a ditch is not pulled towards the road (the single
    0.5 m prior of the same clicks pulls it by about s_d^2 / (s_d^2 + 0.25))."""
    track = synthetic_track(speed_mps=10.0, heading0_deg=30.0)
    lat, lon = point_ahead(track, FRAMES_US[0], 20.0, -4.0)
    on = clicks_of(rig8, track, lat, lon, 0.0, frames_us=FRAMES_US[:4])
    est = locate(rig8, track, on)
    row = fuse_3d(rig8, track, est, method="3d").iloc[0]
    ground = fuse(est[est["status"] == "ok"]).iloc[0]
    assert row["method"] == "ground" and (row["lat"], row["lon"]) == (ground["lat"], ground["lon"])
    ditch = locate(rig8, track, clicks_of(rig8, track, lat, lon, -0.8, frames_us=FRAMES_US[:4]))
    mix = fuse_3d(rig8, track, ditch, method="3d").iloc[0]
    single = fuse_3d(rig8, track, ditch, method="3d", road_sigma_m=0.5, on_road_sigma_m=None).iloc[0]
    assert mix["method"] == "3d" and mix["height_above_road_m"] == pytest.approx(-0.8, abs=0.005)
    e_mix = np.hypot(*geodesy.enu_from_latlon(lat, lon, mix["lat"], mix["lon"]))
    e_single = np.hypot(*geodesy.enu_from_latlon(lat, lon, single["lat"], single["lon"]))
    assert e_mix < 0.05 and e_mix < e_single
