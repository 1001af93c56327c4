"""The Analysis tab of one browser tab: error plots against CPOS truth, the spread of repeated observations, and
the GNSS latency estimated from the clicks with a button to apply it to the session.

Thin: the numbers and images come from the session's read model (`geoloc.analysis.error_analysis` of
`SessionWorkflow.view()`) and the workflow (`estimate_latency`); the
latency is applied through `ClientSession.apply_settings`, which stores it in the session (session.json and the
audit log) and recomputes every estimate from the stored pixels (the pixels never change). Plots are computed
on demand ("Refresh"), not on every click.
"""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np

from annotator.events import from_client
from annotator.text import md
from geoloc.analysis import error_analysis

PLOTS = {"error vs distance": "error_vs_distance.png", "error vs speed": "error_vs_speed.png",
         "spread of repeated observations": "spread.png"}


def png_to_rgb(png: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


class AnalysisPanel:
    """Built inside the caller's current GUI container (a tab of the side panel)."""

    def __init__(self, cs):
        self.cs = cs
        self.ws = cs.ws
        gui = cs.client.gui
        self.gui = gui
        self.pngs: dict[str, bytes] = {}
        self.latency = None
        self._busy = threading.Lock()
        has_truth = self.ws.flow.truth is not None
        opts = list(PLOTS) if has_truth else ["spread of repeated observations"]
        self.summary = gui.add_markdown("*Press Refresh to compute the plots from the session as it is now.*")
        self.which = gui.add_dropdown("Plot", opts, initial_value=opts[0])
        self.refresh_btn = gui.add_button("Refresh plots")
        # The panel shows the report's own PNG (geoloc.plots, matplotlib), not a viser plot element: viser 1.1.1's
        # `add_plotly` needs the plotly package (not in the lock) and ships plotly.min.js to the browser, and
        # `add_uplot` takes only uPlot's aligned data (one sorted x array shared by every series, all of one length)
        # with no way to send a `paths` builder (JS callbacks are typed `Never`), so a scatter of two groups with
        # their own x values plus binned median/p95 lines can only be faked with NaN-padded line series. The PNG
        # is the same figure the reviewer gets in the report zip, and it is tested without a browser.
        self.image = gui.add_image(np.full((60, 100, 3), 255, np.uint8), label=None, format="png")
        # in a docked side panel of 260-400 px the plot is too small to read: widen the panel, and back
        self.enlarge_btn = gui.add_button("Enlarge the panel to read the plot")
        self.enlarged = False
        gui.add_markdown("**GNSS latency** (from the spread of repeated observations: the latency at which each "
                         "object's clicks agree best)")
        self.lat_md = gui.add_markdown(f"Session latency now: **{self.ws.flow.latency_ms:g} ms**.")
        self.estimate_btn = gui.add_button("Estimate latency from the clicks")
        self.apply_btn = gui.add_button("Apply the estimated latency to the session", disabled=True)

        self.refresh_btn.on_click(from_client(self.refresh_plots))
        self.enlarge_btn.on_click(from_client(self.toggle_enlarged))
        self.which.on_update(from_client(self.show))
        self.estimate_btn.on_click(from_client(self.estimate))
        self.apply_btn.on_click(from_client(self.apply))

    # -- plots ------------------------------------------------------------------------------------------------
    def refresh_plots(self) -> None:
        ws = self.ws
        t0 = time.perf_counter()
        result = error_analysis(ws.flow.view(), ws.flow.truth, ws.flow.track)
        self.pngs = result["pngs"]
        lines = []
        if result["errors"] is not None:
            for label, s in result["errors"].items():
                lines.append(f"- Error {label}: n = **{s['n']}**" + (
                    f", median **{s['median']:.2f} m**, p95 **{s['p95']:.2f} m**, max {s['max']:.2f} m"
                    if s["n"] else " (no object matched to CPOS truth yet)"))
        sp = result["spread_summary"]
        if sp["n"]:
            lines.append(f"- Spread of repeated observations: {sp['n']} objects observed 2+ times, median RMS "
                         f"**{sp['median_rms_m']:.2f} m**, widest #{md(sp['widest_object_id'])} "
                         f"{sp['widest_rms_m']:.2f} m")
        else:
            lines.append("- Spread: no object observed twice yet.")
        lines.append(f"*Computed in {(time.perf_counter() - t0) * 1000:.0f} ms at latency {ws.flow.latency_ms:g} ms "
                     f"({ws.flow.mode} mode).*")
        self.summary.content = "\n".join(lines)
        self.show()

    def show(self) -> None:
        key = PLOTS.get(self.which.value)
        png = self.pngs.get(key)
        if png is None:
            if self.pngs:
                self.summary.content += f"\n\n*No data for “{md(self.which.value)}” yet.*"
            return
        self.image.image = png_to_rgb(png)

    def toggle_enlarged(self) -> None:
        """Widen the side panel over most of the window (the plot readable), or back to its width."""
        side = self.cs.side
        if side is None:
            return
        self.enlarged = not self.enlarged
        side.enlarge(self.enlarged)
        self.enlarge_btn.label = ("Narrow the panel again" if self.enlarged else "Enlarge the panel to read the plot")

    # -- latency ----------------------------------------------------------------------------------------------
    def estimate(self) -> None:
        if not self._busy.acquire(blocking=False):
            return
        self.lat_md.content = "Estimating the latency from the stored clicks…"
        self.apply_btn.disabled = True

        def run():
            try:
                ws = self.ws
                t0 = time.perf_counter()
                est = ws.flow.estimate_latency()
                self.latency = est
                dt = time.perf_counter() - t0
                if est.observable:
                    self.lat_md.content = (f"Estimated: **{est.latency_ms:.0f} ± {est.sigma_ms:.0f} ms** from "
                                           f"{est.n_objects} objects, {est.n_obs} observations (RMS spread "
                                           f"{est.rms_spread_zero_m:.3f} m at 0 ms → {est.rms_spread_m:.3f} m); "
                                           f"session now {ws.flow.latency_ms:g} ms. ({dt:.1f} s)")
                    self.apply_btn.disabled = False
                else:
                    self.lat_md.content = f"Not applied: {md(est.message, 500)}. Session now {ws.flow.latency_ms:g} ms."
            except Exception as exc:  # a failed estimate must not break the tab
                self.lat_md.content = f"Latency estimate failed: {md(str(exc), 300)}"
            finally:
                self._busy.release()

        threading.Thread(target=run, name="latency-estimate", daemon=True).start()

    def apply(self) -> None:
        est = self.latency
        if est is None or not est.observable:
            self.cs.panel.set_message("Estimate the latency first (it must be observable).", "refused")
            return
        value = round(float(est.latency_ms), 1)
        self.cs.apply_settings(self.ws.flow.mode, value, latency_source="estimated")
        if abs(self.ws.flow.latency_ms - value) < 1e-9:
            self.lat_md.content = (f"Applied: the session's latency is now **{value:g} ms**; every estimate was "
                                   "recomputed from the stored pixels. Refresh the plots to see the effect.")
            self.apply_btn.disabled = True
