"""The annotator's callbacks, called with hand-made events (no browser).

A real viser server runs in-process on a tiny synthetic recording (annotator.testing.make_recording) and a real
websocket client (annotator.testing.WsClient) connects, so every callback has a genuine ClientHandle; the tests
then call the callbacks directly with hand-made events and check the session store and what was sent.
"""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest
import viser
import viser.transforms as vtf
from viser._gui_handles import GuiEvent
from viser._scene_handles import SceneNodePointerEvent
from waiting import wait_until

from annotator import jpeg
from annotator import overlays as ov
from annotator.app import start
from annotator.frame_view import FrameGeometry, pixel_from_ray
from annotator.panel import NEW_OBJECT
from annotator.testing import WsClient, make_recording
from annotator.text import code_from_option, md, option_for_code, where_text
from geoloc.review import ObjectFilter

BROKEN = 7  # a frame whose JPEG is garbage
pytestmark = pytest.mark.filterwarnings("ignore:Queued a .* on a closed connection")


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return make_recording(tmp_path_factory.mktemp("rec") / "recording", n_frames=30, broken_frames=(BROKEN,))


@pytest.fixture
def running(recording, tmp_path):
    app = start(tmp_path / "session", recording, port=0, say=lambda m: None)
    client = WsClient(app.url)
    client.ready()
    cs = wait_session(app)
    cs.set_analyst("kari", remember=False)
    yield app, cs, client
    client.close()
    app.stop()


def wait_session(app, n=1, timeout=30.0):
    def started():
        sessions = app.clients.all()
        return sessions if len(sessions) >= n and all(s.started.is_set() for s in sessions) else None

    s = wait_until(started, f"{n} started client session(s)", timeout)[-1]
    assert s.pump.wait_idle(30)
    return s


def click_event(cs, u, v):
    """The event viser builds for a click on the frame at DriveWorks pixel (u, v), seen from the fitted camera."""
    g = cs.view.geom
    p = g.local([[u, v]])[0]
    p[2] = 0.0
    o = np.array([0.0, 0.0, -2.0])
    d = (p - o) / np.linalg.norm(p - o)
    return SceneNodePointerEvent(client=cs.client, client_id=cs.client.client_id, event="click",
                                 target=cs.view.image, ray_origin=tuple(o), ray_direction=tuple(d),
                                 screen_pos=(0.5, 0.5), instance_index=None, modifier=None)


def fire(cs, handle, value=None):
    """Set a GUI input's value (server-side: callbacks ignore it) and call its callbacks as a click would."""
    if value is not None:
        handle.value = value
    for cb in list(handle._impl.update_cb):
        cb(GuiEvent(client=cs.client, client_id=cs.client.client_id, target=handle))


def base_pixel(recording_dir, object_id, frame=None):
    import pandas as pd

    c = pd.read_csv(recording_dir / "clicks_truth.csv")
    c = c[c["object_id"] == object_id]
    row = c.iloc[0] if frame is None else c[c["frame"] == frame].iloc[0]
    return int(row["frame"]), float(row["u"]), float(row["v"])


def goto(cs, frame):
    cs.pump.request(frame, full=True)
    assert cs.pump.wait_idle(10)


# ---------------------------------------------------------------------------------------------- pure parts


