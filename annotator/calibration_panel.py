"""The Calibration tab of one browser tab: fit the drive's camera mounting and GNSS latency from the session's own
clicks and its control markers, look at the result, apply it to the session or revert it.

Thin: the fit's inputs, the background run, its read model (control residuals, camera table, lines, statement,
unobservable parameters, the residual plot's PNG) and whether it is out of date are `geoloc.session_calibration`;
Apply / Revert are `SessionWorkflow.apply_calibration` / `revert_calibration` (the settings in the store, the audit
log, every estimate recomputed from its stored pixel; the analyst's undo takes them back), which return codes and
values that this module words (`action_text`, `stale_text`). The fit runs on a thread of its own: the tab stays
responsive, and a second Run while one runs is refused (it would fit the same clicks).
"""

from __future__ import annotations

import numpy as np

from annotator.analysis_panel import png_to_rgb
from annotator.events import from_client
from annotator.text import md

PARAMETER_WORDS = {"roll_deg": "roll", "pitch_deg": "pitch", "yaw_deg": "yaw", "height_m": "height"}
MAX_POINTS = 20
STARTED = "Calibration fit started: it runs in the background, keep annotating."
# a calibration command refused (`geoloc.session_calibration.REFUSALS`), in the analyst's words
REFUSAL_TEXT = {
    "no_fit": "Not applied: there is no finished fit to apply; Run the calibration fit first.",
    "fit_running": "Not applied: the fit is still running; Apply when its result is shown.",
    "stale_fit": "Not applied: {stale}. Run the calibration fit again, then Apply.",
    "already_applied": "Not applied again: this fit is the session's calibration already.",
    "other_rig": "Not applied: that calibration is of another rig ({detail}).",
    "not_calibrated": "Nothing to revert: the session has no calibration of its own.",
}
# a fit that gave no calibration (`FitOutcome.problem_code`)
FIT_PROBLEM_TEXT = {"no_clicks": "no usable click in the session yet: click objects seen from several frames first"}


def _count(k: int, word: str) -> str:
    return f"{k} {word}{'s' if k != 1 else ''}"


def stale_text(stale) -> str:
    """What changed since a fit (`geoloc.session_calibration.Staleness`): "the fit is from before 3 changes
    (2 clicks added, 1 control point moved)"."""
    parts = []
    for k, word, verb in ((stale.clicks_added, "click", "added"), (stale.clicks_removed, "click", "deleted"),
                          (stale.control_added, "control point", "added"),
                          (stale.control_removed, "control point", "dropped"),
                          (stale.control_moved, "control point", "matched to another truth")):
        if k:
            parts.append(f"{_count(k, word)} {verb}")
    if stale.latency_changed:
        parts.append("the latency changed")
    if stale.calibration_changed:
        parts.append("the session's calibration changed")
    return f"the fit is from before {_count(stale.n_changes, 'change')} ({', '.join(parts)})"


def action_text(r) -> str:
    """What the panel says of Apply / Revert (`geoloc.session_calibration.ActionResult`)."""
    if not r.ok:
        text = REFUSAL_TEXT.get(r.refusal, f"Not done: {r.refusal}.")
        return text.format(stale=stale_text(r.stale) if r.stale is not None else "", detail=r.detail)
    done = "calibration applied" if r.action == "apply" else "calibration reverted to the rig as given"
    return (f"Saved: {done}; {r.n_estimates} estimates recomputed from the stored pixels in "
            f"{r.seconds * 1000:.0f} ms (undo takes it back).")


def status_word(flow) -> str:
    """The status line's word on the session's calibration (`flow`: the `SessionWorkflow`): "uncalibrated" or
    "calibrated" ("" in paper mode)."""
    cal = flow.calibration
    if cal is None:
        return ""
    return "uncalibrated" if cal.kind == "prior" else "calibrated"


def _value(p: str, v: float, s: float) -> str:
    if p == "height_m":
        return f"{v * 100:+.2f} ± {s * 100:.2f} cm"
    return f"{v:+.4f} ± {s:.4f}°"


def camera_rows(cameras: dict) -> list[str]:
    """A markdown table of `Calibration.camera_table()`: each correction with its sigma; not fitted ones in
    italics (they keep the assumed uncertainty)."""
    lines = ["| camera | roll | pitch | yaw | height |", "|---|---|---|---|---|"]
    for name, d in cameras.items():
        cells = []
        for p in PARAMETER_WORDS:
            s = d[p.replace("_deg", "_sigma_deg").replace("_m", "_sigma_m")]
            txt = _value(p, d[p], s)
            cells.append(txt if p in d.get("fitted", []) else f"*{txt} (assumed)*")
        lines.append(f"| {md(name)} | " + " | ".join(cells) + " |")
    return lines


