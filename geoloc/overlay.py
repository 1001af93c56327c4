"""World points drawn over one camera frame: ONE projection for every point of a frame's overlays, and how far
from the camera each kind is drawn.

A frame's overlays (the app's `annotator.overlays`) are ground points: NVDB signs, fused estimates and their
uncertainty ellipses, ground rings, CPOS truth, the selected object's clicks in other frames. `ProjectionBatch`
collects them all, places each at its height (on the local ground, `geoloc.triangulate.z_ground_m_at`; a 3D
estimate at its height; CPOS truth on the road under it, `surveyed_z_ground_m_at`) and projects them with one
`geoloc.project.world_to_pixel` call; `points` keeps those in the image within a range of the camera.

    batch = ProjectionBatch(rig, track, "C3_tricam120", t_us, latency_ms)
    sl = batch.add(lat, lon)                 # a slice of the batch
    batch.run()
    uv, ok = batch.points(sl)                # ok: in the image and within NEAR_M of the camera
"""

from __future__ import annotations

import numpy as np

from geoloc import geodesy
from geoloc import status as st
from geoloc.project import world_to_pixel
from geoloc.triangulate import surveyed_z_ground_m_at, z_ground_m_at

NEAR_M = 30.0  # metres from the camera: ground points beyond are not drawn on a frame (nor in the map's camera wedge)
SELECTED_NEAR_M = 200.0  # the selected object's own points and the worklist's sign: as far as the image shows them
ELLIPSE_NEAR_M = NEAR_M + 5.0  # other objects' ellipses: of the objects this close to the car (horizontal metres)
RINGS_M = (5.0, 10.0, 15.0)  # ground-distance rings around the camera
MAX_OTHER_DOTS = 400  # the selected object's clicks in other frames drawn at most (evenly chosen beyond)
MAX_HERE_MARKERS = 200  # its clicks in this frame drawn at most (the newest)


def thin_evenly(index: np.ndarray, n_max: int) -> np.ndarray:
    """At most `n_max` of `index`, evenly spread over it (first and last kept)."""
    if len(index) <= n_max:
        return index
    return index[np.linspace(0, len(index) - 1, n_max).round().astype(int)]


def within_m(lat0: float, lon0: float, lat, lon, max_m: float) -> np.ndarray:
    """Which of the points (lat, lon) are within `max_m` horizontal metres of (lat0, lon0) (local ENU)."""
    e, n = geodesy.enu_from_latlon(lat0, lon0, np.asarray(lat, float), np.asarray(lon, float))
    return np.hypot(e, n) <= max_m


class ProjectionBatch:
    """All ground points of one frame's overlays, projected with ONE `world_to_pixel` call (module docstring)."""

    def __init__(self, rig, track, camera: str, t_us: int, latency_ms: float):
        self.rig, self.track, self.camera, self.t_us, self.latency_ms = rig, track, camera, t_us, latency_ms
        self._lat: list[np.ndarray] = []
        self._lon: list[np.ndarray] = []
        self._h: list[np.ndarray] = []
        self._n = 0
        self._z: dict[int, np.ndarray] = {}  # first index -> z_ground_m of points added by `add_surveyed`
        self.uv = self.status = self.rng = None

    def add(self, lat, lon, height_m=None) -> slice:
        """Points on the ground plane, or at `height_m` in the track's height system (NaN: on the ground plane)."""
        lat = np.atleast_1d(np.asarray(lat, float))
        lon = np.atleast_1d(np.asarray(lon, float))
        sl = slice(self._n, self._n + lat.size)
        self._lat.append(lat)
        self._lon.append(lon)
        self._h.append(np.full(lat.size, np.nan) if height_m is None else
                       np.broadcast_to(np.asarray(height_m, float), lat.shape).astype(float))
        self._n += lat.size
        return sl

    def add_surveyed(self, lat, lon, height_m, height_above_road_m=None) -> slice:
        """Surveyed points (CPOS truth): standing on the road under them at their height above it, as the car sees
        them (`geoloc.triangulate.surveyed_z_ground_m_at`), not through the track's heights at this frame."""
        lat = np.atleast_1d(np.asarray(lat, float))
        if height_m is None and height_above_road_m is None:
            return self.add(lat, lon)
        h = np.full(lat.size, np.nan) if height_m is None else np.asarray(height_m, float)
        z = surveyed_z_ground_m_at(self.rig, self.track, self.t_us, lat, lon, h, height_above_road_m,
                                   self.latency_ms)
        sl = self.add(lat, lon)
        self._z[sl.start] = z
        return sl

    def add_offsets(self, lat0, lon0, east, north) -> slice:
        """Points `east`, `north` metres (local ENU) from (lat0, lon0), e.g. an ellipse's outline."""
        lat, lon = geodesy.destination_local(np.broadcast_to(lat0, np.shape(east)),
                                             np.broadcast_to(lon0, np.shape(east)), east, north)
        return self.add(lat, lon)

    def run(self) -> None:
        """Project every point added (once)."""
        if self._n == 0:
            self.uv, self.status, self.rng = np.zeros((0, 2)), np.zeros(0, np.uint8), np.zeros(0)
            return
        lat, lon, h = np.concatenate(self._lat), np.concatenate(self._lon), np.concatenate(self._h)
        z = z_ground_m_at(self.rig, self.track, self.t_us, h, self.latency_ms) if np.isfinite(h).any() \
            else np.zeros(len(h))
        for start, zs in self._z.items():  # surveyed points: their own heights above the road
            z[start:start + len(zs)] = zs
        self.uv, self.status, self.rng = world_to_pixel(self.rig, self.track, self.camera, self.t_us, lat, lon, z,
                                                        self.latency_ms)

    def points(self, sl: slice, near: float = NEAR_M):
        """(uv, ok): ok = in the image, finite, within `near` metres of the camera."""
        uv = self.uv[sl]
        ok = (self.status[sl] == st.OK) & np.isfinite(uv).all(axis=1) & (self.rng[sl] <= near)
        return uv, ok

    def closed_polyline(self, sl: slice) -> np.ndarray:
        """Segments between consecutive (closed) points that are both in the image."""
        uv = self.uv[sl]
        good = (self.status[sl] == st.OK) & np.isfinite(uv).all(axis=1)
        a = np.arange(len(uv))
        b = (a + 1) % len(uv)
        keep = good[a] & good[b]
        return np.stack([uv[a[keep]], uv[b[keep]]], axis=1)
