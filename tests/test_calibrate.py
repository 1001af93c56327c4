"""geoloc.calibrate and geoloc.calibration: the fit recovers injected corrections, ignores outliers, says what it
cannot see, writes a rig that reproduces it; the CLI refuses bad input in one line (exit 2)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation
from synth import synthetic_track

from geoloc import geodesy
from geoloc import simulate as sim
from geoloc.calibrate import calibrate, check_control, write_calibration
from geoloc.calibration import LATENCY, Calibration, calibration_beside, read_calibration, rig_fingerprint
from geoloc.cli import main
from geoloc.errors import InputError
from geoloc.locate import Noise, locate, locate_arrays
from geoloc.project import world_to_pixel
from geoloc.rig import S_RDF_TO_FLU, load_rig
from geoloc.triangulate import fuse_3d

pytestmark = pytest.mark.shared  # the NAPLab rig in ../shared/reference/rigs: fails (never skips) without it

CAM = "C3_tricam120"
INJECTED = {"calib_roll_deg": 0.05, "calib_pitch_deg": 0.2, "calib_yaw_deg": -0.15, "cam_height_m": 0.02,
            "gnss_latency_ms": 60.0}
EXACT = Noise(pixel_px=0.1)  # exact clicks: the prior (Noise's assumed calibration sigmas) hardly pulls


def _exact_demo(tmp_path, **extra):
    """The demo drive with only the injected calibration wrong (no GNSS or heading noise, 50 Hz fixes)."""
    k = sim.Knobs(**{**sim.Knobs.zero().to_dict(), "gnss_rate_hz": 50.0, **INJECTED, **extra})
    s = sim.simulate("demo", tmp_path / "demo", seed=1, knobs=k, render=False)
    clicks = s.clicks_truth[s.clicks_truth["frame"] % 3 == 0].reset_index(drop=True)
    return s, load_rig(s.out_dir / "rig.json"), clicks, k


def _true_correction(rig, knobs):
    """The injected error as the correction of rig.json's camera (roll, pitch, yaw deg; height m)."""
    true = sim.true_rig(rig, knobs).cameras[CAM]
    R0 = rig.cameras[CAM].R_cam2rig @ S_RDF_TO_FLU.T
    R1 = true.R_cam2rig @ S_RDF_TO_FLU.T
    return np.append(Rotation.from_matrix(R0.T @ R1).as_euler("xyz", degrees=True), knobs.cam_height_m)


def _fitted(cal):
    return np.array([cal.value(f"{CAM}.{p}") for p in ("roll_deg", "pitch_deg", "yaw_deg", "height_m")])


def _markers(truth):
    return check_control(truth[truth["kind"] == "marker"])


@pytest.mark.parametrize("with_control", [True, False])
def test_exact_drive_recovers_the_injected_corrections(tmp_path, with_control):
    s, rig, clicks, k = _exact_demo(tmp_path)
    res = calibrate(rig, s.track, clicks, _markers(s.truth) if with_control else None, noise=EXACT)
    cal = res.calibration
    want = _true_correction(rig, k)
    got = _fitted(cal)
    np.testing.assert_allclose(got[:3], want[:3], atol=0.01)  # deg
    assert abs(got[3] - want[3]) < 0.002  # m
    assert abs(cal.latency_ms - k.gnss_latency_ms) < 2.0
    assert cal.kind == "fitted" and not res.unobservable
    assert res.lines[0].startswith("latency_ms=")
    jk = cal.meta["latency_jackknife"]
    if with_control:  # each control point: far off before, on it after, and on it without its own truth
        assert (res.control["residual_before_m"] > 0.2).all()
        assert (res.control["residual_after_m"] < 0.01).all()
        assert (res.control["loo_error_m"] < 0.01).all()
        assert jk is None  # the control points hold the latency: no jackknife
    else:  # the drive's own consistency alone: the latency's sigma the larger of the model's and a jackknife's
        assert jk["blocks"] == 4 and all(abs(v - k.gnss_latency_ms) < 2.0 for v in jk["latency_ms_without_block"])
        assert cal.latency_sigma_ms == pytest.approx(max(jk["sigma"], jk["model_sigma"]), rel=1e-6)
        assert "jackknife over 4 blocks" in res.statement and "Caution" not in res.statement


