"""Calibrating an annotation session's drive from its own clicks and control markers (the app's Calibration tab).

    inputs = fit_inputs(flow)                         # the session's ok clicks, its markers with truth as control
    outcome = run_fit(inputs, flow.recording.rig, flow.track)     # geoloc.calibrate.calibrate, never raising
    stale = fit_staleness(outcome.inputs, fit_inputs(flow))         # what changed since the fit (Apply refuses)
    state = applied_state(flow.settings, source, outcome.calibration)  # the calibration state once applied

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
- whether a fit is out of date (`fit_staleness` -> `Staleness`): the clicks, control points, latency or
  calibration it was fitted from against the session's now; the workflow refuses to Apply a stale fit
  (`REFUSALS`: "stale_fit", with the counts) and the app asks for a new fit;
- the calibration state kept with the session's settings (in the store, `geoloc.session.STORE_SETTINGS`, so every
  process of a team session locates with it; session.json keeps a copy) (`SETTINGS_KEYS`): `calibration`
  (`Calibration.to_dict()`) and `latency_before_calibration` (the latency and its source to go back to), with
  `latency_ms` the calibration's and `latency_source` "calibration" while it is applied; `applied_state`,
  `reverted_state`, `settings_with`. The workflow audits each change of this state (`calibration.apply`,
  `calibration.revert`) and undoes it;
- what a calibration command did (`ActionResult`: a refusal code of `REFUSALS`, or the estimates recomputed and
  how long that took), which the app words.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import Counter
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
# why a calibration command did nothing (`ActionResult.refusal`):
REFUSALS = (
    "no_fit",  # Apply without a finished fit (none yet, or the last one was refused or failed)
    "fit_running",  # Apply while the fit runs
    "stale_fit",  # Apply of a fit whose inputs changed since (`ActionResult.stale` says how)
    "already_applied",  # Apply of the fit whose calibration the session holds already
    "other_rig",  # a calibration fitted on another rig.json (`ActionResult.detail`: the library's problem)
    "not_calibrated",  # Revert with no calibration in the session
)
# why a fit gave no calibration (`FitOutcome.problem_code`; `problem` is the library's own words, if any)
FIT_PROBLEMS = ("no_clicks", "input", "error")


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
    state: dict = field(default_factory=dict)  # the session's calibration state then (`state_of`)


def fit_inputs(flow) -> FitInputs:
    """The fit's inputs from an open workflow (see the module docstring); call with `flow.lock` held for one
    consistent state (the fit does; a staleness check need not)."""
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
    return FitInputs(clicks, control, points, float(latency_ms), source, noise, int(flow.session.version),
                     state_of(flow.settings))


@dataclass(frozen=True)
class Staleness:
    """What changed between a fit's inputs and the session's now (`fit_staleness`): clicks (a click is its object,
    camera, time and pixel) added and removed, control points added, removed and moved (another truth), and
    whether the latency the fit started from or the session's calibration changed."""

    clicks_added: int = 0
    clicks_removed: int = 0
    control_added: int = 0
    control_removed: int = 0
    control_moved: int = 0
    latency_changed: bool = False
    calibration_changed: bool = False

    @property
    def n_changes(self) -> int:
        return (self.clicks_added + self.clicks_removed + self.control_added + self.control_removed
                + self.control_moved + int(self.latency_changed) + int(self.calibration_changed))

    @property
    def stale(self) -> bool:
        return self.n_changes > 0


