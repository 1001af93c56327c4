"""A drive's calibration, with its uncertainty: the one datum for locating, fusing, reporting and campaigns.

    cal = Calibration.prior(rig, latency_ms=100.0)             # uncalibrated: the assumed uncertainty (Noise)
    cal = read_calibration("out/calibration.json")             # what `geoloc calibrate` fitted
    rig2 = cal.apply(rig)                                      # the corrected rig (rig.json of the fit, in memory)
    shared = shared_errors(rig2, track, estimates, cal)        # errors shared by all clicks: `locate.fuse(shared=)`

Conventions (stated once here; `geoloc.calibrate` fits them, tests/test_calibrate.py checks them):
- Per camera four parameters, the DriveWorks rig corrections that `geoloc.rig` already reads:
  `roll_deg, pitch_deg, yaw_deg` = `correction_sensor_R_FLU {"roll-pitch-yaw"}`, so R_cam2rig = R(nominal)
  R(correction) S: rotations about the camera's OWN axes in FLU (x = the optical axis: roll; y = the camera's left:
  pitch, positive tilts the camera down; z = the camera's up: yaw, positive turns it left); `height_m` = the z of
  `correction_rig_T` (positive raises the camera). One `latency_ms` per drive, added to frame times before the pose
  lookup, as everywhere in geoloc.
- `values` are the corrections relative to the rig the calibration was fitted on (the "input rig"; zero for a
  prior); `cov` is their covariance in those units (deg, m, ms), over `names` (`CAMERA.roll_deg`, ...,
  `latency_ms`). A parameter that was not fitted (not asked for, or not observable from the drive) keeps its
  prior: value 0, the assumed sigma.
- The prior (no calibration, or parameters a fit could not determine) is `Noise`'s calibration terms:
  `cam_roll_deg, cam_pitch_deg, cam_yaw_deg, cam_height_m` per camera and `latency_ms` (1-sigma).

Errors shared by all clicks of a drive (the error model of fusion)
------------------------------------------------------------------
A camera's mounting error or a wrong latency moves every click of the drive by a similar amount: averaging clicks
does not reduce it. So the uncertainty of a fused estimate is first-order propagation of a few shared parameters
through the estimator, never independent noise (`geoloc.locate.fuse` with `shared=`, `geoloc.triangulate`):
- per drive: the calibration parameters above, with `cov` (the fit's covariance, or the prior);
- per click, correlated in time (RTK and INS errors wander over ~10 s, `geoloc.locate.GNSS_CORRELATION_S`, so
  the clicks of one object, a few seconds apart, share most of them): the GNSS antenna's east, north (the track's
  `sigma_m`) and up (GNSS_HEIGHT_FACTOR x that) and the vehicle heading (`Noise.heading_deg`);
- per click, independent: the click's pixel noise (`Noise.pixel_px`), nothing else.
A fitted camera yaw is the camera's yaw relative to the track's heading: it holds the drive's mean heading error,
so after such a fit only the heading's wander about its mean over the drive's clicks is an error
(`absorbed_pose_sources`; counting the whole heading error again would state the calibrated sigmas too large).
`shared_errors` gives, per click, d(east, north)/d(parameter) by central differences of `geoloc.locate.locate_arrays`
over +-1 sigma of each parameter (clipped to STEP_CAP: a secant over the range that matters), the parameters'
covariance, and each click's independent covariance.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd

from geoloc import geodesy
from geoloc.errors import InputError
from geoloc.locate import Noise, SharedErrors, locate_arrays
from geoloc.rig import S_RDF_TO_FLU, rotation_rpy_deg

CALIBRATION_FORMAT = "geoloc-calibration"
CAMERA_PARAMETERS = ("roll_deg", "pitch_deg", "yaw_deg", "height_m")
FIT_NAMES = {"roll": "roll_deg", "pitch": "pitch_deg", "yaw": "yaw_deg", "height": "height_m",
             "latency": "latency_ms"}  # what `--fit` says -> the parameter
LATENCY = "latency_ms"
#: the pose error sources, one sigma each, correlated in time (`geoloc.locate.GNSS_CORRELATION_S`)
POSE_SOURCES = ("gnss_e_m", "gnss_n_m", "gnss_u_m", "heading_deg")
GNSS_HEIGHT_FACTOR = 2.0  # GNSS height 1-sigma / horizontal 1-sigma (RTK), as in geoloc.triangulate
#: the latency's 1-sigma when nobody set one: GNSS receivers stamped by host time are 0-200 ms late
UNSET_LATENCY_SIGMA_MS = 100.0
#: the largest finite-difference step per unit (deg, m, ms): beyond it the secant is no better than the tangent
STEP_CAP = {"deg": 0.2, "m": 0.05, "ms": 50.0}
_MIN_STEP = {"deg": 1e-4, "m": 1e-4, "ms": 0.05}


def unit_of(name: str) -> str:
    return name.rsplit("_", 1)[-1]


def camera_parameter_names(cameras) -> list[str]:
    return [f"{c}.{p}" for c in cameras for p in CAMERA_PARAMETERS]


def prior_sigmas(noise: Noise) -> dict[str, float]:
    """The assumed 1-sigma of each kind of parameter when uncalibrated."""
    return {"roll_deg": noise.cam_roll_deg, "pitch_deg": noise.cam_pitch_deg, "yaw_deg": noise.cam_yaw_deg,
            "height_m": noise.cam_height_m, LATENCY: noise.latency_ms}


def rig_fingerprint(rig) -> str:
    """sha256 of a rig's parsed content (key order and formatting do not matter)."""
    raw = getattr(rig, "raw", None)
    text = json.dumps(raw if raw is not None else rig.describe(), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def turned_camera(cam, d_roll_deg: float = 0.0, d_pitch_deg: float = 0.0, d_yaw_deg: float = 0.0,
                  d_height_m: float = 0.0):
    """`cam` with a further correction about its own FLU axes, R' = R_cam2rig S^T R(d) S, raised by `d_height_m`
    (to first order the same as adding d to its `correction_sensor_R_FLU`; exact when that correction is 0)."""
    R = cam.R_cam2rig @ S_RDF_TO_FLU.T @ rotation_rpy_deg([d_roll_deg, d_pitch_deg, d_yaw_deg]) @ S_RDF_TO_FLU
    return replace(cam, R_cam2rig=R, t_rig_m=cam.t_rig_m + np.array([0.0, 0.0, d_height_m]))


def with_cameras(rig, cameras: dict):
    """A copy of `rig` with some cameras replaced ({name: RigCamera})."""
    return replace(rig, cameras={**rig.cameras, **cameras})


@dataclass(frozen=True)
class Calibration:
    """Corrections of `cameras` and a latency, relative to the input rig, with their covariance (see the module
    docstring). `kind` "prior" (nothing fitted) or "fitted"; `rig_in`/`rig_out` the fingerprints of the rig it
    was fitted on and of the corrected rig; `meta` the rest of calibration.json (residuals, statements)."""

    cameras: tuple[str, ...]
    values: np.ndarray
    cov: np.ndarray
    latency_ms: float
    kind: str = "prior"
    fitted: tuple[str, ...] = ()
    rig_in: str = ""
    rig_out: str = ""
    source: str = ""
    meta: dict = field(default_factory=dict)

    @property
    def names(self) -> list[str]:
        return camera_parameter_names(self.cameras) + [LATENCY]

    def index(self, name: str) -> int:
        return self.names.index(name)

    def value(self, name: str) -> float:
        return float(self.values[self.index(name)])

    def sigma(self, name: str) -> float:
        i = self.index(name)
        return float(np.sqrt(max(self.cov[i, i], 0.0)))

    @property
    def latency_sigma_ms(self) -> float:
        return self.sigma(LATENCY)

    @classmethod
    def prior(cls, rig, latency_ms: float = 0.0, noise: Noise | None = None, cameras=None) -> Calibration:
        """No calibration: corrections 0, the assumed uncertainty of `noise` (default: `Noise.for_rig(rig)`)."""
        noise = Noise.for_rig(rig) if noise is None else noise
        cams = tuple(rig.cameras if cameras is None else cameras)
        sig = prior_sigmas(noise)
        s = [sig[p] for _ in cams for p in CAMERA_PARAMETERS] + [sig[LATENCY]]
        return cls(cams, np.zeros(len(s)), np.diag(np.square(s)), float(latency_ms), "prior",
                   rig_in=rig_fingerprint(rig), rig_out=rig_fingerprint(rig))

    def for_cameras(self, cameras, noise: Noise | None = None) -> Calibration:
        """This calibration over `cameras`: a camera it does not know gets the prior of `noise`."""
        cams = tuple(dict.fromkeys(cameras))
        if cams == self.cameras:
            return self
        sig = prior_sigmas(noise or Noise())
        names = camera_parameter_names(cams) + [LATENCY]
        old = {n: i for i, n in enumerate(self.names)}
        k = len(names)
        vals, cov = np.zeros(k), np.zeros((k, k))
        for a, na in enumerate(names):
            if na in old:
                vals[a] = self.values[old[na]]
                for b, nb in enumerate(names):
                    if nb in old:
                        cov[a, b] = self.cov[old[na], old[nb]]
            else:
                cov[a, a] = sig[na.split(".", 1)[-1]] ** 2
        return replace(self, cameras=cams, values=vals, cov=cov)

    def noise(self, base: Noise | None = None) -> Noise:
        """`base` with its calibration terms replaced by this calibration's sigmas (the largest over the cameras):
        what the per-click weights of `locate`/`triangulate` should assume."""
        base = Noise() if base is None else base

        def worst(p, default):
            s = [self.sigma(f"{c}.{p}") for c in self.cameras]
            return float(max(s)) if s else default

        return replace(base, cam_roll_deg=worst("roll_deg", base.cam_roll_deg),
                       cam_pitch_deg=worst("pitch_deg", base.cam_pitch_deg),
                       cam_yaw_deg=worst("yaw_deg", base.cam_yaw_deg),
                       cam_height_m=worst("height_m", base.cam_height_m), latency_ms=self.latency_sigma_ms)

    def apply(self, rig):
        """The rig with these corrections: `rig` itself when it is the corrected rig already (`rig_out`), the
        corrected input rig when it is the input rig; InputError for any other rig."""
        fp = rig_fingerprint(rig)
        if self.kind == "prior" or fp == self.rig_out or not np.any(self.values[:-1]):
            return rig
        if self.rig_in and fp != self.rig_in:
            raise InputError("the calibration was fitted on another rig (its rig.json differs from this one)",
                             self.source or "calibration", "rig_sha256")
        from geoloc.rig import rig_from_dict

        return rig_from_dict(corrected_rig_dict(rig.raw, self), rig.source)

    def camera_table(self) -> dict:
        """Per camera: each correction and its sigma (deg, m), and which were fitted."""
        out = {}
        for c in self.cameras:
            d = {}
            for p in CAMERA_PARAMETERS:
                d[p] = self.value(f"{c}.{p}")
                d[p.replace("_deg", "_sigma_deg").replace("_m", "_sigma_m")] = self.sigma(f"{c}.{p}")
            d["fitted"] = [p for p in CAMERA_PARAMETERS if f"{c}.{p}" in self.fitted]
            out[c] = d
        return out

    def label(self) -> str:
        """One line: what calibration this is (for reports and GeoJSON properties)."""
        if self.kind == "prior":
            n = Noise()
            s = {p: self.sigma(f"{self.cameras[0]}.{p}") if self.cameras else getattr(n, "cam_" + p)
                 for p in CAMERA_PARAMETERS}
            return (f"uncalibrated (rig as given, latency {self.latency_ms:g} +- {self.latency_sigma_ms:g} ms; "
                    f"assumed 1-sigma roll {s['roll_deg']:g}, pitch {s['pitch_deg']:g}, yaw {s['yaw_deg']:g} deg, "
                    f"height {s['height_m'] * 100:g} cm)")
        parts = []
        for c in self.cameras:
            fit = [p for p in CAMERA_PARAMETERS if f"{c}.{p}" in self.fitted]
            if fit:
                parts.append(c + " " + ", ".join(
                    f"{p.split('_')[0]} {self.value(f'{c}.{p}') * (100 if p == 'height_m' else 1):+.3f}"
                    f"+-{self.sigma(f'{c}.{p}') * (100 if p == 'height_m' else 1):.3f}"
                    f"{' cm' if p == 'height_m' else ' deg'}" for p in fit))
        lat = f"latency {self.latency_ms:.1f} +- {self.latency_sigma_ms:.1f} ms" + (
            "" if LATENCY in self.fitted else " (not fitted)")
        where = f" [{self.source}]" if self.source else ""
        return f"calibrated: {lat}; " + ("; ".join(parts) if parts else "no camera correction fitted") + where

    def summary(self) -> dict:
        """JSON-ready record of the calibration used (campaign.json, GeoJSON)."""
        return {"kind": self.kind, "source": self.source, "label": self.label(), "latency_ms": self.latency_ms,
                "latency_sigma_ms": self.latency_sigma_ms, "fitted": list(self.fitted),
                "cameras": self.camera_table(), "rig_sha256": self.rig_out}

    def to_dict(self) -> dict:
        d = {"format": CALIBRATION_FORMAT, "version": 1, "kind": self.kind, "latency_ms": self.latency_ms,
             "latency_sigma_ms": self.latency_sigma_ms, "latency_fitted": LATENCY in self.fitted,
             "cameras": self.camera_table(), "fitted": list(self.fitted),
             "covariance": {"parameters": self.names, "matrix": self.cov.tolist()},
             "values": dict(zip(self.names, self.values.tolist(), strict=True)),
             "rig_in_sha256": self.rig_in, "rig_sha256": self.rig_out}
        return {**d, **self.meta}

    @classmethod
    def from_dict(cls, d: dict, source: str = "calibration.json") -> Calibration:
        if not isinstance(d, dict) or d.get("format") != CALIBRATION_FORMAT:
            raise InputError(f"not a calibration file (no \"format\": \"{CALIBRATION_FORMAT}\")", source)
        try:
            names = list(d["covariance"]["parameters"])
            cov = np.asarray(d["covariance"]["matrix"], dtype=float)
            vals = np.asarray([float(d["values"][n]) for n in names])
            latency = float(d["latency_ms"])
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"malformed calibration ({exc})", source) from None
        if names[-1:] != [LATENCY] or (len(names) - 1) % len(CAMERA_PARAMETERS) or cov.shape != (len(names),) * 2 \
                or not np.all(np.isfinite(cov)) or not np.all(np.isfinite(vals)) or not np.isfinite(latency):
            raise InputError("malformed calibration covariance or values", source, "covariance")
        cams = tuple(dict.fromkeys(n.split(".", 1)[0] for n in names[:-1]))
        if camera_parameter_names(cams) + [LATENCY] != names:
            raise InputError("parameters are not in the order CAMERA.roll_deg, pitch_deg, yaw_deg, height_m, ...,"
                             " latency_ms", source, "covariance.parameters")
        known = {"format", "version", "kind", "latency_ms", "latency_sigma_ms", "latency_fitted", "cameras",
                 "fitted", "covariance", "values", "rig_in_sha256", "rig_sha256"}
        return cls(cams, vals, cov, latency, str(d.get("kind", "fitted")), tuple(d.get("fitted", ())),
                   str(d.get("rig_in_sha256", "")), str(d.get("rig_sha256", "")), source,
                   {k: v for k, v in d.items() if k not in known})


