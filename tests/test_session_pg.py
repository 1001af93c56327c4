"""The PostgreSQL session store on a real throwaway cluster (tests/pgcluster.py): what SQLite's file tests check
(schema, migrations, append-only rules, read-only), and what only a shared server has: several processes on one
session, changes reaching the others on NOTIFY, kill -9, a server restart, two analysts on one object, and the
PostGIS views. What both stores do alike runs on both in test_session.py and test_session_marks.py."""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pandas as pd
import psycopg
import pytest
from waiting import wait_until

from geoloc.errors import InputError
from geoloc.session import SCHEMA_VERSION, Session, StoreError
from geoloc.session.pg import PG_MIGRATIONS

HERE = Path(__file__).parent
ROOT = HERE.parent


def est(lat=63.43, lon=10.39, sigma=0.1):
    return {"status": "ok", "lat": lat, "lon": lon, "distance_m": 10.0, "range_m": 10.5,
            "cov_ee": sigma**2 / 2, "cov_en": 0.0, "cov_nn": sigma**2 / 2}


def sql(url, q, params=None):
    with psycopg.connect(url, autocommit=True) as c:
        cur = c.execute(q, params)
        return cur.fetchall() if cur.description else None


class Writer:
    """tests/pg_writer.py in a process of its own (another annotator on the same database)."""

    def __init__(self, url: str, analyst: str):
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        self.p = subprocess.Popen([sys.executable, str(HERE / "pg_writer.py"), url, analyst], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT)
        self.lines: queue.Queue = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()
        assert self.read()["ready"]

    def send(self, line: str) -> None:
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()

    def _pump(self) -> None:
        for line in self.p.stdout:
            self.lines.put(line)
        self.lines.put(None)  # EOF: the process ended

    def read(self, timeout_s: float = 60.0) -> dict:
        try:
            line = self.lines.get(timeout=timeout_s)
        except queue.Empty:
            raise AssertionError(f"the writer process said nothing for {timeout_s:.0f} s") from None
        assert line, f"the writer process ended (exit {self.p.poll()})"
        return json.loads(line)

    def rest(self) -> list[dict]:
        """After it died: the answers it wrote before (a line cut by kill -9 is no answer)."""
        out = []
        while (line := self.lines.get(timeout=60)) is not None:
            if line.endswith("\n"):
                out.append(json.loads(line))
        return out

    def ask(self, line: str) -> dict:
        self.send(line)
        return self.read()

    def close(self) -> None:
        if self.p.poll() is None:
            try:
                self.send("quit")
            except BrokenPipeError:
                pass
            try:
                self.p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()


@pytest.fixture
def pg(pg_url):
    s = Session(pg_url)
    yield s
    s.close()


# -- schema, migrations, the rules in the database ------------------------------------------------------------


def test_new_session_gets_the_schema_version_sequence_and_views(pg, pg_url):
    assert pg.schema_version == SCHEMA_VERSION
    assert sql(pg_url, "SELECT version FROM geoloc_schema") == [(SCHEMA_VERSION,)]
    assert pg.meta("schema_version") == str(SCHEMA_VERSION) and pg.meta("created")
    assert pg.connection_state == "connected"
    assert pg._db.execute("SHOW synchronous_commit").fetchone()[0] == "on"
    lax = pg_url.replace("options=", "options=-csynchronous_commit%3Doff%20")  # a server (or role) that says off
    assert sql(lax, "SHOW synchronous_commit") == [("off",)]
    s = Session(lax)
    try:
        assert s._db.execute("SHOW synchronous_commit").fetchone()[0] == "on"
        assert s.create_object("ana").object_id  # and the same session (the search_path still applies)
    finally:
        s.close()
    cols = {r[0] for r in sql(pg_url, "SELECT column_name FROM information_schema.columns "
                                      "WHERE table_name = 'observations'")}
    assert {"u", "v", "source", "score", "cov_nn"} <= cols
    # action ids come from the database, not from this process
    a = pg.create_object("ana").action_id
    sql(pg_url, "SELECT nextval('action_ids')")  # someone else took one
    assert pg.create_object("ana").action_id == a + 2


