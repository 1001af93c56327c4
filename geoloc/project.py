"""World points -> pixels: where a geographic point appears in a camera's frame at a pose.

Used for overlays (CPOS truth, NVDB signs and estimates drawn into the frame), by the simulator, and to decide
which NVDB signs were ever in view during a drive. The inverse of `geoloc.locate`'s precise mode: the point's ENU
offset from the GNSS antenna is turned into the level frame (heading), moved by the lever arm to the rig origin,
tilted into the rig frame (pitch/roll), then projected with the camera's extrinsics and model.
Heights are given above the local ground (`z_ground_m`, 0 for a sign's base).
"""

from __future__ import annotations

import numpy as np

from geoloc import geodesy
from geoloc import status as st
from geoloc.ground import on_car_mask, rig_to_pixel
from geoloc.world import enu_to_level, level_to_rig, rig_to_level


def pose_points_to_rig(rig, pose, lat_deg, lon_deg, z_ground_m=0.0) -> np.ndarray:
    """Points (lat, lon, height above ground) -> rig-frame coordinates (N,3) at `pose` (one pose or one per point)."""
    east, north = geodesy.enu_from_latlon(pose.lat_deg, pose.lon_deg, lat_deg, lon_deg)
    lever = np.asarray(rig.gnss_lever_arm_rig_m, dtype=np.float64)
    lx, ly, _ = rig_to_level(lever[0], lever[1], lever[2], pose.pitch_deg, pose.roll_deg)
    fx, fy = enu_to_level(east, north, pose.heading_deg)
    z = np.broadcast_to(np.asarray(z_ground_m, dtype=np.float64), np.shape(fx))
    x, y, zr = level_to_rig(fx + lx, fy + ly, z, pose.pitch_deg, pose.roll_deg)
    return np.stack(np.broadcast_arrays(x, y, zr), axis=-1).reshape(-1, 3)


def world_to_pixel(rig, track, camera: str, t_us, lat_deg, lon_deg, z_ground_m=0.0, latency_ms=0.0):
    """Pixels of world points in `camera` at time(s) `t_us` (scalar: one frame, or one time per point).

    Returns `(uv_px (N,2), status (N,), range_m (N,))`, range = horizontal distance from the camera. Status is
    NO_POSE outside the track, the camera model's status otherwise (OUTSIDE_IMAGE still carries a finite pixel).
    """
    cam = rig.camera(camera)
    lat_deg = np.atleast_1d(np.asarray(lat_deg, dtype=np.float64))
    lon_deg = np.atleast_1d(np.asarray(lon_deg, dtype=np.float64))
    pose = track.pose_at(np.atleast_1d(np.asarray(t_us, dtype=np.int64)), latency_ms)
    p_rig = pose_points_to_rig(rig, pose, lat_deg, lon_deg, z_ground_m)
    uv, status = rig_to_pixel(cam, p_rig)
    pose_status = np.broadcast_to(pose.status, status.shape)
    status = np.where(pose_status != st.OK, pose_status, status).astype(np.uint8)
    range_m = np.hypot(p_rig[:, 0] - cam.t_rig_m[0], p_rig[:, 1] - cam.t_rig_m[1])
    return uv, status, range_m


def seen_by_cameras(
    rig, track, e_utm33, n_utm33, cameras=None, max_range_m: float = 30.0, step_s: float = 0.2
) -> np.ndarray:
    """True for each point (EPSG:25833) that some camera saw, inside its image, off the car mask and within
    `max_range_m`, at some time along the track sampled every `step_s` seconds."""
    lat, lon = geodesy.latlon_from_utm33(np.asarray(e_utm33, float), np.asarray(n_utm33, float))
    seen = np.zeros(len(lat), dtype=bool)
    if len(lat) == 0:
        return seen
    names = list(rig.cameras) if cameras is None else list(cameras)
    times = np.arange(track.t_us[0], track.t_us[-1] + 1, int(step_s * 1e6), dtype=np.int64)
    for t in times:
        for name in names:
            uv, status, rng = world_to_pixel(rig, track, name, t, lat, lon)
            ok = (status == st.OK) & (rng <= max_range_m)
            if ok.any():
                ok[ok] = ~on_car_mask(rig.camera(name), uv[ok])
                seen |= ok
    return seen


