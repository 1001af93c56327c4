"""Calibrate one camera from known geometry in ONE image: a vanishing point of the road, known ground lengths.

    geometry = read_geometry("geometry.csv")                     # or check_geometry(DataFrame)
    result = calibrate_geometry(rig, geometry, camera="vegbilder")
    write_calibration(result.calibration, rig, "out/")          # out/rig.json + out/calibration.json
    # then: geoloc locate --rig out/rig.json ...   (or the recording with that rig.json)

Where a recording has no control points (the road authority's road images, Vegbilder, are single images with a
ground calibration of their own, geoloc.vegbilder), the road itself is the control: lane lines run parallel to the
road, a lane is about 3.5 m wide, the Norwegian warning line's dashes are 9 m with 3 m gaps. This is the
single-camera, single-image calibration from vanishing points and known lengths of photogrammetry (and of the
closest peer's horizon / landmark fit of a static camera), written for the rig conventions of `geoloc.calibration`.

Conventions (those of `geoloc.calibration`)
-------------------------------------------
The corrections `roll_deg, pitch_deg, yaw_deg, height_m` of one camera are DriveWorks `correction_sensor_R_FLU`
{"roll-pitch-yaw"} (added to the one the rig already has: R_cam2rig = R(nominal) R(correction_in + d) S, exactly as
the written rig.json holds them) and the z of `correction_rig_T`: pitch positive tilts the camera down, yaw
positive turns it left, height positive raises it. Pixels are DriveWorks pixels of the camera's full image (u right,
v down, as clicks everywhere in geoloc).

The model
---------
The image shows the road, and the fit takes the road as the rig's frame: its surface is the rig's ground plane
(z = 0, flat between the car and the marks) and its direction is the rig's x axis (the car drives along its lane).
So the corrections it fits are the camera's attitude and height RELATIVE TO THE ROAD IN THE IMAGE: a car at an
angle to its lane reads that angle as camera yaw, and a change of grade or crossfall between the car and the marks
reads as pitch or roll. The measurements (GEOMETRY.csv rows, `check_geometry`):
- `vanishing`: the vanishing point of lines parallel to the road (lane lines, edge lines): given directly as
  (u1, v1), or as two image segments (u1, v1)-(u2, v2) and (u3, v3)-(u4, v4) along two such lines, whose
  intersection it is (through the camera model's rays, so a fisheye's curved image of a straight line is no
  error). Predicted: the projection of the rig's x direction (behind, for a camera looking back) through the
  corrected camera. Residual:
  the 2-vector given - predicted, whitened by the given point's covariance (click noise sigma_px on u1, v1; for
  two segments the intersection's covariance, first-order from sigma_px on each of the 8 coordinates: segments
  that are short or far from the vanishing point extrapolate far and weigh little). It fixes pitch and yaw; roll
  only as far as the point lies off the principal point (roll turns the image about it); never height (a
  direction has no scale).
- `length`: two pixels on the road surface (u1, v1), (u2, v2) and their true distance `length_m` with its
  1-sigma `sigma_m` (default DEFAULT_LENGTH_SIGMA_M: a "3.5 m" lane or a painted dash is not known exactly).
  Predicted: the distance between the two pixels' ground points (`geoloc.ground.ground_point`) with the corrected
  camera. Residual: (predicted - length_m) / sqrt(sigma_m^2 + (d length / d pixels)^2 sigma_px^2), the click noise
  of the four coordinates propagated at the fit's solution. A length along the road scales with height and with
  the depression of its rays (pitch and height jointly: two along-road lengths at different distances separate
  them, a vanishing point fixes pitch); a length across the road mostly with height.
- a prior on each fitted correction, centred on the input rig, of the rig's declared uncertainty
  (`Noise.for_rig`: rig.json `geoloc.noise`, the Vegbilder import declares 0.75 deg pitch and 0.65 deg yaw;
  FIT_PRIOR where that is 0), so a parameter the measurements cannot see stays at about its assumption.
Solver: `scipy.optimize.least_squares` over the corrections scaled by their prior sigmas, twice (the click noise of
each length re-propagated at the first solution). Covariance: (J^T J)^-1 of the whitened residuals (with the
prior), from central differences at the solution, scaled by chi^2 / dof of the measurements when that exceeds 1
(measurements that disagree with each other widen the sigmas). A parameter whose fitted 1-sigma exceeds
UNOBSERVABLE_FRACTION of its prior is NOT observable from what was given: it stays at about its assumption, and
the statement says so and why (height from a vanishing point alone; roll from one length; yaw from lengths alone).

Figures per measurement (`GeometryResult.table`, calibration.json "measurements"): the value the input rig reads
and the fitted rig reads (a length in metres; for a vanishing point the distance in px between the given and the
predicted point), and with two or more measurements the leave-one-out figure: fit without it, what that fit
predicts for it, and how many sigmas off (its own sigma and the prediction's): the honest figure.
Bad input raises `InputError` naming the file, the row and the column.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pandas as pd
from scipy.optimize import least_squares

from geoloc.calibration import (
    CAMERA_PARAMETERS,
    Calibration,
    corrected_rig_dict,
    correction_line,
    prior_sigmas,
    rig_fingerprint,
)
from geoloc.errors import InputError
from geoloc.locate import Noise

__all__ = ["DEFAULT_FIT", "DEFAULT_LENGTH_SIGMA_M", "GeometryResult", "calibrate_geometry", "check_geometry",
           "read_geometry", "vanishing_point"]

KINDS = ("vanishing", "length")
PIXEL_COLUMNS = ("u1", "v1", "u2", "v2", "u3", "v3", "u4", "v4")
NUMERIC_COLUMNS = PIXEL_COLUMNS + ("length_m", "sigma_m", "sigma_px")
DEFAULT_FIT = ("roll", "pitch", "yaw", "height")
FIT_WORDS = {"roll": "roll_deg", "pitch": "pitch_deg", "yaw": "yaw_deg", "height": "height_m"}
DEFAULT_LENGTH_SIGMA_M = 0.1
FIT_PRIOR = {"deg": 2.0, "m": 0.2}  # 1-sigma of the prior on a parameter the rig declares exact
UNOBSERVABLE_FRACTION = 0.5
ALONG_DEG = 30.0  # a length within this of the road direction is "along the road"; beyond 90 - it, "across"
PARALLEL_TOLERANCE = 1e-9  # |sin| of the angle between two segments below which they have no intersection
_STEP = {"deg": 1e-4, "m": 1e-5}  # central-difference steps of the covariance
_BAD_RESIDUAL = 1e3  # the whitened residual of a measurement the trial camera cannot see (above its horizon)
ROAD_DIRECTION_RIG = np.array([1.0, 0.0, 0.0])


def _unit(name: str) -> str:
    return name.rsplit("_", 1)[-1]


def parse_fit(text) -> tuple[str, ...]:
    """`--fit roll,pitch,yaw,height` -> the words (InputError for an unknown one, and for latency: one image says
    nothing about timing)."""
    from geoloc.calibrate import parse_fit as parse_words

    if text is None:
        return DEFAULT_FIT
    words = parse_words(text)
    if "latency" in words:
        raise InputError(f"latency is not fitted from one image: give a comma-separated subset of "
                         f"{','.join(DEFAULT_FIT)}", where="--fit")
    return words


# ------------------------------------------------------------------------------------------------ the input


def read_geometry(path) -> pd.DataFrame:
    """GEOMETRY.csv: columns `kind` (vanishing / length), `u1, v1` and, as the kind needs, `u2, v2, u3, v3, u4,
    v4`, `length_m`, optional `sigma_m`, `sigma_px`, `label` (see `check_geometry`)."""
    from geoloc.io import read_csv_checked

    df = read_csv_checked(path, required=["kind", "u1", "v1"], nonempty=["kind"],
                          optional_numeric=[c for c in NUMERIC_COLUMNS if c not in ("u1", "v1")] + ["u1", "v1"])
    return check_geometry(df, str(path))


def check_geometry(df: pd.DataFrame, source: str = "geometry", pixel_px: float | None = None) -> pd.DataFrame:
    """The measurements, checked: one row per measurement with `kind`, `row` (the spreadsheet row, header = 1),
    `label`, the eight pixel columns (NaN where not used), `length_m`, `sigma_m` (default DEFAULT_LENGTH_SIGMA_M
    for lengths), `sigma_px` (default `pixel_px`; None leaves it empty, for `calibrate_geometry` to fill
    from its click noise) and `segments` (a vanishing point given as two segments).
    InputError naming the row and column for an unknown kind, a missing or extra coordinate, a length or sigma
    that is not positive, two pixels that are one point, segments that are parallel or meet below themselves."""
    if df is None or len(df) == 0:
        raise InputError("no measurements: give at least one row (a vanishing point or a known length)", source)
    df = df.copy().reset_index(drop=True)
    for c in NUMERIC_COLUMNS:
        df[c] = pd.to_numeric(df[c], errors="coerce") if c in df.columns else np.nan
    df["kind"] = df["kind"].astype(str).str.strip().str.lower()
    df["label"] = df["label"].fillna("").astype(str).str.strip() if "label" in df.columns else ""
    df["row"] = np.arange(len(df)) + 2
    df["segments"] = False
    for i, r in df.iterrows():
        where = f"row {r['row']}"
        if r["kind"] not in KINDS:
            raise InputError(f"kind {r['kind']!r} is not one of {', '.join(KINDS)}", source, where)
        have = {c: np.isfinite(r[c]) for c in PIXEL_COLUMNS}
        if r["kind"] == "vanishing":
            rest = [c for c in PIXEL_COLUMNS[2:] if have[c]]
            if rest and len(rest) < 6:
                miss = next(c for c in PIXEL_COLUMNS[2:] if not have[c])
                raise InputError(f"column {miss} is empty: a vanishing point is u1, v1 alone, or two segments "
                                 "u1, v1, u2, v2 and u3, v3, u4, v4", source, where)
            need = PIXEL_COLUMNS if rest else PIXEL_COLUMNS[:2]
            df.loc[i, "segments"] = bool(rest)
            if np.isfinite(r["length_m"]):
                raise InputError("a vanishing point has no length_m", source, where)
        else:
            need = PIXEL_COLUMNS[:4]
            extra = [c for c in PIXEL_COLUMNS[4:] if have[c]]
            if extra:
                raise InputError(f"column {extra[0]} is given: a length is two pixels u1, v1, u2, v2", source, where)
            if not np.isfinite(r["length_m"]):
                raise InputError("column length_m is empty: a length needs its true distance in metres", source,
                                 where)
            if not r["length_m"] > 0:
                raise InputError(f"length_m is {r['length_m']:g}: it must be positive", source, where)
            if np.isfinite(r["sigma_m"]) and not r["sigma_m"] > 0:
                raise InputError(f"sigma_m is {r['sigma_m']:g}: it must be positive", source, where)
            if not np.isfinite(r["sigma_m"]):
                df.loc[i, "sigma_m"] = DEFAULT_LENGTH_SIGMA_M
            if r["u1"] == r["u2"] and r["v1"] == r["v2"]:
                raise InputError("the two pixels are one point: a length needs two different pixels", source, where)
        miss = [c for c in need if not have[c]]
        if miss:
            raise InputError(f"column {miss[0]} is empty", source, where)
        if np.isfinite(r["sigma_px"]) and not r["sigma_px"] > 0:
            raise InputError(f"sigma_px is {r['sigma_px']:g}: it must be positive", source, where)
        if not np.isfinite(r["sigma_px"]) and pixel_px is not None:
            df.loc[i, "sigma_px"] = float(pixel_px)
        if df.loc[i, "segments"]:
            p = np.array([r[c] for c in PIXEL_COLUMNS], float).reshape(1, 4, 2)
            if np.all(p[0, 0] == p[0, 1]) or np.all(p[0, 2] == p[0, 3]):
                raise InputError("a segment's two pixels are one point", source, where)
            vp, _ = vanishing_point(p, 1.0)
            if not np.all(np.isfinite(vp)):
                raise InputError("the two segments are parallel in the image: they have no vanishing point",
                                 source, where)
            if vp[0, 1] >= p[0, :, 1].min():
                raise InputError(f"the two segments meet at v = {vp[0, 1]:.0f}, not above them: they are not two "
                                 "lines along the road seen ahead", source, where)
    return df[["row", "kind", "label", *PIXEL_COLUMNS, "length_m", "sigma_m", "sigma_px", "segments"]]


def _intersections(p: np.ndarray) -> np.ndarray:
    """(N, 2) intersections of the lines p[:, 0]-p[:, 1] and p[:, 2]-p[:, 3] of (N, 4, 2) pixels (NaN: parallel)."""
    h = np.concatenate([p, np.ones(p.shape[:2] + (1,))], axis=2)
    x = np.cross(np.cross(h[:, 0], h[:, 1]), np.cross(h[:, 2], h[:, 3]))
    d1, d2 = p[:, 1] - p[:, 0], p[:, 3] - p[:, 2]
    sin = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / (np.linalg.norm(d1, axis=1) * np.linalg.norm(d2, axis=1))
    with np.errstate(divide="ignore", invalid="ignore"):
        out = x[:, :2] / x[:, 2:3]
    out[~(sin > PARALLEL_TOLERANCE)] = np.nan
    return out


def _ray_intersections(p: np.ndarray, model) -> np.ndarray:
    """(N, 2) the vanishing points of the lines through p[:, 0], p[:, 1] and p[:, 2], p[:, 3] ((N, 4, 2) pixels)
    in a camera `model`: a straight line in the world is a plane of rays through the camera centre (normal
    r1 x r2), whatever the lens does to its image; two parallel lines' planes meet in their direction, whose
    image (in front of the camera) is the vanishing point."""
    rays, _ = model.unproject(p.reshape(-1, 2))
    r = rays.reshape(-1, 4, 3)
    d = np.cross(np.cross(r[:, 0], r[:, 1]), np.cross(r[:, 2], r[:, 3]))
    d = d * np.where(d[:, 2:3] < 0, -1.0, 1.0)
    uv, status = model.project(d / np.linalg.norm(d, axis=1, keepdims=True))
    return np.where(status[:, None] == 0, uv, np.nan)


def vanishing_point(segments_px, sigma_px, model=None) -> tuple[np.ndarray, np.ndarray]:
    """The vanishing point of two lines per row, each given by two of its pixels ((N, 4, 2)), and its (N, 2, 2)
    covariance from `sigma_px` (scalar or (N,)) of click noise on each of the 8 coordinates (first order, by
    central differences; 1e-3 px steps). Without `model` the intersection of the two image segments (a pinhole:
    straight lines stay straight); with a camera model, through its rays (`_ray_intersections`: exact for a
    fisheye too, where the image of a straight line is curved)."""
    p = np.asarray(segments_px, float).reshape(-1, 4, 2)
    n = len(p)

    def f(q):
        return _intersections(q) if model is None else _ray_intersections(q, model)

    vp = f(p)
    jac = np.zeros((n, 2, 8))
    h = 1e-3
    for k in range(8):
        dp = np.zeros((4, 2))
        dp.flat[k] = h
        jac[:, :, k] = (f(p + dp) - f(p - dp)) / (2 * h)
    s2 = np.broadcast_to(np.asarray(sigma_px, float) ** 2, (n,))
    return vp, s2[:, None, None] * (jac @ jac.transpose(0, 2, 1))


# ------------------------------------------------------------------------------------------------ the model


@dataclass(frozen=True)
class _Camera:
    """One camera of the input rig and the rig.json extrinsics its correction applies to."""

    cam: object
    basis: object  # geoloc.calibrate.CameraBasis

    @classmethod
    def of(cls, rig, name: str) -> _Camera:
        from geoloc.calibrate import camera_basis

        return cls(rig.cameras[name], camera_basis(rig, name))

    def corrected(self, d: np.ndarray):
        """The camera with corrections d = (roll, pitch, yaw, height) on top of its own, as rig.json will hold it."""
        from geoloc.calibrate import corrected_camera

        return corrected_camera(self.cam, self.basis, d)


def _pixels(geo: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) the rows' (u1, v1, u2, v2) and (N,) which rows are lengths: what `_predict` reads."""
    return geo[["u1", "v1", "u2", "v2"]].to_numpy(float), (geo["kind"] == "length").to_numpy()


