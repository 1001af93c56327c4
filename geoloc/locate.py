"""Clicks -> geographic positions with an uncertainty, in two modes, and fusion of many clicks on one object.

A click is `(camera, t_us, u, v)`: a pixel (DriveWorks convention, pixel centres at integers) in the frame of rig
camera `camera` taken at time `t_us`.

`paper` mode (Shami et al., section "Geolocation Estimation"), errors included:
- heading = HFOV / w * (u - w/2) + psi_camera + heading_car (Eq. 1; linear in u, so wrong off-axis on a fisheye),
  with psi_camera the camera's yaw turned clockwise-positive (DriveWorks' yaw is positive to the left);
- distance = length of the camera -> ground-point vector (a slant distance, from the exact camera model, as the
  paper used DriveWorks for it);
- vehicle position = the nearest GNSS fix in time (no interpolation), no lever arm, no pitch/roll;
- the spherical inverse haversine (Eqs. 2-3, R = 6371008.8 m).

`precise` mode (the default):
- the exact ray from the camera model and the rig extrinsics, vehicle pitch/roll applied when the track has them,
  intersected with the ground plane;
- the horizontal offset measured from the GNSS antenna (the rig's lever arm);
- the pose interpolated at the frame time plus `latency_ms` (see `geoloc.track`);
- a WGS84 step in the local tangent plane (within 1 mm of the geodesic at 100 m, see `geoloc.geodesy`).

Uncertainty (both modes): a 2x2 horizontal covariance in ENU by first-order propagation of the independent error
sources in `Noise` (pixel noise, camera pitch and yaw, GNSS position, timing/latency); `sigma_m` is the RMS radial
error sqrt(trace(C)), and the ellipse axes and azimuth are given too. Systematic errors that the noise model does not
describe (a wrong calibration, an unestimated latency) are not in it.

Fusion: `fuse(estimates)` combines all `ok` estimates with the same `object_id` by inverse-covariance weighted least
squares in a local tangent plane, flags observations whose chi-square exceeds the 99.9 % quantile (2 dof) as
outliers, refits without them, and reports `n_obs`, the fused covariance and a consistency test.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.stats import chi2 as chi2_dist

from geoloc import geodesy
from geoloc import status as st
from geoloc.errors import InputError
from geoloc.ground import DEFAULT_MAX_RANGE_M, ground_point, intersect_ground
from geoloc.world import level_to_enu, rig_to_level

MODES = ("precise", "paper")
PAPER_EARTH_RADIUS_M = 6371008.8
CHI2_2DOF_999 = 13.815510557964274  # chi-square 99.9 % quantile, 2 degrees of freedom
_CHUNK = 1 << 15  # points per vectorised block: keeps the temporaries in cache

ESTIMATE_COLUMNS = [
    "object_id", "camera", "t_us", "u", "v", "lat", "lon", "e_utm33", "n_utm33", "distance_m", "bearing_deg",
    "sigma_m", "status",
]
FUSED_COLUMNS = ["object_id", "lat", "lon", "e_utm33", "n_utm33", "sigma_m", "n_obs", "status"]


@dataclass(frozen=True)
class Noise:
    """1-sigma error sources propagated into every estimate. `gnss_m=None` takes the track's `sigma_m`."""

    pixel_px: float = 1.0
    cam_pitch_deg: float = 0.1
    cam_yaw_deg: float = 0.1
    gnss_m: float | None = None
    latency_ms: float = 20.0


@dataclass(frozen=True)
class Located:
    """Arrays (N,) for N clicks. Offsets east/north are from the vehicle position used (antenna or fix)."""

    lat: np.ndarray
    lon: np.ndarray
    east_m: np.ndarray
    north_m: np.ndarray
    distance_m: np.ndarray  # precise: horizontal from the GNSS antenna; paper: slant from the camera
    range_m: np.ndarray  # horizontal distance from the camera, the same in both modes (for binning)
    bearing_deg: np.ndarray
    cov_ee: np.ndarray
    cov_en: np.ndarray
    cov_nn: np.ndarray
    speed_mps: np.ndarray
    status: np.ndarray

    @property
    def sigma_m(self) -> np.ndarray:
        return np.sqrt(self.cov_ee + self.cov_nn)


