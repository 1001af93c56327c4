"""End to end in headless Chromium: the live map inside the app on the demo drive. The map in the side
panel shows the track, the truth and the NVDB signs; a new click in the frame reaches the map within 1 s without
moving the map's view; clicking an estimate on the map selects it in the app; reviewer mode confirms with the
keyboard; the NVDB correction report and the estimates download from the Export tab and parse. Screenshots of the
app with the map and of reviewer mode for the user guide."""

from __future__ import annotations

import io
import json
import re
import zipfile

import numpy as np
import pandas as pd
import pytest
from live_map import live_map_frame
from waiting import wait_until

pytestmark = pytest.mark.filterwarnings("ignore:Queued a .* on a closed connection")


def _pick(e2e, recording, object_id, near_m=10.0):
    c = e2e.clicks_truth(recording, object_id)
    return c.iloc[int(np.argmin(np.abs(c["distance_m"].to_numpy() - near_m)))]


def map_frame(tab, timeout_s=30.0):
    """The Playwright Frame of the live map in the tab's side panel, once its first data is drawn."""
    return live_map_frame(tab.page, "the live map in the app to draw its track", timeout_s)


def props_js(layer: str) -> str:
    """JS: the properties of the features drawn in `layer`."""
    return f"Object.values(geolocLiveMap.items.{layer}).map(i => JSON.parse(i.json).properties)"


def map_view(fr):
    return fr.evaluate("() => [geolocLiveMap.map.getZoom(), geolocLiveMap.map.getCenter().lat, "
                       "geolocLiveMap.map.getCenter().lng]")


def estimate_screen_xy(tab, fr, object_id):
    """Where an estimate's dot is on the page (the iframe's offset plus the point inside the map)."""
    x, y = fr.evaluate(f"""() => {{ const it = Object.values(geolocLiveMap.items.estimates).find(
        i => JSON.parse(i.json).properties.object_id === {int(object_id)});
        const dot = it.layer.getLayers().find(l => l.options.className === "geoloc-estimate");
        const p = geolocLiveMap.map.latLngToContainerPoint(dot.getLatLng());
        const r = geolocLiveMap.map.getContainer().getBoundingClientRect(); return [r.left + p.x, r.top + p.y]; }}""")
    box = tab.page.locator("iframe.geoloc-map-frame").bounding_box()
    return box["x"] + x, box["y"] + y


def annotate(cs, recording, e2e, object_id, distances=(9.0, 14.0)):
    """Clicks of a truth object's base pixel through the tab's session (fast set-up; the browser clicks are tested
    separately)."""
    cs.new_object()
    for d in distances:
        r = _pick(e2e, recording, object_id, d)
        cs.pump.request(int(r["frame"]), full=True)
        assert cs.pump.wait_idle(10)
        cs.on_pixel(float(r["u"]), float(r["v"]))
    return cs.state.selected


