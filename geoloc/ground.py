"""Pixel -> ground point, and rig point -> pixel, for one rig camera.

The ground is the plane z = 0 of the level frame (the rig frame with the vehicle's pitch/roll removed; with zero
pitch/roll it is the rig frame itself, whose origin lies on the ground). A pixel's ray is turned into the rig frame
with the camera's extrinsics, `d_rig = R_cam2rig @ ray_cam`, and meets the ground at `t + s d` with
`s = -t_z / d_z` when `d_z < 0`. A ray at or above the horizon (`d_z >= 0`), or one that meets the ground farther
than `max_range_m`, gets status ABOVE_HORIZON and NaN, never a huge distance. Pixels on the car bonnet (the rig's
`car-mask`) get CAR_MASK.
"""

from __future__ import annotations

import numpy as np

from geoloc import status as st
from geoloc.world import rig_to_level

DEFAULT_MAX_RANGE_M = 500.0


def ray_rig(cam, uv_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit rays in the rig frame for pixels of camera `cam` (a `RigCamera`); NaN where the model cannot answer."""
    ray_cam, status = cam.model.unproject(np.asarray(uv_px, dtype=np.float64).reshape(-1, 2))
    return ray_cam @ cam.R_cam2rig.T, status


def on_car_mask(cam, uv_px: np.ndarray) -> np.ndarray:
    """True where a pixel falls on the car bonnet according to the rig's car-mask (False where there is no mask).

    Looks up the stored low-resolution mask with the same nearest-neighbour rule that `RigCamera.car_mask()` uses
    to upscale it (identical answers; the small mask stays in cache, which matters at a million clicks).
    """
    # the columns as contiguous arrays: numpy's loops over the strided columns of (N, 2) are several times slower
    u, v = np.ascontiguousarray(np.asarray(uv_px, dtype=np.float64).reshape(-1, 2).T)
    low = getattr(cam, "car_mask_lowres", None)
    if low is None:
        if cam.car_mask() is None:
            return np.zeros(len(u), dtype=bool)
        low = cam.car_mask()
    h_lo, w_lo = low.shape
    h, w = cam.model.height, cam.model.width
    # the nearest pixel is floor(u + 0.5); fmax/fmin map NaN to a bound, and NaN pixels are masked out below
    col = np.fmin(np.fmax(u + 0.5, 0.0), w - 1).astype(np.intp)
    row = np.fmin(np.fmax(v + 0.5, 0.0), h - 1).astype(np.intp)
    j = np.minimum(((col + 0.5) * (w_lo / w)).astype(np.intp), w_lo - 1)
    i = np.minimum(((row + 0.5) * (h_lo / h)).astype(np.intp), h_lo - 1)
    return np.ascontiguousarray(low).ravel()[i * w_lo + j] & np.isfinite(u) & np.isfinite(v)


def intersect_ground(
    origin_level: np.ndarray, d_level: np.ndarray, max_range_m: float = DEFAULT_MAX_RANGE_M
) -> tuple[np.ndarray, np.ndarray]:
    """Intersect rays (level frame, origin (3,) or (N,3), directions (N,3)) with the plane z = 0."""
    origin_level = np.broadcast_to(origin_level, d_level.shape)
    dz = d_level[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(dz < 0, -origin_level[:, 2] / dz, np.nan)
    p = origin_level + s[:, None] * d_level
    horiz = np.hypot(p[:, 0] - origin_level[:, 0], p[:, 1] - origin_level[:, 1])
    above = ~(dz < 0) | ~(horiz <= max_range_m)
    status = np.where(above, st.ABOVE_HORIZON, st.OK).astype(np.uint8)
    p[above] = np.nan
    return p, status


def ground_point(
    cam,
    uv_px: np.ndarray,
    pitch_deg=0.0,
    roll_deg=0.0,
    max_range_m: float = DEFAULT_MAX_RANGE_M,
    check_car_mask: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Ground point (level frame, metres, origin = rig origin) of each pixel, and a status per pixel.

    Status: OK, OUTSIDE_IMAGE / OUTSIDE_FIELD (from the camera model), CAR_MASK, ABOVE_HORIZON.
    """
    uv_px = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    d_rig, status = ray_rig(cam, uv_px)
    dx, dy, dz = rig_to_level(d_rig[:, 0], d_rig[:, 1], d_rig[:, 2], pitch_deg, roll_deg)
    t = cam.t_rig_m
    ox, oy, oz = rig_to_level(t[0], t[1], t[2], pitch_deg, roll_deg)
    origin = np.stack(np.broadcast_arrays(ox, oy, oz), axis=-1).reshape(-1, 3)
    p, gstatus = intersect_ground(origin, np.stack([dx, dy, dz], axis=1), max_range_m)
    status = status.copy()
    if check_car_mask:
        status[(status == st.OK) & on_car_mask(cam, uv_px)] = st.CAR_MASK
    status[status == st.OK] = gstatus[status == st.OK]
    p[status != st.OK] = np.nan
    return p, status


def rig_to_pixel(cam, point_rig: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project rig-frame points into camera `cam`: `ray_cam = R_cam2rig.T @ (p - t)`, then the camera model."""
    point_rig = np.asarray(point_rig, dtype=np.float64).reshape(-1, 3)
    v_cam = (point_rig - cam.t_rig_m) @ cam.R_cam2rig
    norm = np.linalg.norm(v_cam, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        ray_cam = v_cam / norm
    return cam.model.project(ray_cam)
