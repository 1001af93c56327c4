"""Read models of a session for the app, the CLI and the exports."""


from __future__ import annotations

import numpy as np
import pandas as pd

from geoloc.workflow.fusion import session_estimates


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

    def object_rows(self) -> list[dict]:
        """One dict per live object, newest first: id, kind, code, note, n_obs, sigma, error vs truth, by."""
        out = []
        for o in sorted(self.session.live_objects(), key=lambda o: -o.id):
            f = self.fused.get(o.id)
            out.append({"id": o.id, "kind": o.kind, "code": o.sign_code, "note": o.note,
                        "n_obs": f.n_obs if f else 0, "sigma_m": f.sigma_m if f else float("nan"),
                        "error_m": f.error_m if f else float("nan"), "truth_id": f.truth_id if f else "",
                        "by": o.created_by, "review": o.review_status, "disagrees": bool(f and f.disagrees)})
        return out

    def fused_frame(self) -> pd.DataFrame:
        """`object_id, error_m, truth_id` of every fused object (what the error analysis needs of them)."""
        with self.lock:
            fused = list(self.fused.values())
        return pd.DataFrame({"object_id": [f.object_id for f in fused], "error_m": [f.error_m for f in fused],
                             "truth_id": [f.truth_id for f in fused]}, columns=["object_id", "error_m", "truth_id"])

    def analysis_pngs(self) -> dict[str, bytes]:
        """The error-analysis PNGs of the session as it is now (also what the report carries)."""
        from geoloc.analysis import analysis_pngs

        with self.lock:
            obs = self.session.observations_frame()
        return analysis_pngs(obs, self.fused_frame(), self.truth, self.track, self.latency_ms)

    def error_analysis(self) -> dict:
        """The session's error analysis as it is now: `pngs` (as `analysis_pngs`), `errors` ({"per observation":
        summary, "fused objects": summary} of `geoloc.analysis.error_summary`, None without truth) and `spread`
        (`geoloc.analysis.spread_table`: objects observed twice or more)."""
        from geoloc.analysis import analysis_pngs, error_summary, error_tables, spread_table

        with self.lock:
            obs = self.session.observations_frame()
        fused = self.fused_frame()
        errors = None
        if self.truth is not None:
            per_obs, per_obj = error_tables(obs, fused, self.truth, self.track, self.latency_ms)
            errors = {"per observation": error_summary(per_obs["error_m"]),
                      "fused objects": error_summary(per_obj["error_m"])}
        return {"pngs": analysis_pngs(obs, fused, self.truth, self.track, self.latency_ms), "errors": errors,
                "spread": spread_table(obs)}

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
        """One row per live object with a fused position, in memory (the map's estimates): object fields, fused
        position and 1-sigma, review status, error against truth."""
        cols = ["object_id", "kind", "sign_code", "lat", "lon", "e_utm33", "n_utm33", "sigma_m", "n_obs",
                "review_status", "error_m", "truth_id", "note", "analyst", "reviewed_by", "method",
                "height_above_road_m", "nvdb_link"]
        with self.lock:
            fused = list(self.fused.values())
            objs = {o.id: o for o in self.session.live_objects()}
        rows = []
        for f in fused:
            o = objs.get(f.object_id)
            if o is None or not (np.isfinite(f.lat) and np.isfinite(f.lon)):
                continue
            rows.append({"object_id": o.id, "kind": o.kind, "sign_code": o.sign_code, "lat": f.lat, "lon": f.lon,
                         "e_utm33": f.e_utm33, "n_utm33": f.n_utm33, "sigma_m": f.sigma_m, "n_obs": f.n_obs,
                         "review_status": o.review_status, "error_m": f.error_m, "truth_id": f.truth_id,
                         "note": o.note, "analyst": o.created_by, "reviewed_by": o.reviewed_by,
                         "method": f.method, "height_above_road_m": f.height_above_road_m, "nvdb_link": o.nvdb_id})
        df = pd.DataFrame(rows, columns=cols)
        return df.sort_values("object_id", kind="stable").reset_index(drop=True)

    def state_key(self) -> tuple:
        """Changes whenever anything the estimates, the matches or the map show may have changed."""
        return (self.data_version, self.session.version, self.mode, self.latency_ms)

    def estimates_frame(self) -> pd.DataFrame:
        """`session_estimates` of the committed store, with `error_m`, `truth_id` and `nvdb_offset_m`: what every
        export of the estimates starts from."""
        df = session_estimates(self.session.location, **self.fusion)
        with self.lock:
            fused = dict(self.fused)
        df["error_m"] = [fused[o].error_m if o in fused else np.nan for o in df["object_id"]]
        df["truth_id"] = [fused[o].truth_id if o in fused else "" for o in df["object_id"]]
        offsets = self.nvdb_offsets()
        df["nvdb_offset_m"] = [offsets.get(int(o), np.nan) for o in df["object_id"]]
        return df
