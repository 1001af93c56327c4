"""What all analysts share: the recording, the session store, the settings and the fused estimates.

No viser here and no geometry: clicks are located by `geoloc.locate.locate_arrays`, objects fused by
`geoloc.locate.fuse` (through `geoloc.session`), overlays projected by `annotator.overlays` with
`geoloc.project`. Every method that changes something writes through `geoloc.session.Session` (committed
before it returns) and then tells the listeners (the app redraws everyone's lists).
"""

from __future__ import annotations

import threading
import time
from collections import defaultdict, deque
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from annotator.state import ClientState
from annotator.text import plain
from geoloc import geodesy
from geoloc import status as st
from geoloc.errors import InputError
from geoloc.locate import locate_arrays
from geoloc.session import (
    KINDS,
    MODES,
    Change,
    Session,
    StoreError,
    UndoError,
    estimates_key,
    fuse_objects,
    locate_observations,
    write_config,
)

TRUTH_MATCH_M = 5.0  # a fused object is compared with the nearest CPOS truth object of its kind within this

REFUSALS = {
    st.OUTSIDE_IMAGE: "Not stored: the click is outside the image.",
    st.OUTSIDE_FIELD: "Not stored: that pixel is outside the camera model's valid field of view.",
    st.ABOVE_HORIZON: "Not stored: that point is above the horizon (its ray meets no ground within 500 m). "
                      "Click where the pole meets the ground.",
    st.NO_POSE: "Not stored: there is no GNSS position at this frame's time.",
    st.CAR_MASK: "Not stored: that is the car's bonnet (the rig's car-mask). Click on the road.",
    st.BEHIND_CAMERA: "Not stored: that point is behind the camera.",
}


class Stats:
    """Server-side timings (seconds) per operation, for the benchmark and the log."""

    def __init__(self, keep: int = 5000):
        self._d: dict[str, deque] = defaultdict(lambda: deque(maxlen=keep))
        self._lock = threading.Lock()

    def add(self, name: str, seconds: float) -> None:
        with self._lock:
            self._d[name].append(seconds)

    def values(self, name: str) -> np.ndarray:
        with self._lock:
            return np.array(self._d.get(name, ()), dtype=float)

    def clear(self) -> None:
        with self._lock:
            self._d.clear()


@dataclass
class ClickResult:
    ok: bool
    message: str
    change: Change | None = None
    label: str = ""
    u: float = float("nan")
    v: float = float("nan")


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


