"""geoloc.session: the session store (schema, migrations, audit log, undo/redo, recompute, lock, report).

The tests on the `store` fixture run twice: on SQLite and on a PostgreSQL database of the test cluster
(tests/pgcluster.py); those that open files by path are SQLite's (PostgreSQL's own are in test_session_pg.py)."""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import psycopg
import pytest
from smallfs import read_only, small_fs

from geoloc.errors import InputError
from geoloc.session import (
    MIGRATIONS,
    SCHEMA_VERSION,
    Session,
    SessionBusy,
    SessionLock,
    StoreError,
    UndoError,
    open_session,
    read_config,
    recording_path,
    write_config,
)
from geoloc.workflow import ESTIMATE_REPORT_COLUMNS, session_estimates


def est(lat=63.43, lon=10.39, sigma=0.1):
    return {"status": "ok", "lat": lat, "lon": lon, "distance_m": 10.0, "range_m": 10.5,
            "cov_ee": sigma**2 / 2, "cov_en": 0.0, "cov_nn": sigma**2 / 2}


@pytest.fixture
def store(store_location):
    s = Session(store_location)
    yield s
    s.close()


@pytest.fixture
def sqlite_store(tmp_path):
    s = Session(tmp_path / "session.sqlite")
    yield s
    s.close()


DB_ERRORS = (sqlite3.DatabaseError, psycopg.Error)


def raw(path):
    """A second connection to the store (what another process would see): sqlite3, or psycopg in autocommit."""
    if isinstance(path, str) and path.startswith("postgresql://"):
        return psycopg.connect(path, autocommit=True)
    return sqlite3.connect(path)


def test_new_store_is_wal_with_current_schema(sqlite_store):
    store = sqlite_store
    c = raw(store.path)
    assert c.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert c.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    cols = {r[1] for r in c.execute("PRAGMA table_info(objects)")}
    assert {"review_status", "review_reason", "reviewed_by", "reviewed_at"} <= cols
    assert store.meta("created")


def test_click_is_committed_with_audit_before_returning(store):
    ch = store.add_observation("kari", None, "C3", 12, 1_000, 100.25, 800.5, est(), {"kind": "sign",
                                                                                     "sign_code": "302"})
    # a second connection (another process would see the same) sees it at once
    c = raw(store.path)
    assert c.execute("SELECT u, v, analyst, frame FROM observations").fetchall() == [(100.25, 800.5, "kari", 12)]
    assert c.execute("SELECT kind, sign_code, created_by FROM objects").fetchall() == [("sign", "302", "kari")]
    audit = c.execute("SELECT action_id, analyst, what, entity, old, new FROM audit ORDER BY id").fetchall()
    assert [a[2] for a in audit] == ["object.create", "observation.create"]
    assert len({a[0] for a in audit}) == 1  # one action: undone together
    new = json.loads(audit[1][5])
    assert new["u"] == 100.25 and new["analyst"] == "kari" and audit[1][4] is None
    assert ch.object_id == 1 and ch.observation_id == 1 and ch.objects == {1}


def test_history_cannot_be_rewritten(store):
    store.add_observation("kari", None, "C3", 1, 1, 10.0, 20.0, est())
    c = raw(store.path)
    for sql in ("UPDATE audit SET analyst = 'x'", "DELETE FROM audit", "UPDATE observations SET u = 11",
                "DELETE FROM observations"):
        with pytest.raises(DB_ERRORS):
            c.execute(sql)
    # estimates (derived from the pixels) may be rewritten
    c.execute("UPDATE observations SET lat = 1.0")
    c.commit()


