"""Issue 12, in the app: tracked observations in the store (schema 4), proposals in the workflow (background,
per object, accepted / rejected, undone), and the app's overlay, panel line and keys."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from geoloc.errors import InputError
from geoloc.session import MIGRATIONS, SCHEMA_VERSION, Session


def est(lat=63.43, lon=10.39, sigma=0.1):
    return {"status": "ok", "lat": lat, "lon": lon, "distance_m": 10.0, "range_m": 10.5,
            "cov_ee": sigma**2 / 2, "cov_en": 0.0, "cov_nn": sigma**2 / 2}


@pytest.fixture
def store(tmp_path):
    s = Session(tmp_path / "session.sqlite")
    yield s
    s.close()


def _tracked(n, frame0=20, score=0.9):
    return [{"camera": "C3", "frame": frame0 + i, "t_us": 1000 * (frame0 + i), "u": 100.0 + i, "v": 800.0,
             "estimate": est(), "source": "tracked", "score": score} for i in range(n)]


def test_v3_file_migrates_to_4_and_keeps_every_row(tmp_path):
    p = tmp_path / "v3.sqlite"
    c = sqlite3.connect(p)
    for v in (1, 2, 3):
        for stmt in MIGRATIONS[v]:
            c.execute(stmt)
    c.execute("PRAGMA user_version = 3")
    c.execute("INSERT INTO objects (kind, sign_code, note, created, created_by) VALUES ('sign', '302', '', 't', 'a')")
    for i in range(3):
        c.execute("INSERT INTO observations (object_id, camera, frame, t_us, u, v, analyst, created, status, lat, lon)"
                  " VALUES (1, 'C3', ?, ?, 10.0, 20.0, 'a', 't', 'ok', 63.4, 10.4)", (i, 1000 * i))
    c.commit()
    c.close()
    s = Session(p)
    assert s.schema_version == SCHEMA_VERSION == 4
    assert len(s.observations) == 3
    assert {o.source for o in s.observations.values()} == {"clicked"}
    assert all(np.isnan(o.score) for o in s.observations.values())
    df = s.observations_frame()
    assert list(df["source"]) == ["clicked"] * 3 and df["score"].isna().all()
    s.close()


def test_stored_source_and_score_are_never_altered(store):
    ch = store.add_observations("kari", store.add_observation("kari", None, "C3", 1, 1, 5.0, 5.0, est()).object_id,
                                _tracked(2))
    c = sqlite3.connect(store.path)
    for stmt in ("UPDATE observations SET source = 'clicked' WHERE id = ?",
                 "UPDATE observations SET score = 0.1 WHERE id = ?", "UPDATE observations SET u = 1 WHERE id = ?"):
        with pytest.raises(sqlite3.IntegrityError, match="never altered"):
            c.execute(stmt, (ch.observation_id,))
    with pytest.raises(sqlite3.IntegrityError):
        c.execute("INSERT INTO observations (object_id, camera, frame, t_us, u, v, analyst, created, source) "
                  "VALUES (1, 'C3', 1, 1, 1, 1, 'a', 't', 'guessed')")
    c.close()


def test_add_observations_is_one_action_undone_at_once(store, tmp_path):
    first = store.add_observation("kari", None, "C3", 10, 10_000, 50.0, 700.0, est())
    oid = first.object_id
    ch = store.add_observations("kari", oid, _tracked(5, score=0.75))
    assert len(ch.audit_ids) == 5 and ch.objects == {oid}
    log = store.audit_log()
    assert log[log["action_id"] == ch.action_id]["what"].tolist() == ["observation.create"] * 5
    live = store.observations_of(oid)
    assert [o.source for o in live] == ["clicked"] + ["tracked"] * 5
    assert [o.score for o in live[1:]] == [0.75] * 5
    # on disk, as the mirror says
    s2 = Session(tmp_path / "session.sqlite", readonly=True)
    assert sorted((o.source, None if np.isnan(o.score) else o.score) for o in s2.observations.values()) == \
        [("clicked", None)] + [("tracked", 0.75)] * 5
    s2.close()
    store.undo("kari")
    assert [o.id for o in store.observations_of(oid)] == [first.observation_id]
    store.redo("kari")
    assert len(store.observations_of(oid)) == 6
    with pytest.raises(InputError):
        store.add_observations("kari", oid, [{**_tracked(1)[0], "source": "guessed"}])
    with pytest.raises(InputError):
        store.add_observations("kari", oid, [])
    assert len(store.observations_of(oid)) == 6
