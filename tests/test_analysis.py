"""geoloc.analysis (the numbers behind the app's error plots) and geoloc.project.camera_view (the map's wedge)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from geoloc import geodesy
from geoloc.analysis import analysis_pngs, error_summary, error_tables, session_latency, spread_table
from geoloc.track import Track

LAT0, LON0 = 63.43, 10.39
T0 = 1_700_000_000_000_000


def straight_track(speed=10.0):
    t = np.arange(0, 20.0, 0.2)
    la, lo = geodesy.latlon_from_enu(LAT0, LON0, np.zeros_like(t), speed * t)
    return Track.from_arrays(T0 + np.rint(t * 1e6).astype(np.int64), la, lo, heading_deg=np.zeros_like(t),
                             speed_mps=np.full(t.size, speed))


def observations():
    """Object 1: three clicks 0.1/0.2/0.3 m north of truth T1; object 2: one click 0.5 m east of T2; object 3: a
    refused click (status above_horizon) that never counts."""
    rows = []
    for k, d in enumerate((0.1, 0.2, 0.3)):
        la, lo = geodesy.latlon_from_enu(LAT0, LON0, 5.0, 20.0 + d)
        rows.append({"observation_id": k + 1, "object_id": 1, "camera": "C", "t_us": T0 + k * 1_000_000, "lat": la,
                     "lon": lo, "range_m": 10.0 + 5 * k, "status": "ok", "u": 1.0, "v": 1.0})
    la, lo = geodesy.latlon_from_enu(LAT0, LON0, -5.5, 40.0)
    rows.append({"observation_id": 4, "object_id": 2, "camera": "C", "t_us": T0 + 5_000_000, "lat": la, "lon": lo,
                 "range_m": 8.0, "status": "ok", "u": 1.0, "v": 1.0})
    rows.append({"observation_id": 5, "object_id": 3, "camera": "C", "t_us": T0, "lat": np.nan, "lon": np.nan,
                 "range_m": np.nan, "status": "above_horizon", "u": 1.0, "v": 1.0})
    return pd.DataFrame(rows)


def truth():
    la1, lo1 = geodesy.latlon_from_enu(LAT0, LON0, 5.0, 20.0)
    la2, lo2 = geodesy.latlon_from_enu(LAT0, LON0, -6.0, 40.0)
    return pd.DataFrame({"object_id": ["T1", "T2"], "kind": "sign", "lat": [la1, la2], "lon": [lo1, lo2]})


def test_error_tables_per_observation_and_per_object():
    fused = pd.DataFrame({"object_id": [1, 2, 3], "error_m": [0.2, 0.5, np.nan], "truth_id": ["T1", "T2", ""]})
    per_obs, per_obj = error_tables(observations(), fused, truth(), straight_track(), 0.0)
    assert list(per_obs["observation_id"]) == [1, 2, 3, 4]  # the refused click is not an observation of anything
    assert per_obs["error_m"].to_numpy() == pytest.approx([0.1, 0.2, 0.3, 0.5], abs=2e-3)
    assert per_obs["speed_mps"].to_numpy() == pytest.approx([10.0] * 4)
    assert list(per_obj["object_id"]) == [1, 2]
    assert per_obj["mean_range_m"].to_numpy() == pytest.approx([15.0, 8.0])
    assert per_obj["error_m"].to_numpy() == pytest.approx([0.2, 0.5])
    s = error_summary(per_obs["error_m"])
    assert s["n"] == 4 and s["median"] == pytest.approx(0.25, abs=2e-3) and s["max"] == pytest.approx(0.5, abs=2e-3)
    assert error_summary([np.nan])["n"] == 0
    # without truth nothing has an error
    per_obs, per_obj = error_tables(observations(), fused.drop(columns="error_m"), None)
    assert per_obs["error_m"].isna().all() and per_obj["error_m"].isna().all()


def test_spread_and_pngs():
    sp = spread_table(observations())
    assert list(sp["object_id"]) == [1]  # the only object observed twice or more
    assert sp["rms_m"].iloc[0] == pytest.approx(np.sqrt((0.1**2 + 0 + 0.1**2) / 3), abs=2e-3)
    fused = pd.DataFrame({"object_id": [1, 2], "error_m": [0.2, 0.5], "truth_id": ["T1", "T2"]})
    pngs = analysis_pngs(observations(), fused, truth(), straight_track())
    assert set(pngs) == {"error_vs_distance.png", "error_vs_speed.png", "spread.png"}
    assert all(p[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs.values())
    assert set(analysis_pngs(observations(), fused, None)) == {"spread.png"}
    empty = observations().iloc[:0]
    assert set(analysis_pngs(empty, fused.iloc[:0], truth())) == {"spread.png"}


def test_analysis_pngs_are_byte_identical_for_the_same_session():
    """The report zip carries these: two runs on one session give the same bytes, a changed click other bytes."""
    import cv2

    fused = pd.DataFrame({"object_id": [1, 2], "error_m": [0.2, 0.5], "truth_id": ["T1", "T2"]})
    first = analysis_pngs(observations(), fused, truth(), straight_track())
    assert analysis_pngs(observations(), fused.copy(), truth(), straight_track()) == first
    for png in first.values():
        assert cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).shape == (600, 1000, 3)
    moved = observations()
    moved.loc[0, "range_m"] = 30.0  # the first click now counts as a far one
    other = analysis_pngs(moved, fused, truth(), straight_track())
    assert other["error_vs_distance.png"] != first["error_vs_distance.png"]
    assert other["spread.png"] == first["spread.png"]  # the positions did not move


def test_session_latency_without_repeated_clicks_says_so(rig8):
    obs = observations()[["object_id", "camera", "t_us", "u", "v"]]
    est = session_latency(rig8, straight_track(), obs)
    assert not est.observable and "two or more" in est.message


def test_camera_view_on_the_map(rig8):
    from geoloc.project import camera_view

    tr = straight_track()
    for name in ("C1_front60Single", "C4_rearCam"):
        v = camera_view(rig8, tr, name, T0 + 2_000_000)
        cam = rig8.camera(name)
        assert v["heading_deg"] == pytest.approx(0.0)
        assert v["azimuth_deg"] == pytest.approx((-cam.yaw_deg) % 360, abs=1e-6)
        assert v["hfov_deg"] == pytest.approx(cam.model.hfov_deg)
        # the camera sits where the rig says relative to the antenna (heading north: forward = north, left = west)
        lever = np.asarray(rig8.gnss_lever_arm_rig_m)
        de, dn = geodesy.enu_from_latlon(v["gnss_lat"], v["gnss_lon"], v["lat"], v["lon"])
        assert dn == pytest.approx(cam.t_rig_m[0] - lever[0], abs=1e-3)
        assert de == pytest.approx(-(cam.t_rig_m[1] - lever[1]), abs=1e-3)
    assert camera_view(rig8, tr, "C1_front60Single", T0 - 10_000_000) is None  # no pose before the track
