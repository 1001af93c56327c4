"""`geoloc nvdb fetch` and `geoloc report`: NVDB sign data in, correction reports out.

    geoloc nvdb fetch (--recording R | --bbox minE,minN,maxE,maxN) [--types 95,96] [--base-url URL] [--refresh]
                      [--out DIR] [--margin M] [--contact EMAIL] [--x-client NAME]
    geoloc report (--estimates FUSED.csv | --session S [--db postgresql://...]) --nvdb DIR --out DIR
                  [--include-unreviewed] [--skriv]
                  [--session-name N] [--analyst A] [--recording R] [--capture-date YYYY-MM-DD]

`add_commands(subparsers)` registers both with the `geoloc` parser (`geoloc.cli`). Handlers raise `InputError`
for bad input and failed fetches; `geoloc.cli.main` turns that into one line and exit status 2.

Both ways end in the one report pipeline, `geoloc.workflow.nvdb_report`: `--session S` opens the session's workflow
(read-only) and writes exactly what the app's "NVDB correction report" download holds (signs only, the capture date
from the track, the camera view checked along the session's recording, the error plots when it has CPOS truth);
`--estimates FUSED.csv` goes through `run_report` (the seen-mask and capture date from `--recording` when given,
else no view check and today's date).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from geoloc.cli.common import progress, report_line, user
from geoloc.errors import InputError
from geoloc.vocab import MATCH_RADIUS_M, MATCH_THRESHOLD_M

DEFAULT_MARGIN_M = 50.0


def parse_types(text: str) -> list[int]:
    out = []
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        if not part.isdigit():
            raise InputError(f"object type {part!r} is not a number (e.g. 95,96)", "--types")
        out.append(int(part))
    if not out:
        raise InputError("no object types given (e.g. 95,96)", "--types")
    return out


def _recording_dir(path) -> Path:
    root = Path(path)
    if not root.is_dir():
        raise InputError("not a folder (a recording is a folder with rig.json, track.csv and cameras/)", str(root))
    if not (root / "track.csv").is_file():
        raise InputError("no track.csv: the NVDB area comes from the recording's GNSS track", str(root))
    return root


def cmd_nvdb_fetch(args) -> int:
    from geoloc import nvdb

    types = parse_types(args.types)
    if args.recording:
        from geoloc.track import load_track

        root = _recording_dir(args.recording)
        if args.margin < 0:
            raise InputError(f"margin must not be negative, not {args.margin}", "--margin")
        bbox = load_track(root / "track.csv").bbox_utm33(args.margin)
        out = Path(args.out) if args.out else root / "nvdb"
    else:
        bbox = nvdb.parse_bbox(args.bbox)
        if not args.out:
            raise InputError("--out DIR is needed with --bbox (with --recording it defaults to R/nvdb)", "--out")
        out = Path(args.out)
    from geoloc.io import check_output_dir

    check_output_dir(out, [args.recording, Path(args.recording) / "track.csv" if args.recording else None])
    client = nvdb.NvdbClient(
        args.base_url,
        x_client=args.x_client,
        contact=args.contact,
        timeout_s=args.timeout,
        max_retries=args.retries,
        notify=progress,
        deadline_s=args.deadline,
        retry_wait_s=args.retry_wait,
        max_body_bytes=args.max_body_mb * 1024 * 1024,  # the client refuses NaN, inf and <= 0
    )
    progress(
        f"nvdb: kartutsnitt {nvdb.format_bbox(bbox)} (EPSG:25833), types {','.join(map(str, types))}, "
        f"from {client.base_url}"
    )
    try:
        info = nvdb.fetch_to_cache(
            client, out, types=types, bbox=bbox, refresh=args.refresh, antall=args.page_size, progress=progress
        )
    except OSError as exc:  # writing the cache (disk full, read-only folder): the old cache stays as it was
        raise InputError(f"cannot write the NVDB cache ({exc.strerror or exc})", exc.filename or str(out)) from None
    counts = ", ".join(f"{n} of type {t}" for t, n in info["n_objects"].items())
    if info["reused"]:
        progress(f"nvdb: {counts} from the cache in {out} (no request sent)")
    else:
        progress(
            f"nvdb: {counts}; wrote {info['n_pages']} pages, signs.csv and query.json to {out} "
            f"({info['requests']} requests, {info['seconds']:.1f} s)"
        )
    return 0


# ----------------------------------------------------------------------------------------------------- report


def load_estimates(path) -> pd.DataFrame:
    """Read a fused-estimates CSV (`geoloc locate --fuse` output, optional review columns) for the report."""
    from geoloc import geodesy
    from geoloc.io import read_csv_checked

    df = read_csv_checked(
        path, required=["object_id"], optional_numeric=["e_utm33", "n_utm33", "lat", "lon", "sigma_m", "n_obs"]
    )
    src = str(path)
    has_utm = "e_utm33" in df.columns and "n_utm33" in df.columns
    has_ll = "lat" in df.columns and "lon" in df.columns
    if not has_utm and not has_ll:
        raise InputError("needs e_utm33, n_utm33 (EPSG:25833) or lat, lon columns", src)
    if not has_utm:
        df["e_utm33"], df["n_utm33"] = geodesy.utm33_from_latlon(df["lat"].to_numpy(float), df["lon"].to_numpy(float))
    for c in ("sigma_m", "n_obs"):
        if c not in df.columns:
            df[c] = np.nan
    dup = df["object_id"].duplicated()
    if dup.any():
        i = int(np.flatnonzero(dup.to_numpy())[0])
        raise InputError(
            f"object_id {df['object_id'].iloc[i]!r} appears twice (expected one fused row per object)",
            src,
            f"row {i + 2}",
        )
    return df


def run_report(
    estimates: pd.DataFrame,
    nvdb_dir,
    out_dir,
    session_name: str,
    analyst: str,
    include_unreviewed: bool = False,
    skriv: bool = False,
    recording=None,
    capture_date: str | None = None,
    radius_m: float = MATCH_RADIUS_M,
    threshold_m: float = MATCH_THRESHOLD_M,
    progress: Callable[[str], None] | None = progress,
) -> dict:
    """`geoloc report --estimates`: a fused-estimates table through the one report pipeline
    (`geoloc.workflow.nvdb_report`); `recording` gives the seen-mask and the capture date (else today)."""
    from geoloc import workflow
    from geoloc.recording import open_recording

    nvdb = workflow.load_nvdb(nvdb_dir)
    if not nvdb.available:
        from geoloc.nvdb import load_cache

        load_cache(nvdb_dir)  # raises the InputError that says what is wrong with the folder
        raise InputError(nvdb.problem, str(nvdb_dir))
    seen = None
    if recording is not None:
        rec = open_recording(recording, cache="off")
        try:
            seen = workflow.seen_mask(rec.rig, rec.track, rec.cameras, nvdb.signs)
            capture_date = capture_date or workflow.capture_date(rec.track)
        finally:
            rec.close()
        if progress:
            progress(f"report: {int(seen.sum())} of {len(nvdb.signs)} NVDB objects were in a camera's view")
    summary = workflow.nvdb_report(
        estimates, nvdb, out_dir, session_name, analyst, seen=seen, capture_date=capture_date,
        include_unreviewed=include_unreviewed, skriv=skriv, radius_m=radius_m, threshold_m=threshold_m,
        progress=progress)
    if progress:
        progress(report_line(summary, out_dir))
    return summary


def report_session(args, analyst: str) -> dict:
    """`geoloc report --session S`: the session's own workflow writes the report, exactly as the app's download."""
    from geoloc import workflow

    session = Path(args.session)
    if not session.exists():
        raise InputError("no such session folder", str(session))
    flow = workflow.open_workflow(session, readonly=True, db=args.db)
    try:
        if args.recording is not None and Path(args.recording).resolve() != Path(flow.recording.path).resolve():
            raise InputError("a session's report uses the session's own recording; leave --recording out",
                             "--recording")
        if args.nvdb is not None:
            flow.nvdb_data = workflow.load_nvdb(args.nvdb)
        for m in flow.messages:
            progress(f"report: note: {m}")
        summary = flow.write_report(args.out, analyst, args.session_name, capture_date_iso=args.capture_date,
                                    include_unreviewed=args.include_unreviewed, skriv=args.skriv,
                                    radius_m=args.radius, threshold_m=args.threshold, progress=progress)
        progress(report_line(summary, args.out))
        return summary
    finally:
        flow.close()


def cmd_report(args) -> int:
    from geoloc import report
    from geoloc.io import check_output_dir, check_output_file
    from geoloc.workflow import PLOT_FILES

    inputs = [args.estimates, args.session, args.nvdb, args.recording]
    check_output_dir(args.out, inputs)
    for name in (report.CORRECTIONS, report.REVIEW, report.MISSING, report.NOT_SEEN, report.ENDRINGSSETT,
                 report.README, *PLOT_FILES):
        check_output_file(Path(args.out) / name, inputs)
    analyst = args.analyst or os.environ.get("GEOLOC_ANALYST") or user()
    if args.session:
        report_session(args, analyst)
        return 0
    nvdb_dir = args.nvdb
    if nvdb_dir is None:
        if not args.recording:
            raise InputError("--nvdb DIR is needed (the folder `geoloc nvdb fetch` wrote)", "--nvdb")
        nvdb_dir = Path(args.recording) / "nvdb"
    estimates = load_estimates(args.estimates)
    default_name = Path(args.estimates).resolve().parent.name or Path(args.estimates).stem
    run_report(estimates, nvdb_dir, args.out, args.session_name or default_name, analyst,
               include_unreviewed=args.include_unreviewed, skriv=args.skriv, recording=args.recording,
               capture_date=args.capture_date, radius_m=args.radius, threshold_m=args.threshold)
    return 0


WORKLIST_OUT = ["nvdb_id", "code", "status", "object_id", "camera", "frame", "t_us", "u", "v", "range_m", "lat",
                "lon", "e_utm33", "n_utm33"]


def cmd_nvdb_worklist(args) -> int:
    """`geoloc nvdb worklist --session S [--out CSV]`: the app's NVDB worklist, read-only."""
    from geoloc import workflow
    from geoloc.io import check_output_file, write_csv_atomic
    from geoloc.worklist import progress_text

    session = Path(args.session)
    if not session.exists():
        raise InputError("no such session folder", str(session))
    if args.out:
        check_output_file(args.out, [args.session])
    flow = workflow.open_workflow(session, readonly=True, db=args.db)
    try:
        if not flow.nvdb_data.available:
            raise InputError(flow.nvdb_data.problem or "no NVDB data", str(session))
        items = flow.worklist()[WORKLIST_OUT]
    finally:
        flow.close()
    progress(f"worklist: {progress_text(items)}")
    if args.out:
        write_csv_atomic(items, args.out, float_format="%.3f")
        progress(f"worklist: wrote {args.out}")
    else:
        print(items.drop(columns=["lat", "lon", "e_utm33", "n_utm33"]).to_string(index=False))
    return 0


