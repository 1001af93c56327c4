"""The vehicle's GNSS track: loading, validation and pose interpolation.

A track is the position of the rig's GNSS sensor over time (the lever arm to the rig origin is applied by the
locate code, not here). Track CSV columns, in this order:

    t_us, lat, lon, heading_deg [, height_m, speed_mps, pitch_deg, roll_deg, sigma_m] [, heading_source]

`t_us` integer microseconds, strictly increasing; `lat`/`lon` degrees (ETRS89, see geoloc.geodesy);
`heading_deg` the vehicle's forward axis, degrees clockwise from true north; `height_m` ellipsoidal height of
the sensor; `speed_mps` ground speed; `pitch_deg`/`roll_deg` vehicle attitude; `sigma_m` 1-sigma horizontal
position uncertainty; `heading_source` `measured` or `derived` per row (import-drive writes `derived`). Every
problem is an `InputError` naming the file, the spreadsheet row (header = row 1) and the column.

If `heading_deg` is absent it is derived as the course over ground (see `derive_heading_deg`) and the track
says so: `track.heading_derived` is True and `track.notes` has a line for the user.

`Track.pose_at(t_us, latency_ms)` interpolates between the two fixes that bracket each query (vectorised with
np.searchsorted): position linearly in the local tangent plane of the earlier fix, heading along the shortest
arc. `Track.nearest_fix` is the paper's method (the nearest fix, no interpolation): up to 1.67 m off at
60 km/h with 5 Hz GNSS, against 0.5-1.5 cm for interpolation.
"""

from __future__ import annotations

import difflib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from geoloc import geodesy
from geoloc.errors import InputError
from geoloc.io import MAX_ABS_T_US, read_csv_checked, write_csv_atomic
from geoloc.status import NO_POSE, OK

__all__ = [
    "Pose",
    "Track",
    "load_track",
    "write_track",
    "derive_heading_deg",
    "DEFAULT_SIGMA_M",
    "MOVING_MPS",
]

REQUIRED = ("t_us", "lat", "lon")
OPTIONAL = ("heading_deg", "height_m", "speed_mps", "pitch_deg", "roll_deg", "sigma_m")
NUMERIC = REQUIRED + OPTIONAL
COLUMNS = (
    "t_us",
    "lat",
    "lon",
    "heading_deg",
    "height_m",
    "speed_mps",
    "pitch_deg",
    "roll_deg",
    "sigma_m",
    "heading_source",
)
HEADING_SOURCES = ("measured", "derived")

DEFAULT_SIGMA_M = 0.02  # RTK-class horizontal 1-sigma when the track does not say
MOVING_MPS = 1.0  # course over ground is trusted above this speed

# Other spellings of our columns that must not be silently ignored (compared lower-case).
_ALIASES = {
    "time": "t_us",
    "t": "t_us",
    "timestamp": "t_us",
    "timestamp_us": "t_us",
    "time_us": "t_us",
    "t_ns": "t_us",
    "latitude": "lat",
    "lat_deg": "lat",
    "longitude": "lon",
    "lon_deg": "lon",
    "lng": "lon",
    "long": "lon",
    "heading": "heading_deg",
    "yaw": "heading_deg",
    "yaw_deg": "heading_deg",
    "course": "heading_deg",
    "course_deg": "heading_deg",
    "azimuth": "heading_deg",
    "bearing": "heading_deg",
    "height": "height_m",
    "alt": "height_m",
    "alt_m": "height_m",
    "altitude": "height_m",
    "h": "height_m",
    "altitude_m": "height_m",
    "speed": "speed_mps",
    "velocity": "speed_mps",
    "pitch": "pitch_deg",
    "roll": "roll_deg",
    "sigma": "sigma_m",
    "accuracy": "sigma_m",
    "std_m": "sigma_m",
}


# ------------------------------------------------------------------------------------------------------ Pose