def test_pixel_from_ray_is_exact_under_any_node_pose():
    g = FrameGeometry(1920, 1208)
    rng = np.random.default_rng(1)
    for _ in range(50):
        R = vtf.SO3.exp(rng.normal(size=3) * 0.3)
        t = rng.normal(size=3)
        u, v = rng.uniform(-0.5, 1919.5), rng.uniform(-0.5, 1207.5)
        local = g.local([[u, v]])[0]
        local[2] = 0.0
        world = R.as_matrix() @ local + t
        origin = world + R.as_matrix() @ np.array([0.1, -0.2, -1.5])
        d = world - origin
        got = pixel_from_ray(origin, d / np.linalg.norm(d), R.wxyz, t, g)
        assert np.allclose(got, (u, v), atol=1e-6)
    # the top-left corner of the image is (-0.5, -0.5) in DriveWorks pixels, the bottom-right (W-0.5, H-0.5)
    for x, y, want in ((-g.rw / 2, -g.rh / 2, (-0.5, -0.5)), (g.rw / 2, g.rh / 2, (1919.5, 1207.5))):
        got = pixel_from_ray((x, y, -1.0), (0.0, 0.0, 1.0), (1, 0, 0, 0), (0, 0, 0), g)
        assert np.allclose(got, want)
    assert pixel_from_ray((0, 0, -1), (1.0, 0.0, 0.0), (1, 0, 0, 0), (0, 0, 0), g) is None  # parallel
    assert pixel_from_ray((0, 0, -1), (0.0, 0.0, -1.0), (1, 0, 0, 0), (0, 0, 0), g) is None  # away


def test_text_escaping():
    s = md("<script>alert('x')</script> *bold* | pipe")
    assert "<" not in s and ">" not in s and "&lt;script&gt;" in s
    assert "\\*bold\\*" in s and "\\|" in s
    assert md("a\nb") == "a b"
    assert code_from_option(option_for_code("302")) == "302"
    assert code_from_option(option_for_code("999.9 custom")) is None  # free text stays in the text box
    assert code_from_option(option_for_code("")) == ""


def test_jpeg_passthrough_against_installed_viser(tmp_path):
    """The stored JPEG bytes reach viser's image node unchanged (no decode/encode) on the installed viser."""
    import cv2

    assert jpeg.PASSTHROUGH, f"viser {viser.__version__} no longer has ImageProps._format/_data"
    img = np.zeros((120, 160, 3), np.uint8)
    img[:, :80] = (0, 0, 255)
    data = cv2.imencode(".jpg", img)[1].tobytes()
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        queued = []
        h = jpeg.add_jpeg_image(server.scene, "/img", data, 1.6, 1.2)
        orig = h._impl.api._queue_scene_message
        h._impl.api._queue_scene_message = lambda m: (queued.append(m), orig(m))
        other = cv2.imencode(".jpg", img[:, ::-1])[1].tobytes()
        assert jpeg.set_jpeg(h, other) == "passthrough"
        assert h._impl.props._data == other and h._impl.props._format == "jpeg"
        assert len(queued) == 1 and queued[0].updates == {"_data": other}
        # fallback: decode and use the public API
        jpeg_mod_pass = jpeg.PASSTHROUGH
        jpeg.PASSTHROUGH = False
        try:
            assert jpeg.set_jpeg(h, data) == "decoded"
            assert h.image.shape == (120, 160, 3) and h.image[60, 20, 0] > 200  # RGB: red on the left
        finally:
            jpeg.PASSTHROUGH = jpeg_mod_pass
    finally:
        server.stop()
    small = jpeg.reduced_jpeg(cv2.imencode(".jpg", np.zeros((1208, 1920, 3), np.uint8))[1].tobytes())
    assert cv2.imdecode(np.frombuffer(small, np.uint8), cv2.IMREAD_COLOR).shape == (604, 960, 3)
    assert not jpeg.decodable(b"\xff\xd8\xff garbage \xff\xd9")


# ------------------------------------------------------------------------------------------- callbacks


