"""The app's view of the session workflow: `geoloc.workflow.SessionWorkflow` plus what only a browser tab needs.

Every rule (locating, storing, fusing, review, NVDB, reports) is in `geoloc.workflow`. This adds the tab's side:
each method below takes the tab's `ClientState` (its analyst, camera, frame and selection), calls the workflow and
turns the result into the message the tab shows; and the frames' JPEG bytes, test-decoded before they go to a
browser.
"""

from __future__ import annotations

import threading
from collections import defaultdict, deque

import numpy as np
import pandas as pd

from annotator.state import ClientState
from annotator.text import outcome_text, plain
from geoloc.assist import MAX_RANGE_M
from geoloc.errors import InputError
from geoloc.session import ReviewedUndo, UndoError
from geoloc.workflow import UNREADABLE_FRAME, ClickResult, SessionWorkflow


class Stats:
    """Server-side timings (seconds) per operation, for the benchmark and the log."""

    def __init__(self, keep: int = 5000):
        self._d: dict[str, deque] = defaultdict(lambda: deque(maxlen=keep))
        self._lock = threading.Lock()

    def add(self, name: str, seconds: float) -> None:
        with self._lock:
            self._d[name].append(seconds)

    def values(self, name: str) -> np.ndarray:
        with self._lock:
            return np.array(self._d.get(name, ()), dtype=float)

    def clear(self) -> None:
        with self._lock:
            self._d.clear()


