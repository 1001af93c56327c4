"""DriveWorks rig loading: reference rigs, extrinsic sign conventions, car mask, copies, bad files."""

from __future__ import annotations

import base64
import copy
import json
from pathlib import Path

import numpy as np
import pytest

from geoloc import status
from geoloc.cameras import FThetaCamera, PinholeCamera
from geoloc.errors import InputError
from geoloc.rig import S_RDF_TO_FLU, RigCamera, load_rig, rig_from_dict, rotation_rpy_deg

SHARED = Path(__file__).resolve().parents[2] / "shared"
RIG_8CAM = SHARED / "reference/rigs/naplab_ntnu_kia_niro_8cam_rig.json"
RIG_3CAM = SHARED / "reference/rigs/naplab_ntnu_nobadcam_rig.json"
NAMES_8 = [
    "C1_front60Single",
    "C2_tricam60",
    "C3_tricam120",
    "C4_rearCam",
    "C5_R1",
    "C6_L1",
    "C7_L2",
    "C8_R2",
]


@pytest.fixture(scope="module")
def rig8():
    return load_rig(RIG_8CAM)


@pytest.fixture()
def raw8():
    return json.loads(RIG_8CAM.read_text())


def _write(tmp_path, d, name="rig.json"):
    p = tmp_path / name
    p.write_text(json.dumps(d))
    return p


# ------------------------------------------------------------------------------------------------------------
# The reference rigs
# ------------------------------------------------------------------------------------------------------------


def test_reference_rigs_load(rig8):
    assert list(rig8.cameras) == NAMES_8
    assert list(rig8.gnss) == ["gnss50:vehicle", "gnss52:vehicle"]
    assert np.array_equal(rig8.gnss_lever_arm_rig_m, [0, 0, 0])
    assert rig8.source == str(RIG_8CAM)
    assert rig8.raw == json.loads(RIG_8CAM.read_text())  # can be written back unchanged
    rig3 = load_rig(RIG_3CAM)
    assert list(rig3.cameras) == ["C1_front60Single", "C2_tricam60", "C4_rearCam"]
    assert len(rig3.gnss) == 2
    for name, cam in rig3.cameras.items():  # the same calibration as the 8-camera file
        other = rig8.cameras[name]
        assert np.array_equal(cam.R_cam2rig, other.R_cam2rig) and np.array_equal(cam.t_rig_m, other.t_rig_m)


def test_camera_fields(rig8):
    c1 = rig8.cameras["C1_front60Single"]
    assert isinstance(c1.model, FThetaCamera) and (c1.model.width, c1.model.height) == (1920, 1208)
    assert np.allclose(c1.t_rig_m, [1.8162150382995605, 0.22106018662452698, 1.5156701803207397])
    assert np.allclose(c1.rpy_deg, [1.6242992877960205, 2.82977557182312, 2.152301788330078])
    assert c1.parameter == "video=C1_front60Single.h264,timestamp=C1_front60Single.h264.timestamps"
    assert c1.parameters == {
        "video": "C1_front60Single.h264",
        "timestamp": "C1_front60Single.h264.timestamps",
    }
    for cam in rig8.cameras.values():
        R = cam.R_cam2rig
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
        with pytest.raises(ValueError):
            cam.t_rig_m[0] = 0.0  # read-only


def test_camera_lookup(rig8):
    assert rig8.camera("C3_tricam120") is rig8.cameras["C3_tricam120"]
    assert rig8.camera("C3") is rig8.cameras["C3_tricam120"]  # unique prefix
    with pytest.raises(InputError) as err:
        rig8.camera("C9")
    assert "no camera named 'C9'" in str(err.value) and "C1_front60Single, C2_tricam60" in str(err.value)
    with pytest.raises(InputError, match="ambiguous"):
        rig8.camera("C")


# ------------------------------------------------------------------------------------------------------------
# Extrinsic conventions
# ------------------------------------------------------------------------------------------------------------