def _predict(camera: _Camera, d: np.ndarray, pix: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """What the camera with corrections d reads: (the vanishing point of the road direction (2,), the ground
    distance of each row's two pixels (N,), NaN for vanishing rows and for pixels off the ground); `pix` is
    `_pixels(rows)`."""
    from geoloc.ground import ground_point

    uv, is_len = pix
    cam = camera.corrected(d)
    # lines along the road meet at the image of the road's direction ahead, or behind for a camera looking back
    ahead = 1.0 if camera.cam.axis_rig[0] >= 0 else -1.0
    ray_cam = cam.R_cam2rig.T @ (ahead * ROAD_DIRECTION_RIG)
    vp, status = cam.model.project(ray_cam[None, :])
    vp = np.where(status[:, None] == 0, vp, np.nan)[0]
    lengths = np.full(len(uv), np.nan)
    if is_len.any():
        pts, _ = ground_point(cam, uv[is_len].reshape(-1, 2), check_car_mask=False)
        pts = pts.reshape(-1, 2, 3)
        lengths[is_len] = np.linalg.norm(pts[:, 0, :2] - pts[:, 1, :2], axis=1)
    return vp, lengths


def _length_pixel_gradient(camera: _Camera, d: np.ndarray, pix) -> np.ndarray:
    """(N, 4) d length / d (u1, v1, u2, v2) per row (zero for vanishing rows), central differences of 0.01 px."""
    uv, is_len = pix
    grad = np.zeros((len(uv), 4))
    h = 0.01
    for k in range(4):
        e = np.zeros(4)
        e[k] = h
        grad[:, k] = (_predict(camera, d, (uv + e, is_len))[1] - _predict(camera, d, (uv - e, is_len))[1]) / (2 * h)
    return np.nan_to_num(grad)


class _Problem:
    """The whitened residuals of one fit: the measurements `rows` of `geo`, the corrections `params`."""

    def __init__(self, camera: _Camera, geo: pd.DataFrame, params: list[str], prior_sigma: np.ndarray,
                 rows: np.ndarray | None = None):
        self.camera = camera
        self.geo = geo if rows is None else geo.iloc[rows].reset_index(drop=True)
        self.pix = _pixels(self.geo)
        self.params = params
        self.index = [CAMERA_PARAMETERS.index(p) for p in params]
        self.prior_sigma = prior_sigma
        self.is_vp = (self.geo["kind"] == "vanishing").to_numpy()
        self.vp_obs, self.vp_cov = _given_vanishing_points(self.geo, camera.cam.model)
        self.vp_white = np.array([np.linalg.inv(np.linalg.cholesky(c)) for c in self.vp_cov]).reshape(-1, 2, 2)
        self.len_sigma = np.ones(len(self.geo))
        self.set_length_sigmas(np.zeros(len(params)))

    def d_of(self, theta: np.ndarray) -> np.ndarray:
        d = np.zeros(4)
        d[self.index] = theta
        return d

    def set_length_sigmas(self, theta: np.ndarray) -> None:
        g = _length_pixel_gradient(self.camera, self.d_of(theta), self.pix)
        s_px = self.geo["sigma_px"].to_numpy(float)
        s_m = np.nan_to_num(self.geo["sigma_m"].to_numpy(float))
        self.len_sigma = np.sqrt(s_m ** 2 + (s_px * np.linalg.norm(g, axis=1)) ** 2)

    def measurement_residuals(self, theta: np.ndarray) -> np.ndarray:
        vp, lengths = _predict(self.camera, self.d_of(theta), self.pix)
        r_vp = np.einsum("kij,kj->ki", self.vp_white, self.vp_obs - vp[None, :]).ravel()
        is_len = ~self.is_vp
        r_len = (lengths[is_len] - self.geo["length_m"].to_numpy(float)[is_len]) / self.len_sigma[is_len]
        r = np.concatenate([r_vp, r_len])
        return np.where(np.isfinite(r), r, _BAD_RESIDUAL)

    def residuals(self, x: np.ndarray) -> np.ndarray:
        return np.concatenate([self.measurement_residuals(x * self.prior_sigma), x])

    def solve(self, theta0: np.ndarray | None = None) -> np.ndarray:
        theta = np.zeros(len(self.params)) if theta0 is None else np.asarray(theta0, float)
        for _ in range(2):  # the click noise of each length re-propagated at the first solution
            fit = least_squares(self.residuals, theta / self.prior_sigma, xtol=1e-14, ftol=1e-14, gtol=1e-14,
                                max_nfev=2000)
            theta = fit.x * self.prior_sigma
            self.set_length_sigmas(theta)
        return theta

    def jacobian(self, theta: np.ndarray) -> np.ndarray:
        """d(measurement residuals)/d(theta), central differences."""
        cols = []
        for k, name in enumerate(self.params):
            h = _STEP[_unit(name)]
            e = np.zeros(len(theta))
            e[k] = h
            cols.append((self.measurement_residuals(theta + e) - self.measurement_residuals(theta - e)) / (2 * h))
        return np.column_stack(cols) if cols else np.zeros((0, 0))

    def covariance(self, theta: np.ndarray) -> tuple[np.ndarray, float, int]:
        """(the corrections' covariance, chi^2 of the measurements, its degrees of freedom)."""
        J = self.jacobian(theta)
        info = J.T @ J + np.diag(1.0 / self.prior_sigma ** 2)
        cov = np.linalg.inv(info)
        r = self.measurement_residuals(theta)
        chi2 = float(r @ r)
        observable = np.sqrt(np.diag(cov)) <= UNOBSERVABLE_FRACTION * self.prior_sigma
        dof = len(r) - int(observable.sum())
        return cov, chi2, dof


def _given_vanishing_points(geo: pd.DataFrame, model) -> tuple[np.ndarray, np.ndarray]:
    """(K, 2) the given vanishing points of the `vanishing` rows, (K, 2, 2) their covariance."""
    vps = geo[geo["kind"] == "vanishing"]
    if len(vps) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2, 2))
    s = vps["sigma_px"].to_numpy(float)
    seg = vps["segments"].to_numpy(bool)
    p = vps[list(PIXEL_COLUMNS)].to_numpy(float).reshape(-1, 4, 2)
    obs = p[:, 0].copy()
    cov = (s ** 2)[:, None, None] * np.eye(2)[None]
    if seg.any():
        obs[seg], cov[seg] = vanishing_point(p[seg], s[seg], model)
    return obs, cov


