"""Campaigns (geoloc.campaign, `geoloc campaign`): grouping across drives, the random-effects fusion, conflicts to
review, the folder format, the report from a campaign, and bad input. Real SQLite sessions, no mocks."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from geoloc import campaign as cp
from geoloc import geodesy
from geoloc.cli import main
from geoloc.errors import InputError
from geoloc.session import Session, write_config

E0, N0 = 270500.0, 7041700.0
# four signs: two with the same code 8 m apart across the road, and two plates on one post 0.4 m apart
SIGNS = {"A": (0.0, 0.0, "516"), "B": (8.0, 0.0, "516"), "C": (30.0, 1.0, "362.50"), "D": (30.4, 1.0, "808")}


def make_session(folder, objects, analyst="ana", recording=None):
    """A real session: per object (sign_code, e, n, sigma_m[, review_status[, kind]]) one observation whose
    estimate is that position with covariance sigma^2/2 per axis (so the object's fused sigma_m is sigma)."""
    folder.mkdir(parents=True, exist_ok=True)
    if recording is not None:
        write_config(folder, recording)
    s = Session(folder / "session.sqlite")
    ids = []
    for ob in objects:
        code, e, n, sig = ob[:4]
        status = ob[4] if len(ob) > 4 else "draft"
        kind = ob[5] if len(ob) > 5 else "sign"
        lat, lon = geodesy.latlon_from_utm33(np.array([e]), np.array([n]))
        est = {"status": "ok", "lat": float(lat[0]), "lon": float(lon[0]), "distance_m": 12.0, "range_m": 12.0,
               "cov_ee": sig**2 / 2, "cov_en": 0.0, "cov_nn": sig**2 / 2}
        if np.isnan(e):
            est.update(status="above_horizon", lat=float("nan"), lon=float("nan"))
        ch = s.add_observation(analyst, None, "C3_tricam120", 10, 1_000_000, 900.0, 700.0, est,
                               {"kind": kind, "sign_code": code})
        ids.append(ch.object_id)
        if status in ("confirmed", "rejected"):
            s.set_review("rita", ch.object_id, status, reason="not a sign" if status == "rejected" else "")
    s.close()
    return folder, ids


def drive(tmp_path, name, offset=(0.0, 0.0), sigma=0.05, skip=(), codes=None, extra=(), status="draft"):
    """A drive over SIGNS with the drive's own shift (its latency/calibration error)."""
    objs = []
    for k, (e, n, code) in SIGNS.items():
        if k in skip:
            continue
        objs.append(((codes or {}).get(k, code), E0 + e + offset[0], N0 + n + offset[1], sigma, status))
    objs += list(extra)
    return make_session(tmp_path / name, objs, analyst=f"analyst_{name}")[0]


def groups_of(c: cp.Campaign) -> dict[str, set]:
    m = c.members[c.members["sign_id"] != ""]
    return {sid: set(zip(g["session"], g["sign_code"], strict=True)) for sid, g in m.groupby("sign_id")}


def test_same_signs_on_three_drives_become_one_each_and_close_signs_stay_apart(tmp_path):
    shifts = [(0.10, 0.0), (-0.10, 0.05), (0.0, -0.05)]
    ds = [drive(tmp_path, f"d{k}", s) for k, s in enumerate(shifts)]
    c = cp.merge(ds)
    assert len(c.signs) == 4 and (c.signs["n_drives"] == 3).all() and (c.signs["status"] == "ok").all()
    for members in groups_of(c).values():  # every sign: one object of each drive, all with the same code
        assert {s for s, _ in members} == {"d0", "d1", "d2"} and len({code for _, code in members}) == 1
    by_code_pos = c.signs.sort_values(["e_utm33"]).reset_index(drop=True)
    want = sorted((E0 + e, N0 + n, code) for e, n, code in SIGNS.values())
    mean_shift = np.mean(shifts, axis=0)
    for (we, wn, code), (_, r) in zip(want, by_code_pos.iterrows(), strict=True):
        assert r["sign_code"] == code
        assert abs(r["e_utm33"] - (we + mean_shift[0])) < 1e-6 and abs(r["n_utm33"] - (wn + mean_shift[1])) < 1e-6
        assert r["drives"] == "d0;d1;d2"
    # the drives scatter by ~0.1 m although each claims 5 cm: the between-drive term is seen and used
    tau = c.meta["between_drive_sigma_m"]
    assert 0.03 < tau < 0.2
    w = 1 / (0.05**2 / 2 + tau**2)
    assert np.allclose(c.signs["sigma_m"], np.sqrt(2 / (3 * w)))
    assert (c.signs["sigma_m"] > 0.05 / np.sqrt(3)).all()  # not the overconfident independent-noise answer


def test_random_effects_sigma_is_honest_over_many_drives(tmp_path):
    """20 drives whose shared error (0.3 m per axis) is far above their own sigma (3 cm): tau is recovered, the
    fused sigma is about tau*sqrt(2/20), and the fused error is within it."""
    rng = np.random.default_rng(7)
    ds = [drive(tmp_path, f"d{k:02d}", tuple(rng.normal(0, 0.3, 2)), sigma=0.03) for k in range(20)]
    c = cp.merge(ds)
    assert len(c.signs) == 4 and (c.signs["n_drives"] == 20).all()
    tau = c.meta["between_drive_sigma_m"]
    assert 0.2 < tau < 0.42
    assert np.allclose(c.signs["sigma_m"], np.sqrt(2 / 20 * (0.03**2 / 2 + tau**2)), rtol=1e-6)
    truth = np.array([(E0 + e, N0 + n) for e, n, _ in SIGNS.values()])
    err = [np.hypot(*(truth - (r["e_utm33"], r["n_utm33"])).T).min() for _, r in c.signs.iterrows()]
    assert max(err) < 3 * c.signs["sigma_m"].max()
    assert (c.signs["spread_m"] > 0.25).all()  # the between-drive spread is reported per sign


def test_missed_and_extra_signs_rejected_and_unlocated_objects(tmp_path):
    d0 = drive(tmp_path, "d0")
    d1 = drive(tmp_path, "d1", (0.05, 0.0), skip=("C",),
               extra=[("142", E0 + 60, N0, 0.05), ("302", E0 + 70, N0, 0.05, "rejected"),
                      ("202", float("nan"), float("nan"), 0.05)])
    d2 = drive(tmp_path, "d2", (0.0, 0.05), skip=("C", "D"))
    c = cp.merge([d0, d1, d2])
    s = c.signs.set_index("sign_code").sort_index()  # unsorted and non-unique, pandas 2.2 returns Series
    assert s.loc["516", "n_drives"].tolist() == [3, 3]
    assert s.loc["362.50", "n_drives"] == 1 and s.loc["362.50", "status"] == "single_drive"
    assert s.loc["808", "n_drives"] == 2 and s.loc["808", "drives"] == "d0;d1"
    assert s.loc["142", "status"] == "single_drive" and np.isnan(s.loc["142", "spread_m"])
    m = c.members.set_index(["session", "sign_code"]).sort_index()  # unsorted, pandas 2.2 returns a Series
    assert m.loc[[("d1", "302")], "role"].iloc[0] == "rejected" and m.loc[[("d1", "302")], "sign_id"].iloc[0] == ""
    assert m.loc[[("d1", "202")], "role"].iloc[0] == "no_position"
    assert "302" not in set(c.signs["sign_code"]) and len(c.members) == 4 + 6 + 2
    # a sign seen once keeps its drive's sigma inflated by the between-drive term
    tau = c.meta["between_drive_sigma_m"]
    assert s.loc["142", "sigma_m"] == pytest.approx(np.sqrt(0.05**2 + 2 * tau**2))


def test_conflicts_go_to_review(tmp_path):
    """A drive that typed another code, and a drive 0.9 m off where the others agree within a few cm."""
    ds = [drive(tmp_path, f"d{k}", (0.02 * k, -0.01 * k), sigma=0.05) for k in range(5)]
    ds.append(drive(tmp_path, "wrongcode", (0.01, 0.0), codes={"C": "362"}, skip=("D",)))  # 362 ~ 362.50: agree
    ds.append(drive(tmp_path, "typo", (0.0, 0.01), codes={"A": "518"}))
    ds.append(drive(tmp_path, "off", (0.0, 0.0), skip=("A", "B", "D"),
                    extra=[("516", E0 + 8.9, N0, 0.05)]))  # B 0.9 m off; its C is fine
    c = cp.merge(ds)
    assert len(c.signs) == 4
    s = c.signs.set_index("sign_id")
    a = s[s["drives"].str.contains("typo") & (s["e_utm33"] < E0 + 1)].iloc[0]
    assert a["status"] == "review" and a["conflicts"] == "codes_disagree" and a["review_status"] == "needs_review"
    assert a["sign_code"] == "516"  # the majority's code
    b = s[(s["e_utm33"] > E0 + 7) & (s["e_utm33"] < E0 + 9)].iloc[0]
    assert "spread_beyond_3_sigma" in b["conflicts"] and b["n_drives"] == 8
    assert abs(b["e_utm33"] - (E0 + 8.02)) < 0.05  # the outlier is left out of the fused position
    cc = s[s["sign_code"] == "362.50"].iloc[0]
    assert cc["status"] == "ok"  # "362" and "362.50" agree
    r = c.review.set_index("conflict")
    assert set(r.index) == {"codes_disagree", "spread_beyond_3_sigma"}
    assert "typo#" in r.loc["codes_disagree", "detail"] and "518" in r.loc["codes_disagree", "codes_seen"]
    assert r.loc["spread_beyond_3_sigma", "detail"].startswith("off#")
    out = c.members[(c.members["session"] == "off") & (c.members["sign_code"] == "516")].iloc[0]
    assert out["role"] == "outlier" and out["offset_sigmas"] > 3
    assert (c.members.loc[c.members["session"] != "off", "role"] == "member").all()


def test_open_stores_are_used_as_they_are(tmp_path):
    """Any store with the Session interface can be merged (the campaign reads only through it)."""
    ds = [drive(tmp_path, f"d{k}", (0.01 * k, 0.0)) for k in range(2)]
    stores = [Session(d / "session.sqlite", readonly=True) for d in ds]
    try:
        c = cp.merge(stores)
        assert len(c.signs) == 4 and [m["name"] for m in c.meta["sessions"]] == ["d0", "d1"]
        assert stores[0].counts()["objects"] == 4  # still open
    finally:
        for s in stores:
            s.close()


def test_grouping_does_not_depend_much_on_the_order_given(tmp_path):
    rng = np.random.default_rng(3)
    ds = [drive(tmp_path, f"d{k}", tuple(rng.normal(0, 0.15, 2)), skip=(("A",) if k == 2 else ())) for k in range(6)]
    a, b = cp.merge(ds), cp.merge(ds[::-1])

    def canon(c):
        return sorted(tuple(sorted(g)) for g in groups_of(c).values())

    assert canon(a) == canon(b)


def test_folder_roundtrip_atomic_and_cli(tmp_path, capsys):
    rec = tmp_path / "recording"
    rec.mkdir()
    ds = [make_session(tmp_path / f"d{k}", [("516", E0 + 0.05 * k, N0, 0.05, "confirmed"),
                                             ("142", E0 + 20, N0 + 0.03 * k, 0.05)],
                       analyst=f"an{k}", recording=rec)[0] for k in range(3)]
    out = tmp_path / "camp"
    assert main(["campaign", "merge", *map(str, ds), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "2 signs from 3 sessions: 2 ok" in err and str(out) in err
    assert sorted(p.name for p in out.iterdir()) == sorted(cp.FILES)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".camp.")]  # no temporary folder left
    meta = json.loads((out / "campaign.json").read_text())
    assert meta["format"] == "geoloc-campaign" and meta["name"] == "camp"
    assert [s["name"] for s in meta["sessions"]] == ["d0", "d1", "d2"]
    assert meta["sessions"][1]["analysts"] == ["an1", "rita"] or meta["sessions"][1]["analysts"] == ["an1"]
    assert meta["sessions"][0]["recording"] == str(rec.resolve())
    signs = pd.read_csv(out / "signs.csv", dtype={"sign_code": str})
    assert list(signs.columns) == cp.SIGN_COLUMNS and signs["sign_id"].tolist() == ["C0001", "C0002"]
    assert signs["review_status"].tolist() == ["confirmed", "draft"]  # confirmed on every drive, or not
    assert list(pd.read_csv(out / "members.csv").columns) == cp.MEMBER_COLUMNS
    assert list(pd.read_csv(out / "review.csv").columns) == cp.REVIEW_COLUMNS
    back = cp.read_campaign(out)
    assert back.signs["sign_id"].tolist() == ["C0001", "C0002"] and back.meta["counts"]["ok"] == 2
    np.testing.assert_allclose(back.signs["e_utm33"], signs["e_utm33"])
    # again over the same folder: replaced whole
    (out / "stray.txt").write_text("old")
    assert main(["campaign", "merge", *map(str, ds[:2]), "--out", str(out)]) == 0
    assert not (out / "stray.txt").exists() and len(cp.read_campaign(out).meta["sessions"]) == 2


def one_error(capsys, argv) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    return err


def test_bad_input_is_one_line_naming_the_file(tmp_path, capsys):
    d0, d1 = drive(tmp_path, "d0"), drive(tmp_path, "d1")
    out = str(tmp_path / "camp")
    assert f"{tmp_path / 'nope'}: no such session" in one_error(
        capsys, ["campaign", "merge", str(d0), str(tmp_path / "nope"), "--out", out])
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "session.sqlite").write_bytes(b"this is not a database" * 100)
    assert "bad/session.sqlite: not a readable session store" in one_error(
        capsys, ["campaign", "merge", str(d0), str(bad), "--out", out])
    far = make_session(tmp_path / "elsewhere", [("516", E0 + 5000, N0, 0.05), ("142", E0 + 5030, N0, 0.05)])[0]
    assert f"{far}: shares no sign with the other sessions" in one_error(
        capsys, ["campaign", "merge", str(d0), str(d1), str(far), "--out", out])
    empty = make_session(tmp_path / "empty", [("516", float("nan"), float("nan"), 0.05)])[0]
    assert f"{empty}: has no located object" in one_error(capsys, ["campaign", "merge", str(d0), str(empty),
                                                                   "--out", out])
    assert "given twice" in one_error(capsys, ["campaign", "merge", str(d0), str(d0), "--out", out])
    assert "at least two sessions" in one_error(capsys, ["campaign", "merge", str(d0), "--out", out])
    assert "refusing" in one_error(capsys, ["campaign", "merge", str(d0), str(d1), "--out", str(tmp_path)])
    assert not (tmp_path / "camp").exists()  # nothing written by a failed merge
    assert "no such campaign folder" in one_error(capsys, ["campaign", "report", out, "--out", str(tmp_path / "r"),
                                                           "--nvdb", str(tmp_path)])
    with pytest.raises(InputError, match="campaign.json: not a campaign file"):
        (tmp_path / "fake").mkdir()
        (tmp_path / "fake" / "campaign.json").write_text("{}")
        cp.read_campaign(tmp_path / "fake")


