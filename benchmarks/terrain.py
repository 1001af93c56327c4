"""Off the road plane: the `terrain` drive and its flat twin, ground-plane against 3D fusion.

    python -m benchmarks.terrain [--seed N] [--out benchmarks/out]

Both recordings are simulated without frames (`geoloc.simulate.simulate(..., render=False)`, the `terrain`
scenario and `flat=True`, its twin: the same road plan and signs, every height 0) with the same imperfections as
`benchmarks.paper` (the `Knobs` defaults: RTK noise 2 cm, 5 Hz GNSS stamped 100 ms late, heading noise 0.1 deg,
calibration off by 0.1 deg pitch and yaw and 1 cm height, 1 px click noise). Each object is clicked in 3-8 frames
(the number seeded per object) taken from its `clicks_truth` rows within 15 m of the camera, one at random from
each of that many equal stretches of its visible span, so the clicks spread over the approach and have parallax.
The clicks are located with the NOMINAL rig and the noisy track; the GNSS latency is estimated from those same
clicks (`geoloc.latency.estimate_latency`, never the truth; 0 when unobservable). Methods, one position per
object (fused) unless said otherwise:

- `paper (per click)` and `paper, fused`: the paper's method (ground plane, no latency correction);
- `ground`: precise mode, `geoloc.locate.fuse` (ground plane; `fuse_3d(method="ground")` for its height);
- `3d`: `geoloc.triangulate.fuse_3d(..., method="3d")`; `auto`: the same with `method="auto"` (the app's default).

Horizontal error = geodesic distance to `truth.csv`; height error = |height_m - h| (truth's ellipsoidal height of
the base; the ground plane puts the base on the road surface under its estimate). Printed and written to
`benchmarks/out/terrain.md`, with the plot `benchmarks/out/terrain_error_vs_height.png` (horizontal error per
object against its height above the road, one marker per method). Targets: on `terrain`, 3D p95 < 0.3 m
where ground-plane p95 > 1.5 m; on the flat twin, 3D p95 no worse than ground-plane's (within 5 %); 3D height
error p95 < 0.3 m. Exit status 0 when all are met. A few seconds.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from benchmarks.paper import _stats  # the same median / p95 / max as the paper benchmark
from geoloc import simulate as sim
from geoloc.evaluate import evaluate
from geoloc.latency import estimate_latency
from geoloc.locate import fuse, locate
from geoloc.plots import PALETTE
from geoloc.rig import load_rig
from geoloc.track import load_track
from geoloc.triangulate import fuse_3d

OUT = Path(__file__).resolve().parent / "out"
SCENARIO = "terrain"
RANGE_M = 15.0  # clicks within this horizontal distance of the camera
MIN_CLICKS, MAX_CLICKS = 3, 8  # clicks per object
TARGET_3D_P95_M = 0.3
TARGET_GROUND_P95_M = 1.5
TARGET_FLAT_RATIO = 1.05
TARGET_HEIGHT_P95_M = 0.3
# (key, label in the tables, per click?)
METHODS = [("paper_click", "paper (per click)", True), ("paper", "paper, fused", False),
           ("ground", "precise ground plane, fused", False), ("3d", "3D fused (method=3d)", False),
           ("auto", "3D fused (method=auto)", False)]
PLOTTED = {"paper": ("paper, fused", "s", PALETTE[3]), "ground": ("precise ground plane, fused", "o", PALETTE[1]),
           "3d": ("3D fused (method=3d)", "^", PALETTE[0]), "auto": ("3D fused (method=auto)", "x", PALETTE[2])}


def _fmt(x, digits=3):
    return "-" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def _md_table(header, rows) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def choose_clicks(ct: pd.DataFrame, seed: int) -> pd.DataFrame:
    """Per object, 3-8 of its rows within RANGE_M (the count seeded): one at random from each of that many equal
    stretches of its frames in range (all of them when it has fewer)."""
    rng = np.random.default_rng([seed, 11])
    near = ct[ct["distance_m"] <= RANGE_M].sort_values(["object_id", "camera", "frame"])
    keep = []
    for _, g in near.groupby("object_id", sort=True):
        k = int(rng.integers(MIN_CLICKS, MAX_CLICKS + 1))
        idx = g.index.to_numpy()
        if len(idx) <= k:
            keep.extend(idx)
            continue
        edges = np.linspace(0, len(idx), k + 1).astype(int)
        keep.extend(idx[rng.integers(a, b)] for a, b in zip(edges[:-1], edges[1:], strict=True))
    return ct.loc[sorted(keep)].reset_index(drop=True)


def _errors(fused: pd.DataFrame, truth: pd.DataFrame) -> pd.DataFrame:
    """Per object: horizontal error, height error (when the table has heights), method."""
    f = fused[fused["lat"].notna() & fused["lon"].notna()]
    # score every position, also those whose chi-square test failed (the calibration error is systematic)
    r, _, _ = evaluate(f.assign(status="ok"), truth)
    t = truth.set_index(truth["object_id"].astype(str))
    r = r.assign(truth_h=t.loc[r["object_id"], "h"].to_numpy(float),
                 above_road_m=t.loc[r["object_id"], "height_above_road_m"].to_numpy(float)
                 if "height_above_road_m" in t.columns else 0.0)
    if "height_m" in r.columns:
        r["height_error_m"] = np.abs(r["height_m"].to_numpy(float) - r["truth_h"].to_numpy(float))
    return r


def calibration_latency(seed: int, knobs: sim.Knobs, work: Path):
    """The GNSS latency estimated from the `highway` drive's clicks (same simulated rig and GNSS stack, bends and
    three speeds, so it is observable there), as `benchmarks.paper` estimates it: every click within RANGE_M."""
    sim.simulate("highway", work / "highway", seed=seed, knobs=knobs, render=False)
    rec = work / "highway"
    clicks = sim.add_click_noise(pd.read_csv(rec / "clicks_truth.csv"), knobs.click_sigma_px, seed=seed)
    return estimate_latency(load_rig(rec / "rig.json"), load_track(rec / "track.csv"), clicks, max_range_m=RANGE_M)


def solve(rig, track, truth: pd.DataFrame, clicks: pd.DataFrame, latency: float) -> dict:
    """Locate and fuse the clicks by every method at `latency` (ms); fused tables and errors per method."""
    t0 = time.perf_counter()
    paper = locate(rig, track, clicks, mode="paper")
    precise = locate(rig, track, clicks, mode="precise", latency_ms=latency)
    ground = fuse(precise[precise["status"] == "ok"])
    fused = {
        "paper": fuse_3d(rig, track, paper, method="ground"),
        "ground": fuse_3d(rig, track, precise, method="ground", fused=ground, latency_ms=latency),
        "3d": fuse_3d(rig, track, precise, method="3d", fused=ground, latency_ms=latency),
        "auto": fuse_3d(rig, track, precise, method="auto", fused=ground, latency_ms=latency),
    }
    errors = {k: _errors(f, truth) for k, f in fused.items()}
    errors["paper_click"], _, _ = evaluate(paper, truth)
    return {"latency_ms": latency, "fused": fused, "errors": errors, "seconds": time.perf_counter() - t0}


def run(flat: bool, seed: int, knobs: sim.Knobs, work: Path, calib) -> dict:
    """Simulate, choose and noise the clicks, estimate the latency from them; solve with that latency (0 when
    unobservable) and with the highway drive's estimate `calib`."""
    name = f"{SCENARIO}{'_flat' if flat else ''}"
    t0 = time.perf_counter()
    sim.simulate(SCENARIO, work / name, seed=seed, knobs=knobs, render=False, flat=flat)
    t_sim = time.perf_counter() - t0
    rec = work / name
    rig = load_rig(rec / "rig.json")
    track = load_track(rec / "track.csv")
    truth = pd.read_csv(rec / "truth.csv")
    ct = pd.read_csv(rec / "clicks_truth.csv")
    clicks = sim.add_click_noise(choose_clicks(ct, seed), knobs.click_sigma_px, seed=seed)
    lat = estimate_latency(rig, track, clicks, max_range_m=RANGE_M)
    own = lat.latency_ms if lat.observable else 0.0
    per_obj = clicks.groupby("object_id").agg(n_clicks=("frame", "size"), d_min=("distance_m", "min"),
                                              d_max=("distance_m", "max"))
    return {"name": name, "flat": flat, "truth": truth, "clicks": clicks, "latency": lat, "per_object": per_obj,
            "seconds": {"simulate": t_sim},
            "by": {"own": solve(rig, track, truth, clicks, own),
                   "calib": solve(rig, track, truth, clicks, calib.latency_ms if calib.observable else 0.0)}}


