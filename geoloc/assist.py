"""Proposals from one click: where an object's base is in the other frames, found in the image.

After a click on a base in frame k, the current estimate of the object (ground plane, or a 3D point given as a
height above the ground) is projected through the camera model and pose into every frame of the camera where it is
in view and within `max_range_m`: the prediction `(u_pred, v_pred)` with a pixel covariance (the estimate's
horizontal covariance pushed through the projection's Jacobian, plus `TrackParams.floor_px` of model error per axis).
The image then refines it: pyramidal Lucas-Kanade (`cv2.calcOpticalFlowPyrLK`, grayscale) chained frame to frame
outward from the clicked frame in both directions, each step checked forward-backward. A step is kept as
`status = "proposed"` only when

- LK found the point (else `lost`),
- the LK window around it lies inside the image (`leaves_image`) and off the car mask (`car_mask`),
- the forward-backward error is at most `fb_max_px` (`fb_error`),
- it lies within `gate_sigma` (Mahalanobis) of the prediction (`far_from_prediction`).

After a rejected step the chain is re-seeded by normalised cross-correlation (`cv2.matchTemplate`,
`TM_CCOEFF_NORMED`) of the clicked patch, scaled by the range ratio, inside the prediction's gate; the next step is
tracked (and checked) from there. A chain stops where the object leaves the view or the range (one row with
`out_of_range`), after `max_lost` frames in a row without a point, at the half-way frame to another click of the
same camera, or after `max_frames`.

Cameras without a click that see the estimate within range get proposals too: in the frame nearest the click's
time, the clicked patch is warped into that camera's view (the local map of the pole and the ground across the
line of sight, through both cameras' models and poses), matched by NCC inside the prediction's gate and refined by
LK from the warped click; that point is checked like any step and, kept, seeds chains in that camera.

`score` is the normalised cross-correlation (clipped to 0..1) of the clicked patch (scaled) with the patch at the
proposal. Everything here is pure apart from reading frames through the recording; `cancel` (a callable) lets a
background thread stop early (the app calls `propose` off the click path).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import cv2
import numpy as np
import pandas as pd

from geoloc import geodesy
from geoloc import status as st
from geoloc.errors import InputError
from geoloc.ground import on_car_mask
from geoloc.project import world_to_pixel

__all__ = ["Estimate", "Prediction", "TrackParams", "PROPOSAL_COLUMNS", "STATUSES", "estimate_from_observations",
           "predict", "propose", "propose_all"]

PROPOSED = "proposed"
STATUSES = (PROPOSED, "fb_error", "leaves_image", "car_mask", "far_from_prediction", "out_of_range", "lost")
PROPOSAL_COLUMNS = ["object_id", "camera", "frame", "t_us", "u", "v", "u_pred", "v_pred", "score", "fb_err_px",
                    "pred_dist_sigma", "source", "status"]
_JAC_STEP_M = 0.05  # finite-difference step of the projection Jacobian
CROSS_TRIES = 5  # frames of a camera without a click tried for its first point (nearest the click's time first)
PREFETCH = 3  # frames decoded ahead of a chain, in a pool of DECODE_THREADS
DECODE_THREADS = 2
MAX_RANGE_M = 20.0  # proposals only where the estimate is this close to the camera (horizontal range)
# a click nearer than this sits at the bonnet's edge of a forward camera: the base leaves the image or goes under the
# car mask within a frame or two, and backwards it shrinks fast; chains from it mostly fail (the demo's S01 at 4 m)
CLOSE_RANGE_M = 6.0


@dataclass(frozen=True)
class Estimate:
    """An object's current position: lat/lon, its 2x2 ENU covariance (m^2) and its height above the ground
    (0 for a base on the road plane; a 3D estimator gives its own, with `sigma_z_m`)."""

    lat_deg: float
    lon_deg: float
    cov_ee: float
    cov_en: float
    cov_nn: float
    z_ground_m: float = 0.0
    sigma_z_m: float = 0.0


@dataclass(frozen=True)
class TrackParams:
    """Tracking and gating settings (pixels unless named otherwise)."""

    win_px: int = 21  # LK window side
    levels: int = 3  # LK pyramid levels above the base image
    fb_max_px: float = 1.0  # forward-backward error above this -> fb_error
    gate_sigma: float = 3.0  # Mahalanobis distance from the prediction above this -> far_from_prediction
    floor_px: float = 1.0  # model error (calibration, pose) added to the prediction per axis, 1 sigma
    patch_px: int = 31  # side of the clicked patch used for NCC re-seeding and the score
    ncc_min: float = 0.5  # NCC peak below this does not re-seed
    max_search_px: float = 120.0  # half-size cap of the NCC search window
    max_lost: int = 5  # consecutive frames without a point before the chain stops
    max_frames: int = 300  # frames per direction at most
    anchor: bool = True  # refine each chained point by LK from the clicked frame warped to the frame's geometry


# ------------------------------------------------------------------------------------------------ prediction


def estimate_from_observations(rig, track, observations: pd.DataFrame, latency_ms: float = 0.0,
                               mode: str = "precise") -> Estimate:
    """The fused ground-plane estimate of one object's observations (`camera, t_us, u, v`), as an Estimate."""
    from geoloc.locate import fuse, locate

    obs = observations.assign(object_id="_")
    fused = fuse(locate(rig, track, obs, mode=mode, latency_ms=latency_ms))
    row = fused.iloc[0]
    if row["status"] == "no_observations" or not np.isfinite(row["lat"]):
        raise InputError("no observation of the object has a ground position (all off the image, above the "
                         "horizon, on the car mask or without a pose)", "observations")
    return Estimate(float(row["lat"]), float(row["lon"]), float(row["cov_ee"]), float(row["cov_en"]),
                    float(row["cov_nn"]))