def test_nvdb_report_from_a_campaign(tmp_path, capsys):
    """Three drives of the simulated demo street (its NVDB cache has displaced, centreline and missing signs):
    `geoloc campaign report` writes the one report pipeline's files with the fused signs."""
    from geoloc.simulate import get_scenario, simulate

    rec = tmp_path / "rec"
    simulate("demo", rec, seed=1, render=False)
    sc = get_scenario("demo")
    truth = pd.read_csv(rec / "truth.csv").set_index("object_id")
    signs = [o for o in sc.world.objects if o.kind == "sign"]
    rng = np.random.default_rng(5)
    ds = []
    for k in range(3):
        sh = rng.normal(0, 0.1, 2)
        objs = [(o.code, truth.loc[o.object_id, "e_utm33"] + sh[0], truth.loc[o.object_id, "n_utm33"] + sh[1],
                 0.05, "confirmed") for o in signs]
        ds.append(make_session(tmp_path / f"d{k}", objs, recording=rec)[0])
    camp, rep = tmp_path / "camp", tmp_path / "report"
    assert main(["campaign", "merge", *map(str, ds), "--out", str(camp)]) == 0
    assert main(["campaign", "report", str(camp), "--out", str(rep), "--analyst", "rita"]) == 0  # nvdb/ of rec
    err = capsys.readouterr().err
    assert "report:" in err and f"wrote {rep}" in err
    review = pd.read_csv(rep / "nvdb_review.csv", dtype={"object_id": str})
    assert set(review["object_id"].dropna()) <= set(pd.read_csv(camp / "signs.csv")["sign_id"])
    matched = review[review["object_id"].notna() & review["nvdb_id"].notna()]
    assert len(matched) >= len(signs) - 1  # one sign of the demo is missing in NVDB
    corr = json.loads((rep / "nvdb_corrections.geojson").read_text())
    assert corr["features"]  # the displaced / centreline signs of the simulated NVDB
    # the campaign's name and the fused sign's clicks (over all drives) and sigma are in every comment
    assert all(f["properties"]["comment"].startswith("geoloc session camp:") and "from 3 observations" in
               f["properties"]["comment"] for f in corr["features"])
    assert set(review.loc[review["object_id"].notna(), "review_status"]) == {"confirmed"}