def test_both_stores_have_the_same_migration_steps_and_columns(pg, pg_url, tmp_path):
    from geoloc.session import MIGRATIONS

    assert sorted(PG_MIGRATIONS) == sorted(MIGRATIONS) == list(range(1, SCHEMA_VERSION + 1))
    lite = Session(tmp_path / "session.sqlite")
    try:
        for table in ("objects", "observations", "audit", "comments", "nvdb_marks", "meta"):
            want = [r[1] for r in lite._db.execute(f"PRAGMA table_info({table})")]
            have = [r[0] for r in sql(pg_url, "SELECT column_name FROM information_schema.columns WHERE "
                                              f"table_schema = current_schema() AND table_name = '{table}' "
                                              "ORDER BY ordinal_position")]
            extra = ["xid"] if table == "audit" else []  # PostgreSQL's: which transaction wrote the row
            assert have == want + extra, table
    finally:
        lite.close()


def test_append_only_and_immutable_clicks_are_enforced_by_the_server(pg, pg_url):
    oid = pg.add_observation("kari", None, "C3", 1, 1, 10.0, 20.0, est()).object_id
    pg.add_comment("rita", oid, "check the code")
    for q in ("UPDATE audit SET analyst = 'x'", "DELETE FROM audit", "TRUNCATE audit CASCADE",
              "UPDATE observations SET u = 11", "UPDATE observations SET source = 'tracked'",
              "DELETE FROM observations", "TRUNCATE observations CASCADE",
              "UPDATE comments SET text = 'x'", "DELETE FROM comments", "TRUNCATE comments CASCADE"):
        with pytest.raises(psycopg.Error, match="append-only|never"):
            sql(pg_url, q)
    sql(pg_url, "UPDATE observations SET lat = 1.0")  # estimates (derived from the pixels) may be rewritten
    assert sql(pg_url, "SELECT count(*) FROM audit") == [(3,)]


def test_migration_from_version_1_keeps_data(pg_url):
    with psycopg.connect(pg_url, autocommit=True) as c:
        c.execute("CREATE TABLE geoloc_schema (version INTEGER NOT NULL)")
        for stmt in PG_MIGRATIONS[1]:
            c.execute(stmt)
        c.execute("INSERT INTO geoloc_schema VALUES (1)")
        c.execute("INSERT INTO objects (kind, sign_code, note, created, created_by) "
                  "VALUES ('sign', '302', '', 't', 'a')")
    s = Session(pg_url)
    try:
        assert s.schema_version == SCHEMA_VERSION
        assert s.objects[1].review_status == "draft" and s.objects[1].nvdb_id == ""
        assert s.create_object("b").object_id == 2  # ids go on after the old rows
    finally:
        s.close()


def test_newer_schema_and_bad_url_are_one_clear_input_error(pg_url, pg_cluster):
    sql(pg_url, "CREATE TABLE geoloc_schema (version INTEGER NOT NULL)")
    sql(pg_url, f"INSERT INTO geoloc_schema VALUES ({SCHEMA_VERSION + 1})")
    with pytest.raises(InputError, match="newer program"):
        Session(pg_url)
    with pytest.raises(InputError, match="cannot connect to the session database"):
        Session(pg_cluster.url("no_such_database"))


def test_reopen_and_read_only(pg_url):
    s = Session(pg_url)
    for i in range(20):
        s.add_observation("a", 1 if i else None, "C3", i, i, float(i), 2.0 * i, est())
    s.delete_observation("a", 5)
    s.close()
    ro = Session(pg_url, readonly=True)
    try:
        assert ro.counts() == {"objects": 1, "observations": 19, "audit": 22}
        assert ro.observations[7].u == 6.0 and ro.observations[5].deleted == 1
        with pytest.raises(InputError, match="read-only"):
            ro.create_object("x")
        with pytest.raises(psycopg.Error, match="read-only"):  # the connection itself refuses
            ro._db.execute("INSERT INTO meta VALUES ('x', 'y')")
    finally:
        ro.close()


# -- several processes on one session --------------------------------------------------------------------------


