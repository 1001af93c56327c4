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

`SessionView.observations`: each live object's live observations as read-only numpy columns
(`geoloc.session.ObservationColumns.FIELDS`: id, object_id, camera, frame, t_us, u, v, analyst, status, source,
score and the estimate fields, in id order). They are the store's own per-object buffers, which a click only grows
past the end the view was given (no copy; building a view after a click costs a look-up per object, however many
observations the session has). `observations_of`, `latest_observations`, `best_frame` and `observations_frame`
read them; Review (`geoloc.review.review_items`), the error analysis (`geoloc.analysis.error_analysis`) and the
worklist (`geoloc.worklist.worklist_of`) are functions of a view.

Immutable all through: the view is frozen, its mappings are read-only proxies, its object records
(`geoloc.session.ObjectRow`) and fused records (`Fused`) are frozen dataclasses, its observation columns are
read-only arrays. (Its tables are pandas DataFrames: treat them as read-only, a reader that wants to change one
copies it.)
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np
import pandas as pd

from geoloc.session import ObservationColumns, observations_table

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


_NO_OBSERVATIONS = ObservationColumns([]).columns()


@dataclass(frozen=True)
class SessionView:
    """One state of a session (see the module docstring). `key` is the workflow's `state_key` it was built at;
    `objects` the live objects by id; `estimates` the one estimates table; `proposals` the kept proposals per
    object (`camera, frame, t_us, u, v, score`); `observations` each live object's observations (columns);
    `nvdb_marks` NVDB id -> the worklist's mark; `cameras` the cameras with frames (where a best frame can be);
    `mode` and `latency_ms` the settings the estimates were made with. Parts that did not change are shared with
    the previous view."""

    key: tuple
    objects: Mapping[int, object]
    fused: Mapping[int, object] = field(default_factory=lambda: MappingProxyType({}))  # object id -> `Fused`
    proposals: Mapping[int, pd.DataFrame] = field(default_factory=lambda: MappingProxyType({}))
    observations: Mapping[int, Mapping[str, np.ndarray]] = field(default_factory=lambda: MappingProxyType({}))
    nvdb_marks: Mapping[str, str] = field(default_factory=lambda: MappingProxyType({}))
    cameras: frozenset[str] = frozenset()
    mode: str = "precise"
    latency_ms: float = 0.0
    match: Callable[[pd.DataFrame], pd.DataFrame] | None = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "_tables_lock", threading.RLock())  # _tables reads the base table under it

    # The estimates table and the NVDB matches are made on first read, once per view: a click's redraw reads only
    # `objects` and `fused`, and building the table and matching every estimate with NVDB on each click cost more
    # than the rest of the click (benchmarks.annotator --object-sizes-only).
    @property
    def estimates(self) -> pd.DataFrame:
        """The one estimates table (the module docstring), NVDB offsets joined."""
        return self._tables()[0]

    @property
    def matches(self) -> pd.DataFrame:
        """The NVDB matches of the placed estimates (`outcome, object_id, offset_m`; none without NVDB data)."""
        return self._tables()[1]

    def estimates_without_nvdb(self) -> pd.DataFrame:
        """`estimates` before the NVDB join (`nvdb_offset_m` all NaN), made without matching: for a reader that
        shows no NVDB offset (the app's object list, redrawn on every click)."""
        return self._lazy("_base_made", lambda: _estimates_table(self.objects, self.fused))

    def _tables(self) -> tuple[pd.DataFrame, pd.DataFrame]:
        return self._lazy("_tables_made", lambda: _join_nvdb(self.estimates_without_nvdb(), self.match))

    def _lazy(self, name: str, make):
        t = self.__dict__.get(name)
        if t is None:
            with self.__dict__["_tables_lock"]:
                t = self.__dict__.get(name)
                if t is None:
                    t = make()
                    object.__setattr__(self, name, t)
        return t

    def object(self, object_id):
        """The live object `object_id`, or None."""
        return live_object(self.objects, object_id)

    def observations_of(self, object_id) -> Mapping[str, np.ndarray]:
        """The live observations of `object_id` as read-only columns (id order; none for an object that is not
        live)."""
        if object_id is None:
            return _NO_OBSERVATIONS
        return self.observations.get(int(object_id), _NO_OBSERVATIONS)

    def latest_observations(self, object_id, n: int) -> list[dict]:
        """The `n` newest live observations of `object_id`, newest first, one dict each (the columns' fields and
        `sigma_m`): what a list of them shows, at a cost that does not grow with the object."""
        cols = self.observations_of(object_id)
        lo = max(len(cols["id"]) - int(n), 0)
        names = (*cols, "sigma_m")
        values = [a[lo:][::-1].tolist() for a in cols.values()]  # whole columns at once: no per-value calls
        values.append(np.sqrt(cols["cov_ee"][lo:] + cols["cov_nn"][lo:])[::-1].tolist())
        return [dict(zip(names, row, strict=True)) for row in zip(*values, strict=True)]

    def best_observation(self, object_id) -> int | None:
        """The index (in `observations_of`) of the object's most precise usable observation: status `ok`, of a
        camera with frames, the smallest sigma (the first of equals); None when it has none."""
        cols = self.observations_of(object_id)
        if not len(cols["id"]):
            return None
        ok = (cols["status"] == "ok") & np.isin(cols["camera"], list(self.cameras))
        if not ok.any():
            return None
        sigma = np.sqrt(cols["cov_ee"] + cols["cov_nn"])
        rank = np.where(ok, np.where(np.isfinite(sigma), sigma, 1e9), np.inf)  # usable, sigma unknown: after those
        return int(np.argmin(rank))

    def best_frame(self, object_id) -> tuple[str, int] | None:
        """(camera, frame) of the object's most precise usable observation (`best_observation`), if any: where
        the app jumps to show it."""
        k = self.best_observation(object_id)
        if k is None:
            return None
        cols = self.observations_of(object_id)
        return str(cols["camera"][k]), int(cols["frame"][k])

    def observations_frame(self) -> pd.DataFrame:
        """Every live observation of the view as one table (`geoloc.session.Session.observations_frame`'s columns,
        id order): what the error analysis and the latency estimate read. Made once per view and shared: treat it
        as read-only."""
        df = self.__dict__.get("_obs_frame")
        if df is None:
            df = observations_table(self.observations.values())
            df = df.sort_values("observation_id", kind="stable").reset_index(drop=True)
            object.__setattr__(self, "_obs_frame", df)
        return df

    def estimate(self, object_id) -> dict | None:
        """The estimates row of `object_id` as a dict, or None when it is not a live object."""
        if object_id is None:
            return None
        idx = self._index().get(int(object_id))
        return None if idx is None else self.estimates.iloc[idx].to_dict()

    def placed(self) -> pd.DataFrame:
        """The rows with a fused position (what a map or an overlay can draw)."""
        return _placed(self.estimates)

    def _index(self) -> dict[int, int]:
        idx = self.__dict__.get("_idx")
        if idx is None:
            idx = {int(o): k for k, o in enumerate(self.estimates["object_id"])}
            object.__setattr__(self, "_idx", idx)
        return idx