@dataclass
class Workspace:
    session_dir: Path
    recording: object  # geoloc.recording.Recording
    session: Session
    settings: dict
    default_analyst: str = ""
    stats: Stats = field(default_factory=Stats)

    def __post_init__(self):
        self.rig = self.recording.rig
        self.track = self.recording.track
        self.cameras = dict(self.recording.cameras)
        self.lock = threading.RLock()
        self.fused: dict[int, Fused] = {}
        self._decodable: set[tuple[str, int]] = set()
        self.listeners: list = []
        self.version = 0
        self.messages: list[str] = []  # problems worth showing everyone (recording warnings, NVDB)
        self.truth = self._load_truth()
        self.nvdb = self._load_nvdb()
        self.ensure_estimates("system")
        self.refresh_fused()
        self._warm_up()

    def _warm_up(self) -> None:
        """First calls into the geometry code pay for imports, caches and car-mask decoding (~0.4 s): pay them
        at start-up, not on the analyst's first click."""
        from geoloc.project import world_to_pixel

        for name in self.cameras:
            cam = self.rig.camera(name)
            t = np.array([int(self.cameras[name].t_us[0])])
            uv = np.array([[cam.model.width / 2, cam.model.height * 0.75]])
            loc = locate_arrays(self.rig, self.track, name, t, uv, self.mode, self.latency_ms)
            world_to_pixel(self.rig, name, self.track, int(t[0]), loc.lat, loc.lon, 0.0, self.latency_ms)
            cam.car_mask()
        geodesy.geodesic_distance_m(63.0, 10.0, 63.001, 10.001)
        from geoloc.locate import fuse

        fuse(pd.DataFrame({"object_id": [0, 0], "lat": [63.0, 63.0], "lon": [10.0, 10.0], "cov_ee": [1.0, 1.0],
                           "cov_en": [0.0, 0.0], "cov_nn": [1.0, 1.0], "status": ["ok", "ok"]}))

    # -- loading --------------------------------------------------------------------------------------
    def _load_truth(self) -> pd.DataFrame | None:
        t = self.recording.truth
        if t is None or len(t) == 0:
            return None
        lat, lon = geodesy.latlon_from_utm33(t["e_utm33"].to_numpy(float), t["n_utm33"].to_numpy(float))
        return pd.DataFrame({"object_id": t["object_id"].astype(str).to_numpy(), "kind": t["kind"].astype(str),
                             "lat": lat, "lon": lon})

    def _load_nvdb(self) -> pd.DataFrame | None:
        d = self.recording.nvdb_dir
        if d is None:
            return None
        try:
            from geoloc.nvdb import load_cache

            signs, _ = load_cache(d)
        except (InputError, OSError, ValueError) as exc:
            self.messages.append(f"NVDB signs not shown: {exc}")
            return None
        if signs is None or len(signs) == 0:
            return None
        # sign points (type 95) carry the position; their plates (type 96, child_ids) carry the sign numbers
        codes_of = {}
        if "type_id" in signs.columns:
            plates = signs[signs["type_id"] == 96]
            codes_of = dict(zip(plates["nvdb_id"].astype(np.int64), plates["skiltnummer"].astype(str), strict=True))
            if (signs["type_id"] == 95).any():
                signs = signs[signs["type_id"] == 95]
        signs = signs[np.isfinite(signs["lat"].to_numpy(float)) & np.isfinite(signs["lon"].to_numpy(float))]
        codes = []
        for own, kids in zip(signs["skiltnummer"].astype(str), signs.get("child_ids", "").astype(str), strict=True):
            from_kids = [codes_of.get(int(k), "") for k in kids.replace(",", ";").split(";") if k.strip().isdigit()]
            codes.append(" + ".join(c for c in [own, *from_kids] if c and c != "nan"))
        eg = signs["egengeometri"] if "egengeometri" in signs.columns else pd.Series(True, index=signs.index)
        return pd.DataFrame({
            "nvdb_id": signs["nvdb_id"].to_numpy(), "lat": signs["lat"].to_numpy(float),
            "lon": signs["lon"].to_numpy(float), "code": np.array(codes, dtype=object),
            "text": signs.get("tekst", "").astype(str).to_numpy(),
            "own_geometry": eg.fillna(True).astype(bool).to_numpy()})

    # -- settings and estimates -----------------------------------------------------------------------------
    @property
    def mode(self) -> str:
        return self.settings["mode"]

    @property
    def latency_ms(self) -> float:
        return float(self.settings["latency_ms"])

    def _key(self) -> str:
        p = Path(self.recording.path)
        return estimates_key(p / "rig.json", p / "track.csv", self.mode, self.latency_ms)

    def ensure_estimates(self, analyst: str, reason: str = "calibration, track or settings changed") -> bool:
        """Recompute every stored click's estimate when what they depend on changed (pixels stay as stored)."""
        def fn(df):
            return locate_observations(self.rig, self.track, df, self.mode, self.latency_ms)

        ch = self.session.recompute(analyst, fn, self._key(), reason)
        return ch is not None

    def apply_settings(self, analyst: str, mode: str, latency_ms: float) -> str:
        if mode not in MODES:
            raise InputError(f"mode must be one of {', '.join(MODES)}")
        latency_ms = float(latency_ms)
        if not np.isfinite(latency_ms) or abs(latency_ms) > 2000:
            raise InputError("latency must be a number of milliseconds between -2000 and 2000")
        with self.writing():
            old = dict(self.settings)
            new = {"mode": mode, "latency_ms": latency_ms}
            if old == new:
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

    # -- fused estimates ----------------------------------------------------------------------------------------
    def refresh_fused(self, object_ids=None) -> None:
        with self.lock:
            ids = None if object_ids is None else [int(i) for i in object_ids]
            df = fuse_objects(self.session, ids)
            if ids is None:
                self.fused = {}
            else:
                for i in ids:
                    self.fused.pop(i, None)
            if len(df) == 0:
                return
            df = df[df["n_obs"] > 0]
            if len(df) == 0:
                return
            errs, tids = self._truth_errors(df)
            col = {c: df[c].to_numpy() for c in ("object_id", "lat", "lon", "sigma_m", "n_obs", "cov_ee", "cov_en",
                                                  "cov_nn", "status", "e_utm33", "n_utm33")}
            for k in range(len(df)):
                oid = int(col["object_id"][k])
                self.fused[oid] = Fused(
                    oid, float(col["lat"][k]), float(col["lon"][k]), float(col["sigma_m"][k]), int(col["n_obs"][k]),
                    (float(col["cov_ee"][k]), float(col["cov_en"][k]), float(col["cov_nn"][k])),
                    str(col["status"][k]), float(errs[k]), tids[k], float(col["e_utm33"][k]),
                    float(col["n_utm33"][k]))

    def _truth_errors(self, df: pd.DataFrame) -> tuple[np.ndarray, list[str]]:
        n = len(df)
        errs = np.full(n, np.nan)
        tids = [""] * n
        if self.truth is None or n == 0:
            return errs, tids
        t = self.truth
        lat = df["lat"].to_numpy(float)
        lon = df["lon"].to_numpy(float)
        # horizontal distance in the tangent plane at the estimate (sub-mm within the 5 m match radius)
        de, dn = geodesy.enu_from_latlon(lat[:, None], lon[:, None], t["lat"].to_numpy()[None, :],
                                         t["lon"].to_numpy()[None, :])
        d = np.hypot(de, dn)
        kinds = np.array([self.session.objects[int(i)].kind for i in df["object_id"]])
        d = np.where(kinds[:, None] == t["kind"].to_numpy()[None, :], d, np.inf)
        j = np.argmin(d, axis=1)
        best = d[np.arange(n), j]
        for k in range(n):
            if best[k] <= TRUTH_MATCH_M:
                errs[k] = best[k]
                tids[k] = str(t["object_id"].iloc[j[k]])
        return errs, tids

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
    def _notify(self, change: Change | None, text: str) -> None:
        self.version += 1
        for fn in list(self.listeners):
            try:
                fn(change, text)
            except Exception as exc:  # a broken listener must not break the write path
                print(f"annotator: listener failed: {exc}")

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

    # -- frames ----------------------------------------------------------------------------------------------
    def frame_jpeg(self, camera: str, frame: int) -> bytes | None:
        """The stored JPEG bytes of a frame, or None when it cannot be read. Each frame is test-decoded once (at
        1/8 size) before its bytes go to a browser; a frame that fails is decoded by its FrameSource, which
        marks it unreadable with the reason in `problems`."""
        from annotator.jpeg import decodable

        src = self.cameras[camera]
        data = src.jpeg_bytes(frame)
        if data is None:
            return None
        key = (camera, int(frame))
        if key not in self._decodable:
            if not decodable(data):
                src.image(frame)  # marks it unreadable, with the reason
                return None
            self._decodable.add(key)
        return data

    def frame_problem(self, camera: str, frame: int) -> str:
        src = self.cameras[camera]
        for p in reversed(src.problems):
            if f"frame {frame}:" in p or f"row {frame + 2}:" in p:
                return p
        return "the file is missing or not a JPEG"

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
    def click(self, state: ClientState, u: float, v: float) -> ClickResult:
        """A click at DriveWorks pixel (u, v) in the analyst's current frame: locate, store, fuse, or refuse."""
        t0 = time.perf_counter()
        if not state.analyst:
            return ClickResult(False, "Not stored: enter your name first (Analyst, top of the panel).")
        cam = self.rig.camera(state.camera)
        src = self.cameras[state.camera]
        if state.frame in src.unreadable or not state.frame_readable:
            return ClickResult(False, "Not stored: this frame could not be read, so there is nothing to click on.")
        w, h = cam.model.width, cam.model.height
        if not (np.isfinite(u) and np.isfinite(v)) or not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5):
            return ClickResult(False, REFUSALS[st.OUTSIDE_IMAGE], u=u, v=v)
        t_us = self.frame_t_us(state.camera, state.frame)
        loc = locate_arrays(self.rig, self.track, state.camera, np.array([t_us]), np.array([[u, v]]), self.mode,
                            self.latency_ms)
        code = int(loc.status[0])
        if code != st.OK:
            return ClickResult(False, REFUSALS.get(code, f"Not stored: {st.NAMES[code]}"), u=u, v=v)
        est = {"status": "ok", "lat": float(loc.lat[0]), "lon": float(loc.lon[0]),
               "distance_m": float(loc.distance_m[0]), "range_m": float(loc.range_m[0]),
               "cov_ee": float(loc.cov_ee[0]), "cov_en": float(loc.cov_en[0]), "cov_nn": float(loc.cov_nn[0])}
        new_obj = None
        with state.lock:
            target = state.selected
            if target is not None and (target not in self.session.objects or self.session.objects[target].deleted):
                target = None
            if target is None:
                new_obj = {"kind": state.new_kind, "sign_code": state.new_code, "note": state.new_note}
        with self.writing():
            change = self.session.add_observation(state.analyst, target, state.camera, state.frame, t_us, u, v,
                                                  est, new_obj)
            if new_obj is None:
                self._reopen_changed(change, state.analyst)
            self.refresh_fused(change.objects)
        with state.lock:
            state.selected = change.object_id
            state.selected_obs = change.observation_id
        sigma = float(loc.sigma_m[0])
        label = f"{est['distance_m']:.1f} m, ±{sigma:.2f} m"
        f = self.fused.get(change.object_id)
        fused_txt = f"; #{change.object_id} now {f.n_obs} obs, ±{f.sigma_m:.2f} m" if f else ""
        msg = (f"Saved: {'new object ' if new_obj else ''}#{change.object_id} observation at "
               f"({u:.1f}, {v:.1f}) px: {label}{fused_txt}.")
        self.stats.add("click_store", time.perf_counter() - t0)
        self._notify(change, f"{state.analyst} clicked #{change.object_id}")
        return ClickResult(True, msg, change, label, u, v)

    def _obj_fields(self, state: ClientState, fields: dict) -> dict:
        if "kind" in fields and fields["kind"] not in KINDS:
            raise InputError(f"kind must be one of {', '.join(KINDS)}")
        return {k: ("" if v is None else str(v)) for k, v in fields.items()}

    def edit_object(self, state: ClientState, target: int | None | str = "selected", **fields) -> str:
        """Edit object `target` (default: the selected one; None: what the next new object gets)."""
        fields = self._obj_fields(state, fields)
        with state.lock:
            if target == "selected":
                target = state.selected
            if target is None:
                for k, v in fields.items():
                    setattr(state, f"new_{'code' if k == 'sign_code' else k}", v)
                return "The next click starts a new object with these values."
        if not state.analyst:
            raise InputError("enter your name first")
        with self.writing():
            ch = self.session.update_object(state.analyst, target, **fields)
        if not ch.audit_ids:
            return ""
        self._after(ch, f"{state.analyst} edited #{target}")
        return f"Saved: #{target} " + ", ".join(f"{k} = {plain(v, 40)!r}" for k, v in fields.items()) + "."

    def delete_observation(self, state: ClientState, observation_id: int | None = None) -> str:
        if not state.analyst:
            raise InputError("enter your name first")
        oid = observation_id if observation_id is not None else state.selected_obs
        if oid is None:
            obs = self.session.observations_of(state.selected) if state.selected is not None else []
            if not obs:
                raise InputError("no observation selected to delete")
            oid = obs[-1].id
        with self.writing():
            ch = self.session.delete_observation(state.analyst, oid)
        with state.lock:
            state.selected_obs = None
        self._after(ch, f"{state.analyst} deleted an observation")
        return f"Saved: observation {oid} deleted (undo brings it back)."

    def delete_object(self, state: ClientState) -> str:
        if not state.analyst:
            raise InputError("enter your name first")
        if state.selected is None:
            raise InputError("no object selected")
        oid = state.selected
        with self.writing():
            ch = self.session.delete_object(state.analyst, oid)
        with state.lock:
            state.selected = None
            state.selected_obs = None
        self._after(ch, f"{state.analyst} deleted #{oid}")
        return f"Saved: object #{oid} deleted (undo brings it back)."

    def undo(self, state: ClientState, redo: bool = False) -> str:
        if not state.analyst:
            raise InputError("enter your name first")
        with self.writing():
            try:
                ch = self.session.redo(state.analyst) if redo else self.session.undo(state.analyst)
            except UndoError as exc:
                return f"{'Redo' if redo else 'Undo'}: {exc.problem}."
        with state.lock:
            if state.selected is not None and self.session.objects.get(state.selected, None) is not None \
                    and self.session.objects[state.selected].deleted:
                state.selected = None
            state.selected_obs = None
        self._after(ch, f"{state.analyst} {'redid' if redo else 'undid'} a change")
        return f"Saved: {'redone' if redo else 'undone'} ({ch.message.replace('undo:', '').replace('redo:', '')})."

    # -- review ------------------------------------------------------------------------------------------------
    def review(self, state: ClientState, object_id: int, action: str, reason: str = "", comment: str = "") -> str:
        """A review action (`geoloc.review`: submit, confirm, reject, send_back, reopen) on an object, saved."""
        from geoloc.review import ACTION_LABELS, STATUS_LABELS

        if not state.analyst:
            raise InputError("enter your name first")
        with self.writing():
            ch = self.session.review(state.analyst, object_id, action, reason=reason, comment=comment)
            self.refresh_fused(ch.objects)
        self._notify(ch, f"{state.analyst}: {action} #{object_id}")
        o = self.session.objects[int(object_id)]
        return f"Saved: #{object_id} {ACTION_LABELS[action]} → {STATUS_LABELS[o.review_status]}."

    def comment(self, state: ClientState, object_id: int, text: str) -> str:
        if not state.analyst:
            raise InputError("enter your name first")
        with self.writing():
            ch = self.session.add_comment(state.analyst, object_id, text)
        self._notify(ch, f"{state.analyst} commented on #{object_id}")
        return f"Saved: comment on #{object_id}."

    # -- queries ------------------------------------------------------------------------------------------------
    def best_frame(self, object_id: int) -> tuple[str, int] | None:
        """(camera, frame) of the object's most precise observation (smallest sigma), if any."""
        obs = [o for o in self.session.observations_of(object_id) if o.status == "ok" and o.camera in self.cameras]
        if not obs:
            return None
        best = min(obs, key=lambda o: (o.sigma_m if np.isfinite(o.sigma_m) else 1e9))
        return best.camera, best.frame

    def object_rows(self) -> list[dict]:
        """One dict per live object, newest first: id, kind, code, note, n_obs, sigma, error vs truth, by."""
        out = []
        for o in sorted(self.session.live_objects(), key=lambda o: -o.id):
            f = self.fused.get(o.id)
            out.append({"id": o.id, "kind": o.kind, "code": o.sign_code, "note": o.note,
                        "n_obs": f.n_obs if f else 0, "sigma_m": f.sigma_m if f else float("nan"),
                        "error_m": f.error_m if f else float("nan"), "truth_id": f.truth_id if f else "",
                        "by": o.created_by, "review": o.review_status})
        return out
