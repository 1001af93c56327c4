"""One 3D point per object from all its observations: the base of a sign off the road plane.

The ground-plane estimate (`geoloc.locate`) assumes the base lies on the plane the car stands on; a base 0.8 m
down in a ditch at 10 m, seen from 1.6 m up, lands at 10 x 1.6 / 2.4 = 6.7 m, and fusing many clicks repeats the
mistake. Clicks from several positions of the moving car form a baseline, so the height can be measured instead.

The estimate of one object is the point X = (e, n, u) that minimises

    sum_i |L_i^-1 (project_i(X) - uv_i)|^2  +  ((u - road_u(e, n)) / road_sigma_m)^2

- (e, n) in the local tangent plane at the object's ground-plane fused estimate, `u` in the track's height system:
  ellipsoidal height when the track has `height_m`; without it every pose's rig origin is taken at u = 0, so
  heights are relative to the rig's ground plane (the flat-world assumption of the ground-plane method).
- `project_i` is geoloc.project's forward model (`pose_points_to_rig`, then the camera's extrinsics and model) at
  the pose of observation i (frame time + latency, interpolated), with the point's level-frame height
  u - (rig-origin height at that pose). Earth curvature is neglected, as there (0.8 mm at 100 m).
- L_i L_i^T = S_i, the 2x2 pixel covariance of observation i: the click noise plus the pose noise mapped into
  pixels to first order (GNSS east/north with the track's `sigma_m`, GNSS height (2 x that by default, only
  with track heights), timing (`Noise.latency_ms`), camera pitch and yaw): the same sources as
  `geoloc.locate.Noise`, each observation independent as in `locate.fuse`.
- road_u(e, n): the road surface under the point, the rig's ground plane (z = 0, tilted by the track's pitch and
  roll) at the track fix nearest to the starting point.
- The prior has two components (`on_road_sigma_m`, `road_sigma_m`): the base is ON the road surface (1-sigma
  1 cm: shoulders and the crossfall of the road model) or OFF it (1-sigma 1 m: ditches 0.5-1.2 m down,
  embankments up to 1 m). The point is first fitted with the off-road component; from that fit the clicks' own
  height above the road h_d and its variance s_d^2 are recovered (a Gaussian prior shrinks the data's estimate by
  s_d^2 / (s_d^2 + s_r^2)), and the component with the larger marginal likelihood N(h_d; 0, s_d^2 + s_c^2) (equal
  prior odds) is fitted again (`_road_component`). Where the on-road component wins and the ground-plane estimate
  agrees (within AGREE_SIGMAS), `fuse_3d` keeps the ground-plane estimate: there the road-plane model holds, and
  the ground plane applies it per click where the fit has the road under the point from one fix.
  `on_road_sigma_m=None` gives a single soft prior of 1-sigma `road_sigma_m` instead (the first design: with
  0.5 m, bases 0.5-0.9 m off the road seen over 9-15 deg of parallax were pulled 0.5-0.8 m along the ray on the
  `terrain` drive, and road bases came out 20 % less precise than on the ground plane on its flat twin).

With one click the pixel residuals and the prior are solved exactly: the clicks carry no height, the on-road
component wins, and the ray meets the road plane, i.e. today's ground-plane estimate. With clicks from several
positions the rays cross and the height follows; a base off the road is pulled toward it by
sigma_u^2 / (sigma_u^2 + road_sigma^2) of the offset, where sigma_u is the height uncertainty from the clicks alone
(under 1 % at 3 cm and 1 m).

The solver is Levenberg-Marquardt, batched over all objects at once (each object's 3x3 normal equations from
bincounts, its own damping; the Jacobian by forward differences of the whole batch, 3 extra projections per
iteration), so thousands of objects take a second rather than a `least_squares` call each. Without a calibration
the covariance is the inverse of the 3x3 normal matrix at the solution (first order, whitened by S_i, the
observations independent); with one (`fuse_3d`'s default: the drive's fit or the prior of `noise`) it is the
honest first-order propagation of the click noise, of the calibration's parameters (errors shared by every click
of the drive) and of each click's GNSS and heading errors (correlated in time) through the fit
(`_shared_covariance`). The parallax is the largest angle between the viewing rays of an object's observations at
the solution.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree
from scipy.stats import chi2 as chi2_dist

from geoloc import geodesy
from geoloc.errors import InputError
from geoloc.ground import rig_to_pixel
from geoloc.locate import Noise, ellipse_axes, fuse
from geoloc.project import pose_points_to_rig
from geoloc.vocab import FUSE_METHODS
from geoloc.world import level_to_enu, level_to_rig, rig_to_level

METHODS = FUSE_METHODS
DEFAULT_METHOD = "auto"
ROAD_SIGMA_M = 1.0  # 1-sigma of the prior's "off the road surface" component (ditches, embankments: see above)
ON_ROAD_SIGMA_M = 0.01  # 1-sigma of the "on the road surface" component (None: a single prior of ROAD_SIGMA_M)
AGREE_SIGMAS = 2.0  # on the road and within this many sigmas of the ground-plane estimate: that estimate is kept
MIN_PARALLAX_DEG = 3.0  # `auto` uses the 3D estimate from this much parallax on
DEGENERATE_PARALLAX_DEG = 0.05  # below this even `3d` falls back to the ground plane: the rays do not cross
DISAGREE_SIGMAS = 3.0  # ground-plane and 3D estimates further apart than this (in the 3D sigma) are flagged
# `auto` keeps the road-plane assumption unless the clicks contradict it or do better without it: it takes the 3D
# point where the two disagree (`ground_3d_flag`) or where the 3D point is at least as precise horizontally. Two
# clicks a few frames apart span 3 deg yet leave the 3D point a metre uncertain along the ray, where the ground
# plane is right on a flat road (and a base off the road shows up as the disagreement).
GNSS_HEIGHT_FACTOR = 2.0  # GNSS height 1-sigma / horizontal 1-sigma (RTK), when not given
_STEP_M = 1e-4  # forward-difference steps: position, camera angles, time
_STEP_RAD = 1e-4
_STEP_MS = 1.0
_MAX_ITER = 50
DEFAULT_NOISE = Noise()
_TOL_M = 1e-5  # 10 um: a smaller step is below the noise of the forward-difference Jacobian (fits "failed" at 1e-7)


@dataclass(frozen=True)
class Triangulated:
    """One row per object (arrays (M,); `cov_enu_m2` (M, 3, 3) east, north, up). NaN where no fit."""

    lat_deg: np.ndarray
    lon_deg: np.ndarray
    height_m: np.ndarray  # the point's height in the track's height system (see the module docstring)
    road_height_m: np.ndarray  # the road prior's surface height under the point
    cov_enu_m2: np.ndarray
    parallax_deg: np.ndarray
    n_obs: np.ndarray  # observations used (those that project at the start point)
    chi2: np.ndarray  # the minimised cost (pixel and prior terms)
    converged: np.ndarray
    on_road: np.ndarray = None  # (M,) bool: the two-component prior chose "on the road surface"
    # with a calibration (`triangulate(..., calibration=)`): cov_enu_m2 is the honest covariance, shared_jac
    # (M, 3, K) d(point)/d(shared parameter) (`geoloc.calibration`: the drive's calibration, then the per-object
    # GNSS east, north, up and heading), cov_indep_m2 (M, 3, 3) the click noise's part, cov_calibration_m2 the
    # drive's calibration's part
    shared_jac: np.ndarray = None
    cov_indep_m2: np.ndarray = None
    cov_calibration_m2: np.ndarray = None
    # (N + M, 3, C): each given observation's pose-error influence on its object's point (0 where it was not
    # used), then one row per object for the road prior's fix; with their times (s)
    pose_influence: np.ndarray = None
    pose_t_s: np.ndarray = None

    @property
    def height_above_road_m(self) -> np.ndarray:
        return self.height_m - self.road_height_m

    @property
    def sigma_m(self) -> np.ndarray:
        """Horizontal RMS radial 1-sigma, sqrt(cov_ee + cov_nn), as `locate`'s `sigma_m`."""
        return np.sqrt(self.cov_enu_m2[:, 0, 0] + self.cov_enu_m2[:, 1, 1])

    @property
    def sigma_height_m(self) -> np.ndarray:
        return np.sqrt(self.cov_enu_m2[:, 2, 2])

    @property
    def sigma_calibration_m(self) -> np.ndarray:
        """Horizontal RMS radial 1-sigma of the drive's calibration alone (NaN without a calibration)."""
        c = self.cov_calibration_m2
        return np.full(len(self.lat_deg), np.nan) if c is None else np.sqrt(c[:, 0, 0] + c[:, 1, 1])