def test_undo_redo_own_actions_only_and_never_deletes_history(store):
    a = store.add_observation("ana", None, "C3", 1, 1, 10.0, 20.0, est())
    store.add_observation("bo", None, "C3", 2, 2, 30.0, 40.0, est())
    store.add_observation("ana", a.object_id, "C3", 3, 3, 11.0, 21.0, est())
    n_audit = store.counts()["audit"]
    assert store.counts()["observations"] == 3
    store.undo("ana")  # ana's second click goes, bo's stays
    assert store.counts()["observations"] == 2
    assert [o.analyst for o in store.live_observations()] == ["ana", "bo"]
    store.undo("ana")  # ana's first click and its object
    assert [o.analyst for o in store.live_observations()] == ["bo"]
    with pytest.raises(UndoError):
        store.undo("ana")
    store.redo("ana")
    assert sorted(o.analyst for o in store.live_observations()) == ["ana", "bo"]
    store.redo("ana")
    assert store.counts()["observations"] == 3
    with pytest.raises(UndoError):
        store.redo("ana")
    assert store.counts()["audit"] == n_audit + 6  # every undo/redo is a new row; nothing was removed
    log = store.audit_log()
    assert log["what"].str.startswith("undo:").sum() == 3 and log["what"].str.startswith("redo:").sum() == 3
    # a new action clears the redo stack
    store.undo("ana")
    store.add_observation("ana", a.object_id, "C3", 4, 4, 12.0, 22.0, est())
    with pytest.raises(UndoError, match="nothing of yours to redo"):
        store.redo("ana")


def test_undo_refuses_when_someone_else_changed_it_since(store):
    ch = store.create_object("ana", "sign", "302")
    store.update_object("ana", ch.object_id, sign_code="362")
    store.update_object("bo", ch.object_id, sign_code="516")
    with pytest.raises(UndoError, match="changed since by bo"):
        store.undo("ana")
    assert store.objects[ch.object_id].sign_code == "516"


def test_edits_deletes_and_review(store):
    ch = store.add_observation("kari", None, "C3", 1, 1, 10.0, 20.0, est(), {"kind": "marker"})
    oid = ch.object_id
    assert store.update_object("kari", oid, kind="marker").audit_ids == []  # no-op writes nothing
    store.update_object("kari", oid, kind="sign", note="<script>alert(1)</script>")
    assert store.objects[oid].note == "<script>alert(1)</script>"  # stored as typed; escaped on display
    with pytest.raises(InputError, match="kind must be one of"):
        store.update_object("kari", oid, kind="tree")
    with pytest.raises(InputError, match="analyst"):
        store.update_object("", oid, note="x")
    store.delete_observation("kari", ch.observation_id)
    assert store.counts()["observations"] == 0
    store.undo("kari")
    assert store.counts()["observations"] == 1
    store.set_review("rita", oid, "needs_review")
    with pytest.raises(InputError, match="reason"):
        store.set_review("rita", oid, "rejected")
    store.set_review("rita", oid, "rejected", "pole is a lamp post")
    o = store.objects[oid]
    assert (o.review_status, o.review_reason, o.reviewed_by) == ("rejected", "pole is a lamp post", "rita")
    store.delete_object("kari", oid)
    assert store.counts()["objects"] == 0 and store.live_observations() == []


def test_mirror_matches_the_file_after_reopen(tmp_path):
    s = Session(tmp_path / "s.sqlite")
    for i in range(20):
        s.add_observation("a", 1 if i else None, "C3", i, i, float(i), 2.0 * i, est())
    s.delete_observation("a", 5)
    s.close()
    s2 = Session(tmp_path / "s.sqlite")
    assert s2.counts() == {"objects": 1, "observations": 19, "audit": 22}
    assert s2.observations[7].u == 6.0 and s2.observations[5].deleted == 1
    s2.close()


def test_migration_from_version_1_keeps_data(tmp_path):
    p = tmp_path / "old.sqlite"
    c = sqlite3.connect(p)
    for stmt in MIGRATIONS[1]:
        c.execute(stmt)
    c.execute("PRAGMA user_version = 1")
    c.execute("INSERT INTO objects (kind, sign_code, note, created, created_by) VALUES ('sign', '302', '', 't', 'a')")
    c.commit()
    c.close()
    s = Session(p)
    assert s.schema_version == SCHEMA_VERSION
    assert s.objects[1].review_status == "draft" and s.objects[1].sign_code == "302"
    s.close()


def test_newer_schema_is_refused(tmp_path):
    p = tmp_path / "new.sqlite"
    c = sqlite3.connect(p)
    c.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    c.commit()
    c.close()
    with pytest.raises(InputError, match="newer program"):
        Session(p)


