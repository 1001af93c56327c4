"""What the workflow hands out and stores: a click's result, an object's fused estimate, an observation's
estimate record, and the column lists of the tables it writes."""


from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoloc import status as st
from geoloc.locate import FUSE_COLUMNS
from geoloc.session import (
    ESTIMATE_FIELDS,
    Change,
)

# why a click is not stored (`ClickResult.refusal`): no analyst name, a frame that could not be read, or the
# `geoloc.status` name of what the pixel's ray does (outside the image, above the horizon, on the car's mask, ...);
# the app and the CLI phrase them
NO_ANALYST = "no_analyst"
UNREADABLE_FRAME = "unreadable_frame"
REFUSALS = (NO_ANALYST, UNREADABLE_FRAME) + tuple(st.NAMES[c] for c in (
    st.OUTSIDE_IMAGE, st.OUTSIDE_FIELD, st.ABOVE_HORIZON, st.NO_POSE, st.CAR_MASK, st.BEHIND_CAMERA))
DEFAULT_FUSE_METHOD = "auto"  # the 3D point where the clicks span enough parallax, else the ground plane
PLOT_FILES = ("error_vs_distance.png", "error_vs_speed.png")  # what a report carries when the drive has truth
FUSED_COLUMNS = FUSE_COLUMNS  # a `fuse_objects` table: `geoloc.locate.fuse`'s schema, defined there once
ESTIMATE_REPORT_COLUMNS = ["object_id", "kind", "sign_code", "e_utm33", "n_utm33", "lat", "lon", "sigma_m", "n_obs",
                           "review_status", "analyst", "reviewed_by"]



@dataclass
class ClickResult:
    """What became of a click: stored (`ok`, `change`; the click's `range_m` from the camera and `sigma_m`, and its
    object's fused `n_obs` and `fused_sigma_m` after it) or not (`refusal`, one of `REFUSALS`)."""

    ok: bool
    refusal: str = ""
    change: Change | None = None
    u: float = float("nan")
    v: float = float("nan")
    seconds: float = 0.0  # how long locating, storing and fusing took
    range_m: float = float("nan")  # horizontal ground distance from the camera
    sigma_m: float = float("nan")  # the click's 1-sigma
    new_object: bool = False
    n_obs: int = 0  # the object's fused estimate after the click: observations used (0: none)
    fused_sigma_m: float = float("nan")


@dataclass(frozen=True)
class Fused:
    """One object's fused estimate (a read model holds it: frozen; a new fusion makes a new one)."""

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
