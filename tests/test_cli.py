"""The `geoloc` CLI end to end on small files: outputs, and every bad-input case -> exit 2 with one line."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from synth import RIG_8CAM, ROOT, one_line_error, synthetic_track

from geoloc.cli import main
from geoloc.track import write_track


@pytest.fixture()
def files(tmp_path):
    track = synthetic_track(duration_s=10.0, speed_mps=8.0)
    tp = tmp_path / "track.csv"
    write_track(track, tp)
    clicks = pd.DataFrame({
        "object_id": ["s1", "s1", "s2"], "camera": ["C3_tricam120"] * 3,
        "t_us": [1_000_000, 1_500_000, 2_000_000], "u": [1200.0, 1250.0, 700.0], "v": [760.0, 780.0, 800.0],
    })
    cp = tmp_path / "clicks.csv"
    clicks.to_csv(cp, index=False)
    return tmp_path, tp, cp


def run(argv, capsys):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_locate_writes_estimates_and_fused(files, capsys):
    tmp, tp, cp = files
    out = tmp / "out.csv"
    code, stdout, _ = run(["locate", "--rig", RIG_8CAM, "--track", tp, "--clicks", cp, "--out", out], capsys)
    assert code == 0
    df = pd.read_csv(out)
    assert list(df.columns) == ["object_id", "camera", "t_us", "u", "v", "lat", "lon", "e_utm33", "n_utm33",
                                "distance_m", "bearing_deg", "sigma_m", "status"]
    assert (df["status"] == "ok").all() and df["lat"].between(63, 64).all()
    assert "s1" in stdout
    fused = tmp / "fused.csv"
    code, _, _ = run(["locate", "--rig", RIG_8CAM, "--track", tp, "--clicks", cp, "--fuse", "--out", fused,
                      "--mode", "paper"], capsys)
    assert code == 0
    f = pd.read_csv(fused)
    assert list(f.columns) == ["object_id", "lat", "lon", "e_utm33", "n_utm33", "sigma_m", "n_obs", "status",
                               "height_m", "height_above_road_m", "method", "parallax_deg"]
    assert f.set_index("object_id").loc["s1", "n_obs"] == 2
    assert (f["method"] == "ground").all()  # paper mode stays on the ground plane


def test_locate_fuse_method_3d_finds_a_base_below_the_road(tmp_path, capsys):
    from geoloc import geodesy
    from geoloc.project import world_to_pixel
    from geoloc.rig import load_rig

    rig = load_rig(RIG_8CAM)
    track = synthetic_track(duration_s=10.0, speed_mps=10.0)
    tp = tmp_path / "track.csv"
    write_track(track, tp)
    pose = track.pose_at([2_000_000])
    h = np.radians(pose.heading_deg[0])
    lat, lon = geodesy.latlon_from_enu(pose.lat_deg[0], pose.lon_deg[0], 20 * np.sin(h) + 4 * np.cos(h),
                                       20 * np.cos(h) - 4 * np.sin(h))
    t = np.arange(2_000_000, 3_500_000, 300_000)
    uv, _, _ = world_to_pixel(rig, track, "C3_tricam120", t, np.full(5, lat), np.full(5, lon), -0.8)
    cp = tmp_path / "clicks.csv"
    pd.DataFrame({"object_id": "ditch", "camera": "C3_tricam120", "t_us": t, "u": uv[:, 0], "v": uv[:, 1]}).to_csv(
        cp, index=False)
    out = tmp_path / "fused.csv"
    code, _, err = run(["locate", "--rig", RIG_8CAM, "--track", tp, "--clicks", cp, "--fuse", "--method", "3d",
                        "--pixel-sigma-px", "0.01", "--latency-sigma-ms", "0", "--extended", "--out", out], capsys)
    assert code == 0, err
    assert "method 3d: 1 3d" in err and "no height_m" in err and len(err.strip().splitlines()) == 1
    row = pd.read_csv(out).iloc[0]
    assert row["method"] == "3d" and row["height_above_road_m"] == pytest.approx(-0.8, abs=0.02)
    assert bool(row["ground_3d_flag"])
    code, _, err = run(["locate", "--rig", RIG_8CAM, "--track", tp, "--clicks", cp, "--fuse", "--method", "3d",
                        "--mode", "paper"], capsys)
    one_line_error(code, err, "precise")
    with pytest.raises(SystemExit) as exc:
        run(["locate", "--rig", RIG_8CAM, "--track", tp, "--clicks", cp, "--fuse", "--method", "x"], capsys)
    assert exc.value.code == 2 and "invalid choice" in capsys.readouterr().err


def test_evaluate_prints_summary(files, capsys):
    tmp, tp, cp = files
    out = tmp / "out.csv"
    assert run(["locate", "--rig", RIG_8CAM, "--track", tp, "--clicks", cp, "--out", out], capsys)[0] == 0
    est = pd.read_csv(out)
    truth = est.groupby("object_id")[["e_utm33", "n_utm33"]].mean().reset_index()
    truth["e_utm33"] += 0.5
    tpath = tmp / "truth.csv"
    truth.to_csv(tpath, index=False)
    errs = tmp / "errors.csv"
    code, stdout, _ = run(["evaluate", "--estimates", out, "--truth", tpath, "--out", errs], capsys)
    assert code == 0
    assert "median_m=" in stdout and "p95_m=" in stdout
    rows = pd.read_csv(errs).set_index("object_id")
    assert rows.loc["s2", "error_m"] == pytest.approx(0.5, abs=1e-3)  # a single click: exactly the shift


def test_rig_lists_cameras(capsys):
    code, out, _ = run(["rig", RIG_8CAM], capsys)
    assert code == 0
    assert "C3_tricam120" in out and "ftheta" in out.lower()


@pytest.mark.parametrize(
    "mutate, needles",
    [
        (lambda df: df.rename(columns={"u": "uu"}), ["clicks.csv", "'u'"]),
        (lambda df: df.drop(columns=["camera"]), ["clicks.csv", "'camera'"]),
        (lambda df: df.assign(v=["1", "nan", "3"]), ["clicks.csv", "row 3", "'v'"]),
        (lambda df: df.assign(camera=["C3_tricam120", "C3_tricam120", "C99"]), ["clicks.csv", "row 4", "C99"]),
        (lambda df: df.assign(t_us=["1000000", "1.5e6x", "2000000"]), ["clicks.csv", "row 3", "'t_us'"]),
    ],
)
def test_bad_clicks(files, capsys, mutate, needles):
    tmp, tp, cp = files
    mutate(pd.read_csv(cp, dtype=str)).to_csv(cp, index=False)
    code, _, err = run(["locate", "--rig", RIG_8CAM, "--track", tp, "--clicks", cp, "--out", tmp / "o.csv"],
                       capsys)
    one_line_error(code, err, *needles)
    assert not (tmp / "o.csv").exists()


@pytest.mark.parametrize(
    "mutate, needles",
    [
        (lambda df: df.rename(columns={"lat": "latitude"}), ["track.csv", "'lat'"]),
        (lambda df: df.assign(lon=df["lon"].where(df.index != 4, "nan")), ["track.csv", "row 6", "'lon'"]),
        (lambda df: df.assign(t_us=df["t_us"].where(df.index != 3, df["t_us"].iloc[2])), ["track.csv", "row"]),
        (lambda df: df.iloc[[0, 2, 1, 3, 4, 5]], ["track.csv", "row"]),
    ],
    ids=["misspelled", "nan", "duplicate", "unsorted"],
)
def test_bad_track(files, capsys, mutate, needles):
    tmp, tp, cp = files
    mutate(pd.read_csv(tp, dtype=str)).to_csv(tp, index=False)
    code, _, err = run(["locate", "--rig", RIG_8CAM, "--track", tp, "--clicks", cp], capsys)
    one_line_error(code, err, *needles)


def _rig_variant(tmp, fn):
    d = json.loads(RIG_8CAM.read_text())
    fn(d["rig"]["sensors"][2]["properties"], d)
    p = tmp / "rig.json"
    p.write_text(json.dumps(d))
    return p


@pytest.mark.parametrize(
    "fn, needles",
    [
        (lambda props, d: props.pop("cx"), ["rig.json", "cx"]),
        (lambda props, d: props.update(cx="abc"), ["rig.json", "cx", "abc"]),
        (lambda props, d: props.update(Model="weird"), ["rig.json", "weird"]),
        (lambda props, d: props.update({"bw-poly": "0 1e-3 0 -1e-9 0"}), ["rig.json", "bw-poly"]),
        (lambda props, d: d["rig"]["sensors"][2].pop("nominalSensor2Rig_FLU"), ["rig.json", "C3_tricam120"]),
    ],
    ids=["missing-key", "non-numeric", "unknown-model", "non-monotonic", "no-extrinsics"],
)
def test_bad_rig(files, capsys, fn, needles):
    tmp, tp, cp = files
    rp = _rig_variant(tmp, fn)
    code, _, err = run(["locate", "--rig", rp, "--track", tp, "--clicks", cp], capsys)
    one_line_error(code, err, *needles)


def test_not_json_rig_and_missing_file(files, capsys):
    tmp, tp, cp = files
    bad = tmp / "rig.json"
    bad.write_text("{not json")
    one_line_error(*run(["rig", bad], capsys)[::2], "rig.json")
    one_line_error(*run(["rig", tmp / "nope.json"], capsys)[::2], "nope.json")


def test_usage_error_is_one_line_exit_2():
    p = subprocess.run([sys.executable, "-m", "geoloc.cli", "locate", "--rig"], capture_output=True, text=True,
                       cwd=ROOT)
    assert p.returncode == 2
    assert len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr


def test_console_script_runs_and_bad_input_has_no_traceback(files):
    tmp, tp, cp = files
    exe = ROOT / ".venv/bin/geoloc"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "geoloc.cli"]
    cp.write_text("object_id,camera,t_us,u\ns1,C3_tricam120,1000000,5\n")
    p = subprocess.run(cmd + ["locate", "--rig", str(RIG_8CAM), "--track", str(tp), "--clicks", str(cp)],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "'v'" in p.stderr and len(p.stderr.strip().splitlines()) == 1