def control_rows(control) -> list[str]:
    """A markdown table of the fit's control points: error before, after, leave-one-out (cm)."""
    lines = ["| object | truth | clicks | model | before | after | leave-one-out |", "|---|---|---|---|---|---|---|"]
    for r in control.itertuples():
        def cm(x):
            return f"{x * 100:.1f} cm" if np.isfinite(x) else "—"

        lines.append(f"| #{md(r.object_id)} | {md(r.truth_id)} | {int(r.n_clicks)} | {md(r.model)} | "
                     f"{cm(r.residual_before_m)} | {cm(r.residual_after_m)} | {cm(r.loo_error_m)} |")
    return lines


class CalibrationPanel:
    """Built inside the caller's current GUI container (a tab of the side panel)."""

    def __init__(self, cs):
        self.cs = cs
        self.ws = cs.ws
        gui = cs.client.gui
        self.gui = gui
        self._shown_run = None
        gui.add_markdown("Fits each camera's **roll, pitch, yaw and height** and the **GNSS latency** of this drive "
                         "from the session's own clicks: objects seen from many frames, and the CPOS control "
                         "markers below (`geoloc calibrate` on the session).")
        self.now_md = gui.add_markdown("")
        self.points_md = gui.add_markdown("")
        self.run_btn = gui.add_button("Run the calibration fit")
        self.fit_md = gui.add_markdown("*No fit yet: Run fits the calibration in the background.*")
        self.image = gui.add_image(np.full((40, 100, 3), 255, np.uint8), label=None, format="png", visible=False)
        self.enlarge_btn = gui.add_button("Enlarge the panel to read the fit", color="gray")
        self.enlarged = False
        self.result_md = gui.add_markdown("")
        self.stale_md = gui.add_markdown("")
        self.apply_btn = gui.add_button("Apply the calibration to the session", disabled=True)
        self.revert_btn = gui.add_button("Revert to the rig as given", color="gray", disabled=True)
        self.run_btn.on_click(from_client(self.run))
        self.apply_btn.on_click(from_client(self.apply))
        self.revert_btn.on_click(from_client(self.revert))
        self.enlarge_btn.on_click(from_client(self.toggle_enlarged))
        self.refresh()

    # -- actions ----------------------------------------------------------------------------------------------
    def run(self) -> None:
        cs = self.cs
        if not cs.state.analyst:
            cs.panel.set_message("Enter your name first.", "refused")
            return
        if self.ws.flow.start_calibration_fit(cs.state.analyst):
            cs.panel.set_message(STARTED, "info")
        else:
            cs.panel.set_message("A calibration fit is running already: its result comes here when it ends "
                                 "(a second Run is refused).", "refused")
        self.refresh()

    def apply(self) -> None:
        self._command(lambda analyst: self.ws.flow.apply_calibration(analyst))

    def revert(self) -> None:
        self._command(lambda analyst: self.ws.flow.revert_calibration(analyst))

    def _command(self, fn) -> None:
        cs = self.cs
        out = {}

        def do() -> str:
            out["r"] = r = fn(cs.state.analyst)
            return action_text(r)

        if cs._write(do) is not None:
            r = out["r"]
            if not r.ok:
                cs.panel.set_message(action_text(r), "refused")
            cs.refresh()
        self.refresh()

    def toggle_enlarged(self) -> None:
        """Widen the side panel over most of the window (the plot and tables readable), or back to its width."""
        side = self.cs.side
        if side is None:
            return
        self.enlarged = not self.enlarged
        side.enlarge(self.enlarged)
        self.enlarge_btn.label = "Narrow the panel again" if self.enlarged else "Enlarge the panel to read the fit"

    # -- drawing ----------------------------------------------------------------------------------------------
    def refresh(self) -> None:
        flow = self.ws.flow
        cal = flow.calibration
        if cal is None:
            now = "*Paper mode: the paper's method, no calibration model.*"
        elif cal.kind == "prior":
            st = flow.latency_status()
            lat = "not set: 0 ms assumed" if st.unset else f"{st.latency_ms:g} ms"
            now = f"Session now: **uncalibrated** (the rig as the recording has it; latency {lat})."
        else:
            now = f"Session now: **calibrated**: {md(cal.label(), 600)}."
        self._set(self.now_md, now)
        self.revert_btn.disabled = not flow.calibration_applied
        pts = flow.calibration_controls()
        if len(pts):
            lines = [f"**Control points seen** ({len(pts)}: markers with CPOS truth)", "",
                     "| object | truth | clicks | error now |", "|---|---|---|---|"]
            for r in pts.head(MAX_POINTS).itertuples():
                lines.append(f"| #{r.object_id} | {md(r.truth_id)} | {r.n_clicks} | {r.error_m * 100:.1f} cm |")
            points = "\n".join(lines)
        else:
            points = ("**No control points seen yet**: click CPOS markers (kind *marker*) to use them; without "
                      "them the fit uses the clicks' own consistency, and says what that leaves unobservable.")
        self._set(self.points_md, points)
        fit = flow.calibration_fit
        running = fit is not None and fit.state == "running"
        self.run_btn.disabled = running
        self.run_btn.label = "Fitting…" if running else "Run the calibration fit"
        self.apply_btn.disabled = not (fit is not None and fit.done)
        if flow.calibration_fit_applied:
            now_fit = "**Applied**: this fit is the session's calibration (Revert or undo takes it back)."
        else:
            stale = flow.calibration_fit_staleness()
            now_fit = (f"**⚠ Out of date**: {stale_text(stale)}. Run the fit again before applying it."
                       if stale is not None and stale.stale else "")
        self._set(self.stale_md, now_fit)
        if fit is None or (fit.run, fit.state) == self._shown_run:
            return
        self._shown_run = (fit.run, fit.state)
        self._show_fit(fit)

    def _show_fit(self, fit) -> None:
        if fit.state != "running":  # the message line said it started: say it ended, unless it says more since
            self.cs.panel.replace_message(STARTED, f"Calibration fit finished in {fit.seconds:.1f} s: the "
                                          "Calibration tab shows it; Apply uses it." if fit.state == "done" else
                                          "Calibration fit ended without a calibration: the Calibration tab "
                                          "says why.", "ok" if fit.state == "done" else "refused")
        if fit.state == "running":
            self._set(self.fit_md, f"**Fitting…** {fit.n_clicks} clicks, {fit.n_control} control point(s), "
                                   f"from latency {fit.start_latency_ms:g} ms. The app stays usable meanwhile.")
            return
        if fit.state != "done":
            word = "Not calibrated" if fit.state == "refused" else "The fit failed"
            why = FIT_PROBLEM_TEXT.get(fit.problem_code) or md(fit.problem, 600)
            self._set(self.fit_md, f"**{word}**: {why}")
            self.image.visible = False
            self._set(self.result_md, "")
            return
        by = f" by {md(fit.started_by)}" if fit.started_by else ""
        self._set(self.fit_md, f"**Fitted**{by} in {fit.seconds:.1f} s from {fit.n_clicks} clicks on "
                               f"{fit.n_objects} objects and {fit.n_control} control point(s)"
                               + (f"; {fit.n_outliers} click(s) left out as outliers" if fit.n_outliers else "")
                               + ". Nothing changes until you Apply."
                               + (f" The {fit.control_unused} control point(s) seen were not used: fitting all five "
                                  f"parameters needs {fit.control_needed}; it used the clicks' own consistency."
                                  if fit.control_unused else ""))
        if fit.png:
            self.image.image = png_to_rgb(fit.png)
            self.image.visible = True
        parts = []
        if len(fit.control):
            parts += ["**Control points**: error of each one's own fused position", ""] + control_rows(fit.control)
            parts.append("")
        parts += ["**Corrections** (relative to the rig as given, ± 1 sigma)", ""] + camera_rows(fit.cameras)
        parts += ["", "```", *fit.lines, "```"]
        if fit.latency_unobservable:
            parts.append("**⚠ The latency is not observable from this drive**: applying keeps it at "
                         f"{fit.calibration.latency_ms:.0f} ± {fit.calibration.latency_sigma_ms:.0f} ms, an "
                         "assumption; the status line will say so.")
        for u in fit.unobservable:
            parts.append(f"- *Not observable*: **{md(u['parameter'])}**: {md(u['reason'], 400)}")
        parts.append("")
        parts.append(md(fit.statement, 2000))
        self._set(self.result_md, "\n".join(parts))

    @staticmethod
    def _set(handle, text: str) -> None:
        if handle.content != text:
            handle.content = text
