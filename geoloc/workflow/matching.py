"""The NVDB side of a session: its estimates matched with the NVDB sign points (the one join of the NVDB
offset onto estimates), the worklist of NVDB signs along the drive and its marks, the drive's seen-mask."""


from __future__ import annotations

import numpy as np
import pandas as pd

from geoloc.errors import InputError
from geoloc.session import (
    Change,
)
from geoloc.vocab import (
    MATCH_RADIUS_M,
    MATCH_THRESHOLD_M,
)
from geoloc.workflow.recording_data import seen_mask as _seen_mask
from geoloc.workflow.records import (
    ClickResult,
    Outcome,
)


class NvdbCommands:
    """`SessionWorkflow`'s NVDB queries and marks (a mixin: the state is `SessionWorkflow`'s)."""

    def nvdb_matches(self, estimates: pd.DataFrame | None = None) -> pd.DataFrame:
        """`geoloc.matching.match_estimates` of the signs not rejected against the NVDB sign points, with the
        report's radius and threshold: the `matched` and `missing_in_nvdb` rows (`outcome, object_id, offset_m`,
        ...). Without `estimates`: those of `view()` (computed once per view)."""
        if estimates is None:
            return self.view().matches
        return self._match(estimates)

    def _match(self, est: pd.DataFrame) -> pd.DataFrame:
        from geoloc.matching import match_estimates

        m = pd.DataFrame(columns=["outcome", "object_id", "offset_m"])
        if self.nvdb_data.available and len(est):
            use = est[(est["kind"] == "sign") & (est["review_status"] != "rejected")]
            if len(use):
                use = use[["object_id", "e_utm33", "n_utm33", "sigma_m", "n_obs", "sign_code", "nvdb_link"]]
                m = match_estimates(use, self.nvdb_data.points, radius_m=MATCH_RADIUS_M,
                                    threshold_m=MATCH_THRESHOLD_M)
                m = m[m["outcome"].isin(["matched", "missing_in_nvdb"])].reset_index(drop=True)
        return m

    def nvdb_offsets(self, matches: pd.DataFrame | None = None) -> dict[int, float]:
        """object_id -> metres to its matched NVDB sign (objects without a match are absent)."""
        if matches is None:
            e = self.view().estimates
            e = e[np.isfinite(e["nvdb_offset_m"].to_numpy(float))]
            return dict(zip(e["object_id"].astype(int), e["nvdb_offset_m"].astype(float), strict=True))
        m = matches[matches["outcome"] == "matched"]
        return {int(o): float(x) for o, x in zip(m["object_id"], m["offset_m"], strict=True)}

    def worklist(self) -> pd.DataFrame:
        """The NVDB sign points seen along the drive in driving order with the frame where each is best seen
        (`geoloc.worklist.plan_worklist`, computed once per latency setting), and each one's `status` and linked
        `object_id` in the state of `view()` (`geoloc.worklist.worklist_of`). Empty without NVDB data."""
        from geoloc.worklist import WORKLIST_COLUMNS, plan_worklist, worklist_of

        view = self.view()
        if not self.nvdb_data.available:
            return worklist_of(view, pd.DataFrame(columns=WORKLIST_COLUMNS))
        with self._seen_lock:
            lat_ms = view.latency_ms
            if self._worklist_plan is None or self._worklist_plan[0] != lat_ms:
                self._worklist_plan = (lat_ms, plan_worklist(self.rig, self.track, self.cameras,
                                                             self.nvdb_data.points, lat_ms))
            plan = self._worklist_plan[1]
        return worklist_of(view, plan)

    def worklist_position(self, nvdb_id: str) -> tuple[float, float, str] | None:
        """(lat, lon, code) of a worklist sign, for the overlay (None when it is not on the worklist)."""
        items = self.worklist()
        row = items[items["nvdb_id"] == str(nvdb_id)]
        if not len(row):
            return None
        r = row.iloc[0]
        return float(r["lat"]), float(r["lon"]), str(r["code"])

    def worklist_item(self, nvdb_id) -> dict:
        """One row of `worklist()` as a dict; InputError when the NVDB sign is not on it."""
        items = self.worklist()
        row = items[items["nvdb_id"] == str(nvdb_id).strip()]
        if not len(row):
            raise InputError(f"NVDB sign {nvdb_id} is not on this drive's worklist (never in a camera's view)",
                             where="nvdb_id")
        return row.iloc[0].to_dict()

    def worklist_click(self, analyst: str, nvdb_id, camera: str, frame: int, u: float, v: float) -> ClickResult:
        """A click on the real base of NVDB sign `nvdb_id`: an observation of the object linked to it, or of a new
        sign object linked to it whose sign code starts as NVDB's (the analyst corrects it if the sign differs)."""
        item = self.worklist_item(nvdb_id)
        oid = item["object_id"]
        if pd.notna(oid):
            return self.add_click(analyst, camera, frame, u, v, object_id=int(oid))
        return self.add_click(analyst, camera, frame, u, v, new_object={
            "kind": "sign", "sign_code": str(item["sign_codes"] or "")[:40], "nvdb_id": str(item["nvdb_id"])})

    def mark_nvdb(self, analyst: str, nvdb_id, mark: str, note: str = "") -> Change:
        """Mark NVDB sign `nvdb_id` `not_present` or `skipped` (or clear it with ''): undoable, in the audit log,
        and used by the report (`not_seen.csv`'s worklist_mark, status not_present in nvdb_review.csv)."""
        self._need_analyst(analyst)
        self.worklist_item(nvdb_id)
        with self.writing():
            ch = self.session.set_nvdb_mark(analyst, nvdb_id, mark, note)
        self._notify(ch, Outcome("nvdb_marked", {"analyst": analyst, "nvdb_id": str(nvdb_id), "mark": mark}))
        return ch

    # -- the NVDB report --------------------------------------------------------------------------------------
    def seen_mask(self) -> np.ndarray | None:
        """Which NVDB rows a camera had in view during the drive (computed once, thread-safe)."""
        with self._seen_lock:
            if self._seen is None and self.nvdb_data.available:
                self._seen = _seen_mask(self.rig, self.track, self.cameras, self.nvdb_data.signs)
            return self._seen