def test_an_outlier_click_does_not_move_the_fit(tmp_path):
    s, rig, clicks, _ = _exact_demo(tmp_path)
    clean = calibrate(rig, s.track, clicks, _markers(s.truth), noise=EXACT, loo=False)
    bad = clicks.copy()
    i = int(np.flatnonzero((bad["object_id"] == "S03").to_numpy())[5])
    bad.loc[i, "u"] += 80.0  # a click 80 px beside the base
    dirty = calibrate(rig, s.track, bad, _markers(s.truth), noise=EXACT, loo=False)
    assert np.abs(_fitted(dirty.calibration)[:3] - _fitted(clean.calibration)[:3]).max() < 0.002
    assert abs(dirty.calibration.latency_ms - clean.calibration.latency_ms) < 0.2
    out = dirty.outliers
    assert len(out) == 1 and out["object_id"].iloc[0] == "S03" and out["t_us"].iloc[0] == bad.loc[i, "t_us"]
    assert "1 click(s) left out as outliers" in dirty.statement


def _straight_drive_clicks(rig, track, n_objects=6):
    """Exact clicks on ground points beside a straight road, from several frames each."""
    rows = []
    for k in range(n_objects):
        t0 = 2_000_000 + 2_000_000 * k
        pose = track.pose_at(np.array([t0]))
        side = -4.0 if k % 2 else 3.5
        h = np.radians(pose.heading_deg[0])
        e, n = 25.0 * np.sin(h) - side * np.cos(h), 25.0 * np.cos(h) + side * np.sin(h)
        lat, lon = geodesy.latlon_from_enu(pose.lat_deg[0], pose.lon_deg[0], e, n)
        frames = t0 + np.arange(0, 1_200_000, 150_000)
        uv, status, _ = world_to_pixel(rig, track, CAM, frames, np.full(len(frames), lat), np.full(len(frames), lon))
        ok = status == 0
        rows.append(pd.DataFrame({"object_id": f"o{k}", "camera": CAM, "t_us": frames[ok], "u": uv[ok, 0],
                                  "v": uv[ok, 1]}))
    return pd.concat(rows, ignore_index=True)


def test_latency_at_constant_speed_without_control_is_reported_unobservable(rig8):
    track = synthetic_track(duration_s=20.0, speed_mps=15.0, heading0_deg=30.0)
    clicks = _straight_drive_clicks(rig8, track)
    res = calibrate(rig8, track, clicks, fit=("pitch", "yaw", "latency"), latency_ms=0.0, noise=EXACT, loo=False)
    unobs = {u["parameter"]: u["reason"] for u in res.unobservable}
    assert set(unobs) == {"latency_ms"}
    assert "constant" in unobs["latency_ms"] and "control" in unobs["latency_ms"]
    assert "Not observable from this drive" in res.statement and "latency_ms" in res.statement
    cal = res.calibration
    assert cal.latency_sigma_ms > 0.5 * EXACT.latency_ms  # left at about its assumption
    assert abs(cal.latency_ms) < 0.5 * EXACT.latency_ms
    assert abs(cal.value(f"{CAM}.pitch_deg")) < 0.005  # the clicks are exact: nothing to correct


def test_a_parked_car_without_control_is_a_degenerate_drive(rig8):
    track = synthetic_track(duration_s=20.0, speed_mps=0.0, heading0_deg=30.0)
    clicks = _straight_drive_clicks(rig8, track, 3)
    with pytest.raises(InputError, match="degenerate drive"):
        calibrate(rig8, track, clicks, fit=("latency",), noise=EXACT, loo=False)


