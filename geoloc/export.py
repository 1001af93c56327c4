"""Session exports: the estimates as GeoJSON and CSV, a consistent SQLite backup with a manifest, display tracks.

* `estimates_geojson(df) -> dict`: RFC 7946 FeatureCollection, WGS84 `[lon, lat]` points (no `crs` member), one
  Feature per located object with properties `object_id, kind, sign_code, n_obs, sigma_m, review_status, e_utm33,
  n_utm33, error_m, ...` (every other scalar column of `df` too). Every number is finite: NaN becomes `null`.
  `geojson_bytes(obj)` serialises it (UTF-8, `allow_nan=False`). Objects without a position are left out of the
  GeoJSON (the CSV keeps them with empty coordinates).
* `estimates_csv(df) -> bytes`: the same rows with WGS84 (`lat, lon`) and UTM33 (`e_utm33, n_utm33`, EPSG:25833)
  columns; whichever pair is missing is computed from the other. Text cells that a spreadsheet would run as a
  formula (starting with `= + - @`, tab or CR, and not a number) get a leading `'`.
* `write_estimates_geojson / write_estimates_csv / export_estimates`: the same, written atomically.
* `backup_session(session, out_path)`: copies `session.sqlite` with SQLite's online backup API (one read transaction:
  a consistent snapshot while the annotator keeps writing; writers are not blocked in WAL mode), checks the copy
  (`PRAGMA integrity_check`), and writes it with `session.json` (when there) and `manifest.json` (files, sizes,
  sha256, schema version, table row counts, created time, geoloc and SQLite versions) into a zip (`out_path` ending in
  `.zip`) or a new folder. `backup_zip_bytes(session)` gives the zip in memory for a browser download.
* `simplify_track(lat, lon, tolerance_m)`: Douglas-Peucker in UTM33 for drawing a long track on the map.

`df` is a fused-estimates table: `geoloc locate --fuse` output, `geoloc.session.session_estimates`, or anything with
`object_id` and either `lat, lon` or `e_utm33, n_utm33`.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io
import json
import math
import os
import shutil
import sqlite3
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd

from geoloc import geodesy
from geoloc.errors import InputError
from geoloc.io import atomic_write_bytes, csv_safe, csv_text, round_floats, zip_write
from geoloc.session.store_sqlite import check_store, readonly_uri

BACKUP_FORMAT = "geoloc-session-backup"
BACKUP_FORMAT_VERSION = 1
SESSION_DB = "session.sqlite"
SESSION_CONFIG = "session.json"
MANIFEST = "manifest.json"

# the first columns of the CSV (those present), in this order; other columns follow as they come
CSV_FIRST = ["object_id", "kind", "sign_code", "review_status", "lat", "lon", "e_utm33", "n_utm33", "sigma_m",
             "n_obs", "error_m", "nvdb_offset_m"]
ALWAYS = ["object_id", "lat", "lon", "e_utm33", "n_utm33"]
# decimals per column (lat/lon 1e-9 deg = 0.1 mm; metres to the millimetre)
DECIMALS = {"lat": 9, "lon": 9, "e_utm33": 3, "n_utm33": 3, "sigma_m": 3, "error_m": 3, "nvdb_offset_m": 3,
            "distance_m": 3, "range_m": 3, "mean_range_m": 3, "sigma_major_m": 3, "sigma_minor_m": 3,
            "ellipse_azimuth_deg": 2, "chi2": 3, "bearing_deg": 2, "offset_m": 3, "height_m": 3,
            "height_above_road_m": 3, "parallax_deg": 2}


# ----------------------------------------------------------------------------------------------- positions


def positions(df: pd.DataFrame, source: str = "estimates") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(lat, lon, e_utm33, n_utm33) of every row, each pair filled from the other where it is missing."""
    n = len(df)

    def col(name):
        if name not in df.columns:
            return np.full(n, np.nan)
        return pd.to_numeric(df[name], errors="coerce").to_numpy(dtype=float)

    lat, lon, e, nn = col("lat"), col("lon"), col("e_utm33"), col("n_utm33")
    if not ({"lat", "lon"} <= set(df.columns) or {"e_utm33", "n_utm33"} <= set(df.columns)):
        raise InputError("needs columns 'lat, lon' or 'e_utm33, n_utm33'", source)
    need_ll = ~(np.isfinite(lat) & np.isfinite(lon)) & np.isfinite(e) & np.isfinite(nn)
    if need_ll.any():
        lat[need_ll], lon[need_ll] = geodesy.latlon_from_utm33(e[need_ll], nn[need_ll])
    need_en = ~(np.isfinite(e) & np.isfinite(nn)) & np.isfinite(lat) & np.isfinite(lon)
    if need_en.any():
        e[need_en], nn[need_en] = geodesy.utm33_from_latlon(lat[need_en], lon[need_en])
    return lat, lon, e, nn