def method_table(sol: dict) -> tuple[str, dict]:
    header = ["method", "n", "on 3D / fit failed", "horizontal median (m)", "p95", "max", "height error median (m)",
              "p95", "max"]
    rows, stats = [], {}
    for key, label, per_click in METHODS:
        r = sol["errors"][key]
        h = _stats(r["error_m"])
        z = _stats(r["height_error_m"]) if "height_error_m" in r.columns else _stats([])
        f = sol["fused"].get(key)
        n3 = "-" if f is None or key in ("paper", "ground") else \
            f"{int((f['method'] == '3d').sum())} / {int(f['note'].astype(str).str.contains('fit failed').sum())}"
        stats[key] = {"h": h, "z": z}
        rows.append([label, f"{h['n']}{' clicks' if per_click else ''}", n3, _fmt(h["median"]), _fmt(h["p95"]),
                     _fmt(h["max"]), _fmt(z["median"]), _fmt(z["p95"]), _fmt(z["max"])])
    return _md_table(header, rows), stats


def object_table(res: dict) -> str:
    """Per object: its clicks, height above the road, and each method's horizontal error at both latencies."""
    own = {k: res["by"]["own"]["errors"][k].set_index("object_id") for k in PLOTTED}
    cal = {k: res["by"]["calib"]["errors"][k].set_index("object_id") for k in PLOTTED}
    f3 = res["by"]["calib"]["fused"]["3d"].set_index("object_id")
    fa = res["by"]["calib"]["fused"]["auto"].set_index("object_id")

    def cell(tab, oid, col="error_m", digits=3):
        return _fmt(tab.loc[oid, col], digits) if oid in tab.index else "-"

    header = ["object", "clicks (range m)", "above road (m)", "paper", "ground, own lat.", "3d, own lat.",
              "ground", "3d", "3d height err", "parallax (deg)", "auto", "auto uses"]
    rows = []
    for oid, po in res["per_object"].iterrows():
        rows.append([oid, f"{int(po.n_clicks)} ({po.d_max:.1f}-{po.d_min:.1f})",
                     cell(cal["ground"], oid, "above_road_m", 2), cell(cal["paper"], oid), cell(own["ground"], oid),
                     cell(own["3d"], oid), cell(cal["ground"], oid), cell(cal["3d"], oid),
                     cell(cal["3d"], oid, "height_error_m"), cell(f3, oid, "parallax_deg", 1), cell(cal["auto"], oid),
                     str(fa.loc[oid, "method"]) if oid in fa.index else "-"])
    return _md_table(header, rows)


