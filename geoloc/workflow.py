"""The session workflow: one place for every rule of an annotation session, used by the app and by the CLI.

    flow = open_workflow("sessions/demo")            # or SessionWorkflow(session_dir, recording, session, settings)
    r = flow.add_click("Ada", "C3_tricam120", frame=120, u=812.4, v=655.0)  # locate, store, fuse (or refuse)
    flow.update_object("Ada", r.change.object_id, sign_code="362")
    flow.review_object("Rita", r.change.object_id, "confirm")
    flow.write_report(out_dir, analyst="Rita")       # the NVDB correction report, exactly as the app's download

No UI here. The app (`annotator/`) keeps each browser tab's camera, frame and selection and turns widget events into
these calls; the CLI (`geoloc report --session`, `geoloc export-estimates --session`) opens the same workflow. What
lives here, in data-path order:

1. settings: `mode` (`geoloc.vocab.MODES`) and GNSS `latency_ms`, stored in session.json; changing them recomputes
   every stored click's estimate from its stored pixel (`recompute`, keyed by `estimates_key`);
2. a click -> `geoloc.locate.locate_arrays` -> refused with a reason (`REFUSALS`) or stored as an observation with
   its estimate record (`estimate_record`) -> the object's fused position (`geoloc.locate.fuse`) -> compared with the
   nearest CPOS truth of its kind (`geoloc.evaluate.nearest_truth`);
3. edits, deletes, undo/redo, review actions and comments, each committed by `geoloc.session.Session` before the
   call returns; a confirmed object whose observations or fields change goes back to "needs review";
4. NVDB: the recording's cache loaded once and joined once (`geoloc.matching.sign_points`), matched with the
   estimates (`nvdb_matches`), the seen-mask of the drive (`seen_mask`);
5. proposals (issue 12): after a click, one background worker (`propose`) finds the object's base in the other
   frames (`geoloc.assist.propose`); `proposals_of` keeps them per object, `accept_proposals` stores them as
   `tracked` observations in one action (one undo), `reject_proposal` drops one, `auto_accept` accepts as they come;
6. outputs: `estimates_frame` (the fused table every export starts from) and `write_report` (the one NVDB report
   pipeline, `nvdb_report`).

Thread-safe: every change holds `lock`; listeners (`listeners`, called as fn(change, text)) hear of every change.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import threading
import time
from collections.abc import Callable, Iterable
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from geoloc import geodesy
from geoloc import status as st
from geoloc.errors import InputError
from geoloc.evaluate import nearest_truth
from geoloc.locate import locate_arrays
from geoloc.session import (
    ESTIMATE_FIELDS,
    Change,
    Session,
    StoreError,
    check_db_url,
    open_session,
    read_config,
    recording_path,
    sqlite_path,
    write_config,
)
from geoloc.vocab import (
    ACTION_LABELS,
    FUSE_METHODS,
    KINDS,
    MATCH_RADIUS_M,
    MATCH_THRESHOLD_M,
    MAX_LATENCY_MS,
    MODES,
    SEEN_RANGE_M,
    STATUS_LABELS,
    TRUTH_MATCH_M,
)

REFUSALS = {
    st.OUTSIDE_IMAGE: "Not stored: the click is outside the image.",
    st.OUTSIDE_FIELD: "Not stored: that pixel is outside the camera model's valid field of view.",
    st.ABOVE_HORIZON: "Not stored: that point is above the horizon (its ray meets no ground within 500 m). "
                      "Click where the pole meets the ground.",
    st.NO_POSE: "Not stored: there is no GNSS position at this frame's time.",
    st.CAR_MASK: "Not stored: that is the car's bonnet (the rig's car-mask). Click on the road.",
    st.BEHIND_CAMERA: "Not stored: that point is behind the camera.",
}
DEFAULT_FUSE_METHOD = "auto"  # the 3D point where the clicks span enough parallax, else the ground plane
PLOT_FILES = ("error_vs_distance.png", "error_vs_speed.png")  # what a report carries when the drive has truth
FUSED_COLUMNS = ["object_id", "lat", "lon", "e_utm33", "n_utm33", "sigma_m", "n_obs", "status", "sigma_major_m",
                 "sigma_minor_m", "ellipse_azimuth_deg", "cov_ee", "cov_en", "cov_nn", "mean_range_m"]
ESTIMATE_REPORT_COLUMNS = ["object_id", "kind", "sign_code", "e_utm33", "n_utm33", "lat", "lon", "sigma_m", "n_obs",
                           "review_status", "analyst", "reviewed_by"]


# --------------------------------------------------------------------------------------------- records


@dataclass
class ClickResult:
    ok: bool
    message: str
    change: Change | None = None
    label: str = ""
    u: float = float("nan")
    v: float = float("nan")
    seconds: float = 0.0  # how long locating, storing and fusing took


@dataclass
class Fused:
    object_id: int
    lat: float
    lon: float
    sigma_m: float
    n_obs: int
    cov: tuple[float, float, float]
    status: str
    error_m: float = float("nan")  # against the nearest CPOS truth object of the same kind
    truth_id: str = ""
    e_utm33: float = float("nan")
    n_utm33: float = float("nan")
    method: str = "ground"  # "3d": the point that explains all clicks (geoloc.triangulate), with its height
    height_m: float = float("nan")  # the base's height in the track's height system (3d only)
    height_above_road_m: float = float("nan")  # below the road < 0 (3d only)
    parallax_deg: float = float("nan")
    disagrees: bool = False  # ground-plane and 3D estimates more than 3 sigma apart (geoloc.triangulate)

    def where_text(self) -> str:
        """"base 0.80 m below the road (3D)" for a 3D estimate, "" for a ground-plane one."""
        dz = self.height_above_road_m
        if self.method != "3d" or not np.isfinite(dz):
            return ""
        if abs(dz) < 0.05:
            return "base at road level (3D)"
        return f"base {abs(dz):.2f} m {'below' if dz < 0 else 'above'} the road (3D)"


def estimate_record(loc, k: int = 0) -> dict:
    """The stored estimate of element `k` of a `geoloc.locate.locate_arrays` result (`ESTIMATE_FIELDS`; NaN where
    the click has no position)."""
    rec = {"status": st.NAMES[int(loc.status[k])]}
    for name in ESTIMATE_FIELDS[1:]:
        rec[name] = float(getattr(loc, name)[k])
    return rec


def estimates_key(rig_path, track_path, mode: str, latency_ms: float, calibration: dict | None = None) -> str:
    """What observation estimates depend on besides their pixels: the calibration, the track and the settings
    (`calibration`: the session's stored one, `Calibration.to_dict()`; its corrected rig's fingerprint counts)."""
    h = hashlib.sha256()
    for p in (rig_path, track_path):
        try:
            h.update(Path(p).read_bytes())
        except OSError:
            h.update(b"-")
    h.update(f"{mode}|{float(latency_ms):.6f}|v1".encode())
    if calibration:
        h.update(f"|calibration:{calibration.get('rig_sha256', '')}".encode())
    return h.hexdigest()[:32]


def locate_observations(rig, track, df: pd.DataFrame, mode: str, latency_ms: float) -> dict:
    """`ESTIMATE_FIELDS` arrays for stored clicks (columns camera, t_us, u, v), through `geoloc.locate`."""
    n = len(df)
    out = {k: np.full(n, np.nan) for k in ESTIMATE_FIELDS[1:]}
    status = np.full(n, "unknown_camera", dtype=object)
    cams = df["camera"].astype(str).to_numpy()
    known = np.isin(cams, list(rig.cameras))
    if known.any():
        loc = locate_arrays(rig, track, cams[known], df["t_us"].to_numpy(np.int64)[known],
                            df[["u", "v"]].to_numpy(float)[known], mode, latency_ms)
        status[known] = st.names(loc.status)
        for k in out:
            out[k][known] = getattr(loc, k)
    out["status"] = status
    return out


def fuse_objects(session: Session, object_ids: Iterable[int] | None = None, rig=None, track=None,
                 method: str = "ground", latency_ms: float = 0.0, calibration=None, mode: str = "precise",
                 relocate: bool = False) -> pd.DataFrame:
    """One fused row per object of its live `ok` observations (objects without any get no row): the ground-plane
    fusion (`geoloc.locate.fuse`), and with `rig`, `track` and `method` "auto" or "3d" the 3D point where the clicks
    allow it (`geoloc.triangulate.fuse_3d`, adding `height_m, height_above_road_m, method, parallax_deg`).

    With `calibration` (a `geoloc.calibration.Calibration`; needs `rig` and `track`) the fusion's uncertainty counts
    that calibration's as an error shared by every click of the drive (`fuse_3d`), for `method` "ground" too;
    `rig` is then the corrected rig (`calibration.apply`) and `latency_ms` its latency. `relocate`: locate the
    stored pixels again with `rig`, `mode` and `latency_ms` first (the stored estimates were made with another
    calibration: a read-only reader such as a campaign cannot recompute the store)."""
    from geoloc.locate import fuse

    obs = session.observations_frame(object_ids)
    if relocate and rig is not None and len(obs):
        loc = locate_observations(rig, track, obs, mode, latency_ms)
        for k, v in loc.items():
            obs[k] = v
    obs = obs[obs["status"] == "ok"].reset_index(drop=True)
    if obs.empty:
        return pd.DataFrame(columns=FUSED_COLUMNS)
    if rig is None or (method == "ground" and calibration is None):
        return fuse(obs)
    from geoloc.triangulate import fuse_3d

    noise = calibration.noise() if calibration is not None and calibration.kind != "prior" else None
    kw = {} if noise is None else {"noise": noise}
    return fuse_3d(rig, track, obs, method, latency_ms=latency_ms, calibration=calibration, **kw)


def session_estimates(session, rig=None, track=None, method: str = "ground", latency_ms: float = 0.0,
                      calibration=None, mode: str = "precise", relocate: bool = False) -> pd.DataFrame:
    """One fused row per live object, for reports: `ESTIMATE_REPORT_COLUMNS` (plus note, review_reason,
    reviewed_at, fuse_status, method, height_m, height_above_road_m, parallax_deg, and nvdb_link: the NVDB id the
    object was linked to in the worklist, '' when none). `session` is a Session, a
    session folder or a session.sqlite path (opened read-only). Objects without a usable observation keep NaN
    positions and n_obs 0. `rig`, `track`, `method`, `latency_ms`, `calibration`, `mode`, `relocate`: as
    `fuse_objects` (3D where it can be; the calibration's uncertainty; pixels located again). With a calibration
    the rows carry `calibration` (its one-line label) and `sigma_calibration_m` (its part of `sigma_m`)."""
    own = not isinstance(session, Session)
    s = open_session(session, readonly=True) if own else session
    try:
        objs = s.live_objects()
        fused = fuse_objects(s, None, rig, track, method, latency_ms, calibration, mode, relocate
                             ).set_index("object_id") if objs else pd.DataFrame()
        rows = []
        for o in sorted(objs, key=lambda o: o.id):
            f = fused.loc[o.id] if o.id in fused.index else None

            def g(k, f=f):
                return float(f[k]) if f is not None and pd.notna(f[k]) else float("nan")

            rows.append({
                "object_id": o.id, "kind": o.kind, "sign_code": o.sign_code, "e_utm33": g("e_utm33"),
                "n_utm33": g("n_utm33"), "lat": g("lat"), "lon": g("lon"), "sigma_m": g("sigma_m"),
                "n_obs": int(f["n_obs"]) if f is not None else 0, "review_status": o.review_status,
                "analyst": o.created_by, "reviewed_by": o.reviewed_by, "note": o.note,
                "review_reason": o.review_reason, "reviewed_at": o.reviewed_at,
                "fuse_status": str(f["status"]) if f is not None else "no_observations",
                "method": str(f["method"]) if f is not None and "method" in f.index else "ground",
                "height_m": g("height_m") if f is not None and "height_m" in f.index else float("nan"),
                "height_above_road_m": g("height_above_road_m") if f is not None and "height_above_road_m" in f.index
                else float("nan"),
                "parallax_deg": g("parallax_deg") if f is not None and "parallax_deg" in f.index else float("nan"),
                "nvdb_link": o.nvdb_id,
            })
        cols = ESTIMATE_REPORT_COLUMNS + ["note", "review_reason", "reviewed_at", "fuse_status", "method",
                                          "height_m", "height_above_road_m", "parallax_deg", "nvdb_link"]
        out = pd.DataFrame(rows, columns=cols)
        if calibration is not None:
            sc = fused["sigma_calibration_m"] if "sigma_calibration_m" in fused.columns else pd.Series(dtype=float)
            out["sigma_calibration_m"] = [float(sc.get(o, np.nan)) for o in out["object_id"]]
            out["calibration"] = calibration.label()
        return out
    finally:
        if own:
            s.close()


# --------------------------------------------------------------------------------------------- recording data


def load_truth(recording) -> pd.DataFrame | None:
    """The recording's CPOS truth with WGS84 positions: `object_id, kind, lat, lon` and, where the recording has
    them, `h` and `height_above_road_m` (None without truth)."""
    t = recording.truth
    if t is None or len(t) == 0:
        return None
    lat, lon = geodesy.latlon_from_utm33(t["e_utm33"].to_numpy(float), t["n_utm33"].to_numpy(float))
    out = pd.DataFrame({"object_id": t["object_id"].astype(str).to_numpy(), "kind": t["kind"].astype(str),
                        "lat": lat, "lon": lon})
    if "h" in t.columns and recording.track.has_height:  # the base's height, in the track's height system
        out["h"] = pd.to_numeric(t["h"], errors="coerce").to_numpy(float)
    if "height_above_road_m" in t.columns:  # known (a simulated terrain): how the overlay stands it on the road
        out["height_above_road_m"] = pd.to_numeric(t["height_above_road_m"], errors="coerce").to_numpy(float)
    return out


@dataclass
class NvdbData:
    """A recording's NVDB cache, read once: the parsed rows (`signs`, points and plates), one row per sign point
    with its plates' codes (`points`, `geoloc.matching.sign_points`), `query.json`, and why it is missing."""

    signs: pd.DataFrame | None = None
    points: pd.DataFrame | None = None
    query: dict | None = None
    problem: str = ""

    @property
    def available(self) -> bool:
        return self.signs is not None and self.points is not None

    def overlay(self) -> pd.DataFrame | None:
        """The sign points for drawing: `nvdb_id, lat, lon, code` (plate codes joined by " + "), `own_geometry`."""
        p = self.points
        if p is None or len(p) == 0:
            return None
        lat, lon = geodesy.latlon_from_utm33(p["e_utm33"].to_numpy(float), p["n_utm33"].to_numpy(float))
        ok = np.isfinite(lat) & np.isfinite(lon)
        own = p["egengeometri"].astype(object).where(p["egengeometri"].notna(), True).astype(bool).to_numpy()
        code = p["sign_codes"].fillna("").astype(str).str.replace(";", " + ").to_numpy()
        return pd.DataFrame({"nvdb_id": p["nvdb_id"].to_numpy()[ok], "lat": lat[ok], "lon": lon[ok],
                             "code": code[ok], "own_geometry": own[ok]})


def load_nvdb(nvdb_dir) -> NvdbData:
    """`NvdbData` of a `geoloc nvdb fetch` folder (with `problem` set when there is none or it cannot be read)."""
    if nvdb_dir is None:
        return NvdbData(problem="the recording has no NVDB cache (nvdb/): run `geoloc nvdb fetch` for it")
    from geoloc.matching import sign_points
    from geoloc.nvdb import load_cache

    try:
        signs, query = load_cache(nvdb_dir)
        return NvdbData(signs, sign_points(signs), query)
    except (InputError, OSError, ValueError, KeyError) as exc:
        return NvdbData(problem=f"NVDB signs not available: {exc}")


def capture_date(track) -> str | None:
    """The drive's date (UTC, ISO) from the track's first time, when that is a plausible epoch time."""
    try:
        d = _dt.datetime.fromtimestamp(int(track.t_us[0]) / 1e6, _dt.UTC).date()
    except (OverflowError, OSError, ValueError, IndexError):
        return None
    return d.isoformat() if 2000 <= d.year <= 2100 else None


def seen_mask(rig, track, cameras, signs: pd.DataFrame, max_range_m: float = SEEN_RANGE_M) -> np.ndarray:
    """Which rows of the parsed NVDB table a camera had in view during the drive (`geoloc.project`)."""
    from geoloc.project import seen_by_cameras

    return seen_by_cameras(rig, track, signs["e_utm33"].to_numpy(float), signs["n_utm33"].to_numpy(float),
                           cameras=list(cameras), max_range_m=max_range_m)


def signs_only(estimates: pd.DataFrame, progress: Callable[[str], None] | None = None) -> pd.DataFrame:
    """The rows of kind `sign` (a table without `kind` is all signs): only signs are matched with NVDB."""
    if "kind" not in estimates.columns:
        return estimates
    kinds = estimates["kind"].astype(str).str.strip().str.lower()
    n_other = int((kinds != "sign").sum())
    if n_other and progress:
        progress(f"report: {n_other} objects that are not signs (e.g. control markers) left out of matching")
    return estimates[kinds == "sign"]


def nvdb_report(estimates: pd.DataFrame, nvdb: NvdbData, out_dir, session_name: str, analyst: str, *,
                seen: np.ndarray | None = None, capture_date: str | None = None, include_unreviewed: bool = False,
                skriv: bool = False, radius_m: float = MATCH_RADIUS_M, threshold_m: float = MATCH_THRESHOLD_M,
                plots: dict[str, bytes] | None = None, progress: Callable[[str], None] | None = None,
                marks: dict[str, str] | None = None, calibration=None) -> dict:
    """THE report pipeline (the app's download and `geoloc report` both end here): signs only, matched with the
    NVDB sign points, written by `geoloc.report.write_report` into `out_dir`, plus the error plots `plots`
    ({file name: PNG bytes}); `marks`: the NVDB worklist's marks (`Session.nvdb_mark_map`); `calibration`: the
    `Calibration` (or its label) the estimates assume, for README.txt (None: the estimates' `calibration` column).
    Returns the summary (`plots` lists the plot files written)."""
    from geoloc.io import atomic_write_bytes
    from geoloc.report import write_report

    if not nvdb.available:
        raise InputError(nvdb.problem or "no NVDB cache", "NVDB")
    summary = write_report(signs_only(estimates, progress), nvdb.signs, out_dir, session_name, analyst,
                           include_unreviewed=include_unreviewed, seen_mask=seen, skriv=skriv,
                           capture_date=capture_date, radius_m=radius_m, threshold_m=threshold_m,
                           read_time=(nvdb.query or {}).get("fetched_at"), nvdb_marks=marks,
                           calibration=calibration if calibration is None or isinstance(calibration, str)
                           else calibration.label())
    written = []
    for name in PLOT_FILES:
        if plots and name in plots:
            atomic_write_bytes(Path(out_dir) / name, plots[name])
            written.append(name)
    summary["plots"] = written
    return summary


# --------------------------------------------------------------------------------------------- the workflow


class SessionWorkflow:
    """One open session over its recording (see the module docstring)."""

    def __init__(self, session_dir, recording, session: Session, settings: dict, default_analyst: str = "",
                 fuse_method: str = DEFAULT_FUSE_METHOD):
        if fuse_method not in FUSE_METHODS:
            raise InputError(f"fuse method must be one of {', '.join(FUSE_METHODS)}", where="fuse_method")
        self.fuse_method = fuse_method
        self.session_dir = Path(session_dir)
        self.recording = recording
        self.session = session
        self.settings = dict(settings)
        self.default_analyst = default_analyst
        self.rig = recording.rig
        self.track = recording.track
        self.cameras = dict(recording.cameras)
        self.lock = threading.RLock()
        self.fused: dict[int, Fused] = {}
        self.listeners: list[Callable] = []
        self.version = 0
        self.data_version = 0
        self.messages: list[str] = []  # problems worth showing everyone (recording warnings, NVDB)
        self.rig = self._calibrated_rig()  # the recording's rig with the session's calibration, if any
        self._calibration_runner = None  # geoloc.session_calibration.FitRunner, made on the first fit
        self.truth = load_truth(recording)
        self.nvdb_data = load_nvdb(recording.nvdb_dir)
        if recording.nvdb_dir is not None and not self.nvdb_data.available:
            self.messages.append(self.nvdb_data.problem)
        self.nvdb = self.nvdb_data.overlay()  # sign points to draw (None without NVDB)
        self._seen: np.ndarray | None = None
        self._seen_lock = threading.Lock()
        self._worklist_plan: tuple[float, pd.DataFrame] | None = None  # (latency_ms, geoloc.worklist plan)
        self._matches: tuple[tuple, pd.DataFrame] | None = None
        self._refiner = _Refiner(self._refine_3d)
        # proposals (issue 12, `geoloc.assist`): object id -> the "proposed" rows of its last run, and the
        # (camera, frame) pairs rejected per object; computed by one background worker
        self._proposals: dict[int, pd.DataFrame] = {}
        self._rejected: dict[int, set[tuple[str, int]]] = {}
        self._latency_estimate = None  # the last `estimate_latency`, if any (observable or not)
        self._proposal_runs: dict[int, dict] = {}  # object id -> its last run's `geoloc.assist.proposal_summary`
        self._suggested: dict[tuple, pd.DataFrame] = {}  # `suggest_frames` per estimate, the newest last
        self._runs = 0
        self._proposer = _Proposer(self._propose_now)
        self.auto_accept = bool(self.settings.pop("auto_accept", False))  # accept proposals as soon as they come
        self.ensure_estimates("system")
        self.refresh_fused(wait_3d=True)
        # a PostgreSQL store shared with other annotators tells what they changed (never called for SQLite)
        session.external_listeners.append(self._changed_elsewhere)
        # ... and with PostGIS it shows the NVDB matches to QGIS (gis_nvdb_matches), published after each change
        self._publisher: _Publisher | None = None
        if getattr(session, "shared", False) and not session.readonly and not session.gis_problem \
                and self.nvdb_data.available:
            self._publisher = _Publisher(self._publish_matches)
            self._publisher.queue(None)

    def _publish_matches(self, _ids=None) -> None:
        with self.lock:
            m = self.nvdb_matches().copy()
        self.session.publish_nvdb_matches(m)

    def _changed_elsewhere(self, object_ids: set[int]) -> None:
        """Another process changed these objects in the shared store (or the connection was lost or is back,
        with no or all ids): re-fuse them and tell everyone, so every client shows it."""
        if object_ids:
            self.refresh_fused(object_ids)
        problem = self.write_problem
        self._notify(None, f"NOT SAVED: {problem}" if problem else "changed in another annotator")

    # -- settings and estimates -----------------------------------------------------------------------------
    @property
    def mode(self) -> str:
        return self.settings["mode"]

    @property
    def latency_ms(self) -> float:
        return float(self.settings["latency_ms"])

    @property
    def latency_source(self) -> str:
        """Where the latency comes from (`geoloc.latency.LATENCY_SOURCES`)."""
        from geoloc.latency import latency_source

        return latency_source(self.settings, getattr(self.recording, "meta", None))

    def latency_status(self):
        """`geoloc.latency.LatencyStatus` of the session: what its latency rests on and what an error in it costs
        (the app warns while it is doubtful)."""
        from geoloc.latency import latency_status

        return latency_status(self.latency_ms, self.latency_source, self.track, getattr(self.recording, "meta", None),
                              estimate=self._latency_estimate, calibration=self.calibration)

    @property
    def session_name(self) -> str:
        return self.session_dir.resolve().name or "session"

    @property
    def fusion(self) -> dict:
        """How objects are fused now: the 3D point where the clicks allow it, except in paper mode (the paper's
        ground plane); the keyword arguments of `fuse_objects` / `session_estimates`."""
        method = "ground" if self.mode == "paper" else self.fuse_method
        return {"rig": self.rig, "track": self.track, "method": method, "latency_ms": self.latency_ms,
                "calibration": self.calibration}

    @property
    def calibration(self):
        """The calibration the session's estimates assume (`geoloc.calibration`): the rig as the recording has it
        and the session's latency, with the assumed uncertainty (`Calibration.prior`; a latency nobody set counts
        `UNSET_LATENCY_SIGMA_MS`); None in paper mode. Its uncertainty enters every fused sigma as an error shared
        by all clicks; its label goes into the exports and the report."""
        if self.mode == "paper":
            return None
        from geoloc.calibration import UNSET_LATENCY_SIGMA_MS, Calibration

        source = self.latency_source
        stored = self.settings.get("calibration")
        key = (id(self.rig), self.latency_ms, source, id(stored))
        if getattr(self, "_calibration", (None, None))[0] != key and stored and self.rig is not self.recording.rig:
            self._calibration = (key, self._stored_calibration())
        if getattr(self, "_calibration", (None, None))[0] != key:
            noise = None
            if source == "unset":  # nobody set the latency: the 0 ms assumed is uncertain by what receivers are late
                from dataclasses import replace

                from geoloc.locate import Noise

                noise = replace(Noise.for_rig(self.rig), latency_ms=UNSET_LATENCY_SIGMA_MS)
            self._calibration = (key, Calibration.prior(self.rig, self.latency_ms, noise=noise))
        return self._calibration[1]

    def _key(self) -> str:
        p = Path(self.recording.path)
        return estimates_key(p / "rig.json", p / "track.csv", self.mode, self.latency_ms,
                             self.settings.get("calibration") if self.rig is not self.recording.rig else None)

    def ensure_estimates(self, analyst: str, reason: str = "calibration, track or settings changed") -> bool:
        """Recompute every stored click's estimate when what they depend on changed (pixels stay as stored)."""
        def fn(df):
            return locate_observations(self.rig, self.track, df, self.mode, self.latency_ms)

        if self.session.readonly:  # a report or an export from the CLI: never write, but say so
            if self.session.meta("estimates_key") != self._key():
                self.messages.append("the stored estimates were computed with other settings, calibration or "
                                     "track: open the session in the app once to recompute them")
            return False
        return self.session.recompute(analyst, fn, self._key(), reason) is not None

    def apply_settings(self, analyst: str, mode: str, latency_ms: float, latency_source: str = "analyst") -> str:
        """Store the mode and the latency (`latency_source`: where that latency comes from, `geoloc.latency.
        LATENCY_SOURCES`; kept as it was when the latency does not change) and recompute every estimate."""
        from geoloc.latency import LATENCY_SOURCES

        if mode not in MODES:
            raise InputError(f"mode must be one of {', '.join(MODES)}")
        if latency_source not in LATENCY_SOURCES:
            raise InputError(f"latency source must be one of {', '.join(LATENCY_SOURCES)}")
        latency_ms = float(latency_ms)
        if not np.isfinite(latency_ms) or abs(latency_ms) > MAX_LATENCY_MS:
            raise InputError(f"latency must be a number of milliseconds between -{MAX_LATENCY_MS:g} and "
                             f"{MAX_LATENCY_MS:g}")
        with self.writing():
            old = dict(self.settings)
            same = latency_ms == float(old.get("latency_ms", 0.0))
            new = {"mode": mode, "latency_ms": latency_ms,
                   "latency_source": self.latency_source if same else latency_source,
                   **{k: old[k] for k in ("calibration", "latency_before_calibration") if old.get(k)}}
            if {k: old.get(k) for k in ("mode", "latency_ms")} == {"mode": mode, "latency_ms": latency_ms}:
                return "Settings unchanged."
            write_config(self.session_dir, self.recording.path, new)
            self.settings = new
            try:
                self.session.log_settings(analyst, old, new)
                t0 = time.perf_counter()
                self.ensure_estimates(analyst, reason=f"settings changed by {analyst}")
            except StoreError:  # back to what the estimates in the store were computed with
                self.settings = old
                try:
                    write_config(self.session_dir, self.recording.path, old)
                except StoreError:
                    pass
                raise
            self.refresh_fused()
            dt = time.perf_counter() - t0
        msg = (f"Settings saved ({mode}, latency {latency_ms:g} ms); {len(self.session.observations)} estimates "
               f"recomputed from the stored pixels in {dt * 1000:.0f} ms.")
        self._notify(None, f"{analyst} changed the settings: estimates recomputed")
        return msg

    # -- the drive's calibration (`geoloc.session_calibration`: the fit's inputs, its read model, the state) -----
    def _stored_calibration(self):
        """session.json's calibration, its latency the session's (an analyst may have typed another since)."""
        from dataclasses import replace

        from geoloc.session_calibration import stored_calibration

        cal = stored_calibration(self.settings)
        return cal if cal.latency_ms == self.latency_ms else replace(cal, latency_ms=self.latency_ms)

    def _calibrated_rig(self):
        """The rig every click is located with: the recording's, corrected by the session's calibration (a
        calibration fitted on another rig.json is not used, and the session says so)."""
        if not self.settings.get("calibration"):
            return self.recording.rig
        try:
            return self._stored_calibration().apply(self.recording.rig)
        except InputError as exc:
            self.messages.append(f"the session's calibration is not used: {exc}")
            return self.recording.rig

    @property
    def calibration_fit(self):
        """The last calibration fit of this session (`geoloc.session_calibration.FitOutcome`), or None."""
        return None if self._calibration_runner is None else self._calibration_runner.outcome

    def calibration_controls(self) -> pd.DataFrame:
        """The control points seen in the session (`geoloc.session_calibration.control_points`)."""
        from geoloc.session_calibration import control_points

        with self.lock:
            return control_points(self)

    def start_calibration_fit(self, analyst: str = "") -> bool:
        """Fit the drive's calibration from the session's clicks and control markers on a thread of its own
        (`calibration_fit` says how it went; the listeners hear when it ends). False, nothing started, while a fit
        runs (a second one is refused, not queued: it would fit the same clicks)."""
        from geoloc.session_calibration import FitRunner, fit_inputs

        with self.lock:
            if self._calibration_runner is None:
                self._calibration_runner = FitRunner(lambda out: self._notify(None, "calibration fitted", False))
            if self._calibration_runner.running:
                return False
            inputs = fit_inputs(self)
            return self._calibration_runner.start(inputs, self.recording.rig, self.track, analyst)

    def wait_calibration_fit(self, timeout_s: float = 120.0) -> bool:
        return self._calibration_runner is None or self._calibration_runner.wait(timeout_s)

    def apply_calibration(self, analyst: str, calibration=None) -> Change:
        """Store `calibration` (default: the last fit's) with the session, in session.json, audited
        (`calibration.apply`, undoable), and recompute every estimate from its stored pixel with it."""
        from geoloc.session_calibration import applied_state

        self._need_analyst(analyst)
        if calibration is None:
            fit = self.calibration_fit
            if fit is None or not fit.done:
                raise InputError("no calibration to apply: run the fit first")
            calibration = fit.calibration
        calibration.apply(self.recording.rig)  # InputError now for a calibration of another rig
        with self.lock:
            state = applied_state(self.settings, self.latency_source, calibration)
        return self._set_calibration_state(analyst, state, "calibration.apply",
                                           f"{analyst} applied a calibration: estimates recomputed")

    def revert_calibration(self, analyst: str) -> Change:
        """Drop the session's calibration (audited, `calibration.revert`, undoable): the recording's rig and the
        latency from before it again, every estimate recomputed."""
        from geoloc.session_calibration import reverted_state

        self._need_analyst(analyst)
        with self.lock:
            if not self.settings.get("calibration"):
                raise InputError("the session has no calibration to revert")
            state = reverted_state(self.settings, self.latency_source)
        return self._set_calibration_state(analyst, state, "calibration.revert",
                                           f"{analyst} reverted the calibration: estimates recomputed")

    def _replay_calibration(self, analyst: str, redo: bool) -> Change | None:
        """Undo (redo) the analyst's last change when it was a calibration change; None when it was not."""
        from geoloc.session import UndoError
        from geoloc.session.undo import next_session_replay
        from geoloc.session_calibration import same_state, state_of

        with self.lock:
            nxt = next_session_replay(self.session, analyst, forward=redo)
            if nxt is None:
                return None
            action_id, what, old, new = nxt
            if not same_state(state_of(self.settings), old if redo else new):
                raise UndoError(f"cannot {'redo' if redo else 'undo'}: the calibration was changed since")
        tag = "redo" if redo else "undo"
        return self._set_calibration_state(analyst, new if redo else old, f"{tag}:{what}",
                                           f"{analyst} {tag}did a calibration change: estimates recomputed",
                                           **{f"{tag}_of": action_id})

    def _set_calibration_state(self, analyst: str, state: dict, what: str, text: str, undo_of=None,
                               redo_of=None) -> Change:
        """Write the calibration state to session.json, audit it, locate with it, recompute every estimate."""
        from geoloc.session.undo import log_session_change
        from geoloc.session_calibration import settings_with, state_of

        with self.writing():
            old = dict(self.settings)
            new = settings_with(old, state)
            write_config(self.session_dir, self.recording.path, new)
            self.settings, old_rig = new, self.rig
            try:
                ch = log_session_change(self.session, analyst, what, state_of(old), state_of(new), undo_of,
                                        redo_of)
                self.rig = self._calibrated_rig()
                self._worklist_plan, self._seen, self._suggested = None, None, {}
                t0 = time.perf_counter()
                self.ensure_estimates(analyst, reason=f"calibration changed by {analyst}")
            except StoreError:  # back to what the estimates in the store were computed with
                self.settings, self.rig = old, old_rig
                try:
                    write_config(self.session_dir, self.recording.path, old)
                except StoreError:
                    pass
                raise
            self.refresh_fused()
            ch.message = f"{len(self.session.observations)} estimates recomputed in " \
                         f"{(time.perf_counter() - t0) * 1000:.0f} ms"
        self._notify(ch, text)
        return ch

    # -- fused estimates ----------------------------------------------------------------------------------------
    def refresh_fused(self, object_ids=None, wait_3d: bool = False) -> None:
        """Re-fuse `object_ids` (None: every object). The ground-plane fusion is done at once (a click's answer
        never waits for more); the 3D point of those objects (`fusion`) follows from a background worker, which
        replaces their entries and tells the listeners. `wait_3d`: do the 3D step here instead (start-up, CLI)."""
        ids = None if object_ids is None else [int(i) for i in object_ids]
        with self.lock:
            self._put_fused(fuse_objects(self.session, ids), ids)
        if self.fusion["method"] == "ground":
            return
        if wait_3d:
            self._refine_3d(ids)
        else:
            self._refiner.queue(ids)

    def _refine_3d(self, ids) -> None:
        """The 3D step of `refresh_fused` for `ids` (None: all): computed from the store as it is now."""
        with self.lock:
            obs_version = self.session.version
        df = fuse_objects(self.session, ids, **self.fusion)
        with self.lock:
            if self.session.version != obs_version:  # the store moved on meanwhile: fit these again from it
                self._refiner.queue(ids)
                return
            self._put_fused(df, ids)
        self._notify(None, "3D estimates updated")

    def _put_fused(self, df: pd.DataFrame, ids) -> None:
        """Replace the fused entries of `ids` (None: all) with the rows of `df` (a `fuse_objects` table)."""
        if ids is None:
            self.fused = {}
        else:
            for i in ids:
                self.fused.pop(i, None)
        df = df[df["n_obs"] > 0]
        if len(df) == 0:
            return
        kinds = [self.session.objects[int(i)].kind for i in df["object_id"]]
        errs, tids = nearest_truth(df["lat"].to_numpy(float), df["lon"].to_numpy(float), kinds, self.truth,
                                   TRUTH_MATCH_M)
        for c, default in (("method", "ground"), ("height_m", np.nan), ("height_above_road_m", np.nan),
                           ("parallax_deg", np.nan), ("ground_3d_flag", False)):
            if c not in df.columns:
                df = df.assign(**{c: default})
        col = {c: df[c].to_numpy() for c in ("object_id", "lat", "lon", "sigma_m", "n_obs", "cov_ee", "cov_en",
                                              "cov_nn", "status", "e_utm33", "n_utm33", "method", "height_m",
                                              "height_above_road_m", "parallax_deg", "ground_3d_flag")}
        for k in range(len(df)):
            oid = int(col["object_id"][k])
            self.fused[oid] = Fused(
                oid, float(col["lat"][k]), float(col["lon"][k]), float(col["sigma_m"][k]), int(col["n_obs"][k]),
                (float(col["cov_ee"][k]), float(col["cov_en"][k]), float(col["cov_nn"][k])),
                str(col["status"][k]), float(errs[k]), tids[k], float(col["e_utm33"][k]),
                float(col["n_utm33"][k]), str(col["method"][k]), float(col["height_m"][k]),
                float(col["height_above_road_m"][k]), float(col["parallax_deg"][k]),
                bool(col["ground_3d_flag"][k] is True or col["ground_3d_flag"][k] == 1))

    def wait_3d(self, timeout_s: float = 30.0) -> bool:
        """Block until every queued 3D step is done (tests, scripts); False on time-out."""
        return self._refiner.wait_idle(timeout_s)

    # -- failed writes -----------------------------------------------------------------------------------------
    @contextmanager
    def writing(self):
        """Hold the write lock around a change; when the store refuses it (disk full, read-only, I/O), the
        session has already reloaded its mirror from the file: rebuild the fused estimates from it and tell
        everyone, so no view shows what is not on disk, then raise the `StoreError` for the caller to show."""
        try:
            with self.lock:
                yield
        except StoreError as exc:
            self.resync(exc)
            raise

    def resync(self, problem: StoreError | None = None) -> None:
        with self.lock:
            self.refresh_fused()
        self._notify(None, f"NOT SAVED: {problem}" if problem else "reloaded from the store")

    @property
    def write_problem(self) -> StoreError | None:
        """The last write's failure, until a write succeeds again (the status line keeps saying so)."""
        return getattr(self.session, "write_problem", None)

    # -- notifications ----------------------------------------------------------------------------------------
    def _notify(self, change: Change | None, text: str, data: bool = True) -> None:
        """Tell the listeners; `version` counts every notice (the app redraws), `data_version` those that may change
        estimates, matches or the map (`state_key`): new proposals are not such a change."""
        self.version += 1
        if data:
            self.data_version += 1
            if getattr(self, "_publisher", None) is not None:
                self._publisher.queue(None)
        for fn in list(self.listeners):
            try:
                fn(change, text)
            except Exception as exc:  # a broken listener must not break the write path
                print(f"geoloc: listener failed: {exc}")

    def _after(self, change: Change, text: str) -> None:
        if change.objects:
            with self.writing():
                self._reopen_changed(change)
                self.refresh_fused(change.objects)
        self._notify(change, text)

    def _reopen_changed(self, change: Change, analyst: str | None = None) -> None:
        """A confirmed object whose observations or fields changed goes back to "needs review" (a review action of
        its own, with a comment saying why): what the reviewer confirmed is no longer what is stored."""
        for oid in sorted(change.objects):
            o = self.session.objects.get(oid)
            if o is None or o.deleted or o.review_status != "confirmed":
                continue
            who = analyst
            if who is None and change.audit_ids:
                who = self.session.audit_analyst(change.audit_ids[0])
            with self.lock:
                self.session.review(who or "system", oid, "reopen",
                                    comment=f"changed by {who or 'system'} after it was confirmed: review it again")

    # -- frames ------------------------------------------------------------------------------------------------
    def frame_t_us(self, camera: str, frame: int) -> int:
        return int(self.cameras[camera].t_us[frame])

    def frame_info(self, camera: str, frame: int) -> dict:
        src = self.cameras[camera]
        t = int(src.t_us[frame])
        pose = self.track.pose_at(np.array([t]), self.latency_ms)
        speed = float(pose.speed_mps[0]) if pose.status[0] == st.OK else float("nan")
        t0 = min(int(s.t_us[0]) for s in self.cameras.values())
        return {"frame": frame, "n_frames": src.n_frames, "t_us": t, "t_rel_s": (t - t0) * 1e-6,
                "speed_mps": speed, "readable": frame not in src.unreadable}

    def frame_at_time(self, camera: str, t_us: int) -> int:
        return int(self.cameras[camera].frame_at_time(int(t_us)))

    def step_frames(self, camera: str, frame: int, seconds: float) -> int:
        """The frame nearest `seconds` after frame `frame` (clamped to the recording)."""
        src = self.cameras[camera]
        return int(src.frame_at_time(int(src.t_us[frame]) + int(seconds * 1e6)))

    # -- clicks and edits ----------------------------------------------------------------------------------------
    @staticmethod
    def _need_analyst(analyst: str) -> None:
        if not analyst:
            raise InputError("enter your name first")

    def add_click(self, analyst: str, camera: str, frame: int, u: float, v: float, object_id: int | None = None,
                  new_object: dict | None = None) -> ClickResult:
        """A click at DriveWorks pixel (u, v) of `camera`'s frame `frame`: located, then stored as an observation of
        `object_id` (a live object) or of a new object with the fields `new_object` (kind, sign_code, note), and
        fused; or refused with the reason, stored nowhere."""
        t0 = time.perf_counter()
        if not analyst:
            return ClickResult(False, "Not stored: enter your name first (Analyst, top of the panel).")
        cam = self.rig.camera(camera)
        if frame in self.cameras[camera].unreadable:
            return ClickResult(False, "Not stored: this frame could not be read, so there is nothing to click on.")
        w, h = cam.model.width, cam.model.height
        if not (np.isfinite(u) and np.isfinite(v)) or not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5):
            return ClickResult(False, REFUSALS[st.OUTSIDE_IMAGE], u=u, v=v)
        t_us = self.frame_t_us(camera, frame)
        loc = locate_arrays(self.rig, self.track, camera, np.array([t_us]), np.array([[u, v]]), self.mode,
                            self.latency_ms)
        code = int(loc.status[0])
        if code != st.OK:
            return ClickResult(False, REFUSALS.get(code, f"Not stored: {st.NAMES[code]}"), u=u, v=v)
        est = estimate_record(loc)
        if object_id is not None and (object_id not in self.session.objects or self.session.objects[object_id].deleted):
            object_id = None
        fields = None
        if object_id is None:
            fields = {"kind": "sign", "sign_code": "", "note": "", **(new_object or {})}
        with self.writing():
            change = self.session.add_observation(analyst, object_id, camera, frame, t_us, u, v, est, fields)
            if fields is None:
                self._reopen_changed(change, analyst)
            self.refresh_fused(change.objects)
        label = f"{est['range_m']:.1f} m, ±{float(loc.sigma_m[0]):.2f} m"
        f = self.fused.get(change.object_id)
        fused_txt = f"; #{change.object_id} now {f.n_obs} obs, ±{f.sigma_m:.2f} m" if f else ""
        msg = (f"Saved: {'new object ' if fields else ''}#{change.object_id} observation at "
               f"({u:.1f}, {v:.1f}) px: {est['range_m']:.1f} m from the camera, ±{float(loc.sigma_m[0]):.2f} m"
               f"{fused_txt}.")
        seconds = time.perf_counter() - t0
        self._notify(change, f"{analyst} clicked #{change.object_id}")
        self.propose(change.object_id, analyst)  # in the background: the click's answer does not wait for it
        return ClickResult(True, msg, change, label, u, v, seconds)

    def pixel_info(self, camera: str, frame: int, u: float, v: float) -> dict:
        """What is under DriveWorks pixel (u, v) of `camera`'s frame `frame`, stored nowhere: the horizontal ground
        distance from the camera (`range_m`, what a click's label shows), from the GNSS antenna (`distance_m`, what
        the estimates CSV's `distance_m` holds in precise mode: the lever arm apart) and the 1-sigma uncertainty
        (`sigma_m`; NaN where the pixel meets no ground), `status` (a `geoloc.status` code) and `text`, one line for
        the analyst."""
        w, h = (m := self.rig.camera(camera).model).width, m.height
        out = {"u": float(u), "v": float(v), "range_m": float("nan"), "distance_m": float("nan"),
               "sigma_m": float("nan")}
        if not (np.isfinite(u) and np.isfinite(v)) or not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5):
            return {**out, "status": st.OUTSIDE_IMAGE, "text": f"({u:.1f}, {v:.1f}) px: outside the image"}
        loc = locate_arrays(self.rig, self.track, camera, np.array([self.frame_t_us(camera, frame)]),
                            np.array([[u, v]]), self.mode, self.latency_ms)
        code = int(loc.status[0])
        if code != st.OK:
            return {**out, "status": code, "text": f"({u:.1f}, {v:.1f}) px: {st.NAMES[code].replace('_', ' ')}"}
        r, d, s = float(loc.range_m[0]), float(loc.distance_m[0]), float(loc.sigma_m[0])
        return {**out, "status": code, "range_m": r, "distance_m": d, "sigma_m": s,
                "text": f"({u:.1f}, {v:.1f}) px: ground {r:.1f} m from the camera, ±{s:.2f} m"}

    @staticmethod
    def check_object_fields(fields: dict) -> dict:
        if "kind" in fields and fields["kind"] not in KINDS:
            raise InputError(f"kind must be one of {', '.join(KINDS)}")
        return {k: ("" if v is None else str(v)) for k, v in fields.items()}

    def update_object(self, analyst: str, object_id: int, **fields) -> Change | None:
        """Edit an object's kind / sign_code / note; None when nothing changed."""
        fields = self.check_object_fields(fields)
        self._need_analyst(analyst)
        with self.writing():
            ch = self.session.update_object(analyst, object_id, **fields)
        if not ch.audit_ids:
            return None
        self._after(ch, f"{analyst} edited #{object_id}")
        return ch

    def remove_observation(self, analyst: str, observation_id: int) -> Change:
        self._need_analyst(analyst)
        with self.writing():
            ch = self.session.delete_observation(analyst, observation_id)
        self._after(ch, f"{analyst} deleted an observation")
        return ch

    def remove_object(self, analyst: str, object_id: int) -> Change:
        self._need_analyst(analyst)
        with self.writing():
            ch = self.session.delete_object(analyst, object_id)
        self._after(ch, f"{analyst} deleted #{object_id}")
        return ch

    def undo_last(self, analyst: str, redo: bool = False, force: bool = False) -> Change:
        """Undo (or redo) the analyst's last change; raises `geoloc.session.UndoError` when there is none, and
        `geoloc.session.ReviewedUndo` when it would change a confirmed or rejected object (unless `force`: the
        app asks the analyst first)."""
        self._need_analyst(analyst)
        ch = self._replay_calibration(analyst, redo)  # the analyst's last change was of the calibration
        if ch is not None:
            return ch
        with self.writing():
            ch = (self.session.redo(analyst, force=force) if redo
                  else self.session.undo(analyst, force=force))
        self._after(ch, f"{analyst} {'redid' if redo else 'undid'} a change")
        return ch

    # -- proposals (issue 12) ------------------------------------------------------------------------------------
    def propose(self, object_id: int, analyst: str = "") -> None:
        """Find `object_id`'s base in the other frames (`geoloc.assist.propose`) in the background: one worker; a
        newer request for the same object cancels the run in flight. When done, the proposals are kept (see
        `proposals_of`), the listeners hear of it, and with `auto_accept` they are accepted for `analyst`."""
        self._proposer.queue(int(object_id), analyst)

    def _propose_now(self, object_id: int, analyst: str, cancel: Callable[[], bool]) -> None:
        """The worker's run for one object: from its clicks (not its tracked observations) and its fused estimate."""
        from geoloc.assist import PROPOSED, Estimate, proposal_summary, propose

        with self.lock:
            o = self.session.objects.get(object_id)
            if o is None or o.deleted:
                return
            clicks = [b for b in self.session.observations_of(object_id)
                      if b.source == "clicked" and b.status == "ok" and b.camera in self.cameras]
            f = self.fused.get(object_id)
        if not clicks:
            return
        obs = pd.DataFrame({"camera": [b.camera for b in clicks], "frame": [b.frame for b in clicks],
                            "t_us": [b.t_us for b in clicks], "u": [b.u for b in clicks], "v": [b.v for b in clicks]})
        est = None
        if f is not None and np.isfinite(f.lat) and np.isfinite(f.lon):
            dz = f.height_above_road_m if f.method == "3d" and np.isfinite(f.height_above_road_m) else 0.0
            est = Estimate(f.lat, f.lon, *f.cov, z_ground_m=float(dz))
        df = propose(self.recording, obs, est, latency_ms=self.latency_ms, mode=self.mode, cancel=cancel,
                     object_id=object_id)
        if cancel():
            return  # a newer request for this object is queued: its run replaces this one
        summary = proposal_summary(df)
        df = df[df["status"] == PROPOSED][["camera", "frame", "t_us", "u", "v", "score"]].reset_index(drop=True)
        with self.lock:
            self._proposals[object_id] = df
            self._runs += 1
            self._proposal_runs[object_id] = {**summary, "run": self._runs, "analyst": analyst,
                                              "clicks": [(b.camera, b.frame, b.range_m) for b in clicks]}
        n = len(self.proposals_of(object_id))
        self._notify(None, f"{n} proposals for #{object_id}", data=False)
        if self.auto_accept and n and analyst:
            try:
                self.accept_proposals(analyst, object_id)
            except (InputError, StoreError) as exc:
                print(f"geoloc: accepting the proposals of #{object_id} failed: {exc}")

    def proposals_of(self, object_id: int | None) -> pd.DataFrame:
        """The kept proposals of `object_id`: `camera, frame, t_us, u, v, score`, without the frames that already
        have a live observation of it and those rejected (empty when there are none)."""
        cols = ["camera", "frame", "t_us", "u", "v", "score"]
        with self.lock:
            df = self._proposals.get(int(object_id)) if object_id is not None else None
            if df is None or not len(df):
                return pd.DataFrame(columns=cols)
            taken = {(b.camera, b.frame) for b in self.session.observations_of(int(object_id))}
            taken |= self._rejected.get(int(object_id), set())
        keep = [(c, int(fr)) not in taken for c, fr in zip(df["camera"], df["frame"], strict=True)]
        return df[keep].reset_index(drop=True)

    def proposal_outcome(self, object_id: int | None) -> dict | None:
        """What the last proposals run of `object_id` found (`geoloc.assist.proposal_summary`, plus `run`, a number
        that grows with every run, `analyst`, whose click started it, and `clicks`, the (camera, frame, range_m) of
        the clicks it started from); None before its first run ends."""
        with self.lock:
            return None if object_id is None else self._proposal_runs.get(int(object_id))

    @property
    def proposal_runs(self) -> int:
        """How many proposals runs have ended so far (the `run` number of the latest)."""
        return self._runs

    def suggest_frames(self, object_id: int, ranges_m=None) -> pd.DataFrame:
        """Frames in which to click `object_id` again, from its own estimate (`geoloc.worklist.suggest_frames`; its
        3D point where it has one), leaving out the frames it has an observation in. Empty without an estimate."""
        from geoloc.worklist import SUGGEST_COLUMNS, SUGGEST_RANGES_M, suggest_frames

        with self.lock:
            f = self.fused.get(int(object_id))
            taken = [(b.camera, b.frame) for b in self.session.observations_of(int(object_id))]
        if f is None or not (np.isfinite(f.lat) and np.isfinite(f.lon)):
            return pd.DataFrame(columns=SUGGEST_COLUMNS)
        dz = f.height_above_road_m if f.method == "3d" and np.isfinite(f.height_above_road_m) else 0.0
        ranges = tuple(ranges_m or SUGGEST_RANGES_M)
        key = (int(object_id), f.lat, f.lon, float(dz), self.latency_ms, ranges, tuple(sorted(taken)))
        with self.lock:
            hit = self._suggested.get(key)
        if hit is not None:
            return hit
        out = suggest_frames(self.rig, self.track, self.cameras, f.lat, f.lon, self.latency_ms, float(dz), ranges,
                             exclude=taken)
        with self.lock:  # a tab's panel asks on every redraw: computed once per estimate
            self._suggested[key] = out
            while len(self._suggested) > 64:
                self._suggested.pop(next(iter(self._suggested)))
        return out

    def wait_proposals(self, timeout_s: float = 60.0) -> bool:
        """Block until no proposal run is queued or running (tests, scripts); False on time-out."""
        return self._proposer.wait_idle(timeout_s)

    def accept_proposals(self, analyst: str, object_id: int, frames=None) -> Change:
        """Store the kept proposals of `object_id` (`frames`: None for all, else (camera, frame) pairs) as
        observations with `source = "tracked"` and their score, each located like a click, in ONE action (one undo
        takes them back); a proposal whose pixel does not locate is left out. Raises InputError when none is left."""
        self._need_analyst(analyst)
        df = self.proposals_of(object_id)
        if frames is not None:
            want = {(str(c), int(fr)) for c, fr in frames}
            df = df[[(c, int(fr)) in want for c, fr in zip(df["camera"], df["frame"], strict=True)]]
        if not len(df):
            raise InputError(f"#{object_id} has no proposals to accept here")
        loc = locate_arrays(self.rig, self.track, df["camera"].astype(str).to_numpy(), df["t_us"].to_numpy(np.int64),
                            df[["u", "v"]].to_numpy(float), self.mode, self.latency_ms)
        rows = [{"camera": str(c), "frame": int(fr), "t_us": int(t), "u": float(u), "v": float(v),
                 "estimate": estimate_record(loc, k), "source": "tracked", "score": float(sc)}
                for k, (c, fr, t, u, v, sc) in enumerate(df[["camera", "frame", "t_us", "u", "v", "score"]]
                                                         .itertuples(index=False, name=None))
                if int(loc.status[k]) == st.OK]
        if not rows:
            raise InputError(f"none of #{object_id}'s proposals here locates on the ground")
        with self.writing():
            ch = self.session.add_observations(analyst, object_id, rows)
            self._reopen_changed(ch, analyst)
            self.refresh_fused(ch.objects)
        f = self.fused.get(int(object_id))
        ch.message = (f"Saved: {len(rows)} proposal(s) accepted as observations of #{object_id}"
                      + (f"; #{object_id} now {f.n_obs} obs, ±{f.sigma_m:.2f} m" if f else "") + ".")
        self._notify(ch, f"{analyst} accepted {len(rows)} proposals of #{object_id}")
        return ch

    def reject_proposal(self, object_id: int, camera: str, frame: int, analyst: str = "") -> int:
        """Drop the proposal of `object_id` at (camera, frame) (it does not come back in later runs); nothing is
        stored but the audit log's note of it when `analyst` is given. Returns how many were dropped (0 or 1)."""
        key = (str(camera), int(frame))
        here = self.proposals_of(object_id)
        n = int(((here["camera"] == key[0]) & (here["frame"] == key[1])).sum()) if len(here) else 0
        if not n:
            return 0
        with self.lock:
            self._rejected.setdefault(int(object_id), set()).add(key)
        if analyst:
            self.log_export(analyst, "proposal.reject", {"object_id": int(object_id), "camera": key[0],
                                                         "frame": key[1]})
        self._notify(None, f"a proposal of #{object_id} rejected", data=False)
        return n

    def set_auto_accept(self, analyst: str, on: bool) -> str:
        """The option that accepts proposals as soon as they are found (for everyone; in the audit log)."""
        self._need_analyst(analyst)
        on = bool(on)
        if on == self.auto_accept:
            return ""
        self.auto_accept = on
        with self.lock:
            self.session.log_settings(analyst, {"auto_accept": not on}, {"auto_accept": on})
        self._notify(None, f"{analyst} turned automatic accepting of proposals {'on' if on else 'off'}", data=False)
        return f"Proposals are {'now accepted automatically' if on else 'no longer accepted automatically'}."

    # -- review ------------------------------------------------------------------------------------------------
    def review_object(self, analyst: str, object_id: int, action: str, reason: str = "", comment: str = "") -> str:
        """A review action (`geoloc.review`: submit, confirm, reject, send_back, reopen) on an object, saved."""
        self._need_analyst(analyst)
        with self.writing():
            ch = self.session.review(analyst, object_id, action, reason=reason, comment=comment)
            self.refresh_fused(ch.objects)
        self._notify(ch, f"{analyst}: {action} #{object_id}")
        o = self.session.objects[int(object_id)]
        return f"Saved: #{object_id} {ACTION_LABELS[action]} → {STATUS_LABELS[o.review_status]}."

    def add_comment(self, analyst: str, object_id: int, text: str) -> str:
        self._need_analyst(analyst)
        with self.writing():
            ch = self.session.add_comment(analyst, object_id, text)
        self._notify(ch, f"{analyst} commented on #{object_id}")
        return f"Saved: comment on #{object_id}."

    # -- queries ------------------------------------------------------------------------------------------------
    def _best(self, observations):
        """The most precise (smallest sigma) usable observation of those given, or None."""
        obs = [o for o in observations if not o.deleted and o.status == "ok" and o.camera in self.cameras]
        return min(obs, key=lambda o: (o.sigma_m if np.isfinite(o.sigma_m) else 1e9)) if obs else None

    def best_frame(self, object_id: int) -> tuple[str, int] | None:
        """(camera, frame) of the object's most precise observation (smallest sigma), if any."""
        best = self._best(self.session.observations_of(object_id))
        return None if best is None else (best.camera, best.frame)

    def review_items(self) -> list:
        """Every live object as the review queue sees it (`geoloc.review.ReviewItem`): its `t_us` is the time of its
        most precise observation (the frame `best_frame` jumps to), so the queue runs along the drive; `returned`:
        a draft a reviewer sent back."""
        from geoloc.review import ReviewItem

        with self.lock:  # a consistent snapshot
            objs = self.session.live_objects()
            n_obs = {oid: f.n_obs for oid, f in self.fused.items()}
            by_object: dict[int, list] = {}
            for o in self.session.observations.values():
                by_object.setdefault(o.object_id, []).append(o)
        items = []
        for o in objs:
            best = self._best(by_object.get(o.id, []))
            items.append(ReviewItem(o.id, o.review_status, n_obs.get(o.id, 0), None if best is None else best.t_us,
                                    returned=o.review_status == "draft" and bool(o.reviewed_by)))
        return items

    def object_rows(self) -> list[dict]:
        """One dict per live object, newest first: id, kind, code, note, n_obs, sigma, error vs truth, by."""
        out = []
        for o in sorted(self.session.live_objects(), key=lambda o: -o.id):
            f = self.fused.get(o.id)
            out.append({"id": o.id, "kind": o.kind, "code": o.sign_code, "note": o.note,
                        "n_obs": f.n_obs if f else 0, "sigma_m": f.sigma_m if f else float("nan"),
                        "error_m": f.error_m if f else float("nan"), "truth_id": f.truth_id if f else "",
                        "by": o.created_by, "review": o.review_status, "disagrees": bool(f and f.disagrees)})
        return out

    def fused_frame(self) -> pd.DataFrame:
        """`object_id, error_m, truth_id` of every fused object (what the error analysis needs of them)."""
        with self.lock:
            fused = list(self.fused.values())
        return pd.DataFrame({"object_id": [f.object_id for f in fused], "error_m": [f.error_m for f in fused],
                             "truth_id": [f.truth_id for f in fused]}, columns=["object_id", "error_m", "truth_id"])

    def analysis_pngs(self) -> dict[str, bytes]:
        """The error-analysis PNGs of the session as it is now (also what the report carries)."""
        from geoloc.analysis import analysis_pngs

        with self.lock:
            obs = self.session.observations_frame()
        return analysis_pngs(obs, self.fused_frame(), self.truth, self.track, self.latency_ms)

    def error_analysis(self) -> dict:
        """The session's error analysis as it is now: `pngs` (as `analysis_pngs`), `errors` ({"per observation":
        summary, "fused objects": summary} of `geoloc.analysis.error_summary`, None without truth) and `spread`
        (`geoloc.analysis.spread_table`: objects observed twice or more)."""
        from geoloc.analysis import analysis_pngs, error_summary, error_tables, spread_table

        with self.lock:
            obs = self.session.observations_frame()
        fused = self.fused_frame()
        errors = None
        if self.truth is not None:
            per_obs, per_obj = error_tables(obs, fused, self.truth, self.track, self.latency_ms)
            errors = {"per observation": error_summary(per_obs["error_m"]),
                      "fused objects": error_summary(per_obj["error_m"])}
        return {"pngs": analysis_pngs(obs, fused, self.truth, self.track, self.latency_ms), "errors": errors,
                "spread": spread_table(obs)}

    def estimate_latency(self):
        """The GNSS latency estimated from the stored clicks (`geoloc.analysis.session_latency`); kept for
        `latency_status` (whether the drive can tell it)."""
        from geoloc.analysis import session_latency

        with self.lock:
            obs = self.session.observations_frame()
        est = session_latency(self.rig, self.track, obs)
        self._latency_estimate = est
        self._notify(None, "latency estimated", data=False)
        return est

    def live_estimates(self) -> pd.DataFrame:
        """One row per live object with a fused position, in memory (the map's estimates): object fields, fused
        position and 1-sigma, review status, error against truth."""
        cols = ["object_id", "kind", "sign_code", "lat", "lon", "e_utm33", "n_utm33", "sigma_m", "n_obs",
                "review_status", "error_m", "truth_id", "note", "analyst", "reviewed_by", "method",
                "height_above_road_m", "nvdb_link"]
        with self.lock:
            fused = list(self.fused.values())
            objs = {o.id: o for o in self.session.live_objects()}
        rows = []
        for f in fused:
            o = objs.get(f.object_id)
            if o is None or not (np.isfinite(f.lat) and np.isfinite(f.lon)):
                continue
            rows.append({"object_id": o.id, "kind": o.kind, "sign_code": o.sign_code, "lat": f.lat, "lon": f.lon,
                         "e_utm33": f.e_utm33, "n_utm33": f.n_utm33, "sigma_m": f.sigma_m, "n_obs": f.n_obs,
                         "review_status": o.review_status, "error_m": f.error_m, "truth_id": f.truth_id,
                         "note": o.note, "analyst": o.created_by, "reviewed_by": o.reviewed_by,
                         "method": f.method, "height_above_road_m": f.height_above_road_m, "nvdb_link": o.nvdb_id})
        df = pd.DataFrame(rows, columns=cols)
        return df.sort_values("object_id", kind="stable").reset_index(drop=True)

    def state_key(self) -> tuple:
        """Changes whenever anything the estimates, the matches or the map show may have changed."""
        return (self.data_version, self.session.version, self.mode, self.latency_ms)

    def nvdb_matches(self, estimates: pd.DataFrame | None = None) -> pd.DataFrame:
        """`geoloc.matching.match_estimates` of the signs not rejected against the NVDB sign points, with the
        report's radius and threshold: the `matched` and `missing_in_nvdb` rows (cached per `state_key`)."""
        from geoloc.matching import match_estimates

        key = self.state_key()
        cached = self._matches
        if estimates is None and cached is not None and cached[0] == key:
            return cached[1]
        est = self.live_estimates() if estimates is None else estimates
        empty = pd.DataFrame(columns=["outcome", "object_id", "offset_m"])
        m = empty
        if self.nvdb_data.available and len(est):
            use = est[(est["kind"] == "sign") & (est["review_status"] != "rejected")]
            if len(use):
                use = use[["object_id", "e_utm33", "n_utm33", "sigma_m", "n_obs", "sign_code", "nvdb_link"]]
                m = match_estimates(use, self.nvdb_data.points, radius_m=MATCH_RADIUS_M,
                                    threshold_m=MATCH_THRESHOLD_M)
                m = m[m["outcome"].isin(["matched", "missing_in_nvdb"])].reset_index(drop=True)
        if estimates is None:
            self._matches = (key, m)
        return m

    def nvdb_offsets(self, matches: pd.DataFrame | None = None) -> dict[int, float]:
        """object_id -> metres to its matched NVDB sign (objects without a match are absent)."""
        m = self.nvdb_matches() if matches is None else matches
        if not len(m):
            return {}
        m = m[m["outcome"] == "matched"]
        return {int(o): float(x) for o, x in zip(m["object_id"], m["offset_m"], strict=True)}

    def estimates_frame(self) -> pd.DataFrame:
        """`session_estimates` of the committed store, with `error_m`, `truth_id` and `nvdb_offset_m`: what every
        export of the estimates starts from."""
        df = session_estimates(self.session.location, **self.fusion)
        with self.lock:
            fused = dict(self.fused)
        df["error_m"] = [fused[o].error_m if o in fused else np.nan for o in df["object_id"]]
        df["truth_id"] = [fused[o].truth_id if o in fused else "" for o in df["object_id"]]
        offsets = self.nvdb_offsets()
        df["nvdb_offset_m"] = [offsets.get(int(o), np.nan) for o in df["object_id"]]
        return df

    # -- the NVDB worklist (issue 12, `geoloc.worklist`) --------------------------------------------------------
    def worklist(self) -> pd.DataFrame:
        """The NVDB sign points seen along the drive in driving order with the frame where each is best seen
        (`geoloc.worklist.plan_worklist`, computed once per latency setting), and each one's `status` and linked
        `object_id` from the session (`worklist_status`). Empty without NVDB data."""
        from geoloc.worklist import WORKLIST_COLUMNS, plan_worklist, worklist_status

        if not self.nvdb_data.available:
            return worklist_status(pd.DataFrame(columns=WORKLIST_COLUMNS), {}, {})
        with self._seen_lock:
            lat_ms = self.latency_ms
            if self._worklist_plan is None or self._worklist_plan[0] != lat_ms:
                self._worklist_plan = (lat_ms, plan_worklist(self.rig, self.track, self.cameras,
                                                             self.nvdb_data.points, lat_ms))
            plan = self._worklist_plan[1]
        with self.lock:
            links = {o.nvdb_id: o.id for o in sorted(self.session.live_objects(), key=lambda o: o.id) if o.nvdb_id}
            marks = self.session.nvdb_mark_map()
        return worklist_status(plan, links, marks)

    def worklist_item(self, nvdb_id) -> dict:
        """One row of `worklist()` as a dict; InputError when the NVDB sign is not on it."""
        items = self.worklist()
        row = items[items["nvdb_id"] == str(nvdb_id).strip()]
        if not len(row):
            raise InputError(f"NVDB sign {nvdb_id} is not on this drive's worklist (never in a camera's view)",
                             where="nvdb_id")
        return row.iloc[0].to_dict()

    def worklist_click(self, analyst: str, nvdb_id, camera: str, frame: int, u: float, v: float) -> ClickResult:
        """A click on the real base of NVDB sign `nvdb_id`: an observation of the object linked to it, or of a new
        sign object linked to it whose sign code starts as NVDB's (the analyst corrects it if the sign differs)."""
        item = self.worklist_item(nvdb_id)
        oid = item["object_id"]
        if pd.notna(oid):
            return self.add_click(analyst, camera, frame, u, v, object_id=int(oid))
        return self.add_click(analyst, camera, frame, u, v, new_object={
            "kind": "sign", "sign_code": str(item["sign_codes"] or "")[:40], "nvdb_id": str(item["nvdb_id"])})

    def mark_nvdb(self, analyst: str, nvdb_id, mark: str, note: str = "") -> Change:
        """Mark NVDB sign `nvdb_id` `not_present` or `skipped` (or clear it with ''): undoable, in the audit log,
        and used by the report (`not_seen.csv`'s worklist_mark, status not_present in nvdb_review.csv)."""
        self._need_analyst(analyst)
        self.worklist_item(nvdb_id)
        with self.writing():
            ch = self.session.set_nvdb_mark(analyst, nvdb_id, mark, note)
        self._notify(ch, f"{analyst} marked NVDB {nvdb_id} {mark or 'unmarked'}")
        return ch

    # -- the NVDB report --------------------------------------------------------------------------------------
    def seen_mask(self) -> np.ndarray | None:
        """Which NVDB rows a camera had in view during the drive (computed once, thread-safe)."""
        with self._seen_lock:
            if self._seen is None and self.nvdb_data.available:
                self._seen = seen_mask(self.rig, self.track, self.cameras, self.nvdb_data.signs)
            return self._seen

    def write_report(self, out_dir, analyst: str, session_name: str | None = None, *,
                     capture_date_iso: str | None = None, include_unreviewed: bool = False, skriv: bool = False,
                     radius_m: float = MATCH_RADIUS_M, threshold_m: float = MATCH_THRESHOLD_M,
                     progress: Callable[[str], None] | None = None) -> dict:
        """The NVDB correction report of the committed session into `out_dir` (`nvdb_report`): the capture date
        from the track unless given, the camera view checked along the drive, the error plots when there is truth,
        and an `export.report` entry in the audit log."""
        self._need_analyst(analyst)
        seen = self.seen_mask()
        if progress and seen is not None:
            progress(f"report: {int(seen.sum())} of {len(seen)} NVDB objects were in a camera's view")
        summary = nvdb_report(session_estimates(self.session.location, **self.fusion), self.nvdb_data, out_dir,
                              session_name or self.session_name, analyst, seen=seen, progress=progress,
                              capture_date=capture_date_iso or capture_date(self.track),
                              include_unreviewed=include_unreviewed, skriv=skriv, radius_m=radius_m,
                              threshold_m=threshold_m, plots=self.analysis_pngs() if self.truth is not None else None,
                              marks=self.session.nvdb_mark_map())
        self.log_export(analyst, "export.report", {
            k: summary.get(k) for k in ("matched", "to_correct", "corrections_written", "missing_in_nvdb",
                                        "not_seen", "plots")})
        if progress:
            progress(report_line(summary, out_dir))
        return summary

    def close(self) -> None:
        """Stop the 3D worker; close the session store and the recording's frame sources."""
        self._refiner.stop()
        self._proposer.stop()
        if self._publisher is not None:
            self._publisher.stop()
        self.session.close()
        close = getattr(self.recording, "close", None)
        if close is not None:
            close()

    def log_export(self, analyst: str, what: str, detail: dict) -> None:
        if analyst and not self.session.readonly:
            with self.lock:
                self.session.log_event(analyst, what, detail)


