"""Calibration benchmark: injected mounting and latency errors, fitted back from the drive's own clicks.

    python -m benchmarks.calibrate [--seeds 3] [--coverage-drives 0] [--scenarios demo,urban,terrain,highway]
                                   [--out benchmarks/out]

For each of `demo`, `urban`, `terrain` and `highway` and each seed, one drive is simulated without frames
(`geoloc.simulate.simulate(..., render=False)`) with the simulator's realistic GNSS (RTK 2 cm, 5 Hz, heading 0.1 deg,
both wandering over 10 s) and injected calibration errors drawn per drive: camera pitch and yaw +-U(0.1, 0.3) deg,
roll +-0.05 deg, height +-2 cm, and the session's latency off the true 100 ms by +-U(30, 100) ms (random signs). Each
object is clicked on CLICKS_PER_OBJECT frames spread over its approach within CLICK_RANGE_M (clicks_truth rows:
exact, or with 1 px of click noise per axis). Control points (0, 3 or 5: CPOS markers first, then bases on the road
surface, spread along the drive) come from truth.csv; the objects that are control points in any case are never
scored. Per case, the fused position (`fuse_3d(method="auto")`, the app's default) of every other object against
truth:
- uncalibrated: the nominal rig and the session's latency, with the assumed uncertainty PRIOR (pitch, yaw 0.2 deg,
  roll 0.05 deg, height 2 cm, latency 70 ms: what a user states for such a rig, through rig.json `geoloc.noise` and
  `--latency-sigma-ms`; twice `Noise`'s defaults for a DriveWorks-calibrated rig in angle and height);
- calibrated: `geoloc.calibrate.calibrate` with those control points (none: self-calibration), then the corrected
  rig, the fitted latency and the calibration's covariance;
- oracle: the true rig and the true latency (the track's own noise stays).
Figures: p95 of the horizontal error, and coverage = the share of objects whose truth lies inside the stated 95 %
ellipse (chi-square 2 dof), per case with its count k/n, the Wilson interval (as if the objects were independent)
and the interval resampling whole drives (the objects of one drive share its calibration error and are in or out
together, so a case's coverage moves in steps of one drive: 3 drives cannot measure 90-98 %), and
sqrt(median d2 / 1.386) (over- or understatement, from every object). The issue's injected errors are never small
(|U(0.1, 0.3)|, roll and height always at full size): coverage under them says how a bounded, bimodal error
meets a normal model, not whether the model is honest. `--coverage-drives N` adds N drives per scenario whose
errors are drawn from the stated assumption PRIOR itself (normal), scored for coverage alone (1 px clicks, no
leave-one-out): those give the per-case coverage targets; the fitted parameters against the injected ones (in the
correction convention of
`geoloc.calibration`; a drive's mean heading error is part of its yaw, so yaw is compared with the injected yaw plus
the mean heading error while the objects were seen) with their stated sigmas; and, when cameratransform (the
benchmark-only extra) is installed, its single-frame landmark fit of a pinhole camera beside ours on the same pixels.
Targets: with >= 3 control points and exact clicks p95 < 5 cm (also shown with exact GNSS, where the track's own
noise does not set a floor above it); with 1 px clicks within 25 % of the oracle and at most half of uncalibrated;
with 0 control points never worse than uncalibrated; coverage 90-98 %. Writes
`benchmarks/out/calibrate.md` and `calibration_p95.png`. A few minutes.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from scipy.spatial.transform import Rotation

from benchmarks.paper import _md_table
from geoloc import geodesy
from geoloc import simulate as sim
from geoloc.calibrate import calibrate, check_control
from geoloc.calibration import LATENCY
from geoloc.locate import Noise, locate
from geoloc.plots import PALETTE
from geoloc.rig import S_RDF_TO_FLU, load_rig
from geoloc.simulate.sensors import T0_US, true_pose
from geoloc.triangulate import fuse_3d

OUT = Path(__file__).resolve().parent / "out"
SCENARIOS = ("demo", "urban", "terrain", "highway")
CONTROLS = (0, 3, 5)
CLICK_SIGMAS_PX = (0.0, 1.0)
CLICKS_PER_OBJECT = 15
CLICK_RANGE_M = 30.0
TRUE_LATENCY_MS = 100.0
PRIOR = Noise(cam_pitch_deg=0.2, cam_yaw_deg=0.2, cam_roll_deg=0.05, cam_height_m=0.02, latency_ms=70.0)
ORACLE = replace(PRIOR, cam_pitch_deg=0.0, cam_yaw_deg=0.0, cam_roll_deg=0.0, cam_height_m=0.0, latency_ms=0.0)
CHI2_2DOF_95 = 5.991
CAMERA = "C3_tricam120"
COVERAGE_SEED0 = 1000  # the coverage drives' seeds start here (apart from the issue's drives 0, 1, ...)
N_LANDMARKS = 12  # the peer comparison's landmarks in one frame
PARAMS = ("roll_deg", "pitch_deg", "yaw_deg", "height_m", LATENCY)


def draw_errors(rng) -> tuple[sim.Knobs, float]:
    """The issue's injected calibration (true camera = rig.json's turned by these) and the session's latency:
    magnitudes never small (pitch, yaw |U(0.1, 0.3)|, roll and height always their full 0.05 deg and 2 cm, the
    latency 30-100 ms off), random signs."""
    s = rng.choice([-1.0, 1.0], 5)
    knobs = sim.Knobs(calib_pitch_deg=s[0] * rng.uniform(0.1, 0.3), calib_yaw_deg=s[1] * rng.uniform(0.1, 0.3),
                      calib_roll_deg=s[2] * 0.05, cam_height_m=s[3] * 0.02, gnss_latency_ms=TRUE_LATENCY_MS)
    return knobs, TRUE_LATENCY_MS + s[4] * rng.uniform(30.0, 100.0)


def draw_stated(rng) -> tuple[sim.Knobs, float]:
    """Errors drawn from the stated assumption PRIOR itself (normal, its sigmas): the world in which a stated 95 %
    region must hold the truth 95 % of the time (the coverage drives)."""
    z = rng.standard_normal(5)
    knobs = sim.Knobs(calib_pitch_deg=z[0] * PRIOR.cam_pitch_deg, calib_yaw_deg=z[1] * PRIOR.cam_yaw_deg,
                      calib_roll_deg=z[2] * PRIOR.cam_roll_deg, cam_height_m=z[3] * PRIOR.cam_height_m,
                      gnss_latency_ms=TRUE_LATENCY_MS)
    return knobs, TRUE_LATENCY_MS + z[4] * PRIOR.latency_ms


def pick_clicks(ct: pd.DataFrame) -> pd.DataFrame:
    """CLICKS_PER_OBJECT clicks per object, evenly over its frames within CLICK_RANGE_M."""
    ct = ct[ct["distance_m"] <= CLICK_RANGE_M]
    parts = []
    for _, g in ct.groupby("object_id", sort=False):
        idx = np.unique(np.linspace(0, len(g) - 1, min(CLICKS_PER_OBJECT, len(g))).round().astype(int))
        parts.append(g.iloc[idx])
    return pd.concat(parts).sort_values(["t_us", "object_id"]).reset_index(drop=True)


def control_order(truth: pd.DataFrame, clicks: pd.DataFrame) -> list[str]:
    """The candidates for control points: markers first, then bases on the road surface, each spread along the
    drive (by the time of their clicks)."""
    t = clicks.groupby("object_id")["t_us"].median()
    truth = truth[truth["object_id"].isin(t.index)].copy()
    truth["t"] = t.loc[truth["object_id"]].to_numpy()
    on_road = truth["height_above_road_m"].abs() < 0.1 if "height_above_road_m" in truth.columns else True
    out = []
    for grp in (truth[truth["kind"] == "marker"], truth[(truth["kind"] != "marker") & on_road]):
        g = grp.sort_values("t")
        out += [g["object_id"].iloc[i] for i in _spread(len(g))] if len(g) else []
    return list(dict.fromkeys(out))


def _spread(n: int) -> list[int]:
    """0..n-1 in an order that spreads the first few over the range (ends and middle first)."""
    order, seen = [], set()
    for level in range(1, 8):
        for f in np.linspace(0.0, 1.0, 2**level + 1 if level > 1 else 3):
            i = int(round(f * (n - 1)))
            if i not in seen:
                seen.add(i)
                order.append(i)
    return order + [i for i in range(n) if i not in seen]


def injected_correction(rig, rig_true, camera: str) -> np.ndarray:
    """The injected error as a correction_sensor_R_FLU roll-pitch-yaw (deg) of the nominal camera."""
    R0 = rig.cameras[camera].R_cam2rig @ S_RDF_TO_FLU.T
    R1 = rig_true.cameras[camera].R_cam2rig @ S_RDF_TO_FLU.T
    return Rotation.from_matrix(R0.T @ R1).as_euler("xyz", degrees=True)


def mean_heading_error_deg(scenario, rig, track, clicks) -> float:
    """The drive's mean GNSS heading error (track minus truth) at the clicks' times."""
    sc = sim.get_scenario(scenario)
    t = clicks["t_us"].to_numpy(np.int64)
    truth = true_pose(sc, rig, (t - T0_US) * 1e-6).heading_deg
    got = track.pose_at(t, TRUE_LATENCY_MS).heading_deg
    return float(np.mean((got - truth + 180.0) % 360.0 - 180.0))


def scored(fused: pd.DataFrame, truth: pd.DataFrame, ids) -> pd.DataFrame:
    """Horizontal error and the 2-D Mahalanobis distance of the truth for the objects `ids`.

    The error is taken in the local east/north frame at the truth, the frame `cov_ee, cov_en, cov_nn` are stated
    in (true north), not as a difference of UTM33 coordinates: UTM33's grid north is turned from true north by the
    meridian convergence, about 4.1 deg at 63.4 N 10.4 E (the scenarios' site, 4.6 deg west of the zone's central
    meridian), and a thin ellipse (an along-track latency sigma of 1.2 m against 0.1 m across) turned by 4 deg
    misses a 2.5 m along-track error by 0.18 m across: d2 7.5 (out) instead of 4.3 (in)."""
    f = fused.set_index("object_id").loc[list(ids)]
    t = truth.set_index("object_id").loc[list(ids)]
    t_lat, t_lon = geodesy.latlon_from_utm33(t["e_utm33"].to_numpy(float), t["n_utm33"].to_numpy(float))
    de, dn = geodesy.enu_from_latlon(t_lat, t_lon, f["lat"].to_numpy(float), f["lon"].to_numpy(float))
    c = np.stack([f["cov_ee"], f["cov_en"], f["cov_en"], f["cov_nn"]], axis=1).astype(float).reshape(-1, 2, 2)
    d = np.stack([de, dn], axis=1)
    with np.errstate(invalid="ignore"):
        d2 = np.einsum("ni,nij,nj->n", d, np.linalg.inv(c), d)
    return pd.DataFrame({"object_id": list(ids), "error_m": np.hypot(de, dn), "d2": d2,
                         "sigma_m": f["sigma_m"].to_numpy(float)})


def fused_positions(rig, track, clicks, latency_ms, noise, calibration=None) -> pd.DataFrame:
    est = locate(rig, track, clicks, latency_ms=latency_ms, noise=noise)
    return fuse_3d(rig, track, est, method="auto", latency_ms=latency_ms, noise=noise, calibration=calibration)


def run_drive(scenario: str, seed: int, work: Path, draw=draw_errors, click_sigmas=CLICK_SIGMAS_PX,
              loo: bool = True) -> list[dict]:
    """One simulated drive: every (click noise, control count) case; rows of figures."""
    rng = np.random.default_rng([seed, SCENARIOS.index(scenario)])
    knobs, session_latency = draw(rng)
    s = sim.simulate(scenario, work / f"{scenario}{seed}", seed=seed, knobs=knobs, render=False)
    rig = load_rig(s.out_dir / "rig.json")
    rig_true = sim.true_rig(rig, knobs)
    truth = s.truth
    base = pick_clicks(s.clicks_truth)
    order = control_order(truth, base)
    never = set(order[:max(CONTROLS)])
    score_ids = [o for o in dict.fromkeys(base["object_id"]) if o not in never]
    inj = injected_correction(rig, rig_true, CAMERA)
    h_bar = mean_heading_error_deg(scenario, rig, s.track, base)
    injected = {"roll_deg": inj[0], "pitch_deg": inj[1], "yaw_deg": inj[2], "height_m": knobs.cam_height_m,
                LATENCY: TRUE_LATENCY_MS, "yaw_effective_deg": inj[2] + h_bar}
    rows = []
    for sigma_px in click_sigmas:
        clicks = sim.add_click_noise(base, sigma_px, seed=seed)
        noise = replace(PRIOR, pixel_px=max(sigma_px, 1.0))
        unc = scored(fused_positions(rig, s.track, clicks, session_latency, noise), truth, score_ids)
        orc = scored(fused_positions(rig_true, s.track, clicks, TRUE_LATENCY_MS,
                                     replace(ORACLE, pixel_px=noise.pixel_px)), truth, score_ids)
        for n_ctrl in CONTROLS:
            ctrl = check_control(truth[truth["object_id"].isin(order[:n_ctrl])]) if n_ctrl else None
            t0 = time.perf_counter()
            res = calibrate(rig, s.track, clicks, ctrl, fit=("roll", "pitch", "yaw", "height", "latency"),
                            latency_ms=session_latency, noise=noise, loo=loo and n_ctrl > 0)
            dt = time.perf_counter() - t0
            cal = res.calibration
            rig_c = cal.apply(rig)
            cal_f = fused_positions(rig_c, s.track, clicks, cal.latency_ms, cal.noise(noise), cal)
            got = scored(cal_f, truth, score_ids)
            fit = {p: (cal.value(f"{CAMERA}.{p}") if p != LATENCY else cal.latency_ms,
                       cal.sigma(f"{CAMERA}.{p}") if p != LATENCY else cal.latency_sigma_ms,
                       (f"{CAMERA}.{p}" if p != LATENCY else LATENCY) in cal.fitted) for p in PARAMS}
            rows.append({"scenario": scenario, "seed": seed, "click_px": sigma_px, "n_control": n_ctrl,
                         "uncal": unc, "cal": got, "oracle": orc, "fit": fit, "injected": injected,
                         "seconds": dt, "loo": res.control, "unobservable": [u["parameter"] for u in
                                                                             res.unobservable]})
    return rows


def run_exact_world(scenario: str, seed: int, work: Path) -> list[dict]:
    """The same injected calibration with nothing else wrong (no GNSS or heading noise, exact clicks): what the
    calibration alone can reach."""
    rng = np.random.default_rng([seed, SCENARIOS.index(scenario)])
    knobs, session_latency = draw_errors(rng)
    knobs = replace(knobs, gnss_sigma_m=0.0, heading_sigma_deg=0.0)
    s = sim.simulate(scenario, work / f"{scenario}{seed}x", seed=seed, knobs=knobs, render=False)
    rig = load_rig(s.out_dir / "rig.json")
    rig_true = sim.true_rig(rig, knobs)
    clicks = pick_clicks(s.clicks_truth)
    order = control_order(s.truth, clicks)
    score_ids = [o for o in dict.fromkeys(clicks["object_id"]) if o not in set(order[:max(CONTROLS)])]
    noise = replace(PRIOR, heading_deg=0.0, gnss_m=0.0, pixel_px=0.1)
    orc = scored(fused_positions(rig_true, s.track, clicks, TRUE_LATENCY_MS, replace(ORACLE, heading_deg=0.0,
                                                                                     gnss_m=0.0, pixel_px=0.1)),
                 s.truth, score_ids)
    rows = []
    for n_ctrl in CONTROLS:
        ctrl = check_control(s.truth[s.truth["object_id"].isin(order[:n_ctrl])]) if n_ctrl else None
        cal = calibrate(rig, s.track, clicks, ctrl, latency_ms=session_latency, noise=noise, loo=False).calibration
        got = scored(fused_positions(cal.apply(rig), s.track, clicks, cal.latency_ms, cal.noise(noise), cal),
                     s.truth, score_ids)
        rows.append({"scenario": scenario, "n_control": n_ctrl, "cal": got, "oracle": orc})
    return rows


def _p95(frames) -> float:
    e = np.concatenate([f["error_m"].to_numpy(float) for f in frames])
    return float(np.percentile(e[np.isfinite(e)], 95))


def _cover(frames) -> float:
    d2 = np.concatenate([f["d2"].to_numpy(float) for f in frames])
    return float(np.mean(d2 <= CHI2_2DOF_95))


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval (95 %) of a binomial share k / n."""
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return float(c - h), float(c + h)


