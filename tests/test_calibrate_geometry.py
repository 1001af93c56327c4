"""`geoloc calibrate-geometry`: one camera's corrections from a road vanishing point and known ground lengths.

Synthetic cases project known road geometry (lane lines 3.5 m apart, a 9 m dash) through a camera with injected
corrections and fit it back; the real case is the Vegbilder image Fy06_Fv286_hp01_F2_m4478.jpg, whose lane-line
vanishing point was read by hand (geoloc.vegbilder's docstring) and whose centre-line dashes are measured here.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from synth import SHARED, one_line_error

from geoloc.calibrate import write_calibration
from geoloc.calibrate_geometry import calibrate_geometry, check_geometry, vanishing_point
from geoloc.calibration import calibration_beside, read_calibration
from geoloc.errors import InputError
from geoloc.ground import ground_point, rig_to_pixel
from geoloc.locate import Noise
from geoloc.rig import load_rig, rig_from_dict

CAM = "cam"
F_PX, CX, CY, H_M = 1900.0, 959.0, 382.7, 1.77  # the Vegbilder test set's pinhole (geoloc.vegbilder)
# exact measurements: the click noise and the length sigmas tiny, the priors wide (they hardly pull)
EXACT = Noise(pixel_px=0.01, cam_pitch_deg=2.0, cam_yaw_deg=2.0, cam_roll_deg=2.0, cam_height_m=0.2)
TINY_M = 1e-4


def rig_dict(rpy_correction=(0.0, 0.0, 0.0), height_correction_m=0.0) -> dict:
    """A Vegbilder-like rig: one level pinhole at 1.77 m, with an optional DriveWorks correction already in it."""
    sensor = {"name": CAM, "protocol": "camera.virtual", "parameter": "",
              "properties": {"Model": "pinhole", "width": "2692", "height": "1032", "cx": str(CX), "cy": str(CY),
                             "fx": str(F_PX), "fy": str(F_PX), "distortion": "0 0 0"},
              "nominalSensor2Rig_FLU": {"roll-pitch-yaw": [0.0, 0.0, 0.0], "t": [0.0, 0.0, H_M]}}
    if any(rpy_correction) or height_correction_m:
        sensor["correction_sensor_R_FLU"] = {"roll-pitch-yaw": list(rpy_correction)}
        sensor["correction_rig_T"] = [0.0, 0.0, height_correction_m]
    return {"rig": {"sensors": [sensor], "vehicle": {"valid": False}, "vehicleio": []}, "version": 7,
            "geoloc": {"noise": {"cam_pitch_deg": 0.75, "cam_yaw_deg": 0.65}}}  # as import-vegbilder declares


def with_extra(d: dict, rpy, dh) -> dict:
    """`d` with corrections (roll, pitch, yaw deg; height m) added to its camera's."""
    out = json.loads(json.dumps(d))
    s = out["rig"]["sensors"][0]
    old = s.get("correction_sensor_R_FLU", {}).get("roll-pitch-yaw", [0.0, 0.0, 0.0])
    s["correction_sensor_R_FLU"] = {"roll-pitch-yaw": [a + b for a, b in zip(old, rpy, strict=True)]}
    t = s.get("correction_rig_T", [0.0, 0.0, 0.0])
    s["correction_rig_T"] = [t[0], t[1], t[2] + dh]
    return out


def px(rig, points_xy) -> np.ndarray:
    """Pixels of ground points (x ahead, y left, on z = 0) in the rig's camera."""
    p = np.column_stack([np.asarray(points_xy, float), np.zeros(len(points_xy))])
    uv, status = rig_to_pixel(rig.cameras[CAM], p)
    assert (status == 0).all()
    return uv


