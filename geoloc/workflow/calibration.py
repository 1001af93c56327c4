"""The drive's calibration in a session (the app's Calibration tab): the fit in the background, Apply / Revert of
its result, and their undo / redo. The fit's inputs, its read model and the calibration state kept in
session.json are `geoloc.session_calibration`; here is what the workflow does with them: the rig every click is
located with (`_calibrated_rig`, set by `SessionWorkflow.__init__`), session.json written, the change audited
(`geoloc.session.undo.log_session_change`) and every estimate recomputed from its stored pixel."""


from __future__ import annotations

import time
from dataclasses import replace

import pandas as pd

from geoloc.errors import InputError
from geoloc.session import Change, StoreError, UndoError, write_config
from geoloc.session.undo import log_session_change, next_session_replay
from geoloc.session_calibration import (
    FitRunner,
    applied_state,
    control_points,
    fit_inputs,
    reverted_state,
    same_state,
    settings_with,
    state_of,
    stored_calibration,
)


class CalibrationCommands:
    """`SessionWorkflow`'s calibration commands (a mixin: the state is `SessionWorkflow`'s)."""

    _calibration_runner: FitRunner | None = None  # made on the first fit

    def _stored_calibration(self):
        """session.json's calibration, its latency the session's (an analyst may have typed another since)."""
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
    def calibration_applied(self) -> bool:
        """Whether the session holds a calibration of its own (Revert has something to drop), in any mode."""
        return bool(self.settings.get("calibration"))

    @property
    def calibration_fit(self):
        """The last calibration fit of this session (`geoloc.session_calibration.FitOutcome`), or None."""
        return None if self._calibration_runner is None else self._calibration_runner.outcome

    def calibration_controls(self) -> pd.DataFrame:
        """The control points seen in the session (`geoloc.session_calibration.control_points`, from `view()`)."""
        return control_points(self)

    def start_calibration_fit(self, analyst: str = "") -> bool:
        """Fit the drive's calibration from the session's clicks and control markers on a thread of its own
        (`calibration_fit` says how it went; the listeners hear when it ends). False, nothing started, while a fit
        runs (a second one is refused, not queued: it would fit the same clicks)."""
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
        self._need_analyst(analyst)
        with self.lock:
            if not self.settings.get("calibration"):
                raise InputError("the session has no calibration to revert")
            state = reverted_state(self.settings, self.latency_source)
        return self._set_calibration_state(analyst, state, "calibration.revert",
                                           f"{analyst} reverted the calibration: estimates recomputed")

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
        return self._set_calibration_state(analyst, new if redo else old, f"{tag}:{what}",
                                           f"{analyst} {tag}did a calibration change: estimates recomputed",
                                           **{f"{tag}_of": action_id})

    def _set_calibration_state(self, analyst: str, state: dict, what: str, text: str, undo_of=None,
                               redo_of=None) -> Change:
        """Write the calibration state to session.json, audit it, locate with it, recompute every estimate."""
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
