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
error sqrt(trace(C)), and the ellipse axes and azimuth are given too. A single click's covariance treats every source
as its own; a calibration error or a latency error is in fact the same for every click of a drive.

Speed: clicks of one camera at one frame time share one pose (`_one_pose_block`, the rotations folded into one
matrix); `uncertainty=False` skips the covariance. Both give what the general per-click block gives, to rounding
(tests/test_locate_fast.py); `python -m benchmarks.locate` and `benchmarks.peer` measure them.

Fusion: `fuse(estimates)` combines all `ok` estimates with the same `object_id` by inverse-covariance weighted least
squares in a local tangent plane, flags observations whose chi-square exceeds the 99.9 % quantile (2 dof) as
outliers, refits without them, and reports `n_obs`, the fused covariance and a consistency test. With
`shared=` (`geoloc.calibration.shared_errors`) the fused covariance is honest about errors that all clicks share:
for the weighted mean x = sum A_i y_i (A_i = (sum W)^-1 W_i) it is sum A_i P_i A_i^T (P_i the click's independent
noise) + J S J^T, with J = sum A_i J_i the mean response to the shared parameters and S their covariance, so more
clicks no longer shrink a calibration error (the weights, and so the positions, are unchanged).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.stats import chi2 as chi2_dist

from geoloc import geodesy
from geoloc import status as st
from geoloc.errors import InputError
from geoloc.ground import DEFAULT_MAX_RANGE_M, on_car_mask
from geoloc.vocab import MODES
from geoloc.world import rig_to_level

PAPER_EARTH_RADIUS_M = 6371008.8
CHI2_2DOF_999 = 13.815510557964274  # chi-square 99.9 % quantile, 2 degrees of freedom
_CHUNK = 1 << 15  # points per vectorised block: keeps the temporaries in cache
_FAST_PATHS = True  # one pose per frame time (`_one_pose_block`); False: the general block (for the tests)

ESTIMATE_COLUMNS = [
    "object_id", "camera", "t_us", "u", "v", "lat", "lon", "e_utm33", "n_utm33", "distance_m", "bearing_deg",
    "sigma_m", "status",
]
# THE fused-estimate schema of `fuse`: `FUSED_COLUMNS` lead (the fused CSV of `geoloc locate --fuse` keeps exactly
# these, in this order), `FUSE_COLUMNS` is every column `fuse` returns (plus `sigma_calibration_m` with shared
# errors). The session's one estimates table (`geoloc.workflow.view.ESTIMATE_COLUMNS`) is built from these.
FUSED_COLUMNS = ["object_id", "lat", "lon", "e_utm33", "n_utm33", "sigma_m", "n_obs", "status"]
FUSE_COLUMNS = FUSED_COLUMNS + ["n_outliers", "chi2", "sigma_major_m", "sigma_minor_m", "ellipse_azimuth_deg",
                                "cov_ee", "cov_en", "cov_nn", "mean_range_m"]


@dataclass(frozen=True)
class Noise:
    """1-sigma error sources. `gnss_m=None` takes the track's `sigma_m`.

    A single click's covariance (`locate_arrays`) propagates pixel, camera pitch and yaw, GNSS and timing as if
    independent. Fusion (`fuse(shared=...)`, `geoloc.triangulate`) treats the calibration terms (camera roll,
    pitch, yaw, height, latency) as errors shared by every click of the drive, and GNSS and `heading_deg` as shared
    by the clicks of one object (`geoloc.calibration`)."""

    pixel_px: float = 1.0
    cam_pitch_deg: float = 0.1
    cam_yaw_deg: float = 0.1
    gnss_m: float | None = None
    latency_ms: float = 20.0
    cam_roll_deg: float = 0.05
    cam_height_m: float = 0.01
    heading_deg: float = 0.1

    @classmethod
    def for_rig(cls, rig) -> Noise:
        """The defaults, with the camera terms a rig declares for its own calibration (rig.json top-level
        `"geoloc": {"noise": {"cam_pitch_deg": .., "cam_yaw_deg": ..}}`, as geoloc.vegbilder writes)."""
        raw = getattr(rig, "raw", None)
        given = ((raw or {}).get("geoloc") or {}).get("noise") or {} if isinstance(raw, dict) else {}
        keys = ("pixel_px", "cam_pitch_deg", "cam_yaw_deg", "cam_roll_deg", "cam_height_m")
        vals = {k: float(given[k]) for k in keys if isinstance(given.get(k), (int, float))}
        return cls(**vals)

    @classmethod
    def zero(cls, **given) -> Noise:
        """Every source at zero except those `given` (e.g. `Noise.zero(pixel_px=1.0)`: click noise alone)."""
        zero = {"pixel_px": 0.0, "cam_pitch_deg": 0.0, "cam_yaw_deg": 0.0, "gnss_m": 0.0, "latency_ms": 0.0,
                "cam_roll_deg": 0.0, "cam_height_m": 0.0, "heading_deg": 0.0}
        return cls(**{**zero, **given})


#: correlation time of GNSS position and heading errors (RTK and INS errors wander over seconds, they are not white;
#: the simulator's default): pose errors of clicks dt apart correlate by exp(-|dt| / GNSS_CORRELATION_S)
GNSS_CORRELATION_S = 10.0


