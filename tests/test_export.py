"""Estimates GeoJSON (RFC 7946) and CSV, the consistent SQLite backup with its manifest, track simplification, and
the `export-estimates` / `backup` commands."""

from __future__ import annotations

import argparse
import io
import json
import math
import sqlite3
import threading
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from waiting import wait_until

from geoloc import export, geodesy
from geoloc.errors import InputError

LAT0, LON0 = 63.4184, 10.4028


def fused_table(n=5):
    rng = np.random.default_rng(0)
    lat = LAT0 + rng.uniform(0, 0.001, n)
    lon = LON0 + rng.uniform(0, 0.002, n)
    e, nn = geodesy.utm33_from_latlon(lat, lon)
    return pd.DataFrame({
        "object_id": np.arange(1, n + 1), "kind": ["sign"] * (n - 1) + ["marker"],
        "sign_code": ["362.50", "202", "<script>alert(1)</script>", "=HYPERLINK(\"x\")", ""][:n],
        "lat": lat, "lon": lon, "e_utm33": e, "n_utm33": nn, "sigma_m": rng.uniform(0.1, 0.3, n),
        "n_obs": rng.integers(1, 6, n), "review_status": ["draft", "confirmed", "rejected", "needs_review",
                                                          "draft"][:n],
        "error_m": [0.1, np.nan, 0.3, 0.05, 0.2][:n], "note": ["", "-5 m off", "+ check", "@me", "ok"][:n],
    })


# ---------------------------------------------------------------------------------------------------- GeoJSON


def test_estimates_geojson_is_rfc7946():
    df = fused_table()
    fc = export.estimates_geojson(df)
    text = export.geojson_bytes(fc)
    back = json.loads(text)  # strict JSON: no NaN
    assert back["type"] == "FeatureCollection" and "crs" not in back
    assert len(back["features"]) == 5
    for f, (_, row) in zip(back["features"], df.iterrows(), strict=True):
        assert f["type"] == "Feature" and f["id"] == row["object_id"]
        lon, lat = f["geometry"]["coordinates"]
        assert f["geometry"]["type"] == "Point"
        assert lon == pytest.approx(row["lon"], abs=1e-9) and lat == pytest.approx(row["lat"], abs=1e-9)
        p = f["properties"]
        for k in ("object_id", "kind", "sign_code", "n_obs", "sigma_m", "review_status", "e_utm33", "n_utm33",
                  "error_m"):
            assert k in p
        assert p["e_utm33"] == pytest.approx(row["e_utm33"], abs=1e-3)
        for v in p.values():
            assert v is None or isinstance(v, (str, int, bool)) or math.isfinite(v)
    assert back["features"][1]["properties"]["error_m"] is None  # NaN -> null
    assert back["features"][2]["properties"]["sign_code"] == "<script>alert(1)</script>"  # data, not markup
    assert b"NaN" not in text and b"Infinity" not in text


def test_geojson_from_utm_only_and_unlocated_rows():
    df = fused_table(3)[["object_id", "e_utm33", "n_utm33", "sigma_m"]].copy()
    df.loc[1, ["e_utm33", "n_utm33"]] = np.nan
    fc = export.estimates_geojson(df)
    assert [f["id"] for f in fc["features"]] == [1, 3]
    lat, lon = geodesy.latlon_from_utm33(df["e_utm33"][0], df["n_utm33"][0])
    assert fc["features"][0]["geometry"]["coordinates"] == pytest.approx([lon, lat], abs=1e-9)
    with pytest.raises(InputError):
        export.estimates_geojson(pd.DataFrame({"object_id": [1], "x": [2]}))
    with pytest.raises(InputError):
        export.estimates_geojson(pd.DataFrame({"lat": [1.0], "lon": [2.0]}))
    with pytest.raises(ValueError):
        export.geojson_bytes({"x": math.nan})


