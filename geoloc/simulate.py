"""Drive simulator: scenarios with known truth, rendered through a real DriveWorks rig, written as recordings.

`simulate(scenario, out_dir, seed=0, camera="C3_tricam120", knobs=Knobs(), render=True) -> SimSummary` writes
a complete recording folder (see docs/recording-format.md and docs/simulator.md):

    rig.json            byte-for-byte copy of the NAPLab rig (the NOMINAL calibration)
    track.csv           5 Hz GNSS fixes of the rig's GNSS sensor, with noise, stamped late by the GNSS latency
    cameras/<name>/     frames.csv + JPEG frames (1920x1208, 30 fps) rendered through the TRUE camera
    truth.csv           object_id, kind (marker|sign), e_utm33, n_utm33, h (EPSG:25833, ellipsoidal height)
    clicks_truth.csv    object_id, camera, frame, t_us, u, v, distance_m: the exact pixel of each object's base
                        in every frame where it is inside the image, off the car mask, in front and <= 40 m
    nvdb/               a simulated NVDB cache (V4 pages, query.json, signs.csv, truth_labels.csv)
    recording.json      scenario, seed, knobs, cameras, truth latency and calibration offsets, runs, description

The folder is built in a temporary folder beside `out_dir` and renamed into place at the end.

Truth versus what the recording says
------------------------------------
The world is a flat plane (a local ENU frame anchored at `ANCHOR_LAT, ANCHOR_LON`, near NTNU Trondheim, at
ellipsoidal height `GROUND_H_M`); the vehicle drives on it without pitch or roll. The TRUE camera used for the
frames and for `clicks_truth.csv` is the rig's nominal camera perturbed by the calibration knobs
(`RigCamera.with_extrinsics_offset(d_pitch_deg=calib_pitch_deg, d_yaw_deg=calib_yaw_deg,
d_t_m=(0, 0, cam_height_m))`), while `rig.json` keeps the nominal calibration: locating with the recording's rig
shows the calibration error, as it would on a real car. Likewise `track.csv` holds noisy, late-stamped fixes
(a fix measured at true time t is stamped t + latency) while the clicks come from the true pose at the exact
frame time. Click noise is not in the file: `add_click_noise` applies it (the benchmark does).

Pixels of objects come from `geoloc.project.pose_points_to_rig` and `geoloc.ground.rig_to_pixel` (the forward
model of `geoloc.locate`), evaluated at the true antenna pose: latitude, longitude and the heading from true
north at the vehicle.

Scenarios (`SCENARIOS`, see docs/simulator.md): stationary, approach, urban, highway, demo.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
import zlib
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, fields
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pandas as pd

from geoloc import geodesy
from geoloc import status as st
from geoloc.errors import InputError
from geoloc.ground import on_car_mask, rig_to_pixel
from geoloc.io import atomic_write_bytes, atomic_write_text, write_csv_atomic
from geoloc.project import pose_points_to_rig
from geoloc.rig import load_rig
from geoloc.track import Track, write_track
from geoloc.world import level_to_enu

__all__ = [
    "ANCHOR_LAT", "ANCHOR_LON", "FRONT_CAMERAS", "Knobs", "SCENARIOS", "SimSummary", "Scenario",
    "add_click_noise", "default_rig_path", "simulate", "true_rig", "scenario_names",
]

ANCHOR_LAT, ANCHOR_LON = 63.43, 10.40  # the local ENU frame's origin (NTNU Gloshaugen, Trondheim)
GROUND_H_M = 90.0  # ellipsoidal height of the (flat) ground; roughly 50 m above sea level + 40 m geoid
GEOID_N_M = 39.7  # stand-in geoid separation for NVDB's NN2000 heights (no geoid model is used)
FRAME_RATE_HZ = 30.0
IMAGE_SIZE = (1920, 1208)
MAX_CLICK_RANGE_M = 40.0
FRONT_CAMERAS = ("C1_front60Single", "C2_tricam60", "C3_tricam120")
DEFAULT_CAMERA = "C3_tricam120"
T0_US = 1_714_640_400_000_000  # 2024-05-02 09:00 UTC: frame times are host microseconds, as in DriveWorks
RIG_FILE = "naplab_ntnu_kia_niro_8cam_rig.json"
JPEG_QUALITY = 85


def default_rig_path() -> Path:
    """The NAPLab rig in ../shared/reference/rigs (read in place), or $GEOLOC_SIM_RIG."""
    env = os.environ.get("GEOLOC_SIM_RIG")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "shared" / "reference" / "rigs" / RIG_FILE


# ------------------------------------------------------------------------------------------------- knobs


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
    }

    @classmethod
    def zero(cls) -> Knobs:
        """Every error knob at zero (5 Hz GNSS kept): locating clicks_truth then recovers the truth."""
        return cls(gnss_sigma_m=0.0, gnss_latency_ms=0.0, heading_sigma_deg=0.0, calib_pitch_deg=0.0,
                   calib_yaw_deg=0.0, cam_height_m=0.0, click_sigma_px=0.0)

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}



def _rng(seed: int, purpose: str) -> np.random.Generator:
    """An independent random stream per purpose, so adding one use never changes the others."""
    return np.random.default_rng([int(seed), zlib.crc32(purpose.encode())])


# ------------------------------------------------------------------------------------------ road geometry


_GL_X, _GL_W = np.polynomial.legendre.leggauss(24)  # Gauss-Legendre nodes for clothoid positions


class Path2D:
    """A smooth plane curve in the local ENU plane: straight lines, circular arcs and clothoids.

    Built from a start point, a start heading (deg clockwise from north) and segments `(length_m, k0, k1)`:
    the curvature (1/radius, positive turning LEFT) changes linearly from k0 to k1 along the segment (k0 == k1:
    a line or an arc). `at(s)` gives position and heading at arc length s, vectorised: exact for lines and arcs,
    24-point Gauss-Legendre for clothoids (error far below a micrometre). Curvature is continuous where the
    `build` spec uses `turn` (clothoid in, arc, clothoid out), as on real roads: a sudden curvature jump makes
    the yaw rate jump, which no 5 Hz track interpolation can follow.
    """

    def __init__(self, e0: float, n0: float, heading0_deg: float, segments, closed: bool = False):
        self.segments = [(float(seg[0]), float(seg[1]), float(seg[-1])) for seg in segments]
        self.e0, self.n0, self.heading0_deg = float(e0), float(n0), float(heading0_deg)
        self.closed = closed
        starts = []
        s, e, n, h = 0.0, self.e0, self.n0, math.radians(self.heading0_deg)
        for L, k0, k1 in self.segments:
            starts.append((s, e, n, h, k0, (k1 - k0) / L if L > 0 else 0.0))
            e, n, h = (float(np.ravel(x)[0]) for x in self._advance(e, n, h, k0, (k1 - k0) / L if L > 0
                                                                       else 0.0, np.array([L])))
            s += L
        self._starts = np.array(starts, float).reshape(-1, 6)
        self.length = s
        self.end = (e, n, math.degrees(h))

    @classmethod
    def build(cls, e0, n0, heading0_deg, spec, closed=False) -> Path2D:
        """`spec` items: ("line", length_m); ("arc", radius_m, angle_deg) (positive angle = left);
        ("turn", radius_m, angle_deg, transition_m): clothoid from straight to the radius over transition_m,
        the arc, and a clothoid back to straight, turning `angle_deg` in all."""
        segs = []
        for item in spec:
            if item[0] == "line":
                segs.append((item[1], 0.0, 0.0))
            elif item[0] == "arc":
                r, ang = item[1], item[2]
                k = math.copysign(1.0 / r, ang)
                segs.append((abs(math.radians(ang)) * r, k, k))
            elif item[0] == "turn":
                r, ang, lt = item[1], item[2], item[3]
                k = math.copysign(1.0 / r, ang)
                arc_angle = abs(math.radians(ang)) - lt / r  # each clothoid turns k*lt/2
                if arc_angle < 0:
                    raise ValueError(f"{item}: transitions longer than the turn")
                segs += [(lt, 0.0, k), (arc_angle * r, k, k), (lt, k, 0.0)]
            else:
                raise ValueError(f"unknown path item {item}")
        return cls(e0, n0, heading0_deg, segs, closed)

    @staticmethod
    def _advance(e, n, h, k, dk, ds):
        """Position and heading after ds along a segment starting at (e, n, h) with curvature k + dk*s."""
        ds = np.asarray(ds, float)
        h1 = h - (k * ds + 0.5 * dk * ds * ds)
        e = np.asarray(e, float)
        n = np.asarray(n, float)
        h = np.asarray(h, float)
        k = np.asarray(k, float)
        dk = np.asarray(dk, float)
        straight = (np.abs(k) < 1e-12) & (np.abs(dk) < 1e-15)
        arc = ~straight & (np.abs(dk) < 1e-15)
        ksafe = np.where(arc, k, 1.0)
        e1 = np.where(straight, e + ds * np.sin(h), e + (np.cos(h1) - np.cos(h)) / ksafe)
        n1 = np.where(straight, n + ds * np.cos(h), n + (np.sin(h) - np.sin(h1)) / ksafe)
        clo = ~straight & ~arc
        if np.any(clo):
            tau = 0.5 * ds[..., None] * (_GL_X + 1.0)  # (N, 24)
            hh = h[..., None] - (k[..., None] * tau + 0.5 * dk[..., None] * tau * tau)
            w = 0.5 * ds[..., None] * _GL_W
            ec = e + np.sum(w * np.sin(hh), axis=-1)
            nc = n + np.sum(w * np.cos(hh), axis=-1)
            e1 = np.where(clo, ec, e1)
            n1 = np.where(clo, nc, n1)
        return e1, n1, h1

    def at(self, s):
        """(e, n, heading_deg) at arc length(s) s (clipped to the path, wrapped on a closed path)."""
        s = np.atleast_1d(np.asarray(s, float))
        if self.closed:
            s = np.mod(s, self.length)
        s = np.clip(s, 0.0, self.length)
        i = np.clip(np.searchsorted(self._starts[:, 0], s, side="right") - 1, 0, len(self._starts) - 1)
        s0, e, n, h, k, dk = (self._starts[i, j] for j in range(6))
        e1, n1, h1 = self._advance(e, n, h, k, dk, s - s0)
        return e1, n1, np.degrees(h1) % 360.0

    def curvature(self, s):
        s = np.atleast_1d(np.asarray(s, float))
        if self.closed:
            s = np.mod(s, self.length)
        i = np.clip(np.searchsorted(self._starts[:, 0], s, side="right") - 1, 0, len(self._starts) - 1)
        return self._starts[i, 4] + self._starts[i, 5] * (s - self._starts[i, 0])

    def point(self, s: float, lateral_m: float = 0.0):
        """(e, n, heading_deg) of the point `lateral_m` to the left of arc length s."""
        e, n, h = self.at(s)
        hr = math.radians(float(h[0]))
        return float(e[0]) - lateral_m * math.cos(hr), float(n[0]) + lateral_m * math.sin(hr), float(h[0])

    def offset(self, d: float) -> OffsetPath:
        """The parallel curve `d` metres to the left, parametrised by THIS path's arc length."""
        return OffsetPath(self, d)

    def _s_grid(self, s0, s1, step):
        return np.linspace(s0, s1, max(2, int(math.ceil(abs(s1 - s0) / step)) + 1))

    def sample(self, step: float) -> np.ndarray:
        """(N, 3): e, n, s every `step` metres of arc length (both ends included)."""
        return self.sample_range(0.0, self.length, step)

    def sample_range(self, s0: float, s1: float, step: float) -> np.ndarray:
        s = self._s_grid(s0, s1, step)
        e, n, _ = self.at(s)
        return np.stack([e, n, s], axis=1)

    def nearest_s(self, e: float, n: float, step: float = 0.05) -> float:
        p = self.sample(step)
        return float(p[np.argmin((p[:, 0] - e) ** 2 + (p[:, 1] - n) ** 2), 2])


