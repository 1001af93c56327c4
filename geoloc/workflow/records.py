"""What the workflow hands out and stores: a click's result, an object's fused estimate, an observation's
estimate record, and the column lists of the tables it writes."""


from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoloc import status as st
from geoloc.session import (
    ESTIMATE_FIELDS,
    Change,
)

REFUSALS = {
    st.OUTSIDE_IMAGE: "Not stored: the click is outside the image.",
    st.OUTSIDE_FIELD: "Not stored: that pixel is outside the camera model's valid field of view.",
    st.ABOVE_HORIZON: "Not stored: that point is above the horizon (its ray meets no ground within 500 m). "
                      "Click where the pole meets the ground.",
    st.NO_POSE: "Not stored: there is no GNSS position at this frame's time.",
    st.CAR_MASK: "Not stored: that is the car's bonnet (the rig's car-mask). Click on the road.",
    st.BEHIND_CAMERA: "Not stored: that point is behind the camera.",
}
DEFAULT_FUSE_METHOD = "auto"  # the 3D point where the clicks span enough parallax, else the ground plane
PLOT_FILES = ("error_vs_distance.png", "error_vs_speed.png")  # what a report carries when the drive has truth
FUSED_COLUMNS = ["object_id", "lat", "lon", "e_utm33", "n_utm33", "sigma_m", "n_obs", "status", "sigma_major_m",
                 "sigma_minor_m", "ellipse_azimuth_deg", "cov_ee", "cov_en", "cov_nn", "mean_range_m"]
ESTIMATE_REPORT_COLUMNS = ["object_id", "kind", "sign_code", "e_utm33", "n_utm33", "lat", "lon", "sigma_m", "n_obs",
                           "review_status", "analyst", "reviewed_by"]



@dataclass
class ClickResult:
    ok: bool
    message: str
    change: Change | None = None
    label: str = ""
    u: float = float("nan")
    v: float = float("nan")
    seconds: float = 0.0  # how long locating, storing and fusing took


@dataclass
class Fused:
    object_id: int
    lat: float
    lon: float
    sigma_m: float
    n_obs: int
    cov: tuple[float, float, float]
    status: str
    error_m: float = float("nan")  # against the nearest CPOS truth object of the same kind
    truth_id: str = ""
    e_utm33: float = float("nan")
    n_utm33: float = float("nan")
    method: str = "ground"  # "3d": the point that explains all clicks (geoloc.triangulate), with its height
    height_m: float = float("nan")  # the base's height in the track's height system (3d only)
    height_above_road_m: float = float("nan")  # below the road < 0 (3d only)
    parallax_deg: float = float("nan")
    disagrees: bool = False  # ground-plane and 3D estimates more than 3 sigma apart (geoloc.triangulate)
    sigma_calibration_m: float = float("nan")  # the drive calibration's part of sigma_m (with a calibration)

    def where_text(self) -> str:
        """"base 0.80 m below the road (3D)" for a 3D estimate, "" for a ground-plane one."""
        dz = self.height_above_road_m
        if self.method != "3d" or not np.isfinite(dz):
            return ""
        if abs(dz) < 0.05:
            return "base at road level (3D)"
        return f"base {abs(dz):.2f} m {'below' if dz < 0 else 'above'} the road (3D)"


def estimate_record(loc, k: int = 0) -> dict:
    """The stored estimate of element `k` of a `geoloc.locate.locate_arrays` result (`ESTIMATE_FIELDS`; NaN where
    the click has no position)."""
    rec = {"status": st.NAMES[int(loc.status[k])]}
    for name in ESTIMATE_FIELDS[1:]:
        rec[name] = float(getattr(loc, name)[k])
    return rec