def test_estimates_csv_has_both_crs_and_neutralises_formulas():
    df = fused_table().drop(columns=["e_utm33", "n_utm33"])
    data = export.estimates_csv(df)
    back = pd.read_csv(pd.io.common.BytesIO(data), keep_default_na=False, dtype=str)
    assert list(back.columns[:11]) == ["object_id", "kind", "sign_code", "review_status", "lat", "lon", "e_utm33",
                                       "n_utm33", "sigma_m", "n_obs", "error_m"]
    e, n = geodesy.utm33_from_latlon(df["lat"].to_numpy(), df["lon"].to_numpy())
    assert back["e_utm33"].astype(float).to_numpy() == pytest.approx(e, abs=1e-3)
    assert back["n_utm33"].astype(float).to_numpy() == pytest.approx(n, abs=1e-3)
    assert back["lat"].astype(float).to_numpy() == pytest.approx(df["lat"].to_numpy(), abs=1e-9)
    assert back["error_m"][1] == ""
    assert back["sign_code"][3] == "'=HYPERLINK(\"x\")"
    assert list(back["note"]) == ["", "'-5 m off", "'+ check", "'@me", "ok"]
    assert back["sign_code"][0] == "362.50"
    assert data.decode("utf-8").endswith("\n") and "\r" not in data.decode("utf-8")


def test_writes_are_atomic_and_complete(tmp_path):
    df = fused_table()
    paths = export.export_estimates(df, tmp_path / "out", "session1")
    assert [p.name for p in paths] == ["session1.geojson", "session1.csv"]
    assert json.loads(paths[0].read_bytes()) == export.estimates_geojson(df)
    assert paths[1].read_bytes() == export.estimates_csv(df)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["session1.csv", "session1.geojson"]
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError):
        export.export_estimates(df, tmp_path / "file")


def test_written_files_get_the_mode_open_gives_and_zips_store_0644(tmp_path):
    """A new file gets 0666 less the umask, as `open()` gives (its temporary file's 0600 made every report and CSV
    unreadable to anyone else); a replaced file keeps its mode; a file in one of our zips is 0644."""
    import os
    import stat

    from geoloc.io import atomic_write_bytes, zip_write

    old = os.umask(0o027)
    try:
        p = atomic_write_bytes(tmp_path / "a.csv", b"x")
    finally:
        os.umask(old)
    assert stat.S_IMODE(p.stat().st_mode) == 0o640
    p.chmod(0o604)
    atomic_write_bytes(p, b"y")
    assert stat.S_IMODE(p.stat().st_mode) == 0o604 and p.read_bytes() == b"y"
    p.chmod(0o600)
    with zipfile.ZipFile(tmp_path / "z.zip", "w", zipfile.ZIP_DEFLATED) as z:
        zip_write(z, p, "dir/a.csv")
    with zipfile.ZipFile(tmp_path / "z.zip") as z:
        (info,) = z.infolist()
        assert info.external_attr >> 16 == stat.S_IFREG | 0o644 and z.read("dir/a.csv") == b"y"
        assert info.compress_type == zipfile.ZIP_DEFLATED
    data, _ = export.backup_zip_bytes(make_session(tmp_path / "s"))
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        assert {i.external_attr >> 16 for i in z.infolist()} == {stat.S_IFREG | 0o644}


# ----------------------------------------------------------------------------------------------------- backup


def make_session(folder: Path, wal=True) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    db = folder / "session.sqlite"
    con = sqlite3.connect(db)
    if wal:
        con.execute("PRAGMA journal_mode=WAL")
    con.executescript("""
        CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
        INSERT INTO meta VALUES ('schema_version', '2');
        CREATE TABLE observations (id INTEGER PRIMARY KEY, object_id INTEGER, u REAL, v REAL, pad TEXT);
        CREATE TABLE audit (id INTEGER PRIMARY KEY, observation_id INTEGER, what TEXT);
        CREATE TABLE counter (n INTEGER);
        INSERT INTO counter VALUES (0);
        PRAGMA user_version = 2;
    """)
    con.commit()
    con.close()
    (folder / "session.json").write_text(json.dumps({"recording": "../recordings/demo"}))
    return db


def check_snapshot(db_path: Path) -> int:
    """The invariant every committed transaction keeps: one audit row per observation, counter = rows."""
    con = sqlite3.connect(db_path)
    try:
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        n_obs = con.execute("SELECT COUNT(*) FROM observations").fetchone()[0]
        n_audit = con.execute("SELECT COUNT(*) FROM audit").fetchone()[0]
        counter = con.execute("SELECT n FROM counter").fetchone()[0]
        assert n_obs == n_audit == counter
        assert con.execute("PRAGMA journal_mode").fetchone()[0] == "delete"  # a self-contained file
        return n_obs
    finally:
        con.close()


