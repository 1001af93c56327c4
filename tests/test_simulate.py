"""The drive simulator: determinism, clicks_truth validity, exact recovery, the NVDB set, rendering, loading."""

from __future__ import annotations

import dataclasses
import filecmp
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from geoloc import simulate as sim
from geoloc.errors import InputError
from geoloc.evaluate import evaluate
from geoloc.ground import on_car_mask
from geoloc.locate import locate
from geoloc.rig import load_rig

RIG = sim.default_rig_path()
pytestmark = pytest.mark.shared  # the NAPLab rig in ../shared/reference/rigs: fails (never skips) without it


def _files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


@pytest.fixture(scope="module")
def demo_rendered(tmp_path_factory):
    """The demo drive, every 10th frame rendered (about 65 frames)."""
    out = tmp_path_factory.mktemp("sim") / "demo"
    summary = sim.simulate("demo", out, seed=3, frame_step=10)
    return out, summary


def test_same_seed_same_files_other_seed_other_noise(tmp_path):
    a = sim.simulate("urban", tmp_path / "a", seed=7, render=False)
    b = sim.simulate("urban", tmp_path / "b", seed=7, render=False)
    c = sim.simulate("urban", tmp_path / "c", seed=8, render=False)
    files = _files(a.out_dir)
    assert files == _files(b.out_dir)
    assert {"rig.json", "track.csv", "truth.csv", "clicks_truth.csv", "recording.json", "nvdb/signs.csv",
            "nvdb/query.json", "nvdb/truth_labels.csv"} <= set(files)
    match, mismatch, errors = filecmp.cmpfiles(a.out_dir, b.out_dir, files, shallow=False)
    assert mismatch == [] and errors == []
    assert (a.out_dir / "track.csv").read_bytes() != (c.out_dir / "track.csv").read_bytes()
    # the truth and the exact pixels do not depend on the seed, only the noise does
    assert (a.out_dir / "clicks_truth.csv").read_bytes() == (c.out_dir / "clicks_truth.csv").read_bytes()


def test_rig_is_copied_byte_for_byte(tmp_path):
    s = sim.simulate("stationary", tmp_path / "st", render=False)
    assert (s.out_dir / "rig.json").read_bytes() == RIG.read_bytes()


def test_rewrite_replaces_the_folder_atomically(tmp_path):
    out = tmp_path / "rec"
    sim.simulate("demo", out, render=False)
    (out / "stale.txt").write_text("old")
    sim.simulate("demo", out, render=False)
    assert not (out / "stale.txt").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["rec"]  # no temporary folders left behind


def test_default_rig_is_the_shared_naplab_rig_beside_the_checkout(monkeypatch):
    monkeypatch.delenv("GEOLOC_SIM_RIG", raising=False)
    checkout = Path(__file__).resolve().parents[1]
    assert sim.default_rig_path() == checkout.parent / "shared" / "reference" / "rigs" / sim.RIG_FILE
    monkeypatch.setenv("GEOLOC_SIM_RIG", "/elsewhere/rig.json")
    assert sim.default_rig_path() == Path("/elsewhere/rig.json")