# ------------------------------------------------------------------------------------------------ the result


@dataclass
class GeometryResult:
    """What `calibrate_geometry` found: the calibration and the figures behind it (also in `calibration.meta`)."""

    calibration: Calibration
    table: pd.DataFrame  # per measurement: row, kind, label, direction, given, sigma, before, after, loo, ...
    unobservable: list  # [{parameter, sigma, assumed, reason}]
    statement: str

    @property
    def lines(self) -> list[str]:
        """One line per fitted camera (what the CLI prints; the format of `geoloc calibrate`)."""
        cal = self.calibration
        return [line for c in cal.cameras if (line := correction_line(cal, c))]


def _direction(camera: _Camera, geo: pd.DataFrame) -> list[str]:
    """Per row: "along" / "across" / "oblique" the road (a length's ground segment with the input rig), "-"."""
    from geoloc.ground import ground_point

    out = []
    for _, r in geo.iterrows():
        if r["kind"] != "length":
            out.append("-")
            continue
        pts, _ = ground_point(camera.cam, np.array([[r["u1"], r["v1"]], [r["u2"], r["v2"]]]), check_car_mask=False)
        dx, dy = pts[1, :2] - pts[0, :2]
        ang = np.degrees(np.arctan2(abs(dy), abs(dx)))
        out.append("along" if ang <= ALONG_DEG else "across" if ang >= 90 - ALONG_DEG else "oblique")
    return out