def test_the_written_rig_loads_and_reproduces_the_fit(tmp_path):
    s, rig, clicks, _ = _exact_demo(tmp_path)
    res = calibrate(rig, s.track, clicks, _markers(s.truth), noise=EXACT, loo=False)
    cal = res.calibration
    p_rig, p_cal = write_calibration(res, rig, tmp_path / "cal")
    new = load_rig(p_rig)
    # only the fitted camera's correction fields changed, nothing else
    a, b = json.loads((s.out_dir / "rig.json").read_text()), json.loads(p_rig.read_text())
    for sa, sb in zip(a["rig"]["sensors"], b["rig"]["sensors"], strict=True):
        extra = {"correction_sensor_R_FLU", "correction_rig_T"} if sa["name"] == CAM else set()
        assert {k: v for k, v in sb.items() if k not in extra} == sa
    assert {k: v for k, v in b.items() if k != "rig"} == {k: v for k, v in a.items() if k != "rig"}
    assert b["rig"]["sensors"][[x["name"] for x in b["rig"]["sensors"]].index(CAM)]["correction_sensor_R_FLU"][
        "roll-pitch-yaw"] == pytest.approx(_fitted(cal)[:3], abs=1e-8)
    # the loaded rig is the fit's corrected rig: same extrinsics, same positions for every click
    applied = cal.apply(rig)
    np.testing.assert_allclose(new.cameras[CAM].R_cam2rig, applied.cameras[CAM].R_cam2rig, atol=1e-12)
    np.testing.assert_allclose(new.cameras[CAM].t_rig_m, applied.cameras[CAM].t_rig_m, atol=1e-12)
    args = (s.track, clicks["camera"].to_numpy(), clicks["t_us"].to_numpy(), clicks[["u", "v"]].to_numpy(float))
    la = locate_arrays(new, *args, latency_ms=cal.latency_ms)
    lb = locate_arrays(applied, *args, latency_ms=cal.latency_ms)
    np.testing.assert_allclose(la.lat, lb.lat, atol=1e-12)
    # and they sit on the truth: every control point's clicks within 1 cm
    est = locate(new, s.track, clicks, latency_ms=cal.latency_ms, noise=EXACT)
    f = fuse_3d(new, s.track, est, method="ground", latency_ms=cal.latency_ms, noise=EXACT, calibration=cal)
    t = s.truth.set_index("object_id").loc[f["object_id"]]
    assert np.hypot(f["e_utm33"].to_numpy() - t["e_utm33"].to_numpy(),
                    f["n_utm33"].to_numpy() - t["n_utm33"].to_numpy()).max() < 0.01
    # calibration.json reads back; it names the written rig, so `locate --rig out/rig.json` finds it beside it
    back = read_calibration(p_cal)
    assert back.rig_out == rig_fingerprint(new) and back.rig_in == rig_fingerprint(rig)
    np.testing.assert_allclose(back.cov, cal.cov)
    assert calibration_beside(p_rig) is not None and calibration_beside(s.out_dir / "rig.json") is None
    assert back.apply(new) is new and back.apply(rig).cameras[CAM].R_cam2rig == pytest.approx(
        new.cameras[CAM].R_cam2rig)
    other = load_rig(p_rig)
    other.raw["rig"]["sensors"][0]["nominalSensor2Rig_FLU"]["t"][0] += 1.0
    with pytest.raises(InputError, match="another rig"):
        back.apply(other)


def test_calibration_round_trip_and_cameras(rig8):
    cal = Calibration.prior(rig8, 50.0, Noise(), [CAM])
    assert cal.sigma(f"{CAM}.pitch_deg") == 0.1 and cal.latency_sigma_ms == 20.0 and cal.kind == "prior"
    back = Calibration.from_dict(json.loads(json.dumps(cal.to_dict())))
    assert back.names == cal.names and back.latency_ms == 50.0
    two = cal.for_cameras([CAM, "C1_front60Single"], Noise(cam_roll_deg=0.3))
    assert two.sigma("C1_front60Single.roll_deg") == 0.3 and two.sigma(f"{CAM}.roll_deg") == 0.05
    with pytest.raises(InputError, match="not a calibration"):
        Calibration.from_dict({"format": "x"})


