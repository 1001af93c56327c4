"""`geoloc export-estimates` and `geoloc backup`: a session's estimates as GeoJSON + CSV, and a consistent backup.

    geoloc export-estimates (--estimates FUSED.csv | --session S [--db postgresql://...]) --out DIR [--name STEM]
                            [--truth TRUTH.csv]
    geoloc backup --session S --out FILE.zip|DIR

`add_commands(subparsers)` registers both with the `geoloc` parser (`geoloc.cli`). Handlers raise `InputError`
for bad input; `geoloc.cli.main` turns that into one line and exit status 2.

`export-estimates` writes `DIR/STEM.geojson` (RFC 7946, WGS84) and `DIR/STEM.csv` (WGS84 and UTM33 columns); with
`--truth` it adds `error_m` (geodesic metres to the CPOS truth object of the same id) and writes
`DIR/STEM_error_vs_distance.png` when the estimates carry a distance (`mean_range_m`, `range_m` or `distance_m`).
`--session S` exports what the app's estimates download holds (`geoloc.workflow.SessionWorkflow.estimates_frame`:
the fused estimates with `error_m` against CPOS truth and `nvdb_offset_m`).
`backup` copies `S/session.sqlite` with SQLite's backup API (safe while the annotator is running) together with
`session.json` and a `manifest.json` into a zip (FILE ending in .zip) or a new folder.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from geoloc.cli.common import progress
from geoloc.errors import InputError


def _load_estimates(args) -> tuple[pd.DataFrame, str]:
    if bool(args.estimates) == bool(args.session):
        raise InputError("give exactly one of --estimates FUSED.csv or --session S", "export-estimates")
    if args.estimates:
        from geoloc.io import read_csv_checked

        src = str(args.estimates)
        df = read_csv_checked(src, required=["object_id"],
                              optional_numeric=["lat", "lon", "e_utm33", "n_utm33", "sigma_m", "n_obs", "error_m",
                                                "mean_range_m", "range_m", "distance_m"])
        return df, src
    from geoloc.workflow import open_workflow

    # the same table as the app's estimates download
    flow = open_workflow(Path(args.session), readonly=True, db=args.db)
    try:
        for m in flow.messages:
            progress(f"export-estimates: note: {m}")
        return flow.estimates_frame(), str(args.session)
    finally:
        flow.close()


def _add_errors(df: pd.DataFrame, truth_path: str, src: str) -> pd.DataFrame:
    from geoloc import geodesy
    from geoloc.evaluate import latlon_of
    from geoloc.export import positions
    from geoloc.io import read_csv_checked

    truth = read_csv_checked(truth_path, required=["object_id"], optional_numeric=["lat", "lon", "e_utm33", "n_utm33"])
    tlat, tlon = latlon_of(truth, truth_path)
    t = dict(zip(truth["object_id"].astype(str), zip(tlat, tlon, strict=True), strict=True))
    lat, lon, _, _ = positions(df, src)
    pairs = [t.get(str(o), (np.nan, np.nan)) for o in df["object_id"]]
    la2 = np.array([p[0] for p in pairs], float)
    lo2 = np.array([p[1] for p in pairs], float)
    ok = np.isfinite(lat) & np.isfinite(lon) & np.isfinite(la2) & np.isfinite(lo2)
    err = np.full(len(df), np.nan)
    if ok.any():
        err[ok] = geodesy.geodesic_distance_m(lat[ok], lon[ok], la2[ok], lo2[ok])
    return df.assign(error_m=err)


def cmd_export_estimates(args) -> int:
    from geoloc.export import export_estimates
    from geoloc.io import atomic_write_bytes, check_output_dir, check_output_file

    stem = args.name
    if not stem or "/" in stem or "\\" in stem or stem.startswith("."):
        raise InputError(f"not a plain file name stem: {stem!r}", "--name")
    inputs = [args.estimates, args.session, args.truth]
    check_output_dir(args.out, inputs)
    for name in (f"{stem}.geojson", f"{stem}.csv", f"{stem}_error_vs_distance.png"):
        check_output_file(Path(args.out) / name, inputs)
    df, src = _load_estimates(args)
    if args.truth:
        df = _add_errors(df, args.truth, src)
    paths = export_estimates(df, args.out, stem, source=src)
    if args.truth:
        from geoloc.plots import error_plots

        pngs = error_plots(fused=df)
        for key, png in pngs.items():
            if key == "error_vs_distance.png":
                paths.append(atomic_write_bytes(Path(args.out) / f"{stem}_{key}", png))
    from geoloc.export import positions

    lat, lon, _, _ = positions(df, src)
    n_geo = int((np.isfinite(lat) & np.isfinite(lon)).sum())
    progress(f"{len(df)} objects ({n_geo} with a position): wrote " + ", ".join(str(p) for p in paths))
    return 0


def cmd_backup(args) -> int:
    from geoloc.export import SESSION_CONFIG, SESSION_DB, backup_session
    from geoloc.io import check_output_dir, check_output_file

    if args.db:
        raise InputError("a PostgreSQL session is backed up by the database's own tools (pg_dump DATABASE), not "
                         "by geoloc backup", "--db")
    s = Path(args.session)
    inputs = [s, s / SESSION_DB, s / SESSION_CONFIG] if s.is_dir() else [s]
    if Path(args.out).suffix.lower() == ".zip":
        check_output_file(args.out, inputs)
    else:
        check_output_dir(args.out, inputs, replaces=True)
    out, manifest = backup_session(Path(args.session), Path(args.out))
    files = ", ".join(f"{f['name']} ({f['size']} bytes)" for f in manifest["files"])
    tables = ", ".join(f"{k}={v}" for k, v in manifest["tables"].items())
    progress(f"backup of {args.session}: {out} [{files}]; schema {manifest['schema_version']}; rows: {tables}")
    return 0


def add_commands(subparsers) -> None:
    q = subparsers.add_parser("export-estimates", help="a session's estimates as GeoJSON (WGS84) and CSV (WGS84+UTM33)")
    q.add_argument("--estimates", help="fused estimates CSV (geoloc locate --fuse)")
    q.add_argument("--session", help="an annotator session folder (instead of --estimates)")
    q.add_argument("--db", metavar="postgresql://...", help="the session's store is this PostgreSQL database (as "
                   "`annotator --db`) instead of the folder's session.sqlite")
    q.add_argument("--out", required=True, help="output folder")
    q.add_argument("--name", default="estimates", help="file name stem (default: estimates)")
    q.add_argument("--truth", help="CPOS truth CSV: adds error_m and an error-vs-distance PNG")
    q.set_defaults(func=cmd_export_estimates)

    q = subparsers.add_parser("backup", help="consistent copy of a session (SQLite backup API) with a manifest")
    q.add_argument("--session", required=True, help="session folder (or its session.sqlite)")
    q.add_argument("--out", required=True, help="FILE.zip, or a new folder")
    q.add_argument("--db", metavar="postgresql://...", help="refused: back a PostgreSQL session up with pg_dump")
    q.set_defaults(func=cmd_backup)
