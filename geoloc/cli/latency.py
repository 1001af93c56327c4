"""`geoloc estimate-latency --rig RIG --track TRACK --clicks CLICKS [--min-ms A] [--max-ms B]`.

The GNSS latency that makes repeated observations of one object agree best (`geoloc.latency`). Prints the estimate
with its uncertainty; the last line is `latency_ms=VALUE`, or `latency_ms=unobservable` (exit status 1) when the
drive cannot tell.
"""

from __future__ import annotations

from geoloc.cli.common import LATENCY_MS, load_rig_track_clicks


def cmd_estimate_latency(args) -> int:
    from geoloc.latency import estimate_latency

    rig, track, clicks = load_rig_track_clicks(args)
    est = estimate_latency(rig, track, clicks, min_ms=args.min_ms, max_ms=args.max_ms)
    print(est.message)
    if not est.observable:
        print("latency_ms=unobservable")
        return 1
    print(f"sigma_ms={est.sigma_ms:.1f}")
    print(f"latency_ms={est.latency_ms:.1f}")
    return 0


def add_commands(subparsers) -> None:
    """Register `estimate-latency`."""
    q = subparsers.add_parser("estimate-latency", help="the GNSS latency that makes repeated observations agree best",
                              description="Prints the estimate with its uncertainty; the last line is "
                              "latency_ms=VALUE, or latency_ms=unobservable (exit status 1) when the drive cannot "
                              "tell.")
    q.add_argument("--rig", required=True)
    q.add_argument("--track", required=True)
    q.add_argument("--clicks", required=True)
    q.add_argument("--min-ms", type=LATENCY_MS, default=-500.0)
    q.add_argument("--max-ms", type=LATENCY_MS, default=1000.0)
    q.set_defaults(func=cmd_estimate_latency)