def test_a_change_in_another_process_reaches_this_one_by_notify(pg, pg_url):
    heard = []
    got = threading.Event()
    pg.external_listeners.append(lambda ids: (heard.append(set(ids)), got.set()))
    w = Writer(pg_url, "bo")
    try:
        r = w.ask("click")
        assert r["ok"]
        # no write here, no polling: the listener thread heard the NOTIFY and synced the mirror
        wait_until(got.is_set, "the NOTIFY of the other process's click")
        assert r["object"] in heard[0]
        assert pg.observations[r["obs"]].analyst == "bo" and pg.objects[r["object"]].sign_code == "302"
        oid = pg.create_object("ana").object_id  # and the other way round
        wait_until(lambda: w.ask("count")["n"] == 1 and w.ask(f"show {oid}").get("sign_code") == "",
                   "this process's object in the other's mirror")
    finally:
        w.close()


def test_two_processes_write_at_once_and_nothing_is_lost_or_doubled(pg, pg_url):
    a, b = Writer(pg_url, "ana"), Writer(pg_url, "bo")
    try:
        a.send("clicks 40")
        b.send("clicks 40")
        acks = [a.read() for _ in range(40)] + [b.read() for _ in range(40)]
        assert all(r["ok"] for r in acks)
        db = sql(pg_url, "SELECT id FROM observations")
        assert sorted(r["obs"] for r in acks) == sorted(i for (i,) in db)
        actions = [r["action"] for r in acks]
        assert len(set(actions)) == 80  # one action each, no id handed out twice
        # clicks run side by side (no lock), and each stays one whole action: its object and its observation
        rows = sql(pg_url, "SELECT action_id, array_agg(what ORDER BY what), array_agg(DISTINCT analyst) "
                           "FROM audit GROUP BY action_id")
        assert len(rows) == 80
        assert all(w == ["object.create", "observation.create"] and len(who) == 1 for _a, w, who in rows)
        wait_until(lambda: len(pg.live_observations()) == 80, "both processes' clicks in this mirror")
    finally:
        a.close()
        b.close()


def test_kill_9_of_one_writer_loses_nothing_it_acknowledged(pg_url):
    a, b = Writer(pg_url, "ana"), Writer(pg_url, "bo")
    try:
        a.send("clicks 100000")
        b.send("clicks 100000")
        acked_a = [a.read() for _ in range(30)]
        os.kill(a.p.pid, signal.SIGKILL)
        a.p.wait()
        acked_a += a.rest()  # answers written before the kill are acknowledgements too
        acked_b = [b.read() for _ in range(30)]  # the other one goes on
        os.kill(b.p.pid, signal.SIGKILL)
        b.p.wait()
        acked_b += b.rest()
    finally:
        a.close()
        b.close()
    stored = {i for (i,) in sql(pg_url, "SELECT id FROM observations")}
    acked = {r["obs"] for r in acked_a + acked_b if r.get("ok")}
    assert len(acked) >= 60 and acked <= stored
    assert len(stored - acked) <= 2  # at most the one click in flight in each killed process
    # and the store is consistent: every observation has its audit row, one action each
    n_audit = sql(pg_url, "SELECT count(*) FROM audit WHERE what = 'observation.create'")[0][0]
    assert n_audit == len(stored)
    s = Session(pg_url)  # opens as usual afterwards
    assert len(s.live_observations()) == len(stored)
    s.close()


def test_two_analysts_edit_one_object_through_two_processes_both_are_logged_and_the_later_wins(pg, pg_url):
    oid = pg.add_observation("lead", None, "C3", 1, 1, 10.0, 20.0, est(), {"kind": "sign", "sign_code": "302"})\
        .object_id
    a, b = Writer(pg_url, "ana"), Writer(pg_url, "bo")
    try:
        wait_until(lambda: a.ask(f"show {oid}")["ok"] and b.ask(f"show {oid}")["ok"], "the object in both")
        a.send(f"edit {oid} 362")
        b.send(f"edit {oid} 516")
        ra, rb = a.read(), b.read()
        assert ra["ok"] and rb["ok"]
        later, code = ("bo", "516") if rb["action"] > ra["action"] else ("ana", "362")
        log = pg.audit_log()
        edits = log[(log["what"] == "object.update") & (log["entity_id"] == oid)]
        assert sorted(edits["analyst"]) == ["ana", "bo"]
        first, second = (json.loads(x) for x in edits.sort_values("id")["old"])
        # the later edit's "old" is the earlier edit's value: it was made on the current row, not a stale copy
        assert first == {"sign_code": "302"} and second["sign_code"] in ("362", "516")
        assert edits.sort_values("id")["analyst"].iloc[-1] == later
        assert sql(pg_url, f"SELECT sign_code FROM objects WHERE id = {oid}") == [(code,)]
        # visibly: every process shows the later value
        wait_until(lambda: pg.objects[oid].sign_code == code, "the later edit in this process")
        wait_until(lambda: a.ask(f"show {oid}").get("sign_code") == code == b.ask(f"show {oid}").get("sign_code"),
                   "the later edit in both writers")
    finally:
        a.close()
        b.close()


