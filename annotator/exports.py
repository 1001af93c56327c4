"""Downloads from the browser, served over plain HTTP by the map server (`/download/<name>?client=ID`).

* `nvdb-report`: the NVDB correction report (`geoloc.workflow.SessionWorkflow.write_report`, the same pipeline and
  the same bytes as `geoloc report --session`) as a zip of its folder;
* `estimates.geojson` / `estimates.csv`: the session's fused estimates (`SessionWorkflow.estimates_frame`) as RFC
  7946 GeoJSON (WGS84) and CSV with WGS84 and UTM33 (EPSG:25833) columns (`geoloc.export`).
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

from geoloc.errors import InputError
from geoloc.io import zip_write

DOWNLOADS = [  # (name, label)
    ("nvdb-report", "NVDB correction report (zip)"),
    ("estimates.geojson", "Estimates, GeoJSON (WGS84)"),
    ("estimates.csv", "Estimates, CSV (WGS84 + UTM33)"),
    ("backup", "Full session backup (zip)"),
]


def _stamp() -> str:
    return _dt.datetime.now(_dt.UTC).strftime("%Y%m%d-%H%M%S")


def zip_folder(folder: Path, arc_root: str) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                zip_write(z, p, f"{arc_root}/{p.relative_to(folder).as_posix()}")
    return buf.getvalue()


class Exports:
    def __init__(self, ws, clients):
        self.ws = ws
        self.clients = clients
        if ws.flow.nvdb_data.available:  # the drive's seen-mask takes a few seconds: compute it before it is asked for
            threading.Thread(target=ws.flow.seen_mask, name="nvdb-seen-mask", daemon=True).start()

    def register(self, server) -> None:
        producers = {"nvdb-report": self.report, "estimates.geojson": self.estimates_geojson,
                     "estimates.csv": self.estimates_csv, "backup": self.backup}
        for name, label in DOWNLOADS:
            server.register_download(name, producers[name], label=label, pass_client=True)

    def analyst(self, client_id, required: bool = True) -> str:
        cs = None
        if client_id is not None:
            try:
                cs = self.clients.get(int(client_id))
            except (TypeError, ValueError):
                cs = None
        name = (cs.state.analyst if cs is not None else "") or self.ws.flow.default_analyst
        if required and not name:
            raise InputError("enter your name in the app first (it goes into the report)")
        return name

    # -- producers ------------------------------------------------------------------------------------------
    def estimates_geojson(self, client_id=None):
        from geoloc.export import estimates_geojson, geojson_bytes

        df = self.ws.flow.estimates_frame()
        data = geojson_bytes(estimates_geojson(df))
        self.ws.flow.log_export(self.analyst(client_id, required=False), "export.estimates",
                           {"format": "geojson", "objects": len(df)})
        return f"{self.ws.flow.session_name}_estimates_{_stamp()}.geojson", data, "application/geo+json"

    def estimates_csv(self, client_id=None):
        from geoloc.export import estimates_csv

        df = self.ws.flow.estimates_frame()
        data = estimates_csv(df)
        self.ws.flow.log_export(self.analyst(client_id, required=False), "export.estimates",
                           {"format": "csv", "objects": len(df)})
        return f"{self.ws.flow.session_name}_estimates_{_stamp()}.csv", data, "text/csv; charset=utf-8"

    def backup(self, client_id=None):
        from geoloc.export import backup_filename, backup_zip_bytes

        if self.ws.flow.shared:
            raise InputError("this session is kept in PostgreSQL: back the database up with pg_dump")
        data, manifest = backup_zip_bytes(self.ws.flow.session_dir)
        self.ws.flow.log_export(self.analyst(client_id, required=False), "export.backup",
                           {"bytes": len(data), "tables": manifest.get("tables", {})})
        return backup_filename(self.ws.flow.session_dir), data, "application/zip"

    def report(self, client_id=None):
        """The NVDB correction report zip (see the module docstring)."""
        analyst = self.analyst(client_id)
        folder = f"nvdb_report_{self.ws.flow.session_name}_{_stamp()}"
        with tempfile.TemporaryDirectory(prefix="geoloc-report-") as tmp:
            out = Path(tmp) / folder
            self.ws.flow.write_report(out, analyst)
            data = zip_folder(out, folder)
        return f"{folder}.zip", data, "application/zip"
