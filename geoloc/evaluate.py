"""Estimates against ground truth: per-row error in metres (WGS84 geodesic) and summaries.

Truth and estimates may each be given as `lat, lon` (EPSG:4326) or `e_utm33, n_utm33` (EPSG:25833, CPOS).
Estimates are either per click (from `geoloc locate`) or fused per object (`--fuse`); only rows with status `ok`
are scored. Summaries: count, median, p95, max, and the same per 5 m distance bin when the estimates carry a
distance (`range_m`, else `distance_m`).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from geoloc import geodesy
from geoloc.errors import InputError


def latlon_of(df: pd.DataFrame, source: str) -> tuple[np.ndarray, np.ndarray]:
    """The lat/lon columns of a frame, converting from EPSG:25833 when only `e_utm33, n_utm33` are there."""
    if {"lat", "lon"} <= set(df.columns) and df["lat"].notna().any():
        return df["lat"].to_numpy(float), df["lon"].to_numpy(float)
    if {"e_utm33", "n_utm33"} <= set(df.columns):
        return geodesy.latlon_from_utm33(df["e_utm33"].to_numpy(float), df["n_utm33"].to_numpy(float))
    raise InputError("needs columns 'lat, lon' or 'e_utm33, n_utm33'", source)


def summarize(err_m: np.ndarray) -> dict:
    err_m = np.asarray(err_m, float)
    err_m = err_m[np.isfinite(err_m)]
    if err_m.size == 0:
        return {"n": 0, "median_m": np.nan, "p95_m": np.nan, "max_m": np.nan, "mean_m": np.nan}
    return {
        "n": int(err_m.size),
        "median_m": float(np.median(err_m)),
        "p95_m": float(np.percentile(err_m, 95)),
        "max_m": float(err_m.max()),
        "mean_m": float(err_m.mean()),
    }


def evaluate(
    estimates: pd.DataFrame, truth: pd.DataFrame, bin_m: float = 5.0, est_source="estimates",
    truth_source="truth",
) -> tuple[pd.DataFrame, dict, pd.DataFrame]:
    """Returns (rows with `error_m`, overall summary, per-distance-bin summary)."""
    if "object_id" not in estimates.columns:
        raise InputError("missing column 'object_id'", est_source)
    if "object_id" not in truth.columns:
        raise InputError("missing column 'object_id'", truth_source)
    tlat, tlon = latlon_of(truth, truth_source)
    t = pd.DataFrame({"object_id": truth["object_id"].astype(str), "truth_lat": tlat, "truth_lon": tlon})
    dup = t["object_id"].duplicated()
    if dup.any():
        i = int(np.flatnonzero(dup.to_numpy())[0])
        raise InputError(f"object_id {t['object_id'].iloc[i]!r} appears twice", truth_source, f"row {i + 2}")
    est = estimates.copy()
    if "status" in est.columns:
        est = est[est["status"].astype(str) == "ok"]
    elat, elon = latlon_of(est, est_source) if len(est) else (np.zeros(0), np.zeros(0))
    est = est.assign(lat=elat, lon=elon, object_id=est["object_id"].astype(str))
    rows = est.merge(t, on="object_id", how="left")
    rows["error_m"] = geodesy.geodesic_distance_m(
        rows["lat"].to_numpy(float), rows["lon"].to_numpy(float),
        rows["truth_lat"].to_numpy(float), rows["truth_lon"].to_numpy(float),
    )
    summary = summarize(rows["error_m"])
    summary["no_truth"] = int(rows["truth_lat"].isna().sum())
    dist_col = "range_m" if "range_m" in rows.columns else ("distance_m" if "distance_m" in rows else None)
    if dist_col is not None and len(rows):
        d = rows[dist_col].to_numpy(float)
        lo = np.floor(d / bin_m) * bin_m
        bins = []
        for b in np.unique(lo[np.isfinite(lo)]):
            s = summarize(rows["error_m"].to_numpy(float)[lo == b])
            bins.append({"bin": f"{b:g}-{b + bin_m:g} m", **s})
        by_bin = pd.DataFrame(bins)
    else:
        by_bin = pd.DataFrame(columns=["bin", "n", "median_m", "p95_m", "max_m", "mean_m"])
    return rows, summary, by_bin


def nearest_truth(lat, lon, kinds, truth: pd.DataFrame | None, radius_m: float) -> tuple[np.ndarray, list[str]]:
    """(error_m, truth_id) of each estimate against the nearest CPOS truth object of the same kind within
    `radius_m` (NaN and "" when there is none). `truth`: `object_id, kind, lat, lon`. The horizontal distance is
    taken in the tangent plane at the estimate (sub-millimetre within a few metres)."""
    lat = np.atleast_1d(np.asarray(lat, float))
    lon = np.atleast_1d(np.asarray(lon, float))
    n = lat.size
    errs = np.full(n, np.nan)
    tids = [""] * n
    if truth is None or len(truth) == 0 or n == 0:
        return errs, tids
    de, dn = geodesy.enu_from_latlon(lat[:, None], lon[:, None], truth["lat"].to_numpy(float)[None, :],
                                     truth["lon"].to_numpy(float)[None, :])
    d = np.hypot(de, dn)
    d = np.where(np.asarray(kinds, dtype=object)[:, None] == truth["kind"].to_numpy()[None, :], d, np.inf)
    j = np.argmin(d, axis=1)
    best = d[np.arange(n), j]
    ids = truth["object_id"].astype(str).to_numpy()
    for k in np.flatnonzero(best <= radius_m):
        errs[k] = best[k]
        tids[k] = str(ids[j[k]])
    return errs, tids
