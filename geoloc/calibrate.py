"""Calibrate a drive from its own evidence: each camera's mounting (roll, pitch, yaw, height) and the GNSS latency.

    cal = calibrate(rig, track, clicks, control=control)       # -> geoloc.calibration.Calibration
    write_calibration(cal, rig, "out/")                         # out/rig.json + out/calibration.json
    # then: geoloc locate --rig out/rig.json --latency-ms <cal.latency_ms>

This is the boresight and lever-arm calibration of mobile mapping against ground control, and bundle adjustment
without it: every click of a drive sees the same camera through the same GNSS stack, so the corrections that make
the clicks of each object agree with each other (and with the control points' CPOS truth) are the drive's own.
The conventions of the parameters (DriveWorks `correction_sensor_R_FLU` / `correction_rig_T`, latency added to
frame times) are those of `geoloc.calibration`.

The model
---------
Unknowns: theta, the corrections asked for (`fit`: per fitted camera any of roll, pitch, yaw (deg) and height (m);
one latency (ms)), and each object's position. Each object is one of
- a ground point (east, north): its clicks meet the rig's ground plane (`geoloc.locate.locate_arrays` with the
  corrected rig), as the ground-plane method assumes: a base on the road (fuse_3d auto keeps the ground plane)
  where the road is one plane (a track without pitch and roll: with them, every object is a 3D point);
- a free 3D point (east, north, up): any other (a base off the road, or a hilly road); its clicks are pixel
  residuals of the point projected through the corrected rig at the pose (`triangulate`'s forward model).
A control point (CONTROL.csv: `object_id` and `lat, lon` or `e_utm33, n_utm33`, optional `h`, optional `sigma_m`,
default CONTROL_SIGMA_M) is a ground point with a prior at its truth of 1-sigma sqrt(sigma_m^2 + GNSS^2): the
vehicle's own GNSS error at the time (the track's `sigma_m`) moves the clicks as a whole. Control points must be
on the road surface (with track heights and `h`, one more than CONTROL_MAX_OFF_ROAD_M off it is refused).

Residuals (whitened): a ground point's clicks, p_i(theta) - x_o, by each click's ground-plane covariance from 1 px
of click noise (`Noise.pixel_px`); the ground points are eliminated (variable projection: for a given theta each
is the weighted mean of its clicks, with its control prior), so the solver sees theta and the 3D points only;
a 3D point's clicks in pixels / `pixel_px`; a prior on each parameter, centred on the input calibration, of the
assumed uncertainty (`Noise`: roll, pitch, yaw, height, latency; FIT_PRIOR where that is 0), so a parameter the drive
cannot see stays at about its assumption and the others' covariance includes it; a weak prior on each 3D point
(POINT_PRIOR_M).

The heading's wander: the track's heading error (`Noise.heading_deg`, Gauss-Markov over GNSS_CORRELATION_S) as
nuisance parameters, knots every HEADING_KNOT_S with that process as their prior, zero-mean over the clicks when
every clicked camera's yaw is fitted (a heading bias and a camera yaw are the same thing to every click, so the
yaw holds the mean); `_Problem._init_heading` says why (in a bend it reads as latency).

Solver: `scipy.optimize.least_squares` (trust region reflective) with the `soft_l1` loss, three rounds: robust fit
at the robust scale of the start, without the heading's wander; clicks whose residual exceeds OUTLIER_SIGMAS robust
sigmas are dropped; the final fit, with it. The covariance is (J^T J)^-1 at the solution (the heading's knots
marginalised in it), scaled by the reduced chi-square beyond what the modelled pose errors leave, plus the GNSS
errors propagated to the parameters as errors correlated in time (`geoloc.locate.correlated_cov`) and the part of
the heading's wander the knots cannot follow. Without control points that sigma of the latency was found too
small on simulated drives (`benchmarks.calibrate`, `benchmarks.calibrate_mc`: the pose errors move it by more than
their linear propagation says); there the stated one is the larger of it and a block jackknife over the drive's
objects (`_block_jackknife`). The observability test: a parameter whose
1-sigma from the clicks' geometry (and the prior) exceeds UNOBSERVABLE_FRACTION of the assumed uncertainty is not
observable from this drive: the fit leaves it at about its assumption (near the input value, sigma near the
assumed), and says so. Typical cases: latency at constant speed on a straight road without control points (it
moves every estimate by the same vector); roll with few objects, or all on one side; height with free 3D points
only (it moves them up or down). When nothing asked for is observable, the drive is degenerate (InputError).

Figures it reports (calibration.json, `CalibrationResult`): the control residuals before (input rig and latency)
and after (the fitted calibration), each control point's leave-one-out error (fit without it, its own fused
position's error: the honest figure), the outlier clicks, and a plain statement of what was fitted and what not.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.optimize import least_squares

from geoloc import geodesy
from geoloc.calibration import (
    CAMERA_PARAMETERS,
    FIT_NAMES,
    GNSS_HEIGHT_FACTOR,
    LATENCY,
    Calibration,
    corrected_rig_dict,
    correction_line,
    prior_sigmas,
    rig_fingerprint,
    with_cameras,
)
from geoloc.errors import InputError
from geoloc.io import json_safe
from geoloc.locate import GNSS_CORRELATION_S, Noise, correlated_cov, locate, locate_arrays
from geoloc.rig import S_RDF_TO_FLU, rotation_rpy_deg

DEFAULT_FIT = ("roll", "pitch", "yaw", "height", "latency")
CONTROL_SIGMA_M = 0.01  # CPOS: centimetre truth, 1-sigma per axis
CONTROL_MAX_OFF_ROAD_M = 0.3  # a control point with `h` this far off the road surface is fitted as a 3D point
FIT_PRIOR = {"deg": 2.0, "m": 0.2, "ms": 500.0}  # 1-sigma of the prior on a parameter assumed exact
POINT_PRIOR_M = 50.0  # 1-sigma of the weak prior on a 3D point (around its start): keeps a point seen over too
# little parallax from running along its ray
OUTLIER_SIGMAS = 5.0
UNPLACED_SIGMAS = 100.0  # the whitened residual of a click in use that the parameters cannot place (its ray misses
# the ground, its 3D point leaves the camera's view): a residual of 0 there would reward the fit for moving a point
# out of view, and it did (terrain, no control: two signs' points left for 15-35 m away, their clicks silent, and
# the latency of that false minimum was 3-14 ms off the true one); this one makes such a step a bad one
UNOBSERVABLE_FRACTION = 0.5
JACKKNIFE_BLOCKS = 6  # blocks of objects along the drive for the latency's jackknife (`_block_jackknife`)
MIN_CLICKS = 2  # an object without control needs this many usable clicks to say anything
_FD_STEP = {"deg": 1e-3, "m": 1e-4, "ms": 0.1}  # forward-difference steps of the parameters
_FD_POINT_M = 1e-4
HEADING_KNOT_S = GNSS_CORRELATION_S / 5.0  # spacing of the heading wander's knots (linear between them): the
# wander of a first-order Gauss-Markov process between knots this far apart keeps s / (3 tau) of its variance


def _unit(name: str) -> str:
    return name.rsplit("_", 1)[-1]


def parse_fit(text: str | None) -> tuple[str, ...]:
    """`--fit roll,pitch,yaw,height,latency` -> the words (InputError for an unknown one)."""
    if text is None:
        return DEFAULT_FIT
    words = tuple(dict.fromkeys(w.strip().lower() for w in str(text).split(",") if w.strip()))
    bad = [w for w in words if w not in FIT_NAMES]
    if bad or not words:
        raise InputError(f"unknown parameter(s) {', '.join(bad) or '(none)'}: give a comma-separated subset of "
                         f"{','.join(DEFAULT_FIT)}", where="--fit")
    return words


def read_control(path) -> pd.DataFrame:
    """CONTROL.csv: `object_id` and `lat, lon` or `e_utm33, n_utm33` (EPSG:25833), optional `h`, `sigma_m`."""
    from geoloc.io import read_csv_checked

    df = read_csv_checked(path, required=["object_id"], nonempty=["object_id"],
                          optional_numeric=["lat", "lon", "e_utm33", "n_utm33", "h", "sigma_m"])
    return check_control(df, str(path))


def check_control(df: pd.DataFrame, source: str = "control") -> pd.DataFrame:
    """Control points with `lat, lon` filled in (InputError for missing positions, duplicates, bad sigmas)."""
    from geoloc.evaluate import latlon_of

    df = df.copy()
    df["object_id"] = df["object_id"].astype(str)
    lat, lon = latlon_of(df, source)
    bad = ~(np.isfinite(lat) & np.isfinite(lon))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError("no position (lat, lon or e_utm33, n_utm33)", source, f"row {i + 2}")
    dup = df["object_id"].duplicated().to_numpy()
    if dup.any():
        i = int(np.flatnonzero(dup)[0])
        raise InputError(f"control point {df['object_id'].iloc[i]!r} appears twice", source, f"row {i + 2}")
    if "sigma_m" in df.columns:
        s = df["sigma_m"].to_numpy(float)
        if np.any(np.isfinite(s) & (s <= 0)):
            i = int(np.flatnonzero(np.isfinite(s) & (s <= 0))[0])
            raise InputError("sigma_m must be positive", source, f"row {i + 2}")
    df["lat"], df["lon"] = lat, lon
    return df


# ------------------------------------------------------------------------------------------------ the rig


@dataclass(frozen=True)
class CameraBasis:
    """One camera's rig.json extrinsics: R(nominal), the correction it already has, the corrected centre."""

    R_nominal: np.ndarray
    rpy_in: np.ndarray
    t_in: np.ndarray