def _check_on_ground(camera: _Camera, geo: pd.DataFrame, source: str) -> None:
    """Every length's pixels inside the image and on the road (below the input rig's horizon)."""
    from geoloc.ground import ground_point

    cam = camera.cam
    for _, r in geo.iterrows():
        pix = np.array([[r["u1"], r["v1"]], [r["u2"], r["v2"]]] if r["kind"] == "length" else [], float)
        if not len(pix):
            continue
        inside = cam.model.in_image(pix)
        pts, _ = ground_point(cam, pix, check_car_mask=False)
        for k in range(2):
            name = f"(u{k + 1}, v{k + 1}) = ({pix[k, 0]:g}, {pix[k, 1]:g})"
            if not inside[k]:
                raise InputError(f"pixel {name} is outside the image of camera {cam.name} "
                                 f"({cam.model.width} x {cam.model.height})", source, f"row {r['row']}")
            if not np.all(np.isfinite(pts[k])):
                raise InputError(f"pixel {name} is at or above the horizon of camera {cam.name}: not a point on "
                                 "the road", source, f"row {r['row']}")


def _reason(name: str, counts: dict, sigma: float, assumed: float) -> str:
    base = f"what was given determines it to +-{sigma:.3g}, hardly better than the assumed +-{assumed:.3g}"
    n_len = counts["along"] + counts["across"] + counts["oblique"]
    if name == "height_m":
        if n_len == 0:
            return base + ": a vanishing point fixes directions, not scale; give a known length (a lane width, a dash)"
        return base + (f": {n_len} length(s) with their sigma_m do not pin the scale better than that; give more "
                       "lengths, or ones known more exactly")
    if name == "roll_deg":
        return base + (": roll turns the image about its centre, which hardly moves a vanishing point near the "
                       "centre, and changes one length only to second order; it needs lengths across the road at "
                       "several distances, or to both sides")
    if name == "yaw_deg":
        if counts["vanishing"] == 0:
            return base + ": turning the camera moves the marks on a flat road, hardly their distances; give a " \
                          "vanishing point"
        return base
    if counts["vanishing"] == 0 and counts["along"] == 0:
        return base + ": it needs a vanishing point or a length along the road"
    return base


