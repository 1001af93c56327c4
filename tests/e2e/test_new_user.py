"""A new analyst's first hour on the demo, point by point in the browser: the keys never move the frame view, the
layout holds at 1280x720, a reload keeps the name, Alt+click reads the distance from the camera, and the small
things (one line about missing cameras, one label per NVDB sign, undo in words)."""

from __future__ import annotations

import re

import numpy as np
import pytest
from live_map import live_map_frame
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


LAYOUT_PROBE = """() => {
  const top = e => Math.round(e.getBoundingClientRect().top);
  const tabs = ["Review", "Worklist", "Analysis", "Export"].map(n =>
    [...document.querySelectorAll("[role=tab]")].find(t => t.innerText.trim() === n));
  const groups = [["−1", "+1"], ["−1 s", "+1 s"]].map(g => g.map(n =>
    [...document.querySelectorAll("button")].find(b => b.innerText.trim() === n)));
  const rev = [...document.querySelectorAll("button")].find(b => b.innerText.includes("reviewer mode"));
  const label = rev.querySelector(".mantine-Button-label") || rev;
  return {tabs: tabs.map(t => t ? top(t) : null), groups: groups.map(g => g.map(b => b ? top(b) : null)),
          reviewer: [label.scrollWidth, label.clientWidth, rev.innerText]};
}"""


@pytest.mark.parametrize("viewport", [(1280, 720), (1600, 900)])
def test_tabs_step_buttons_and_reviewer_button_fit(tab_factory, viewport):
    """The side panel's four tabs on one row, each Step group's buttons on one row, the reviewer-mode button's
    text whole (at 1280x720 Export wrapped, "+1 s" sat alone and the button read "next object nee...")."""
    tab = tab_factory("kari", viewport=viewport)
    tab.text("All changes saved")
    tab.page.get_by_role("tab", name="Export").wait_for()
    tab.page.get_by_role("button", name="Start reviewer mode (V)").wait_for()
    got = tab.page.evaluate(LAYOUT_PROBE)
    assert None not in got["tabs"] and len(set(got["tabs"])) == 1, got
    for g in got["groups"]:
        assert None not in g and len(set(g)) == 1, got
    width_needed, width_shown, text = got["reviewer"]
    assert width_needed <= width_shown, got
    assert text.strip() == "Start reviewer mode (V)"


def _labels(cs) -> dict[str, str]:
    return {n: h.text for n, h in cs.view._nodes.items() if cs.view._kinds.get(n) == "label"}


def test_one_line_for_missing_cameras_one_label_per_worklist_sign_and_undo_in_words(tab_factory, app, demo_recording,
                                                                                    e2e):
    """The Navigate box says in one short line that the rig's other cameras have no frames (it said so in four),
    the worklist's NVDB sign carries one label (it had "NVDB 362.50" and "NVDB 910848010 362.50"), and undo says
    what it took back in words ("undone (object.create, observation.create)" before)."""
    tab = tab_factory("kari")
    tab.text("All changes saved")
    text = tab.panel_text()
    assert "No frames here for rig camera" not in text and "C1_front60Single" not in text
    line = tab.text("1 of the rig's 8 cameras has frames here")
    assert line.bounding_box()["height"] < 30  # one line
    tab.page.get_by_role("tab", name="Worklist").click()
    first = app.ws.flow.worklist().iloc[0]
    _blur(tab)
    tab.page.keyboard.press("G")
    tab.text(f"NVDB {first['nvdb_id']} (")
    cs = tab.cs
    assert cs.pump.wait_idle(30)
    want = f"NVDB {first['nvdb_id']} {first['code']}"
    labels = wait_until(lambda: (lb := _labels(cs)) and want in lb.values() and lb, "the worklist sign's label")
    assert [t for t in labels.values() if t == f"NVDB {first['code']}"] == [], labels  # not a second one
    # a click on its base, then undo
    r = e2e.clicks_truth(demo_recording, "S01")
    r = r.iloc[int(np.argmin(np.abs(r["distance_m"].to_numpy() - 12.0)))]
    cs.new_object()
    tab.goto_frame(int(r["frame"]))
    tab.wait_fitted()
    tab.click_pixel(float(r["u"]), float(r["v"]))
    tab.text("Saved: new object #1")
    assert cs.wait_idle(30)
    _blur(tab)
    tab.page.keyboard.press("Control+z")
    tab.text("Saved: undone: new object #1 with 1 observation.")
    assert "object.create" not in tab.panel_text()


