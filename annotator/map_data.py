"""The live map's data provider over the running app (`annotator.map_server.MapDataProvider`).

What each analyst's map shows, built with the `annotator.map_page` layer builders from `geoloc` results:

* `track`, `truth`, `nvdb`: fixed for the recording, built once (the NVDB sign points are the workflow's one
  join, `geoloc.workflow.NvdbData.points`);
* `estimates` and `matches`: the workflow's fused estimates of every live object (`SessionWorkflow.live_estimates`)
  and their NVDB matches (`SessionWorkflow.nvdb_matches`: the radius and threshold of the report), rebuilt when
  the session changes; the analyst's selected object is marked;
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
from geoloc.overlay import NEAR_M
from geoloc.workflow.view import LIVE_COLUMNS

WEDGE_RANGE_M = NEAR_M  # as far as the frame overlays go (`geoloc.overlay.NEAR_M`)
EMPTY = {"type": "FeatureCollection", "features": []}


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


class SessionMapData:
    """See the module docstring. `clients`: the app's `annotator.state.Clients` (client_id -> ClientSession)."""

    def __init__(self, ws, clients, on_select=None):
        self.ws = ws
        self.clients = clients
        self.on_select = on_select
        self._lock = threading.Lock()
        self._snap_lock = threading.Lock()
        self._sig = None
        self._version = 0
        self._snap: Snapshot | None = None
        self._static = self._static_layers()

    @property
    def nvdb_problem(self) -> str:
        return self.ws.flow.nvdb_data.problem

    @property
    def nvdb_available(self) -> bool:
        return self.ws.flow.nvdb_data.available

    # -- fixed layers -------------------------------------------------------------------------------------
    def _static_layers(self) -> dict:
        tr = self.ws.flow.track
        out = {"track": map_page.track_layer(np.asarray(tr.lat_deg), np.asarray(tr.lon_deg)), "truth": EMPTY,
               "nvdb": EMPTY}
        t = self.ws.flow.recording.truth
        if t is not None and len(t):
            out["truth"] = map_page.truth_layer(t)
        points = self.ws.flow.nvdb_data.points
        if points is not None and len(points):
            out["nvdb"] = map_page.nvdb_layer(points)
        return out

    # -- the provider protocol ---------------------------------------------------------------------------
    def _signature(self) -> tuple:
        per = []
        for cs in self.clients.all():
            st = getattr(cs, "state", None)
            if st is not None:
                per.append((st.client_id, st.camera, st.frame, st.selected))
        per.sort(key=lambda x: x[0])
        return (*self.ws.flow.state_key(), tuple(per))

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

    def on_map_view(self, client_id: str | None, lat: float, lon: float, zoom: float) -> None:
        """Where the analyst left the tab's map: kept with the tab's place for a reload."""
        cs = self._client(client_id)
        if cs is not None:
            cs.map_viewed(lat, lon, zoom)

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
        src = ws.flow.cameras.get(cam)
        if src is None or not (0 <= frame < src.n_frames):
            return EMPTY
        t_us = int(src.t_us[frame])
        v = camera_view(ws.flow.rig, ws.flow.track, cam, t_us, ws.flow.latency_ms)
        if v is None:
            return EMPTY
        return map_page.vehicle_layer(v["lat"], v["lon"], v["heading_deg"], hfov_deg=v["hfov_deg"],
                                      azimuth_deg=v["azimuth_deg"], range_m=WEDGE_RANGE_M, camera=cam,
                                      t_us=t_us, frame=frame, label=f"{cam}, frame {frame}")

    def snapshot(self) -> Snapshot:
        """The shared layers and the NVDB match at the current session state (rebuilt only after a change)."""
        view = self.ws.flow.view()
        with self._snap_lock:
            if self._snap is not None and self._snap.key == view.key:
                return self._snap
            matches = view.matches
            cols = LIVE_COLUMNS + (["nvdb_offset_m"] if len(matches) else [])  # the offset the view joined
            est = view.placed()[cols].reset_index(drop=True)
            offsets = self.ws.flow.nvdb_offsets()
            base = map_page.estimates_layer(est)
            self._snap = Snapshot(view.key, est, matches, offsets, base, map_page.matches_layer(matches))
            return self._snap

    def offsets(self) -> dict[int, float]:
        """object_id -> metres to its matched NVDB sign (objects without a match are absent)."""
        return dict(self.snapshot().offsets)

    def focus_of(self, object_id) -> tuple[float, float] | None:
        """(lat, lon) of an object's fused position, for reviewer mode's map focus."""
        f = self.ws.flow.view().fused.get(int(object_id)) if object_id is not None else None
        if f is None or not (np.isfinite(f.lat) and np.isfinite(f.lon)):
            return None
        return float(f.lat), float(f.lon)
