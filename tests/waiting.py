"""Wait for a condition, not for a time: `wait_until(cond, "what")` polls `cond()` and returns its first truthy
value as soon as it holds, or fails after a generous deadline (the suite must stay green on a loaded machine)
saying what it waited for. A normal module (not conftest.py) so tests import it by name: `from waiting import ...`.
"""

from __future__ import annotations

import time

DEADLINE_S = 30.0


def wait_until(cond, what: str, timeout_s: float = DEADLINE_S, interval_s: float = 0.02):
    """Poll `cond()` until it is truthy and return that value; AssertionError naming `what` after `timeout_s`."""
    end = time.monotonic() + timeout_s
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() >= end:
            raise AssertionError(f"waited {timeout_s:.0f} s for {what}")
        time.sleep(interval_s)
