"""Camera models: OpenCV cross-checks, round trips on every reference camera, fields of view, status rules."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geoloc import status
from geoloc.cameras import (
    FThetaCamera,
    OcamCamera,
    PinholeCamera,
    camera_from_properties,
    load_ocam_calib,
)
from geoloc.errors import InputError

SHARED = Path(__file__).resolve().parents[2] / "shared"
RIGS = {
    "8cam": SHARED / "reference/rigs/naplab_ntnu_kia_niro_8cam_rig.json",
    "3cam": SHARED / "reference/rigs/naplab_ntnu_nobadcam_rig.json",
}
OCAM_FISHEYE = SHARED / "reference/ocam/calib_results_1920x1208_fisheye.txt"
OCAM_2048 = SHARED / "reference/ocam/calib_results_2048x1536.txt"


def _rig_sensors(path):
    d = json.loads(Path(path).read_text())
    return [s for s in d["rig"]["sensors"] if s["protocol"].startswith("camera.")]


def _rig_camera(rig, name):
    s = next(s for s in _rig_sensors(RIGS[rig]) if s["name"] == name)
    return camera_from_properties(s["properties"], RIGS[rig].name, name)


def _ocam_as_rig_properties(cam: OcamCamera, cx_is_column: bool) -> dict:
    """A calibration written as DriveWorks OCam properties, with cx/cy as (column, row) or (row, column)."""
    cx, cy = (cam.yc_col_px, cam.xc_row_px) if cx_is_column else (cam.xc_row_px, cam.yc_col_px)
    return {
        "Model": "ocam",
        "c": repr(cam.c),
        "d": repr(cam.d),
        "e": repr(cam.e),
        "cx": repr(cx),
        "cy": repr(cy),
        "poly": " ".join(repr(float(a)) for a in cam.pol) + " ",
        "width": str(cam.width),
        "height": str(cam.height),
    }


def _forward_ftheta():
    """A forward (angle -> pixel distance) f-theta with a non-trivial A."""
    return camera_from_properties(
        {
            "Model": "ftheta",
            "polynomial": "0 1000 0 -25 0 1.5",
            "polynomial-type": "angle-to-pixeldistance",
            "linear-c": "0.998",
            "linear-d": "0.004",
            "linear-e": "-0.003",
            "cx": "955.5",
            "cy": "610.25",
            "width": "1920",
            "height": "1208",
        },
        "synthetic",
    )


def _all_cameras():
    cams = {}
    for rig, path in RIGS.items():
        for s in _rig_sensors(path):
            cams[f"{rig}:{s['name']}"] = camera_from_properties(s["properties"], path.name, s["name"])
    cams["ocam:fisheye1920"] = load_ocam_calib(OCAM_FISHEYE)
    cams["ocam:2048"] = load_ocam_calib(OCAM_2048)
    cams["ocam:rig-properties"] = camera_from_properties(
        _ocam_as_rig_properties(cams["ocam:fisheye1920"], cx_is_column=True), "synthetic"
    )
    cams["pinhole"] = PinholeCamera(1920, 1208, 950.3, 612.7, 1850.0, 1845.0, -0.12, 0.05, -0.01)
    cams["ftheta:forward"] = _forward_ftheta()
    return cams


ROUND_TRIP_CAMERAS = _all_cameras()
CAMERA_IDS = list(ROUND_TRIP_CAMERAS)


def _grid(cam, step=16):
    """Every `step` px plus both image edges (-0.5 and W-0.5 / H-0.5)."""
    u = np.unique(
        np.r_[np.arange(-0.5, cam.width - 0.5, step), cam.width - 0.5, np.arange(0, cam.width, step)]
    )
    v = np.unique(np.r_[np.arange(-0.5, cam.height - 0.5, step), cam.height - 0.5])
    uu, vv = np.meshgrid(u, v)
    return np.column_stack([uu.ravel(), vv.ravel()])


# ------------------------------------------------------------------------------------------------------------
# Independent cross-checks against OpenCV
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("alpha", [0.0, 0.0125])
def test_ftheta_forward_polynomial_equals_opencv_fisheye(alpha):
    fx, fy, cx, cy, k1, k2 = 1012.5, 1004.0, 958.3, 611.9, -0.031, 0.0042
    cam = FThetaCamera(
        1920, 1208, cx, cy, [0, fy, 0, fy * k1, 0, fy * k2], "forward", c=fx / fy, d=alpha * fx / fy, e=0.0
    )
    rng = np.random.default_rng(1)
    rays = rng.normal(size=(4000, 3))
    rays[:, 2] = np.abs(rays[:, 2]) + 0.05
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    angle = np.arccos(rays[:, 2])
    rays = rays[angle < np.radians(cam.max_angle_deg)]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    D = np.array([k1, k2, 0.0, 0.0])
    uv_cv, _ = cv2.fisheye.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D, alpha=alpha)
    uv, st_ = cam.project(rays)
    assert np.all(np.isin(st_, [status.OK, status.OUTSIDE_IMAGE]))
    assert np.max(np.abs(uv - uv_cv.reshape(-1, 2))) < 1e-6
    # and back: OpenCV's pixels unproject to our rays
    inside = st_ == status.OK
    back, st2 = cam.unproject(uv_cv.reshape(-1, 2)[inside])
    assert np.all(st2 == status.OK)
    assert np.max(np.abs(back - rays[inside])) < 1e-9


def test_pinhole_equals_opencv_projectpoints():
    cam = ROUND_TRIP_CAMERAS["pinhole"]
    k1, k2, k3 = cam.k
    rng = np.random.default_rng(2)
    uv = rng.uniform([-0.5, -0.5], [cam.width - 0.5, cam.height - 0.5], size=(3000, 2))
    rays, st_ = cam.unproject(uv)
    assert np.all(st_ == status.OK)
    K = np.array([[cam.fx_px, 0, cam.cx_px], [0, cam.fy_px, cam.cy_px], [0, 0, 1.0]])
    uv_cv, _ = cv2.projectPoints(
        rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, np.array([k1, k2, 0, 0, k3])
    )
    assert np.max(np.abs(uv_cv.reshape(-1, 2) - uv)) < 1e-6


# ------------------------------------------------------------------------------------------------------------
# Round trips on every camera (the parametrisation new models join)
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", CAMERA_IDS)
def test_pixel_ray_pixel_round_trip_on_dense_grid(name):
    cam = ROUND_TRIP_CAMERAS[name]
    uv = _grid(cam)
    rays, st1 = cam.unproject(uv)
    assert np.all(st1 == status.OK)
    assert np.allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    back, st2 = cam.project(rays)
    assert np.all(st2 == status.OK)
    assert np.max(np.abs(back - uv)) < 1e-6


@pytest.mark.parametrize("name", CAMERA_IDS)
def test_ray_pixel_ray_round_trip(name):
    cam = ROUND_TRIP_CAMERAS[name]
    rng = np.random.default_rng(3)
    angle = rng.uniform(0, np.radians(cam.max_angle_deg), 3000)
    azimuth = rng.uniform(-np.pi, np.pi, 3000)
    rays = np.column_stack([np.sin(angle) * np.cos(azimuth), np.sin(angle) * np.sin(azimuth), np.cos(angle)])
    uv, st1 = cam.project(rays * 7.5)  # project accepts rays of any length
    assert np.all(np.isin(st1, [status.OK, status.OUTSIDE_IMAGE]))
    assert np.all(np.isfinite(uv))
    inside = st1 == status.OK
    assert inside.mean() > 0.5
    back, st2 = cam.unproject(uv[inside])
    assert np.all(st2 == status.OK)
    assert np.max(np.linalg.norm(back - rays[inside], axis=1)) < 1e-9


@pytest.mark.parametrize(
    "name", ["8cam:C1_front60Single", "8cam:C3_tricam120", "ocam:fisheye1920", "pinhole"]
)
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_random_pixels_round_trip(name, data):
    cam = ROUND_TRIP_CAMERAS[name]
    u = data.draw(st.floats(-0.5, cam.width - 0.5, allow_nan=False))
    v = data.draw(st.floats(-0.5, cam.height - 0.5, allow_nan=False))
    ray, s = cam.unproject(np.array([[u, v]]))
    assert s[0] == status.OK
    uv, s2 = cam.project(ray)
    assert s2[0] == status.OK
    assert np.max(np.abs(uv - [u, v])) < 1e-6


# ------------------------------------------------------------------------------------------------------------
# Fields of view, describe()
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, hfov", [("C1_front60Single", 59.2), ("C2_tricam60", 57.9), ("C3_tricam120", 118.2)]
)
def test_fields_of_view(name, hfov):
    cam = _rig_camera("8cam", name)
    assert cam.hfov_deg == pytest.approx(hfov, abs=1.0)
    assert cam.vfov_deg < cam.hfov_deg < 2 * cam.max_angle_deg


def test_fov_of_fisheye_beyond_180_degrees_is_not_folded():
    cam = ROUND_TRIP_CAMERAS["ocam:2048"]
    assert cam.vfov_deg > 165  # ~170 deg, the sum of both edge angles, not 360 - that
    assert cam.max_angle_deg > 90


def test_describe_is_json_ready():
    for cam in ROUND_TRIP_CAMERAS.values():
        d = cam.describe()
        json.dumps(d)
        assert {"model", "width", "height", "principal_point_px", "hfov_deg", "vfov_deg"} <= set(d)
    d = ROUND_TRIP_CAMERAS["8cam:C1_front60Single"].describe()
    assert d["model"] == "ftheta" and d["principal_point_px"] == [846.863, 670.665]


# ------------------------------------------------------------------------------------------------------------
# Status rules
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", CAMERA_IDS)
def test_pixels_outside_image_give_nan_and_outside_image(name):
    cam = ROUND_TRIP_CAMERAS[name]
    w, h = cam.width, cam.height
    uv = np.array([[-0.5001, 10], [w - 0.4999, 10], [10, -0.51], [10, h - 0.49], [np.nan, 3], [1e9, 1e9]])
    rays, s = cam.unproject(uv)
    assert np.all(s == status.OUTSIDE_IMAGE)
    assert np.all(np.isnan(rays))
    edge, s_edge = cam.unproject(
        np.array([[-0.5, -0.5], [w - 0.5, h - 0.5]])
    )  # the corners themselves are in
    assert np.all(s_edge == status.OK) and np.all(np.isfinite(edge))


@pytest.mark.parametrize("name", CAMERA_IDS)
def test_project_status_rules(name):
    cam = ROUND_TRIP_CAMERAS[name]
    w = cam.width
    # a ray just beyond the right image edge but inside the validated field: finite pixel, OUTSIDE_IMAGE
    edge_ray, _ = cam.unproject(np.array([[w - 0.5, cam.principal_point_px[1]]]))
    a_edge = np.arccos(edge_ray[0, 2])
    a = a_edge + 0.5 * (np.radians(cam.max_angle_deg) - a_edge)
    azimuth = np.arctan2(edge_ray[0, 1], edge_ray[0, 0])
    outside = np.array([[np.sin(a) * np.cos(azimuth), np.sin(a) * np.sin(azimuth), np.cos(a)]])
    uv, s = cam.project(outside)
    assert s[0] == status.OUTSIDE_IMAGE and np.all(np.isfinite(uv)) and uv[0, 0] > w - 0.5
    # beyond the field, in front of the lens / behind it; degenerate rays
    beyond = np.radians(cam.max_angle_deg) + 0.01
    rays = np.array(
        [
            [np.sin(beyond), 0, np.cos(beyond)],
            [0.0, 0.0, -1.0],
            [0.0, 0.0, 0.0],
            [np.nan, 0.0, 1.0],
            [0.0, 0.0, 2.0],
        ]
    )
    uv, s = cam.project(rays)
    expected_first = status.OUTSIDE_FIELD if np.cos(beyond) > 0 else status.BEHIND_CAMERA
    assert list(s) == [
        expected_first,
        status.BEHIND_CAMERA,
        status.OUTSIDE_FIELD,
        status.OUTSIDE_FIELD,
        status.OK,
    ]
    assert np.all(np.isnan(uv[:4])) and np.allclose(uv[4], cam.principal_point_px)


def test_narrow_camera_rays_sideways_are_outside_field():
    cam = ROUND_TRIP_CAMERAS["8cam:C1_front60Single"]
    uv, s = cam.project(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    assert list(s) == [status.BEHIND_CAMERA, status.BEHIND_CAMERA] and np.all(np.isnan(uv))


def test_shapes_and_wrappers():
    cam = ROUND_TRIP_CAMERAS["8cam:C3_tricam120"]
    uv = np.array([[[100.0, 200.0], [300.0, 400.0], [5.0, 6.0]]] * 2)  # (2, 3, 2)
    rays, s = cam.unproject(uv)
    assert rays.shape == (2, 3, 3) and s.shape == (2, 3) and s.dtype == np.uint8
    assert np.array_equal(cam.pixel_to_ray(uv), rays)
    assert np.allclose(cam.ray_to_pixel(rays), uv, atol=1e-6)
    one, s1 = cam.unproject(np.array([960.0, 600.0]))
    assert one.shape == (3,) and s1.shape == ()
    with pytest.raises(ValueError):
        cam.unproject(np.zeros((4, 3)))


def test_principal_point_maps_to_optical_axis():
    for cam in ROUND_TRIP_CAMERAS.values():
        ray, s = cam.unproject(np.array([cam.principal_point_px]))
        assert s[0] == status.OK
        assert np.allclose(ray[0], [0, 0, 1], atol=1e-12)


# ------------------------------------------------------------------------------------------------------------
# f-theta validation and property parsing
# ------------------------------------------------------------------------------------------------------------

C1_PROPS = {
    "Model": "ftheta",
    "bw-poly": "0.000000000000000 5.36573003046215e-4 1.28669519483537e-8 -1.43870852731265e-11 "
    "3.04339340289120e-15 ",
    "cx": "846.863159",
    "cy": "670.665466",
    "height": "1208",
    "width": "1920",
}


def test_backward_polynomial_turning_back_inside_the_image_is_refused():
    # theta(r) = 1e-3 r - 1e-9 r^3: derivative 1e-3 - 3e-9 r^2 vanishes at r = 577 px (inside the image)
    with pytest.raises(InputError) as err:
        FThetaCamera(1920, 1208, 960, 604, [0, 1e-3, 0, -1e-9], "backward")
    assert "poly" in str(err.value) and "577" in str(err.value)
    props = dict(C1_PROPS, **{"bw-poly": "0 1e-3 0 -1e-9"})
    with pytest.raises(InputError) as err:
        camera_from_properties(props, "rig.json", "rig.sensors[0] (C1_front60Single)")
    msg = str(err.value)
    assert msg.startswith("rig.json: rig.sensors[0] (C1_front60Single): properties.bw-poly: ")
    assert "not increasing at r = 577" in msg


def test_forward_polynomial_turning_back_is_refused():
    props = {
        "Model": "ftheta",
        "polynomial": "0 1000 0 -400",  # r(theta) peaks at theta = 0.91 rad, r = 609 px < image corner
        "polynomial-type": "angle-to-pixeldistance",
        "cx": "960",
        "cy": "604",
        "width": "1920",
        "height": "1208",
    }
    with pytest.raises(InputError, match=r"properties\.polynomial: .*stops increasing"):
        camera_from_properties(props, "rig.json", "rig.sensors[1] (X)")


def test_bw_poly_trailing_space_and_defaults():
    cam = camera_from_properties(C1_PROPS, "rig.json", "C1")
    assert isinstance(cam, FThetaCamera) and len(cam.poly) == 5
    assert (cam.c, cam.d, cam.e) == (1.0, 0.0, 0.0) and cam.poly_kind == "backward"


def test_polynomial_key_with_backward_type_equals_bw_poly():
    props = {k: v for k, v in C1_PROPS.items() if k != "bw-poly"}
    props.update({"polynomial": C1_PROPS["bw-poly"], "polynomial-type": "pixeldistance-to-angle"})
    a, b = camera_from_properties(props), camera_from_properties(C1_PROPS)
    uv = _grid(a, 64)
    assert np.array_equal(a.unproject(uv)[0], b.unproject(uv)[0])


@pytest.mark.parametrize(
    "change, message",
    [
        ({"cx": "abc"}, "rig.json: rig.sensors[2] (C3_tricam120): properties.cx: 'abc' is not a number"),
        ({"cx": None}, "rig.json: rig.sensors[2] (C3_tricam120): properties.cx: missing"),
        ({"width": "1920.5"}, "properties.width: 1920.5 is not a positive whole number"),
        ({"bw-poly": "0 5e-4 x"}, "properties.bw-poly: 'x' is not a number"),
        ({"linear-c": "nan"}, "properties.linear-c: 'nan' is not a finite number"),
        ({"Model": "weird"}, "properties.Model: unknown camera model 'weird' (known: ftheta, ocam, pinhole)"),
        ({"Model": None}, "properties.Model: missing"),
        ({"polynomial": "0 1", "polynomial-type": "sideways"}, "properties.polynomial-type: 'sideways'"),
    ],
)
def test_property_errors_name_the_key(change, message):
    props = dict(C1_PROPS)
    for k, v in change.items():
        if v is None:
            props.pop(k)
        else:
            props[k] = v
    with pytest.raises(InputError) as err:
        camera_from_properties(props, "rig.json", "rig.sensors[2] (C3_tricam120)")
    assert message in str(err.value)


# ------------------------------------------------------------------------------------------------------------
# OCam
# ------------------------------------------------------------------------------------------------------------


def test_ocam_reference_file_parsed():
    cam = load_ocam_calib(OCAM_FISHEYE)
    assert (cam.width, cam.height) == (1920, 1208)
    assert (cam.xc_row_px, cam.yc_col_px) == (630.102940, 958.314910)
    assert (cam.c, cam.d, cam.e) == (0.996974, -0.014257, 0.013102)
    assert len(cam.pol) == 5 and len(cam.invpol) == 13
    assert cam.principal_point_px == (958.314910, 630.102940)  # (u, v) = (column, row)
    # OCam frame x down / y right: a pixel below the centre looks down (+y camera), right of it right (+x)
    rays = cam.pixel_to_ray(np.array([[958.3, 900.0], [1400.0, 630.1]]))
    assert rays[0, 1] > 0.3 and abs(rays[0, 0]) < 0.05
    assert rays[1, 0] > 0.3 and abs(rays[1, 1]) < 0.05


def test_ocam_invpol_is_only_approximately_inverse_and_project_is_exact():
    cam = load_ocam_calib(OCAM_FISHEYE)
    uv = _grid(cam, 16)
    rays, _ = cam.unproject(uv)
    within = np.degrees(np.arccos(rays[:, 2])) < 100  # invpol's fitted range; it degrades in the far corners
    raw, _ = cam.project(rays, exact=False)
    err_raw = np.linalg.norm(raw - uv, axis=1)[within]
    assert 1e-4 < err_raw.max() < 0.006  # SOURCES.txt: about 0.005 px
    exact, _ = cam.project(rays)
    assert np.max(np.abs(exact - uv)) < 1e-6


def test_ocam_rig_property_orderings():
    """One calibration written both ways: only cx = column, cy = row reproduces it (the reading we chose)."""
    ref = load_ocam_calib(OCAM_FISHEYE)
    chosen = camera_from_properties(_ocam_as_rig_properties(ref, cx_is_column=True), "rig.json", "s")
    swapped = camera_from_properties(_ocam_as_rig_properties(ref, cx_is_column=False), "rig.json", "s")
    uv = _grid(ref, 32)
    r_ref, r_chosen, r_swapped = ref.pixel_to_ray(uv), chosen.pixel_to_ray(uv), swapped.pixel_to_ray(uv)
    assert np.max(np.abs(r_chosen - r_ref)) < 1e-12
    assert chosen.principal_point_px == ref.principal_point_px
    angle = np.degrees(np.arccos(np.clip(np.sum(r_swapped * r_ref, axis=1), -1, 1)))
    assert np.nanmax(angle) > 20  # the other reading is a different camera, off by tens of degrees
    assert swapped.principal_point_px == (ref.xc_row_px, ref.yc_col_px)


def test_ocam_rig_properties_errors():
    props = _ocam_as_rig_properties(load_ocam_calib(OCAM_FISHEYE), cx_is_column=True)
    with pytest.raises(InputError, match=r"^rig.json: rig.sensors\[4\] \(C5\): properties.poly: 'q' is not"):
        camera_from_properties(dict(props, poly="-700 0 q"), "rig.json", "rig.sensors[4] (C5)")
    with pytest.raises(InputError, match=r"properties\.poly: a0 must be negative"):
        camera_from_properties(dict(props, poly="700 0 1e-4"), "rig.json", "rig.sensors[4] (C5)")
    with pytest.raises(InputError, match=r"properties\.d: missing"):
        camera_from_properties(
            {k: v for k, v in props.items() if k != "d"}, "rig.json", "rig.sensors[4] (C5)"
        )


def test_ocam_non_monotonic_pol_is_refused():
    # z(rho) = -500 + 2e-3 rho^2: the ray angle atan2(rho, -z) passes 90 deg and keeps going, fine; but
    # -500 + 5e-3 rho^2 - 4e-6 rho^3 turns back (angle decreases) inside the image
    with pytest.raises(InputError, match="pol: ray angle stops increasing"):
        OcamCamera(1920, 1208, 604, 960, [-500, 0, 5e-3, -4e-6])


@pytest.mark.parametrize(
    "edit, message",
    [
        (
            lambda t: t.replace("5 -7.463674e+02", "6 -7.463674e+02"),
            "line 3 (pol): says 6 coefficients but has 5",
        ),
        (lambda t: t.replace("0.996974", "0.99x"), "line 15 (affine): '0.99x' is not a number"),
        (lambda t: t.replace("1208 1920", "1208"), "line 19 (size): expected 2 numbers, got 1"),
        (
            lambda t: t.split("#center")[0],
            "expected 5 data lines (pol, invpol, center, affine, size), found 2",
        ),
    ],
)
def test_ocam_file_errors_name_the_line(tmp_path, edit, message):
    bad = tmp_path / "calib_results.txt"
    bad.write_text(edit(OCAM_FISHEYE.read_text()))
    with pytest.raises(InputError) as err:
        load_ocam_calib(bad)
    assert str(err.value) == f"{bad}: {message}"


def test_ocam_missing_file():
    with pytest.raises(InputError, match="cannot read"):
        load_ocam_calib("/nonexistent/calib_results.txt")


# ------------------------------------------------------------------------------------------------------------
# Pinhole
# ------------------------------------------------------------------------------------------------------------


def test_pinhole_from_properties_both_spellings():
    base = {
        "Model": "pinhole",
        "cx": "950.3",
        "cy": "612.7",
        "fx": "1850",
        "fy": "1845",
        "width": "1920",
        "height": "1208",
    }
    a = camera_from_properties(dict(base, distortion="-0.12 0.05 -0.01"))
    b = camera_from_properties(dict(base, k1="-0.12", k2="0.05", k3="-0.01"))
    uv = _grid(a, 64)
    assert np.array_equal(a.pixel_to_ray(uv), b.pixel_to_ray(uv))
    assert np.allclose(a.pixel_to_ray(uv), ROUND_TRIP_CAMERAS["pinhole"].pixel_to_ray(uv), atol=1e-14)


def test_pinhole_distortion_turning_back_is_refused():
    with pytest.raises(InputError, match="distortion: radial distortion .* stops increasing"):
        PinholeCamera(1920, 1208, 960, 604, 800, 800, k1=-0.5)
    with pytest.raises(InputError, match=r"properties\.k1: radial distortion"):
        camera_from_properties(
            {
                "Model": "pinhole",
                "cx": "960",
                "cy": "604",
                "fx": "800",
                "fy": "800",
                "k1": "-0.5",
                "width": "1920",
                "height": "1208",
            }
        )


def test_unproject_jacobian_table_matches_finite_differences():
    """The cached 8 px Jacobian table used for error propagation is within 1 % of the exact derivative."""
    rng = np.random.default_rng(1)
    for sensor in _rig_sensors(RIGS["8cam"]):
        m = _rig_camera("8cam", sensor["name"])
        uv = np.column_stack([rng.uniform(2, m.width - 3, 2000), rng.uniform(2, m.height - 3, 2000)])
        h = 0.25
        du = (m.unproject(uv + [h, 0])[0] - m.unproject(uv - [h, 0])[0]) / (2 * h)
        dv = (m.unproject(uv + [0, h])[0] - m.unproject(uv - [0, h])[0]) / (2 * h)
        exact = np.concatenate([du, dv], axis=1)
        rel = np.linalg.norm(m.unproject_jacobian(uv) - exact, axis=1) / np.linalg.norm(exact, axis=1)
        assert rel.max() < 0.01, sensor["name"]