# sha256 of every file of `simulate("demo", seed=0, render=False)`, pinned when geoloc/simulate.py became the
# package geoloc/simulate/ (the split changed no byte). A deliberate change of the output updates these (the
# calib_roll_deg knob changed recording.json only).
DEMO_SEED0_SHA256 = {
    "clicks_truth.csv": "e51f8b94dbbdde62cac8a7a3d46e9c5cf0301390ab95f1f451bf87ff7ee9fb6d",
    "nvdb/pages/sim/95_0001.json": "ede777825dbee0615128a17541c6779c3789dd05626fca5a81d2e485d8879c09",
    "nvdb/pages/sim/95_0002.json": "1f622888eff07bfd30863efb336aaea5264b89a9dd33405d089353e9b09850f1",
    "nvdb/pages/sim/96_0001.json": "41feddf3d88cda98c6a841748700bc0bd079c0a1f8894c2c21bad4b4cf0f5fcc",
    "nvdb/pages/sim/96_0002.json": "3e645e5d88512756ef15fec7d994bb6a96846e6879a55f155fd2b0031e13dc78",
    "nvdb/query.json": "3c5f24bf4978111206d707e0553b37892e3b22c98781b1d6dafba4c7d4f27c08",
    "nvdb/signs.csv": "de0345ebbda70f5f7d43ce65ca72c666a8b7ba837fbcc7ef6e02977bad746252",
    "nvdb/truth_labels.csv": "5060f7b6174e75598d36da00ba3d8a293863943d1f6d0ade60866859a2f33f58",
    "recording.json": "b49622f0a652fb37584e58a60522c74cc3afc31d3548da8d013f82590e91fac0",
    "track.csv": "8a2ce01d560b5570f16c3ef104e53b9e3158bb45f751bfb15c684a5977941f07",
    "truth.csv": "b0efa51fa08cb535fb48227e3d26d4899fd42bd47ec23e6f97fb4c66aeefa175",
}


def test_demo_files_are_byte_for_byte_the_pinned_ones(tmp_path):
    s = sim.simulate("demo", tmp_path / "demo", seed=0, render=False)
    got = {f: hashlib.sha256((s.out_dir / f).read_bytes()).hexdigest() for f in _files(s.out_dir)}
    assert got.pop("rig.json") == hashlib.sha256(RIG.read_bytes()).hexdigest()
    assert got == DEMO_SEED0_SHA256


def test_bad_input_is_refused_before_anything_is_written(tmp_path):
    out = tmp_path / "rec"
    with pytest.raises(InputError, match="frame_step"):
        sim.simulate("demo", out, frame_step=-1)
    with pytest.raises(InputError, match="gnss_rate_hz"):
        sim.simulate("demo", out, knobs=sim.Knobs(gnss_rate_hz=0.0), render=False)
    with pytest.raises(InputError, match="unknown scenario"):
        sim.simulate("motorway", out, render=False)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("name", sim.scenario_names())
def test_clicks_truth_inside_image_off_car_mask_in_range(tmp_path, name):
    s = sim.simulate(name, tmp_path / name, render=False)
    ct = s.clicks_truth
    assert len(ct) > 100
    rig = load_rig(RIG)
    rig_t = sim.true_rig(rig, s.knobs)
    for cam_name, rows in ct.groupby("camera"):
        cam = rig_t.camera(cam_name)
        uv = rows[["u", "v"]].to_numpy(float)
        w, h = cam.model.width, cam.model.height
        assert (uv[:, 0] >= -0.5).all() and (uv[:, 0] <= w - 0.5).all()
        assert (uv[:, 1] >= -0.5).all() and (uv[:, 1] <= h - 0.5).all()
        assert not on_car_mask(cam, uv).any()
    assert (ct["distance_m"] <= sim.MAX_CLICK_RANGE_M).all() and (ct["distance_m"] > 0).all()
    # every object of the scenario is seen at least once
    assert set(ct["object_id"]) == set(s.truth["object_id"])
    if name in ("stationary", "approach"):
        assert set(ct["camera"]) == set(sim.FRONT_CAMERAS)