@dataclass(frozen=True)
class Prediction:
    """The estimate seen from every frame time of one camera (N frames)."""

    uv_px: np.ndarray  # (N, 2) predicted pixel
    cov_px: np.ndarray  # (N, 2, 2) its covariance, px^2
    jac_px_per_m: np.ndarray  # (N, 2, 2) d(u, v) / d(east, north) at the point: the ground's local image map
    jac_z_px_per_m: np.ndarray  # (N, 2) d(u, v) / d(height): the image direction of a vertical pole
    status: np.ndarray  # (N,) geoloc.status codes (OK, OUTSIDE_IMAGE, NO_POSE, ...)
    range_m: np.ndarray  # (N,) horizontal distance from the camera


def predict(rig, track, camera: str, t_us, est: Estimate, latency_ms: float = 0.0,
            floor_px: float = 1.0) -> Prediction:
    """The estimate's pixel, covariance and local ground Jacobian at each frame time `t_us` of `camera`."""
    t_us = np.atleast_1d(np.asarray(t_us, dtype=np.int64))
    lat0, lon0, z0 = np.array([est.lat_deg]), np.array([est.lon_deg]), est.z_ground_m
    uv, status, range_m = world_to_pixel(rig, track, camera, t_us, lat0, lon0, z0, latency_ms)
    lat_e, lon_e = geodesy.destination_local(lat0, lon0, np.array([_JAC_STEP_M]), np.array([0.0]))
    lat_n, lon_n = geodesy.destination_local(lat0, lon0, np.array([0.0]), np.array([_JAC_STEP_M]))
    uv_e = world_to_pixel(rig, track, camera, t_us, lat_e, lon_e, z0, latency_ms)[0]
    uv_n = world_to_pixel(rig, track, camera, t_us, lat_n, lon_n, z0, latency_ms)[0]
    jac = np.stack([(uv_e - uv) / _JAC_STEP_M, (uv_n - uv) / _JAC_STEP_M], axis=2)  # (N, 2 px, 2 en)
    c_en = np.array([[est.cov_ee, est.cov_en], [est.cov_en, est.cov_nn]])
    cov_px = jac @ c_en @ jac.transpose(0, 2, 1) + floor_px**2 * np.eye(2)
    uv_z = world_to_pixel(rig, track, camera, t_us, lat0, lon0, z0 + _JAC_STEP_M, latency_ms)[0]
    jz = (uv_z - uv) / _JAC_STEP_M
    if est.sigma_z_m > 0:
        cov_px = cov_px + est.sigma_z_m**2 * jz[:, :, None] * jz[:, None, :]
    return Prediction(uv, cov_px, jac, jz, status, range_m)


def _inv2(m: np.ndarray) -> np.ndarray:
    """np.linalg.inv of a 2x2 matrix in closed form (the LAPACK call's overhead was a tenth of a chain's time);
    LinAlgError when it is exactly singular, as np.linalg.inv."""
    a, b, c, d = float(m[0, 0]), float(m[0, 1]), float(m[1, 0]), float(m[1, 1])
    det = a * d - b * c
    if det == 0.0:
        raise np.linalg.LinAlgError("Singular matrix")
    return np.array([[d, -b], [-c, a]]) / det


def _pinv2(m: np.ndarray) -> np.ndarray:
    """np.linalg.pinv of a 2x2 matrix: the closed-form inverse when it is well conditioned, else pinv (SVD)."""
    a, b, c, d = float(m[0, 0]), float(m[0, 1]), float(m[1, 0]), float(m[1, 1])
    det = a * d - b * c
    scale = max(abs(a), abs(b), abs(c), abs(d))
    if math.isfinite(det) and abs(det) > 1e-10 * scale * scale:
        return np.array([[d, -b], [-c, a]]) / det
    return np.linalg.pinv(m)


