"""The map side server: only its own routes, path traversal -> 404, host binding, the API, downloads, no CDN,
escaping, and the GeoJSON layers it serves."""

from __future__ import annotations

import copy
import hashlib
import http.client
import json
import math
import re
import socket
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from map_demo import demo_layers

from annotator import map_page
from annotator.map_server import InMemoryMapData, MapServer, content_disposition
from annotator.static_assets import load_assets, static_dir
from geoloc.errors import InputError

ROOT = Path(__file__).resolve().parents[1]



@pytest.fixture()
def data():
    return InMemoryMapData(demo_layers(n_objects=8, duration_s=60.0))


@pytest.fixture()
def server(data):
    srv = MapServer(data, host="127.0.0.1", port=0).start()
    srv.register_download("estimates.csv", lambda: ("estimates.csv", b"object_id\n1\n", "text/csv"))
    yield srv
    srv.stop()


def request(srv, method, path, body=None, headers=None, host=None):
    """Send `path` exactly as given (no normalisation, no encoding) and return (status, headers, body)."""
    conn = http.client.HTTPConnection(host or srv.bound_host, srv.port, timeout=10)
    try:
        conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        hdrs = {"Host": f"127.0.0.1:{srv.port}"}
        hdrs.update(headers or {})
        if body is not None:
            hdrs["Content-Length"] = str(len(body))
        for k, v in hdrs.items():
            conn.putheader(k, v)
        conn.endheaders(body)
        r = conn.getresponse()
        return r.status, dict(r.getheaders()), r.read()
    finally:
        conn.close()


def get(srv, path, **kw):
    return request(srv, "GET", path, **kw)


def tok(srv, client_id) -> str:
    """The `?client=` token the app's side panel puts in this tab's URLs."""
    return srv.client_token(client_id)


def post_json(srv, obj, headers=None):
    h = {"Content-Type": "application/json"}
    h.update(headers or {})
    return request(srv, "POST", "/api/select", json.dumps(obj).encode(), h)


# ----------------------------------------------------------------------------------------------------- routes

TRAVERSALS = [
    "/static/../pyproject.toml",
    "/static/leaflet/../../pyproject.toml",
    "/static/leaflet/../leaflet/leaflet.js",
    "/static/./leaflet/leaflet.js",
    "/static/%2e%2e/pyproject.toml",
    "/static/%2E%2E/%2E%2E/pyproject.toml",
    "/static/%252e%252e/pyproject.toml",
    "/static/..%2fpyproject.toml",
    "/static/..%252fpyproject.toml",
    "/static/%2e%2e%2f%2e%2e%2fpyproject.toml",
    "/static/leaflet%2fleaflet.js",
    "/static/leaflet/..%5c..%5cpyproject.toml",
    "/static/leaflet\\..\\..\\pyproject.toml",
    "/static\\leaflet\\leaflet.js",
    "/static//etc/passwd",
    "/static/" + str(ROOT / "pyproject.toml"),
    "/static/" + str(static_dir() / "leaflet/leaflet.js"),
    "/static/%2fetc%2fpasswd",
    "/static/leaflet/leaflet.js%00",
    "/static/leaflet/leaflet.js/",
    "/static/",
    "/static",
    "/static/README.md",
    "/STATIC/leaflet/leaflet.js",
    "//etc/passwd",
    "/../../etc/passwd",
    "/..%2f..%2fetc%2fpasswd",
    "/map/../static/leaflet/leaflet.js",
    "/map/",
    "/map.html",
    "/api/../map",
    "/api",
    "/api/",
    "/api/layers",
    "/api/layers.geojson/../version",
    "/download/",
    "/download/../map",
    "/download/%2e%2e/estimates.csv",
    "/download/estimates.csv/..",
    "/download/nope",
    "/",
    "/index.html",
    "/favicon.ico",
    "/.git/config",
    "/etc/passwd",
    "http://127.0.0.1/etc/passwd",
    "*",
]


@pytest.mark.parametrize("path", TRAVERSALS)
def test_everything_else_is_404(server, path):
    status, _, body = get(server, path)
    assert status == 404, path
    assert b"[project]" not in body and b"root:" not in body and b"Leaflet" not in body