class _Worker:
    """What the workflow's two background threads share: one daemon thread started on first request, a condition
    guarding `_pending` (the requests), `_busy` and `_stopped`, the time of the last request (`_last`), waiting
    until requests settle, `wait_idle` and `stop`. Subclasses set `_pending` and write `_run`."""

    def __init__(self, name: str):
        self._name = name
        self._cond = threading.Condition()
        self._pending = set()
        self._last = 0.0  # time.monotonic() of the last request
        self._busy = False
        self._stopped = False
        self._thread: threading.Thread | None = None

    def _requested_locked(self) -> None:
        """Call with `_cond` held after adding a request: note its time, start the thread if needed, wake it."""
        self._last = time.monotonic()
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
            self._thread.start()
        self._cond.notify_all()

    def _wait_settled_locked(self, settle_s: float) -> bool:
        """Call with `_cond` held: wait for a request and then for `settle_s` without a newer one; False once
        stopped."""
        while True:
            if self._stopped:
                return False
            if self._pending:
                left = self._last + settle_s - time.monotonic()
                if left <= 0:
                    return True
                self._cond.wait(left)
            else:
                self._cond.wait()

    def _run(self) -> None:
        raise NotImplementedError

    def wait_idle(self, timeout_s: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: not self._pending and not self._busy, timeout=timeout_s)

    def stop(self, timeout_s: float = 10.0) -> None:
        """End the thread: nothing new starts, a proposals run in flight sees `cancel()` and returns, a 3D fit in
        flight finishes; waits up to `timeout_s` for it, so that no worker is inside OpenCV or the store when the
        caller closes the store or the interpreter exits (a native thread still running at exit can abort the
        process: "terminate called without an active exception")."""
        with self._cond:
            self._stopped = True
            self._pending.clear()
            self._cond.notify_all()
            thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)


