"""Paper replication: every simulated scenario located in `paper` and `precise` mode, side by side.

    python -m benchmarks.paper [--quick] [--seed N] [--out benchmarks/out]

For each scenario (stationary, approach, urban, highway, demo) the simulator writes a recording without frames
(`geoloc.simulate.simulate(..., render=False)`) with the same simulated imperfections (the `Knobs` defaults:
RTK noise 2 cm, 5 Hz GNSS stamped 100 ms late, heading noise 0.1 deg, calibration off by 0.1 deg pitch, 0.1 deg
yaw and 1 cm height). Every `clicks_truth` observation gets click noise (1 px) and is located with the
recording's NOMINAL rig and its noisy track:
- `paper`: the paper's method (Eq. 1 heading, slant distance, nearest fix, spherical inverse haversine), no
  latency correction (the paper had none);
- `precise`: per click, with the GNSS latency estimated from the same recording by
  `geoloc.latency.estimate_latency` (0 where it is unobservable: a parked car);
- `precise+fused`: `geoloc.locate.fuse` per object over the same clicks.
Errors are geodesic distances to `truth.csv` (`geoloc.evaluate`). Printed and written to
`benchmarks/out/paper.md`: a table shaped like the paper's Table 1 (stationary, 3 cameras x 3 distances, the
paper's numbers beside ours), error vs distance and error vs speed (median and p95 per bin, both modes) for the
moving scenarios with Camera 3, per-run tables, and the issue's target (highway, 60 km/h lap, objects within
15 m: precise+fused p95 <= 0.5 m and >= 5x lower than paper). Plots (OpenCV, no matplotlib):
`benchmarks/out/error_vs_distance.png`, `benchmarks/out/error_vs_speed.png`.

`--quick` uses every third frame's clicks (and a coarser latency search grid); the full run takes well under a
minute on this machine.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from geoloc import simulate as sim
from geoloc.evaluate import evaluate
from geoloc.latency import estimate_latency
from geoloc.locate import fuse, locate
from geoloc.rig import load_rig
from geoloc.track import load_track

OUT = Path(__file__).resolve().parent / "out"
PAPER_TABLE1 = {  # Shami et al., Table 1: error (m) by distance to the target, Camera 1 / 2 / 3
    9.004: (0.77, 0.82, 0.34),
    11.78: (1.53, 1.42, 0.22),
    19.3: (5.05, 4.53, 1.01),
}
STATIONARY_DIST = {"M01": 9.004, "M02": 11.78, "M03": 19.3}
DIST_BINS = [0, 5, 10, 15, 20, 25, 30, 40]
SPEED_BINS = [0, 1, 10, 15, 20, 30, 40, 50, 65]  # km/h
CAM3 = "C3_tricam120"
MOVING = ("approach", "urban", "highway")
MODES = ("paper", "precise", "precise+fused")
LATENCY_RANGE_M = 15.0  # clicks used for the latency estimate: estimated range up to this
SPEED_TABLE_RANGE_M = 15.0  # the error-vs-speed table: objects within this (the paper's measurement radius)


def _q(x, p):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.percentile(x, p)) if x.size else float("nan")


def _stats(err) -> dict:
    err = np.asarray(err, float)
    err = err[np.isfinite(err)]
    return {"n": int(err.size), "median": _q(err, 50), "p95": _q(err, 95), "max": float(err.max()) if err.size
            else float("nan")}


def _fmt(x, digits=2):
    return "-" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def _md_table(header, rows) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


# ----------------------------------------------------------------------------------------------- running


def run_scenario(name: str, seed: int, knobs: sim.Knobs, work: Path, quick: bool) -> dict:
    """Simulate, add click noise, estimate latency, locate in both modes, evaluate. Returns frames and facts."""
    t0 = time.perf_counter()
    summary = sim.simulate(name, work / name, seed=seed, knobs=knobs, render=False)
    t_sim = time.perf_counter() - t0
    rec = work / name
    rig = load_rig(rec / "rig.json")
    track = load_track(rec / "track.csv")
    truth = pd.read_csv(rec / "truth.csv")
    ct = pd.read_csv(rec / "clicks_truth.csv")
    if quick:
        ct = ct[ct["frame"] % 3 == 0].reset_index(drop=True)
    clicks = sim.add_click_noise(ct, knobs.click_sigma_px, seed=seed)
    # the true speed at each click (for binning), from the scenario's own motion
    sc = sim.get_scenario(name)
    _, _, _, v = sc.pose_enu((clicks["t_us"].to_numpy(np.int64) - sim.T0_US) * 1e-6)
    speed_kmh = np.abs(v) * 3.6

    # latency from the data alone (no truth): estimate_latency uses the clicks within LATENCY_RANGE_M of the
    # camera, where the calibration's range error (D^2/h per radian of pitch) does not leak into it; on a parked
    # car it reports the latency as unobservable and we use 0
    t1 = time.perf_counter()
    lat_est = estimate_latency(rig, track, clicks, step_ms=20.0 if quick else 10.0, max_range_m=LATENCY_RANGE_M)
    t_lat = time.perf_counter() - t1
    latency_used = lat_est.latency_ms if lat_est.observable else 0.0

    t2 = time.perf_counter()
    est = {
        "paper": locate(rig, track, clicks, mode="paper"),
        "precise": locate(rig, track, clicks, mode="precise", latency_ms=latency_used),
        "precise_true_latency": locate(rig, track, clicks, mode="precise", latency_ms=knobs.gnss_latency_ms),
    }
    rows = {}
    for k, e in est.items():
        r, _, _ = evaluate(e, truth)
        # evaluate keeps the ok rows in order; carry the click's truth distance and speed along
        ok = (e["status"] == "ok").to_numpy()
        r = r.assign(truth_distance_m=ct["distance_m"].to_numpy()[ok], speed_kmh=speed_kmh[ok],
                     frame=ct["frame"].to_numpy()[ok])
        rows[k] = r
    t_loc = time.perf_counter() - t2
    return {
        "name": name, "summary": summary, "rig": rig, "track": track, "truth": truth, "clicks": clicks,
        "ct": ct, "est": est, "rows": rows, "latency": lat_est, "latency_used": latency_used,
        "seconds": {"simulate": t_sim, "latency": t_lat, "locate": t_loc}, "runs": summary.meta["runs"],
    }


def fused_errors(res: dict, mask: np.ndarray | None = None, mode: str = "precise") -> pd.DataFrame:
    """Fuse the estimates of `mode` (optionally only the clicks in `mask`) per object; errors vs truth."""
    e = res["est"][mode]
    if mask is not None:
        e = e[mask]
    e = e[e["status"] == "ok"]
    if e.empty:
        return pd.DataFrame(columns=["object_id", "error_m", "n_obs"])
    f = fuse(e)
    f = f[f["n_obs"] > 0]
    # score every fused position, also those whose chi-square test failed ("inconsistent": the calibration
    # error is systematic, so the observations disagree more than the noise model says)
    r, _, _ = evaluate(f.assign(status="ok"), res["truth"])
    return r


# ----------------------------------------------------------------------------------------------- tables


def table1(res: dict) -> tuple[str, dict]:
    """Stationary: rows = distances, columns = cameras, cells = median per-click error (fused for fused)."""
    cams = list(sim.FRONT_CAMERAS)
    cells = {}
    for mode in ("paper", "precise"):
        r = res["rows"][mode]
        for cam in cams:
            for oid, d in STATIONARY_DIST.items():
                sel = (r["camera"] == cam) & (r["object_id"] == oid)
                cells[(mode, cam, d)] = float(np.median(r.loc[sel, "error_m"])) if sel.any() else np.nan
    e = res["est"]["precise"]
    for cam in cams:
        fr = fused_errors(res, (e["camera"] == cam).to_numpy())
        for oid, d in STATIONARY_DIST.items():
            v = fr.loc[fr["object_id"] == oid, "error_m"]
            cells[("precise+fused", cam, d)] = float(v.iloc[0]) if len(v) else np.nan
    header = ["distance (m)"] + [f"paper's C{i + 1}" for i in range(3)] + \
        [f"{m} C{i + 1}" for m in MODES for i in range(3)]
    rows = []
    for d in STATIONARY_DIST.values():
        row = [f"{d:g}"] + [f"{x:.2f}" for x in PAPER_TABLE1[d]]
        row += [_fmt(cells[(m, c, d)]) for m in MODES for c in cams]
        rows.append(row)
    return _md_table(header, rows), cells


def binned(rows_by_mode: dict, col: str, bins: list, modes=("paper", "precise")) -> tuple[str, dict]:
    lo = np.asarray(bins[:-1], float)
    hi = np.asarray(bins[1:], float)
    out = {}
    for m in modes:
        r = rows_by_mode[m]
        x = r[col].to_numpy(float)
        err = r["error_m"].to_numpy(float)
        out[m] = [_stats(err[(x >= a) & (x < b)]) for a, b in zip(lo, hi, strict=True)]
    header = [col.replace("truth_distance_m", "distance (m)").replace("speed_kmh", "speed (km/h)"), "n"]
    header += [f"{m} {s}" for m in modes for s in ("median", "p95")]
    rows = []
    for i, (a, b) in enumerate(zip(lo, hi, strict=True)):
        n = out[modes[0]][i]["n"]
        if n == 0:
            continue
        row = [f"{a:g}-{b:g}", n]
        for m in modes:
            row += [_fmt(out[m][i]["median"]), _fmt(out[m][i]["p95"])]
        rows.append(row)
    return _md_table(header, rows), out


def run_tables(results: dict) -> tuple[str, dict]:
    """Per run (approach windows, urban lap, highway laps): paper / precise per click and precise+fused."""
    header = ["run", "camera", "clicks", "paper median", "paper p95", "precise median", "precise p95",
              "fused objects", "precise+fused median", "precise+fused p95", "precise+fused max"]
    rows = []
    facts = {}
    for name in MOVING:
        res = results[name]
        ct = res["ct"]
        cams = [CAM3] if name != "approach" else list(sim.FRONT_CAMERAS)
        for run in res["runs"]:
            for cam in cams:
                m = (ct["t_us"] >= run["t_start_us"]).to_numpy() & (ct["t_us"] <= run["t_end_us"]).to_numpy()
                m &= (ct["camera"] == cam).to_numpy()
                if run["objects"]:
                    m &= ct["object_id"].isin(run["objects"]).to_numpy()
                st = {}
                for mode in ("paper", "precise"):
                    e = res["est"][mode]
                    ok = (e["status"] == "ok").to_numpy()
                    r = res["rows"][mode]
                    st[mode] = _stats(r["error_m"].to_numpy()[m[ok]])
                fr = fused_errors(res, m)
                fs = _stats(fr["error_m"])
                rows.append([run["name"], cam.split("_")[0], st["paper"]["n"], _fmt(st["paper"]["median"]),
                             _fmt(st["paper"]["p95"]), _fmt(st["precise"]["median"]), _fmt(st["precise"]["p95"]),
                             fs["n"], _fmt(fs["median"]), _fmt(fs["p95"]), _fmt(fs["max"])])
                facts[(run["name"], cam)] = {"paper": st["paper"], "precise": st["precise"], "fused": fs}
    return _md_table(header, rows), facts


def target(results: dict) -> dict:
    """Highway, 60 km/h lap, objects within 15 m (truth horizontal distance from the camera)."""
    res = results["highway"]
    ct = res["ct"]
    run = next(r for r in res["runs"] if r["speed_kmh"] == "60")
    m = (ct["t_us"] >= run["t_start_us"]).to_numpy() & (ct["t_us"] <= run["t_end_us"]).to_numpy()
    m &= (ct["distance_m"] <= 15.0).to_numpy() & (ct["camera"] == CAM3).to_numpy()
    out = {"n_clicks": int(m.sum())}
    for mode in ("paper", "precise", "precise_true_latency"):
        e = res["est"][mode]
        ok = (e["status"] == "ok").to_numpy()
        out[mode] = _stats(res["rows"][mode]["error_m"].to_numpy()[m[ok]])
    out["precise+fused"] = _stats(fused_errors(res, m)["error_m"])
    out["paper+fused"] = _stats(fused_errors(res, m, mode="paper")["error_m"])
    out["ratio"] = out["paper"]["p95"] / out["precise+fused"]["p95"]
    out["pass"] = bool(out["ratio"] >= 5.0 and out["precise+fused"]["p95"] < 0.5)
    out["latency"] = res["latency"]
    return out


# ------------------------------------------------------------------------------------------------- plots

_COLORS = {"paper median": (40, 40, 220), "paper p95": (140, 140, 240), "precise median": (160, 90, 20),
           "precise p95": (230, 180, 120)}


def plot(stats: dict, bins: list, xlabel: str, title: str, path: Path) -> None:
    """Log-scale line plot of median and p95 per bin for both modes (OpenCV)."""
    W, H = 900, 590
    L, R, T, B = 90, 30, 90, 80
    img = np.full((H, W, 3), 255, np.uint8)
    y_lo, y_hi = -2.0, 1.0  # 1 cm .. 10 m
    x_lo, x_hi = bins[0], bins[-1]

    def px(x, y):
        return (int(L + (x - x_lo) / (x_hi - x_lo) * (W - L - R)),
                int(T + (y_hi - np.log10(max(y, 1e-6))) / (y_hi - y_lo) * (H - T - B)))

    font = cv2.FONT_HERSHEY_SIMPLEX
    for e in range(int(y_lo), int(y_hi) + 1):
        for k in range(1, 10):
            y = 10.0**e * k
            if e == y_hi and k > 1:
                break
            p0, p1 = px(x_lo, y), px(x_hi, y)
            cv2.line(img, (L, p0[1]), (W - R, p1[1]), (232, 232, 232) if k > 1 else (190, 190, 190), 1)
        lab = {-2: "0.01", -1: "0.1", 0: "1", 1: "10"}[e]
        cv2.putText(img, lab, (L - 50, px(x_lo, 10.0**e)[1] + 5), font, 0.5, (60, 60, 60), 1, cv2.LINE_AA)
    last_x = -100
    for b in bins:
        x = px(b, 1)[0]
        cv2.line(img, (x, T), (x, H - B), (232, 232, 232), 1)
        if x - last_x >= 28:
            cv2.putText(img, f"{b:g}", (x - 8, H - B + 20), font, 0.5, (60, 60, 60), 1, cv2.LINE_AA)
            last_x = x
    cv2.rectangle(img, (L, T), (W - R, H - B), (120, 120, 120), 1)
    cv2.putText(img, xlabel, (W // 2 - 60, H - B + 50), font, 0.6, (30, 30, 30), 1, cv2.LINE_AA)
    cv2.putText(img, "error (m, log)", (8, T - 8), font, 0.5, (30, 30, 30), 1, cv2.LINE_AA)
    cv2.putText(img, title, (L, 30), font, 0.65, (20, 20, 20), 1, cv2.LINE_AA)
    centres = [(a + b) / 2 for a, b in zip(bins[:-1], bins[1:], strict=True)]
    for mode in ("paper", "precise"):
        for stat in ("median", "p95"):
            key = f"{mode} {stat}"
            pts = [px(c, s[stat]) for c, s in zip(centres, stats[mode], strict=True)
                   if s["n"] > 0 and np.isfinite(s[stat])]
            col = _COLORS[key]
            th = 2 if stat == "median" else 1
            for a, b in zip(pts[:-1], pts[1:], strict=False):
                cv2.line(img, a, b, col, th, cv2.LINE_AA)
            for p in pts:
                cv2.circle(img, p, 4, col, -1, cv2.LINE_AA)
    x = L
    for key, col in _COLORS.items():  # legend in one row between the title and the plot
        cv2.line(img, (x, 58), (x + 30, 58), col, 2, cv2.LINE_AA)
        cv2.putText(img, key, (x + 38, 63), font, 0.5, (30, 30, 30), 1, cv2.LINE_AA)
        x += 190
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)


# -------------------------------------------------------------------------------------------------- main


def main(argv=None) -> int:
    """The paper-replication run. One function on purpose: the scenarios, their tables and plots in the order the
    report shows them."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="every third frame's clicks, coarser latency grid")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    t_all = time.perf_counter()
    knobs = sim.Knobs()
    work = args.out / "recordings"
    results = {}
    for name in sim.scenario_names():
        results[name] = run_scenario(name, args.seed, knobs, work, args.quick)

    lines = ["# Paper replication benchmark (simulated)", ""]
    lines.append(f"Seed {args.seed}{' (quick: every third frame)' if args.quick else ''}. Knobs (the same "
                 "for every scenario and both modes): " + ", ".join(f"{k}={v:g}" for k, v in
                                                                    knobs.to_dict().items()) + ".")
    lines.append("`paper` = the paper's method, no latency correction; `precise` = geoloc's default mode with "
                 "the GNSS latency estimated from the same recording; `precise+fused` = one fused position per "
                 "object. Errors in metres against the simulated CPOS truth.")
    lines.append("")
    lines.append("## Scenarios")
    hdr = ["scenario", "clicks", f"latency estimate (ms, clicks <= {LATENCY_RANGE_M:g} m)", "used (ms)",
           "paper median", "paper p95", "precise median", "precise p95", "precise+fused p95", "simulate (s)",
           "latency (s)"]
    rows = []
    for name, res in results.items():
        le = res["latency"]
        lat_txt = f"{le.latency_ms:.1f} +- {le.sigma_ms:.1f}" if le.observable else "unobservable"
        sp = _stats(res["rows"]["paper"]["error_m"])
        sq = _stats(res["rows"]["precise"]["error_m"])
        sf = _stats(fused_errors(res)["error_m"])
        rows.append([name, len(res["clicks"]), lat_txt, f"{res['latency_used']:.1f}", _fmt(sp["median"]),
                     _fmt(sp["p95"]), _fmt(sq["median"]), _fmt(sq["p95"]), _fmt(sf["p95"]),
                     f"{res['seconds']['simulate']:.2f}", f"{res['seconds']['latency']:.1f}"])
    lines += [_md_table(hdr, rows), "", f"True GNSS latency: {knobs.gnss_latency_ms:g} ms.", ""]

    t1, _ = table1(results["stationary"])
    lines += ["## Table 1: stationary vehicle (error in m)", "",
              "Median over the ~90 clicks per cell (fused: the one fused position). The paper's own numbers "
              "are shown for reference; its Cameras 1 and 2 were OCAM-calibrated, ours are the rig's f-theta "
              "models with the same calibration error for every camera.", "", t1, ""]

    pooled = {}
    for mode in ("paper", "precise"):
        frames = [results[n]["rows"][mode] for n in MOVING]
        r = pd.concat(frames, ignore_index=True)
        pooled[mode] = r[r["camera"] == CAM3]
    td, sd = binned(pooled, "truth_distance_m", DIST_BINS)
    near = {m: r[r["truth_distance_m"] <= SPEED_TABLE_RANGE_M] for m, r in pooled.items()}
    ts, ss = binned(near, "speed_kmh", SPEED_BINS)
    lines += ["## Error vs distance (moving scenarios: approach, urban, highway; Camera 3; per click)", "", td, ""]
    lines += [f"## Error vs speed (the same clicks, objects within {SPEED_TABLE_RANGE_M:g} m)", "", ts, ""]
    tr, _ = run_tables(results)
    lines += ["## Per run", "", "approach: each marker from 15 m to 6 m ahead (all three front cameras); "
              "urban: the lap; highway: each lap (all distances up to 40 m).", "", tr, ""]

    tg = target(results)
    le = tg["latency"]
    lines += ["## Target: highway, 60 km/h lap, objects within 15 m (Camera 3)", ""]
    hdr = ["method", "n", "median", "p95", "max"]
    trows = []
    for k, label in (("paper", "paper (per click)"), ("paper+fused", "paper, fused per object"),
                     ("precise", "precise (per click, estimated latency)"),
                     ("precise_true_latency", "precise (per click, true latency)"),
                     ("precise+fused", "precise+fused (estimated latency)")):
        s = tg[k]
        trows.append([label, s["n"], _fmt(s["median"], 3), _fmt(s["p95"], 3), _fmt(s["max"], 3)])
    lines += [_md_table(hdr, trows), ""]
    lines.append(f"Latency estimated on the highway recording: {le.latency_ms:.1f} +- {le.sigma_ms:.1f} ms "
                 f"(truth {knobs.gnss_latency_ms:g} ms). p95 ratio paper / precise+fused = {tg['ratio']:.1f}x "
                 f"(target >= 5x), precise+fused p95 = {tg['precise+fused']['p95']:.3f} m (target < 0.5 m): "
                 f"{'PASS' if tg['pass'] else 'FAIL'}.")
    lines.append("")

    args.out.mkdir(parents=True, exist_ok=True)
    plot(sd, DIST_BINS, "distance to the object (m)", "Error vs distance (approach, urban, highway; C3)",
         args.out / "error_vs_distance.png")
    plot(ss, SPEED_BINS, "vehicle speed (km/h)", "Error vs speed (approach, urban, highway; C3)",
         args.out / "error_vs_speed.png")
    lines += ["Plots: `error_vs_distance.png`, `error_vs_speed.png` (in this folder).", "",
              f"Total run time {time.perf_counter() - t_all:.1f} s."]
    text = "\n".join(lines) + "\n"
    (args.out / "paper.md").write_text(text, encoding="utf-8")
    print(text)
    print(f"wrote {args.out / 'paper.md'} and the plots")
    return 0 if tg["pass"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