def test_c1_looks_slightly_down_and_left(rig8):
    """C1 has pitch +2.83 deg and yaw +2.15 deg: positive pitch is down, positive yaw is left."""
    c1 = rig8.cameras["C1_front60Single"]
    axis = c1.axis_rig
    assert axis[0] > 0.99  # forward
    assert axis[2] < 0 and np.degrees(np.arcsin(-axis[2])) == pytest.approx(2.83, abs=0.01)  # down
    assert axis[1] > 0 and c1.yaw_deg == pytest.approx(2.1523, abs=1e-3)  # left (+y)
    assert c1.pitch_down_deg == pytest.approx(2.8298, abs=1e-3)
    # the principal point's pixel looks the same way; a pixel below it looks further down
    ray_cam = c1.model.pixel_to_ray(np.array([c1.model.principal_point_px, [846.86, 1100.0]]))
    ray_rig = ray_cam @ c1.R_cam2rig.T
    assert np.allclose(ray_rig[0], axis, atol=1e-12) and ray_rig[1, 2] < ray_rig[0, 2]


def test_sign_facts_one_angle_at_a_time(rig8):
    model = rig8.cameras["C1_front60Single"].model
    down = RigCamera.from_rpy("p", model, [0, 5, 0], [0, 0, 1])
    left = RigCamera.from_rpy("y", model, [0, 0, 10], [0, 0, 1])
    level = RigCamera.from_rpy("0", model, [0, 0, 0], [0, 0, 1])
    assert np.allclose(level.R_cam2rig, S_RDF_TO_FLU)
    assert down.axis_rig[2] < 0 and down.pitch_down_deg == pytest.approx(5)
    assert left.axis_rig[1] > 0 and left.yaw_deg == pytest.approx(10)
    # camera x (image right) is rig -y (right), camera y (image down) is rig -z (down)
    assert np.allclose(level.R_cam2rig @ [1, 0, 0], [0, -1, 0]) and np.allclose(
        level.R_cam2rig @ [0, 1, 0], [0, 0, -1]
    )
    # positive roll turns the image's right side down (camera x gets a -z component)
    rolled = RigCamera.from_rpy("r", model, [10, 0, 0], [0, 0, 1])
    assert (rolled.R_cam2rig @ [1, 0, 0])[2] < 0


def test_rear_camera_looks_backwards(rig8):
    c4 = rig8.cameras["C4_rearCam"]
    assert c4.axis_rig[0] < -0.99 and c4.yaw_deg == pytest.approx(178.94, abs=0.01)


def test_corrections_and_old_key(tmp_path, raw8):
    sensor = raw8["rig"]["sensors"][0]
    sensor["correction_sensor_R_FLU"] = {"roll-pitch-yaw": [0.0, 0.5, -0.25]}
    sensor["correction_rig_T"] = [0.01, -0.02, 0.03]
    cam = load_rig(_write(tmp_path, raw8)).cameras["C1_front60Single"]
    nominal = sensor["nominalSensor2Rig_FLU"]
    R = rotation_rpy_deg(nominal["roll-pitch-yaw"]) @ rotation_rpy_deg([0, 0.5, -0.25]) @ S_RDF_TO_FLU
    assert np.allclose(cam.R_cam2rig, R, atol=1e-14)
    assert np.allclose(cam.t_rig_m, np.add(nominal["t"], [0.01, -0.02, 0.03]))
    assert np.allclose(rotation_rpy_deg(cam.rpy_deg) @ S_RDF_TO_FLU, R, atol=1e-12)  # combined angles
    assert cam.rpy_deg[1] == pytest.approx(2.83 + 0.5, abs=0.02)
    # the older key holds the same structure
    sensor = raw8["rig"]["sensors"][1]
    sensor["sensor2Rig"] = sensor.pop("nominalSensor2Rig_FLU")
    rig = load_rig(_write(tmp_path, raw8, "old.json"))
    assert np.allclose(rig.cameras["C2_tricam60"].rpy_deg, sensor["sensor2Rig"]["roll-pitch-yaw"])


