"""The `geoloc` command line: one module per command or command group, this package builds the parser.

    geoloc locate   --rig RIG --track TRACK --clicks CLICKS [--mode precise|paper] [--latency-ms L]
                    [--fuse [--method auto|ground|3d] [--road-sigma-m S]] --out OUT          (locate.py)
    geoloc evaluate --estimates OUT.csv --truth TRUTH.csv [--out ERRORS.csv]                  (evaluate.py)
    geoloc estimate-latency --rig RIG --track TRACK --clicks CLICKS                          (latency.py)
    geoloc rig      RIG                                                                      (rig.py)
    geoloc import-drive / import-vegbilder / check-recording                                 (recording.py)
    geoloc simulate SCENARIO --out DIR                                                       (simulate.py)
    geoloc nvdb fetch / nvdb worklist / report                                               (nvdb.py)
    geoloc export-estimates / backup                                                         (export.py)
    geoloc track    --recording R --clicks CLICKS --out PROPOSALS                            (track.py)
    geoloc campaign merge / campaign report                                                  (campaign.py)
    geoloc calibrate --rig RIG --track TRACK --clicks CLICKS [--control CONTROL.csv] --out DIR (calibrate.py)
    geoloc calibrate-geometry --rig RIG --geometry GEOMETRY.csv [--camera NAME] --out DIR     (geometry.py)

Each command module has `add_commands(subparsers)` and its `cmd_*` handlers and imports only `geoloc.cli.common`
(the shared parser, flag types, table printing) and the library, so there is no import circle. Bad input exits with
status 2 and one line on stderr naming the file, the row or key, and what is wrong; never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from geoloc.cli import (
    calibrate,
    campaign,
    evaluate,
    export,
    geometry,
    latency,
    locate,
    nvdb,
    recording,
    rig,
    simulate,
    track,
)
from geoloc.cli.common import Parser
from geoloc.errors import InputError

__all__ = ["build_parser", "main"]

# the order of `geoloc --help`
COMMANDS = (locate, evaluate, latency, rig, recording, simulate, nvdb, export, track, campaign, calibrate, geometry)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="geoloc", description="Geo-locate road objects from car-camera clicks.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    for mod in COMMANDS:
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
