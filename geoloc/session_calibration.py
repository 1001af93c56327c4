"""Calibrating an annotation session's drive from its own clicks and control markers (the app's Calibration tab).

    inputs = fit_inputs(flow)                         # the session's ok clicks, its markers with truth as control
    outcome = run_fit(inputs, flow.recording.rig, flow.track)     # geoloc.calibrate.calibrate, never raising
    state = applied_state(flow.settings, outcome.calibration)     # what session.json holds once applied

What lives here (codes and values; the app words them):
- the control points of a session (`control_points`): its objects of kind "marker" whose fused estimate found a
  CPOS truth marker (`Fused.truth_id`), keyed by the session's object id;
- the fit's inputs (`fit_inputs`): the `ok` rows of `Session.observations_frame()` as clicks (object_id, camera,
  t_us, u, v), the truth of those markers as `geoloc.calibrate.check_control`'s table, the latency the fit starts
  from (the session's own before any calibration: a calibration is always fitted on the recording's rig, so that
  the stored one is relative to it) and the assumed uncertainty (`Noise.for_rig`, the latency's
  `UNSET_LATENCY_SIGMA_MS` when nobody set it);
- the result's read model (`FitOutcome`: `geoloc.calibrate.CalibrationResult`'s control table, camera table,
  lines, statement and unobservable parameters, a residual plot as PNG bytes by
  `geoloc.plots.control_residuals_png`), and the background runner (`FitRunner`: one fit at a time; a second
  start while one runs is refused);
- the calibration state stored in session.json (`SETTINGS_KEYS`): `calibration` (`Calibration.to_dict()`) and
  `latency_before_calibration` (the latency and its source to go back to), with `latency_ms` the calibration's
  and `latency_source` "calibration" while it is applied; `applied_state`, `reverted_state`, `settings_with`.
  The workflow audits each change of this state (`calibration.apply`, `calibration.revert`) and undoes it.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd

from geoloc.calibration import LATENCY, UNSET_LATENCY_SIGMA_MS, Calibration
from geoloc.errors import InputError
from geoloc.io import json_safe
from geoloc.plots import control_residuals_png

CONTROL_KIND = "marker"  # the session objects that can be control points (CPOS markers)
SETTINGS_KEYS = ("latency_ms", "latency_source", "calibration", "latency_before_calibration")
ACTIONS = ("calibration.apply", "calibration.revert")  # the audit log's names of a change of the state
CONTROL_COLUMNS = ["object_id", "truth_id", "n_clicks", "error_m", "lat", "lon", "h"]


# ------------------------------------------------------------------------------------------------ the inputs


def control_points(flow) -> pd.DataFrame:
    """The session's control points: live objects of kind `CONTROL_KIND` matched to a CPOS truth object of that
    kind (`Fused.truth_id`), with their usable clicks, current error and the truth's position (CONTROL_COLUMNS);
    read from the workflow's read model (`flow.view()`: one consistent state, no lock needed)."""
    truth = flow.truth
    if truth is None or not len(truth):
        return pd.DataFrame(columns=CONTROL_COLUMNS)
    by_id = truth.assign(object_id=truth["object_id"].astype(str)).set_index("object_id")
    rows = []
    view = flow.view()
    for oid, f in sorted(view.fused.items()):
        o = view.object(oid)
        if o is None or o.kind != CONTROL_KIND or not f.truth_id or f.truth_id not in by_id.index:
            continue
        t = by_id.loc[f.truth_id]
        rows.append({"object_id": int(oid), "truth_id": str(f.truth_id), "n_clicks": int(f.n_obs),
                     "error_m": float(f.error_m), "lat": float(t["lat"]), "lon": float(t["lon"]),
                     "h": float(t["h"]) if "h" in t.index and pd.notna(t["h"]) else float("nan")})
    return pd.DataFrame(rows, columns=CONTROL_COLUMNS)


def base_latency(settings: dict, source: str) -> tuple[float, str]:
    """(latency_ms, source) of the session without its calibration: what a fit starts from and Revert restores."""
    before = settings.get("latency_before_calibration")
    if settings.get("calibration") and isinstance(before, dict):
        return float(before.get("latency_ms", 0.0)), str(before.get("latency_source", "unset"))
    return float(settings.get("latency_ms", 0.0)), source


@dataclass(frozen=True)
class FitInputs:
    clicks: pd.DataFrame  # object_id (the session's, as text), camera, t_us, u, v
    control: pd.DataFrame  # check_control's table, keyed like the clicks
    points: pd.DataFrame  # control_points
    latency_ms: float  # where the fit starts (the session's latency without its calibration)
    latency_source: str
    noise: object  # geoloc.locate.Noise: the assumed uncertainty
    session_version: int  # the store's version the clicks were read at