class Workspace:
    """A browser tab's adapter onto the session: holds the workflow (`flow`, a `geoloc.workflow.SessionWorkflow`
    shared by every tab) and does two jobs, turning a tab's state into workflow calls and delivering frames."""

    def __init__(self, flow: SessionWorkflow):
        self.flow = flow
        self.stats = Stats()
        self._decodable: set[tuple[str, int]] = set()
        self._warm_up()

    def close(self) -> None:
        self.flow.close()

    def _warm_up(self) -> None:
        """The first click pays for imports, caches and car-mask decoding (~0.4 s): pay it at start-up instead."""
        for name in self.flow.cameras:
            cam = self.flow.rig.camera(name)
            cam.car_mask()
            self._warm_click(name, cam.model.width / 2, cam.model.height * 0.75)

    def _warm_click(self, camera: str, u: float, v: float) -> None:
        from geoloc.locate import fuse, locate_arrays
        from geoloc.project import world_to_pixel

        t = np.array([int(self.flow.cameras[camera].t_us[0])])
        f = self.flow
        loc = locate_arrays(f.rig, f.track, camera, t, np.array([[u, v]]), f.mode, f.latency_ms)
        world_to_pixel(f.rig, f.track, camera, int(t[0]), loc.lat, loc.lon, 0.0, f.latency_ms)
        fuse(_two_fake_observations())

    # -- frames ----------------------------------------------------------------------------------------------
    def frame_jpeg(self, camera: str, frame: int) -> bytes | None:
        """The stored JPEG bytes of a frame, or None when it cannot be read. Each frame is test-decoded once (at
        1/8 size) before its bytes go to a browser; a frame that fails is decoded by its FrameSource, which
        marks it unreadable with the reason in `problems`."""
        from annotator.jpeg import decodable

        src = self.flow.cameras[camera]
        data = src.jpeg_bytes(frame)
        if data is None:
            return None
        key = (camera, int(frame))
        if key not in self._decodable:
            if not decodable(data):
                src.image(frame)  # marks it unreadable, with the reason
                return None
            self._decodable.add(key)
        return data

    def frame_problem(self, camera: str, frame: int) -> str:
        src = self.flow.cameras[camera]
        for p in reversed(src.problems):
            if f"frame {frame}:" in p or f"row {frame + 2}:" in p:
                return p
        return "the file is missing or not a JPEG"

    # -- a tab's actions -------------------------------------------------------------------------------------
    def click(self, state: ClientState, u: float, v: float, where: tuple[str, int] | None = None) -> ClickResult:
        """A click at DriveWorks pixel (u, v) in the tab's current frame (or `where`, the (camera, frame) it was
        made on), on its selected object (or a new one)."""
        with state.lock:
            camera, frame = where if where is not None else (state.camera, state.frame)
            here = (camera, frame) == (state.camera, state.frame)
            target = state.selected
            new_object = {"kind": state.new_kind, "sign_code": state.new_code, "note": state.new_note}
            nvdb_id = state.worklist_nvdb
        if here and not state.frame_readable and state.analyst:
            return ClickResult(False, UNREADABLE_FRAME)
        if nvdb_id is not None and target is None:  # on a worklist sign, nothing selected: the click is its base
            r = self.flow.worklist_click(state.analyst, nvdb_id, camera, frame, u, v)
        else:
            r = self.flow.add_click(state.analyst, camera, frame, u, v, target, new_object)
        if r.ok:
            with state.lock:
                # the next new object starts empty (a code carried over went unnoticed): this code is only offered
                if target is None:
                    state.last_code = state.new_code or state.last_code
                    state.new_code = state.new_note = ""
                state.selected = r.change.object_id
                state.selected_obs = r.change.observation_id
            self.stats.add("click_store", r.seconds)
        return r

    def edit_object(self, state: ClientState, target: int | None | str = "selected", **fields) -> str:
        """Edit object `target` (default: the selected one; None: what the next new object gets)."""
        fields = self.flow.check_object_fields(fields)
        with state.lock:
            if target == "selected":
                target = state.selected
            if target is None:
                for k, v in fields.items():
                    setattr(state, f"new_{'code' if k == 'sign_code' else k}", v)
                return "The next click starts a new object with these values."
        if self.flow.update_object(state.analyst, target, **fields) is None:
            return ""
        return f"Saved: #{target} " + ", ".join(f"{k} = {plain(v, 40)!r}" for k, v in fields.items()) + "."

    def delete_observation(self, state: ClientState, observation_id: int | None = None) -> str:
        self.flow.check_analyst(state.analyst)
        oid = observation_id if observation_id is not None else state.selected_obs
        if oid is None:
            ids = self.flow.view().observations_of(state.selected)["id"]
            if not len(ids):
                raise InputError("no observation selected to delete")
            oid = int(ids[-1])
        self.flow.remove_observation(state.analyst, oid)
        with state.lock:
            state.selected_obs = None
        return f"Saved: observation {oid} deleted (undo brings it back)."

    def delete_object(self, state: ClientState) -> str:
        self.flow.check_analyst(state.analyst)
        if state.selected is None:
            raise InputError("no object selected")
        oid = state.selected
        self.flow.remove_object(state.analyst, oid)
        with state.lock:
            state.selected = None
            state.selected_obs = None
        return f"Saved: object #{oid} deleted (undo brings it back)."

    def undo(self, state: ClientState, redo: bool = False, force: bool = False) -> str:
        """Undo (redo) the analyst's last change. Raises `ReviewedUndo` (of the session store) when it would change a
        confirmed or rejected object (the tab asks; `force=True` does it, audited as `review.overridden`)."""
        try:
            ch = self.flow.undo_last(state.analyst, redo, force=force)
        except ReviewedUndo:
            raise
        except UndoError as exc:
            return f"{'Redo' if redo else 'Undo'}: {exc.problem}."
        with state.lock:
            if self.flow.live_object(state.selected) is None:
                state.selected = None
            state.selected_obs = None
        return f"Saved: {'redone' if redo else 'undone'}: {replay_text(ch)}."

    # -- the NVDB worklist (the plan and the rules in geoloc.worklist / geoloc.workflow) -------------------------
    def worklist_go(self, state: ClientState, nvdb_id: str | None = None) -> dict | None:
        """Put the tab on worklist sign `nvdb_id` (default: the next one to do after the tab's current time, in
        driving order): its row, and the tab's selection set to its linked object (or none: the next click starts
        the linked object). None when nothing is left to do."""
        from geoloc.worklist import next_item

        items = self.flow.worklist()
        if nvdb_id is None:
            with state.lock:
                after = self.flow.frame_t_us(state.camera, state.frame) if state.worklist_nvdb is not None else None
            k = next_item(items, after)
            if k is None:
                return None
            row = items.iloc[k].to_dict()
        else:
            row = self.flow.worklist_item(nvdb_id)
        if not pd.isna(row["object_id"]):  # found already: where its own estimate is seen best, not NVDB's
            row = {**row, **self.linked_view(int(row["object_id"]))}
        with state.lock:
            state.worklist_nvdb = str(row["nvdb_id"])
            state.selected = None if pd.isna(row["object_id"]) else int(row["object_id"])
            state.selected_obs = None
        return row

    def linked_view(self, object_id: int) -> dict:
        """{"camera", "frame", "range_m", "from_estimate": True, "others": [(frame, range_m), ...]} of the frame in
        which to click a worklist sign's linked object again, from its own estimate; {} when there is none."""
        sug = self.flow.suggest_frames(object_id)
        if not len(sug):
            return {}
        r = sug.iloc[0]
        return {"camera": str(r["camera"]), "frame": int(r["frame"]), "range_m": float(r["range_m"]),
                "from_estimate": True, "others": [(str(c), int(f), float(m)) for c, f, m in
                                                  zip(sug["camera"][1:], sug["frame"][1:], sug["range_m"][1:],
                                                      strict=True)]}

    def worklist_mark(self, state: ClientState, mark: str) -> str:
        """Mark the tab's worklist sign (`not_present` / `skipped`)."""
        if state.worklist_nvdb is None:
            raise InputError("no NVDB sign on the worklist yet: press G for the next one")
        self.flow.mark_nvdb(state.analyst, state.worklist_nvdb, mark)
        label = {"not_present": "not present", "skipped": "skipped"}[mark]
        return f"Saved: NVDB {state.worklist_nvdb} marked {label} (undo takes it back)."

    # -- proposals (the rules in geoloc.workflow) --------------------------------------------------------------
    def proposals_here(self, state: ClientState):
        """The selected object's kept proposals in the tab's current frame (camera, frame, t_us, u, v, score)."""
        with state.lock:
            sel, cam, frame = state.selected, state.camera, state.frame
        p = self.flow.proposals_of(sel)
        return p[(p["camera"] == cam) & (p["frame"] == frame)]

    def proposals_line(self, state: ClientState) -> str:
        """"12 proposed in frames 31-58" for the selected object ("" when it has none); with proposals in several
        cameras one such part per camera, the tab's camera first ("... of C3_tricam120; 9 proposed ... of C1...")."""
        p = self.flow.proposals_of(state.selected)
        if not len(p):
            return ""
        cams = p.groupby("camera", sort=False)
        if len(cams) == 1:
            return f"{len(p)} proposed in frames {int(p['frame'].min())}-{int(p['frame'].max())}"
        here = [state.camera] if state.camera in set(p["camera"]) else []
        order = here + sorted(set(p["camera"]) - set(here))
        return "; ".join(f"{len(g)} proposed in frames {int(g['frame'].min())}-{int(g['frame'].max())} of {c}"
                         for c in order for g in [p[p["camera"] == c]])

    def no_proposals_text(self, object_id: int | None) -> str:
        """Why the last proposals run of `object_id` found nothing, and where to click it instead (from its own
        estimate); "" when it found some or has not run."""
        from geoloc.assist import CLOSE_RANGE_M

        o = self.flow.proposal_outcome(object_id)
        if o is None or o["proposed"]:
            return ""
        if not o["examined"]:
            why = f"its estimate is in no other frame within {MAX_RANGE_M:g} m of the camera"
        else:
            parts = [f"{NO_PROPOSAL_WHY.get(k, k)} in {n}"
                     for k, n in sorted(o["rejected"].items(), key=lambda kv: -kv[1])]
            why = (f"in the {o['examined']} other frame{'s' if o['examined'] != 1 else ''} tried, "
                   + ", ".join(parts[:-1]) + (" and " if len(parts) > 1 else "") + parts[-1])
        near = min((r for _c, _f, r in o.get("clicks", []) if np.isfinite(r)), default=np.nan)
        close = (f" A base {near:.1f} m away, this close to the bonnet, is hard to follow." if near < CLOSE_RANGE_M
                 else "")
        sug = self.flow.suggest_frames(int(object_id))
        where = ""
        if len(sug):
            cams = set(sug["camera"])
            frames = [f"{int(r.frame)} ({r.range_m:.0f} m" + ("" if len(cams) == 1 else f", {r.camera}") + ")"
                      for r in sug.itertuples()]
            where = (" Click its base in frame " + ", ".join(frames[:-1]) + (" or " if len(frames) > 1 else "")
                     + frames[-1] + (f" of {next(iter(cams))}" if len(cams) == 1 else "")
                     + ": where your click's estimate is seen best.")
        return f"No proposals for #{int(object_id)}: {why}.{close}{where}"

    def accept_all(self, state: ClientState) -> str:
        if state.selected is None:
            raise InputError("select an object first: its proposals are accepted")
        return outcome_text(self.flow.accept_proposals(state.analyst, state.selected))

    def accept_here(self, state: ClientState) -> str:
        if state.selected is None:
            raise InputError("select an object first: its proposals are accepted")
        return outcome_text(self.flow.accept_proposals(state.analyst, state.selected,
                                                       frames=[(state.camera, state.frame)]))

    def reject_here(self, state: ClientState) -> str:
        self.flow.check_analyst(state.analyst)
        n = 0 if state.selected is None else self.flow.reject_proposal(state.selected, state.camera, state.frame,
                                                                  analyst=state.analyst)
        if not n:
            raise InputError("no proposal in this frame to reject")
        return f"Proposal of #{state.selected} in frame {state.frame} rejected (nothing was stored)."

    def auto_accept_to(self, state: ClientState, on: bool) -> str:
        return outcome_text(self.flow.set_auto_accept(state.analyst, on))

    def review(self, state: ClientState, object_id: int, action: str, reason: str = "", comment: str = "") -> str:
        return outcome_text(self.flow.review_object(state.analyst, object_id, action, reason, comment))

    def comment(self, state: ClientState, object_id: int, text: str) -> str:
        return outcome_text(self.flow.add_comment(state.analyst, object_id, text))

    def apply_settings(self, state: ClientState, mode: str, latency_ms: float,
                       latency_source: str = "analyst") -> str:
        return outcome_text(self.flow.apply_settings(state.analyst, mode, latency_ms, latency_source))


