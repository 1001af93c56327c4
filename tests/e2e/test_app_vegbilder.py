"""In headless Chromium: the app opens a recording imported from the road authority's real road images
(`geoloc import-vegbilder ... --position centreline`), and a click on a ground pixel gives a position and an
uncertainty that holds the calibration's and the road-reference position's terms."""

from __future__ import annotations

import re

import numpy as np
import pytest
from synth import SHARED

from geoloc.geodesy import utm33_from_latlon
from geoloc.locate import locate_arrays
from geoloc.recording import open_recording
from geoloc.vegbilder import CAMERA, import_vegbilder

pytestmark = pytest.mark.filterwarnings("ignore:Queued a .* on a closed connection")
FV286 = SHARED / "reference" / "vegbilder" / "Fv286_hp01_F2_2018-06-21"
M4478 = "Fy06_Fv286_hp01_F2_m4478.jpg"


@pytest.fixture(scope="module")
def vegbilder_recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("veg") / "recording"
    import_vegbilder(FV286, out, position="centreline")
    return out


@pytest.fixture
def veg_app(vegbilder_recording, tmp_path):
    from annotator.app import start

    a = start(tmp_path / "session", vegbilder_recording, port=0, say=lambda m: None)
    yield a
    a.stop()


@pytest.mark.screenshot
def test_app_opens_road_images_and_locates_a_ground_click(browser, veg_app, vegbilder_recording, e2e, tmp_path):
    tab = e2e.Tab(browser, veg_app, "kari")
    try:
        tab.text("All changes saved")
        tab.wait_fitted()
        with open_recording(vegbilder_recording) as rec:
            frame = rec.cameras[CAMERA].files.index(M4478)
            u, v = 700.0, 900.0  # asphalt of the car's lane, ~6.7 m ahead
            loc = locate_arrays(rec.rig, rec.track, CAMERA, np.array([rec.cameras[CAMERA].t_us[frame]]),
                                np.array([[u, v]]))
        want_e, want_n = utm33_from_latlon(loc.lat, loc.lon)
        before = tab.wait_screen_settled(clip_canvas=True)
        tab.goto_frame(frame)
        tab.wait_canvas_changed(before, f"frame {frame} on the screen")
        tab.click_pixel(u, v)
        tab.text("Saved: new object #1")
        obs = veg_app.ws.flow.session.live_observations()
        assert len(obs) == 1 and obs[0].frame == frame
        ou, ov = obs[0].u, obs[0].v
        assert abs(ou - u) < 3 and abs(ov - v) < 3  # one screen pixel is ~2 image pixels here
        m = re.search(r"UTM33 E ([\d.]+) N ([\d.]+)", tab.panel_text())
        assert m, tab.panel_text()
        e, n = float(m.group(1)), float(m.group(2))
        assert np.hypot(e - want_e[0], n - want_n[0]) < 0.3  # the library's answer for that pixel
        s = re.search(r"\d+\.\d m from the camera, ±(\d\.\d\d) m", tab.panel_text())
        assert s, tab.panel_text()
        assert 2.1 < float(s.group(1)) < 2.6  # 1.5 m per axis (road reference) + the calibration's pitch/yaw
        shot = tmp_path / "vegbilder.png"
        shot.write_bytes(tab.wait_screen_settled())
        e2e.copy_screenshot(shot, "vegbilder.png")
        assert not tab.errors, tab.errors
    finally:
        tab.close()
