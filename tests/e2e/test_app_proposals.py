"""Proposals in the browser: one click, the proposals appear (panel line, rings in the frame), A accepts them all."""

from __future__ import annotations

import re

import numpy as np
import pytest
from waiting import wait_until

pytestmark = pytest.mark.filterwarnings("ignore:Queued a .* on a closed connection")


def _shown(tab):
    m = re.search(r"UTM33 E ([\d.]+) N ([\d.]+)", tab.panel_text())
    return (float(m.group(1)), float(m.group(2))) if m else None


def test_one_click_then_A_accepts_the_proposals(tab_factory, app, demo_recording, e2e):
    tab = tab_factory("kari")
    tab.text("All changes saved")
    tab.wait_fitted()
    c = e2e.clicks_truth(demo_recording, "S04")  # seen over many frames as the car approaches
    row = c.iloc[int(np.argmin(np.abs(c["distance_m"].to_numpy() - 10.0)))]
    tab.goto_frame(int(row["frame"]))
    tab.click_pixel(float(row["u"]), float(row["v"]))
    tab.text("Saved: new object #1")
    m = re.search(r"(\d+) proposed in frames (\d+)-(\d+)", tab.text("proposed in frames").inner_text())
    n, a, b = int(m.group(1)), int(m.group(2)), int(m.group(3))
    assert n >= 9 and a < int(row["frame"]) < b
    assert len(app.ws.flow.session.live_observations()) == 1  # nothing is stored before the analyst accepts

    # scrubbing to a proposed frame rings the proposal there
    p = app.ws.flow.proposals_of(1).iloc[0]
    tab.goto_frame(int(p["frame"]))
    wait_until(lambda: any(k.endswith("ov_proposals/marks") for k in tab.cs.view._nodes), "the proposal's ring")

    tab.page.evaluate("document.activeElement.blur()")  # out of the Frame box: keys there are typing
    tab.page.keyboard.press("A")
    tab.text(f"Saved: {n} proposal(s) accepted as observations of #1")
    obs = app.ws.flow.session.observations_of(1)
    assert len(obs) == n + 1 >= 10 and sorted(o.source for o in obs) == ["clicked"] + ["tracked"] * n
    assert app.ws.flow.wait_3d()
    f = app.ws.flow.fused[1]
    assert f.n_obs >= 10
    tab.text(f"fused ±{f.sigma_m:.2f} m from {f.n_obs} obs")
    shown = wait_until(lambda: (s := _shown(tab)) and abs(s[0] - app.ws.flow.fused[1].e_utm33) < 0.01 and s,
                       "the panel showing the fused estimate")
    truth = e2e.truth_of(demo_recording, "S04")
    err = float(np.hypot(shown[0] - truth["e_utm33"], shown[1] - truth["n_utm33"]))
    assert err < 0.3, f"fused estimate shown is {err:.3f} m from CPOS truth"

    # one undo takes the accepted proposals back; they are proposals again
    tab.page.keyboard.press("Control+z")
    tab.text("Saved: undone")
    assert [o.source for o in app.ws.flow.session.observations_of(1)] == ["clicked"]
    tab.text(f"{n} proposed in frames {a}-{b}")

    # Del rejects the ring in this frame, Enter accepts the one in this frame
    left = app.ws.flow.proposals_of(1)
    f0, f1 = int(left["frame"].iloc[0]), int(left["frame"].iloc[-1])
    tab.goto_frame(f0)
    tab.page.evaluate("document.activeElement.blur()")
    tab.page.keyboard.press("Delete")
    tab.text(f"Proposal of #1 in frame {f0} rejected")
    tab.text(f"{n - 1} proposed in frames")
    assert f0 not in set(app.ws.flow.proposals_of(1)["frame"]) and len(app.ws.flow.session.observations_of(1)) == 1
    tab.goto_frame(f1)
    tab.page.evaluate("document.activeElement.blur()")
    tab.page.keyboard.press("Enter")
    tab.text("Saved: 1 proposal(s) accepted as observations of #1")
    assert sorted(o.frame for o in app.ws.flow.session.observations_of(1)) == sorted([int(row["frame"]), f1])

    # the option: on for the session, in the audit log
    tab.page.get_by_text("Accept proposals automatically").click()
    wait_until(lambda: app.ws.flow.auto_accept, "automatic accepting on")
    assert "settings.update" in set(app.ws.flow.session.audit_log()["what"])