def test_server_restart_under_a_running_store_reconnects_and_loses_or_doubles_nothing(pg_cluster, pg_url):
    s = Session(pg_url)
    states = []
    s.external_listeners.append(lambda ids: states.append(s.connection_state))
    try:
        acked = [s.add_observation("ana", None, "C3", i, i, 1.0 + i, 2.0, est()).observation_id for i in range(3)]
        pg_cluster.stop()
        try:
            wait_until(lambda: s.connection_state == "reconnecting", "the reconnecting state")
            assert "reconnecting" in states
            assert s.write_problem is not None and "reconnecting" in str(s.write_problem)
            with pytest.raises(StoreError) as ei:
                s.add_observation("ana", acked[0] and 1, "C3", 9, 9, 5.0, 5.0, est())
            assert ei.value.kind == "offline" and str(ei.value).startswith("database unreachable: not saved")
            assert len(s.live_observations()) == 3  # the refused click is not shown
        finally:
            pg_cluster.start()
        wait_until(lambda: s.connection_state == "connected", "the store back after the restart")
        assert s.write_problem is None
        acked.append(s.add_observation("ana", 1, "C3", 10, 10, 6.0, 6.0, est()).observation_id)
        stored = sorted(i for (i,) in sql(pg_url, "SELECT id FROM observations"))
        assert stored == sorted(acked)  # nothing lost, nothing twice
        assert len(s.live_observations()) == 4
    finally:
        s.close()


# -- PostGIS views for QGIS ---------------------------------------------------------------------------------------


def test_postgis_views_hold_fused_objects_and_observations_in_25833_and_4326(pg, pg_url):
    from geoloc import geodesy

    assert pg.gis_problem == "", pg.gis_problem
    a = pg.add_observation("ana", None, "C3", 1, 1, 1.0, 1.0, est(63.43, 10.39, 0.1),
                           {"kind": "sign", "sign_code": "302"}).object_id
    pg.add_observation("ana", a, "C3", 2, 2, 1.0, 1.0, est(63.43 + 2e-6, 10.39, 0.2))
    pg.update_object("ana", a, nvdb_id="81234")
    gone = pg.add_observation("ana", None, "C3", 3, 3, 1.0, 1.0, est(63.5, 10.5)).object_id
    pg.delete_object("ana", gone)
    rows = sql(pg_url, "SELECT id, n_obs, lat, sigma_m, ST_SRID(geom_25833), ST_X(geom_25833), ST_Y(geom_25833), "
                       "ST_SRID(geom_4326), ST_X(geom_4326) FROM gis_objects")
    assert len(rows) == 1  # the deleted one is not there
    oid, n, lat, sigma, srid, e, n_, srid4, lon = rows[0]
    w1, w2 = 1 / 0.1**2, 1 / 0.2**2
    assert oid == a and n == 2 and srid == 25833 and srid4 == 4326 and lon == pytest.approx(10.39)
    assert lat == pytest.approx((w1 * 63.43 + w2 * (63.43 + 2e-6)) / (w1 + w2), abs=1e-10)
    assert sigma == pytest.approx(np.sqrt(1 / (w1 + w2)))
    e_ref, n_ref = geodesy.utm33_from_latlon(np.array([lat]), np.array([10.39]))
    assert e == pytest.approx(float(e_ref[0]), abs=0.01) and n_ == pytest.approx(float(n_ref[0]), abs=0.01)
    assert sql(pg_url, "SELECT count(*) FROM gis_observations") == [(2,)]
    assert sql(pg_url, "SELECT object_id, nvdb_id FROM gis_nvdb_links") == [(a, "81234")]
    # QGIS finds layers through geometry_columns
    layers = {(t, c, s) for t, c, s in sql(pg_url, "SELECT f_table_name, f_geometry_column, srid "
                                                   "FROM geometry_columns")}
    assert {("gis_objects", "geom_25833", 25833), ("gis_objects", "geom_4326", 4326),
            ("gis_observations", "geom_25833", 25833)} <= layers


