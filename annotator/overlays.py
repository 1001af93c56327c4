"""What to draw on top of a frame, in image pixels: projected by `geoloc.overlay.ProjectionBatch` (one call per frame).

Each layer is a set of pixel points (with optional labels) and pixel line segments, in the DriveWorks
convention. `annotator.frame_view` turns them into viser nodes under the image node. World points (NVDB signs,
fused estimates, the uncertainty ellipse, the ground rings) are placed on the ground (height 0 above the local
ground; a 3D estimate at its height), CPOS truth on the road under it at its height above the road
(`geoloc.triangulate.surveyed_z_ground_m_at`), and projected through the camera model at the frame's pose, so a
misplaced NVDB sign visibly stands off its pole. Only points within `geoloc.overlay.NEAR_M` of the camera, inside
the image, are drawn.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from annotator.state import ClientState
from annotator.text import plain
from geoloc import status as st
from geoloc.locate import ellipse_outline_enu
from geoloc.overlay import (
    ELLIPSE_NEAR_M,
    MAX_HERE_MARKERS,
    MAX_OTHER_DOTS,
    RINGS_M,
    SELECTED_NEAR_M,
    ProjectionBatch,
    thin_evenly,
    within_m,
)
from geoloc.project import ground_rings_latlon

COLORS = {
    "obs_here": (255, 220, 0),  # this frame's clicks of the selected object
    "obs_other": (255, 170, 60),  # the selected object's clicks in other frames, projected
    "fused_sel": (255, 60, 200),
    "estimates": (200, 90, 255),
    "truth": (40, 230, 90),
    "nvdb": (40, 170, 255),
    "ellipse": (255, 60, 200),
    "rings": (230, 230, 230),
    "proposals": (0, 235, 255),  # where geoloc.assist found the selected object's base in this frame
    "worklist": (255, 255, 255),  # the NVDB sign the tab's worklist is on (drawn whatever the NVDB switch says)
}
LEGEND = [("obs_here", "+", "clicks of the selected object in this frame (label: ground distance from the camera, "
                         "±1σ)"),
          ("obs_other", "●", "its clicks in other frames, projected here"),
          ("fused_sel", "○", "the selected object's fused position"), ("ellipse", "◯", "its 95 % uncertainty ellipse"),
          ("estimates", "●", "other objects' fused positions"), ("truth", "+", "CPOS truth"),
          ("nvdb", "●", "NVDB sign point"), ("rings", "—", "ground distance 5 / 10 / 15 m"),
          ("proposals", "◯", "proposed base of the selected object in this frame (A: accept all, Enter: accept, "
                             "Del: reject)"),
          ("worklist", "◯", "the NVDB sign the worklist is on (G next, P not present, O skip)")]


def legend_markdown() -> str:
    """The legend, each symbol in its overlay colour (our own static HTML: nothing from users in it)."""
    lines = []
    for key, sym, text in LEGEND:
        r, g, b = COLORS[key]
        lines.append(f'<span style="color:#{r:02x}{g:02x}{b:02x};font-weight:bold">{sym}</span> {text}')
    return "  \n".join(lines)


@dataclass
class Layer:
    name: str
    color: tuple[int, int, int]
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    labels: list[str] = field(default_factory=list)
    segments: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))
    marker: str = "dot"  # dot | cross | ring
    size_px: float = 10.0
    label_side: str = "upper-right"  # where labels go, so labels of different layers at one spot do not collide
    # filled by `place_labels`: per label its box (x0, y0, x1, y1) in image pixels (NaN: not placed) and the leader
    # line from the edge of its point's clear zone to the box (NaN: none, e.g. a ring label sitting on its ring)
    label_boxes: np.ndarray | None = None
    leaders: np.ndarray | None = None
    label_anchors: list[str] = field(default_factory=list)  # the box's corner/edge at the leader's end (viser's)


def compute(flow, state: ClientState) -> list[Layer]:
    """All enabled layers for `state`'s current camera and frame, from `flow` (the `SessionWorkflow`).

    One function on purpose (~90 lines): phase 1 collects every ground point of the frame so that one
    `world_to_pixel` call projects them all, phase 2 reads the slices back into layers; split, the dozen slices and
    objects would travel between the halves as arguments."""
    cam, frame = state.camera, state.frame
    t_us = flow.frame_t_us(cam, frame)
    on = state.overlays
    view = flow.view()
    sel = state.selected if view.object(state.selected) is not None else None
    B = ProjectionBatch(flow.rig, flow.track, cam, t_us, flow.latency_ms)
    pose = flow.track.pose_at(np.array([t_us]), flow.latency_ms)
    have_pose = pose.status[0] == st.OK

    # -- phase 1: every ground point to project -------------------------------------------------------
    rings = []
    if on.get("rings") and have_pose:
        ring_lat, ring_lon = ground_rings_latlon(pose.lat_deg[0], pose.lon_deg[0], RINGS_M)
        rings = [(r, B.add(la, lo)) for r, la, lo in zip(RINGS_M, ring_lat, ring_lon, strict=True)]
    truth = flow.truth if on.get("truth") else None
    truth_sl = B.add_surveyed(truth["lat"], truth["lon"], truth.get("h"), truth.get("height_above_road_m")) \
        if truth is not None else None
    nvdb_sl = B.add(flow.nvdb["lat"], flow.nvdb["lon"]) if on.get("nvdb") and flow.nvdb is not None else None
    work = flow.worklist_position(state.worklist_nvdb) if state.worklist_nvdb else None
    work_sl = B.add(work[0], work[1]) if work is not None else None
    others = [f for f in view.fused.values() if f.object_id != sel] if on.get("estimates") else []
    others_sl = B.add([f.lat for f in others], [f.lon for f in others], [f.height_m for f in others]) if others \
        else None
    other_ell = []
    if others and on.get("ellipse") and sel is None and have_pose:
        near = within_m(pose.lat_deg[0], pose.lon_deg[0], [f.lat for f in others], [f.lon for f in others],
                        ELLIPSE_NEAR_M)
        for f, ok in zip(others, near, strict=True):
            if ok:
                other_ell.append(B.add_offsets(f.lat, f.lon, *ellipse_outline_enu(*f.cov)))
    f_sel = view.fused.get(sel) if sel is not None else None
    here = None
    other_sl = fused_sl = ell_sl = None
    if sel is not None and on.get("observations"):
        obs = view.observations_of(sel)  # numpy columns: no loop over the object's observations
        at = (obs["camera"] == cam) & (obs["frame"] == frame)
        here_i = np.flatnonzero(at)[-MAX_HERE_MARKERS:]  # the newest: hundreds of clicks on one base look alike
        here = {k: obs[k][here_i] for k in ("u", "v", "status", "range_m", "cov_ee", "cov_nn")}
        elsewhere = np.flatnonzero(~at & (obs["status"] == "ok"))
        elsewhere = thin_evenly(elsewhere, MAX_OTHER_DOTS)  # they sit on one base, and each costs every redraw
        if len(elsewhere):
            other_sl = B.add(obs["lat"][elsewhere], obs["lon"][elsewhere])
        if f_sel is not None:
            fused_sl = B.add(f_sel.lat, f_sel.lon, f_sel.height_m)  # the 3D point where there is one
    if sel is not None and on.get("ellipse") and f_sel is not None:
        ell_sl = B.add_offsets(f_sel.lat, f_sel.lon, *ellipse_outline_enu(*f_sel.cov))
    B.run()

    # -- phase 2: layers --------------------------------------------------------------------------------
    layers: list[Layer] = []
    if rings:
        width = flow.rig.camera(cam).model.width
        segs, pts, labels = [], [], []
        for r, sl in rings:
            sg = B.closed_polyline(sl)
            if len(sg):
                segs.append(sg)
                pts.append(sg[np.argmin(np.abs(sg[:, 0, 0] - width / 2)), 0])  # label where it crosses the middle
                labels.append(f"{r:g} m")
        layers.append(Layer("rings", COLORS["rings"], np.array(pts).reshape(-1, 2), labels,
                            np.concatenate(segs) if segs else np.zeros((0, 2, 2)), marker="none",
                            label_side="centre"))
    if truth_sl is not None:
        uv, ok = B.points(truth_sl)
        ids = flow.truth["object_id"].to_numpy()
        layers.append(Layer("truth", COLORS["truth"], uv[ok], [f"truth {plain(i, 20)}" for i in ids[ok]],
                            marker="cross", size_px=14, label_side="upper-left"))
    if nvdb_sl is not None:
        nvdb = flow.nvdb
        uv, ok = B.points(nvdb_sl)
        # the worklist's sign has the worklist's label (its id and code): one label per point, not two
        labels = ["" if work is not None and str(i) == str(state.worklist_nvdb) else
                  f"NVDB {plain(c, 20)}" + ("" if g else " (road centre)")
                  for i, c, g in zip(nvdb["nvdb_id"][ok], nvdb["code"][ok], nvdb["own_geometry"][ok], strict=True)]
        layers.append(Layer("nvdb", COLORS["nvdb"], uv[ok], labels, marker="dot", size_px=12,
                            label_side="lower-left"))
    if work_sl is not None:
        uv, ok = B.points(work_sl, near=SELECTED_NEAR_M)
        layers.append(Layer("worklist", COLORS["worklist"], uv[ok],
                            [f"NVDB {plain(state.worklist_nvdb, 12)} {plain(work[2], 16)}".strip()] if ok.any() else [],
                            marker="ring", size_px=30, label_side="upper-right"))
    if others_sl is not None:
        uv, ok = B.points(others_sl)
        labels = [f"#{f.object_id} {plain(view.objects[f.object_id].sign_code, 12)}".strip()
                  for f, good in zip(others, ok, strict=True) if good]
        layers.append(Layer("estimates", COLORS["estimates"], uv[ok], labels, marker="dot", size_px=9))
        if other_ell:
            segs = [B.closed_polyline(sl) for sl in other_ell]
            layers.append(Layer("ellipses", COLORS["ellipse"], segments=np.concatenate(segs), marker="none"))
    if here is not None and len(here["u"]):
        sigma = np.sqrt(here["cov_ee"] + here["cov_nn"])
        # from the camera; the ground plane's answer, which for a base off the road the 3D fit contradicts
        dz = f_sel.height_above_road_m if f_sel is not None and f_sel.disagrees else np.nan
        off = f" (ground plane; 3D: {abs(dz):.2f} m {'below' if dz < 0 else 'above'} the road)" \
            if np.isfinite(dz) else ""
        labels = [(f"{here['range_m'][i]:.1f} m, ±{sigma[i]:.2f} m{off}" if here["status"][i] == "ok" else "?")
                  if i < MAX_LABELS_PER_LAYER else "" for i in range(len(here["u"]))]
        layers.append(Layer("obs_here", COLORS["obs_here"], np.stack([here["u"], here["v"]], axis=1), labels,
                            marker="cross", size_px=16))
    if sel is not None and on.get("observations"):
        props = flow.proposals_of(sel)
        props = props[(props["camera"] == cam) & (props["frame"] == frame)]
        if len(props):  # image pixels already: nothing to project
            layers.append(Layer("proposals", COLORS["proposals"], props[["u", "v"]].to_numpy(float), [],
                                marker="ring", size_px=14))
    if other_sl is not None:
        uv, ok = B.points(other_sl, near=SELECTED_NEAR_M)
        layers.append(Layer("obs_other", COLORS["obs_other"], uv[ok], [], marker="dot", size_px=5))
    if fused_sl is not None:
        uv, ok = B.points(fused_sl, near=SELECTED_NEAR_M)
        layers.append(Layer("fused_sel", COLORS["fused_sel"], uv[ok],
                            [f"#{sel} fused ±{f_sel.sigma_m:.2f} m ({f_sel.n_obs} obs)"] if ok.any() else [],
                            marker="ring", size_px=20, label_side="lower-right"))
    if ell_sl is not None:
        layers.append(Layer("ellipse", COLORS["ellipse"], segments=B.closed_polyline(ell_sl), marker="none"))
    return layers


# -- label placement: beside the point, with a leader line, never on a point someone wants to click ----------------
# Labels are drawn at a fixed size on the screen; their size in image pixels is estimated with `scale` (image pixels
# per screen pixel: about 2.5 with the whole 1920 px frame fitted to a 1600x900 window, less when zoomed in).
LABEL_CHAR_PX = 6.5  # screen pixels per character (viser's label font at font_screen_scale 0.9), generous
LABEL_PAD_PX = 10.0  # screen pixels: the label's background box beyond its text
LABEL_LINE_PX = 17.0  # screen pixels: one line of label
CLEAR_PX = 14.0  # screen pixels: no label within this radius of any drawn point (the base stays clickable)
LEADER_PX = (22.0, 40.0, 62.0, 90.0, 125.0, 170.0, 230.0)  # screen pixels from the point to the label, nearest first
# preferred direction of each layer's labels (image y grows downwards), so layers at one base start apart
DIRECTIONS = {"upper-left": (-1, -1), "upper-right": (1, -1), "lower-left": (-1, 1), "lower-right": (1, 1),
              "left": (-1, 0), "right": (1, 0), "up": (0, -1), "down": (0, 1)}
LAYER_SIDE = {"obs_here": "right", "fused_sel": "lower-right", "truth": "upper-left", "nvdb": "left",
              "estimates": "upper-right"}
# the label's anchor (viser's names) at its leader's end, by direction: a label going up hangs by its bottom edge
VERTICAL = {-1: "bottom", 0: "center", 1: "top"}
HORIZONTAL = {-1: "right", 0: "center", 1: "left"}
PLACE_ORDER = ("obs_here", "fused_sel", "worklist", "truth", "nvdb", "estimates")  # first placed = nearest its point


def label_size_px(text: str, scale: float) -> tuple[float, float]:
    """Estimated (width, height) in image pixels of a label showing `text`."""
    return (len(text) * LABEL_CHAR_PX + LABEL_PAD_PX) * scale, LABEL_LINE_PX * scale


def _boxes_at(ends: np.ndarray, d: np.ndarray, w: float, h: float) -> np.ndarray:
    """The boxes (N, 4) of labels whose leaders end at `ends` (N, 2), going in directions `d` (N, 2): each box lies
    beyond its end."""
    x = np.where(d[:, 0] > 0, ends[:, 0], np.where(d[:, 0] < 0, ends[:, 0] - w, ends[:, 0] - w / 2))
    y = np.where(d[:, 1] > 0, ends[:, 1], np.where(d[:, 1] < 0, ends[:, 1] - h, ends[:, 1] - h / 2))
    return np.stack([x, y, x + w, y + h], axis=1)


MAX_EXACT_ANCHORS = 256  # more drawn points than this: their clear zones are checked on a coarser grid
MAX_LABELS_PER_LAYER = 24  # beyond this a layer's points keep their markers but no text (200 clicks in one frame)


def _free_boxes(boxes: np.ndarray, anchors: np.ndarray, r: float, placed: list, size) -> np.ndarray:
    """For candidate label boxes (C, 4): which lie inside the image (of `size`, when given), keep the clear
    radius `r` from every anchor point and overlap no placed box. One array operation for all candidates, so a
    frame crowded with points costs no Python loop over them per candidate."""
    ok = np.ones(len(boxes), dtype=bool)
    if size is not None:
        ok &= (boxes[:, 0] >= 0) & (boxes[:, 1] >= 0) & (boxes[:, 2] <= size[0]) & (boxes[:, 3] <= size[1])
    if len(anchors):
        cx = np.clip(anchors[None, :, 0], boxes[:, None, 0], boxes[:, None, 2])
        cy = np.clip(anchors[None, :, 1], boxes[:, None, 1], boxes[:, None, 3])
        ok &= ~(np.hypot(anchors[None, :, 0] - cx, anchors[None, :, 1] - cy) < r).any(axis=1)
    if placed:
        p = np.asarray(placed)
        ok &= ~((boxes[:, None, 0] < p[None, :, 2]) & (p[None, :, 0] < boxes[:, None, 2])
                & (boxes[:, None, 1] < p[None, :, 3]) & (p[None, :, 1] < boxes[:, None, 3])).any(axis=1)
    return ok


def place_labels(layers: list[Layer], scale: float = 2.5, size: tuple[int, int] | None = None) -> list[Layer]:
    """Give every label a box beside its point and a leader line to it (`Layer.label_boxes`, `Layer.leaders`).

    No box comes within the clear radius of any drawn point of any layer (so the base under a marker stays
    visible and clickable) nor overlaps another box; each label tries its layer's side first, then the other seven
    directions, at three leader lengths, and keeps the first free place (inside the image of `size` (w, h) when
    given). A label with no free place is not shown (NaN box): a hidden label beats one over a base. Ring labels
    ("5 m") sit on their ring where that is free, else slide along it, else are left out."""
    r = r_hit = CLEAR_PX * scale
    anchors = np.concatenate([np.asarray(L.points, float).reshape(-1, 2) for L in layers if L.marker != "none"]
                             or [np.zeros((0, 2))])
    anchors = anchors[np.isfinite(anchors).all(axis=1)]
    if len(anchors) > MAX_EXACT_ANCHORS:  # hundreds of clicks at one base: one anchor per cell of a grid a quarter
        g = r / 4  # of the clear radius, which grows by the rounding (no label comes nearer than asked)
        anchors = np.unique(np.round(anchors / g), axis=0) * g
        r_hit = r + g * np.sqrt(2) / 2
    placed: list[np.ndarray] = []
    order = sorted(layers, key=lambda L: PLACE_ORDER.index(L.name) if L.name in PLACE_ORDER else len(PLACE_ORDER))

    for L in order:
        pts = np.asarray(L.points, float).reshape(-1, 2)
        n = min(len(L.labels), len(pts))
        L.label_boxes = np.full((n, 4), np.nan)
        L.leaders = np.full((n, 2, 2), np.nan)
        L.label_anchors = ["center-center"] * n
        if L.marker != "none":  # the layer's own side at the three shorter lengths first, then every side
            first = LAYER_SIDE.get(L.name, L.label_side)
            dirs = [first] + [k for k in DIRECTIONS if k != first]
            tries = [(first, x) for x in LEADER_PX[:3]] + [(k, x) for x in LEADER_PX for k in dirs]
            d = np.array([DIRECTIONS[k] for k, _ in tries], float)
            unit = d / np.linalg.norm(d, axis=1, keepdims=True)
            reach = np.array([x for _, x in tries])[:, None]
        for i in range(n):
            text = L.labels[i]
            if not text or i >= MAX_LABELS_PER_LAYER:  # a crowd of labels helps nobody and costs every redraw
                continue
            w, h = label_size_px(text, scale)
            p = pts[i]
            if L.marker == "none":  # on its line: centred, else slid sideways along it
                boxes = np.array([[p[0] - w / 2 + dx * w, p[1] - h / 2, p[0] + w / 2 + dx * w, p[1] + h / 2]
                                  for dx in (0.0, 1.2, -1.2, 2.4, -2.4)])
                free = np.flatnonzero(_free_boxes(boxes, anchors, r_hit, placed, size))
                if len(free):
                    L.label_boxes[i] = boxes[free[0]]
                    placed.append(boxes[free[0]])
                continue
            ends = p + unit * (r + reach * scale)
            boxes = _boxes_at(ends, d, w, h)
            near = anchors[(np.abs(anchors - p) <= r + LEADER_PX[-1] * scale + w + h + r_hit).all(axis=1)]
            j = None
            for k0, k1 in ((0, 3), (3, len(boxes))):  # most labels find a place on their own side, nearest first
                free = np.flatnonzero(_free_boxes(boxes[k0:k1], near, r_hit, placed, size))
                if len(free):
                    j = k0 + int(free[0])
                    break
            if j is not None:
                L.label_boxes[i] = boxes[j]
                L.leaders[i] = [p + unit[j] * max(L.size_px / 2 + 2, r * 0.6), ends[j]]
                L.label_anchors[i] = f"{VERTICAL[int(d[j][1])]}-{HORIZONTAL[int(d[j][0])]}"
                placed.append(boxes[j])
    return layers
