"""The frame in the 3D canvas: one image node per client, click -> exact pixel, fitting the view, overlays.

The frame is a textured plane `/frame` at the origin, `render_width x render_height` scene units (the image size
in pixels / `SCALE`), its local +x = image right and +y = image down. The camera looks at it from -z with
up = -y, so the image appears upright and fills the canvas (`fit_view`); wheel zoom and right-drag pan work,
Shift+click centres and zooms in 2x, and no-op left-drag handlers on the frame and on a dark surround stop
dragging from orbiting the view away (a view turned by viser's arrow keys snaps back).

Pixels: a click's ray is intersected with the plane (local z = 0), giving continuous image coordinates in which
the top-left pixel spans [0, 1); the DriveWorks pixel (centres at integers, top-left corner at (-0.5, -0.5)) is
that minus 0.5. Overlays are children of the image node, in the same local coordinates, slightly in front.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import viser
import viser.transforms as vtf

from annotator import jpeg
from annotator.overlays import Layer

SCALE = 1000.0  # image pixels per scene unit
OVERLAY_Z = -0.002  # overlays float just in front of the frame (the camera is on the -z side)
VIEW_DISTANCE = 2.0
NODE = "/frame"
BACKDROP = "/backdrop"
BACKDROP_SIZE = 100.0  # scene units around the frame
# label side -> (x offset sign, y offset sign, label anchor); image y grows downwards
LABEL_SIDES = {"upper-right": (1, -1, "bottom-left"), "lower-right": (1, 1, "top-left"),
               "upper-left": (-1, -1, "bottom-right"), "lower-left": (-1, 1, "top-right"),
               "centre": (0, 0, "center-center")}


class FrameGeometry:
    """Pixel <-> node-local coordinates for a W x H image."""

    def __init__(self, width: int, height: int):
        self.width = int(width)
        self.height = int(height)
        self.rw = self.width / SCALE
        self.rh = self.height / SCALE

    def local(self, uv_px) -> np.ndarray:
        """DriveWorks pixels (N,2) -> node-local points (N,3) on the overlay plane."""
        uv = np.asarray(uv_px, dtype=float).reshape(-1, 2)
        x = (uv[:, 0] + 0.5) / self.width * self.rw - self.rw / 2
        y = (uv[:, 1] + 0.5) / self.height * self.rh - self.rh / 2
        return np.stack([x, y, np.full(len(uv), OVERLAY_Z)], axis=1)

    def px_to_scene(self, px: float) -> float:
        return px * self.rw / self.width


def pixel_from_ray(ray_origin, ray_direction, wxyz, position, geom: FrameGeometry) -> tuple[float, float] | None:
    """DriveWorks pixel (u, v) where a world ray meets the image plane of a node at pose (wxyz, position); None
    when the ray is parallel to or points away from the plane. Not clipped to the image."""
    R = vtf.SO3(np.asarray(wxyz, dtype=float)).as_matrix()
    o = R.T @ (np.asarray(ray_origin, dtype=float) - np.asarray(position, dtype=float))
    d = R.T @ np.asarray(ray_direction, dtype=float)
    if abs(d[2]) < 1e-12:
        return None
    s = -o[2] / d[2]
    if s <= 0:
        return None
    x, y = o[0] + s * d[0], o[1] + s * d[1]
    u_cont = (x / geom.rw + 0.5) * geom.width  # top-left pixel spans [0, 1)
    v_cont = (y / geom.rh + 0.5) * geom.height
    return float(u_cont - 0.5), float(v_cont - 0.5)


def fit_fov(geom: FrameGeometry, aspect: float, distance: float = VIEW_DISTANCE) -> float:
    """Vertical field of view that shows the whole frame in a canvas of `aspect` (width / height)."""
    half = max(geom.rh / 2, geom.rw / 2 / max(aspect, 1e-3))
    return 2 * math.atan(half * 1.01 / distance)


def fit_view(client: viser.ClientHandle, geom: FrameGeometry) -> None:
    aspect = client.camera.aspect if client.camera.aspect else 16 / 9
    with client.atomic():
        client.camera.up_direction = (0.0, -1.0, 0.0)
        client.camera.position = (0.0, 0.0, -VIEW_DISTANCE)
        client.camera.look_at = (0.0, 0.0, 0.0)
        client.camera.fov = fit_fov(geom, aspect)


class FrameView:
    """One client's frame node and overlays. `on_pixel(u, v)` is called for clicks on the frame."""

    def __init__(self, client: viser.ClientHandle, geom: FrameGeometry, first_jpeg: bytes, on_pixel,
                 on_probe=None, queue_pixel=None):
        self.client = client
        self.scene = client.scene
        self.geom = geom
        self.on_pixel = on_pixel
        # queue_pixel(u, v, t0): a browser's click, queued to run after the tab's earlier ones (from viser's event
        # loop, see `clicked`; it must not block); `handle_click` runs on_pixel at once (tests)
        self.queue_pixel = queue_pixel if queue_pixel is not None else on_pixel
        self.on_probe = on_probe  # Alt+click: on_probe(u, v) tells what is under the pixel, stores nothing
        self.lock = threading.RLock()
        self.mode = ""
        self._nodes: dict = {}  # overlay node name -> handle
        self._kinds: dict[str, str] = {}
        self.fitted_aspect = 0.0
        self._moved_at = 0.0
        self.image = jpeg.add_jpeg_image(self.scene, NODE, first_jpeg, geom.rw, geom.rh, cast_shadow=False,
                                         receive_shadow=False)
        self.image.on_click(self.clicked)
        self.image.on_click(modifier="shift")(self.handle_zoom)
        self.image.on_click(modifier="alt")(self.handle_probe)
        self.image.on_drag("left")(self._no_orbit)
        self.backdrop: list = []
        self._make_backdrop()

    def _make_backdrop(self) -> None:
        """A dark surround far larger than the frame (four strips, so nothing is drawn twice behind the frame):
        a drag beside the frame does not orbit the view away either, and a click there says "outside the image"."""
        for b in self.backdrop:
            b.remove()
        self.backdrop = []
        g, big = self.geom, BACKDROP_SIZE
        strips = {"top": ((0.0, -(big + g.rh) / 2), (big * 2, big)),
                  "bottom": ((0.0, (big + g.rh) / 2), (big * 2, big)),
                  "left": ((-(big + g.rw) / 2, 0.0), (big, g.rh)),
                  "right": (((big + g.rw) / 2, 0.0), (big, g.rh))}
        dark = np.full((2, 2, 3), 38, np.uint8)
        for side, ((x, y), (w, h)) in strips.items():
            b = self.scene.add_image(f"{BACKDROP}_{side}", dark, w, h, format="png", position=(x, y, 0.0),
                                     cast_shadow=False, receive_shadow=False)
            b.on_click(self.clicked)
            b.on_click(modifier="shift")(self.handle_zoom)
            b.on_click(modifier="alt")(self.handle_probe)
            b.on_drag("left")(self._no_orbit)
            self.backdrop.append(b)

    @staticmethod
    def _no_orbit(event) -> None:
        """Dragging on the frame does nothing (so it never orbits the view away from the frame)."""

    async def clicked(self, event) -> None:
        """viser's click callback. A coroutine without an `await`: viser runs it on its event loop, to the end, in
        the order the browser's messages came (a plain callback would go to viser's thread pool, where two quick
        clicks run at once in either order). It only finds the pixel and queues the click (`queue_pixel`)."""
        t0 = time.perf_counter()
        px = pixel_from_ray(event.ray_origin, event.ray_direction, self.image.wxyz, self.image.position, self.geom)
        if px is not None:
            self.queue_pixel(px[0], px[1], t0)

    def handle_click(self, event) -> None:
        """A click on the frame (or beside it, on the backdrop): the pixel where the ray meets the frame's plane."""
        t0 = time.perf_counter()
        px = pixel_from_ray(event.ray_origin, event.ray_direction, self.image.wxyz, self.image.position, self.geom)
        if px is None:
            return
        self.on_pixel(px[0], px[1], t0)

    def handle_probe(self, event) -> None:
        """Alt+click: the pixel and the ground distance under it (viser 1.1.1 sends no pointer-move events, so the
        readout follows Alt+clicks, not the moving pointer)."""
        px = pixel_from_ray(event.ray_origin, event.ray_direction, self.image.wxyz, self.image.position, self.geom)
        if px is not None and self.on_probe is not None:
            self.on_probe(px[0], px[1])

    def handle_zoom(self, event) -> None:
        """Shift+click: centre the view on that point and zoom in 2x (F fits the whole frame again)."""
        o = np.asarray(event.ray_origin, float)
        d = np.asarray(event.ray_direction, float)
        if abs(d[2]) < 1e-12:
            return
        p = o + (-o[2] / d[2]) * d  # on the frame's plane z = 0
        cam = self.client.camera
        dist = max(abs(float(cam.position[2])) / 2, 0.02)
        self._moved_at = time.monotonic()
        with self.client.atomic():
            cam.position = (float(p[0]), float(p[1]), -dist)
            cam.look_at = (float(p[0]), float(p[1]), 0.0)

    def set_geometry(self, geom: FrameGeometry) -> None:
        if (geom.width, geom.height) != (self.geom.width, self.geom.height):
            self.geom = geom
            self.image.render_width = geom.rw
            self.image.render_height = geom.rh
            self._make_backdrop()

    def show(self, data: bytes) -> None:
        with self.lock:
            self.mode = jpeg.set_jpeg(self.image, data)

    def maybe_refit(self) -> bool:
        """Fit the view when the canvas aspect changed (the panel docks after connect), or when the view was
        turned away from the frame (viser's arrow keys rotate the camera): then the whole frame is shown again."""
        cam = self.client.camera
        aspect = cam.aspect
        if aspect and abs(aspect - self.fitted_aspect) / aspect > 0.01:
            self.fit()
            return True
        if time.monotonic() - self._moved_at < 1.0:
            return False  # our own move is still arriving (position and look-at come in separate messages)
        try:
            d = np.asarray(cam.look_at, float) - np.asarray(cam.position, float)
            up = np.asarray(cam.up_direction, float)
        except (AssertionError, AttributeError):
            return False
        n = np.linalg.norm(d)
        if n > 0 and (d[2] / n < 0.9998 or up[1] > -0.9998):  # more than ~1 degree off the frame's axis
            self.fit()
            return True
        return False

    def label_scale(self, default: float = 2.5) -> float:
        """Image pixels per screen pixel at the current zoom (the camera looks straight at the frame)."""
        cam = self.client.camera
        try:
            d = abs(float(cam.position[2]))
            h = float(cam.image_height)
            s = 2 * d * math.tan(float(cam.fov) / 2) * SCALE / h
        except (AssertionError, AttributeError, TypeError, ZeroDivisionError, ValueError):
            return default
        return s if math.isfinite(s) and s > 0 else default

    def fit(self) -> None:
        self.fitted_aspect = self.client.camera.aspect or 0.0
        self._moved_at = time.monotonic()
        fit_view(self.client, self.geom)

    # -- overlays --------------------------------------------------------------------------------------
    def _wanted(self, layers: list[Layer]) -> dict[str, tuple]:
        """node name -> (kind, data) for the layers, in node-local coordinates."""
        g = self.geom
        out: dict[str, tuple] = {}
        for L in layers:
            base = f"{NODE}/ov_{L.name}"
            color = np.array(L.color, dtype=np.uint8)
            pts = np.asarray(L.points, float).reshape(-1, 2)
            if len(pts) and L.marker == "dot":
                out[f"{base}/pts"] = ("points", g.local(pts).astype(np.float32), color, g.px_to_scene(L.size_px))
            elif len(pts) and L.marker in ("cross", "ring"):
                out[f"{base}/marks"] = ("lines", self._marker_segments(pts, L).astype(np.float32), color)
            segs = np.asarray(L.segments, float).reshape(-1, 2, 2)
            if len(segs):
                out[f"{base}/lines"] = ("lines", g.local(segs.reshape(-1, 2)).reshape(-1, 2, 3).astype(np.float32),
                                        color)
            if L.label_boxes is not None:  # placed by `overlays.place_labels`: beside the point, with a leader
                for i, box in enumerate(L.label_boxes):  # hung at the leader's end (the label's real width
                    if L.labels[i] and np.isfinite(box).all():  # is a little less than the box estimated)
                        end = L.leaders[i][1] if np.isfinite(L.leaders[i]).all() else (box[:2] + box[2:]) / 2
                        out[f"{base}/label{i}"] = ("label", L.labels[i], g.local(end)[0], L.label_anchors[i])
                lead = L.leaders[np.isfinite(L.leaders).all(axis=(1, 2))] if L.leaders is not None else []
                if len(lead):
                    out[f"{base}/leaders"] = ("lines", g.local(lead.reshape(-1, 2)).reshape(-1, 2, 3)
                                              .astype(np.float32), color, 1.0)
                continue
            sx, sy, anchor = LABEL_SIDES.get(L.label_side, LABEL_SIDES["upper-right"])
            for i, text in enumerate(L.labels[: len(pts)]):
                if text:
                    pos = g.local(pts[i] + np.array([sx * L.size_px * 0.6, sy * L.size_px * 0.6]))[0]
                    out[f"{base}/label{i}"] = ("label", text, pos, anchor)
        return out

    def draw(self, layers: list[Layer]) -> int:
        """Make the overlays show `layers`, touching only what changed (updates are far cheaper for the
        browser than new nodes). Returns the number of overlay nodes."""
        wanted = self._wanted(layers)
        with self.lock, self.client.atomic():
            for name in [n for n in self._nodes if n not in wanted or self._kinds.get(n) != wanted[n][0]]:
                try:
                    self._nodes.pop(name).remove()
                except (RuntimeError, KeyError):
                    pass
            for name, (kind, *data) in wanted.items():
                h = self._nodes.get(name)
                if kind == "points":
                    pts, color, size = data
                    if h is None:
                        h = self.scene.add_point_cloud(name, pts, color, point_size=size, point_shape="circle",
                                                       point_shading="flat", precision="float32")
                    else:
                        if h.points.shape != pts.shape or not np.array_equal(h.points, pts):
                            h.colors = color
                            h.points = pts
                elif kind == "lines":
                    segs, color, *thick = data
                    colors = np.broadcast_to(color, segs.shape).copy()
                    if h is None:
                        h = self.scene.add_line_segments(name, segs, colors, thickness=thick[0] if thick else 2.0,
                                                         thickness_units="screen")
                    elif h.points.shape != segs.shape or not np.array_equal(h.points, segs):
                        h.points = segs
                        h.colors = colors
                else:
                    text, pos, anchor = data
                    if h is None:
                        h = self.scene.add_label(name, text, position=pos, anchor=anchor, font_screen_scale=0.9)
                    else:
                        if h.text != text:
                            h.text = text
                        if not np.allclose(h.position, pos):
                            h.position = pos
                        if h.anchor != anchor:
                            h.anchor = anchor
                self._nodes[name] = h
                self._kinds[name] = kind
            for name in list(self._kinds):
                if name not in self._nodes:
                    del self._kinds[name]
        return len(self._nodes)

    def _marker_segments(self, pts: np.ndarray, L: Layer) -> np.ndarray:
        g = self.geom
        r = L.size_px / 2
        if L.marker == "cross":
            offs = np.array([((-r, 0), (r, 0)), ((0, -r), (0, r))], float)
        else:  # ring: 16-gon
            a = np.linspace(0, 2 * np.pi, 17)
            ring = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
            offs = np.stack([ring[:-1], ring[1:]], axis=1)
        segs = pts[:, None, None, :] + offs[None]  # (points, segments per marker, 2 ends, 2)
        return g.local(segs.reshape(-1, 2)).reshape(-1, 2, 3)