def fit_inputs(flow) -> FitInputs:
    """The fit's inputs from an open workflow (see the module docstring); call with `flow.lock` held."""
    from geoloc.calibrate import check_control
    from geoloc.locate import Noise

    obs = flow.session.observations_frame()
    obs = obs[obs["status"] == "ok"]
    clicks = pd.DataFrame({"object_id": obs["object_id"].astype(int).astype(str).to_numpy(),
                           "camera": obs["camera"].astype(str).to_numpy(),
                           "t_us": obs["t_us"].to_numpy(np.int64),
                           "u": obs["u"].to_numpy(float), "v": obs["v"].to_numpy(float)})
    points = control_points(flow)
    points = points[points["object_id"].astype(str).isin(set(clicks["object_id"]))].reset_index(drop=True)
    control = pd.DataFrame({"object_id": points["object_id"].astype(str), "lat": points["lat"],
                            "lon": points["lon"], "h": points["h"]})
    if len(control):
        control = check_control(control, "the session's control markers")
    latency_ms, source = base_latency(flow.settings, flow.latency_source)
    rig = flow.recording.rig
    noise = Noise.for_rig(rig)
    if source == "unset":  # nobody set it: the 0 ms start is uncertain by what receivers are late
        noise = replace(noise, latency_ms=UNSET_LATENCY_SIGMA_MS)
    return FitInputs(clicks, control, points, float(latency_ms), source, noise, int(flow.session.version))


# ------------------------------------------------------------------------------------------------ the result


@dataclass
class FitOutcome:
    """One run of the fit: `state` "running", "done", "refused" (the input cannot be calibrated: `problem`) or
    "failed" (an unexpected error: `problem`); the rest filled when done."""

    run: int
    state: str
    started_by: str = ""
    problem: str = ""
    calibration: Calibration | None = None
    control: pd.DataFrame = field(default_factory=pd.DataFrame)  # CalibrationResult.control, plus truth_id
    cameras: dict = field(default_factory=dict)  # Calibration.camera_table()
    lines: list = field(default_factory=list)
    statement: str = ""
    unobservable: list = field(default_factory=list)  # [{parameter, sigma, assumed, reason}]
    n_clicks: int = 0
    n_objects: int = 0
    n_control: int = 0
    n_outliers: int = 0
    control_unused: int = 0  # control points seen but fewer than the fit needs (`control_needed`): not used
    control_needed: int = 0
    start_latency_ms: float = 0.0
    start_latency_source: str = ""
    session_version: int = 0
    seconds: float = 0.0
    png: bytes = b""  # residuals before / after / leave-one-out per control point

    @property
    def done(self) -> bool:
        return self.state == "done" and self.calibration is not None

    @property
    def latency_unobservable(self) -> bool:
        return any(u.get("parameter") == LATENCY for u in self.unobservable)


def run_fit(inputs: FitInputs, rig, track, run: int = 0, analyst: str = "") -> FitOutcome:
    """`geoloc.calibrate.calibrate` on `inputs` (rig: the recording's), as a `FitOutcome`; never raises."""
    from geoloc.calibrate import calibrate

    out = FitOutcome(run, "running", analyst, n_clicks=len(inputs.clicks),
                     n_objects=int(inputs.clicks["object_id"].nunique()), n_control=len(inputs.control),
                     start_latency_ms=inputs.latency_ms, start_latency_source=inputs.latency_source,
                     session_version=inputs.session_version)
    t0 = time.perf_counter()
    control = inputs.control
    out.control_needed = control_needed()
    if 0 < len(control) < out.control_needed:  # too few to fit everything against: the clicks' consistency only
        out.control_unused, out.n_control, control = len(control), 0, control.iloc[0:0]
    try:
        if not len(inputs.clicks):
            raise InputError("no usable click in the session yet")
        res = calibrate(rig, track, inputs.clicks, control if len(control) else None,
                        latency_ms=inputs.latency_ms, noise=inputs.noise,
                        source={"clicks": "the session's clicks", "control": "the session's control markers"})
    except InputError as exc:
        out.state, out.problem = "refused", exc.problem
        out.seconds = time.perf_counter() - t0
        return out
    except Exception as exc:  # noqa: BLE001 - a failed fit is shown in the tab, never breaks the app
        out.state, out.problem = "failed", f"{type(exc).__name__}: {exc}"
        out.seconds = time.perf_counter() - t0
        return out
    cal = replace(res.calibration, source="the session's clicks")
    ctab = res.control.copy()
    ids = dict(zip(inputs.points["object_id"].astype(str), inputs.points["truth_id"], strict=True))
    ctab.insert(1, "truth_id", [ids.get(str(o), "") for o in ctab["object_id"]])
    out.state = "done"
    out.calibration = cal
    out.control = ctab
    out.cameras = cal.camera_table()
    out.lines = list(res.lines)
    out.statement = res.statement
    out.unobservable = list(res.unobservable)
    out.n_outliers = len(res.outliers)
    out.png = control_residuals_png(ctab)
    out.seconds = time.perf_counter() - t0
    return out