def test_not_a_database(tmp_path):
    p = tmp_path / "session.sqlite"
    p.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(InputError, match="not a readable session store"):
        Session(p)


def test_recompute_changes_estimates_never_pixels(store):
    for i in range(5):
        store.add_observation("a", None if i == 0 else 1, "C3", i, 1000 + i, 10.0 + i, 20.0, est())

    def fn(df):
        assert list(df.columns[:6]) == ["id", "camera", "frame", "t_us", "u", "v"]
        n = len(df)
        return {"status": np.array(["ok"] * n, dtype=object), "lat": np.full(n, 60.0), "lon": df["u"].to_numpy(),
                "distance_m": np.ones(n), "range_m": np.ones(n), "cov_ee": np.full(n, 0.01),
                "cov_en": np.zeros(n), "cov_nn": np.full(n, 0.01)}

    ch = store.recompute("lead", fn, key="k1", reason="latency 100 ms")
    assert ch is not None
    assert store.recompute("lead", fn, key="k1") is None  # already current
    c = raw(store.path)
    assert c.execute("SELECT u, lat, lon FROM observations ORDER BY id").fetchall()[:2] == [(10.0, 60.0, 10.0),
                                                                                        (11.0, 60.0, 11.0)]
    last = c.execute("SELECT what, new FROM audit ORDER BY id DESC LIMIT 1").fetchone()
    assert last[0] == "estimates.recompute" and json.loads(last[1])["n_observations"] == 5


def test_settings_change_with_their_recompute_in_one_transaction_and_reopen(store):
    """`change_settings` keeps the estimates' settings in the store with the estimates they give: one action
    (audit row, settings, recompute), read back on reopen; a refusing `check` or a failing locate writes nothing."""
    for i in range(3):
        store.add_observation("a", None if i == 0 else 1, "C3", i, 1000 + i, 10.0 + i, 20.0, est())
    assert store.stored_settings is None  # a store before any settings change: session.json's are used

    def fn(df):
        n = len(df)
        return {"status": np.array(["ok"] * n, dtype=object), "lat": np.full(n, 61.0), "lon": df["u"].to_numpy(),
                "distance_m": np.ones(n), "range_m": np.ones(n), "cov_ee": np.full(n, 0.01),
                "cov_en": np.zeros(n), "cov_nn": np.full(n, 0.01)}

    new = {"mode": "precise", "latency_ms": 80.0, "latency_source": "analyst", "calibration": None,
           "auto_accept": True}
    v = store.settings_version
    ch = store.change_settings("lead", "settings.update", {"latency_ms": 0.0}, {"latency_ms": 80.0}, new, fn, "k80")
    assert store.stored_settings == {"mode": "precise", "latency_ms": 80.0, "latency_source": "analyst"}
    assert store.settings_version == v + 1 and store.meta("estimates_key") == "k80"
    log = store.audit_log()
    assert list(log[log["action_id"] == ch.action_id]["what"]) == ["settings.update", "estimates.recompute"]
    assert {o.lat for o in store.observations.values()} == {61.0}

    def refuse(stored):
        assert stored["latency_ms"] == 80.0
        raise UndoError("changed since")

    n = len(store.audit_log())
    with pytest.raises(UndoError):
        store.change_settings("lead", "settings.update", {}, {}, {**new, "latency_ms": 5.0}, fn, "k5", check=refuse)

    def broken(df):
        raise RuntimeError("locate failed")

    with pytest.raises(RuntimeError):
        store.change_settings("lead", "settings.update", {}, {}, {**new, "latency_ms": 5.0}, broken, "k5")
    assert len(store.audit_log()) == n and store.stored_settings["latency_ms"] == 80.0
    again = Session(store.location, readonly=True)
    try:
        assert again.stored_settings == store.stored_settings and again.meta("estimates_key") == "k80"
    finally:
        again.close()