def build_view(key: tuple, objects: Mapping, fused: Mapping, match=None,
               proposals: Mapping[int, pd.DataFrame] | None = None, *,
               observations: Mapping[int, Mapping[str, np.ndarray]] | None = None,
               nvdb_marks: Mapping[str, str] | None = None, cameras=(), mode: str = "precise",
               latency_ms: float = 0.0) -> SessionView:
    """THE function that builds a `SessionView`: `objects` the store's id -> object mirror (deleted ones left
    out), `fused` object id -> `geoloc.workflow.Fused` (objects without one get NaN positions, n_obs 0 and
    fuse_status `no_observations`), `match` fn(placed estimates) -> the NVDB matches (`outcome, object_id,
    offset_m`, as `SessionWorkflow.nvdb_matches`): the one place the NVDB offset is joined onto the estimates.
    `observations`: object id -> its observation columns (`geoloc.session.Session.observation_columns_of`; those
    of objects that are not live are left out); `nvdb_marks`, `cameras`, `mode`, `latency_ms`: as the view's."""
    live = {oid: o for oid, o in sorted(objects.items()) if not o.deleted}
    fused = MappingProxyType({oid: f for oid, f in fused.items() if oid in live})
    obs = observations or {}
    return SessionView(key, MappingProxyType(live), fused, proposals=MappingProxyType(dict(proposals or {})),
                       observations=MappingProxyType({oid: obs[oid] for oid in live if oid in obs}),
                       nvdb_marks=MappingProxyType(dict(nvdb_marks or {})), cameras=frozenset(cameras), mode=mode,
                       latency_ms=float(latency_ms), match=match)


NO_MATCHES_COLUMNS = ["outcome", "object_id", "offset_m"]


def _placed(e: pd.DataFrame) -> pd.DataFrame:
    return e[np.isfinite(e["lat"].to_numpy(float)) & np.isfinite(e["lon"].to_numpy(float))]


def _estimates_table(live: Mapping, fused: Mapping) -> pd.DataFrame:
    """The estimates table of the live objects `live` with their `fused` rows (`nvdb_offset_m` NaN)."""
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
    return est


def _join_nvdb(base: pd.DataFrame, match) -> tuple[pd.DataFrame, pd.DataFrame]:
    """`base` with `match`'s NVDB matches of its placed rows joined as `nvdb_offset_m` (the one place the NVDB
    offset is joined onto the estimates), and the matches."""
    if match is None:
        return base, pd.DataFrame(columns=NO_MATCHES_COLUMNS)
    nan = float("nan")
    est = base.copy()
    matches = match(_placed(est))
    m = matches[matches["outcome"] == "matched"]
    offsets = dict(zip(m["object_id"].astype(int), m["offset_m"].astype(float), strict=True))
    est["nvdb_offset_m"] = [offsets.get(int(o), nan) for o in est["object_id"]]
    return est, matches
