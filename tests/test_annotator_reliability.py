"""Nothing is ever lost: kill -9 the server mid-session; two clients clicking at once (real websocket clients)."""

from __future__ import annotations

import os
import re
import signal
import sqlite3
import subprocess
import sys
import threading
import time

import pytest
from smallfs import read_only, small_fs
from waiting import wait_until

from annotator.app import start
from annotator.testing import WsClient, make_recording

pytestmark = pytest.mark.filterwarnings("ignore:Queued a .* on a closed connection")


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return make_recording(tmp_path_factory.mktemp("rec") / "recording", n_frames=12)


def serve(session, recording=None):
    """Start `annotator` as a real process; returns (process, url)."""
    args = [sys.executable, "-m", "annotator.app", str(session), "--port", "0", "--analyst", "tester"]
    if recording is not None:
        args += ["--recording", str(recording)]
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    end = time.monotonic() + 60
    while time.monotonic() < end:
        line = p.stdout.readline()
        m = re.search(r"open (http://\S+) in a browser", line)
        if m:
            return p, m.group(1)
        if p.poll() is not None:
            raise RuntimeError(f"annotator exited: {p.stderr.read()}")
    p.kill()
    raise TimeoutError("annotator did not print its URL")


def count(db, sql):
    c = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return c.execute(sql).fetchone()[0]
    finally:
        c.close()