SLOW_NAME = """(() => {  // a busy page: reading the remembered name takes 5 s (the app waited 3 s, then asked again)
  const get = Storage.prototype.getItem;
  Storage.prototype.getItem = function (k) {
    if (typeof k === "string" && k.endsWith("geoloc-annotator-analyst") && sessionStorage.getItem("slow") === "1") {
      const end = Date.now() + 5000;
      while (Date.now() < end) {}
    }
    return get.call(this, k);
  };
})();"""


def test_reload_keeps_the_name_however_slow_the_page(tab_factory, app):
    tab = tab_factory("kari")
    tab.text("All changes saved")
    tab.page.add_init_script(SLOW_NAME)
    tab.page.evaluate("sessionStorage.setItem('slow', '1')")
    tab.load(lambda: tab.page.reload())
    tab.text("Analyst: kari", timeout=60)
    assert tab.cs.state.analyst == "kari"
    assert tab.page.get_by_text("Who is annotating?").count() == 0


def _live_map(tab):
    return live_map_frame(tab.page, "the live map drawn and placed", 60,
                          also="geolocLiveMap.liveAt && geolocLiveMap.placed && !window.__seen")


def _map_view(frame):
    return frame.evaluate("""() => { const m = geolocLiveMap.map, b = m.getBounds(), c = m.getCenter();
      const t = Object.values(geolocLiveMap.items.track).map(i => i.layer.getBounds());
      window.__seen = true;
      return {zoom: m.getZoom(), lat: c.lat, lon: c.lng, size: [m.getSize().x, m.getSize().y],
              track_inside: t.length > 0 && t.every(x => b.contains(x))}; }""")


def test_the_map_opens_on_the_drive_and_a_reload_keeps_its_view(tab_factory):
    """The side panel's map opened on the whole world (zoom 0, "5000 km") on most loads: it fitted the track into
    a panel that had no size yet. A load now shows the drive, and a reload the view the analyst left."""
    tab = tab_factory("kari", viewport=(1280, 720))
    tab.text("All changes saved")
    frame = _live_map(tab)
    v = _map_view(frame)
    assert v["zoom"] >= 14 and v["track_inside"] and min(v["size"]) > 100, v
    zoom = v["zoom"] + 2
    frame.evaluate(f"() => geolocLiveMap.map.setZoom({zoom}, {{animate: false}})")
    stored = """() => { const k = Object.keys(localStorage).find(k => k.endsWith("geoloc-annotator-place"));
      const p = k ? JSON.parse(localStorage.getItem(k)) : null; return p && p.map_view; }"""

    def kept():  # the browser holds the view the map shows now (a zoom can move the centre again by a pixel's part)
        mv, now = tab.page.evaluate(stored), _map_view(frame)
        return (mv and now["zoom"] == zoom and mv[2] == zoom and abs(mv[0] - now["lat"]) < 1e-7
                and abs(mv[1] - now["lon"]) < 1e-7 and now)

    want = wait_until(kept, "the view the map shows kept in the browser")
    tab.load(lambda: tab.page.reload())
    tab.text("Analyst: kari")
    got = _map_view(_live_map(tab))
    assert got["zoom"] == want["zoom"] and abs(got["lat"] - want["lat"]) < 1e-6, (want, got)
    assert abs(got["lon"] - want["lon"]) < 1e-6 and min(got["size"]) > 100, (want, got)


def _crosses_px(cs, layer: str) -> np.ndarray:
    """Centres (DriveWorks pixels) of the crosses the tab's frame view holds for `layer` (what the browser draws)."""
    h = cs.view._nodes.get(f"/frame/ov_{layer}/marks")
    if h is None:
        return np.zeros((0, 2))
    segs = np.asarray(h.points, float).reshape(-1, 2, 2, 3)  # per cross: a horizontal and a vertical segment
    centre = segs[:, 0].mean(axis=1)[:, :2]
    g = cs.view.geom
    return np.stack([(centre[:, 0] + g.rw / 2) / g.rw * g.width - 0.5,
                     (centre[:, 1] + g.rh / 2) / g.rh * g.height - 0.5], axis=1)


