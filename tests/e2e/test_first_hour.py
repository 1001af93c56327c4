"""In the browser: what stood in a new analyst's way in the first hour (undo across review, a new object's
sign code, the place after a reload, the small things), each checked through the page as an analyst meets it."""

from __future__ import annotations

import re

import numpy as np
import pytest
from live_map import live_map_frame
from waiting import wait_until

pytestmark = pytest.mark.filterwarnings("ignore:Queued a .* on a closed connection")


def _pick(e2e, recording, object_id, near_m=12.0):
    c = e2e.clicks_truth(recording, object_id)
    return c.iloc[int(np.argmin(np.abs(c["distance_m"].to_numpy() - near_m)))]


def _click_base(tab, e2e, recording, object_id, near_m=12.0, want="Saved: "):
    r = _pick(e2e, recording, object_id, near_m)
    tab.goto_frame(int(r["frame"]))
    tab.wait_fitted()
    tab.click_pixel(float(r["u"]), float(r["v"]))
    tab.text(want)
    assert tab.cs.wait_idle(30)
    return r


def test_new_object_starts_without_the_previous_code(tab_factory, app, demo_recording, e2e):
    """Point 7: N starts a new object with an empty sign code; the last code is offered, not set."""
    tab = tab_factory("kari")
    tab.text("All changes saved")
    cs = tab.cs
    cs.edit(sign_code="142")  # what choosing a code in the dropdown does while nothing is selected
    wait_until(lambda: tab.row_input("Sign code").input_value() == "142 Barn", "the code in the field")
    _click_base(tab, e2e, demo_recording, "S01", want="Saved: new object #1")
    assert app.ws.flow.session.objects[1].sign_code == "142"
    tab.page.keyboard.press("N")
    tab.text("The next click starts a new object")
    tab.text("The last new object had sign code")
    wait_until(lambda: tab.row_input("Sign code").input_value() == "(none)", "the Sign code field to be empty")
    assert tab.row_input("Code (free text)").input_value() == ""
    _click_base(tab, e2e, demo_recording, "S02", want="Saved: new object #2")
    assert app.ws.flow.session.objects[2].sign_code == ""


def test_undo_of_reviewed_work_asks_and_undo_anyway_is_audited(tab_factory, app, demo_recording, e2e):
    """Point 4: Ctrl+Z right after a confirm does not delete the confirmed object silently: the app says so and
    asks; "Keep it as reviewed" keeps it, "Undo anyway" undoes it and the audit log shows review.overridden."""
    tab = tab_factory("kari")
    tab.text("All changes saved")
    _click_base(tab, e2e, demo_recording, "S01", want="Saved: new object #1")
    cs = tab.cs
    app.ws.review(cs.state, 1, "submit")
    app.ws.review(cs.state, 1, "confirm")
    assert app.ws.flow.session.objects[1].review_status == "confirmed"
    tab.page.keyboard.press("Control+z")
    dialog = tab.page.get_by_role("dialog")
    dialog.get_by_text("Undo a reviewed change?").wait_for()
    assert "#1 (confirmed)" in dialog.inner_text()
    tab.text("Undo not done: it would change reviewed work")
    dialog.get_by_role("button", name="Keep it as reviewed").click()
    tab.text("Undo cancelled: the reviewed work is kept.")
    assert not app.ws.flow.session.objects[1].deleted and app.ws.flow.session.objects[1].review_status == "confirmed"

    tab.page.keyboard.press("Control+z")
    tab.page.get_by_role("dialog").get_by_role("button", name="Undo anyway").click()
    tab.text("Saved: undone")
    wait_until(lambda: app.ws.flow.session.objects[1].deleted, "the forced undo")
    log = app.ws.flow.session.audit_log()
    over = log[log["what"] == "review.overridden"]
    assert len(over) == 1 and int(over["entity_id"].iloc[0]) == 1 and over["analyst"].iloc[0] == "kari"


