"""`geoloc campaign merge` and `geoloc campaign report`: many drives' sessions -> one fused answer per sign.

    geoloc campaign merge SESSION SESSION... --out CAMPAIGN [--name N] [--method ground|auto|3d] [--radius-m R]
                          [--gate-sigmas K] [--min-gate-m G] [--conflict-sigmas S]
                          [--calibration SESSION=CALIBRATION.json ...]
    geoloc campaign report CAMPAIGN --out DIR [--nvdb DIR] [--analyst A] [--include-unreviewed] [--skriv]
                           [--capture-date YYYY-MM-DD]

`add_commands(subparsers)` registers `campaign` with the `geoloc` parser (`geoloc.cli`). The work is in
`geoloc.campaign` (grouping, the random-effects fusion, the folder format of docs/campaign-format.md); handlers
raise `InputError` for bad input and `geoloc.cli.main` turns that into one line and exit status 2.

`report` writes the NVDB correction report of the campaign's fused signs through the one report pipeline
(`geoloc.workflow.nvdb_report`); `--nvdb` defaults to the NVDB cache of the first session's recording.
"""

from __future__ import annotations

import os
from pathlib import Path

from geoloc.cli.common import POSITIVE, SIGMA, progress, report_line, user
from geoloc.errors import InputError


def cmd_merge(args) -> int:
    from geoloc import campaign
    from geoloc.io import check_output_dir

    inputs = [Path(s) for s in args.sessions if "://" not in str(s)]
    cals = _calibrations(args.calibration or [])
    check_output_dir(args.out, inputs + [Path(p) for p in cals.values()], replaces=True)
    from geoloc.calibration import read_calibration

    c = campaign.merge(args.sessions, radius_m=args.radius_m, gate_sigmas=args.gate_sigmas,
                       min_gate_m=args.min_gate_m, conflict_sigmas=args.conflict_sigmas,
                       name=args.name or Path(args.out).resolve().name, method=args.method,
                       calibrations={k: read_calibration(p) for k, p in cals.items()})
    campaign.write_campaign(c, args.out)
    progress(f"campaign: {c.line()}; wrote {args.out}")
    return 0


def _calibrations(items: list[str]) -> dict[str, str]:
    """`--calibration SESSION=CALIBRATION.json` (repeated) -> {session: file}."""
    out = {}
    for item in items:
        key, sep, path = item.rpartition("=")
        if not sep or not key or not path:
            raise InputError(f"{item!r}: expected SESSION=CALIBRATION.json", "--calibration")
        if key in out:
            raise InputError(f"{key!r} given twice", "--calibration")
        out[key] = path
    return out


def cmd_report(args) -> int:
    from geoloc import campaign, report
    from geoloc.io import check_output_dir, check_output_file

    c = campaign.read_campaign(args.campaign)
    nvdb_dir = args.nvdb or campaign.default_nvdb_dir(c)
    if nvdb_dir is None:
        raise InputError("no --nvdb DIR given and no session's recording has an NVDB cache (nvdb/)", "--nvdb")
    inputs = [args.campaign, nvdb_dir]
    check_output_dir(args.out, inputs)
    for name in (report.CORRECTIONS, report.REVIEW, report.MISSING, report.NOT_SEEN, report.ENDRINGSSETT,
                 report.README):
        check_output_file(Path(args.out) / name, inputs)
    analyst = args.analyst or os.environ.get("GEOLOC_ANALYST") or user()
    summary = campaign.campaign_report(c, nvdb_dir, args.out, analyst, include_unreviewed=args.include_unreviewed,
                                       skriv=args.skriv, capture_date=args.capture_date, progress=progress)
    progress(report_line(summary, args.out))
    return 0


def add_commands(subparsers) -> None:
    from geoloc import campaign
    from geoloc.vocab import FUSE_METHODS

    q = subparsers.add_parser("campaign", help="merge several drives' sessions into one fused answer per sign",
                              description="Campaigns: the same signs seen on several drives (docs/campaign-format.md).")
    sub = q.add_subparsers(dest="campaign_command", required=True, metavar="merge|report", parser_class=type(q))

    m = sub.add_parser("merge", help="group the sessions' objects that are the same sign, fuse them across drives",
                       description="Objects of different sessions within their combined uncertainty and with "
                       "agreeing sign codes become one sign (Hungarian assignment); each sign's position is fused "
                       "across drives (random effects: a drive's latency or calibration error is shared by all its "
                       "clicks). Conflicts (codes disagree, spread beyond 3 sigma) are listed in review.csv.")
    m.add_argument("sessions", nargs="+", metavar="SESSION", help="session folders (two or more)")
    m.add_argument("--out", required=True, help="campaign folder to write (replaced atomically)")
    m.add_argument("--name", default="", help="campaign name (default: the --out folder's name)")
    m.add_argument("--method", choices=list(FUSE_METHODS), default="ground",
                   help="how each drive fuses its own clicks: ground (the stored click estimates; no recording "
                   "needed; the default), or auto/3d: the 3D point where the clicks allow it, as the app does "
                   "(needs each session's recording)")
    m.add_argument("--calibration", action="append", metavar="SESSION=CALIBRATION.json",
                   help="a drive's calibration (geoloc calibrate's calibration.json; SESSION as given, or its folder "
                   "name); repeat per drive. The others assume the rig's prior uncertainty")
    m.add_argument("--radius-m", type=POSITIVE, default=campaign.RADIUS_M,
                   help=f"never group objects farther apart (default {campaign.RADIUS_M:g} m)")
    m.add_argument("--gate-sigmas", type=POSITIVE, default=campaign.GATE_SIGMAS,
                   help=f"nor beyond this many combined sigmas (default {campaign.GATE_SIGMAS:g})")
    m.add_argument("--min-gate-m", type=SIGMA, default=campaign.MIN_GATE_M,
                   help=f"but always group within this (default {campaign.MIN_GATE_M:g} m)")
    m.add_argument("--conflict-sigmas", type=POSITIVE, default=campaign.CONFLICT_SIGMAS,
                   help=f"a drive farther from the fused sign goes to review (default {campaign.CONFLICT_SIGMAS:g})")
    m.set_defaults(func=cmd_merge)

    r = sub.add_parser("report", help="the NVDB correction report of a campaign's fused signs")
    r.add_argument("campaign", metavar="CAMPAIGN", help="campaign folder (geoloc campaign merge)")
    r.add_argument("--out", required=True, help="report folder")
    r.add_argument("--nvdb", help="NVDB cache folder (default: the first session's recording's nvdb/)")
    r.add_argument("--analyst", help="who makes the report (default $GEOLOC_ANALYST or the user)")
    r.add_argument("--include-unreviewed", action="store_true",
                   help="also correct signs not confirmed on every drive")
    r.add_argument("--skriv", action="store_true", help="also write an (unvalidated) NVDB Skriv endringssett")
    r.add_argument("--capture-date", help="the drives' date for the corrections (YYYY-MM-DD; default today)")
    r.set_defaults(func=cmd_report)
