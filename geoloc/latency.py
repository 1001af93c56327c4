"""Estimate a constant GNSS latency from the data: static objects must stay put.

An object clicked in several frames is located once per click. With the right latency the estimates of one static
object agree; with a wrong one they smear along the vehicle's path wherever the vehicle accelerates or turns between
the clicks. We find the latency that minimises the spread: the sum over objects of the squared horizontal deviations
of each `ok` estimate from its object's mean (precise mode). A coarse grid finds the basin, a bounded scalar search
refines it, and the 1-sigma uncertainty comes from treating the deviations as a one-parameter least-squares problem
(sigma^2 = s^2 / (J^T J), J = d(deviations)/d(latency)).

On a straight drive at constant speed a latency moves every estimate by the same vector, so the spread does not
depend on it: the latency is unobservable and we say so (`observable=False`) instead of guessing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.optimize import minimize_scalar

from geoloc.errors import InputError
from geoloc.geodesy import enu_from_latlon
from geoloc.locate import Noise, locate_arrays

#: above this 1-sigma uncertainty the latency counts as unobservable
UNOBSERVABLE_SIGMA_MS = 25.0


@dataclass(frozen=True)
class LatencyEstimate:
    latency_ms: float
    sigma_ms: float
    observable: bool
    n_objects: int
    n_obs: int
    rms_spread_m: float  # RMS deviation from the per-object means at the estimate
    rms_spread_zero_m: float  # the same with zero latency
    message: str


# Where a session's GNSS latency comes from: declared by the recording (recording.json `gnss_latency_ms`, the car's
# calibrated value), estimated from the session's clicks (`estimate_latency`), from a calibration, typed by an
# analyst in Settings, or nothing at all (0 ms assumed).
LATENCY_SOURCES = ("recording", "estimated", "calibration", "analyst", "unset")
MOVING_MPS = 1.0  # the drive's speed is its median above this (a parked car's latency costs nothing)


@dataclass(frozen=True)
class LatencyStatus:
    """What a session's GNSS latency rests on and what an error in it costs: every estimate of the drive moves by
    the same `speed_mps * error` along the direction of travel (an error shared by all clicks, not noise). The app
    says so while it is `unset` or not `observable`; a calibration plugs in as `source="calibration"`."""

    latency_ms: float
    source: str  # LATENCY_SOURCES
    observable: bool | None = None  # False: this drive cannot tell it (the recording or an estimate said so)
    speed_mps: float = float("nan")  # the drive's median speed while moving
    note: str = ""  # the recording's or the estimate's own words
    told_by: str = ""  # who said whether it is observable: "recording", "estimate", "calibration" (or nobody)

    @property
    def unset(self) -> bool:
        return self.source == "unset"

    @property
    def doubtful(self) -> bool:
        """Worth a warning: nothing sets it, or the drive cannot tell it and no calibration or recording does
        (a calibration that could not tell it either only kept its assumption: `told_by` "calibration")."""
        return self.unset or (self.observable is False and (self.source not in ("calibration", "recording")
                                                            or self.told_by == "calibration"))

    def shift_m(self, error_ms: float = 100.0) -> float:
        """How far every estimate moves along the drive for `error_ms` of latency error, at the drive's speed."""
        return float(self.speed_mps) * float(error_ms) / 1000.0


def declared_latency(meta: dict | None) -> tuple[float | None, bool | None, str]:
    """(latency_ms or None, observable, note) as a recording.json declares it: `gnss_latency_ms` a number is the
    car's value; present but null means the recording says it could not be told (observable False); absent says
    nothing (None)."""
    meta = meta or {}
    v = meta.get("gnss_latency_ms")
    note = str(meta.get("gnss_latency_note") or "")
    if isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v):
        return float(v), True, note
    return None, (False if "gnss_latency_ms" in meta else None), note