def clicked_session(folder, rec, codes, step, offset, latency_ms=0.0):
    """A session of real located clicks: every `step`-th clicks_truth frame of each sign between 8 and 25 m."""
    from geoloc.rig import load_rig
    from geoloc.track import load_track
    from geoloc.workflow import locate_observations

    ct = pd.read_csv(rec / "clicks_truth.csv")
    ct = ct[ct["object_id"].isin(codes) & ct["distance_m"].between(8, 25)]
    ct = ct[(ct["frame"] + offset) % step == 0].reset_index(drop=True)
    loc = locate_observations(load_rig(rec / "rig.json"), load_track(rec / "track.csv"), ct, "precise", latency_ms)
    write_config(folder, rec, {"latency_ms": latency_ms})
    s = Session(folder / "session.sqlite")
    for oid, g in ct.groupby("object_id"):
        rows = [{"camera": ct.at[i, "camera"], "frame": int(ct.at[i, "frame"]), "t_us": int(ct.at[i, "t_us"]),
                 "u": float(ct.at[i, "u"]), "v": float(ct.at[i, "v"]), "source": "clicked",
                 "estimate": {k: loc[k][i] for k in loc}} for i in g.index]
        ch = s.create_object("ana", "sign", codes[oid])
        s.add_observations("ana", ch.object_id, rows)
    s.close()
    return folder


