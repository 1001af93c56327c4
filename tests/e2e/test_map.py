"""The live map in headless Chromium, against the side server with the in-memory provider: offline (no request leaves
the machine), track and objects drawn, a new object within 1 s without touching the view, map click -> selection,
escaped popups, reviewer focus, layer toggles, downloads that parse, and the screenshot for the README."""

from __future__ import annotations

import copy
import io
import json
import sqlite3
import time
import zipfile
from pathlib import Path

import pandas as pd
import pytest
from live_map import live_map_frame
from map_demo import demo_layers
from waiting import wait_until

from annotator import map_page
from annotator.map_server import InMemoryMapData, MapServer
from geoloc import export

CLIENT = "c1"
N_OBJECTS = 12


@pytest.fixture
def env(tmp_path):
    layers = demo_layers(n_objects=N_OBJECTS, duration_s=120.0)
    data = InMemoryMapData(layers)
    srv = MapServer(data, host="127.0.0.1", port=0).start()
    fc = layers["estimates"]
    fused = pd.DataFrame([{**f["properties"], "lon": f["geometry"]["coordinates"][0],
                           "lat": f["geometry"]["coordinates"][1]} for f in fc["features"]])
    srv.register_download("estimates.geojson", lambda: ("estimates.geojson", export.geojson_bytes(
        export.estimates_geojson(fused)), "application/geo+json"), label="Estimates (GeoJSON)")
    srv.register_download("estimates.csv", lambda: ("estimates.csv", export.estimates_csv(fused), "text/csv"),
                          label="Estimates (CSV)")
    db = tmp_path / "session" / "session.sqlite"
    db.parent.mkdir()
    con = sqlite3.connect(db)
    con.executescript("PRAGMA journal_mode=WAL; CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT);"
                      "INSERT INTO meta VALUES ('schema_version', '2'); CREATE TABLE objects (id INTEGER);"
                      "INSERT INTO objects VALUES (1), (2);")
    con.close()
    srv.register_download("backup", lambda: (export.backup_filename(db.parent), export.backup_zip_bytes(db.parent)[0],
                                             "application/zip"), label="Session backup")
    yield srv, data
    srv.stop()


class MapTab:
    def __init__(self, browser, srv, client=CLIENT, viewport=(1100, 750), n_objects=N_OBJECTS):
        self.srv = srv
        self.context = browser.new_context(viewport={"width": viewport[0], "height": viewport[1]},
                                           accept_downloads=True)
        self.page = self.context.new_page()
        self.errors: list[str] = []
        self.outside: list[str] = []
        base = srv.url + "/"
        # offline: nothing may leave the machine (no CDN, no tiles). A listener, not a route: routing would hold
        # every request until Python next talks to Playwright.
        self.context.on("request", lambda r: None if r.url.startswith(base) or r.url.startswith("data:")
                        else self.outside.append(r.url))
        self.page.on("pageerror", lambda e: self.errors.append(f"pageerror: {e}"))
        self.page.on("console", lambda m: self.errors.append(f"console: {m.text}") if m.type == "error" else None)
        self.page.goto(srv.map_url(client))
        self.wait(f"window.geolocLiveMap && geolocLiveMap.count('estimates') === {n_objects}")

    def wait(self, js: str, timeout_s: float = 30.0):
        self.page.wait_for_function(f"() => ({js})", timeout=timeout_s * 1000, polling=20)

    def js(self, expr: str):
        return self.page.evaluate(f"() => ({expr})")

    def view(self):
        return self.js("[geolocLiveMap.map.getZoom(), geolocLiveMap.map.getCenter().lat, "
                       "geolocLiveMap.map.getCenter().lng]")

    def wait_polls(self, n: int = 2) -> None:
        """Wait until the page completed `n` more polls of the server (version checked, data and focus applied): one
        poll may have been in flight before the change a test made, the second one started after it."""
        p0 = self.js("geolocLiveMap.polls")
        self.wait(f"geolocLiveMap.polls >= {p0 + n}")

    def screen_point(self, lat: float, lon: float) -> tuple[float, float]:
        x, y = self.js(f"(() => {{ const m = geolocLiveMap.map; const p = m.latLngToContainerPoint([{lat}, {lon}]);"
                       " const r = m.getContainer().getBoundingClientRect(); return [r.left + p.x, r.top + p.y];"
                       " })()")
        return x, y

    def close(self):
        assert not self.errors, self.errors
        assert not self.outside, self.outside
        self.context.close()


