"""What the `geoloc` commands share: the parser class, the number types of flags, the CSV rounding, the printed
table, the rig/track/clicks loader, the progress and user helpers, and the line that phrases a report's summary.

Every command module imports from here and from the library, never from another command module, so the commands
form no import circle; `geoloc.cli` (the package) imports them all to build the parser.
"""

from __future__ import annotations

import argparse
import getpass
import sys

import pandas as pd

__all__ = [
    "LATENCY_MS", "POSITIVE", "ROUND", "SIGMA", "Parser", "load_rig_track_clicks", "number", "print_table",
    "progress", "report_line", "rounded", "user",
]

# decimals written per column: lat/lon 1e-9 deg (0.1 mm), UTM to the millimetre
ROUND = {"lat": 9, "lon": 9, "e_utm33": 3, "n_utm33": 3, "distance_m": 3, "bearing_deg": 4, "sigma_m": 3,
         "range_m": 3, "speed_mps": 3, "sigma_major_m": 3, "sigma_minor_m": 3, "ellipse_azimuth_deg": 2,
         "error_m": 3, "mean_range_m": 3, "chi2": 3, "u": 3, "v": 3, "height_m": 3, "height_above_road_m": 3,
         "parallax_deg": 2, "sigma_height_m": 3, "ground_3d_sigmas": 2}


class Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line and exit status 2."""

    def error(self, message: str):  # noqa: D401
        self.exit(2, f"{self.prog}: error: {message}\n")


def number(low: float, high: float):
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


LATENCY_MS = number(-60_000.0, 60_000.0)  # a GNSS latency beyond a minute is a typo
SIGMA = number(0.0, 1e6)
POSITIVE = number(1e-6, 1e6)


def rounded(df: pd.DataFrame) -> pd.DataFrame:
    """`df` with the columns of `ROUND` rounded to their decimals, as every command writes them."""
    from geoloc.io import round_columns

    return round_columns(df, ROUND)


def print_table(df: pd.DataFrame, max_rows: int = 60) -> None:
    """A command's table on stdout (its real output: users and tests read it), rounded as written."""
    with pd.option_context("display.max_rows", max_rows, "display.width", 200, "display.max_columns", 30):
        print(rounded(df).to_string(index=False, na_rep=""))


def load_rig_track_clicks(args):
    """The --rig, --track and --clicks files of `locate`, `estimate-latency` and `calibrate`, checked."""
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


def progress(msg: str) -> None:
    """A progress or summary line on stderr, flushed at once (stdout stays the command's data)."""
    print(msg, file=sys.stderr, flush=True)


def user() -> str:
    """The login name, for the analyst of a report when neither --analyst nor $GEOLOC_ANALYST says."""
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return "unknown"


def report_line(summary: dict, out_dir) -> str:
    """One line saying what a report holds."""
    lo = summary["left_out"]
    return (f"report: {summary['matched']} matched, {summary['to_correct']} to correct, "
            f"{summary['corrections_written']} features in nvdb_corrections.geojson "
            f"({lo['not_confirmed']} left out as not confirmed, {lo['version_unknown']} for unknown version), "
            f"{summary['missing_in_nvdb']} missing in NVDB, {summary['not_seen']} not seen"
            + ("" if summary["view_checked"] else " (camera view not checked: give --recording)")
            + f"; wrote {out_dir}")