def test_the_truth_cross_stands_on_the_pole_base_in_a_close_frame(tab_factory, app, demo_recording, e2e):
    """Demo S01 in frame 12, 4 m away: the CPOS truth cross was drawn 8 px left and 23 px below the base, since its
    surveyed height (the road, 90.0 m) was taken against the track's GNSS height there (0.11 m high: the simulated
    RTK vertical error). It stands on the road under it now, within a few pixels of the true base."""
    tab = tab_factory("kari")
    tab.text("All changes saved")
    c = e2e.clicks_truth(demo_recording, "S01")
    base = c[c["frame"] == 12].iloc[0]
    assert base["distance_m"] < 5
    tab.goto_frame(12)
    cs = tab.cs
    wait_until(lambda: "truth S01" in _labels(cs).values(), "the truth label of S01")
    crosses = _crosses_px(cs, "truth")
    d = np.hypot(*(crosses - [base["u"], base["v"]]).T)
    assert d.min() < 6.0, (d.min(), crosses[np.argmin(d)], (base["u"], base["v"]))


@pytest.fixture
def unset_latency_app(demo_recording, tmp_path):
    """The demo drive as a recording that declares no GNSS latency it could tell (recording.json's
    `gnss_latency_ms: null`, as the terrain drive's): its frames and files linked, not copied."""
    import json

    from annotator.app import start

    rec = tmp_path / "recording"
    rec.mkdir()
    for p in demo_recording.iterdir():
        if p.name != "recording.json":
            (rec / p.name).symlink_to(p)
    meta = json.loads((demo_recording / "recording.json").read_text())
    meta.update(gnss_latency_ms=None, gnss_latency_note="latency is unobservable on this drive")
    (rec / "recording.json").write_text(json.dumps(meta))
    a = start(tmp_path / "session", rec, port=0, say=lambda m: None)
    yield a
    a.stop()


def test_unset_latency_is_said_with_its_cost_and_an_off_road_point_is_said_in_its_label(browser, unset_latency_app,
                                                                                      demo_recording, e2e):
    """The session started at 0 ms (the recording declares none) and only the server console said so: the panel
    warns now, with what an error costs on this drive; the warning goes once a latency is set. A point clicked
    0.6 m above the road in three frames gets a 3D answer that disagrees with the ground plane: its label says
    so (the ground plane's distance and ± alone were a confident wrong answer)."""
    from geoloc.project import world_to_pixel

    app = unset_latency_app
    tab = e2e.Tab(browser, app, "kari")
    try:
        tab.text("All changes saved")
        st = app.ws.flow.latency_status()
        assert st.unset and st.speed_mps > 3
        tab.text("GNSS latency not set: 0 ms is assumed.")
        warn = tab.panel_text()
        assert f"moves every estimate {0.1 * st.speed_mps:.1f} m along the drive" in warn, warn[:600]
        tab.page.locator("div").filter(has_text=re.compile(r"^Settings$")).last.click()  # the folder opens
        tab.text("Latency 0 ms: not set (0 ms assumed).")
        # three clicks on S02's pole, 0.6 m above its base, from 15, 11 and 7 m
        cs = tab.cs
        t = e2e.truth_of(demo_recording, "S02")
        from geoloc import geodesy

        lat, lon = geodesy.latlon_from_utm33(np.array([t["e_utm33"]]), np.array([t["n_utm33"]]))
        c = e2e.clicks_truth(demo_recording, "S02")
        for d in (15.0, 11.0, 7.0):
            r = c.iloc[int(np.argmin(np.abs(c["distance_m"].to_numpy() - d)))]
            flow = app.ws.flow
            uv, status, _ = world_to_pixel(flow.rig, flow.track, r["camera"], int(r["t_us"]), lat, lon, 0.6,
                                           flow.latency_ms)
            assert status[0] == 0
            tab.goto_frame(int(r["frame"]))
            tab.wait_fitted()
            n = len(app.ws.flow.session.live_observations())
            tab.click_pixel(float(uv[0, 0]), float(uv[0, 1]))
            wait_until(lambda n=n: len(app.ws.flow.session.live_observations()) == n + 1, "the click stored")
            assert cs.wait_idle(30)
        assert app.ws.flow.wait_3d()
        f = app.ws.flow.fused[1]
        assert f.method == "3d" and f.disagrees and f.height_above_road_m > 0.3, f
        want = f"(ground plane; 3D: {f.height_above_road_m:.2f} m above the road)"
        wait_until(lambda: any(want in x for x in _labels(cs).values()), f"the click's label saying {want}")
        # a latency set in Settings: no warning
        box = tab.row_input("GNSS latency (ms)")
        box.fill("100")
        box.press("Enter")
        tab.page.get_by_role("button", name="Apply and recompute estimates").click()
        tab.text("Settings saved (precise, latency 100 ms)")
        tab.text("Latency 100 ms: typed in here.")
        wait_until(lambda: "GNSS latency not set" not in tab.panel_text(), "the warning gone")
        assert not tab.errors, tab.errors
    finally:
        tab.close()