def read_calibration(path) -> Calibration:
    """A calibration.json back (InputError naming the file for anything missing or malformed)."""
    p = Path(path)
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("no such calibration file", str(p)) from None
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise InputError(f"not readable JSON ({exc})", str(p)) from None
    return Calibration.from_dict(d, str(p))


def calibration_beside(rig_path) -> Calibration | None:
    """The calibration.json written beside a rig.json by `geoloc calibrate` for exactly that rig, or None."""
    p = Path(rig_path).with_name("calibration.json")
    if not p.is_file():
        return None
    from geoloc.rig import load_rig

    cal = read_calibration(p)
    return cal if cal.rig_out and cal.rig_out == rig_fingerprint(load_rig(rig_path)) else None


def correction_line(cal: Calibration, camera: str) -> str:
    """`CAMERA: roll=+0.0123+-0.0329deg ... height=+0.44+-0.45cm`: the fitted corrections of one camera with their
    sigmas, as the calibration commands print them ("" when none of its parameters was fitted)."""
    txt = []
    for p in CAMERA_PARAMETERS:
        if f"{camera}.{p}" not in cal.fitted:
            continue
        v, s = cal.value(f"{camera}.{p}"), cal.sigma(f"{camera}.{p}")
        word = p.split("_")[0]
        txt.append(f"{word}={v * 100:+.2f}+-{s * 100:.2f}cm" if p == "height_m" else f"{word}={v:+.4f}+-{s:.4f}deg")
    return f"{camera}: " + " ".join(txt) if txt else ""