def test_the_listed_routes_exist(server):
    t = tok(server, 3)
    for path in ["/map", f"/map?client={t}", "/api/version", f"/api/version?client={t}", "/api/layers.geojson",
                 f"/api/layers.geojson?client={t}&known=", f"/download/estimates.csv?client={t}"]:
        status, _, _ = get(server, path)
        assert status == 200, path
    for key in server.assets:
        status, headers, body = get(server, "/static/" + key)
        assert status == 200, key
        assert body == (static_dir() / key).read_bytes()
        assert headers["X-Content-Type-Options"] == "nosniff"
    status, _, _ = post_json(server, {"client": t, "object_id": 1})
    assert status == 200
    assert get(server, "/api/select")[0] == 405
    assert request(server, "POST", "/map", b"{}", {"Content-Type": "application/json"})[0] == 404
    assert request(server, "PUT", "/map", b"{}")[0] in (404, 405, 501)
    assert request(server, "DELETE", "/api/select")[0] in (404, 405, 501)


def test_static_whitelist_is_the_vendored_files_and_ours():
    keys = set(load_assets())
    files = {p.relative_to(static_dir()).as_posix() for p in static_dir().rglob("*") if p.is_file()}
    assert keys == files - {"README.md"}
    assert {"leaflet/leaflet.js", "leaflet/leaflet.css", "leaflet/LICENSE", "leaflet/images/layers.png",
            "geoloc/livemap.js", "geoloc/livemap.css"} <= keys
    assert not any(k.startswith("jquery/") for k in keys)  # nothing on the page uses it, and it costs load time


def test_vendored_files_match_the_npm_packages():
    readme = (static_dir() / "README.md").read_text()
    sums = dict((name, h) for h, name in re.findall(r"^([0-9a-f]{64})  (\S+)$", readme, re.M))
    assert len(sums) == 8
    for name, h in sums.items():
        assert hashlib.sha256((static_dir() / name).read_bytes()).hexdigest() == h, name
    assert b"Leaflet 1.9.4" in (static_dir() / "leaflet/leaflet.js").read_bytes()[:200]


def test_static_symlink_outside_is_not_served(tmp_path):
    root = tmp_path / "static"
    (root / "geoloc").mkdir(parents=True)
    (root / "ok.js").write_text("1")
    secret = tmp_path / "secret.js"
    secret.write_text("secret")
    (root / "geoloc" / "leak.js").symlink_to(secret)
    (root / ".hidden.js").write_text("x")
    (root / "notes.md").write_text("x")
    assert set(load_assets(root)) == {"ok.js"}


def test_binds_only_the_given_host(data):
    srv = MapServer(data, host="127.0.0.2", port=0).start()
    try:
        assert srv.bound_host == "127.0.0.2"
        assert srv.url == f"http://127.0.0.2:{srv.port}"
        assert get(srv, "/api/version", host="127.0.0.2")[0] == 200
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", srv.port), timeout=2).close()
    finally:
        srv.stop()
    # and it let go of the port
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.2", srv._req_port or 1), timeout=0.5).close()


def test_refuses_foreign_host_header(server):
    assert get(server, "/map", headers={"Host": "evil.example:80"})[0] == 403
    assert get(server, "/api/version", headers={"Host": f"localhost:{server.port}"})[0] == 200
    assert get(server, "/api/version", headers={"Host": f"[::1]:{server.port}"})[0] == 200
    assert get(server, "/api/version", headers={"Host": ""})[0] == 403
    for bad in (f"127.0.0.1:{server.port}@evil.example", f"localhost:{server.port}/x", f"[::1]:{server.port}@x"):
        assert get(server, "/api/version", headers={"Host": bad})[0] == 403, bad


