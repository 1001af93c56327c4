"""In the browser: the labels at a crowded base sit beside it, Alt+click reads the ground distance, H hides overlays."""

from __future__ import annotations

import re

import numpy as np
import pytest
from waiting import wait_until

pytestmark = pytest.mark.filterwarnings("ignore:Queued a .* on a closed connection")


def _changed_px(a: bytes, b: bytes) -> int:
    import cv2

    ia, ib = (cv2.imdecode(np.frombuffer(x, np.uint8), cv2.IMREAD_COLOR).astype(int) for x in (a, b))
    return int((np.abs(ia - ib).max(axis=2) > 40).sum())


def _labels(cs) -> dict[str, str]:
    """The tab's overlay label nodes (node name -> text) as the server keeps them."""
    return {n: h.text for n, h in cs.view._nodes.items() if cs.view._kinds.get(n) == "label"}


@pytest.mark.screenshot
@pytest.mark.parametrize("viewport", [(1280, 720), (1600, 900)])
def test_labels_beside_the_base_and_h_hides_every_overlay(tab_factory, app, demo_recording, e2e, tmp_path, viewport):
    tab = tab_factory("kari", viewport=viewport)
    tab.text("All changes saved")
    tab.wait_fitted()
    c = e2e.clicks_truth(demo_recording, "S02")
    row = c.iloc[int(np.argmin(np.abs(c["distance_m"].to_numpy() - 16.0)))]
    u, v = float(row["u"]), float(row["v"])
    tab.goto_frame(int(row["frame"]))
    tab.wait_fitted()
    tab.click_pixel(u, v)
    tab.text("Saved: new object #1")
    # the selected object's click and fused position, CPOS truth and the NVDB sign all at one base
    wait_until(lambda: {"truth S02", "NVDB 142"} <= set(_labels(tab.cs).values()), "truth and NVDB labels")
    cs = tab.cs
    assert cs.state.label_scale == pytest.approx(cs.view.label_scale(), rel=0.25)  # sized for this window
    tag = f"{viewport[0]}x{viewport[1]}"
    shot = tmp_path / f"labels-selected-{tag}.png"
    shot.write_bytes(tab.wait_screen_settled(clip_canvas=True))
    e2e.copy_screenshot(shot, f"labels-selected-{tag}.png")

    # Alt+click on the base: the pixel and the ground distance there, and nothing stored
    x, y = tab.screen_xy(u, v)
    tab.page.keyboard.down("Alt")
    tab.page.mouse.click(x, y)
    tab.page.keyboard.up("Alt")
    tab.text("Under the pointer (")
    wait_until(lambda: cs.probe is not None, "the Alt+click's readout")
    (obs,) = app.ws.flow.session.live_observations()
    assert abs(cs.probe["u"] - u) < 1.5 and abs(cs.probe["v"] - v) < 1.5  # one screen pixel is ~2-3.6 image px
    assert abs(cs.probe["range_m"] - obs.range_m) < 0.3
    # what it says is the distance from the camera: the simulator's true camera-to-base range (it said the
    # GNSS antenna's, 1.86 m of lever arm further)
    shown = float(re.search(r"ground ([\d.]+) m from the camera", tab.panel_text()).group(1))
    assert abs(shown - float(row["distance_m"])) < 0.3, (shown, float(row["distance_m"]))
    assert f"{obs.range_m:.1f} m, ±{obs.sigma_m:.2f} m" in _labels(cs).values()  # the click's label: the same
    assert cs.wait_idle(30) and len(app.ws.flow.session.live_observations()) == 1

    tab.page.keyboard.press("N")  # nothing selected: #1 is now an ordinary estimate beside truth and NVDB
    wait_until(lambda: any(t.startswith("#1") for n, t in _labels(cs).items() if "ov_estimates" in n),
               "the estimate's label")
    shown = tab.wait_screen_settled(clip_canvas=True)
    shot = tmp_path / f"labels-{tag}.png"
    shot.write_bytes(shown)
    e2e.copy_screenshot(shot, f"labels-{tag}.png")

    n_before = len(cs.view._nodes)
    assert n_before >= 6  # markers, labels, leader lines
    tab.page.keyboard.press("H")
    tab.text("Overlays hidden")
    wait_until(lambda: len(cs.view._nodes) == 0, "every overlay node removed")
    hidden = tab.wait_canvas_changed(shown, "the frame without overlays")
    assert cs.state.overlays["truth"] and cs.state.overlays["nvdb"]  # the layer switches are kept
    (tmp_path / f"labels-hidden-{tag}.png").write_bytes(hidden)  # looked at, not for the guide

    tab.page.keyboard.press("H")
    tab.text("Overlays shown")
    wait_until(lambda: len(cs.view._nodes) == n_before, "the overlays back")
    tab.wait_canvas_changed(hidden, "the overlays drawn again")
    changed = _changed_px(shown, hidden)
    assert changed > 500, f"hiding the overlays changed only {changed} px"
    # drawn as before, node order aside (a few pixels); a loaded page may hold still for two screenshots while the
    # rest of the nodes are on their way, so this waits for the picture, not for a pause
    wait_until(lambda: _changed_px(shown, tab.canvas_png()) < changed / 4, "the overlays drawn again as before",
               interval_s=0.1)
