"""Campaign benchmark: 20 simulated drives of the same road merged into one answer per sign, against truth.

    python -m benchmarks.campaign [--drives 20] [--scenario urban] [--seed 0] [--out benchmarks/out]

Each drive is the simulator's `urban` loop (13 signs; `geoloc.simulate.simulate(..., render=False)`: no frames)
with its own seed (GNSS noise, the NVDB set) and its own between-drive errors, drawn per drive:
- true GNSS latency 100 + N(0, 30) ms, while every session is located with the fleet's nominal 100 ms (a drive's
  latency error is shared by all its clicks);
- calibration: camera pitch and yaw off by N(0, 0.1) deg each, height by N(0, 1) cm (rig.json stays nominal);
- RTK noise, heading noise and 1 px click noise as the simulator's defaults.
An analyst clicks each sign on 5 frames between 8 and 30 m (evenly spaced; 1 px click noise) and misses a sign
with probability 0.1; the clicks are located as the app does (`geoloc.workflow.locate_observations`, precise mode)
and stored in a real SQLite session per drive (`geoloc.session.Session`) with the sign code. Then
`geoloc.campaign.merge` groups and fuses the 20 sessions.

Figures (printed and written to `benchmarks/out/campaign.md`):
- single drive: the error of every drive's own fused sign (`geoloc.workflow.session_estimates`) against truth;
- campaign: the error of every fused sign against the truth of its members, for the first 5, 10 and all drives;
- in the same run, two references over the same groups: the plain mean of the drives, and the fixed-effect
  (inverse-variance, no between-drive term) fusion, with how often truth lies within the 95% circle of the stated
  sigma (the random-effects sigma should hold it, the fixed-effect one is overconfident);
- grouping: signs whose members are all the same truth sign, and truth signs split over several campaign signs.
Target (what several drives are for): campaign fused p95 at least 2x lower than a single drive's p95.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

from benchmarks.paper import _fmt, _md_table, _stats
from geoloc import campaign as cp
from geoloc import simulate as sim
from geoloc.rig import load_rig
from geoloc.session import Session, write_config
from geoloc.track import load_track
from geoloc.workflow import locate_observations, session_estimates

OUT = Path(__file__).resolve().parent / "out"
NOMINAL_LATENCY_MS = 100.0
CLICKS_PER_SIGN = 5
CLICK_RANGE_M = (8.0, 30.0)
MISS_P = 0.1
LATENCY_SPREAD_MS = 30.0  # the fleet's latency is known to this (the drives' true latency is 100 + N(0, 30) ms)
CONTROL_SIGNS = 3  # signs of the loop surveyed as control points (CPOS), never scored
CHI2_2DOF_95 = 5.991  # 95% of a 2D normal lies within sqrt(5.991) per-axis sigmas


def drive_knobs(rng: np.random.Generator) -> sim.Knobs:
    return sim.Knobs(gnss_latency_ms=NOMINAL_LATENCY_MS + rng.normal(0, 30.0),
                     calib_pitch_deg=rng.normal(0, 0.1), calib_yaw_deg=rng.normal(0, 0.1),
                     cam_height_m=rng.normal(0, 0.01))


def record_drive(k: int, scenario: str, seed: int, work: Path, codes: dict[str, str]) -> tuple[Path, dict]:
    """Simulate drive k, click its signs, store the clicks in a session; returns the session folder and facts."""
    rng = np.random.default_rng([seed, k])
    knobs = drive_knobs(rng)
    rec = work / f"rec{k:02d}"
    sim.simulate(scenario, rec, seed=seed * 1000 + k, knobs=knobs, render=False)
    rig, track = load_rig(rec / "rig.json"), load_track(rec / "track.csv")
    ct = pd.read_csv(rec / "clicks_truth.csv")
    ct = ct[(ct["distance_m"] >= CLICK_RANGE_M[0]) & (ct["distance_m"] <= CLICK_RANGE_M[1])]
    picks = []
    for oid, g in ct.groupby("object_id", sort=True):
        if oid not in codes or rng.random() < MISS_P:
            continue
        idx = np.linspace(0, len(g) - 1, min(CLICKS_PER_SIGN, len(g))).round().astype(int)
        picks.append(g.iloc[np.unique(idx)])
    clicks = sim.add_click_noise(pd.concat(picks, ignore_index=True), knobs.click_sigma_px, seed=seed * 1000 + k)
    loc = locate_observations(rig, track, clicks, "precise", NOMINAL_LATENCY_MS)
    folder = work / f"drive{k:02d}"
    write_config(folder, rec, {"latency_ms": NOMINAL_LATENCY_MS})
    s = Session(folder / "session.sqlite")
    analyst = f"analyst{k % 4}"
    try:
        for oid, g in clicks.groupby("object_id", sort=True):
            rows = []
            for i in g.index:
                est = {f: (loc[f][i] if f != "status" else loc["status"][i]) for f in loc}
                if est["status"] != "ok":
                    continue  # the app refuses such a click
                rows.append({"camera": g.at[i, "camera"], "frame": int(g.at[i, "frame"]), "t_us": int(g.at[i, "t_us"]),
                             "u": float(g.at[i, "u"]), "v": float(g.at[i, "v"]), "estimate": est,
                             "source": "clicked"})
            if not rows:
                continue
            first = rows[0]
            ch = s.add_observation(analyst, None, first["camera"], first["frame"], first["t_us"], first["u"],
                                   first["v"], first["estimate"], {"kind": "sign", "sign_code": codes[oid],
                                                                   "note": oid})
            if len(rows) > 1:
                s.add_observations(analyst, ch.object_id, rows[1:])
    finally:
        s.close()
    return folder, {"latency_error_ms": knobs.gnss_latency_ms - NOMINAL_LATENCY_MS,
                    "pitch_deg": knobs.calib_pitch_deg, "yaw_deg": knobs.calib_yaw_deg, "clicks": clicks, "rec": rec}


def calibrations(facts, folders, control: pd.DataFrame, control_drives: set[int]) -> dict:
    """Each drive's calibration for the merge: the fleet's prior (latency known to LATENCY_SPREAD_MS), or for
    the drives in `control_drives` the fit of `geoloc.calibrate` against the control signs they clicked."""
    from geoloc.calibrate import calibrate
    from geoloc.calibration import Calibration
    from geoloc.locate import Noise

    out = {}
    for k, (f, folder) in enumerate(zip(facts, folders, strict=True)):
        rig, track = load_rig(f["rec"] / "rig.json"), load_track(f["rec"] / "track.csv")
        noise = Noise(latency_ms=LATENCY_SPREAD_MS)
        if k in control_drives:
            seen = control[control["object_id"].isin(set(f["clicks"]["object_id"]))]
            out[str(folder)] = calibrate(rig, track, f["clicks"], seen if len(seen) >= 3 else None,
                                         latency_ms=NOMINAL_LATENCY_MS, noise=noise, loo=False).calibration
        else:
            out[str(folder)] = Calibration.prior(rig, NOMINAL_LATENCY_MS, noise)
    return out


def _errors_vs_truth(e, n, truth_ids, truth: pd.DataFrame) -> np.ndarray:
    t = truth.set_index("object_id")
    te = t.loc[truth_ids, "e_utm33"].to_numpy(float)
    tn = t.loc[truth_ids, "n_utm33"].to_numpy(float)
    return np.hypot(np.asarray(e, float) - te, np.asarray(n, float) - tn)


def evaluate_campaign(c: cp.Campaign, notes: dict[tuple[str, int], str], truth: pd.DataFrame,
                      scored_ids=None) -> dict:
    """Errors of the fused signs and of the two references over the same groups; grouping purity. `scored_ids`:
    the truth signs scored (the control signs are not)."""
    m = c.members[c.members["sign_id"] != ""].copy()
    m["truth"] = [notes[(s, int(o))] for s, o in zip(m["session"], m["object_id"], strict=True)]
    tau2 = c.meta["between_drive_sigma_m"] ** 2
    pure, rows = 0, []
    for sid, g in m.groupby("sign_id"):
        tid = g["truth"].mode().iloc[0]
        pure += int(g["truth"].nunique() == 1)
        sig = np.maximum(g["sigma_m"].to_numpy(float), cp.MIN_SIGMA_M)
        v = sig**2 / 2
        w_fe = 1 / v
        e, n = g["e_utm33"].to_numpy(float), g["n_utm33"].to_numpy(float)
        rows.append({"sign_id": sid, "truth": tid, "n_drives": len(g),
                     "mean_e": e.mean(), "mean_n": n.mean(),
                     "fe_e": np.sum(w_fe * e) / w_fe.sum(), "fe_n": np.sum(w_fe * n) / w_fe.sum(),
                     "fe_var": 1 / w_fe.sum(), "tau2": tau2})
    r = pd.DataFrame(rows).merge(c.signs[["sign_id", "e_utm33", "n_utm33", "sigma_m", "status"]], on="sign_id")
    tids = r["truth"].tolist()
    r["err_re"] = _errors_vs_truth(r["e_utm33"], r["n_utm33"], tids, truth)
    r["err_mean"] = _errors_vs_truth(r["mean_e"], r["mean_n"], tids, truth)
    r["err_fe"] = _errors_vs_truth(r["fe_e"], r["fe_n"], tids, truth)
    var_re = r["sigma_m"].to_numpy(float) ** 2 / 2
    r["in95_re"] = r["err_re"] ** 2 <= CHI2_2DOF_95 * var_re
    r["in95_fe"] = r["err_fe"] ** 2 <= CHI2_2DOF_95 * r["fe_var"]
    split = int((r["truth"].value_counts() > 1).sum())
    if scored_ids is not None:
        r = r[r["truth"].isin(scored_ids)].reset_index(drop=True)
    return {"table": r, "pure": pure, "n_signs": len(r), "split": split}


def _rms(facts, key) -> float:
    return float(np.sqrt(np.mean(np.square([f[key] for f in facts]))))


def _mean(facts, key) -> float:
    return float(np.mean([f[key] for f in facts]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drives", type=int, default=20)
    ap.add_argument("--scenario", default="urban", choices=["urban", "highway", "demo"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--control-drives", type=int, default=5,
                    help=f"drives calibrated against {CONTROL_SIGNS} control signs (default 5)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    import tempfile

    sc = sim.get_scenario(args.scenario)
    codes = {o.object_id: o.code for o in sc.world.objects if o.kind == "sign"}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench_campaign_") as tmp:
        work = Path(tmp)
        drives, facts = [], []
        for k in range(args.drives):
            folder, f = record_drive(k, args.scenario, args.seed, work, codes)
            drives.append(folder)
            facts.append(f)
        t_sim = time.perf_counter() - t0
        truth = pd.read_csv(work / "rec00" / "truth.csv")
        notes, single = {}, []
        for folder in drives:
            est = session_estimates(folder)
            for oid, note in zip(est["object_id"], est["note"], strict=True):
                notes[(folder.name, int(oid))] = note
            ok = np.isfinite(est["e_utm33"].to_numpy(float))
            single.append(pd.DataFrame({"drive": folder.name, "truth": est["note"][ok],
                                        "err": _errors_vs_truth(est["e_utm33"][ok], est["n_utm33"][ok],
                                                                est["note"][ok].tolist(), truth),
                                        "sigma_m": est["sigma_m"][ok]}))
        single = pd.concat(single, ignore_index=True)
        signs = truth[truth["object_id"].isin(codes)].sort_values("object_id")
        control = signs.iloc[np.linspace(0, len(signs) - 1, CONTROL_SIGNS).round().astype(int)]
        scored_ids = set(signs["object_id"]) - set(control["object_id"])
        control_drives = set(range(0, args.drives, max(1, args.drives // max(args.control_drives, 1)))
                             ) if args.control_drives else set()
        control_drives = set(sorted(control_drives)[:args.control_drives])
        t1 = time.perf_counter()
        cals_prior = calibrations(facts, drives, control, set())
        cals_ctrl = calibrations(facts, drives, control, control_drives)
        t_cal = time.perf_counter() - t1
        results = {}
        for k in sorted({min(5, args.drives), min(10, args.drives), args.drives}):
            t1 = time.perf_counter()
            c = cp.merge(drives[:k], calibrations={str(d): cals_prior[str(d)] for d in drives[:k]})
            t_merge = time.perf_counter() - t1
            if k == args.drives:
                cp.write_campaign(c, work / "campaign")
            results[k] = (c, evaluate_campaign(c, notes, truth, scored_ids), t_merge)
        c_ctrl = cp.merge(drives, calibrations=cals_ctrl)
        ev_ctrl = evaluate_campaign(c_ctrl, notes, truth, scored_ids)
        single = single[single["truth"].isin(scored_ids)]
    s1 = _stats(single["err"])
    lines = [f"# Campaign benchmark: {args.drives} drives of `{args.scenario}` (seed {args.seed})", "",
             f"{len(codes)} signs; {args.drives} drives simulated, clicked and stored in {t_sim:.1f} s. "
             f"Between-drive errors drawn per drive (RMS / mean over the drives): latency error "
             f"{_rms(facts, 'latency_error_ms'):.0f} / {_mean(facts, 'latency_error_ms'):+.1f} ms, pitch "
             f"{_rms(facts, 'pitch_deg'):.3f} / {_mean(facts, 'pitch_deg'):+.3f} deg, yaw "
             f"{_rms(facts, 'yaw_deg'):.3f} / {_mean(facts, 'yaw_deg'):+.3f} deg. The mean is common to every "
             "drive: no model of independent drives can remove it, and it bounds what a campaign reaches.", ""]
    header = ["what", "n", "median m", "p95 m", "max m", "p95 vs single drive", "truth within stated 95%"]
    rows = [["single drive (each drive's own fusion)", s1["n"], _fmt(s1["median"], 3), _fmt(s1["p95"], 3),
             _fmt(s1["max"], 3), "1.0x", ""]]
    for k, (_c, ev, _) in results.items():
        t = ev["table"]
        for label, col, cover in ((f"campaign of {k}: random effects (geoloc.campaign)", "err_re", "in95_re"),
                                  (f"campaign of {k}: fixed effect (no between-drive term)", "err_fe", "in95_fe"),
                                  (f"campaign of {k}: plain mean of the drives", "err_mean", None)):
            st = _stats(t[col])
            rows.append([label, st["n"], _fmt(st["median"], 3), _fmt(st["p95"], 3), _fmt(st["max"], 3),
                         f"{s1['p95'] / st['p95']:.1f}x better",
                         f"{100 * t[cover].mean():.0f}%" if cover else ""])
    st_c = _stats(ev_ctrl["table"]["err_re"])
    rows.append([f"campaign of {args.drives}: {len(control_drives)} drives calibrated against {CONTROL_SIGNS} control "
                 "signs (geoloc.calibrate), the others the prior", st_c["n"], _fmt(st_c["median"], 3),
                 _fmt(st_c["p95"], 3), _fmt(st_c["max"], 3), f"{s1['p95'] / st_c['p95']:.1f}x better",
                 f"{100 * ev_ctrl['table']['in95_re'].mean():.0f}%"])
    lines.append(_md_table(header, rows))
    lines.append("")
    fleet = c_ctrl.meta["calibration"]["mean_of_fitted"]
    ctrl_names = ", ".join(sorted(control["object_id"]))
    lines += [f"Scored: the {len(scored_ids)} signs that are not control points ({ctrl_names} are). Every drive's "
              "objects carry its calibration's uncertainty as an error shared by all its "
              f"clicks (the fleet's prior: pitch and yaw 0.1 deg, height 1 cm, latency {LATENCY_SPREAD_MS:g} ms; or "
              f"the fit's); calibrating {len(control_drives)} drives took {t_cal:.1f} s. Their mean fitted "
              "correction (campaign.json `calibration`): "
              + ", ".join(f"{k} {v['mean']:+.3f} +- {v['standard_error']:.3f}" for k, v in fleet.items()) + ".", ""]
    c, ev, t_merge = results[args.drives]
    st = _stats(ev["table"]["err_re"])
    ratio = s1["p95"] / st["p95"]
    lines += [f"Grouping ({args.drives} drives): {ev['pure']} of {ev['n_signs']} campaign signs hold one truth sign "
              f"only; {ev['split']} truth signs split over several campaign signs; statuses "
              f"{ {k: int(v) for k, v in c.signs['status'].value_counts().items()} }; "
              f"between-drive sigma {c.meta['between_drive_sigma_m']:.3f} m "
              f"per axis; merge took {t_merge:.2f} s.",
              "",
              f"Target: campaign fused p95 at least 2x better than a single drive's: {ratio:.1f}x -> "
              f"{'MET' if ratio >= 2 else 'NOT MET'}"]
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "campaign.md").write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