def test_reload_comes_back_to_the_frame_and_the_selection(tab_factory, app, demo_recording, e2e):
    """Point 8: a reload keeps the place: the same frame and the same selected object."""
    tab = tab_factory("kari")
    tab.text("All changes saved")
    r = _click_base(tab, e2e, demo_recording, "S02", want="Saved: new object #1")
    frame = int(r["frame"])
    assert frame > 0
    tab.load(lambda: tab.page.reload())
    tab.text("Analyst: kari")  # the name comes back from the browser
    tab.text(f"Frame {frame} /")
    cs = tab.cs
    wait_until(lambda: cs.state.frame == frame and cs.state.selected == 1, "the frame and the selection back")
    tab.text("Editing #1")
    wait_until(lambda: tab.row_input("Selected").input_value().startswith("#1"), "#1 in Selected")


def _map_frame(tab):
    return live_map_frame(tab.page, "the live map in the app")


def _annotate(cs, recording, e2e, object_id, distances=(9.0, 14.0)):
    cs.new_object()
    for d in distances:
        r = _pick(e2e, recording, object_id, d)
        cs.pump.request(int(r["frame"]), full=True)
        assert cs.pump.wait_idle(10)
        cs.on_pixel(float(r["u"]), float(r["v"]))
    return cs.state.selected


def test_first_map_click_opens_a_whole_popup_with_the_panels_figures(tab_factory, app, demo_recording, e2e):
    """Point 5: one click on an estimate selects it AND opens its popup, clear of the zoom buttons and inside the
    map; the popup has the NVDB offset, says "needs review" and shows sigma as the panel does. Point 9: clicks in
    the frame and on the map leave the console clean (the fixture fails the test on any console error)."""
    from annotator.text import fmt_m

    tab = tab_factory("kari")
    tab.text("All changes saved")
    cs = tab.cs
    for k in range(3):  # clicks in the frame through the page (each logged a console error before)
        _click_base(tab, e2e, demo_recording, "S05", near_m=10.0 + 2 * k)
    oid = _annotate(cs, demo_recording, e2e, "S02")
    app.ws.review(cs.state, oid, "submit")
    cs.select(None)
    offsets = app.ws.flow.nvdb_offsets()
    assert oid in offsets
    fr = _map_frame(tab)
    fr.wait_for_function(f"() => Object.values(geolocLiveMap.items.estimates).some(i => "
                         f"JSON.parse(i.json).properties.object_id === {oid})", timeout=30000)
    x, y = fr.evaluate(f"""() => {{ const it = Object.values(geolocLiveMap.items.estimates).find(
        i => JSON.parse(i.json).properties.object_id === {oid});
        const dot = it.layer.getLayers().find(l => l.options.className === "geoloc-estimate");
        const p = geolocLiveMap.map.latLngToContainerPoint(dot.getLatLng());
        const r = geolocLiveMap.map.getContainer().getBoundingClientRect(); return [r.left + p.x, r.top + p.y]; }}""")
    box = tab.page.locator("iframe.geoloc-map-frame").bounding_box()
    tab.page.mouse.click(box["x"] + x, box["y"] + y)
    wait_until(lambda: cs.state.selected == oid, "the map click's selection")
    tab.text(f"Editing #{oid}")
    fr.wait_for_function("() => document.querySelectorAll('.leaflet-popup-content').length > 0", timeout=30000)
    popup = fr.locator(".leaflet-popup-content")
    # it stays open after the selection redrew the estimate
    fr.wait_for_function(f"() => Object.values(geolocLiveMap.items.estimates).some(i => "
                         f"JSON.parse(i.json).properties.object_id === {oid} && "
                         "JSON.parse(i.json).properties.selected)",
                         timeout=30000)
    # the redrawn estimate's popup replaces the first (Leaflet fades the old one out for 0.2 s): one stays
    fr.wait_for_function("() => new Promise(r => setTimeout(() => r(true), 600))")
    fr.wait_for_function("() => document.querySelectorAll('.leaflet-popup-content').length === 1", timeout=30000)
    assert popup.count() == 1 and popup.is_visible()
    text = popup.inner_text()
    assert f"Object {oid}" in text
    assert "needs review" in text and "needs_review" not in text
    assert f"NVDB offset\t{fmt_m(offsets[oid])} m" in text, text
    f = app.ws.flow.fused[oid]
    assert f"sigma\t{fmt_m(f.sigma_m)} m" in text
    assert f"±{fmt_m(f.sigma_m)} m from {f.n_obs} obs" in tab.panel_text()
    # the whole popup is inside the map and clear of the zoom buttons
    pb = fr.locator(".leaflet-popup").bounding_box()
    mb = fr.locator(".leaflet-container").bounding_box()
    zb = fr.locator(".leaflet-control-zoom").bounding_box()
    assert pb["x"] >= mb["x"] and pb["y"] >= mb["y"], (pb, mb)
    assert pb["x"] + pb["width"] <= mb["x"] + mb["width"] and pb["y"] + pb["height"] <= mb["y"] + mb["height"]
    overlap_x = min(pb["x"] + pb["width"], zb["x"] + zb["width"]) - max(pb["x"], zb["x"])
    overlap_y = min(pb["y"] + pb["height"], zb["y"] + zb["height"]) - max(pb["y"], zb["y"])
    assert overlap_x <= 0 or overlap_y <= 0, (pb, zb)
    assert not tab.errors, tab.errors


