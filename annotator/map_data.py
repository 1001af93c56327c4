"""The live map's data provider over the running app (`annotator.map_server.MapDataProvider`).

What each analyst's map shows, built with the `annotator.map_page` layer builders from `geoloc` results:

* `track`, `truth`, `nvdb`: fixed for the recording, built once (the NVDB sign points from the recording's NVDB
  cache through `geoloc.nvdb.load_cache` and `geoloc.matching.sign_points`);
* `estimates` and `matches`: the fused estimates of every live object (the workspace's fusion, the same
  `geoloc.locate.fuse` as `geoloc.session.session_estimates`) and `geoloc.matching.match_estimates` of the signs
  that are not rejected against the NVDB points (the radius and threshold of `geoloc report`), rebuilt when the
  session changes; the analyst's selected object is marked;
* `vehicle`: that analyst's camera at their current frame with its field-of-view wedge (`geoloc.project.camera_view`).

`version()` changes whenever any of that may have changed: a committed change (the session's and the workspace's
counters) or any analyst's camera, frame or selection. It is cheap (a tuple of a few numbers per client) because
the map server calls it on every poll. Everything is thread-safe: the map server calls from its own threads.

`on_map_select(client_id, object_id)` (a click on an estimate or a match line) calls `on_select(client_session,
object_id)`, by default `ClientSession.select(object_id, jump=True)`: that analyst's app selects it and jumps to
its best frame.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from annotator import map_page
from geoloc.errors import InputError

MATCH_RADIUS_M = 10.0  # as `geoloc report`
MATCH_THRESHOLD_M = 1.0
WEDGE_RANGE_M = 30.0  # as far as the frame overlays go
EMPTY = {"type": "FeatureCollection", "features": []}
ESTIMATE_COLUMNS = ["object_id", "kind", "sign_code", "lat", "lon", "e_utm33", "n_utm33", "sigma_m", "n_obs",
                    "review_status", "error_m", "truth_id", "note", "analyst", "reviewed_by"]


@dataclass
class Snapshot:
    """The shared (not per-analyst) part of the map at one session state."""

    key: tuple
    estimates: pd.DataFrame
    matches: pd.DataFrame
    offsets: dict[int, float]
    base_fc: dict
    matches_fc: dict
    _by_selected: OrderedDict = field(default_factory=OrderedDict)

    def estimates_fc(self, selected) -> dict:
        if selected is None:
            return self.base_fc
        fc = self._by_selected.get(selected)
        if fc is None:
            sel = str(selected)
            feats = [f if str(f["properties"].get("object_id")) != sel else
                     {**f, "properties": {**f["properties"], "selected": True}} for f in self.base_fc["features"]]
            fc = {"type": "FeatureCollection", "features": feats}
            self._by_selected[selected] = fc
            while len(self._by_selected) > 32:
                self._by_selected.popitem(last=False)
        return fc


def load_nvdb_points(nvdb_dir) -> tuple[pd.DataFrame | None, pd.DataFrame | None, dict | None, str]:
    """(parsed NVDB signs, sign points, query.json, problem text) from a recording's NVDB cache folder
    (None, None, None, why when there is none or it cannot be read)."""
    if nvdb_dir is None:
        return None, None, None, "the recording has no NVDB cache (nvdb/): run `geoloc nvdb fetch` for it"
    from geoloc.matching import sign_points
    from geoloc.nvdb import load_cache

    try:
        signs, query = load_cache(nvdb_dir)
        return signs, sign_points(signs), query, ""
    except (InputError, OSError, ValueError, KeyError) as exc:
        return None, None, None, f"NVDB signs not available: {exc}"


class SessionMapData:
    """See the module docstring. `clients`: the app's `annotator.state.Clients` (client_id -> ClientSession)."""

    def __init__(self, ws, clients, on_select=None, radius_m: float = MATCH_RADIUS_M,
                 threshold_m: float = MATCH_THRESHOLD_M):
        self.ws = ws
        self.clients = clients
        self.on_select = on_select
        self.radius_m = float(radius_m)
        self.threshold_m = float(threshold_m)
        self._lock = threading.Lock()
        self._snap_lock = threading.Lock()
        self._sig = None
        self._version = 0
        self._snap: Snapshot | None = None
        self.nvdb_signs, self.nvdb_points, self.nvdb_query, self.nvdb_problem = load_nvdb_points(ws.recording.nvdb_dir)
        self._static = self._static_layers()

    # -- fixed layers -------------------------------------------------------------------------------------
    def _static_layers(self) -> dict:
        tr = self.ws.track
        out = {"track": map_page.track_layer(np.asarray(tr.lat_deg), np.asarray(tr.lon_deg)), "truth": EMPTY,
               "nvdb": EMPTY}
        t = self.ws.recording.truth
        if t is not None and len(t):
            out["truth"] = map_page.truth_layer(t)
        if self.nvdb_points is not None and len(self.nvdb_points):
            out["nvdb"] = map_page.nvdb_layer(self.nvdb_points)
        return out

    # -- the provider protocol ---------------------------------------------------------------------------
    def _signature(self) -> tuple:
        ws = self.ws
        per = []
        for cs in self.clients.all():
            st = getattr(cs, "state", None)
            if st is not None:
                per.append((st.client_id, st.camera, st.frame, st.selected))
        per.sort(key=lambda x: x[0])
        return (ws.version, ws.session.version, ws.mode, ws.latency_ms, tuple(per))

    def version(self) -> int:
        sig = self._signature()
        with self._lock:
            if sig != self._sig:
                self._sig = sig
                self._version += 1
            return self._version

    def layers(self, client_id: str | None) -> dict[str, dict]:
        snap = self.snapshot()
        cs = self._client(client_id)
        st = getattr(cs, "state", None)
        out = dict(self._static)
        out["estimates"] = snap.estimates_fc(st.selected if st is not None else None)
        out["matches"] = snap.matches_fc
        out["vehicle"] = self._vehicle(st) if st is not None else EMPTY
        return out

    def on_map_select(self, client_id: str | None, object_id) -> None:
        cs = self._client(client_id)
        if cs is None:
            return
        try:
            oid = int(object_id)
        except (TypeError, ValueError):
            return
        if self.on_select is not None:
            self.on_select(cs, oid)
        else:
            cs.select(oid, jump=True)

    # -- helpers --------------------------------------------------------------------------------------------
    def _client(self, client_id):
        if client_id is None:
            return None
        try:
            return self.clients.get(int(client_id))
        except (TypeError, ValueError):
            return None

    def _vehicle(self, st) -> dict:
        from geoloc.project import camera_view

        ws = self.ws
        cam, frame = st.camera, int(st.frame)
        src = ws.cameras.get(cam)
        if src is None or not (0 <= frame < src.n_frames):
            return EMPTY
        t_us = int(src.t_us[frame])
        v = camera_view(ws.rig, cam, ws.track, t_us, ws.latency_ms)
        if v is None:
            return EMPTY
        return map_page.vehicle_layer(v["lat"], v["lon"], v["heading_deg"], hfov_deg=v["hfov_deg"],
                                      yaw_deg=ws.rig.camera(cam).yaw_deg, range_m=WEDGE_RANGE_M, camera=cam,
                                      t_us=t_us, frame=frame, label=f"{cam}, frame {frame}")

    def _key(self) -> tuple:
        ws = self.ws
        return (ws.version, ws.session.version, ws.mode, ws.latency_ms)

    def snapshot(self) -> Snapshot:
        """The shared layers and the NVDB match at the current session state (rebuilt only after a change)."""
        key = self._key()
        with self._snap_lock:
            if self._snap is not None and self._snap.key == key:
                return self._snap
            est = self.estimates_frame()
            matches = self.match(est)
            offsets = {}
            if len(matches):
                m = matches[matches["outcome"] == "matched"]
                offsets = {int(o): float(x) for o, x in zip(m["object_id"], m["offset_m"], strict=True)}
            base = map_page.estimates_layer(est, matches)
            self._snap = Snapshot(key, est, matches, offsets, base, map_page.matches_layer(matches))
            return self._snap

    def estimates_frame(self) -> pd.DataFrame:
        """One row per live object with a fused position (`ESTIMATE_COLUMNS`)."""
        ws = self.ws
        with ws.lock:
            fused = list(ws.fused.values())
            objs = {o.id: o for o in ws.session.live_objects()}
        rows = []
        for f in fused:
            o = objs.get(f.object_id)
            if o is None or not (np.isfinite(f.lat) and np.isfinite(f.lon)):
                continue
            rows.append({"object_id": o.id, "kind": o.kind, "sign_code": o.sign_code, "lat": f.lat, "lon": f.lon,
                         "e_utm33": f.e_utm33, "n_utm33": f.n_utm33, "sigma_m": f.sigma_m, "n_obs": f.n_obs,
                         "review_status": o.review_status, "error_m": f.error_m, "truth_id": f.truth_id,
                         "note": o.note, "analyst": o.created_by, "reviewed_by": o.reviewed_by})
        df = pd.DataFrame(rows, columns=ESTIMATE_COLUMNS)
        return df.sort_values("object_id", kind="stable").reset_index(drop=True)

    def match(self, est: pd.DataFrame) -> pd.DataFrame:
        """`geoloc.matching.match_estimates` of the signs not rejected (as the report matches them)."""
        if self.nvdb_points is None or not len(est):
            return pd.DataFrame(columns=["outcome", "object_id", "offset_m"])
        from geoloc.matching import match_estimates

        use = est[(est["kind"] == "sign") & (est["review_status"] != "rejected")]
        if not len(use):
            return pd.DataFrame(columns=["outcome", "object_id", "offset_m"])
        use = use[["object_id", "e_utm33", "n_utm33", "sigma_m", "n_obs", "sign_code"]]  # what the map shows
        m = match_estimates(use, self.nvdb_points, radius_m=self.radius_m, threshold_m=self.threshold_m)
        return m[m["outcome"].isin(["matched", "missing_in_nvdb"])].reset_index(drop=True)

    def offsets(self) -> dict[int, float]:
        """object_id -> metres to its matched NVDB sign (objects without a match are absent)."""
        return dict(self.snapshot().offsets)

    def focus_of(self, object_id) -> tuple[float, float] | None:
        """(lat, lon) of an object's fused position, for reviewer mode's map focus."""
        f = self.ws.fused.get(int(object_id)) if object_id is not None else None
        if f is None or not (np.isfinite(f.lat) and np.isfinite(f.lon)):
            return None
        return float(f.lat), float(f.lon)
