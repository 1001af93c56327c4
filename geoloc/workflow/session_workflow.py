"""`SessionWorkflow`: one open session over its recording, its state (settings, fused estimates, listeners),
the write lock and notifications; the commands and queries are its mixins, one concept per module of
`geoloc.workflow`. `open_workflow` opens one from a session folder."""


from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pandas as pd

from geoloc import status as st
from geoloc.errors import InputError
from geoloc.evaluate import nearest_truth
from geoloc.session import (
    Change,
    Session,
    StoreError,
    check_db_url,
    merged_settings,
    read_config,
    recording_path,
    sqlite_path,
    store_part,
    write_config,
)
from geoloc.vocab import (
    FUSE_METHODS,
    MAX_LATENCY_MS,
    MODES,
    TRUTH_MATCH_M,
)
from geoloc.workflow.calibration import CalibrationCommands
from geoloc.workflow.commands import WriteCommands
from geoloc.workflow.fusion import estimates_key, fuse_objects, locate_observations
from geoloc.workflow.gis import GisPublishing
from geoloc.workflow.matching import NvdbCommands
from geoloc.workflow.proposals import ProposalCommands
from geoloc.workflow.queries import Queries
from geoloc.workflow.recording_data import load_nvdb, load_truth
from geoloc.workflow.records import (
    DEFAULT_FUSE_METHOD,
    Fused,
    Outcome,
)
from geoloc.workflow.reporting import ReportCommands
from geoloc.workflow.view import live_object
from geoloc.workflow.workers import _Proposer, _Refiner

log = logging.getLogger(__name__)