def _choose(tab, label: str, option: str) -> None:
    """Pick `option` in the dropdown labelled `label`, as an analyst does (open it, click the option)."""
    tab.row_input(label).click()
    tab.page.get_by_role("option", name=option, exact=True).click()


def test_small_things(browser, app, demo_recording, e2e):
    """Point 10: the name dialog says why it stays open; Kind says "control marker" as the user guide does; the
    object list has a review column; a frame number beyond the end says so; a typed frame right after changing
    Kind is obeyed; after "send back" the reviewer is not told every object is confirmed."""
    from pathlib import Path

    tab = e2e.Tab(browser, app, None)
    try:
        dialog = tab.page.get_by_role("dialog")
        dialog.get_by_role("button", name="Start annotating").click()
        dialog.get_by_text("Type your name first").wait_for(timeout=30000)
        tab.enter_name("kari")
        tab.text("All changes saved")
        cs = tab.cs

        guide = (Path(__file__).resolve().parents[2] / "docs" / "user-guide.md").read_text()
        assert "control marker" in guide
        _choose(tab, "Kind", "control marker")
        box = tab.row_input("Frame")  # straight after changing Kind
        box.fill("40")
        box.press("Enter")
        tab.text("Frame 40 /")
        wait_until(lambda: cs.state.new_kind == "marker" and cs.state.frame == 40, "the kind and the frame")

        r = _click_base(tab, e2e, demo_recording, "M01", want="Saved: new object #1")
        assert app.ws.flow.session.objects[1].kind == "marker"
        table = tab.page.locator("table").filter(has_text="review").first
        table.wait_for(timeout=30000)
        assert "draft" in table.inner_text()

        n = app.ws.flow.cameras[cs.state.camera].n_frames
        box.fill("99999")
        box.press("Enter")
        tab.text(f"There is no frame 99999: {cs.state.camera} has frames 0-{n - 1}. Showing frame {n - 1}.")
        tab.text(f"Frame {n - 1} /")

        app.ws.review(cs.state, 1, "submit")
        tab.page.get_by_role("tab", name="Review").click()
        tab.page.get_by_role("button", name=re.compile("^Start reviewer mode")).click()
        tab.text("Reviewing #1")
        tab.page.locator("xpath=//label[normalize-space()='Comment']/ancestor::div[.//textarea][1]//textarea"
                         ).first.fill("the base is the other pole")
        wait_until(lambda: cs.side.review.comment.value == "the base is the other pole", "the comment typed")
        tab.page.evaluate("() => document.activeElement && document.activeElement.blur()")
        tab.page.keyboard.press("b")
        wait_until(lambda: app.ws.flow.session.objects[1].review_status == "draft", "the send back")
        tab.text("1 draft remains: 1 sent back to its annotator")
        assert "every object is confirmed" not in tab.panel_text()
        assert int(r["frame"]) >= 0
        assert not tab.errors, tab.errors
    finally:
        tab.close()


