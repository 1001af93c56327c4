"""Damaged session stores are refused in one line, exit 2, and the refusal touches nothing: an empty (0-byte) or
missing session.sqlite beside a session.json, a truncated or corrupted one, one written by a newer program, one
that is not SQLite. Every program that opens sessions: `annotator`, `geoloc report / export-estimates / backup /
nvdb worklist --session`, `geoloc campaign merge`. And the read-only openers (campaign merge, report) create no
-wal or -shm in a healthy session either (SQLite `immutable` / `mode=ro`)."""

from __future__ import annotations

import sqlite3
import subprocess
import sys

import pytest

from annotator.testing import make_recording
from geoloc.session import SCHEMA_VERSION, Session, write_config

EST = {"status": "ok", "lat": 63.43, "lon": 10.39, "distance_m": 10.0, "range_m": 10.5, "cov_ee": 0.005,
       "cov_en": 0.0, "cov_nn": 0.005}


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return make_recording(tmp_path_factory.mktemp("rec") / "recording", n_frames=8)


def healthy(folder, recording, n: int = 30):
    """A session folder closed cleanly: session.json and session.sqlite, nothing else."""
    folder.mkdir(parents=True)
    s = Session(folder / "session.sqlite")
    oid = None
    for i in range(n):
        oid = s.add_observation("ana", oid, "C3_tricam120", 3, 1_700_000_000_800_000, 700.0 + i, 760.0, EST,
                                {"kind": "sign", "sign_code": "302"}).object_id
    s.close()
    write_config(folder, recording)
    return folder


def damage(folder, how: str) -> None:
    db = folder / "session.sqlite"
    data = db.read_bytes()
    if how == "empty":
        db.write_bytes(b"")
    elif how == "missing":
        db.unlink()
    elif how == "truncated":
        db.write_bytes(data[: len(data) // 2])
    elif how == "corrupted":  # a page in the middle overwritten (the header intact)
        page = 4096
        db.write_bytes(data[: 2 * page] + b"\xa5" * page + data[3 * page:])
    elif how == "future":
        c = sqlite3.connect(db)
        c.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 7}")
        c.close()
    elif how == "not_sqlite":
        db.write_text("object_id,lat,lon\n1,63.4,10.4\n")
    else:
        raise ValueError(how)


def snapshot(folder) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


DAMAGES = ["empty", "missing", "truncated", "corrupted", "future", "not_sqlite"]
WORDS = {"empty": "0 bytes", "missing": "missing", "truncated": "damaged", "corrupted": "damaged",
         "future": "newer program", "not_sqlite": "not an SQLite database"}


def commands(folder, tmp_path):
    """Each program that opens sessions, as (its main, its arguments): run in this process (as their console
    scripts do: `main(argv)` returns the exit status and prints the one line)."""
    from annotator.app import main as annotator
    from geoloc.cli import main as geoloc

    return {
        "annotator": (annotator, [str(folder), "--port", "0", "--analyst", "t"]),
        "report": (geoloc, ["report", "--session", str(folder), "--out", str(tmp_path / "rep")]),
        "export-estimates": (geoloc, ["export-estimates", "--session", str(folder), "--out", str(tmp_path / "est")]),
        "backup": (geoloc, ["backup", "--session", str(folder), "--out", str(tmp_path / "b.zip")]),
        "nvdb worklist": (geoloc, ["nvdb", "worklist", "--session", str(folder)]),
        "campaign merge": (geoloc, ["campaign", "merge", str(folder), str(folder.parent / "ok"), "--out",
                                    str(tmp_path / "camp")]),
    }


@pytest.mark.parametrize("how", DAMAGES)
def test_a_damaged_store_is_refused_by_every_program_in_one_line_and_nothing_is_touched(tmp_path, recording,
                                                                                       how, capsys):
    folder = healthy(tmp_path / "drives" / "bad", recording)
    healthy(tmp_path / "drives" / "ok", recording)
    damage(folder, how)
    before = snapshot(folder)
    for name, (main, argv) in commands(folder, tmp_path).items():
        rc = main(argv)
        err = capsys.readouterr().err.strip()
        assert rc == 2, (name, rc, err)
        assert len(err.splitlines()) == 1 and "Traceback" not in err, (name, err)
        assert "session.sqlite" in err and WORDS[how] in err, (name, err)
        assert snapshot(folder) == before, (name, sorted(snapshot(folder)))  # no lock, -wal, -shm, no change
        assert not (tmp_path / "rep").exists() and not (tmp_path / "camp").exists()
        assert not (tmp_path / "b.zip").exists() and not (tmp_path / "est").exists()


def test_a_zero_byte_store_without_session_json_is_refused_too(tmp_path, recording):
    folder = tmp_path / "s"
    folder.mkdir()
    (folder / "session.sqlite").write_bytes(b"")
    p = subprocess.run([sys.executable, "-m", "annotator.app", str(folder), "--port", "0", "--analyst", "t",
                        "--recording", str(recording)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "0 bytes" in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert sorted(x.name for x in folder.iterdir()) == ["session.sqlite"]


def test_read_only_openers_create_nothing_in_a_healthy_session(tmp_path, recording):
    a = healthy(tmp_path / "a", recording)
    b = healthy(tmp_path / "b", recording, n=12)
    before = {f: snapshot(f) for f in (a, b)}
    p = subprocess.run([sys.executable, "-m", "geoloc.cli", "campaign", "merge", str(a), str(b), "--out",
                        str(tmp_path / "camp")], capture_output=True, text=True, timeout=120)
    assert p.returncode in (0, 2), p.stderr  # (the two copies of one drive are refused: that is a test of its own)
    p = subprocess.run([sys.executable, "-m", "geoloc.cli", "export-estimates", "--session", str(a), "--out",
                        str(tmp_path / "est")], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    p = subprocess.run([sys.executable, "-m", "geoloc.cli", "backup", "--session", str(b), "--out",
                        str(tmp_path / "b.zip")], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    for f in (a, b):
        assert snapshot(f) == before[f], sorted(snapshot(f))  # no -wal, no -shm: opened immutable