@dataclass(frozen=True)
class SharedErrors:
    """Errors shared by several clicks, for `fuse(shared=...)` (built by `geoloc.calibration.shared_errors`),
    aligned with the rows of the estimates:
    - `jac` (N, 2, K) d(east, north)/d(parameter) (m per unit) of the drive-wide parameters `names` (a camera's
      calibration, the latency) and `cov` (K, K) their covariance;
    - `pose_jac` (N, 2, C) the response to each pose error source `pose_names` (GNSS east, north, up, heading; one
      sigma each), correlated between clicks by exp(-|t_i - t_j| / `correlation_s`), `t_s` (N,) the click times;
    - `indep` (N, 3) each row's independent covariance (ee, en, nn: the click noise);
    - `absorbed`: the pose sources whose mean over the drive's clicks a fitted calibration took in (a fitted camera
      yaw holds the drive's mean heading error): of those only the wander about that mean is an error, over the
      times `reference_t_s` (the drive's clicks; default `t_s`)."""

    jac: np.ndarray
    cov: np.ndarray
    indep: np.ndarray
    names: tuple = ()
    pose_jac: np.ndarray | None = None
    t_s: np.ndarray | None = None
    pose_names: tuple = ()
    correlation_s: float = GNSS_CORRELATION_S
    absorbed: tuple = ()
    reference_t_s: np.ndarray | None = None

    def rows(self, keep) -> SharedErrors:
        """The same for a subset of the rows (a boolean mask or indices); the drive's times stay those of all."""
        pj = None if self.pose_jac is None else np.asarray(self.pose_jac)[keep]
        ts = None if self.t_s is None else np.asarray(self.t_s)[keep]
        return SharedErrors(np.asarray(self.jac)[keep], self.cov, np.asarray(self.indep)[keep], self.names, pj, ts,
                            self.pose_names, self.correlation_s, self.absorbed, self.drive_t_s)

    @property
    def drive_t_s(self):
        return self.t_s if self.reference_t_s is None else self.reference_t_s

    def pose_cov(self, codes, m: int, infl) -> np.ndarray:
        """(m, d, d) of the pose influences `infl` (N, d, C) over `pose_names`: correlated in time, the `absorbed`
        sources about their mean over the drive."""
        return pose_covariance(codes, m, infl, self.t_s, self.pose_names, self.absorbed, self.drive_t_s,
                               self.correlation_s)


def pose_covariance(codes, m: int, infl, t_s, names, absorbed=(), drive_t_s=None,
                    correlation_s: float = GNSS_CORRELATION_S) -> np.ndarray:
    """`correlated_cov` of pose influences (N, d, C) over the sources `names`, the `absorbed` ones as the process
    minus its mean over `drive_t_s` (what a calibration fitted to the drive took in)."""
    infl = np.asarray(infl, dtype=np.float64)
    gone = np.array([n in absorbed for n in names] + [False] * (infl.shape[2] - len(names)), dtype=bool)
    if not gone.any() or drive_t_s is None:
        return correlated_cov(codes, m, infl, t_s, correlation_s)
    return (correlated_cov(codes, m, infl[:, :, ~gone], t_s, correlation_s)
            + correlated_cov(codes, m, infl[:, :, gone], t_s, correlation_s, reference_t_s=drive_t_s))