def latency_source(settings: dict, meta: dict | None = None) -> str:
    """The source of a session's latency: its settings' `latency_source`; for a session written before there was
    one, "recording" when it equals the recording's declared value, "unset" at 0 ms, else "analyst"."""
    src = settings.get("latency_source")
    if src in LATENCY_SOURCES:
        return src
    lat = float(settings.get("latency_ms", 0.0))
    declared, _, _ = declared_latency(meta)
    if declared is not None and abs(declared - lat) < 1e-9:
        return "recording"
    return "unset" if lat == 0.0 else "analyst"


def latency_status(latency_ms: float, source: str, track, meta: dict | None = None,
                   estimate: LatencyEstimate | None = None, calibration=None) -> LatencyStatus:
    """The `LatencyStatus` of a session: its latency and source, whether the drive can tell it (the recording's
    declaration, else an `estimate` made from the clicks, else, for source "calibration", whether the fitted
    `calibration` (`geoloc.calibration.Calibration`) could: its `unobservable` list), and the drive's median
    moving speed from `track`."""
    if source not in LATENCY_SOURCES:
        raise InputError(f"latency source must be one of {', '.join(LATENCY_SOURCES)}", where="latency_source")
    _, observable, note = declared_latency(meta)
    told_by = "" if observable is None else "recording"
    if estimate is not None:
        observable, note, told_by = bool(estimate.observable), estimate.message, "estimate"
    if source == "calibration" and calibration is not None and calibration.kind != "prior":
        why = [u for u in calibration.meta.get("unobservable") or () if u.get("parameter") == "latency_ms"]
        observable, note = (False, str(why[0].get("reason", ""))) if why else (True, "fitted by the calibration")
        told_by = "calibration"
    spd = np.asarray(getattr(track, "speed_mps", np.array([])), dtype=float)
    moving = spd[np.isfinite(spd) & (spd > MOVING_MPS)]
    return LatencyStatus(float(latency_ms), source, observable, float(np.median(moving)) if moving.size else 0.0, note,
                         told_by)


def _deviations(rig, track, cams, t_us, uv, codes, n_obj, latency_ms, weight):
    """Weighted deviations of each click's estimate from its object's mean (stacked east, north), and the ok mask."""
    loc = locate_arrays(rig, track, cams, t_us, uv, latency_ms=latency_ms, noise=Noise(latency_ms=0.0))
    ok = loc.status == 0
    # offsets are from each click's own antenna position: move them into one shared tangent plane
    lat0 = np.nanmean(loc.lat) if ok.any() else 0.0
    lon0 = np.nanmean(loc.lon) if ok.any() else 0.0
    e, n = enu_from_latlon(lat0, lon0, np.where(ok, loc.lat, lat0), np.where(ok, loc.lon, lon0))
    w = ok * weight
    w2 = w * w
    cnt = np.bincount(codes, weights=w2, minlength=n_obj)
    me = np.bincount(codes, weights=e * w2, minlength=n_obj) / np.where(cnt > 0, cnt, 1)
    mn = np.bincount(codes, weights=n * w2, minlength=n_obj) / np.where(cnt > 0, cnt, 1)
    de = (e - me[codes]) * w
    dn = (n - mn[codes]) * w
    return np.concatenate([de, dn]), ok