@pytest.mark.screenshot
@pytest.mark.parametrize("viewport", [(1280, 720), (1600, 900), (1920, 1080)])
def test_layout_leaves_the_frame_room_and_the_table_readable(tab_factory, app, demo_recording, e2e, tmp_path,
                                                              viewport):
    """Point 6: with both panels open the frame gets well over half the window at 1280x720 (it had 528 px), the
    object list keeps its columns apart with a long analyst name, and the Analysis plot can be read (the panel
    floats wide on request). Point 3: the labels in this default view sit beside the base, not on it."""
    name = "Kari Nordmann-Øvrebø Johansen"
    tab = tab_factory(name, viewport=viewport)
    tab.text("All changes saved")
    cs = tab.cs
    for k in ("S01", "S03"):
        _annotate(cs, demo_recording, e2e, k)
    r = _pick(e2e, demo_recording, "S02", 14.0)
    cs.select(None)
    tab.goto_frame(int(r["frame"]))
    tab.wait_fitted()
    tab.click_pixel(float(r["u"]), float(r["v"]))
    tab.text("Saved: new object #3")
    tab.wait_fitted()
    canvas = tab.canvas_box()
    assert canvas["width"] >= 0.55 * viewport[0], canvas  # 528 of 1280 px before
    # the object list: every cell padded, the figures right-aligned, no cell wider than its text needs
    gaps = tab.page.evaluate("""() => { const t = document.querySelector("table.geoloc-objects");
        const out = []; for (const tr of t.querySelectorAll("tr")) { const c = [...tr.children];
          for (let i = 1; i < c.length; i++) { const a = document.createRange(); a.selectNodeContents(c[i - 1]);
            const b = document.createRange(); b.selectNodeContents(c[i]);
            const ra = a.getBoundingClientRect(), rb = b.getBoundingClientRect();
            if (ra.width && rb.width) out.push(rb.left - ra.right); } } return out; }""")
    assert gaps and min(gaps) >= 6, gaps  # "0.230.09" was two cells' texts touching
    assert "Kari Nordma…" in tab.panel_text()
    # point 3: no label box of the default view within the clear radius of the clicked base
    from annotator import overlays as ov

    st = cs.state
    layers = ov.compute(app.ws.flow, st)
    ov.place_labels(layers, st.label_scale, (cs.geom.width, cs.geom.height))
    base = np.array([float(r["u"]), float(r["v"])])
    clear = ov.CLEAR_PX * st.label_scale
    for L in layers:
        for box in getattr(L, "label_boxes", np.zeros((0, 4))):
            if np.isfinite(box).all():
                nearest = np.clip(base, box[:2], box[2:])
                assert np.linalg.norm(nearest - base) >= clear - 1e-6, (L.name, box, base)
    tag = f"{viewport[0]}x{viewport[1]}"
    shot = tmp_path / f"layout-{tag}.png"
    shot.write_bytes(tab.wait_screen_settled())
    e2e.copy_screenshot(shot, f"layout-{tag}.png")

    tab.page.get_by_role("tab", name="Analysis").click()
    tab.page.get_by_role("button", name="Refresh plots").click()
    tab.text("Error per observation: n =")
    tab.page.get_by_role("button", name="Enlarge the panel to read the plot").click()
    tab.page.get_by_role("button", name="Narrow the panel again").wait_for(timeout=30000)

    def plot_width():
        imgs = [i.bounding_box() for i in tab.page.locator("img").all() if i.is_visible()]
        return max((b["width"] for b in imgs if b), default=0)

    wait_until(lambda: plot_width() >= min(700, 0.55 * viewport[0]), "the plot shown wide")
    shot = tmp_path / f"analysis-{tag}.png"
    shot.write_bytes(tab.wait_screen_settled())
    e2e.copy_screenshot(shot, f"analysis-{tag}.png")
    tab.page.get_by_role("button", name="Narrow the panel again").click()
    tab.page.get_by_role("button", name="Enlarge the panel to read the plot").wait_for(timeout=30000)
    wait_until(lambda: tab.canvas_box()["width"] >= 0.55 * viewport[0], "the panel narrow again")