def coverage_stats(frames, n_boot: int = 2000, seed: int = 0, strata=None) -> dict:
    """Coverage of a case over its drives (`frames`: one scored table per drive): k of n objects inside the
    stated 95 % ellipse, the Wilson interval (as if the objects were independent), the interval by resampling
    whole drives (the objects of one drive share its calibration error, so they are in or out together: this one
    is honest; with `strata`, one label per drive, drives are resampled within their stratum, so a pooled figure
    keeps each scenario's share of drives), and `scale` = sqrt(median d2 / 1.386), the factor by which the errors
    exceed the stated sigmas (> 1: the sigmas are too small; < 1: too large; 1.386: the median of chi-square with
    2 dof)."""
    per = [(int(np.sum(f["d2"].to_numpy(float) <= CHI2_2DOF_95)), int(len(f))) for f in frames]
    k, n = sum(a for a, _ in per), sum(b for _, b in per)
    rng = np.random.default_rng(seed)
    kk, nn = np.array([a for a, _ in per], float), np.array([b for _, b in per], float)
    labels = np.asarray(strata if strata is not None else [0] * len(per))
    pick = np.concatenate([rng.choice(np.flatnonzero(labels == g), (n_boot, int(np.sum(labels == g))))
                           for g in dict.fromkeys(labels.tolist())], axis=1)
    boot = kk[pick].sum(axis=1) / np.maximum(nn[pick].sum(axis=1), 1)
    d2 = np.concatenate([f["d2"].to_numpy(float) for f in frames])
    return {"k": k, "n": n, "drives": len(per), "cover": k / n if n else float("nan"), "wilson": wilson(k, n),
            "by_drive": (float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))),
            "scale": float(np.sqrt(np.nanmedian(d2) / 1.386))}


