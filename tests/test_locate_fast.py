"""The fast paths of `locate_arrays` and the camera models give what the general paths give.

- one pose per frame time (`_one_pose_block`: every click at one time shares one pose, its rotations folded
  into one matrix) against the general per-click block (`geoloc.locate._FAST_PATHS = False`);
- the undistorted pinhole's closed-form unprojection and exact Jacobian against the Newton iteration and central
  differences;
- `uncertainty=False` against the full answer;
- the pose's heading sin/cos (angle sum with a series for the change along a segment) against np.sin/np.cos.

Every comparison includes pixels outside the image, on the car mask, above the horizon, NaN, and frame times
outside the track, and checks the status of each click exactly.
"""

from __future__ import annotations

import numpy as np
import pytest
from synth import LAT0, LON0, synthetic_track

from geoloc import geodesy
from geoloc import locate as locate_mod
from geoloc.cameras import PinholeCamera
from geoloc.locate import locate_arrays
from geoloc.rig import Rig, RigCamera
from geoloc.track import Track

FIELDS = ("east_m", "north_m", "range_m", "speed_mps", "cov_ee", "cov_en", "cov_nn")


def _pixels(width, height, n=4000, seed=0):
    rng = np.random.default_rng(seed)
    uv = np.column_stack([rng.uniform(-30, width + 30, n), rng.uniform(-30, height + 30, n)])
    edges = np.array([[-0.5, -0.5], [width - 0.5, height - 0.5], [-0.5001, 10.0], [width - 0.4999, 10.0],
                      [np.nan, 5.0], [5.0, np.inf], [width / 2, -0.5], [width / 2, height - 0.5]])
    return np.vstack([uv, edges])


def _pinhole_rig(k=(0.0, 0.0, 0.0)):
    model = PinholeCamera(1920, 1080, 959.5, 539.5, 1000.0, 1010.0, *k)
    cam = RigCamera.from_rpy("P", model, [0.8, 7.0, -3.0], [1.2, 0.3, 1.5])
    return Rig({"P": cam}, {}, "test", {})


def _attitude_track():
    t = np.arange(0, 10_000_001, 200_000, dtype=np.int64)
    s = t / 1e6
    lat, lon = geodesy.latlon_from_enu(LAT0, LON0, 2.0 * s, 11.0 * s)
    return Track.from_arrays(t, lat, lon, heading_deg=(350.0 + 4.0 * s) % 360.0, pitch_deg=0.4 * np.sin(s),
                             roll_deg=-0.3 * np.cos(s), speed_mps=np.hypot(2.0, 11.0) * np.ones_like(s),
                             sigma_m=0.01 + 0.001 * s)


def _assert_same(a, b, tol_m=1e-9):
    np.testing.assert_array_equal(a.status, b.status)
    ok = a.status == 0
    assert ok.any() and (~ok).any()
    d = geodesy.geodesic_distance_m(a.lat[ok], a.lon[ok], b.lat[ok], b.lon[ok])
    assert d.max() < tol_m
    for k in FIELDS:
        x, y = getattr(a, k), getattr(b, k)
        np.testing.assert_array_equal(np.isnan(x), np.isnan(y), err_msg=k)
        scale = np.nanmax(np.abs(y)) if k.startswith("cov") else 1.0
        np.testing.assert_allclose(x[ok], y[ok], rtol=0, atol=tol_m * scale, err_msg=k)


def _general(monkeypatch, *args, **kw):
    with monkeypatch.context() as m:
        m.setattr(locate_mod, "_FAST_PATHS", False)
        return locate_arrays(*args, **kw)


@pytest.mark.parametrize("k", [(0.0, 0.0, 0.0), (-0.05, 0.01, 0.0)], ids=["undistorted", "distorted"])
@pytest.mark.parametrize("attitude", [False, True], ids=["flat", "pitch-roll"])
def test_one_pose_block_equals_the_general_block_pinhole(monkeypatch, k, attitude):
    rig = _pinhole_rig(k)
    track = _attitude_track() if attitude else synthetic_track(speed_mps=9.0, yaw_rate_dps=6.0)
    uv = _pixels(1920, 1080)
    for t in (3_123_456, 4_000_000):  # between fixes, and on one
        tt = np.full(len(uv), t)
        for latency_ms in (0.0, 37.5):
            fast = locate_arrays(rig, track, "P", tt, uv, latency_ms=latency_ms)
            _assert_same(fast, _general(monkeypatch, rig, track, "P", tt, uv, latency_ms=latency_ms))


@pytest.mark.parametrize("mode", ["precise", "paper"])
def test_one_pose_block_equals_the_general_block_ftheta_with_car_mask(monkeypatch, rig8, mode):
    track = _attitude_track()
    uv = _pixels(1920, 1208)
    tt = np.full(len(uv), 5_555_555)
    fast = locate_arrays(rig8, track, "C3_tricam120", tt, uv, mode=mode)
    general = _general(monkeypatch, rig8, track, "C3_tricam120", tt, uv, mode=mode)
    assert {0, 1, 3, 5} <= set(np.unique(fast.status))  # ok, outside image, above horizon, car mask
    _assert_same(fast, general)


def test_one_pose_block_outside_the_track_and_several_cameras(monkeypatch, rig8):
    track = synthetic_track()
    uv = _pixels(1920, 1208, n=500)
    for t in (-5_000_000, 10**9):  # no pose: every click says so
        loc = locate_arrays(rig8, track, "C1_front60Single", np.full(len(uv), t), uv)
        assert (loc.status[np.isfinite(uv).all(axis=1) & (loc.status != 1)] == 4).all()
        assert np.isnan(loc.lat).all()
    cams = np.array(["C1_front60Single", "C3_tricam120"])[np.arange(len(uv)) % 2]
    tt = np.full(len(uv), 6_000_000)
    _assert_same(locate_arrays(rig8, track, cams, tt, uv), _general(monkeypatch, rig8, track, cams, tt, uv))


