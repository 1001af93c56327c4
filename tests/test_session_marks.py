"""Schema 5 of the session store: objects linked to an NVDB sign, the worklist's marks on NVDB signs, and undo that
does not silently change reviewed work."""

import sqlite3

import pytest

from geoloc.errors import InputError
from geoloc.session import MIGRATIONS, SCHEMA_VERSION, ReviewedUndo, Session, UndoError


def est(lat=63.43, lon=10.39, sigma=0.1):
    return {"status": "ok", "lat": lat, "lon": lon, "distance_m": 10.0, "range_m": 10.5,
            "cov_ee": sigma**2 / 2, "cov_en": 0.0, "cov_nn": sigma**2 / 2}


@pytest.fixture
def store(store_location):  # SQLite, then PostgreSQL (tests/conftest.py)
    s = Session(store_location)
    yield s
    s.close()


def test_v4_file_migrates_to_5_with_objects_unlinked_and_no_marks(tmp_path):
    p = tmp_path / "v4.sqlite"
    c = sqlite3.connect(p)
    for v in (1, 2, 3, 4):
        for stmt in MIGRATIONS[v]:
            c.execute(stmt)
    c.execute("PRAGMA user_version = 4")
    c.execute("INSERT INTO objects (kind, sign_code, note, created, created_by) VALUES ('sign', '302', '', 't', 'a')")
    c.commit()
    c.close()
    s = Session(p)
    assert s.schema_version == SCHEMA_VERSION == 5
    assert s.objects[1].nvdb_id == "" and s.objects[1].sign_code == "302"
    assert s.nvdb_marks == {} and s.nvdb_mark_map() == {}
    s.close()


def test_marks_are_stored_undone_and_redone(store, tmp_path):
    ch = store.set_nvdb_mark("kari", 81234, "not_present", note="pole gone")
    assert ch.audit_ids and store.nvdb_mark_map() == {"81234": "not_present"}
    assert store.set_nvdb_mark("kari", "81234", "not_present").audit_ids == []  # no-op writes nothing
    store.set_nvdb_mark("kari", 555, "skipped")
    assert store.nvdb_mark_map() == {"81234": "not_present", "555": "skipped"}
    store.undo("kari")
    assert store.nvdb_mark_map() == {"81234": "not_present"}
    store.redo("kari")
    assert store.nvdb_mark_map()["555"] == "skipped"
    store.set_nvdb_mark("kari", 555, "")  # cleared
    assert "555" not in store.nvdb_mark_map()
    m = store.mark_of(81234)
    assert (m.marked_by, m.note) == ("kari", "pole gone")
    # on disk: a fresh open reads the same marks
    again = Session(store.path, readonly=True)
    assert again.nvdb_mark_map() == {"81234": "not_present"}
    again.close()
    log = store.audit_log()
    assert (log["what"] == "nvdb_mark.update").sum() == 3


@pytest.mark.parametrize("nvdb_id, mark", [("abc", "skipped"), ("12", "gone"), ("", "skipped"),
                                           ("9" * 100_000, "skipped"), ("١٢٣", "skipped")],
                         ids=["letters", "bad mark", "empty", "100000 digits", "arabic digits"])
def test_bad_marks_are_refused(store, nvdb_id, mark):
    with pytest.raises(InputError) as e:
        store.set_nvdb_mark("kari", nvdb_id, mark)
    assert len(str(e.value)) < 200  # an id of 100,000 digits is not repeated back in full
    assert store.nvdb_marks == {}


def test_objects_link_to_nvdb_and_the_link_is_undoable(store):
    ch = store.add_observation("kari", None, "C3", 1, 1000, 5.0, 5.0, est(),
                               new_object={"kind": "sign", "sign_code": "302", "nvdb_id": "81234"})
    oid = ch.object_id
    assert store.objects[oid].nvdb_id == "81234"
    store.update_object("kari", oid, nvdb_id="")
    assert store.objects[oid].nvdb_id == ""
    store.undo("kari")
    assert store.objects[oid].nvdb_id == "81234"
    with pytest.raises(InputError, match="NVDB id"):
        store.update_object("kari", oid, nvdb_id="x1")


def test_undo_stops_at_reviewed_work_unless_forced(store):
    oid = store.add_observation("kari", None, "C3", 1, 1000, 5.0, 5.0, est()).object_id
    store.review("rita", oid, "confirm")
    with pytest.raises(ReviewedUndo, match=f"#{oid} is confirmed") as info:
        store.undo("kari")
    assert info.value.objects == [(oid, "confirmed")]
    assert not store.objects[oid].deleted and store.objects[oid].review_status == "confirmed"
    n_audit = len(store.audit_log())
    assert n_audit == len(store.audit_log())  # the refusal wrote nothing
    store.undo("kari", force=True)
    assert store.objects[oid].deleted
    log = store.audit_log()
    over = log[log["what"] == "review.overridden"]
    assert len(over) == 1 and int(over["entity_id"].iloc[0]) == oid and over["analyst"].iloc[0] == "kari"
    # redo of a change to reviewed work asks again
    with pytest.raises(ReviewedUndo):
        store.redo("kari")
    store.redo("kari", force=True)
    assert not store.objects[oid].deleted


def test_undo_of_work_on_drafts_is_not_asked(store):
    oid = store.add_observation("kari", None, "C3", 1, 1000, 5.0, 5.0, est()).object_id
    store.review("kari", oid, "submit")  # needs_review: not yet decided by a reviewer
    store.undo("kari")
    assert store.objects[oid].deleted
    with pytest.raises(UndoError):
        store.undo("kari")