def test_real_clicks_on_two_drives_ground_and_3d(tmp_path, capsys):
    from geoloc.simulate import Knobs, get_scenario, simulate

    rec = tmp_path / "rec"
    simulate("demo", rec, seed=2, render=False, knobs=Knobs.zero())
    codes = {o.object_id: o.code for o in get_scenario("demo").world.objects if o.kind == "sign"}
    ds = [clicked_session(tmp_path / f"d{k}", rec, codes, 15, k * 7) for k in range(2)]
    truth = pd.read_csv(rec / "truth.csv").set_index("object_id")
    for method in ("ground", "auto"):
        c = cp.merge(ds, method=method)
        assert len(c.signs) == len(codes) and (c.signs["n_drives"] == 2).all() and c.meta["parameters"]["method"] \
            == method
        t = truth.loc[list(codes)]
        for _, r in c.signs.iterrows():  # without errors, every fused sign is within a few cm of a truth sign
            assert np.hypot(t["e_utm33"] - r["e_utm33"], t["n_utm33"] - r["n_utm33"]).min() < 0.1
    # auto made the 3D pass (its parallax is known; on this flat road it keeps the ground-plane points)
    assert np.isfinite(cp.load_drive(ds[0], method="auto").estimates["parallax_deg"]).all()
    assert np.isnan(cp.load_drive(ds[0]).estimates["parallax_deg"]).all()
    bare = make_session(tmp_path / "bare", [("516", E0, N0, 0.05)])[0]
    assert "needs the session's recording" in one_error(
        capsys, ["campaign", "merge", str(ds[0]), str(bare), "--method", "auto", "--out", str(tmp_path / "c")])