def test_click_stores_locates_and_labels(running, recording):
    app, cs, client = running
    frame, u, v = base_pixel(recording, "S1")
    goto(cs, frame)
    cs.view.handle_click(click_event(cs, u, v))  # (its speed is benchmarks/annotator.py's: no timed asserts here)
    obs = app.ws.flow.session.live_observations()
    assert len(obs) == 1
    o = obs[0]
    assert (o.camera, o.frame, o.analyst) == ("C3_tricam120", frame, "kari")
    assert abs(o.u - u) < 1e-6 and abs(o.v - v) < 1e-6  # the exact sub-pixel, DriveWorks convention
    f = app.ws.flow.fused[o.object_id]
    assert f.error_m < 0.02 and f.truth_id == "S1"  # the synthetic drive has no errors
    label = f"{o.range_m:.1f} m, ±{o.sigma_m:.2f} m"  # from the camera
    client.wait_for(lambda: label in [m["props"]["text"] for m in client.scene.values()
                                      if m.get("type") == "LabelMessage"], 5)
    assert "All changes saved" in cs.panel.status.content and "1 observations" in cs.panel.status.content
    assert cs.state.selected == o.object_id
    # a second click in another frame adds to the same (selected) object and the fused sigma shrinks
    frame2, u2, v2 = base_pixel(recording, "S1", frame + 3)
    goto(cs, frame2)
    cs.view.handle_click(click_event(cs, u2, v2))
    assert app.ws.flow.fused[o.object_id].n_obs == 2
    assert app.ws.flow.fused[o.object_id].sigma_m < f.sigma_m


@pytest.mark.parametrize("where,why", [((960.0, 100.0), "above the horizon"), ((1800.0, 1190.0), "bonnet"),
                                       ((2500.0, 600.0), "outside the image")])
def test_refused_clicks_are_stored_nowhere(running, where, why):
    app, cs, client = running
    n_audit = app.ws.flow.session.counts()["audit"]
    cs.view.handle_click(click_event(cs, *where))
    assert app.ws.flow.session.counts() == {"objects": 0, "observations": 0, "audit": n_audit}
    assert why in cs.panel.msg.content.replace("\\", "")
    assert "Not stored" in cs.panel.msg.content


def test_no_name_no_click(running, recording):
    app, cs, _ = running
    cs.state.analyst = ""
    frame, u, v = base_pixel(recording, "S1")
    goto(cs, frame)
    cs.view.handle_click(click_event(cs, u, v))
    assert app.ws.flow.session.counts()["observations"] == 0
    assert "name" in cs.panel.msg.content


def test_object_fields_undo_redo_and_delete(running, recording):
    app, cs, client = running
    p = cs.panel
    fire(cs, p.kind, "marker")  # nothing selected: this is what the next object gets
    fire(cs, p.code_text, "FREE-1")
    frame, u, v = base_pixel(recording, "M1")
    goto(cs, frame)
    cs.view.handle_click(click_event(cs, u, v))
    oid = cs.state.selected

    def obj():  # the store's record as it is now (records are frozen: a change replaces the record)
        return app.ws.flow.session.objects[oid]

    assert (obj().kind, obj().sign_code) == ("marker", "FREE-1")
    fire(cs, p.code, option_for_code("302"))
    assert obj().sign_code == "302" and p.code_text.value == "302"
    fire(cs, p.note, "<script>alert(1)</scr")  # typing: saved once the analyst stops
    fire(cs, p.note, "<script>alert(1)</script>")
    assert obj().note == "" and "Not saved yet" in p.status.content
    wait_until(lambda: obj().note == "<script>alert(1)</script>" and "All changes saved" in p.status.content
               and "Note: &lt;script&gt;" in p.editing.content,  # the panel is refreshed just after the status
               f"the note saved once typing settled ({cs.TYPING_SETTLE_S} s), and shown")
    assert (app.ws.flow.session.audit_log()["what"] == "object.update").sum() == 2  # code + note, not per key
    # every text reaching HTML is escaped
    for h in (p.editing, p.table, p.msg):
        assert "<script>" not in h.content
    assert "&lt;script&gt;" in p.editing.content
    fire(cs, p.undo_redo, "Undo (Ctrl+Z)")
    assert obj().note == ""
    fire(cs, p.undo_redo, "Redo (Ctrl+Y)")
    assert obj().note == "<script>alert(1)</script>"
    # delete the observation, then undo it
    fire(cs, p.del_obs)
    assert app.ws.flow.session.counts()["observations"] == 0
    assert "deleted" in p.msg.content
    cs.undo()
    assert app.ws.flow.session.counts()["observations"] == 1
    fire(cs, p.del_object)
    assert app.ws.flow.session.counts()["objects"] == 0 and cs.state.selected is None
    assert p.select.value == NEW_OBJECT