def _table(problem: _Problem, geo, theta, cov, direction, loo_fits) -> pd.DataFrame:
    camera = problem.camera
    d0, d1 = np.zeros(4), problem.d_of(theta)
    pix = _pixels(geo)
    vp0, len0 = _predict(camera, d0, pix)
    vp1, len1 = _predict(camera, d1, pix)
    vp_obs, vp_cov = _given_vanishing_points(geo, camera.cam.model)
    rows, k_vp = [], 0
    for i, r in geo.reset_index(drop=True).iterrows():
        rec = {"row": int(r["row"]), "kind": r["kind"], "label": r["label"], "direction": direction[i]}
        loo_theta = loo_fits.get(i)
        if r["kind"] == "vanishing":
            g = vp_obs[k_vp]
            rec.update(u=float(g[0]), v=float(g[1]), sigma=float(np.sqrt(np.trace(vp_cov[k_vp]) / 2)), unit="px",
                       given=np.nan, before=float(np.linalg.norm(vp0 - g)), after=float(np.linalg.norm(vp1 - g)))
            if loo_theta is not None:
                th, c = loo_theta
                vp_l, _ = _predict(camera, problem.d_of(th), pix)
                jac = _vp_jacobian(problem, th)
                cc = vp_cov[k_vp] + jac @ c @ jac.T
                dv = vp_l - g
                rec.update(loo=float(np.linalg.norm(dv)), loo_sigmas=float(np.sqrt(dv @ np.linalg.solve(cc, dv))))
            k_vp += 1
        else:
            s = float(problem.len_sigma[i]) if len(problem.len_sigma) > i else float(r["sigma_m"])
            rec.update(u=np.nan, v=np.nan, given=float(r["length_m"]), sigma=s, unit="m", before=float(len0[i]),
                       after=float(len1[i]))
            if loo_theta is not None:
                th, c = loo_theta
                one = _pixels(geo.iloc[[i]])
                g = _length_jacobian(problem, th, one)
                pred = float(_predict(camera, problem.d_of(th), one)[1][0])
                rec.update(loo=pred, loo_sigmas=float((pred - r["length_m"]) / np.sqrt(s ** 2 + g @ c @ g)))
        rows.append(rec)
    cols = ["row", "kind", "label", "direction", "u", "v", "given", "sigma", "unit", "before", "after", "loo",
            "loo_sigmas"]
    return pd.DataFrame(rows).reindex(columns=cols)


