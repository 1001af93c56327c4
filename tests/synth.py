"""Shared test helpers: paths to ../shared reference data (read in place) and small synthetic drives.

A normal module (not conftest.py) so tests can import it by name: `from synth import ...`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# the reference data beside the checkout (CI clones with shared/ next to it); $GEOLOC_SHARED points elsewhere
SHARED = Path(os.environ.get("GEOLOC_SHARED") or ROOT.parent / "shared").resolve()
RIG_8CAM = SHARED / "reference/rigs/naplab_ntnu_kia_niro_8cam_rig.json"
RIG_3CAM = SHARED / "reference/rigs/naplab_ntnu_nobadcam_rig.json"

LAT0, LON0 = 63.4305, 10.3951  # Trondheim, NTNU Gloshaugen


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


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def enu_from_rig_matrix(heading_deg, pitch_deg=0.0, roll_deg=0.0):
    """Matrix taking rig (FLU) vectors to ENU: first the attitude (level = Ry(pitch) Rx(roll) rig), then heading."""
    psi = np.radians(heading_deg)
    # level forward (1,0,0) -> (sin psi, cos psi, 0); level left (0,1,0) -> (-cos psi, sin psi, 0)
    h = np.array([[np.sin(psi), -np.cos(psi), 0], [np.cos(psi), np.sin(psi), 0], [0, 0, 1]])
    return h @ rot_y(np.radians(pitch_deg)) @ rot_x(np.radians(roll_deg))


def pixels_of_ground_points(rig, cam_name, lat_ant, lon_ant, heading_deg, lat, lon, pitch_deg=0.0, roll_deg=0.0):
    """Independent forward model: ground points -> pixels for an antenna position and attitude."""
    cam = rig.camera(cam_name)
    lever = np.asarray(rig.gnss_lever_arm_rig_m, float)
    from geoloc import geodesy

    e, n = geodesy.enu_from_latlon(lat_ant, lon_ant, lat, lon)
    M = enu_from_rig_matrix(heading_deg, pitch_deg, roll_deg)
    # rig origin in ENU relative to the antenna: -M @ lever; ground: the plane through the rig origin
    origin = -M @ lever
    p_enu = np.stack([e, n, np.full_like(e, origin[2])], axis=1)
    p_rig = (p_enu - origin) @ M  # M is orthonormal: M.T @ v
    v_cam = (p_rig - cam.t_rig_m) @ cam.R_cam2rig
    ray = v_cam / np.linalg.norm(v_cam, axis=1, keepdims=True)
    uv, status = cam.model.project(ray)
    return uv, status


def ground_targets(lat_ant, lon_ant, heading_deg, n=50, seed=0):
    rng = np.random.default_rng(seed)
    fwd = rng.uniform(6, 25, n)
    left = rng.uniform(-8, 8, n)
    e, nn = (fwd * np.sin(np.radians(heading_deg)) - left * np.cos(np.radians(heading_deg)),
             fwd * np.cos(np.radians(heading_deg)) + left * np.sin(np.radians(heading_deg)))
    from geoloc import geodesy

    return geodesy.latlon_from_enu(lat_ant, lon_ant, e, nn)




def one_line_error(code, err, *needles):
    """A CLI failure as the rules want it: exit status 2, exactly one line on stderr naming `needles`, no
    traceback. Returns that line."""
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def new_workflow(recording, tmp_path: Path):
    """A new SQLite session's workflow on `recording`, default settings, in `tmp_path / "session"` (close it)."""
    from geoloc.session import DEFAULT_SETTINGS, Session
    from geoloc.workflow import SessionWorkflow

    folder = tmp_path / "session"
    return SessionWorkflow(folder, recording, Session(folder / "session.sqlite"), dict(DEFAULT_SETTINGS))