class OffsetPath:
    """The curve `d` metres to the left of a `Path2D`, parametrised by the base path's arc length s (so its
    own arc length differs by the factor 1 - k d in bends). Used to draw roads, lines and kerbs."""

    def __init__(self, base: Path2D, d: float):
        self.base = base
        self.d = float(d)
        self.closed = base.closed
        self.length = base.length

    def at(self, s):
        e, n, h = self.base.at(s)
        hr = np.radians(h)
        return e - self.d * np.cos(hr), n + self.d * np.sin(hr), h

    def point(self, s: float, lateral_m: float = 0.0):
        return self.base.point(s, self.d + lateral_m)

    def offset(self, d: float) -> OffsetPath:
        return OffsetPath(self.base, self.d + d)

    def sample(self, step: float) -> np.ndarray:
        return self.sample_range(0.0, self.length, step)

    def sample_range(self, s0: float, s1: float, step: float) -> np.ndarray:
        s = self.base._s_grid(s0, s1, step)
        e, n, _ = self.at(s)
        return np.stack([e, n, s], axis=1)

    def nearest_s(self, e: float, n: float, step: float = 0.05) -> float:
        p = self.sample(step)
        return float(p[np.argmin((p[:, 0] - e) ** 2 + (p[:, 1] - n) ** 2), 2])


@dataclass
class Road:
    path: Path2D  # the centre line
    width_m: float = 6.5
    style: str = "urban"  # urban: kerbs and pavements; highway: gravel shoulders
    centre_line: str = "dashed_yellow"  # dashed_yellow | solid_yellow | dashed_white | none
    edge_lines: bool = True
    line_width_m: float = 0.10
    dash_length_m: float = 3.0
    dash_period_m: float = 12.0
    crossings: list = field(default_factory=list)  # zebra crossings: (s_m, length_m along the road)

    @property
    def closed(self) -> bool:
        return self.path.closed

    def centerline(self, step: float) -> np.ndarray:
        return self.path.sample(step)


