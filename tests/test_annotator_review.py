"""The side panel of a running app (map, review, analysis, export) through a real websocket client, no browser:
comments and review statuses in the store and the audit log, reviewer mode by keyboard command, map clicks over
HTTP, filters of the object list, the error analysis and the latency button; and the store's comment migration."""

from __future__ import annotations

import json
import sqlite3
import urllib.error
import urllib.request

import pandas as pd
import pytest
from waiting import wait_until

from annotator.app import start
from annotator.testing import WsClient, make_recording
from annotator.text import md as escaped
from geoloc.errors import InputError
from geoloc.session import MIGRATIONS, SCHEMA_VERSION, Session

pytestmark = pytest.mark.filterwarnings("ignore:Queued a .* on a closed connection")


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return make_recording(tmp_path_factory.mktemp("rec") / "recording", n_frames=30)


def wait_session(app, n=1, timeout=30.0):
    def started():
        sessions = app.clients.all()
        ok = len(sessions) >= n and all(s.started.is_set() and s.side is not None for s in sessions)
        return sessions if ok else None

    s = wait_until(started, f"{n} started client session(s) with their side panel", timeout)[-1]
    assert s.pump.wait_idle(30)
    return s


@pytest.fixture
def running(recording, tmp_path):
    app = start(tmp_path / "session", recording, port=0, say=lambda m: None)
    client = WsClient(app.url)
    client.ready()
    cs = wait_session(app)
    cs.set_analyst("kari", remember=False)
    yield app, cs, client
    client.close()
    app.stop()


