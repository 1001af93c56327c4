"""End to end in headless Chromium: the demo drive, a click on a sign's known base pixel, reload, two browsers."""

from __future__ import annotations

import re

import numpy as np
import pytest
from waiting import wait_until

pytestmark = pytest.mark.filterwarnings("ignore:Queued a .* on a closed connection")


def _pick(e2e, recording, object_id, near_m=10.0):
    c = e2e.clicks_truth(recording, object_id)
    return c.iloc[int(np.argmin(np.abs(c["distance_m"].to_numpy() - near_m)))]


def _shown_utm(tab) -> tuple[float, float]:
    m = re.search(r"UTM33 E ([\d.]+) N ([\d.]+)", tab.panel_text())
    assert m, "no position shown"
    return float(m.group(1)), float(m.group(2))


@pytest.mark.screenshot
def test_demo_click_known_base_pixel_then_reload(tab_factory, app, demo_recording, e2e, tmp_path):
    tab = tab_factory("kari")
    tab.text("All changes saved")
    tab.wait_fitted()
    row = _pick(e2e, demo_recording, "S02")
    before = tab.wait_screen_settled(clip_canvas=True)
    tab.goto_frame(int(row["frame"]))
    tab.wait_canvas_changed(before, f"frame {int(row['frame'])} on the screen")
    t_label = tab.click_and_time(float(row["u"]), float(row["v"]), "Saved: new object #1")
    assert re.search(r"\d+\.\d m from the camera, ±\d\.\d\d m", tab.panel_text())
    print(f"\nclick to label: {t_label:.2f} s")  # target 0.5 s, measured by benchmarks/annotator.py (no timed asserts)
    obs = app.ws.flow.session.live_observations()
    assert len(obs) == 1 and obs[0].analyst == "kari"
    assert abs(obs[0].u - row["u"]) < 1.5 and abs(obs[0].v - row["v"]) < 1.5  # screen pixel = 1.6 image px
    truth = e2e.truth_of(demo_recording, "S02")
    e, n = _shown_utm(tab)
    err = float(np.hypot(e - truth["e_utm33"], n - truth["n_utm33"]))
    assert err < 0.3, f"estimate shown is {err:.3f} m from CPOS truth"

    # reload: the name comes back from the browser, the object and its estimate are still there
    tab.load(tab.page.reload)
    tab.text("Analyst: kari")
    tab.text("1 objects")
    assert tab.page.get_by_role("dialog").count() == 0
    tab.row_input("Selected").click()
    tab.page.get_by_role("option", name=re.compile(r"^#1 sign")).click()
    tab.text("Editing #1")
    e2, n2 = _shown_utm(tab)
    assert (e2, n2) == (e, n)
    tab.cs.pump.wait_idle(10)
    assert tab.cs.state.frame == int(row["frame"])  # selecting jumped to its best frame

    # a second look at the sign from further away, the rings on, for the screenshot in the user guide
    row2 = _pick(e2e, demo_recording, "S02", near_m=16.0)
    tab.goto_frame(int(row2["frame"]))
    tab.wait_fitted()
    tab.click_pixel(float(row2["u"]), float(row2["v"]))
    tab.text("#1 now 2 obs")
    tab.page.get_by_text("Overlays", exact=True).click()
    tab.page.get_by_text("Ground distance rings 5 / 10 / 15 m").click()
    wait_until(lambda: tab.cs.state.overlays["rings"], "the rings overlay on")
    tab.row_input("Sign code").click()
    tab.page.get_by_role("option", name="142 Barn").click()
    tab.text("Saved: #1 sign_code = '142'")
    assert app.ws.flow.session.objects[1].sign_code == "142"
    tab.page.get_by_text("Overlays", exact=True).click()  # fold it again: the screenshot shows the top
    tab.text("All changes saved").scroll_into_view_if_needed()
    shot = tmp_path / "annotator.png"
    shot.write_bytes(tab.wait_screen_settled())  # software rendering draws a few frames per second
    e2e.copy_screenshot(shot, "annotator.png")


