"""`geoloc simulate SCENARIO --out DIR [--seed N] [--camera NAME] [knobs...]`: write a simulated recording.

Registered into the `geoloc` CLI by `add_commands(subparsers)` (`geoloc.cli` imports it to build the parser).
The scenarios and knobs are described in docs/simulator.md.
"""

from __future__ import annotations

import sys
from dataclasses import fields


def _knob_flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def cmd_simulate(args) -> int:
    from geoloc.io import check_output_dir
    from geoloc.simulate import Knobs, simulate

    check_output_dir(args.out, [args.rig], replaces=True)
    values = {f.name: getattr(args, f.name) for f in fields(Knobs)}
    if args.no_errors:
        base = Knobs.zero().to_dict()
        given = {k: v for k, v in values.items() if v is not None}
        values = {**base, **given}
    knobs = Knobs(**{k: v for k, v in values.items() if v is not None})

    def progress(msg):
        if not args.quiet:
            print(msg, file=sys.stderr)

    summary = simulate(args.scenario, args.out, seed=args.seed, camera=args.camera, knobs=knobs,
                       render=not args.no_render, frame_step=args.frame_step, jpeg_quality=args.jpeg_quality,
                       threads=args.threads, rig_path=args.rig, progress=progress, flat=args.flat,
                       video=args.video)
    print(summary.line())
    return 0


def add_commands(subparsers) -> None:
    from geoloc.simulate import DEFAULT_CAMERA, JPEG_QUALITY, SCENARIOS, Knobs

    defaults = Knobs()
    q = subparsers.add_parser(
        "simulate",
        help="write a simulated recording (frames, track, truth, clicks_truth, NVDB) for a scenario",
        description="Simulate a drive through the NAPLab rig and write a recording folder. Scenarios: "
        + ", ".join(SCENARIOS) + ". See docs/simulator.md.",
    )
    q.add_argument("scenario", choices=list(SCENARIOS))
    q.add_argument("--out", required=True, help="recording folder to write (replaced atomically)")
    q.add_argument("--seed", type=int, default=0, help="random seed (same seed -> identical files)")
    q.add_argument("--camera", default=DEFAULT_CAMERA,
                   help=f"camera for urban/highway/demo (default {DEFAULT_CAMERA}); stationary and approach "
                   "always use the three front cameras")
    q.add_argument("--rig", default=None, help="rig.json to render through (default: the NAPLab rig in "
                   "../shared/reference/rigs, or $GEOLOC_SIM_RIG)")
    q.add_argument("--no-render", action="store_true",
                   help="write everything but the frames (fast; what the benchmark uses)")
    q.add_argument("--frame-step", type=int, default=None,
                   help="render every Nth 30 fps frame (frames renumbered, 30/N fps); default 1")
    q.add_argument("--jpeg-quality", type=int, default=JPEG_QUALITY, help=f"default {JPEG_QUALITY}")
    q.add_argument("--threads", type=int, default=2, help="frames rendered in parallel (default 2)")
    q.add_argument("--no-errors", action="store_true",
                   help="all error knobs at zero (knobs given explicitly still apply)")
    q.add_argument("--flat", action="store_true",
                   help="terrain: its flat twin (same road plan and objects, every height 0, no pitch or roll); "
                   "the other scenarios are flat anyway")
    q.add_argument("--video", choices=["h264"], default=None,
                   help="write each camera as a true H.264 stream <name>.h264 + .timestamps (as a NAPLab car "
                   "records; needs ffmpeg) instead of a JPEG folder")
    q.add_argument("--quiet", action="store_true", help="no progress lines")
    g = q.add_argument_group("error knobs (defaults are realistic; see docs/simulator.md)")
    for f in fields(Knobs):
        g.add_argument(_knob_flag(f.name), dest=f.name, type=float, default=None,
                       help=f"{Knobs.HELP[f.name]} (default {getattr(defaults, f.name):g})")
    q.set_defaults(func=cmd_simulate)
