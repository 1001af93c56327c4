"""What the workflow hands out and stores: a click's result, a command's outcome and a listener's notice (codes
and values, never sentences: the app and the CLI phrase them), an object's fused estimate, an observation's
estimate record, and the column lists of the tables it writes."""


from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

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

# What a command did (`Outcome.code`, returned by the command) and what the listeners hear (`Outcome.code` handed
# to `listeners` as fn(change, notice)): code -> the values it carries. The app (`annotator.text.outcome_text`)
# and the CLI phrase them; a command that cannot do what it is asked raises `geoloc.errors.InputError` instead.
OUTCOMES = {
    # returned by the commands
    "review.saved": "object_id, action (`geoloc.vocab.ACTIONS`), status (the object's review status after it)",
    "comment.saved": "object_id",
    "proposals.accepted": "object_id, accepted (observations stored), n_obs and sigma_m (the object's fused "
                          "estimate after it; n_obs 0: none)",
    "auto_accept.set": "on (proposals are accepted as soon as they are found: True, no longer: False)",
    "auto_accept.unchanged": "on (it was so already)",
    "settings.saved": "mode, latency_ms, recomputed (estimates recomputed from the stored pixels), seconds",
    "settings.unchanged": "mode, latency_ms",
    "pixel.ground": "u, v, range_m (from the camera), distance_m (from the GNSS antenna), sigma_m, status ('ok')",
    "pixel.off_ground": "u, v, status (the `geoloc.status` name: outside_image, above_horizon, ...), range_m, "
                        "distance_m and sigma_m (NaN)",
    # heard by the listeners
    "clicked": "analyst, object_id",
    "edited": "analyst, object_id",
    "observation_deleted": "analyst, observation_id",
    "object_deleted": "analyst, object_id",
    "replayed": "analyst, redo (False: an undo)",
    "reviewed": "analyst, object_id, action",
    "commented": "analyst, object_id",
    "nvdb_marked": "analyst, nvdb_id, mark ('' : cleared)",
    "proposals_found": "object_id, n",
    "proposals_taken": "analyst, object_id, n",
    "proposal_rejected": "object_id",
    "auto_accept_changed": "analyst, on",
    "settings_changed": "analyst",
    "latency_estimated": "(`estimate_latency` has a new estimate of the drive's GNSS latency)",
    "estimates_3d": "(the 3D step of some objects' fusion is done)",
    "changed_elsewhere": "(another process changed the shared store, or its connection was lost or is back)",
    "reloaded": "(the session reloaded its mirror from the store)",
    "not_saved": "problem (the store's `StoreError`, as text)",
    "calibration_fitted": "(the background calibration fit ended: `calibration_fit` says how)",
    "calibration_changed": "analyst, action ('apply', 'revert', 'undo', 'redo': estimates recomputed)",
}


@dataclass(frozen=True)
class Outcome:
    """What a command did, or what the listeners hear: a `code` (one of `OUTCOMES`) and the `values` its sentence
    needs; `change`: the store's `Change` when the command wrote one. No sentence: the app and the CLI phrase it."""

    code: str
    values: Mapping[str, object] = field(default_factory=dict)
    change: Change | None = None

    def __post_init__(self):
        if self.code not in OUTCOMES:
            raise ValueError(f"unknown outcome code {self.code!r} (add it to OUTCOMES)")
        object.__setattr__(self, "values", MappingProxyType(dict(self.values)))  # read-only, as the record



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


def estimate_record(loc, k: int = 0) -> dict:
    """The stored estimate of element `k` of a `geoloc.locate.locate_arrays` result (`ESTIMATE_FIELDS`; NaN where
    the click has no position)."""
    rec = {"status": st.NAMES[int(loc.status[k])]}
    for name in ESTIMATE_FIELDS[1:]:
        rec[name] = float(getattr(loc, name)[k])
    return rec