class _Refiner(_Worker):
    """One background thread that runs `fn(object_ids)` for the objects queued since its last run (coalesced: a
    burst of clicks on one object costs one 3D fit). Started on first use; `stop` ends it."""

    SETTLE_S = 0.3  # wait this long after the last request: a burst of clicks costs one fit, not one per click

    def __init__(self, fn: Callable):
        super().__init__("geoloc-3d-fusion")
        self._fn = fn
        self._pending: set[int] = set()

    def queue(self, ids) -> None:
        with self._cond:
            if self._stopped:
                return
            if ids is None:
                self._pending.add(-1)  # -1: everything
            else:
                self._pending.update(int(i) for i in ids)
            self._requested_locked()

    def _run(self) -> None:
        while True:
            with self._cond:
                if not self._wait_settled_locked(self.SETTLE_S):
                    return
                ids = None if -1 in self._pending else sorted(self._pending)
                self._pending.clear()
                self._busy = True
            try:
                self._fn(ids)
            except Exception as exc:  # a failed 3D step leaves the ground-plane estimates in place
                print(f"geoloc: 3D fusion failed: {exc}")
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()

class _Publisher(_Refiner):
    """One background thread publishing the NVDB matches to a PostgreSQL store's GIS table, once changes settle."""

    SETTLE_S = 1.0

    def __init__(self, fn: Callable):
        super().__init__(fn)
        self._name = "geoloc-gis-publish"


