"""Rapid clicks in a real browser: a burst of clicks on one tab, with both cores busy, is one object."""

from __future__ import annotations

import time

import numpy as np
import pytest
from cpu_load import Load
from waiting import wait_until

pytestmark = pytest.mark.filterwarnings("ignore:Queued a .* on a closed connection")

# viser's page sends at most one click per 50 ms (a throttle that keeps the latest): of clicks closer together than
# that only the first and the last reach the server, so each click of the burst is sent once the server has the last


def test_seven_quick_clicks_with_nothing_selected_are_one_object_of_seven(tab_factory, app, demo_recording, e2e):
    """A double click, or a slow machine catching up on a burst of clicks: viser handles each click in a thread
    pool, and each click read the selection before the one before had set it (three objects of 4 + 2 + 1). Here
    both cores are kept busy and each click is made slow on purpose (0.3 s, a machine far behind): the clicks of
    the tab still run one by one, in order, into one new object."""
    tab = tab_factory("kari")
    tab.text("All changes saved")
    tab.wait_fitted()
    c = e2e.clicks_truth(demo_recording, "S02")
    row = c.iloc[int(np.argmin(np.abs(c["distance_m"].to_numpy() - 10.0)))]
    tab.goto_frame(int(row["frame"]))
    tab.wait_fitted()
    u, v = float(row["u"]), float(row["v"])
    fast = app.ws.flow.add_click

    def slow_click(*args, **kw):
        time.sleep(0.3)
        return fast(*args, **kw)

    app.ws.flow.add_click = slow_click
    arrived = []

    async def count(event) -> None:  # viser runs it on its event loop as each click message arrives
        arrived.append(event)

    tab.cs.view.image.on_click(count)
    with Load(2, use_stress_ng=False):
        xy = [tab.screen_xy(u + 4 * (i - 3), v) for i in range(7)]
        for i, (x, y) in enumerate(xy):
            tab.page.mouse.click(x, y)
            wait_until(lambda i=i: len(arrived) > i, f"click {i + 1} at the server")
        tab.text("#1 now 7 obs", timeout=60)
        assert tab.cs.wait_idle(60)
    s = app.ws.flow.session
    objs = s.live_objects()
    assert [len(s.observations_of(o.id)) for o in objs] == [7], [len(s.observations_of(o.id)) for o in objs]
    us = [o.u for o in sorted(s.observations_of(objs[0].id), key=lambda o: o.id)]
    assert us == sorted(us), us  # in the order they were clicked
    wait_until(lambda: "1 objects, 7 observations" in tab.panel_text(), "the status line after the last click")