@dataclass
class Area:
    """A paved area (parking lot): polygon (N, 2) in ENU and white lines (list of (M, 2) polylines)."""

    polygon_en: np.ndarray
    lines: list = field(default_factory=list)


@dataclass
class SimObject:
    object_id: str
    kind: str  # "sign" | "marker"
    e: float
    n: float
    code: str = ""  # NVDB sign code (signs)
    face_heading_deg: float = 0.0  # where the plate's face points (clockwise from north)
    plate_center_h_m: float = 2.0
    plate_size_m: float = 0.6
    pole_radius_m: float = 0.03


@dataclass
class World:
    roads: list
    areas: list
    objects: list


# ------------------------------------------------------------------------------------------------ driving


class SpeedProfile:
    """Speed along the path as phases of constant acceleration, starting at `v0_mps` at time 0.

    Phases: ("hold", seconds) keep the speed; ("ramp", seconds, v_end) change it linearly over a time;
    ("ramp_d", metres, v_end) change it linearly over a distance; ("to_s", s_m, v_end) change it linearly so
    that v_end is reached at arc length s_m; ("hold_to", s_m) keep the speed until arc length s_m.
    """

    def __init__(self, v0_mps: float, phases):
        t, s, v = 0.0, 0.0, float(v0_mps)
        rows = []
        for ph in phases:
            kind = ph[0]
            if kind == "hold":
                dur, v1 = float(ph[1]), v
            elif kind == "ramp":
                dur, v1 = float(ph[1]), float(ph[2])
            elif kind in ("ramp_d", "to_s"):
                dist = float(ph[1]) if kind == "ramp_d" else float(ph[1]) - s
                v1 = float(ph[2])
                if dist <= 0 or v + v1 <= 0:
                    raise ValueError(f"phase {ph}: no distance to cover")
                dur = 2 * dist / (v + v1)
            elif kind == "hold_to":
                dist = float(ph[1]) - s
                if dist < 0 or v <= 0:
                    raise ValueError(f"phase {ph}: cannot hold to a point behind or while stopped")
                dur, v1 = dist / v, v
            else:
                raise ValueError(f"unknown phase {ph}")
            a = (v1 - v) / dur if dur > 0 else 0.0
            rows.append((t, s, v, a))
            s += v * dur + 0.5 * a * dur * dur
            t += dur
            v = v1
        rows.append((t, s, v, 0.0))
        self._rows = np.array(rows, float)
        self.duration_s = t
        self.distance_m = s

    def at(self, t_s):
        """(s, v, a) at time(s) t (seconds from the start; held constant after the last phase)."""
        t_s = np.asarray(t_s, float)
        r = self._rows
        i = np.clip(np.searchsorted(r[:, 0], t_s, side="right") - 1, 0, len(r) - 1)
        tau = t_s - r[i, 0]
        a = r[i, 3]
        before = t_s < 0
        tau = np.where(before, 0.0, tau)
        return r[i, 1] + r[i, 2] * tau + 0.5 * a * tau * tau, r[i, 2] + a * tau, a


@dataclass
class Run:
    """A named part of a drive (for the benchmark's error-vs-speed tables)."""

    name: str
    t_start_s: float
    t_end_s: float
    description: str
    objects: list = field(default_factory=list)  # object ids this run is about ([] = all)
    speed_kmh: str = ""


@dataclass
class Scenario:
    name: str
    description: str
    mirrors: str
    world: World
    path: Path2D  # the path of the rig origin (rear-axle midpoint)
    profile: SpeedProfile
    cameras: list  # cameras to render (and to compute clicks for)
    lead_s: float = 0.0  # frames start this long after the drive starts (GNSS fixes start at 0)
    tail_s: float = 0.0
    runs: list = field(default_factory=list)
    nvdb: dict | None = None  # how many displaced / centre-line / missing / extra signs to simulate
    frame_step: int = 1  # default frame decimation for rendering (1 = every 30 fps frame)

    @property
    def duration_s(self) -> float:
        return self.profile.duration_s

    def pose_enu(self, t_s):
        """Rig origin (e, n), heading (deg, local plane) and speed at drive time(s) t_s."""
        s, v, _ = self.profile.at(t_s)
        e, n, h = self.path.at(s)
        return e, n, h, v


def _kmh(v):
    return v / 3.6


# ------------------------------------------------------------------------------------------------- scenarios

FRONT_REF_X_M = 1.83  # the front cameras' mean position along the rig x axis (for "distance to the target")


def _sign(oid, path, s, lateral, code, facing="oncoming", size=0.6, center_h=2.0):
    """A sign pole at arc length s, `lateral` metres left of the path, its face towards the oncoming traffic of
    the direction of travel (`facing="oncoming"`) or of the opposite direction ("other")."""
    e, n, h = path.point(s, lateral)
    face = (h + 180.0) % 360.0 if facing == "oncoming" else h
    return SimObject(oid, "sign", e, n, code, face, center_h, size)


def _marker(oid, path, s, lateral):
    e, n, _ = path.point(s, lateral)
    return SimObject(oid, "marker", e, n)


def _parking_area(path: Path2D, s0, s1, half_width, bay_side_m=None):
    """A rectangle along a straight path from s0 to s1, +- half_width, with parking bays along both sides."""
    corners = [path.point(s0, half_width), path.point(s1, half_width), path.point(s1, -half_width),
               path.point(s0, -half_width)]
    poly = np.array([[c[0], c[1]] for c in corners])
    lines = []
    depth = 5.0
    for side in (1, -1):
        edge = half_width - depth
        for s in np.arange(s0 + 3.0, s1 - 2.0, 2.6):
            a = path.point(s, side * half_width)
            b = path.point(s, side * edge)
            lines.append(np.array([[a[0], a[1]], [b[0], b[1]]]))
        a, b = path.point(s0 + 3.0, side * edge), path.point(s1 - 3.0, side * edge)
        lines.append(np.array([[a[0], a[1]], [b[0], b[1]]]))
    return Area(poly, lines)


def stationary(camera: str = DEFAULT_CAMERA) -> Scenario:
    """Vehicle parked; orange markers 9.004, 11.78 and 19.3 m ahead of the front cameras; all three front
    cameras. Mirrors the paper's Table 1."""
    heading = 72.0
    path = Path2D.build(0.0, 0.0, heading, [("line", 80.0)])
    dists = [(9.004, 0.6), (11.78, -0.6), (19.3, 0.0)]
    objs = [_marker(f"M{i + 1:02d}", path, 10.0 + FRONT_REF_X_M + d, lat) for i, (d, lat) in enumerate(dists)]
    area = _parking_area(path, -8.0, 60.0, 16.0)
    world = World([], [area], objs)
    prof = SpeedProfile(0.0, [("hold", 4.2)])
    start = Path2D.build(*path.point(10.0)[:2], heading, [("line", 1.0)])
    return Scenario(
        "stationary", "Parked vehicle, three orange control markers ahead at 9.004, 11.78 and 19.3 m "
        "(horizontal distance from the front cameras along the vehicle axis; M01 0.6 m left, M02 0.6 m right, "
        "M03 on the axis); 3 s of frames from each front camera.",
        "Table 1 (stationary vehicle, three front cameras, three distances)",
        world, start, prof, list(FRONT_CAMERAS), lead_s=0.6, tail_s=0.6,
        runs=[Run("stationary", 0.6, 3.6, "parked", ["M01", "M02", "M03"], "0")],
        nvdb=None,
    )