class SessionWorkflow(WriteCommands, ProposalCommands, NvdbCommands, Queries, ReportCommands, GisPublishing,
                      CalibrationCommands):
    """One open session over its recording (see the module docstring)."""

    def __init__(self, session_dir, recording, session: Session, settings: dict, default_analyst: str = "",
                 fuse_method: str = DEFAULT_FUSE_METHOD):
        if fuse_method not in FUSE_METHODS:
            raise InputError(f"fuse method must be one of {', '.join(FUSE_METHODS)}", where="fuse_method")
        self.fuse_method = fuse_method
        self.session_dir = Path(session_dir)
        self.recording = recording
        self.session = session
        # the store's settings (mode, latency, calibration: every process of a team session shares them) over
        # session.json's copy; `_settings_version`: the store's `settings_version` these are
        self.settings = merged_settings(settings, session.stored_settings)
        self._settings_version = session.settings_version
        self._settings_gen = 0  # counts the settings this workflow located with (`_use_settings`)
        self.default_analyst = default_analyst
        self.rig = recording.rig
        self.track = recording.track
        self.cameras = dict(recording.cameras)
        self.lock = threading.RLock()
        self.fused: dict[int, Fused] = {}
        self._fused_gen = 0
        self._view = None  # the last `view()`, rebuilt on first read after a change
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
        self._refiner = _Refiner(self._refine_3d)
        # proposals (`geoloc.assist`): object id -> the "proposed" rows of its last run, and the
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
        if not session.readonly and session.stored_settings and store_part(settings) != session.stored_settings:
            self._copy_settings()  # the folder's copy follows the store (another process changed them meanwhile)
        self.refresh_fused(wait_3d=True)
        # a PostgreSQL store shared with other annotators tells what they changed (never called for SQLite)
        session.external_listeners.append(self._changed_elsewhere)
        # ... and with PostGIS it shows the NVDB matches to QGIS (gis_nvdb_matches), published after each change
        self._start_publisher()

    def _changed_elsewhere(self, object_ids: set[int]) -> None:
        """Another process changed these objects in the shared store (or the connection was lost or is back,
        with no or all ids), or the settings (a calibration applied, a latency typed): take those, re-fuse, and
        tell everyone, so every client shows it."""
        if self._adopt_stored_settings():
            self.refresh_fused()
        elif object_ids:
            self.refresh_fused(object_ids)
        problem = self.write_problem
        self._notify(None, Outcome("not_saved", {"problem": str(problem)}) if problem
                     else Outcome("changed_elsewhere"))

    def check_analyst(self, analyst: str) -> None:
        """Raise the `InputError` that every write of the workflow raises without an analyst name: for a caller
        that must know before it acts (the app, before it picks what a delete or a rejection applies to)."""
        self._need_analyst(analyst)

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
        key = (self._settings_gen, self.latency_ms, source)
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
        return self._key_for(self.settings, self.rig)

    def _key_for(self, settings: dict, rig) -> str:
        """What the stored estimates are computed with, for `settings` located with `rig`."""
        p = Path(self.recording.path)
        return estimates_key(p / "rig.json", p / "track.csv", settings["mode"], float(settings["latency_ms"]),
                             settings.get("calibration") if rig is not self.recording.rig else None)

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

    def apply_settings(self, analyst: str, mode: str, latency_ms: float, latency_source: str = "analyst") -> Outcome:
        """Store the mode and the latency (`latency_source`: where that latency comes from, `geoloc.latency.
        LATENCY_SOURCES`; kept as it was when the latency does not change) and recompute every estimate:
        `settings.saved`, or `settings.unchanged` when mode and latency are what they were."""
        from geoloc.latency import LATENCY_SOURCES

        if mode not in MODES:
            raise InputError(f"mode must be one of {', '.join(MODES)}")
        if latency_source not in LATENCY_SOURCES:
            raise InputError(f"latency source must be one of {', '.join(LATENCY_SOURCES)}")
        latency_ms = float(latency_ms)
        if not np.isfinite(latency_ms) or abs(latency_ms) > MAX_LATENCY_MS:
            raise InputError(f"latency must be a number of milliseconds between -{MAX_LATENCY_MS:g} and "
                             f"{MAX_LATENCY_MS:g}")
        with self.lock:
            old = dict(self.settings)
            same = latency_ms == float(old.get("latency_ms", 0.0))
            new = {"mode": mode, "latency_ms": latency_ms,
                   "latency_source": self.latency_source if same else latency_source,
                   **{k: old[k] for k in ("calibration", "latency_before_calibration") if old.get(k)}}
            if {k: old.get(k) for k in ("mode", "latency_ms")} == {"mode": mode, "latency_ms": latency_ms}:
                return Outcome("settings.unchanged", {"mode": mode, "latency_ms": latency_ms})
            _ch, dt = self._change_settings(analyst, new, "settings.update", old, new,
                                            f"settings changed by {analyst}")
        out = Outcome("settings.saved", {"mode": mode, "latency_ms": latency_ms,
                                         "recomputed": len(self.session.observations), "seconds": dt})
        self._notify(None, Outcome("settings_changed", {"analyst": analyst}))
        return out

    def _change_settings(self, analyst: str, new: dict, what: str, old_logged: dict, new_logged: dict,
                         reason: str, undo_of: int | None = None, redo_of: int | None = None,
                         check=None) -> tuple[Change, float]:
        """Make `new` the session's settings: in the store, in one transaction, the audit row `what` (old_logged
        -> new_logged), the settings kept there and every estimate recomputed from its stored pixel with them
        (all or nothing: on a StoreError nothing changed, here or in the store); then locate and fuse with them,
        and write session.json's copy. `check`: see `Session.change_settings`. Returns (the Change, seconds the
        recompute took)."""
        with self.writing():
            rig = self._calibrated_rig(new)
            mode, latency_ms = new["mode"], float(new["latency_ms"])

            def locate(df):
                return locate_observations(rig, self.track, df, mode, latency_ms)

            t0 = time.perf_counter()
            ch = self.session.change_settings(analyst, what, old_logged, new_logged, store_part(new), locate,
                                              self._key_for(new, rig), reason, undo_of, redo_of, check)
            self._use_settings(new, rig)
            dt = time.perf_counter() - t0
            self.refresh_fused()
        self._copy_settings()
        return ch, dt

    def _use_settings(self, settings: dict, rig) -> None:
        """Locate with `settings` and `rig` from now on (what depends on them is made again when next asked)."""
        self.settings, self.rig = dict(settings), rig
        self._settings_gen += 1
        self._settings_version = self.session.settings_version
        self._worklist_plan, self._seen, self._suggested = None, None, {}

    def _copy_settings(self) -> None:
        """session.json's copy of the settings (the store holds them): for a person reading the folder and for
        tools of before; a failure to write it loses nothing (the store has them) and is logged."""
        try:
            write_config(self.session_dir, self.recording.path, self.settings)
        except StoreError as exc:
            log.warning("session.json not updated (the store holds the settings): %s", exc)

    def _adopt_stored_settings(self) -> bool:
        """Another process changed the settings in the shared store: take them (their estimates were recomputed
        in the same transaction). True when they differ from this workflow's."""
        with self.lock:
            if self.session.settings_version == self._settings_version:
                return False
            new = merged_settings(self.settings, self.session.stored_settings)
            if new == self.settings:
                self._settings_version = self.session.settings_version
                return False
            self._use_settings(new, self._calibrated_rig(new))
        if not self.session.readonly:
            self._copy_settings()
        return True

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
            obs_version, gen, fusion = self.session.version, self._settings_gen, self.fusion
        df = fuse_objects(self.session, ids, **fusion)
        with self.lock:
            if self.session.version != obs_version or self._settings_gen != gen:  # the store or the settings
                # moved on meanwhile: fit these again from them
                self._refiner.queue(ids)
                return
            self._put_fused(df, ids)
        self._notify(None, Outcome("estimates_3d"))

    def _put_fused(self, df: pd.DataFrame, ids) -> None:
        """Replace the fused entries of `ids` (None: all) with the rows of `df` (a `fuse_objects` table)."""
        # copy on write: a reader without the lock (a view, a test) sees the old dict or the new, never a half
        drop = set(ids or ())
        fused = {} if ids is None else {k: f for k, f in self.fused.items() if k not in drop}
        self._fused_gen += 1  # the view's key: a new view after every change of the fused estimates
        df = df[df["n_obs"] > 0]
        if len(df) == 0:
            self.fused = fused
            return
        kinds = [self.session.objects[int(i)].kind for i in df["object_id"]]
        errs, tids = nearest_truth(df["lat"].to_numpy(float), df["lon"].to_numpy(float), kinds, self.truth,
                                   TRUTH_MATCH_M)
        for c, default in (("method", "ground"), ("height_m", np.nan), ("height_above_road_m", np.nan),
                           ("parallax_deg", np.nan), ("ground_3d_flag", False), ("sigma_calibration_m", np.nan)):
            if c not in df.columns:
                df = df.assign(**{c: default})
        col = {c: df[c].to_numpy() for c in ("object_id", "lat", "lon", "sigma_m", "n_obs", "cov_ee", "cov_en",
                                              "cov_nn", "status", "e_utm33", "n_utm33", "method", "height_m",
                                              "height_above_road_m", "parallax_deg", "ground_3d_flag",
                                              "sigma_calibration_m")}
        for k in range(len(df)):
            oid = int(col["object_id"][k])
            fused[oid] = Fused(
                oid, float(col["lat"][k]), float(col["lon"][k]), float(col["sigma_m"][k]), int(col["n_obs"][k]),
                (float(col["cov_ee"][k]), float(col["cov_en"][k]), float(col["cov_nn"][k])),
                str(col["status"][k]), float(errs[k]), tids[k], float(col["e_utm33"][k]),
                float(col["n_utm33"][k]), str(col["method"][k]), float(col["height_m"][k]),
                float(col["height_above_road_m"][k]), float(col["parallax_deg"][k]),
                bool(col["ground_3d_flag"][k] is True or col["ground_3d_flag"][k] == 1),
                float(col["sigma_calibration_m"][k]))
        self.fused = fused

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
        self._notify(None, Outcome("not_saved", {"problem": str(problem)}) if problem else Outcome("reloaded"))

    @property
    def write_problem(self) -> StoreError | None:
        """The last write's failure, until a write succeeds again (the status line keeps saying so)."""
        return getattr(self.session, "write_problem", None)

    # -- notifications ----------------------------------------------------------------------------------------
    def _notify(self, change: Change | None, notice: Outcome, data: bool = True) -> None:
        """Tell the listeners, as fn(change, notice), `notice` an `Outcome` (one of `OUTCOMES`' notices);
        `version` counts every notice (the app redraws), `data_version` those that may change estimates, matches
        or the map (`state_key`): new proposals are not such a change."""
        self.version += 1
        if data:
            self.data_version += 1
            if getattr(self, "_publisher", None) is not None:
                self._publisher.queue(None)
        for fn in list(self.listeners):
            try:
                fn(change, notice)
            except Exception as exc:  # a broken listener must not break the write path
                log.exception("a listener failed: %s", exc)

    def _after(self, change: Change, notice: Outcome) -> None:
        if change.objects:
            with self.writing():
                self._reopen_changed(change)
                self.refresh_fused(change.objects)
        self._notify(change, notice)

    def _reopen_changed(self, change: Change, analyst: str | None = None) -> None:
        """A confirmed object whose observations or fields changed goes back to "needs review" (a review action of
        its own, with a comment saying why): what the reviewer confirmed is no longer what is stored."""
        for oid in sorted(change.objects):
            o = live_object(self.session.objects, oid)
            if o is None or o.review_status != "confirmed":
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