def correlated_cov(codes, m: int, infl, t_s, correlation_s: float = GNSS_CORRELATION_S,
                   demean: bool = False, reference_t_s=None) -> np.ndarray:
    """sum_ij rho_ij a_i a_j^T per object (codes 0..m-1) over each source c, for influences infl (N, d, C) of
    unit-variance sources correlated in time, rho_ij = exp(-|t_i - t_j| / correlation_s): (m, d, d). Clicks within
    correlation_s / 50 of each other are summed first (rho > 0.98 there), so an object's cost stays bounded.
    `demean`: of the process minus its mean over each object's clicks (the part a fitted constant absorbs).
    `reference_t_s`: of the process minus its mean over those times (a drive's clicks: the part a constant fitted
    to the whole drive absorbed, e.g. the mean heading error in a fitted camera yaw)."""
    infl = np.asarray(infl, dtype=np.float64)
    n, d, c = infl.shape
    out = np.zeros((m, d, d))
    if n == 0:
        return out
    t_s = np.asarray(t_s, dtype=np.float64)
    if correlation_s <= 0:  # white: independent per click
        prod = np.einsum("nic,njc->nij", infl, infl).reshape(n, -1)
        return np.stack([np.bincount(codes, weights=prod[:, k], minlength=m) for k in range(d * d)],
                        axis=1).reshape(m, d, d)
    step = correlation_s / 50.0
    tb = np.floor((t_s - np.nanmin(t_s)) / step).astype(np.int64)
    key, inv = np.unique(np.column_stack([codes, tb]), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    flat = infl.reshape(n, -1)
    summed = np.stack([np.bincount(inv, weights=flat[:, k], minlength=len(key)) for k in range(d * c)], axis=1)
    summed = summed.reshape(len(key), d, c)
    count = np.bincount(inv, minlength=len(key)).astype(float)
    tc = np.bincount(inv, weights=t_s, minlength=len(key)) / count
    starts = np.searchsorted(key[:, 0], np.arange(m + 1))
    ref = None if reference_t_s is None else _reference_means(tc, reference_t_s, correlation_s)
    for o in range(m):
        a, b = starts[o], starts[o + 1]
        if a < b:
            out[o] = _pair_sum(tc[a:b], summed[a:b], correlation_s, count[a:b] if demean else None,
                               ref=None if ref is None else (ref[0][a:b], ref[1]))
    return out


def _reference_means(tc, reference_t_s, correlation_s: float):
    """For bins at times tc: rbar_k, the mean correlation of bin k with the reference times, and rr, the mean
    correlation between the reference times (binned like the clicks, pairs within 8 correlation times)."""
    tr = np.asarray(reference_t_s, dtype=np.float64)
    tr = np.sort(tr[np.isfinite(tr)])
    if tr.size == 0:
        return np.zeros(len(tc)), 0.0
    step = correlation_s / 50.0
    _, inv, cnt = np.unique(np.floor((tr - tr[0]) / step).astype(np.int64), return_inverse=True,
                            return_counts=True)
    tref = np.bincount(inv.reshape(-1), weights=tr) / cnt  # each bin at its clicks' mean time, as the clicks
    w = cnt / cnt.sum()

    def mean_rho(t):
        out = np.zeros(len(t))
        for a in range(0, len(t), 1024):
            tt = t[a:a + 1024]
            lo = int(np.searchsorted(tref, tt.min() - 8 * correlation_s))
            hi = int(np.searchsorted(tref, tt.max() + 8 * correlation_s, side="right"))
            out[a:a + 1024] = np.exp(-np.abs(tt[:, None] - tref[None, lo:hi]) / correlation_s) @ w[lo:hi]
        return out

    return mean_rho(np.asarray(tc, dtype=np.float64)), float(mean_rho(tref) @ w)


def _pair_sum(tc, s, correlation_s: float, count=None, block: int = 1024, ref=None) -> np.ndarray:
    """sum_kl rho_kl s_k s_l^T (over the sources) for bins at times tc (sorted) with sums s (k, d, C); in blocks of
    `block` bins against the bins within 8 correlation times (rho < 3.4e-4 beyond), so a long drive stays cheap.
    With `count` (clicks per bin): for rho' = rho - rbar_k - rbar_l + rbarbar, the covariance of the process minus
    its mean over the clicks (rbar_k = sum_l count_l rho_kl / N); with `ref` (rbar (k,), rr): over the reference
    times instead (`_reference_means`)."""
    n = len(tc)
    d = s.shape[1]
    out = np.zeros((d, d))
    rbar = np.zeros(n)
    for a in range(0, n, block):
        b = min(a + block, n)
        lo = int(np.searchsorted(tc, tc[a] - 8 * correlation_s))
        hi = int(np.searchsorted(tc, tc[b - 1] + 8 * correlation_s, side="right"))
        rho = np.exp(-np.abs(tc[a:b, None] - tc[None, lo:hi]) / correlation_s)
        out += np.einsum("kic,kl,ljc->ij", s[a:b], rho, s[lo:hi])
        if count is not None:
            rbar[a:b] = rho @ count[lo:hi] / count.sum()
    if count is not None or ref is not None:
        if ref is not None:
            rbar, rr = ref
        else:
            rr = float(rbar @ count / count.sum())
        tot = s.sum(axis=0)  # (d, C)
        wb = np.einsum("k,kic->ic", rbar, s)
        out += -np.einsum("ic,jc->ij", tot, wb) - np.einsum("ic,jc->ij", wb, tot) + rr * np.einsum(
            "ic,jc->ij", tot, tot)
    return out


@dataclass(frozen=True)
class Located:
    """Arrays (N,) for N clicks. Offsets east/north are from the vehicle position used (antenna or fix)."""

    lat: np.ndarray
    lon: np.ndarray
    east_m: np.ndarray
    north_m: np.ndarray
    range_m: np.ndarray  # horizontal distance from the camera, the same in both modes (for binning)
    cov_ee: np.ndarray
    cov_en: np.ndarray
    cov_nn: np.ndarray
    speed_mps: np.ndarray
    status: np.ndarray

    @property
    def sigma_m(self) -> np.ndarray:
        return np.sqrt(self.cov_ee + self.cov_nn)

    @property
    def distance_m(self) -> np.ndarray:
        """precise: horizontal distance from the GNSS antenna; paper: the slant distance from the camera (its
        east/north are the spherical offsets d sin(theta), d cos(theta))."""
        return np.hypot(self.east_m, self.north_m)

    @property
    def bearing_deg(self) -> np.ndarray:
        """Azimuth of the offset from the vehicle position used (paper: exactly its Eq. 1 heading)."""
        return np.degrees(np.arctan2(self.east_m, self.north_m)) % 360.0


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


# radius, in sigmas, of the 95 % region of a 2-D normal: sqrt(chi2_2dof(0.95)) = sqrt(-2 ln 0.05) = 2.44775,
# rounded to the four decimals the app has always drawn its ellipses with
K95 = 2.4477


def ellipse_outline_enu(cov_ee, cov_en, cov_nn, k: float = K95, n: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """`n` points (east_m, north_m) of the k-sigma ellipse of a 2x2 ENU covariance, as offsets from its centre,
    clockwise seen from above from one end of the major axis. Scalars give (n,) arrays, arrays give (..., n)."""
    cov = np.broadcast_arrays(*(np.asarray(c, dtype=np.float64) for c in (cov_ee, cov_en, cov_nn)))
    major, minor, az = ellipse_axes(*(c[..., None] for c in cov))  # (..., 1): one ellipse per covariance
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    a, b = np.radians(az), np.radians(az + 90.0)
    east_m = k * (major * np.cos(th) * np.sin(a) + minor * np.sin(th) * np.sin(b))
    north_m = k * (major * np.cos(th) * np.cos(a) + minor * np.sin(th) * np.cos(b))
    return east_m, north_m


_FIELDS = ["lat", "lon", "east_m", "north_m", "range_m", "cov_ee", "cov_en", "cov_nn", "speed_mps"]


def _rot(R, x, y, z):
    """R @ (x, y, z) on component arrays (contiguous arrays beat (N,3) @ (3,3) for this)."""
    return (R[0, 0] * x + R[0, 1] * y + R[0, 2] * z,
            R[1, 0] * x + R[1, 1] * y + R[1, 2] * z,
            R[2, 0] * x + R[2, 1] * y + R[2, 2] * z)


def _to_level(cam, x, y, z, pitch_deg, roll_deg, has_attitude: bool):
    """Camera-frame vector components -> level frame (rig extrinsics, then the vehicle attitude if any)."""
    v = _rot(cam.R_cam2rig, x, y, z)
    return rig_to_level(*v, pitch_deg, roll_deg) if has_attitude else v


def _ground_hit(d, c, max_range_m):
    """Ray parameter s (P = c + s d on z = 0) and a horizon flag, for level-frame rays d = (dx, dy, dz) from
    centres c = (cx, cy, cz)."""
    dx, dy, dz = d
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -c[2] / dz
        horiz = s * np.sqrt(dx * dx + dy * dy)  # np.hypot is 3x slower; unit-ray components cannot overflow
    above = ~(dz < 0) | ~(horiz <= max_range_m)
    return s, horiz, above


def _dp(s_over_dz, s, d, w):
    """Ground-point change (x, y) for a change w of the ray direction d: s (w_xy - d_xy w_z / d_z)."""
    k = w[2] * s_over_dz
    return s * w[0] - d[0] * k, s * w[1] - d[1] * k


def _mark(status, cam, uv, above, pose_status):
    """The block's statuses after the camera model's: above the horizon, on the car mask, then the pose's
    (which wins: without a pose nothing else about the click can be known)."""
    status[above & (status == st.OK)] = st.ABOVE_HORIZON
    if getattr(cam, "car_mask_lowres", None) is not None or cam.car_mask() is not None:
        status[(status == st.OK) & on_car_mask(cam, uv)] = st.CAR_MASK
    bad_pose = pose_status != st.OK
    if bad_pose.any():
        if bad_pose.shape == status.shape:
            status[bad_pose] = pose_status[bad_pose]
        else:  # one pose for the whole block
            status[:] = pose_status[0]
    return status


def _precise_block(cam, lever_rig, pose, uv, noise: Noise, max_range_m, has_attitude: bool, step_terms,
                   uncertainty: bool = True):
    """The general precise block: one pose per click (`pose` from `Track.pose_at`, N long)."""
    x, y, z, status = cam.model.unproject_components(uv)
    pitch, roll = pose.pitch_deg, pose.roll_deg
    d = _to_level(cam, x, y, z, pitch, roll, has_attitude)
    t = np.asarray(cam.t_rig_m, dtype=np.float64)
    c = rig_to_level(t[0], t[1], t[2], pitch, roll) if has_attitude else tuple(t)
    s, range_m, above = _ground_hit(d, c, max_range_m)
    _mark(status, cam, uv, above, pose.status)
    px = c[0] + s * d[0]
    py = c[1] + s * d[1]
    if has_attitude:
        lx, ly, _ = rig_to_level(lever_rig[0], lever_rig[1], lever_rig[2], pitch, roll)
    else:
        lx, ly = lever_rig[0], lever_rig[1]
    ox, oy = px - lx, py - ly
    if pose.heading_sin is not None:
        sh, ch = pose.heading_sin, pose.heading_cos
    else:
        hr = np.radians(pose.heading_deg)
        sh, ch = np.sin(hr), np.cos(hr)
    east = ox * sh - oy * ch
    north = ox * ch + oy * sh
    terms = pose.step_terms
    if terms is None and pose.segment is not None:
        terms = [t[pose.segment] for t in step_terms]
    lat, lon = geodesy.destination_local(pose.lat_deg, pose.lon_deg, east, north, terms=terms)
    out = {"lat": lat, "lon": lon, "east_m": east, "north_m": north, "range_m": range_m,
           "speed_mps": pose.speed_mps, "status": status}
    if not uncertainty:
        return out

    # --- first-order uncertainty; Jacobians in the level frame (x forward, y left), then turned to ENU ---
    # (6, N): d ray/du, d ray/dv, as float64 (the table is float32; numpy < 2 would keep float32 through the
    # products with the float64 rotation's scalars)
    jac = np.ascontiguousarray(cam.model.unproject_jacobian(uv).T, dtype=np.float64)
    s_over_dz = s / d[2]
    ux, uy = _dp(s_over_dz, s, d, _to_level(cam, jac[0], jac[1], jac[2], pitch, roll, has_attitude))
    vx, vy = _dp(s_over_dz, s, d, _to_level(cam, jac[3], jac[4], jac[5], pitch, roll, has_attitude))
    # camera pitch: the ray turns about the camera's x axis a, w = a x d
    R = cam.R_cam2rig
    a = rig_to_level(R[0, 0], R[1, 0], R[2, 0], pitch, roll) if has_attitude else R[:, 0]
    w = (a[1] * d[2] - a[2] * d[1], a[2] * d[0] - a[0] * d[2], a[0] * d[1] - a[1] * d[0])
    qx, qy = _dp(s_over_dz, s, d, w)
    # camera yaw: the ground point turns about the vertical through the camera, dP = z x (P - c)
    yx, yy = c[1] - py, px - c[0]
    s_px2 = noise.pixel_px**2
    s_p2 = np.radians(noise.cam_pitch_deg) ** 2
    s_y2 = np.radians(noise.cam_yaw_deg) ** 2
    lxx = s_px2 * (ux * ux + vx * vx) + s_p2 * qx * qx + s_y2 * yx * yx
    lxy = s_px2 * (ux * uy + vx * vy) + s_p2 * qx * qy + s_y2 * yx * yy
    lyy = s_px2 * (uy * uy + vy * vy) + s_p2 * qy * qy + s_y2 * yy * yy
    # level (x, y) -> (e, n) = [[sh, -ch], [ch, sh]] (x, y)
    ss, cc, sc = sh * sh, ch * ch, sh * ch
    cee = ss * lxx - 2 * sc * lxy + cc * lyy
    cen = sc * (lxx - lyy) + (ss - cc) * lxy
    cnn = cc * lxx + 2 * sc * lxy + ss * lyy
    out["cov_ee"], out["cov_en"], out["cov_nn"] = _add_pose_terms(cee, cen, cnn, pose, noise, east, north)
    return out


def _add_pose_terms(cee, cen, cnn, pose, noise: Noise, east, north):
    """The GNSS and timing terms of the covariance. Timing: d(position)/dt = vehicle velocity + yaw rate x
    offset (heading is clockwise: d(e,n)/dpsi = (n,-e))."""
    wr = np.radians(pose.yaw_rate_dps)
    jt_e = pose.velocity_en_mps[:, 0] + wr * north
    jt_n = pose.velocity_en_mps[:, 1] - wr * east
    s_t2 = (noise.latency_ms / 1000.0) ** 2
    g2 = (pose.sigma_m if noise.gnss_m is None else noise.gnss_m) ** 2
    cee += s_t2 * jt_e * jt_e + g2
    cen += s_t2 * jt_e * jt_n
    cnn += s_t2 * jt_n * jt_n + g2
    return cee, cen, cnn


def _level_matrix(pitch_deg: float, roll_deg: float) -> np.ndarray:
    """The rotation `world.rig_to_level` applies, as a matrix."""
    return np.array([rig_to_level(*e, pitch_deg, roll_deg) for e in np.eye(3)], dtype=np.float64).T


def _one_pose_block(cam, lever_rig, pose, uv, noise: Noise, max_range_m, has_attitude: bool, step_terms,
                    uncertainty: bool = True):
    """`_precise_block` for clicks that share one pose (one frame time: `pose` is 1 long), e.g. every click
    of a frame or of a static camera. The rig -> level -> ENU rotations fold into one matrix, so a click costs
    one rotation and the ground intersection happens directly in ENU (whose vertical is the level frame's);
    the same formulas otherwise, equal to the general block to rounding (tests/test_locate_fast.py). The pose's
    values are Python floats here: numpy runs a (1,) array against an (N,) one in its slow strided loops."""
    hr = np.radians(float(pose.heading_deg[0]))
    sh, ch = np.sin(hr), np.cos(hr)
    to_enu = np.array([[sh, -ch, 0.0], [ch, sh, 0.0], [0.0, 0.0, 1.0]])  # level (forward, left, up) -> ENU
    if has_attitude:
        to_enu = to_enu @ _level_matrix(float(pose.pitch_deg[0]), float(pose.roll_deg[0]))
    R = to_enu @ cam.R_cam2rig  # camera -> ENU
    c = [float(a) for a in to_enu @ np.asarray(cam.t_rig_m, dtype=np.float64)]
    ant = [float(a) for a in to_enu @ np.asarray(lever_rig, dtype=np.float64)]
    x, y, z, status = cam.model.unproject_components(uv)
    de, dn, du = _rot(R, x, y, z)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_du = 1.0 / du
    s = inv_du * -c[2]
    ge, gn = s * de, s * dn  # ground point - camera centre, east and north
    range_m = np.sqrt(ge * ge + gn * gn)
    above = ~(du < 0) | ~(range_m <= max_range_m)
    _mark(status, cam, uv, above, pose.status)
    east = ge + (c[0] - ant[0])
    north = gn + (c[1] - ant[1])
    if pose.step_terms is not None:
        terms = pose.step_terms
    elif pose.segment is not None and step_terms is not None:
        terms = [t[pose.segment] for t in step_terms]
    else:
        terms = geodesy.local_step_terms(pose.lat_deg)
    lat, lon = geodesy._local_step(float(pose.lat_deg[0]), float(pose.lon_deg[0]), east, north,
                                   [float(t[0]) for t in terms])
    out = {"lat": lat, "lon": lon, "east_m": east, "north_m": north, "range_m": range_m,
           "speed_mps": np.full(len(east), float(pose.speed_mps[0])), "status": status}
    if not uncertainty:
        return out

    # First-order uncertainty directly in ENU: dP = s (w_en - d_en w_u / d_u) for a change w of the ray d.
    # Each Jacobian is scaled by its 1-sigma first, so the covariance is a plain sum of outer products.
    te, tn = de * inv_du, dn * inv_du
    model = cam.model
    sp = s * noise.pixel_px
    if getattr(model, "_undistorted", False):
        # undistorted pinhole: the unnormalised ray q = (xn, yn, 1) has the constant derivatives (1/fx, 0, 0)
        # and (0, 1/fy, 0), and P does not depend on the ray's length: dP/du = s z_cam (wq_en - d_en wq_u/d_u)
        sp *= z
        wu, wv = [float(a) for a in R[:, 0] / model.fx_px], [float(a) for a in R[:, 1] / model.fy_px]
    else:
        j = np.ascontiguousarray(model.unproject_jacobian(uv).T, dtype=np.float64)
        wu, wv = _rot(R, j[0], j[1], j[2]), _rot(R, j[3], j[4], j[5])
    ux, uy = sp * (wu[0] - te * wu[2]), sp * (wu[1] - tn * wu[2])
    vx, vy = sp * (wv[0] - te * wv[2]), sp * (wv[1] - tn * wv[2])
    # camera pitch: the ray turns about the camera's x axis a, w = a x d
    a = [float(v) for v in R[:, 0]]
    we, wn, wz = a[1] * du - a[2] * dn, a[2] * de - a[0] * du, a[0] * dn - a[1] * de
    sq = s * np.radians(noise.cam_pitch_deg)
    qx, qy = sq * (we - te * wz), sq * (wn - tn * wz)
    # camera yaw: the ground point turns about the vertical through the camera, dP = z x (P - c) = (-gn, ge)
    k_yaw = np.radians(noise.cam_yaw_deg)
    yx, yy = gn * -k_yaw, ge * k_yaw
    # timing: d(position)/dt = vehicle velocity + yaw rate x offset (heading clockwise: d(e,n)/dpsi = (n,-e))
    k_t = noise.latency_ms / 1000.0
    wr = np.radians(float(pose.yaw_rate_dps[0])) * k_t
    te_ = north * wr + float(pose.velocity_en_mps[0, 0]) * k_t
    tn_ = east * -wr + float(pose.velocity_en_mps[0, 1]) * k_t
    g2 = (float(pose.sigma_m[0]) if noise.gnss_m is None else noise.gnss_m) ** 2
    cee, cen, cnn = _sum_of_outer([(ux, uy), (vx, vy), (qx, qy), (yx, yy), (te_, tn_)])
    cee += g2
    cnn += g2
    out["cov_ee"], out["cov_en"], out["cov_nn"] = cee, cen, cnn
    return out


def _sum_of_outer(columns):
    """(ee, en, nn) of the sum of the outer products of 1-sigma Jacobian columns (d_east, d_north), in place."""
    (e0, n0), *rest = columns
    cee, cen, cnn = e0 * e0, e0 * n0, n0 * n0
    for e, n in rest:
        cee += e * e
        cen += e * n
        cnn += n * n
    return cee, cen, cnn


def _paper_block(cam, track, t_q_us, uv, noise: Noise, max_range_m, trig, uncertainty: bool = True):
    idx, pstatus = track.nearest_fix(t_q_us)
    x, y, z, status = cam.model.unproject_components(uv)
    d = _rot(cam.R_cam2rig, x, y, z)
    c = np.asarray(cam.t_rig_m, dtype=np.float64)
    s, range_m, above = _ground_hit(d, c, max_range_m)
    _mark(status, cam, uv, above, pstatus)
    distance = s  # |s d| with a unit ray: the camera -> ground-point (slant) distance
    w = cam.model.width
    heading = (cam.model.hfov_deg / w) * (uv[:, 0] - w / 2) + (-cam.yaw_deg) + track.heading_deg[idx]
    sin_phi1, cos_phi1 = trig[0][idx], trig[1][idx]
    th = np.radians(heading)
    sin_t, cos_t = np.sin(th), np.cos(th)
    # geodesy.inverse_haversine, inlined with the per-fix sin/cos tables (`trig`) for speed; equal to it to 1e-12
    # deg (tests/test_locate.py::test_paper_mode_uses_nearest_fix_and_spherical_earth)
    delta = distance / PAPER_EARTH_RADIUS_M
    # sin/cos of the tiny angle d/R by their series: equal to np.sin/np.cos to float64 rounding for d < 10 km
    d2 = delta * delta
    sin_d = delta * (1.0 - d2 / 6.0 * (1.0 - d2 / 20.0))
    cos_d = 1.0 - d2 / 2.0 * (1.0 - d2 / 12.0)
    sin_phi2 = sin_phi1 * cos_d + cos_phi1 * sin_d * cos_t
    phi2 = np.arcsin(sin_phi2)
    dlam = np.arctan2(sin_t * sin_d * cos_phi1, cos_d - sin_phi1 * sin_phi2)
    lat = np.degrees(phi2)
    lon = track.lon_deg[idx] + np.degrees(dlam)
    speed = track.speed_mps[idx]
    out = {"lat": lat, "lon": lon,
           "east_m": distance * sin_t, "north_m": distance * cos_t,  # spherical offsets from the fix
           "range_m": range_m, "speed_mps": speed, "status": status}
    if not uncertainty:
        return out
    # closed-form uncertainty: radial from the depression-angle error, tangential from the bearing error
    f_px = w / np.radians(cam.model.hfov_deg)
    s_beta2 = (noise.pixel_px / f_px) ** 2 + np.radians(noise.cam_pitch_deg) ** 2
    s_psi2 = (noise.pixel_px / f_px) ** 2 + np.radians(noise.cam_yaw_deg) ** 2
    r2 = range_m * range_m
    v_rad = r2 * r2 / (c[2] * c[2]) * s_beta2
    v_tan = r2 * s_psi2
    gnss = track.sigma_m[idx] if noise.gnss_m is None else noise.gnss_m
    extra = gnss * gnss + (speed * (noise.latency_ms / 1000.0)) ** 2
    ss, cc, sc = sin_t * sin_t, cos_t * cos_t, sin_t * cos_t
    out["cov_ee"] = v_rad * ss + v_tan * cc + extra
    out["cov_en"] = (v_rad - v_tan) * sc
    out["cov_nn"] = v_rad * cc + v_tan * ss + extra
    return out


def _finish_block(block: dict, n: int) -> dict:
    """NO_POSITION where the position is not a valid lat/lon (past a pole, at infinity), NaN in every value
    of a click whose status is not OK, and NaN covariances when they were not asked for."""
    for k in ("cov_ee", "cov_en", "cov_nn"):
        if k not in block:
            block[k] = np.full(n, np.nan)
    status = block["status"]
    with np.errstate(invalid="ignore"):  # NaN compares False, so NaN latitudes count as off too
        off = ~((np.abs(block["lat"]) <= 90.0) & np.isfinite(block["lon"]))
    status[off & (status == st.OK)] = st.NO_POSITION
    for k in _FIELDS:  # every value its own (n,) array: the result hands them out
        a = block[k]
        if a.shape != (n,) or not a.flags.writeable:
            block[k] = np.array(np.broadcast_to(a, (n,)), dtype=np.float64)
    bad = np.flatnonzero(status != st.OK)
    if bad.size:
        for k in _FIELDS:
            block[k][bad] = np.nan
    return block


def locate_arrays(
    rig,
    track,
    camera: str | np.ndarray,
    t_us: np.ndarray,
    uv_px: np.ndarray,
    mode: str = "precise",
    latency_ms: float = 0.0,
    noise: Noise | None = None,
    max_range_m: float = DEFAULT_MAX_RANGE_M,
    uncertainty: bool = True,
) -> Located:
    """Vectorised core: N clicks -> `Located`. `camera` is one name or an array of N names. `noise` None: the
    defaults with the rig's own calibration terms (`Noise.for_rig`). `uncertainty=False` leaves the
    covariance out (NaN in `cov_*` and `sigma_m`): the same positions and statuses, in about half the time.

    Clicks of one camera at one frame time share one pose, looked up once (`_one_pose_block`).
    """
    noise = Noise.for_rig(rig) if noise is None else noise
    if mode not in MODES:
        raise InputError(f"unknown mode {mode!r} (use one of {', '.join(MODES)})", where="mode")
    t_us = np.asarray(t_us, dtype=np.int64).reshape(-1)
    uv_px = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    n = len(t_us)
    if len(uv_px) != n:
        raise InputError(f"{len(uv_px)} pixels for {n} times", where="uv_px")
    if isinstance(camera, str):
        groups = [(camera, None)]
    else:
        cams = np.asarray(camera).astype(str).reshape(-1)
        if len(cams) != n:
            raise InputError(f"{len(cams)} camera names for {n} clicks", where="camera")
        names, inv = np.unique(cams, return_inverse=True)
        groups = [(name, np.flatnonzero(inv == k)) for k, name in enumerate(names)]
        if len(groups) == 1:
            groups = [(groups[0][0], None)]
    lever = np.asarray(rig.gnss_lever_arm_rig_m, dtype=np.float64)
    has_attitude = bool({"pitch_deg", "roll_deg"} & set(getattr(track, "columns", ("pitch_deg", "roll_deg"))))
    trig = None
    step_terms = getattr(track, "step_terms", None)
    if mode == "paper":
        phi = np.radians(track.lat_deg)
        trig = (np.sin(phi), np.cos(phi))
    t_q = t_us + np.int64(round(latency_ms * 1000.0))
    single = len(groups) == 1 and 0 < n <= _CHUNK  # one block: its arrays are the result, nothing to copy
    result = None
    if not single:
        result = {k: np.empty(n) for k in _FIELDS}
        result["status"] = np.empty(n, dtype=np.uint8)
    for name, sel in groups:
        cam = rig.camera(name)
        count = n if sel is None else len(sel)
        t_group = t_us if sel is None else t_us[sel]
        one_time = _FAST_PATHS and count > 0 and t_group.min() == t_group.max()
        with np.errstate(invalid="ignore", divide="ignore"):
            pose1 = track.pose_at(t_group[:1], latency_ms) if one_time and mode == "precise" else None
        for start in range(0, count, _CHUNK):
            part = slice(start, min(start + _CHUNK, count)) if sel is None else sel[start : start + _CHUNK]
            uv = uv_px[part]
            with np.errstate(invalid="ignore", divide="ignore"):  # NaN + a status is the documented answer
                if mode == "paper":
                    block = _paper_block(cam, track, t_q[part], uv, noise, max_range_m, trig, uncertainty)
                elif pose1 is not None:
                    block = _one_pose_block(cam, lever, pose1, uv, noise, max_range_m, has_attitude, step_terms,
                                            uncertainty)
                else:
                    pose = track.pose_at(t_us[part], latency_ms)
                    block = _precise_block(cam, lever, pose, uv, noise, max_range_m, has_attitude, step_terms,
                                           uncertainty)
            block = _finish_block(block, len(uv))
            if single:
                result = block
            else:
                for k, arr in block.items():
                    result[k][part] = arr
    return Located(**result)


def locate(
    rig,
    track,
    clicks: pd.DataFrame,
    mode: str = "precise",
    latency_ms: float = 0.0,
    noise: Noise | None = None,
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
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        e, n = geodesy.utm33_from_latlon(loc.lat, loc.lon)
    no_utm = (loc.status == st.OK) & ~(np.isfinite(e) & np.isfinite(n))
    if no_utm.any():  # valid lat/lon that UTM33 cannot hold (at a pole): no position, said by the status
        loc.status[no_utm] = st.NO_POSITION
        for k in _FIELDS:
            getattr(loc, k)[no_utm] = np.nan
        e[no_utm] = n[no_utm] = np.nan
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


def _weighted_fit(codes, m: int, e, n, w, use):
    """Inverse-covariance weighted mean position per object (`codes` 0..m-1) of the `use` rows of tangent-plane
    offsets (e, n) with inverse covariances w = (wee, wen, wnn): (fe, fn, covariance (ee, en, nn), each row's
    chi-square against its object's fit)."""
    wee, wen, wnn = w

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
    return fe, fn, cov, chi_i


def _shared_cov(codes, m: int, use, cov, w, shared: SharedErrors):
    """The honest fused covariance (see the module docstring) of the `use` rows: (ee, en, nn), the part of the
    drive-wide parameters alone (M, 2, 2), their mean Jacobian J (M, 2, K), and each row's influence of its pose
    errors A_i G_i (N, 2, C)."""
    fee, fen, fnn = (c[codes] for c in cov)
    wee, wen, wnn = w
    # A_i = F W_i, with F the fused covariance and W_i the row's inverse covariance (both symmetric 2x2)
    a = np.empty((len(codes), 2, 2))
    a[:, 0, 0] = fee * wee + fen * wen
    a[:, 0, 1] = fee * wen + fen * wnn
    a[:, 1, 0] = fen * wee + fnn * wen
    a[:, 1, 1] = fen * wen + fnn * wnn
    a[~use] = 0.0
    a = np.nan_to_num(a)
    p = np.empty((len(codes), 2, 2))
    p[:, 0, 0], p[:, 0, 1], p[:, 1, 0], p[:, 1, 1] = (shared.indep[:, 0], shared.indep[:, 1], shared.indep[:, 1],
                                                      shared.indep[:, 2])
    api = np.einsum("nij,njk,nlk->nil", a, p, a).reshape(-1, 4)
    tot = np.stack([np.bincount(codes, weights=api[:, k], minlength=m) for k in range(4)], axis=1).reshape(
        m, 2, 2).astype(float)
    aj = np.einsum("nij,njk->nik", a, shared.jac)  # (N, 2, K)
    kk = aj.shape[2]
    jbar = np.stack([np.bincount(codes, weights=aj[:, r, k], minlength=m) for r in range(2) for k in range(kk)]
                    or [np.zeros(m)], axis=1)[:, :2 * kk].reshape(m, 2, kk).astype(float)
    drive = np.einsum("mik,kl,mjl->mij", jbar, shared.cov, jbar)
    tot += drive
    infl = None
    if shared.pose_jac is not None:
        infl = np.einsum("nij,njc->nic", a, shared.pose_jac)
        tot += shared.pose_cov(codes, m, infl)
    return (tot[:, 0, 0], tot[:, 0, 1], tot[:, 1, 1]), drive, jbar, infl


def fuse(estimates: pd.DataFrame, chi2_threshold: float = CHI2_2DOF_999, shared: SharedErrors | None = None
         ) -> pd.DataFrame:
    """One position per `object_id` from the `ok` rows of `locate()`'s output.

    Inverse-covariance weighted least squares in a tangent plane at the first estimate of each object; observations
    whose chi-square against the fit exceeds `chi2_threshold` are flagged as outliers and the fit is redone without
    them (when at least one observation remains). Columns: `object_id, lat, lon, e_utm33, n_utm33, sigma_m, n_obs,
    status` (`ok`, `inconsistent` when the remaining chi-square test fails, `no_observations`), then `n_outliers,
    chi2, sigma_major_m, sigma_minor_m, ellipse_azimuth_deg, cov_ee, cov_en, cov_nn, mean_range_m`.

    `shared` (aligned with the rows of `estimates`): the covariance is the honest one of errors shared by the
    clicks (module docstring), and `sigma_calibration_m` the part of the drive's calibration and latency in it;
    `attrs["shared_jac"]` holds each placed object's mean Jacobian (M, 2, K), `attrs["pose_influence"]` each row's
    A_i G_i (N, 2, C; 0 where a row is not used).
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
    w = (wee, wen, wnn)
    fe, fn, cov, chi_i = _weighted_fit(codes, m, e, n, w, use)
    counts = np.bincount(codes, minlength=m)
    outlier = (chi_i > chi2_threshold) & (counts[codes] > 2)
    # an object whose every observation looks like an outlier keeps them all (its chi-square test then fails)
    kept = np.bincount(codes[~outlier], minlength=m) if m else np.zeros(0, dtype=np.intp)
    outlier &= kept[codes] > 0
    if outlier.any():
        use = ~outlier
        fe, fn, cov, chi_i = _weighted_fit(codes, m, e, n, w, use)
    n_obs = np.bincount(codes[use], minlength=m)
    chi2 = np.bincount(codes[use], weights=chi_i[use], minlength=m)
    cal_part = None
    if shared is not None:
        rows = (estimates["status"] == "ok").to_numpy()
        with np.errstate(invalid="ignore"):
            cov, cal_part, jbar, infl = _shared_cov(codes, m, use, cov, w, shared.rows(rows))
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        flat, flon = geodesy.destination_local(lat0, lon0, fe, fn)
        fe33, fn33 = geodesy.utm33_from_latlon(flat, flon)
        nowhere = ~(np.isfinite(flat) & np.isfinite(flon) & (np.abs(flat) <= 90.0) & np.isfinite(fe33)
                    & np.isfinite(fn33))
    flat, flon, fe33, fn33 = (np.where(nowhere, np.nan, a) for a in (flat, flon, fe33, fn33))
    major, minor, az = ellipse_axes(*cov)
    dof = 2 * np.maximum(n_obs - 1, 0)
    with np.errstate(invalid="ignore"):
        limit = np.where(dof > 0, chi2_dist.ppf(0.999, np.maximum(dof, 1)), np.inf)
    stat = np.where(nowhere, "no_position", np.where(chi2 > limit, "inconsistent", "ok"))
    if "range_m" in ok.columns:
        rng = ok["range_m"].to_numpy(float)
        mean_range = np.bincount(codes[use], weights=np.nan_to_num(rng)[use], minlength=m) / np.maximum(n_obs, 1)
    else:
        mean_range = np.full(m, np.nan)
    fused = pd.DataFrame({"object_id": uniq, "lat": flat, "lon": flon, "e_utm33": fe33, "n_utm33": fn33,
                          "sigma_m": np.sqrt(cov[0] + cov[2]), "n_obs": n_obs, "status": stat,
                          "n_outliers": np.bincount(codes[~use], minlength=m), "chi2": chi2,
                          "sigma_major_m": major, "sigma_minor_m": minor, "ellipse_azimuth_deg": az,
                          "cov_ee": cov[0], "cov_en": cov[1], "cov_nn": cov[2], "mean_range_m": mean_range})
    if cal_part is not None:
        fused["sigma_calibration_m"] = np.sqrt(np.maximum(cal_part[:, 0, 0] + cal_part[:, 1, 1], 0.0))
    seen = set(uniq)
    missing_ids = [i for i in ids_all if i not in seen]
    if missing_ids:
        extra = pd.DataFrame({"object_id": missing_ids, "n_obs": 0, "status": "no_observations",
                              "n_outliers": 0})
        fused = pd.concat([fused, extra], ignore_index=True)
    outlier_flags = pd.Series(False, index=estimates.index)
    outlier_flags.loc[ok.index[~use]] = True
    fused.attrs["outlier_rows"] = outlier_flags
    if shared is not None:
        fused.attrs["shared_jac"] = jbar
        if infl is not None:
            full = np.zeros((len(estimates),) + infl.shape[1:])
            full[np.flatnonzero(rows)] = infl
            fused.attrs["pose_influence"] = full
    return fused