@dataclass(frozen=True)
class ObservationSet:
    """The observations being fitted (arrays (N,)), fixed during the fit."""

    code: np.ndarray  # object index 0..M-1
    groups: list  # [(RigCamera, indices)]
    uv_px: np.ndarray  # (N, 2)
    t_us: np.ndarray
    pose: object  # geoloc.track.Pose at t_us + latency
    origin_u_m: np.ndarray  # height of the rig origin at the pose (the datum)
    lat0: np.ndarray  # each observation's object frame origin
    lon0: np.ndarray
    m: int


@dataclass(frozen=True)
class RoadPlane:
    """The road surface under M points: u = origin_u + slope_e (e - origin_e) + slope_n (n - origin_n)."""

    origin_e: np.ndarray
    origin_n: np.ndarray
    origin_u: np.ndarray
    slope_e: np.ndarray
    slope_n: np.ndarray
    fix_index: np.ndarray | None = None  # the track fix each plane was taken at

    def height_at(self, e, n):
        return self.origin_u + self.slope_e * (e - self.origin_e) + self.slope_n * (n - self.origin_n)


def rig_origin_height_m(rig, pose, has_height: bool) -> np.ndarray:
    """Height of the rig origin (the ground under the rear axle) at each pose: the GNSS height minus the lever
    arm's level-frame height; 0 everywhere when the track has no heights."""
    if not has_height:
        return np.zeros(len(pose.status))
    lever = np.asarray(rig.gnss_lever_arm_rig_m, dtype=np.float64)
    _, _, lz = rig_to_level(lever[0], lever[1], lever[2], pose.pitch_deg, pose.roll_deg)
    return pose.height_m - lz


def z_ground_m_at(rig, track, t_us, height_m, latency_ms: float = 0.0) -> np.ndarray:
    """What `geoloc.project.world_to_pixel` takes as `z_ground_m` (height above the rig's ground plane, level frame)
    for points at `height_m` in the track's height system, seen at time `t_us`; NaN heights give 0 (on the ground
    plane, as the ground-plane estimate assumes)."""
    h = np.atleast_1d(np.asarray(height_m, dtype=np.float64))
    pose = track.pose_at(np.atleast_1d(np.asarray(t_us, dtype=np.int64)), latency_ms)
    origin = rig_origin_height_m(rig, pose, track.has_height)
    return np.where(np.isfinite(h), h - origin, 0.0)


def road_planes(rig, track, lat_deg, lon_deg) -> RoadPlane:
    """The rig's ground plane at the track fix nearest to each point, in the tangent plane at that point."""
    lat_deg = np.atleast_1d(np.asarray(lat_deg, dtype=np.float64))
    lon_deg = np.atleast_1d(np.asarray(lon_deg, dtype=np.float64))
    te, tn = geodesy.enu_from_latlon(track.lat_deg[0], track.lon_deg[0], track.lat_deg, track.lon_deg)
    qe, qn = geodesy.enu_from_latlon(track.lat_deg[0], track.lon_deg[0], lat_deg, lon_deg)
    finite = np.isfinite(qe) & np.isfinite(qn)
    _, k = cKDTree(np.column_stack([te, tn])).query(np.column_stack([np.where(finite, qe, 0.0),
                                                                     np.where(finite, qn, 0.0)]))
    p, r, hd = track.pitch_deg[k], track.roll_deg[k], track.heading_deg[k]
    lever = np.asarray(rig.gnss_lever_arm_rig_m, dtype=np.float64)
    lx, ly, lz = rig_to_level(lever[0], lever[1], lever[2], p, r)
    ae, an = geodesy.enu_from_latlon(lat_deg, lon_deg, track.lat_deg[k], track.lon_deg[k])
    de, dn = level_to_enu(lx, ly, hd)
    origin_u = track.height_m[k] - lz if track.has_height else np.zeros(len(k))
    nx, ny, nz = rig_to_level(0.0, 0.0, 1.0, p, r)  # the rig's up axis in the level frame
    ne, nn = level_to_enu(nx, ny, hd)
    nan = np.where(finite, 0.0, np.nan)
    return RoadPlane(ae - de + nan, an - dn + nan, origin_u + nan, -ne / nz + nan, -nn / nz + nan, k)


def project_observations(rig, obs: ObservationSet, x_obs, pose=None, origin_u_m=None, turn=None):
    """Pixels (N, 2) of points x_obs (N, 3: e, n, u in each observation's object frame); NaN where one does not
    project. `pose`/`origin_u_m` replace the observations' own; `turn` = (axis_rig (N, 3), angle_rad) turns each
    camera about that axis through its centre."""
    pose = obs.pose if pose is None else pose
    origin_u_m = obs.origin_u_m if origin_u_m is None else origin_u_m
    lat, lon = geodesy.latlon_from_enu(obs.lat0, obs.lon0, x_obs[:, 0], x_obs[:, 1])
    p_rig = pose_points_to_rig(rig, pose, lat, lon, x_obs[:, 2] - origin_u_m)
    uv = np.full((len(p_rig), 2), np.nan)
    for cam, sel in obs.groups:
        p = p_rig[sel]
        if turn is not None:  # the camera turned by +a sees the point turned by -a about its centre
            p = p - turn[1] * np.cross(turn[0][sel], p - cam.t_rig_m)
        uv[sel] = rig_to_pixel(cam, p)[0]
    return uv