def test_a_drive_calibration_is_used_and_recorded(tmp_path, capsys):
    """A drive calibrated against control points: its pixels are located again with the corrected rig, its
    objects carry the calibration's uncertainty, and campaign.json records every drive's calibration."""
    from geoloc.calibrate import calibrate, check_control, write_calibration
    from geoloc.rig import load_rig
    from geoloc.simulate import Knobs, get_scenario, simulate
    from geoloc.track import load_track

    rec = tmp_path / "rec"
    simulate("demo", rec, seed=2, render=False,
             knobs=Knobs(**{**Knobs.zero().to_dict(), "calib_pitch_deg": 0.2, "gnss_rate_hz": 50.0}))
    codes = {o.object_id: o.code for o in get_scenario("demo").world.objects if o.kind == "sign"}
    ds = [clicked_session(tmp_path / f"d{k}", rec, codes, 15, k * 7) for k in range(2)]
    rig, track = load_rig(rec / "rig.json"), load_track(rec / "track.csv")
    truth = pd.read_csv(rec / "truth.csv")
    ct = pd.read_csv(rec / "clicks_truth.csv")
    ct = ct[ct["frame"] % 5 == 0]
    res = calibrate(rig, track, ct, check_control(truth[truth["kind"] == "marker"]), loo=False)
    write_calibration(res, rig, tmp_path / "cal")
    plain = cp.merge(ds)
    c = cp.merge(ds, calibrations={"d0": res.calibration})
    kinds = [m["calibration"]["kind"] for m in c.meta["sessions"]]
    assert kinds == ["fitted", "prior"] and c.meta["calibration"]["n_calibrated"] == 1
    assert "C3_tricam120.pitch_deg" in c.meta["calibration"]["mean_of_fitted"]
    assert all(m["error_model"].startswith("the drive's calibration") for m in c.meta["sessions"])
    t = truth.set_index("object_id")
    # the calibrated drive's own objects are on the truth; the uncalibrated one's carry the 0.2 deg pitch error
    d0 = cp.load_drive(ds[0], "d0", calibration=res.calibration).estimates
    d1 = cp.load_drive(ds[1], "d1").estimates
    err = {}
    for name, est in (("d0", d0), ("d1", d1)):
        tt = t.loc[[k for k in codes]]
        err[name] = np.array([np.hypot(tt["e_utm33"] - r["e_utm33"], tt["n_utm33"] - r["n_utm33"]).min()
                              for _, r in est.iterrows()])
    assert err["d0"].max() < 0.05 < err["d1"].max()
    assert (d0["sigma_m"] < d1["sigma_m"]).all()  # the fitted calibration is the smaller uncertainty
    assert d0["calibration"].str.startswith("calibrated:").all() and d1["calibration"].str.startswith("uncal").all()
    # the calibrated drive weighs more: the fused signs move towards it and are nearer the truth than without it
    near = [np.hypot(t.loc[list(codes), "e_utm33"] - r["e_utm33"], t.loc[list(codes), "n_utm33"] - r["n_utm33"]).min()
            for _, r in c.signs.iterrows()]
    near0 = [np.hypot(t.loc[list(codes), "e_utm33"] - r["e_utm33"], t.loc[list(codes), "n_utm33"] - r["n_utm33"]
                      ).min() for _, r in plain.signs.iterrows()]
    assert np.mean(near) < np.mean(near0)
    # the CLI takes it as SESSION=FILE and writes it into campaign.json
    out = tmp_path / "camp"
    assert main(["campaign", "merge", str(ds[0]), str(ds[1]), "--calibration",
                 f"d0={tmp_path / 'cal' / 'calibration.json'}", "--out", str(out)]) == 0
    meta = json.loads((out / "campaign.json").read_text())
    assert meta["sessions"][0]["calibration"]["kind"] == "fitted" and meta["sessions"][1]["calibration"]["kind"] \
        == "prior"
    capsys.readouterr()
    assert "calibration is given for 'nope'" in one_error(
        capsys, ["campaign", "merge", str(ds[0]), str(ds[1]), "--calibration",
                 f"nope={tmp_path / 'cal' / 'calibration.json'}", "--out", str(tmp_path / "c2")])