def camera_view(rig, track, camera: str, t_us: int, latency_ms: float = 0.0) -> dict | None:
    """Where a camera is and looks at frame time `t_us`, for the map: `lat, lon` of the camera centre, the
    vehicle's `heading_deg`, the optical axis' ground `azimuth_deg` (clockwise from north), `hfov_deg` and the
    GNSS antenna's `gnss_lat, gnss_lon`, `speed_mps`. None when there is no pose at that time."""
    from geoloc.world import level_to_enu

    cam = rig.camera(camera)
    pose = track.pose_at(np.atleast_1d(np.asarray(t_us, dtype=np.int64)), latency_ms)
    if pose.status[0] != st.OK:
        return None
    lever = np.asarray(rig.gnss_lever_arm_rig_m, dtype=np.float64)
    c = np.asarray(cam.t_rig_m, dtype=np.float64)
    p, r = pose.pitch_deg[0], pose.roll_deg[0]
    cx, cy, _ = rig_to_level(c[0], c[1], c[2], p, r)
    lx, ly, _ = rig_to_level(lever[0], lever[1], lever[2], p, r)
    de, dn = level_to_enu(cx - lx, cy - ly, pose.heading_deg[0])
    lat, lon = geodesy.latlon_from_enu(pose.lat_deg[0], pose.lon_deg[0], de, dn)
    heading = float(pose.heading_deg[0])
    return {"lat": float(np.asarray(lat).ravel()[0]), "lon": float(np.asarray(lon).ravel()[0]),
            "heading_deg": heading, "azimuth_deg": float((heading - cam.yaw_deg) % 360.0),
            "hfov_deg": float(cam.model.hfov_deg), "gnss_lat": float(pose.lat_deg[0]),
            "gnss_lon": float(pose.lon_deg[0]), "speed_mps": float(pose.speed_mps[0])}


def ground_rings_latlon(lat_deg: float, lon_deg: float, radii_m, step_deg: float = 3.0):
    """Circles on the ground of `radii_m` metres around (lat_deg, lon_deg), a point every `step_deg` clockwise
    from north: `(lat_deg, lon_deg)`, each (len(radii_m), 360 / step_deg). The frame's distance rings."""
    radii_m = np.asarray(radii_m, dtype=np.float64).reshape(-1, 1)
    th = np.radians(np.arange(0, 360, float(step_deg)))
    east_m, north_m = radii_m * np.sin(th), radii_m * np.cos(th)
    return geodesy.destination_local(np.full(east_m.shape, float(lat_deg)), np.full(east_m.shape, float(lon_deg)),
                                     east_m, north_m)


def fov_wedge_latlon(lat_deg: float, lon_deg: float, azimuth_deg: float, hfov_deg: float, range_m: float = 25.0,
                     step_deg: float = 4.0):
    """The far arc of the ground sector a camera at (lat_deg, lon_deg) sees, `range_m` away along ground
    azimuths `azimuth_deg` +- hfov/2 (hfov clipped to 1..358 deg), a point at most every `step_deg`, in
    increasing azimuth (left edge to right edge, clockwise): `(lat_deg, lon_deg)` arrays. The map's view wedge is
    this arc closed at the camera (`camera_view` gives the camera's position, azimuth and hfov)."""
    fov = float(min(max(hfov_deg, 1.0), 358.0))
    n = max(2, int(np.ceil(fov / step_deg)) + 1)
    az = float(azimuth_deg) + np.linspace(-fov / 2, fov / 2, n)
    lat, lon = geodesy.destination(np.full(n, float(lat_deg)), np.full(n, float(lon_deg)), az,
                                   np.full(n, float(range_m)))
    return np.atleast_1d(lat), np.atleast_1d(lon)