def _cover_cell(st: dict) -> str:
    return (f"{100 * st['cover']:.0f} % ({st['k']}/{st['n']}; {100 * st['wilson'][0]:.0f}-"
            f"{100 * st['wilson'][1]:.0f}; by drive {100 * st['by_drive'][0]:.0f}-{100 * st['by_drive'][1]:.0f}); "
            f"x{st['scale']:.2f}")


# ------------------------------------------------------------------------------------------------ the peer


def peer_single_frame(seed: int = 0) -> list[str]:
    """cameratransform's landmark fit of one parked pinhole frame beside geoloc's on the same pixels, or a line
    saying it is not installed."""
    try:
        import cameratransform as ct
    except ImportError as exc:
        return [f"cameratransform is not installed (the benchmark-only extra; {exc.name or 'import'} missing): "
                "its single-frame landmark fit is not compared here."]
    from geoloc.geodesy import latlon_from_enu
    from geoloc.ground import rig_to_pixel
    from geoloc.track import Track

    rng = np.random.default_rng(seed)
    w, h, f = 1920, 1208, 1000.0
    pitch_down, height = 5.0, 1.5
    raw = {"rig": {"sensors": [{"name": "cam", "protocol": "camera.virtual", "properties": {
        "Model": "pinhole", "width": str(w), "height": str(h), "cx": str((w - 1) / 2), "cy": str((h - 1) / 2),
        "fx": str(f), "fy": str(f)}, "nominalSensor2Rig_FLU": {"roll-pitch-yaw": [0.0, pitch_down, 0.0],
                                                              "t": [0.0, 0.0, height]}}]}, "version": 7}
    from geoloc.rig import rig_from_dict

    rig = rig_from_dict(raw, "pinhole rig")
    d = {"roll": 0.05, "pitch": 0.2, "yaw": -0.15, "height": 0.02}
    true_cam = rig.cameras["cam"].with_extrinsics_offset(d["roll"], d["pitch"], d["yaw"], (0, 0, d["height"]))
    lat0, lon0, heading = 63.43, 10.40, 30.0
    t = np.array([0, 1_000_000], dtype=np.int64)
    track = Track.from_arrays(t, np.full(2, lat0), np.full(2, lon0), heading_deg=np.full(2, heading),
                              sigma_m=np.full(2, 0.01), source="parked")
    # N_LANDMARKS landmarks on the ground 5-30 m ahead, +-5 m to the sides
    k = N_LANDMARKS
    fwd = rng.uniform(5, 30, k)
    side = rng.uniform(-5, 5, k)
    hr = np.radians(heading)
    e = fwd * np.sin(hr) - side * np.cos(hr)
    n = fwd * np.cos(hr) + side * np.sin(hr)
    lat, lon = latlon_from_enu(lat0, lon0, e, n)
    p_rig = np.column_stack([fwd, side, np.zeros(k)])
    uv, _ = rig_to_pixel(true_cam, p_rig)
    uv = uv + rng.normal(0, 1.0, uv.shape)
    clicks = pd.DataFrame({"object_id": [f"L{i}" for i in range(k)], "camera": "cam", "t_us": 500_000,
                           "u": uv[:, 0], "v": uv[:, 1]})
    control = check_control(pd.DataFrame({"object_id": clicks["object_id"], "lat": lat, "lon": lon}))
    t0 = time.perf_counter()
    res = calibrate(rig, track, clicks, control, fit=("roll", "pitch", "yaw", "height"), noise=Noise(gnss_m=0.0),
                    loo=False)
    t_ours = time.perf_counter() - t0
    cal = res.calibration
    names = {q: f"cam.{q}_deg" if q != "height" else "cam.height_m" for q in d}
    ours = {q: (cal.value(names[q]), cal.sigma(names[q]), names[q] in cal.fitted) for q in d}
    R0, R1 = (c.R_cam2rig @ S_RDF_TO_FLU.T for c in (rig.cameras["cam"], true_cam))
    inj = Rotation.from_matrix(R0.T @ R1).as_euler("xyz", degrees=True)
    truth = {"roll": inj[0], "pitch": inj[1], "yaw": inj[2], "height": d["height"]}
    cam_ct = ct.Camera(ct.RectilinearProjection(focallength_px=f, image=(w, h), center=((w - 1) / 2, (h - 1) / 2)),
                       ct.SpatialOrientation(elevation_m=height, tilt_deg=90 - pitch_down, roll_deg=0.0,
                                             heading_deg=heading))
    cam_ct.setGPSpos(lat0, lon0)
    cam_ct.addLandmarkInformationGPS(uv, np.column_stack([lat, lon, np.zeros(k)]), [0.01, 0.01, 0.01])
    t0 = time.perf_counter()
    cam_ct.fit([ct.FitParameter("elevation_m", lower=1.0, upper=2.0, value=height),
                ct.FitParameter("tilt_deg", lower=80.0, upper=90.0, value=90 - pitch_down),
                ct.FitParameter("heading_deg", lower=heading - 5, upper=heading + 5, value=heading),
                ct.FitParameter("roll_deg", lower=-5.0, upper=5.0, value=0.0)])
    t_ct = time.perf_counter() - t0
    p = cam_ct.orientation.parameters
    theirs = {"roll": -float(p.roll_deg), "pitch": 90.0 - float(p.tilt_deg) - pitch_down,
              "yaw": heading - float(p.heading_deg), "height": float(p.elevation_m) - height}
    rows = []
    for q in d:
        u = 100.0 if q == "height" else 1.0
        v, sg, fitted = ours[q]
        rows.append([q, f"{truth[q] * u:+.3f}", f"{v * u:+.3f} +- {sg * u:.3f}" + ("" if fitted else " (n.o.)"),
                     f"{theirs[q] * u:+.3f}"])
    return [f"One parked pinhole frame (1920x1208, f 1000 px, 1.5 m up, 5 deg down), {k} ground landmarks 5-30 m "
            "ahead with 1 px click noise, their positions known to 1 cm; injected roll 0.05, pitch 0.2, yaw -0.15 "
            "deg, height 2 cm. Corrections (deg; height cm; n.o.: not observable from this frame, it stays at about "
            "0 with the assumed sigma):", "",
            _md_table(["parameter", "injected", "geoloc.calibrate", "cameratransform 1.2.1 fit"], rows), "",
            f"Time: geoloc {t_ours:.2f} s, cameratransform {t_ct:.2f} s (its GPS step is a sphere, 0.25-0.38 % "
            "of the distance at 63 N)."]