def corrected_rig_dict(raw: dict, cal: Calibration) -> dict:
    """The rig.json dict with the corrections of `cal` added to its cameras' `correction_sensor_R_FLU` and
    `correction_rig_T` (created where absent); nothing else changes."""
    out = json.loads(json.dumps(raw))
    for sensor in out.get("rig", {}).get("sensors", []):
        name = sensor.get("name")
        if name not in cal.cameras:
            continue
        d = np.array([cal.value(f"{name}.{p}") for p in CAMERA_PARAMETERS])
        if not np.any(d):
            continue
        corr = sensor.get("correction_sensor_R_FLU") or {}
        rpy = np.asarray(corr.get("roll-pitch-yaw", [0.0, 0.0, 0.0]), dtype=float) + d[:3]
        sensor["correction_sensor_R_FLU"] = {**corr, "roll-pitch-yaw": [round(float(x), 9) for x in rpy]}
        t = np.asarray(sensor.get("correction_rig_T") or [0.0, 0.0, 0.0], dtype=float)
        t[2] += d[3]
        sensor["correction_rig_T"] = [round(float(x), 9) for x in t]
    return out


# --------------------------------------------------------------------------------------- the shared errors


def difference_step(name: str, sigma: float) -> float:
    """The central-difference step for parameter `name`: its 1-sigma, clipped to [_MIN_STEP, STEP_CAP] of its
    unit (the secant over the range that matters, never a step lost in rounding)."""
    u = unit_of(name)
    return float(np.clip(sigma, _MIN_STEP[u], STEP_CAP[u]))


