"""Read models of a session for the app, the CLI and the exports."""


from __future__ import annotations

import numpy as np
import pandas as pd

from geoloc.workflow.view import LIVE_COLUMNS, SESSION_ESTIMATE_COLUMNS, SessionView, build_view, live_object


class Queries:
    """`SessionWorkflow`'s read side (a mixin: the state is `SessionWorkflow`'s)."""

    def _best(self, observations):
        """The most precise (smallest sigma) usable observation of those given, or None."""
        obs = [o for o in observations if not o.deleted and o.status == "ok" and o.camera in self.cameras]
        return min(obs, key=lambda o: (o.sigma_m if np.isfinite(o.sigma_m) else 1e9)) if obs else None

    def best_frame(self, object_id: int) -> tuple[str, int] | None:
        """(camera, frame) of the object's most precise observation (smallest sigma), if any."""
        best = self._best(self.session.observations_of(object_id))
        return None if best is None else (best.camera, best.frame)

    def review_items(self) -> list:
        """Every live object as the review queue sees it (`geoloc.review.ReviewItem`): its `t_us` is the time of its
        most precise observation (the frame `best_frame` jumps to), so the queue runs along the drive; `returned`:
        a draft a reviewer sent back."""
        from geoloc.review import ReviewItem

        with self.lock:  # a consistent snapshot
            objs = self.session.live_objects()
            n_obs = {oid: f.n_obs for oid, f in self.fused.items()}
            by_object: dict[int, list] = {}
            for o in self.session.observations.values():
                by_object.setdefault(o.object_id, []).append(o)
        items = []
        for o in objs:
            best = self._best(by_object.get(o.id, []))
            items.append(ReviewItem(o.id, o.review_status, n_obs.get(o.id, 0), None if best is None else best.t_us,
                                    returned=o.review_status == "draft" and bool(o.reviewed_by)))
        return items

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
            # changed in place (`_put_fused` replaces it)
        v = build_view(key, objects, fused, self._match, proposals)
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

    def observations_of(self, object_id: int) -> list:
        with self.lock:
            return self.session.observations_of(int(object_id))

    def latest_observations_of(self, object_id: int, n: int) -> list:
        with self.lock:
            return self.session.latest_observations_of(int(object_id), n)

    def observation_columns(self, object_id: int) -> dict[str, np.ndarray]:
        """The object's observations as numpy columns (`Session.observation_columns`: grown with each click)."""
        with self.lock:
            return self.session.observation_columns(int(object_id))

    def comments_of(self, object_id: int) -> list:
        with self.lock:
            return self.session.comments_of(int(object_id))

    def object_rows(self) -> list[dict]:
        """One dict per live object, newest first (the object list): id, kind, code, note, n_obs, sigma, error vs
        truth, by, review, disagrees, nvdb_offset_m; a projection of `view().estimates`."""
        e = self.view().estimates.iloc[::-1]
        return [{"id": int(i), "kind": k, "code": c, "note": no, "n_obs": int(n), "sigma_m": float(s),
                 "error_m": float(er), "truth_id": ti, "by": by, "review": rv, "disagrees": bool(d),
                 "nvdb_offset_m": float(off)}
                for i, k, c, no, n, s, er, ti, by, rv, d, off in zip(
                    e["object_id"], e["kind"], e["sign_code"], e["note"], e["n_obs"], e["sigma_m"], e["error_m"],
                    e["truth_id"], e["analyst"], e["review_status"], e["disagrees"], e["nvdb_offset_m"],
                    strict=True)]

    def fused_frame(self) -> pd.DataFrame:
        """`object_id, error_m, truth_id` of every fused object (what the error analysis needs of them)."""
        e = self.view().estimates
        return e.loc[e["n_obs"] > 0, ["object_id", "error_m", "truth_id"]].reset_index(drop=True)

    def analysis_pngs(self) -> dict[str, bytes]:
        """The error-analysis PNGs of the session as it is now (also what the report carries)."""
        from geoloc.analysis import analysis_pngs

        with self.lock:
            obs = self.session.observations_frame()
        return analysis_pngs(obs, self.fused_frame(), self.truth, self.track, self.latency_ms)

    def error_analysis(self) -> dict:
        """The session's error analysis as it is now: `pngs` (as `analysis_pngs`), `errors` ({"per observation":
        summary, "fused objects": summary} of `geoloc.analysis.error_summary`, None without truth) and `spread`
        (`geoloc.analysis.spread_table`: objects observed twice or more) with `spread_summary` (its
        `geoloc.analysis.spread_summary`)."""
        from geoloc.analysis import analysis_pngs, error_summary, error_tables, spread_summary, spread_table

        with self.lock:
            obs = self.session.observations_frame()
        fused = self.fused_frame()
        errors = None
        if self.truth is not None:
            per_obs, per_obj = error_tables(obs, fused, self.truth, self.track, self.latency_ms)
            errors = {"per observation": error_summary(per_obs["error_m"]),
                      "fused objects": error_summary(per_obj["error_m"])}
        spread = spread_table(obs)
        return {"pngs": analysis_pngs(obs, fused, self.truth, self.track, self.latency_ms), "errors": errors,
                "spread": spread, "spread_summary": spread_summary(spread)}

    def estimate_latency(self):
        """The GNSS latency estimated from the stored clicks (`geoloc.analysis.session_latency`); kept for
        `latency_status` (whether the drive can tell it)."""
        from geoloc.analysis import session_latency

        with self.lock:
            obs = self.session.observations_frame()
        est = session_latency(self.rig, self.track, obs)
        self._latency_estimate = est
        self._notify(None, "latency estimated", data=False)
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