# ------------------------------------------------------------------------------------------------ output


def coverage_section(rows, stated, n_stated: int, checks: list) -> list[str]:
    """The coverage per case (1 px clicks): of the issue's drives, and of the coverage drives when there are
    any (which also give the per-case targets)."""
    out = []
    for name, rr, what in (("the drives above (the issue's errors)", rows, None),
                           (f"{n_stated} coverage drives per scenario (errors drawn from the stated assumption)",
                            stated, "stated")):
        rr = [r for r in rr if r["click_px"] == 1.0]
        if not rr:
            continue
        body = []
        for (scen, nc), grp in pd.DataFrame(rr).groupby(["scenario", "n_control"], sort=False):
            st = {k: coverage_stats(list(grp[k])) for k in ("uncal", "cal", "oracle")}
            body.append([scen, nc] + [_cover_cell(st[k]) for k in ("uncal", "cal", "oracle")])
            if what:
                for k, label in (("uncal", "uncalibrated"), ("cal", "calibrated")):
                    if k == "uncal" and nc != CONTROLS[0]:
                        continue  # the same uncalibrated figure in every control row
                    checks.append(_cover_check(f"{scen}, {nc} control, {label}", st[k]))
        out += [f"## Coverage, 1 px clicks: {name}", "",
                "Each cell: the share of objects inside the stated 95 % ellipse (inside / scored; the Wilson "
                "95 % interval as if objects were independent; the 95 % interval resampling whole drives, honest "
                "when the objects of a drive are in or out together); xS: sqrt(median d2 / 1.386), the factor "
                "by which the errors exceed the stated sigmas (> 1: the sigmas are too small; < 1: too large).", "",
                _md_table(["scenario", "control", "uncalibrated", "calibrated", "oracle"], body), ""]
        if what:
            out += pooled_coverage(rr, checks)
    return out


