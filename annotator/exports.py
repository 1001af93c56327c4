"""Downloads from the browser, served over plain HTTP by the map server (`/download/<name>?client=ID`).

* `nvdb-report`: the NVDB correction report as a zip of `geoloc.report.write_report`'s folder (Datafangst GeoJSON,
  review CSV, missing / not-seen files, README) plus the error plots (`error_vs_distance.png`,
  `error_vs_speed.png`) when the drive has CPOS truth. The same matching and rules as `geoloc report --session`:
  signs only, `rejected` left out, only `confirmed` ones in the corrections, the camera view checked along the
  drive (`geoloc.project.seen_by_cameras`, computed once per run in the background).
* `estimates.geojson` / `estimates.csv`: the session's fused estimates (`geoloc.session.session_estimates`, read
  from the committed store) with `error_m` against CPOS truth and `nvdb_offset_m`, as RFC 7946 GeoJSON (WGS84) and
  CSV with WGS84 and UTM33 (EPSG:25833) columns (`geoloc.export`).
* `backup`: the full session backup zip (`geoloc.export.backup_zip_bytes`: SQLite backup API + manifest).

Each producer runs in a map-server thread; the analyst is the one of the tab whose link was clicked (`?client=`),
and every export is recorded in the session's audit log (`Session.log_event`). An `InputError` (no name yet, no
NVDB cache) reaches the browser as a 409 with its message.
"""

from __future__ import annotations

import datetime as _dt
import io
import tempfile
import threading
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd

from geoloc.errors import InputError

DOWNLOADS = [  # (name, label)
    ("nvdb-report", "NVDB correction report (zip)"),
    ("estimates.geojson", "Estimates, GeoJSON (WGS84)"),
    ("estimates.csv", "Estimates, CSV (WGS84 + UTM33)"),
    ("backup", "Full session backup (zip)"),
]
PLOT_FILES = ("error_vs_distance.png", "error_vs_speed.png")


def _stamp() -> str:
    return _dt.datetime.now(_dt.UTC).strftime("%Y%m%d-%H%M%S")


def zip_folder(folder: Path, arc_root: str) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                z.write(p, f"{arc_root}/{p.relative_to(folder).as_posix()}")
    return buf.getvalue()