def _mahalanobis(d_uv: np.ndarray, cov_px: np.ndarray) -> float:
    a, b, c, d = float(cov_px[0, 0]), float(cov_px[0, 1]), float(cov_px[1, 0]), float(cov_px[1, 1])
    det = a * d - b * c
    if not (math.isfinite(det) and det > 0.0):  # not positive definite: LAPACK decides, as before
        try:
            return float(np.sqrt(d_uv @ np.linalg.solve(cov_px, d_uv)))
        except np.linalg.LinAlgError:
            return float("inf")
    x, y = float(d_uv[0]), float(d_uv[1])
    return math.sqrt(max((d * x * x - (b + c) * x * y + a * y * y) / det, 0.0))


# ------------------------------------------------------------------------------------------------ image steps


@dataclass
class _Seed:
    """What a chain keeps of its click: the gray patch (NCC), the click's range, frame, pixel and gray image."""

    template: np.ndarray
    range_m: float
    frame: int
    uv: np.ndarray
    gray: np.ndarray


def _gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_BGR2GRAY)


def _read_gray(src, j: int, shape: tuple[int, int]) -> np.ndarray | None:
    """Frame j in grayscale: its stored JPEG decoded straight to gray (no colour conversion, ~4x faster than
    BGR), else the source's BGR image converted; None when unreadable. `shape` = the camera's (height, width)."""
    from geoloc.frames import VideoSource

    stored = not isinstance(src, VideoSource) or src.cached  # a video without its cache would re-encode
    data = src.jpeg_bytes(j) if stored and hasattr(src, "jpeg_bytes") else None
    if data is not None:
        g = _decode_gray(data, shape)
        if g is not None:
            return g
    img = src.image(j)
    return None if img is None or img.shape[:2] != tuple(shape) else _gray(img)


def _decode_gray(data: bytes, shape: tuple[int, int]) -> np.ndarray | None:
    g = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    return g if g is not None and g.shape == tuple(shape) else None


def _stored_jpeg(src, j: int) -> bytes | None:
    """Frame j's stored JPEG bytes when the source keeps them (image folders, cached video), else None."""
    from geoloc.frames import VideoSource

    stored = not isinstance(src, VideoSource) or src.cached
    return src.jpeg_bytes(j) if stored and hasattr(src, "jpeg_bytes") else None


def _roi(shape, pts: np.ndarray, margin: int) -> tuple[int, int, int, int]:
    """Integer (x0, y0, x1, y1) around points (K,2), grown by margin and clipped to the image."""
    h, w = shape[:2]
    x0 = int(max(0, np.floor(np.nanmin(pts[:, 0])) - margin))
    y0 = int(max(0, np.floor(np.nanmin(pts[:, 1])) - margin))
    x1 = int(min(w, np.ceil(np.nanmax(pts[:, 0])) + margin + 1))
    y1 = int(min(h, np.ceil(np.nanmax(pts[:, 1])) + margin + 1))
    return x0, y0, x1, y1


