"""`geoloc locate`: clicks -> positions, one row per click, or one per object with --fuse.

    geoloc locate --rig RIG --track TRACK --clicks CLICKS [--mode precise|paper] [--latency-ms L]
                  [--calibration CALIBRATION.json] [--fuse [--method auto|ground|3d] [--road-sigma-m S]]
                  [--extended] [--pixel-sigma-px S] [--latency-sigma-ms S] [--quiet] --out OUT

The table goes to stdout (rounded as written), the summary line and notes to stderr. The work is in
`geoloc.locate` and `geoloc.triangulate`; bad input raises `InputError`, which `geoloc.cli.main` turns into one line
and exit status 2.
"""

from __future__ import annotations

import sys

from geoloc.cli.common import LATENCY_MS, POSITIVE, SIGMA, load_rig_track_clicks, print_table, rounded
from geoloc.vocab import DEFAULT_MODE, MODES


def _fused_table(rig, track, est, args, noise, calibration):
    """`locate --fuse`: one row per object (ground-plane or 3D, `--method`), the columns to write, and what the
    summary line says of the method."""
    from geoloc.locate import FUSED_COLUMNS
    from geoloc.triangulate import EXTENDED_3D_COLUMNS, FUSED_3D_COLUMNS, fuse_3d

    table = fuse_3d(rig, track, est, method=args.method, latency_ms=args.latency_ms, noise=noise,
                    road_sigma_m=args.road_sigma_m, calibration=calibration)
    if calibration is not None:  # what the uncertainty assumed, for reports and exports made from this file
        table["calibration"] = calibration.label()
    counts = table["method"].value_counts()
    fallback = table["note"].str.contains("ground plane", regex=False) & (table["method"] == "ground")
    said = (f"method {args.method}: {int(counts.get('3d', 0))} 3d, {int(counts.get('ground', 0))} ground"
            + (f" ({int(fallback.sum())} on the ground plane for a reason in column note)"
               if args.method != "ground" and args.mode != "paper" and fallback.any() else "")
            + ("" if track.has_height else "; the track has no height_m, so heights are relative to the rig's "
               "ground plane"))
    cols = FUSED_COLUMNS + FUSED_3D_COLUMNS + (["calibration"] if calibration is not None else []) + (
        ["n_outliers", "chi2", "sigma_major_m", "sigma_minor_m", "ellipse_azimuth_deg", "cov_ee", "cov_en", "cov_nn",
         "mean_range_m"] + EXTENDED_3D_COLUMNS if args.extended else [])
    return table, cols, said


def cmd_locate(args) -> int:
    from dataclasses import replace

    from geoloc.io import check_output_file, write_csv_atomic
    from geoloc.locate import ESTIMATE_COLUMNS, Noise, locate

    inputs = [args.rig, args.track, args.clicks] + ([args.calibration] if args.calibration else [])
    if args.out:
        check_output_file(args.out, inputs)
    rig, track, clicks = load_rig_track_clicks(args)
    calibration, rig = _calibration_for(args, rig)
    # the rig's own calibration sigma (rig.json "geoloc.noise", e.g. import-vegbilder's) with the flags' terms
    noise = replace(Noise.for_rig(rig), pixel_px=args.pixel_sigma_px, latency_ms=args.latency_sigma_ms)
    if calibration is not None and calibration.kind != "prior":
        noise = calibration.noise(noise)  # the fitted sigmas (and the latency's) replace the assumed ones
        calibration = calibration.for_cameras(sorted(set(clicks["camera"].astype(str)) | set(calibration.cameras)),
                                              noise)
    elif calibration is None and args.mode == "precise":
        from geoloc.calibration import Calibration

        calibration = Calibration.prior(rig, args.latency_ms, noise, sorted(set(clicks["camera"].astype(str))))
    est = locate(rig, track, clicks, mode=args.mode, latency_ms=args.latency_ms, noise=noise,
                 source=str(args.clicks))
    for note in getattr(track, "notes", []):
        print(f"note: {note}", file=sys.stderr)
    said = ""
    if args.fuse:
        table, cols, said = _fused_table(rig, track, est, args, noise,
                                         calibration if args.mode == "precise" else None)
    else:
        table = est
        cols = ESTIMATE_COLUMNS + ([c for c in est.columns if c not in ESTIMATE_COLUMNS] if args.extended else [])
    table = table[cols]
    if args.out:
        write_csv_atomic(rounded(table), args.out)
    if not args.quiet:
        print_table(table[[c for c in cols if c not in ("cov_ee", "cov_en", "cov_nn")]])
    n_ok = int((table["status"] == "ok").sum())
    print(f"{n_ok} of {len(table)} {'objects' if args.fuse else 'clicks'} located ({args.mode} mode"
          + (f"; {said}" if said else "") + ")" + (f"; wrote {args.out}" if args.out else ""), file=sys.stderr)
    return 0