@pytest.mark.parametrize("name", ["stationary", "approach", "demo"])
def test_true_calibration_no_noise_recovers_truth(tmp_path, name):
    """Knobs all zero, the true rig (= nominal then), the true latency (0): precise mode lands on the truth.

    What remains is the linear interpolation between 5 Hz fixes in bends and while accelerating (< 2 cm);
    with 50 Hz fixes it is below a millimetre."""
    for rate, p95_limit, max_limit in ((5.0, 0.01, 0.025), (50.0, 0.001, 0.001)):
        knobs = dataclasses.replace(sim.Knobs.zero(), gnss_rate_hz=rate)
        s = sim.simulate(name, tmp_path / f"{name}_{rate:g}", knobs=knobs, render=False)
        rig = sim.true_rig(load_rig(RIG), knobs)
        est = locate(rig, s.track, s.clicks_truth, mode="precise", latency_ms=knobs.gnss_latency_ms)
        assert (est["status"] == "ok").all()
        _, summary, _ = evaluate(est, s.truth)
        assert summary["p95_m"] < p95_limit, (rate, summary)
        assert summary["max_m"] < max_limit, (rate, summary)


def test_calibration_and_latency_knobs_show_up_in_the_errors(tmp_path):
    """With the default knobs the nominal rig and uncorrected latency give visibly worse positions than the
    true rig with the true latency."""
    s = sim.simulate("highway", tmp_path / "hw", render=False)
    rig = load_rig(RIG)
    near = s.clicks_truth[s.clicks_truth["distance_m"] <= 15]
    e_nom, _, _ = evaluate(locate(rig, s.track, near), s.truth)
    e_true, _, _ = evaluate(locate(sim.true_rig(rig, s.knobs), s.track, near, latency_ms=100.0), s.truth)
    assert np.median(e_nom["error_m"]) > 5 * np.median(e_true["error_m"])
    meta = json.loads((s.out_dir / "recording.json").read_text())
    assert meta["truth"]["gnss_latency_ms"] == 100.0
    assert meta["knobs"]["calib_pitch_deg"] == 0.1
    # fixes are stamped late by the latency
    assert int(s.track.t_us[0]) == sim.T0_US + 100_000


def test_click_noise_is_applied_by_the_helper_only(tmp_path):
    s = sim.simulate("demo", tmp_path / "d", render=False)
    noisy = sim.add_click_noise(s.clicks_truth, 1.0, seed=1)
    du = noisy["u"].to_numpy() - s.clicks_truth["u"].to_numpy()
    assert 0.8 < du.std() < 1.2
    assert sim.add_click_noise(s.clicks_truth, 1.0, seed=1).equals(noisy)


def test_nvdb_set_has_displaced_centreline_missing_and_extra(tmp_path):
    from geoloc import nvdb

    s = sim.simulate("urban", tmp_path / "u", render=False)
    labels = pd.read_csv(s.out_dir / "nvdb" / "truth_labels.csv", dtype={"object_id": str, "nvdb_id": str},
                         keep_default_na=False)
    counts = labels["label"].value_counts().to_dict()
    assert counts == {"ok": 7, "displaced": 3, "centreline": 2, "missing": 1, "extra": 1}
    signs, query = nvdb.load_cache(s.out_dir / "nvdb")
    assert query["complete"] and "SIMULATED" in query["note"]
    points = signs[signs["type_id"] == 95].set_index("nvdb_id")
    plates = signs[signs["type_id"] == 96]
    assert len(points) == len(plates) == 13  # 13 real - 1 missing + 1 extra
    truth = s.truth.set_index("object_id")
    sc = sim.get_scenario("urban")
    centre = sc.world.roads[0].path
    for _, row in labels.iterrows():
        if row["label"] == "missing":
            assert row["nvdb_id"] == "" and row["object_id"] in truth.index
            continue
        p = points.loc[int(row["nvdb_id"])]
        if row["label"] == "extra":
            assert row["object_id"] == ""
            assert np.hypot(truth["e_utm33"] - p["e_utm33"], truth["n_utm33"] - p["n_utm33"]).min() > 5.0
            continue
        t = truth.loc[row["object_id"]]
        off = float(np.hypot(p["e_utm33"] - t["e_utm33"], p["n_utm33"] - t["n_utm33"]))
        if row["label"] == "ok":
            assert off < 0.6 and bool(p["egengeometri"])
        elif row["label"] == "displaced":
            assert 2.0 <= off <= 15.0 and bool(p["egengeometri"])
        else:  # centre line: egengeometri false, on the centre line
            assert not bool(p["egengeometri"])
            lat, lon = p["lat"], p["lon"]
            from geoloc import geodesy

            e, n = geodesy.enu_from_latlon(sim.ANCHOR_LAT, sim.ANCHOR_LON, lat, lon)
            ce, cn, _ = centre.point(centre.nearest_s(float(e), float(n)), 0.0)
            assert np.hypot(ce - e, cn - n) < 0.3