def estimate_latency(
    rig,
    track,
    clicks: pd.DataFrame,
    min_ms: float = -500.0,
    max_ms: float = 1000.0,
    step_ms: float = 10.0,
    max_range_m: float = 15.0,
) -> LatencyEstimate:
    """Latency (ms, added to frame times) that makes repeated observations of each object agree best.

    Only clicks that have a pose for every latency in [min_ms, max_ms] take part (otherwise clicks dropping out
    at the ends of the track would change the spread by themselves), and only those within `max_range_m` of the
    camera at zero latency. Each deviation is weighted by 1/sigma of its click (the noise model without timing),
    so far clicks, whose calibration errors grow with the square of the distance, do not masquerade as latency.
    """
    for c in ("object_id", "camera", "t_us", "u", "v"):
        if c not in clicks.columns:
            raise InputError(f"missing column {c!r}", "clicks")
    if max_ms <= min_ms:
        raise InputError("the search range is empty", where="--min-ms/--max-ms")
    t_all = clicks["t_us"].to_numpy(np.int64)
    lo_ok = track.pose_at(t_all, min_ms).status == 0
    hi_ok = track.pose_at(t_all, max_ms).status == 0
    base = locate_arrays(rig, track, clicks["camera"].astype(str).to_numpy(), t_all,
                         clicks[["u", "v"]].to_numpy(float), noise=Noise(latency_ms=0.0))
    usable = lo_ok & hi_ok & (base.status == 0) & (base.range_m <= max_range_m)
    use = clicks[usable]
    counts = use["object_id"].value_counts()
    keep = use["object_id"].isin(counts.index[counts >= 2]).to_numpy()
    multi = use[keep]
    codes, uniq = pd.factorize(multi["object_id"])
    n_obj = len(uniq)
    if n_obj == 0:
        return LatencyEstimate(np.nan, np.nan, False, 0, 0, np.nan, np.nan,
                               f"no object has two or more clicks within {max_range_m:g} m that have a pose for "
                               f"every latency in [{min_ms:g}, {max_ms:g}] ms: latency cannot be estimated")
    cams = multi["camera"].astype(str).to_numpy()
    t_us = multi["t_us"].to_numpy(np.int64)
    uv = multi[["u", "v"]].to_numpy(float)
    weight = 1.0 / np.maximum(base.sigma_m[usable][keep], 1e-3)

    def dev(lat_ms):
        return _deviations(rig, track, cams, t_us, uv, codes, n_obj, lat_ms, weight)

    def cost(lat_ms):
        r, _ = dev(lat_ms)
        return float(np.sum(r**2))

    grid = np.arange(min_ms, max_ms + step_ms / 2, step_ms)
    costs = np.array([cost(x) for x in grid])
    i = int(np.argmin(costs))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    best = minimize_scalar(cost, bounds=(lo, hi), method="bounded", options={"xatol": 0.05}).x if hi > lo \
        else grid[i]
    r0, ok = dev(best)
    h = 1.0
    r1, _ = dev(best + h)
    r_1, _ = dev(best - h)
    J = (r1 - r_1) / (2 * h)  # metres per ms
    n_ok = int(ok.sum())
    used = np.bincount(codes, weights=ok.astype(float), minlength=n_obj)
    dof = 2 * n_ok - 2 * int((used > 0).sum()) - 1
    s2 = float(np.sum(r0**2)) / max(dof, 1)
    jtj = float(J @ J)
    sigma = float(np.sqrt(s2 / jtj)) if jtj > 0 else np.inf
    # unweighted RMS spreads in metres, for people
    r_m, _ = _deviations(rig, track, cams, t_us, uv, codes, n_obj, best, np.ones(len(t_us)))
    r_zero, _ = _deviations(rig, track, cams, t_us, uv, codes, n_obj, 0.0, np.ones(len(t_us)))
    rms = float(np.sqrt(np.sum(r_m**2) / max(n_ok, 1)))
    rms0 = float(np.sqrt(np.sum(r_zero**2) / max(n_ok, 1)))
    at_edge = best <= min_ms + step_ms or best >= max_ms - step_ms
    observable = bool(np.isfinite(sigma) and sigma <= UNOBSERVABLE_SIGMA_MS and not at_edge and dof > 0)
    if observable:
        msg = (f"latency {best:.1f} +- {sigma:.1f} ms from {n_obj} objects, {n_ok} observations; "
               f"RMS spread {rms0:.3f} m at 0 ms -> {rms:.3f} m")
    elif at_edge and np.isfinite(sigma) and sigma <= UNOBSERVABLE_SIGMA_MS:
        msg = f"the best latency lies at the edge of the search range [{min_ms:g}, {max_ms:g}] ms: widen it"
    else:
        msg = ("latency is unobservable on this drive: the spread of repeated observations hardly depends on it "
               f"(1-sigma {sigma:.0f} ms). That happens on a straight drive at constant speed, where a latency "
               "moves every estimate by the same vector; it needs acceleration or turns while objects are seen")
    return LatencyEstimate(float(best), sigma, observable, n_obj, n_ok, rms, rms0, msg)