def _pixel_jacobian(rig, obs: ObservationSet, x_obs, uv):
    """d pixel / d point (N, 2, 3) by forward differences."""
    jac = np.empty((len(uv), 2, 3))
    for j in range(3):
        xp = x_obs.copy()
        xp[:, j] += _STEP_M
        jac[:, :, j] = (project_observations(rig, obs, xp) - uv) / _STEP_M
    return jac


def _pixel_cov(rig, track, obs: ObservationSet, x_obs, latency_ms, noise: Noise, gnss_height_m):
    """Each observation's 2x2 pixel covariance (N, 2, 2): click noise plus the pose noise mapped into pixels."""
    uv = project_observations(rig, obs, x_obs)
    jpos = _pixel_jacobian(rig, obs, x_obs, uv)  # an antenna error moves the point by minus that, same spread
    pose_t = track.pose_at(obs.t_us, latency_ms + _STEP_MS)
    jt = (project_observations(rig, obs, x_obs, pose_t, rig_origin_height_m(rig, pose_t, track.has_height)) - uv) / (
        _STEP_MS * 1e-3)
    pitch_axis = np.empty((len(uv), 3))
    for cam, sel in obs.groups:
        pitch_axis[sel] = cam.R_cam2rig[:, 0]
    jp = (project_observations(rig, obs, x_obs, turn=(pitch_axis, _STEP_RAD)) - uv) / _STEP_RAD
    up = np.stack(level_to_rig(0.0, 0.0, 1.0, obs.pose.pitch_deg, obs.pose.roll_deg), axis=-1)
    jy = (project_observations(rig, obs, x_obs, turn=(up, _STEP_RAD)) - uv) / _STEP_RAD
    g = obs.pose.sigma_m if noise.gnss_m is None else np.full(len(uv), noise.gnss_m)
    if not track.has_height:
        gh = np.zeros(len(uv))
    else:
        gh = g * GNSS_HEIGHT_FACTOR if gnss_height_m is None else np.full(len(uv), gnss_height_m)

    def outer(a, s2):
        return s2[:, None, None] * a[:, :, None] * a[:, None, :]

    cov = np.eye(2) * noise.pixel_px**2 + outer(jpos[:, :, 0], g**2) + outer(jpos[:, :, 1], g**2)
    cov += outer(jpos[:, :, 2], gh**2) + outer(jt, np.full(len(uv), (noise.latency_ms * 1e-3) ** 2))
    cov += outer(jp, np.full(len(uv), np.radians(noise.cam_pitch_deg) ** 2))
    cov += outer(jy, np.full(len(uv), np.radians(noise.cam_yaw_deg) ** 2))
    return cov


def _whitener(cov):
    """(a, b, c) of the lower Cholesky factor [[a, 0], [b, c]] of each 2x2 covariance."""
    a = np.sqrt(cov[:, 0, 0])
    b = cov[:, 0, 1] / a
    return a, b, np.sqrt(cov[:, 1, 1] - b * b)


def _whiten(d, chol):
    """L^-1 d for (N, 2) (or (N, 2, k)) pixel differences d."""
    a, b, c = (x if d.ndim == 2 else x[:, None] for x in chol)
    w0 = d[:, 0] / a
    return np.stack([w0, (d[:, 1] - b * w0) / c], axis=1)


class _Problem:
    """The batched least-squares problem: residuals, cost and normal equations of every object at once."""

    def __init__(self, rig, obs: ObservationSet, plane: RoadPlane, road_sigma_m: float, chol):
        self.rig, self.obs, self.plane, self.chol = rig, obs, plane, chol
        self.sigma = np.broadcast_to(np.asarray(road_sigma_m, dtype=np.float64), (obs.m,))  # one per object
        # d prior / d (e, n, u): the plane is linear in (e, n)
        self.q = np.stack([-plane.slope_e, -plane.slope_n, np.ones(obs.m)], axis=1) / self.sigma[:, None]

    def residuals(self, x):
        """Whitened pixel residuals (N, 2), the prior residual (M,) and the cost (M,) at points x (M, 3)."""
        uv = project_observations(self.rig, self.obs, x[self.obs.code])
        w = _whiten(uv - self.obs.uv_px, self.chol)
        prior = (x[:, 2] - self.plane.height_at(x[:, 0], x[:, 1])) / self.sigma
        cost = np.bincount(self.obs.code, weights=(w * w).sum(axis=1), minlength=self.obs.m) + prior**2
        return w, prior, cost

    def normal(self, x, w, prior):
        """The normal matrix A (M, 3, 3) and gradient g (M, 3) of the cost / 2 at x."""
        xo = x[self.obs.code]
        uv = project_observations(self.rig, self.obs, xo)
        jac = _whiten(_pixel_jacobian(self.rig, self.obs, xo, uv), self.chol)  # (N, 2, 3)
        jtj = np.einsum("nki,nkj->nij", jac, jac).reshape(-1, 9)
        jtw = np.einsum("nki,nk->ni", jac, w)
        code, m = self.obs.code, self.obs.m
        a = np.stack([np.bincount(code, weights=jtj[:, k], minlength=m) for k in range(9)], axis=1)
        g = np.stack([np.bincount(code, weights=jtw[:, k], minlength=m) for k in range(3)], axis=1)
        a = a.reshape(-1, 3, 3) + self.q[:, :, None] * self.q[:, None, :]
        return a, g + prior[:, None] * self.q


@np.errstate(invalid="ignore", divide="ignore")  # objects without a fit are NaN, and say so
def _levenberg_marquardt(problem: _Problem, x0):
    """Minimise every object's cost from x0 (M, 3), each with its own damping. Returns (x, converged)."""
    x = x0.copy()
    w, prior, cost = problem.residuals(x)
    lam = np.full(len(x), 1e-6)
    done = ~np.isfinite(cost)
    for _ in range(_MAX_ITER):
        a, g = problem.normal(x, w, prior)
        diag = np.einsum("mii->mi", a)
        damped = a + lam[:, None, None] * diag[:, :, None] * np.eye(3)
        ok = np.isfinite(damped).all(axis=(1, 2)) & (np.abs(np.linalg.det(damped)) > 0)
        step = np.zeros_like(x)
        step[ok] = -np.linalg.solve(damped[ok], g[ok][:, :, None])[:, :, 0]
        active = ~done & ok
        x_try = np.where(active[:, None], x + step, x)
        w_t, prior_t, cost_t = problem.residuals(x_try)
        better = active & (cost_t <= cost)
        x = np.where(better[:, None], x_try, x)
        w = np.where(better[problem.obs.code][:, None], w_t, w)
        prior, cost = np.where(better, prior_t, prior), np.where(better, cost_t, cost)
        lam = np.clip(np.where(better, lam * 0.1, lam * 10.0), 1e-12, 1e12)
        small = np.abs(step).max(axis=1) < _TOL_M
        done |= ~ok | (better & small) | (lam >= 1e12) | (small & (cost_t > cost))
        if done.all():
            break
    return x, done & np.isfinite(cost) & (lam < 1e12)


