"""The session's read model (`geoloc.workflow.view.SessionView`): each object's observations in it, the readers
that are functions of it (Review, the error analysis, the worklist), and that nothing in it changes after it was
handed out."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

from geoloc.analysis import error_analysis, error_summary, error_tables, spread_table
from geoloc.errors import InputError
from geoloc.review import review_items


def _clicks(sim_flow, n: int, object_id=None, sign: int = 0):
    """`n` clicks on NVDB sign `sign`'s base at its best frame and the frames after it (a pixel apart), the first
    of a new object from the worklist (linked to that sign) unless `object_id`; the object's id."""
    r = sim_flow.worklist().iloc[sign]
    oid = object_id
    for k in range(n):
        where = (r["camera"], int(r["frame"]) + k % 3, float(r["u"]) + k, float(r["v"]))
        res = (sim_flow.add_click("Ada", *where, oid) if oid is not None
               else sim_flow.worklist_click("Ada", r["nvdb_id"], *where))
        assert res.ok, res.refusal
        oid = res.change.object_id
    sim_flow.wait_3d()
    return oid


def test_each_objects_observations_are_in_the_view_and_an_old_view_keeps_its_own(sim_flow):
    a = _clicks(sim_flow, 3)
    b = _clicks(sim_flow, 2, sign=1)
    v1 = sim_flow.view()
    assert sorted(v1.observations) == [a, b]
    obs = v1.observations_of(a)
    assert len(obs["id"]) == 3 and (obs["object_id"] == a).all() and (np.diff(obs["id"]) > 0).all()
    store = sim_flow.session.observations_of(a)
    assert list(obs["id"]) == [o.id for o in store] and list(obs["u"]) == [o.u for o in store]
    u_before = obs["u"].copy()

    _clicks(sim_flow, 2, object_id=a)  # the store grows the same buffers past what v1 holds
    v2 = sim_flow.view()
    assert v2 is not v1 and len(v2.observations_of(a)["id"]) == 5
    assert len(v1.observations_of(a)["id"]) == 3 and (v1.observations_of(a)["u"] == u_before).all()
    assert v2.observations_of(b) is v1.observations_of(b)  # an object no click touched: shared, not copied

    sim_flow.remove_observation("Ada", int(v2.observations_of(a)["id"][0]))
    v3 = sim_flow.view()
    assert len(v3.observations_of(a)["id"]) == 4 and len(v2.observations_of(a)["id"]) == 5

    newest = v3.latest_observations(a, 2)
    assert [o["id"] for o in newest] == list(v3.observations_of(a)["id"][::-1][:2])
    assert newest[0]["sigma_m"] == pytest.approx(np.sqrt(newest[0]["cov_ee"] + newest[0]["cov_nn"]))
    assert v3.observations_of(None)["id"].size == 0 and v3.observations_of(12345)["id"].size == 0

    sim_flow.remove_object("Ada", b)
    assert b not in sim_flow.view().observations and b in v3.observations


def test_nothing_a_view_holds_can_be_changed(sim_flow):
    a = _clicks(sim_flow, 2)
    v = sim_flow.view()
    with pytest.raises(dataclasses.FrozenInstanceError):
        v.objects[a].note = "changed behind the store's back"
    with pytest.raises(dataclasses.FrozenInstanceError):
        v.fused[a].lat = 0.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        v.estimates = pd.DataFrame()
    with pytest.raises(TypeError):
        v.objects[a] = None
    with pytest.raises(TypeError):
        v.observations[a] = {}
    with pytest.raises(TypeError):
        v.nvdb_marks["1000"] = "skipped"
    with pytest.raises(ValueError, match="read-only"):
        v.observations_of(a)["u"][0] = 1.0
    # a change in the store makes new records: the view handed out before keeps what it showed
    sim_flow.update_object("Ada", a, note="edited")
    assert v.objects[a].note == "" and sim_flow.view().objects[a].note == "edited"
    sim_flow.review_object("Rita", a, "confirm")
    assert v.objects[a].review_status == "draft" and sim_flow.view().objects[a].review_status == "confirmed"


