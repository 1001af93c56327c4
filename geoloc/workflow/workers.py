"""The workflow's background threads: the 3D fusion refiner, the GIS publisher and the proposals worker.
Failures are logged (they leave the estimates and the store as they were), never raised into the caller."""


from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

log = logging.getLogger(__name__)


class _Worker:
    """What the workflow's two background threads share: one daemon thread started on first request, a condition
    guarding `_pending` (the requests), `_busy` and `_stopped`, the time of the last request (`_last`), waiting
    until requests settle, `wait_idle` and `stop`. Subclasses set `_pending` and write `_run`."""

    def __init__(self, name: str):
        self._name = name
        self._cond = threading.Condition()
        self._pending = set()
        self._last = 0.0  # time.monotonic() of the last request
        self._busy = False
        self._stopped = False
        self._thread: threading.Thread | None = None

    def _requested_locked(self) -> None:
        """Call with `_cond` held after adding a request: note its time, start the thread if needed, wake it."""
        self._last = time.monotonic()
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
            self._thread.start()
        self._cond.notify_all()

    def _wait_settled_locked(self, settle_s: float) -> bool:
        """Call with `_cond` held: wait for a request and then for `settle_s` without a newer one; False once
        stopped."""
        while True:
            if self._stopped:
                return False
            if self._pending:
                left = self._last + settle_s - time.monotonic()
                if left <= 0:
                    return True
                self._cond.wait(left)
            else:
                self._cond.wait()

    def _run(self) -> None:
        raise NotImplementedError

    def wait_idle(self, timeout_s: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: not self._pending and not self._busy, timeout=timeout_s)

    def stop(self, timeout_s: float = 10.0) -> None:
        """End the thread: nothing new starts, a proposals run in flight sees `cancel()` and returns, a 3D fit in
        flight finishes; waits up to `timeout_s` for it, so that no worker is inside OpenCV or the store when the
        caller closes the store or the interpreter exits (a native thread still running at exit can abort the
        process: "terminate called without an active exception")."""
        with self._cond:
            self._stopped = True
            self._pending.clear()
            self._cond.notify_all()
            thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)


class _Refiner(_Worker):
    """One background thread that runs `fn(object_ids)` for the objects queued since its last run (coalesced: a
    burst of clicks on one object costs one 3D fit). Started on first use; `stop` ends it."""

    SETTLE_S = 0.3  # wait this long after the last request: a burst of clicks costs one fit, not one per click

    def __init__(self, fn: Callable):
        super().__init__("geoloc-3d-fusion")
        self._fn = fn
        self._pending: set[int] = set()

    def queue(self, ids) -> None:
        with self._cond:
            if self._stopped:
                return
            if ids is None:
                self._pending.add(-1)  # -1: everything
            else:
                self._pending.update(int(i) for i in ids)
            self._requested_locked()

    def _run(self) -> None:
        while True:
            with self._cond:
                if not self._wait_settled_locked(self.SETTLE_S):
                    return
                ids = None if -1 in self._pending else sorted(self._pending)
                self._pending.clear()
                self._busy = True
            try:
                self._fn(ids)
            except Exception as exc:  # a failed 3D step leaves the ground-plane estimates in place
                log.exception("3D fusion failed: %s", exc)
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()

class _Publisher(_Refiner):
    """One background thread publishing the NVDB matches to a PostgreSQL store's GIS table, once changes settle."""

    SETTLE_S = 1.0

    def __init__(self, fn: Callable):
        super().__init__(fn)
        self._name = "geoloc-gis-publish"


class _Proposer(_Worker):
    """One background thread running `fn(object_id, analyst, cancel)` for queued objects, one at a time, oldest
    request first, once no request came for `settle_s` (while the analyst is clicking, clicks have the CPU). Any
    newer request makes the run in flight's `cancel()` True: a newer one for the same object replaces it, a run
    stopped for another object's click is queued again. Started on first use; `stop` ends it."""

    def __init__(self, fn: Callable, settle_s: float = 0.5):
        super().__init__("geoloc-proposals")
        self._fn = fn
        self.settle_s = settle_s
        self._pending: dict[int, str] = {}  # object id -> analyst (insertion order: oldest first)
        self._gen: dict[int, int] = {}
        self._tick = 0  # requests so far

    def queue(self, object_id: int, analyst: str = "") -> None:
        with self._cond:
            if self._stopped:
                return
            self._pending.pop(object_id, None)
            self._pending[object_id] = analyst
            self._gen[object_id] = self._gen.get(object_id, 0) + 1
            self._tick += 1
            self._requested_locked()

    def _next(self):
        """(object id, analyst, generation, tick) of the next run once requests settled; None when stopped."""
        with self._cond:
            if not self._wait_settled_locked(self.settle_s):
                return None
            oid = next(iter(self._pending))
            analyst = self._pending.pop(oid)
            self._busy = True
            return oid, analyst, self._gen[oid], self._tick

    def _run(self) -> None:
        while (job := self._next()) is not None:
            oid, analyst, gen, tick = job

            def cancel(oid=oid, gen=gen, tick=tick) -> bool:
                return self._stopped or self._tick != tick or self._gen.get(oid) != gen

            try:
                self._fn(oid, analyst, cancel)
            except Exception as exc:  # no proposals this time; the clicks and estimates are untouched
                log.exception("proposals for #%s failed: %s", oid, exc)
            finally:
                with self._cond:
                    self._busy = False
                    if not self._stopped and self._tick != tick and self._gen.get(oid) == gen \
                            and oid not in self._pending:
                        self._pending[oid] = analyst  # stopped for someone else's click: again, later
                    self._cond.notify_all()