def test_selecting_jumps_to_the_best_frame(running, recording):
    app, cs, _ = running
    import pandas as pd

    c = pd.read_csv(recording / "clicks_truth.csv")
    c = c[c["object_id"] == "S2"].sort_values("distance_m")
    near, far = c.iloc[0], c.iloc[-1]
    for r in (far, near):
        goto(cs, int(r["frame"]))
        cs.view.handle_click(click_event(cs, float(r["u"]), float(r["v"])))
    oid = cs.state.selected
    fire(cs, cs.panel.new)  # deselect
    assert cs.state.selected is None
    goto(cs, 0)
    option = next(o for o in cs.panel.select.options if o.startswith(f"#{oid} "))
    fire(cs, cs.panel.select, option)
    assert cs.pump.wait_idle(10)
    assert cs.state.selected == oid and cs.state.frame == int(near["frame"])  # closest = most precise


def test_navigation_and_frame_info(running):
    app, cs, client = running
    p = cs.panel
    fire(cs, p.steps, "+1")
    assert cs.pump.wait_idle(5) and cs.state.frame == 1
    fire(cs, p.steps_s, "+1 s")  # 10 fps
    assert cs.pump.wait_idle(5) and cs.state.frame == 11
    fire(cs, p.steps_s, "−1 s")
    assert cs.pump.wait_idle(5) and cs.state.frame == 1
    fire(cs, p.slider, 20)  # dragging: reduced size first, then the full frame when it stops
    assert cs.pump.wait_idle(5)
    assert cs.state.frame == 20 and len(app.ws.stats.values("frame_reduced")) >= 1
    assert "Frame **20**" in p.frame_info.content and "km/h" in p.frame_info.content
    assert int(p.slider.value) == 20
    for cmd in p.commands:  # hotkeys are registered, listed in the UI
        assert cmd.hotkey is not None
    client.command("Previous frame")
    client.wait_for(lambda: cs.state.frame == 19, 5)


def test_frame_pump_latest_wins():
    from annotator.player import FramePump

    seen = []

    def render(frame, full):
        time.sleep(0.02)  # the behaviour under test: a render that takes time (not a wait for anything)
        seen.append((frame, full))

    pump = FramePump(render, settle_s=0.1)
    for i in range(50):
        pump.request(i, full=False)
    assert pump.wait_idle(5)
    pump.stop()
    assert len(seen) < 10  # most requests were superseded
    assert seen[-1] == (49, True) and seen[-2] == (49, False)  # the newest, then its full frame


def test_unreadable_frame_placeholder_and_app_keeps_working(running, recording):
    app, cs, client = running
    goto(cs, BROKEN)
    assert not cs.state.frame_readable
    assert "cannot be read" in cs.panel.msg.content and "unreadable" in cs.panel.frame_info.content
    assert cs.view.image._impl.props._data == jpeg.placeholder_jpeg(f"Frame {BROKEN} of C3_tricam120\n"
                                                                     "cannot be read")
    assert BROKEN in app.ws.flow.cameras["C3_tricam120"].unreadable
    cs.view.handle_click(click_event(cs, 960.0, 900.0))
    assert app.ws.flow.session.counts()["observations"] == 0
    frame, u, v = base_pixel(recording, "S1", BROKEN + 1)
    goto(cs, frame)
    assert cs.state.frame_readable
    cs.view.handle_click(click_event(cs, u, v))
    assert app.ws.flow.session.counts()["observations"] == 1