@pytest.mark.screenshot
def test_map_in_the_app_follows_a_click_within_1s_and_keeps_its_view(tab_factory, app, demo_recording, e2e,
                                                                     tmp_path):
    tab = tab_factory("kari")
    tab.text("All changes saved")
    tab.wait_fitted()
    fr = map_frame(tab)
    truth = pd.read_csv(demo_recording / "truth.csv")
    n_truth = fr.evaluate("() => geolocLiveMap.count('truth')")
    assert n_truth == len(truth)
    assert fr.evaluate("() => geolocLiveMap.count('nvdb')") > 0
    assert fr.evaluate("() => geolocLiveMap.count('estimates')") == 0
    assert fr.locator(".leaflet-geoloc-track-pane path").count() >= 1
    # the map is offline: everything comes from the map server (no CDN, no tiles without --tiles)
    assert "leaflet" in fr.evaluate("() => [...document.scripts].map(s => s.src).join(' ')")

    row = _pick(e2e, demo_recording, "S02")
    before_frame = tab.wait_screen_settled(clip_canvas=True)
    tab.goto_frame(int(row["frame"]))
    # the vehicle on the map follows the tab's frame
    fr.wait_for_function(f"() => {props_js('vehicle')}.some(p => p.frame === {int(row['frame'])})", timeout=30000)
    t = truth[truth["object_id"] == "S02"].iloc[0]
    from geoloc import geodesy

    lat, lon = geodesy.latlon_from_utm33(float(t["e_utm33"]), float(t["n_utm33"]))
    fr.evaluate(f"() => geolocLiveMap.map.setView([{float(lat)}, {float(lon)}], 19.5, {{animate: false}})")
    fr.wait_for_function("() => geolocLiveMap.map.getZoom() === 19.5", timeout=30000)
    before = map_view(fr)
    fr.evaluate("""() => { window.__seenAt = null; const t = setInterval(() => {
        if (geolocLiveMap.count('estimates') >= 1) { window.__seenAt = Date.now(); clearInterval(t); } }, 5); }""")
    tab.wait_canvas_changed(before_frame, f"frame {int(row['frame'])} on the screen")
    x, y = tab.screen_xy(float(row["u"]), float(row["v"]))
    tab.page.mouse.move(x, y)
    t0 = tab.page.evaluate("() => Date.now()")
    tab.page.mouse.click(x, y)
    fr.wait_for_function("() => window.__seenAt !== null", timeout=5000, polling=20)
    elapsed = (fr.evaluate("() => window.__seenAt") - t0) / 1000.0
    import datetime as _dt
    saved = _dt.datetime.fromisoformat(app.ws.flow.session.last_saved).timestamp() * 1000 - t0
    print(f"\nclick in the frame -> estimate on the map: {elapsed * 1000:.0f} ms (committed after {saved:.0f} ms)")
    # the 1 s target is measured by benchmarks/map.py: a test on a loaded machine asserts no time
    assert map_view(fr) == before  # zoom and centre untouched
    tab.text("Saved: new object #1")
    est = fr.evaluate(f"() => {props_js('estimates')}")
    assert any(p["object_id"] == 1 and p["selected"] for p in est)

    # a second observation from further away, then the screenshot of the app with its map
    row2 = _pick(e2e, demo_recording, "S02", near_m=16.0)
    tab.goto_frame(int(row2["frame"]))
    tab.wait_fitted()
    tab.click_pixel(float(row2["u"]), float(row2["v"]))
    tab.text("#1 now 2 obs")
    fr.wait_for_function(f"() => {props_js('estimates')}.some(p => p.n_obs === 2)", timeout=30000)
    for k in ("S01", "S03"):
        annotate(tab.cs, demo_recording, e2e, k)
    fr.wait_for_function("() => geolocLiveMap.count('estimates') === 3", timeout=30000)
    tab.cs.select(1, jump=True)
    best = app.ws.flow.view().best_frame(1)
    wait_until(lambda: (tab.cs.state.camera, tab.cs.state.frame) == best, f"the jump to #1's best frame {best}")
    assert tab.cs.pump.wait_idle(30)
    veh = fr.evaluate(f"() => {props_js('vehicle')}.length")
    assert veh == 2
    fr.wait_for_function(f"() => {props_js('vehicle')}.some(p => p.frame === {best[1]})", timeout=30000)
    v = fr.evaluate("() => { const it = Object.values(geolocLiveMap.items.vehicle).find(i => i.layer.getLatLng); "
                    "const ll = it.layer.getLatLng(); return [ll.lat, ll.lng]; }")
    # the view: the vehicle and the three objects
    pts = [[v[0], v[1]]] + [[f.lat, f.lon] for f in app.ws.flow.fused.values()]
    fr.evaluate(f"() => geolocLiveMap.map.fitBounds({json.dumps(pts)}, {{padding: [18, 18], animate: false}})")
    shot = tmp_path / "app_map.png"
    shot.write_bytes(tab.wait_screen_settled())  # software rendering draws a few frames per second
    e2e.copy_screenshot(shot, "app_map.png")