def road_geometry(true_rig, segments=True, lengths=("dash", "lane10", "lane20")) -> pd.DataFrame:
    """The vanishing point of lane lines at y = +-1.75 m (as two segments from 8 to 20 m, or the point itself),
    a 9 m dash on the left line from 8 m, the lane width at 10 m and at 20 m: all exact through `true_rig`."""
    rows = []
    if segments is not None:
        a = px(true_rig, [[8, 1.75], [20, 1.75], [8, -1.75], [20, -1.75]])
        if segments:
            rows.append(dict(kind="vanishing", label="lane lines", **dict(zip(
                ["u1", "v1", "u2", "v2", "u3", "v3", "u4", "v4"], a.ravel(), strict=True))))
        else:
            vp, _ = vanishing_point(a.reshape(1, 4, 2), 1.0)
            rows.append(dict(kind="vanishing", label="vp", u1=vp[0, 0], v1=vp[0, 1]))
    ends = {"dash": ([[8, 1.75], [17, 1.75]], 9.0), "lane10": ([[10, 1.75], [10, -1.75]], 3.5),
            "lane20": ([[20, 1.75], [20, -1.75]], 3.5), "gap": ([[17, 1.75], [20, 1.75]], 3.0)}
    for name in lengths:
        pts, length = ends[name]
        uv = px(true_rig, pts)
        rows.append(dict(kind="length", label=name, u1=uv[0, 0], v1=uv[0, 1], u2=uv[1, 0], v2=uv[1, 1],
                         length_m=length, sigma_m=TINY_M))
    return pd.DataFrame(rows)


def fitted(cal, cam=CAM) -> np.ndarray:
    return np.array([cal.value(f"{cam}.{p}") for p in ("roll_deg", "pitch_deg", "yaw_deg", "height_m")])


def unobservable(res) -> set[str]:
    return {u["parameter"].split(".", 1)[1] for u in res.unobservable}


@pytest.mark.parametrize("rpy_in", [(0.0, 0.0, 0.0), (0.3, -1.0, 2.0)])
def test_recovers_injected_pitch_yaw_and_height(tmp_path, rpy_in):
    """A vanishing point (two segments), a dash and two lane widths, exact: pitch and yaw to 0.01 deg and height
    to 2 mm, on a rig with no correction and on one that has a correction of its own already (added to)."""
    base = rig_dict(rpy_in, 0.02 if any(rpy_in) else 0.0)
    rig = rig_from_dict(base)
    inject = (0.0, 0.7, -0.6)
    true_rig = rig_from_dict(with_extra(base, inject, 0.05))
    res = calibrate_geometry(rig, road_geometry(true_rig), fit=("pitch", "yaw", "height"), noise=EXACT)
    got = fitted(res.calibration)
    assert abs(got[1] - 0.7) < 0.01 and abs(got[2] + 0.6) < 0.01, got
    assert abs(got[3] - 0.05) < 0.002, got
    assert unobservable(res) == set()
    assert res.calibration.kind == "fitted" and res.calibration.fitted == (f"{CAM}.pitch_deg", f"{CAM}.yaw_deg",
                                                                          f"{CAM}.height_m")
    # the written rig reproduces the fit: it reads every given length (and the vanishing point) exactly
    write_calibration(res.calibration, rig, tmp_path)
    out = load_rig(tmp_path / "rig.json")
    geo = road_geometry(true_rig)
    lengths = geo[geo["kind"] == "length"]
    for r in lengths.itertuples():
        p, _ = ground_point(out.cameras[CAM], np.array([[r.u1, r.v1], [r.u2, r.v2]]), check_car_mask=False)
        assert np.hypot(*(p[1, :2] - p[0, :2])) == pytest.approx(r.length_m, abs=2e-3)
    cal = calibration_beside(tmp_path / "rig.json")
    assert cal is not None and np.allclose(fitted(cal), got)
    assert read_calibration(tmp_path / "calibration.json").meta["method"].startswith("known geometry")


def test_recovers_roll_too_from_lane_widths_at_two_distances():
    """Roll turns the image about its centre: lane widths at 10 and 20 m, the dash and the gap after it, and
    the vanishing point determine it with the others (exact measurements: to 0.01 deg)."""
    rig = rig_from_dict(rig_dict())
    true_rig = rig_from_dict(with_extra(rig_dict(), (0.4, 0.5, 0.3), -0.03))
    res = calibrate_geometry(rig, road_geometry(true_rig, lengths=("dash", "gap", "lane10", "lane20")),
                             noise=EXACT)
    got = fitted(res.calibration)
    np.testing.assert_allclose(got[:3], [0.4, 0.5, 0.3], atol=0.01)
    assert abs(got[3] + 0.03) < 0.002


