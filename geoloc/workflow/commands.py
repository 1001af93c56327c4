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
    ACTION_LABELS,
    KINDS,
    STATUS_LABELS,
)
from geoloc.workflow.records import (
    NO_ANALYST,
    UNREADABLE_FRAME,
    ClickResult,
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
        self._notify(change, f"{analyst} clicked #{change.object_id}")
        self.propose(change.object_id, analyst)  # in the background: the click's answer does not wait for it
        return ClickResult(True, "", change, u, v, seconds, float(est["range_m"]), float(loc.sigma_m[0]),
                           fields is not None, f.n_obs if f else 0, f.sigma_m if f else float("nan"))

    def pixel_info(self, camera: str, frame: int, u: float, v: float) -> dict:
        """What is under DriveWorks pixel (u, v) of `camera`'s frame `frame`, stored nowhere: the horizontal ground
        distance from the camera (`range_m`, what a click's label shows), from the GNSS antenna (`distance_m`, what
        the estimates CSV's `distance_m` holds in precise mode: the lever arm apart) and the 1-sigma uncertainty
        (`sigma_m`; NaN where the pixel meets no ground), `status` (a `geoloc.status` code) and `text`, one line for
        the analyst."""
        out = {"u": float(u), "v": float(v), "range_m": float("nan"), "distance_m": float("nan"),
               "sigma_m": float("nan")}
        if not self.rig.camera(camera).model.in_image(np.array([u, v], float)):
            return {**out, "status": st.OUTSIDE_IMAGE, "text": f"({u:.1f}, {v:.1f}) px: outside the image"}
        loc = locate_arrays(self.rig, self.track, camera, np.array([self.frame_t_us(camera, frame)]),
                            np.array([[u, v]]), self.mode, self.latency_ms)
        code = int(loc.status[0])
        if code != st.OK:
            return {**out, "status": code, "text": f"({u:.1f}, {v:.1f}) px: {st.NAMES[code].replace('_', ' ')}"}
        r, d, s = float(loc.range_m[0]), float(loc.distance_m[0]), float(loc.sigma_m[0])
        return {**out, "status": code, "range_m": r, "distance_m": d, "sigma_m": s,
                "text": f"({u:.1f}, {v:.1f}) px: ground {r:.1f} m from the camera, ±{s:.2f} m"}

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
        self._after(ch, f"{analyst} edited #{object_id}")
        return ch

    def remove_observation(self, analyst: str, observation_id: int) -> Change:
        self._need_analyst(analyst)
        with self.writing():
            ch = self.session.delete_observation(analyst, observation_id)
        self._after(ch, f"{analyst} deleted an observation")
        return ch

    def remove_object(self, analyst: str, object_id: int) -> Change:
        self._need_analyst(analyst)
        with self.writing():
            ch = self.session.delete_object(analyst, object_id)
        self._after(ch, f"{analyst} deleted #{object_id}")
        return ch

    def undo_last(self, analyst: str, redo: bool = False, force: bool = False) -> Change:
        """Undo (or redo) the analyst's last change; raises `geoloc.session.UndoError` when there is none, and
        `geoloc.session.ReviewedUndo` when it would change a confirmed or rejected object (unless `force`: the
        app asks the analyst first)."""
        self._need_analyst(analyst)
        with self.writing():
            ch = (self.session.redo(analyst, force=force) if redo
                  else self.session.undo(analyst, force=force))
        self._after(ch, f"{analyst} {'redid' if redo else 'undid'} a change")
        return ch


    def review_object(self, analyst: str, object_id: int, action: str, reason: str = "", comment: str = "") -> str:
        """A review action (`geoloc.review`: submit, confirm, reject, send_back, reopen) on an object, saved."""
        self._need_analyst(analyst)
        with self.writing():
            ch = self.session.review(analyst, object_id, action, reason=reason, comment=comment)
            self.refresh_fused(ch.objects)
        self._notify(ch, f"{analyst}: {action} #{object_id}")
        o = self.session.objects[int(object_id)]
        return f"Saved: #{object_id} {ACTION_LABELS[action]} → {STATUS_LABELS[o.review_status]}."

    def add_comment(self, analyst: str, object_id: int, text: str) -> str:
        self._need_analyst(analyst)
        with self.writing():
            ch = self.session.add_comment(analyst, object_id, text)
        self._notify(ch, f"{analyst} commented on #{object_id}")
        return f"Saved: comment on #{object_id}."