def test_backup_is_consistent_under_concurrent_writes(tmp_path):
    session = tmp_path / "s1"
    db = make_session(session)
    stop = threading.Event()
    written = [0]
    errors = []

    def writer():
        con = sqlite3.connect(db, timeout=30, isolation_level=None)
        try:
            i = 0
            while not stop.is_set():
                con.execute("BEGIN IMMEDIATE")
                for _ in range(20):  # a multi-row transaction: a torn copy would break the invariant
                    i += 1
                    cur = con.execute("INSERT INTO observations (object_id, u, v, pad) VALUES (?, ?, ?, ?)",
                                      (i % 17, i * 0.5, i * 0.25, "x" * 300))
                    con.execute("INSERT INTO audit (observation_id, what) VALUES (?, 'add')", (cur.lastrowid,))
                    con.execute("UPDATE counter SET n = n + 1")
                con.execute("COMMIT")
                written[0] = i
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)
        finally:
            con.close()

    t = threading.Thread(target=writer, daemon=True)
    t.start()
    try:
        seen = []
        wait_until(lambda: written[0] >= 200 or errors, "the writer's first 200 rows")
        for k in range(6):
            out = tmp_path / f"backup{k}.zip"
            path, manifest = export.backup_session(session, out)
            assert path == out and out.is_file()
            assert export.verify_backup(out) == manifest
            with zipfile.ZipFile(out) as z:
                assert sorted(z.namelist()) == ["manifest.json", "session.json", "session.sqlite"]
                (tmp_path / f"x{k}").mkdir()
                z.extractall(tmp_path / f"x{k}")
            n = check_snapshot(tmp_path / f"x{k}" / "session.sqlite")
            assert n % 20 == 0  # whole transactions only
            assert manifest["tables"]["observations"] == n
            seen.append(n)
            # the next copy must see more rows: let the writer commit at least one more transaction first
            wait_until(lambda n=n: written[0] > n or errors, f"the writer to commit past {n} rows")
    finally:
        stop.set()
        t.join(10)
    assert not errors
    assert seen == sorted(seen) and seen[-1] > seen[0]  # the writer kept going while we copied
    assert written[0] > seen[-1] or written[0] == seen[-1]


def test_manifest_contents_and_folder_output(tmp_path):
    session = tmp_path / "s2"
    db = make_session(session, wal=False)
    out, manifest = export.backup_session(db, tmp_path / "bk")  # the sqlite path works too; a folder out
    assert out.is_dir()
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "session.json", "session.sqlite"]
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk == manifest
    from geoloc import __version__

    assert manifest["format"] == "geoloc-session-backup" and manifest["format_version"] == 1
    assert manifest["geoloc_version"] == __version__
    assert manifest["schema_version"] == 2 and manifest["sqlite_user_version"] == 2
    assert manifest["integrity_check"] == "ok"
    assert manifest["source"] == {"session": "s2", "database": "session.sqlite"}
    assert manifest["created"].endswith("Z")
    names = [f["name"] for f in manifest["files"]]
    assert names == ["session.sqlite", "session.json"]
    for f in manifest["files"]:
        assert len(f["sha256"]) == 64 and f["size"] == (out / f["name"]).stat().st_size
    assert export.verify_backup(out) == manifest
    # tampering is caught
    (out / "session.json").write_text("{}")
    with pytest.raises(InputError):
        export.verify_backup(out)
    # no clobbering of a folder with contents; missing sessions are one clear error
    with pytest.raises(InputError):
        export.backup_session(session, out)
    with pytest.raises(InputError):
        export.backup_session(tmp_path / "nope", tmp_path / "b.zip")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "session.sqlite").write_bytes(b"not a database at all" * 100)
    with pytest.raises(InputError):
        export.backup_session(tmp_path / "bad", tmp_path / "bad.zip")
    assert not (tmp_path / "bad.zip").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".backup-")]


def test_backup_bytes_for_download(tmp_path):
    session = tmp_path / "demo"
    make_session(session)
    data, manifest = export.backup_zip_bytes(session)
    (tmp_path / "d.zip").write_bytes(data)
    assert export.verify_backup(tmp_path / "d.zip") == manifest
    name = export.backup_filename(session)
    assert name.startswith("demo-backup-") and name.endswith("Z.zip")


# ------------------------------------------------------------------------------------------ track simplification