# ------------------------------------------------------------------------------------------------ the CLI


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cal")
    k = sim.Knobs(**{**sim.Knobs().to_dict(), **INJECTED})
    s = sim.simulate("demo", tmp / "demo", seed=1, knobs=k, render=False)
    clicks = s.clicks_truth[s.clicks_truth["frame"] % 4 == 0]
    clicks.to_csv(tmp / "clicks.csv", index=False)
    s.truth[s.truth["kind"] == "marker"].to_csv(tmp / "control.csv", index=False)
    return tmp, s


def _cli(tmp, *extra):
    return main(["calibrate", "--rig", str(tmp / "demo" / "rig.json"), "--track", str(tmp / "demo" / "track.csv"),
                 "--clicks", str(tmp / "clicks.csv"), *extra])


def test_cli_calibrates_and_locate_uses_it(drive, capsys):
    tmp, s = drive
    assert _cli(tmp, "--control", str(tmp / "control.csv"), "--latency-ms", "100", "--out", str(tmp / "out")) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    latency = [ln for ln in lines if ln.startswith("latency_ms=")]
    assert len(latency) == 1 and any(ln.startswith(f"{CAM}: roll=") for ln in lines)
    assert "M01:" in out  # the control points' residuals and leave-one-out errors
    cal = read_calibration(tmp / "out" / "calibration.json")
    assert abs(cal.latency_ms - 60.0) < 10.0 and {"control", "statement", "unobservable"} <= set(cal.meta)
    # locate with the written rig: the calibration beside it gives the latency and the uncertainty
    assert main(["locate", "--rig", str(tmp / "out" / "rig.json"), "--track", str(tmp / "demo" / "track.csv"),
                 "--clicks", str(tmp / "clicks.csv"), "--fuse", "--quiet", "--out", str(tmp / "f.csv")]) == 0
    err = capsys.readouterr().err
    assert "uncertainty from" in err and "calibration.json" in err
    f = pd.read_csv(tmp / "f.csv")
    assert f["calibration"].str.startswith("calibrated: latency").all()
    t = s.truth.set_index("object_id").loc[f["object_id"]]
    e = np.hypot(f["e_utm33"].to_numpy() - t["e_utm33"].to_numpy(), f["n_utm33"].to_numpy() - t["n_utm33"])
    assert np.percentile(e, 95) < 0.15  # uncalibrated: ~0.5 m on this drive
    # the report and the exports made from that file record the calibration used
    assert main(["report", "--estimates", str(tmp / "f.csv"), "--nvdb", str(tmp / "demo" / "nvdb"), "--out",
                 str(tmp / "rep"), "--analyst", "a"]) == 0
    readme = (tmp / "rep" / "README.txt").read_text()
    assert "Calibration used: calibrated: latency" in readme and "calibration.json" in readme
    assert main(["export-estimates", "--estimates", str(tmp / "f.csv"), "--out", str(tmp / "exp")]) == 0
    props = json.loads((tmp / "exp" / "estimates.geojson").read_text())["features"][0]["properties"]
    assert props["calibration"].startswith("calibrated: latency")


@pytest.mark.parametrize("case, extra, says", [
    ("unknown control id", ["--control", "BAD"], "is not an object of the clicks"),
    ("too few control points", ["--control", "ONE"], "needs at least 3"),
    ("unknown fit word", ["--fit", "pitch,zoom"], "unknown parameter"),
    ("unknown camera", ["--cameras", "C9_nothere"], "no camera named"),
])
def test_cli_bad_input_is_one_line_exit_2(drive, capsys, case, extra, says):
    tmp, s = drive
    if "BAD" in extra:
        bad = s.truth[s.truth["kind"] == "marker"].copy()
        bad.loc[bad.index[1], "object_id"] = "X99"
        bad.to_csv(tmp / "bad.csv", index=False)
        extra = ["--control", str(tmp / "bad.csv")]
    if "ONE" in extra:
        s.truth[s.truth["object_id"] == "M01"].to_csv(tmp / "one.csv", index=False)
        extra = ["--control", str(tmp / "one.csv")]
    assert _cli(tmp, *extra, "--out", str(tmp / f"o_{case[:4]}")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0] and err[0].startswith("geoloc calibrate: error:")