LOAD_PROBE = """(() => {
  window.__probe = {fadedAt: null, panelAt: null};
  const seen = () => {
    for (const c of document.getElementsByTagName('canvas')) {
      if (parseFloat(c.style.opacity || '1') < 1) window.__probe.fadedAt = Date.now();
    }
    if (window.__probe.panelAt === null && document.body && document.body.textContent.includes('All changes saved'))
      window.__probe.panelAt = Date.now();
  };
  new MutationObserver(seen).observe(document, {subtree: true, childList: true, characterData: true,
                                                attributes: true, attributeFilter: ['style']});
})();"""


def test_page_load_draws_the_frame_first_then_the_panel_then_the_map(browser, app):
    """Point 1, the order (the times are the benchmark's, `benchmarks.annotator --page-load-only`): the canvas is
    never held back (viser's environment map kept it at 5 % opacity until its HDR image had loaded), the browser
    has drawn the frame before the first control of the panel arrives, and the map runs in a browser process of
    its own (another site: its layout and scripts do not take turns with the frame's canvas)."""
    from annotator.viser_page import FIRST_FRAME_KEY

    ctx = browser.new_context(viewport={"width": 1600, "height": 900})
    try:
        page = ctx.new_page()
        page.add_init_script(LOAD_PROBE)
        map_loads = []
        page.on("request", lambda r: "/map?client=" in r.url and map_loads.append(r.url))
        page.goto(app.url)
        page.get_by_text("All changes saved").first.wait_for(timeout=30000)
        # when the page drew the frame: answered by our script in the page (annotator.viser_page)
        drawn = wait_until(lambda: page.evaluate(f"localStorage.getItem({FIRST_FRAME_KEY!r})"), "the frame drawn")
        probe = page.evaluate("window.__probe")
        assert int(drawn) <= probe["panelAt"], "the panel arrived before the frame was drawn"
        # viser fades the canvas while its default environment map is on, i.e. until our "none" arrives
        assert probe["fadedAt"] is None or probe["fadedAt"] <= int(drawn), "the canvas was faded after the frame"
        frame = wait_until(lambda: next((f for f in page.frames if "/map?client=" in f.url), None), "the map frame")
        assert frame.url.startswith(f"http://localhost:{app.features.server.port}/map?client=")
        cdp = browser.new_browser_cdp_session()
        try:
            targets = wait_until(lambda: [t for t in cdp.send("Target.getTargets")["targetInfos"]
                                          if t["type"] == "iframe" and "/map?client=" in t["url"]] or None,
                                 "the map as an out-of-process frame")
        finally:
            cdp.detach()
        assert len(targets) == 1
        wait_until(lambda: frame.evaluate("() => !!(window.geolocLiveMap && geolocLiveMap.liveAt)"), "the map live",
                   30, interval_s=0.1)
        # the side panel's tabs come after the controls, into the tabs made with the map: the map is loaded once
        # (a tab group added beside it later remounted it, and the page loaded twice)
        page.get_by_text("Start reviewer mode").first.wait_for(timeout=30000)
        page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
        assert len(map_loads) == 1, map_loads
    finally:
        ctx.close()
