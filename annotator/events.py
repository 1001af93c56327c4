"""GUI callbacks that act only on a browser's own events, and the queue that runs one tab's clicks in order.

viser fires `on_update` also when Python sets a widget's value (then `event.client` is None); the app's controls must
react only to what an analyst did, or every programmatic refresh would loop back into an action.
"""

from __future__ import annotations

import collections
import logging
import threading


def from_client(fn, pass_event: bool = False):
    """Wrap `fn` (called as `fn(event)` with `pass_event`, else `fn()`) so it runs only for events from a browser."""

    def cb(event):
        if event.client is None:
            return None
        return fn(event) if pass_event else fn()

    return cb


def add_key_commands(gui, keys, target) -> list:
    """Register `keys` (rows of label, hotkey, modifier, shown key, method name) as viser commands calling
    `getattr(target, method)()`; a key this viser refuses is left out. Returns the command handles."""
    handles = []
    for label, key, mod, _shown, method in keys:
        try:
            h = gui.add_command(label, hotkey=key, modifier=mod)
        except (ValueError, TypeError, AttributeError):
            continue
        h.on_trigger(lambda e, method=method: getattr(target, method)())
        handles.append(h)
    return handles


class SerialQueue:
    """Run one tab's clicks one at a time, in the order they arrived, on a thread of the tab's own.

    viser hands every synchronous callback to a shared thread pool, so two clicks of one tab 30 ms apart can run at
    once and in either order: the second read the selection before the first had set it, and a burst of clicks
    made several objects. `put` is called from viser's event loop (an `async` callback, which viser awaits in
    message order), so the queue's order is the order the browser sent them; other tabs have queues of their own
    and stay concurrent. At most `limit` jobs wait: a flood beyond that is refused (`put` returns False)."""

    def __init__(self, name: str, limit: int = 256):
        self._name = name
        self._limit = limit
        self._jobs: collections.deque = collections.deque()
        self._cv = threading.Condition()
        self._busy = False
        self._stopped = False
        self._thread: threading.Thread | None = None

    def put(self, fn) -> bool:
        with self._cv:
            if self._stopped or len(self._jobs) >= self._limit:
                return False
            self._jobs.append(fn)
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
                self._thread.start()
            self._cv.notify_all()
            return True

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._jobs and not self._stopped:
                    self._cv.wait()
                if self._stopped:
                    return
                fn = self._jobs.popleft()
                self._busy = True
            try:
                fn()
            except Exception as exc:  # one failed click must not stop the tab's later ones
                logging.getLogger("annotator").exception("a queued click failed: %r", exc)
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()

    @property
    def pending(self) -> int:
        with self._cv:
            return len(self._jobs) + self._busy

    def wait_idle(self, timeout: float) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: not self._jobs and not self._busy, timeout=timeout)

    def stop(self) -> None:
        """Nothing new starts (a job in flight finishes; `wait_idle` waits for it)."""
        with self._cv:
            self._stopped = True
            self._jobs.clear()
            self._cv.notify_all()
