"""Error analysis of an annotation session: the numbers behind the plots the app shows and the report ships.

* `error_tables(observations, fused, truth, track, latency_ms)`: with CPOS truth, one row per observation and one
  per fused object with `error_m` (geodesic metres to the truth point the object was matched to), the distance
  (`range_m` / `mean_range_m`, horizontal from the camera) and the vehicle speed at the click (`speed_mps` /
  `mean_speed_mps`). These go straight into `geoloc.plots.error_plots`.
* `error_summary(err)`: n, median, p95, max.
* `spread_table(observations)`: without truth, the self-consistency check: per object observed at least twice, the
  spread of its observations around their mean (`geoloc.plots.observation_spread`, in UTM33 metres).
* `analysis_pngs(...)`: the PNGs for a session: error vs distance and vs speed when there is truth, and the spread.
* `session_latency(rig, track, observations)`: `geoloc.latency.estimate_latency` on the stored clicks.
* `error_analysis(view, truth, track)` and `view_pngs(view, truth, track)`: the above of a session's read model
  (`geoloc.workflow.SessionView`), what the app's Analysis tab and the report read.

`observations` is `geoloc.session.Session.observations_frame()` (object_id, camera, t_us, u, v, status, lat, lon,
range_m, ...); `fused` has object_id and `truth_id` (the CPOS truth object it was matched to, "" for none) or
`error_m`; `truth` has object_id and lat, lon (or e_utm33, n_utm33).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from geoloc import geodesy
from geoloc.export import positions

OBS_COLUMNS = ["observation_id", "object_id", "camera", "t_us", "range_m", "speed_mps", "error_m"]
PER_OBJECT_COLUMNS = ["object_id", "n_obs", "mean_range_m", "mean_speed_mps", "error_m"]  # error_tables' 2nd


def _ok(observations: pd.DataFrame) -> pd.DataFrame:
    obs = observations
    if "status" in obs.columns:
        obs = obs[obs["status"] == "ok"]
    lat = pd.to_numeric(obs["lat"], errors="coerce").to_numpy(float) if len(obs) else np.zeros(0)
    lon = pd.to_numeric(obs["lon"], errors="coerce").to_numpy(float) if len(obs) else np.zeros(0)
    return obs[np.isfinite(lat) & np.isfinite(lon)].reset_index(drop=True)


def speeds_at(track, t_us, latency_ms: float = 0.0) -> np.ndarray:
    """Vehicle speed (m/s) at frame times `t_us` (NaN where there is no pose)."""
    t = np.asarray(t_us, dtype=np.int64)
    if t.size == 0:
        return np.zeros(0)
    pose = track.pose_at(t, latency_ms)
    return np.where(pose.status == 0, pose.speed_mps, np.nan).astype(float)


def error_tables(observations: pd.DataFrame, fused: pd.DataFrame, truth: pd.DataFrame | None, track=None,
                 latency_ms: float = 0.0) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(per-observation table, per-object table), see the module docstring. Without truth `error_m` is NaN."""
    obs = _ok(observations)
    n = len(obs)
    spd = speeds_at(track, obs["t_us"].to_numpy(np.int64), latency_ms) if track is not None and n else np.full(
        n, np.nan)
    err = np.full(n, np.nan)
    truth_of: dict[str, tuple[float, float]] = {}
    if truth is not None and len(truth):
        tlat, tlon, _, _ = positions(truth, "truth")
        truth_of = {str(o): (a, b) for o, a, b in zip(truth["object_id"], tlat, tlon, strict=True)}
    tid_of: dict[int, str] = {}
    if fused is not None and len(fused) and "truth_id" in fused.columns:
        tid_of = {int(o): str(t) for o, t in zip(fused["object_id"], fused["truth_id"], strict=True) if t}
    if n and truth_of and tid_of:
        pairs = [truth_of.get(tid_of.get(int(o), ""), (np.nan, np.nan)) for o in obs["object_id"]]
        la2 = np.array([p[0] for p in pairs], float)
        lo2 = np.array([p[1] for p in pairs], float)
        ok = np.isfinite(la2) & np.isfinite(lo2)
        if ok.any():
            err[ok] = geodesy.geodesic_distance_m(obs["lat"].to_numpy(float)[ok], obs["lon"].to_numpy(float)[ok],
                                                  la2[ok], lo2[ok])
    rng = pd.to_numeric(obs["range_m"], errors="coerce").to_numpy(float) if n else np.zeros(0)
    per_obs = pd.DataFrame({"observation_id": obs.get("observation_id", pd.Series(range(n))).to_numpy(),
                            "object_id": obs["object_id"].to_numpy() if n else [],
                            "camera": obs["camera"].to_numpy() if n else [],
                            "t_us": obs["t_us"].to_numpy(np.int64) if n else np.zeros(0, np.int64),
                            "range_m": rng, "speed_mps": spd, "error_m": err}, columns=OBS_COLUMNS)

    rows = []
    fused_err = {}
    if fused is not None and len(fused) and "error_m" in fused.columns:
        fused_err = {int(o): float(e) for o, e in zip(fused["object_id"], fused["error_m"], strict=True)}
    ids = fused["object_id"].to_numpy() if fused is not None and len(fused) else np.unique(
        per_obs["object_id"].to_numpy())
    grouped = {int(k): g for k, g in per_obs.groupby("object_id")} if n else {}
    for oid in ids:
        g = grouped.get(int(oid))
        if g is None:
            continue
        rows.append({"object_id": int(oid), "n_obs": len(g), "mean_range_m": float(np.nanmean(g["range_m"]))
                     if np.isfinite(g["range_m"]).any() else np.nan,
                     "mean_speed_mps": float(np.nanmean(g["speed_mps"])) if np.isfinite(g["speed_mps"]).any()
                     else np.nan,
                     "error_m": fused_err.get(int(oid), np.nan)})
    per_obj = pd.DataFrame(rows, columns=PER_OBJECT_COLUMNS)
    for c in ("mean_range_m", "mean_speed_mps", "error_m"):
        per_obj[c] = pd.to_numeric(per_obj[c], errors="coerce").astype(float)
    return per_obs, per_obj


