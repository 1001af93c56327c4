"""CLI commands for recordings: `geoloc import-drive`, `geoloc import-vegbilder` and `geoloc check-recording`.

    geoloc import-drive TRIP_DIR --out RECORDING_DIR [--gnss LOG] [--copy] [--no-cache] [--force]
                        [--heading-deg DEG]
    geoloc import-vegbilder FOLDER --out RECORDING_DIR [--position gnss|centreline] [--copy] [--force]
    geoloc check-recording DIR [--build-cache] [--decode-all]

`add_commands(subparsers)` registers both; each handler returns the exit status. Bad input raises InputError,
which geoloc.cli turns into one line on stderr and exit status 2.
"""

from __future__ import annotations

import sys
import time

__all__ = ["add_commands", "cmd_import_drive", "cmd_import_vegbilder", "cmd_check_recording"]


def _progress(msg: str) -> None:
    if sys.stderr.isatty():
        print(f"\r{msg}   ", end="", file=sys.stderr, flush=True)


def cmd_import_drive(args) -> int:
    from geoloc.importer import import_drive
    from geoloc.io import check_output_dir

    check_output_dir(args.out, [args.trip_dir, args.gnss], replaces=True)
    t = time.perf_counter()
    rep = import_drive(args.trip_dir, args.out, gnss=args.gnss, copy=args.copy, build_cache=not args.no_cache,
                       force=args.force, heading_deg=args.heading_deg, progress=_progress)
    if sys.stderr.isatty():
        print(file=sys.stderr)
    print("\n".join(rep.lines()))
    print(f"  took {time.perf_counter() - t:.1f} s")
    return 0


def cmd_import_vegbilder(args) -> int:
    from geoloc.io import check_output_dir
    from geoloc.vegbilder import import_vegbilder

    check_output_dir(args.out, [args.folder], replaces=True)
    rep = import_vegbilder(args.folder, args.out, position=args.position, copy=args.copy, force=args.force)
    print("\n".join(rep.lines()))
    return 0


def cmd_check_recording(args) -> int:
    from geoloc.frames import VideoSource
    from geoloc.recording import open_recording, summary

    t = time.perf_counter()
    rec = open_recording(args.dir, cache="off")
    opened = time.perf_counter() - t
    try:
        if args.build_cache:
            for name, src in rec.cameras.items():
                if isinstance(src, VideoSource) and not src.cached:
                    src.build_cache(lambda d, n, name=name: _progress(f"{name}: {d}/{n} frames cached"))
        if args.decode_all:
            for name, src in rec.cameras.items():
                for i in range(src.n_frames):
                    src.image(i)
                    if i % 50 == 0:
                        _progress(f"{name}: decoded {i + 1}/{src.n_frames}")
        if sys.stderr.isatty() and (args.build_cache or args.decode_all):
            print(file=sys.stderr)
        print(summary(rec))
        print(f"  opened in {opened * 1000:.0f} ms")
    finally:
        rec.close()
    return 0


def add_commands(subparsers) -> None:
    q = subparsers.add_parser("import-drive", help="import a DriveWorks/NAPLab trip folder as a recording")
    q.add_argument("trip_dir", metavar="TRIP_DIR", help="folder with rig.json, <camera>.h264(.timestamps), GNSS logs")
    q.add_argument("--out", required=True, metavar="RECORDING_DIR", help="recording folder to create")
    q.add_argument("--gnss", metavar="LOG", help="GNSS text log to use (default: the rig's first GNSS sensor's "
                   "log, else the one with most fixes)")
    q.add_argument("--copy", action="store_true", help="copy the videos instead of hard-linking them")
    q.add_argument("--no-cache", action="store_true", help="do not build the JPEG frame cache now")
    q.add_argument("--force", action="store_true", help="replace RECORDING_DIR if it exists")
    q.add_argument("--heading-deg", type=float, default=None,
                   help="constant heading for a trip in which the vehicle never moves")
    q.set_defaults(func=cmd_import_drive)

    q = subparsers.add_parser("import-vegbilder", help="import road images (Vegbilder, ViaPhoto/ViaPPS) as a recording")
    q.add_argument("folder", metavar="FOLDER", help="folder of Vegbilder JPEGs (and their JSON records, if any)")
    q.add_argument("--out", required=True, metavar="RECORDING_DIR", help="recording folder to create")
    q.add_argument("--position", choices=["gnss", "centreline"], default="gnss",
                   help="gnss (default): the images' EXIF GPS; centreline: the JSON record's senterlinjeposisjon "
                   "moved into the lane (feltkode), a road-reference position, not GNSS")
    q.add_argument("--copy", action="store_true", help="copy the images instead of hard-linking them")
    q.add_argument("--force", action="store_true", help="replace RECORDING_DIR if it exists")
    q.set_defaults(func=cmd_import_vegbilder)

    q = subparsers.add_parser("check-recording", help="validate a recording and print a summary")
    q.add_argument("dir", metavar="DIR")
    q.add_argument("--build-cache", action="store_true", help="build the JPEG frame cache of video cameras")
    q.add_argument("--decode-all", action="store_true", help="decode every frame to find unreadable ones")
    q.set_defaults(func=cmd_check_recording)