def test_overlays_project_truth_onto_its_pixel(running, recording):
    app, cs, _ = running
    frame, u, v = base_pixel(recording, "S1", 2)
    goto(cs, frame)
    cs.state.overlays.update({k: True for k in cs.state.overlays})
    layers = {L.name: L for L in ov.compute(app.ws.flow, cs.state)}
    truth = layers["truth"]
    i = truth.labels.index("truth S1")
    assert np.hypot(*(truth.points[i] - (u, v))) < 0.05
    assert "NVDB 302" in layers["nvdb"].labels
    assert len(layers["rings"].segments) > 20 and layers["rings"].labels[:1] == ["5 m"]
    cs.view.handle_click(click_event(cs, u, v))
    layers = {L.name: L for L in ov.compute(app.ws.flow, cs.state)}
    assert layers["obs_here"].labels[0].endswith(" m") and "±" in layers["obs_here"].labels[0]
    assert len(layers["ellipse"].segments) > 10
    n = cs.view.draw(list(layers.values()))
    assert n > 5


def test_settings_change_recomputes_from_stored_pixels(running, recording):
    app, cs, _ = running
    frame, u, v = base_pixel(recording, "S1")
    goto(cs, frame)
    cs.view.handle_click(click_event(cs, u, v))
    o = app.ws.flow.session.live_observations()[0]
    lat0 = o.lat
    fire(cs, cs.panel.latency, 200.0)
    fire(cs, cs.panel.apply)
    o = app.ws.flow.session.live_observations()[0]
    assert o.lat != lat0 and (o.u, o.v) == (pytest.approx(u), pytest.approx(v))
    assert app.ws.flow.settings == {"mode": "precise", "latency_ms": 200.0, "latency_source": "analyst"}
    assert "recomputed" in cs.panel.msg.content
    from geoloc.session import read_config

    assert read_config(app.ws.flow.session_dir)["settings"]["latency_ms"] == 200.0
    log = app.ws.flow.session.audit_log()
    assert {"settings.update", "estimates.recompute"} <= set(log["what"])


def test_a_latency_being_typed_survives_other_changes_and_follows_an_applied_one(running, recording):
    """A latency typed but not yet applied is not reset by the refreshes that anyone's click causes (Apply would
    then apply the old value); once someone applies settings, every tab's inputs show them."""
    app, cs1, _ = running
    c2 = WsClient(app.url)
    try:
        c2.ready()
        cs2 = wait_session(app, 2)
        cs2.set_analyst("bo", remember=False)
        fire(cs1, cs1.panel.latency, 150.0)  # typed, not applied
        frame, u, v = base_pixel(recording, "S1")
        goto(cs2, frame)
        cs2.view.handle_click(click_event(cs2, u, v))
        wait_until(lambda: cs1.state.seen_version == app.ws.flow.version, "tab 1 refreshed after tab 2's click")
        cs1.refresh()
        assert cs1.panel.latency.value == 150.0
        fire(cs1, cs1.panel.apply)
        assert app.ws.flow.latency_ms == 150.0
        fire(cs2, cs2.panel.latency, 250.0)
        fire(cs2, cs2.panel.apply)
        wait_until(lambda: cs1.panel.latency.value == 250.0, "tab 1's input showing tab 2's applied latency")
    finally:
        c2.close()


def test_two_clients_have_their_own_frame_and_see_each_others_objects(running, recording):
    app, cs1, c1 = running
    c2 = WsClient(app.url)
    try:
        c2.ready()
        cs2 = wait_session(app, 2)
        cs2.set_analyst("bo", remember=False)
        frame, u, v = base_pixel(recording, "S1")
        goto(cs1, frame)
        goto(cs2, 3)
        cs1.view.handle_click(click_event(cs1, u, v))
        # the other tab's list follows (the 2 s target is benchmarks/annotator.py's: no timed asserts here)
        c2.wait_for(lambda: any(g["markdown"] and "1 objects" in g["markdown"] for g in c2.gui.values()), 30)
        assert cs2.state.frame == 3 and cs1.state.frame == frame and cs2.state.selected is None
        assert app.ws.flow.session.live_observations()[0].analyst == "kari"
    finally:
        c2.close()