def test_demo_renders_and_opens(demo_rendered):
    from geoloc.recording import open_recording

    out, summary = demo_rendered
    rec = open_recording(out)
    cam = sim.DEFAULT_CAMERA
    assert list(rec.cameras) == [cam]
    src = rec.camera(cam)
    assert src.n_frames == summary.n_frames[cam] >= 60
    assert rec.problems == []
    assert rec.truth is not None and rec.clicks_truth is not None and rec.nvdb_dir is not None
    img = src.image(0)
    assert img.shape == (1208, 1920, 3)
    assert 15 < summary.duration_s < 25
    meta = json.loads((out / "recording.json").read_text())
    assert meta["scenario"] == "demo" and meta["cameras"] == [cam] and meta["frame_rate_hz"] == 3.0
    assert len(list((out / "cameras" / cam).glob("*.jpg"))) == src.n_frames


def test_rendered_pole_stands_on_its_clicks_truth_pixel(demo_rendered):
    """Where clicks_truth puts a sign's base, the frame shows the pole: just above the base the frame differs
    from the same view rendered without objects, a pole's width to the side it does not."""
    from geoloc.simulate.render import Renderer, build_textures

    out, summary = demo_rendered
    sc = sim.get_scenario("demo")
    rig_t = sim.true_rig(load_rig(RIG), summary.knobs)
    cam = rig_t.camera(sim.DEFAULT_CAMERA)
    renderer = Renderer(sc.world, cam, build_textures(sc.world, 3))
    ct = summary.clicks_truth
    ct = ct[ct["object_id"].str.startswith("S") & ct["distance_m"].between(6.0, 15.0)]
    frames = pd.read_csv(out / "cameras" / cam.name / "frames.csv")
    checked = 0
    for frame, rows in list(ct.groupby("frame"))[:6]:
        t_us = int(frames.loc[frames["frame"] == frame, "t_us"].iloc[0])
        e, n, h, _ = sc.pose_enu((t_us - sim.T0_US) * 1e-6)
        bg = renderer.view.background(renderer.textures, float(e[0]), float(n[0]), float(h[0])).astype(int)
        img = cv2.imread(str(out / "cameras" / cam.name / f"{frame:06d}.jpg")).astype(int)
        for _, r in rows.iterrows():
            u, v = int(round(r["u"])), int(round(r["v"]))
            width = 0.06 * 1000.0 / r["distance_m"]  # the pole's width in px (f ~ 1000 px)
            on = [np.abs(img[v - k, u] - bg[v - k, u]).sum() for k in range(3, 10)]
            off = [np.abs(img[v - k, u + int(3 * width) + 6] - bg[v - k, u + int(3 * width) + 6]).sum()
                   for k in range(3, 10)]
            assert np.median(on) > 40, (frame, r["object_id"], on)
            assert np.median(off) < 25, (frame, r["object_id"], off)
            checked += 1
    assert checked >= 4
    # determinism of the frames themselves: textures rebuilt here from the seed give the very same JPEG bytes
    t_us = int(frames["t_us"].iloc[5])
    e, n, h, _ = sc.pose_enu((t_us - sim.T0_US) * 1e-6)
    img = renderer.render(float(e[0]), float(n[0]), float(h[0]))
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, sim.JPEG_QUALITY])
    assert ok and buf.tobytes() == (out / "cameras" / cam.name / "000005.jpg").read_bytes()