def _calibration_for(args, rig):
    """The calibration `locate` assumes: --calibration FILE, else the calibration.json that `geoloc calibrate`
    wrote beside this very rig, else None (the prior); --latency-ms defaults to its latency."""
    from geoloc.calibration import calibration_beside, read_calibration

    cal = read_calibration(args.calibration) if args.calibration else calibration_beside(args.rig)
    if cal is not None:
        if cal.kind != "prior" and cal.rig_out and cal.rig_out != _fingerprint(rig):
            # the calibration's input rig (InputError for any other): its corrections are applied here
            rig = cal.apply(rig)
            print("note: --rig is the calibration's input rig, not its corrected rig.json: the corrections are "
                  "applied", file=sys.stderr)
        if args.latency_ms is None:
            args.latency_ms = cal.latency_ms
        elif abs(args.latency_ms - cal.latency_ms) > 1e-6:
            print(f"note: --latency-ms {args.latency_ms:g} differs from the calibration's {cal.latency_ms:.1f} ms",
                  file=sys.stderr)
        print(f"note: uncertainty from {cal.source}: {cal.label()}", file=sys.stderr)
    if args.latency_ms is None:
        args.latency_ms = 0.0
    return cal, rig


def _fingerprint(rig) -> str:
    from geoloc.calibration import rig_fingerprint

    return rig_fingerprint(rig)


def add_commands(subparsers) -> None:
    """Register `locate`."""
    from geoloc.triangulate import DEFAULT_METHOD, MIN_PARALLAX_DEG, ROAD_SIGMA_M
    from geoloc.triangulate import METHODS as TRI_METHODS

    q = subparsers.add_parser("locate", help="clicks -> positions (one row per click, or per object with --fuse)")
    q.add_argument("--rig", required=True, help="DriveWorks rig.json")
    q.add_argument("--track", required=True, help="GNSS track CSV (t_us, lat, lon, heading_deg, ...)")
    q.add_argument("--clicks", required=True, help="CSV: object_id, camera, t_us, u, v")
    q.add_argument("--mode", choices=list(MODES), default=DEFAULT_MODE)
    q.add_argument("--latency-ms", type=LATENCY_MS, default=None,
                   help="GNSS latency added to frame times (default: the calibration's, else 0)")
    q.add_argument("--calibration", help="calibration.json of `geoloc calibrate` (default: the one beside --rig, "
                   "when it was written for that rig): its uncertainty enters every sigma")
    q.add_argument("--fuse", action="store_true", help="one fused row per object")
    q.add_argument("--method", choices=list(TRI_METHODS), default=DEFAULT_METHOD,
                   help="with --fuse: ground plane, 3D point from all observations, or auto (3D from "
                   f"{MIN_PARALLAX_DEG:g} deg of parallax; the default)")
    q.add_argument("--road-sigma-m", type=POSITIVE, default=ROAD_SIGMA_M,
                   help=f"with --fuse: 1-sigma of the prior's off-the-road component (ditches, embankments; default "
                        f"{ROAD_SIGMA_M:g} m; the on-road component is 1 cm)")
    q.add_argument("--out", help="output CSV (written atomically)")
    q.add_argument("--extended", action="store_true", help="also write covariance and diagnostic columns")
    q.add_argument("--pixel-sigma-px", type=SIGMA, default=1.0, help="click noise, 1 sigma (default 1 px)")
    q.add_argument("--latency-sigma-ms", type=SIGMA, default=20.0, help="timing uncertainty, 1 sigma")
    q.add_argument("--quiet", action="store_true", help="do not print the table")
    q.set_defaults(func=cmd_locate)