def test_a_vanishing_point_alone_says_height_is_not_observable():
    rig = rig_from_dict(rig_dict())
    true_rig = rig_from_dict(with_extra(rig_dict(), (0.0, 0.7, -0.6), 0.05))
    res = calibrate_geometry(rig, road_geometry(true_rig, segments=False, lengths=()), noise=EXACT)
    got = fitted(res.calibration)
    assert abs(got[1] - 0.7) < 0.01 and abs(got[2] + 0.6) < 0.01  # pitch, yaw from the point itself
    assert "height_m" in unobservable(res)
    assert "a vanishing point fixes directions, not scale" in res.statement
    assert abs(res.calibration.sigma(f"{CAM}.height_m") - EXACT.cam_height_m) < 0.01 * EXACT.cam_height_m
    assert len(res.table) == 1 and np.isnan(res.table["loo"].iloc[0])  # one measurement: no leave-one-out


def test_one_length_says_yaw_and_roll_are_not_observable():
    rig = rig_from_dict(rig_dict())
    true_rig = rig_from_dict(with_extra(rig_dict(), (0.0, 0.7, -0.6), 0.0))
    res = calibrate_geometry(rig, road_geometry(true_rig, segments=None, lengths=("dash",)), noise=EXACT)
    assert {"yaw_deg", "roll_deg"} <= unobservable(res)
    assert "give a vanishing point" in res.statement and "roll turns the image" in res.statement
    with pytest.raises(InputError, match="nothing of --fit yaw is observable"):
        calibrate_geometry(rig, road_geometry(true_rig, segments=None, lengths=("dash",)), fit=("yaw",),
                           noise=EXACT)


def test_leave_one_out_finds_the_wrong_length():
    """Exact measurements predict each other (leave-one-out within a sigma); a "9 m" dash that is really 12 m
    long is far off its leave-one-out prediction, and the fit says the measurements disagree."""
    rig = rig_from_dict(rig_dict())
    true_rig = rig_from_dict(with_extra(rig_dict(), (0.0, 0.7, -0.6), 0.0))
    noise = replace(EXACT, pixel_px=1.0)
    geo = road_geometry(true_rig, lengths=("dash", "gap", "lane10", "lane20"))
    geo["sigma_m"] = 0.05
    good = calibrate_geometry(rig, geo, noise=noise)
    assert (good.table["loo_sigmas"].abs() < 1.0).all(), good.table
    bad = geo.copy()
    bad.loc[1, "length_m"] = 12.0  # the dash
    res = calibrate_geometry(rig, bad, noise=noise)
    z = res.table.set_index("label")["loo_sigmas"]
    assert abs(z["dash"]) > 5 and abs(z["dash"]) == z.abs().max(), res.table
    assert "the covariance is scaled by" in res.statement


@pytest.mark.shared
@pytest.mark.parametrize("camera, ahead", [("C3_tricam120", 1.0), ("C4_rearCam", -1.0)])
def test_an_ftheta_camera_of_the_naplab_rig_looking_ahead_or_back(camera, ahead):
    """The NAPLab rig's f-theta cameras, the front one and the rear one (lines along the road meet behind the
    car there): injected pitch, yaw and height come back from a vanishing point, a dash and two lane widths."""
    from synth import RIG_8CAM

    raw = json.loads(RIG_8CAM.read_text())
    rig = rig_from_dict(raw, str(RIG_8CAM))
    true = json.loads(json.dumps(raw))
    s = next(x for x in true["rig"]["sensors"] if x["name"] == camera)
    old = (s.get("correction_sensor_R_FLU") or {}).get("roll-pitch-yaw", [0.0, 0.0, 0.0])
    s["correction_sensor_R_FLU"] = {"roll-pitch-yaw": [old[0], old[1] + 0.3, old[2] - 0.2]}
    t = s.get("correction_rig_T") or [0.0, 0.0, 0.0]
    s["correction_rig_T"] = [t[0], t[1], t[2] + 0.03]
    cam = rig_from_dict(true, "true").cameras[camera]
    x0 = cam.t_rig_m[0]

    def uv(points):
        p = np.column_stack([np.asarray(points, float), np.zeros(len(points))])
        out, status = rig_to_pixel(cam, p)
        assert (status == 0).all()
        return out

    lines = uv([[x0 + ahead * 8, 1.75], [x0 + ahead * 20, 1.75], [x0 + ahead * 8, -1.75], [x0 + ahead * 20, -1.75]])
    rows = [dict(kind="vanishing", **dict(zip(["u1", "v1", "u2", "v2", "u3", "v3", "u4", "v4"], lines.ravel(),
                                                strict=True)))]
    for (a, b), length in (([[8, 1.75], [17, 1.75]], 9.0), ([[10, 1.75], [10, -1.75]], 3.5),
                           ([[20, 1.75], [20, -1.75]], 3.5)):
        e = uv([[x0 + ahead * a[0], a[1]], [x0 + ahead * b[0], b[1]]])
        rows.append(dict(kind="length", u1=e[0, 0], v1=e[0, 1], u2=e[1, 0], v2=e[1, 1], length_m=length,
                         sigma_m=TINY_M))
    res = calibrate_geometry(rig, pd.DataFrame(rows), camera=camera, fit=("pitch", "yaw", "height"), noise=EXACT)
    got = fitted(res.calibration, camera)
    assert abs(got[1] - 0.3) < 0.01 and abs(got[2] + 0.2) < 0.01 and abs(got[3] - 0.03) < 0.002, got


