"""The one NVDB report pipeline (`nvdb_report`): the app's download and `geoloc report` both end here."""


from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from geoloc.errors import InputError
from geoloc.vocab import (
    MATCH_RADIUS_M,
    MATCH_THRESHOLD_M,
)
from geoloc.workflow.recording_data import NvdbData, capture_date
from geoloc.workflow.records import PLOT_FILES


def signs_only(estimates: pd.DataFrame, progress: Callable[[str], None] | None = None) -> pd.DataFrame:
    """The rows of kind `sign` (a table without `kind` is all signs): only signs are matched with NVDB."""
    if "kind" not in estimates.columns:
        return estimates
    kinds = estimates["kind"].astype(str).str.strip().str.lower()
    n_other = int((kinds != "sign").sum())
    if n_other and progress:
        progress(f"report: {n_other} objects that are not signs (e.g. control markers) left out of matching")
    return estimates[kinds == "sign"]


def nvdb_report(estimates: pd.DataFrame, nvdb: NvdbData, out_dir, session_name: str, analyst: str, *,
                seen: np.ndarray | None = None, capture_date: str | None = None, include_unreviewed: bool = False,
                skriv: bool = False, radius_m: float = MATCH_RADIUS_M, threshold_m: float = MATCH_THRESHOLD_M,
                plots: dict[str, bytes] | None = None, progress: Callable[[str], None] | None = None,
                marks: dict[str, str] | None = None, calibration=None) -> dict:
    """THE report pipeline (the app's download and `geoloc report` both end here): signs only, matched with the
    NVDB sign points (`nvdb.points`, joined once when the cache was read), written by `geoloc.report.write_report`
    into `out_dir`, plus the error plots `plots` ({file name: PNG bytes}); `marks`: the NVDB worklist's marks
    (`SessionView.nvdb_marks`); `calibration`: the `Calibration` (or its label) the estimates assume, for
    README.txt (None: the estimates' `calibration` column).
    Returns the summary (`plots` lists the plot files written)."""
    from geoloc.io import atomic_write_bytes
    from geoloc.report import write_report

    if not nvdb.available:
        raise InputError(nvdb.problem or "no NVDB cache", "NVDB")
    summary = write_report(signs_only(estimates, progress), nvdb.signs, out_dir, session_name, analyst,
                           points=nvdb.points,
                           include_unreviewed=include_unreviewed, seen_mask=seen, skriv=skriv,
                           capture_date=capture_date, radius_m=radius_m, threshold_m=threshold_m,
                           read_time=(nvdb.query or {}).get("fetched_at"), nvdb_marks=marks,
                           calibration=calibration if calibration is None or isinstance(calibration, str)
                           else calibration.label())
    written = []
    for name in PLOT_FILES:
        if plots and name in plots:
            atomic_write_bytes(Path(out_dir) / name, plots[name])
            written.append(name)
    summary["plots"] = written
    return summary



class ReportCommands:
    """`SessionWorkflow`'s report (a mixin: the state is `SessionWorkflow`'s)."""

    def write_report(self, out_dir, analyst: str, session_name: str | None = None, *,
                     capture_date_iso: str | None = None, include_unreviewed: bool = False, skriv: bool = False,
                     radius_m: float = MATCH_RADIUS_M, threshold_m: float = MATCH_THRESHOLD_M,
                     progress: Callable[[str], None] | None = None) -> dict:
        """The NVDB correction report of the committed session into `out_dir` (`nvdb_report`): the capture date
        from the track unless given, the camera view checked along the drive, the error plots when there is truth,
        and an `export.report` entry in the audit log."""
        from geoloc.analysis import view_pngs

        self._need_analyst(analyst)
        seen = self.seen_mask()
        if progress and seen is not None:
            progress(f"report: {int(seen.sum())} of {len(seen)} NVDB objects were in a camera's view")
        estimates = self.report_estimates()  # waits for the 3D steps: `view()` below is of the same state
        view = self.view()
        summary = nvdb_report(estimates, self.nvdb_data, out_dir,
                              session_name or self.session_name, analyst, seen=seen, progress=progress,
                              capture_date=capture_date_iso or capture_date(self.track),
                              include_unreviewed=include_unreviewed, skriv=skriv, radius_m=radius_m,
                              threshold_m=threshold_m,
                              plots=view_pngs(view, self.truth, self.track) if self.truth is not None else None,
                              marks=dict(view.nvdb_marks))
        self.log_export(analyst, "export.report", {
            k: summary.get(k) for k in ("matched", "to_correct", "corrections_written", "missing_in_nvdb",
                                        "not_seen", "plots")})
        return summary