def plot(res: dict, titles: dict, path: Path) -> None:
    """Horizontal error per object (log) against its height above the road, one marker per method; one panel
    per latency source."""
    fig = Figure(figsize=(13, 6.2), dpi=100, facecolor="white", layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2, sharey=True)
    for ax, (src, title) in zip(axes, titles.items(), strict=True):
        for k, (label, marker, color) in PLOTTED.items():
            r = res["by"][src]["errors"][k]
            s = _stats(r["error_m"])
            hollow = marker in "so"
            ax.scatter(r["above_road_m"].to_numpy(float), np.maximum(r["error_m"].to_numpy(float), 1e-3),
                       marker=marker, s=70 if marker == "x" else 55, linewidths=1.6, zorder=3,
                       edgecolors=color if hollow else None, facecolors="none" if hollow else color,
                       label=f"{label}: median {s['median']:.2f}, p95 {s['p95']:.2f} m")
        ax.axhline(TARGET_3D_P95_M, color="#464646", linestyle="--", linewidth=1.2, zorder=2)
        ax.text(0.01, TARGET_3D_P95_M * 1.1, f"3D target: p95 < {TARGET_3D_P95_M:g} m",
                transform=ax.get_yaxis_transform(), fontsize=9.5, color="#464646")
        ax.set_yscale("log")
        ax.set_ylim(0.01, 400)  # the decade above the points holds the legend
        ax.set_xlabel("base height above the road (m; negative: in a ditch)", fontsize=11.5, color="#282828")
        ax.set_title(title, loc="left", fontsize=11.5, fontweight="bold", color="#282828")
        ax.tick_params(labelsize=10, colors="#282828")
        ax.grid(True, which="major", color="#e4e4e4", linewidth=0.8)
        ax.grid(True, which="minor", color="#f4f4f4", linewidth=0.6)
        ax.set_axisbelow(True)
        for side in ("top", "right"):
            ax.spines[side].set_visible(False)
        ax.legend(loc="upper left", fontsize=9, frameon=False, ncols=1)
    axes[0].set_ylabel("horizontal error of the fused position (m, log)", fontsize=11.5, color="#282828")
    fig.suptitle(f"Terrain drive, 60 km/h: {len(res['per_object'])} signs, each clicked in {MIN_CLICKS}-"
                 f"{MAX_CLICKS} frames within {RANGE_M:g} m (1 px noise)", x=0.01, ha="left", fontsize=14,
                 fontweight="bold", color="#282828")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", dpi=100, facecolor="white", metadata={"Software": None})


