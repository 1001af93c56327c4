"""The `geoloc` command line.

    geoloc locate   --rig RIG --track TRACK --clicks CLICKS [--mode precise|paper] [--latency-ms L]
                    [--fuse [--method auto|ground|3d] [--road-sigma-m S]] --out OUT
    geoloc evaluate --estimates OUT.csv --truth TRUTH.csv [--out ERRORS.csv]
    geoloc rig      RIG
    geoloc estimate-latency --rig RIG --track TRACK --clicks CLICKS
    geoloc calibrate --rig RIG --track TRACK --clicks CLICKS [--control CONTROL.csv] ... --out DIR  (cli_calibrate)

plus the commands registered by `geoloc.cli_recording`, `cli_sim`, `cli_nvdb`, `cli_export` and `cli_campaign`.
Bad input exits with status 2 and one line on stderr naming the file, the row or key, and what is wrong; never a
traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import numpy as np
import pandas as pd

from geoloc.errors import InputError
from geoloc.vocab import DEFAULT_MODE, MODES

# decimals written per column: lat/lon 1e-9 deg (0.1 mm), UTM to the millimetre
_ROUND = {"lat": 9, "lon": 9, "e_utm33": 3, "n_utm33": 3, "distance_m": 3, "bearing_deg": 4, "sigma_m": 3,
          "range_m": 3, "speed_mps": 3, "sigma_major_m": 3, "sigma_minor_m": 3, "ellipse_azimuth_deg": 2,
          "error_m": 3, "mean_range_m": 3, "chi2": 3, "u": 3, "v": 3, "height_m": 3, "height_above_road_m": 3,
          "parallax_deg": 2, "sigma_height_m": 3, "ground_3d_sigmas": 2}


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line and exit status 2."""

    def error(self, message: str):  # noqa: D401
        self.exit(2, f"{self.prog}: error: {message}\n")


def _number(low: float, high: float):
    """argparse type: a finite number in [low, high] (NaN, inf and absurd values are a usage error)."""

    def parse(text: str) -> float:
        try:
            x = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not (low <= x <= high):  # also False for NaN
            raise argparse.ArgumentTypeError(f"{text!r} is not a finite number in [{low:g}, {high:g}]")
        return x

    return parse


_LATENCY_MS = _number(-60_000.0, 60_000.0)  # a GNSS latency beyond a minute is a typo
_SIGMA = _number(0.0, 1e6)
_POSITIVE = _number(1e-6, 1e6)


def _rounded(df: pd.DataFrame) -> pd.DataFrame:
    from geoloc.io import round_columns

    return round_columns(df, _ROUND)


def _print_table(df: pd.DataFrame, max_rows: int = 60) -> None:
    with pd.option_context("display.max_rows", max_rows, "display.width", 200, "display.max_columns", 30):
        print(_rounded(df).to_string(index=False, na_rep=""))


def _load_rig_track_clicks(args):
    """The --rig, --track and --clicks files of `locate` and `estimate-latency`, checked."""
    from geoloc.io import read_csv_checked
    from geoloc.rig import load_rig
    from geoloc.track import load_track

    rig = load_rig(args.rig)
    track = load_track(args.track)
    clicks = read_csv_checked(
        args.clicks, required=["object_id", "camera", "t_us", "u", "v"], numeric=["t_us", "u", "v"],
        integer=["t_us"], nonempty=["object_id", "camera"],
    )
    return rig, track, clicks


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
    rig, track, clicks = _load_rig_track_clicks(args)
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
        write_csv_atomic(_rounded(table), args.out)
    if not args.quiet:
        _print_table(table[[c for c in cols if c not in ("cov_ee", "cov_en", "cov_nn")]])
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


def cmd_evaluate(args) -> int:
    from geoloc.evaluate import evaluate
    from geoloc.io import check_output_file, read_csv_checked, write_csv_atomic

    if args.out:
        check_output_file(args.out, [args.estimates, args.truth])
    est = read_csv_checked(args.estimates, required=["object_id"],
                           optional_numeric=["lat", "lon", "e_utm33", "n_utm33", "distance_m", "range_m"])
    truth = read_csv_checked(args.truth, required=["object_id"],
                             optional_numeric=["lat", "lon", "e_utm33", "n_utm33"])
    rows, summary, by_bin = evaluate(est, truth, est_source=str(args.estimates), truth_source=str(args.truth))
    if summary["no_truth"]:
        print(f"note: {summary['no_truth']} estimate(s) have no truth object", file=sys.stderr)
    cols = [c for c in ("object_id", "camera", "t_us", "range_m", "distance_m", "error_m") if c in rows.columns]
    _print_table(rows[cols])
    print()
    print("summary: " + ", ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}"
                                  for k, v in summary.items()))
    if len(by_bin):
        print()
        _print_table(by_bin)
    if args.out:
        write_csv_atomic(_rounded(rows), args.out)
    return 0


def cmd_estimate_latency(args) -> int:
    from geoloc.latency import estimate_latency

    rig, track, clicks = _load_rig_track_clicks(args)
    est = estimate_latency(rig, track, clicks, min_ms=args.min_ms, max_ms=args.max_ms)
    print(est.message)
    if not est.observable:
        print("latency_ms=unobservable")
        return 1
    print(f"sigma_ms={est.sigma_ms:.1f}")
    print(f"latency_ms={est.latency_ms:.1f}")
    return 0