# why a frame got no proposal (`geoloc.assist.STATUSES`), as "... in 4 (frames)"
NO_PROPOSAL_WHY = {"lost": "the tracker lost the base", "fb_error": "it failed the forward-backward check",
                   "car_mask": "it was on the car's bonnet", "leaves_image": "it was at the image's edge",
                   "far_from_prediction": "it strayed from where the estimate puts it",
                   "out_of_range": f"it was beyond {MAX_RANGE_M:g} m"}


def replay_text(ch) -> str:
    """What an undo or redo took back (or did again), in the analyst's words, from its `Change`: "new object #3
    with 1 observation", "12 observations of #3", "the edit of #3", "the NVDB mark" (never audit names)."""
    n = dict(ch.replayed)
    ids = sorted(ch.objects)
    of = f"#{', #'.join(map(str, ids))}" if ids else "an object"

    def count(k: int, word: str) -> str:
        return f"{k} {word}{'s' if k != 1 else ''}"

    parts = []
    if n.get("object.create"):
        obs = n.get("observation.create", 0)
        parts.append(f"new object {of}" + (f" with {count(obs, 'observation')}" if obs else ""))
    elif n.get("observation.create"):
        parts.append(f"{count(n['observation.create'], 'observation')} of {of}")
    if n.get("object.update"):
        parts.append(f"the edit of {of}")
    if n.get("object.delete"):
        parts.append(f"the deletion of {of}")
    if n.get("observation.delete"):
        parts.append(f"the deletion of {count(n['observation.delete'], 'observation')} of {of}")
    if n.get("nvdb_mark.update"):
        parts.append("the NVDB mark")
    if n.get("calibration.apply") or n.get("calibration.revert"):
        parts.append("applying the calibration" if n.get("calibration.apply") else "reverting the calibration")
    kept = [f"#{oid} stays: it has {n} other observation(s)" for oid, n in ch.kept]
    return "; ".join([", ".join(parts) or "the change"] + kept)


def _two_fake_observations():
    import pandas as pd

    return pd.DataFrame({"object_id": [0, 0], "lat": [63.0, 63.0], "lon": [10.0, 10.0], "cov_ee": [1.0, 1.0],
                         "cov_en": [0.0, 0.0], "cov_nn": [1.0, 1.0], "status": ["ok", "ok"]})
