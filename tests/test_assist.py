"""geoloc.assist (proposals from one click) and `geoloc track`, on short rendered stretches of the demo.

The stretches are the demo drive simulated without frames (clicks_truth at every 30 fps frame), then only a window
of frames rendered through the true camera, so the fixtures take seconds, not the 40 s of the whole drive.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from geoloc.assist import PROPOSAL_COLUMNS, STATUSES, propose, propose_all
from geoloc.cli import main
from geoloc.errors import InputError
from geoloc.io import write_csv_atomic
from geoloc.recording import open_recording

CAM = "C3_tricam120"


def _short_demo(out, first: int, last: int, scenario: str = "demo"):
    """The demo drive (or `scenario`) with only 30 fps frames first..last rendered (renumbered from 0), as a
    recording."""
    from geoloc.rig import load_rig
    from geoloc.simulate import get_scenario, simulate, true_rig
    from geoloc.simulate.sensors import frame_times
    from geoloc.simulate.writer import write_frames

    s = simulate(scenario, out, seed=0, render=False)
    sc = get_scenario(scenario)
    t = frame_times(sc, 1)[first:last + 1]
    write_frames(out / "cameras", sc, true_rig(load_rig(out / "rig.json"), s.knobs), t, 0, 85, 1, lambda m: None)
    ct = s.clicks_truth
    ct = ct[(ct["frame"] >= first) & (ct["frame"] <= last)].assign(frame=lambda d: d["frame"] - first)
    write_csv_atomic(ct, out / "clicks_truth.csv")
    return open_recording(out)


@pytest.fixture(scope="module")
def near_edge(tmp_path_factory):
    """S04 from 8 m to 7 m away, leaving the image's left edge in the last frames (30 fps frames 400..417)."""
    rec = _short_demo(tmp_path_factory.mktemp("assist") / "edge", 400, 417)
    yield rec
    rec.close()


@pytest.fixture(scope="module")
def near_mask(tmp_path_factory):
    """S03 approaching the bottom of the image, whose base reaches the car mask (30 fps frames 356..367)."""
    rec = _short_demo(tmp_path_factory.mktemp("assist") / "mask", 356, 367)
    yield rec
    rec.close()


def _click(rec, oid: str, frame: int, noise_px=(0.0, 0.0)) -> pd.DataFrame:
    r = rec.clicks_truth[(rec.clicks_truth["object_id"] == oid) & (rec.clicks_truth["frame"] == frame)].iloc[0]
    return pd.DataFrame([{"object_id": oid, "camera": CAM, "t_us": int(r["t_us"]), "u": r["u"] + noise_px[0],
                          "v": r["v"] + noise_px[1]}])


def _errors(rec, props: pd.DataFrame, oid: str) -> pd.DataFrame:
    truth = rec.clicks_truth[rec.clicks_truth["object_id"] == oid][["frame", "u", "v"]]
    m = props.merge(truth, on="frame", suffixes=("", "_true"))
    return m.assign(err_px=np.hypot(m["u"] - m["u_true"], m["v"] - m["v_true"]))


def _latency(rec) -> float:
    return float(rec.meta["gnss_latency_ms"])


def test_tracking_from_one_noisy_click_follows_the_base(near_edge):
    click = _click(near_edge, "S04", 2, noise_px=(0.7, -0.6))
    props = propose(near_edge, click, latency_ms=_latency(near_edge))
    assert list(props.columns) == PROPOSAL_COLUMNS
    assert set(props["status"]) <= set(STATUSES)
    assert (props["source"] == "tracked").all() and (props["object_id"] == "S04").all()
    assert 2 not in set(props["frame"])  # the clicked frame is an observation already
    ok = _errors(near_edge, props[props["status"] == "proposed"], "S04")
    near = ok[(ok["frame"] - 2).abs() <= 10]
    assert len(near) >= 8  # both directions: frames 0..1 and 3..12 are in view
    assert set(near["frame"]) & {0, 1} and set(near["frame"]) & set(range(3, 13))
    assert near["err_px"].median() < 1.5
    assert near["err_px"].max() < 3.0
    assert (ok["score"] > 0.5).all() and (ok["fb_err_px"] <= 1.0).all()


def test_a_proposal_whose_window_leaves_the_image_is_rejected(near_edge):
    props = propose(near_edge, _click(near_edge, "S04", 8), latency_ms=_latency(near_edge))
    last = props[props["frame"] == 17].iloc[0]  # the base 3.2 px from the left edge: the 21 px window is outside
    assert last["status"] == "leaves_image"
    assert np.isfinite(last["u"]) and last["u"] < 10.0
    kept = props[props["status"] == "proposed"]
    assert (kept["u"] >= 10.0).all()


def test_a_proposal_whose_window_touches_the_car_mask_is_rejected(near_mask):
    from geoloc.ground import on_car_mask

    rec = near_mask
    props = propose(rec, _click(rec, "S03", 0), latency_ms=_latency(rec))
    masked = props[props["status"] == "car_mask"]
    assert len(masked) >= 1
    cam = rec.rig.camera(CAM)
    r = masked.iloc[0]
    offs = np.array([[du, dv] for du in (-10.5, 0, 10.5) for dv in (-10.5, 0, 10.5)])
    assert on_car_mask(cam, offs + [r["u"], r["v"]]).any()  # its window does touch the mask
    for _, p in props[props["status"] == "proposed"].iterrows():
        assert not on_car_mask(cam, offs + [p["u"], p["v"]]).any()