def test_session_estimates_for_the_report(tmp_path):
    s = Session(tmp_path / "session.sqlite")
    s.add_observation("ana", None, "C3", 1, 1, 1.0, 1.0, est(63.43, 10.39), {"kind": "sign", "sign_code": "302"})
    s.add_observation("bo", 1, "C3", 2, 2, 1.0, 1.0, est(63.43 + 1e-7, 10.39))
    s.create_object("ana", "marker")  # no observations yet
    s.set_review("rita", 1, "confirmed")
    s.close()
    df = session_estimates(tmp_path)  # a folder works (opened read-only)
    assert list(df.columns[: len(ESTIMATE_REPORT_COLUMNS)]) == ESTIMATE_REPORT_COLUMNS
    r = df.set_index("object_id")
    assert r.loc[1, "n_obs"] == 2 and abs(r.loc[1, "lat"] - (63.43 + 5e-8)) < 1e-8
    assert r.loc[1, "review_status"] == "confirmed" and r.loc[1, "reviewed_by"] == "rita"
    assert r.loc[1, "analyst"] == "ana" and r.loc[1, "sign_code"] == "302"
    assert np.isfinite(r.loc[1, "e_utm33"]) and r.loc[1, "sigma_m"] < 0.1
    assert r.loc[2, "n_obs"] == 0 and np.isnan(r.loc[2, "lat"])
    ro = open_session(tmp_path / "session.sqlite", readonly=True)
    with pytest.raises(InputError, match="read-only"):
        ro.create_object("x")
    ro.close()


def test_config_roundtrip_and_errors(tmp_path):
    rec = tmp_path / "sess" / "recording"
    rec.mkdir(parents=True)
    write_config(tmp_path / "sess", rec, {"latency_ms": 100})
    cfg = read_config(tmp_path / "sess")
    assert cfg["recording"] == "recording" and cfg["settings"] == {"mode": "precise", "latency_ms": 100.0}
    assert recording_path(tmp_path / "sess", cfg) == tmp_path / "sess" / "recording"
    assert read_config(tmp_path / "nothing") is None
    (tmp_path / "sess" / "session.json").write_text('{"format": "geoloc-annotator-session", '
                                                    '"settings": {"mode": "fast"}}')
    with pytest.raises(InputError, match="unknown mode"):
        read_config(tmp_path / "sess")
    (tmp_path / "sess" / "session.json").write_text("{")
    with pytest.raises(InputError, match="not readable JSON"):
        read_config(tmp_path / "sess")


def test_lock_refuses_a_second_holder_and_takes_over_a_dead_one(tmp_path):
    lock = SessionLock(tmp_path, url="http://127.0.0.1:9").acquire()
    with pytest.raises(SessionBusy, match=f"PID {os.getpid()}"):
        SessionLock(tmp_path).acquire()
    lock.release()
    SessionLock(tmp_path).acquire().release()
    # a process holding the lock is killed -9: the kernel drops its flock, the next server takes over
    code = (f"import sys, time; sys.path.insert(0, {os.getcwd()!r}); from geoloc.session import SessionLock; "
            f"SessionLock({str(tmp_path)!r}).acquire(); print('locked', flush=True); time.sleep(60)")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "locked"
        with pytest.raises(SessionBusy, match=f"PID {p.pid}"):
            SessionLock(tmp_path).acquire()
    finally:
        p.kill()
        p.wait()
    lk = SessionLock(tmp_path).acquire()
    assert lk.took_over and lk.took_over["pid"] == p.pid
    lk.release()


def test_lock_from_another_host(tmp_path):
    (tmp_path / "session.lock").write_text(json.dumps({"pid": 1, "host": "elsewhere", "started": "t"}))
    with pytest.raises(SessionBusy, match="another host"):
        SessionLock(tmp_path).acquire()
    old = time.time() - 3600
    os.utime(tmp_path / "session.lock", (old, old))
    lk = SessionLock(tmp_path).acquire()
    assert lk.took_over["host"] == "elsewhere"
    lk.release()


def test_observations_frame_columns(store):
    store.add_observation("a", None, "C3", 1, 1, 1.0, 2.0, est(sigma=0.2))
    df = store.observations_frame()
    assert isinstance(df, pd.DataFrame)
    assert {"object_id", "lat", "lon", "cov_ee", "status", "sigma_m"} <= set(df.columns)
    assert abs(df["sigma_m"].iloc[0] - 0.2) < 1e-12