class _Proposer(_Worker):
    """One background thread running `fn(object_id, analyst, cancel)` for queued objects, one at a time, oldest
    request first, once no request came for `settle_s` (while the analyst is clicking, clicks have the CPU). Any
    newer request makes the run in flight's `cancel()` True: a newer one for the same object replaces it, a run
    stopped for another object's click is queued again. Started on first use; `stop` ends it."""

    def __init__(self, fn: Callable, settle_s: float = 0.5):
        super().__init__("geoloc-proposals")
        self._fn = fn
        self.settle_s = settle_s
        self._pending: dict[int, str] = {}  # object id -> analyst (insertion order: oldest first)
        self._gen: dict[int, int] = {}
        self._tick = 0  # requests so far

    def queue(self, object_id: int, analyst: str = "") -> None:
        with self._cond:
            if self._stopped:
                return
            self._pending.pop(object_id, None)
            self._pending[object_id] = analyst
            self._gen[object_id] = self._gen.get(object_id, 0) + 1
            self._tick += 1
            self._requested_locked()

    def _next(self):
        """(object id, analyst, generation, tick) of the next run once requests settled; None when stopped."""
        with self._cond:
            if not self._wait_settled_locked(self.settle_s):
                return None
            oid = next(iter(self._pending))
            analyst = self._pending.pop(oid)
            self._busy = True
            return oid, analyst, self._gen[oid], self._tick

    def _run(self) -> None:
        while (job := self._next()) is not None:
            oid, analyst, gen, tick = job

            def cancel(oid=oid, gen=gen, tick=tick) -> bool:
                return self._stopped or self._tick != tick or self._gen.get(oid) != gen

            try:
                self._fn(oid, analyst, cancel)
            except Exception as exc:  # no proposals this time; the clicks and estimates are untouched
                print(f"geoloc: proposals for #{oid} failed: {exc}")
            finally:
                with self._cond:
                    self._busy = False
                    if not self._stopped and self._tick != tick and self._gen.get(oid) == gen \
                            and oid not in self._pending:
                        self._pending[oid] = analyst  # stopped for someone else's click: again, later
                    self._cond.notify_all()