def _lk_step(prev_gray, next_gray, p_uv, guess_uv, params: TrackParams):
    """LK from prev to next with a forward-backward check on a crop around p and the guess: (q, fb_err_px) or
    (None, nan) when LK loses the point."""
    margin = (params.win_px // 2 + 2) * 2 ** params.levels + 8
    x0, y0, x1, y1 = _roi(prev_gray.shape, np.array([p_uv, guess_uv]), margin)
    a, b = prev_gray[y0:y1, x0:x1], next_gray[y0:y1, x0:x1]
    off = np.array([x0, y0], dtype=np.float32)
    p0 = (np.asarray(p_uv, np.float32) - off).reshape(1, 1, 2)
    g0 = (np.asarray(guess_uv, np.float32) - off).reshape(1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    lk = dict(winSize=(params.win_px, params.win_px), maxLevel=params.levels, criteria=crit,
              flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    q, ok_f, _ = cv2.calcOpticalFlowPyrLK(a, b, p0, g0.copy(), **lk)
    if not ok_f[0, 0] or not np.all(np.isfinite(q)):
        return None, float("nan")
    r, ok_b, _ = cv2.calcOpticalFlowPyrLK(b, a, q, p0.copy(), **lk)
    if not ok_b[0, 0] or not np.all(np.isfinite(r)):
        return None, float("nan")
    fb = math.hypot(*(r.ravel() - p0.ravel()))
    return q.ravel().astype(np.float64) + off, fb


def _anchor_step(seed: _Seed, gray, guess_uv, a_kj: np.ndarray, params: TrackParams):
    """LK from the CLICKED frame, warped by the ground's local map a_kj (frame-k pixel offsets -> frame-j
    offsets) to frame j's geometry, onto frame j from `guess_uv` (the chained result): the click's own
    appearance anchors every frame, so chaining errors do not accumulate. (q, fb_err_px) or (None, nan)."""
    try:
        a_inv = _inv2(a_kj)
    except np.linalg.LinAlgError:
        return None, float("nan")
    levels = 2
    half = (params.win_px // 2 + 2) * 2 ** levels + 4
    h, w = gray.shape
    x0, y0 = max(0, int(np.floor(guess_uv[0])) - half), max(0, int(np.floor(guess_uv[1])) - half)
    x1, y1 = min(w, int(np.floor(guess_uv[0])) + half + 1), min(h, int(np.floor(guess_uv[1])) + half + 1)
    if x1 - x0 < params.win_px or y1 - y0 < params.win_px or not np.all(np.isfinite(a_inv)):
        return None, float("nan")
    g = np.asarray(guess_uv, np.float64)
    # warped(x, y) = click frame at p_k + A^-1 ((x0 + x, y0 + y) - guess)
    m = np.hstack([a_inv, (seed.uv - a_inv @ (g - [x0, y0])).reshape(2, 1)])
    warped = cv2.warpAffine(seed.gray, m, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                            borderMode=cv2.BORDER_REPLICATE)
    sub = np.ascontiguousarray(gray[y0:y1, x0:x1])
    p0 = (g - [x0, y0]).astype(np.float32).reshape(1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    lk = dict(winSize=(params.win_px, params.win_px), maxLevel=levels, criteria=crit,
              flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    q, ok_f, _ = cv2.calcOpticalFlowPyrLK(warped, sub, p0, p0.copy(), **lk)
    if not ok_f[0, 0] or not np.all(np.isfinite(q)):
        return None, float("nan")
    r, ok_b, _ = cv2.calcOpticalFlowPyrLK(sub, warped, q, p0.copy(), **lk)
    if not ok_b[0, 0] or not np.all(np.isfinite(r)):
        return None, float("nan")
    return q.ravel().astype(np.float64) + [x0, y0], math.hypot(*(r.ravel() - p0.ravel()))


def _scaled_template(seed: _Seed, range_m: float) -> np.ndarray:
    s = float(np.clip(seed.range_m / max(range_m, 0.1), 0.25, 4.0))
    n = int(round(seed.template.shape[0] * s)) | 1
    n = int(np.clip(n, 9, 151))
    return cv2.resize(seed.template, (n, n), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)


def _score(gray, uv, tmpl: np.ndarray) -> float:
    """NCC (0..1) of the template with the patch centred on uv (sub-pixel)."""
    n = tmpl.shape[0]
    patch = cv2.getRectSubPix(gray, (n, n), (float(uv[0]), float(uv[1])))
    r = cv2.matchTemplate(patch.astype(np.float32), tmpl.astype(np.float32), cv2.TM_CCOEFF_NORMED)
    v = float(r[0, 0])
    return float(np.clip(v, 0.0, 1.0)) if np.isfinite(v) else 0.0


def _subpixel(r: np.ndarray, i: int, j: int) -> tuple[float, float]:
    """Parabola fit of the NCC peak at row i, column j: (dx, dy) in -0.5..0.5."""
    def fit(a, b, c):
        d = a - 2 * b + c
        return float(np.clip(0.5 * (a - c) / d, -0.5, 0.5)) if d < 0 else 0.0

    dx = fit(r[i, j - 1], r[i, j], r[i, j + 1]) if 0 < j < r.shape[1] - 1 else 0.0
    dy = fit(r[i - 1, j], r[i, j], r[i + 1, j]) if 0 < i < r.shape[0] - 1 else 0.0
    return dx, dy


def _ncc_reseed(gray, seed: _Seed, pred_uv, cov_px, range_m: float, params: TrackParams):
    """The scaled clicked patch's best match inside the prediction's gate, or None (weak peak, outside)."""
    return _ncc_search(gray, _scaled_template(seed, range_m), pred_uv, cov_px, params)


def _ncc_search(gray, tmpl: np.ndarray, pred_uv, cov_px, params: TrackParams):
    """`tmpl`'s best match (sub-pixel centre) inside the prediction's gate, or None (weak peak, outside)."""
    n = tmpl.shape[0]
    half = np.minimum(params.gate_sigma * np.sqrt(np.diag(cov_px)), params.max_search_px) + n // 2 + 1
    h, w = gray.shape
    x0, x1 = int(max(0, pred_uv[0] - half[0])), int(min(w, pred_uv[0] + half[0] + 1))
    y0, y1 = int(max(0, pred_uv[1] - half[1])), int(min(h, pred_uv[1] + half[1] + 1))
    if x1 - x0 < n + 2 or y1 - y0 < n + 2:
        return None
    r = cv2.matchTemplate(gray[y0:y1, x0:x1], tmpl, cv2.TM_CCOEFF_NORMED)
    i, j = np.unravel_index(int(np.argmax(r)), r.shape)
    if not r[i, j] >= params.ncc_min:
        return None
    dx, dy = _subpixel(r, i, j)
    uv = np.array([x0 + j + dx + n // 2, y0 + i + dy + n // 2], dtype=np.float64)
    if _mahalanobis(uv - pred_uv, cov_px) > params.gate_sigma:
        return None
    return uv


@functools.lru_cache(maxsize=8)
def _window_grid(half_px: float) -> np.ndarray:
    """5 x 5 points spanning a window of half-side `half_px` around (0, 0), (25, 2), read-only."""
    g = np.linspace(-half_px, half_px, 5)
    pts = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    pts.setflags(write=False)
    return pts


def _window_status(cam, uv, params: TrackParams) -> str | None:
    """leaves_image / car_mask for the LK window around uv, else None."""
    h, w = cam.model.height, cam.model.width
    r = params.win_px / 2.0
    if uv[0] - r < -0.5 or uv[1] - r < -0.5 or uv[0] + r > w - 0.5 or uv[1] + r > h - 0.5:
        return "leaves_image"
    if on_car_mask(cam, _window_grid(r) + uv).any():
        return "car_mask"
    return None


def _classify(cam, q, fb_err_px: float, d_sigma: float, params: TrackParams) -> str:
    if q is None:
        return "lost"
    why = _window_status(cam, q, params)
    if why is not None:
        return why
    if not fb_err_px <= params.fb_max_px:
        return "fb_error"
    if not d_sigma <= params.gate_sigma:
        return "far_from_prediction"
    return PROPOSED


# ------------------------------------------------------------------------------------------------ chains


@dataclass
class _Camera:
    """One camera's frames and the predictions at every frame."""

    name: str
    src: object
    cam: object
    pred_uv: np.ndarray
    pred_cov: np.ndarray
    pred_ok: np.ndarray  # in the image, with a pose, within range
    range_m: np.ndarray
    jac: np.ndarray
    jac_z: np.ndarray
    params: TrackParams
    cancel: Callable[[], bool]
    _gray_cache: dict
    seeds: list = None  # the _Seed of every click of this camera (by `_camera_rows`)
    pool: object = None  # a concurrent.futures executor decoding frames ahead of the chain (None: decode in line)
    _ahead: dict = None  # frame -> Future of its gray image

    def gray(self, j: int) -> np.ndarray | None:
        if j not in self._gray_cache:
            while len(self._gray_cache) > 8:
                self._gray_cache.pop(next(iter(self._gray_cache)))
            fut = (self._ahead or {}).pop(j, None)
            shape = (self.cam.model.height, self.cam.model.width)
            g = fut.result() if fut is not None else None
            self._gray_cache[j] = g if g is not None else _read_gray(self.src, int(j), shape)
        return self._gray_cache[j]

    def prefetch(self, frames) -> None:
        """Start decoding these frames in the pool (cv2.imdecode releases the GIL: JPEG decoding, most of a
        chain's time, runs on the other core while this one tracks)."""
        if self.pool is None:
            return
        if self._ahead is None:
            self._ahead = {}
        shape = (self.cam.model.height, self.cam.model.width)
        for j in frames:
            j = int(j)
            if not 0 <= j < self.src.n_frames or j in self._gray_cache or j in self._ahead:
                continue
            data = _stored_jpeg(self.src, j)
            if data is None:
                return  # not stored as JPEG: read in line
            self._ahead[j] = self.pool.submit(_decode_gray, data, shape)


def _row(c: _Camera, j: int, uv, status: str, score=np.nan, fb=np.nan, d_sigma=np.nan) -> dict:
    u, v = (np.nan, np.nan) if uv is None else (float(uv[0]), float(uv[1]))
    return {"camera": c.name, "frame": int(j), "t_us": int(c.src.t_us[j]), "u": u, "v": v,
            "u_pred": float(c.pred_uv[j, 0]), "v_pred": float(c.pred_uv[j, 1]), "score": score,
            "fb_err_px": fb, "pred_dist_sigma": d_sigma, "source": "tracked", "status": status}


def _local_map(c: _Camera, k: int, j: int) -> np.ndarray:
    """The 2x2 map of small image offsets around the base from frame k to frame j of one camera."""
    return _map_between(c.jac[k], c.jac_z[k], c.jac[j], c.jac_z[j])


def _map_between(jac_k, jac_z_k, jac_j, jac_z_j) -> np.ndarray:
    """The 2x2 map of small image offsets around the base from one view (k) to another (j, the same camera at
    another time or another camera), exact for the vertical pole through the base and for the ground direction
    across the line of sight in view j."""
    a, b, c, d = float(jac_j[0, 0]), float(jac_j[0, 1]), float(jac_j[1, 0]), float(jac_j[1, 1])
    det = a * d - b * c
    if det == 0.0 or not math.isfinite(det):
        view = np.linalg.solve(jac_j, np.array([0.0, 1.0]))  # LAPACK's answer (or its LinAlgError), as before
    else:
        view = np.array([-b, a]) / det  # jac_j^-1 (0, 1): the ground direction that moves v, along the sight line
    across = np.array([-view[1], view[0]]) / max(math.hypot(*view), 1e-12)
    src = np.column_stack([jac_k @ across, jac_z_k])
    dst = np.column_stack([jac_j @ across, jac_z_j])
    return dst @ _pinv2(src)


def _step(c: _Camera, seed: _Seed, prev_gray, gray, p, j: int, step: int):
    """One frame of a chain: (row, the point to continue from or None)."""
    prm = c.params
    pu, cov = c.pred_uv[j], c.pred_cov[j]
    q, fb = (None, float("nan"))
    if p is not None and prev_gray is not None:
        guess = p + (pu - c.pred_uv[j - step])
        q, fb = _lk_step(prev_gray, gray, p, guess, prm)
    if prm.anchor:
        a_kj = _local_map(c, seed.frame, j)
        qa, fba = _anchor_step(seed, gray, q if q is not None else pu, a_kj, prm)
        if qa is not None:
            q, fb = qa, fba
    d_sigma = _mahalanobis(q - pu, cov) if q is not None else float("nan")
    status = _classify(c.cam, q, fb, d_sigma, prm)
    tmpl = _scaled_template(seed, c.range_m[j])
    score = _score(gray, q, tmpl) if q is not None else float("nan")
    row = _row(c, j, q, status, score, fb, d_sigma)
    if status == PROPOSED:
        return row, q
    again = _ncc_reseed(gray, seed, pu, cov, c.range_m[j], prm)
    if again is not None:
        return row, again
    keep = q is not None and status in ("fb_error", "leaves_image", "car_mask") and d_sigma <= prm.gate_sigma
    return row, (q if keep else None)


def _chain(c: _Camera, seed: _Seed, k: int, uv_click, stop: int, step: int) -> list[dict]:
    """Rows from frame k + step towards `stop` (inclusive), chained from the click at frame k."""
    rows: list[dict] = []
    prev_gray, p, lost = c.gray(k), np.asarray(uv_click, dtype=np.float64), 0
    j = k
    while True:
        j += step
        if (j - stop) * step > 0 or abs(j - k) > c.params.max_frames or c.cancel():
            break
        if not c.pred_ok[j]:
            rows.append(_row(c, j, None, "out_of_range"))
            break
        c.prefetch(f for f in range(j + step, j + step * (PREFETCH + 1), step)
                   if (f - stop) * step <= 0 and 0 <= f < len(c.pred_ok) and c.pred_ok[f])
        gray = c.gray(j)
        if gray is None:  # unreadable frame: skip it, the chain goes on from the last point
            rows.append(_row(c, j, None, "lost"))
            lost += 1
        else:
            row, p = _step(c, seed, prev_gray, gray, p, j, step)
            rows.append(row)
            lost = 0 if row["status"] == PROPOSED else lost + 1
            prev_gray = gray
        if lost > c.params.max_lost:
            break
    return rows


# ------------------------------------------------------------------------------------------------ entry points


def _checked_observations(recording, observations: pd.DataFrame) -> pd.DataFrame:
    missing = [c for c in ("camera", "t_us", "u", "v") if c not in observations.columns]
    if missing:
        raise InputError(f"observations lack column(s) {', '.join(missing)}", "observations")
    if len(observations) == 0:
        raise InputError("no observations: propose needs at least one click", "observations")
    if "object_id" in observations.columns and observations["object_id"].nunique() > 1:
        raise InputError("observations of more than one object (propose works on one object; use propose_all)",
                         "observations")
    uv = observations[["u", "v"]].to_numpy(np.float64)
    if not np.isfinite(uv).all():
        raise InputError("u, v must be finite numbers", "observations")
    cams = observations["camera"].astype(str)
    unknown = sorted(set(cams) - set(recording.cameras))
    if unknown:
        raise InputError(f"camera {unknown[0]!r} has no frames in the recording (cameras: "
                         f"{', '.join(recording.cameras)})", "observations")
    return observations.assign(camera=cams)


def _camera_context(recording, name: str, est: Estimate, latency_ms: float, max_range_m: float,
                    params: TrackParams, cancel) -> _Camera:
    src = recording.camera(name)
    pr = predict(recording.rig, recording.track, name, src.t_us, est, latency_ms, params.floor_px)
    ok = (pr.status == st.OK) & (pr.range_m <= max_range_m) & np.isfinite(pr.uv_px).all(axis=1)
    return _Camera(name, src, recording.rig.camera(name), pr.uv_px, pr.cov_px, ok, pr.range_m, pr.jac_px_per_m,
                   pr.jac_z_px_per_m, params, cancel, {})


def _camera_rows(c: _Camera, clicks: pd.DataFrame) -> list[dict]:
    """Chains from every click of one camera, each up to half-way to its neighbouring clicks."""
    if "frame" in clicks.columns:
        frames = clicks["frame"].to_numpy(np.int64)
    else:
        frames = np.atleast_1d(c.src.frame_at_time(clicks["t_us"].to_numpy(np.int64)))
    order = np.argsort(frames, kind="stable")
    frames, uv = frames[order], clicks[["u", "v"]].to_numpy(np.float64)[order]
    frames, first = np.unique(frames, return_index=True)  # one click per frame seeds the chains
    uv = uv[first]
    n = c.src.n_frames
    rows: list[dict] = []
    for i, (k, p) in enumerate(zip(frames, uv, strict=True)):
        if not 0 <= k < n:
            raise InputError(f"frame {k} is not a frame of camera {c.name} (0..{n - 1})", "observations")
        gray = c.gray(int(k))
        if gray is None:
            continue
        tmpl = cv2.getRectSubPix(gray, (c.params.patch_px, c.params.patch_px), (float(p[0]), float(p[1])))
        seed = _Seed(tmpl, float(c.range_m[k]) if np.isfinite(c.range_m[k]) else 10.0, int(k), np.asarray(p), gray)
        c.seeds = (c.seeds or []) + [seed]
        hi = (int(frames[i + 1]) + int(k)) // 2 if i + 1 < len(frames) else n - 1
        lo = (int(frames[i - 1]) + int(k)) // 2 + 1 if i > 0 else 0
        rows += _chain(c, seed, int(k), p, hi, +1)
        rows += _chain(c, seed, int(k), p, lo, -1)
    return rows


def _warped_patch(seed: _Seed, a_kj: np.ndarray, n: int) -> np.ndarray | None:
    """The clicked frame around the click, warped by a_kj into another view's geometry: an n x n template."""
    try:
        a_inv = _inv2(a_kj)
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(a_inv)):
        return None
    c = (n - 1) / 2.0
    m = np.hstack([a_inv, (seed.uv - a_inv @ np.array([c, c])).reshape(2, 1)])
    return cv2.warpAffine(seed.gray, m, (n, n), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


def _cross_seed(c0: _Camera, seed0: _Seed, c1: _Camera, m: int):
    """Frame m of camera c1 (no click): the clicked patch warped into its view, matched by NCC inside the
    prediction's gate, refined by LK from the warped click, checked like a step: (row, point or None)."""
    prm = c1.params
    gray = c1.gray(m)
    if gray is None:
        return _row(c1, m, None, "lost"), None
    a = _map_between(c0.jac[seed0.frame], c0.jac_z[seed0.frame], c1.jac[m], c1.jac_z[m])
    tmpl = _warped_patch(seed0, a, prm.patch_px)
    pu, cov = c1.pred_uv[m], c1.pred_cov[m]
    start = _ncc_search(gray, tmpl, pu, cov, prm) if tmpl is not None else None
    q, fb = _anchor_step(seed0, gray, start if start is not None else pu, a, prm)
    if q is None and start is not None:  # LK found nothing (e.g. its window near the border): NCC, checked back
        q, fb = start, _ncc_back_error(seed0, gray, start, a, c0.params)
    d_sigma = _mahalanobis(q - pu, cov) if q is not None else float("nan")
    status = _classify(c1.cam, q, fb, d_sigma, prm)
    score = _score(gray, q, tmpl) if q is not None and tmpl is not None else float("nan")
    return _row(c1, m, q, status, score, fb, d_sigma), q


def _ncc_back_error(seed0: _Seed, gray1, q, a_kj: np.ndarray, params: TrackParams) -> float:
    """The forward-backward check of an NCC match across cameras: the matched patch warped back into the clicked
    view and found there again by NCC near the click; its distance from the click in pixels (inf: not found)."""
    try:
        back = _warped_patch(_Seed(None, 0.0, 0, np.asarray(q, np.float64), gray1), np.linalg.inv(a_kj),
                             params.patch_px)
    except np.linalg.LinAlgError:
        return float("inf")
    if back is None:
        return float("inf")
    found = _ncc_search(seed0.gray, back, seed0.uv, np.eye(2) * 4.0**2, params)
    return float("inf") if found is None else float(np.linalg.norm(found - seed0.uv))


def _cross_camera_rows(c0: _Camera, seed0: _Seed, c1: _Camera) -> list[dict]:
    """Proposals in a camera without a click: find the base in its frame nearest the click's time where the
    estimate is in view (the clicked patch warped into that camera's view, matched by NCC inside the prediction's
    gate, refined by LK from the warped click), then chain from there in both directions as from a click."""
    # across cameras the views differ most (another lens, another scale): twice the patch and the LK window, here
    # and along the chains in that camera (on the approach drive's markers, C3 -> C1: 0.2 px from truth for the
    # first point instead of 1.6 px, and chains that hold instead of losing the point in textureless ground)
    prm = c1.params = replace(c1.params, patch_px=2 * c1.params.patch_px - 1, win_px=2 * c1.params.win_px - 1)
    ok = np.flatnonzero(c1.pred_ok)
    if not len(ok):
        return []
    t_click = int(c0.src.t_us[seed0.frame])
    order = ok[np.argsort(np.abs(c1.src.t_us[ok].astype(np.int64) - t_click), kind="stable")]
    rows: list[dict] = []
    for m in order[:CROSS_TRIES]:  # the frames nearest the click's time, until one finds the base
        m = int(m)
        row, q = _cross_seed(c0, seed0, c1, m)
        rows.append(row)
        if row["status"] == PROPOSED:
            break
    else:
        return rows
    gray = c1.gray(m)
    seed1 = _Seed(cv2.getRectSubPix(gray, (prm.patch_px, prm.patch_px), (float(q[0]), float(q[1]))),
                  float(c1.range_m[m]), m, np.asarray(q, dtype=np.float64), gray)
    rows += _chain(c1, seed1, m, q, c1.src.n_frames - 1, +1)
    rows += _chain(c1, seed1, m, q, 0, -1)
    return rows


def propose(recording, observations: pd.DataFrame, estimate: Estimate | None = None, latency_ms: float = 0.0,
            mode: str = "precise", max_range_m: float = MAX_RANGE_M, params: TrackParams = TrackParams(),
            cancel: Callable[[], bool] | None = None, object_id=None, other_cameras: bool = True) -> pd.DataFrame:
    """Proposals for ONE object from its observations (`camera, t_us, u, v` [, `frame`, `object_id`]).

    `estimate` is the object's current estimate (a 3D estimator passes its point as `Estimate(..., z_ground_m=h,
    sigma_z_m=s)`); without it the observations are located (`mode`, `latency_ms`) and fused on the ground plane.
    Returns PROPOSAL_COLUMNS, one row per examined frame of every clicked camera (clicked frames excluded) and, with
    `other_cameras`, of the other cameras that see the estimate within range (`_cross_camera_rows`), sorted
    by camera and frame; `status` is "proposed" or the rejection reason (STATUSES). `cancel()` returning True
    stops the work early (what is found so far is returned). Reads frames through `recording.camera(name).image`.
    """
    obs = _checked_observations(recording, observations)
    if not (max_range_m > 0):
        raise InputError(f"max_range_m must be > 0, not {max_range_m!r}", "max_range_m")
    if object_id is None and "object_id" in obs.columns:
        object_id = obs["object_id"].iloc[0]
    est = estimate or estimate_from_observations(recording.rig, recording.track, obs, latency_ms, mode)
    cancel = cancel or (lambda: False)
    rows: list[dict] = []
    with ThreadPoolExecutor(DECODE_THREADS, thread_name_prefix="propose-decode") as pool:
        try:
            first = None  # (camera context, seed) of the first click, for the cameras without one
            for name, clicks in obs.groupby("camera", sort=True):
                c = _camera_context(recording, str(name), est, latency_ms, max_range_m, params, cancel)
                c.pool = pool
                rows += _camera_rows(c, clicks)
                if first is None and c.seeds:
                    first = (c, c.seeds[0])
            for name in ([] if first is None or not other_cameras else recording.cameras):
                if name in set(obs["camera"]) or cancel():
                    continue
                c1 = _camera_context(recording, str(name), est, latency_ms, max_range_m, params, cancel)
                c1.pool = pool
                rows += _cross_camera_rows(first[0], first[1], c1)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
    out = pd.DataFrame(rows, columns=PROPOSAL_COLUMNS[1:])
    out.insert(0, "object_id", object_id if object_id is not None else "")
    # one row per (camera, frame): a frame tried for a camera's first point and reached again by its chain keeps
    # its proposal
    out = out.assign(_keep=(out["status"] == PROPOSED).astype(int)).sort_values(
        ["camera", "frame", "_keep"], kind="stable").drop_duplicates(["camera", "frame"], keep="last")
    return out.drop(columns="_keep").reset_index(drop=True)


def proposal_summary(rows: pd.DataFrame) -> dict:
    """What one `propose` run found: {"examined": frames examined, "proposed": frames kept, "rejected": {reason:
    frames}} with the reasons in `STATUSES` order (only those that occurred). No examined frame means the estimate
    is in no other frame within range."""
    status = rows["status"].astype(str) if len(rows) else pd.Series([], dtype=str)
    counts = status.value_counts()
    return {"examined": int(len(status)), "proposed": int(counts.get(PROPOSED, 0)),
            "rejected": {k: int(counts[k]) for k in STATUSES[1:] if counts.get(k, 0)}}


def propose_all(recording, clicks: pd.DataFrame, latency_ms: float = 0.0, mode: str = "precise",
                max_range_m: float = MAX_RANGE_M, params: TrackParams = TrackParams(),
                other_cameras: bool = True) -> pd.DataFrame:
    """`propose` for every object of a clicks table (`object_id, camera, t_us, u, v`), concatenated."""
    if "object_id" not in clicks.columns:
        raise InputError("clicks lack column object_id", "clicks")
    parts = [propose(recording, g, latency_ms=latency_ms, mode=mode, max_range_m=max_range_m, params=params,
                     object_id=oid, other_cameras=other_cameras) for oid, g in clicks.groupby("object_id", sort=False)]
    if not parts:
        return pd.DataFrame(columns=PROPOSAL_COLUMNS)
    return pd.concat(parts, ignore_index=True)