def fit_staleness(then: FitInputs, now: FitInputs) -> Staleness:
    """How the fit inputs `now` (`fit_inputs` of the session as it is) differ from `then` (those a fit used).

    A fit is out of date when anything it rests on changed: a click added or deleted (or no longer `ok` in the
    mode it is located with), a control point added, dropped or matched to another truth, the latency it started
    from, or the calibration (someone applied or reverted one since: applying this fit would silently replace
    theirs). Edits that do not enter the fit (notes, sign codes, reviews) do not count."""
    def clicks(inp):
        c = inp.clicks
        return Counter(zip(c["object_id"].astype(str), c["camera"].astype(str), c["t_us"].astype(np.int64).tolist(),
                           c["u"].astype(float).tolist(), c["v"].astype(float).tolist(), strict=True))

    def control(inp):
        p = inp.points
        return {str(o): (str(t), float(la), float(lo)) for o, t, la, lo in
                zip(p["object_id"], p["truth_id"], p["lat"], p["lon"], strict=True)} if len(p) else {}

    a, b = clicks(then), clicks(now)
    ca, cb = control(then), control(now)
    return Staleness(
        clicks_added=sum((b - a).values()), clicks_removed=sum((a - b).values()),
        control_added=len(cb.keys() - ca.keys()), control_removed=len(ca.keys() - cb.keys()),
        control_moved=sum(1 for k in ca.keys() & cb.keys() if ca[k] != cb[k]),
        latency_changed=(then.latency_ms, then.latency_source, then.state.get("latency_ms"),
                         then.state.get("latency_source")) != (now.latency_ms, now.latency_source,
                                                               now.state.get("latency_ms"),
                                                               now.state.get("latency_source")),
        calibration_changed=not same_state({"calibration": then.state.get("calibration")},
                                           {"calibration": now.state.get("calibration")}))


@dataclass(frozen=True)
class ActionResult:
    """What a calibration command did (`SessionWorkflow.apply_calibration`, `revert_calibration`): `refusal`
    (one of `REFUSALS`; "" when done) with `stale` / `detail` saying why, or the `Change` written, how many
    estimates were recomputed and in how many seconds."""

    action: str  # "apply", "revert", "undo" or "redo"
    refusal: str = ""
    stale: Staleness | None = None
    detail: str = ""  # the library's own problem (a calibration of another rig)
    change: object = None  # geoloc.session.Change
    n_estimates: int = 0
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.refusal


# ------------------------------------------------------------------------------------------------ the result


@dataclass
class FitOutcome:
    """One run of the fit: `state` "running", "done", "refused" (the input cannot be calibrated: `problem`) or
    "failed" (an unexpected error: `problem`); the rest filled when done."""

    run: int
    state: str
    started_by: str = ""
    problem_code: str = ""  # FIT_PROBLEMS, when refused or failed
    problem: str = ""  # the library's words for it (calibrate's InputError, the exception), "" for no_clicks
    inputs: FitInputs | None = None  # what it was fitted from (`fit_staleness`)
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
                     session_version=inputs.session_version, inputs=inputs)
    t0 = time.perf_counter()
    control = inputs.control
    out.control_needed = control_needed()
    if 0 < len(control) < out.control_needed:  # too few to fit everything against: the clicks' consistency only
        out.control_unused, out.n_control, control = len(control), 0, control.iloc[0:0]
    if not len(inputs.clicks):
        out.state, out.problem_code = "refused", "no_clicks"
        out.seconds = time.perf_counter() - t0
        return out
    try:
        res = calibrate(rig, track, inputs.clicks, control if len(control) else None,
                        latency_ms=inputs.latency_ms, noise=inputs.noise,
                        source={"clicks": "the session's clicks", "control": "the session's control markers"})
    except InputError as exc:
        out.state, out.problem_code, out.problem = "refused", "input", exc.problem
        out.seconds = time.perf_counter() - t0
        return out
    except Exception as exc:  # noqa: BLE001 - a failed fit is shown in the tab, never breaks the app
        out.state, out.problem_code, out.problem = "failed", "error", f"{type(exc).__name__}: {exc}"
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
                                      start_latency_source=inputs.latency_source, inputs=inputs)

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


def holds(settings: dict, cal: Calibration) -> bool:
    """Whether `settings` hold the calibration `cal` (as `applied_state` stores it)."""
    have = settings.get("calibration")
    return bool(have) and same_state({"c": have}, {"c": json.loads(json.dumps(json_safe(cal.to_dict()),
                                                                            allow_nan=False))})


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