def _cover_check(case: str, st: dict) -> tuple[str, str, bool]:
    """The target row of one case's coverage (`st` from coverage_stats)."""
    return (f"{case}: coverage in 90-98 % ({st['drives']} drives)",
            f"{100 * st['cover']:.1f} % ({st['k']}/{st['n']}, by drive "
            f"{100 * st['by_drive'][0]:.0f}-{100 * st['by_drive'][1]:.0f} %)", 0.90 <= st["cover"] <= 0.98)


def pooled_coverage(rr, checks: list) -> list[str]:
    """The coverage drives of every scenario pooled, per number of control points: the figure that can measure
    90-98 %. One case has a few drives whose objects are in or out together, so its coverage moves in steps of a
    drive, and all of 6 drives inside (100 %) is what a true 95 % gives most often; pooled over the scenarios the
    drives are 4 times as many. Drives are resampled within their scenario."""
    df = pd.DataFrame(rr)
    body = []
    for nc, grp in df.groupby("n_control", sort=False):
        st = {k: coverage_stats(list(grp[k]), strata=list(grp["scenario"])) for k in ("uncal", "cal", "oracle")}
        body.append([nc] + [_cover_cell(st[k]) for k in ("uncal", "cal", "oracle")])
        for k, label in (("uncal", "uncalibrated"), ("cal", "calibrated"), ("oracle", "oracle")):
            if k != "cal" and nc != CONTROLS[0]:
                continue  # the same uncalibrated and oracle figures in every control row
            checks.append(_cover_check(f"every scenario pooled, {nc} control, {label}", st[k]))
    return ["Every scenario's coverage drives pooled (drives resampled within their scenario):", "",
            _md_table(["control", "uncalibrated", "calibrated", "oracle"], body), ""]