def ellipse_axes(cov_ee, cov_en, cov_nn):
    """1-sigma ellipse of 2x2 covariances: (major_m, minor_m, azimuth_deg of the major axis, clockwise from N)."""
    tr = cov_ee + cov_nn
    det_term = np.sqrt(np.maximum(((cov_ee - cov_nn) / 2) ** 2 + cov_en**2, 0.0))
    major = np.sqrt(np.maximum(tr / 2 + det_term, 0.0))
    minor = np.sqrt(np.maximum(tr / 2 - det_term, 0.0))
    # angle of the major axis from east, counter-clockwise; converted to azimuth from north, clockwise
    theta = 0.5 * np.arctan2(2 * cov_en, cov_ee - cov_nn)
    azimuth = (90.0 - np.degrees(theta)) % 180.0
    return major, minor, azimuth


def _empty(n: int) -> dict[str, np.ndarray]:
    keys = ["lat", "lon", "east_m", "north_m", "distance_m", "range_m", "bearing_deg", "cov_ee", "cov_en",
            "cov_nn", "speed_mps"]
    out = {k: np.full(n, np.nan) for k in keys}
    out["status"] = np.full(n, st.OK, dtype=np.uint8)
    return out


def _perturbed_ground(cam, p_ok, origin, d_level, pitch_deg, roll_deg, dpitch_rad, max_range_m):
    """Ground points when the camera ray is tilted by `dpitch_rad` about the rig's y axis (camera pitch error)."""
    # rotate d about the level frame's y axis (small angle): d' = d + a (y x d); y x d = (d_z, 0, -d_x)
    d2 = d_level.copy()
    d2[:, 0] += dpitch_rad * d_level[:, 2]
    d2[:, 2] -= dpitch_rad * d_level[:, 0]
    p2, _ = intersect_ground(origin, d2, max_range_m)
    return p2


def _precise_block(cam, lever_rig, pose, uv, noise: Noise, max_range_m):
    n = len(uv)
    pitch, roll, heading = pose.pitch_deg, pose.roll_deg, pose.heading_deg
    p, status = ground_point(cam, uv, pitch, roll, max_range_m)
    status = np.where(pose.status != st.OK, pose.status, status).astype(np.uint8)
    lx, ly, _ = rig_to_level(lever_rig[0], lever_rig[1], lever_rig[2], pitch, roll)
    cx, cy, cz = rig_to_level(cam.t_rig_m[0], cam.t_rig_m[1], cam.t_rig_m[2], pitch, roll)
    ox = p[:, 0] - lx
    oy = p[:, 1] - ly
    east, north = level_to_enu(ox, oy, heading)
    lat, lon = geodesy.destination_local(pose.lat_deg, pose.lon_deg, east, north)
    out = _empty(n)
    out.update(lat=lat, lon=lon, east_m=east, north_m=north, status=status, speed_mps=pose.speed_mps)
    out["distance_m"] = np.hypot(east, north)
    out["range_m"] = np.hypot(p[:, 0] - cx, p[:, 1] - cy)
    out["bearing_deg"] = np.degrees(np.arctan2(east, north)) % 360.0

    # --- first-order uncertainty, all Jacobians as ENU offsets per unit error ---
    h = 0.5  # px step for the pixel Jacobian
    pu, _ = ground_point(cam, uv + [h, 0.0], pitch, roll, max_range_m, check_car_mask=False)
    pv, _ = ground_point(cam, uv + [0.0, h], pitch, roll, max_range_m, check_car_mask=False)
    ju_e, ju_n = level_to_enu((pu[:, 0] - p[:, 0]) / h, (pu[:, 1] - p[:, 1]) / h, heading)
    jv_e, jv_n = level_to_enu((pv[:, 0] - p[:, 0]) / h, (pv[:, 1] - p[:, 1]) / h, heading)
    s_px2 = noise.pixel_px**2
    cee = s_px2 * (ju_e**2 + jv_e**2)
    cen = s_px2 * (ju_e * ju_n + jv_e * jv_n)
    cnn = s_px2 * (ju_n**2 + jv_n**2)
    # camera pitch: re-intersect a tilted ray
    a = np.radians(1e-3)
    origin = np.stack(np.broadcast_arrays(cx, cy, cz), axis=-1).reshape(-1, 3)
    d_level = p - origin
    p2 = _perturbed_ground(cam, p, origin, d_level, pitch, roll, a, max_range_m)
    jp_e, jp_n = level_to_enu((p2[:, 0] - p[:, 0]) / a, (p2[:, 1] - p[:, 1]) / a, heading)
    s_p2 = np.radians(noise.cam_pitch_deg) ** 2
    cee += s_p2 * jp_e**2
    cen += s_p2 * jp_e * jp_n
    cnn += s_p2 * jp_n**2
    # camera yaw: the ground point turns about the vertical through the camera: d/dyaw = z x (p - c)
    gx, gy = level_to_enu(p[:, 0] - cx, p[:, 1] - cy, heading)
    jy_e, jy_n = -gy, gx
    s_y2 = np.radians(noise.cam_yaw_deg) ** 2
    cee += s_y2 * jy_e**2
    cen += s_y2 * jy_e * jy_n
    cnn += s_y2 * jy_n**2
    # timing: d(position)/dt = vehicle velocity + yaw rate x offset (heading is clockwise: d(e,n)/dpsi = (n,-e))
    w = np.radians(pose.yaw_rate_dps)
    jt_e = pose.velocity_en_mps[:, 0] + w * north
    jt_n = pose.velocity_en_mps[:, 1] - w * east
    s_t2 = (noise.latency_ms / 1000.0) ** 2
    cee += s_t2 * jt_e**2
    cen += s_t2 * jt_e * jt_n
    cnn += s_t2 * jt_n**2
    g2 = (pose.sigma_m if noise.gnss_m is None else noise.gnss_m) ** 2
    out["cov_ee"] = cee + g2
    out["cov_en"] = cen
    out["cov_nn"] = cnn + g2
    return out