def camera_basis(rig, name: str) -> CameraBasis:
    """The rig.json extrinsics of camera `name` that a correction applies to (`corrected_camera`)."""
    cam = rig.cameras[name]
    sensor = next((s for s in (getattr(rig, "raw", None) or {}).get("rig", {}).get("sensors", [])
                   if isinstance(s, dict) and s.get("name") == name), None)
    rpy_in = np.zeros(3)
    if sensor is not None and isinstance(sensor.get("correction_sensor_R_FLU"), dict):
        rpy_in = np.asarray(sensor["correction_sensor_R_FLU"].get("roll-pitch-yaw", [0, 0, 0]), dtype=float)
    R_nominal = cam.R_cam2rig @ S_RDF_TO_FLU.T @ rotation_rpy_deg(rpy_in).T
    return CameraBasis(R_nominal, rpy_in, np.asarray(cam.t_rig_m, dtype=float))


def corrected_camera(cam, b: CameraBasis, dd):
    """Camera `cam` with corrections dd = (d_roll, d_pitch, d_yaw deg, d_height m) on top of its own, exactly as
    rig.json will hold them: R = R(nominal) R(correction_in + d) S, t = t + (0, 0, d_height)."""
    from scipy.spatial.transform import Rotation

    Rn = b.R_nominal @ rotation_rpy_deg(b.rpy_in + np.asarray(dd[:3], dtype=float))
    return replace(cam, R_cam2rig=Rn @ S_RDF_TO_FLU, t_rig_m=b.t_in + np.array([0.0, 0.0, dd[3]]),
                   rpy_deg=Rotation.from_matrix(Rn).as_euler("xyz", degrees=True))


def _corrected(rig, bases: dict, d: dict):
    """The rig with corrections d {camera: (d_roll, d_pitch, d_yaw, d_height)} (`corrected_camera`)."""
    return with_cameras(rig, {name: corrected_camera(rig.cameras[name], bases[name], dd) for name, dd in d.items()})


# ------------------------------------------------------------------------------------------------ the problem


@dataclass
class _Data:
    """The checked clicks (ok at the start), objects and control points of one fit."""

    cams: np.ndarray
    t_us: np.ndarray
    uv: np.ndarray
    code: np.ndarray  # object index per click
    ids: list  # object ids
    is3d: np.ndarray  # (M,) free 3D point
    control: dict  # object index -> (e, n, sigma_m) in the drive's plane
    lat0: float
    lon0: float
    x3d0: np.ndarray  # (M, 3) start of the 3D points (NaN for ground points)
    control_3d: dict  # object index -> (e, n, h, sigma_horizontal, sigma_vertical): control points fitted in 3D


