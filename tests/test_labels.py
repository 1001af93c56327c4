"""Overlay labels beside their points: never on a point someone wants to click, never on each other."""

from __future__ import annotations

import numpy as np
import pytest

from annotator import overlays
from annotator.frame_view import FrameGeometry, FrameView
from annotator.overlays import CLEAR_PX, Layer, place_labels

W, H = 1920, 1208


def _crowded(base=(960.0, 700.0)) -> list[Layer]:
    """Truth, NVDB and an estimate within a few pixels of one base, a click on it and the fused ring, plus a ring
    label running through the base: the first-use test's crowded pole, where labels once hid the base."""
    b = np.array(base)
    inward = np.sign(np.array([W, H]) / 2 - b)  # the second estimate lies 40 px towards the image's middle
    C = overlays.COLORS
    return [
        Layer("rings", C["rings"], np.array([b + (3, 1)]), ["10 m"], np.zeros((0, 2, 2)), marker="none",
              label_side="centre"),
        Layer("truth", C["truth"], np.array([b]), ["truth S02"], marker="cross", size_px=14),
        Layer("nvdb", C["nvdb"], np.array([b + (4, -2)]), ["NVDB 142"], marker="dot", size_px=12),
        Layer("estimates", C["estimates"], np.array([b + (-3, 2), b + inward * (40, 5)]), ["#2 142", "#3 302"],
              marker="dot", size_px=9),
        Layer("obs_here", C["obs_here"], np.array([b + (1, 1)]), ["18.1 m, ±0.45 m"], marker="cross", size_px=16),
        Layer("fused_sel", C["fused_sel"], np.array([b + (-1, 0)]), ["#1 fused ±0.22 m (2 obs)"], marker="ring",
              size_px=20),
    ]


def _boxes(layers):
    out = []
    for L in layers:
        for i, box in enumerate(L.label_boxes):
            if np.isfinite(box).all():
                out.append((L.name, i, box))
    return out


@pytest.mark.parametrize("scale", [1.0, 2.5, 3.6])  # zoomed in, 1600x900 fitted, 1280x720 fitted
@pytest.mark.parametrize("base", [(960.0, 700.0), (30.0, 1180.0), (1900.0, 20.0)])  # middle, in corners
def test_labels_never_cover_a_base_nor_each_other(scale, base):
    layers = place_labels(_crowded(base), scale, (W, H))
    boxes = _boxes(layers)
    anchors = np.concatenate([L.points for L in layers if L.marker != "none"])
    r = CLEAR_PX * scale
    for name, i, (x0, y0, x1, y1) in boxes:
        nearest = np.hypot(anchors[:, 0] - np.clip(anchors[:, 0], x0, x1),
                           anchors[:, 1] - np.clip(anchors[:, 1], y0, y1))
        assert nearest.min() >= r, f"{name} label {i} comes {nearest.min():.1f} px from a base (clear zone {r:.0f})"
        assert x0 >= 0 and y0 >= 0 and x1 <= W and y1 <= H, f"{name} label {i} leaves the image"
    for a in range(len(boxes)):
        for b in range(a + 1, len(boxes)):
            p, q = boxes[a][2], boxes[b][2]
            overlap = p[0] < q[2] and q[0] < p[2] and p[1] < q[3] and q[1] < p[3]
            assert not overlap, f"labels {boxes[a][:2]} and {boxes[b][:2]} overlap"
    # every point label found a place (the ring label may give way), each with a leader from its point to its box
    for L in layers:
        if L.marker == "none":
            continue
        assert np.isfinite(L.label_boxes).all(), f"{L.name}: a label was left out"
        for p, (s, e), box in zip(L.points, L.leaders, L.label_boxes, strict=True):
            assert np.hypot(*(s - p)) >= L.size_px / 2, "the leader starts on the base"
            assert box[0] - 1e-6 <= e[0] <= box[2] + 1e-6 and box[1] - 1e-6 <= e[1] <= box[3] + 1e-6
    # the layers' preferred sides keep them apart at a base: truth goes up-left, NVDB left, the click right
    truth, nvdb, click = (next(L for L in layers if L.name == n) for n in ("truth", "nvdb", "obs_here"))
    if base == (960.0, 700.0):
        assert truth.label_boxes[0][2] < base[0] and truth.label_boxes[0][3] < base[1]
        assert nvdb.label_boxes[0][2] < base[0]
        assert click.label_boxes[0][0] > base[0]