def test_kill_9_mid_burst_loses_no_acknowledged_click(tmp_path, recording):
    """A tab clicks on and on (every 20 ms, not waiting) and the server is killed -9 once it has acknowledged a
    few: every click whose "saved" the tab was shown is in the file, nothing is there twice, and the app starts
    again on it. The test fails when no click was acknowledged before the kill (a kill that came too soon proves
    nothing), however loaded the machine is: it waits for the acknowledgements, not for a time."""
    session = tmp_path / "session"
    p, url = serve(session, recording)
    sent, stop = [], threading.Event()
    try:
        c = WsClient(url)
        c.ready()
        c.set("Frame", 4)
        c.wait_for(lambda: c.markdown("Frame **4**") and c.markdown("All changes saved"), 30)

        def burst():
            for i in range(400):
                if stop.is_set():
                    return
                c.click(650.0 + (i % 40) * 5.0, 700.0 + (i // 40) * 8.0)  # every click its own pixel
                sent.append(i)
                time.sleep(0.02)

        t = threading.Thread(target=burst, daemon=True)
        t.start()
        c.wait_for(lambda: max(c.saved_counts(), default=0) >= 5, 120)
        os.kill(p.pid, signal.SIGKILL)
        stop.set()
        t.join(30)
        p.wait()
        c.close()
    finally:
        stop.set()
        if p.poll() is None:
            os.kill(p.pid, signal.SIGKILL)
            p.wait()
    acknowledged = max(c.saved_counts(), default=0)  # every status line the tab got was sent after a commit
    assert acknowledged >= 5, "no click was acknowledged before the kill"
    db = session / "session.sqlite"
    stored = count(db, "SELECT COUNT(*) FROM observations WHERE deleted = 0")
    assert acknowledged <= stored <= len(sent), (acknowledged, stored, len(sent))
    assert count(db, "SELECT COUNT(*) FROM audit WHERE what = 'observation.create'") == stored
    assert count(db, "SELECT COUNT(DISTINCT u || ',' || v) FROM observations") == stored  # none twice
    # the lock of the killed process does not block a restart, and the app shows all of them
    p, url = serve(session)
    try:
        c = WsClient(url)
        c.ready()
        c.wait_for(lambda: c.markdown(f" {stored} observations"), 30)
        c.close()
    finally:
        p.terminate()
        p.wait(20)
    assert count(db, "PRAGMA integrity_check") == "ok"


def test_two_clients_200_clicks_each_at_once(tmp_path, recording):
    app = start(tmp_path / "session", recording, port=0, say=lambda m: None)
    try:
        clients = [WsClient(app.url), WsClient(app.url)]
        for c in clients:
            c.ready()
        wait_until(lambda: len(app.clients) >= 2 and all(cs.started.is_set() for cs in app.clients.all()),
                   "both client sessions started")
        sessions = app.clients.all()
        objs = []
        for k, cs in enumerate(sessions):
            cs.set_analyst(f"analyst{k}", remember=False)
            cs.pump.request(3)
            assert cs.pump.wait_idle(30)
            ch = app.ws.flow.session.create_object(f"analyst{k}", "marker")
            cs.state.selected = ch.object_id
            objs.append(ch.object_id)
        audit0 = app.ws.flow.session.counts()["audit"]

        def burst(c, k):
            for i in range(200):
                # one object each, clicked again and again with a pixel of jitter, like a real analyst
                c.click(800.0 + 300 * k + (i % 5) * 0.5, 760.0 + ((i // 5) % 5) * 0.5)

        threads = [threading.Thread(target=burst, args=(c, k)) for k, c in enumerate(clients)]
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wait_until(lambda: app.ws.flow.session.counts()["observations"] >= 400, "the 400 clicks stored", timeout_s=120)
        elapsed = time.perf_counter() - t0
        s = app.ws.flow.session
        assert s.counts()["observations"] == 400, s.counts()
        assert s.counts()["audit"] - audit0 == 400
        for k, oid in enumerate(objs):
            obs = s.observations_of(oid)
            assert len(obs) == 200 and {o.analyst for o in obs} == {f"analyst{k}"}
        assert app.ws.flow.fused[objs[0]].n_obs + app.ws.flow.fused[objs[1]].n_obs <= 400
        print(f"400 concurrent clicks stored in {elapsed:.1f} s")
        for c in clients:
            c.close()
    finally:
        app.stop()
    db = tmp_path / "session" / "session.sqlite"
    assert count(db, "SELECT COUNT(*) FROM observations") == 400
    assert count(db, "SELECT COUNT(*) FROM audit WHERE what = 'observation.create'") == 400
    assert count(db, "PRAGMA integrity_check") == "ok"


def test_disk_full_mid_session_shows_the_cause_keeps_the_view_in_step_and_resumes(tmp_path, recording):
    """On a real full disk each click says "disk full: not saved", what the app holds stays what the
    store holds (no phantom observations), and once there is room again clicks are saved without a restart."""
    with small_fs(tmp_path / "disk", "2m") as disk:
        session = disk.path / "session"
        db = session / "session.sqlite"
        app = start(session, recording, port=0, analyst="tester", say=lambda m: None, with_map=False)
        try:
            c = WsClient(app.url)
            c.ready()
            c.set("Frame", 4)
            c.wait_for(lambda: c.markdown("Frame **4**"), 30)
            c.click(700.0, 760.0)
            c.wait_for(lambda: c.markdown("1 observations") and c.markdown("All changes saved"), 30)
            disk.fill()
            refused = 0
            for i in range(200):  # the WAL may still take a few: click until the disk says no, three times
                v0 = app.ws.flow.session.version  # bumped by every commit and by every reload after a failed write
                c.click(720.0 + i, 770.0)
                wait_until(lambda v0=v0: app.ws.flow.session.version > v0, "the click saved or refused")
                if app.ws.flow.session.write_problem is None:
                    continue
                refused += 1
                c.wait_for(lambda: c.markdown("NOT SAVED") and c.markdown("disk full: not saved"), 30)
                assert "cannot rollback" not in c.markdown("NOT SAVED")
                stored = count(db, "SELECT COUNT(*) FROM observations WHERE deleted = 0")
                assert app.ws.flow.session.counts()["observations"] == stored  # the live view = the store
                assert sum(f.n_obs for f in app.ws.flow.fused.values()) <= stored
                if refused == 3:
                    break
            assert refused == 3, "the full disk never refused a click"
            stored = count(db, "SELECT COUNT(*) FROM observations WHERE deleted = 0")
            disk.free()
            c.click(900.0, 780.0)
            c.wait_for(lambda: c.markdown(f"{stored + 1} observations") and c.markdown("All changes saved"), 30)
            assert count(db, "SELECT COUNT(*) FROM observations WHERE deleted = 0") == stored + 1
            c.close()
        finally:
            app.stop()


def _start_fails(session, recording):
    p = subprocess.run([sys.executable, "-m", "annotator.app", str(session), "--port", "0", "--analyst", "t",
                        "--recording", str(recording)], capture_output=True, text=True, timeout=120)
    return p.returncode, p.stderr


def test_start_on_a_read_only_or_full_session_folder_is_one_line_exit_2(tmp_path, recording):
    ro = tmp_path / "ro"
    ro.mkdir()
    with read_only(ro):
        rc, err = _start_fails(ro, recording)
    assert rc == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert "read-only" in err
    with small_fs(tmp_path / "disk", "256k") as disk:
        disk.fill()
        rc, err = _start_fails(disk.path, recording)
    assert rc == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert "disk is full" in err


def _tab_on_frame_4(app) -> WsClient:
    """A websocket client on the app, on frame 4 with the status line saying all is saved."""
    c = WsClient(app.url)
    c.ready()
    c.set("Frame", 4)
    c.wait_for(lambda: c.markdown("Frame **4**") and c.markdown("All changes saved"), 30)
    return c


def test_rapid_clicks_of_one_tab_under_load_make_one_object_in_click_order(tmp_path, recording):
    """Seven clicks 30 ms apart with nothing selected (a double click, a slow machine catching up) are one object
    with seven observations, stored in the order they were clicked: viser runs callbacks in a thread pool, so the
    tab's clicks go through a queue of its own. With both cores kept busy (tests/cpu_load.py)."""
    from cpu_load import Load

    app = start(tmp_path / "session", recording, port=0, analyst="tester", say=lambda m: None, with_map=False)
    try:
        c = _tab_on_frame_4(app)
        with Load(2, use_stress_ng=False):
            for k in range(3):  # three bursts, each a new object
                if k:
                    c.command("New object")
                    wait_until(lambda: app.clients.all()[0].state.selected is None, "nothing selected")
                for i in range(7):
                    c.click(650.0 + 40 * i, 760.0 + 2 * i + 20 * k)
                    time.sleep(0.03)
                c.wait_for(lambda k=k: 7 * (k + 1) in c.saved_counts(), 60)
        s = app.ws.flow.session
        objs = sorted(s.live_objects(), key=lambda o: o.id)
        assert [len(s.observations_of(o.id)) for o in objs] == [7, 7, 7]
        for o in objs:
            us = [ob.u for ob in sorted(s.observations_of(o.id), key=lambda ob: ob.id)]
            assert us == sorted(us) and abs(us[0] - 650.0) < 0.5, us  # in the order clicked
        c.close()
    finally:
        app.stop()


def test_two_tabs_clicking_at_once_stay_concurrent(tmp_path, recording):
    """Each tab has a queue of its own: a tab whose click is still running does not hold up another tab's."""
    held, release = threading.Event(), threading.Event()
    app = start(tmp_path / "session", recording, port=0, analyst="tester", say=lambda m: None, with_map=False)
    try:
        ca = WsClient(app.url)
        ca.ready()
        first = wait_until(lambda: app.clients.all(), "tab A connected")[0]
        cb = WsClient(app.url)
        cb.ready()
        wait_until(lambda: len(app.clients) == 2 and all(cs.started.is_set() for cs in app.clients.all()),
                   "both tabs started")
        plain = first.on_pixel

        def slow(*args, **kw):  # tab A's first click is held mid-way until tab B's was stored
            held.set()
            release.wait(60)
            return plain(*args, **kw)

        first.on_pixel = slow
        ca.click(700.0, 760.0)
        ca.click(720.0, 760.0)  # queued behind the held one
        wait_until(held.is_set, "tab A's click running")
        cb.click(900.0, 780.0)
        cb.wait_for(lambda: 1 in cb.saved_counts(), 60)
        assert len(app.ws.flow.session.live_observations()) == 1  # B's, while A's are still waiting
        release.set()
        ca.wait_for(lambda: 3 in ca.saved_counts(), 60)
        us = [o.u for o in sorted(app.ws.flow.session.live_observations(), key=lambda o: o.id)]
        assert abs(us[0] - 900) < 1 and abs(us[1] - 700) < 1 and abs(us[2] - 720) < 1, us
        for c in (ca, cb):
            c.close()
    finally:
        release.set()
        app.stop()


def test_a_burst_of_clicks_costs_one_redraw_not_one_per_click(tmp_path, recording):
    """Clicks that arrive faster than the tab handles them are each stored, and the tab draws once for those that
    waited (the per-click cost does not grow with a burst's length, nor with the object's observations)."""
    held, release = threading.Event(), threading.Event()
    app = start(tmp_path / "session", recording, port=0, analyst="tester", say=lambda m: None, with_map=False)
    try:
        c = _tab_on_frame_4(app)
        cs = app.clients.all()[0]
        c.click(700.0, 760.0)
        c.wait_for(lambda: 1 in c.saved_counts(), 30)
        plain, drawn = cs.on_pixel, []
        real_redraw = cs.redraw_overlays

        def slow(*args, **kw):
            if not held.is_set():  # the first of the burst waits until all of it is queued
                held.set()
                release.wait(60)
            return plain(*args, **kw)

        def counted():
            drawn.append(1)
            real_redraw()

        cs.on_pixel, cs.redraw_overlays = slow, counted
        for i in range(20):
            c.click(700.0 + (i % 5) * 0.5, 760.0 + (i // 5) * 0.5)  # one base, a pixel of jitter
        wait_until(lambda: cs.clicks.pending >= 20, "the burst queued")
        release.set()
        c.wait_for(lambda: 21 in c.saved_counts(), 60)
        assert cs.wait_idle(30)
        s = app.ws.flow.session
        assert [len(s.observations_of(o.id)) for o in s.live_objects()] == [21]
        assert len(drawn) <= 6, len(drawn)  # its own last click, and the other tabs' debounced refresh (0.15 s)
        assert "#1 now 21 obs" in (c.markdown("Saved:") or "")
        c.close()
    finally:
        release.set()
        app.stop()