def _max_deviation_m(e, n, ek, nk):
    """Largest distance of the original points from the simplified polyline (metres)."""
    best = np.full(e.size, np.inf)
    for i in range(ek.size - 1):
        dx, dy = ek[i + 1] - ek[i], nk[i + 1] - nk[i]
        seg2 = dx * dx + dy * dy
        t = np.clip(((e - ek[i]) * dx + (n - nk[i]) * dy) / seg2, 0, 1) if seg2 > 0 else np.zeros(e.size)
        d = np.hypot(e - ek[i] - t * dx, n - nk[i] - t * dy)
        best = np.minimum(best, d)
    return best.max()


def test_simplify_track_keeps_within_tolerance():
    t = np.arange(0, 1800, 0.1)  # 30 min at 10 Hz
    hdg = np.radians(30 + 50 * np.sin(t / 60) + 15 * np.sin(t / 9))
    e = np.concatenate([[0], np.cumsum(1.2 * np.sin(hdg[:-1]))])
    n = np.concatenate([[0], np.cumsum(1.2 * np.cos(hdg[:-1]))])
    lat, lon = geodesy.latlon_from_enu(LAT0, LON0, e, n)
    parts = export.simplify_track(lat, lon, tolerance_m=0.5)
    assert len(parts) == 1
    la, lo = parts[0]
    assert la[0] == lat[0] and la[-1] == lat[-1]
    assert la.size < lat.size / 4
    ue, un = geodesy.utm33_from_latlon(lat, lon)
    ke, kn = geodesy.utm33_from_latlon(la, lo)
    assert _max_deviation_m(ue[::7], un[::7], ke, kn) <= 0.5 + 1e-6


def test_simplify_track_splits_at_gaps():
    lat = np.array([LAT0, LAT0 + 1e-5, np.nan, LAT0 + 3e-5, LAT0 + 4e-5, LAT0 + 0.01, LAT0 + 0.01001])
    lon = np.full(lat.size, LON0)
    parts = export.simplify_track(lat, lon, 0.5, break_m=200)
    assert [p[0].size for p in parts] == [2, 2, 2]
    assert export.simplify_track([np.nan], [np.nan]) == []
    assert list(export.douglas_peucker(np.array([0.0, 1.0, 2.0]), np.array([0.0, 0.0, 0.0]), 0.1)) == [0, 2]


# ---------------------------------------------------------------------------------------------------- the CLI


def run_cli(argv):
    from geoloc.cli import export as cli_export

    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command", required=True)
    cli_export.add_commands(sub)
    args = p.parse_args(argv)
    return args.func(args)


def test_cli_export_estimates_and_backup(tmp_path, capsys):
    df = fused_table()
    df["mean_range_m"] = [8.0, 12.0, 15.0, 20.0, 25.0]
    fused = tmp_path / "fused.csv"
    df.drop(columns=["lat", "lon"]).to_csv(fused, index=False)
    truth = tmp_path / "truth.csv"
    pd.DataFrame({"object_id": df["object_id"], "lat": df["lat"] + 1e-6, "lon": df["lon"]}).to_csv(truth,
                                                                                                  index=False)
    assert run_cli(["export-estimates", "--estimates", str(fused), "--out", str(tmp_path / "out"),
                    "--truth", str(truth)]) == 0
    out = tmp_path / "out"
    assert sorted(p.name for p in out.iterdir()) == ["estimates.csv", "estimates.geojson",
                                                     "estimates_error_vs_distance.png"]
    fc = json.loads((out / "estimates.geojson").read_text())
    assert len(fc["features"]) == 5
    assert fc["features"][0]["properties"]["error_m"] == pytest.approx(0.111, abs=0.002)  # 1e-6 deg of latitude
    assert (out / "estimates_error_vs_distance.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "5 objects (5 with a position)" in capsys.readouterr().err

    session = tmp_path / "sess"
    make_session(session)
    assert run_cli(["backup", "--session", str(session), "--out", str(tmp_path / "b.zip")]) == 0
    export.verify_backup(tmp_path / "b.zip")
    with pytest.raises(InputError):
        run_cli(["backup", "--session", str(tmp_path / "none"), "--out", str(tmp_path / "c.zip")])
    with pytest.raises(InputError):
        run_cli(["export-estimates", "--out", str(tmp_path / "o2")])
    with pytest.raises(InputError):
        run_cli(["export-estimates", "--estimates", str(fused), "--out", str(tmp_path / "o3"), "--name", "../x"])