class _Problem:
    """theta (and the 3D points) -> whitened residuals, with the ground points eliminated."""

    def __init__(self, rig, track, data: _Data, params: list[str], theta0: dict, latency0: float, noise: Noise,
                 keep: np.ndarray, drop_control: int | None = None, wander: bool = True):
        self.rig, self.track, self.d, self.params, self.noise = rig, track, data, params, noise
        self.theta0, self.latency0 = theta0, latency0
        self.bases = {c: camera_basis(rig, c) for c in rig.cameras}
        self.keep = keep  # clicks in use (not outliers)
        self.drop_control = drop_control
        self.m = len(data.ids)
        self.ground_rows = keep & ~data.is3d[data.code]
        self.rows3d = keep & data.is3d[data.code]
        self.idx3d = np.flatnonzero(data.is3d)
        self.k = len(params)
        # the prior of each parameter: the assumed uncertainty (what one would say without the fit), or FIT_PRIOR
        # where that is 0
        assumed = prior_sigmas(noise)
        self.prior_sigma = np.array([assumed[n.split(".", 1)[-1]] if assumed[n.split(".", 1)[-1]] > 0
                                     else FIT_PRIOR[_unit(n)] for n in params], dtype=float)
        # each ground click's weight: the inverse of its ground-plane covariance from click noise alone, at the start
        loc = self._locate(self._theta_dict(np.zeros(self.k)), Noise.zero(pixel_px=max(noise.pixel_px, 1e-3)))
        det = loc.cov_ee * loc.cov_nn - loc.cov_en**2
        with np.errstate(invalid="ignore", divide="ignore"):
            w = np.stack([loc.cov_nn / det, -loc.cov_en / det, loc.cov_ee / det], axis=1)
        self.w = np.nan_to_num(w)
        # L^T with W = L L^T (the residual L^T (p - x) has |.|^2 = (p - x)^T W (p - x))
        a = np.sqrt(np.maximum(self.w[:, 0], 1e-30))
        b = self.w[:, 1] / a
        c = np.sqrt(np.maximum(self.w[:, 2] - b * b, 1e-30))
        self.lt = (a, b, c)
        self._obs3d = None
        # each 3D point's prior: its truth for a 3D control point, else a weak one around its start
        self.point_prior_mean = data.x3d0[self.idx3d].copy()
        self.point_prior_sigma = np.full((len(self.idx3d), 3), POINT_PRIOR_M)
        for j, o in enumerate(self.idx3d):
            if o in data.control_3d and o != drop_control:
                ce, cn, h, s_h, s_v = data.control_3d[o]
                self.point_prior_mean[j] = [ce, cn, h]
                self.point_prior_sigma[j] = [s_h, s_h, s_v]
        self._sel3d = np.zeros(0, dtype=np.intp)  # the 3D clicks in use, and their point's index in idx3d
        self._code3d = np.zeros(0, dtype=np.intp)
        if self.rows3d.any():
            self._init_3d()
        self.nh = 0
        if wander:
            self._init_heading(loc)

    # -- the heading's wander -----------------------------------------------------------------------------
    def _init_heading(self, loc):
        """The GNSS heading's wander as nuisance parameters (the track's heading error, first-order Gauss-Markov
        of `noise.heading_deg` over GNSS_CORRELATION_S, as `geoloc.locate` models it): knots every HEADING_KNOT_S
        over the clicks' times, linear between them, with that process as their prior. In the bends a heading
        error reads as latency (a yaw rate of 10 deg/s turns 0.1 deg into 10 ms), and an object's clicks from
        several ranges see it (it moves a far click sideways more than a near one), so a fit that sets it to zero
        puts it into the latency and the yaw. When every clicked camera's yaw is fitted, the knots are held to a
        zero mean over the clicks: a heading bias is a yaw to every click, and the yaw holds it.
        Linear in the knots at the start (their effect is a fraction of a degree): a ground click moves by
        d p / d heading (the rotation of its offset from the antenna), a 3D click's pixel by its derivative."""
        sd = float(self.noise.heading_deg or 0.0)
        n = len(self.d.cams)
        self.nh = 0
        if not sd > 0 or n == 0:
            return
        t_s = self.d.t_us * 1e-6
        t0, t1 = float(t_s.min()), float(t_s.max())
        kn = max(int(np.ceil((t1 - t0) / HEADING_KNOT_S)) + 1, 2)
        step = max((t1 - t0) / (kn - 1), 1e-6)
        tk = t0 + step * np.arange(kn)
        f = np.clip((t_s - t0) / step, 0.0, kn - 1.0)
        i0 = np.minimum(np.floor(f).astype(np.intp), kn - 2)
        w = np.zeros((n, kn))
        w[np.arange(n), i0] = 1.0 - (f - i0)
        w[np.arange(n), i0 + 1] = f - i0
        yaw_cams = {name.split(".", 1)[0] for name in self.params if name.endswith(".yaw_deg")}
        if set(self.d.cams) <= yaw_cams:
            c = w.sum(axis=0)
            q, _ = np.linalg.qr(np.column_stack([c / np.linalg.norm(c), np.eye(kn)]))
            basis = q[:, 1:kn]  # the knot vectors whose mean over the clicks is zero
        else:
            basis = np.eye(kn)
        prior = sd**2 * np.exp(-np.abs(tk[:, None] - tk[None, :]) / GNSS_CORRELATION_S)
        from scipy.linalg import solve_triangular

        chol = np.linalg.cholesky(prior + 1e-12 * sd**2 * np.eye(kn))
        self.h_prior = solve_triangular(chol, basis, lower=True)  # whitened prior rows per nuisance parameter
        self.h_click = w @ basis  # each click's heading error (deg) per nuisance parameter
        self.h_ground = np.radians(1.0) * np.column_stack([np.nan_to_num(loc.north_m),
                                                           -np.nan_to_num(loc.east_m)])  # m per deg
        self.h_pixel = np.zeros((n, 2))
        if self._obs3d is not None:
            from geoloc.triangulate import param_pixel_jacobian

            obs = self._obs3d
            zero = np.zeros(len(self._sel3d))
            kp = param_pixel_jacobian(self.rig, self.track, obs, np.nan_to_num(self.d.x3d0[self.idx3d])[self._code3d],
                                      self.latency0, "heading_deg", 0.01, zero, zero)
            self.h_pixel[self._sel3d] = kp / max(self.noise.pixel_px, 1e-3)  # whitened px per deg
        self.nh = basis.shape[1]
        self.h_residual_fraction = step / (3.0 * GNSS_CORRELATION_S)

    def heading_of_clicks(self, z) -> np.ndarray:
        """Each click's heading error (deg) for the nuisance parameters z."""
        return self.h_click @ z if self.nh else np.zeros(len(self.d.cams))

    # -- parameters ---------------------------------------------------------------------------------------
    def _theta_dict(self, theta):
        """Per camera (d_roll, d_pitch, d_yaw, d_height) and the latency, from the vector of fitted values."""
        cams = {c: np.array(v, dtype=float) for c, v in self.theta0.items()}
        lat = self.latency0
        for name, v in zip(self.params, theta, strict=True):
            if name == LATENCY:
                lat = self.latency0 + v
            else:
                c, p = name.split(".", 1)
                cams[c][CAMERA_PARAMETERS.index(p)] += v
        return cams, lat

    def rig_at(self, theta_d):
        return _corrected(self.rig, self.bases, theta_d[0])

    def _locate(self, theta_d, noise=None):
        """The clicks located with the calibration `theta_d`: positions only, or with `noise` their covariance."""
        r = self.rig_at(theta_d)
        return locate_arrays(r, self.track, self.d.cams, self.d.t_us, self.d.uv, "precise", theta_d[1],
                             noise=Noise.zero() if noise is None else noise, uncertainty=noise is not None)

    # -- ground points ------------------------------------------------------------------------------------
    def ground_points(self, theta_d, with_control: bool = True, dh_deg=None):
        """Each click's ground-plane position (N, 2) in the drive's plane (with the heading errors `dh_deg` per
        click), each ground object's weighted mean (M, 2) (with its control prior when `with_control`), and the
        click's status."""
        loc = self._locate(theta_d)
        with np.errstate(invalid="ignore"):
            e, n = geodesy.enu_from_latlon(self.d.lat0, self.d.lon0, loc.lat, loc.lon)
        p = np.column_stack([e, n])
        if dh_deg is not None and self.nh:
            p = p + dh_deg[:, None] * self.h_ground
        ok = self.ground_rows & np.isfinite(p).all(axis=1)
        xe, xn = self._object_means(ok, np.nan_to_num(p[:, 0]), np.nan_to_num(p[:, 1]), with_control)
        return p, np.column_stack([xe, xn]), ok

    def _object_means(self, ok, pe, pn, with_control: bool = True, control_truth: bool = True):
        """Each ground object's weighted mean (east (M, ...), north (M, ...)) of its usable clicks' (`ok`) values
        pe, pn ((N,) positions, or (N, q) moves of them), with the clicks' weights `self.w`, and with its control
        prior's weight where `with_control`, pulling towards its truth where `control_truth` (a move of the clicks
        does not move the truth: its derivative has the weight without the pull)."""
        code, m = self.d.code, self.m
        n, extra = len(code), pe.shape[1:]
        w = np.where(ok[:, None], self.w, 0.0)

        def s(x):
            flat = x.reshape(n, -1)
            return np.stack([np.bincount(code, weights=flat[:, q], minlength=m) for q in range(flat.shape[1])],
                            axis=1).reshape((m,) + extra)

        col = (slice(None),) + (None,) * len(extra)  # a click's weight against its values' extra axes
        see, sen, snn = (np.bincount(code, weights=w[:, j], minlength=m) for j in range(3))
        be, bn = s(w[col + (0,)] * pe + w[col + (1,)] * pn), s(w[col + (1,)] * pe + w[col + (2,)] * pn)
        if with_control:
            for o, (ce, cn, sig) in self.d.control.items():
                if o == self.drop_control:
                    continue
                wc = 1.0 / sig**2
                see[o] += wc
                snn[o] += wc
                if control_truth:
                    be[o] += wc * ce
                    bn[o] += wc * cn
        see, sen, snn = see[col], sen[col], snn[col]
        det = see * snn - sen**2
        with np.errstate(invalid="ignore", divide="ignore"):
            return (snn * be - sen * bn) / det, (see * bn - sen * be) / det

    # -- 3D points ------------------------------------------------------------------------------------------
    def _init_3d(self):
        from geoloc.triangulate import ObservationSet, rig_origin_height_m

        sel = np.flatnonzero(self.rows3d)
        names, inv = np.unique(self.d.cams[sel], return_inverse=True)
        self._names3d = names
        self._groups3d = [np.flatnonzero(inv == k) for k in range(len(names))]
        self._sel3d = sel
        self._code3d = np.searchsorted(self.idx3d, self.d.code[sel])
        pose = self.track.pose_at(self.d.t_us[sel], self.latency0)
        self._obs3d = ObservationSet(self._code3d, [(self.rig.cameras[n], g) for n, g in zip(names, self._groups3d,
                                                                                    strict=True)],
                           self.d.uv[sel], self.d.t_us[sel], pose,
                           rig_origin_height_m(self.rig, pose, self.track.has_height),
                           np.full(len(sel), self.d.lat0), np.full(len(sel), self.d.lon0), len(self.idx3d))

    def pixels_3d(self, theta_d, x3d):
        """Pixels (n3, 2) of the 3D points x3d (M3, 3) at the corrected rig and latency."""
        from geoloc.triangulate import project_observations, rig_origin_height_m

        r = self.rig_at(theta_d)
        obs = self._obs3d
        pose = self.track.pose_at(obs.t_us, theta_d[1])
        obs = replace(obs, groups=[(r.cameras[n], g) for n, g in zip(self._names3d, self._groups3d, strict=True)],
                      pose=pose, origin_u_m=rig_origin_height_m(r, pose, self.track.has_height))
        return project_observations(r, obs, x3d[self._code3d])

    # -- residuals --------------------------------------------------------------------------------------------
    def split(self, x):
        """theta, the 3D points (M3, 3), the heading's nuisance parameters."""
        n3 = 3 * len(self.idx3d)
        return x[:self.k], x[self.k:self.k + n3].reshape(-1, 3), x[self.k + n3:]

    def start(self) -> np.ndarray:
        """The starting x: the input calibration, the 3D points where their rays cross, no heading error."""
        return np.concatenate([np.zeros(self.k), np.nan_to_num(self.d.x3d0[self.idx3d]).ravel(),
                               np.zeros(self.nh)])

    def residuals(self, x):
        theta, x3d, z = self.split(x)
        td = self._theta_dict(theta)
        dh = self.heading_of_clicks(z)
        p, xm, ok = self.ground_points(td, dh_deg=dh)
        dx = p - xm[self.d.code]
        a, b, c = self.lt
        rg = np.column_stack([a * dx[:, 0] + b * dx[:, 1], c * dx[:, 1]])
        rg[~ok] = 0.0
        rg[self.ground_rows & ~ok] = UNPLACED_SIGMAS  # its ray misses the ground at these parameters
        parts = [rg.ravel()]
        for o, (ce, cn, sig) in self.d.control.items():
            if o != self.drop_control:
                parts.append((xm[o] - [ce, cn]) / sig)
        if self._obs3d is not None:
            uv = self.pixels_3d(td, x3d)
            r3 = (uv - self._obs3d.uv_px) / max(self.noise.pixel_px, 1e-3)
            if self.nh:
                r3 = r3 + dh[self._sel3d, None] * self.h_pixel[self._sel3d]
            r3[~np.isfinite(r3)] = UNPLACED_SIGMAS  # the point is out of this camera's view (or the pose gone)
            parts.append(r3.ravel())
        if len(self.idx3d):  # also for a point without clicks in use (all left out): its prior holds it
            parts.append(((x3d - self.point_prior_mean) / self.point_prior_sigma).ravel())
        parts.append(theta / self.prior_sigma)
        if self.nh:
            parts.append(self.h_prior @ z)
        return np.concatenate(parts)

    def _heading_jacobian(self, x, n_rows: int) -> np.ndarray:
        """The residuals' derivatives by the heading's nuisance parameters (n_rows, nh), exact (the residuals are
        linear in them): a ground click moves by its d p / d heading, its object's weighted mean by the mean of
        those moves; a 3D click's pixel by its derivative; and the prior rows."""
        theta, _, _ = self.split(x)
        td = self._theta_dict(theta)
        n, code = len(self.d.cams), self.d.code
        jac = np.zeros((n_rows, self.nh))
        _, _, ok = self.ground_points(td)
        mv = self.h_ground[:, :, None] * self.h_click[:, None, :]  # (N, 2, nh): each click's move per parameter
        dxe, dxn = self._object_means(ok, mv[:, 0], mv[:, 1], control_truth=False)
        dxm = np.nan_to_num(np.stack([dxe, dxn], axis=1))  # (M, 2, nh)
        ctrl = [o for o in self.d.control if o != self.drop_control]
        dd = mv - dxm[code]
        a, bb, c = self.lt
        rg = np.stack([a[:, None] * dd[:, 0] + bb[:, None] * dd[:, 1], c[:, None] * dd[:, 1]], axis=1)
        rg[~ok] = 0.0
        jac[:2 * n] = rg.reshape(2 * n, self.nh)
        row = 2 * n
        for o in ctrl:
            jac[row:row + 2] = dxm[o] / self.d.control[o][2]
            row += 2
        if self._obs3d is not None:
            sel = self._sel3d
            start = self._start3d()
            jac[start:start + 2 * len(sel)] = (self.h_pixel[sel, :, None] * self.h_click[sel, None, :]).reshape(
                2 * len(sel), self.nh)
        jac[n_rows - self.h_prior.shape[0]:] = self.h_prior
        return jac

    def jacobian(self, x):
        """Forward differences: one evaluation per parameter, three for all 3D points at once (each click's
        residual depends on its own point only)."""
        r0 = self.residuals(x)
        cols = []
        for j, name in enumerate(self.params):
            h = _FD_STEP[_unit(name)]
            xp = x.copy()
            xp[j] += h
            cols.append((self.residuals(xp) - r0) / h)
        jac = np.column_stack(cols) if cols else np.zeros((len(r0), 0))
        n3 = len(self.idx3d)
        if n3:
            j3 = np.zeros((len(r0), 3 * n3))
            for axis in range(3):
                xp = x.copy()
                xp[self.k + axis:self.k + 3 * n3:3] += _FD_POINT_M
                dr = (self.residuals(xp) - r0) / _FD_POINT_M
                # rows of the 3D clicks and of the point priors depend on one point each: put them in its column
                start = self._start3d()
                rows_px = start + np.arange(2 * len(self._sel3d))
                pt = np.repeat(self._code3d, 2)
                j3[rows_px, 3 * pt + axis] = dr[rows_px]
                rows_pr = start + 2 * len(self._sel3d) + np.arange(3 * n3)
                j3[rows_pr, 3 * np.repeat(np.arange(n3), 3) + axis] = dr[rows_pr]
            jac = np.column_stack([jac, j3])
        if self.nh:
            jac = np.column_stack([jac, self._heading_jacobian(x, len(r0))])
        return jac

    def pose_response(self, x):
        """Each click's whitened residual response to its own pose errors (N, 2, C), one sigma of each source of
        `geoloc.calibration.POSE_SOURCES` (GNSS east, north, up; heading), and the residual rows of each click
        (N, 2)."""
        from geoloc.calibration import POSE_SOURCES
        from geoloc.triangulate import param_pixel_jacobian

        theta, x3d, _ = self.split(x)
        td = self._theta_dict(theta)
        n = len(self.d.cams)
        resp = np.zeros((n, 2, len(POSE_SOURCES)))
        loc = self._locate(td)
        pose = self.track.pose_at(self.d.t_us, td[1])
        g = np.nan_to_num(pose.sigma_m if self.noise.gnss_m is None else np.full(n, self.noise.gnss_m))
        hr = np.radians(self.noise.heading_deg)
        ge = np.zeros((n, 2, len(POSE_SOURCES)))
        ge[:, 0, 0] = g
        ge[:, 1, 1] = g
        ge[:, 0, 3] = hr * np.nan_to_num(loc.north_m)
        ge[:, 1, 3] = -hr * np.nan_to_num(loc.east_m)
        a, b, c = self.lt
        resp[:, 0] = a[:, None] * ge[:, 0] + b[:, None] * ge[:, 1]
        resp[:, 1] = c[:, None] * ge[:, 1]
        resp[~self.ground_rows] = 0.0
        rows = np.column_stack([2 * np.arange(n), 2 * np.arange(n) + 1])
        if self._obs3d is not None:
            from geoloc.triangulate import GNSS_HEIGHT_FACTOR, rig_origin_height_m

            r = self.rig_at(td)
            obs = self._obs3d
            p3 = self.track.pose_at(obs.t_us, td[1])
            obs = replace(obs, groups=[(r.cameras[nm], gg) for nm, gg in zip(self._names3d, self._groups3d,
                                                                              strict=True)],
                          pose=p3, origin_u_m=rig_origin_height_m(r, p3, self.track.has_height))
            g3 = g[self._sel3d]
            gu = g3 * GNSS_HEIGHT_FACTOR if self.track.has_height else np.zeros(len(g3))
            xo = x3d[self._code3d]
            for k, name in enumerate(POSE_SOURCES):
                h = self.noise.heading_deg if name == "heading_deg" else 1.0
                if h <= 0:
                    continue
                kp = param_pixel_jacobian(r, self.track, obs, xo, td[1], name, h, g3, gu)
                resp[self._sel3d, :, k] = kp * (h if name == "heading_deg" else 1.0) / max(self.noise.pixel_px,
                                                                                           1e-3)
            start = self._start3d()
            rows[self._sel3d] = start + np.arange(2 * len(self._sel3d)).reshape(-1, 2)
        resp[~self.keep] = 0.0
        return resp, rows

    def _start3d(self) -> int:
        return (2 * len(self.d.cams) + 2 * len([o for o in self.d.control if o != self.drop_control]))

    def click_residuals(self, x) -> np.ndarray:
        """Each click's whitened residual (N, 2), ground and 3D clicks alike (0 for clicks not in use)."""
        r = self.residuals(x)
        n = len(self.d.cams)
        out = r[:2 * n].reshape(n, 2).copy()
        if self._obs3d is not None:
            start = self._start3d()
            out[self._sel3d] = r[start:start + 2 * len(self._sel3d)].reshape(-1, 2)
        return out