def _paper_block(cam, track, t_q_us, uv, noise: Noise, max_range_m):
    n = len(uv)
    idx, pstatus = track.nearest_fix(t_q_us)
    safe = np.clip(idx, 0, len(track) - 1)
    p, status = ground_point(cam, uv, 0.0, 0.0, max_range_m)
    status = np.where(pstatus != st.OK, pstatus, status).astype(np.uint8)
    t = cam.t_rig_m
    distance = np.sqrt((p[:, 0] - t[0]) ** 2 + (p[:, 1] - t[1]) ** 2 + t[2] ** 2)
    w = cam.model.width
    psi_camera = -cam.yaw_deg
    heading = cam.model.hfov_deg / w * (uv[:, 0] - w / 2) + psi_camera + track.heading_deg[safe]
    lat0, lon0 = track.lat_deg[safe], track.lon_deg[safe]
    lat, lon = geodesy.inverse_haversine(lat0, lon0, distance, heading, PAPER_EARTH_RADIUS_M)
    bad = status != st.OK
    lat[bad] = np.nan
    lon[bad] = np.nan
    out = _empty(n)
    east, north = geodesy.enu_from_latlon(lat0, lon0, lat, lon)
    out.update(lat=lat, lon=lon, east_m=east, north_m=north, status=status, distance_m=distance)
    out["range_m"] = np.hypot(p[:, 0] - t[0], p[:, 1] - t[1])
    out["bearing_deg"] = heading % 360.0
    speed = track.speed_mps[safe]
    out["speed_mps"] = speed
    # closed-form uncertainty: radial from depression-angle error, tangential from bearing error
    d_h = out["range_m"]
    f_px = w / np.radians(cam.model.hfov_deg)
    s_beta = np.hypot(noise.pixel_px / f_px, np.radians(noise.cam_pitch_deg))
    s_rad = d_h**2 / t[2] * s_beta
    s_tan = d_h * np.hypot(noise.pixel_px / f_px, np.radians(noise.cam_yaw_deg))
    gnss = track.sigma_m[safe] if noise.gnss_m is None else noise.gnss_m
    extra = gnss**2 + (speed * noise.latency_ms / 1000.0) ** 2
    b = np.radians(heading)
    sb, cb = np.sin(b), np.cos(b)
    out["cov_ee"] = s_rad**2 * sb**2 + s_tan**2 * cb**2 + extra
    out["cov_nn"] = s_rad**2 * cb**2 + s_tan**2 * sb**2 + extra
    out["cov_en"] = (s_rad**2 - s_tan**2) * sb * cb
    return out


