"""What the car's sensors record of a scenario, and how they err: the GNSS track, frame times, exact clicks.

- `Knobs`: every simulated imperfection (GNSS noise, correlation time, rate and latency; heading noise; the
  calibration error of the cameras; click noise).
- `true_rig`: the rig as it really is, each camera perturbed by the calibration knobs (rig.json stays nominal).
- `make_track`: GNSS fixes of the antenna at the GNSS rate, first-order Gauss-Markov noise, stamped late.
- `frame_times` and `compute_clicks_truth`: the 30 fps frame clock and the exact base pixel of every visible
  object, through the TRUE camera at the TRUE pose (the forward model of `geoloc.locate`).
- `add_click_noise`: the person clicking (not written to the recording; the benchmark applies it).
- `random_stream`: every random draw of the simulator comes from a stream named by its purpose.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, fields, replace
from types import SimpleNamespace

import numpy as np
import pandas as pd

from geoloc import geodesy
from geoloc import status as st
from geoloc.ground import on_car_mask, rig_to_pixel
from geoloc.project import pose_points_to_rig
from geoloc.simulate.scenarios import Scenario
from geoloc.simulate.scene import ANCHOR_LAT, ANCHOR_LON, GROUND_H_M, object_latlon
from geoloc.track import Track
from geoloc.world import level_to_enu, rig_to_level

FRAME_RATE_HZ = 30.0
MAX_CLICK_RANGE_M = 40.0
T0_US = 1_714_640_400_000_000  # 2024-05-02 09:00 UTC: frame times are host microseconds, as in DriveWorks


@dataclass(frozen=True)
class Knobs:
    """The simulated imperfections. Defaults are realistic for the NAPLab car with CPOS RTK."""

    gnss_sigma_m: float = 0.02  # RTK position noise, 1 sigma per horizontal axis (vertical: 2x)
    gnss_corr_s: float = 10.0  # correlation time of the GNSS (and heading) error, first-order Gauss-Markov; 0=white
    gnss_rate_hz: float = 5.0  # GNSS fix rate
    gnss_latency_ms: float = 100.0  # fixes are stamped this late (fix measured at t is stamped t + latency)
    heading_sigma_deg: float = 0.1  # heading noise, 1 sigma
    calib_pitch_deg: float = 0.1  # true camera pitched DOWN by this much more than rig.json says
    calib_yaw_deg: float = 0.1  # true camera turned LEFT by this much more than rig.json says
    cam_height_m: float = 0.01  # true camera this much higher than rig.json says
    click_sigma_px: float = 1.0  # click noise, 1 sigma per axis (applied by add_click_noise, not in the files)
    calib_roll_deg: float = 0.0  # true camera rolled (left side up) by this much more than rig.json says

    HELP = {
        "gnss_sigma_m": "GNSS position noise, 1 sigma per horizontal axis, m (RTK: 0.02)",
        "gnss_corr_s": "correlation time of GNSS position/heading errors, s (0 = white noise)",
        "gnss_rate_hz": "GNSS fix rate, Hz",
        "gnss_latency_ms": "GNSS latency: a fix measured at t is stamped t + latency, ms",
        "heading_sigma_deg": "heading noise, 1 sigma, deg",
        "calib_pitch_deg": "calibration error: true camera pitched down by this more than rig.json, deg",
        "calib_yaw_deg": "calibration error: true camera yawed left by this more than rig.json, deg",
        "cam_height_m": "calibration error: true camera higher than rig.json by this, m",
        "click_sigma_px": "click noise, 1 sigma per axis, px (applied by the benchmark, not written)",
        "calib_roll_deg": "calibration error: true camera rolled by this more than rig.json, deg",
    }

    @classmethod
    def zero(cls) -> Knobs:
        """Every error knob at zero (5 Hz GNSS kept): locating clicks_truth then recovers the truth."""
        return cls(gnss_sigma_m=0.0, gnss_latency_ms=0.0, heading_sigma_deg=0.0, calib_pitch_deg=0.0,
                   calib_yaw_deg=0.0, cam_height_m=0.0, click_sigma_px=0.0, calib_roll_deg=0.0)

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def random_stream(seed: int, purpose: str) -> np.random.Generator:
    """An independent random stream per purpose, so adding one use never changes the others."""
    return np.random.default_rng([int(seed), zlib.crc32(purpose.encode())])


def true_rig(rig, knobs: Knobs):
    """The rig as it really is: every camera perturbed by the calibration knobs (roll, pitch, yaw, height)."""
    cams = {name: cam.with_extrinsics_offset(d_roll_deg=knobs.calib_roll_deg, d_pitch_deg=knobs.calib_pitch_deg,
                                             d_yaw_deg=knobs.calib_yaw_deg, d_t_m=(0.0, 0.0, knobs.cam_height_m))
            for name, cam in rig.cameras.items()}
    return replace(rig, cameras=cams)


def _geo_pose(e, n, heading_deg, lever_rig, pitch_deg=None, roll_deg=None):
    """Local-plane rig pose -> the GNSS antenna's (lat, lon, true heading) arrays (with pitch/roll: the lever
    arm tilted into the level frame first)."""
    e = np.atleast_1d(np.asarray(e, float))
    n = np.atleast_1d(np.asarray(n, float))
    h = np.atleast_1d(np.asarray(heading_deg, float))
    lx, ly = lever_rig[0], lever_rig[1]
    if pitch_deg is not None:
        lx, ly, _ = rig_to_level(lever_rig[0], lever_rig[1], lever_rig[2], pitch_deg, roll_deg)
    le, ln = level_to_enu(lx, ly, h)
    ae, an = e + le, n + ln
    lat, lon = geodesy.latlon_from_enu(ANCHOR_LAT, ANCHOR_LON, ae, an)
    hr = np.radians(h)
    lat2, lon2 = geodesy.latlon_from_enu(ANCHOR_LAT, ANCHOR_LON, ae + np.sin(hr), an + np.cos(hr))
    de, dn = geodesy.enu_from_latlon(lat, lon, lat2, lon2)
    return lat, lon, np.degrees(np.arctan2(de, dn)) % 360.0


def _gauss_markov(rng, n, dt_s, corr_s, sigma, dims):
    """(n, dims) stationary first-order Gauss-Markov noise (white if corr_s == 0), std `sigma`."""
    w = rng.standard_normal((n, dims))
    if sigma == 0:
        return np.zeros((n, dims))
    if corr_s <= 0:
        return w * sigma
    phi = math.exp(-dt_s / corr_s)
    out = np.empty((n, dims))
    out[0] = w[0]
    q = math.sqrt(1 - phi * phi)
    for i in range(1, n):
        out[i] = phi * out[i - 1] + q * w[i]
    return out * sigma


def true_pose(sc: Scenario, rig, t_s) -> SimpleNamespace:
    """The true pose at drive time(s) t_s: the GNSS antenna's lat_deg, lon_deg, height_m (ellipsoidal),
    heading_deg (true north), the vehicle's pitch_deg, roll_deg, the rig origin's local position e_m, n_m,
    z_m (above GROUND_H_M) and speed_mps. Flat scenarios: pitch, roll and z are 0."""
    e, n, h, v = sc.pose_enu(t_s)
    z, pitch, roll = sc.attitude(t_s)
    lever = np.asarray(rig.gnss_lever_arm_rig_m, float)
    tilted = sc.terrain is not None
    lat, lon, hdg = _geo_pose(e, n, h, lever, pitch if tilted else None, roll if tilted else None)
    lz = rig_to_level(lever[0], lever[1], lever[2], pitch, roll)[2] if tilted else lever[2]
    return SimpleNamespace(lat_deg=lat, lon_deg=lon, heading_deg=hdg, pitch_deg=pitch, roll_deg=roll,
                           height_m=GROUND_H_M + z + lz, e_m=e, n_m=n, z_m=z, local_heading_deg=h, speed_mps=v)


FIX_DECIMALS = {"lat": 10, "lon": 10, "heading_deg": 6, "height_m": 4, "speed_mps": 4, "pitch_deg": 6,
                "roll_deg": 6}


def make_track(sc: Scenario, rig, knobs: Knobs, seed: int) -> Track:
    """The GNSS track the recording holds: fixes at the GNSS rate over the whole drive, noise added, stamped
    `gnss_latency_ms` late. Terrain scenarios add the vehicle's (exact) pitch_deg and roll_deg."""
    dt = 1.0 / knobs.gnss_rate_hz
    tm = np.arange(0.0, sc.duration_s + 1e-9, dt)
    pose = true_pose(sc, rig, tm)
    lat, lon, hdg, v = pose.lat_deg, pose.lon_deg, pose.heading_deg, pose.speed_mps
    rng = random_stream(seed, "gnss")
    pos = _gauss_markov(rng, len(tm), dt, knobs.gnss_corr_s, knobs.gnss_sigma_m, 3)
    hn = _gauss_markov(rng, len(tm), dt, knobs.gnss_corr_s, knobs.heading_sigma_deg, 1)[:, 0]
    lat, lon = geodesy.destination_local(lat, lon, pos[:, 0], pos[:, 1])
    t_us = T0_US + np.round(tm * 1e6).astype(np.int64) + int(round(knobs.gnss_latency_ms * 1000.0))
    height = pose.height_m + 2.0 * pos[:, 2]
    sigma = np.full(len(tm), max(knobs.gnss_sigma_m, 0.01))
    attitude = {"pitch_deg": pose.pitch_deg, "roll_deg": pose.roll_deg} if sc.terrain is not None else {}
    # written as a receiver would, to a fixed resolution far below the noise (1e-10 deg is 11 um, 0.1 mm in
    # height): the files are then the same bytes with every numpy the project supports (the last digit of a sine
    # differs between numpy 1.26 and 2.x)
    rnd = {k: np.round(a, FIX_DECIMALS[k]) for k, a in attitude.items()}
    return Track.from_arrays(t_us, np.round(lat, FIX_DECIMALS["lat"]), np.round(lon, FIX_DECIMALS["lon"]),
                             heading_deg=np.round((hdg + hn) % 360.0, FIX_DECIMALS["heading_deg"]),
                             height_m=np.round(height, FIX_DECIMALS["height_m"]),
                             speed_mps=np.round(np.abs(v), FIX_DECIMALS["speed_mps"]), sigma_m=sigma,
                             source="track.csv", **rnd)


