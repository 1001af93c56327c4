"""Proposals (assisted annotation): after a click one background worker finds the object's base in the other
frames (`geoloc.assist.propose`); they are kept per object, accepted as `tracked` observations in one action,
or rejected one by one."""


from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np
import pandas as pd

from geoloc import status as st
from geoloc.errors import InputError
from geoloc.locate import locate_arrays
from geoloc.session import (
    StoreError,
)
from geoloc.workflow.records import (
    Outcome,
    estimate_record,
)
from geoloc.workflow.view import live_object

log = logging.getLogger(__name__)


class ProposalCommands:
    """`SessionWorkflow`'s proposals (a mixin: the state is `SessionWorkflow`'s)."""

    def propose(self, object_id: int, analyst: str = "") -> None:
        """Find `object_id`'s base in the other frames (`geoloc.assist.propose`) in the background: one worker; a
        newer request for the same object cancels the run in flight. When done, the proposals are kept (see
        `proposals_of`), the listeners hear of it, and with `auto_accept` they are accepted for `analyst`."""
        self._proposer.queue(int(object_id), analyst)

    def _propose_now(self, object_id: int, analyst: str, cancel: Callable[[], bool]) -> None:
        """The worker's run for one object: from its clicks (not its tracked observations) and its fused estimate."""
        from geoloc.assist import PROPOSED, Estimate, proposal_summary, propose

        with self.lock:
            if live_object(self.session.objects, object_id) is None:
                return
            clicks = [b for b in self.session.observations_of(object_id)
                      if b.source == "clicked" and b.status == "ok" and b.camera in self.cameras]
            f = self.fused.get(object_id)
        if not clicks:
            return
        obs = pd.DataFrame({"camera": [b.camera for b in clicks], "frame": [b.frame for b in clicks],
                            "t_us": [b.t_us for b in clicks], "u": [b.u for b in clicks], "v": [b.v for b in clicks]})
        est = None
        if f is not None and np.isfinite(f.lat) and np.isfinite(f.lon):
            dz = f.height_above_road_m if f.method == "3d" and np.isfinite(f.height_above_road_m) else 0.0
            est = Estimate(f.lat, f.lon, *f.cov, z_ground_m=float(dz))
        df = propose(self.recording, obs, est, latency_ms=self.latency_ms, mode=self.mode, cancel=cancel,
                     object_id=object_id)
        if cancel():
            return  # a newer request for this object is queued: its run replaces this one
        summary = proposal_summary(df)
        df = df[df["status"] == PROPOSED][["camera", "frame", "t_us", "u", "v", "score"]].reset_index(drop=True)
        with self.lock:
            self._proposals[object_id] = df
            self._runs += 1
            self._proposal_runs[object_id] = {**summary, "run": self._runs, "analyst": analyst,
                                              "clicks": [(b.camera, b.frame, b.range_m) for b in clicks]}
        n = len(self.proposals_of(object_id))
        self._notify(None, Outcome("proposals_found", {"object_id": object_id, "n": n}), data=False)
        if self.auto_accept and n and analyst:
            try:
                self.accept_proposals(analyst, object_id)
            except (InputError, StoreError) as exc:
                log.warning("accepting the proposals of #%s failed: %s", object_id, exc)

    def proposals_of(self, object_id: int | None) -> pd.DataFrame:
        """The kept proposals of `object_id`: `camera, frame, t_us, u, v, score`, without the frames that already
        have a live observation of it and those rejected (empty when there are none)."""
        cols = ["camera", "frame", "t_us", "u", "v", "score"]
        with self.lock:
            df = self._proposals.get(int(object_id)) if object_id is not None else None
            if df is None or not len(df):
                return pd.DataFrame(columns=cols)
            taken = {(b.camera, b.frame) for b in self.session.observations_of(int(object_id))}
            taken |= self._rejected.get(int(object_id), set())
        keep = [(c, int(fr)) not in taken for c, fr in zip(df["camera"], df["frame"], strict=True)]
        return df[keep].reset_index(drop=True)

    def proposal_outcome(self, object_id: int | None) -> dict | None:
        """What the last proposals run of `object_id` found (`geoloc.assist.proposal_summary`, plus `run`, a number
        that grows with every run, `analyst`, whose click started it, and `clicks`, the (camera, frame, range_m) of
        the clicks it started from); None before its first run ends."""
        with self.lock:
            return None if object_id is None else self._proposal_runs.get(int(object_id))

    @property
    def proposal_runs(self) -> int:
        """How many proposals runs have ended so far (the `run` number of the latest)."""
        return self._runs

    def suggest_frames(self, object_id: int, ranges_m=None) -> pd.DataFrame:
        """Frames in which to click `object_id` again, from its own estimate (`geoloc.worklist.suggest_frames`; its
        3D point where it has one), leaving out the frames it has an observation in. Empty without an estimate."""
        from geoloc.worklist import SUGGEST_COLUMNS, SUGGEST_RANGES_M, suggest_frames

        with self.lock:
            f = self.fused.get(int(object_id))
            taken = [(b.camera, b.frame) for b in self.session.observations_of(int(object_id))]
        if f is None or not (np.isfinite(f.lat) and np.isfinite(f.lon)):
            return pd.DataFrame(columns=SUGGEST_COLUMNS)
        dz = f.height_above_road_m if f.method == "3d" and np.isfinite(f.height_above_road_m) else 0.0
        ranges = tuple(ranges_m or SUGGEST_RANGES_M)
        key = (int(object_id), f.lat, f.lon, float(dz), self.latency_ms, ranges, tuple(sorted(taken)))
        with self.lock:
            hit = self._suggested.get(key)
        if hit is not None:
            return hit
        out = suggest_frames(self.rig, self.track, self.cameras, f.lat, f.lon, self.latency_ms, float(dz), ranges,
                             exclude=taken)
        with self.lock:  # a tab's panel asks on every redraw: computed once per estimate
            self._suggested[key] = out
            while len(self._suggested) > 64:
                self._suggested.pop(next(iter(self._suggested)))
        return out

    def wait_proposals(self, timeout_s: float = 60.0) -> bool:
        """Block until no proposal run is queued or running (tests, scripts); False on time-out."""
        return self._proposer.wait_idle(timeout_s)

    def accept_proposals(self, analyst: str, object_id: int, frames=None) -> Outcome:
        """Store the kept proposals of `object_id` (`frames`: None for all, else (camera, frame) pairs) as
        observations with `source = "tracked"` and their score, each located like a click, in ONE action (one undo
        takes them back; its `Change` is the outcome's `change`); a proposal whose pixel does not locate is left
        out: `proposals.accepted`. Raises InputError when none is left."""
        self._need_analyst(analyst)
        df = self.proposals_of(object_id)
        if frames is not None:
            want = {(str(c), int(fr)) for c, fr in frames}
            df = df[[(c, int(fr)) in want for c, fr in zip(df["camera"], df["frame"], strict=True)]]
        if not len(df):
            raise InputError(f"#{object_id} has no proposals to accept here")
        loc = locate_arrays(self.rig, self.track, df["camera"].astype(str).to_numpy(), df["t_us"].to_numpy(np.int64),
                            df[["u", "v"]].to_numpy(float), self.mode, self.latency_ms)
        rows = [{"camera": str(c), "frame": int(fr), "t_us": int(t), "u": float(u), "v": float(v),
                 "estimate": estimate_record(loc, k), "source": "tracked", "score": float(sc)}
                for k, (c, fr, t, u, v, sc) in enumerate(df[["camera", "frame", "t_us", "u", "v", "score"]]
                                                         .itertuples(index=False, name=None))
                if int(loc.status[k]) == st.OK]
        if not rows:
            raise InputError(f"none of #{object_id}'s proposals here locates on the ground")
        with self.writing():
            ch = self.session.add_observations(analyst, object_id, rows)
            self._reopen_changed(ch, analyst)
            self.refresh_fused(ch.objects)
        f = self.fused.get(int(object_id))
        self._notify(ch, Outcome("proposals_taken", {"analyst": analyst, "object_id": object_id, "n": len(rows)}))
        return Outcome("proposals.accepted", {"object_id": object_id, "accepted": len(rows),
                                              "n_obs": f.n_obs if f else 0,
                                              "sigma_m": f.sigma_m if f else float("nan")}, ch)

    def reject_proposal(self, object_id: int, camera: str, frame: int, analyst: str = "") -> int:
        """Drop the proposal of `object_id` at (camera, frame) (it does not come back in later runs); nothing is
        stored but the audit log's note of it when `analyst` is given. Returns how many were dropped (0 or 1)."""
        key = (str(camera), int(frame))
        here = self.proposals_of(object_id)
        n = int(((here["camera"] == key[0]) & (here["frame"] == key[1])).sum()) if len(here) else 0
        if not n:
            return 0
        with self.lock:
            self._rejected.setdefault(int(object_id), set()).add(key)
        if analyst:
            self.log_export(analyst, "proposal.reject", {"object_id": int(object_id), "camera": key[0],
                                                         "frame": key[1]})
        self._notify(None, Outcome("proposal_rejected", {"object_id": object_id}), data=False)
        return n

    def set_auto_accept(self, analyst: str, on: bool) -> Outcome:
        """The option that accepts proposals as soon as they are found (for everyone; in the audit log):
        `auto_accept.set`, or `auto_accept.unchanged` when it was so already."""
        self._need_analyst(analyst)
        on = bool(on)
        if on == self.auto_accept:
            return Outcome("auto_accept.unchanged", {"on": on})
        self.auto_accept = on
        with self.lock:
            self.session.log_settings(analyst, {"auto_accept": not on}, {"auto_accept": on})
        self._notify(None, Outcome("auto_accept_changed", {"analyst": analyst, "on": on}), data=False)
        return Outcome("auto_accept.set", {"on": on})