# ------------------------------------------------------------------------------------------------ the fit


@dataclass
class _Fit:
    x: np.ndarray
    cov: np.ndarray  # over theta (the first k of x)
    chi2: float
    dof: int
    scale2: float
    rms_px: float
    white: np.ndarray = None  # over theta, from the click noise alone (the geometry's information)
    chi2_pose: float = 0.0  # the chi-square the modelled pose errors are expected to leave in the residuals


def _solve(problem: _Problem, x0, f_scale: float) -> _Fit:
    if problem.k == 0 and len(x0) == 0:
        r = problem.residuals(x0)
        return _Fit(x0, np.zeros((0, 0)), float(r @ r), 1, 1.0, float("nan"), np.zeros((0, 0)))
    res = least_squares(problem.residuals, x0, jac=problem.jacobian, method="trf", loss="soft_l1",
                        f_scale=max(f_scale, 1e-3), x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12,
                        max_nfev=200)
    x = res.x
    r = problem.residuals(x)
    jac = problem.jacobian(x)
    n_res = int(np.count_nonzero(r))
    # the ground points are unknowns too, eliminated (two each): they take two degrees of freedom per object
    ground_objects = np.unique(problem.d.code[problem.ground_rows])
    dof = max(n_res - len(x) - 2 * len(ground_objects), 1)
    chi2 = float(r @ r)
    with np.errstate(invalid="ignore", divide="ignore"):
        jtj = jac.T @ jac
        d = np.sqrt(np.maximum(np.diag(jtj), 1e-300))  # equilibrated: a latency (px/ms) beside points (px/m)
        jtj_inv = np.linalg.pinv(jtj / np.outer(d, d), rcond=1e-12) / np.outer(d, d)
        # the pose errors (GNSS, heading) are not white but wander over seconds: their part by propagation,
        # d theta = -(J^T J)^-1 J_i^T G_i e_i for click i's pose errors e_i, correlated in time (the heading's
        # below, as far as the fit does not estimate it)
        resp, rows = problem.pose_response(x)
        if problem.nh:
            # the heading's wander is in the fit (its nuisance parameters, marginalised in jtj_inv): what the
            # knots cannot follow between them is left, a fraction of its variance wandering over a knot spacing
            resp = np.concatenate([resp[:, :, :3], np.sqrt(problem.h_residual_fraction) * resp[:, :, 3:]], axis=2)
            heading_s = HEADING_KNOT_S
        else:
            heading_s = GNSS_CORRELATION_S
        ji = jac[rows]  # (N, 2, K)
        infl = -np.einsum("kl,nrl,nrc->nkc", jtj_inv, ji, resp, optimize=True)  # (N, K, C): d x per source
        t_s = problem.d.t_us * 1e-6
        zeros = np.zeros(len(resp), dtype=np.intp)
        k = problem.k
        pose_gnss = correlated_cov(zeros, 1, infl[:, :k, :3], t_s)[0]
        # the chi-square those pose errors leave in the residuals (they move an object's clicks differently
        # from pass to pass, which the fit cannot take in): E|(I - H) G e|^2 = tr(S) - tr(J^T J C), S their
        # covariance on the residuals (trace: each click's own), C = their propagated covariance over all of x.
        # tr(J^T J C) = sum_ij rho_ij <R a_i, R a_j> for J^T J = R^T R: one source per (row of R a_i, source),
        # so its cost grows with x, not with its square. Only a chi-square beyond the click noise's and theirs
        # scales the click noise's part: scaling it by all of it would count the pose errors twice (they are
        # added by propagation below)
        lam, vec = np.linalg.eigh(jtj)
        ra = np.einsum("ij,njc->nic", np.sqrt(np.maximum(lam, 0.0))[:, None] * vec.T, infl, optimize=True)
        n = len(resp)
        tr_gnss = correlated_cov(zeros, 1, ra[:, :, :3].reshape(n, 1, -1), t_s)[0][0, 0]
        tr_heading = correlated_cov(zeros, 1, ra[:, :, 3:].reshape(n, 1, -1), t_s, correlation_s=heading_s)[0][0, 0]
        chi2_pose = max(float(np.sum(resp**2)) - float(tr_gnss + tr_heading), 0.0)
        scale2 = max(1.0, chi2 / (dof + chi2_pose))
        cov = jtj_inv[:k, :k] * scale2
        white = cov.copy()
        cov = cov + pose_gnss
        # the heading: without its nuisance parameters, its wander about its mean over the drive (the mean is
        # part of the fitted yaw: a heading bias and a camera yaw are the same thing to every click)
        cov = cov + correlated_cov(zeros, 1, infl[:, :k, 3:], t_s, correlation_s=heading_s,
                                   demean=not problem.nh)[0]
    rc = problem.click_residuals(x).ravel()
    rc = rc[rc != 0]
    return _Fit(x, cov, chi2, dof, scale2, float(np.sqrt(np.mean(rc**2))) if rc.size else float("nan"), white,
                chi2_pose)