def approach(camera: str = DEFAULT_CAMERA) -> Scenario:
    """One drive across a parking lot with three markers 1.2 m right of the path: accelerate from rest towards
    M01 (15 m ahead) and stop 6 m before it; then pass M01 and approach M02 at 7 -> 11 km/h (accelerating between
    15 and 6 m), then M03 at 12 -> 20 km/h, and brake to a stop."""
    heading = 163.0
    path = Path2D.build(0.0, 0.0, heading, [("line", 150.0)])
    x = FRONT_REF_X_M
    lat = -1.2
    s_m1 = x + 15.0  # the car starts at arc length 0 of the path
    stop_a = s_m1 - x - 6.0
    s_m2 = stop_a + 3.0 + 10.0 + x + 15.0
    s_m3 = s_m2 - x - 6.0 + 6.0 + 14.0 + x + 15.0
    phases = [
        ("hold", 2.0),
        ("ramp_d", 4.5, 3.0),  # accelerate from rest ...
        ("to_s", stop_a, 0.0),  # ... and stop 6 m before M01
        ("hold", 2.0),
        ("ramp_d", 3.0, _kmh(7.0)),
        ("hold_to", s_m2 - x - 15.0),
        ("to_s", s_m2 - x - 6.0, _kmh(11.0)),  # 7 -> 11 km/h between 15 and 6 m before M02
        ("ramp_d", 6.0, _kmh(12.0)),
        ("hold_to", s_m3 - x - 15.0),
        ("to_s", s_m3 - x - 6.0, _kmh(20.0)),  # 12 -> 20 km/h between 15 and 6 m before M03
        ("ramp_d", 14.0, 0.0),
        ("hold", 1.0),
    ]
    prof = SpeedProfile(0.0, phases)
    objs = [_marker("M01", path, s_m1, lat), _marker("M02", path, s_m2, lat), _marker("M03", path, s_m3, lat)]
    area = _parking_area(path, -12.0, s_m3 + 30.0, 13.0)
    world = World([], [area], objs)
    # run windows from the profile: times when each marker is 15..6 m ahead (along track from the cameras)
    runs = []
    ts = np.arange(0, prof.duration_s, 0.01)
    s_car = prof.at(ts)[0]
    for oid, s_m, label, kmh in (("M01", s_m1, "accelerate from rest, stop at 6 m", "0-11"),
                                 ("M02", s_m2, "7-11 km/h", "7-11"), ("M03", s_m3, "12-20 km/h", "12-20")):
        ahead = s_m - (s_car + x)
        sel = np.flatnonzero((ahead <= 15.0) & (ahead >= 6.0 - 1e-6))
        runs.append(Run(f"approach {label}", float(ts[sel[0]]), float(ts[sel[-1]]),
                        f"{oid} from 15 m to 6 m ahead", [oid], kmh))
    return Scenario(
        "approach", "A parking-lot drive past three orange markers (1.2 m right of the path): from rest "
        "accelerate towards M01 and stop 6 m before it; then approach M02 accelerating 7 -> 11 km/h and M03 "
        "12 -> 20 km/h (between 15 and 6 m before each), then brake to a stop. All three front cameras.",
        "Fig. 'error vs distance' (moving towards the target) and 'error vs speed' (7-11, 12-20 km/h)",
        world, path, prof, list(FRONT_CAMERAS), lead_s=1.0, tail_s=0.6, runs=runs, nvdb=None,
    )


def urban(camera: str = DEFAULT_CAMERA) -> Scenario:
    """A 514 m campus loop (two-lane street, kerbs, pavements) with 13 signs, driven once at 15-30 km/h."""
    lane = -1.6  # the car drives 1.6 m right of the centre line; corners: 15 m radius at the centre line
    turn = ("turn", 15.0 - lane, 90, 8.0)
    spec = [("line", 150.0), turn, ("line", 60.0), turn, ("line", 150.0), turn, ("line", 60.0), turn]
    car = Path2D.build(-80.0, -41.6, 90.0, spec, closed=True)  # east first, anticlockwise
    centre = car.offset(-lane)
    road = Road(centre, width_m=6.5, style="urban", crossings=[(60.0, 3.0), (330.0, 3.0)])
    w = 3.25 + 0.9
    signs = [
        ("S01", 30.0, -w, "362.50", "oncoming"),
        ("S02", 56.0, -w, "516", "oncoming"),
        ("S03", 64.0, w, "516", "other"),
        ("S04", 110.0, -w, "142", "oncoming"),
        ("S05", 150.0 + 0.3 * 23.6, -w - 0.8, "202", "oncoming"),
        ("S06", 190.0, w, "372", "other"),
        ("S07", 230.0, -w, "302", "other"),
        ("S08", 262.0, -w, "362.50", "oncoming"),
        ("S09", 326.0, -w, "516", "oncoming"),
        ("S10", 334.0, w, "516", "other"),
        ("S11", 400.0, -w, "372", "oncoming"),
        ("S12", 445.0, w, "142", "other"),
        ("S13", 490.0, -w, "202", "oncoming"),
    ]
    objs = [_sign(oid, centre, s, lat, code, facing) for oid, s, lat, code, facing in signs]
    world = World([road], [], objs)
    v_str, v_crn = _kmh(30.0), _kmh(15.0)
    # straights and 90-degree corners along the car's own path: slow to 15 km/h over the 20 m before each
    # corner, hold it through the corner, speed up over the 18 m after it; after one lap, stop
    ends = np.cumsum([seg[0] for seg in car.segments])
    starts = ends - [seg[0] for seg in car.segments]
    curved = np.array([seg[1] != 0 or seg[2] != 0 for seg in car.segments])
    corners = [(starts[i], ends[i + 2]) for i in range(len(curved)) if curved[i] and (i == 0 or not curved[i - 1])]
    phases = [("hold", 1.0), ("ramp_d", 20.0, v_str)]
    for k, (corner_start, corner_end) in enumerate(corners):
        phases += [("hold_to", corner_start - 20.0), ("to_s", corner_start, v_crn), ("hold_to", corner_end)]
        if k + 1 < len(corners):
            phases.append(("ramp_d", 18.0, v_str))
    phases += [("ramp_d", 18.0, _kmh(20.0)), ("ramp_d", 12.0, 0.0), ("hold", 1.0)]
    prof = SpeedProfile(0.0, phases)
    return Scenario(
        "urban", "A 514 m two-lane campus loop (kerbs, pavements, two zebra crossings) with 13 signs on both "
        "sides, driven once anticlockwise at 30 km/h on the straights and 15 km/h through the four corners.",
        "the urban drive around the NTNU campus (13 signs, Camera 3)",
        world, car, prof, [camera], lead_s=1.0, tail_s=1.0,
        runs=[Run("urban", 1.0, prof.duration_s - 1.0, "one lap", [], "15-30")],
        nvdb={"displaced": 3, "centreline": 2, "missing": 1, "extra": 1},
    )


