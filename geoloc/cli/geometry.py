"""`geoloc calibrate-geometry`: one camera's corrections from known geometry in one image (no control points).

    geoloc calibrate-geometry --rig RIG --geometry GEOMETRY.csv [--camera NAME] [--fit roll,pitch,yaw,height]
                              [--pixel-sigma-px S] [--latency-ms L] --out DIR

GEOMETRY.csv (one measurement a row; `geoloc.calibrate_geometry.check_geometry`):
    kind       vanishing | length
    u1, v1     a vanishing point itself; or with u2, v2, u3, v3, u4, v4 two segments along two lines parallel to
               the road ((u1, v1)-(u2, v2) and (u3, v3)-(u4, v4)) whose intersection it is; for a length, the first
               of its two pixels on the road surface, (u2, v2) the second
    length_m   a length's true distance on the road (a dash 9 m, a lane 3.5 m), metres
    sigma_m    its 1-sigma (optional, default 0.1 m)
    sigma_px   the row's click noise (optional, default --pixel-sigma-px); label: a name for the row (optional)
Writes DIR/rig.json and DIR/calibration.json (`geoloc.calibrate.write_calibration`), prints the statement (what was
fitted, what is NOT observable from what was given and why), one line per measurement (before -> after, and the
leave-one-out figure), and the camera's line in `geoloc calibrate`'s format. Bad input: `InputError`, one line and
exit status 2 (`geoloc.cli.main`).
"""

from __future__ import annotations

import sys
from pathlib import Path

from geoloc.cli.common import LATENCY_MS, POSITIVE


def _measurement_line(r) -> str:
    name = f"row {r.row} {r.kind}" + (f" \"{r.label}\"" if r.label else "") + (
        f", {r.direction}" if r.direction != "-" else "")
    loo = "" if r.loo != r.loo else f"; leave-one-out {r.loo:.3f}{' px off' if r.unit == 'px' else ' m'} " \
                                     f"({r.loo_sigmas:+.1f} sigma)"
    if r.unit == "px":
        return f"  {name}: at ({r.u:.1f}, {r.v:.1f}) +-{r.sigma:.1f} px; predicted {r.before:.1f} -> " \
               f"{r.after:.1f} px off{loo}"
    return f"  {name}: {r.given:g} +-{r.sigma:.3f} m; read {r.before:.3f} -> {r.after:.3f} m{loo}"


def cmd_calibrate_geometry(args) -> int:
    from dataclasses import replace

    from geoloc.calibrate import CALIBRATION_FILE, RIG_FILE, write_calibration
    from geoloc.calibrate_geometry import calibrate_geometry, parse_fit, read_geometry
    from geoloc.io import check_output_dir, check_output_file
    from geoloc.locate import Noise
    from geoloc.rig import load_rig

    inputs = [args.rig, args.geometry]
    check_output_dir(args.out, inputs)
    for name in (RIG_FILE, CALIBRATION_FILE):
        check_output_file(Path(args.out) / name, inputs)
    fit = parse_fit(args.fit)
    rig = load_rig(args.rig)
    geometry = read_geometry(args.geometry)
    noise = replace(Noise.for_rig(rig), pixel_px=args.pixel_sigma_px)
    source = {"rig": str(args.rig), "geometry": str(args.geometry), "camera": args.camera,
              "latency_ms_in": args.latency_ms}
    result = calibrate_geometry(rig, geometry, args.camera, fit, noise, args.latency_ms, source=source)
    p_rig, p_cal = write_calibration(result.calibration, rig, args.out)
    print(result.statement)
    print("measurement: given, what the input rig -> the fitted rig reads, leave-one-out (fit without it)")
    for r in result.table.itertuples():
        print(_measurement_line(r))
    for line in result.lines:
        print(line)
    print(f"wrote {p_rig} and {p_cal}; use: geoloc locate --rig {p_rig} (with the fitted sigmas of the "
          "calibration.json beside it; as a recording's rig.json it corrects the camera but keeps the rig's "
          "declared sigmas)", file=sys.stderr)
    return 0


def add_commands(subparsers) -> None:
    from geoloc.calibrate_geometry import DEFAULT_FIT

    q = subparsers.add_parser(
        "calibrate-geometry", help="fit one camera's pitch/yaw/roll/height from known geometry in one image",
        description="Fits one camera's corrections (roll, pitch, yaw, height) from known geometry in one image: "
        "the vanishing point of lines along the road (or two segments along them) and known lengths on the road "
        "(a dash, a lane width) with their sigma. Says what the measurements leave unobservable, and gives each "
        "measurement before and after and its leave-one-out figure. Writes DIR/rig.json (the input rig with the "
        "camera's correction_sensor_R_FLU and correction_rig_T) and DIR/calibration.json. See docs/calibration.md.")
    q.add_argument("--rig", required=True, help="DriveWorks rig.json (e.g. the recording's of import-vegbilder)")
    q.add_argument("--geometry", required=True,
                   help="CSV: kind (vanishing / length), u1, v1 [, u2, v2, u3, v3, u4, v4], length_m, sigma_m, "
                   "sigma_px, label")
    q.add_argument("--camera", help="the camera of the image (default: the rig's only camera)")
    q.add_argument("--fit", default=",".join(DEFAULT_FIT),
                   help=f"comma-separated subset of {','.join(DEFAULT_FIT)} (default: all)")
    q.add_argument("--pixel-sigma-px", type=POSITIVE, default=1.0,
                   help="click noise, 1 sigma, where a row gives no sigma_px (default 1 px)")
    q.add_argument("--latency-ms", type=LATENCY_MS, default=0.0,
                   help="the drive's GNSS latency, written unchanged into calibration.json (not fitted)")
    q.add_argument("--out", required=True, help="folder for rig.json and calibration.json (written atomically)")
    q.set_defaults(func=cmd_calibrate_geometry)