def _robust_sigma(r) -> float:
    r = r[r != 0]
    return float(1.4826 * np.median(np.abs(r - np.median(r)))) if r.size else 1.0


@dataclass
class CalibrationResult:
    """What `calibrate` found: the calibration, and the figures behind it (also in `calibration.meta`)."""

    calibration: Calibration
    control: pd.DataFrame  # object_id, n_clicks, residual_before_m, residual_after_m, loo_error_m
    unobservable: list  # [{parameter, sigma, assumed, reason}]
    statement: str
    outliers: pd.DataFrame  # the clicks left out as outliers

    @property
    def lines(self) -> list[str]:
        """`latency_ms=...` and one line per camera (what the CLI prints)."""
        cal = self.calibration
        out = [f"latency_ms={cal.latency_ms:.1f}" + (f" sigma_ms={cal.latency_sigma_ms:.1f}"
                                                    if LATENCY in cal.fitted else " (not fitted)")]
        out += [line for line in (correction_line(cal, c) for c in cal.cameras) if line]
        return out


def _objects_model(rig, track, clicks, est, latency_ms, noise):
    """Which objects are free 3D points: where `fuse_3d` auto takes the 3D point (the ground plane disagrees
    with it: a base off the road, or a road that is not the rig's plane there, on a crest or in a sag)."""
    from geoloc.triangulate import fuse_3d

    fused = fuse_3d(rig, track, est, method="auto", latency_ms=latency_ms, noise=noise)
    free = set(fused.loc[fused["method"] == "3d", "object_id"])
    if {"pitch_deg", "roll_deg"} & set(getattr(track, "columns", ())):
        # a track with the vehicle's attitude: the road is not one plane, and the rig's plane at a click is the
        # road at the base only to a few cm (crossfall, shoulders, grade changes), which is what a height or
        # pitch correction would then absorb: every object is a free 3D point
        free = set(fused["object_id"])
    # a free point starts at its 3D point wherever the rays cross (the ground plane can be metres off for it)
    start = fuse_3d(rig, track, est, method="3d", latency_ms=latency_ms, noise=noise).set_index("object_id")
    return start, free


