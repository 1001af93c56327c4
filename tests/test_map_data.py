"""The app's map data provider (annotator.map_data), the browser exports (annotator.exports) and the CLI on a
session folder made by the app; no browser. The tiny synthetic recording has CPOS truth and an NVDB cache in which
sign S1 is registered 3 m along the road from where it stands."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import threading
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from annotator.map_data import SessionMapData
from annotator.state import Clients, ClientState
from annotator.testing import make_recording
from geoloc import geodesy

CAM = "C3_tricam120"
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return make_recording(tmp_path_factory.mktemp("rec") / "recording", n_frames=30)


class FakeTab:
    """What the provider needs of a ClientSession: its state and select()."""

    def __init__(self, client_id: int, analyst: str = "kari"):
        self.state = ClientState(client_id, camera=CAM, analyst=analyst)
        self.selected: list[tuple[int, bool]] = []

    def select(self, object_id, jump=False):
        self.selected.append((object_id, jump))
        self.state.selected = object_id


@pytest.fixture
def world(recording, tmp_path):
    from annotator.app import open_workspace

    ws, lock = open_workspace(tmp_path / "session", recording, say=lambda m: None, simulate_missing_demo=False)
    clients = Clients()
    tabs = [FakeTab(0), FakeTab(1, "ola")]
    for t in tabs:
        clients.add(t.state.client_id, t)
    md = SessionMapData(ws, clients)
    yield ws, md, tabs
    ws.flow.session.close()
    lock.release()


def click_truth(ws, tab, recording, object_id, n=2, new=True):
    c = pd.read_csv(recording / "clicks_truth.csv")
    c = c[(c["object_id"] == object_id) & (c["distance_m"] > 6)].sort_values("distance_m")
    st = tab.state
    if new:
        st.selected = None
        st.new_kind = "marker" if object_id.startswith("M") else "sign"
    for _, r in c.iloc[:: max(1, len(c) // n)].head(n).iterrows():
        st.frame = int(r["frame"])
        res = ws.click(st, float(r["u"]), float(r["v"]))
        assert res.ok, res.message
    return st.selected


def test_layers_show_track_truth_nvdb_estimates_matches_and_vehicle(world, recording):
    ws, md, (a, b) = world
    ids = {k: click_truth(ws, a, recording, k) for k in ("S1", "M1", "S2", "S3")}
    layers = md.layers("0")
    n = {k: len(v["features"]) for k, v in layers.items()}
    assert n["track"] == 1 and len(layers["track"]["features"][0]["geometry"]["coordinates"]) >= 2
    assert n["truth"] == 4 and n["nvdb"] == 3 and n["estimates"] == 4
    assert n["vehicle"] == 2  # the vehicle and its camera's view wedge
    est = {f["properties"]["object_id"]: f for f in layers["estimates"]["features"]}
    assert set(est) == set(ids.values())
    p = est[ids["S1"]]["properties"]
    assert p["kind"] == "sign" and p["n_obs"] == 2 and p["review_status"] == "draft" and 0 < p["sigma_m"] < 1
    assert p["error_m"] < 0.3  # against CPOS truth
    assert abs(p["nvdb_offset_m"] - 3.0) < 0.4  # S1 is 3 m off in NVDB
    assert est[ids["M1"]]["properties"]["nvdb_offset_m"] is None  # markers are not matched to NVDB signs
    lines = {f["properties"]["object_id"]: f["properties"]["offset_m"] for f in layers["matches"]["features"]}
    assert set(lines) == {ids["S1"], ids["S2"], ids["S3"]} and abs(lines[ids["S1"]] - 3.0) < 0.4
    assert md.offsets()[ids["S1"]] == pytest.approx(lines[ids["S1"]], abs=1e-3)
    # every number is finite JSON (the map server refuses NaN)
    from geoloc.export import geojson_bytes

    for fc in layers.values():
        geojson_bytes(fc)


def test_vehicle_is_per_client_and_at_its_frame(world):
    ws, md, (a, b) = world
    a.state.frame, b.state.frame = 2, 25
    va = next(f for f in md.layers("0")["vehicle"]["features"] if f["id"] == "vehicle")
    vb = next(f for f in md.layers("1")["vehicle"]["features"] if f["id"] == "vehicle")
    assert va["properties"]["frame"] == 2 and vb["properties"]["frame"] == 25
    # b is further along the (straight, 8 m/s, 10 fps) drive: 23 frames = 18.4 m
    (lo1, la1), (lo2, la2) = va["geometry"]["coordinates"], vb["geometry"]["coordinates"]
    assert geodesy.geodesic_distance_m(la1, lo1, la2, lo2) == pytest.approx(18.4, abs=0.3)
    wedge = next(f for f in md.layers("0")["vehicle"]["features"] if f["id"] == "fov")
    ring = wedge["geometry"]["coordinates"][0]
    assert ring[0] == ring[-1] and len(ring) > 10
    assert md.layers(None)["vehicle"]["features"] == []  # a page without a client has no vehicle
    assert md.layers("77")["vehicle"]["features"] == []


def test_version_bumps_on_commits_and_on_frame_camera_selection_changes(world, recording):
    ws, md, (a, b) = world
    v0 = md.version()
    assert md.version() == v0  # stable while nothing changes
    oid = click_truth(ws, a, recording, "S2", n=1)
    v1 = md.version()
    assert v1 > v0
    b.state.frame = 10
    v2 = md.version()
    assert v2 > v1
    a.state.selected = None
    v3 = md.version()
    assert v3 > v2
    ws.flow.session.set_review("kari", oid, "confirmed")  # a committed review change
    assert md.version() > v3
    layers = md.layers("0")
    assert layers["estimates"]["features"][0]["properties"]["review_status"] == "confirmed"


def test_selected_object_is_marked_for_its_analyst_only(world, recording):
    ws, md, (a, b) = world
    s1 = click_truth(ws, a, recording, "S1")
    click_truth(ws, a, recording, "S2")
    a.state.selected = s1
    b.state.selected = None

    def sel(cid):
        return [f["properties"]["object_id"] for f in md.layers(cid)["estimates"]["features"]
                if f["properties"]["selected"]]

    assert sel("0") == [s1] and sel("1") == []


def test_map_click_selects_in_that_analysts_app(world, recording):
    ws, md, (a, b) = world
    oid = click_truth(ws, a, recording, "S3")
    md.on_map_select("1", oid)
    assert b.selected == [(oid, True)] and a.selected == []
    md.on_map_select("1", str(oid))  # the page may send the id as text
    assert b.selected[-1] == (oid, True)
    for bad in [("9", oid), (None, oid), ("1", "x"), ("1", None)]:
        md.on_map_select(*bad)
    assert len(b.selected) == 2


def test_rejected_signs_are_not_matched_and_shared_part_is_cached(world, recording):
    ws, md, (a, b) = world
    s1 = click_truth(ws, a, recording, "S1")
    snap = md.snapshot()
    assert md.snapshot() is snap  # nothing changed: nothing recomputed
    a.state.frame += 1  # a frame change does not touch the shared part either
    assert md.snapshot() is snap
    ws.flow.session.set_review("kari", s1, "rejected", "not a sign")
    assert md.snapshot() is not snap
    assert s1 not in md.offsets()
    assert md.layers("0")["matches"]["features"] == []


def test_layers_are_thread_safe_while_analysts_click(world, recording):
    ws, md, (a, b) = world
    errors = []
    stop = threading.Event()

    def poll():
        while not stop.is_set():
            try:
                md.version()
                md.layers("0")
                md.layers("1")
            except Exception as exc:  # noqa: BLE001 - any failure is the finding
                errors.append(exc)

    threads = [threading.Thread(target=poll) for _ in range(3)]
    for t in threads:
        t.start()
    try:
        for k in ("S1", "M1", "S2", "S3"):
            click_truth(ws, a, recording, k, n=3)
            b.state.frame = (b.state.frame + 7) % 30
    finally:
        stop.set()
        for t in threads:
            t.join()
    assert not errors, errors
    assert len(md.layers("0")["estimates"]["features"]) == 4


# --------------------------------------------------------------------------------------------------- exports


def test_exports_from_the_browser_parse(world, recording, tmp_path):
    from annotator.exports import Exports
    from geoloc.export import verify_backup

    ws, md, (a, b) = world
    ids = {k: click_truth(ws, a, recording, k) for k in ("S1", "M1", "S2", "S3")}
    ws.flow.session.set_review("kari", ids["S1"], "confirmed")
    ex = Exports(ws, md.clients)
    name, data, ctype = ex.estimates_geojson("0")
    fc = json.loads(data)
    assert name.endswith(".geojson") and ctype == "application/geo+json"
    assert fc["type"] == "FeatureCollection" and "crs" not in fc and len(fc["features"]) == 4
    props = {f["properties"]["object_id"]: f["properties"] for f in fc["features"]}
    assert props[ids["S1"]]["review_status"] == "confirmed" and props[ids["S1"]]["error_m"] < 0.3
    assert abs(props[ids["S1"]]["nvdb_offset_m"] - 3.0) < 0.4
    name, data, _ = ex.estimates_csv("0")
    csv = pd.read_csv(io.BytesIO(data))
    assert len(csv) == 4 and {"lat", "lon", "e_utm33", "n_utm33", "error_m", "nvdb_offset_m"} <= set(csv.columns)
    e, n = geodesy.utm33_from_latlon(csv["lat"].to_numpy(), csv["lon"].to_numpy())
    assert np.allclose(e, csv["e_utm33"], atol=0.01) and np.allclose(n, csv["n_utm33"], atol=0.01)

    name, data, ctype = ex.report("0")
    assert name.endswith(".zip") and ctype == "application/zip"
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        names = {Path(n).name: n for n in z.namelist()}
        assert {"nvdb_corrections.geojson", "nvdb_review.csv", "missing_in_nvdb.geojson", "not_seen.csv",
                "README.txt", "error_vs_distance.png", "error_vs_speed.png"} <= set(names)
        corr = json.loads(z.read(names["nvdb_corrections.geojson"]))
        review = pd.read_csv(io.BytesIO(z.read(names["nvdb_review.csv"])))
        assert z.read(names["error_vs_distance.png"])[:8] == b"\x89PNG\r\n\x1a\n"
    assert corr["crs"]["properties"]["name"].endswith("25833")
    # only the confirmed S1 (3 m off) is corrected; S2 and S3 are matched but not confirmed
    assert len(corr["features"]) == 1 and corr["features"][0]["properties"]["operation"] == "CORRECT"
    assert "kari" in corr["features"][0]["properties"]["comment"]
    assert (review["status"].astype(str) != "").all() and len(review) >= 3

    name, data, _ = ex.backup("0")
    out = tmp_path / name
    out.write_bytes(data)
    manifest = verify_backup(out)
    assert manifest["tables"]["objects"] == 4 and manifest["tables"]["observations"] == 8

    # every export is in the audit log, under the analyst of the tab
    audit = ws.flow.session.audit_log()
    ev = audit[audit["what"].str.startswith("export.")]
    assert list(ev["what"]) == ["export.estimates", "export.estimates", "export.report", "export.backup"]
    assert set(ev["analyst"]) == {"kari"}


def test_report_needs_a_name(world):
    from annotator.exports import Exports
    from geoloc.errors import InputError

    ws, md, (a, b) = world
    b.state.analyst = ""
    with pytest.raises(InputError, match="name"):
        Exports(ws, md.clients).report("1")


# ------------------------------------------------------------------------------- the CLI on an app session


def geoloc_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "geoloc.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=120)


def test_cli_report_export_and_backup_on_a_session_made_by_the_app(recording, tmp_path):
    """`geoloc report / export-estimates / backup --session` read a session folder the running app wrote."""
    from annotator.app import start

    session = tmp_path / "session"
    app = start(session, recording, port=0, say=lambda m: None, ask_name=False)
    try:
        tab = FakeTab(5)
        ids = {k: click_truth(app.ws, tab, recording, k) for k in ("S1", "M1", "S2")}
        app.ws.flow.session.set_review("kari", ids["S1"], "confirmed")
        # while the app runs (WAL: readers do not wait for it)
        r = geoloc_cli("backup", "--session", str(session), "--out", str(tmp_path / "backup.zip"))
        assert r.returncode == 0, r.stderr
    finally:
        app.stop()
    r = geoloc_cli("report", "--session", str(session), "--out", str(tmp_path / "report"), "--analyst", "kari")
    assert r.returncode == 0, r.stderr
    corr = json.loads((tmp_path / "report" / "nvdb_corrections.geojson").read_text())
    assert len(corr["features"]) == 1  # the confirmed S1
    assert "camera view not checked" not in r.stderr  # the session knows its recording
    r = geoloc_cli("export-estimates", "--session", str(session), "--out", str(tmp_path / "est"),
                   "--truth", str(recording / "truth.csv"))
    assert r.returncode == 0, r.stderr
    fc = json.loads((tmp_path / "est" / "estimates.geojson").read_text())
    assert len(fc["features"]) == 3
    csv = pd.read_csv(tmp_path / "est" / "estimates.csv")
    assert {"lat", "lon", "e_utm33", "n_utm33"} <= set(csv.columns) and len(csv) == 3
    from geoloc.export import verify_backup

    assert verify_backup(tmp_path / "backup.zip")["tables"]["observations"] == 6


def test_the_cli_and_the_app_write_byte_identical_reports(world, recording, tmp_path):
    """One session, one report: `geoloc report --session` writes exactly the files of the app's download (same
    capture date from the track, same camera-view check, same plots)."""
    from annotator.exports import Exports

    ws, md, (a, b) = world
    ids = {k: click_truth(ws, a, recording, k) for k in ("S1", "M1", "S2", "S3")}
    ws.flow.session.set_review("kari", ids["S1"], "confirmed")
    _, data, _ = Exports(ws, md.clients).report("0")
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        app_files = {Path(n).name: z.read(n) for n in z.namelist()}
    r = geoloc_cli("report", "--session", str(ws.flow.session_dir), "--out", str(tmp_path / "cli"), "--analyst", "kari")
    assert r.returncode == 0, r.stderr
    cli_files = {p.name: p.read_bytes() for p in (tmp_path / "cli").iterdir()}
    assert set(app_files) == set(cli_files)
    assert {"nvdb_corrections.geojson", "nvdb_review.csv", "error_vs_distance.png"} <= set(cli_files)
    assert [n for n in sorted(app_files) if app_files[n] != cli_files[n]] == []


def test_tiles_option_and_the_map_server_beside_the_app(recording, tmp_path):
    import urllib.request

    from annotator.app import build_parser, start
    from geoloc.errors import InputError

    with pytest.raises(InputError, match="z"):
        start(tmp_path / "s1", recording, port=0, say=lambda m: None, tiles_url="https://tiles.example.org/a.png")
    # the failed start released the session: it opens again
    url = "https://cache.kartverket.no/v1/wmts/1.0.0/topo/default/webmercator/{z}/{y}/{x}.png"
    app = start(tmp_path / "s1", recording, port=0, say=lambda m: None, tiles_url=url,
                tiles_attribution="© Kartverket")
    try:
        srv = app.features.server
        assert srv.bound_host == "127.0.0.1" and srv.port != app.server.get_port()
        with urllib.request.urlopen(srv.map_url(), timeout=5) as r:
            page = r.read().decode()
            csp = r.headers["Content-Security-Policy"]
        assert "cache.kartverket.no" in page and "Kartverket" in page and "https://cache.kartverket.no" in csp
    finally:
        app.stop()
    a = build_parser().parse_args(["s", "--tiles", url, "--tiles-attribution", "© Kartverket", "--map-port", "9"])
    assert (a.tiles, a.tiles_attribution, a.map_port) == (url, "© Kartverket", 9)