def test_host_check_follows_the_apps_loopback_rule(data):
    """The loopback decision and the Host names are annotator.origins' (the viser port's), not a second rule."""
    from annotator.origins import AllowedOrigins

    assert MapServer(data, host="localhost.localdomain").allowed_hosts == AllowedOrigins("127.0.0.1").hosts
    assert "*" in MapServer(data, host="127.evil.example").allowed_hosts  # a DNS name, not a loopback address
    srv = MapServer(data, host="127.0.0.1", port=0, allowed_hosts=["[::1]", "Proxy.Example.org"]).start()
    try:
        assert get(srv, "/api/version", headers={"Host": "proxy.example.org:443"})[0] == 200
        assert get(srv, "/api/version", headers={"Host": f"[::1]:{srv.port}"})[0] == 200
        assert get(srv, "/api/version", headers={"Host": f"localhost:{srv.port}"})[0] == 403  # not in the list
    finally:
        srv.stop()


def test_the_apps_iframe_gets_the_other_loopback_name(data):
    """The map in the app's page is another site than the app (a browser process of its own), when the server
    answers to that name; the page is the same on both names."""
    assert MapServer(data, host="127.0.0.1").frame_host == "localhost"
    assert MapServer(data, host="0.0.0.0").frame_host == "localhost"
    assert MapServer(data, host="localhost").frame_host == "127.0.0.1"
    assert MapServer(data, host="::1").frame_host == "127.0.0.1"
    assert MapServer(data, host="10.1.2.3").frame_host == "10.1.2.3"
    assert MapServer(data, host="127.0.0.1", allowed_hosts=["127.0.0.1"]).frame_host == "127.0.0.1"
    srv = MapServer(data, host="127.0.0.1", port=0).start()
    try:
        url = srv.iframe_url("7")
        assert url == f"http://localhost:{srv.port}/map?client={srv.client_token('7')}"
        page = get(srv, url.split(str(srv.port), 1)[1], headers={"Host": f"localhost:{srv.port}"})
        assert page[0] == 200 and srv.client_token("7").encode() in page[2]
    finally:
        srv.stop()


def test_page_comes_with_the_first_layers_and_a_cached_rendering(server, data):
    """The page carries /api/layers.geojson's answer (drawn before any request of its own); folium renders it
    once per first view, and each page gets its own client's token."""
    t1, t2 = tok(server, 1), tok(server, 2)
    page1 = get(server, f"/map?client={t1}")[2]
    initial = json.loads(re.search(rb'id="geoloc-initial">([^<]*)</script>', page1).group(1))
    api = json.loads(get(server, f"/api/layers.geojson?client={t1}")[2])
    assert initial["layers"] == api and initial["focus"] is None
    page2 = get(server, f"/map?client={t2}")[2]
    assert len(server._pages) == 1
    assert t2.encode() in page2 and t1.encode() not in page2 and map_page.TOKEN_SLOT.encode() not in page2
    assert map_page.INITIAL_SLOT.encode() not in page1
    server.set_focus("2", 63.43, 10.39, zoom=18)
    focus = json.loads(re.search(rb'id="geoloc-initial">([^<]*)</script>', get(server, f"/map?client={t2}")[2])
                       .group(1))["focus"]
    assert (focus["lat"], focus["lon"], focus["zoom"]) == (63.43, 10.39, 18.0)


def test_stop_is_clean_and_start_is_idempotent(data):
    srv = MapServer(data).start()
    assert srv.start() is srv
    port = srv.port
    kept = http.client.HTTPConnection("127.0.0.1", port, timeout=5)  # a browser's kept-alive connection
    kept.request("GET", "/api/version")
    assert kept.getresponse().read()
    srv.stop()
    srv.stop()
    with pytest.raises((OSError, http.client.HTTPException)):
        kept.request("GET", "/api/version")
        kept.getresponse().read()
    kept.close()
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=1).close()


# -------------------------------------------------------------------------------------------------------- API


def layers_of(server, client=None, known=""):
    q = "?" + "&".join(p for p in [f"client={tok(server, client)}" if client else "", f"known={known}"] if p)
    status, headers, body = get(server, "/api/layers.geojson" + q)
    assert status == 200
    assert headers["Content-Type"] == "application/json"
    return json.loads(body)


