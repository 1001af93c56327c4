"""Issue 13 in the browser: what stood in a new analyst's way in the first hour (undo across review, a new object's
sign code, the place after a reload, the small things), each checked through the page as an analyst meets it."""

from __future__ import annotations

import numpy as np
import pytest
from waiting import wait_until

pytestmark = pytest.mark.filterwarnings("ignore:Queued a .* on a closed connection")


def _pick(e2e, recording, object_id, near_m=12.0):
    c = e2e.clicks_truth(recording, object_id)
    return c.iloc[int(np.argmin(np.abs(c["distance_m"].to_numpy() - near_m)))]


def _click_base(tab, e2e, recording, object_id, near_m=12.0, want="Saved: "):
    r = _pick(e2e, recording, object_id, near_m)
    tab.goto_frame(int(r["frame"]))
    tab.wait_fitted()
    tab.click_pixel(float(r["u"]), float(r["v"]))
    tab.text(want)
    assert tab.cs.wait_idle(30)
    return r


def test_new_object_starts_without_the_previous_code(tab_factory, app, demo_recording, e2e):
    """Point 7: N starts a new object with an empty sign code; the last code is offered, not set."""
    tab = tab_factory("kari")
    tab.text("All changes saved")
    cs = tab.cs
    cs.edit(sign_code="142")  # what choosing a code in the dropdown does while nothing is selected
    wait_until(lambda: tab.row_input("Sign code").input_value() == "142 Barn", "the code in the field")
    _click_base(tab, e2e, demo_recording, "S01", want="Saved: new object #1")
    assert app.ws.session.objects[1].sign_code == "142"
    tab.page.keyboard.press("N")
    tab.text("The next click starts a new object")
    tab.text("The last new object had sign code")
    wait_until(lambda: tab.row_input("Sign code").input_value() == "(none)", "the Sign code field to be empty")
    assert tab.row_input("Code (free text)").input_value() == ""
    _click_base(tab, e2e, demo_recording, "S02", want="Saved: new object #2")
    assert app.ws.session.objects[2].sign_code == ""


def test_undo_of_reviewed_work_asks_and_undo_anyway_is_audited(tab_factory, app, demo_recording, e2e):
    """Point 4: Ctrl+Z right after a confirm does not delete the confirmed object silently: the app says so and
    asks; "Keep it as reviewed" keeps it, "Undo anyway" undoes it and the audit log shows review.overridden."""
    tab = tab_factory("kari")
    tab.text("All changes saved")
    _click_base(tab, e2e, demo_recording, "S01", want="Saved: new object #1")
    cs = tab.cs
    app.ws.review(cs.state, 1, "submit")
    app.ws.review(cs.state, 1, "confirm")
    assert app.ws.session.objects[1].review_status == "confirmed"
    tab.page.keyboard.press("Control+z")
    dialog = tab.page.get_by_role("dialog")
    dialog.get_by_text("Undo a reviewed change?").wait_for()
    assert "#1 (confirmed)" in dialog.inner_text()
    tab.text("Undo not done: it would change reviewed work")
    dialog.get_by_role("button", name="Keep it as reviewed").click()
    tab.text("Undo cancelled: the reviewed work is kept.")
    assert not app.ws.session.objects[1].deleted and app.ws.session.objects[1].review_status == "confirmed"

    tab.page.keyboard.press("Control+z")
    tab.page.get_by_role("dialog").get_by_role("button", name="Undo anyway").click()
    tab.text("Saved: undone")
    wait_until(lambda: app.ws.session.objects[1].deleted, "the forced undo")
    log = app.ws.session.audit_log()
    over = log[log["what"] == "review.overridden"]
    assert len(over) == 1 and int(over["entity_id"].iloc[0]) == 1 and over["analyst"].iloc[0] == "kari"


def test_reload_comes_back_to_the_frame_and_the_selection(tab_factory, app, demo_recording, e2e):
    """Point 8: a reload keeps the place: the same frame and the same selected object."""
    tab = tab_factory("kari")
    tab.text("All changes saved")
    r = _click_base(tab, e2e, demo_recording, "S02", want="Saved: new object #1")
    frame = int(r["frame"])
    assert frame > 0
    tab.load(lambda: tab.page.reload())
    tab.text("Analyst: kari")  # the name comes back from the browser
    tab.text(f"Frame {frame} /")
    cs = tab.cs
    wait_until(lambda: cs.state.frame == frame and cs.state.selected == 1, "the frame and the selection back")
    tab.text("Editing #1")
    wait_until(lambda: tab.row_input("Selected").input_value().startswith("#1"), "#1 in Selected")
