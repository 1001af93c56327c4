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