# ------------------------------------------------------------------------------------------- the command line


def run_cli(*args):
    p = subprocess.run([sys.executable, "-m", "geoloc.cli", "calibrate-geometry", *map(str, args)],
                       capture_output=True, text=True, timeout=300)
    return p.returncode, p.stdout, p.stderr


def write_rig(path, d) -> None:
    path.write_text(json.dumps(d))


def test_cli_writes_the_rig_and_prints_the_camera_line(tmp_path):
    write_rig(tmp_path / "rig.json", rig_dict())
    true_rig = rig_from_dict(with_extra(rig_dict(), (0.0, 0.7, -0.6), 0.0))
    road_geometry(true_rig, lengths=("dash",)).to_csv(tmp_path / "geometry.csv", index=False)
    code, out, err = run_cli("--rig", tmp_path / "rig.json", "--geometry", tmp_path / "geometry.csv",
                             "--pixel-sigma-px", "0.01", "--fit", "pitch,yaw", "--out", tmp_path / "cal")
    assert code == 0, err
    line = [ln for ln in out.splitlines() if ln.startswith(f"{CAM}: ")]
    assert len(line) == 1 and "pitch=+0.70" in line[0] and "yaw=-0.60" in line[0], out
    assert "leave-one-out" in out and 'row 3 length "dash", along' in out
    cal = read_calibration(tmp_path / "cal" / "calibration.json")
    assert cal.meta["measurements"][1]["given"] == 9.0
    d = json.loads((tmp_path / "cal" / "rig.json").read_text())
    assert d["rig"]["sensors"][0]["correction_sensor_R_FLU"]["roll-pitch-yaw"][1] == pytest.approx(0.7, abs=0.01)


GOOD = "kind,u1,v1,u2,v2,length_m\nvanishing,959,383,,,\nlength,500,800,600,700,9\n"


@pytest.mark.parametrize("csv, args, needles", [
    ("kind,u1,v1\n", (), ["geometry.csv", "no measurements"]),
    (GOOD.replace(",9\n", ",0\n"), (), ["row 3", "length_m is 0"]),
    (GOOD.replace("500,800,600,700", "500,300,600,700"), (), ["row 3", "(u1, v1) = (500, 300)", "horizon"]),
    (GOOD.replace("600,700,9", "500,800,9"), (), ["row 3", "one point"]),
    (GOOD.replace("vanishing", "horizon"), (), ["row 2", "kind 'horizon'"]),
    (GOOD.replace(",9\n", ",\n"), (), ["row 3", "length_m is empty"]),
    ("kind,u1,v1,u2,v2,u3,v3,u4,v4\nvanishing,0,900,100,800,500,900,600,800\n", (), ["row 2", "parallel"]),
    ("kind,u1,v1,u2,v2,u3,v3,u4,v4\nvanishing,0,800,100,900,900,800,800,900\n", (), ["row 2", "not above them"]),
    ("kind,u1,v1,u2,v2,u3,v3\nvanishing,0,900,100,800,900,900\n", (), ["row 2", "u4 is empty"]),
    ("kind,v1\nvanishing,900\n", (), ["geometry.csv", "u1"]),
    (GOOD, ("--camera", "nosuch"), ["no camera named 'nosuch'"]),
    (GOOD, ("--fit", "latency"), ["--fit", "latency is not fitted from one image"]),
    (GOOD, ("--fit", "pitch,tilt"), ["--fit", "unknown parameter(s) tilt"]),
])
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, csv, args, needles):
    from geoloc.cli import main

    write_rig(tmp_path / "rig.json", rig_dict())
    (tmp_path / "geometry.csv").write_text(csv)
    code = main(["calibrate-geometry", "--rig", str(tmp_path / "rig.json"), "--geometry",
                 str(tmp_path / "geometry.csv"), "--out", str(tmp_path / "cal"), *args])
    one_line_error(code, capsys.readouterr().err, *needles)
    assert not (tmp_path / "cal").exists()