def test_version_changes_and_unchanged_layers_are_not_resent(server, data):
    v0 = json.loads(get(server, "/api/version")[2])["version"]
    res = layers_of(server)
    assert res["version"] == v0
    assert set(res["layers"]) == set(map_page.LAYER_KEYS)
    known = ",".join(f"{k}:{v['hash']}" for k, v in res["layers"].items())
    again = layers_of(server, known=known)
    assert all(v["data"] is None for v in again["layers"].values())
    calls = data.layer_calls
    for _ in range(5):
        get(server, "/api/version")
        layers_of(server, known=known)
    assert data.layer_calls == calls  # cached per version

    fc = res["layers"]["estimates"]["data"]
    fc["features"].append({"type": "Feature", "id": 999, "geometry": {"type": "Point", "coordinates": [10.4, 63.42]},
                           "properties": {"object_id": 999, "review_status": "draft"}})
    data.set_layer("estimates", fc)
    v1 = json.loads(get(server, "/api/version")[2])["version"]
    assert v1 != v0
    res2 = layers_of(server, known=known)
    assert res2["version"] == v1
    changed = {k for k, v in res2["layers"].items() if v["data"] is not None or "delta" in v}
    assert changed == {"estimates"}
    # the page had the old content: it gets only the new feature
    delta = res2["layers"]["estimates"]["delta"]
    assert res2["layers"]["estimates"]["data"] is None
    assert delta["from"] == res["layers"]["estimates"]["hash"]
    assert [f["id"] for f in delta["upsert"]] == [999] and delta["remove"] == []
    # a page without the old content gets the whole layer
    full = layers_of(server)["layers"]["estimates"]
    assert len(full["data"]["features"]) == len(fc["features"]) and "delta" not in full
    # removal and change of features as a delta
    fc2 = copy.deepcopy(fc)
    fc2["features"] = [f for f in fc2["features"] if f["id"] != 2]
    fc2["features"][0]["properties"]["review_status"] = "confirmed"
    data.set_layer("estimates", fc2)
    d2 = layers_of(server, known="estimates:" + full["hash"])["layers"]["estimates"]["delta"]
    assert d2["remove"] == ["id:2"] and [f["id"] for f in d2["upsert"]] == [fc2["features"][0]["id"]]
    # unknown old content, or features without ids: whole layer
    assert layers_of(server, known="estimates:0123456789abcdef")["layers"]["estimates"]["data"] is not None
    noid = {"type": "FeatureCollection", "features": [{k: v for k, v in f.items() if k != "id"}
                                                      for f in fc2["features"]]}
    data.set_layer("estimates", noid)
    h = layers_of(server)["layers"]["estimates"]["hash"]
    noid["features"] = noid["features"][1:]
    data.set_layer("estimates", noid)
    r = layers_of(server, known="estimates:" + h)["layers"]["estimates"]
    assert "delta" not in r and len(r["data"]["features"]) == len(noid["features"])


def test_per_client_layers_and_focus(server, data):
    data.set_layer("vehicle", map_page.vehicle_layer(63.42, 10.41, 90.0, 120.0), client_id="7")
    a = layers_of(server, client="7")["layers"]["vehicle"]["data"]
    b = layers_of(server, client="8")["layers"]["vehicle"]["data"]
    assert a != b
    v7, v8 = f"/api/version?client={tok(server, 7)}", f"/api/version?client={tok(server, 8)}"
    assert json.loads(get(server, v7)[2])["focus"] is None
    server.set_focus("7", 63.421, 10.412, zoom=20)
    f7 = json.loads(get(server, v7)[2])["focus"]
    assert f7["lat"] == 63.421 and f7["lon"] == 10.412 and f7["zoom"] == 20
    assert json.loads(get(server, v8)[2])["focus"] is None
    server.set_focus("7", 63.422, 10.413)
    assert json.loads(get(server, v7)[2])["focus"]["seq"] > f7["seq"]
    with pytest.raises(ValueError):
        server.set_focus("7", math.nan, 10.0)


def test_bad_client_ids_are_refused(server):
    for q in ["client=%3Cscript%3E", "client=a%20b", "client=" + "x" * 65, "client=../1"]:
        assert get(server, "/api/version?" + q)[0] == 400
        assert get(server, "/map?" + q)[0] == 400
    with pytest.raises(ValueError):
        server.map_url("<script>")