def highway(camera: str = DEFAULT_CAMERA) -> Scenario:
    """An oval two-lane highway (two 200 m straights, two 90 m radius bends) with 16 signs, driven three laps at
    35, 45 and 60 km/h (the speed changes in the first 60 m of a lap)."""
    lane = -1.9  # bends: 90 m radius at the centre line, 40 m clothoid transitions
    turn = ("turn", 90.0 - lane, 180, 40.0)
    car = Path2D.build(0.0, -1.9, 20.0, [("line", 200.0), turn, ("line", 200.0), turn], closed=True)
    centre = car.offset(-lane)
    road = Road(centre, width_m=8.5, style="highway", centre_line="dashed_yellow", dash_length_m=4.0,
                dash_period_m=12.0)
    w = 4.25 + 1.6
    L = centre.length
    placements = np.linspace(25.0, L - 40.0, 16)
    codes = ["362.50", "202", "302", "142", "372", "362.50", "516", "202", "362.50", "142", "302", "372",
             "362.50", "202", "142", "302"]
    objs = []
    for i, (s, code) in enumerate(zip(placements, codes, strict=True)):
        left = i in (3, 9, 13)
        objs.append(_sign(f"S{i + 1:02d}", centre, float(s), w if left else -w, code,
                          "other" if left else "oncoming", size=0.8, center_h=2.2))
    world = World([road], [], objs)
    Lcar = car.length
    speeds = [_kmh(35.0), _kmh(45.0), _kmh(60.0)]
    phases = [("hold_to", Lcar)]
    phases += [("ramp_d", 60.0, speeds[1]), ("hold_to", 2 * Lcar)]
    phases += [("ramp_d", 60.0, speeds[2]), ("hold_to", 3 * Lcar)]
    prof = SpeedProfile(speeds[0], phases)
    runs = []
    t_lap = [0.0]
    ts = np.arange(0, prof.duration_s, 0.01)
    s_car = prof.at(ts)[0]
    for k in (1, 2):
        t_lap.append(float(ts[np.searchsorted(s_car, k * Lcar)]))
    t_lap.append(prof.duration_s)
    for k, kmh in enumerate((35, 45, 60)):
        runs.append(Run(f"highway {kmh} km/h", t_lap[k] + 0.5, t_lap[k + 1] - 0.5, f"lap {k + 1} at {kmh} km/h",
                        [], str(kmh)))
    return Scenario(
        "highway", "An oval two-lane road (two 200 m straights joined by 90 m radius bends, 8.5 m wide, gravel "
        "shoulders) with 16 signs (13 on the right, 3 on the left facing the other way), three laps at 35, 45 "
        "and 60 km/h (speed changes in the first 60 m of laps 2 and 3).",
        "the EV14 highway drive (16 signs at 35 and 45 km/h; 60 km/h is the issue's target)",
        world, car, prof, [camera], lead_s=0.6, tail_s=0.6, runs=runs,
        nvdb={"displaced": 3, "centreline": 3, "missing": 1, "extra": 1},
    )


def demo(camera: str = DEFAULT_CAMERA) -> Scenario:
    """A 20 s drive down a street with a left bend, a zebra crossing, 5 signs and 3 markers."""
    lane = -1.6
    spec = [("line", 55.0), ("turn", 70.0 - lane, 45, 15.0), ("line", 90.0)]
    car = Path2D.build(-30.0, -61.6, 15.0, spec)
    centre = car.offset(-lane)
    road = Road(centre, width_m=6.5, style="urban", crossings=[(118.0, 3.0)])
    w = 3.25 + 0.9
    objs = [
        _sign("S01", centre, 28.0, -w, "362.50"),
        _sign("S02", centre, 70.0, -w, "142"),
        _sign("S03", centre, 114.0, -w, "516"),
        _sign("S04", centre, 122.0, w, "516", "other"),
        _sign("S05", centre, 160.0, -w, "202"),
        _marker("M01", centre, 45.0, -3.25 - 0.5),
        _marker("M02", centre, 96.0, -3.25 - 0.6),
        _marker("M03", centre, 140.0, -3.25 - 0.4),
    ]
    world = World([road], [], objs)
    prof = SpeedProfile(6.0, [("ramp_d", 30.0, 10.0), ("hold_to", 80.0), ("to_s", 112.0, 3.6),
                              ("ramp_d", 30.0, 9.0), ("hold_to", 178.0)])
    return Scenario(
        "demo", "A short street drive (about 20 s, C3 by default): a 45 degree left bend, a zebra crossing where "
        "the car slows to 13 km/h, 5 signs and 3 orange control markers.",
        "nothing in the paper: the web app's demo drive",
        world, car, prof, [camera], lead_s=0.6, tail_s=0.6,
        runs=[Run("demo", 0.6, prof.duration_s - 0.6, "street drive", [], "13-32")],
        nvdb={"displaced": 1, "centreline": 1, "missing": 1, "extra": 1},
    )


SCENARIOS = {"stationary": stationary, "approach": approach, "urban": urban, "highway": highway, "demo": demo}


def scenario_names() -> list[str]:
    return list(SCENARIOS)


def get_scenario(name: str, camera: str = DEFAULT_CAMERA) -> Scenario:
    if name not in SCENARIOS:
        raise InputError(f"unknown scenario {name!r} (known: {', '.join(SCENARIOS)})", where="scenario")
    return SCENARIOS[name](camera)


# ----------------------------------------------------------------------------------------- truth + track


def true_rig(rig, knobs: Knobs):
    """The rig as it really is: every camera perturbed by the calibration knobs (pitch, yaw, height)."""
    from dataclasses import replace

    cams = {name: cam.with_extrinsics_offset(d_pitch_deg=knobs.calib_pitch_deg, d_yaw_deg=knobs.calib_yaw_deg,
                                             d_t_m=(0.0, 0.0, knobs.cam_height_m))
            for name, cam in rig.cameras.items()}
    return replace(rig, cameras=cams)


def _geo_pose(e, n, heading_deg, lever_rig):
    """Local-plane rig pose -> the GNSS antenna's (lat, lon, true heading) arrays."""
    e = np.atleast_1d(np.asarray(e, float))
    n = np.atleast_1d(np.asarray(n, float))
    h = np.atleast_1d(np.asarray(heading_deg, float))
    le, ln = level_to_enu(lever_rig[0], lever_rig[1], h)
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


