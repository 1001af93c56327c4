"""The drive's calibration in a session (the app's Calibration tab): the fit in the background, Apply / Revert of
its result, and their undo / redo. The fit's inputs, its read model, its staleness and the calibration state are
`geoloc.session_calibration`; here is what the workflow does with them: the rig every click is located with
(`_calibrated_rig`, set by `SessionWorkflow.__init__`), and each change of the state made through
`SessionWorkflow._change_settings` (the settings kept in the store, audited, every estimate recomputed from its
stored pixel, in one transaction: every process of a team session follows it)."""


from __future__ import annotations

from dataclasses import replace

import pandas as pd

from geoloc.errors import InputError
from geoloc.session import Change, UndoError
from geoloc.session.undo import next_session_replay
from geoloc.session_calibration import (
    ActionResult,
    FitRunner,
    Staleness,
    applied_state,
    control_points,
    fit_inputs,
    fit_staleness,
    holds,
    reverted_state,
    same_state,
    settings_with,
    state_of,
    stored_calibration,
)
from geoloc.workflow.records import Outcome


class CalibrationCommands:
    """`SessionWorkflow`'s calibration commands (a mixin: the state is `SessionWorkflow`'s)."""

    _calibration_runner: FitRunner | None = None  # made on the first fit
    _staleness: tuple | None = None  # (key, Staleness) of the last `calibration_fit_staleness`

    def _stored_calibration(self, settings: dict | None = None):
        """The settings' calibration (default: the session's), its latency theirs (an analyst may have typed
        another since it was applied)."""
        settings = self.settings if settings is None else settings
        cal = stored_calibration(settings)
        latency_ms = float(settings["latency_ms"])
        return cal if cal.latency_ms == latency_ms else replace(cal, latency_ms=latency_ms)

    def _calibrated_rig(self, settings: dict | None = None):
        """The rig every click is located with under `settings` (default: the session's): the recording's,
        corrected by their calibration (a calibration fitted on another rig.json is not used, and the session says
        so)."""
        settings = self.settings if settings is None else settings
        if not settings.get("calibration"):
            return self.recording.rig
        try:
            return self._stored_calibration(settings).apply(self.recording.rig)
        except InputError as exc:
            self.messages.append(f"the session's calibration is not used: {exc}")
            return self.recording.rig

    @property
    def calibration_applied(self) -> bool:
        """Whether the session holds a calibration of its own (Revert has something to drop), in any mode."""
        return bool(self.settings.get("calibration"))

    @property
    def calibration_fit(self):
        """The last calibration fit of this session (`geoloc.session_calibration.FitOutcome`), or None."""
        return None if self._calibration_runner is None else self._calibration_runner.outcome

    def calibration_fit_staleness(self) -> Staleness | None:
        """What changed in the session since the last finished fit read its inputs (`fit_staleness`); None
        without one. Remembered until the store, the estimates or the settings change. Without the workflow's
        lock (the tab asks on every redraw): a click committed meanwhile is counted by the next ask."""
        fit = self.calibration_fit
        if fit is None or not fit.done or fit.inputs is None:
            return None
        key = (fit.run, self.session.version, self.data_version, self.session.settings_version, id(self.settings))
        memo = self._staleness
        if memo is None or memo[0] != key:
            memo = self._staleness = (key, fit_staleness(fit.inputs, fit_inputs(self)))
        return memo[1]

    @property
    def calibration_fit_applied(self) -> bool:
        """Whether the session's calibration is the last fit's (applied, not reverted or replaced since)."""
        fit = self.calibration_fit
        return fit is not None and fit.done and holds(self.settings, fit.calibration)

    def calibration_controls(self) -> pd.DataFrame:
        """The control points seen in the session (`geoloc.session_calibration.control_points`, from `view()`)."""
        return control_points(self)

    def start_calibration_fit(self, analyst: str = "") -> bool:
        """Fit the drive's calibration from the session's clicks and control markers on a thread of its own
        (`calibration_fit` says how it went; the listeners hear when it ends). False, nothing started, while a fit
        runs (a second one is refused, not queued: it would fit the same clicks)."""
        with self.lock:
            if self._calibration_runner is None:
                self._calibration_runner = FitRunner(
                    lambda out: self._notify(None, Outcome("calibration_fitted"), False))
            if self._calibration_runner.running:
                return False
            inputs = fit_inputs(self)
            return self._calibration_runner.start(inputs, self.recording.rig, self.track, analyst)

    def wait_calibration_fit(self, timeout_s: float = 120.0) -> bool:
        return self._calibration_runner is None or self._calibration_runner.wait(timeout_s)

    def apply_calibration(self, analyst: str, calibration=None) -> ActionResult:
        """Store `calibration` (default: the last fit's) with the session's settings (in the store: every process
        of a team session follows), audited (`calibration.apply`, undoable), and recompute every estimate from its
        stored pixel with it. Refused (`ActionResult.refusal`, nothing changed) without a finished fit, while one
        runs, for a fit that is out of date (`stale_fit`: its clicks, control points, latency or calibration
        changed since; a new fit takes seconds and applying an old one would record a calibration the session's
        evidence no longer gives), or for a calibration of another rig."""
        self._need_analyst(analyst)
        if calibration is None:
            fit = self.calibration_fit
            if fit is not None and fit.state == "running":
                return ActionResult("apply", "fit_running")
            if fit is None or not fit.done:
                return ActionResult("apply", "no_fit")
            if self.calibration_fit_applied:
                return ActionResult("apply", "already_applied")
            stale = self.calibration_fit_staleness()
            if stale is not None and stale.stale:
                return ActionResult("apply", "stale_fit", stale=stale)
            calibration = fit.calibration
        try:
            calibration.apply(self.recording.rig)
        except InputError as exc:
            return ActionResult("apply", "other_rig", detail=exc.problem)
        with self.lock:
            state = applied_state(self.settings, self.latency_source, calibration)
        return self._set_calibration_state("apply", analyst, state, "calibration.apply")

    def revert_calibration(self, analyst: str) -> ActionResult:
        """Drop the session's calibration (audited, `calibration.revert`, undoable): the recording's rig and the
        latency from before it again, every estimate recomputed. Refused ("not_calibrated") without one."""
        self._need_analyst(analyst)
        with self.lock:
            if not self.settings.get("calibration"):
                return ActionResult("revert", "not_calibrated")
            state = reverted_state(self.settings, self.latency_source)
        return self._set_calibration_state("revert", analyst, state, "calibration.revert")

    def _replay_calibration(self, analyst: str, redo: bool) -> Change | None:
        """Undo (redo) the analyst's last change when it was a calibration change; None when it was not."""
        with self.lock:
            nxt = next_session_replay(self.session, analyst, forward=redo)
            if nxt is None:
                return None
            action_id, what, old, new = nxt
            if not same_state(state_of(self.settings), old if redo else new):
                raise UndoError(f"cannot {'redo' if redo else 'undo'}: the calibration was changed since")
        tag = "redo" if redo else "undo"
        r = self._set_calibration_state(tag, analyst, new if redo else old, f"{tag}:{what}",
                                        **{f"{tag}_of": action_id})
        return r.change

    def _set_calibration_state(self, action: str, analyst: str, state: dict, what: str, undo_of=None,
                               redo_of=None) -> ActionResult:
        """Make `state` the session's calibration state (`SessionWorkflow._change_settings`); an undo / redo is
        refused (UndoError) when another process changed the calibration since."""
        replaying = undo_of is not None or redo_of is not None
        with self.lock:
            old = dict(self.settings)
            before = state_of(old)

            def check(stored):  # the store's settings just before the write: another process may have moved them
                if replaying and stored is not None and not same_state(state_of(stored), before):
                    raise UndoError(f"cannot {action}: the calibration was changed since")

            ch, dt = self._change_settings(analyst, settings_with(old, state), what, before,
                                           state_of(settings_with(old, state)),
                                           f"calibration changed by {analyst}", undo_of, redo_of, check)
            n = len(self.session.observations)
        self._notify(ch, Outcome("calibration_changed", {"analyst": analyst, "action": action}))
        return ActionResult(action, change=ch, n_estimates=n, seconds=dt)