def jsonable(value, decimals: int | None = None):
    """A JSON-safe Python scalar: NaN/NA/inf -> None, numpy scalars -> Python, timestamps -> ISO text."""
    if value is None:
        return None
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        f = float(value)
        if not math.isfinite(f):
            return None
        return round(f, decimals) if decimals is not None else f
    if isinstance(value, str):
        return value
    if isinstance(value, (pd.Timestamp, _dt.datetime, _dt.date)):
        return value.isoformat()
    try:
        if pd.isna(value):
            return None
    except (TypeError, ValueError):
        pass
    if isinstance(value, (list, tuple, set, frozenset)):
        return [jsonable(v) for v in sorted(value, key=str)] if isinstance(value, (set, frozenset)) else [
            jsonable(v) for v in value]
    return str(value)


def _json_default(o):
    if isinstance(o, (np.generic, pd.Timestamp, _dt.datetime, _dt.date)):
        v = jsonable(o)
        if isinstance(o, np.floating) and v is None:
            raise ValueError("Out of range float values are not JSON compliant")
        return v
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON serializable")


def geojson_bytes(obj: dict) -> bytes:
    """Compact UTF-8 JSON (numpy scalars and arrays allowed); refuses NaN/inf (RFC 7946 / RFC 8259 have no
    such numbers)."""
    return json.dumps(obj, ensure_ascii=False, allow_nan=False, separators=(",", ":"),
                      default=_json_default).encode("utf-8")


def finite_json(obj):
    """A copy of a JSON-like structure with every non-finite number replaced by None."""
    if isinstance(obj, dict):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    if isinstance(obj, (float, np.floating)) and not math.isfinite(float(obj)):
        return None
    return obj


# ----------------------------------------------------------------------------------------------- estimates


def estimates_geojson(df: pd.DataFrame, source: str = "estimates") -> dict:
    """RFC 7946 FeatureCollection of the located rows of a fused-estimates table (see the module docstring)."""
    if "object_id" not in df.columns:
        raise InputError("missing column 'object_id'", source)
    lat, lon, e, n = positions(df, source)
    ok = np.isfinite(lat) & np.isfinite(lon)
    cols = [c for c in df.columns if c not in ("lat", "lon", "e_utm33", "n_utm33", "geometry")]
    records = df[cols].to_dict("records")
    features = []
    for i in np.flatnonzero(ok):
        rec = records[i]
        props = {"object_id": jsonable(rec["object_id"])}
        for c in ("kind", "sign_code", "n_obs", "sigma_m", "review_status"):
            if c in rec:
                props[c] = jsonable(rec[c], DECIMALS.get(c))
        props["e_utm33"] = jsonable(e[i], 3)
        props["n_utm33"] = jsonable(n[i], 3)
        for c in cols:
            if c not in props:
                props[c] = jsonable(rec[c], DECIMALS.get(c))
        fid = props["object_id"]
        feat = {"type": "Feature", "geometry": {"type": "Point", "coordinates": [round(float(lon[i]), 9),
                                                                               round(float(lat[i]), 9)]},
                "properties": props}
        if isinstance(fid, (int, str)) and not isinstance(fid, bool):
            feat["id"] = fid
        features.append(feat)
    return {"type": "FeatureCollection", "features": features}


def estimates_table(df: pd.DataFrame, source: str = "estimates") -> pd.DataFrame:
    """The CSV's table: every row, WGS84 and UTM33 columns filled, columns in `CSV_FIRST` order, rounded."""
    if "object_id" not in df.columns:
        raise InputError("missing column 'object_id'", source)
    lat, lon, e, n = positions(df, source)
    out = df.copy()
    out["lat"], out["lon"], out["e_utm33"], out["n_utm33"] = lat, lon, e, n
    first = [c for c in CSV_FIRST if c in out.columns or c in ALWAYS]
    out = out[first + [c for c in out.columns if c not in first]]
    for c, d in DECIMALS.items():
        if c in out.columns and pd.api.types.is_float_dtype(out[c]):
            out[c] = round_floats(out[c], d)
    return csv_safe(out)  # formula-like text guarded, +-inf empty: the rule of every CSV we write


def estimates_csv(df: pd.DataFrame, source: str = "estimates") -> bytes:
    """CSV bytes (UTF-8, header row, `\\n` line ends) of `estimates_table(df)`; empty cells for missing values."""
    return csv_text(estimates_table(df, source)).encode("utf-8")


def write_estimates_geojson(df: pd.DataFrame, path, source: str = "estimates") -> Path:
    return atomic_write_bytes(path, geojson_bytes(estimates_geojson(df, source)))


def write_estimates_csv(df: pd.DataFrame, path, source: str = "estimates") -> Path:
    return atomic_write_bytes(path, estimates_csv(df, source))