def report_line(summary: dict, out_dir) -> str:
    """One line saying what a report holds."""
    lo = summary["left_out"]
    return (f"report: {summary['matched']} matched, {summary['to_correct']} to correct, "
            f"{summary['corrections_written']} features in nvdb_corrections.geojson "
            f"({lo['not_confirmed']} left out as not confirmed, {lo['version_unknown']} for unknown version), "
            f"{summary['missing_in_nvdb']} missing in NVDB, {summary['not_seen']} not seen"
            + ("" if summary["view_checked"] else " (camera view not checked: give --recording)")
            + f"; wrote {out_dir}")


def open_workflow(session_dir, readonly: bool = False, default_analyst: str = "",
                  db: str | None = None) -> SessionWorkflow:
    """The workflow of an existing session folder (its recording from session.json), for the CLI; `db`: the
    session's store is this PostgreSQL database (postgresql://...) instead of the folder's session.sqlite."""
    from geoloc.recording import open_recording

    session_dir = Path(session_dir)
    cfg = read_config(session_dir)
    if cfg is None:
        raise InputError("not an annotator session (no session.json)", str(session_dir))
    rec = open_recording(recording_path(session_dir, cfg), cache="off")
    session = Session(check_db_url(db) if db else sqlite_path(session_dir), readonly=readonly)
    return SessionWorkflow(session_dir, rec, session, dict(cfg["settings"]), default_analyst)
