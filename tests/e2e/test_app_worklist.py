"""In the browser: the NVDB worklist walks the NVDB signs in driving order; a click on the real base links
an object to the NVDB id; P marks "not present", O skips; undo takes a mark back."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest
from waiting import wait_until

pytestmark = pytest.mark.filterwarnings("ignore:Queued a .* on a closed connection")


def _blur(tab):
    tab.page.evaluate("document.activeElement && document.activeElement.blur()")


def _truth_base(recording, ws, item):
    """The real base (clicks_truth pixel) of the truth object nearest the NVDB sign, in the item's frame."""
    t = pd.read_csv(recording / "truth.csv")
    k = int(np.argmin(np.hypot(t["e_utm33"] - item["e_utm33"], t["n_utm33"] - item["n_utm33"])))
    c = pd.read_csv(recording / "clicks_truth.csv")
    c = c[(c["object_id"] == t["object_id"].iloc[k]) & (c["camera"] == item["camera"])]
    row = c.iloc[int(np.argmin(np.abs(c["frame"].to_numpy() - int(item["frame"]))))]
    return row, t.iloc[k]


@pytest.mark.screenshot
def test_worklist_link_not_present_skip_and_undo(tab_factory, app, demo_recording, e2e, tmp_path):
    plan = app.ws.flow.worklist()
    n = len(plan)
    assert n >= 3
    tab = tab_factory("kari")
    tab.text("All changes saved")
    tab.wait_fitted()
    tab.page.get_by_role("tab", name="Worklist").click()
    tab.text(f"{n} NVDB signs: 0 found, 0 not present, 0 skipped, {n} to do")

    # G: the first NVDB sign in driving order, at its best frame, ringed in the frame
    _blur(tab)
    tab.page.keyboard.press("G")
    first = plan.iloc[0]
    tab.text(f"NVDB {first['nvdb_id']} (")
    wait_until(lambda: tab.cs.state.frame == int(first["frame"]) and tab.cs.state.worklist_nvdb == first["nvdb_id"],
               "the tab at the sign's best frame")
    assert tab.cs.pump.wait_idle(30)
    wait_until(lambda: any(k.endswith("ov_worklist/marks") for k in tab.cs.view._nodes), "the worklist ring")

    # a click on the real base starts an object linked to that NVDB id
    base, truth = _truth_base(demo_recording, app.ws, first)
    if int(base["frame"]) != int(first["frame"]):
        tab.goto_frame(int(base["frame"]))
    tab.click_pixel(float(base["u"]), float(base["v"]))
    tab.text("Saved: new object #1")
    obj = app.ws.flow.session.objects[1]
    assert obj.nvdb_id == first["nvdb_id"]
    tab.text(f"{n} NVDB signs: 1 found, 0 not present, 0 skipped, {n - 1} to do")
    f = app.ws.flow.fused[1]
    assert np.hypot(f.e_utm33 - truth["e_utm33"], f.n_utm33 - truth["n_utm33"]) < 1.0

    # G goes on to the next sign; P marks it not present and moves on; O skips that one
    _blur(tab)
    tab.page.keyboard.press("G")
    second, third = plan.iloc[1], plan.iloc[2]
    tab.text(f"NVDB {second['nvdb_id']} (")
    _blur(tab)
    tab.page.keyboard.press("P")
    tab.text(f"NVDB {second['nvdb_id']} marked not present")
    wait_until(lambda: tab.cs.state.worklist_nvdb == third["nvdb_id"], "the worklist on the third sign")
    _blur(tab)
    tab.page.keyboard.press("O")
    tab.text(f"NVDB {third['nvdb_id']} marked skipped")
    tab.text(f"{n} NVDB signs: 1 found, 1 not present, 1 skipped, {n - 3} to do")
    assert app.ws.flow.session.nvdb_mark_map() == {second["nvdb_id"]: "not_present", third["nvdb_id"]: "skipped"}
    tab.next_paint()
    shot = tmp_path / "worklist.png"
    tab.page.screenshot(path=str(shot))
    e2e.copy_screenshot(shot, "worklist.png")

    # undo takes the skip back
    _blur(tab)
    tab.page.keyboard.press("Control+z")
    tab.text("Saved: undone")
    tab.text(f"{n} NVDB signs: 1 found, 1 not present, 0 skipped, {n - 2} to do")
    assert app.ws.flow.session.nvdb_mark_map() == {second["nvdb_id"]: "not_present"}


def test_a_click_without_proposals_says_why_and_the_worklist_then_suggests_frames_from_it(tab_factory, app,
                                                                                           demo_recording, e2e):
    """NVDB has S01 8 m off (the demo's displaced sign): its best frame by NVDB's position shows the real base 4 m
    away at the bonnet's edge. A click there gets no proposals: the app says so and why, and from then on the
    worklist sends the analyst to frames chosen from the click's own estimate, where the real base is ~12 m away."""
    plan = app.ws.flow.worklist()
    item = plan[plan["nvdb_id"] == "910848010"].iloc[0]
    tab = tab_factory("kari")
    tab.text("All changes saved")
    tab.wait_fitted()
    tab.page.get_by_role("tab", name="Worklist").click()
    tab.page.get_by_role("tab", name="Worklist").wait_for()
    assert plan.iloc[0]["nvdb_id"] == "910848010"  # the first along the drive
    _blur(tab)
    tab.page.keyboard.press("G")
    tab.text("NVDB 910848010 (362.50), to do: NVDB's position is best seen in frame")
    assert tab.cs.pump.wait_idle(30) and tab.cs.state.frame == int(item["frame"])
    c = e2e.clicks_truth(demo_recording, "S01")
    base = c[c["frame"] == int(item["frame"])].iloc[0]
    assert base["distance_m"] < 6  # the real base is at the bonnet's edge in NVDB's best frame
    tab.click_pixel(float(base["u"]), float(base["v"]))
    tab.text("Saved: new object #1")
    said = tab.text("No proposals for #1: in the").inner_text()
    assert "Saved: new object #1" in tab.panel_text()  # the notice goes under the click's line, not over it
    assert "the tracker lost the base" in said or "forward-backward" in said, said
    m = re.search(r"Click its base in frame (\d+) \((\d+) m\)", said)
    assert m, said
    frame = int(m.group(1))
    assert frame != int(item["frame"])
    true_range = float(c[c["frame"] == frame]["distance_m"].iloc[0])
    assert abs(true_range - 12.0) < 2.5, (frame, true_range)  # chosen from the click's estimate, not NVDB's
    tab.text(f"click it again in frame {frame} (")  # the worklist tab says the same
    # going to the sign again ("Go to NVDB sign") goes there, not to NVDB's best frame
    tab.cs.side.worklist.go("910848010")
    tab.text(f"found: its linked object's own estimate is best seen in frame {frame} of")
    wait_until(lambda: tab.cs.state.frame == frame, "the tab on the suggested frame")