def cmd_rig(args) -> int:
    from geoloc.rig import load_rig

    rig = load_rig(args.rig)
    rows = []
    for name, cam in rig.cameras.items():
        d = cam.model.describe()
        rows.append({
            "camera": name, "model": d.get("model"), "width": cam.model.width, "height": cam.model.height,
            "hfov_deg": round(cam.model.hfov_deg, 2), "vfov_deg": round(cam.model.vfov_deg, 2),
            "x_m": round(float(cam.t_rig_m[0]), 3), "y_m": round(float(cam.t_rig_m[1]), 3),
            "z_m": round(float(cam.t_rig_m[2]), 3),
            "roll_deg": round(float(cam.rpy_deg[0]), 2), "pitch_deg": round(float(cam.rpy_deg[1]), 2),
            "yaw_deg": round(float(cam.rpy_deg[2]), 2),
        })
    _print_table(pd.DataFrame(rows))
    lever = np.asarray(rig.gnss_lever_arm_rig_m, float)
    gnss = ", ".join(rig.gnss) if rig.gnss else "none (track = rig origin)"
    print(f"\nGNSS: {gnss}; lever arm (rig frame) = ({lever[0]:.3f}, {lever[1]:.3f}, {lever[2]:.3f}) m")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from geoloc.triangulate import DEFAULT_METHOD, MIN_PARALLAX_DEG, ROAD_SIGMA_M
    from geoloc.triangulate import METHODS as TRI_METHODS

    p = _Parser(prog="geoloc", description="Geo-locate road objects from car-camera clicks.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    q = sub.add_parser("locate", help="clicks -> positions (one row per click, or per object with --fuse)")
    q.add_argument("--rig", required=True, help="DriveWorks rig.json")
    q.add_argument("--track", required=True, help="GNSS track CSV (t_us, lat, lon, heading_deg, ...)")
    q.add_argument("--clicks", required=True, help="CSV: object_id, camera, t_us, u, v")
    q.add_argument("--mode", choices=list(MODES), default=DEFAULT_MODE)
    q.add_argument("--latency-ms", type=_LATENCY_MS, default=None,
                   help="GNSS latency added to frame times (default: the calibration's, else 0)")
    q.add_argument("--calibration", help="calibration.json of `geoloc calibrate` (default: the one beside --rig, "
                   "when it was written for that rig): its uncertainty enters every sigma")
    q.add_argument("--fuse", action="store_true", help="one fused row per object")
    q.add_argument("--method", choices=list(TRI_METHODS), default=DEFAULT_METHOD,
                   help="with --fuse: ground plane, 3D point from all observations, or auto (3D from "
                   f"{MIN_PARALLAX_DEG:g} deg of parallax; the default)")
    q.add_argument("--road-sigma-m", type=_POSITIVE, default=ROAD_SIGMA_M,
                   help=f"with --fuse: 1-sigma of the prior's off-the-road component (ditches, embankments; default "
                        f"{ROAD_SIGMA_M:g} m; the on-road component is 1 cm)")
    q.add_argument("--out", help="output CSV (written atomically)")
    q.add_argument("--extended", action="store_true", help="also write covariance and diagnostic columns")
    q.add_argument("--pixel-sigma-px", type=_SIGMA, default=1.0, help="click noise, 1 sigma (default 1 px)")
    q.add_argument("--latency-sigma-ms", type=_SIGMA, default=20.0, help="timing uncertainty, 1 sigma")
    q.add_argument("--quiet", action="store_true", help="do not print the table")
    q.set_defaults(func=cmd_locate)

    q = sub.add_parser("evaluate", help="estimates vs truth: errors in metres and a summary")
    q.add_argument("--estimates", required=True)
    q.add_argument("--truth", required=True, help="CSV with object_id and lat, lon or e_utm33, n_utm33")
    q.add_argument("--out", help="per-row errors CSV")
    q.set_defaults(func=cmd_evaluate)

    q = sub.add_parser("estimate-latency", help="the GNSS latency that makes repeated observations agree best",
                       description="Prints the estimate with its uncertainty; the last line is latency_ms=VALUE, "
                       "or latency_ms=unobservable (exit status 1) when the drive cannot tell.")
    q.add_argument("--rig", required=True)
    q.add_argument("--track", required=True)
    q.add_argument("--clicks", required=True)
    q.add_argument("--min-ms", type=_LATENCY_MS, default=-500.0)
    q.add_argument("--max-ms", type=_LATENCY_MS, default=1000.0)
    q.set_defaults(func=cmd_estimate_latency)

    q = sub.add_parser("rig", help="list a rig's cameras with model, size and fields of view")
    q.add_argument("rig")
    q.set_defaults(func=cmd_rig)

    from geoloc import cli_calibrate, cli_campaign, cli_export, cli_nvdb, cli_recording, cli_sim, cli_track

    for mod in (cli_recording, cli_sim, cli_nvdb, cli_export, cli_track, cli_campaign, cli_calibrate):
        mod.add_commands(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except InputError as exc:
        print(f"geoloc {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file that cannot be read or written (missing, no permission, disk full, ...)
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"geoloc {args.command}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
