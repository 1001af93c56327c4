"""The `geoloc` commands that take `--session` on a session kept in PostgreSQL (`--db`): the same outputs as from
session.sqlite, one-line errors (exit 2) for a bad URL, an unreachable server and `backup --db`."""

from __future__ import annotations

import pandas as pd
import pytest
from test_annotator import base_pixel

from annotator.testing import make_recording
from geoloc.cli import main
from geoloc.session import write_config
from geoloc.workflow import open_workflow


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return make_recording(tmp_path_factory.mktemp("rec") / "recording", n_frames=30)


@pytest.fixture
def session(recording, tmp_path, pg_url):
    """A session folder whose store is `pg_url`, with two clicks on sign S1 (through the workflow, as the app)."""
    folder = tmp_path / "session"
    write_config(folder, recording, {"mode": "precise", "latency_ms": 0.0})
    flow = open_workflow(folder, db=pg_url)
    try:
        cam = next(iter(flow.cameras))
        frame, u, v = base_pixel(recording, "S1")
        r = flow.add_click("kari", cam, frame, u, v)
        assert r.ok, r.message
        oid = r.change.object_id
        frame2, u2, v2 = base_pixel(recording, "S1", frame + 3)
        assert flow.add_click("kari", cam, frame2, u2, v2, object_id=oid).ok
    finally:
        flow.close()
    return folder, pg_url


def test_export_estimates_and_report_read_the_postgresql_store(session, tmp_path, capsys, recording):
    folder, url = session
    assert main(["export-estimates", "--session", str(folder), "--db", url, "--out", str(tmp_path / "exp")]) == 0
    df = pd.read_csv(tmp_path / "exp" / "estimates.csv")
    assert len(df) == 1 and int(df["n_obs"].iloc[0]) == 2 and df["lat"].notna().all()
    assert not (folder / "session.sqlite").exists()  # the folder holds only session.json
    code = main(["report", "--session", str(folder), "--db", url, "--out", str(tmp_path / "rep"),
                 "--include-unreviewed"])
    assert code == 0, capsys.readouterr().err
    assert (tmp_path / "rep" / "nvdb_corrections.geojson").is_file()


def test_bad_db_urls_and_backup_are_one_line_errors(session, tmp_path, capsys, pg_cluster):
    folder, _url = session
    for argv, says in (
            (["export-estimates", "--session", folder, "--db", "session.sqlite", "--out", tmp_path / "a"],
             "postgresql://"),
            (["export-estimates", "--session", folder, "--db", pg_cluster.url("no_such_db"), "--out", tmp_path / "b"],
             "cannot connect to the session database"),
            (["backup", "--session", folder, "--db", _url, "--out", tmp_path / "c.zip"], "pg_dump")):
        assert main([str(a) for a in argv]) == 2
        err = capsys.readouterr().err
        assert says in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def test_nvdb_worklist_reads_the_postgresql_store(session, tmp_path, capsys):
    folder, url = session
    flow = open_workflow(folder, db=url)
    try:
        flow.mark_nvdb("kari", "1002", "skipped")
    finally:
        flow.close()
    out = tmp_path / "wl.csv"
    assert main(["nvdb", "worklist", "--session", str(folder), "--db", url, "--out", str(out)]) == 0
    assert "1 skipped" in capsys.readouterr().err
    wl = pd.read_csv(out, dtype={"nvdb_id": str}, keep_default_na=False)
    assert dict(zip(wl["nvdb_id"], wl["status"], strict=True))["1002"] == "skipped"