def test_the_label_size_follows_the_zoom():
    """Zoomed in 2.5x, a label takes 2.5x fewer image pixels: it sits closer to its point."""
    far = place_labels(_crowded(), 2.5, (W, H))
    near = place_labels(_crowded(), 1.0, (W, H))
    d = [np.hypot(*(L.leaders[0][1] - L.points[0])) for L in (far[1], near[1])]
    assert d[1] < d[0] / 2


def test_frame_view_draws_placed_labels_top_left_at_their_box_with_leaders():
    layers = place_labels(_crowded(), 2.5, (W, H))
    view = FrameView.__new__(FrameView)
    view.geom = FrameGeometry(W, H)
    wanted = view._wanted(layers)
    truth = next(L for L in layers if L.name == "truth")
    kind, text, pos, anchor = wanted["/frame/ov_truth/label0"]
    assert (kind, text, anchor) == ("label", "truth S02", "bottom-right")  # up-left of its base, hung by its corner
    end = truth.leaders[0][1]
    assert np.allclose(pos, view.geom.local(end)[0]) and np.allclose(end, truth.label_boxes[0][2:])
    kind, segs, _color, thickness = wanted["/frame/ov_truth/leaders"]
    assert kind == "lines" and segs.shape == (1, 2, 3) and thickness < 2


# -- Alt+click: what is under the pointer, stored nowhere ---------------------------------------------------------
@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    from annotator.testing import make_recording

    return make_recording(tmp_path_factory.mktemp("rec") / "recording", n_frames=12)


def _ray(cs, u, v) -> tuple:
    """The direction of the ray from the fitted camera at (0, 0, -2) through pixel (u, v) of the frame."""
    p = cs.view.geom.local([[u, v]])[0]
    p[2] = 0.0
    d = p - np.array([0.0, 0.0, -2.0])
    return tuple(d / np.linalg.norm(d))


@pytest.mark.filterwarnings("ignore:Queued a .* on a closed connection")  # the panel's last update at stop()
def test_alt_click_shows_the_pixel_and_its_ground_distance_and_stores_nothing(recording, tmp_path):
    import pandas as pd
    from viser._scene_handles import SceneNodePointerEvent
    from waiting import wait_until

    from annotator.app import start
    from annotator.testing import WsClient

    app = start(tmp_path / "session", recording, port=0, say=lambda m: None)
    client = WsClient(app.url)
    try:
        client.ready()
        cs = wait_until(lambda: [s for s in app.clients.all() if s.started.is_set()], "a started tab")[-1]
        cs.set_analyst("kari", remember=False)
        assert cs.pump.wait_idle(30)
        row = pd.read_csv(recording / "clicks_truth.csv").iloc[0]
        cs.pump.request(int(row["frame"]), full=True)
        assert cs.pump.wait_idle(10)
        n_audit = app.ws.flow.session.counts()["audit"]
        base = (float(row["u"]), float(row["v"]))
        for (u, v), ground in [(base, True), ((960.0, 100.0), False), ((2500.0, 600.0), False)]:
            ev = SceneNodePointerEvent(client=cs.client, client_id=cs.client.client_id, event="click",
                                       target=cs.view.image, ray_origin=(0.0, 0.0, -2.0),
                                       ray_direction=_ray(cs, u, v), screen_pos=(0.5, 0.5), instance_index=None,
                                       modifier="alt")
            cs.view.handle_probe(ev)
            info = cs.probe
            assert abs(info["u"] - u) < 1e-6 and abs(info["v"] - v) < 1e-6
            msg = cs.panel.msg.content.replace("\\", "")
            assert f"({u:.1f}, {v:.1f}) px" in msg and "not stored" in msg
            if ground:
                assert 3 < info["range_m"] < 30 and f"ground {info['range_m']:.1f} m from the camera" in msg
                probed = info
            else:
                assert np.isnan(info["range_m"]) and ("horizon" in msg or "outside the image" in msg)
        assert app.ws.flow.session.counts() == {"objects": 0, "observations": 0, "audit": n_audit}
        # a plain click on the same pixel stores the distance the probe showed
        cs.view.handle_click(ev.__class__(**{**ev.__dict__, "ray_direction": _ray(cs, *base), "modifier": None}))
        (obs,) = app.ws.flow.session.live_observations()
        assert abs(obs.range_m - probed["range_m"]) < 1e-9 and abs(obs.distance_m - probed["distance_m"]) < 1e-9
        assert abs(obs.sigma_m - probed["sigma_m"]) < 1e-9
    finally:
        client.close()
        app.stop()