def _lat_text(le) -> str:
    return f"{le.latency_ms:.1f} +- {le.sigma_ms:.1f} ms" if le.observable else \
        f"unobservable (best {le.latency_ms:.0f} +- {le.sigma_ms:.0f} ms)"


def _checks(hill: dict, flat: dict) -> list:
    """(target, measured, met) for the issue's targets, from the method tables' stats."""
    return [
        ("terrain: 3D p95 < 0.3 m", hill["3d"]["h"]["p95"], hill["3d"]["h"]["p95"] < TARGET_3D_P95_M),
        ("terrain: ground-plane p95 > 1.5 m", hill["ground"]["h"]["p95"],
         hill["ground"]["h"]["p95"] > TARGET_GROUND_P95_M),
        ("flat twin: 3D p95 / ground-plane p95 <= 1.05", flat["3d"]["h"]["p95"] / flat["ground"]["h"]["p95"],
         flat["3d"]["h"]["p95"] <= TARGET_FLAT_RATIO * flat["ground"]["h"]["p95"]),
        ("terrain: 3D height error p95 < 0.3 m", hill["3d"]["z"]["p95"], hill["3d"]["z"]["p95"] < TARGET_HEIGHT_P95_M),
        ("flat twin: 3D height error p95 < 0.3 m", flat["3d"]["z"]["p95"],
         flat["3d"]["z"]["p95"] < TARGET_HEIGHT_P95_M),
        ("(not a target) terrain: auto p95 < 0.3 m", hill["auto"]["h"]["p95"], hill["auto"]["h"]["p95"] < 0.3),
        ("(not a target) flat twin: auto p95 / ground-plane p95 <= 1.05",
         flat["auto"]["h"]["p95"] / flat["ground"]["h"]["p95"],
         flat["auto"]["h"]["p95"] <= TARGET_FLAT_RATIO * flat["ground"]["h"]["p95"]),
    ]