def test_out_in_the_rigs_own_folder_is_refused_and_the_rig_kept(tmp_path, capsys):
    """--out the folder of the input rig.json would overwrite it with the corrected rig: refused, nothing written."""
    from geoloc.cli import main

    write_rig(tmp_path / "rig.json", rig_dict())
    (tmp_path / "geometry.csv").write_text(GOOD)
    before = (tmp_path / "rig.json").read_bytes()
    code = main(["calibrate-geometry", "--rig", str(tmp_path / "rig.json"), "--geometry",
                 str(tmp_path / "geometry.csv"), "--out", str(tmp_path)])
    one_line_error(code, capsys.readouterr().err, "--out", "refusing to overwrite an input")
    assert (tmp_path / "rig.json").read_bytes() == before and not (tmp_path / "calibration.json").exists()


def test_a_rig_of_several_cameras_needs_the_camera_named():
    rig = rig_from_dict(rig_dict())
    two = rig_dict()
    two["rig"]["sensors"].append({**two["rig"]["sensors"][0], "name": "other"})
    with pytest.raises(InputError, match="the rig has 2 cameras .* name the one") as e:
        calibrate_geometry(rig_from_dict(two), check_geometry(pd.DataFrame([{"kind": "vanishing", "u1": 959,
                                                                             "v1": 383}])))
    assert e.value.where == "--camera"
    assert calibrate_geometry(rig, pd.DataFrame([{"kind": "vanishing", "u1": 959, "v1": 383}])).calibration


# ------------------------------------------------------------------------- the real image (../shared, in place)

VEG = SHARED / "reference" / "vegbilder"
FV286 = VEG / "Fv286_hp01_F2_2018-06-21"

# Fy06_Fv286_hp01_F2_m4478.jpg's yellow centre-line dashes, their ends on the dash's centre line: from a colour
# threshold (R - B > 60 and R > 120), the connected components below row 400 left of the seam, each dash's axis by
# PCA of its pixels and its end points where the pixels within 1 px of that axis end; checked on 6x zoomed crops.
# Dash B begins ~10 m ahead; C is the next one (~23-30 m); A the one before B, cut by the image's bottom edge.
DASH_B = ((460.5, 715.7), (676.4, 544.2))  # 9 m
GAP_BC = ((676.4, 544.2), (702.5, 519.6))  # 3 m
DASH_C = ((702.5, 519.6), (763.6, 466.5))  # 9 m
GAP_AB = ((290.5, 847.3), (460.5, 715.7))  # 3 m
# tests/test_vegbilder.py's inner edges of the lane: yellow's right end, white's left end, rows 700 and 950
LANE_700 = ((492.0, 700.0), (1186.0, 700.0))
LANE_950 = ((179.0, 950.0), (1372.0, 950.0))
LANE_M, LANE_SIGMA_M = 3.5, 0.15  # "probably 3.5 m" (geoloc.vegbilder): between inner edges, to +-0.15 m
VP_BY_HAND = (938.0, 359.0)  # the lane lines' vanishing point (geoloc.vegbilder's docstring)


def length_row(label, ends, length_m, sigma_m=0.1):
    (u1, v1), (u2, v2) = ends
    return dict(kind="length", label=label, u1=u1, v1=v1, u2=u2, v2=v2, length_m=length_m, sigma_m=sigma_m)


@pytest.fixture(scope="module")
def fv286_rig(tmp_path_factory):
    from geoloc.vegbilder import import_vegbilder

    out = tmp_path_factory.mktemp("veg") / "fv286"
    import_vegbilder(FV286, out, position="centreline")
    return out / "rig.json"


def read_lengths(rig, rows) -> dict:
    cam = rig.cameras["vegbilder"]
    out = {}
    for label, ends in rows.items():
        p, _ = ground_point(cam, np.array(ends), check_car_mask=False)
        out[label] = float(np.hypot(*(p[1, :2] - p[0, :2])))
    return out


