"""The session workflow: one place for every rule of an annotation session, used by the app and by the CLI.

    flow = open_workflow("sessions/demo")            # or SessionWorkflow(session_dir, recording, session, settings)
    r = flow.add_click("Ada", "C3_tricam120", frame=120, u=812.4, v=655.0)  # locate, store, fuse (or refuse)
    flow.update_object("Ada", r.change.object_id, sign_code="362")
    flow.review_object("Rita", r.change.object_id, "confirm")
    flow.write_report(out_dir, analyst="Rita")       # the NVDB correction report, exactly as the app's download

No UI here. The app (`annotator/`) keeps each browser tab's camera, frame and selection and turns widget events into
these calls; the CLI (`geoloc report --session`, `geoloc export-estimates --session`) opens the same workflow. What
lives here, in data-path order:

1. settings: `mode` (`geoloc.vocab.MODES`) and GNSS `latency_ms`, stored in session.json; changing them recomputes
   every stored click's estimate from its stored pixel (`recompute`, keyed by `estimates_key`);
2. a click -> `geoloc.locate.locate_arrays` -> refused with a reason code (`REFUSALS`) or stored as an observation with
   its estimate record (`estimate_record`) -> the object's fused position (`geoloc.locate.fuse`) -> compared with the
   nearest CPOS truth of its kind (`geoloc.evaluate.nearest_truth`);
3. edits, deletes, undo/redo, review actions and comments, each committed by `geoloc.session.Session` before the
   call returns; a confirmed object whose observations or fields change goes back to "needs review";
4. NVDB: the recording's cache loaded once and joined once (`geoloc.matching.sign_points`), matched with the
   estimates (`nvdb_matches`), the seen-mask of the drive (`seen_mask`);
5. proposals (assisted annotation): after a click, a background worker (`propose`) finds the object's base in the other
   frames (`geoloc.assist.propose`); `proposals_of` keeps them per object, `accept_proposals` stores them as
   `tracked` observations in one action (one undo), `reject_proposal` drops one, `auto_accept` accepts as they come;
6. outputs: `estimates_frame` (the fused table every export starts from) and `write_report` (the one NVDB report
   pipeline, `nvdb_report`).

Thread-safe: every change holds `lock`; listeners (`listeners`, called as fn(change, notice)) hear of every change.
No sentences here: a refused click says why as a code (`REFUSALS`), every other command returns an `Outcome` (a code
of `OUTCOMES` and its values), and the listeners hear `Outcome`s too; the app (`annotator.text`) and the CLI phrase
them.

The modules, one concept each (`SessionWorkflow` is assembled from their mixins):

- `records`: `ClickResult`, `Outcome`, `Fused`, `estimate_record`, `REFUSALS`, `OUTCOMES`, the column lists;
- `fusion`: `locate_observations`, `estimates_key`, `fuse_objects`, `session_estimates` (recompute and fusion);
- `recording_data`: `load_truth`, `load_nvdb` / `NvdbData`, `capture_date`, `seen_mask`;
- `matching`: the NVDB matches of the estimates (the one place the NVDB offset is joined), the worklist, marks;
- `reporting`: `nvdb_report` (the one report pipeline), `SessionWorkflow.write_report`;
- `commands`: the write commands (click, edit, delete, undo, review, comment);
- `proposals`: proposals (assisted annotation);
- `workers`: the background threads (3D refiner, GIS publisher, proposals);
- `gis`: publishing the NVDB matches to a shared PostGIS store;
- `queries`: the read side;
- `calibration`: the drive's calibration in the session (fit in the background, apply, revert, their undo), over
  `geoloc.session_calibration`;
- `session_workflow`: `SessionWorkflow` (state, settings, lock, notifications, frames) and `open_workflow`.
"""

from geoloc.workflow.fusion import estimates_key, fuse_objects, locate_observations, session_estimates
from geoloc.workflow.recording_data import NvdbData, capture_date, load_nvdb, load_truth, seen_mask
from geoloc.workflow.records import (
    DEFAULT_FUSE_METHOD,
    ESTIMATE_REPORT_COLUMNS,
    FUSED_COLUMNS,
    NO_ANALYST,
    OUTCOMES,
    PLOT_FILES,
    REFUSALS,
    UNREADABLE_FRAME,
    ClickResult,
    Fused,
    Outcome,
    estimate_record,
)
from geoloc.workflow.reporting import nvdb_report, signs_only
from geoloc.workflow.session_workflow import DEFAULT_MODE, SessionWorkflow, new_session_settings, open_workflow
from geoloc.workflow.view import ESTIMATE_COLUMNS, SessionView, build_view, live_object
from geoloc.workflow.workers import _Proposer, _Publisher, _Refiner, _Worker

__all__ = [
    "DEFAULT_FUSE_METHOD", "DEFAULT_MODE", "ESTIMATE_COLUMNS", "ESTIMATE_REPORT_COLUMNS", "FUSED_COLUMNS",
    "NO_ANALYST", "OUTCOMES", "PLOT_FILES", "REFUSALS", "UNREADABLE_FRAME", "ClickResult", "Fused", "NvdbData",
    "Outcome", "SessionView",
    "SessionWorkflow", "build_view", "capture_date", "estimate_record", "estimates_key", "fuse_objects",
    "live_object", "load_nvdb", "load_truth", "locate_observations", "new_session_settings", "nvdb_report",
    "open_workflow", "seen_mask", "session_estimates", "signs_only",
    "_Proposer", "_Publisher", "_Refiner", "_Worker",
]