def test_the_stop_signal_handler_takes_no_lock():
    """`make run` stopped by SIGTERM to its process group gives the app two SIGTERMs (the group's and the one make
    forwards); one landing while the first handler ran re-entered it. The handler set a threading.Event, and the
    re-entered `set()` waited for the lock its own thread held: the app never stopped (a browser test saw "did not
    stop within 90 s" under load). So the handler must take no lock: every C function it calls is recorded, and
    none may be a lock's (`threading.Event.set` calls `lock.__enter__` and `lock.acquire`)."""
    import signal

    from annotator.app import StopRequest

    calls = []

    def profile(frame, event, arg):
        if event == "c_call":
            calls.append((type(getattr(arg, "__self__", None)).__name__, arg.__name__))

    stop = StopRequest()
    assert not stop
    sys.setprofile(profile)
    try:
        stop(signal.SIGTERM, None)
        stop(signal.SIGTERM, None)  # the second, as make's
    finally:
        sys.setprofile(None)
    assert stop and stop.signals == [signal.SIGTERM, signal.SIGTERM]
    assert calls and not [c for c in calls if c[0] in ("lock", "RLock")], calls


def test_cli_errors_are_one_line_with_status_2(tmp_path, recording):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "rig.json").write_text("{ not json")
    (bad / "track.csv").write_text("t_us,lat,lon,heading_deg\n")
    (bad / "cameras").mkdir()
    for args, want in (([str(tmp_path / "s1"), "--recording", str(tmp_path / "missing")], "not a folder"),
                       ([str(tmp_path / "s2"), "--recording", str(bad)], "rig.json"),
                       ([str(tmp_path / "s3")], "no recording"),
                       ([str(tmp_path / "s4"), "--recording", str(tmp_path / "missing"), "--host", "0.0.0.0"],
                        "not a folder")):
        r = subprocess.run([sys.executable, "-m", "annotator.app", *args], capture_output=True, text=True,
                           timeout=60)
        assert r.returncode == 2, r.stderr
        err = [line for line in r.stderr.splitlines() if line.startswith("annotator: error")]
        assert len(err) == 1 and want in err[0], r.stderr
        assert "Traceback" not in r.stderr
        if "0.0.0.0" in args:
            assert "NO authentication" in r.stderr and "reverse proxy" in r.stderr


