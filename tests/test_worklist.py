"""The NVDB worklist: NVDB signs in driving order with their best frame, clicks linked to an NVDB id,
"not present" / "skipped" marks, and what the report makes of them."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from geoloc.errors import InputError
from geoloc.project import world_to_pixel
from geoloc.worklist import next_item, plan_worklist, progress_text, suggest_frames, worklist_status


def test_plan_lists_seen_signs_in_driving_order_with_a_frame_that_shows_them(sim_rec, sim_flow):
    plan = sim_flow.worklist()
    pts = sim_flow.nvdb_data.points
    assert list(plan["nvdb_id"]) == ["1000", "1001", "1002"]  # the signs lie 21, 34 and 45 m along the drive
    assert (np.diff(plan["t_us"].to_numpy()) > 0).all()
    assert set(plan["status"]) == {"todo"} and plan["object_id"].isna().all()
    cam = sim_rec.rig.camera("C3_tricam120")
    for _, r in plan.iterrows():
        assert r["camera"] == "C3_tricam120"
        assert sim_rec.cameras[r["camera"]].t_us[r["frame"]] == r["t_us"]
        assert 0 <= r["u"] < cam.model.width and 0 <= r["v"] < cam.model.height
        assert 4.0 <= r["range_m"] <= 30.0
        # the pixel is the NVDB position projected at that frame
        p = pts[pts["nvdb_id"] == int(r["nvdb_id"])].iloc[0]
        uv, status, _ = world_to_pixel(sim_rec.rig, sim_rec.track, r["camera"], int(r["t_us"]), r["lat"], r["lon"])
        assert status[0] == 0 and np.allclose(uv[0], [r["u"], r["v"]], atol=1e-6)
        assert np.isclose(p["e_utm33"], r["e_utm33"])
    # the best frame is not at the edge of the visible span: closer to 12 m than the first frame seeing it
    assert (abs(plan["range_m"] - 12.0) < 6.0).all()


def test_sign_out_of_every_view_is_not_on_the_plan(sim_rec):
    pts = pd.DataFrame({"nvdb_id": [7], "e_utm33": [0.0], "n_utm33": [0.0], "sign_codes": ["302"]})
    assert len(plan_worklist(sim_rec.rig, sim_rec.track, sim_rec.cameras, pts)) == 0
    assert "No NVDB sign" in progress_text(plan_worklist(sim_rec.rig, sim_rec.track, sim_rec.cameras, pts))


def test_next_item_walks_todo_then_skipped_wrapping_around():
    items = pd.DataFrame({"nvdb_id": list("abcd"), "t_us": [10, 20, 30, 40],
                          "status": ["linked", "todo", "skipped", "todo"]})
    assert next_item(items) == 1
    assert next_item(items, after_t_us=20) == 3
    assert next_item(items, after_t_us=40) == 1  # wraps
    items.loc[[1, 3], "status"] = "not_present"
    assert next_item(items, after_t_us=0) == 2  # only the skipped one is left
    items.loc[2, "status"] = "linked"
    assert next_item(items) is None
    assert progress_text(items) == "4 NVDB signs: 2 found, 2 not present, 0 skipped, 0 to do"


def test_status_joins_links_and_marks_and_a_link_wins():
    plan = pd.DataFrame({"nvdb_id": ["1", "2", "3"], "t_us": [1, 2, 3]})
    s = worklist_status(plan, {"1": 5, "3": 9}, {"2": "not_present", "3": "skipped"})
    assert list(s["status"]) == ["linked", "not_present", "linked"]
    assert list(s["object_id"].astype("float").fillna(-1)) == [5, -1, 9]
    assert progress_text(s) == "3 NVDB signs: 2 found, 1 not present, 0 skipped, 0 to do"


def test_worklist_click_links_the_object_and_the_report_pairs_it_first(sim_rec, sim_flow, tmp_path):
    plan = sim_flow.worklist()
    first = plan.iloc[0]  # NVDB 1000 is 3 m off the real sign S1: a click on the real base links them anyway
    c = sim_rec.clicks_truth
    truth_px = c[(c["object_id"] == "S1") & (c["frame"] == int(first["frame"]))].iloc[0]
    res = sim_flow.worklist_click("kari", "1000", first["camera"], int(first["frame"]), truth_px["u"], truth_px["v"])
    assert res.ok, res.message
    obj = sim_flow.session.objects[res.change.object_id]
    assert obj.nvdb_id == "1000" and obj.sign_code == "302"  # the code starts as NVDB's
    w = sim_flow.worklist()
    assert w.iloc[0]["status"] == "linked" and int(w.iloc[0]["object_id"]) == obj.id
    # a second click from the worklist adds to the same object
    res2 = sim_flow.worklist_click("kari", "1000", first["camera"], int(first["frame"]) + 1,
                                   *c[(c["object_id"] == "S1") & (c["frame"] == int(first["frame"]) + 1)]
                                   .iloc[0][["u", "v"]])
    assert res2.change.object_id == obj.id and sim_flow.fused[obj.id].n_obs == 2
    sim_flow.mark_nvdb("kari", "1001", "not_present", note="no pole here")
    sim_flow.mark_nvdb("kari", "1002", "skipped")
    assert list(sim_flow.worklist()["status"]) == ["linked", "not_present", "skipped"]
    sim_flow.session.review("rita", obj.id, "confirm")
    out = tmp_path / "report"
    summary = sim_flow.write_report(out, "rita")
    assert summary["matched"] == 1 and summary["not_present"] == 1 and summary["skipped"] == 1
    rv = pd.read_csv(out / "nvdb_review.csv", dtype={"nvdb_id": str})
    row = rv[rv["nvdb_id"] == "1000"].iloc[0]
    assert "linked" in row["note"]
    assert rv[rv["nvdb_id"] == "1001"].iloc[0]["status"] == "not_present"
    assert "skipped in the NVDB worklist" in rv[rv["nvdb_id"] == "1002"].iloc[0]["note"]
    ns = pd.read_csv(out / "not_seen.csv", dtype={"nvdb_id": str}, keep_default_na=False)
    assert dict(zip(ns["nvdb_id"], ns["worklist_mark"], strict=True)) == {"1001": "not_present", "1002": "skipped"}
    assert "not there (worklist_mark not_present): 1" in (out / "README.txt").read_text()
    fc = json.loads((out / "nvdb_corrections.geojson").read_text())
    assert [f["properties"]["nvdb_id"] if "nvdb_id" in f["properties"] else f["properties"]["nvdbId"]
            for f in fc["features"]][:1] == [1000]  # 3 m off: corrected
    # undo takes the last mark back, and the report follows
    sim_flow.undo_last("kari")
    assert list(sim_flow.worklist()["status"]) == ["linked", "not_present", "todo"]


def test_worklist_refuses_unknown_signs_and_bad_marks(sim_flow):
    with pytest.raises(InputError, match="not on this drive's worklist"):
        sim_flow.mark_nvdb("kari", "424242", "skipped")
    with pytest.raises(InputError, match="mark must be"):
        sim_flow.mark_nvdb("kari", "1001", "gone")
    with pytest.raises(InputError, match="name"):
        sim_flow.mark_nvdb("", "1001", "skipped")
    assert sim_flow.session.nvdb_marks == {}


def test_link_without_the_worklist_still_pairs_across_a_large_offset():
    from geoloc.matching import match_estimates

    est = pd.DataFrame({"object_id": [1, 2], "e_utm33": [100.0, 300.0], "n_utm33": [0.0, 0.0],
                        "sign_code": ["302", "302"], "nvdb_link": ["", "11"]})
    pts = pd.DataFrame({"nvdb_id": [10, 11], "type_id": 95, "e_utm33": [101.0, 100.5], "n_utm33": [0.0, 0.0],
                        "skiltnummer": "", "versjon": 1})
    m = match_estimates(est, pts, radius_m=5.0)
    pairs = {int(r.object_id): int(r.nvdb_id) for r in m[m["outcome"] == "matched"].itertuples()}
    # object 2 is 200 m from NVDB 11 but linked to it; object 1 gets the other point
    assert pairs == {2: 11, 1: 10}
    assert bool(m[m["object_id"] == 2]["linked"].iloc[0])


def test_cli_prints_and_writes_the_worklist_with_the_session_marks(sim_rec, tmp_path):
    import subprocess
    import sys

    from annotator.app import open_workspace

    ws, lock = open_workspace(tmp_path / "s", sim_rec.path, say=lambda m: None)
    try:
        ws.flow.mark_nvdb("kari", "1001", "not_present")
    finally:
        ws.flow.close()
        lock.release()
    out = tmp_path / "wl.csv"
    run = subprocess.run([sys.executable, "-m", "geoloc.cli", "nvdb", "worklist", "--session", str(tmp_path / "s"),
                          "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "3 NVDB signs: 0 found, 1 not present, 0 skipped, 2 to do" in run.stderr
    wl = pd.read_csv(out, dtype={"nvdb_id": str}, keep_default_na=False)
    assert list(wl["nvdb_id"]) == ["1000", "1001", "1002"] and list(wl["status"]) == ["todo", "not_present", "todo"]
    bad = subprocess.run([sys.executable, "-m", "geoloc.cli", "nvdb", "worklist", "--session", str(tmp_path / "nope")],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "no such session" in bad.stderr


def test_suggested_frames_see_the_point_at_the_wanted_ranges_and_skip_the_clicked_ones(sim_rec):
    """Where to click an object again, from its own estimate: one frame per wanted range, best range first, each
    showing the point inside the image at about that range; frames already clicked are never suggested."""
    row = plan_worklist(sim_rec.rig, sim_rec.track, sim_rec.cameras, flow_points(sim_rec)).iloc[0]
    sug = suggest_frames(sim_rec.rig, sim_rec.track, sim_rec.cameras, row["lat"], row["lon"], ranges_m=(12.0, 8.0))
    assert len(sug) == 2 and len(set(sug["frame"])) == 2
    for (_, r), want in zip(sug.iterrows(), (12.0, 8.0), strict=True):
        uv, status, rng = world_to_pixel(sim_rec.rig, sim_rec.track, r["camera"], int(r["t_us"]), row["lat"],
                                         row["lon"])
        assert status[0] == 0 and np.allclose(uv[0], [r["u"], r["v"]]) and abs(rng[0] - r["range_m"]) < 1e-9
        assert abs(r["range_m"] - want) < 2.0
    again = suggest_frames(sim_rec.rig, sim_rec.track, sim_rec.cameras, row["lat"], row["lon"], ranges_m=(12.0,),
                           exclude=[(sug["camera"].iloc[0], int(sug["frame"].iloc[0]))])
    assert int(again["frame"].iloc[0]) != int(sug["frame"].iloc[0])
    far = suggest_frames(sim_rec.rig, sim_rec.track, sim_rec.cameras, row["lat"] + 1.0, row["lon"])  # 111 km away
    assert len(far) == 0


def flow_points(sim_rec):
    from geoloc.workflow import load_nvdb

    return load_nvdb(sim_rec.nvdb_dir).points


def test_proposal_summary_counts_the_reasons():
    from geoloc.assist import proposal_summary

    rows = pd.DataFrame({"status": ["proposed", "lost", "lost", "car_mask", "proposed", "fb_error"]})
    assert proposal_summary(rows) == {"examined": 6, "proposed": 2,
                                      "rejected": {"fb_error": 1, "car_mask": 1, "lost": 2}}
    assert proposal_summary(rows.iloc[:0]) == {"examined": 0, "proposed": 0, "rejected": {}}