def _parallax_deg(rig, obs: ObservationSet, x_obs):
    """The largest angle between the viewing rays of each object's observations (M,); 0 for one observation."""
    lat, lon = geodesy.latlon_from_enu(obs.lat0, obs.lon0, x_obs[:, 0], x_obs[:, 1])
    p_rig = pose_points_to_rig(rig, obs.pose, lat, lon, x_obs[:, 2] - obs.origin_u_m)
    ray = np.empty_like(p_rig)
    for cam, sel in obs.groups:
        ray[sel] = p_rig[sel] - cam.t_rig_m
    lx, ly, lz = rig_to_level(ray[:, 0], ray[:, 1], ray[:, 2], obs.pose.pitch_deg, obs.pose.roll_deg)
    de, dn = level_to_enu(lx, ly, obs.pose.heading_deg)
    rays = np.column_stack([de, dn, lz])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    out = np.zeros(obs.m)
    order = np.argsort(obs.code, kind="stable")
    starts = np.searchsorted(obs.code[order], np.arange(obs.m + 1))
    for k in np.flatnonzero(np.diff(starts) > 1):  # a few observations each: one small Gram matrix per object
        r = rays[order[starts[k]:starts[k + 1]]]
        out[k] = np.degrees(np.arccos(np.clip(np.nanmin(r @ r.T), -1.0, 1.0)))
    return out


def _observations(rig, track, object_index, camera, t_us, uv_px, start_lat_deg, start_lon_deg, latency_ms):
    """The checked inputs of `triangulate` as an `ObservationSet`."""
    code = np.asarray(object_index, dtype=np.intp).reshape(-1)
    t_us = np.asarray(t_us, dtype=np.int64).reshape(-1)
    uv_px = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    lat0 = np.asarray(start_lat_deg, dtype=np.float64).reshape(-1)
    lon0 = np.asarray(start_lon_deg, dtype=np.float64).reshape(-1)
    n, m = len(code), len(lat0)
    cams = np.broadcast_to(np.asarray(camera).astype(str), (n,))
    if len(t_us) != n or len(uv_px) != n:
        raise InputError(f"{n} object indices, {len(t_us)} times and {len(uv_px)} pixels", where="observations")
    if len(lon0) != m:
        raise InputError(f"{m} start latitudes and {len(lon0)} longitudes", where="start")
    if n and (code.min() < 0 or code.max() >= m):
        raise InputError(f"object indices must lie in 0..{m - 1}", where="object_index")
    names, inv = np.unique(cams, return_inverse=True)
    groups = [(rig.camera(name), np.flatnonzero(inv == k)) for k, name in enumerate(names)]
    pose = track.pose_at(t_us, latency_ms)
    return ObservationSet(code, groups, uv_px, t_us, pose, rig_origin_height_m(rig, pose, track.has_height),
                lat0[code], lon0[code], m)


def _start_points(rig, track, obs: ObservationSet, plane: RoadPlane):
    """The start of the fit (M, 3): the ground-plane position on the road surface; and the observations that
    project there (finite pixel, a pose)."""
    x0 = np.column_stack([np.zeros(obs.m), np.zeros(obs.m), plane.height_at(0.0, 0.0)])
    uv = project_observations(rig, obs, x0[obs.code])
    return x0, np.isfinite(uv).all(axis=1) & (obs.pose.status == 0)


def _subset(obs: ObservationSet, keep) -> ObservationSet:
    idx = np.flatnonzero(keep)
    pos = np.full(len(keep), -1)
    pos[idx] = np.arange(len(idx))
    groups = [(cam, pos[sel[keep[sel]]]) for cam, sel in obs.groups if keep[sel].any()]
    pose = type(obs.pose)(**{k: (v[idx] if isinstance(v, np.ndarray) else v) for k, v in vars(obs.pose).items()})
    return ObservationSet(obs.code[idx], groups, obs.uv_px[idx], obs.t_us[idx], pose, obs.origin_u_m[idx],
                          obs.lat0[idx], obs.lon0[idx], obs.m)


@np.errstate(invalid="ignore", divide="ignore")
def triangulate(rig, track, object_index, camera, t_us, uv_px, start_lat_deg, start_lon_deg,
                latency_ms: float = 0.0, noise: Noise = DEFAULT_NOISE, road_sigma_m: float = ROAD_SIGMA_M,
                gnss_height_m: float | None = None, on_road_sigma_m: float | None = ON_ROAD_SIGMA_M,
                calibration=None) -> Triangulated:
    """The 3D point of each of M objects from its N observations (see the module docstring).

    `object_index` (N,) in 0..M-1 names each observation's object, `camera` one name or (N,) names, `t_us` (N,)
    frame times, `uv_px` (N, 2) the clicks; `start_lat_deg`/`start_lon_deg` (M,) each object's ground-plane fused
    position (the frame origin and the start of the fit). `gnss_height_m` None: 2 x the horizontal sigma.
    `calibration` (`geoloc.calibration.Calibration`): the covariance is the honest one of the errors shared by the
    clicks (`_shared_covariance`) instead of treating them as independent.
    """
    if not (np.isfinite(road_sigma_m) and road_sigma_m > 0):
        raise InputError(f"road_sigma_m must be a positive number of metres, not {road_sigma_m!r}")
    lat_s = np.asarray(start_lat_deg, dtype=np.float64).reshape(-1)
    lon_s = np.asarray(start_lon_deg, dtype=np.float64).reshape(-1)
    obs = _observations(rig, track, object_index, camera, t_us, uv_px, lat_s, lon_s, latency_ms)
    plane = road_planes(rig, track, lat_s, lon_s)
    x0, usable = _start_points(rig, track, obs, plane)
    obs = _subset(obs, usable)
    n_obs = np.bincount(obs.code, minlength=obs.m)
    fit = n_obs > 0
    x0[~fit] = np.nan
    # first with the click noise alone (the start may be metres off), then with the whole noise model there
    chol = _whitener(np.broadcast_to(np.eye(2) * max(noise.pixel_px, 1e-6) ** 2, (len(obs.code), 2, 2)))
    x, _ = _levenberg_marquardt(_Problem(rig, obs, plane, road_sigma_m, chol), x0)
    chol = _whitener(_pixel_cov(rig, track, obs, x[obs.code], latency_ms, noise, gnss_height_m))
    problem = _Problem(rig, obs, plane, road_sigma_m, chol)
    x, converged = _levenberg_marquardt(problem, np.where(np.isfinite(x), x, x0))
    w, prior, cost = problem.residuals(x)
    a, _ = problem.normal(x, w, prior)
    on_road = np.zeros(obs.m, dtype=bool)
    if on_road_sigma_m is not None:  # the two-component prior: on the road surface, or off it (see above)
        extra = 0.0
        if calibration is not None:  # the height's error from the shared errors (a pitch error lifts the point)
            good0 = fit & np.isfinite(a).all(axis=(1, 2))
            c_all, _, c_ind, _, _ = _shared_covariance(rig, track, obs, x, problem, good0, latency_ms, calibration,
                                                       noise, gnss_height_m, plane)
            extra = np.nan_to_num(np.maximum(c_all[:, 2, 2] - c_ind[:, 2, 2], 0.0))
        sig = _road_component(x[:, 2] - plane.height_at(x[:, 0], x[:, 1]), a, road_sigma_m, on_road_sigma_m,
                              extra)
        on_road = sig == on_road_sigma_m
        problem = _Problem(rig, obs, plane, sig, chol)
        x, converged = _levenberg_marquardt(problem, np.where(np.isfinite(x), x, x0))
        w, prior, cost = problem.residuals(x)
        a, _ = problem.normal(x, w, prior)
    cov = np.full((obs.m, 3, 3), np.nan)
    good = fit & np.isfinite(a).all(axis=(1, 2))
    cov[good] = _inverse(a[good])
    extra = {}
    if calibration is not None:
        cov, jac, indep, cal_cov, pose = _shared_covariance(rig, track, obs, x, problem, good, latency_ms,
                                                            calibration, noise, gnss_height_m, plane)
        # the pose influences on the rows given (0 for those that did not project at the start)
        codes_all, infl, t_all = pose
        n_in = len(usable)
        full = np.zeros((n_in + obs.m,) + infl.shape[1:])
        full[np.flatnonzero(usable)] = infl[:len(obs.code)]
        full[n_in:] = infl[len(obs.code):]
        t_in = np.concatenate([np.asarray(t_us, dtype=np.int64).reshape(-1) * 1e-6, t_all[len(obs.code):]])
        extra = {"shared_jac": jac, "cov_indep_m2": indep, "cov_calibration_m2": cal_cov,
                 "pose_influence": full, "pose_t_s": t_in}
    lat, lon = geodesy.latlon_from_enu(lat_s, lon_s, x[:, 0], x[:, 1])
    return Triangulated(lat_deg=lat, lon_deg=lon, height_m=x[:, 2], road_height_m=plane.height_at(x[:, 0], x[:, 1]),
                        cov_enu_m2=cov, parallax_deg=np.where(fit, _parallax_deg(rig, obs, x[obs.code]), np.nan),
                        n_obs=n_obs, chi2=cost, converged=converged & fit, on_road=on_road & fit, **extra)