def test_an_analyst_role_that_owns_nothing_works_and_cannot_bypass_the_rules(pg, pg_url, pg_cluster):
    """What the README tells a team to do: the owner makes the session once, analysts connect as a role with
    SELECT, INSERT, UPDATE on the tables and USAGE on the sequences."""
    role = "analyst_" + pg._db.schema[-6:]
    schema = pg._db.schema
    for q in (f"CREATE ROLE {role} LOGIN", f"GRANT USAGE ON SCHEMA {schema} TO {role}",
              f"GRANT SELECT, INSERT, UPDATE ON ALL TABLES IN SCHEMA {schema} TO {role}",
              f"GRANT DELETE ON {schema}.gis_nvdb_match_rows TO {role}",
              f"GRANT USAGE ON ALL SEQUENCES IN SCHEMA {schema} TO {role}"):
        sql(pg_url, q)
    url = pg_url.replace("postgresql://geoloc@", f"postgresql://{role}@")
    s = Session(url)
    try:
        assert s.gis_problem == ""  # the views are there already; it does not try to replace them
        oid = s.add_observation("ana", None, "C3", 1, 1, 10.0, 20.0, est()).object_id
        s.update_object("ana", oid, sign_code="362")
        s.undo("ana")
        assert s.objects[oid].sign_code == ""
        assert s.publish_nvdb_matches(pd.DataFrame([{"object_id": oid, "outcome": "missing_in_nvdb",
                                                     "measured_e": 270000.0, "measured_n": 7040000.0}]))
        assert sql(url, "SELECT object_id, outcome FROM gis_nvdb_matches") == [(oid, "missing_in_nvdb")]
        for q in ("UPDATE audit SET analyst = 'x'", "DELETE FROM audit", "ALTER TABLE audit DISABLE TRIGGER ALL",
                  "DROP TRIGGER audit_append_only ON audit", "UPDATE observations SET u = 0"):
            with pytest.raises(psycopg.Error):
                sql(url, q)
    finally:
        s.close()


@pytest.mark.parametrize("committed", [True, False])
def test_a_commit_whose_answer_is_lost_is_looked_up_so_a_click_is_neither_lost_nor_doubled(pg, pg_url, committed):
    """The connection dies around COMMIT (the server restarted, the network went): the store cannot know whether
    it committed, so it reconnects and looks for the action. Simulated at the driver: COMMIT is sent (or not),
    then the connection is closed and the error a dead connection gives is raised."""
    db = pg._db
    real = db.execute

    def dying(sql, params=None):
        if "COMMIT" in sql:
            if committed:
                real(sql, params)
            db._conn.close()
            raise psycopg.OperationalError("server closed the connection unexpectedly")
        return real(sql, params)

    db.execute = dying
    if committed:
        ch = pg.add_observation("ana", None, "C3", 1, 1, 10.0, 20.0, est())  # acknowledged: it is stored
        assert ch.observation_id in pg.observations
    else:
        with pytest.raises(StoreError, match="not saved"):
            pg.add_observation("ana", None, "C3", 1, 1, 10.0, 20.0, est())
        assert pg.observations == {}
        pg.add_observation("ana", None, "C3", 1, 1, 10.0, 20.0, est())  # the analyst clicks again
    assert pg._db is not db and pg.connection_state == "connected"  # a new connection
    assert sql(pg_url, "SELECT count(*) FROM observations") == [(1,)]
    assert len(pg.live_observations()) == 1