def add_commands(subparsers) -> None:
    """`nvdb fetch` and `report` on the `geoloc` parser. One long flat list of option declarations, on purpose:
    split up, the options of one command would be scattered over several functions."""
    from geoloc.nvdb import (
        DEFAULT_BASE_URL,
        DEFAULT_DEADLINE_S,
        DEFAULT_MAX_BODY_BYTES,
        DEFAULT_RETRY_WAIT_S,
        DEFAULT_X_CLIENT,
    )

    nvdb_defaults = {
        "deadline": DEFAULT_DEADLINE_S,
        "retry_wait": DEFAULT_RETRY_WAIT_S,
        "max_body_mb": DEFAULT_MAX_BODY_BYTES / (1024 * 1024),
    }

    q = subparsers.add_parser("nvdb", help="NVDB road-database sign data (fetch and cache)")
    sub = q.add_subparsers(dest="nvdb_command", required=True)
    f = sub.add_parser(
        "fetch",
        help="fetch NVDB signs (95 Skiltpunkt, 96 Skiltplate) for an area into a cache",
        description="Writes the raw API pages, signs.csv and query.json into DIR; a failed fetch "
        "writes nothing and keeps the previous cache. An existing cache for the same query is "
        "reused offline unless --refresh.",
    )
    area = f.add_mutually_exclusive_group(required=True)
    area.add_argument(
        "--recording",
        metavar="R",
        help="recording folder: the area is its track's bounding box (UTM33) plus --margin; default DIR is R/nvdb",
    )
    area.add_argument("--bbox", metavar="minE,minN,maxE,maxN", help="area in EPSG:25833 metres")
    f.add_argument("--types", default="95,96", help="object types, comma separated (default 95,96)")
    f.add_argument(
        "--base-url",
        default=os.environ.get("GEOLOC_NVDB_BASE_URL", DEFAULT_BASE_URL),
        help=f"NVDB API Les base URL (default $GEOLOC_NVDB_BASE_URL or {DEFAULT_BASE_URL})",
    )
    f.add_argument("--refresh", action="store_true", help="fetch again even if a complete cache exists")
    f.add_argument("--out", metavar="DIR", help="cache folder (default R/nvdb with --recording)")
    f.add_argument(
        "--margin",
        type=float,
        default=DEFAULT_MARGIN_M,
        help=f"metres added around the track (default {DEFAULT_MARGIN_M:g})",
    )
    f.add_argument(
        "--contact",
        default=os.environ.get("GEOLOC_NVDB_CONTACT"),
        help="X-Kontaktperson e-mail (default $GEOLOC_NVDB_CONTACT)",
    )
    f.add_argument("--x-client", default=DEFAULT_X_CLIENT, help=f"X-Client header (default {DEFAULT_X_CLIENT!r})")
    f.add_argument("--timeout", type=float, default=30.0, help="seconds per request (default 30)")
    f.add_argument("--retries", type=int, default=5, help="retries after 429/5xx/timeouts (default 5)")
    f.add_argument(
        "--deadline", type=float, default=nvdb_defaults["deadline"], help="seconds for one whole request (default 60)"
    )
    f.add_argument(
        "--retry-wait",
        type=float,
        default=nvdb_defaults["retry_wait"],
        help="seconds of waiting between the retries of one request, in all (default 60)",
    )
    f.add_argument(
        "--max-body-mb",
        type=float,
        default=nvdb_defaults["max_body_mb"],
        help="largest answer accepted, decompressed, in MiB (default 64)",
    )
    f.add_argument("--page-size", type=int, default=None, help="objects per page (antall; server default)")
    f.set_defaults(func=cmd_nvdb_fetch)
    w = sub.add_parser(
        "worklist",
        help="the NVDB signs along a session's drive: best frame, and what the analysts found (the app's Worklist)",
        description="One row per NVDB sign point a camera had in view, in driving order: the frame where it is best "
        "seen, its pixel there, and its status in the session (todo, linked to an object, not_present, skipped).",
    )
    w.add_argument("--session", metavar="S", required=True, help="an annotator session folder")
    w.add_argument("--out", metavar="CSV", help="write the worklist here (default: print it)")
    w.add_argument("--db", metavar="postgresql://...", help="the session's store is this PostgreSQL database (as "
                   "`annotator --db`) instead of the folder's session.sqlite")
    w.set_defaults(func=cmd_nvdb_worklist)

    r = subparsers.add_parser(
        "report",
        help="match fused estimates with NVDB and write correction reports",
        description="Writes nvdb_corrections.geojson (Datafangst), nvdb_review.csv, "
        "missing_in_nvdb.geojson, not_seen.csv and README.txt into --out. Only estimates "
        "with review_status 'confirmed' become corrections unless --include-unreviewed.",
    )
    src = r.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--estimates",
        metavar="FUSED.csv",
        help="`geoloc locate --fuse` output, optionally with sign_code, review_status, analyst, reviewed_by",
    )
    src.add_argument(
        "--session", metavar="S", help="an annotator session folder (its recording is the default --recording)"
    )
    r.add_argument("--db", metavar="postgresql://...", help="with --session: the session's store is this "
                   "PostgreSQL database (as `annotator --db`) instead of the folder's session.sqlite")
    r.add_argument("--nvdb", metavar="DIR", help="the `geoloc nvdb fetch` folder (default R/nvdb with --recording)")
    r.add_argument("--out", metavar="DIR", required=True, help="report folder")
    r.add_argument(
        "--recording",
        metavar="R",
        help="the drive's recording: used to tell which NVDB signs a "
        "camera had in view (otherwise every unmatched NVDB sign is listed as not seen)",
    )
    r.add_argument("--include-unreviewed", action="store_true", help="also correct signs not confirmed in review")
    r.add_argument("--skriv", action="store_true", help="also write an UNVALIDATED NVDB API Skriv endringssett")
    r.add_argument("--session-name", metavar="N", help="session name for the comments (default: the folder name)")
    r.add_argument("--analyst", metavar="A", help="analyst for the comments (default $GEOLOC_ANALYST or the user)")
    r.add_argument("--capture-date", metavar="YYYY-MM-DD", help="date of the drive (default today)")
    r.add_argument("--radius", type=float, default=MATCH_RADIUS_M,
                   help=f"match radius in metres (default {MATCH_RADIUS_M:g})")
    r.add_argument(
        "--threshold",
        type=float,
        default=MATCH_THRESHOLD_M,
        help=f"offset in metres above which a sign is corrected, at least 3 sigma (default {MATCH_THRESHOLD_M:g})",
    )
    r.set_defaults(func=cmd_report)