def _group(pgid: int) -> list[int]:
    """The processes of process group `pgid` (Linux /proc)."""
    from pathlib import Path

    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[2]) == pgid:
                    out.append(int(d.name))
            except (OSError, IndexError, ValueError):
                pass
    return out


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("own_map_port", [False, True])
def test_make_run_takes_a_port_and_the_map_port_goes_with_it(browser, demo_recording, tmp_path, own_map_port):
    """`make run PORT=...` serves the app there and its live map on the next port (or on MAP_PORT=...): it could
    only ever use 8080, where someone else's app may already run."""
    import os
    import signal
    import subprocess
    import threading
    import time
    from pathlib import Path

    port = _free_port()
    map_port = _free_port() if own_map_port else port + 1
    cmd = ["make", "--no-print-directory", "run", f"PORT={port}", f"SESSION={tmp_path / 's'}",
           f"ARGS=--recording {demo_recording} --analyst kari"] + ([f"MAP_PORT={map_port}"] if own_map_port else [])
    proc = subprocess.Popen(cmd, cwd=Path(__file__).resolve().parents[2], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True).start()
    ctx = browser.new_context(viewport={"width": 1280, "height": 720})
    try:
        wait_until(lambda: any(f"open http://127.0.0.1:{port} " in x for x in lines) or proc.poll() is not None,
                   "the app's address printed", 120)
        assert proc.poll() is None, "".join(lines)
        assert any(f"live map at http://127.0.0.1:{map_port}/map" in x for x in lines), "".join(lines)
        page = ctx.new_page()
        page.goto(f"http://127.0.0.1:{port}/")
        page.get_by_text("Analyst: kari").first.wait_for(timeout=60000)
        wait_until(lambda: any(f.url.startswith(f"http://localhost:{map_port}/map?client=") for f in page.frames),
                   "the side panel's map from the map port", 60)
    finally:
        ctx.close()
        t_stop = time.monotonic()
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(90)
        except subprocess.TimeoutExpired:
            for pid in _group(proc.pid):  # the app dumps every thread's stack on SIGUSR1 (annotator.app.main)
                if pid != proc.pid:
                    os.kill(pid, signal.SIGUSR1)
            time.sleep(3)  # the dump is written by the app's signal handler; give it a moment to reach the pipe
            tree = subprocess.run(["ps", "-o", "pid,ppid,stat,etime,args", "-g", str(proc.pid)], capture_output=True,
                                  text=True).stdout
            os.killpg(proc.pid, signal.SIGKILL)
            raise AssertionError("make run did not stop within 90 s of SIGTERM:\n" + tree + "".join(lines)) from None
    print(f"stopped {time.monotonic() - t_stop:.1f} s after SIGTERM")
    assert any("every change is saved" in x for x in lines), "".join(lines)


def test_the_page_load_benchmark_ends_cleanly(demo_recording):
    """`python -m benchmarks.annotator --page-load-only` printed a Playwright TargetClosedError traceback at the
    end (a screencast frame acked after its page had closed): one load of each page, then a clean exit. (Its
    timings are the benchmark's, not asserted here.)"""
    import subprocess
    import sys
    from pathlib import Path

    r = subprocess.run([sys.executable, "-m", "benchmarks.annotator", "--page-load-only", "--loads", "1",
                        "--recording", str(demo_recording)], cwd=Path(__file__).resolve().parents[2],
                       capture_output=True, text=True, timeout=600)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out
    assert "Traceback" not in out and "TargetClosedError" not in out and "Error" not in out, out
    assert "| Chromium: page load to the side panel's map drawn (median / max of 1) |" in out, out