def _inverse(a: np.ndarray) -> np.ndarray:
    """Inverses of the (M, 3, 3) normal matrices; NaN for a singular one (every click of an object from one camera
    position: the rays meet only there, so the point is not observable in 3D and the ground plane stands)."""
    out = np.full(a.shape, np.nan)
    scale = np.abs(a).max(axis=(1, 2)) if len(a) else np.zeros(0)
    ok = np.abs(np.linalg.det(a)) > 1e-12 * np.maximum(scale, 1e-300) ** 3
    if ok.any():
        try:
            out[ok] = np.linalg.inv(a[ok])
        except np.linalg.LinAlgError:  # nearly singular after all: one by one
            for i in np.flatnonzero(ok):
                try:
                    out[i] = np.linalg.inv(a[i])
                except np.linalg.LinAlgError:
                    pass
    return out


def param_pixel_jacobian(rig, track, obs: ObservationSet, x_obs, latency_ms, name: str, h: float, gnss, gnss_u):
    """d pixel / d(assumed parameter `name`) (N, 2) by central differences of step h (`geoloc.calibration`
    names; the per-object ones move the antenna or turn the heading)."""
    from geoloc.calibration import LATENCY, perturbed

    def proj(delta):
        if name == LATENCY:
            pose = track.pose_at(obs.t_us, latency_ms + delta)
            return project_observations(rig, obs, x_obs, pose, rig_origin_height_m(rig, pose, track.has_height))
        if name == "heading_deg":
            pose = replace(obs.pose, heading_deg=obs.pose.heading_deg + delta)
            return project_observations(rig, obs, x_obs, pose)
        if name in ("gnss_e_m", "gnss_n_m", "gnss_u_m"):  # the antenna assumed elsewhere: the point relative to it
            k = ("gnss_e_m", "gnss_n_m", "gnss_u_m").index(name)
            xp = x_obs.copy()
            xp[:, k] -= delta * (gnss_u if k == 2 else gnss)
            return project_observations(rig, obs, xp)
        r, _ = perturbed(rig, name, delta)
        cam_name = name.split(".", 1)[0]
        groups = [(r.cameras[cam_name] if cam.name == cam_name else cam, sel) for cam, sel in obs.groups]
        return project_observations(r, replace(obs, groups=groups), x_obs)

    with np.errstate(invalid="ignore"):
        return np.nan_to_num((proj(h) - proj(-h)) / (2 * h))


