"""Two annotators (`annotator SESSION --db postgresql://...`) serving one PostgreSQL session: a click in one reaches
the other's browser client (LISTEN/NOTIFY, no reload), an edit in the second reaches the first, and the server
going away shows as "reconnecting" in the app's status line until it is back. Real viser servers and websocket
clients as in test_annotator.py, on a throwaway cluster (tests/pgcluster.py)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import psycopg
import pytest
from test_annotator import base_pixel, click_event, goto, wait_session
from waiting import wait_until

from annotator.app import start
from annotator.testing import WsClient, make_recording
from geoloc.errors import InputError

pytestmark = pytest.mark.filterwarnings("ignore:Queued a .* on a closed connection")


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return make_recording(tmp_path_factory.mktemp("rec") / "recording", n_frames=30)


@pytest.fixture
def two(recording, tmp_path, pg_url):
    apps, clients = [], []
    try:
        for name in ("kari", "ola"):
            app = start(tmp_path / f"session-{name}", recording, port=0, say=lambda m: None, db=pg_url,
                        with_map=False)
            client = WsClient(app.url)
            client.ready()
            cs = wait_session(app)
            cs.set_analyst(name, remember=False)
            apps.append(app)
            clients.append((cs, client))
        yield apps, clients
    finally:
        for _cs, client in clients:
            client.close()
        for app in apps:
            app.stop()


def test_a_click_in_one_annotator_reaches_the_other_ones_browser(two, recording):
    (a, b), ((csa, _ca), (csb, cb)) = two
    frame, u, v = base_pixel(recording, "S1")
    goto(csa, frame)
    goto(csb, frame)
    csa.view.handle_click(click_event(csa, u, v))
    o = a.ws.flow.session.live_observations()[0]
    # the other annotator's store, fused estimates and browser follow, without anyone clicking there
    wait_until(lambda: o.object_id in b.ws.flow.fused and b.ws.flow.fused[o.object_id].n_obs == 1,
               "the click in the other annotator's fused estimates")
    assert b.ws.flow.session.observations[o.id].analyst == "kari"
    wait_until(lambda: "1 observations" in csb.panel.status.content, "the other annotator's status line")
    cb.wait_for(lambda: cb.saw_markdown("1 observations"), 10)  # in its browser
    # and back: an edit in the second reaches the first
    b.ws.flow.session.update_object("ola", o.object_id, sign_code="362")
    wait_until(lambda: a.ws.flow.session.objects[o.object_id].sign_code == "362", "the edit in the first annotator")
    log = a.ws.flow.session.audit_log()
    assert list(log["analyst"]) == ["system", "kari", "kari", "ola"]  # one estimates key for both annotators
    # QGIS: the annotators publish their NVDB matches (the report's matching of their fused estimates)
    def published():
        with psycopg.connect(a.ws.flow.session.location) as c:
            return c.execute("SELECT outcome, nvdb_id, offset_m, ST_SRID(geom_25833), ST_SRID(nvdb_geom_25833), "
                             "ST_NPoints(link_25833) FROM gis_nvdb_matches WHERE object_id = %s",
                             (o.object_id,)).fetchall()

    rows = wait_until(published, "the object's NVDB match in gis_nvdb_matches")
    want = a.ws.flow.nvdb_matches().set_index("object_id").loc[o.object_id]
    (outcome, nvdb_id, offset_m, srid, nvdb_srid, n_points), = rows
    assert outcome == want["outcome"] == "matched" and nvdb_id == str(want["nvdb_id"])
    assert offset_m == pytest.approx(float(want["offset_m"]), abs=1e-6) and (srid, nvdb_srid, n_points) == (
        25833, 25833, 2)
    # the Export tab: estimates from the shared store; the SQLite backup says what to use instead
    from annotator.exports import Exports

    ex = Exports(b.ws, b.clients)
    name, data, _mime = ex.estimates_csv()
    assert b"362" in data and len(data.splitlines()) == 2
    with pytest.raises(InputError, match="pg_dump"):
        ex.backup()


def test_the_store_going_away_shows_reconnecting_and_comes_back(two, recording, pg_cluster):
    (a, _b), ((csa, ca), _) = two
    pg_cluster.stop()
    try:
        wait_until(lambda: a.ws.flow.session.connection_state == "reconnecting", "the reconnecting state")
        wait_until(lambda: "reconnecting" in csa.panel.status.content, "reconnecting in the status line")
        frame, u, v = base_pixel(recording, "S1")
        goto(csa, frame)
        csa.view.handle_click(click_event(csa, u, v))  # refused, said so, nothing shown
        assert a.ws.flow.session.live_observations() == []
        assert "NOT saved" in csa.panel.msg.content and "reconnecting" in csa.panel.msg.content
    finally:
        pg_cluster.start()
    wait_until(lambda: a.ws.flow.session.connection_state == "connected", "the store back")
    csa.view.handle_click(click_event(csa, u, v))
    assert len(a.ws.flow.session.live_observations()) == 1
    wait_until(lambda: "All changes saved" in csa.panel.status.content, "saved in the status line")


def test_db_must_be_a_postgresql_url(recording, tmp_path):
    with pytest.raises(InputError, match="postgresql://"):
        start(tmp_path / "s", recording, port=0, say=lambda m: None, db="session.sqlite", with_map=False)


def serve(session, recording, db):
    """`annotator SESSION --db DB` as a real process; returns (process, url)."""
    args = [sys.executable, "-m", "annotator.app", str(session), "--port", "0", "--analyst", "tester",
            "--recording", str(recording), "--db", db]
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


def test_kill_9_of_one_of_two_annotator_processes_loses_nothing_acknowledged(recording, tmp_path, pg_url):
    n, m = 12, 8
    procs, clients = [], []
    try:
        for name in ("a", "b"):
            p, url = serve(tmp_path / f"session-{name}", recording, pg_url)
            procs.append(p)
            c = WsClient(url)
            c.ready()
            c.set("Frame", 4)
            c.wait_for(lambda c=c: c.markdown("Frame **4**"), 30)
            clients.append(c)
        ca, cb = clients
        for i in range(n):  # "saved" is shown only after the commit: each click acknowledged before the next
            ca.click(700.0 + 20 * i, 760.0 + 3 * i)
            ca.wait_for(lambda i=i: i + 1 in ca.saved_counts(), 30)
        for i in range(m):  # the other process counts the first one's clicks too (NOTIFY)
            cb.click(720.0 + 20 * i, 790.0 + 3 * i)
            cb.wait_for(lambda i=i: n + i + 1 in cb.saved_counts(), 30)
        assert max(ca.saved_counts()) >= n and max(cb.saved_counts()) == n + m  # acknowledged before the kill
        os.kill(procs[0].pid, signal.SIGKILL)
        procs[0].wait()
        cb.click(1000.0, 800.0)  # the survivor goes on
        cb.wait_for(lambda: n + m + 1 in cb.saved_counts(), 30)
    finally:
        for c in clients:
            c.close()
        for p in procs:
            if p.poll() is None:
                p.terminate()
                p.wait(20)
    with psycopg.connect(pg_url) as c:
        assert c.execute("SELECT count(*) FROM observations WHERE deleted = 0").fetchone()[0] == n + m + 1
        assert c.execute("SELECT count(*) FROM audit WHERE what = 'observation.create'").fetchone()[0] == n + m + 1
        assert c.execute("SELECT count(DISTINCT (u, v)) FROM observations").fetchone()[0] == n + m + 1


def test_the_server_killed_mid_burst_every_committed_click_is_confirmed_and_no_status_queries_it(
        recording, tmp_path, pg_url, pg_cluster):
    """`pg_ctl stop -m immediate` while one tab clicks 10 times a second: the tab says the database is unreachable
    by itself (the listener, not a click timing out), no status line asks the dead connection anything (it
    raised after a committed click, whose "Saved" then never came), and once the server is back every click it
    committed is confirmed and none is stored twice."""
    p, url = serve(tmp_path / "session", recording, pg_url)
    stopped = False
    try:
        c = WsClient(url)
        c.ready()
        c.set("Frame", 4)
        c.wait_for(lambda: c.markdown("Frame **4**") and c.markdown("All changes saved"), 30)
        for i in range(10):
            c.click(700.0 + (i % 5) * 0.5, 760.0 + (i // 5) * 0.5)
            time.sleep(0.1)
        c.wait_for(lambda: 10 in c.saved_counts(), 60)
        for i in range(10, 20):  # the burst goes on as the server dies
            c.click(700.0 + (i % 5) * 0.5, 760.0 + (i // 5) * 0.5)
            if i == 12:
                t_stop = time.monotonic()
                pg_cluster.stop("immediate")
                stopped = True
            time.sleep(0.1)
        c.wait_for(lambda: (c.markdown("NOT SAVED") or "").find("unreachable") >= 0, 60)
        print(f"\noutage shown {time.monotonic() - t_stop:.2f} s after the server was killed")
        pg_cluster.start()
        stopped = False
        with psycopg.connect(pg_url) as db:
            wait_until(lambda: c.markdown("All changes saved") and c.saved_counts()[-1] == db.execute(
                "SELECT count(*) FROM observations WHERE deleted = 0").fetchone()[0], "the store back, all shown")
            n = db.execute("SELECT count(*) FROM observations WHERE deleted = 0").fetchone()[0]
            assert db.execute("SELECT count(DISTINCT (u, v)) FROM observations").fetchone()[0] == n  # none twice
            assert db.execute("SELECT count(*) FROM audit WHERE what = 'observation.create'").fetchone()[0] == n
        assert 10 <= n <= 20
        c.click(701.0, 761.0)  # saving resumed by itself
        c.wait_for(lambda: n + 1 in c.saved_counts(), 60)
        c.close()
    finally:
        if stopped:
            pg_cluster.start()
        p.terminate()
        _, err = p.communicate(timeout=30)
    assert "Traceback" not in err and "OperationalError" not in err, err