def test_select_calls_the_provider(server, data):
    t3 = tok(server, 3)
    assert post_json(server, {"client": t3, "object_id": 5})[0] == 200
    assert post_json(server, {"client": None, "object_id": "S01"})[0] == 200
    assert data.selections == [("3", 5), (None, "S01")]
    same_origin = {"Origin": f"http://127.0.0.1:{server.port}"}
    assert post_json(server, {"client": t3, "object_id": 6}, same_origin)[0] == 200
    # refused: other sites, other content types, bad bodies, big bodies
    assert post_json(server, {"client": t3, "object_id": 7}, {"Origin": "http://evil.example"})[0] == 403
    assert request(server, "POST", "/api/select", b"client=3&object_id=8",
                   {"Content-Type": "application/x-www-form-urlencoded"})[0] == 415
    assert request(server, "POST", "/api/select", b"{nope", {"Content-Type": "application/json"})[0] == 400
    assert post_json(server, {"client": t3})[0] == 400
    assert post_json(server, {"client": t3, "object_id": True})[0] == 400
    assert post_json(server, {"client": t3, "object_id": [1]})[0] == 400
    assert post_json(server, {"client": t3, "object_id": "S01\x00"})[0] == 400  # a NUL byte in an object id
    assert post_json(server, {"client": t3, "object_id": "S\n01"})[0] == 400
    assert post_json(server, {"client": "<x>", "object_id": 1})[0] == 400
    assert post_json(server, [1, 2])[0] == 400
    big = json.dumps({"client": "3", "object_id": 1, "pad": "x" * 5000}).encode()
    assert request(server, "POST", "/api/select", big, {"Content-Type": "application/json"})[0] == 413
    assert data.selections == [("3", 5), (None, "S01"), ("3", 6)]


def test_view_reports_reach_the_provider(server, data):
    """POST /api/view: where the analyst left a tab's map (the app keeps it for a reload), checked like a select."""
    t3 = tok(server, 3)
    h = {"Content-Type": "application/json"}

    def view(obj, headers=None):
        return request(server, "POST", "/api/view", json.dumps(obj).encode(), {**h, **(headers or {})})[0]

    assert view({"client": t3, "lat": 63.43, "lon": 10.4, "zoom": 18.5}) == 200
    assert view({"client": None, "lat": 63.43, "lon": 10.4, "zoom": 18}) == 200  # no tab: nobody to tell
    assert data.views == [("3", 63.43, 10.4, 18.5)]
    assert view({"client": t3, "lat": 63.43, "lon": 10.4, "zoom": 18}, {"Origin": "http://evil.example"}) == 403
    for bad in ({"lat": 91, "lon": 10.4, "zoom": 18}, {"lat": 63, "lon": 10.4, "zoom": 99},
                {"lat": 63, "lon": "10", "zoom": 18}, {"lat": 63, "lon": 10.4}, {"lat": True, "lon": 1, "zoom": 1}):
        assert view({"client": t3, **bad}) == 400, bad
    assert view({"client": "3", "lat": 63.43, "lon": 10.4, "zoom": 18}) == 403  # a bare id is not a token
    assert get(server, "/api/view")[0] == 405
    assert data.views == [("3", 63.43, 10.4, 18.5)]


def test_provider_errors_do_not_kill_the_server(data):
    class Broken(InMemoryMapData):
        def on_map_select(self, client_id, object_id):
            raise RuntimeError("boom")

    srv = MapServer(Broken(data.layers(None))).start()
    try:
        assert post_json(srv, {"client": tok(srv, 1), "object_id": 1})[0] == 500
        assert get(srv, "/api/version")[0] == 200
    finally:
        srv.stop()


def test_provider_must_implement_the_protocol():
    with pytest.raises(TypeError):
        MapServer(object())


# -------------------------------------------------------------------------------------------------- downloads


