"""A new analyst's first hour on the demo, point by point in the browser: the keys never move the frame view, the
layout holds at 1280x720, a reload keeps the name, Alt+click reads the distance from the camera, and the small
things (one line about missing cameras, one label per NVDB sign, undo in words)."""

from __future__ import annotations

import numpy as np
import pytest
from waiting import wait_until

pytestmark = pytest.mark.filterwarnings("ignore:Queued a .* on a closed connection")


def _blur(tab):
    tab.page.evaluate("document.activeElement && document.activeElement.blur()")


def _camera(cs):
    cam = cs.client.camera
    return np.concatenate([np.asarray(cam.position, float), np.asarray(cam.look_at, float)])


def test_no_key_moves_the_frame_view(tab_factory, app):
    """A (accept all), and W, S, D, Q, E and the arrows, which viser binds to its 3D camera, leave the view where it
    is: the canvas shows the same picture and the camera the browser reports has not moved. A still works."""
    tab = tab_factory("kari")
    tab.text("All changes saved")
    tab.wait_fitted()
    cs = tab.cs
    before_png = tab.wait_screen_settled(clip_canvas=True)
    before = _camera(cs)
    for key in ("A", "W", "S", "D", "Q", "E", "ArrowLeft", "ArrowRight", "ArrowUp", "ArrowDown", "A"):
        _blur(tab)
        tab.page.keyboard.down(key)
        tab.next_paint()  # the frames drawn while the key is held: where viser's camera would move
        tab.next_paint()
        tab.page.keyboard.up(key)
    tab.text("select an object first: its proposals are accepted")  # A reached the app
    tab.next_paint()
    assert tab.canvas_png() == before_png, "a key moved the frame in the canvas"
    assert np.allclose(_camera(cs), before, atol=1e-6), f"the camera moved: {before} -> {_camera(cs)}"