@pytest.fixture
def tab(browser, env):
    t = MapTab(browser, env[0])
    yield t
    t.close()


def feature(fc, object_id):
    return next(f for f in fc["features"] if f["properties"]["object_id"] == object_id)


def test_map_shows_track_and_objects_offline(tab, env):
    srv, data = env
    layers = data.layers(CLIENT)
    n = {k: len(layers[k]["features"]) for k in map_page.LAYER_KEYS}
    page = tab.page
    assert page.locator(".leaflet-geoloc-track-pane path").count() == n["track"] >= 1
    assert page.locator("path.geoloc-estimate").count() == N_OBJECTS
    assert page.locator("path.geoloc-truth").count() == n["truth"] == N_OBJECTS
    assert page.locator("path.geoloc-nvdb").count() == n["nvdb"] > 0
    assert page.locator("path.geoloc-match").count() == n["matches"] > 0
    assert page.locator(".leaflet-geoloc-vehicle-pane path").count() == 2  # the vehicle and its view wedge
    # the 1-sigma circles sit in the estimates pane below the dots
    assert page.locator(".leaflet-geoloc-estimates-pane path").count() == 2 * N_OBJECTS
    # dashed hollow NVDB points are the egengeometri=false ones
    hollow = sum(1 for f in layers["nvdb"]["features"] if f["properties"]["egengeometri"] is False)
    assert hollow > 0
    assert page.locator("path.geoloc-nvdb[stroke-dasharray]").count() == hollow
    assert "Legend" in page.inner_text("#geoloc-legend") and "egengeometri: false" in page.inner_text("#geoloc-legend")
    # the whole view shows the track; the status line says live
    zoom = tab.view()[0]
    assert 12 <= zoom <= 19
    tab.wait("document.querySelector('.geoloc-status').textContent.startsWith('live')")
    # layers toggle from the layer control
    overlays = page.locator(".leaflet-control-layers-overlays label")
    assert overlays.count() == len(map_page.LAYERS)
    page.locator(".leaflet-control-layers").hover()
    truth_box = page.locator(".leaflet-control-layers-overlays label", has_text="CPOS truth").locator("input")
    truth_box.uncheck()
    assert page.locator("path.geoloc-truth").count() == 0
    truth_box.check()
    assert page.locator("path.geoloc-truth").count() == N_OBJECTS


TRACK_IN_VIEW = """() => { const m = geolocLiveMap.map, b = m.getBounds();
  const t = Object.values(geolocLiveMap.items.track).map(i => i.layer.getBounds());
  return [m.getZoom(), t.length > 0 && t.every(x => b.contains(x))]; }"""


def test_a_map_that_starts_without_size_opens_on_the_track_and_reports_its_view(browser, env):
    """In the app the map page often starts in a panel that has no size yet: it fitted the track into 0 x 0 px,
    zoom 0, and stayed on the whole world when the panel got its size. Now the first view waits for a size. A map
    moved in a frame tells the server where it is (the app keeps that for a reload: tests/e2e/test_new_user.py)."""
    srv, data = env
    # a page on a loopback server of its own holds the map, as the app's page does (Chromium lets only a local
    # page frame a loopback one)
    host = _serve_html(f'<iframe id="m" src="{srv.map_url(CLIENT)}" style="width:320px;height:0;border:0"></iframe>')
    ctx = browser.new_context(viewport={"width": 800, "height": 600})
    try:
        page = ctx.new_page()
        page.goto(f"http://127.0.0.1:{host.server_address[1]}/")

        frame = live_map_frame(page, "the map drawn in its 0 px high frame")
        page.evaluate("document.getElementById('m').style.height = '300px'")
        frame.wait_for_function("() => geolocLiveMap.map.getSize().y === 300")
        zoom, inside = frame.evaluate(TRACK_IN_VIEW)
        assert zoom >= 12 and inside, (zoom, inside)  # not the whole world (zoom 0)
        frame.evaluate("() => geolocLiveMap.map.setView([63.4190, 10.4035], 18, {animate: false})")
        got = wait_until(lambda: [v for v in data.views if v[3] == 18], "the view reported to the server")
        assert got[-1][0] == CLIENT and abs(got[-1][1] - 63.4190) < 1e-6 and abs(got[-1][2] - 10.4035) < 1e-6
    finally:
        ctx.close()
        host.shutdown()
        host.server_close()