def test_downloads(server):
    payload = "navn;æøå\n".encode()
    server.register_download("report", lambda: ("rapport æøå \"x\".csv", payload, "text/csv; charset=utf-8"),
                             label="NVDB report")
    seen = []

    def per_client(client_id):
        seen.append(client_id)
        return "backup.zip", b"PK\x05\x06" + b"\0" * 18, "application/zip"

    server.register_download("backup", per_client, pass_client=True)
    t4 = tok(server, 4)
    status, headers, body = get(server, f"/download/report?client={t4}")
    assert status == 200 and body == payload
    assert headers["Content-Type"] == "text/csv; charset=utf-8"
    cd = headers["Content-Disposition"]
    assert cd.startswith("attachment; filename=\"rapport ___ _x_.csv\"")
    assert "filename*=UTF-8''rapport%20%C3%A6%C3%B8%C3%A5%20%22x%22.csv" in cd
    status, headers, body = get(server, f"/download/backup?client={t4}")
    assert status == 200 and body.startswith(b"PK") and seen == ["4"]
    assert server.download_url("backup", 4) == f"http://127.0.0.1:{server.port}/download/backup?client={t4}"

    def refuses():
        raise InputError("no estimates yet", "session")

    server.register_download("empty", refuses)
    status, _, body = get(server, f"/download/empty?client={t4}")
    assert status == 409 and b"no estimates yet" in body
    server.register_download("buggy", lambda: 1 / 0)
    assert get(server, f"/download/buggy?client={t4}")[0] == 500
    server.unregister_download("buggy")
    assert get(server, f"/download/buggy?client={t4}")[0] == 404
    with pytest.raises(ValueError):
        server.register_download("../x", lambda: None)
    # the page lists them (as data, for textContent)
    page = get(server, "/map")[2].decode()
    assert '"name":"report","label":"NVDB report"' in page


def test_content_disposition_strips_paths():
    cd = content_disposition("../../etc/passwd\r\nX: y")
    assert "/" not in cd.split("filename*=")[0] and "\r" not in cd and "\n" not in cd


# ------------------------------------------------------------------------------------------ page: CDN, escaping

URL_RE = re.compile(rb"https?://[^\s\"'<>)]*", re.I)


def test_page_and_our_scripts_have_no_remote_url(server):
    status, headers, page = get(server, f"/map?client={tok(server, 1)}")
    assert status == 200 and headers["Content-Type"].startswith("text/html")
    assert URL_RE.findall(page) == []
    assert b"cdn" not in page.lower() and b"//code.jquery" not in page
    for key in ("geoloc/livemap.js", "geoloc/livemap.css"):
        assert URL_RE.findall(get(server, "/static/" + key)[2]) == []
    # the vendored files only mention URLs in comments, the SVG namespace and Leaflet's attribution link
    allowed = {b"http://www.w3.org/2000/svg", b"https://leafletjs.com", b"https://bugs.chromium.org/p/chromium/issues/detail?id=600120",
               b"https://bugzilla.mozilla.org/show_bug.cgi?id=888319"}
    for key in ("leaflet/leaflet.js", "leaflet/leaflet.css"):
        assert set(URL_RE.findall(get(server, "/static/" + key)[2])) <= allowed, key
    csp = headers["Content-Security-Policy"]
    assert "default-src 'self'" in csp and "connect-src 'self'" in csp and "http" not in csp
    for src in re.findall(rb'(?:src|href)="([^"]*)"', page):
        assert src.startswith(b"/static/") or src == b"data:,", src


def test_tiles_url_is_the_only_remote_url(data):
    tiles = "https://cache.kartverket.no/v1/wmts/1.0.0/topo/default/webmercator/{z}/{y}/{x}.png"
    srv = MapServer(data, tiles_url=tiles, tiles_attribution="<b>Kartverket</b> & co").start()
    try:
        _, headers, page = get(srv, "/map")
        urls = set(URL_RE.findall(page))
        assert urls == {tiles.encode()}
        assert b"<b>Kartverket</b>" not in page
        assert b"\\u0026lt;b\\u0026gt;Kartverket\\u0026lt;/b\\u0026gt; \\u0026amp; co" in page  # HTML-escaped
        assert "img-src 'self' data: https://cache.kartverket.no;" in headers["Content-Security-Policy"]
    finally:
        srv.stop()
    with pytest.raises(ValueError):
        MapServer(data, tiles_url="javascript:alert(1)//{z}{x}{y}")
    with pytest.raises(ValueError):
        MapServer(data, tiles_url="https://example.org/tiles.png")


