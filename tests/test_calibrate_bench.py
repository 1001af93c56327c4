"""The calibration benchmark's scoring (not its figures): the error is taken in the frame the covariance is stated
in."""

from __future__ import annotations

import numpy as np
import pandas as pd

from geoloc import geodesy


def test_coverage_scores_the_error_in_true_east_north_not_in_the_utm_grid():
    """At 63.4 N 10.4 E UTM33's grid north is 4.1 deg from true north (the meridian convergence). A 2.5 m error
    along a thin ellipse (1.2 m along, 0.1 m across, true north) is 4.3 sigmas squared in the ellipse's frame;
    differenced in the grid it would be turned 4 deg off the ellipse and score d2 7.5: out."""
    from benchmarks.calibrate import CHI2_2DOF_95, scored

    lat0, lon0 = 63.43, 10.40
    e0, n0 = geodesy.utm33_from_latlon(np.array([lat0]), np.array([lon0]))
    # the convergence at the site: a step true north goes 4.1 deg east of grid north
    e1, n1 = geodesy.utm33_from_latlon(*geodesy.latlon_from_enu(lat0, lon0, np.array([0.0]), np.array([100.0])))
    assert np.degrees(np.arctan2(e1 - e0, n1 - n0))[0] > 4.0
    lat, lon = geodesy.latlon_from_enu(lat0, lon0, np.array([0.0]), np.array([2.5]))
    e, n = geodesy.utm33_from_latlon(lat, lon)  # a fused table carries both, as fuse_3d's does
    fused = pd.DataFrame({"object_id": ["A"], "lat": lat, "lon": lon, "e_utm33": e, "n_utm33": n,
                          "cov_ee": [0.1**2], "cov_en": [0.0], "cov_nn": [1.2**2], "sigma_m": [np.hypot(0.1, 1.2)]})
    truth = pd.DataFrame({"object_id": ["A"], "e_utm33": e0, "n_utm33": n0})
    got = scored(fused, truth, ["A"]).iloc[0]
    assert abs(got["d2"] - (2.5 / 1.2) ** 2) < 1e-3 < CHI2_2DOF_95 - got["d2"]
    assert abs(got["error_m"] - 2.5) < 1e-6


def _drive(inside: int, outside: int) -> pd.DataFrame:
    return pd.DataFrame({"d2": [1.0] * inside + [50.0] * outside})


def test_pooled_coverage_resamples_drives_within_their_scenario():
    """Scenario a's drives are all inside, scenario b's all out: resampled within the scenarios, every resample
    has a's and b's drives in their shares, so the pooled interval is the observed 50 % exactly; resampled across
    them it is not."""
    from benchmarks.calibrate import coverage_stats

    frames = [_drive(3, 0), _drive(3, 0), _drive(0, 3), _drive(0, 3)]
    strat = coverage_stats(frames, strata=["a", "a", "b", "b"])
    assert strat["cover"] == 0.5 and strat["by_drive"] == (0.5, 0.5)
    mixed = coverage_stats(frames)
    assert mixed["by_drive"][0] < 0.5 < mixed["by_drive"][1]


def test_pooled_coverage_checks_each_column_once_and_each_calibrated_row():
    from benchmarks.calibrate import pooled_coverage

    rr = [{"scenario": s, "n_control": nc, "uncal": _drive(3, 0), "cal": _drive(19, 1), "oracle": _drive(2, 1)}
          for s in ("demo", "urban") for nc in (0, 3, 5) for _ in range(2)]
    checks: list = []
    lines = pooled_coverage(rr, checks)
    verdict = {name: ok for name, _, ok in checks}
    assert len(checks) == 5  # uncalibrated and oracle once, calibrated per control row
    assert verdict["every scenario pooled, 0 control, calibrated: coverage in 90-98 % (4 drives)"]
    assert not verdict["every scenario pooled, 0 control, uncalibrated: coverage in 90-98 % (4 drives)"]  # 100 %
    assert not verdict["every scenario pooled, 0 control, oracle: coverage in 90-98 % (4 drives)"]  # 67 %
    assert any("95 % (76/80" in line for line in lines)