@dataclass(frozen=True)
class Pose:
    """Vehicle (GNSS sensor) state at N query times; every field is an array of length N.

    `t_us` are the lookup times (query + latency): int64 when the query was integer and the latency a whole
    number of microseconds, float64 otherwise. Where `status` is NO_POSE every float field is NaN. `height_m`
    is NaN everywhere if the track has no height. `velocity_en_mps` is (N, 2): east, north.
    """

    t_us: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    height_m: np.ndarray
    heading_deg: np.ndarray
    pitch_deg: np.ndarray
    roll_deg: np.ndarray
    speed_mps: np.ndarray
    sigma_m: np.ndarray
    velocity_en_mps: np.ndarray
    yaw_rate_dps: np.ndarray
    status: np.ndarray
    #: index of the earlier bracketing fix of each query (for per-fix precomputed terms, see Track.step_terms)
    segment: np.ndarray | None = None
    #: Track.step_terms at `segment` (the terms of the geodesic step from each pose), gathered once
    step_terms: list | None = None
    #: sin and cos of the heading (None: not computed), for the rotations into ENU
    heading_sin: np.ndarray | None = None
    heading_cos: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.status)


# ------------------------------------------------------------------------------------------------- helpers


def _wrap180(angle_deg):
    return (angle_deg + 180.0) % 360.0 - 180.0