@pytest.mark.shared
def test_the_real_image_from_its_vanishing_point_and_one_dash(fv286_rig, tmp_path):
    """The hand-read vanishing point and the dash ~10 m ahead with the gap after it (9 m + 3 m, the Norwegian
    warning line): the fit moves pitch by ~0.7 deg, as the calibration's horizon 24 px below the vanishing point
    predicts (atan(24 / 1900) = 0.72 deg), and yaw by ~-0.63 (TiltPoint 21 px right of it). The fitted rig then
    reads the lane's inner edges, which the fit did not see, at 3.5 m within their sigma (3.87 / 3.72 m before),
    and the dash and the gap within 1.5 of their stated sigmas (10.7 m / 3.7 m before)."""
    rig = load_rig(fv286_rig)
    geo = pd.DataFrame([dict(kind="vanishing", label="lane lines (by hand)", u1=VP_BY_HAND[0], v1=VP_BY_HAND[1]),
                        length_row("dash", DASH_B, 9.0), length_row("gap", GAP_BC, 3.0)])
    geo.to_csv(tmp_path / "geometry.csv", index=False)
    code, out, err = run_cli("--rig", fv286_rig, "--geometry", tmp_path / "geometry.csv", "--out", tmp_path / "cal")
    assert code == 0, err
    cal = read_calibration(tmp_path / "cal" / "calibration.json")
    roll, pitch, yaw, height = fitted(cal, "vegbilder")
    assert 0.6 < pitch < 0.8 and cal.sigma("vegbilder.pitch_deg") < 0.1, (pitch, out)
    assert -0.75 < yaw < -0.5 and cal.sigma("vegbilder.yaw_deg") < 0.1, (yaw, out)
    # the rig declares the Vegbilder calibration's height exact to Noise's 1 cm: lengths of 0.1 m cannot move it
    assert {u["parameter"] for u in cal.meta["unobservable"]} == {"vegbilder.roll_deg", "vegbilder.height_m"}
    assert "Not observable" in out and "vegbilder.height_m" in out
    before = read_lengths(rig, {"lane700": LANE_700, "lane950": LANE_950, "dash": DASH_B, "gap": GAP_BC})
    after = read_lengths(load_rig(tmp_path / "cal" / "rig.json"),
                         {"lane700": LANE_700, "lane950": LANE_950, "dash": DASH_B, "gap": GAP_BC})
    assert before["lane700"] > 3.8 and before["dash"] > 10.5  # the uncorrected calibration: ~12 % long
    assert abs(after["lane700"] - LANE_M) < LANE_SIGMA_M and abs(after["lane950"] - LANE_M) < LANE_SIGMA_M, after
    table = {m["label"]: m for m in cal.meta["measurements"]}
    for label, given in (("dash", 9.0), ("gap", 3.0)):
        assert table[label]["after"] == pytest.approx(after[label], abs=1e-6)
        assert abs(after[label] - given) < 1.5 * table[label]["sigma"], (label, after[label], table[label])
        assert abs(table[label]["loo_sigmas"]) < 2.0


@pytest.mark.shared
def test_the_real_image_disagrees_with_a_flat_pinhole_road_beyond_the_near_dash(fv286_rig):
    """What the fit cannot make right, pinned: with every measurement (the next dash ~25 m ahead, the gap before
    the near dash at the image's corner, both lane widths), a flat road seen through a distortion-free pinhole
    does not fit them all: the far dash still reads ~10.5 m and the corner gap ~2.5 m, chi-square is ~7 per
    degree of freedom, and the fit says so by scaling its covariance (the sigmas grow; pitch stays ~0.7 deg)."""
    rig = load_rig(fv286_rig)
    geo = pd.DataFrame([dict(kind="vanishing", label="vp", u1=VP_BY_HAND[0], v1=VP_BY_HAND[1]),
                        length_row("dash", DASH_B, 9.0), length_row("gap", GAP_BC, 3.0),
                        length_row("far dash", DASH_C, 9.0), length_row("corner gap", GAP_AB, 3.0),
                        length_row("lane700", LANE_700, LANE_M, LANE_SIGMA_M),
                        length_row("lane950", LANE_950, LANE_M, LANE_SIGMA_M)])
    res = calibrate_geometry(rig, geo)
    t = res.table.set_index("label")
    assert t.loc["far dash", "after"] > 10.0 and t.loc["corner gap", "after"] < 2.7, t
    assert res.calibration.meta["residual_scale"] > 2.0
    assert "the covariance is scaled by" in res.statement
    assert 0.6 < res.calibration.value("vegbilder.pitch_deg") < 0.8