def perturbed(rig, name: str, delta: float):
    """(rig, latency offset ms) with parameter `name` moved by `delta` (deg, m or ms)."""
    if name == LATENCY:
        return rig, delta
    cam_name, p = name.split(".", 1)
    kw = {"roll_deg": "d_roll_deg", "pitch_deg": "d_pitch_deg", "yaw_deg": "d_yaw_deg", "height_m": "d_height_m"}
    return with_cameras(rig, {cam_name: turned_camera(rig.cameras[cam_name], **{kw[p]: delta})}), 0.0


def click_jacobians(rig, track, cams, t_us, uv, latency_ms: float, cal: Calibration, mode: str = "precise",
                    ok=None) -> np.ndarray:
    """(N, 2, K) d(east, north)/d(parameter) in metres per unit of each of `cal.names`, for N clicks (0 for a
    camera the calibration does not list and where a click has no position)."""
    cams = np.asarray(cams).astype(str)
    n = len(cams)
    jac = np.zeros((n, 2, len(cal.names)))
    ok = np.ones(n, dtype=bool) if ok is None else np.asarray(ok, dtype=bool)
    for k, name in enumerate(cal.names):
        sel = ok & ((cams == name.split(".", 1)[0]) if name != LATENCY else True)
        if not sel.any() or cal.cov[k, k] <= 0:
            continue
        h = difference_step(name, np.sqrt(cal.cov[k, k]))
        locs = []
        for sgn in (1.0, -1.0):
            r, dl = perturbed(rig, name, sgn * h)
            locs.append(locate_arrays(r, track, cams[sel], t_us[sel], uv[sel], mode, latency_ms + dl,
                                      noise=Noise.zero(), uncertainty=False))
        with np.errstate(invalid="ignore"):
            de, dn = geodesy.enu_from_latlon(locs[1].lat, locs[1].lon, locs[0].lat, locs[0].lon)
        good = np.isfinite(de) & np.isfinite(dn)
        idx = np.flatnonzero(sel)
        jac[idx[good], 0, k] = de[good] / (2 * h)
        jac[idx[good], 1, k] = dn[good] / (2 * h)
    return jac