def test_cli_degenerate_drive_exit_2(tmp_path, rig8, capsys):
    track = synthetic_track(duration_s=20.0, speed_mps=0.0, heading0_deg=30.0)
    from geoloc.track import write_track

    write_track(track, tmp_path / "track.csv")
    _straight_drive_clicks(rig8, track, 3).to_csv(tmp_path / "clicks.csv", index=False)
    from synth import RIG_8CAM

    code = main(["calibrate", "--rig", str(RIG_8CAM), "--track", str(tmp_path / "track.csv"), "--clicks",
                 str(tmp_path / "clicks.csv"), "--fit", "latency", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "degenerate drive" in err[0]
    assert not (tmp_path / "out" / "rig.json").exists()


def test_shared_errors_do_not_shrink_with_more_clicks(tmp_path):
    """The fused sigma of the honest model keeps the calibration's part however many clicks there are."""
    s, rig, clicks, _ = _exact_demo(tmp_path)
    one = clicks[clicks["object_id"] == "S03"]
    many = pd.concat([one] * 10, ignore_index=True)
    noise = Noise()
    f1 = fuse_3d(rig, s.track, locate(rig, s.track, one, noise=noise), method="ground", noise=noise).iloc[0]
    f10 = fuse_3d(rig, s.track, locate(rig, s.track, many, noise=noise), method="ground", noise=noise).iloc[0]
    old = fuse_3d(rig, s.track, locate(rig, s.track, many, noise=noise), method="ground", noise=noise,
                  shared=False).iloc[0]
    assert f10["sigma_calibration_m"] == pytest.approx(f1["sigma_calibration_m"], rel=1e-6)
    assert f10["sigma_m"] > 0.9 * f1["sigma_m"]
    assert old["sigma_m"] < 0.5 * f10["sigma_m"]  # independent clicks: ten times the clicks, a third of the sigma


def test_demo_auto_does_not_lose_to_the_ground_plane(tmp_path):
    """On a flat road with a calibration error (the demo: 0.1 deg pitch and yaw), `auto` must not do worse than
    the ground plane (it used to pick 3D for 7 of 8 objects: median 0.196 m against 0.090 m)."""
    s = sim.simulate("demo", tmp_path / "demo", seed=1, render=False)
    rig = load_rig(s.out_dir / "rig.json")
    est = locate(rig, s.track, s.clicks_truth, latency_ms=100.0)
    t = s.truth.set_index("object_id")
    err = {}
    for m in ("ground", "auto"):
        f = fuse_3d(rig, s.track, est, method=m, latency_ms=100.0)
        tt = t.loc[f["object_id"]]
        err[m] = np.hypot(f["e_utm33"].to_numpy() - tt["e_utm33"].to_numpy(),
                          f["n_utm33"].to_numpy() - tt["n_utm33"].to_numpy())
        if m == "auto":  # the stated 95 % holds the truth
            d2 = err[m] ** 2 / (f["sigma_m"].to_numpy() ** 2 / 2)
            assert (d2 < 5.991 * 2).all()
    assert np.median(err["auto"]) <= np.median(err["ground"]) + 1e-3
    assert np.percentile(err["auto"], 95) <= np.percentile(err["ground"], 95) + 1e-3


def test_a_drive_mean_taken_in_leaves_only_the_wander(tmp_path):
    """`correlated_cov(reference_t_s=...)` is the covariance of a Gauss-Markov error minus its mean over the
    drive's clicks (what a fitted yaw leaves of the heading error): exact against the full covariance matrix,
    and against a Monte Carlo of the process itself; on a 20 s drive it is far below the whole error."""
    from geoloc.locate import GNSS_CORRELATION_S, correlated_cov

    tau = GNSS_CORRELATION_S
    t_drive = np.arange(0.0, 20.0, 0.5)  # the drive's clicks, one per bin
    obj = np.arange(12, 18)  # one object's clicks among them
    a = 0.5 + np.abs(np.random.default_rng(3).normal(size=(len(obj), 2, 1)))  # influences, one direction
    rho = np.exp(-np.abs(t_drive[:, None] - t_drive[None, :]) / tau)
    m = np.eye(len(t_drive)) - 1.0 / len(t_drive)  # e - mean(e)
    c_dm = (m @ rho @ m.T)[np.ix_(obj, obj)]
    exact = np.einsum("ia,ij,jb->ab", a[:, :, 0], c_dm, a[:, :, 0])
    got = correlated_cov(np.zeros(len(obj), dtype=np.intp), 1, a, t_drive[obj], tau, reference_t_s=t_drive)[0]
    np.testing.assert_allclose(got, exact, rtol=1e-9, atol=1e-12)
    whole = correlated_cov(np.zeros(len(obj), dtype=np.intp), 1, a, t_drive[obj], tau)[0]
    assert np.trace(got) < 0.5 * np.trace(whole)
    # Monte Carlo: the process at 5 Hz (the simulator's), its drive mean removed, through the influences
    rng = np.random.default_rng(4)
    phi = np.exp(-0.5 / tau)
    e = np.empty((20000, len(t_drive)))
    e[:, 0] = rng.standard_normal(20000)
    for i in range(1, len(t_drive)):
        e[:, i] = phi * e[:, i - 1] + np.sqrt(1 - phi**2) * rng.standard_normal(20000)
    d = e - e.mean(axis=1, keepdims=True)
    x = np.einsum("ia,ni->na", a[:, :, 0], d[:, obj])
    np.testing.assert_allclose(np.cov(x.T), got, rtol=0.05, atol=0.02 * np.trace(got))


def test_a_fitted_yaw_takes_in_the_mean_heading_error(tmp_path):
    """After a fit with the yaw, the fused sigma counts the heading's wander only (the fitted yaw holds the
    drive's mean heading error); uncalibrated, or without the yaw fitted, the whole heading error."""
    from geoloc.calibration import absorbed_pose_sources

    s, rig, clicks, _ = _exact_demo(tmp_path)
    prior = Calibration.prior(rig, 100.0)
    assert absorbed_pose_sources(prior, [CAM]) == ()
    cov = np.diag(np.full(len(prior.names), 1e-8))
    fitted = replace(prior, kind="fitted", fitted=(f"{CAM}.pitch_deg", f"{CAM}.yaw_deg"), cov=cov)
    no_yaw = replace(fitted, fitted=(f"{CAM}.pitch_deg",))
    assert absorbed_pose_sources(fitted, [CAM]) == ("heading_deg",)
    assert absorbed_pose_sources(no_yaw, [CAM]) == ()
    noise = Noise(gnss_m=0.0, pixel_px=0.01)
    est = locate(rig, s.track, clicks, latency_ms=100.0, noise=noise)
    sig = {name: fuse_3d(rig, s.track, est, method="ground", latency_ms=100.0, noise=noise, calibration=c)
           .set_index("object_id")["sigma_m"] for name, c in (("yaw", fitted), ("no_yaw", no_yaw))}
    # the demo's 20 s: most of the heading error is its drive mean, which the fitted yaw took in
    ratio = sig["yaw"] / sig["no_yaw"]
    assert (ratio < 0.9).all() and ratio.median() < 0.75  # least at the ends of the drive, farthest from its mean
    assert (sig["yaw"] > 0.05 * sig["no_yaw"]).all()  # its wander over the drive stays


def test_the_heading_wander_in_the_bends_does_not_become_latency(tmp_path):
    """On the highway oval the yaw rate reaches 10 deg/s in the bends, where 0.1 deg of GNSS heading error reads
    as 10 ms of latency. The fit estimates the heading's wander (nuisance parameters with its Gauss-Markov prior)
    instead of setting it to zero: with exact GNSS positions and clicks, only the heading noise, the latency
    comes out within 1.5 ms (a fit that ignores the wander is 6 ms off on this drive), and the stated sigma of
    the latency is no longer the wander's full size."""
    k = sim.Knobs(**{**sim.Knobs.zero().to_dict(), **{**INJECTED, "gnss_latency_ms": 100.0},
                     "heading_sigma_deg": 0.1, "gnss_corr_s": 10.0})
    s = sim.simulate("highway", tmp_path / "highway", seed=1, knobs=k, render=False)
    rig = load_rig(s.out_dir / "rig.json")
    ct = s.clicks_truth[(s.clicks_truth["distance_m"] <= 30.0) & (s.clicks_truth["frame"] % 4 == 0)]
    ct = ct.reset_index(drop=True)
    signs = s.truth[s.truth["object_id"].isin(ct["object_id"])]
    ctrl = check_control(signs.iloc[np.linspace(0, len(signs) - 1, 3).round().astype(int)])
    res = calibrate(rig, s.track, ct, ctrl, latency_ms=60.0, noise=Noise(gnss_m=0.0, heading_deg=0.1, pixel_px=0.1),
                    loo=False)
    cal = res.calibration
    assert abs(cal.latency_ms - 100.0) < 1.5, cal.latency_ms
    assert cal.latency_sigma_ms < 1.0
    want = _true_correction(rig, k)
    np.testing.assert_allclose(_fitted(cal)[:2], want[:2], atol=0.01)  # roll, pitch (deg)


def test_a_self_calibrated_latency_on_free_3d_points_carries_a_caution(tmp_path):
    """Without control points on a drive where every object is a free 3D point (the terrain drive: a track with
    pitch and roll), the fitted latency is weakly held and the model's sigma of it too small
    (`benchmarks.calibrate_mc`): the stated sigma is the larger of it and a block jackknife (calibration.json says
    both), the statement cautions, and calibration.json flags it; with control points none of that."""
    s = sim.simulate("terrain", tmp_path / "terrain", seed=1, knobs=sim.Knobs.zero(), render=False)
    rig = load_rig(s.out_dir / "rig.json")
    ct = s.clicks_truth[(s.clicks_truth["distance_m"] <= 30.0) & (s.clicks_truth["frame"] % 6 == 0)]
    ct = ct.reset_index(drop=True)
    noise = Noise(pixel_px=1.0, latency_ms=70.0)  # a latency assumed known to 70 ms: the bends observe it better
    alone = calibrate(rig, s.track, ct, None, latency_ms=100.0, noise=noise, loo=False)
    assert alone.calibration.meta["n_free_3d_points"] == alone.calibration.meta["n_objects"]
    assert LATENCY not in {u["parameter"] for u in alone.unobservable}
    assert "Caution" in alone.statement and alone.calibration.meta["latency_sigma_understated"]
    jk = alone.calibration.meta["latency_jackknife"]
    assert jk["blocks"] == 6 and len(jk["latency_ms_without_block"]) == 6
    spread = np.std(jk["latency_ms_without_block"]) * np.sqrt(jk["blocks"] - 1)  # (g-1)/g sum d^2
    assert jk["sigma"] == pytest.approx(spread, abs=0.01)  # the latencies are stored to 1 us
    assert alone.calibration.latency_sigma_ms == pytest.approx(max(jk["sigma"], jk["model_sigma"]), rel=1e-6)
    assert f"jackknife over {jk['blocks']} blocks" in alone.statement
    signs = s.truth[s.truth["object_id"].isin(ct["object_id"])]
    ctrl = check_control(signs.iloc[np.linspace(0, len(signs) - 1, 3).round().astype(int)])
    held = calibrate(rig, s.track, ct, ctrl, latency_ms=100.0, noise=noise, loo=False)
    assert "Caution" not in held.statement and not held.calibration.meta["latency_sigma_understated"]
    assert held.calibration.meta["latency_jackknife"] is None


def _last_terrain_problem(tmp_path, monkeypatch):
    """The simulated terrain drive (no calibration error) and the last `_Problem` its fit without control points
    solved (every object a free 3D point)."""
    import geoloc.calibrate as cal_mod

    seen = []
    solve = cal_mod._solve
    monkeypatch.setattr(cal_mod, "_solve", lambda pb, x0, fs: seen.append(pb) or solve(pb, x0, fs))
    s = sim.simulate("terrain", tmp_path / "terrain", seed=1, knobs=sim.Knobs.zero(), render=False)
    rig = load_rig(s.out_dir / "rig.json")
    ct = s.clicks_truth[(s.clicks_truth["distance_m"] <= 30.0) & (s.clicks_truth["frame"] % 6 == 0)]
    calibrate(rig, s.track, ct.reset_index(drop=True), None, latency_ms=100.0, noise=Noise(pixel_px=1.0), loo=False)
    return s, seen[-1]


def test_a_point_out_of_view_costs_the_fit_instead_of_silencing_its_clicks(tmp_path, monkeypatch):
    """A click the parameters cannot place (its 3D point has left the camera's view) must cost the fit, not drop
    out of it: with a residual of 0 there, moving an object's point out of view silenced its clicks and made a
    false minimum the solver stayed in (terrain without control: two signs' points 15-35 m away and the latency
    3-14 ms off). Moved behind the camera, the point's clicks get UNPLACED_SIGMAS and the cost grows."""
    import geoloc.calibrate as cal_mod

    s, pb = _last_terrain_problem(tmp_path, monkeypatch)
    x = pb.start()
    r0 = pb.residuals(x)
    k0 = pb.k  # the first 3D point's east, north, up follow theta in x
    pose = s.track.pose_at(pb.d.t_us[pb._sel3d[pb._code3d == 0]], 100.0)
    ahead = np.array([np.sin(np.radians(pose.heading_deg[0])), np.cos(np.radians(pose.heading_deg[0]))])
    x[k0:k0 + 2] -= 200.0 * ahead  # 200 m behind the car: no click of it projects
    r1 = pb.residuals(x)
    rows = pb.click_residuals(x)[pb._sel3d[pb._code3d == 0]]
    assert np.all(rows == cal_mod.UNPLACED_SIGMAS)
    assert r1 @ r1 > r0 @ r0 + 100.0


def test_a_problem_whose_3d_points_have_no_click_in_use_still_evaluates(tmp_path, monkeypatch):
    """The jackknife refits without a block of objects, and a block can take every click of the drive's 3D points
    (or the outlier test every click of one): their points then have only their prior, and the residuals and the
    Jacobian must still agree in shape (they did not: the Jacobian looked for pixel rows that were not built)."""
    import geoloc.calibrate as cal_mod

    s, pb = _last_terrain_problem(tmp_path, monkeypatch)
    for gone in (pb.d.code == pb.idx3d[0], pb.d.is3d[pb.d.code]):  # one point's clicks, every 3D point's clicks
        p = cal_mod._Problem(pb.rig, pb.track, pb.d, pb.params, pb.theta0, pb.latency0, pb.noise, pb.keep & ~gone,
                             None, True)
        x = p.start()
        r, jac = p.residuals(x), p.jacobian(x)
        assert jac.shape == (len(r), len(x))
        # the first point's columns: its prior rows only (1 / POINT_PRIOR_M on the diagonal), no click of it
        cols = slice(p.k, p.k + 3)
        assert np.count_nonzero(np.abs(jac[:, cols]) > 1e-9) == 3
        assert np.allclose(np.abs(jac[:, cols]).max(axis=0), 1.0 / cal_mod.POINT_PRIOR_M)