def _shared_covariance(rig, track, obs: ObservationSet, x, problem, good, latency_ms, cal, noise: Noise, gnss_height_m,
                       plane: RoadPlane):
    """The honest covariance of the fitted points x (M, 3): first-order propagation through the estimator (the
    weighted least squares of the fit, normal matrix A) of
    - the click noise alone: A^-1 (sum_i J_i^T S_i^-1 P_i S_i^-1 J_i + the road prior's pseudo-observation) A^-1;
    - the drive's calibration: d x / d theta = -A^-1 sum_i J_i^T S_i^-1 K_i, K_i = d pixel_i / d theta (the same
      parameters and signs as the ground plane's, `geoloc.calibration`), with the calibration's covariance;
    - each click's pose errors (GNSS east, north, up; heading), correlated in time (`locate.correlated_cov`), and
      the GNSS height of the fix the road prior was taken from, which moves the prior's surface.
    Returns (cov, jac (M, 3, K), cov of the click noise, cov of the calibration alone, pose influences (N, 3, C),
    their times (s))."""
    from geoloc.calibration import POSE_SOURCES, absorbed_pose_sources, difference_step
    from geoloc.locate import pose_covariance

    m, code = obs.m, obs.code
    cams = sorted({cam.name for cam, _ in obs.groups})
    cal = cal.for_cameras(sorted(set(cams) | set(cal.cameras)), noise)
    xo = x[code]
    uv = project_observations(rig, obs, xo)
    jx = _whiten(_pixel_jacobian(rig, obs, xo, uv), problem.chol)  # (N, 2, 3)
    a, _ = problem.normal(x, *problem.residuals(x)[:2])
    ainv = np.zeros((m, 3, 3))
    ainv[good] = _inverse(a[good])
    # the click noise, whitened: L^-1 (s^2 I) L^-T
    chol_a, chol_b, chol_c = problem.chol
    li = np.zeros((len(code), 2, 2))
    li[:, 0, 0] = 1.0 / chol_a
    li[:, 1, 0] = -chol_b / (chol_a * chol_c)
    li[:, 1, 1] = 1.0 / chol_c
    pw = noise.pixel_px**2 * np.einsum("nij,nkj->nik", li, li)
    mid = np.einsum("nki,nkl,nlj->nij", jx, pw, jx).reshape(-1, 9)
    mid = np.stack([np.bincount(code, weights=mid[:, k], minlength=m) for k in range(9)], axis=1).reshape(
        m, 3, 3).astype(float)
    mid += problem.q[:, :, None] * problem.q[:, None, :]
    indep = np.einsum("mij,mjk,mlk->mil", ainv, mid, ainv)

    def influence(kp):
        """-A^-1 J_i^T S_i^-1 K_i per observation (N, 3) for pixel Jacobians kp (N, 2)."""
        gk = np.einsum("nki,nk->ni", jx, _whiten(kp, problem.chol))
        return -np.einsum("nij,nj->ni", ainv[code], gk)

    def summed(v):
        return np.stack([np.bincount(code, weights=v[:, i], minlength=m) for i in range(3)], axis=1).astype(float)

    g = obs.pose.sigma_m if noise.gnss_m is None else np.full(len(code), noise.gnss_m)
    gu = (g * GNSS_HEIGHT_FACTOR if gnss_height_m is None else np.full(len(code), gnss_height_m)) \
        if track.has_height else np.zeros(len(code))
    kc = len(cal.names)
    jac = np.zeros((m, 3, kc))
    for k, name in enumerate(cal.names):
        if cal.cov[k, k] <= 0 or (name != "latency_ms" and name.split(".", 1)[0] not in cams):
            continue
        h = difference_step(name, np.sqrt(cal.cov[k, k]))
        jac[:, :, k] = summed(influence(param_pixel_jacobian(rig, track, obs, xo, latency_ms, name, h, g, gu)))
    pose = np.zeros((len(code), 3, len(POSE_SOURCES)))
    for c, name in enumerate(POSE_SOURCES):
        if name == "heading_deg":
            if noise.heading_deg <= 0:
                continue
            kp = param_pixel_jacobian(rig, track, obs, xo, latency_ms, name, noise.heading_deg, g, gu) \
                * noise.heading_deg
        else:  # one sigma moves the antenna by g (gu)
            kp = param_pixel_jacobian(rig, track, obs, xo, latency_ms, name, 1.0, g, gu)
        pose[:, :, c] = influence(kp)
    t_s = obs.t_us * 1e-6
    # the road prior's surface is the GNSS height of one fix minus the lever arm: its error is that fix's
    prior = np.zeros((m, 3, len(POSE_SOURCES)))
    if track.has_height and plane.fix_index is not None:
        kfix = np.clip(plane.fix_index, 0, len(track.t_us) - 1)
        g_fix = track.sigma_m[kfix] if noise.gnss_m is None else np.full(m, noise.gnss_m)
        gu_fix = g_fix * GNSS_HEIGHT_FACTOR if gnss_height_m is None else np.full(m, gnss_height_m)
        # a surface higher by eps changes the prior residual by -eps / sigma: d x = A^-1 q eps / sigma
        prior[:, :, 2] = np.einsum("mij,mj->mi", ainv, problem.q) / problem.sigma[:, None] * gu_fix[:, None]
        t_fix = track.t_us[kfix] * 1e-6
    else:
        t_fix = np.zeros(m)
    infl = np.concatenate([pose, prior])
    t_all = np.concatenate([t_s, t_fix])
    codes_all = np.concatenate([code, np.arange(m)])
    # a fitted yaw took in the drive's mean heading error (geoloc.calibration.absorbed_pose_sources)
    corr = pose_covariance(codes_all, m, infl, t_all, POSE_SOURCES, absorbed_pose_sources(cal, cams), t_s)
    cal_cov = np.einsum("mik,kl,mjl->mij", jac, cal.cov, jac)
    cov = indep + cal_cov + corr
    return cov, jac, indep, cal_cov, (codes_all, infl, t_all)


def _road_component(h_post, a, off_sigma_m: float, on_sigma_m: float, extra_var_m2=0.0) -> np.ndarray:
    """Per object, the prior sigma of the more likely component given a fit with prior sigma `off_sigma_m`
    (height above road `h_post`, normal matrix `a`): the data-only height and its variance are recovered from the
    posterior (a Gaussian prior shrinks the data's estimate by s_d^2 / (s_d^2 + s_r^2)), and the component whose
    marginal likelihood N(h_d; 0, s_d^2 + s_c^2) is larger wins (equal prior odds). One observation carries no
    height: the on-road component, i.e. the ground plane. `extra_var_m2`: the height's variance from errors the
    clicks share (a calibration), added to the data's own."""
    with np.errstate(invalid="ignore", divide="ignore"):
        var_post = _inverse(np.where(np.isfinite(a), a, np.eye(3)))[:, 2, 2]
        prec_d = 1.0 / var_post - 1.0 / off_sigma_m**2
        var_d = np.where(prec_d > 1e-9, 1.0 / prec_d, np.inf)
        h_d = h_post * (var_d + off_sigma_m**2) / off_sigma_m**2
        var_d = var_d + extra_var_m2

        def loglik(s2):
            v = var_d + s2
            return -0.5 * (h_d**2 / v + np.log(v))

        off = np.isfinite(var_d) & np.isfinite(h_d) & (loglik(off_sigma_m**2) > loglik(on_sigma_m**2))
    return np.where(off, off_sigma_m, on_sigma_m)


def _ground_heights(rig, track, fused_lat, fused_lon):
    """Height of the road surface under each ground-plane fused position (the base assumed on it)."""
    finite = np.isfinite(fused_lat) & np.isfinite(fused_lon)
    plane = road_planes(rig, track, np.where(finite, fused_lat, track.lat_deg[0]),
                        np.where(finite, fused_lon, track.lon_deg[0]))
    return np.where(finite, plane.height_at(0.0, 0.0), np.nan)


