"""Read models of a session for the app, the CLI and the exports."""


from __future__ import annotations

import pandas as pd

from geoloc.workflow.records import Outcome
from geoloc.workflow.view import LIVE_COLUMNS, SESSION_ESTIMATE_COLUMNS, SessionView, build_view, live_object


class Queries:
    """`SessionWorkflow`'s read side (a mixin: the state is `SessionWorkflow`'s). What a screen or a file shows
    of the session comes from `view()`; Review (`geoloc.review.review_items`), the error analysis
    (`geoloc.analysis.error_analysis`) and the worklist (`geoloc.worklist.worklist_of`) are functions of it."""

    # -- the read model (`geoloc.workflow.view`) ---------------------------------------------------------------
    def view(self) -> SessionView:
        """The session's state as one immutable `SessionView`: built on the first read after a change (the fused
        estimates, the store, the settings or the NVDB data), then shared by every reader until the next one."""
        with self.lock:  # a consistent copy of the state; the view is built outside the lock (clicks go on)
            key = self._key_now()
            v = self._view
            if v is not None and v.key == key:
                return v
            objects, fused, proposals = dict(self.session.objects), self.fused, dict(self._proposals)  # fused: never
            # changed in place (`_put_fused` replaces it); records and observation columns: never changed either
            observations = self.session.observation_columns_of(o.id for o in objects.values() if not o.deleted)
            marks, mode, latency_ms = self.session.nvdb_mark_map(), self.mode, self.latency_ms
        v = build_view(key, objects, fused, self._match, proposals, observations=observations, nvdb_marks=marks,
                       cameras=self.cameras, mode=mode, latency_ms=latency_ms)
        with self.lock:
            if v.key == self._key_now():
                self._view = v
        return v

    def _key_now(self) -> tuple:
        return (self.data_version, self.session.version, self._fused_gen, self.mode, self.latency_ms,
                id(self.nvdb_data))

    def live_object(self, object_id):
        """The live object `object_id`, or None (deleted, unknown, or None given): `geoloc.workflow.view.live_object`
        over the store's mirror as it is now."""
        with self.lock:
            return live_object(self.session.objects, object_id)

    def counts(self) -> dict:
        """How many objects, observations, ... the store holds (`Session.counts`)."""
        with self.lock:
            return self.session.counts()

    @property
    def last_saved(self) -> str:
        """ISO time of the store's last committed write ("" before any)."""
        return self.session.last_saved or ""

    @property
    def shared(self) -> bool:
        """Whether the store is a PostgreSQL database shared with other annotators."""
        return bool(getattr(self.session, "shared", False))

    def comments_of(self, object_id: int) -> list:
        with self.lock:
            return self.session.comments_of(int(object_id))

    def object_rows(self, nvdb_offsets: bool = True) -> list[dict]:
        """One dict per live object, newest first (the object list): id, kind, code, note, n_obs, sigma, error vs
        truth, by, review, disagrees, nvdb_offset_m; a projection of `view().estimates`. `nvdb_offsets=False`:
        without the NVDB join (`nvdb_offset_m` NaN; `SessionView.estimates_without_nvdb`), for a list that does
        not show it."""
        v = self.view()
        e = (v.estimates if nvdb_offsets else v.estimates_without_nvdb()).iloc[::-1]
        return [{"id": int(i), "kind": k, "code": c, "note": no, "n_obs": int(n), "sigma_m": float(s),
                 "error_m": float(er), "truth_id": ti, "by": by, "review": rv, "disagrees": bool(d),
                 "nvdb_offset_m": float(off)}
                for i, k, c, no, n, s, er, ti, by, rv, d, off in zip(
                    e["object_id"], e["kind"], e["sign_code"], e["note"], e["n_obs"], e["sigma_m"], e["error_m"],
                    e["truth_id"], e["analyst"], e["review_status"], e["disagrees"], e["nvdb_offset_m"],
                    strict=True)]

    def estimate_latency(self):
        """The GNSS latency estimated from the view's clicks (`geoloc.analysis.session_latency`); kept for
        `latency_status` (whether the drive can tell it)."""
        from geoloc.analysis import session_latency

        est = session_latency(self.rig, self.track, self.view().observations_frame())
        self._latency_estimate = est
        self._notify(None, Outcome("latency_estimated"), data=False)
        return est

    def live_estimates(self) -> pd.DataFrame:
        """The rows of `view().estimates` with a fused position (the map's estimates), in `LIVE_COLUMNS`."""
        return self.view().placed()[LIVE_COLUMNS].reset_index(drop=True)

    def state_key(self) -> tuple:
        """Changes whenever anything the estimates, the matches or the map show may have changed."""
        return (self.data_version, self.session.version, self.mode, self.latency_ms)

    def report_estimates(self) -> pd.DataFrame:
        """`view().estimates` in the columns of `session_estimates` (what `session_estimates` of the committed
        store gives, from memory: the store is not read again and nothing is fused again), once the queued 3D
        steps are done. With a calibration: `sigma_calibration_m` and `calibration` (its label) too."""
        self.wait_3d()
        e = self.view().estimates
        out = e[SESSION_ESTIMATE_COLUMNS].reset_index(drop=True)
        cal = self.fusion["calibration"]
        if cal is not None:
            out["sigma_calibration_m"] = e["sigma_calibration_m"].to_numpy(float)
            out["calibration"] = cal.label()
        return out

    def estimates_frame(self) -> pd.DataFrame:
        """`report_estimates` with `error_m`, `truth_id` and `nvdb_offset_m`: what every export of the estimates
        starts from."""
        out = self.report_estimates()
        e = self.view().estimates
        for c in ("error_m", "truth_id", "nvdb_offset_m"):
            out[c] = e[c].to_numpy()
        return out