def _serve_html(text: str):
    """A loopback HTTP server answering every GET with `text` (HTML), in a thread; shut it down when done."""
    import http.server
    import threading

    body = text.encode("utf-8")

    class Page(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 - the name http.server calls
            self.send_response(200)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Page)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    return srv


def test_new_object_appears_within_1s_and_the_view_stays(tab, env):
    srv, data = env
    layers = data.layers(CLIENT)
    f3 = feature(layers["estimates"], 3)
    lon, lat = f3["geometry"]["coordinates"]
    tab.js(f"geolocLiveMap.map.setView([{lat}, {lon}], 19.25, {{animate: false}})")  # the analyst zoomed in
    tab.wait("geolocLiveMap.map.getZoom() === 19.25")
    before = tab.view()
    tab.js("(document.querySelectorAll('path.geoloc-estimate')[0].setAttribute('data-kept', '1'), 0)")
    updates = tab.js("geolocLiveMap.updates")

    fc = copy.deepcopy(layers["estimates"])
    new = copy.deepcopy(f3)
    new["id"] = new["properties"]["object_id"] = 100
    new["geometry"]["coordinates"] = [lon + 0.00005, lat + 0.00003]
    new["properties"]["review_status"] = "needs_review"
    fc["features"].append(new)
    veh = map_page.vehicle_layer(lat - 0.0001, lon, 20.0, hfov_deg=120.0, camera="C3_tricam120")
    t0 = time.perf_counter()
    data.set_layer("estimates", fc)
    data.set_layer("vehicle", veh, client_id=CLIENT)
    tab.wait(f"geolocLiveMap.count('estimates') === {N_OBJECTS + 1}")
    elapsed = time.perf_counter() - t0
    print(f"\nnew object on the map after {elapsed * 1000:.0f} ms")
    # the 1 s target is measured by benchmarks/map.py: a test on a loaded machine asserts no time
    assert tab.view() == before  # zoom and centre untouched
    assert tab.js("document.querySelectorAll('path.geoloc-estimate[data-kept]').length") == 1  # not redrawn
    assert tab.js("geolocLiveMap.updates") > updates
    tab.wait("geolocLiveMap.map.getPane('geoloc-vehicle') && "
             f"Object.values(geolocLiveMap.items.vehicle).some(i => i.layer.getLatLng && "
             f"Math.abs(i.layer.getLatLng().lat - {lat - 0.0001}) < 1e-9)")
    # removing it works the same way
    data.set_layer("estimates", layers["estimates"])
    tab.wait(f"geolocLiveMap.count('estimates') === {N_OBJECTS}")
    assert tab.view() == before


def test_clicking_an_estimate_selects_it_and_shows_an_escaped_popup(tab, env):
    srv, data = env
    layers = data.layers(CLIENT)
    fc = copy.deepcopy(layers["estimates"])
    f5 = feature(fc, 5)
    evil = "<img src=x onerror=\"window.__xss=1\"><script>window.__xss=2</script>"
    f5["properties"]["sign_code"] = evil
    f5["properties"]["note"] = "<b>not bold</b> & co"
    data.set_layer("estimates", fc)
    tab.wait("Object.values(geolocLiveMap.items.estimates).some(i => i.json.includes('not bold'))")
    lon, lat = f5["geometry"]["coordinates"]
    tab.js(f"geolocLiveMap.map.setView([{lat}, {lon}], 20, {{animate: false}})")
    tab.wait("geolocLiveMap.map.getZoom() === 20")
    x, y = tab.screen_point(lat, lon)
    tab.page.mouse.click(x, y)
    wait_until(lambda: data.selections, "the map click's selection to reach the server")
    assert data.selections[-1] == (CLIENT, 5)
    popup = tab.page.locator(".leaflet-popup-content")
    popup.wait_for(timeout=30000)
    text = popup.inner_text()
    assert "Object 5" in text and evil in text and "<b>not bold</b> & co" in text
    assert "sigma" in text and "error vs truth" in text and "NVDB offset" in text
    assert popup.locator("img, script, b").count() == 0
    assert tab.js("window.__xss === undefined")