def _frame_from_rows(store, ids):
    """`observations_frame` as it was built before the kept columns: from the mirror's rows, one by one."""
    obs = [o for oid in ids for o in store.observations_of(oid)]
    cols = {"observation_id": [o.id for o in obs], "object_id": [o.object_id for o in obs],
            "camera": [o.camera for o in obs], "frame": [o.frame for o in obs], "t_us": [o.t_us for o in obs],
            "u": [o.u for o in obs], "v": [o.v for o in obs], "analyst": [o.analyst for o in obs],
            "status": [o.status or "" for o in obs], "source": [o.source for o in obs],
            "score": np.array([o.score for o in obs], dtype=float)}
    for k in ("lat", "lon", "distance_m", "range_m", "cov_ee", "cov_en", "cov_nn"):
        cols[k] = np.array([getattr(o, k) for o in obs], dtype=float)
    df = pd.DataFrame(cols)
    df["sigma_m"] = np.sqrt(df["cov_ee"] + df["cov_nn"])
    return df


def test_an_objects_columns_grow_with_its_clicks_and_follow_every_other_change(store, monkeypatch):
    """A click into an object reads its observations as numpy columns that the store grows in place (a click on
    an object of 1000 observations costs no loop over them); a delete, an undo, a recompute or a reload gives
    exactly what the rows say."""
    from geoloc.session import store as store_module

    built = []
    real = store_module.ObservationColumns.__init__

    def counting(self, rows):
        built.append(1)
        real(self, rows)

    monkeypatch.setattr(store_module.ObservationColumns, "__init__", counting)
    a = store.add_observation("ana", None, "C3", 1, 1, 10.0, 20.0, est()).object_id
    b = store.add_observation("ana", None, "C3", 1, 1, 11.0, 20.0, {**est(), "status": "outside_image"}).object_id
    store.observations_frame([a])
    for i in range(30):
        store.add_observation("ana", a, "C3", i, i, 10.0 + i, 20.0, est(lat=63.43 + i * 1e-7))
        pd.testing.assert_frame_equal(store.observations_frame([a]), _frame_from_rows(store, [a]))
    assert len(built) == 1  # grown by each click, never rebuilt
    pd.testing.assert_frame_equal(store.observations_frame([a, b]), _frame_from_rows(store, [a, b]))
    first = store.observations_of(a)[3].id
    store.delete_observation("ana", first)
    pd.testing.assert_frame_equal(store.observations_frame([a, b]), _frame_from_rows(store, [a, b]))
    assert first not in set(store.observations_frame([a])["observation_id"])
    store.undo("ana")
    assert first in set(store.observations_frame([a])["observation_id"])
    pd.testing.assert_frame_equal(store.observations_frame([a]), _frame_from_rows(store, [a]))
    store.recompute("ana", lambda df: {**{k: np.full(len(df), 1.0) for k in ("lat", "lon", "distance_m",
                                                                            "range_m", "cov_ee", "cov_en",
                                                                            "cov_nn")},
                                       "status": np.full(len(df), "ok", dtype=object)}, "k2")
    got = store.observations_frame([a, b])
    assert (got["lat"] == 1.0).all() and (got["status"] == "ok").all()
    pd.testing.assert_frame_equal(got, _frame_from_rows(store, [a, b]))
    newest = store.latest_observations_of(a, 5)
    assert [o.id for o in newest] == sorted((o.id for o in store.observations_of(a)), reverse=True)[:5]


def test_undoing_an_object_others_use_keeps_it(store):
    a = store.add_observation("ana", None, "C3", 1, 1, 10.0, 20.0, est())
    store.add_observation("bo", a.object_id, "C3", 2, 2, 11.0, 21.0, est())
    ch = store.undo("ana")
    assert "stays" in ch.message
    assert [o.analyst for o in store.live_observations()] == ["bo"]
    assert not store.objects[a.object_id].deleted
    store.redo("ana")
    assert sorted(o.analyst for o in store.live_observations()) == ["ana", "bo"]