def plot(table: pd.DataFrame, path: Path) -> None:
    scenarios = [x for x in SCENARIOS if x in set(table["scenario"])]
    fig = Figure(figsize=(4.3 * len(scenarios) + 0.5, 4.6))
    FigureCanvasAgg(fig)
    axes = np.atleast_1d(fig.subplots(1, len(scenarios), sharey=True))
    colors = {"uncalibrated": PALETTE[3], "calibrated": PALETTE[1], "oracle": PALETTE[2]}
    for ax, scen in zip(axes, scenarios, strict=True):
        g = table[(table["scenario"] == scen) & (table["click_px"] == 1.0)]
        x = np.arange(len(CONTROLS))
        for k, (name, col) in enumerate(colors.items()):
            vals = [float(g.loc[g["n_control"] == c, name + "_p95"].iloc[0]) for c in CONTROLS]
            ax.bar(x + (k - 1) * 0.26, vals, 0.24, color=col, label=name if scen == scenarios[0] else None)
            for xi, v in zip(x, vals, strict=True):
                ax.text(xi + (k - 1) * 0.26, v * 1.08, f"{v:.2f}", ha="center", fontsize=8, color="#282828")
        ge = table[(table["scenario"] == scen) & (table["click_px"] == 0.0)]
        ax.scatter(x, [float(ge.loc[ge["n_control"] == c, "calibrated_p95"].iloc[0]) for c in CONTROLS],
                   marker="D", color="#282828", zorder=4, s=28,
                   label="calibrated, exact clicks" if scen == scenarios[0] else None)
        ax.axhline(0.05, color="#464646", linestyle="--", linewidth=1.0)
        ax.set_yscale("log")
        ax.set_ylim(0.005, 5)
        ax.set_xticks(x, [f"{c} control" for c in CONTROLS])
        ax.set_title(scen, loc="left", fontsize=12, fontweight="bold", color="#282828")
        ax.grid(True, axis="y", which="major", color="#e4e4e4")
        ax.set_axisbelow(True)
        for side in ("top", "right"):
            ax.spines[side].set_visible(False)
    axes[0].set_ylabel("fused p95 of the other objects (m, log)", fontsize=11)
    fig.legend(loc="lower center", fontsize=10, frameon=False, ncols=4)
    fig.suptitle("Calibration from a drive's own clicks: fused p95 of the objects that are not control points",
                 x=0.01, y=0.98, ha="left", fontsize=13, fontweight="bold", color="#282828")
    fig.text(0.01, 0.89, "injected per drive: pitch and yaw 0.1-0.3 deg, roll 0.05 deg, height 2 cm, latency off by "
             "30-100 ms; bars: 1 px clicks, diamonds: exact clicks; dashed: 5 cm", ha="left", fontsize=10.5,
             color="#464646")
    fig.tight_layout(rect=(0, 0.07, 1, 0.86))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", dpi=100, facecolor="white", metadata={"Software": None})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="drives per scenario (default 3)")
    ap.add_argument("--coverage-drives", type=int, default=0, metavar="N",
                    help="N more drives per scenario for coverage alone, their errors drawn from the stated "
                         "assumption (1 px clicks, no leave-one-out; default 0)")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS), help="comma-separated (default: all four)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    import tempfile

    scenarios = [x for x in args.scenarios.split(",") if x]
    if not scenarios or any(x not in SCENARIOS for x in scenarios):
        ap.error(f"--scenarios: a comma-separated subset of {','.join(SCENARIOS)}")

    t_all = time.perf_counter()
    rows, exact, stated = [], [], []
    with tempfile.TemporaryDirectory(prefix="bench_calibrate_") as tmp:
        for scen in scenarios:
            for seed in range(args.seeds):
                rows += run_drive(scen, seed, Path(tmp))
                exact += run_exact_world(scen, seed, Path(tmp))
            for k in range(args.coverage_drives):
                stated += run_drive(scen, COVERAGE_SEED0 + k, Path(tmp), draw=draw_stated, click_sigmas=(1.0,),
                                    loo=False)
    summary = []
    for (scen, px, nc), grp in pd.DataFrame(rows).groupby(["scenario", "click_px", "n_control"], sort=False):
        summary.append({"scenario": scen, "click_px": px, "n_control": nc,
                        "uncalibrated_p95": _p95(grp["uncal"]), "calibrated_p95": _p95(grp["cal"]),
                        "oracle_p95": _p95(grp["oracle"]), "uncalibrated_cover": _cover(grp["uncal"]),
                        "calibrated_cover": _cover(grp["cal"]), "oracle_cover": _cover(grp["oracle"]),
                        "n": int(sum(len(f) for f in grp["cal"])), "seconds": float(grp["seconds"].mean())})
    table = pd.DataFrame(summary)
    checks = []
    for r in table.itertuples():
        label = f"{r.scenario}, {'exact' if r.click_px == 0 else '1 px'} clicks, {r.n_control} control"
        if r.n_control >= 3 and r.click_px == 0:
            checks.append((f"{label}: p95 < 5 cm", f"{r.calibrated_p95:.3f} m", r.calibrated_p95 < 0.05))
        if r.n_control >= 3 and r.click_px > 0:
            checks.append((f"{label}: p95 within 25 % of the oracle", f"{r.calibrated_p95 / r.oracle_p95:.2f}x",
                           r.calibrated_p95 <= 1.25 * r.oracle_p95))
            checks.append((f"{label}: p95 at most half of uncalibrated",
                           f"{r.calibrated_p95 / r.uncalibrated_p95:.2f}x", r.calibrated_p95 <= 0.5 *
                           r.uncalibrated_p95))
        if r.n_control == 0:
            checks.append((f"{label}: never worse than uncalibrated", f"{r.calibrated_p95 / r.uncalibrated_p95:.2f}x",
                           r.calibrated_p95 <= r.uncalibrated_p95))
    ex = []
    for (scen, nc), grp in pd.DataFrame(exact).groupby(["scenario", "n_control"], sort=False):
        ex.append([scen, nc, f"{_p95(grp['cal']):.4f}", f"{_p95(grp['oracle']):.4f}"])
        if nc >= 3:
            checks.append((f"{scen}, exact clicks and exact GNSS, {nc} control: p95 < 5 cm",
                           f"{_p95(grp['cal']):.3f} m", _p95(grp["cal"]) < 0.05))
    cover_all = {k: _cover(pd.DataFrame(rows)[k]) for k in ("uncal", "cal")}
    for k, name in (("uncal", "uncalibrated"), ("cal", "calibrated")):
        checks.append((f"coverage of the stated 95 % ({name}, every case pooled, the issue's errors) in 90-98 %",
                       f"{100 * cover_all[k]:.1f} %", 0.90 <= cover_all[k] <= 0.98))
    cov_lines = coverage_section(rows, stated, args.coverage_drives, checks)
    lines = [f"# Calibration benchmark ({args.seeds} drives per scenario)", "",
             f"Injected per drive: pitch, yaw +-U(0.1, 0.3) deg, roll +-0.05 deg, height +-2 cm, session latency "
             f"off by +-U(30, 100) ms (true {TRUE_LATENCY_MS:g} ms); RTK 2 cm and heading 0.1 deg wandering over "
             f"10 s; {CLICKS_PER_OBJECT} clicks per object within {CLICK_RANGE_M:g} m. p95 of the horizontal "
             "error of the fused positions of the objects that are never control points; cover = truth inside "
             "the stated 95 % ellipse.", "",
             _md_table(["scenario", "clicks", "control", "uncalibrated p95", "calibrated p95", "oracle p95",
                        "cover uncal.", "cover cal.", "cover oracle", "objects", "fit s"],
                       [[r.scenario, "exact" if r.click_px == 0 else "1 px", r.n_control,
                         f"{r.uncalibrated_p95:.3f}", f"{r.calibrated_p95:.3f}", f"{r.oracle_p95:.3f}",
                         f"{100 * r.uncalibrated_cover:.0f} %", f"{100 * r.calibrated_cover:.0f} %",
                         f"{100 * r.oracle_cover:.0f} %", r.n, f"{r.seconds:.1f}"] for r in table.itertuples()]),
             "", "With exact clicks the oracle itself is 5-10 cm off at p95: the track's RTK and heading errors. "
             "With those at zero too (exact clicks, exact GNSS), what the calibration alone reaches:", "",
             _md_table(["scenario", "control", "calibrated p95 (m)", "oracle p95 (m)"], ex),
             "", "## Fitted against injected (1 px clicks, 3 control points)", "",
             "Corrections in the convention of geoloc.calibration (deg; height cm; latency ms, absolute); yaw is "
             "compared with the injected yaw plus the drive's mean heading error (a heading bias is a yaw to "
             "every click). `n.o.`: not observable from this drive (it stays at about the assumption: near the input "
             "value, with about the assumed sigma).", ""]
    frows = []
    for r in rows:
        if r["click_px"] != 1.0 or r["n_control"] != 3:
            continue
        cells = [r["scenario"], r["seed"]]
        for p in PARAMS:
            inj = r["injected"]["yaw_effective_deg" if p == "yaw_deg" else p]
            v, s, fitted = r["fit"][p]
            k = 100.0 if p == "height_m" else 1.0
            cells.append(f"{inj * k:+.3f} / {v * k:+.3f} +- {s * k:.3f}" + ("" if fitted else " n.o.") +
                         (f" ({(v - inj) / s:+.1f} s)" if fitted and s > 0 else ""))
        frows.append(cells)
    lines.append(_md_table(["scenario", "seed", "roll: injected / fitted", "pitch", "yaw (+ heading error)",
                            "height (cm)", "latency (ms)"], frows))
    loo = pd.concat([r["loo"].assign(scenario=r["scenario"]) for r in rows if r["n_control"] > 0 and len(r["loo"])],
                    ignore_index=True)
    lines += ["", f"Leave-one-out error of the control points (fit without it, its own fused position), all "
              f"cases: median {loo['loo_error_m'].median():.3f} m, p95 {loo['loo_error_m'].quantile(0.95):.3f} m "
              f"(after the fit with it: median {loo['residual_after_m'].median():.3f} m; before: "
              f"{loo['residual_before_m'].median():.3f} m).", "", *cov_lines, "## Targets", "",
              _md_table(["target", "measured", ""], [[a, b, "PASS" if c else "FAIL"] for a, b, c in checks]),
              "", "## cameratransform, one frame", ""]
    lines += peer_single_frame()
    png = args.out / "calibration_p95.png"
    plot(table, png)
    lines += ["", f"Plot: `{png.name}`. Total run time {time.perf_counter() - t_all:.0f} s."]
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "calibrate.md").write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