DEFAULT_MODE = "precise"  # a new session's mode (`geoloc.vocab.MODES`): the paper's method is opt-in


def new_session_settings(meta: dict | None) -> tuple[dict, str]:
    """A new session's settings (`mode`, `latency_ms`, `latency_source`) and why that latency, as a code:
    `declared` (the recording's `gnss_latency_ms`: the car's calibrated latency; the simulator writes one estimated
    from its own clicks, never its truth), else 0 ms unset: `unobservable` (the recording says this drive cannot
    tell it) or `undeclared`."""
    from geoloc.latency import declared_latency

    declared, observable, _ = declared_latency(meta or {})
    if declared is not None:
        return {"mode": DEFAULT_MODE, "latency_ms": declared, "latency_source": "recording"}, "declared"
    return ({"mode": DEFAULT_MODE, "latency_ms": 0.0, "latency_source": "unset"},
            "unobservable" if observable is False else "undeclared")


def open_workflow(session_dir, readonly: bool = False, default_analyst: str = "", db: str | None = None, *,
                  recording=None, session: Session | None = None) -> SessionWorkflow:
    """The workflow of an existing session folder (its recording from session.json); `db`: the session's store is
    this PostgreSQL database (postgresql://...) instead of the folder's session.sqlite. `recording` / `session`:
    an open `Recording` / `Session` to use (the app opens them itself, with its frame cache and its lock); by
    default the session's own recording is opened without a frame cache (the CLI)."""
    from geoloc.recording import open_recording

    session_dir = Path(session_dir)
    cfg = read_config(session_dir)
    if cfg is None:
        raise InputError("not an annotator session (no session.json)", str(session_dir))
    rec = recording if recording is not None else open_recording(recording_path(session_dir, cfg), cache="off")
    if session is None:
        session = Session(check_db_url(db) if db else sqlite_path(session_dir), readonly=readonly)
    return SessionWorkflow(session_dir, rec, session, dict(cfg["settings"]), default_analyst)