class Exports:
    def __init__(self, ws, map_data, clients):
        self.ws = ws
        self.map_data = map_data
        self.clients = clients
        self._seen = None
        self._seen_lock = threading.Lock()
        if map_data is not None and map_data.nvdb_signs is not None:
            threading.Thread(target=self.seen_mask, name="nvdb-seen-mask", daemon=True).start()

    @property
    def session_name(self) -> str:
        return Path(self.ws.session_dir).resolve().name or "session"

    def register(self, server) -> None:
        producers = {"nvdb-report": self.report, "estimates.geojson": self.estimates_geojson,
                     "estimates.csv": self.estimates_csv, "backup": self.backup}
        for name, label in DOWNLOADS:
            server.register_download(name, producers[name], label=label, pass_client=True)

    # -- helpers ------------------------------------------------------------------------------------------
    def analyst(self, client_id, required: bool = True) -> str:
        cs = None
        if client_id is not None:
            try:
                cs = self.clients.get(int(client_id))
            except (TypeError, ValueError):
                cs = None
        name = (cs.state.analyst if cs is not None else "") or self.ws.default_analyst
        if required and not name:
            raise InputError("enter your name in the app first (it goes into the report)")
        return name

    def _log(self, analyst: str, what: str, detail: dict) -> None:
        log = getattr(self.ws.session, "log_event", None)
        if log is not None and analyst:
            with self.ws.lock:
                log(analyst, what, detail)

    def seen_mask(self) -> np.ndarray | None:
        """Which NVDB rows a camera had in view during the drive (cached for the run)."""
        with self._seen_lock:
            if self._seen is None and self.map_data is not None and self.map_data.nvdb_signs is not None:
                from geoloc.project import seen_by_cameras

                s = self.map_data.nvdb_signs
                self._seen = seen_by_cameras(self.ws.rig, self.ws.track, s["e_utm33"].to_numpy(float),
                                             s["n_utm33"].to_numpy(float), cameras=list(self.ws.cameras),
                                             max_range_m=30.0)
            return self._seen

    def capture_date(self) -> str | None:
        """The drive's date (UTC) from the track's first time, when that is a plausible epoch time."""
        try:
            d = _dt.datetime.fromtimestamp(int(self.ws.track.t_us[0]) / 1e6, _dt.UTC).date()
        except (OverflowError, OSError, ValueError):
            return None
        return d.isoformat() if 2000 <= d.year <= 2100 else None

    def estimates_frame(self) -> pd.DataFrame:
        """`session_estimates` of the committed store, with `error_m`, `truth_id` and `nvdb_offset_m`."""
        from geoloc.session import session_estimates

        df = session_estimates(self.ws.session.path)
        with self.ws.lock:
            fused = dict(self.ws.fused)
        df["error_m"] = [fused[o].error_m if o in fused else np.nan for o in df["object_id"]]
        df["truth_id"] = [fused[o].truth_id if o in fused else "" for o in df["object_id"]]
        offsets = self.map_data.offsets() if self.map_data is not None else {}
        df["nvdb_offset_m"] = [offsets.get(int(o), np.nan) for o in df["object_id"]]
        return df

    # -- producers ------------------------------------------------------------------------------------------
    def estimates_geojson(self, client_id=None):
        from geoloc.export import estimates_geojson, geojson_bytes

        df = self.estimates_frame()
        data = geojson_bytes(estimates_geojson(df))
        self._log(self.analyst(client_id, required=False), "export.estimates", {"format": "geojson",
                                                                                 "objects": len(df)})
        return f"{self.session_name}_estimates_{_stamp()}.geojson", data, "application/geo+json"

    def estimates_csv(self, client_id=None):
        from geoloc.export import estimates_csv

        df = self.estimates_frame()
        data = estimates_csv(df)
        self._log(self.analyst(client_id, required=False), "export.estimates", {"format": "csv", "objects": len(df)})
        return f"{self.session_name}_estimates_{_stamp()}.csv", data, "text/csv; charset=utf-8"

    def backup(self, client_id=None):
        from geoloc.export import backup_filename, backup_zip_bytes

        data, manifest = backup_zip_bytes(self.ws.session_dir)
        self._log(self.analyst(client_id, required=False), "export.backup",
                  {"bytes": len(data), "tables": manifest.get("tables", {})})
        return backup_filename(self.ws.session_dir), data, "application/zip"

    def report(self, client_id=None):
        """The NVDB correction report zip (see the module docstring)."""
        from annotator.analysis_panel import session_pngs
        from geoloc.report import write_report
        from geoloc.session import session_estimates

        analyst = self.analyst(client_id)
        md = self.map_data
        if md is None or md.nvdb_signs is None:
            raise InputError(md.nvdb_problem if md is not None else "no NVDB cache for this recording")
        est = session_estimates(self.ws.session.path)
        est = est[est["kind"].astype(str).str.lower() == "sign"]
        folder = f"nvdb_report_{self.session_name}_{_stamp()}"
        with tempfile.TemporaryDirectory(prefix="geoloc-report-") as tmp:
            out = Path(tmp) / folder
            summary = write_report(est, md.nvdb_signs, out, self.session_name, analyst, seen_mask=self.seen_mask(),
                                   capture_date=self.capture_date(),
                                   read_time=(md.nvdb_query or {}).get("fetched_at"))
            plots = []
            if self.ws.truth is not None:
                pngs = session_pngs(self.ws)
                for name in PLOT_FILES:
                    if name in pngs:
                        (out / name).write_bytes(pngs[name])
                        plots.append(name)
            data = zip_folder(out, folder)
        self._log(analyst, "export.report", {"matched": summary.get("matched"),
                                             "to_correct": summary.get("to_correct"),
                                             "corrections_written": summary.get("corrections_written"),
                                             "missing_in_nvdb": summary.get("missing_in_nvdb"),
                                             "not_seen": summary.get("not_seen"), "plots": plots})
        return f"{folder}.zip", data, "application/zip"
