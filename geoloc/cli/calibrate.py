"""`geoloc calibrate`: a drive's camera corrections and GNSS latency from its own clicks (and control points).

    geoloc calibrate --rig RIG --track TRACK --clicks CLICKS [--control CONTROL.csv] [--cameras C3_tricam120,...]
                     [--fit roll,pitch,yaw,height,latency] [--latency-ms L] [--pixel-sigma-px S] --out DIR

Writes DIR/rig.json (the input rig with the fitted cameras' `correction_sensor_R_FLU` and `correction_rig_T`) and
DIR/calibration.json (`geoloc.calibration`), prints what it fitted and what the drive leaves unobservable, then
`latency_ms=...` and one line per fitted camera. `geoloc locate --rig DIR/rig.json` then uses it (and its
uncertainty: locate reads the calibration.json beside that rig). The work is in `geoloc.calibrate`; bad input
raises `InputError` and `geoloc.cli.main` turns that into one line and exit status 2.
"""

from __future__ import annotations

import sys
from pathlib import Path

from geoloc.cli.common import LATENCY_MS, POSITIVE, load_rig_track_clicks
from geoloc.errors import InputError


def cmd_calibrate(args) -> int:
    from dataclasses import replace

    from geoloc.calibrate import CALIBRATION_FILE, RIG_FILE, calibrate, parse_fit, read_control, write_calibration
    from geoloc.io import check_output_dir, check_output_file
    from geoloc.locate import Noise

    inputs = [args.rig, args.track, args.clicks] + ([args.control] if args.control else [])
    check_output_dir(args.out, inputs)
    for name in (RIG_FILE, CALIBRATION_FILE):
        check_output_file(Path(args.out) / name, inputs)
    fit = parse_fit(args.fit)
    rig, track, clicks = load_rig_track_clicks(args)
    control = read_control(args.control) if args.control else None
    cameras = [c.strip() for c in args.cameras.split(",") if c.strip()] if args.cameras else None
    if args.cameras is not None and not cameras:
        raise InputError("give one or more camera names, comma separated", where="--cameras")
    noise = replace(Noise.for_rig(rig), pixel_px=args.pixel_sigma_px)
    source = {"rig": str(args.rig), "track": str(args.track), "clicks": str(args.clicks),
              "control": str(args.control) if args.control else None, "latency_ms_in": args.latency_ms}
    result = calibrate(rig, track, clicks, control, cameras, fit, args.latency_ms, noise, source=source)
    p_rig, p_cal = write_calibration(result, rig, args.out)
    print(result.statement)
    if len(result.control):
        print("control point: clicks, error before -> after (m), leave-one-out error (m)")
        for r in result.control.itertuples():
            print(f"  {r.object_id}: {r.n_clicks}, {r.residual_before_m:.3f} -> {r.residual_after_m:.3f}, "
                  f"{r.loo_error_m:.3f}")
    for line in result.lines:
        print(line)
    print(f"wrote {p_rig} and {p_cal}; use: geoloc locate --rig {p_rig} --latency-ms "
          f"{result.calibration.latency_ms:.1f}", file=sys.stderr)
    return 0


def add_commands(subparsers) -> None:
    from geoloc.calibrate import DEFAULT_FIT

    q = subparsers.add_parser(
        "calibrate", help="fit the cameras' roll/pitch/yaw/height corrections and the GNSS latency of a drive",
        description="Fits, per camera, a rotation correction (roll, pitch, yaw) and a height correction, and one "
        "GNSS latency, from the clicks' multi-view consistency and, with --control, control points of known "
        "position (robust loss, covariance, what the drive leaves unobservable). Writes DIR/rig.json (the input rig "
        "with correction_sensor_R_FLU and correction_rig_T of the fitted cameras) and DIR/calibration.json; "
        "prints latency_ms=... and one line per camera. See docs/calibration.md.")
    q.add_argument("--rig", required=True, help="DriveWorks rig.json (the calibration to correct)")
    q.add_argument("--track", required=True, help="GNSS track CSV")
    q.add_argument("--clicks", required=True, help="CSV: object_id, camera, t_us, u, v (several clicks per object)")
    q.add_argument("--control", help="CSV: object_id and lat, lon or e_utm33, n_utm33 (EPSG:25833), optional h, "
                   "sigma_m: clicked objects of known position (CPOS control markers on the road)")
    q.add_argument("--cameras", help="comma-separated cameras to correct (default: every camera with clicks)")
    q.add_argument("--fit", default=",".join(DEFAULT_FIT),
                   help=f"comma-separated subset of {','.join(DEFAULT_FIT)} (default: all)")
    q.add_argument("--latency-ms", type=LATENCY_MS, default=0.0,
                   help="the latency the clicks are located with, the start of the fit (and kept when not fitted)")
    q.add_argument("--pixel-sigma-px", type=POSITIVE, default=1.0, help="click noise, 1 sigma (default 1 px)")
    q.add_argument("--out", required=True, help="folder for rig.json and calibration.json (written atomically)")
    q.set_defaults(func=cmd_calibrate)