def test_a_far_estimate_is_out_of_range_and_cancel_stops(near_edge):
    click = _click(near_edge, "S04", 2)
    full = propose(near_edge, click, latency_ms=_latency(near_edge))
    assert (full["status"] == "proposed").sum() >= 8
    # the base is 8.37 m away in the clicked frame, 8.47 m the frame before and closer after it: with 8.3 m the
    # backward chain stops at once with one out_of_range row, the forward one goes on
    props = propose(near_edge, click, latency_ms=_latency(near_edge), max_range_m=8.3)
    back = props[props["frame"] < 2]
    assert list(back["frame"]) == [1] and list(back["status"]) == ["out_of_range"]
    assert (props[props["frame"] > 2]["status"] == "proposed").sum() >= 8
    assert propose(near_edge, click, latency_ms=_latency(near_edge), cancel=lambda: True).empty


def test_bad_observations_raise_input_error(near_edge):
    click = _click(near_edge, "S04", 2)
    with pytest.raises(InputError, match="camera 'C9'"):
        propose(near_edge, click.assign(camera="C9"))
    with pytest.raises(InputError, match="lack column"):
        propose(near_edge, click.drop(columns="u"))
    with pytest.raises(InputError, match="more than one object"):
        propose(near_edge, pd.concat([click, click.assign(object_id="X")]))
    with pytest.raises(InputError, match="object_id"):
        propose_all(near_edge, click.drop(columns="object_id"))


def test_cli_track_writes_clicks_plus_proposals(near_edge, tmp_path, capsys):
    clicks = tmp_path / "clicks.csv"
    write_csv_atomic(_click(near_edge, "S04", 2), clicks)
    out = tmp_path / "proposals.csv"
    assert main(["track", "--recording", str(near_edge.path), "--clicks", str(clicks), "--out", str(out)]) == 0
    df = pd.read_csv(out)
    assert list(df.columns[:8]) == ["object_id", "camera", "t_us", "u", "v", "source", "score", "status"]
    assert (df["source"] == "click").sum() == 1
    assert set(df.loc[df["source"] == "tracked", "status"]) == {"proposed"}
    assert (df["source"] == "tracked").sum() >= 8
    out_all = tmp_path / "all.csv"
    assert main(["track", "--recording", str(near_edge.path), "--clicks", str(clicks), "--out", str(out_all),
                 "--all"]) == 0
    assert "leaves_image" in set(pd.read_csv(out_all)["status"])


def test_cli_track_one_line_errors(near_edge, tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("object_id,camera,t_us,u\nS04,C3_tricam120,1,2\n")
    rec = str(near_edge.path)
    assert main(["track", "--recording", rec, "--clicks", str(bad), "--out", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'v'" in err and "bad.csv" in err
    good = tmp_path / "good.csv"
    write_csv_atomic(_click(near_edge, "S04", 2), good)
    assert main(["track", "--recording", rec, "--clicks", str(good), "--out", str(good)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "geoloc track: error" in err
    assert main(["track", "--recording", str(tmp_path / "nowhere"), "--clicks", str(good),
                 "--out", str(tmp_path / "o.csv")]) == 2
    assert capsys.readouterr().err.count("\n") == 1
    assert not (tmp_path / "o.csv").exists()


@pytest.fixture(scope="module")
def three_cameras(tmp_path_factory):
    """The approach drive's M02 from about 11 m to 8 m, in all three front cameras (30 fps frames 575..600)."""
    rec = _short_demo(tmp_path_factory.mktemp("assist") / "approach", 575, 600, scenario="approach")
    yield rec
    rec.close()


def test_one_click_in_one_camera_brings_proposals_in_the_cameras_that_see_it_too(three_cameras):
    rec = three_cameras
    ct = rec.clicks_truth
    r = ct[(ct["object_id"] == "M02") & (ct["camera"] == CAM) & (ct["frame"] == 12)].iloc[0]
    click = pd.DataFrame([{"object_id": "M02", "camera": CAM, "t_us": int(r["t_us"]), "u": r["u"], "v": r["v"]}])
    lat = float(rec.meta["gnss_latency_ms"])
    props = propose(rec, click, latency_ms=lat)
    assert set(props["camera"]) == {"C1_front60Single", "C2_tricam60", CAM}
    assert not props.duplicated(["camera", "frame"]).any()
    m = props.merge(ct[ct["object_id"] == "M02"][["camera", "frame", "u", "v"]], on=["camera", "frame"],
                    suffixes=("", "_true"))
    m["err_px"] = np.hypot(m["u"] - m["u_true"], m["v"] - m["v_true"])
    for cam in ("C1_front60Single", "C2_tricam60"):
        kept = m[(m["camera"] == cam) & (m["status"] == "proposed")]
        assert len(kept) >= 15, (cam, props[props["camera"] == cam]["status"].value_counts().to_dict())
        assert kept["err_px"].median() < 1.0 and kept["err_px"].max() < 3.0, (cam, kept["err_px"].describe())
    # only the clicked camera when asked
    only = propose(rec, click, latency_ms=lat, other_cameras=False)
    assert set(only["camera"]) == {CAM}