def test_text_from_data_never_reaches_the_html(server, data):
    evil = "<script>window.__xss=1</script>"
    fused = pd.DataFrame({"object_id": [1], "kind": ["sign"], "sign_code": [evil], "note": [evil],
                          "lat": [63.42], "lon": [10.41], "sigma_m": [0.2], "n_obs": [3], "review_status": ["draft"]})
    data.set_layer("estimates", map_page.estimates_layer(fused))
    page = get(server, f"/map?client={tok(server, 1)}")[2]
    assert b"<script>window" not in page and b"</script>window" not in page
    # the text is in the page only as data: inside the JSON of the first layers, with < > & escaped
    outside = re.sub(rb'<script type="application/json" id="geoloc-initial">[^<]*</script>', b"", page)
    assert b"__xss" in page and b"__xss" not in outside
    initial = re.search(rb'id="geoloc-initial">([^<]*)</script>', page).group(1)
    first = json.loads(initial)["layers"]["layers"]["estimates"]["data"]["features"][0]["properties"]
    assert first["sign_code"] == evil and first["note"] == evil
    status, headers, body = get(server, f"/api/layers.geojson?client={tok(server, 1)}")
    assert headers["Content-Type"] == "application/json" and headers["X-Content-Type-Options"] == "nosniff"
    props = json.loads(body)["layers"]["estimates"]["data"]["features"][0]["properties"]
    assert props["sign_code"] == evil  # data stays data; the page shows it with textContent
    js = (static_dir() / "geoloc/livemap.js").read_text()
    assert "innerHTML" not in js and "insertAdjacentHTML" not in js and "eval(" not in js
    assert "bindPopup(popupContent(" in js  # popups are DOM nodes built with textContent


def test_page_title_and_config_are_escaped(data):
    srv = MapServer(data, title="</title><script>alert(1)</script>").start()
    try:
        page = get(srv, "/map")[2]
        assert b"<script>alert(1)" not in page
    finally:
        srv.stop()
    cfg = map_page._script_json({"x": "</script><script>alert(1)</script>"})
    assert "<" not in cfg and ">" not in cfg


# ------------------------------------------------------------------------------------------------ GeoJSON layers


def _walk_positions(geom):
    c = geom["coordinates"]
    if geom["type"] == "Point":
        return [c]
    if geom["type"] in ("LineString", "MultiPoint"):
        return c
    if geom["type"] in ("Polygon", "MultiLineString"):
        return [p for ring in c for p in ring]
    raise AssertionError(geom["type"])


def _ring_area(ring):
    x = np.array([p[0] for p in ring])
    y = np.array([p[1] for p in ring])
    return 0.5 * np.sum(x[:-1] * y[1:] - x[1:] * y[:-1])


def test_served_layers_are_rfc7946(server):
    res = layers_of(server)
    for name, entry in res["layers"].items():
        fc = entry["data"]
        assert fc["type"] == "FeatureCollection" and "crs" not in fc, name
        assert fc["features"], name
        for f in fc["features"]:
            assert f["type"] == "Feature" and isinstance(f["properties"], dict)
            assert "id" not in f or isinstance(f["id"], (str, int))
            for lon, lat in _walk_positions(f["geometry"]):
                assert math.isfinite(lon) and math.isfinite(lat)
                assert 10.3 < lon < 10.6 and 63.3 < lat < 63.5, (name, lon, lat)  # lon first, lat second
            if f["geometry"]["type"] == "Polygon":
                ring = f["geometry"]["coordinates"][0]
                assert ring[0] == ring[-1] and len(ring) >= 4
                assert _ring_area(ring) > 0  # exterior ring counter-clockwise
            for v in f["properties"].values():
                assert not (isinstance(v, float) and not math.isfinite(v))