def calibrate(rig, track, clicks: pd.DataFrame, control: pd.DataFrame | None = None, cameras=None,
              fit=DEFAULT_FIT, latency_ms: float = 0.0, noise: Noise | None = None, source: dict | None = None,
              loo: bool = True) -> CalibrationResult:
    """Fit the calibration of one drive (see the module docstring). `clicks`: object_id, camera, t_us, u, v
    (located with `rig` and `latency_ms`, the input calibration); `control`: `check_control`'s table or None
    (self-calibration); `cameras`: the cameras to correct (default: every camera with clicks); `fit`: words of
    FIT_NAMES. InputError for unknown control ids, too few control points for `fit`, a degenerate drive."""
    noise = Noise.for_rig(rig) if noise is None else noise
    source = dict(source or {})
    fit = tuple(parse_fit(",".join(fit)) if not isinstance(fit, str) else parse_fit(fit))
    clicks = clicks.copy()
    clicks["object_id"] = clicks["object_id"].astype(str)
    clicks_src = source.get("clicks", "clicks")
    unknown = sorted(set(clicks["camera"].astype(str)) - set(rig.cameras))
    if unknown:
        raise InputError(f"unknown camera {unknown[0]!r} (the rig has {', '.join(rig.cameras)})", clicks_src)
    seen = list(dict.fromkeys(clicks["camera"].astype(str)))
    if cameras is None:
        cameras = seen
    else:
        cameras = [rig.camera(c).name for c in cameras]
        absent = [c for c in cameras if c not in seen]
        if absent:
            raise InputError(f"camera {absent[0]} has no clicks to calibrate it from", "--cameras")
    est = locate(rig, track, clicks, latency_ms=latency_ms, noise=noise, source=clicks_src)
    ok = (est["status"] == "ok").to_numpy()
    est_ok = est[ok].reset_index(drop=True)
    counts = est_ok["object_id"].value_counts()
    ctrl_src = source.get("control", "control")
    ctrl = None if control is None or len(control) == 0 else check_control(control, ctrl_src).reset_index(drop=True)
    if ctrl is not None:
        known = set(clicks["object_id"])
        bad = [i for i, o in enumerate(ctrl["object_id"].astype(str)) if o not in known]
        if bad:
            raise InputError(f"control point {ctrl['object_id'].iloc[bad[0]]!r} is not an object of the clicks "
                             f"({len(bad)} unknown control id(s))", ctrl_src, f"row {bad[0] + 2}")
        none = [i for i, o in enumerate(ctrl["object_id"].astype(str)) if counts.get(o, 0) == 0]
        if none:
            raise InputError(f"control point {ctrl['object_id'].iloc[none[0]]!r} has no usable click",
                             ctrl_src, f"row {none[0] + 2}")
        per_camera = max(sum(1 for w in fit if w != "latency"), 0) + ("latency" in fit)
        need = max(1, math.ceil(per_camera / 2))
        if len(ctrl) < need:
            raise InputError(f"{len(ctrl)} control point(s); --fit {','.join(fit)} needs at least {need} (each "
                             "gives two horizontal constraints): give more, fit fewer parameters, or calibrate "
                             "without --control", ctrl_src)
    ctrl_ids = set() if ctrl is None else set(ctrl["object_id"].astype(str))
    usable = [o for o in counts.index if counts[o] >= MIN_CLICKS or o in ctrl_ids]
    if not usable or (ctrl is None and len(usable) < 1):
        raise InputError(f"degenerate drive: no object has {MIN_CLICKS} or more usable clicks (of "
                         f"{len(clicks)} clicks, {int(ok.sum())} locate)", clicks_src)
    est_ok = est_ok[est_ok["object_id"].isin(usable)].reset_index(drop=True)
    fused, off_road = _objects_model(rig, track, clicks, est_ok, latency_ms, noise)
    ids = list(dict.fromkeys(est_ok["object_id"]))
    code = pd.Index(ids).get_indexer(est_ok["object_id"])
    lat0, lon0 = float(np.nanmean(est_ok["lat"])), float(np.nanmean(est_ok["lon"]))
    is3d = np.array([o in off_road for o in ids])
    x3d0 = np.full((len(ids), 3), np.nan)
    for k, o in enumerate(ids):
        if is3d[k]:
            r = fused.loc[o]
            e, n = geodesy.enu_from_latlon(lat0, lon0, float(r["lat"]), float(r["lon"]))
            x3d0[k] = [float(e), float(n), float(r["height_m"])]
    control_pts, control_3d, truth = {}, {}, {}
    if ctrl is not None:
        g = est_ok.groupby("object_id")["t_us"].median()
        for _, row in ctrl.iterrows():
            o = str(row["object_id"])
            k = ids.index(o)
            ce, cn = geodesy.enu_from_latlon(lat0, lon0, float(row["lat"]), float(row["lon"]))
            s_truth = float(row["sigma_m"]) if "sigma_m" in ctrl.columns and np.isfinite(row["sigma_m"]) \
                else CONTROL_SIGMA_M
            s_gnss = float(track.pose_at(np.array([int(g[o])]), latency_ms).sigma_m[0]) if noise.gnss_m is None \
                else float(noise.gnss_m)
            s_h = float(np.hypot(s_truth, np.nan_to_num(s_gnss)))
            h = float(row["h"]) if "h" in ctrl.columns and np.isfinite(row["h"]) else np.nan
            truth[k] = (float(ce), float(cn), h)
            if np.isfinite(h) and track.has_height and (is3d[k] or _off_road_m(rig, track, row) >
                                                         CONTROL_MAX_OFF_ROAD_M):
                # a 3D control point (off the road, or where the road is not the rig's plane): its height known
                # to the GNSS height's uncertainty
                is3d[k] = True
                s_v = float(np.hypot(s_truth, GNSS_HEIGHT_FACTOR * np.nan_to_num(s_gnss)))
                control_3d[k] = (float(ce), float(cn), h, s_h, s_v)
                x3d0[k] = [float(ce), float(cn), h]
            else:
                is3d[k] = False  # on the road plane: a ground control point
                control_pts[k] = (float(ce), float(cn), s_h)
    data = _Data(est_ok["camera"].astype(str).to_numpy(), est_ok["t_us"].to_numpy(np.int64),
                 est_ok[["u", "v"]].to_numpy(float), code, ids, is3d, control_pts, lat0, lon0, x3d0, control_3d)
    theta0 = {c: np.zeros(4) for c in rig.cameras}
    want = [FIT_NAMES[w] for w in fit]
    params = [f"{c}.{p}" for c in cameras for p in CAMERA_PARAMETERS if p in want]
    if LATENCY in want:
        params.append(LATENCY)
    keep = np.ones(len(code), dtype=bool)

    def run(params_, keep_, drop=None, x_start=None, wander=True):
        pb = _Problem(rig, track, data, params_, theta0, latency_ms, noise, keep_, drop, wander)
        x0 = pb.start()
        if x_start is not None:
            x0[:len(x_start)] = x_start[:len(x0)]
        return pb, _solve(pb, x0, 3.0 * max(_robust_sigma(pb.click_residuals(x0).ravel()), 1.0))

    def rounds(use):
        """The whole fit of the clicks `use`: (problem, final fit, the clicks kept)."""
        # the first, robust fit without the heading's wander: free to follow every click, its knots would bend
        # towards an outlier and make its neighbours look like outliers too
        pb, f1 = run(params, use, wander=False)
        # outliers: clicks far beyond the robust scale of the first fit
        r = pb.click_residuals(f1.x)
        s = _robust_sigma(r.ravel())
        kept = use & ~(np.abs(r).max(axis=1) > max(OUTLIER_SIGMAS * s, 3.0))
        pb, f2 = run(params, kept, x_start=f1.x)
        return pb, f2, kept

    pb, f2, keep = rounds(keep)
    # observability: what the drive's geometry determines clearly better than the assumed uncertainty
    unobs = []
    sig = np.sqrt(np.maximum(np.diag(f2.white)[:len(params)], 0.0))
    for j, name in enumerate(params):
        a = float(pb.prior_sigma[j])
        if not (sig[j] <= UNOBSERVABLE_FRACTION * a):
            unobs.append({"parameter": name, "sigma": float(sig[j]), "assumed": a,
                          "reason": _reason(name, data, track, latency_ms, ctrl is not None, sig[j], a)})
    if params and len(unobs) == len(params):
        raise InputError("degenerate drive: nothing of --fit " + ",".join(fit) + " is observable from these "
                         "clicks; " + "; ".join(f"{u['parameter']}: {u['reason']}" for u in unobs), clicks_src)
    fitted = list(params)
    theta = f2.x[:len(fitted)]
    td = pb._theta_dict(theta)
    # the calibration: corrections relative to the input rig, covariance of the fitted ones, prior for the rest
    cams_all = tuple(seen) + tuple(c for c in cameras if c not in seen)
    cal = Calibration.prior(rig, latency_ms, noise, cams_all)
    names = cal.names
    vals = np.zeros(len(names))
    cov = cal.cov.copy()
    for c in cams_all:
        for q, p in enumerate(CAMERA_PARAMETERS):
            vals[names.index(f"{c}.{p}")] = td[0][c][q]
    vals[-1] = td[1] - latency_ms
    fi = [names.index(p) for p in fitted]
    cov[fi, :] = 0.0
    cov[:, fi] = 0.0
    fcov = f2.cov[:len(fitted), :len(fitted)].copy()
    jk = None
    if _latency_self_calibrated(fitted, unobs, ctrl is not None):
        # the model's sigma has been measured too small here: the larger of it and a block jackknife's
        jk = _block_jackknife(data, fitted, keep, rounds)
        if jk is not None:
            k = fitted.index(LATENCY)
            ratio = max(1.0, jk["sigma"] / max(float(np.sqrt(fcov[k, k])), 1e-12))
            fcov[k, :] *= ratio
            fcov[:, k] *= ratio
            jk["model_sigma"] = float(np.sqrt(f2.cov[k, k]))
    cov[np.ix_(fi, fi)] = fcov
    cal = replace(cal, values=vals, cov=cov, latency_ms=float(td[1]), kind="fitted", fitted=tuple(fitted),
                  rig_in=rig_fingerprint(rig), rig_out=rig_fingerprint(_written_rig(rig, vals, cal)))
    # control residuals before and after, and leave-one-out
    ctab = _control_table(pb, data, f2, fitted, truth, loo, keep, run)
    outliers = est_ok.loc[~keep, ["object_id", "camera", "t_us", "u", "v"]].reset_index(drop=True)
    statement = _statement(cal, fitted, unobs, data, ctrl is not None, len(outliers), f2, jk)
    meta = {"created": _now(), "inputs": source, "statement": statement,
            "fit_asked": list(fit), "cameras_fitted": list(cameras),
            "unobservable": unobs, "n_clicks": int(len(clicks)), "n_clicks_used": int(keep.sum()),
            "n_outliers": int(len(outliers)), "outliers": outliers.to_dict("records"),
            "latency_sigma_understated": _latency_sigma_too_small(fitted, unobs, data, ctrl is not None),
            "latency_jackknife": jk,
            "n_objects": len(ids), "n_free_3d_points": int(is3d.sum()), "n_control": len(control_pts),
            "rms_click_residual_sigmas": f2.rms_px, "residual_scale": float(np.sqrt(f2.scale2)),
            "control": ctab.to_dict("records")}
    cal = replace(cal, meta=json_safe(meta))
    return CalibrationResult(cal, ctab, unobs, statement, outliers)