def absorbed_pose_sources(cal: Calibration | None, cameras) -> tuple:
    """The pose error sources whose mean over the drive `cal` took in: the heading, when it fitted the yaw of every
    camera of `cameras` (a fitted yaw is the camera's yaw relative to the track's heading, so it holds the drive's
    mean heading error, `geoloc.calibrate`); nothing for a prior (uncalibrated, or the true calibration)."""
    if cal is None or cal.kind == "prior":
        return ()
    cams = list(dict.fromkeys(str(c) for c in cameras))
    return ("heading_deg",) if cams and all(f"{c}.yaw_deg" in cal.fitted for c in cams) else ()


def shared_errors(rig, track, estimates: pd.DataFrame, cal: Calibration | None = None, noise: Noise | None = None,
                  latency_ms: float | None = None) -> SharedErrors:
    """The errors shared by the clicks of `estimates` (`geoloc.locate.locate` rows, precise mode, located with
    `rig` and `latency_ms`, default `cal.latency_ms`): per row the Jacobians of the drive's calibration parameters
    and of the pose error sources (GNSS east/north, heading), their covariance, and the row's independent (pixel)
    covariance. Rows that are not `ok` get zeros."""
    noise = Noise.for_rig(rig) if noise is None else noise
    cams = estimates["camera"].astype(str).to_numpy()
    cal = Calibration.prior(rig, 0.0 if latency_ms is None else latency_ms, noise, sorted(set(cams))) \
        if cal is None else cal.for_cameras(sorted(set(cams) | set(cal.cameras)), noise)
    latency_ms = cal.latency_ms if latency_ms is None else float(latency_ms)
    ok = (estimates["status"] == "ok").to_numpy()
    t_us = estimates["t_us"].to_numpy(np.int64)
    uv = estimates[["u", "v"]].to_numpy(float)
    jac_cal = click_jacobians(rig, track, cams, t_us, uv, latency_ms, cal, ok=ok)
    n = len(estimates)
    pose = track.pose_at(t_us, latency_ms)
    g = np.nan_to_num(pose.sigma_m if noise.gnss_m is None else np.full(n, noise.gnss_m))
    pix = locate_arrays(rig, track, cams, t_us, uv, "precise", latency_ms,
                        noise=Noise.zero(pixel_px=noise.pixel_px))
    east, north = np.nan_to_num(pix.east_m), np.nan_to_num(pix.north_m)  # offsets from the antenna
    h = np.radians(noise.heading_deg)
    pose_jac = np.zeros((n, 2, len(POSE_SOURCES)))
    pose_jac[:, 0, 0] = g
    pose_jac[:, 1, 1] = g  # gnss_u: the ground plane is the rig's, the GNSS height does not enter
    pose_jac[:, 0, 3] = h * north  # heading is clockwise: d(e, n)/d(psi) = (n, -e)
    pose_jac[:, 1, 3] = -h * east
    pose_jac[~ok] = 0.0
    indep = np.nan_to_num(np.column_stack([pix.cov_ee, pix.cov_en, pix.cov_nn]))
    # a fitted yaw took in the drive's mean heading error: of the heading, only its wander about that mean remains
    absorbed = absorbed_pose_sources(cal, cams[ok])
    return SharedErrors(jac_cal, cal.cov, indep, tuple(cal.names), pose_jac, t_us * 1e-6, POSE_SOURCES,
                        absorbed=absorbed, reference_t_s=t_us[ok] * 1e-6)