def control_needed(fit=None) -> int:
    """How many control points `geoloc.calibrate.calibrate` needs for `fit` (default: all five parameters): each
    gives two horizontal constraints, so the largest number of one camera's parameters plus the latency, halved."""
    from geoloc.calibrate import DEFAULT_FIT

    words = DEFAULT_FIT if fit is None else tuple(fit)
    return max(1, math.ceil((sum(1 for w in words if w != "latency") + ("latency" in words)) / 2))


# ------------------------------------------------------------------------------------------------ the runner


class FitRunner:
    """The background fit of one session: `start` begins a run on its own thread and returns at once (False,
    nothing started, while one runs: the app says so); `outcome` is the last run ("running" while it runs);
    `on_done(outcome)` is called when it ends."""

    def __init__(self, on_done: Callable[[FitOutcome], None] | None = None):
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._runs = 0
        self.outcome: FitOutcome | None = None
        self.on_done = on_done

    @property
    def running(self) -> bool:
        with self._lock:
            return self._thread is not None and self._thread.is_alive()

    def start(self, inputs: FitInputs, rig, track, analyst: str = "") -> bool:
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                return False
            self._runs += 1
            run = self._runs
            self.outcome = FitOutcome(run, "running", analyst, n_clicks=len(inputs.clicks),
                                      n_control=len(inputs.control), start_latency_ms=inputs.latency_ms,
                                      start_latency_source=inputs.latency_source)

            def work():
                out = run_fit(inputs, rig, track, run, analyst)
                with self._lock:
                    self.outcome = out
                if self.on_done is not None:
                    self.on_done(out)

            self._thread = threading.Thread(target=work, name="calibration-fit", daemon=True)
            self._thread.start()
            return True

    def wait(self, timeout_s: float = 120.0) -> bool:
        """Block until the run in flight ends (tests, scripts); False on time-out."""
        with self._lock:
            t = self._thread
        if t is not None:
            t.join(timeout_s)
            return not t.is_alive()
        return True


# ------------------------------------------------------------------------------------------------ the state


def state_of(settings: dict) -> dict:
    """The calibration state in `settings` (SETTINGS_KEYS; absent ones None): what the audit log records."""
    return {k: settings.get(k) for k in SETTINGS_KEYS}


def applied_state(settings: dict, source: str, cal: Calibration) -> dict:
    """The state once `cal` is applied: its latency, source "calibration", and what to go back to."""
    latency_ms, src = base_latency(settings, source)
    return {"latency_ms": float(cal.latency_ms), "latency_source": "calibration",
            "calibration": json.loads(json.dumps(json_safe(cal.to_dict()), allow_nan=False)),
            "latency_before_calibration": {"latency_ms": latency_ms, "latency_source": src}}


def reverted_state(settings: dict, source: str) -> dict:
    """The state without the calibration: the latency from before it, unless the analyst set one since."""
    if source == "calibration":
        latency_ms, src = base_latency(settings, source)
    else:
        latency_ms, src = float(settings.get("latency_ms", 0.0)), source
    return {"latency_ms": latency_ms, "latency_source": src, "calibration": None,
            "latency_before_calibration": None}


def settings_with(settings: dict, state: dict) -> dict:
    """`settings` with the calibration state `state` (keys with None left out)."""
    out = {k: v for k, v in settings.items() if k not in SETTINGS_KEYS}
    out.update({k: v for k, v in state.items() if v is not None})
    return out


def same_state(a: dict, b: dict) -> bool:
    return json.dumps(a, sort_keys=True, default=_plain) == json.dumps(b, sort_keys=True, default=_plain)


def stored_calibration(settings: dict) -> Calibration | None:
    """The calibration session.json holds, or None (InputError naming session.json when it is malformed)."""
    d = settings.get("calibration")
    return None if not d else Calibration.from_dict(d, "session.json")


def _plain(x):
    return json_safe(x.tolist() if isinstance(x, np.ndarray) else x)