def _choose(method: str, tri: Triangulated | None, n_obs, min_parallax_deg: float, ground_sigma_m=None,
            flag=None, ground_sigmas=None):
    """Per object: use the 3D estimate?, and the note saying why not."""
    m = len(n_obs)
    if tri is None:
        return np.zeros(m, dtype=bool), np.where(n_obs > 0, "ground plane asked for", "")
    par = np.nan_to_num(tri.parallax_deg)
    limit = min_parallax_deg if method == "auto" else DEGENERATE_PARALLAX_DEG
    fitted = tri.converged & np.isfinite(tri.cov_enu_m2).all(axis=(1, 2))
    use = fitted & (tri.n_obs >= 2) & (par >= limit)
    note = np.where(use, "", np.where(tri.n_obs < 2, "one observation: ground plane",
                    np.where(~fitted, "3D fit failed: ground plane",
                             np.char.add(np.char.add("parallax ", np.char.mod("%.2f", par)),
                                         f" deg < {limit:g} deg: ground plane"))))
    if tri.on_road is not None and ground_sigmas is not None:
        # on the road surface, and the ground-plane estimate agrees: the road-plane model holds, and the ground
        # plane uses it exactly (per click), where the 3D fit only has the road under the point from one fix
        agree = AGREE_SIGMAS if tri.shared_jac is None else DISAGREE_SIGMAS  # honest: not flagged is agreeing
        exact = use & tri.on_road & (np.nan_to_num(np.asarray(ground_sigmas, dtype=float), nan=np.inf) <= agree)
        note = np.where(exact, "on the road surface, and the ground plane agrees: ground plane", note)
        use &= ~exact
    if method == "auto" and ground_sigma_m is not None and (tri.on_road is None or tri.shared_jac is not None):
        # never the estimate the error model says is worse: with errors shared by the clicks (a calibration),
        # the 3D point is taken only where the two disagree or where it is at least as precise
        better = np.nan_to_num(tri.sigma_m, nan=np.inf) <= np.nan_to_num(ground_sigma_m, nan=np.inf)
        keep_ground = ~better if flag is None else ~better & ~np.asarray(flag, dtype=bool)
        note = np.where(use & keep_ground, "the clicks agree with the road plane, which is more precise: ground "
                        "plane", note)
        use &= ~keep_ground
    return use, np.where(n_obs > 0, note, "")


def _disagreement_sigmas(tri: Triangulated, ground_lat, ground_lon, diff_cov=None):
    """Horizontal ground-plane minus 3D difference in sigmas (Mahalanobis, 2-D): of the 3D estimate's own
    covariance, or `diff_cov` (M, 2, 2; `_difference_cov`). Conservative: the two share their clicks."""
    de, dn = geodesy.enu_from_latlon(tri.lat_deg, tri.lon_deg, ground_lat, ground_lon)
    c = tri.cov_enu_m2 if diff_cov is None else diff_cov
    det = c[:, 0, 0] * c[:, 1, 1] - c[:, 0, 1] ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        d2 = (c[:, 1, 1] * de * de - 2 * c[:, 0, 1] * de * dn + c[:, 0, 0] * dn * dn) / det
    return np.sqrt(d2)


def _difference_cov(tri: Triangulated, fused: pd.DataFrame, shared, row_pos, code):
    """The covariance of the ground-plane minus 3D difference from what moves the two differently: the 3D
    estimate's click noise, the shared calibration (a pitch error moves a ground-plane base along the ray, a 3D
    point less) and the pose errors of each click (`row_pos`: the estimates rows given to `triangulate`, `code`
    their objects)."""
    from geoloc.locate import pose_covariance

    m = len(tri.lat_deg)
    jg = np.zeros((m, 2, tri.shared_jac.shape[2]))
    got = fused.attrs.get("shared_jac")
    if got is not None:
        jg[:len(got)] = np.nan_to_num(got[:, :, :jg.shape[2]])
    d = jg - tri.shared_jac[:, :2, :]
    c = np.nan_to_num(tri.cov_indep_m2[:, :2, :2]) + np.einsum("mik,kl,mjl->mij", d, shared.cov, d)
    pg = fused.attrs.get("pose_influence")
    if pg is not None and tri.pose_influence is not None:
        n = len(row_pos)
        diff = np.concatenate([pg[row_pos] - tri.pose_influence[:n, :2], -tri.pose_influence[n:, :2]])
        c += pose_covariance(np.concatenate([code, np.arange(m)]), m, diff, tri.pose_t_s, shared.pose_names,
                             shared.absorbed, shared.drive_t_s, shared.correlation_s)
    return c


FUSED_3D_COLUMNS = ["height_m", "height_above_road_m", "method", "parallax_deg"]
EXTENDED_3D_COLUMNS = ["sigma_height_m", "ground_3d_sigmas", "ground_3d_flag", "note", "sigma_calibration_m"]


def _ground_table(rig, track, fused: pd.DataFrame, note: str) -> pd.DataFrame:
    """`fuse`'s table with the 3D columns of the ground-plane method: the base on the road surface."""
    out = fused.copy()
    lat, lon = out["lat"].to_numpy(float), out["lon"].to_numpy(float)
    placed = np.isfinite(lat) & np.isfinite(lon)
    out["height_m"] = _ground_heights(rig, track, lat, lon)
    out["height_above_road_m"] = np.where(placed, 0.0, np.nan)
    out["method"] = np.where(placed, "ground", "")
    out["parallax_deg"] = np.nan
    out["sigma_height_m"] = np.nan
    out["ground_3d_sigmas"] = np.nan
    out["ground_3d_flag"] = False
    out["note"] = np.where(placed, note, "")
    if "sigma_calibration_m" not in out.columns:
        out["sigma_calibration_m"] = np.nan
    return out


def _observation_rows(estimates: pd.DataFrame, fused: pd.DataFrame):
    """The `ok` clicks of every object the ground-plane fusion placed, and that object's row in `fused`. All of
    them: the ground-plane outlier test rejects exactly the clicks of a base off the road (their ranges err by
    different amounts), so it is not used here."""
    placed = (fused["lat"].notna() & fused["lon"].notna()).to_numpy()
    row_of = pd.Series(np.arange(len(fused)), index=fused["object_id"])[placed]
    code = estimates["object_id"].map(row_of)
    use = (estimates["status"] == "ok").to_numpy() & code.notna().to_numpy()
    return estimates[use], code[use].to_numpy(np.intp)


ROAD_LEVEL_M = 0.25  # a surveyed point this close to the road (or 6 track sigmas, if more) is drawn on it
VERTICAL_SIGMAS = 6.0  # GNSS vertical error ~2x the horizontal sigma, 3 sigma of it


def surveyed_z_ground_m_at(rig, track, t_us, lat_deg, lon_deg, height_m, height_above_road_m=None,
                           latency_ms: float = 0.0) -> np.ndarray:
    """`z_ground_m` (as `z_ground_m_at`) for surveyed points such as CPOS truth (`height_m`: their surveyed
    heights; `height_above_road_m`: their heights above the road, where known), seen at time `t_us`.

    The camera sees the scene relative to the car on the road; the track's heights carry the GNSS vertical error
    (RTK: a few cm, correlated over seconds; metres without RTK). `height_m - track height at t_us` puts that error
    into the picture: the demo's track is 0.11 m high near S01, which drew its truth 0.11 m below the road, 23 px
    under the base at 4 m. Instead each point stands on the road surface under it as the track gives it
    (`road_planes`: the rig's ground plane at the nearest fix, tilted by its pitch and roll), at its height above
    that road: `height_above_road_m` where known, else `height_m` minus that road, taken as 0 when within the
    track's vertical uncertainty (`ROAD_LEVEL_M`, or `VERTICAL_SIGMAS` track sigmas if more). The road and the
    car's own height then carry the same (slowly varying) GNSS error, which cancels. NaN heights (and no known
    height above the road) give 0, as `z_ground_m_at`."""
    lat = np.atleast_1d(np.asarray(lat_deg, dtype=np.float64))
    lon = np.atleast_1d(np.asarray(lon_deg, dtype=np.float64))
    h = np.broadcast_to(np.asarray(height_m, dtype=np.float64), lat.shape)
    har = np.full(lat.shape, np.nan) if height_above_road_m is None else \
        np.broadcast_to(np.asarray(height_above_road_m, dtype=np.float64), lat.shape)
    if not track.has_height or not lat.size:
        return np.where(np.isfinite(har), har, 0.0)
    pose = track.pose_at(np.atleast_1d(np.asarray(t_us, dtype=np.int64)), latency_ms)
    road = road_planes(rig, track, lat, lon).height_at(0.0, 0.0)  # the road surface under each point
    sigma = np.where(np.isfinite(pose.sigma_m), pose.sigma_m, 0.0)
    above = h - road
    above = np.where(np.abs(above) <= np.maximum(ROAD_LEVEL_M, VERTICAL_SIGMAS * sigma), 0.0, above)
    above = np.where(np.isfinite(har), har, above)
    z = road + above - rig_origin_height_m(rig, pose, True)
    return np.where(np.isfinite(z), z, 0.0)