def test_two_browsers_share_objects_not_frames(tab_factory, app, demo_recording, e2e):
    ana = tab_factory("ana")
    bo = tab_factory("bo")
    for t in (ana, bo):
        t.text("All changes saved")
        t.wait_fitted()
    row = _pick(e2e, demo_recording, "S01", near_m=9.0)
    ana.goto_frame(int(row["frame"]))
    assert bo.cs.state.frame == 0  # each tab has its own frame
    ana.click_pixel(float(row["u"]), float(row["v"]))
    ana.text("Saved: new object #1")
    bo.text("1 objects")  # everyone's list follows (the 2 s target: benchmarks/annotator.py; no timed asserts)
    assert bo.cs.state.selected is None and bo.cs.state.frame == 0
    # bo adds an observation of the same sign from another frame, recorded under bo's name
    bo.row_input("Selected").click()
    bo.page.get_by_role("option", name=re.compile(r"^#1 sign")).click()
    # selecting jumps to the object's best frame: let that land before typing another frame (else the jump can
    # arrive after the typed frame and win)
    bo.text(f"Frame {app.ws.flow.view().best_frame(1)[1]} /")
    row2 = _pick(e2e, demo_recording, "S01", near_m=14.0)
    bo.goto_frame(int(row2["frame"]))
    bo.wait_fitted()
    # Shift+click zooms in 2x around the point (twice: 4x), stores nothing; the click maths stay exact
    z0 = float(bo.cs.client.camera.position[2])
    for k in (1, 2):
        x, y = bo.screen_xy(float(row2["u"]), float(row2["v"]))
        bo.page.keyboard.down("Shift")
        bo.page.mouse.click(x, y)
        bo.page.keyboard.up("Shift")
        wait_until(lambda k=k: abs(float(bo.cs.client.camera.position[2]) - z0 / 2**k) < 1e-3, f"the {2**k}x zoom")
    # the zoom is the shift-click's outcome: once it landed and bo's callbacks are done, nothing was stored
    assert bo.cs.wait_idle(30)
    assert len(app.ws.flow.session.live_observations()) == 1
    bo.click_pixel(float(row2["u"]), float(row2["v"]))
    bo.text("#1 now 2 obs")
    mine = [o for o in app.ws.flow.session.live_observations() if o.analyst == "bo"][0]
    assert abs(mine.u - row2["u"]) < 0.5 and abs(mine.v - row2["v"]) < 0.5  # zoomed 4x: sub-pixel clicks
    bo.page.keyboard.press("F")  # fit the whole frame again
    wait_until(lambda: abs(float(bo.cs.client.camera.position[2]) - z0) < 1e-3, "the frame fitted again (F)")
    assert sorted(o.analyst for o in app.ws.flow.session.live_observations()) == ["ana", "bo"]
    assert ana.cs.state.frame == int(row["frame"])
    # undo is per analyst: ana's undo removes ana's click only
    ana.page.get_by_role("button", name="Undo (Ctrl+Z)").click()
    ana.text("Saved: undone")
    assert [o.analyst for o in app.ws.flow.session.live_observations()] == ["bo"]


def test_script_in_a_note_is_shown_as_text(tab_factory, app, demo_recording, e2e):
    tab = tab_factory("<b>eve</b>")
    tab.wait_fitted()
    row = _pick(e2e, demo_recording, "S03", near_m=10.0)
    tab.goto_frame(int(row["frame"]))
    tab.click_pixel(float(row["u"]), float(row["v"]))
    tab.text("Saved: new object #1")
    evil = "<img src=x onerror=window.__pwned=1><script>window.__pwned=2</script>"
    tab.row_input("Note").fill(evil)
    tab.text("All changes saved", timeout=5)
    wait_until(lambda: app.ws.flow.session.objects[1].note == evil, "the note stored")
    tab.text("Note: <img src=x onerror")  # shown literally
    assert tab.page.evaluate("window.__pwned === undefined")
    assert tab.page.locator("img[src='x']").count() == 0
    assert "Analyst: <b>eve</b>" in tab.panel_text()