def _vp_jacobian(problem: _Problem, theta) -> np.ndarray:
    cols = []
    for k, name in enumerate(problem.params):
        e = np.zeros(len(theta))
        e[k] = _STEP[_unit(name)]
        none = (np.zeros((0, 4)), np.zeros(0, dtype=bool))
        a = _predict(problem.camera, problem.d_of(theta + e), none)[0]
        b = _predict(problem.camera, problem.d_of(theta - e), none)[0]
        cols.append((a - b) / (2 * e[k]))
    return np.column_stack(cols)


def _length_jacobian(problem: _Problem, theta, rows) -> np.ndarray:
    out = []
    for k, name in enumerate(problem.params):
        e = np.zeros(len(theta))
        e[k] = _STEP[_unit(name)]
        a = _predict(problem.camera, problem.d_of(theta + e), rows)[1][0]
        b = _predict(problem.camera, problem.d_of(theta - e), rows)[1][0]
        out.append((a - b) / (2 * e[k]))
    return np.array(out)


def calibrate_geometry(rig, geometry: pd.DataFrame, camera: str | None = None, fit=DEFAULT_FIT,
                       noise: Noise | None = None, latency_ms: float = 0.0, source: dict | None = None,
                       loo: bool = True) -> GeometryResult:
    """Fit one camera's corrections from known geometry in one image (see the module docstring). `geometry`:
    GEOMETRY.csv's rows (checked here again with `check_geometry`); `camera`: its name (default: the rig's only
    camera); `fit`: words of roll, pitch, yaw, height; `noise`: the click noise (`pixel_px`, where a row gives no
    `sigma_px`) and the priors (default `Noise.for_rig(rig)`); `latency_ms`: the drive's latency, kept as it is
    (one image says nothing about timing). InputError for an unknown camera, nothing given, a pixel off the road."""
    noise = Noise.for_rig(rig) if noise is None else noise
    source = dict(source or {})
    src = source.get("geometry", "geometry")
    if camera is None:
        if len(rig.cameras) != 1:
            raise InputError(f"the rig has {len(rig.cameras)} cameras ({', '.join(rig.cameras)}): name the one the "
                             "image is from", where="--camera")
        camera = next(iter(rig.cameras))
    name = rig.camera(camera).name
    words = parse_fit(",".join(fit) if not isinstance(fit, str) else fit)
    given = geometry.drop(columns=["segments"], errors="ignore")
    geo = check_geometry(given.drop(columns=["row"], errors="ignore"), src, noise.pixel_px)
    if "row" in given.columns:  # checked already (read_geometry): keep its spreadsheet rows for the messages
        geo["row"] = given["row"].to_numpy()
    cam = _Camera.of(rig, name)
    _check_on_ground(cam, geo, src)
    params = [p for p in CAMERA_PARAMETERS if p in {FIT_WORDS[w] for w in words}]
    assumed = prior_sigmas(noise)
    prior_sigma = np.array([assumed[p] if assumed[p] > 0 else FIT_PRIOR[_unit(p)] for p in params])
    problem = _Problem(cam, geo, params, prior_sigma)
    theta = problem.solve()
    cov, chi2, dof = problem.covariance(theta)
    scale2 = chi2 / dof if dof > 0 and chi2 > dof else 1.0
    cov = cov * scale2
    sig = np.sqrt(np.diag(cov))
    direction = _direction(cam, geo)
    counts = {"vanishing": int((geo["kind"] == "vanishing").sum()),
              **{k: direction.count(k) for k in ("along", "across", "oblique")}}
    unobs = [{"parameter": f"{name}.{p}", "sigma": float(sig[j]), "assumed": float(prior_sigma[j]),
              "reason": _reason(p, counts, float(sig[j]), float(prior_sigma[j]))}
             for j, p in enumerate(params) if not sig[j] <= UNOBSERVABLE_FRACTION * prior_sigma[j]]
    if params and len(unobs) == len(params):
        raise InputError("nothing of --fit " + ",".join(words) + " is observable from these measurements; "
                         + "; ".join(f"{u['parameter']}: {u['reason']}" for u in unobs), src)
    loo_fits = {}
    if loo and len(geo) >= 2:
        for i in range(len(geo)):
            keep = np.array([k for k in range(len(geo)) if k != i])
            pl = _Problem(cam, geo, params, prior_sigma, keep)
            th = pl.solve(theta)
            c, chi2_l, dof_l = pl.covariance(th)
            loo_fits[i] = (th, c * (chi2_l / dof_l if dof_l > 0 and chi2_l > dof_l else 1.0))
    table = _table(problem, geo, theta, cov, direction, loo_fits)
    # the calibration: the fitted corrections and their covariance, the prior for everything else
    cal = Calibration.prior(rig, latency_ms, noise, (name,))
    vals = np.zeros(len(cal.names))
    full = cal.cov.copy()
    fi = [cal.index(f"{name}.{p}") for p in params]
    vals[fi] = theta
    full[fi, :] = 0.0
    full[:, fi] = 0.0
    full[np.ix_(fi, fi)] = cov
    fitted = tuple(f"{name}.{p}" for p in params)
    cal = replace(cal, values=vals, cov=full, kind="fitted", fitted=fitted, rig_in=rig_fingerprint(rig))
    from geoloc.rig import rig_from_dict

    cal = replace(cal, rig_out=rig_fingerprint(rig_from_dict(corrected_rig_dict(rig.raw, cal), rig.source)))
    statement = _statement(name, params, unobs, counts, chi2, dof, scale2, theta, sig)
    from geoloc.io import json_safe, now_iso

    meta = {"created": now_iso(), "method": "known geometry in one image (geoloc calibrate-geometry)",
            "inputs": source, "statement": statement, "fit_asked": list(words), "cameras_fitted": [name],
            "unobservable": unobs, "n_measurements": int(len(geo)), "chi2": chi2, "dof": dof,
            "residual_scale": float(np.sqrt(scale2)), "measurements": table.to_dict("records")}
    cal = replace(cal, meta=json_safe(meta))
    return GeometryResult(cal, table, unobs, statement)