def frame_times(sc: Scenario, frame_step: int = 1) -> np.ndarray:
    """Frame times (µs) at 30 fps / frame_step between lead_s and duration - tail_s."""
    t0 = sc.lead_s
    t1 = sc.duration_s - sc.tail_s
    k = np.arange(0, int(math.floor((t1 - t0) * FRAME_RATE_HZ)) + 1, max(1, int(frame_step)))
    return T0_US + np.round((t0 + k / FRAME_RATE_HZ) * 1e6).astype(np.int64)


def compute_clicks_truth(sc: Scenario, rig_true, camera: str, t_us: np.ndarray,
                         max_range_m: float = MAX_CLICK_RANGE_M) -> pd.DataFrame:
    """The exact base pixel of every object in every frame (index = position in t_us) where it is visible."""
    cam = rig_true.camera(camera)
    objs = sc.world.objects
    if not objs or len(t_us) == 0:
        return pd.DataFrame(columns=["object_id", "camera", "frame", "t_us", "u", "v", "distance_m"])
    olat, olon = object_latlon(sc.world)
    pose = true_pose(sc, rig_true, (t_us - T0_US) * 1e-6)
    e, n = pose.e_m, pose.n_m
    # cheap pre-filter in the local plane: objects within range + 5 m of the camera's rig position
    oe = np.array([o.e for o in objs])
    on_ = np.array([o.n for o in objs])
    near = np.hypot(oe[None, :] - e[:, None], on_[None, :] - n[:, None]) <= max_range_m + 8.0
    fi, oi = np.nonzero(near)
    if fi.size == 0:
        return pd.DataFrame(columns=["object_id", "camera", "frame", "t_us", "u", "v", "distance_m"])
    pair = SimpleNamespace(lat_deg=pose.lat_deg[fi], lon_deg=pose.lon_deg[fi], heading_deg=pose.heading_deg[fi],
                           pitch_deg=pose.pitch_deg[fi], roll_deg=pose.roll_deg[fi])
    # the base's height relative to the rig's ground plane level with the rig origin (0 on flat ground)
    dz = np.array([o.base_z_m for o in objs])[oi] - pose.z_m[fi] if sc.terrain is not None else 0.0
    p_rig = pose_points_to_rig(rig_true, pair, olat[oi], olon[oi], dz)
    uv, status = rig_to_pixel(cam, p_rig)
    rng = np.hypot(p_rig[:, 0] - cam.t_rig_m[0], p_rig[:, 1] - cam.t_rig_m[1])
    ok = (status == st.OK) & (rng <= max_range_m)
    ok[ok] = ~on_car_mask(cam, uv[ok])
    if sc.terrain is not None and not sc.terrain.is_flat:
        ok[ok] = ~_hidden_by_terrain(sc, cam, pose, fi[ok], oe[oi[ok]], on_[oi[ok]], dz[ok] + pose.z_m[fi[ok]])
    ids = np.array([o.object_id for o in objs])
    df = pd.DataFrame({
        "object_id": ids[oi[ok]], "camera": camera, "frame": fi[ok].astype(np.int64),
        "t_us": t_us[fi[ok]], "u": uv[ok, 0], "v": uv[ok, 1], "distance_m": rng[ok],
    })
    return df.sort_values(["frame", "object_id"], kind="stable").reset_index(drop=True)