def make_track(sc: Scenario, rig, knobs: Knobs, seed: int) -> Track:
    """The GNSS track the recording holds: fixes at the GNSS rate over the whole drive, noise added, stamped
    `gnss_latency_ms` late."""
    dt = 1.0 / knobs.gnss_rate_hz
    tm = np.arange(0.0, sc.duration_s + 1e-9, dt)
    e, n, h, v = sc.pose_enu(tm)
    lever = np.asarray(rig.gnss_lever_arm_rig_m, float)
    lat, lon, hdg = _geo_pose(e, n, h, lever)
    rng = _rng(seed, "gnss")
    pos = _gauss_markov(rng, len(tm), dt, knobs.gnss_corr_s, knobs.gnss_sigma_m, 3)
    hn = _gauss_markov(rng, len(tm), dt, knobs.gnss_corr_s, knobs.heading_sigma_deg, 1)[:, 0]
    lat, lon = geodesy.destination_local(lat, lon, pos[:, 0], pos[:, 1])
    t_us = T0_US + np.round(tm * 1e6).astype(np.int64) + int(round(knobs.gnss_latency_ms * 1000.0))
    height = GROUND_H_M + lever[2] + 2.0 * pos[:, 2]
    sigma = np.full(len(tm), max(knobs.gnss_sigma_m, 0.01))
    return Track.from_arrays(t_us, lat, lon, heading_deg=(hdg + hn) % 360.0, height_m=height,
                             speed_mps=np.abs(v), sigma_m=sigma, source="track.csv")


def frame_times(sc: Scenario, frame_step: int = 1) -> np.ndarray:
    """Frame times (µs) at 30 fps / frame_step between lead_s and duration - tail_s."""
    t0 = sc.lead_s
    t1 = sc.duration_s - sc.tail_s
    k = np.arange(0, int(math.floor((t1 - t0) * FRAME_RATE_HZ)) + 1, max(1, int(frame_step)))
    return T0_US + np.round((t0 + k / FRAME_RATE_HZ) * 1e6).astype(np.int64)


def object_latlon(world: World):
    e = np.array([o.e for o in world.objects])
    n = np.array([o.n for o in world.objects])
    return geodesy.latlon_from_enu(ANCHOR_LAT, ANCHOR_LON, e, n)


def compute_clicks_truth(sc: Scenario, rig_true, camera: str, t_us: np.ndarray,
                         max_range_m: float = MAX_CLICK_RANGE_M) -> pd.DataFrame:
    """The exact base pixel of every object in every frame (index = position in t_us) where it is visible."""
    cam = rig_true.camera(camera)
    objs = sc.world.objects
    if not objs or len(t_us) == 0:
        return pd.DataFrame(columns=["object_id", "camera", "frame", "t_us", "u", "v", "distance_m"])
    olat, olon = object_latlon(sc.world)
    t_s = (t_us - T0_US) * 1e-6
    e, n, h, _ = sc.pose_enu(t_s)
    lever = np.asarray(rig_true.gnss_lever_arm_rig_m, float)
    plat, plon, phdg = _geo_pose(e, n, h, lever)
    # cheap pre-filter in the local plane: objects within range + 5 m of the camera's rig position
    oe = np.array([o.e for o in objs])
    on_ = np.array([o.n for o in objs])
    near = np.hypot(oe[None, :] - e[:, None], on_[None, :] - n[:, None]) <= max_range_m + 8.0
    fi, oi = np.nonzero(near)
    if fi.size == 0:
        return pd.DataFrame(columns=["object_id", "camera", "frame", "t_us", "u", "v", "distance_m"])
    pose = SimpleNamespace(lat_deg=plat[fi], lon_deg=plon[fi], heading_deg=phdg[fi],
                           pitch_deg=np.zeros(fi.size), roll_deg=np.zeros(fi.size))
    p_rig = pose_points_to_rig(rig_true, pose, olat[oi], olon[oi], 0.0)
    uv, status = rig_to_pixel(cam, p_rig)
    rng = np.hypot(p_rig[:, 0] - cam.t_rig_m[0], p_rig[:, 1] - cam.t_rig_m[1])
    ok = (status == st.OK) & (rng <= max_range_m)
    ok[ok] = ~on_car_mask(cam, uv[ok])
    ids = np.array([o.object_id for o in objs])
    df = pd.DataFrame({
        "object_id": ids[oi[ok]], "camera": camera, "frame": fi[ok].astype(np.int64),
        "t_us": t_us[fi[ok]], "u": uv[ok, 0], "v": uv[ok, 1], "distance_m": rng[ok],
    })
    return df.sort_values(["frame", "object_id"], kind="stable").reset_index(drop=True)


def add_click_noise(clicks: pd.DataFrame, sigma_px: float, seed: int = 0) -> pd.DataFrame:
    """A copy of `clicks` with Gaussian noise (1 sigma per axis, px) added to u and v (deterministic)."""
    out = clicks.copy()
    if sigma_px > 0 and len(out):
        rng = _rng(seed, "clicks")
        out["u"] = out["u"].to_numpy(float) + rng.normal(0.0, sigma_px, len(out))
        out["v"] = out["v"].to_numpy(float) + rng.normal(0.0, sigma_px, len(out))
    return out


def truth_table(world: World) -> pd.DataFrame:
    lat, lon = object_latlon(world)
    e33, n33 = geodesy.utm33_from_latlon(lat, lon)
    return pd.DataFrame({
        "object_id": [o.object_id for o in world.objects], "kind": [o.kind for o in world.objects],
        "e_utm33": e33, "n_utm33": n33, "h": GROUND_H_M,
    })


# ------------------------------------------------------------------------------------------------ NVDB

NVDB_TYPES = (95, 96)
NVDB_SRID = 5973
NVDB_FETCHED_AT = "2024-05-02T08:00:00Z"