def _written_rig(rig, vals, cal):
    from geoloc.rig import rig_from_dict

    return rig_from_dict(corrected_rig_dict(rig.raw, replace(cal, values=vals)), rig.source)


def _off_road_m(rig, track, row) -> float:
    """How far a control point's `h` lies from the road surface under it (the rig's plane at the nearest fix)."""
    from geoloc.triangulate import road_planes

    plane = road_planes(rig, track, np.array([row["lat"]]), np.array([row["lon"]]))
    return abs(float(row["h"]) - float(plane.height_at(0.0, 0.0)[0]))


def _reason(name, data: _Data, track, latency_ms, has_control, sigma, assumed) -> str:
    """A plain reason why `name` is not observable from this drive."""
    pose = track.pose_at(data.t_us, latency_ms)
    sp = pose.speed_mps[np.isfinite(pose.speed_mps)]
    yaw = np.abs(pose.yaw_rate_dps[np.isfinite(pose.yaw_rate_dps)])
    base = f"the clicks determine it to +-{sigma:.3g}, hardly better than the assumed +-{assumed:.3g}"
    if name == LATENCY:
        if sp.size and sp.max() < 0.5:
            return base + ": the car does not move while the objects are clicked"
        if not has_control and sp.size and (sp.max() - sp.min()) < 0.15 * max(sp.mean(), 0.1) \
                and (yaw.size == 0 or np.percentile(yaw, 90) < 2.0):
            return (base + f": at a nearly constant {sp.mean():.1f} m/s on a straight road without control points a "
                    "latency moves every estimate by the same vector along the road; it needs speed changes, "
                    "turns or control points")
        return base + ": it needs speed changes or turns while objects are seen, or control points"
    p = name.split(".", 1)[-1]
    if p == "roll_deg":
        return base + (f": roll turns the view about the optical axis; with {len(data.ids)} object(s) it needs "
                       "objects at different sides and distances, or control points")
    if p == "height_m":
        if data.is3d.all() and not has_control:
            return base + ": with every object a free 3D point, a camera height error only moves them up or down"
        return base + ": it needs control points, or bases on the road seen over a range of distances"
    return base + ": the objects are seen from too few positions or directions"