def test_many_blocks_and_mixed_times_match_the_general_path(monkeypatch, rig8):
    """More clicks than one block, at one time and at many times (the general block then)."""
    track = _attitude_track()
    n = locate_mod._CHUNK + 1234
    rng = np.random.default_rng(4)
    uv = np.column_stack([rng.uniform(0, 1919, n), rng.uniform(500, 1207, n)])
    one = np.full(n, 2_222_222)
    _assert_same(locate_arrays(rig8, track, "C3_tricam120", one, uv),
                 _general(monkeypatch, rig8, track, "C3_tricam120", one, uv))
    mixed = rng.integers(0, 10_000_000, n)
    _assert_same(locate_arrays(rig8, track, "C3_tricam120", mixed, uv),
                 _general(monkeypatch, rig8, track, "C3_tricam120", mixed, uv))


@pytest.mark.parametrize("mode", ["precise", "paper"])
def test_uncertainty_false_gives_the_same_positions_and_statuses(rig8, mode):
    track = _attitude_track()
    uv = _pixels(1920, 1208)
    for tt in (np.full(len(uv), 5_000_000), np.linspace(0, 9_000_000, len(uv)).astype(np.int64)):
        full = locate_arrays(rig8, track, "C3_tricam120", tt, uv, mode=mode)
        lean = locate_arrays(rig8, track, "C3_tricam120", tt, uv, mode=mode, uncertainty=False)
        np.testing.assert_array_equal(full.status, lean.status)
        for k in ("lat", "lon", "east_m", "north_m", "range_m", "speed_mps"):
            np.testing.assert_array_equal(getattr(full, k), getattr(lean, k), err_msg=k)
        assert np.isnan(lean.cov_ee).all() and np.isnan(lean.sigma_m).all()
        assert np.isfinite(full.sigma_m[full.status == 0]).all()


def test_undistorted_pinhole_unprojects_as_the_newton_iteration():
    cam = PinholeCamera(1920, 1080, 959.5, 539.5, 1000.0, 1010.0)
    uv = _pixels(1920, 1080)
    ray, status = cam.unproject(uv)
    with np.errstate(invalid="ignore"):  # the infinite pixel: NaN, and its status says why
        ray_n, status_n = cam._unproject_newton(uv, (len(uv),))
    np.testing.assert_array_equal(status, status_n)
    assert {0, 1} == set(np.unique(status))
    np.testing.assert_array_equal(np.isnan(ray), np.isnan(ray_n))
    np.testing.assert_allclose(ray[status == 0], ray_n[status == 0], rtol=0, atol=1e-15)
    x, y, z, st = cam.unproject_components(uv)
    np.testing.assert_array_equal(np.column_stack([x, y, z]), ray)
    np.testing.assert_array_equal(st, status)


def test_undistorted_pinhole_jacobian_is_exact():
    cam = PinholeCamera(1920, 1080, 959.5, 539.5, 1000.0, 1010.0)
    rng = np.random.default_rng(1)
    uv = np.column_stack([rng.uniform(1, 1918, 500), rng.uniform(1, 1078, 500)])
    h = 1e-3
    du = (cam.unproject(uv + [h, 0])[0] - cam.unproject(uv - [h, 0])[0]) / (2 * h)
    dv = (cam.unproject(uv + [0, h])[0] - cam.unproject(uv - [0, h])[0]) / (2 * h)
    np.testing.assert_allclose(cam.unproject_jacobian(uv), np.hstack([du, dv]), rtol=0, atol=1e-11)


def test_pose_heading_sin_cos_match_numpy():
    # slow turns (the series) and a track whose heading jumps (np.sin fallback), across north
    for hdg in (np.array([359.0, 359.9, 0.4, 1.0, 1.5]), np.array([10.0, 170.0, 300.0, 20.0, 200.0])):
        t = np.arange(len(hdg), dtype=np.int64) * 200_000
        lat = LAT0 + np.arange(len(hdg)) * 1e-5
        track = Track.from_arrays(t, lat, np.full(len(hdg), LON0), heading_deg=hdg)
        q = np.linspace(-100_000, t[-1] + 100_000, 997).astype(np.int64)
        p = track.pose_at(q, latency_ms=3.3)
        ok = p.status == 0
        assert (~ok).any() and ok.sum() > 780
        h = np.radians(p.heading_deg[ok])
        np.testing.assert_allclose(p.heading_sin[ok], np.sin(h), rtol=0, atol=2e-15)
        np.testing.assert_allclose(p.heading_cos[ok], np.cos(h), rtol=0, atol=2e-15)
        assert np.isnan(p.heading_sin[~ok]).all()
        assert ((p.heading_deg[ok] >= 0) & (p.heading_deg[ok] < 360)).all()


@pytest.mark.parametrize("mode", ["precise", "paper"])
def test_no_clicks_give_empty_arrays(rig8, mode):
    track = synthetic_track()
    for cams in ("C3_tricam120", np.array([], dtype=str)):
        loc = locate_arrays(rig8, track, cams, np.zeros(0, np.int64), np.zeros((0, 2)), mode=mode)
        assert loc.lat.shape == (0,) and loc.status.shape == (0,) and loc.status.dtype == np.uint8