def fuse_3d(rig, track, estimates: pd.DataFrame, method: str = DEFAULT_METHOD, fused: pd.DataFrame | None = None,
            latency_ms: float = 0.0, noise: Noise = DEFAULT_NOISE, road_sigma_m: float = ROAD_SIGMA_M,
            min_parallax_deg: float = MIN_PARALLAX_DEG, gnss_height_m: float | None = None,
            on_road_sigma_m: float | None = ON_ROAD_SIGMA_M, calibration=None, shared: bool = True) -> pd.DataFrame:
    """`locate.fuse`'s table (`fused`, computed when None) with the 3D estimate where `method` asks for it.

    `method`: `ground` (the ground-plane fusion), `3d` (the 3D point wherever the rays cross: two observations
    and more than DEGENERATE_PARALLAX_DEG), `auto` (3D from `min_parallax_deg` of parallax, unless the error
    model says the ground plane is more precise and the two agree). Adds FUSED_3D_COLUMNS and
    EXTENDED_3D_COLUMNS; rows on the 3D estimate get its position, covariance and chi-square (status `inconsistent`
    past the 99.9 % quantile of 2 n_obs - 2 dof). Paper-mode estimates stay on the ground plane (`3d` is refused for
    them). `latency_ms` and `noise` must be those `estimates` were made with.

    The uncertainty (`shared` True, the default; precise mode) treats the drive's calibration and latency as
    errors shared by all its clicks, and GNSS and heading as shared by the clicks of one object
    (`geoloc.calibration`): `calibration` the drive's `Calibration` (its `apply`-ed rig is `rig`), or None for the
    prior of `noise` (uncalibrated). `shared` False: every click's errors independent (the old model).
    """
    if method not in METHODS:
        raise InputError(f"unknown method {method!r} (use one of {', '.join(METHODS)})", where="method")
    need = [c for c in ("object_id", "camera", "t_us", "u", "v", "status") if c not in estimates.columns]
    if need:
        raise InputError(f"estimates lack column(s) {', '.join(need)}", "estimates")
    paper = "mode" in estimates.columns and bool((estimates["mode"] == "paper").any())
    if paper and method == "3d":
        raise InputError("the 3D method needs precise-mode estimates (paper mode is the paper's ground plane)",
                         where="method")
    cal, shared_err = None, None
    if shared and not paper and len(estimates):
        from geoloc.calibration import Calibration, shared_errors

        cams = sorted(set(estimates["camera"].astype(str)))
        cal = Calibration.prior(rig, latency_ms, noise, cams) if calibration is None else \
            calibration.for_cameras(sorted(set(cams) | set(calibration.cameras)), noise)
        shared_err = shared_errors(rig, track, estimates, cal, noise, latency_ms)
        fused = fuse(estimates, shared=shared_err)
    fused = fuse(estimates) if fused is None else fused
    if method == "ground" or paper:
        return _ground_table(rig, track, fused, "paper mode: ground plane" if paper else "ground plane asked for")
    out = _ground_table(rig, track, fused, "")
    rows, code = _observation_rows(estimates, fused)
    tri = triangulate(rig, track, code, rows["camera"].astype(str).to_numpy(), rows["t_us"].to_numpy(np.int64),
                      rows[["u", "v"]].to_numpy(float), out["lat"].to_numpy(float), out["lon"].to_numpy(float),
                      latency_ms, noise, road_sigma_m, gnss_height_m, on_road_sigma_m, calibration=cal)
    out["parallax_deg"] = tri.parallax_deg
    diff = None
    if shared_err is not None and tri.shared_jac is not None:
        diff = _difference_cov(tri, fused, shared_err, estimates.index.get_indexer(rows.index), code)
    out["ground_3d_sigmas"] = _disagreement_sigmas(tri, out["lat"].to_numpy(float), out["lon"].to_numpy(float),
                                                   diff)
    out["ground_3d_flag"] = out["ground_3d_sigmas"].to_numpy() > DISAGREE_SIGMAS
    use, note = _choose(method, tri, out["n_obs"].fillna(0).to_numpy(int), min_parallax_deg,
                        out["sigma_m"].to_numpy(float), out["ground_3d_flag"].to_numpy(),
                        out["ground_3d_sigmas"].to_numpy(float))
    out["note"] = note
    if use.any():
        _put_3d(out, tri, use)
    return out


def _put_3d(out: pd.DataFrame, tri: Triangulated, use) -> None:
    """Overwrite the rows `use` of `out` with the 3D estimate."""
    c = tri.cov_enu_m2[use]
    lat, lon = tri.lat_deg[use], tri.lon_deg[use]
    e33, n33 = geodesy.utm33_from_latlon(lat, lon)
    major, minor, az = ellipse_axes(c[:, 0, 0], c[:, 0, 1], c[:, 1, 1])
    dof = 2 * tri.n_obs[use] - 2
    limit = chi2_dist.ppf(0.999, np.maximum(dof, 1))
    values = {"lat": lat, "lon": lon, "e_utm33": e33, "n_utm33": n33, "sigma_m": tri.sigma_m[use],
              "n_obs": tri.n_obs[use], "status": np.where(tri.chi2[use] > limit, "inconsistent", "ok"),
              "chi2": tri.chi2[use], "sigma_major_m": major, "sigma_minor_m": minor, "ellipse_azimuth_deg": az,
              "cov_ee": c[:, 0, 0], "cov_en": c[:, 0, 1], "cov_nn": c[:, 1, 1], "height_m": tri.height_m[use],
              "height_above_road_m": tri.height_above_road_m[use], "method": "3d",
              "sigma_height_m": tri.sigma_height_m[use], "sigma_calibration_m": tri.sigma_calibration_m[use]}
    idx = out.index[use]
    for k, v in values.items():
        if k in out.columns:
            out.loc[idx, k] = v