def _hidden_by_terrain(sc: Scenario, cam, pose, fi, oe, on_, oz, margin_m: float = 0.01) -> np.ndarray:
    """True where the line of sight from the camera (at pose index fi) to the base (oe, on_, oz; local ENU)
    passes below the terrain (a ditch's near edge, a crest): nobody could click that base."""
    p, r = pose.pitch_deg[fi], pose.roll_deg[fi]
    t = np.asarray(cam.t_rig_m, float)
    lx, ly, lz = rig_to_level(t[0], t[1], t[2], p, r)
    ce, cn = level_to_enu(lx, ly, pose.local_heading_deg[fi])
    ce, cn, cz = pose.e_m[fi] + ce, pose.n_m[fi] + cn, pose.z_m[fi] + lz
    f = np.linspace(0.02, 0.95, 40)[None, :]
    se, sn = ce[:, None] + f * (oe - ce)[:, None], cn[:, None] + f * (on_ - cn)[:, None]
    sz = cz[:, None] + f * (oz - cz)[:, None]
    return (sz < sc.terrain.z_at_en(se, sn) - margin_m).any(axis=1)


def add_click_noise(clicks: pd.DataFrame, sigma_px: float, seed: int = 0) -> pd.DataFrame:
    """A copy of `clicks` with Gaussian noise (1 sigma per axis, px) added to u and v (deterministic)."""
    out = clicks.copy()
    if sigma_px > 0 and len(out):
        rng = random_stream(seed, "clicks")
        out["u"] = out["u"].to_numpy(float) + rng.normal(0.0, sigma_px, len(out))
        out["v"] = out["v"].to_numpy(float) + rng.normal(0.0, sigma_px, len(out))
    return out