def test_layer_builders():
    fused = pd.DataFrame({"object_id": [1, 2, 3], "e_utm33": [270646.3, 270654.9, np.nan],
                          "n_utm33": [7040458.8, 7040478.8, np.nan], "sigma_m": [0.2, np.nan, 0.1],
                          "n_obs": [3, 1, 0], "review_status": ["confirmed", "draft", "draft"]})
    matches = pd.DataFrame({"outcome": ["matched", "missing_in_nvdb"], "object_id": [1, 2],
                            "nvdb_id": [81, None], "nvdb_e": [270647.3, np.nan], "nvdb_n": [7040459.8, np.nan],
                            "measured_e": [270646.3, 270654.9], "measured_n": [7040458.8, 7040478.8],
                            "offset_m": [1.414, np.nan]})
    est = map_page.estimates_layer(fused, matches, selected_id=2)
    assert [f["id"] for f in est["features"]] == [1, 2]
    assert est["features"][0]["properties"]["nvdb_offset_m"] == pytest.approx(1.414)
    assert est["features"][1]["properties"]["nvdb_offset_m"] is None
    assert [f["properties"]["selected"] for f in est["features"]] == [False, True]
    ml = map_page.matches_layer(matches)
    assert len(ml["features"]) == 1
    (lon1, lat1), (lon2, lat2) = ml["features"][0]["geometry"]["coordinates"]
    assert lon1 > lon2 and lat1 > lat2  # NVDB (1 m east and north) first, the estimate second
    pts = pd.DataFrame({"nvdb_id": [81, 82], "egengeometri": [True, False], "e_utm33": [270647.3, 270700.0],
                        "n_utm33": [7040459.8, 7040500.0], "sign_codes": [["362.50", "802"], []]})
    nv = map_page.nvdb_layer(pts)
    assert [f["properties"]["egengeometri"] for f in nv["features"]] == [True, False]
    assert nv["features"][0]["properties"]["sign_code"] == "362.50, 802"
    veh = map_page.vehicle_layer(63.42, 10.41, heading_deg=0.0, hfov_deg=90.0, range_m=20.0)
    wedge = veh["features"][0]["geometry"]["coordinates"][0]
    lats = [p[1] for p in wedge]
    assert max(lats) > 63.42 + 0.9 * 20 / 111_000  # looking north
    left = map_page.vehicle_layer(63.42, 10.41, heading_deg=0.0, hfov_deg=30.0, azimuth_deg=270.0)
    assert max(p[0] for p in left["features"][0]["geometry"]["coordinates"][0]) <= 10.41 + 1e-12  # looking west
    assert map_page.layer_bounds({}) is None
    (s, w), (n, e) = map_page.layer_bounds({"estimates": est})
    assert s < n and w < e


def test_track_layer_is_light_for_a_30_minute_drive():
    layers = demo_layers(n_objects=5, duration_s=1800.0, rate_hz=10.0)
    track = layers["track"]["features"]
    n_in = track[0]["properties"]["n_points"]
    n_out = sum(len(f["geometry"]["coordinates"]) for f in track)
    assert n_in == 18000 and n_out < n_in / 4
    big = demo_layers(n_objects=2000, duration_s=1800.0)  # the benchmark's size builds (its time: benchmarks.map)
    assert len(big["estimates"]["features"]) == 2000 and len(big["truth"]["features"]) == 2000


def test_empty_provider_and_sloppy_numbers():
    data = InMemoryMapData()
    with MapServer(data) as srv:
        status, _, page = get(srv, "/map")
        assert status == 200 and b'"fitOnData":true' in page and b'"bounds":null' in page
        assert layers_of(srv)["layers"] == {}
        fc = {"type": "FeatureCollection", "features": [
            {"type": "Feature", "id": np.int64(1), "geometry": {"type": "Point", "coordinates": [np.float64(10.4),
                                                                                              63.42]},
             "properties": {"object_id": np.int64(1), "sigma_m": math.nan, "n_obs": np.int32(2)}}]}
        data.set_layer("estimates", fc)
        f = layers_of(srv)["layers"]["estimates"]["data"]["features"][0]
        assert f["id"] == 1 and f["properties"] == {"object_id": 1, "sigma_m": None, "n_obs": 2}
