"""The Calibration tab in the browser: the session's markers with truth listed, Run fits in the background, Apply
recomputes every estimate (the status line says "calibrated"), undo takes it back bit for bit."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from waiting import wait_until

from geoloc.locate import locate_arrays
from geoloc.workflow import estimate_record

pytestmark = [pytest.mark.screenshot, pytest.mark.filterwarnings("ignore:Queued a .* on a closed connection")]


def _store_clicks(app, recording):
    """Every object of the demo drive clicked exactly at its base in every (5 fps) frame that shows it, stored as
    kari's observations (markers as markers), as an afternoon of annotation would leave the session."""
    flow = app.ws.flow
    clicks = pd.read_csv(recording / "clicks_truth.csv")
    kinds = pd.read_csv(recording / "truth.csv").set_index("object_id")["kind"]
    for name, g in clicks.groupby("object_id"):
        loc = locate_arrays(flow.rig, flow.track, g["camera"].to_numpy(), g["t_us"].to_numpy(np.int64),
                            g[["u", "v"]].to_numpy(float), flow.mode, flow.latency_ms)
        oid = None
        for k, r in enumerate(g.itertuples()):
            ch = flow.session.add_observation("kari", oid, r.camera, int(r.frame), int(r.t_us), float(r.u),
                                              float(r.v), estimate_record(loc, k),
                                              None if oid else {"kind": kinds[name], "sign_code": "", "note": name})
            oid = ch.object_id
    flow.refresh_fused(wait_3d=True)


def _positions(flow):
    return {o.id: (o.lat, o.lon) for o in flow.session.live_observations()}


def test_calibration_tab_run_apply_recompute_undo(tab_factory, app, demo_recording, e2e, tmp_path):
    _store_clicks(app, demo_recording)
    flow = app.ws.flow
    before = _positions(flow)
    tab = tab_factory("kari", viewport=(1600, 900))
    tab.text("All changes saved")
    tab.text("uncalibrated")
    tab.page.get_by_role("tab", name="Calibration").click()
    tab.text("Control points seen (3")
    for m in ("M01", "M02", "M03"):
        tab.text(m)
    tab.page.get_by_role("button", name="Run the calibration fit").click()
    tab.text("Fitted", timeout=300)
    tab.text("leave-one-out")
    tab.text("Calibration fit finished in")  # the message line no longer says it started
    assert _positions(flow) == before and flow.calibration.kind == "prior"  # nothing changes before Apply
    fit = flow.calibration_fit
    # the demo's camera is 0.1 deg off in pitch and yaw, its GNSS noisy: the markers come closer on the whole
    assert fit.done and fit.control["residual_after_m"].sum() < fit.control["residual_before_m"].sum()

    tab.page.get_by_role("button", name="Enlarge the panel to read the fit").click()
    tab.page.get_by_role("button", name="Narrow the panel again").wait_for(timeout=30000)

    def plot_width():
        imgs = [i.bounding_box() for i in tab.page.locator("img").all() if i.is_visible()]
        return max((b["width"] for b in imgs if b), default=0)

    wait_until(lambda: plot_width() >= 700, "the residual plot shown wide")
    shot = tmp_path / "calibration.png"
    shot.write_bytes(tab.wait_screen_settled())
    e2e.copy_screenshot(shot, "calibration.png")
    tab.page.get_by_role("button", name="Narrow the panel again").click()

    tab.page.get_by_role("button", name="Apply the calibration to the session").click()
    tab.text("calibration applied", timeout=120)
    tab.text("Session now: calibrated")
    wait_until(lambda: tab.page.get_by_text("· calibrated").count() > 0, "the status line to say calibrated")
    after = _positions(flow)
    assert set(after) == set(before) and all(after[k] != before[k] for k in before)
    markers = [f for f in flow.fused.values() if f.truth_id in ("M01", "M02", "M03")]
    assert len(markers) == 3 and sum(f.error_m for f in markers) < fit.control["residual_before_m"].sum()

    tab.page.get_by_role("button", name="Undo (Ctrl+Z)").click()
    tab.text("undone: applying the calibration", timeout=120)
    wait_until(lambda: flow.calibration.kind == "prior", "the calibration undone")
    assert _positions(flow) == before
    tab.text("Session now: uncalibrated")
