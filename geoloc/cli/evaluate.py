"""`geoloc evaluate --estimates OUT.csv --truth TRUTH.csv [--out ERRORS.csv]`: estimates against truth.

Prints the per-row errors in metres, a `summary:` line and the errors per range bin on stdout; the work is in
`geoloc.evaluate`.
"""

from __future__ import annotations

import sys

from geoloc.cli.common import print_table, rounded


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
    print_table(rows[cols])
    print()
    print("summary: " + ", ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}"
                                  for k, v in summary.items()))
    if len(by_bin):
        print()
        print_table(by_bin)
    if args.out:
        write_csv_atomic(rounded(rows), args.out)
    return 0


def add_commands(subparsers) -> None:
    """Register `evaluate`."""
    q = subparsers.add_parser("evaluate", help="estimates vs truth: errors in metres and a summary")
    q.add_argument("--estimates", required=True)
    q.add_argument("--truth", required=True, help="CSV with object_id and lat, lon or e_utm33, n_utm33")
    q.add_argument("--out", help="per-row errors CSV")
    q.set_defaults(func=cmd_evaluate)
