"""Shared fixtures: paths to ../shared reference data (read in place) and small synthetic drives."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
RIG_8CAM = SHARED / "reference/rigs/naplab_ntnu_kia_niro_8cam_rig.json"
RIG_3CAM = SHARED / "reference/rigs/naplab_ntnu_nobadcam_rig.json"

LAT0, LON0 = 63.4305, 10.3951  # Trondheim, NTNU Gloshaugen


@pytest.fixture(scope="session")
def rig8():
    from geoloc.rig import load_rig

    return load_rig(RIG_8CAM)


def synthetic_track(duration_s=20.0, rate_hz=5.0, speed_mps=10.0, accel_mps2=0.0, yaw_rate_dps=0.0,
                    heading0_deg=30.0, lat0=LAT0, lon0=LON0):
    """An exact track: a vehicle starting at (lat0, lon0) driving a constant-curvature path (5 Hz fixes)."""
    from geoloc.geodesy import latlon_from_enu
    from geoloc.track import Track

    t_s = np.arange(0, duration_s + 1e-9, 1 / rate_hz)
    dt = 1e-3
    ts = np.arange(0, duration_s + dt / 2, dt)
    v = speed_mps + accel_mps2 * ts
    hdg = np.radians(heading0_deg + yaw_rate_dps * ts)
    e = np.concatenate([[0], np.cumsum((v[1:] * np.sin(hdg[1:]) + v[:-1] * np.sin(hdg[:-1])) / 2 * dt)])
    n = np.concatenate([[0], np.cumsum((v[1:] * np.cos(hdg[1:]) + v[:-1] * np.cos(hdg[:-1])) / 2 * dt)])
    idx = np.rint(t_s / dt).astype(int)
    lat, lon = latlon_from_enu(lat0, lon0, e[idx], n[idx])
    return Track.from_arrays((t_s * 1e6).astype(np.int64), lat, lon,
                             heading_deg=np.degrees(hdg[idx]) % 360, speed_mps=v[idx])