def _sin_cos_small(angle_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sin, cos) of angles that are mostly tiny (a heading's change within one GNSS epoch): by their Taylor
    series when every |angle| <= 0.1 rad (truncation below 3e-19, i.e. float64 rounding), else np.sin/np.cos.
    The series is ~3x cheaper than numpy's sin and cos."""
    if not np.fmax.reduce(np.abs(angle_rad), initial=0.0) <= 0.1:
        return np.sin(angle_rad), np.cos(angle_rad)
    d2 = angle_rad * angle_rad
    sin = angle_rad * (1.0 - d2 * (1 / 6) * (1.0 - d2 * (1 / 20) * (1.0 - d2 * (1 / 42) * (1.0 - d2 * (1 / 72)))))
    cos = 1.0 - d2 * 0.5 * (1.0 - d2 * (1 / 12) * (1.0 - d2 * (1 / 30) * (1.0 - d2 * (1 / 56) *
                                                                          (1.0 - d2 * (1 / 90)))))
    return sin, cos


def _chords(t_us, lat_deg, lon_deg):
    """East/north offsets (m) and durations (s) of the chords from fix i-1 to fix i+1 (one-sided at ends)."""
    t = np.asarray(t_us)
    lat = np.asarray(lat_deg, dtype=np.float64)
    lon = np.asarray(lon_deg, dtype=np.float64)
    n = len(t)
    i0 = np.maximum(np.arange(n) - 1, 0)
    i1 = np.minimum(np.arange(n) + 1, n - 1)
    e, nn = geodesy.enu_from_latlon(lat[i0], lon[i0], lat[i1], lon[i1])
    return e, nn, (t[i1] - t[i0]).astype(np.float64) * 1e-6


def derive_heading_deg(t_us, lat_deg, lon_deg, moving_mps: float = MOVING_MPS):
    """Course over ground per fix, degrees clockwise from north; returns (heading_deg, moving (bool per fix)).

    Fix i takes the direction of the chord from fix i-1 to fix i+1 (one-sided at the ends), which is centred
    on the fix (no half-epoch lag). Where that chord is slower than `moving_mps` the fix holds the last moving
    heading; fixes before the first movement take the first moving heading. All NaN if the vehicle never
    moves.
    """
    e, nn, dt_s = _chords(t_us, lat_deg, lon_deg)
    n = len(e)
    moving = np.hypot(e, nn) / dt_s > moving_mps
    if not moving.any():
        return np.full(n, np.nan), moving
    course = np.degrees(np.arctan2(e, nn)) % 360.0
    src = np.maximum.accumulate(np.where(moving, np.arange(n), -1))
    src[src < 0] = np.flatnonzero(moving)[0]
    return course[src], moving


def _check_header(path: Path, src: str) -> list[str] | None:
    """Missing, misspelled or duplicated columns, reported against row 1 (the header). Returns the columns."""
    try:
        header = pd.read_csv(path, nrows=1, header=None, dtype=str, keep_default_na=False)
    except Exception:
        return None  # read_csv_checked reports unreadable files properly
    if header.shape[0] == 0:
        return None
    cols = [str(c).strip() for c in header.iloc[0].tolist()]
    have = ", ".join(cols)
    seen = set()
    for c in cols:
        if c in seen:
            raise InputError(f"column {c!r} appears more than once (columns are: {have})", src, "row 1")
        seen.add(c)
    missing = [c for c in COLUMNS if c not in cols]
    unknown = [c for c in cols if c not in COLUMNS]
    for c in unknown:  # a known column under another spelling would otherwise be silently ignored
        low = c.lower()
        target = _ALIASES.get(low)
        if target is None:
            close = difflib.get_close_matches(low, COLUMNS, n=1, cutoff=0.86)
            target = close[0] if close else None
        if target in missing:
            raise InputError(
                f"column {c!r} is not a track column; did you mean {target!r}? (columns are: {have}; "
                f"expected {', '.join(REQUIRED)} and optionally {', '.join(COLUMNS[3:])})",
                src,
                "row 1",
            )
    need = [c for c in REQUIRED if c in missing]
    if need:
        raise InputError(f"missing column(s) {', '.join(map(repr, need))} (columns are: {have})", src, "row 1")
    return cols


def _numeric_columns(cols: dict, src: str) -> tuple[dict[str, np.ndarray | None], int]:
    """The numeric columns as 1-D arrays of one length (None where absent; t_us as given, the rest float64),
    and that length: the required ones present, at least 2 fixes."""
    arrays: dict[str, np.ndarray | None] = {}
    n = None
    for name in NUMERIC:
        v = cols.get(name)
        if v is None:
            arrays[name] = None
            continue
        try:
            a = np.asarray(v, dtype=np.float64) if name != "t_us" else np.asarray(v)
        except (TypeError, ValueError):
            raise InputError(f"column {name!r} is not numeric", src) from None
        if a.ndim != 1:
            raise InputError(f"column {name!r} must be one-dimensional, has shape {a.shape}", src)
        if n is None:
            n = len(a)
        elif len(a) != n:
            raise InputError(f"column {name!r} has {len(a)} values, column 't_us' has {n}", src)
        arrays[name] = a
    for name in REQUIRED:
        if arrays[name] is None:
            raise InputError(f"missing column {name!r}", src)
    if n < 2:
        raise InputError(f"a track needs at least 2 fixes, this one has {n}", src)
    return arrays, n


def _check_values(arrays: dict, src: str, label) -> None:
    """Finite numbers everywhere, t_us whole and below 2**53 (made int64 in `arrays`), strictly increasing;
    lat/lon in range, sigma_m not negative. `label(i)` names element i in an error."""
    for name in NUMERIC:
        a = arrays[name]
        if a is None:
            continue
        if name == "t_us":
            if a.dtype.kind not in "iuf":
                try:
                    a = a.astype(np.float64)
                except (TypeError, ValueError):
                    raise InputError("column 't_us' is not numeric", src) from None
            af = a.astype(np.float64)
        else:
            af = a
        bad = np.flatnonzero(~np.isfinite(af))
        if bad.size:
            i = int(bad[0])
            raise InputError(f"column {name!r} has {af[i]!r}, not a finite number", src, label(i))
        if name == "t_us":
            big = np.flatnonzero(np.abs(af) >= MAX_ABS_T_US)
            if big.size:
                i = int(big[0])
                raise InputError(f"column 't_us' has {af[i]:.17g}, at or beyond +-2**53 (whole numbers are "
                                 "exact only below)", src, label(i))
            if a.dtype.kind == "f":
                frac = np.flatnonzero(a != np.round(a))
                if frac.size:
                    i = int(frac[0])
                    raise InputError(f"column 't_us' has {a[i]!r}, not a whole number", src, label(i))
            arrays[name] = a.astype(np.int64)
    _check_order_and_ranges(arrays, src, label)


def _check_order_and_ranges(arrays: dict, src: str, label) -> None:
    """t_us strictly increasing (duplicates and unsorted rows named), lat/lon in range, sigma_m >= 0."""
    t = arrays["t_us"]
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        if dt[i - 1] == 0:
            raise InputError(
                f"column 't_us': duplicate timestamp {int(t[i])} (same as {label(i - 1)})", src, label(i)
            )
        raise InputError(
            f"column 't_us': unsorted, {int(t[i])} is earlier than {int(t[i - 1])} in {label(i - 1)} "
            "(t_us must be strictly increasing)",
            src,
            label(i),
        )
    for name, lo, hi in (("lat", -90.0, 90.0), ("lon", -180.0, 180.0)):
        a = arrays[name]
        bad = np.flatnonzero((a < lo) | (a > hi))
        if bad.size:
            i = int(bad[0])
            raise InputError(f"column {name!r} is {a[i]!r}, outside [{lo:g}, {hi:g}]", src, label(i))
    if arrays["sigma_m"] is not None:
        bad = np.flatnonzero(arrays["sigma_m"] < 0)
        if bad.size:
            i = int(bad[0])
            raise InputError(f"column 'sigma_m' is {arrays['sigma_m'][i]!r}, negative", src, label(i))


def _heading_sources(hs, n: int, src: str, label) -> np.ndarray | None:
    """The heading_source column, lower-cased and stripped, each `measured` or `derived` (None when absent)."""
    if hs is None:
        return None
    hs = np.asarray(hs).astype(str)
    hs = np.char.lower(np.char.strip(hs))
    if hs.shape != (n,):
        raise InputError(f"column 'heading_source' has {hs.size} values, column 't_us' has {n}", src)
    bad = np.flatnonzero(~np.isin(hs, HEADING_SOURCES))
    if bad.size:
        i = int(bad[0])
        raise InputError(
            f"column 'heading_source' is {hs[i]!r}, not one of {', '.join(HEADING_SOURCES)}",
            src,
            label(i),
        )
    return hs


# ------------------------------------------------------------------------------------------------------ Track


class Track:
    """A validated GNSS track. Build with `load_track(path)` or `Track.from_arrays(...)`.

    Attributes (read-only arrays of length n, always present): `t_us` (int64), `lat_deg`, `lon_deg`,
    `heading_deg` (in [0, 360)), `height_m`, `speed_mps`, `pitch_deg`, `roll_deg`, `sigma_m`. Optional columns
    the input lacked are filled in: height NaN, speed from the fixes (chord i-1 -> i+1), pitch and roll 0,
    sigma DEFAULT_SIGMA_M; `columns` lists those it had. Also `heading_source` (str array or None),
    `heading_derived` (bool), `notes` (list of human-readable lines), `source`, `max_gap_s`, `has_height`.
    """

    def __init__(self, cols: dict, source: str, max_gap_s: float = 1.0, csv_rows: bool = False):
        """Validate and build; use `from_arrays` or `load_track` rather than calling this directly.

        Errors name element i as "row i+2" (spreadsheet rows, header = row 1) if `csv_rows`, else "index i".
        The steps: the numeric columns (`_numeric_columns`), their values (`_check_values`), heading_source
        (`_heading_sources`), a missing heading derived (`_fill_heading`), the arrays (`_set_columns`) and the
        per-segment tables `pose_at` uses (`_build_segments`).
        """
        self.source = str(source)
        src = self.source
        label = (lambda i: f"row {i + 2}") if csv_rows else (lambda i: f"index {i}")
        if not (np.isfinite(max_gap_s) and max_gap_s > 0):
            raise InputError(f"max_gap_s must be a positive number of seconds, not {max_gap_s!r}", src)
        self.max_gap_s = float(max_gap_s)
        self.notes: list[str] = []
        arrays, n = _numeric_columns(cols, src)
        _check_values(arrays, src, label)
        hs = _heading_sources(cols.get("heading_source"), n, src, label)
        hs = self._fill_heading(arrays, hs, n)
        self._set_columns(arrays, hs, n)
        self._build_segments()

    def _fill_heading(self, arrays: dict, hs: np.ndarray | None, n: int) -> np.ndarray | None:
        """Derive a missing heading_deg from the course over ground (in `arrays`); set `heading_derived` and its
        note. Returns heading_source (all "derived" for a derived heading)."""
        src = self.source
        self.heading_derived = False
        if arrays["heading_deg"] is None:
            heading, moving = derive_heading_deg(arrays["t_us"], arrays["lat"], arrays["lon"])
            if not moving.any():
                raise InputError(
                    "no column 'heading_deg' and the vehicle never moves faster than "
                    f"{MOVING_MPS:g} m/s, so the heading cannot be derived from the fixes",
                    src,
                )
            arrays["heading_deg"] = heading
            hs = np.full(n, "derived")
            self.heading_derived = True
            self.notes.append(
                f"{src}: no heading_deg column, so the heading is the course over ground derived from "
                f"consecutive fixes while moving faster than {MOVING_MPS:g} m/s ({int(moving.sum())} of {n} "
                "fixes); it is held while stopped and back-filled before the first movement. It is the "
                "direction of travel, not of the vehicle's axis (crabbing, reversing), and noisy when slow."
            )
        elif hs is not None and np.any(hs == "derived"):
            self.heading_derived = True
            self.notes.append(
                f"{src}: column heading_source marks {int(np.sum(hs == 'derived'))} of {n} headings as "
                "derived (course over ground), not measured."
            )
        return hs

    def _set_columns(self, arrays: dict, hs: np.ndarray | None, n: int) -> None:
        """The read-only column arrays, the optional ones the input lacked filled in (see the class docstring)."""

        def ro(a):
            if a is None:
                return None
            a = np.ascontiguousarray(a)
            a.setflags(write=False)
            return a

        t = arrays["t_us"]
        # the columns the track had (to_frame writes these back; heading_deg always)
        self.columns = tuple(c for c in COLUMNS if c == "heading_deg" or (c in arrays and arrays[c] is not None))
        if hs is not None:
            self.columns += ("heading_source",)
        if arrays["speed_mps"] is None:
            e, nn, dt_s = _chords(t, arrays["lat"], arrays["lon"])
            arrays["speed_mps"] = np.hypot(e, nn) / dt_s
        self.t_us = ro(t)
        self.lat_deg = ro(arrays["lat"])
        self.lon_deg = ro(arrays["lon"])
        self.heading_deg = ro(np.asarray(arrays["heading_deg"], dtype=np.float64) % 360.0)
        self.height_m = ro(arrays["height_m"] if arrays["height_m"] is not None else np.full(n, np.nan))
        self.speed_mps = ro(arrays["speed_mps"])
        self.pitch_deg = ro(arrays["pitch_deg"] if arrays["pitch_deg"] is not None else np.zeros(n))
        self.roll_deg = ro(arrays["roll_deg"] if arrays["roll_deg"] is not None else np.zeros(n))
        self.sigma_m = ro(arrays["sigma_m"] if arrays["sigma_m"] is not None else np.full(n, DEFAULT_SIGMA_M))
        self.heading_source = ro(hs)

    def _build_segments(self) -> None:
        """Per-segment quantities (segment i runs from fix i to fix i+1) and the bucket table of the look-up."""
        t = self.t_us
        self._trel = (t - t[0]).astype(np.float64)  # µs since the first fix, exact in float64
        seg_dt_us = np.diff(self._trel)
        e, nn = geodesy.enu_from_latlon(self.lat_deg[:-1], self.lon_deg[:-1], self.lat_deg[1:], self.lon_deg[1:])
        self._seg_e = e
        self._seg_n = nn
        self._seg_dt_us = seg_dt_us
        self._seg_ok = seg_dt_us <= self.max_gap_s * 1e6
        self._seg_dh = _wrap180(np.diff(self.heading_deg))
        # the heading's sin/cos at each segment's start and its change along it: pose_at turns the first by the
        # second (angle sum, series for the small change) instead of taking sin and cos of every pose's heading
        h0 = np.radians(self.heading_deg[:-1])
        self._seg_sin_h, self._seg_cos_h = np.sin(h0), np.cos(h0)
        self._seg_dh_rad = np.radians(self._seg_dh)
        # (2, segments): a gather along axis 1 gives (2, N) rows, handed out as the (N, 2) view `.T` (a gather
        # of (N, 2) rows from an (n, 2) table is ~5x slower, and the consumers read one column at a time)
        self._seg_vel_t = np.stack([e, nn]) / (seg_dt_us * 1e-6)
        self._seg_speed = np.hypot(e, nn) / (seg_dt_us * 1e-6)
        self._seg_yaw_rate = self._seg_dh / (seg_dt_us * 1e-6)
        self._seg_terms = geodesy.local_step_terms(self.lat_deg[:-1])  # the local step's per-origin coefficients
        self._seg_slope = {
            c: np.diff(getattr(self, c)) for c in ("height_m", "speed_mps", "pitch_deg", "roll_deg", "sigma_m")
        }
        # bucket table for the segment look-up: O(1) per query instead of a binary search (5x faster on
        # unsorted queries); bucket b covers [b*w, (b+1)*w) and starts at segment _bucket_seg[b]
        n_seg = len(seg_dt_us)
        w = max(float(np.median(seg_dt_us)), self._trel[-1] / (4.0 * n_seg + 16.0), 1.0)
        n_buckets = int(self._trel[-1] // w) + 2
        self._bucket_w = w
        self._bucket_seg = np.clip(
            np.searchsorted(self._trel, np.arange(n_buckets) * w, side="right") - 1, 0, n_seg - 1
        )
        # start of the next segment, +inf after the last: advance while _next_start[idx] <= query
        self._next_start = np.append(self._trel[1:-1], np.inf)
        n_gaps = int(np.sum(~self._seg_ok))
        if n_gaps:
            self.notes.append(
                f"{self.source}: {n_gaps} gap(s) between fixes longer than {self.max_gap_s:g} s (longest "
                f"{seg_dt_us.max() * 1e-6:.3g} s); frames there get status no_pose."
            )

    # ------------------------------------------------------------------------------------------ construction

    @classmethod
    def from_arrays(
        cls,
        t_us,
        lat_deg,
        lon_deg,
        heading_deg=None,
        height_m=None,
        speed_mps=None,
        pitch_deg=None,
        roll_deg=None,
        sigma_m=None,
        source: str = "<arrays>",
        max_gap_s: float = 1.0,
        heading_source=None,
    ) -> Track:
        """Build a track from arrays (for the simulator and importers), with the same validation as
        `load_track`; errors name `source` and the array index ("index 5")."""
        cols = {
            "t_us": t_us,
            "lat": lat_deg,
            "lon": lon_deg,
            "heading_deg": heading_deg,
            "height_m": height_m,
            "speed_mps": speed_mps,
            "pitch_deg": pitch_deg,
            "roll_deg": roll_deg,
            "sigma_m": sigma_m,
            "heading_source": heading_source,
        }
        return cls(cols, source=source, max_gap_s=max_gap_s)

    def to_frame(self) -> pd.DataFrame:
        """The track as a DataFrame in the CSV column order: t_us, lat, lon, heading_deg (derived or not),
        then the optional columns the input had (not the filled-in defaults), then heading_source if known."""
        attr = {"lat": "lat_deg", "lon": "lon_deg"}
        return pd.DataFrame({c: getattr(self, attr.get(c, c)) for c in self.columns})

    # ------------------------------------------------------------------------------------------- properties

    def __len__(self) -> int:
        return len(self.t_us)

    def __repr__(self) -> str:
        return f"Track({self.source!r}, {len(self)} fixes, {self.duration_s:.1f} s)"

    @property
    def duration_s(self) -> float:
        return float(self.t_us[-1] - self.t_us[0]) * 1e-6

    @property
    def has_height(self) -> bool:
        return "height_m" in self.columns

    def bbox_utm33(self, margin_m: float = 0.0):
        """Bounding box of the fixes in EPSG:25833, grown by `margin_m`: (min_e, min_n, max_e, max_n)."""
        e, n = geodesy.utm33_from_latlon(self.lat_deg, self.lon_deg)
        m = float(margin_m)
        return (float(e.min()) - m, float(n.min()) - m, float(e.max()) + m, float(n.max()) + m)

    # -------------------------------------------------------------------------------------------- look-ups

    def _query(self, t_us, latency_ms):
        """Lookup times relative to the first fix (float64 µs) and the absolute lookup times."""
        q = np.asarray(t_us)
        lat_us = np.asarray(latency_ms, dtype=np.float64) * 1000.0
        t0 = self.t_us[0]
        if q.dtype.kind in "iu":
            rel = (q.astype(np.int64) - t0).astype(np.float64) + lat_us
            if np.all(lat_us == np.round(lat_us)):
                t_abs = q.astype(np.int64) + np.round(lat_us).astype(np.int64)
            else:
                t_abs = rel + float(t0)
        else:
            rel = q.astype(np.float64) - float(t0) + lat_us
            t_abs = rel + float(t0)
        rel, t_abs = np.broadcast_arrays(rel, t_abs)
        return rel, t_abs

    def _segment_index(self, rel):
        """Segment i with trel[i] <= rel < trel[i+1] (clipped to [0, n-2]); == searchsorted(side="right")-1."""
        n_seg = len(self._seg_dt_us)
        b = np.fmin(np.fmax(rel * (1.0 / self._bucket_w), 0.0), len(self._bucket_seg) - 1)  # NaN -> 0
        idx = self._bucket_seg[b.astype(np.intp)]
        nxt = self._next_start
        for _ in range(4):  # usually one fix per bucket, so 1-2 steps
            step = nxt[idx] <= rel
            if not step.any():
                break
            idx += step
        else:
            left = nxt[idx] <= rel  # dense clusters of fixes: finish with a binary search
            if left.any():
                idx[left] = np.searchsorted(self._trel, rel[left], side="right") - 1
                np.clip(idx, 0, n_seg - 1, out=idx)
        back = (self._trel[idx] > rel) & (idx > 0)  # rounding of rel/w at a bucket edge
        if back.any():
            idx -= back
        return idx

    def _segment(self, rel):
        """Bracketing segment index, fraction along it, and whether the lookup is valid."""
        tr = self._trel
        idx = self._segment_index(rel)
        frac = (rel - tr[idx]) / self._seg_dt_us[idx]
        ok = (rel >= 0.0) & (rel <= tr[-1]) & self._seg_ok[idx]
        if self._seg_ok.all():
            return idx, frac, ok
        # a query exactly on a fix that ends a good segment and starts a gap: use the good segment's end
        back = ~ok & (frac == 0.0) & (idx > 0) & (rel <= tr[-1])
        back &= self._seg_ok[np.maximum(idx - 1, 0)]
        if back.any():
            idx = np.where(back, idx - 1, idx)
            frac = np.where(back, 1.0, frac)
            ok |= back
        return idx, frac, ok

    @property
    def step_terms(self):
        """`geodesy.local_step_terms` of each segment's first fix: index them with `Pose.segment`."""
        return self._seg_terms

    def pose_at(self, t_us, latency_ms=0.0) -> Pose:
        """Interpolated pose at `t_us + latency_ms*1000` (a fix stamped late by L is where the car was L
        earlier).

        Position: linear in the local tangent plane of the earlier bracketing fix (the same map as
        geodesy.latlon_from_enu); height, pitch, roll (0 when absent), sigma (DEFAULT_SIGMA_M when absent) and
        speed (when present) linearly; heading along the shortest arc (359 -> 1 passes 0); velocity, yaw rate
        and (without a speed column) speed from the bracketing segment. status NO_POSE (and NaN values) outside
        [t_first, t_last] and inside gaps longer than `max_gap_s`; a query exactly on a fix is valid if one
        adjacent segment is. `t_us` and `latency_ms` broadcast; the output is flattened to 1-D (N,).
        """
        rel, t_abs = self._query(t_us, latency_ms)
        rel = rel.ravel()
        t_abs = np.ascontiguousarray(t_abs.ravel())
        idx, f, ok = self._segment(rel)
        terms = [c[idx] for c in self._seg_terms]
        lat, lon = geodesy.destination_local(
            self.lat_deg[idx], self.lon_deg[idx], f * self._seg_e[idx], f * self._seg_n[idx], terms=terms
        )
        slope = self._seg_slope

        def lin(name):
            return getattr(self, name)[idx] + f * slope[name][idx]

        n = len(rel)
        have = self.columns
        height = lin("height_m") if "height_m" in have else np.full(n, np.nan)
        heading = self.heading_deg[idx] + f * self._seg_dh[idx]  # in (-180, 540): wrap by one turn at most
        sd, cd = _sin_cos_small(f * self._seg_dh_rad[idx])
        sh0, ch0 = self._seg_sin_h[idx], self._seg_cos_h[idx]
        h_sin, h_cos = sh0 * cd + ch0 * sd, ch0 * cd - sh0 * sd
        heading -= 360.0 * (heading >= 360.0)  # what `% 360.0` gives, bit for bit, at a fifth of its cost
        heading += 360.0 * (heading < 0.0)
        pitch = lin("pitch_deg") if "pitch_deg" in have else np.zeros(n)
        roll = lin("roll_deg") if "roll_deg" in have else np.zeros(n)
        sigma = lin("sigma_m") if "sigma_m" in have else np.full(n, DEFAULT_SIGMA_M)
        speed = lin("speed_mps") if "speed_mps" in have else self._seg_speed[idx]
        vel = self._seg_vel_t.take(idx, axis=1).T
        yaw_rate = self._seg_yaw_rate[idx]
        status = np.where(ok, OK, NO_POSE).astype(np.uint8)
        if not ok.all():
            bad = ~ok
            for a in (lat, lon, height, heading, pitch, roll, sigma, speed, yaw_rate, vel, h_sin, h_cos):
                a[bad] = np.nan
        return Pose(
            t_us=t_abs,
            lat_deg=lat,
            lon_deg=lon,
            height_m=height,
            heading_deg=heading,
            pitch_deg=pitch,
            roll_deg=roll,
            speed_mps=speed,
            sigma_m=sigma,
            velocity_en_mps=vel,
            yaw_rate_dps=yaw_rate,
            status=status,
            segment=idx,
            step_terms=terms,
            heading_sin=h_sin,
            heading_cos=h_cos,
        )

    def nearest_fix(self, t_us, latency_ms=0.0):
        """The paper's method: index of the fix nearest in time to `t_us + latency_ms*1000`, and a status.

        Returns (index (N,) int64, status (N,) uint8). Status NO_POSE outside [t_first, t_last] and inside
        gaps longer than `max_gap_s` (as in `pose_at`); the index there is still the nearest fix (clipped to
        the ends) so it can be used to index arrays safely. Ties go to the earlier fix.
        """
        rel, _ = self._query(t_us, latency_ms)
        rel = rel.ravel()
        idx, f, ok = self._segment(rel)
        nearest = np.where(f > 0.5, idx + 1, idx).astype(np.int64)
        return nearest, np.where(ok, OK, NO_POSE).astype(np.uint8)


# -------------------------------------------------------------------------------------------------- file I/O


def load_track(path: str | os.PathLike, max_gap_s: float = 1.0) -> Track:
    """Read and validate a track CSV (see the module docstring); InputError names file, row and column."""
    path = Path(path)
    src = str(path)
    header = _check_header(path, src) if path.is_file() else None
    numeric = REQUIRED if header is None else [c for c in NUMERIC if c in header]
    df = read_csv_checked(path, required=REQUIRED, numeric=numeric, integer=("t_us",))
    cols = {c: df[c].to_numpy() for c in NUMERIC if c in df.columns}
    if "heading_source" in df.columns:
        cols["heading_source"] = df["heading_source"].to_numpy(dtype=str)
    return Track(cols, source=src, max_gap_s=max_gap_s, csv_rows=True)


def write_track(track: Track, path: str | os.PathLike) -> Path:
    """Write `track` as a track CSV (atomically); `load_track` reads it back bit-exactly."""
    return write_csv_atomic(track.to_frame(), path)