def locate_arrays(
    rig,
    track,
    camera: str | np.ndarray,
    t_us: np.ndarray,
    uv_px: np.ndarray,
    mode: str = "precise",
    latency_ms: float = 0.0,
    noise: Noise = Noise(),
    max_range_m: float = DEFAULT_MAX_RANGE_M,
) -> Located:
    """Vectorised core: N clicks -> `Located`. `camera` is one name or an array of N names."""
    if mode not in MODES:
        raise InputError(f"unknown mode {mode!r} (use one of {', '.join(MODES)})", where="mode")
    t_us = np.asarray(t_us, dtype=np.int64).reshape(-1)
    uv_px = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    n = len(t_us)
    if len(uv_px) != n:
        raise InputError(f"{len(uv_px)} pixels for {n} times", where="uv_px")
    cams = np.broadcast_to(np.asarray(camera, dtype=object), (n,))
    result = _empty(n)
    t_q = t_us + np.int64(round(latency_ms * 1000.0))
    lever = np.asarray(rig.gnss_lever_arm_rig_m, dtype=np.float64)
    for name in pd.unique(cams):
        cam = rig.camera(name)
        sel = np.flatnonzero(cams == name)
        for start in range(0, len(sel), _CHUNK):
            part = sel[start : start + _CHUNK]
            if mode == "precise":
                pose = track.pose_at(t_us[part], latency_ms)
                block = _precise_block(cam, lever, pose, uv_px[part], noise, max_range_m)
            else:
                block = _paper_block(cam, track, t_q[part], uv_px[part], noise, max_range_m)
            for k, arr in block.items():
                result[k][part] = arr
    bad = result["status"] != st.OK
    for k in result:
        if k != "status":
            result[k][bad] = np.nan
    return Located(**result)


def locate(
    rig,
    track,
    clicks: pd.DataFrame,
    mode: str = "precise",
    latency_ms: float = 0.0,
    noise: Noise = Noise(),
    max_range_m: float = DEFAULT_MAX_RANGE_M,
    source: str = "clicks",
) -> pd.DataFrame:
    """Locate every click of a DataFrame with columns `object_id, camera, t_us, u, v`.

    Returns one row per click: the CLICKS columns, `lat, lon, e_utm33, n_utm33, distance_m, bearing_deg, sigma_m,
    status`, then the extra columns `range_m, speed_mps, sigma_major_m, sigma_minor_m, ellipse_azimuth_deg, cov_ee,
    cov_en, cov_nn, mode`. Unknown cameras raise InputError naming the first row that has one.
    """
    for c in ("object_id", "camera", "t_us", "u", "v"):
        if c not in clicks.columns:
            raise InputError(f"missing column {c!r}", source)
    cams = clicks["camera"].astype(str).to_numpy()
    known = set(rig.cameras)
    unknown = ~np.isin(cams, list(known))
    if unknown.any():
        i = int(np.flatnonzero(unknown)[0])
        raise InputError(
            f"unknown camera {cams[i]!r} (the rig has {', '.join(rig.cameras)})", source, f"row {i + 2}"
        )
    loc = locate_arrays(
        rig, track, cams, clicks["t_us"].to_numpy(np.int64),
        clicks[["u", "v"]].to_numpy(np.float64), mode, latency_ms, noise, max_range_m,
    )
    e, n = geodesy.utm33_from_latlon(loc.lat, loc.lon)
    major, minor, az = ellipse_axes(loc.cov_ee, loc.cov_en, loc.cov_nn)
    out = pd.DataFrame(
        {
            "object_id": clicks["object_id"].to_numpy(),
            "camera": cams,
            "t_us": clicks["t_us"].to_numpy(np.int64),
            "u": clicks["u"].to_numpy(np.float64),
            "v": clicks["v"].to_numpy(np.float64),
            "lat": loc.lat,
            "lon": loc.lon,
            "e_utm33": e,
            "n_utm33": n,
            "distance_m": loc.distance_m,
            "bearing_deg": loc.bearing_deg,
            "sigma_m": loc.sigma_m,
            "status": st.names(loc.status),
            "range_m": loc.range_m,
            "speed_mps": loc.speed_mps,
            "sigma_major_m": major,
            "sigma_minor_m": minor,
            "ellipse_azimuth_deg": az,
            "cov_ee": loc.cov_ee,
            "cov_en": loc.cov_en,
            "cov_nn": loc.cov_nn,
            "mode": mode,
        }
    )
    return out


