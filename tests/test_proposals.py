"""Proposals in the app: tracked observations in the store (schema 4), proposals in the workflow (background,
per object, accepted / rejected, undone), and the app's overlay, panel line and keys."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest
from synth import new_workflow

from geoloc.errors import InputError
from geoloc.session import MIGRATIONS, SCHEMA_VERSION, Session


def est(lat=63.43, lon=10.39, sigma=0.1):
    return {"status": "ok", "lat": lat, "lon": lon, "distance_m": 10.0, "range_m": 10.5,
            "cov_ee": sigma**2 / 2, "cov_en": 0.0, "cov_nn": sigma**2 / 2}


@pytest.fixture
def store(tmp_path):
    s = Session(tmp_path / "session.sqlite")
    yield s
    s.close()


def _tracked(n, frame0=20, score=0.9):
    return [{"camera": "C3", "frame": frame0 + i, "t_us": 1000 * (frame0 + i), "u": 100.0 + i, "v": 800.0,
             "estimate": est(), "source": "tracked", "score": score} for i in range(n)]


def test_v3_file_migrates_to_the_newest_and_keeps_every_row(tmp_path):
    p = tmp_path / "v3.sqlite"
    c = sqlite3.connect(p)
    for v in (1, 2, 3):
        for stmt in MIGRATIONS[v]:
            c.execute(stmt)
    c.execute("PRAGMA user_version = 3")
    c.execute("INSERT INTO objects (kind, sign_code, note, created, created_by) VALUES ('sign', '302', '', 't', 'a')")
    for i in range(3):
        c.execute("INSERT INTO observations (object_id, camera, frame, t_us, u, v, analyst, created, status, lat, lon)"
                  " VALUES (1, 'C3', ?, ?, 10.0, 20.0, 'a', 't', 'ok', 63.4, 10.4)", (i, 1000 * i))
    c.commit()
    c.close()
    s = Session(p)
    assert s.schema_version == SCHEMA_VERSION >= 4
    assert len(s.observations) == 3
    assert {o.source for o in s.observations.values()} == {"clicked"}
    assert all(np.isnan(o.score) for o in s.observations.values())
    df = s.observations_frame()
    assert list(df["source"]) == ["clicked"] * 3 and df["score"].isna().all()
    s.close()


def test_stored_source_and_score_are_never_altered(store):
    ch = store.add_observations("kari", store.add_observation("kari", None, "C3", 1, 1, 5.0, 5.0, est()).object_id,
                                _tracked(2))
    c = sqlite3.connect(store.path)
    for stmt in ("UPDATE observations SET source = 'clicked' WHERE id = ?",
                 "UPDATE observations SET score = 0.1 WHERE id = ?", "UPDATE observations SET u = 1 WHERE id = ?"):
        with pytest.raises(sqlite3.IntegrityError, match="never altered"):
            c.execute(stmt, (ch.observation_id,))
    with pytest.raises(sqlite3.IntegrityError):
        c.execute("INSERT INTO observations (object_id, camera, frame, t_us, u, v, analyst, created, source) "
                  "VALUES (1, 'C3', 1, 1, 1, 1, 'a', 't', 'guessed')")
    c.close()


def test_add_observations_is_one_action_undone_at_once(store, tmp_path):
    first = store.add_observation("kari", None, "C3", 10, 10_000, 50.0, 700.0, est())
    oid = first.object_id
    ch = store.add_observations("kari", oid, _tracked(5, score=0.75))
    assert len(ch.audit_ids) == 5 and ch.objects == {oid}
    log = store.audit_log()
    assert log[log["action_id"] == ch.action_id]["what"].tolist() == ["observation.create"] * 5
    live = store.observations_of(oid)
    assert [o.source for o in live] == ["clicked"] + ["tracked"] * 5
    assert [o.score for o in live[1:]] == [0.75] * 5
    # on disk, as the mirror says
    s2 = Session(tmp_path / "session.sqlite", readonly=True)
    assert sorted((o.source, None if np.isnan(o.score) else o.score) for o in s2.observations.values()) == \
        [("clicked", None)] + [("tracked", 0.75)] * 5
    s2.close()
    store.undo("kari")
    assert [o.id for o in store.observations_of(oid)] == [first.observation_id]
    store.redo("kari")
    assert len(store.observations_of(oid)) == 6
    with pytest.raises(InputError):
        store.add_observations("kari", oid, [{**_tracked(1)[0], "source": "guessed"}])
    with pytest.raises(InputError):
        store.add_observations("kari", oid, [])
    assert len(store.observations_of(oid)) == 6


# ------------------------------------------------------------------------------------------------ the workflow

CAM = "C3_tricam120"


@pytest.fixture(scope="module")
def stretch(tmp_path_factory):
    """S04 approaching over 30 fps frames 380..417 of the demo (renumbered 0..37), rendered."""
    from test_assist import _short_demo

    rec = _short_demo(tmp_path_factory.mktemp("proposals") / "rec", 380, 417)
    yield rec
    rec.close()


@pytest.fixture
def flow(stretch, tmp_path):
    f = new_workflow(stretch, tmp_path)
    yield f
    f.close()


def _truth_click(rec, frame, oid="S04"):
    c = rec.clicks_truth
    return c[(c["object_id"] == oid) & (c["frame"] == frame)].iloc[0]


def test_a_click_brings_proposals_accepting_them_is_one_undoable_action(flow, stretch):
    r0 = _truth_click(stretch, 10)
    r = flow.add_click("kari", CAM, 10, float(r0["u"]), float(r0["v"]))
    assert r.ok
    oid = r.change.object_id
    assert flow.wait_proposals(120)
    props = flow.proposals_of(oid)
    assert len(props) >= 10 and 10 not in set(props["frame"])
    assert props["score"].between(0, 1).all()
    # each proposal is near the true base pixel of its frame
    c = stretch.clicks_truth[stretch.clicks_truth["object_id"] == "S04"].set_index("frame")
    err = np.hypot(props["u"].to_numpy() - c.loc[props["frame"], "u"].to_numpy(),
                   props["v"].to_numpy() - c.loc[props["frame"], "v"].to_numpy())
    assert np.median(err) < 2.0
    n = len(props)
    out = flow.accept_proposals("kari", oid)
    assert out.code == "proposals.accepted" and out.values["accepted"] == n and out.values["n_obs"] == 1 + n
    live = flow.session.observations_of(oid)
    assert len(live) == 1 + n and sorted(o.source for o in live) == ["clicked"] + ["tracked"] * n
    assert {o.score for o in live if o.source == "tracked"} <= set(props["score"])
    assert flow.fused[oid].n_obs == 1 + n
    log = flow.session.audit_log()
    assert (log["action_id"] == out.change.action_id).sum() == n
    assert len(flow.proposals_of(oid)) == 0  # those frames have observations now
    flow.undo_last("kari")  # one undo takes every accepted proposal back, and they are proposals again
    assert [o.source for o in flow.session.observations_of(oid)] == ["clicked"]
    assert flow.fused[oid].n_obs == 1 and len(flow.proposals_of(oid)) == n
    with pytest.raises(InputError):
        flow.accept_proposals("kari", oid, frames=[(CAM, 10)])  # the clicked frame has no proposal


def test_accept_one_frame_and_reject_one_frame(flow, stretch):
    r0 = _truth_click(stretch, 20)
    oid = flow.add_click("kari", CAM, 20, float(r0["u"]), float(r0["v"])).change.object_id
    assert flow.wait_proposals(120)
    frames = list(flow.proposals_of(oid)["frame"])
    a, b = int(frames[0]), int(frames[-1])
    flow.accept_proposals("kari", oid, frames=[(CAM, a)])
    assert sorted(o.frame for o in flow.session.observations_of(oid)) == sorted([20, a])
    assert flow.reject_proposal(oid, CAM, b, analyst="kari") == 1
    left = set(flow.proposals_of(oid)["frame"])
    assert a not in left and b not in left and len(left) == len(frames) - 2
    assert flow.reject_proposal(oid, CAM, b) == 0
    log = flow.session.audit_log()
    assert "proposal.reject" in set(log["what"])
    flow.accept_proposals("kari", oid)
    assert b not in {o.frame for o in flow.session.observations_of(oid)}  # rejected stays rejected


def test_auto_accept_stores_the_proposals_for_the_clicking_analyst(flow, stretch):
    flow.set_auto_accept("kari", True)
    r0 = _truth_click(stretch, 15)
    oid = flow.add_click("kari", CAM, 15, float(r0["u"]), float(r0["v"])).change.object_id
    assert flow.wait_proposals(120)
    live = flow.session.observations_of(oid)
    assert len(live) >= 10 and {o.analyst for o in live} == {"kari"}
    assert sum(o.source == "tracked" for o in live) == len(live) - 1
    assert "settings.update" in set(flow.session.audit_log()["what"])


def test_the_click_does_not_wait_for_proposals_and_a_newer_click_cancels_the_run(flow, stretch):
    import threading

    from waiting import wait_until

    started, runs, cancelled = threading.Event(), [], []

    def slow(object_id, analyst, cancel):  # stands in for geoloc.assist.propose: runs until cancelled
        runs.append(object_id)
        started.set()
        if len(runs) == 1:
            wait_until(cancel, "the newer click to cancel the run", timeout_s=60)
            cancelled.append(object_id)

    flow._proposer._fn = slow
    r0, r1 = _truth_click(stretch, 10), _truth_click(stretch, 12)
    oid = flow.add_click("kari", CAM, 10, float(r0["u"]), float(r0["v"])).change.object_id
    wait_until(started.is_set, "the first proposal run to start")
    r = flow.add_click("kari", CAM, 12, float(r1["u"]), float(r1["v"]), object_id=oid)  # returns while it runs
    assert r.ok and flow.fused[oid].n_obs == 2
    assert flow.wait_proposals(60)
    assert cancelled == [oid] and runs == [oid, oid]


# ------------------------------------------------------------------------------------------------ the app


def test_proposals_layer_rings_the_proposed_pixels_of_the_selected_object(flow, stretch):
    from annotator import overlays
    from annotator.state import ClientState

    r0 = _truth_click(stretch, 10)
    oid = flow.add_click("kari", CAM, 10, float(r0["u"]), float(r0["v"])).change.object_id
    assert flow.wait_proposals(120)
    p = flow.proposals_of(oid).iloc[0]
    st = ClientState(1, camera=CAM, frame=int(p["frame"]), selected=oid)
    layer = {L.name: L for L in overlays.compute(flow, st)}["proposals"]
    assert layer.marker == "ring" and np.allclose(layer.points, [[p["u"], p["v"]]])
    st.frame = 10  # the clicked frame has an observation, not a proposal
    assert "proposals" not in {L.name for L in overlays.compute(flow, st)}
    st.frame, st.selected = int(p["frame"]), None  # only the selected object's proposals are drawn
    assert "proposals" not in {L.name for L in overlays.compute(flow, st)}


def test_a_run_stopped_by_another_objects_click_runs_again_later():
    import threading

    from waiting import wait_until

    from geoloc.workflow import _Proposer

    calls, started = [], threading.Event()

    def fn(object_id, analyst, cancel):
        calls.append((object_id, analyst))
        if len(calls) == 1:
            started.set()
            wait_until(cancel, "the other object's click to stop the run", timeout_s=60)

    p = _Proposer(fn, settle_s=0.01)
    p.queue(1, "kari")
    wait_until(started.is_set, "the first run")
    p.queue(2, "ola")  # someone clicks another object: the run in flight gives way, and comes back after
    assert p.wait_idle(60)
    assert calls == [(1, "kari"), (2, "ola"), (1, "kari")]
    p.stop()