def test_with_extrinsics_offset_and_with_model(rig8):
    c1 = rig8.cameras["C1_front60Single"]
    moved = c1.with_extrinsics_offset(d_pitch_deg=1.0, d_yaw_deg=-0.5, d_t_m=(0, 0, 0.1))
    assert moved.pitch_down_deg == pytest.approx(c1.pitch_down_deg + 1.0, abs=1e-3)
    assert moved.yaw_deg == pytest.approx(c1.yaw_deg - 0.5, abs=1e-3)
    assert np.allclose(moved.t_rig_m, c1.t_rig_m + [0, 0, 0.1])
    assert np.allclose(moved.rpy_deg, c1.rpy_deg + [0, 1.0, -0.5])
    assert moved.model is c1.model and moved.name == c1.name
    assert np.allclose(c1.rpy_deg, [1.6242992877960205, 2.82977557182312, 2.152301788330078])  # unchanged
    same = c1.with_extrinsics_offset()
    assert np.allclose(same.R_cam2rig, c1.R_cam2rig, atol=1e-15)
    pin = PinholeCamera(1920, 1208, 960, 604, 1800, 1800)
    swapped = c1.with_model(pin)
    assert swapped.model is pin and np.array_equal(swapped.R_cam2rig, c1.R_cam2rig)
    assert swapped.car_mask() is not None


# ------------------------------------------------------------------------------------------------------------
# Car mask
# ------------------------------------------------------------------------------------------------------------


def test_car_mask_decodes_to_a_bonnet(rig8):
    c3 = rig8.cameras["C3_tricam120"]
    assert c3.car_mask_lowres.shape == (302, 480)  # resolution [480, 302] = [width, height]
    mask = c3.car_mask()
    assert mask.shape == (1208, 1920) and mask.dtype == bool
    assert mask[-1, 960] and mask[1180:, 940:1000].all()  # bottom centre: car
    assert not mask[:300].any()  # top: free
    assert 0.05 < mask.mean() < 0.10
    assert c3.car_mask() is mask  # cached
    assert not mask.flags.writeable
    # nearest-neighbour upscaling by 4: each low-res cell is a 4x4 block
    assert np.array_equal(mask[::4, ::4], c3.car_mask_lowres) and np.array_equal(
        mask[3::4, 3::4], mask[::4, ::4]
    )


def test_rig_without_car_mask(tmp_path, raw8):
    for s in raw8["rig"]["sensors"]:
        s.pop("car-mask", None)
    rig = load_rig(_write(tmp_path, raw8))
    assert all(cam.car_mask() is None for cam in rig.cameras.values())


def test_car_mask_runs_must_cover_the_image(tmp_path, raw8):
    mask = raw8["rig"]["sensors"][2]["car-mask"]
    data = base64.b64decode(mask["data/rle16-base64"])
    mask["data/rle16-base64"] = base64.b64encode(data[:-3]).decode()
    with pytest.raises(InputError) as err:
        load_rig(_write(tmp_path, raw8))
    assert "rig.sensors[2] (C3_tricam120): car-mask.data/rle16-base64: runs cover" in str(err.value)
    mask["data/rle16-base64"] = "not base64!"
    with pytest.raises(InputError, match="car-mask.data/rle16-base64: not valid base64"):
        load_rig(_write(tmp_path, raw8))


# ------------------------------------------------------------------------------------------------------------
# Bad rigs
# ------------------------------------------------------------------------------------------------------------