def fuse(estimates: pd.DataFrame, chi2_threshold: float = CHI2_2DOF_999) -> pd.DataFrame:
    """One position per `object_id` from the `ok` rows of `locate()`'s output.

    Inverse-covariance weighted least squares in a tangent plane at the first estimate of each object; observations
    whose chi-square against the fit exceeds `chi2_threshold` are flagged as outliers and the fit is redone without
    them (when at least one observation remains). Columns: `object_id, lat, lon, e_utm33, n_utm33, sigma_m, n_obs,
    status` (`ok`, `inconsistent` when the remaining chi-square test fails, `no_observations`), then `n_outliers,
    chi2, sigma_major_m, sigma_minor_m, ellipse_azimuth_deg, cov_ee, cov_en, cov_nn, mean_range_m`.
    """
    need = ["object_id", "lat", "lon", "cov_ee", "cov_en", "cov_nn", "status"]
    missing = [c for c in need if c not in estimates.columns]
    if missing:
        raise InputError(f"estimates lack column(s) {', '.join(missing)}", "estimates")
    ids_all = pd.unique(estimates["object_id"])
    ok = estimates[estimates["status"] == "ok"]
    codes, uniq = pd.factorize(ok["object_id"])
    m = len(uniq)
    lat = ok["lat"].to_numpy(float)
    lon = ok["lon"].to_numpy(float)
    cee, cen, cnn = (ok[c].to_numpy(float) for c in ("cov_ee", "cov_en", "cov_nn"))
    first = np.unique(codes, return_index=True)[1] if m else np.zeros(0, dtype=np.intp)
    lat0, lon0 = lat[first], lon[first]
    e, n = geodesy.enu_from_latlon(lat0[codes], lon0[codes], lat, lon)
    det = cee * cnn - cen**2
    wee, wen, wnn = cnn / det, -cen / det, cee / det  # inverse covariances
    use = np.ones(len(codes), dtype=bool)

    def solve(use):
        def s(x):
            return np.bincount(codes[use], weights=x[use], minlength=m)

        see, sen, snn = s(wee), s(wen), s(wnn)
        be, bn = s(wee * e + wen * n), s(wen * e + wnn * n)
        d = see * snn - sen**2
        with np.errstate(invalid="ignore", divide="ignore"):
            fe = (snn * be - sen * bn) / d
            fn = (see * bn - sen * be) / d
            cov = (snn / d, -sen / d, see / d)
        re, rn = e - fe[codes], n - fn[codes]
        chi_i = wee * re**2 + 2 * wen * re * rn + wnn * rn**2
        return fe, fn, cov, chi_i, s

    fe, fn, cov, chi_i, s = solve(use)
    counts = np.bincount(codes, minlength=m)
    outlier = (chi_i > chi2_threshold) & (counts[codes] > 2)
    if outlier.any():
        use = ~outlier
        fe, fn, cov, chi_i, s = solve(use)
    n_obs = np.bincount(codes[use], minlength=m)
    chi2 = s(chi_i)
    flat, flon = geodesy.destination_local(lat0, lon0, fe, fn)
    fe33, fn33 = geodesy.utm33_from_latlon(flat, flon)
    major, minor, az = ellipse_axes(*cov)
    dof = 2 * np.maximum(n_obs - 1, 0)
    with np.errstate(invalid="ignore"):
        limit = np.where(dof > 0, chi2_dist.ppf(0.999, np.maximum(dof, 1)), np.inf)
    stat = np.where(chi2 > limit, "inconsistent", "ok")
    if "range_m" in ok.columns:
        rng = ok["range_m"].to_numpy(float)
        mean_range = s(np.nan_to_num(rng)) / np.maximum(n_obs, 1)
    else:
        mean_range = np.full(m, np.nan)
    fused = pd.DataFrame(
        {
            "object_id": uniq,
            "lat": flat,
            "lon": flon,
            "e_utm33": fe33,
            "n_utm33": fn33,
            "sigma_m": np.sqrt(cov[0] + cov[2]),
            "n_obs": n_obs,
            "status": stat,
            "n_outliers": np.bincount(codes[~use], minlength=m),
            "chi2": chi2,
            "sigma_major_m": major,
            "sigma_minor_m": minor,
            "ellipse_azimuth_deg": az,
            "cov_ee": cov[0],
            "cov_en": cov[1],
            "cov_nn": cov[2],
            "mean_range_m": mean_range,
        }
    )
    seen = set(uniq)
    missing_ids = [i for i in ids_all if i not in seen]
    if missing_ids:
        extra = pd.DataFrame({"object_id": missing_ids, "n_obs": 0, "status": "no_observations",
                              "n_outliers": 0})
        fused = pd.concat([fused, extra], ignore_index=True)
    outlier_flags = pd.Series(False, index=estimates.index)
    outlier_flags.loc[ok.index[~use]] = True
    fused.attrs["outlier_rows"] = outlier_flags
    return fused