def export_estimates(df: pd.DataFrame, out_dir, stem: str = "estimates", source: str = "estimates") -> list[Path]:
    """Write `OUT_DIR/STEM.geojson` and `OUT_DIR/STEM.csv` atomically; returns both paths."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a folder", str(out))
    return [write_estimates_geojson(df, out / f"{stem}.geojson", source),
            write_estimates_csv(df, out / f"{stem}.csv", source)]


# ------------------------------------------------------------------------------------------------- backup


def _now_iso() -> str:
    return _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _session_files(session) -> tuple[Path, Path | None]:
    """(sqlite path, session.json path or None) of a session folder or a session.sqlite path."""
    p = Path(session)
    if p.is_dir():
        db = p / SESSION_DB
        cfg = p / SESSION_CONFIG
    else:
        db = p
        cfg = p.with_name(SESSION_CONFIG)
    if not db.exists() and not cfg.is_file():
        raise InputError("no session database here (expected a session folder or its session.sqlite)", str(p))
    check_store(db)  # damaged, truncated, empty or newer: refused before anything is copied
    return db, (cfg if cfg.is_file() else None)


def _snapshot(db: Path, dest: Path) -> dict:
    """Copy `db` to `dest` with the backup API in one step (one read transaction = one consistent snapshot)."""
    try:
        src = sqlite3.connect(readonly_uri(db), uri=True, timeout=30)
    except sqlite3.Error as exc:
        raise InputError(f"cannot open as SQLite ({exc})", str(db)) from None
    dst = sqlite3.connect(dest)
    try:
        try:
            src.backup(dst)  # pages=-1: everything in one step
        except sqlite3.DatabaseError as exc:
            raise InputError(f"not a readable SQLite database ({exc})", str(db)) from None
        dst.execute("PRAGMA journal_mode=DELETE")  # a self-contained single file, whatever the source used
        check = dst.execute("PRAGMA integrity_check").fetchone()[0]
        user_version = dst.execute("PRAGMA user_version").fetchone()[0]
        tables = [r[0] for r in dst.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%' ORDER BY name")]
        counts = {t: dst.execute(f'SELECT COUNT(*) FROM "{t.replace(chr(34), chr(34) * 2)}"').fetchone()[0]
                  for t in tables}
        meta_version = None
        for table, query in (("meta", "SELECT value FROM meta WHERE key = 'schema_version'"),
                             ("schema_version", "SELECT MAX(version) FROM schema_version")):
            if table in tables and meta_version is None:
                try:
                    row = dst.execute(query).fetchone()
                    meta_version = None if row is None else row[0]
                except sqlite3.Error:
                    pass
    finally:
        dst.close()
        src.close()
    schema = None
    for v in (meta_version, user_version or None):
        if v is not None:
            try:
                schema = int(v)
                break
            except (TypeError, ValueError):
                schema = str(v)
                break
    return {"integrity_check": check, "schema_version": schema, "user_version": user_version, "tables": counts}


def _manifest(files: list[tuple[str, Path]], snap: dict, db: Path) -> dict:
    from geoloc import __version__

    return {
        "format": BACKUP_FORMAT,
        "format_version": BACKUP_FORMAT_VERSION,
        "created": _now_iso(),
        "geoloc_version": __version__,
        "sqlite_version": sqlite3.sqlite_version,
        "source": {"session": db.parent.name, "database": db.name},
        "schema_version": snap["schema_version"],
        "sqlite_user_version": snap["user_version"],
        "integrity_check": snap["integrity_check"],
        "tables": snap["tables"],
        "files": [{"name": name, "size": p.stat().st_size, "sha256": _sha256_file(p)} for name, p in files],
    }


def _stage(session, work: Path) -> tuple[list[tuple[str, Path]], dict]:
    db, cfg = _session_files(session)
    snap_path = work / SESSION_DB
    snap = _snapshot(db, snap_path)
    if snap["integrity_check"] != "ok":
        raise InputError(f"the copy fails SQLite's integrity check ({snap['integrity_check']})", str(db))
    files = [(SESSION_DB, snap_path)]
    if cfg is not None:
        shutil.copyfile(cfg, work / SESSION_CONFIG)
        files.append((SESSION_CONFIG, work / SESSION_CONFIG))
    manifest = _manifest(files, snap, db)
    (work / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    return files + [(MANIFEST, work / MANIFEST)], manifest


def _zip_to(fileobj, files: list[tuple[str, Path]]) -> None:
    with zipfile.ZipFile(fileobj, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=6) as z:
        for name, p in files:
            zip_write(z, p, name)


def backup_session(session, out_path) -> tuple[Path, dict]:
    """Back up a session (folder or session.sqlite path) to `out_path` (a `.zip`, or a new folder); returns
    (path written, manifest). Consistent while another connection writes; the output appears atomically."""
    out = Path(out_path)
    as_zip = out.suffix.lower() == ".zip"
    if not as_zip and out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError("exists and is not an empty folder (give a new folder or a .zip name)", str(out))
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".backup-", dir=out.parent) as tmp:
        work = Path(tmp) / "staged"
        work.mkdir()
        files, manifest = _stage(session, work)
        if as_zip:
            part = Path(tmp) / "backup.zip"
            with open(part, "wb") as f:
                _zip_to(f, files)
                f.flush()
                os.fsync(f.fileno())
            os.replace(part, out)
        else:
            for _, p in files:
                with open(p, "rb") as f:
                    os.fsync(f.fileno())
            if out.exists():
                out.rmdir()
            os.replace(work, out)
    return out, manifest


def backup_zip_bytes(session) -> tuple[bytes, dict]:
    """The backup zip in memory (for a download) and its manifest."""
    db, _ = _session_files(session)
    with tempfile.TemporaryDirectory(prefix="geoloc-backup-") as tmp:
        files, manifest = _stage(session, Path(tmp))
        buf = io.BytesIO()
        _zip_to(buf, files)
    return buf.getvalue(), manifest


def backup_filename(session, when: _dt.datetime | None = None) -> str:
    """`<session name>-backup-YYYYmmddTHHMMSSZ.zip`."""
    p = Path(session)
    name = (p if p.is_dir() else p.parent).resolve().name or "session"
    stamp = (when or _dt.datetime.now(_dt.UTC)).strftime("%Y%m%dT%H%M%SZ")
    return f"{name}-backup-{stamp}.zip"


def verify_backup(path) -> dict:
    """Check a backup zip or folder against its manifest (sizes and sha256); returns the manifest."""
    p = Path(path)
    if p.is_dir():
        def read(name):
            return (p / name).read_bytes()
    else:
        z = zipfile.ZipFile(p)

        def read(name):
            return z.read(name)
    try:
        manifest = json.loads(read(MANIFEST))
    except (KeyError, FileNotFoundError):
        raise InputError("no manifest.json: not a geoloc backup", str(p)) from None
    for f in manifest["files"]:
        data = read(f["name"])
        if len(data) != f["size"] or hashlib.sha256(data).hexdigest() != f["sha256"]:
            raise InputError(f"{f['name']} does not match the manifest", str(p))
    return manifest


# -------------------------------------------------------------------------------------------- display track


def douglas_peucker(x: np.ndarray, y: np.ndarray, tolerance: float) -> np.ndarray:
    """Indices of the points Douglas-Peucker keeps (always the first and the last), ascending."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    n = x.size
    if n <= 2:
        return np.arange(n)
    keep = np.zeros(n, dtype=bool)
    keep[0] = keep[-1] = True
    stack = [(0, n - 1)]
    tol2 = float(tolerance) ** 2
    while stack:
        i, j = stack.pop()
        if j <= i + 1:
            continue
        dx, dy = x[j] - x[i], y[j] - y[i]
        px, py = x[i + 1:j] - x[i], y[i + 1:j] - y[i]
        seg2 = dx * dx + dy * dy
        if seg2 > 0:
            t = np.clip((px * dx + py * dy) / seg2, 0.0, 1.0)
            d2 = (px - t * dx) ** 2 + (py - t * dy) ** 2
        else:
            d2 = px * px + py * py
        k = int(np.argmax(d2))
        if d2[k] > tol2:
            m = i + 1 + k
            keep[m] = True
            stack.append((i, m))
            stack.append((m, j))
    return np.flatnonzero(keep)


def simplify_track(lat, lon, tolerance_m: float = 0.5, break_m: float = 200.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """A track reduced for display: Douglas-Peucker in UTM33 to `tolerance_m`, split into parts where a fix is
    missing (NaN) or consecutive fixes are more than `break_m` apart. Returns [(lat, lon), ...] per part."""
    lat = np.asarray(lat, float)
    lon = np.asarray(lon, float)
    ok = np.isfinite(lat) & np.isfinite(lon)
    parts = []
    if not ok.any():
        return parts
    e = np.full(lat.shape, np.nan)
    n = np.full(lat.shape, np.nan)
    e[ok], n[ok] = geodesy.utm33_from_latlon(lat[ok], lon[ok])
    step = np.hypot(np.diff(e), np.diff(n))
    cut = np.flatnonzero(~(step <= break_m)) + 1  # NaN steps and long jumps both cut
    for seg in np.split(np.arange(lat.size), cut):
        seg = seg[ok[seg]]
        if seg.size == 0:
            continue
        idx = seg[douglas_peucker(e[seg], n[seg], tolerance_m)]
        parts.append((lat[idx], lon[idx]))
    return parts