def error_summary(err) -> dict:
    """n, median, p95 and max of the finite values (NaN when there are none)."""
    e = np.asarray(err, float)
    e = e[np.isfinite(e)]
    if not e.size:
        return {"n": 0, "median": np.nan, "p95": np.nan, "max": np.nan}
    return {"n": int(e.size), "median": float(np.median(e)), "p95": float(np.percentile(e, 95)),
            "max": float(e.max())}


def _utm(obs: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    if not len(obs):
        return np.zeros(0), np.zeros(0)
    e, n = geodesy.utm33_from_latlon(obs["lat"].to_numpy(float), obs["lon"].to_numpy(float))
    return np.atleast_1d(e), np.atleast_1d(n)


def spread_table(observations: pd.DataFrame) -> pd.DataFrame:
    """Per object observed 2+ times: n_obs, rms_m, median_m, max_m of its observations around their mean."""
    from geoloc.plots import observation_spread

    obs = _ok(observations)
    e, n = _utm(obs)
    return observation_spread(obs["object_id"].to_numpy() if len(obs) else [], e, n)


def spread_summary(spread: pd.DataFrame) -> dict:
    """What a `spread_table` says in one line: `n` objects observed 2+ times, the median of their RMS spreads
    (`median_rms_m`) and the widest (`widest_object_id`, `widest_rms_m`); n 0 and NaN when there is none."""
    if not len(spread):
        return {"n": 0, "median_rms_m": float("nan"), "widest_object_id": None, "widest_rms_m": float("nan")}
    worst = spread.sort_values("rms_m").iloc[-1]
    return {"n": len(spread), "median_rms_m": float(np.median(spread["rms_m"])),
            "widest_object_id": worst["object_id"], "widest_rms_m": float(worst["rms_m"])}


def analysis_pngs(observations: pd.DataFrame, fused: pd.DataFrame, truth: pd.DataFrame | None, track=None,
                  latency_ms: float = 0.0) -> dict[str, bytes]:
    """`error_vs_distance.png` and `error_vs_speed.png` (with truth) and `spread.png` (always)."""
    from geoloc.plots import error_plots, spread_plot_png

    out: dict[str, bytes] = {}
    if truth is not None and len(truth):
        per_obs, per_obj = error_tables(observations, fused, truth, track, latency_ms)
        finite = [np.isfinite(pd.to_numeric(t["error_m"], errors="coerce").to_numpy(float)).any()
                  for t in (per_obs, per_obj)]
        if any(finite):
            out.update(error_plots(per_obs, per_obj))
    obs = _ok(observations)
    e, n = _utm(obs)
    out["spread.png"] = spread_plot_png(obs["object_id"].astype(str).to_numpy() if len(obs) else [], e, n)
    return out


def _fused_of(view) -> pd.DataFrame:
    """`object_id, error_m, truth_id` of every fused object of a `SessionView` (what the analysis needs of them)."""
    e = view.estimates
    return e.loc[e["n_obs"] > 0, ["object_id", "error_m", "truth_id"]].reset_index(drop=True)


def view_pngs(view, truth: pd.DataFrame | None, track=None) -> dict[str, bytes]:
    """`analysis_pngs` of a session's read model (`geoloc.workflow.SessionView`: its observations, its fused
    objects, the latency its estimates were made with): what the Analysis tab shows and the report carries."""
    return analysis_pngs(view.observations_frame(), _fused_of(view), truth, track, view.latency_ms)


def error_analysis(view, truth: pd.DataFrame | None, track=None) -> dict:
    """The error analysis of a session's read model (`geoloc.workflow.SessionView`; `truth` and `track`: its
    recording's, as the workflow has them): `pngs` (as `view_pngs`), `errors` ({"per observation": summary,
    "fused objects": summary} of `error_summary`, None without truth) and `spread` (`spread_table`: objects
    observed twice or more) with `spread_summary` (its `spread_summary`)."""
    obs, fused = view.observations_frame(), _fused_of(view)
    errors = None
    if truth is not None:
        per_obs, per_obj = error_tables(obs, fused, truth, track, view.latency_ms)
        errors = {"per observation": error_summary(per_obs["error_m"]),
                  "fused objects": error_summary(per_obj["error_m"])}
    spread = spread_table(obs)
    return {"pngs": analysis_pngs(obs, fused, truth, track, view.latency_ms), "errors": errors,
            "spread": spread, "spread_summary": spread_summary(spread)}


def session_latency(rig, track, observations: pd.DataFrame, **kw):
    """`geoloc.latency.estimate_latency` on a session's live observations (their stored pixels)."""
    from geoloc.latency import LatencyEstimate, estimate_latency

    cols = ["object_id", "camera", "t_us", "u", "v"]
    clicks = observations[cols].copy() if len(observations) else pd.DataFrame(columns=cols)
    clicks["object_id"] = clicks["object_id"].astype(str)
    clicks = clicks[clicks["camera"].isin(list(rig.cameras))]
    if not (clicks["object_id"].value_counts() >= 2).any():
        return LatencyEstimate(np.nan, np.nan, False, 0, 0, np.nan, np.nan,
                               "no object has two or more observations yet: click each sign in several frames "
                               "(at different distances) to estimate the latency")
    return estimate_latency(rig, track, clicks.reset_index(drop=True), **kw)