def test_second_server_on_the_same_session_is_refused(tmp_path, recording):
    app = start(tmp_path / "session", recording, port=0, say=lambda m: None)
    try:
        r = subprocess.run([sys.executable, "-m", "annotator.app", str(tmp_path / "session"), "--port", "0"],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2
        assert "already open in another annotator" in r.stderr and app.url in r.stderr
    finally:
        app.stop()
    # once stopped, the session opens again
    app = start(tmp_path / "session", None, port=0, say=lambda m: None)
    app.stop()


def test_player_runs_at_real_time():
    """The frame shown is the one due at the player's clock (the test's own, so a busy machine changes nothing)."""
    from annotator.player import Player

    t_us = np.arange(0, 2_000_000, 100_000)  # 10 fps
    seen, ended = [], []
    now = [100.0]
    p = Player(t_us, seen.append, lambda: ended.append(True), clock=lambda: now[0])
    p.start(0)
    now[0] = 100.25
    wait_until(lambda: seen == [2], "frame 2 at 0.25 s")  # 10 fps: frame 2 is due from 0.2 s to 0.3 s
    now[0] = 100.55
    wait_until(lambda: seen == [2, 5], "frame 5 at 0.55 s")
    assert p.playing
    p.stop()
    p._thread.join(30)
    assert not p.playing
    now[0] = 101.5
    assert seen == [2, 5] and not ended  # stopped: a later time shows nothing more
    p.start(15)  # from frame 15 at 101.5 s
    now[0] = 101.65
    wait_until(lambda: seen[-1] == 16, "frame 16 at 0.15 s after the restart")
    assert not ended
    now[0] = 102.0
    wait_until(lambda: ended, "the end of the drive")
    assert seen == [2, 5, 16, 19] and ended == [True] and not p.playing


def test_estimates_follow_a_calibration_change(recording, tmp_path):
    import json
    import shutil

    rec = tmp_path / "rec"
    shutil.copytree(recording, rec)
    app = start(tmp_path / "session", rec, port=0, say=lambda m: None, analyst="kari")
    try:
        client = WsClient(app.url)
        client.ready()
        cs = wait_session(app)
        frame, u, v = base_pixel(rec, "S1")
        goto(cs, frame)
        cs.view.handle_click(click_event(cs, u, v))
        before = app.ws.flow.session.live_observations()[0]
        lat0, lon0 = before.lat, before.lon
        client.close()
    finally:
        app.stop()
    rig = json.loads((rec / "rig.json").read_text())
    for sensor in rig["rig"]["sensors"]:
        if sensor["name"] == "C3_tricam120":
            sensor["nominalSensor2Rig_FLU"]["roll-pitch-yaw"][1] += 0.5  # re-calibrated: pitched down 0.5 deg more
    (rec / "rig.json").write_text(json.dumps(rig))
    app = start(tmp_path / "session", None, port=0, say=lambda m: None)
    try:
        o = app.ws.flow.session.live_observations()[0]
        assert (o.u, o.v) == (before.u, before.v)
        assert (o.lat, o.lon) != (lat0, lon0)
        log = app.ws.flow.session.audit_log()
        assert (log["what"] == "estimates.recompute").sum() == 2  # first open, then after the change
    finally:
        app.stop()


def test_a_base_in_a_ditch_gets_its_3d_point_shown_in_the_panel_and_on_the_frame(tmp_path):
    """Clicks from several positions on a base 1 m below the road: the fused estimate is the 3D point, the panel
    says where the base stands, and the projected estimate sits on the base in another frame (the analyst's check);
    the ground-plane estimate of the same clicks would lie metres off along the ray."""
    rec = make_recording(tmp_path / "ditch", n_frames=30, base_z_m={"S2": -1.0})
    app = start(tmp_path / "session", rec, port=0, say=lambda m: None, with_map=False)
    client = WsClient(app.url)
    try:
        client.ready()
        cs = wait_session(app)
        cs.set_analyst("kari", remember=False)
        c = pd.read_csv(rec / "clicks_truth.csv")
        c = c[(c["object_id"] == "S2") & (c["distance_m"] > 8)].sort_values("frame")
        picks = c.iloc[np.linspace(0, len(c) - 2, 5).astype(int)]
        for r in picks.itertuples():
            goto(cs, int(r.frame))
            cs.view.handle_click(click_event(cs, float(r.u), float(r.v)))
        assert app.ws.flow.wait_3d()  # the clicks answered at once on the ground plane; the 3D point follows
        f = app.ws.flow.fused[cs.state.selected]
        assert f.n_obs == 5 and f.method == "3d"
        assert f.height_above_road_m == pytest.approx(-1.0, abs=0.05)
        assert where_text(f).endswith("m below the road (3D)")
        assert f.disagrees and ObjectFilter(disagreeing=True).apply(app.ws.flow.object_rows())[0]["id"] == f.object_id
        assert f.error_m < 0.05 and f.truth_id == "S2"
        cs.panel.refresh_objects()
        assert "below the road (3D)" in cs.panel.editing.content
        last = c.iloc[-1]  # a frame not clicked: the estimate is drawn on the base
        goto(cs, int(last["frame"]))
        layers = {L.name: L for L in ov.compute(app.ws.flow, cs.state)}
        assert np.hypot(*(layers["fused_sel"].points[0] - (last["u"], last["v"]))) < 2.0
        from geoloc.project import world_to_pixel  # the same point drawn on the road plane would miss the base

        flat, _, _ = world_to_pixel(app.ws.flow.rig, app.ws.flow.track, "C3_tricam120", int(last["t_us"]), f.lat, f.lon)
        assert np.hypot(*(flat[0] - (last["u"], last["v"]))) > 20.0
    finally:
        client.close()
        app.stop()