def _statement(name, params, unobs, counts, chi2, dof, scale2, theta, sig) -> str:
    given = [f"{counts['vanishing']} vanishing point(s)"] if counts["vanishing"] else []
    n_len = counts["along"] + counts["across"] + counts["oblique"]
    if n_len:
        given.append(f"{n_len} length(s) ({counts['along']} along the road, {counts['across']} across, "
                     f"{counts['oblique']} oblique)")
    bad = {u["parameter"] for u in unobs}
    fitted = [p for p in params if f"{name}.{p}" not in bad]
    parts = [f"Fitted camera {name} from known geometry in one image, " + " and ".join(given) + ": "
             + ", ".join(fitted) + "."]
    if unobs:
        parts.append("Not observable from what was given (it stays at about its assumption: near the input value, "
                     "with about the assumed sigma): " + "; ".join(f"{u['parameter']} ({u['reason']})"
                                                                  for u in unobs) + ".")
    parts.append("Pitch, yaw and roll are relative to the road in the image (its lines taken as the rig's x axis, "
                 "its surface as the rig's flat ground plane): a car at an angle to its lane reads that angle as "
                 "camera yaw, a change of grade between the car and the marks as pitch.")
    if dof > 0:
        parts.append(f"Measurement residuals after the fit: chi-square {chi2:.2f} for {dof} degree(s) of freedom; "
                     + (f"the covariance is scaled by {np.sqrt(scale2):.2f}." if scale2 > 1 else
                        "the covariance is not scaled."))
    else:
        parts.append("No redundancy (as many measurements as observable parameters): the sigmas are the "
                     "measurements' alone, nothing checks them.")
    return " ".join(parts)