def test_reviewer_focus_is_applied_once(tab, env):
    srv, data = env
    f7 = feature(data.layers(CLIENT)["estimates"], 7)
    lon, lat = f7["geometry"]["coordinates"]
    zoom0 = tab.view()[0]
    assert zoom0 != 21
    srv.set_focus("someone-else", lat, lon, zoom=21)
    tab.wait_polls()  # the page has seen the server since: another tab's focus is not ours
    assert tab.view()[0] == zoom0
    srv.set_focus(CLIENT, lat, lon, zoom=20)
    tab.wait(f"geolocLiveMap.map.getZoom() === 20 && Math.abs(geolocLiveMap.map.getCenter().lat - {lat}) < 1e-7")
    tab.js(f"geolocLiveMap.map.setView([{lat + 0.0005}, {lon}], 18, {{animate: false}})")  # the analyst moves on
    tab.wait_polls()  # polls that still carry the same focus must not apply it again
    z, clat, _ = tab.view()
    assert z == 18 and abs(clat - (lat + 0.0005)) < 1e-7


def test_exports_download_and_parse(tab, env, tmp_path):
    page = tab.page
    links = page.locator("a.geoloc-download")
    assert links.count() == 3
    with page.expect_download() as dl:
        page.locator("a.geoloc-download[data-name='estimates.geojson']").click()
    d = dl.value
    assert d.suggested_filename == "estimates.geojson"
    fc = json.loads(Path(d.path()).read_bytes())
    assert fc["type"] == "FeatureCollection" and "crs" not in fc and len(fc["features"]) == N_OBJECTS
    with page.expect_download() as dl:
        page.locator("a.geoloc-download[data-name='estimates.csv']").click()
    csv = pd.read_csv(dl.value.path())
    assert len(csv) == N_OBJECTS and {"lat", "lon", "e_utm33", "n_utm33"} <= set(csv.columns)
    with page.expect_download() as dl:
        page.locator("a.geoloc-download[data-name='backup']").click()
    out = tmp_path / dl.value.suggested_filename
    dl.value.save_as(out)
    manifest = export.verify_backup(out)
    assert manifest["schema_version"] == 2 and manifest["tables"]["objects"] == 2
    with zipfile.ZipFile(io.BytesIO(out.read_bytes())) as z:
        assert "session.sqlite" in z.namelist()


@pytest.mark.screenshot
def test_screenshot_of_the_map(browser, tmp_path, e2e):
    layers = demo_layers(n_objects=36, duration_s=100.0, seed=4, frame_s=31.0)
    est = layers["estimates"]["features"]
    for f in est:  # a realistic mix: most reviewed, a few waiting; far single clicks are less certain
        k = f["properties"]["object_id"]
        f["properties"]["review_status"] = ["confirmed", "confirmed", "needs_review", "draft", "rejected",
                                            "confirmed"][k % 6]
        f["properties"]["sigma_m"] = [0.35, 0.8, 0.5, 1.2][k % 4]
    data = InMemoryMapData(layers)
    with MapServer(data) as srv:
        t = MapTab(browser, srv, viewport=(1280, 760), n_objects=len(est))
        try:
            veh = next(f for f in layers["vehicle"]["features"] if f["id"] == "vehicle")
            vlon, vlat = veh["geometry"]["coordinates"]
            def dist2(f):
                lon, lat = f["geometry"]["coordinates"]
                return (lon - vlon) ** 2 + ((lat - vlat) * 2.2) ** 2

            nearest = sorted(est, key=dist2)[:5]
            clon = (sum(f["geometry"]["coordinates"][0] for f in nearest) + vlon) / 6
            clat = (sum(f["geometry"]["coordinates"][1] for f in nearest) + vlat) / 6
            lon, lat = nearest[0]["geometry"]["coordinates"]
            t.js(f"geolocLiveMap.map.setView([{clat}, {clon}], 19.25, {{animate: false}})")
            t.wait("geolocLiveMap.map.getZoom() === 19.25")
            x, y = t.screen_point(lat, lon)
            t.page.mouse.click(x, y)
            t.page.locator(".leaflet-popup-content").wait_for(timeout=30000)
            t.page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
            shot = tmp_path / "map.png"
            t.page.screenshot(path=str(shot))
            e2e.copy_screenshot(shot, "map.png")
        finally:
            t.close()