def test_review_analysis_and_worklist_are_functions_of_the_view(sim_flow, sim_rec):
    a = _clicks(sim_flow, 3)
    b = _clicks(sim_flow, 1, sign=1)
    sim_flow.mark_nvdb("Ada", "1002", "not_present")
    v = sim_flow.view()

    # Review: the time of each object's most precise usable observation, which is also where the app jumps
    items = {i.object_id: i for i in review_items(v)}
    assert sorted(items) == [a, b]
    for oid in (a, b):
        obs = sim_flow.session.observations_of(oid)
        best = min(obs, key=lambda o: o.sigma_m)
        assert items[oid].t_us == best.t_us and items[oid].n_obs == v.fused[oid].n_obs > 0
        assert v.best_frame(oid) == (best.camera, best.frame)
    assert v.best_frame(None) is None

    # the error analysis: the same as over the store's tables
    res = error_analysis(v, sim_flow.truth, sim_flow.track)
    obs = sim_flow.session.observations_frame().sort_values("observation_id").reset_index(drop=True)
    pd.testing.assert_frame_equal(v.observations_frame(), obs, check_dtype=False)
    fused = v.estimates[["object_id", "error_m", "truth_id"]]
    per_obs, _ = error_tables(obs, fused, sim_flow.truth, sim_flow.track, sim_flow.latency_ms)
    assert res["errors"]["per observation"] == error_summary(per_obs["error_m"])
    pd.testing.assert_frame_equal(res["spread"], spread_table(obs))
    assert {"spread.png"} <= set(res["pngs"])

    # the worklist: links and marks from the view
    wl = sim_flow.worklist().set_index("nvdb_id")
    assert wl.loc["1000", "status"] == "linked" and wl.loc["1000", "object_id"] == a
    assert wl.loc["1001", "object_id"] == b and wl.loc["1002", "status"] == "not_present"
    assert dict(v.nvdb_marks) == {"1002": "not_present"}


def test_the_report_uses_the_workflows_sign_points(sim_flow, tmp_path, monkeypatch):
    a = _clicks(sim_flow, 3)
    sim_flow.review_object("Rita", a, "confirm")
    import geoloc.report

    def join_again(_signs):
        raise AssertionError("the report joined the NVDB sign points again")

    monkeypatch.setattr(geoloc.report, "sign_points", join_again)
    summary = sim_flow.write_report(tmp_path / "report", analyst="Rita")
    assert summary["matched"] == 1 and summary["nvdb_sign_points"] == len(sim_flow.nvdb_data.points)


def test_check_analyst_is_the_input_error_of_every_write(sim_flow):
    with pytest.raises(InputError):
        sim_flow.check_analyst("")
    sim_flow.check_analyst("Ada")


def test_the_nvdb_join_is_made_once_per_view_and_only_when_read(sim_flow):
    """A click's redraw reads the objects, their fused rows and the object list, none of which shows an NVDB
    offset: building a view must not match every estimate with NVDB (it cost more than the rest of a click);
    reading the estimates or the matches does, once per view however many read them."""
    from geoloc.workflow import build_view

    oid = _clicks(sim_flow, 3)
    calls = []

    def match(placed):
        calls.append(len(placed))
        return sim_flow.nvdb_matches(placed)

    base = sim_flow.view()
    v = build_view(("test",), dict(base.objects), dict(base.fused), match)
    rows = v.estimates_without_nvdb()
    assert not calls and rows["object_id"].tolist() == [oid] and np.isnan(rows["nvdb_offset_m"]).all()
    assert oid in v.fused and v.object(oid) is not None
    assert not calls
    e, m = v.estimates, v.matches
    assert calls == [1] and v.estimates is e and v.matches is m
    assert np.isfinite(e["nvdb_offset_m"]).all() and (m["outcome"] == "matched").sum() == 1
    assert np.isnan(rows["nvdb_offset_m"]).all()  # the join did not write into the table handed out before
    assert sim_flow.object_rows(nvdb_offsets=False)[0]["id"] == oid