# -- a full disk, a read-only folder (real file systems: tests/smallfs.py) -----------------------------------


def _mirror(s):
    objs = {i: (o.kind, o.sign_code, o.note, o.deleted) for i, o in s.objects.items()}
    obs = {i: (o.object_id, o.u, o.v, o.deleted) for i, o in s.observations.items()}
    return objs, obs


def _on_disk(db):
    r = Session(db, readonly=True)
    try:
        return _mirror(r)
    finally:
        r.close()


def test_disk_full_mid_session_mirror_stays_what_is_stored_and_saving_resumes(tmp_path):
    with small_fs(tmp_path / "disk", "1m") as disk:
        db = disk.path / "session.sqlite"
        s = Session(db)
        try:
            oid = s.create_object("ann", "sign", note="before").object_id
            for i in range(5):
                s.add_observation("ann", oid, "cam", i, 1000 + i, 10.0 + i, 20.0, est())
            disk.fill()
            failures = []
            for i in range(400):  # the WAL may still have room for a few: go on until the disk says no
                try:
                    s.add_observation("ann", None, "cam", i, 2000 + i, 30.0, 40.0 + i, est(),
                                      {"kind": "sign", "note": "n" * 1500})
                except StoreError as exc:
                    failures.append(exc)
                    if len(failures) == 3:
                        break
            assert len(failures) == 3, "the full disk never refused a write"
            for exc in failures:  # the real cause, not "cannot rollback - no transaction is active"
                assert exc.kind == "full" and str(exc).startswith("disk full: not saved"), str(exc)
            assert s.write_problem is failures[-1]
            assert _mirror(s) == _on_disk(db)  # nothing shown that is not stored
            with pytest.raises(StoreError, match="disk full"):  # every other kind of write is refused clearly
                s.update_object("ann", oid, note="while full")
            assert s.objects[oid].note == "before" and _mirror(s) == _on_disk(db)
            disk.free()  # room again: the next write just works
            ch = s.add_observation("ann", oid, "cam", 9, 9000, 50.0, 60.0, est())
            assert s.write_problem is None
            assert ch.observation_id in _on_disk(db)[1] and _mirror(s) == _on_disk(db)
        finally:
            s.close()


def test_read_only_store_refuses_writes_saying_so_and_keeps_its_mirror(tmp_path):
    """A store that turns read-only under a running app (a file system cannot be remounted read-only while
    files are open for writing, so SQLite's own switch, PRAGMA query_only, gives the same SQLITE_READONLY)."""
    db = tmp_path / "session.sqlite"
    s = Session(db)
    try:
        oid = s.create_object("ann", "sign").object_id
        s.add_observation("ann", oid, "cam", 1, 1000, 10.0, 20.0, est())
        s._db.execute("PRAGMA query_only = ON")
        for _ in range(2):
            with pytest.raises(StoreError) as ei:
                s.add_observation("ann", None, "cam", 2, 2000, 30.0, 40.0, est(), {"kind": "marker"})
            assert ei.value.kind == "readonly" and str(ei.value).startswith("read-only: not saved"), ei.value
        assert _mirror(s) == _on_disk(db) and len(s.objects) == 1
        s._db.execute("PRAGMA query_only = OFF")
        s.add_observation("ann", oid, "cam", 3, 3000, 30.0, 40.0, est())  # writable again: saving resumes
        assert s.write_problem is None and len(s.observations) == 2 and _mirror(s) == _on_disk(db)
    finally:
        s.close()


def test_opening_a_session_on_a_read_only_or_full_folder_is_one_clear_input_error(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    with read_only(ro):
        with pytest.raises(InputError, match="read-only"):
            Session(ro / "session.sqlite")
        with pytest.raises(InputError, match="cannot take the session lock: the session folder is read-only"):
            SessionLock(ro).acquire()
    with small_fs(tmp_path / "disk", "256k") as disk:
        disk.fill()
        with pytest.raises(InputError, match="disk is full"):
            Session(disk.path / "session.sqlite")
        with pytest.raises(InputError, match="cannot take the session lock: the disk is full"):
            SessionLock(disk.path).acquire()
