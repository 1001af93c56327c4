"""The write commands of a session: a click (located, refused with a reason or stored and fused), edits, deletes,
undo/redo, review actions and comments. Each is committed by `geoloc.session.Session` before it returns."""


from __future__ import annotations

import time

import numpy as np

from geoloc import status as st
from geoloc.errors import InputError
from geoloc.locate import locate_arrays
from geoloc.session import (
    Change,
)
from geoloc.vocab import (
    KINDS,
)
from geoloc.workflow.records import (
    NO_ANALYST,
    UNREADABLE_FRAME,
    ClickResult,
    Outcome,
    estimate_record,
)
from geoloc.workflow.view import live_object


class WriteCommands:
    """`SessionWorkflow`'s write commands (a mixin: the state is `SessionWorkflow`'s)."""

    @staticmethod
    def _need_analyst(analyst: str) -> None:
        if not analyst:
            raise InputError("enter your name first")

    def add_click(self, analyst: str, camera: str, frame: int, u: float, v: float, object_id: int | None = None,
                  new_object: dict | None = None) -> ClickResult:
        """A click at DriveWorks pixel (u, v) of `camera`'s frame `frame`: located, then stored as an observation of
        `object_id` (a live object) or of a new object with the fields `new_object` (kind, sign_code, note), and
        fused; or refused with the reason, stored nowhere."""
        t0 = time.perf_counter()
        if not analyst:
            return ClickResult(False, NO_ANALYST)
        cam = self.rig.camera(camera)
        if frame in self.cameras[camera].unreadable:
            return ClickResult(False, UNREADABLE_FRAME)
        if not cam.model.in_image(np.array([u, v], float)):  # NaN is outside too
            return ClickResult(False, str(st.NAMES[st.OUTSIDE_IMAGE]), u=u, v=v)
        t_us = self.frame_t_us(camera, frame)
        loc = locate_arrays(self.rig, self.track, camera, np.array([t_us]), np.array([[u, v]]), self.mode,
                            self.latency_ms)
        code = int(loc.status[0])
        if code != st.OK:
            return ClickResult(False, str(st.NAMES[code]), u=u, v=v)
        est = estimate_record(loc)
        if live_object(self.session.objects, object_id) is None:
            object_id = None
        fields = None
        if object_id is None:
            fields = {"kind": "sign", "sign_code": "", "note": "", **(new_object or {})}
        with self.writing():
            change = self.session.add_observation(analyst, object_id, camera, frame, t_us, u, v, est, fields)
            if fields is None:
                self._reopen_changed(change, analyst)
            self.refresh_fused(change.objects)
        f = self.fused.get(change.object_id)
        seconds = time.perf_counter() - t0
        self._notify(change, Outcome("clicked", {"analyst": analyst, "object_id": change.object_id}))
        self.propose(change.object_id, analyst)  # in the background: the click's answer does not wait for it
        return ClickResult(True, "", change, u, v, seconds, float(est["range_m"]), float(loc.sigma_m[0]),
                           fields is not None, f.n_obs if f else 0, f.sigma_m if f else float("nan"))

    def pixel_info(self, camera: str, frame: int, u: float, v: float) -> Outcome:
        """What is under DriveWorks pixel (u, v) of `camera`'s frame `frame`, stored nowhere: `pixel.ground` with
        the horizontal ground distance from the camera (`range_m`, what a click's label shows), from the GNSS
        antenna (`distance_m`, what the estimates CSV's `distance_m` holds in precise mode: the lever arm apart) and
        the 1-sigma uncertainty (`sigma_m`), or `pixel.off_ground` with the `geoloc.status` name of why not."""
        out = {"u": float(u), "v": float(v), "range_m": float("nan"), "distance_m": float("nan"),
               "sigma_m": float("nan")}
        if not self.rig.camera(camera).model.in_image(np.array([u, v], float)):
            return Outcome("pixel.off_ground", {**out, "status": st.NAMES[st.OUTSIDE_IMAGE]})
        loc = locate_arrays(self.rig, self.track, camera, np.array([self.frame_t_us(camera, frame)]),
                            np.array([[u, v]]), self.mode, self.latency_ms)
        code = int(loc.status[0])
        if code != st.OK:
            return Outcome("pixel.off_ground", {**out, "status": st.NAMES[code]})
        return Outcome("pixel.ground", {**out, "status": st.NAMES[code], "range_m": float(loc.range_m[0]),
                                        "distance_m": float(loc.distance_m[0]), "sigma_m": float(loc.sigma_m[0])})

    @staticmethod
    def check_object_fields(fields: dict) -> dict:
        if "kind" in fields and fields["kind"] not in KINDS:
            raise InputError(f"kind must be one of {', '.join(KINDS)}")
        return {k: ("" if v is None else str(v)) for k, v in fields.items()}

    def update_object(self, analyst: str, object_id: int, **fields) -> Change | None:
        """Edit an object's kind / sign_code / note; None when nothing changed."""
        fields = self.check_object_fields(fields)
        self._need_analyst(analyst)
        with self.writing():
            ch = self.session.update_object(analyst, object_id, **fields)
        if not ch.audit_ids:
            return None
        self._after(ch, Outcome("edited", {"analyst": analyst, "object_id": object_id}))
        return ch

    def remove_observation(self, analyst: str, observation_id: int) -> Change:
        self._need_analyst(analyst)
        with self.writing():
            ch = self.session.delete_observation(analyst, observation_id)
        self._after(ch, Outcome("observation_deleted", {"analyst": analyst, "observation_id": observation_id}))
        return ch

    def remove_object(self, analyst: str, object_id: int) -> Change:
        self._need_analyst(analyst)
        with self.writing():
            ch = self.session.delete_object(analyst, object_id)
        self._after(ch, Outcome("object_deleted", {"analyst": analyst, "object_id": object_id}))
        return ch

    def undo_last(self, analyst: str, redo: bool = False, force: bool = False) -> Change:
        """Undo (or redo) the analyst's last change; raises `geoloc.session.UndoError` when there is none, and
        `geoloc.session.ReviewedUndo` when it would change a confirmed or rejected object (unless `force`: the
        app asks the analyst first)."""
        self._need_analyst(analyst)
        ch = self._replay_calibration(analyst, redo)  # the analyst's last change was of the calibration
        if ch is not None:
            return ch
        with self.writing():
            ch = (self.session.redo(analyst, force=force) if redo
                  else self.session.undo(analyst, force=force))
        self._after(ch, Outcome("replayed", {"analyst": analyst, "redo": bool(redo)}))
        return ch


    def review_object(self, analyst: str, object_id: int, action: str, reason: str = "",
                      comment: str = "") -> Outcome:
        """A review action (`geoloc.review`: submit, confirm, reject, send_back, reopen) on an object, saved:
        `review.saved` with the object's status after it."""
        self._need_analyst(analyst)
        with self.writing():
            ch = self.session.review(analyst, object_id, action, reason=reason, comment=comment)
            self.refresh_fused(ch.objects)
        self._notify(ch, Outcome("reviewed", {"analyst": analyst, "object_id": object_id, "action": action}))
        o = self.session.objects[int(object_id)]
        return Outcome("review.saved", {"object_id": object_id, "action": action, "status": o.review_status}, ch)

    def add_comment(self, analyst: str, object_id: int, text: str) -> Outcome:
        """A comment on an object, saved: `comment.saved`."""
        self._need_analyst(analyst)
        with self.writing():
            ch = self.session.add_comment(analyst, object_id, text)
        self._notify(ch, Outcome("commented", {"analyst": analyst, "object_id": object_id}))
        return Outcome("comment.saved", {"object_id": object_id}, ch)