def clicks(recording, object_id, n=2):
    c = pd.read_csv(recording / "clicks_truth.csv")
    c = c[(c["object_id"] == object_id) & (c["distance_m"] > 6)].sort_values("distance_m")
    return c.iloc[:: max(1, len(c) // n)].head(n)


def annotate(cs, recording, object_id, n=2):
    """Click a truth object's base pixel in n frames, as the analyst would, through the tab."""
    cs.new_object()
    cs.state.new_kind = "marker" if object_id.startswith("M") else "sign"
    for _, r in clicks(recording, object_id, n).iterrows():
        cs.pump.request(int(r["frame"]), full=True)
        assert cs.pump.wait_idle(10)
        cs.on_pixel(float(r["u"]), float(r["v"]))
    return cs.state.selected


def until(pred, timeout=30.0, what="the condition"):
    return wait_until(pred, what, timeout)


def test_store_comments_reviews_and_migration(tmp_path):
    s = Session(tmp_path / "s.sqlite")
    oid = s.create_object("kari", "sign", "362").object_id
    with pytest.raises(InputError, match="reason"):
        s.review("ola", oid, "reject")
    s.review("ola", oid, "submit")
    s.add_comment("ola", oid, "base hidden by snow?")
    s.review("per", oid, "send_back", comment="use frame 40, the base is visible there")
    s.review("kari", oid, "submit")
    s.review("per", oid, "reject", reason="not a sign: a reflector post")
    o = s.objects[oid]
    assert (o.review_status, o.reviewed_by, o.review_reason) == ("rejected", "per", "not a sign: a reflector post")
    thread = s.comments_of(oid)
    assert [(c.author, c.kind) for c in thread] == [("ola", "comment"), ("per", "send_back"), ("per", "reject")]
    assert thread[2].text == "Rejected: not a sign: a reflector post"
    audit = s.audit_log()
    assert list(audit["what"][1:]) == ["object.review", "comment.create", "object.review", "comment.create",
                                       "object.review", "object.review", "comment.create"]
    # review actions are not the analyst's undo history
    with pytest.raises(InputError):
        s.undo("per")
    s.close()
    # comments survive a reopen and are append-only
    s = Session(tmp_path / "s.sqlite")
    assert [c.text for c in s.comments_of(oid)] == [c.text for c in thread]
    with pytest.raises(sqlite3.DatabaseError, match="never"):
        s._db.execute("UPDATE comments SET text = 'x'")
    with pytest.raises(sqlite3.DatabaseError, match="never"):
        s._db.execute("DELETE FROM comments")
    s.close()
    # a version-2 file (Annotator 1/2) gets the comments table, and keeps its objects
    db = tmp_path / "v2.sqlite"
    c = sqlite3.connect(db)
    for v in (1, 2):
        for stmt in MIGRATIONS[v]:
            c.execute(stmt)
    c.execute("PRAGMA user_version = 2")
    c.execute("INSERT INTO objects (kind, sign_code, note, created, created_by) VALUES ('sign', '302', '', 't', "
              "'kari')")
    c.commit()
    c.close()
    s = Session(db)
    assert s.schema_version == SCHEMA_VERSION >= 3 and len(s.live_objects()) == 1
    s.add_comment("kari", 1, "fine")
    assert len(s.comments_of(1)) == 1
    s.close()


def test_reviewer_mode_by_keyboard_commands(running, recording):
    app, cs, client = running
    ids = [annotate(cs, recording, k) for k in ("S1", "S2", "S3")]
    cs.select(ids[1])
    cs.side.review.submit()  # S2 goes to the reviewer first
    assert app.ws.flow.session.objects[ids[1]].review_status == "needs_review"
    cs.select(None)
    for k in cs.state.overlays:
        cs.state.overlays[k] = False
    client.wait_for(lambda: "Next object needing review" in client.commands)
    client.command("Next object needing review")
    best = app.ws.flow.view().best_frame(ids[1])
    until(lambda: cs.state.selected == ids[1] and (cs.state.camera, cs.state.frame) == best)  # its best frame
    until(lambda: all(cs.state.overlays.values()))  # every overlay on for the reviewer
    focus = until(lambda: app.features.server._focus_for(str(cs.state.client_id)))
    f = app.ws.flow.fused[ids[1]]
    assert focus["zoom"] == 19 and abs(focus["lat"] - f.lat) < 1e-9 and abs(focus["lon"] - f.lon) < 1e-9
    client.command("Confirm the object")
    until(lambda: app.ws.flow.session.objects[ids[1]].review_status == "confirmed")
    assert app.ws.flow.session.objects[ids[1]].reviewed_by == "kari"
    until(lambda: cs.state.selected == ids[2])  # then the drafts, on along the drive from S2: S3
    # the selection changes first, the "Reviewing #3" line comes last: a key pressed before it runs alongside the
    # confirm's tail, whose later message update replaces the refusal before viser sends it (viser keeps only the
    # newest pending update of an element). A reviewer presses the next key once the app shows the next object.
    until(lambda: client.markdown(escaped(f"Reviewing #{ids[2]} (")), what=f"the 'Reviewing #{ids[2]}' line")
    client.command("Reject the object (reason in Reason)")
    until(lambda: client.saw_markdown("needs a reason"))  # the refusal (a later status line may replace it)
    assert app.ws.flow.session.objects[ids[2]].review_status == "draft"
    client.set("Reason", "<script>x</script> not a sign")
    until(lambda: cs.side.review.reason.value.startswith("<script>"))
    client.command("Reject the object (reason in Reason)")
    until(lambda: app.ws.flow.session.objects[ids[2]].review_status == "rejected")
    until(lambda: cs.state.selected == ids[0])  # the end of the drive: back to its start, S1
    until(lambda: client.markdown(escaped(f"Reviewing #{ids[0]} (")), what=f"the 'Reviewing #{ids[0]}' line")
    client.set("Comment", "the base is behind the kerb: click where the pole meets the road")
    until(lambda: cs.side.review.comment.value.startswith("the base"))
    client.command("Send the object back (what to fix in Comment)")
    until(lambda: [c.kind for c in app.ws.flow.session.comments_of(ids[0])] == ["send_back"])
    assert app.ws.flow.session.objects[ids[0]].review_status == "draft"
    # the rejection reason shows in the thread, escaped
    cs.select(ids[2])
    md = client.wait_for(lambda: client.markdown(f"Comments on #{ids[2]}"))
    assert "&lt;script&gt;" in md and "<script>" not in md
    rows = app.ws.flow.session.audit_log()
    assert (rows["what"] == "object.review").sum() == 4 and set(rows[rows["what"] == "object.review"]["analyst"]) == {
        "kari"}
    # the keys are listed in the UI
    assert client.markdown("**C** confirm the object")


def test_a_confirmed_object_changed_later_goes_back_to_review(running, recording):
    app, cs, client = running
    oid = annotate(cs, recording, "S1", n=1)
    app.ws.review(cs.state, oid, "confirm")
    cs.select(oid)
    r = clicks(recording, "S1", n=3).iloc[-1]
    cs.pump.request(int(r["frame"]), full=True)
    assert cs.pump.wait_idle(10)
    cs.on_pixel(float(r["u"]), float(r["v"]))
    o = app.ws.flow.session.objects[oid]
    assert o.review_status == "needs_review" and o.reviewed_by == "kari"
    assert "after it was confirmed" in app.ws.flow.session.comments_of(oid)[-1].text


def test_map_click_over_http_selects_in_that_tab_and_jumps(running, recording):
    app, cs, client = running
    s1 = annotate(cs, recording, "S1")
    s2 = annotate(cs, recording, "S2")
    assert cs.state.selected == s2
    srv = app.features.server
    assert srv.bound_host == "127.0.0.1"  # the app's host
    tok = srv.client_token(cs.state.client_id)  # the tab's unguessable token, not its small integer id
    req = urllib.request.Request(srv.url + "/api/select", data=json.dumps(
        {"client": tok, "object_id": s1}).encode(), headers={"Content-Type": "application/json"})
    assert json.loads(urllib.request.urlopen(req, timeout=5).read()) == {"ok": True}
    until(lambda: cs.state.selected == s1 and (cs.state.camera, cs.state.frame) == app.ws.flow.view().best_frame(s1))
    # the map page of this tab is in the side panel, and the exports carry the tab's token
    cid = tok
    # on the server's other loopback name (a browser process of its own, MapServer.frame_host)
    assert f'src="http://localhost:{srv.port}/map?client={cid}"' in cs.side.map_html.content
    assert f"{srv.url}/download/nvdb-report?client={cid}" in cs.side.exports.content
    layers = json.loads(urllib.request.urlopen(srv.url + f"/api/layers.geojson?client={cid}", timeout=5).read())
    est = layers["layers"]["estimates"]["data"]["features"]
    assert [f["properties"]["object_id"] for f in est if f["properties"]["selected"]] == [s1]


def test_a_closed_tab_s_map_token_stops_working(running):
    app, cs, client = running
    srv = app.features.server
    url = srv.url + f"/api/layers.geojson?client={srv.client_token(cs.state.client_id)}"
    assert urllib.request.urlopen(url, timeout=10).status == 200
    client.close()
    until(lambda: app.clients.all() == [], what="the tab to disconnect")
    with pytest.raises(urllib.error.HTTPError) as exc:
        urllib.request.urlopen(url, timeout=10)
    assert exc.value.code == 403


def test_filters_narrow_the_object_list(running, recording):
    app, cs, client = running
    ids = {k: annotate(cs, recording, k) for k in ("S1", "M1", "S2")}
    app.ws.review(cs.state, ids["S2"], "confirm")
    rv = cs.side.review
    client.set("Status is", "confirmed")
    client.wait_for(lambda: client.markdown("**1 of 3 objects**"))
    client.set("Status is", "(any)")
    client.set("Kind is", "marker")
    client.wait_for(lambda: client.markdown("**1 of 3 objects**"))
    client.set("Kind is", "(any)")
    client.set("NVDB offset above", "2 m")  # S1 is 3 m off in NVDB
    client.wait_for(lambda: client.markdown("**1 of 3 objects**") and "NVDB offset" in rv.filter.describe())
    assert [r["id"] for r in rv.rows()] == [ids["S1"]]
    client.set("NVDB offset above", "(any)")
    client.set("Error above", "5 m")
    client.wait_for(lambda: client.markdown("**0 of 3 objects**"))
    client.set("Error above", "(any)")
    client.wait_for(lambda: client.markdown("**3 objects**"))


def test_analysis_plots_and_latency(running, recording):
    app, cs, client = running
    for k in ("S1", "S2", "S3"):
        annotate(cs, recording, k, n=3)
    an = cs.side.analysis
    client.press("Refresh plots")
    md = client.wait_for(lambda: client.markdown("Error per observation"), timeout=15)
    assert "n = **9**" in md and "median" in md and "p95" in md
    assert set(an.pngs) == {"error_vs_distance.png", "error_vs_speed.png", "spread.png"}
    until(lambda: an.image.image.shape[:2] == (600, 1000), timeout=15)  # the image lands just after the text
    client.press("Estimate latency from the clicks")
    # a straight drive at constant speed: the latency cannot be told, and the app says so instead of guessing
    client.wait_for(lambda: client.markdown("Not applied") or client.markdown("Estimated:"), timeout=30)
    est = an.latency
    assert est is not None
    if not est.observable:
        assert an.apply_btn.disabled
    before = len(app.ws.flow.session.observations)
    an.latency = type(est)(40.0, 5.0, True, 3, 9, 0.1, 0.2, "test")  # as if observable: apply it
    client.press("Apply the estimated latency to the session")
    until(lambda: app.ws.flow.latency_ms == 40.0, timeout=10)
    assert len(app.ws.flow.session.observations) == before  # estimates recomputed from the same stored pixels
    assert (app.ws.flow.session.audit_log()["what"] == "settings.update").any()
