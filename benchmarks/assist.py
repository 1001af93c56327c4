"""Proposals from one click: `python -m benchmarks.assist [--demo DIR] [--urban DIR] [--seed 0]`.

On simulated recordings WITH frames (demo at 30 fps; urban every 2nd frame, 15 fps, so it renders in ~3 min;
both with their calibration error and GNSS latency), one click per object at a random frame of its visible span
(clicks_truth.csv, within 20 m), with 1 px noise per axis (and once without, to separate the tracker's error from
the click's). Reported: tracked pixel error against clicks_truth.csv (median, p95) by distance in frames from the
clicked frame (1-10, 11-30, 31-60), the share of visible frames proposed, false proposals (error above 3 px),
the fused ground error of one click + its accepted proposals against five hand clicks (clicks_truth pixels at five
frames spread over the span, 1 px noise), and the server-side time of `propose` per 60 frames examined, against
the time to decode the same 60 frames (BGR, what the app does to show them) in the same run.

Targets: median tracked error < 1 px and p95 < 2.5 px out to 30 frames; 1 click + accept no worse than five hand
clicks; 60 frames within 300 ms. The targets with 1 px click noise sit at that noise's own floor (a point
chained from a click keeps the click's offset: 1 px per axis alone has a median of 1.18 px and a p95 of 2.45 px);
the run without click noise measures the tracker itself. Also reported: two clicks + accept against five hand
clicks. Missing recordings are simulated into benchmarks/out/assist_sim/. Report:
benchmarks/out/assist.md.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from geoloc import geodesy
from geoloc.assist import propose
from geoloc.locate import fuse, locate
from geoloc.recording import open_recording

OUT = Path(__file__).resolve().parent / "out"
BINS = [(1, 10), (11, 30), (31, 60)]
MAX_RANGE_M = 20.0


def _recording(path: str | None, scenario: str, step: int, say):
    p = Path(path) if path else OUT / "assist_sim" / scenario
    if not (p / "cameras").is_dir():
        from geoloc.simulate import simulate

        say(f"simulating {scenario} (frame_step {step}) into {p} ...")
        simulate(scenario, p, seed=0, frame_step=step, threads=2)
    return open_recording(p)


def _fused_error_m(rec, clicks: pd.DataFrame, latency_ms: float, truth_row) -> float:
    f = fuse(locate(rec.rig, rec.track, clicks, latency_ms=latency_ms))
    e, n = geodesy.utm33_from_latlon(f["lat"].to_numpy(float), f["lon"].to_numpy(float))
    return float(np.hypot(e[0] - truth_row["e_utm33"], n[0] - truth_row["n_utm33"]))


def _one_object(rec, oid: str, vis: pd.DataFrame, rng, latency_ms: float, noise_px: float) -> dict:
    """Click once at a random visible frame, propose, compare with the truth pixels and the five-click fusion."""
    r = vis.iloc[int(rng.integers(len(vis)))]
    nz = rng.normal(0.0, 1.0, 2) * noise_px
    click = pd.DataFrame([{"object_id": oid, "camera": r["camera"], "t_us": int(r["t_us"]), "u": r["u"] + nz[0],
                           "v": r["v"] + nz[1]}])
    t0 = time.perf_counter()
    props = propose(rec, click, latency_ms=latency_ms, max_range_m=MAX_RANGE_M)
    dt_s = time.perf_counter() - t0
    m = props.merge(vis[["frame", "u", "v"]], on="frame", how="left", suffixes=("", "_true"))
    m["err_px"] = np.hypot(m["u"] - m["u_true"], m["v"] - m["v_true"])
    m["dk"] = (m["frame"] - int(r["frame"])).abs()
    kept = m[m["status"] == "proposed"]
    truth_row = rec.truth.set_index("object_id").loc[oid]
    acc = pd.concat([click, kept[["camera", "t_us", "u", "v"]].assign(object_id=oid)], ignore_index=True)
    # a second click where the first is farthest from (the other end of the span), and its proposals
    r2 = vis.iloc[int(np.argmax(np.abs(vis["frame"].to_numpy() - int(r["frame"]))))]
    nz2 = np.random.default_rng(zlib.crc32(str(oid).encode())).normal(0.0, 1.0, 2) * noise_px  # own stream: the
    # other draws stay those of the runs before the second click was measured
    two = pd.concat([click, pd.DataFrame([{"object_id": oid, "camera": r2["camera"], "t_us": int(r2["t_us"]),
                                           "u": r2["u"] + nz2[0], "v": r2["v"] + nz2[1]}])], ignore_index=True)
    p2 = propose(rec, two, latency_ms=latency_ms, max_range_m=MAX_RANGE_M)
    acc2 = pd.concat([two, p2[p2["status"] == "proposed"][["camera", "t_us", "u", "v"]].assign(object_id=oid)],
                     ignore_index=True)
    pick = vis.iloc[np.linspace(0, len(vis) - 1, 5).round().astype(int)]
    hand = pick[["object_id", "camera", "t_us", "u", "v"]].copy()
    hand[["u", "v"]] += rng.normal(0.0, 1.0, (len(hand), 2))
    return {"rows": m, "n_vis": len(vis) - 1, "n_examined": len(props), "seconds": dt_s,
            "fused_1click_m": _fused_error_m(rec, acc, latency_ms, truth_row),
            "fused_2click_m": _fused_error_m(rec, acc2, latency_ms, truth_row),
            "fused_5hand_m": _fused_error_m(rec, hand, latency_ms, truth_row),
            "frames": props["frame"].to_numpy(), "camera": r["camera"]}


def _decode_reference_s(rec, camera: str, frames: np.ndarray) -> tuple[float, float]:
    """Seconds to decode these frames' JPEGs as BGR (the app's display decode) and as gray (propose's floor)."""
    src = rec.camera(camera)
    data = [src.jpeg_bytes(int(f)) for f in frames]
    out = []
    for flag in (cv2.IMREAD_COLOR, cv2.IMREAD_GRAYSCALE):
        t0 = time.perf_counter()
        for d in data:
            cv2.imdecode(np.frombuffer(d, np.uint8), flag)
        out.append(time.perf_counter() - t0)
    return out[0], out[1]


def _objects(rec):
    """(object_id, its clicks_truth rows within range by frame) of every object seen in 5 frames or more."""
    ct = rec.clicks_truth
    for oid, g in ct[ct["distance_m"] <= MAX_RANGE_M].groupby("object_id", sort=True):
        if len(g) >= 5:
            yield oid, g.sort_values("frame")


def _scenario(rec, name: str, seed: int, noise_px: float, say) -> dict:
    rng = np.random.default_rng(seed)
    latency_ms = float(rec.meta.get("gnss_latency_ms") or 0.0)
    results = []
    for oid, g in _objects(rec):
        results.append(_one_object(rec, oid, g, rng, latency_ms, noise_px))
        say(f"  {name} {oid}: {int((results[-1]['rows']['status'] == 'proposed').sum())} proposed")
    return {"name": name, "noise_px": noise_px, "results": results}


def _summary(s: dict, rec) -> list[str]:
    rows = pd.concat([r["rows"] for r in s["results"]], ignore_index=True)
    kept = rows[(rows["status"] == "proposed") & rows["err_px"].notna()]
    lines = [f"### {s['name']}, click noise {s['noise_px']:g} px ({len(s['results'])} objects)", "",
             "| frames from click | n | median px | p95 px | max px |", "| --- | --- | --- | --- | --- |"]
    for a, b in BINS:
        e = kept[(kept["dk"] >= a) & (kept["dk"] <= b)]["err_px"]
        if len(e):
            lines.append(f"| {a}-{b} | {len(e)} | {e.median():.2f} | {e.quantile(0.95):.2f} | {e.max():.2f} |")
    n_vis = sum(r["n_vis"] for r in s["results"])
    n_prop_vis = int(kept["dk"].gt(0).sum())
    false = int((kept["err_px"] > 3.0).sum())
    f1 = np.array([r["fused_1click_m"] for r in s["results"]])
    f5 = np.array([r["fused_5hand_m"] for r in s["results"]])
    f2 = np.array([r["fused_2click_m"] for r in s["results"]])
    status = rows["status"].value_counts().to_dict()
    lines += ["", f"- visible frames proposed (within {MAX_RANGE_M:g} m, click excluded): {n_prop_vis}/{n_vis} = "
              f"{n_prop_vis / max(n_vis, 1):.0%}; rows by status: {status}",
              f"- false proposals (error > 3 px): {false} of {len(kept)} ({false / max(len(kept), 1):.1%})",
              f"- fused ground error, 1 click + accepted proposals: median {np.median(f1):.3f} m, max "
              f"{f1.max():.3f} m; five hand clicks: median {np.median(f5):.3f} m, max {f5.max():.3f} m; "
              f"1 click + accept no worse in {int((f1 <= f5).sum())}/{len(f1)} objects",
              f"- two clicks (the second at the other end of the span) + accepted proposals: median "
              f"{np.median(f2):.3f} m, max {f2.max():.3f} m; no worse than five hand clicks in "
              f"{int((f2 <= f5).sum())}/{len(f2)} objects"]
    if s["noise_px"]:
        floor = s["noise_px"] * np.sqrt(-2.0 * np.log(0.05))
        lines.append(f"- the click's own noise ({s['noise_px']:g} px per axis) is in every proposal chained from it: "
                     f"alone its p95 is {floor:.2f} px and its median {s['noise_px'] * np.sqrt(2 * np.log(2)):.2f} px "
                     "(the zero-noise run below measures the tracker)")
    return lines


def _timing(rec, s: dict) -> list[str]:
    per60, bgr60, gray60 = [], [], []
    for r in s["results"]:
        if r["n_examined"] < 10:
            continue
        scale = 60.0 / r["n_examined"]
        bgr, gray = _decode_reference_s(rec, r["camera"], r["frames"])
        per60.append(r["seconds"] * scale)
        bgr60.append(bgr * scale)
        gray60.append(gray * scale)
    p, b, g = (np.median(x) * 1e3 for x in (per60, bgr60, gray60))
    return [f"- time per 60 frames ({s['name']}, median over objects): propose {p:.0f} ms; reference in the same "
            f"run: decoding the same 60 frames as BGR {b:.0f} ms (ratio {p / b:.2f}), as gray {g:.0f} ms "
            f"(propose's floor; tracking itself ~{p - g:.0f} ms)"]


def _clicks_one_per_object(rec, seed: int) -> list[pd.DataFrame]:
    """The timing's clicks: one per object at a random frame of its visible span (as `_scenario`, no noise)."""
    rng = np.random.default_rng(seed)
    out = []
    for oid, g in _objects(rec):
        r = g.iloc[int(rng.integers(len(g)))]
        out.append(pd.DataFrame([{"object_id": oid, "camera": r["camera"], "t_us": int(r["t_us"]), "u": r["u"],
                                  "v": r["v"]}]))
    return out


def ab_timing(path: Path, base_dir: str, seed: int, rounds: int) -> list[str]:
    """Before/after in one process: this checkout's `propose` and another checkout's (a git worktree of an older
    commit, through benchmarks.baseline), on the same clicks, taking turns; ms per 60 frames examined, wall and
    CPU, median over the objects of each version's median over `rounds`."""
    from benchmarks.baseline import load_geoloc, this_geoloc

    versions = [("this checkout", this_geoloc(("assist", "recording"))),
                (None, load_geoloc(base_dir, ("assist", "recording")))]
    recs = [g.recording.open_recording(path) for _, g in versions]
    latency_ms = float(recs[0].meta.get("gnss_latency_ms") or 0.0)
    clicks = _clicks_one_per_object(recs[0], seed)
    per = {i: {"wall": [[] for _ in clicks], "cpu": [[] for _ in clicks]} for i in range(len(versions))}
    for r in range(rounds + 1):  # the first round warms the frame files' page cache for both
        for k, click in enumerate(clicks):
            for i, (_, g) in enumerate(versions):
                w0, c0 = time.perf_counter(), time.process_time()
                props = g.assist.propose(recs[i], click, latency_ms=latency_ms, max_range_m=MAX_RANGE_M)
                w, c = time.perf_counter() - w0, time.process_time() - c0
                if r:
                    scale = 60.0 / max(len(props), 1)
                    per[i]["wall"][k].append(w * scale)
                    per[i]["cpu"][k].append(c * scale)
    for rec in recs:
        rec.close()
    lines = [f"### Before / after, same run ({len(clicks)} objects of {path.name}, {rounds} rounds taking turns, "
             f"load average {os.getloadavg()[0]:.1f})", "",
             "| version | ms per 60 frames, wall (median over objects) | CPU |", "| --- | --- | --- |"]
    for i, (label, g) in enumerate(versions):
        wall = np.median([np.median(x) for x in per[i]["wall"]]) * 1e3
        cpu = np.median([np.median(x) for x in per[i]["cpu"]]) * 1e3
        lines.append(f"| {label or g.label} | {wall:.0f} | {cpu:.0f} |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", help="a rendered demo recording (default: simulated into benchmarks/out/)")
    ap.add_argument("--urban", help="a rendered urban recording (default: simulated, frame_step 2)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--base", help="time only: this checkout's propose against another checkout's (e.g. a git "
                    "worktree of an older commit) on the demo, in one process")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of the --base timing")
    args = ap.parse_args(argv)

    def say(msg):
        print(msg, file=sys.stderr, flush=True)

    if args.base:
        rec = _recording(args.demo, "demo", 1, say)
        path = Path(rec.path)
        rec.close()
        print("\n".join(ab_timing(path, args.base, args.seed, args.rounds)))
        return 0
    lines = ["# Proposals from one click (benchmarks/assist.py)", ""]
    for name, path, step in (("demo", args.demo, 1), ("urban", args.urban, 2)):
        rec = _recording(path, name, step, say)
        fps = rec.meta.get("frame_rate_hz", 30)
        lines += [f"## {name}: {rec.path} ({fps:g} fps, latency {rec.meta.get('gnss_latency_ms')} ms)", ""]
        for noise in (1.0, 0.0):
            s = _scenario(rec, name, args.seed, noise, say)
            lines += _summary(s, rec) + ([""] + _timing(rec, s) if noise else []) + [""]
        rec.close()
    text = "\n".join(lines)
    OUT.mkdir(exist_ok=True)
    (OUT / "assist.md").write_text(text + "\n", encoding="utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