def _edit_c3(raw, fn):
    d = copy.deepcopy(raw)
    fn(d["rig"]["sensors"][2])
    return d


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda s: s["properties"].pop("cx"), "rig.sensors[2] (C3_tricam120): properties.cx: missing"),
        (
            lambda s: s["properties"].update(cx="abc"),
            "rig.sensors[2] (C3_tricam120): properties.cx: 'abc' is not a number",
        ),
        (
            lambda s: s["properties"].update(Model="weird"),
            "rig.sensors[2] (C3_tricam120): properties.Model: unknown camera model 'weird'",
        ),
        (
            lambda s: s["properties"].update({"bw-poly": "0 1e-3 0 -1e-9 0"}),
            "rig.sensors[2] (C3_tricam120): properties.bw-poly: pixel-distance -> angle polynomial is not "
            "increasing at r = 577",
        ),
        (lambda s: s.update(properties=None), "rig.sensors[2] (C3_tricam120): properties: missing"),
        (
            lambda s: s.pop("nominalSensor2Rig_FLU"),
            "rig.sensors[2] (C3_tricam120): nominalSensor2Rig_FLU: missing",
        ),
        (
            lambda s: s["nominalSensor2Rig_FLU"].update(t=[1, "x", 2]),
            "rig.sensors[2] (C3_tricam120): nominalSensor2Rig_FLU.t: 'x' is not a number",
        ),
        (
            lambda s: s["nominalSensor2Rig_FLU"].update({"roll-pitch-yaw": [1, 2]}),
            "rig.sensors[2] (C3_tricam120): nominalSensor2Rig_FLU.roll-pitch-yaw: expected a list of 3",
        ),
        (
            lambda s: s.update(nominalSensor2Rig_FLU={"quaternion": [0, 0, 0, 1], "t": [0, 0, 0]}),
            "rig.sensors[2] (C3_tricam120): nominalSensor2Rig_FLU.quaternion: quaternion extrinsics are not",
        ),
        (lambda s: s.update(name="C1_front60Single"), "duplicate camera name 'C1_front60Single'"),
        (lambda s: s.pop("name"), "rig.sensors[2]: name: missing"),
    ],
)
def test_bad_rigs_name_file_and_key(tmp_path, raw8, edit, message):
    path = _write(tmp_path, _edit_c3(raw8, edit))
    with pytest.raises(InputError) as err:
        load_rig(path)
    assert str(err.value).startswith(f"{path}: ")
    assert message in str(err.value)


def test_exact_message_for_non_numeric_cx(tmp_path, raw8):
    d = _edit_c3(raw8, lambda s: s["properties"].update(cx="abc"))
    with pytest.raises(InputError) as err:
        rig_from_dict(d, "rig.json")
    assert str(err.value) == "rig.json: rig.sensors[2] (C3_tricam120): properties.cx: 'abc' is not a number"


def test_not_json_names_line_and_column(tmp_path):
    p = tmp_path / "rig.json"
    p.write_text('{\n  "rig": {\n    "sensors": [,]\n  }\n}\n')
    with pytest.raises(InputError) as err:
        load_rig(p)
    assert str(err.value).startswith(f"{p}: not valid JSON: ") and "line 3 column 17" in str(err.value)


@pytest.mark.parametrize(
    "d, message",
    [
        ([], "expected a JSON object at the top"),
        ({"version": 7}, "rig: missing"),
        ({"rig": {"sensors": {}}}, "rig.sensors: expected a list"),
    ],
)
def test_bad_top_level(d, message):
    with pytest.raises(InputError, match=message):
        rig_from_dict(d, "rig.json")


def test_missing_file():
    with pytest.raises(InputError, match="cannot read"):
        load_rig("/nonexistent/rig.json")


def test_rig_without_gnss_has_zero_lever_arm(raw8):
    raw8["rig"]["sensors"] = [s for s in raw8["rig"]["sensors"] if not s["protocol"].startswith("gps.")]
    rig = rig_from_dict(raw8, "x.json")
    assert rig.gnss == {} and np.array_equal(rig.gnss_lever_arm_rig_m, np.zeros(3))


def test_gnss_lever_arm_and_ground_ray(raw8):
    raw8["rig"]["sensors"][10]["nominalSensor2Rig_FLU"]["t"] = [0.5, -0.1, 1.6]
    rig = rig_from_dict(raw8, "x.json")
    assert np.allclose(rig.gnss_lever_arm_rig_m, [0.5, -0.1, 1.6])
    assert np.allclose(rig.gnss["gnss50:vehicle"].R_sensor2rig, np.eye(3))
    # a pixel low in C1's image meets the ground ahead of the car
    c1 = rig.cameras["C1_front60Single"]
    ray, s = c1.model.unproject(np.array([[846.9, 1000.0]]))
    d = ray[0] @ c1.R_cam2rig.T
    assert s[0] == status.OK and d[2] < 0
    ground = c1.t_rig_m + (-c1.t_rig_m[2] / d[2]) * d
    assert 5 < ground[0] < 30 and abs(ground[1]) < 3


def test_describe(rig8):
    d = rig8.describe()
    json.dumps(d)
    assert [c["name"] for c in d["cameras"]] == NAMES_8
    assert d["cameras"][0]["hfov_deg"] == pytest.approx(59.2, abs=0.1)