def nvdb_set(sc: Scenario, seed: int) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(signs table for nvdb.build_v4_objects, labels) for the scenario's signs.

    Labels (`nvdb/truth_labels.csv`): `ok` (NVDB position within ~0.3 m of the truth), `displaced` (2-15 m off),
    `centreline` (egengeometri false, on the road centre line), `missing` (a real sign NVDB lacks), `extra` (an
    NVDB sign that does not exist on the road).
    """
    spec = sc.nvdb or {}
    signs = [o for o in sc.world.objects if o.kind == "sign"]
    road = sc.world.roads[0] if sc.world.roads else None
    rng = _rng(seed, "nvdb")
    order = list(rng.permutation(len(signs)))
    label = {}
    for kind in ("missing", "displaced", "centreline"):
        for _ in range(int(spec.get(kind, 0))):
            if order:
                label[signs[order.pop(0)].object_id] = kind
    rows, labels = [], []
    base_id = 910_000_000 + (zlib.crc32(sc.name.encode()) % 1000) * 1000
    for i, o in enumerate(signs):
        kind = label.get(o.object_id, "ok")
        pid = base_id + 10 * (i + 1)
        e, n = o.e, o.n
        egen = True
        if kind == "missing":
            labels.append({"object_id": o.object_id, "nvdb_id": "", "label": kind, "offset_m": np.nan,
                           "egengeometri": ""})
            continue
        if kind == "ok":
            de, dn = rng.normal(0.0, 0.12, 2)
        elif kind == "displaced":
            d = rng.uniform(2.0, 15.0)
            a = rng.uniform(0, 2 * np.pi)
            de, dn = d * math.sin(a), d * math.cos(a)
        else:  # centre line
            s = road.path.nearest_s(o.e, o.n)
            ce, cn, _ = road.path.point(s, 0.0)
            de, dn = ce - o.e + rng.normal(0, 0.05), cn - o.n + rng.normal(0, 0.05)
            egen = False
        rows.append((pid, o.code, e + de, n + dn, egen))
        labels.append({"object_id": o.object_id, "nvdb_id": pid, "label": kind,
                       "offset_m": round(math.hypot(de, dn), 3), "egengeometri": egen})
    for k in range(int(spec.get("extra", 0))):
        # an NVDB-only sign on the right verge, half way between two real signs
        s_vals = sorted(road.path.nearest_s(o.e, o.n) for o in signs)
        gaps = np.diff(s_vals)
        j = int(np.argsort(gaps)[-1 - k])
        s = 0.5 * (s_vals[j] + s_vals[j + 1])
        e, n, _ = road.path.point(s, -(road.width_m / 2 + 1.0))
        pid = base_id + 900 + 10 * k
        rows.append((pid, "362.50" if k % 2 == 0 else "372", e, n, True))
        labels.append({"object_id": "", "nvdb_id": pid, "label": "extra", "offset_m": np.nan,
                       "egengeometri": True})
    lat, lon = geodesy.latlon_from_enu(ANCHOR_LAT, ANCHOR_LON, np.array([r[2] for r in rows]),
                                       np.array([r[3] for r in rows]))
    e33, n33 = geodesy.utm33_from_latlon(lat, lon)
    table = pd.DataFrame({
        "nvdb_id": [r[0] for r in rows], "skiltnummer": [r[1] for r in rows], "e_utm33": e33, "n_utm33": n33,
        "h": GROUND_H_M - GEOID_N_M, "egengeometri": [r[4] for r in rows],
        "plate_ids": [str(r[0] + 1) for r in rows],
    })
    return table, pd.DataFrame(labels, columns=["object_id", "nvdb_id", "label", "offset_m", "egengeometri"])


def write_nvdb(folder: Path, table: pd.DataFrame, labels: pd.DataFrame, bbox) -> dict:
    """Write the NVDB set as a `geoloc.nvdb` cache folder: V4 pages per type, query.json, signs.csv."""
    import hashlib

    from geoloc import nvdb

    folder.mkdir(parents=True, exist_ok=True)
    base = nvdb.DEFAULT_BASE_URL + "/vegobjekter/api/v4"
    objs = nvdb.build_v4_objects(table, srid=NVDB_SRID, base_href=base)
    kart = ",".join(f"{v:.3f}" for v in bbox)
    inkluder = nvdb.DEFAULT_INKLUDER
    page_meta = []
    for t in NVDB_TYPES:
        of_type = [o for o in objs if o["metadata"]["type"]["id"] == t]
        href = f"{base}/vegobjekter/{t}"
        query = f"kartutsnitt={kart}&srid={NVDB_SRID}&inkluder={inkluder}"
        pages = nvdb.paginate_v4(of_type, page_size=40, base_href=href, query=query)
        start = None
        for k, page in enumerate(pages, start=1):
            body = (json.dumps(page, ensure_ascii=False, separators=(",", ":")) + "\n").encode("utf-8")
            rel = f"pages/sim/{t}_{k:04d}.json"
            atomic_write_bytes(folder / rel, body)
            url = f"{href}?{query}&antall=40" + (f"&start={start}" if start else "")
            start = (page["metadata"].get("neste") or {}).get("start")
            page_meta.append({"file": rel, "type_id": t, "url": url, "returnert": len(page["objekter"]),
                              "fetched_at": NVDB_FETCHED_AT, "x_request_id": f"sim-{t}-{k}",
                              "sha256": hashlib.sha256(body).hexdigest()})
    q = {
        "format": nvdb.CACHE_FORMAT,
        "query": {"types": list(NVDB_TYPES), "kartutsnitt": [round(float(v), 3) for v in bbox],
                  "srid": str(NVDB_SRID), "inkluder": inkluder},
        "base_url": nvdb.DEFAULT_BASE_URL, "x_client": "geoloc simulator", "x_client_session": "simulated",
        "fetched_at": NVDB_FETCHED_AT, "complete": True,
        "n_objects": {str(t): sum(1 for o in objs if o["metadata"]["type"]["id"] == t) for t in NVDB_TYPES},
        "pages": page_meta,
        "note": "SIMULATED by geoloc.simulate (not NVDB data); labels in truth_labels.csv; heights NN2000 ~ "
                f"ellipsoidal - {GEOID_N_M} m",
    }
    atomic_write_text(folder / "query.json", json.dumps(q, indent=2, ensure_ascii=False) + "\n")
    signs, _ = nvdb.load_cache(folder)
    csv_text = signs.to_csv(index=False, lineterminator="\n")
    atomic_write_text(folder / "signs.csv", csv_text)
    q["signs_csv"] = {"file": "signs.csv", "rows": len(signs),
                      "sha256": hashlib.sha256(csv_text.encode("utf-8")).hexdigest()}
    atomic_write_text(folder / "query.json", json.dumps(q, indent=2, ensure_ascii=False) + "\n")
    write_csv_atomic(labels, folder / "truth_labels.csv")
    counts = labels["label"].value_counts().to_dict()
    return {"labels_file": "nvdb/truth_labels.csv", "counts": {k: int(v) for k, v in counts.items()},
            "n_objects": q["n_objects"]}


# ------------------------------------------------------------------------------------------------- output


@dataclass
class SimSummary:
    scenario: str
    out_dir: Path
    seed: int
    cameras: list
    n_frames: dict  # camera -> frames written (0 when not rendered)
    n_clicks: int
    n_objects: int
    duration_s: float
    seconds: float
    rendered: bool
    truth_latency_ms: float
    knobs: Knobs
    track: Track | None = None
    truth: pd.DataFrame | None = None
    clicks_truth: pd.DataFrame | None = None
    meta: dict = field(default_factory=dict)

    def line(self) -> str:
        frames = ", ".join(f"{k}: {v}" for k, v in self.n_frames.items())
        return (f"{self.scenario}: {self.duration_s:.1f} s drive, {self.n_objects} objects, {self.n_clicks} "
                f"clicks_truth rows, frames {{{frames}}}, written to {self.out_dir} in {self.seconds:.1f} s")


def _fmt_clicks(df: pd.DataFrame) -> pd.DataFrame:
    out = df.copy()
    out["u"] = out["u"].round(4)
    out["v"] = out["v"].round(4)
    out["distance_m"] = out["distance_m"].round(4)
    return out


def _render_camera(sc, world, cam, textures, t_us, folder: Path, quality: int, threads: int) -> int:
    from geoloc.render import Renderer

    folder.mkdir(parents=True, exist_ok=True)
    renderer = Renderer(world, cam, textures)
    t_s = (t_us - T0_US) * 1e-6
    e, n, h, _ = sc.pose_enu(t_s)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)]

    def one(i):
        img = renderer.render(float(e[i]), float(n[i]), float(h[i]))
        ok, buf = cv2.imencode(".jpg", img, params)
        if not ok:
            raise RuntimeError(f"JPEG encoding failed for frame {i}")
        (folder / f"{i:06d}.jpg").write_bytes(buf.tobytes())
        return i

    if threads > 1:
        with ThreadPoolExecutor(threads) as pool:
            pending = deque()
            for i in range(len(t_us)):
                pending.append(pool.submit(one, i))
                if len(pending) > 2 * threads:
                    pending.popleft().result()
            while pending:
                pending.popleft().result()
    else:
        for i in range(len(t_us)):
            one(i)
    frames = pd.DataFrame({"frame": np.arange(len(t_us)), "t_us": t_us,
                           "file": [f"{i:06d}.jpg" for i in range(len(t_us))]})
    write_csv_atomic(frames, folder / "frames.csv")
    return len(t_us)


def simulate(
    scenario: str,
    out_dir,
    seed: int = 0,
    camera: str = DEFAULT_CAMERA,
    knobs: Knobs = Knobs(),
    render: bool = True,
    frame_step: int | None = None,
    jpeg_quality: int = JPEG_QUALITY,
    threads: int = 2,
    rig_path=None,
    progress=None,
) -> SimSummary:
    """Simulate `scenario` and write a recording to `out_dir` (replaced atomically if it exists).

    `camera` is the camera for the one-camera scenarios (urban, highway, demo); stationary and approach always
    use the three front cameras. `render=False` writes everything but the frames (cameras/ is left out; the
    benchmark needs only rig, track, truth and clicks_truth), and clicks_truth then covers every 30 fps frame.
    `frame_step` renders every Nth 30 fps frame (renumbered 0, 1, 2 ... at 30/N fps); default 1.
    """
    t_start = time.perf_counter()
    say = progress or (lambda msg: None)
    sc = get_scenario(scenario, camera)
    rig_path = Path(rig_path) if rig_path is not None else default_rig_path()
    if not rig_path.is_file():
        raise InputError("rig file not found (set GEOLOC_SIM_RIG or pass rig_path)", str(rig_path))
    rig = load_rig(rig_path)
    sc.cameras = [rig.camera(c).name for c in sc.cameras]  # InputError for unknown names; prefixes resolved
    camera = rig.camera(camera).name
    if knobs.gnss_rate_hz <= 0:
        raise InputError("must be positive", where="gnss_rate_hz")
    rig_t = true_rig(rig, knobs)
    step = int(frame_step or sc.frame_step)
    if step < 1:
        raise InputError("must be at least 1", where="frame_step")

    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.parent / f".{out_dir.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        shutil.copyfile(rig_path, tmp / "rig.json")
        track = make_track(sc, rig, knobs, seed)
        write_track(track, tmp / "track.csv")
        truth = truth_table(sc.world)
        write_csv_atomic(truth.round({"e_utm33": 4, "n_utm33": 4, "h": 4}), tmp / "truth.csv")
        t_frames = frame_times(sc, step if render else 1)
        clicks = pd.concat([compute_clicks_truth(sc, rig_t, c, t_frames) for c in sc.cameras],
                           ignore_index=True)
        clicks = _fmt_clicks(clicks)
        write_csv_atomic(clicks, tmp / "clicks_truth.csv")
        n_frames = {c: 0 for c in sc.cameras}
        if render:
            from geoloc.render import build_textures

            say(f"{scenario}: building textures")
            textures = build_textures(sc.world, seed)
            for c in sc.cameras:
                say(f"{scenario}: rendering {len(t_frames)} frames of {c}")
                n_frames[c] = _render_camera(sc, sc.world, rig_t.camera(c), textures, t_frames,
                                             tmp / "cameras" / c, jpeg_quality, threads)
        nvdb_meta = None
        if sc.nvdb and any(o.kind == "sign" for o in sc.world.objects):
            table, labels = nvdb_set(sc, seed)
            bb = track.bbox_utm33(margin_m=60.0)
            nvdb_meta = write_nvdb(tmp / "nvdb", table, labels, bb)
        # the car's GNSS latency as a lab would calibrate it: estimated from a clicked drive (here this drive's own
        # clicks with click noise), never copied from the truth; None where the drive cannot tell (a parked car)
        from geoloc.latency import estimate_latency

        cal = estimate_latency(rig, track, add_click_noise(clicks, knobs.click_sigma_px, seed=seed + 1))
        meta = {
            "name": f"simulated {scenario} (seed {seed})",
            "gnss_latency_ms": round(cal.latency_ms, 1) if cal.observable else None,
            "gnss_latency_note": "estimated with geoloc.latency from this drive's clicks (1 px noise): "
                                 + cal.message,
            "description": sc.description,
            "simulated": True,
            "simulator": "geoloc.simulate",
            "scenario": scenario,
            "mirrors": sc.mirrors,
            "seed": int(seed),
            "camera": camera if len(sc.cameras) == 1 else sc.cameras[-1],
            "cameras": list(sc.cameras),
            "rendered": bool(render),
            "frame_rate_hz": FRAME_RATE_HZ / (step if render else 1),
            "jpeg_quality": int(jpeg_quality) if render else None,
            "knobs": knobs.to_dict(),
            "truth": {
                "gnss_latency_ms": knobs.gnss_latency_ms,
                "calibration_offset": {"d_pitch_deg": knobs.calib_pitch_deg, "d_yaw_deg": knobs.calib_yaw_deg,
                                       "d_height_m": knobs.cam_height_m,
                                       "note": "true camera = rig.json camera .with_extrinsics_offset(...)"},
                "anchor": {"lat": ANCHOR_LAT, "lon": ANCHOR_LON, "ground_h_m": GROUND_H_M},
                "max_click_range_m": MAX_CLICK_RANGE_M,
            },
            "t0_us": int(T0_US),
            "duration_s": round(sc.duration_s, 3),
            "runs": [{"name": r.name, "t_start_us": int(T0_US + round(r.t_start_s * 1e6)),
                      "t_end_us": int(T0_US + round(r.t_end_s * 1e6)), "description": r.description,
                      "objects": r.objects, "speed_kmh": r.speed_kmh} for r in sc.runs],
            "nvdb": nvdb_meta,
        }
        atomic_write_text(tmp / "recording.json", json.dumps(meta, indent=2) + "\n")
        # swap into place
        old = None
        if out_dir.exists():
            old = out_dir.parent / f".{out_dir.name}.old-{os.getpid()}"
            os.replace(out_dir, old)
        os.replace(tmp, out_dir)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return SimSummary(
        scenario=scenario, out_dir=out_dir, seed=int(seed), cameras=list(sc.cameras), n_frames=n_frames,
        n_clicks=len(clicks), n_objects=len(sc.world.objects), duration_s=sc.duration_s,
        seconds=time.perf_counter() - t_start, rendered=bool(render), truth_latency_ms=knobs.gnss_latency_ms,
        knobs=knobs, track=track, truth=truth, clicks_truth=clicks, meta=meta,
    )

