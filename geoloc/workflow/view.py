"""The read model of a session: one immutable snapshot (`SessionView`) per state, built by `build_view`.

Every reader of a session's state (the app's overlays, object list, Review, Worklist, Analysis and map, the
exports, the report, the CLI) reads a `SessionView` instead of the store and the workflow's dicts, so what one
screen shows and what a file holds are one table. The workflow publishes a new view when its state changes
(`SessionWorkflow.view()`: built on first read after a change, shared by every reader until the next one).

`SessionView.estimates`, the ONE table of fused estimates, one row per live object, sorted by `object_id`
(`ESTIMATE_COLUMNS`; units in the names, positions WGS84 `lat`/`lon` and EPSG:25833 `e_utm33`/`n_utm33`):

| column | meaning |
| --- | --- |
| object_id, kind, sign_code, note | the object's fields |
| analyst, review_status, reviewed_by, review_reason, reviewed_at | who made it, its review (`geoloc.review`) |
| nvdb_link | the NVDB id the worklist linked it to ('' when none) |
| lat, lon, e_utm33, n_utm33 | the fused position (NaN without a usable observation) |
| sigma_m, cov_ee, cov_en, cov_nn | 1-sigma radius and ENU covariance (m, m^2) of the fused position |
| sigma_calibration_m | the drive calibration's part of `sigma_m` (NaN without a calibration) |
| n_obs, fuse_status | observations used; `ok`, `inconsistent` or `no_observations` (`geoloc.locate.fuse`) |
| method, height_m, height_above_road_m, parallax_deg | `ground` or `3d` (`geoloc.triangulate.fuse_3d`) |
| disagrees | ground-plane and 3D estimates more than 3 sigma apart |
| error_m, truth_id | metres to the nearest CPOS truth object of its kind within `TRUTH_MATCH_M` |
| nvdb_offset_m | metres to its matched NVDB sign (`SessionWorkflow.nvdb_matches`; NaN when unmatched) |
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np
import pandas as pd

ESTIMATE_COLUMNS = ["object_id", "kind", "sign_code", "e_utm33", "n_utm33", "lat", "lon", "sigma_m", "n_obs",
                    "review_status", "analyst", "reviewed_by", "note", "review_reason", "reviewed_at", "fuse_status",
                    "method", "height_m", "height_above_road_m", "parallax_deg", "nvdb_link", "cov_ee", "cov_en",
                    "cov_nn", "sigma_calibration_m", "disagrees", "error_m", "truth_id", "nvdb_offset_m"]

# the columns of `session_estimates` (the report's input) and of `live_estimates` (the map's), both of the one
# estimates table `geoloc.workflow.view.ESTIMATE_COLUMNS`
SESSION_ESTIMATE_COLUMNS = ESTIMATE_COLUMNS[:12] + ["note", "review_reason", "reviewed_at", "fuse_status", "method",
                                                   "height_m", "height_above_road_m", "parallax_deg", "nvdb_link"]
LIVE_COLUMNS = ["object_id", "kind", "sign_code", "lat", "lon", "e_utm33", "n_utm33", "sigma_m", "n_obs",
                "review_status", "error_m", "truth_id", "note", "analyst", "reviewed_by", "method",
                "height_above_road_m", "nvdb_link"]


def live_object(objects: Mapping, object_id):
    """The object `object_id` of `objects` (a store's id -> object mirror) when it is live, else None: the one test
    of whether a tab's selection (or a click's target) still stands."""
    if object_id is None:
        return None
    o = objects.get(int(object_id)) if isinstance(object_id, (int, np.integer)) else None
    return None if o is None or o.deleted else o


@dataclass(frozen=True)
class SessionView:
    """One state of a session (see the module docstring). `key` is the workflow's `state_key` it was built at;
    `objects` the live objects by id; `estimates` the one estimates table; `proposals` the kept proposals per
    object (`camera, frame, t_us, u, v, score`). Treat every part as read-only: parts that did not change are
    shared with the previous view."""

    key: tuple
    objects: Mapping[int, object]
    estimates: pd.DataFrame
    fused: Mapping[int, object] = field(default_factory=dict)  # object id -> `Fused`, the typed row of a placed one
    matches: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=["outcome", "object_id", "offset_m"]))
    proposals: Mapping[int, pd.DataFrame] = field(default_factory=dict)

    def object(self, object_id):
        """The live object `object_id`, or None."""
        return live_object(self.objects, object_id)

    def estimate(self, object_id) -> dict | None:
        """The estimates row of `object_id` as a dict, or None when it is not a live object."""
        if object_id is None:
            return None
        idx = self._index().get(int(object_id))
        return None if idx is None else self.estimates.iloc[idx].to_dict()

    def placed(self) -> pd.DataFrame:
        """The rows with a fused position (what a map or an overlay can draw)."""
        e = self.estimates
        return e[np.isfinite(e["lat"].to_numpy(float)) & np.isfinite(e["lon"].to_numpy(float))]

    def _index(self) -> dict[int, int]:
        idx = self.__dict__.get("_idx")
        if idx is None:
            idx = {int(o): k for k, o in enumerate(self.estimates["object_id"])}
            object.__setattr__(self, "_idx", idx)
        return idx


def build_view(key: tuple, objects: Mapping, fused: Mapping, match=None,
               proposals: Mapping[int, pd.DataFrame] | None = None) -> SessionView:
    """THE function that builds a `SessionView`: `objects` the store's id -> object mirror (deleted ones left
    out), `fused` object id -> `geoloc.workflow.Fused` (objects without one get NaN positions, n_obs 0 and
    fuse_status `no_observations`), `match` fn(placed estimates) -> the NVDB matches (`outcome, object_id,
    offset_m`, as `SessionWorkflow.nvdb_matches`): the one place the NVDB offset is joined onto the estimates."""
    live = {oid: o for oid, o in sorted(objects.items()) if not o.deleted}
    nan = float("nan")
    rows = []
    for oid, o in live.items():
        f = fused.get(oid)
        rows.append((oid, o.kind, o.sign_code, f.e_utm33 if f else nan, f.n_utm33 if f else nan, f.lat if f else nan,
                     f.lon if f else nan, f.sigma_m if f else nan, f.n_obs if f else 0, o.review_status,
                     o.created_by, o.reviewed_by, o.note, o.review_reason, o.reviewed_at,
                     f.status if f else "no_observations", f.method if f else "ground", f.height_m if f else nan,
                     f.height_above_road_m if f else nan, f.parallax_deg if f else nan, o.nvdb_id,
                     f.cov[0] if f else nan, f.cov[1] if f else nan, f.cov[2] if f else nan,
                     f.sigma_calibration_m if f else nan, bool(f and f.disagrees), f.error_m if f else nan,
                     f.truth_id if f else "", nan))
    est = pd.DataFrame.from_records(rows, columns=ESTIMATE_COLUMNS)
    est["n_obs"] = est["n_obs"].astype(int)
    fused = MappingProxyType({oid: f for oid, f in fused.items() if oid in live})
    view = SessionView(key, MappingProxyType(live), est, fused, proposals=MappingProxyType(dict(proposals or {})))
    if match is None:
        return view
    matches = match(view.placed())
    m = matches[matches["outcome"] == "matched"]
    offsets = dict(zip(m["object_id"].astype(int), m["offset_m"].astype(float), strict=True))
    est["nvdb_offset_m"] = [offsets.get(int(o), nan) for o in est["object_id"]]
    return SessionView(key, view.objects, est, fused, matches, view.proposals)