@pytest.mark.screenshot
def test_map_click_selects_and_reviewer_confirms_with_the_keyboard(tab_factory, app, demo_recording, e2e, tmp_path):
    tab = tab_factory("ola", viewport=(1680, 1050))
    tab.text("All changes saved")
    tab.wait_fitted()
    cs = tab.cs
    ids = [annotate(cs, demo_recording, e2e, k) for k in ("S01", "S02", "S03")]
    cs.select(None)
    fr = map_frame(tab)
    fr.wait_for_function("() => geolocLiveMap.count('estimates') === 3", timeout=30000)

    # click estimate #2 on the map: the app selects it and jumps to its best frame
    f2 = app.ws.flow.fused[ids[1]]
    fr.evaluate(f"() => geolocLiveMap.map.setView([{f2.lat}, {f2.lon}], 20, {{animate: false}})")
    fr.wait_for_function("() => geolocLiveMap.map.getZoom() === 20", timeout=30000)
    x, y = estimate_screen_xy(tab, fr, ids[1])
    tab.page.mouse.click(x, y)
    tab.text(f"Editing #{ids[1]}")
    wait_until(lambda: (cs.state.camera, cs.state.frame) == app.ws.flow.view().best_frame(ids[1]),
               "the jump to its best frame")
    assert cs.state.selected == ids[1] and (cs.state.camera, cs.state.frame) == app.ws.flow.view().best_frame(ids[1])

    # reviewer mode: V shows the next object needing review, C confirms it and moves on
    app.ws.review(cs.state, ids[2], "submit")  # S03 was sent for review: it comes first
    tab.page.get_by_role("tab", name="Review").click()
    tab.page.get_by_role("button", name=re.compile("^Start reviewer mode")).click()
    tab.text(f"Reviewing #{ids[2]}")
    f3 = app.ws.flow.fused[ids[2]]
    fr.wait_for_function(f"() => geolocLiveMap.map.getZoom() === 19 && "
                         f"Math.abs(geolocLiveMap.map.getCenter().lat - {f3.lat}) < 1e-7", timeout=30000)
    assert all(cs.state.overlays.values())
    tab.page.evaluate("() => document.activeElement && document.activeElement.blur()")  # keys go to the app
    tab.page.keyboard.press("c")
    wait_until(lambda: app.ws.flow.session.objects[ids[2]].review_status == "confirmed", "the C key's confirmation")
    o = app.ws.flow.session.objects[ids[2]]
    assert o.review_status == "confirmed" and o.reviewed_by == "ola"
    tab.text(f"#{ids[2]} confirm → confirmed")
    tab.text(f"Reviewing #{ids[0]}")  # the next one, a draft, along the drive from S03: back to the start
    audit = app.ws.flow.session.audit_log()
    row = audit[audit["what"] == "object.review"].iloc[-1]
    assert row["analyst"] == "ola" and json.loads(row["new"])["review_status"] == "confirmed"
    # the map colours it as confirmed
    fr.wait_for_function(f"() => {props_js('estimates')}.some(p => p.object_id === {ids[2]} && "
                         "p.review_status === 'confirmed')", timeout=30000)
    # a colleague's remark on the object under review shows in its thread
    from annotator.state import ClientState

    app.ws.comment(ClientState(99, cs.state.camera, analyst="kari"), ids[0], "Base partly hidden by grass here")
    cs.refresh()
    tab.text("Base partly hidden by grass here")
    tab.page.locator("iframe.geoloc-map-frame").scroll_into_view_if_needed()
    shot = tmp_path / "reviewer.png"
    shot.write_bytes(tab.wait_screen_settled())  # software rendering draws a few frames per second
    e2e.copy_screenshot(shot, "reviewer.png")


def test_nvdb_report_and_estimates_download_from_the_export_tab(tab_factory, app, demo_recording, e2e):
    tab = tab_factory("per")
    tab.text("All changes saved")
    cs = tab.cs
    ids = {k: annotate(cs, demo_recording, e2e, k) for k in ("S01", "S02", "S03")}
    for oid in ids.values():
        app.ws.review(cs.state, oid, "confirm")
    tab.page.get_by_role("tab", name="Export").click()
    link = tab.page.get_by_role("link", name="NVDB correction report (zip)")
    with tab.page.expect_download(timeout=30000) as dl:
        link.click()
    d = dl.value
    assert d.suggested_filename.startswith("nvdb_report_") and d.suggested_filename.endswith(".zip")
    with open(d.path(), "rb") as fh:
        data = fh.read()
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        names = {n.split("/", 1)[1]: n for n in z.namelist()}
        # every file extracts readable (unzip applies the stored mode: they were 0600, as their temporary copies)
        modes = {i.filename: oct((i.external_attr >> 16) & 0o7777) for i in z.infolist()}
        assert set(modes.values()) == {oct(0o644)}, modes
        assert {"nvdb_corrections.geojson", "nvdb_review.csv", "missing_in_nvdb.geojson", "not_seen.csv",
                "README.txt", "error_vs_distance.png"} <= set(names)
        corr = json.loads(z.read(names["nvdb_corrections.geojson"]))
        review = pd.read_csv(io.BytesIO(z.read(names["nvdb_review.csv"])))
        raw_ids = pd.read_csv(io.BytesIO(z.read(names["nvdb_review.csv"])), dtype=str)["object_id"].dropna()
        missing = json.loads(z.read(names["missing_in_nvdb.geojson"]))
    # object ids as written: 3, not 3.0 (a float id is not the analyst's id)
    assert len(raw_ids) >= 3 and raw_ids.str.fullmatch(r"\d+").all(), list(raw_ids)
    assert all(isinstance(f["properties"]["object_id"], int) for f in missing["features"])
    assert corr["type"] == "FeatureCollection" and corr["crs"]["properties"]["name"].endswith("25833")
    assert len(review) >= 3 and (review["analyst"] == "per").any()
    for f in corr["features"]:
        assert f["properties"]["operation"] == "CORRECT" and "per" in f["properties"]["comment"]
    with tab.page.expect_download(timeout=30000) as dl:
        tab.page.get_by_role("link", name="Estimates, GeoJSON (WGS84)").click()
    fc = json.loads(open(dl.value.path(), "rb").read())
    assert fc["type"] == "FeatureCollection" and "crs" not in fc and len(fc["features"]) == 3
    assert all(f["properties"]["review_status"] == "confirmed" for f in fc["features"])
    assert all(f["properties"]["error_m"] < 0.5 for f in fc["features"])
    audit = app.ws.flow.session.audit_log()
    assert {"export.report", "export.estimates"} <= set(audit["what"])