def main(argv=None) -> int:
    """The run: the highway drive's latency, both terrain drives, their tables, the targets and the plot."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    t_all = time.perf_counter()
    knobs = sim.Knobs()
    work = args.out / "recordings"
    calib = calibration_latency(args.seed, knobs, work)
    results = {flat: run(flat, args.seed, knobs, work, calib) for flat in (False, True)}
    sources = {"own": "latency estimated from this drive's own clicks",
               "calib": f"latency estimated on the highway drive: {_lat_text(calib)}"}

    lines = ["# Terrain benchmark: bases off the road plane (simulated)", ""]
    lines.append(f"Seed {args.seed}. Knobs (both drives, every method): " +
                 ", ".join(f"{k}={v:g}" for k, v in knobs.to_dict().items()) + ". Each object clicked in "
                 f"{MIN_CLICKS}-{MAX_CLICKS} frames within {RANGE_M:g} m, spread over its visible span. Errors "
                 "against the simulated truth: horizontal per fused object (per click for `paper (per click)`), "
                 "height = |height_m - truth h|. True GNSS latency "
                 f"{knobs.gnss_latency_ms:g} ms (never used).")
    lines += ["", "Two latencies for precise mode: (1) estimated from the drive's own clicks, as "
              "`benchmarks.paper` does, 0 when unobservable; (2) the estimate from the simulated `highway` drive "
              f"(same rig and GNSS stack, all its clicks within {RANGE_M:g} m): {_lat_text(calib)}. At a constant "
              "60 km/h through gentle bends the spread of a few clicks per object hardly depends on the latency, "
              "so (1) is unobservable here, and 100 ms of latency at 16.7 m/s moves every position 1.67 m "
              "along the road.", ""]
    stats = {}
    for flat, res in results.items():
        lines += [f"## `{res['name']}`{' (the flat twin)' if flat else ''}", "",
                  f"{len(res['clicks'])} clicks on {len(res['per_object'])} objects. Latency from these clicks: "
                  f"{_lat_text(res['latency'])}. Simulate {res['seconds']['simulate']:.1f} s.", ""]
        for src, sol in res["by"].items():
            t, stats[(flat, src)] = method_table(sol)
            lines += [f"### {sources[src]} (used: {sol['latency_ms']:.1f} ms)", "", t, ""]
        if not flat:
            lines += ["Per object (`own lat.`: latency (1); the other columns latency (2)):", "",
                      object_table(res), ""]

    checks = {src: _checks(stats[(False, src)], stats[(True, src)]) for src in sources}
    rows = [[c, _fmt(v), "PASS" if ok else "FAIL", _fmt(checks["calib"][i][1]),
             "PASS" if checks["calib"][i][2] else "FAIL"] for i, (c, v, ok) in enumerate(checks["own"])]
    lines += ["## Targets", "", _md_table(["target", "(1) own latency", "", "(2) highway latency", ""], rows), ""]
    args.out.mkdir(parents=True, exist_ok=True)
    png = args.out / "terrain_error_vs_height.png"
    own = results[False]["by"]["own"]["latency_ms"]
    plot(results[False], {"own": f"(1) latency from the drive's own clicks: "
                                 f"{'unobservable, ' if not results[False]['latency'].observable else ''}{own:.1f} ms",
                          "calib": f"(2) latency from the highway drive: {calib.latency_ms:.1f} ms"}, png)
    lines += [f"Plot: `{png.name}` (in this folder).", "", f"Total run time {time.perf_counter() - t_all:.1f} s."]
    text = "\n".join(lines) + "\n"
    (args.out / "terrain.md").write_text(text, encoding="utf-8")
    print(text)
    print(f"wrote {args.out / 'terrain.md'} and {png}")
    return 0 if all(ok for c, _, ok in checks["own"] if not c.startswith("(")) else 1


if __name__ == "__main__":
    raise SystemExit(main())
