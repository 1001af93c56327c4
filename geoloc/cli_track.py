"""`geoloc track`: proposals for every clicked object from one click each (issue 12).

    geoloc track --recording R --clicks CLICKS.csv --out PROPOSALS.csv [--max-range 20] [--latency-ms L]

`add_commands(subparsers)` registers it with the `geoloc` parser (geoloc/cli.py).
"""

from __future__ import annotations


def add_commands(sub) -> None:
    """Register `track` (filled in by geoloc.assist's CLI work)."""
