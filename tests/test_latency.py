"""Latency estimation recovers an injected GNSS latency when it is observable, and says so when it is not."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from synth import pixels_of_ground_points, synthetic_track

from geoloc import geodesy
from geoloc.errors import InputError
from geoloc.latency import estimate_latency
from geoloc.track import Track

CAM = "C3_tricam120"


def drive_with_latency(rig, latency_ms, accel_mps2=0.0, yaw_rate_dps=0.0, speed_mps=8.0, noise_px=0.0, seed=0):
    """True drive -> the track as recorded (stamps late by `latency_ms`) and clicks of static ground objects."""
    true = synthetic_track(duration_s=12.0, speed_mps=speed_mps, accel_mps2=accel_mps2,
                           yaw_rate_dps=yaw_rate_dps, heading0_deg=20.0, rate_hz=50.0)
    recorded = Track.from_arrays(true.t_us + int(latency_ms * 1000), true.lat_deg, true.lon_deg,
                                 heading_deg=true.heading_deg, speed_mps=true.speed_mps)
    rng = np.random.default_rng(seed)
    # objects ahead of the car at several times
    rows = []
    for k, t_obj in enumerate(np.linspace(1.0, 8.0, 8)):
        p = true.pose_at(np.array([int(t_obj * 1e6)]))
        side = 4.0 if k % 2 else -4.0
        fwd = 18.0
        h = np.radians(p.heading_deg[0])
        e = fwd * np.sin(h) - side * np.cos(h)
        n = fwd * np.cos(h) + side * np.sin(h)
        olat, olon = geodesy.latlon_from_enu(p.lat_deg[0], p.lon_deg[0], e, n)
        for t_f in np.arange(t_obj, t_obj + 1.5, 1 / 10):
            t_us = int(round(t_f * 1e6))
            q = true.pose_at(np.array([t_us]))
            uv, st = pixels_of_ground_points(rig, CAM, q.lat_deg, q.lon_deg, q.heading_deg[0],
                                             np.array([olat]), np.array([olon]))
            if st[0] == 0 and 0 <= uv[0, 0] < 1920 and 640 < uv[0, 1] < 1000:
                u, v = uv[0] + rng.normal(0, noise_px, 2)
                rows.append({"object_id": f"o{k}", "camera": CAM, "t_us": t_us, "u": u, "v": v})
    return recorded, pd.DataFrame(rows)


def test_recovers_injected_latency_when_accelerating_and_turning(rig8):
    track, clicks = drive_with_latency(rig8, 100.0, accel_mps2=1.0, yaw_rate_dps=6.0, noise_px=0.3)
    est = estimate_latency(rig8, track, clicks)
    assert est.observable, est.message
    assert abs(est.latency_ms - 100.0) < 10.0
    assert 0 < est.sigma_ms < 10.0
    assert est.rms_spread_m < est.rms_spread_zero_m


def test_recovers_negative_and_zero_latency(rig8):
    for lat in (0.0, -60.0):
        track, clicks = drive_with_latency(rig8, lat, accel_mps2=1.5, noise_px=0.2, seed=2)
        est = estimate_latency(rig8, track, clicks)
        assert est.observable and abs(est.latency_ms - lat) < 10.0, est.message


def test_straight_constant_speed_is_unobservable(rig8):
    track, clicks = drive_with_latency(rig8, 100.0, noise_px=0.5)
    est = estimate_latency(rig8, track, clicks)
    assert not est.observable
    assert "unobservable" in est.message


def test_cli_prints_latency_last(rig8, tmp_path, capsys):
    from synth import RIG_8CAM

    from geoloc.cli import main
    from geoloc.track import write_track

    track, clicks = drive_with_latency(rig8, 100.0, accel_mps2=1.0, yaw_rate_dps=6.0, noise_px=0.3)
    write_track(track, tmp_path / "track.csv")
    clicks.to_csv(tmp_path / "clicks.csv", index=False)
    code = main(["estimate-latency", "--rig", str(RIG_8CAM), "--track", str(tmp_path / "track.csv"),
                 "--clicks", str(tmp_path / "clicks.csv")])
    out = capsys.readouterr().out.strip().splitlines()
    assert code == 0
    assert out[-1].startswith("latency_ms=")
    assert abs(float(out[-1].split("=")[1]) - 100.0) < 10.0


def test_parked_car_is_unobservable_not_an_artefact(rig8):
    """Shifted look-ups past the track's ends must not make clicks drop out and fake a minimum."""
    track, clicks = drive_with_latency(rig8, 0.0, speed_mps=0.0, noise_px=0.3)
    est = estimate_latency(rig8, track, clicks)
    assert not est.observable


def test_latency_status_says_where_it_comes_from_and_what_it_costs():
    """The status the app shows: a recording's declared value is trusted; none (or null: the recording says the
    drive cannot tell) is unset, 0 ms; older sessions without a source are read as well as can be; the cost is the
    drive's median moving speed times the error."""
    from types import SimpleNamespace

    from geoloc.latency import declared_latency, latency_source, latency_status

    track = SimpleNamespace(speed_mps=np.array([0.0, 0.2, 10.0, 12.0, 14.0]))
    assert declared_latency({"gnss_latency_ms": 101.2}) == (101.2, True, "")
    assert declared_latency({"gnss_latency_ms": None, "gnss_latency_note": "unobservable"}) == \
        (None, False, "unobservable")
    assert declared_latency({}) == (None, None, "")
    assert latency_source({"latency_ms": 101.2}, {"gnss_latency_ms": 101.2}) == "recording"
    assert latency_source({"latency_ms": 0.0}, {}) == "unset"
    assert latency_source({"latency_ms": 80.0}, {"gnss_latency_ms": 101.2}) == "analyst"
    assert latency_source({"latency_ms": 0.0, "latency_source": "calibration"}, {}) == "calibration"
    s = latency_status(0.0, "unset", track, {"gnss_latency_ms": None})
    assert s.unset and s.doubtful and s.observable is False and s.speed_mps == 12.0
    assert s.shift_m(100.0) == pytest.approx(1.2)
    ok = latency_status(101.2, "recording", track, {"gnss_latency_ms": 101.2})
    assert not ok.doubtful and ok.observable
    guessed = latency_status(100.0, "analyst", track, {"gnss_latency_ms": None})
    assert guessed.doubtful  # typed in, but the drive cannot tell whether it is right
    assert not latency_status(100.0, "calibration", track, {"gnss_latency_ms": None}).doubtful
    with pytest.raises(InputError):
        latency_status(0.0, "guess", track)