def _own_position(pb: _Problem, theta_d, rows) -> np.ndarray:
    """The fused position (the app's auto method) of one object from its clicks `rows` alone, located with the
    calibration `theta_d`: (east, north) in the drive's plane."""
    from geoloc.triangulate import fuse_3d

    d = pb.d
    clicks = pd.DataFrame({"object_id": "o", "camera": d.cams[rows], "t_us": d.t_us[rows], "u": d.uv[rows, 0],
                           "v": d.uv[rows, 1]})
    r = pb.rig_at(theta_d)
    est = locate(r, pb.track, clicks, latency_ms=theta_d[1], noise=pb.noise)
    f = fuse_3d(r, pb.track, est, method="auto", latency_ms=theta_d[1], noise=pb.noise)
    e, n = geodesy.enu_from_latlon(d.lat0, d.lon0, float(f["lat"].iloc[0]), float(f["lon"].iloc[0]))
    return np.array([float(e), float(n)])


def _control_table(pb: _Problem, data: _Data, fit: _Fit, fitted, truth, loo: bool, keep, run):
    """Per control point: clicks, the error of its own fused position (its clicks alone, `_own_position`) before
    (the input calibration) and after (the fit), and the leave-one-out error (the fit without its truth)."""
    cols = ["object_id", "n_clicks", "model", "residual_before_m", "residual_after_m", "loo_error_m"]
    if not truth:
        return pd.DataFrame(columns=cols)
    zero = pb._theta_dict(np.zeros(len(fitted)))
    after = pb._theta_dict(fit.x[:len(fitted)])
    rows = []
    for k, (te, tn, _h) in truth.items():
        sel = (data.code == k) & keep
        t = np.array([te, tn])
        loo_err = float("nan")
        if loo:
            pl, fl = run(fitted, keep, drop=k, x_start=fit.x)
            loo_err = float(np.linalg.norm(_own_position(pl, pl._theta_dict(fl.x[:len(fitted)]), sel) - t))
        rows.append({"object_id": data.ids[k], "n_clicks": int(sel.sum()),
                     "model": "3d" if data.is3d[k] else "ground",
                     "residual_before_m": float(np.linalg.norm(_own_position(pb, zero, sel) - t)),
                     "residual_after_m": float(np.linalg.norm(_own_position(pb, after, sel) - t)),
                     "loo_error_m": loo_err})
    return pd.DataFrame(rows, columns=cols)


def _block_jackknife(data: _Data, fitted, keep, rounds) -> dict | None:
    """The fitted latency's sigma by a delete-one-block jackknife (Efron & Tibshirani 1993, ch. 11; blocks for
    errors correlated in time, Kunsch 1989): the objects in order of their clicks' median time, split into
    JACKKNIFE_BLOCKS contiguous blocks (fewer with few objects, None below 3), the whole fit (`rounds`: from the
    start, outliers and all) repeated without each block's clicks, sigma^2 = (g - 1) / g * sum (L_b - mean L)^2.
    It takes in what the model's linear propagation misses (the GNSS and heading errors wandering along the
    drive, a model not quite the world's, a fit that can end in another minimum), at the price of g more fits and
    a noisy sigma (g - 1 degrees of freedom)."""
    k = fitted.index(LATENCY)
    objs = np.unique(data.code[keep])
    t_med = np.array([np.median(data.t_us[keep & (data.code == o)]) for o in objs])
    order = objs[np.argsort(t_med, kind="stable")]
    g = min(JACKKNIFE_BLOCKS, len(order) // 2)
    if g < 3:
        return None
    lat = []
    for block in np.array_split(order, g):
        pl, fb, _ = rounds(~np.isin(data.code, block))
        lat.append(float(pl.latency0 + fb.x[k]))
    lat = np.array(lat)
    return {"sigma": float(np.sqrt((g - 1) / g * np.sum((lat - lat.mean()) ** 2))), "blocks": int(g),
            "latency_ms_without_block": [round(float(v), 3) for v in lat]}


def _latency_self_calibrated(fitted, unobs, has_control: bool) -> bool:
    """A latency fitted (and observable) without control points: from the drive's own consistency alone, where
    the model's sigma was found too small on simulated drives (docs/calibration.md: 2 of 6 demo drives 2.7 sigmas
    off, the terrain latency spreading 1.4 times it), and the stated one is the larger of it and a jackknife."""
    return LATENCY in fitted and not has_control and all(u["parameter"] != LATENCY for u in unobs)


def _latency_sigma_too_small(fitted, unobs, data: _Data, has_control: bool) -> bool:
    """The case where `benchmarks.calibrate_mc` found the model's sigma of the fitted latency too small (the
    latency spreads 1.3-1.8 times it on terrain, per noise source): a latency fitted (and observable) without
    control points, every object a free 3D point."""
    return _latency_self_calibrated(fitted, unobs, has_control) and bool(data.is3d.all())


def _statement(cal: Calibration, fitted, unobs, data: _Data, has_control: bool, n_out: int, fit: _Fit,
               jk: dict | None = None) -> str:
    how = (f"{len(data.control) + len(data.control_3d)} control point(s) and the multi-view consistency of "
           f"{len(data.ids)} object(s)"
           if has_control else f"the multi-view consistency of {len(data.ids)} object(s) (no control points)")
    parts = [f"Fitted from {how}: " + (", ".join(fitted) if fitted else "nothing") + "."]
    if unobs:
        parts.append("Not observable from this drive (it stays at about its assumption: near the input value, "
                     "with about the assumed sigma): " + "; ".join(f"{u['parameter']} ({u['reason']})"
                                                                  for u in unobs) + ".")
    if n_out:
        parts.append(f"{n_out} click(s) left out as outliers (beyond {OUTLIER_SIGMAS:g} robust sigmas).")
    if jk is not None:
        parts.append("Without control points the latency rests on the drive's own consistency: its stated sigma, "
                     f"{max(jk['sigma'], jk['model_sigma']):.1f} ms, is the larger of the model's "
                     f"({jk['model_sigma']:.1f} ms) and a jackknife over {jk['blocks']} blocks of objects along the "
                     f"drive ({jk['sigma']:.1f} ms), as the model's alone was found too small on simulated drives "
                     "(docs/calibration.md). Control points make it several times tighter.")
    if _latency_sigma_too_small(fitted, unobs, data, has_control):
        parts.append("Caution: on a drive where every object is a free 3D point the latency is weakly held (the "
                     "GNSS and heading errors move it more than their linear propagation says)"
                     + ("" if jk is not None else ", and too few objects for a jackknife to say by how much")
                     + ": give control points, or fit without the latency.")
    parts.append(f"Click residuals after the fit: RMS {fit.rms_px:.2f} sigmas of 1 px; the covariance is scaled "
                 f"by {np.sqrt(fit.scale2):.2f}.")
    return " ".join(parts)


def _now() -> str:
    from geoloc.io import now_iso

    return now_iso()


RIG_FILE = "rig.json"
CALIBRATION_FILE = "calibration.json"


def write_calibration(result: CalibrationResult | Calibration, rig, out_dir) -> tuple[Path, Path]:
    """`out_dir/rig.json` (the input rig with the fitted cameras' `correction_sensor_R_FLU` and
    `correction_rig_T`; nothing else changes) and `out_dir/calibration.json`, each written atomically."""
    from geoloc.io import atomic_write_text

    cal = result.calibration if isinstance(result, CalibrationResult) else result
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a folder", str(out))
    out.mkdir(parents=True, exist_ok=True)
    rig_dict = corrected_rig_dict(rig.raw, cal)
    p_rig = atomic_write_text(out / RIG_FILE, json.dumps(rig_dict, indent=4) + "\n")
    p_cal = atomic_write_text(out / CALIBRATION_FILE, json.dumps(json_safe(cal.to_dict()), indent=2) + "\n")
    return p_rig, p_cal
