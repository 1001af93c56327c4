"""Frame delivery for one client: "latest wins", reduced size while scrubbing or playing, full frame when it stops.

`FramePump.request(frame, full)` never blocks: a worker thread renders only the newest request. A reduced
request (slider being dragged, or playback) is followed by the full-size frame once no newer request arrived for
`settle_s`. `Player` advances frames at real time (by the frames' own timestamps) until paused or at the end.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

log = logging.getLogger(__name__)


class FramePump:
    def __init__(self, render: Callable[[int, bool], None], settle_s: float = 0.25, name: str = "frame-pump"):
        self._render = render
        self.settle_s = settle_s
        self._cv = threading.Condition()
        self._want: tuple[int, bool] | None = None
        self._full_due: tuple[int, float] | None = None
        self._busy = False
        self._stop = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def request(self, frame: int, full: bool = True) -> None:
        with self._cv:
            self._want = (int(frame), bool(full))
            self._cv.notify_all()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._stop and self._want is None:
                    if self._full_due is not None:
                        frame, due = self._full_due
                        left = due - time.monotonic()
                        if left <= 0:
                            self._want = (frame, True)
                            break
                        self._cv.wait(left)
                    else:
                        self._cv.wait()
                if self._stop:
                    return
                frame, full = self._want
                self._want = None
                self._full_due = None if full else (frame, time.monotonic() + self.settle_s)
                self._busy = True
            try:
                self._render(frame, full)
            except Exception as exc:  # keep serving frames whatever one render did
                log.warning("rendering frame %s failed: %r", frame, exc)
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()

    def wait_idle(self, timeout: float = 5.0, include_settle: bool = True) -> bool:
        """Block until no request is pending or being rendered (and, by default, no full frame is due)."""
        end = time.monotonic() + timeout
        with self._cv:
            while self._busy or (not self._stop and (self._want is not None
                                                     or (include_settle and self._full_due is not None))):
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(min(left, 0.05))
        return True

    def stop(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()


class Player:
    """Real-time playback: `on_frame(i)` for the frame due at each tick; `on_end()` when the last is reached."""

    def __init__(self, t_us, on_frame: Callable[[int], None], on_end: Callable[[], None], fps_cap: float = 30.0,
                 clock: Callable[[], float] = time.monotonic):
        self.t_us = t_us
        self.clock = clock  # seconds; tests pass their own to check the timing without depending on the machine
        self.on_frame = on_frame
        self.on_end = on_end
        self.fps_cap = fps_cap
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def playing(self) -> bool:
        return self._thread is not None and self._thread.is_alive() and not self._stop.is_set()

    def start(self, frame: int) -> None:
        self.stop()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(int(frame), self._stop, self.clock()),
                                        daemon=True, name="player")
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()

    def _run(self, start: int, stop: threading.Event, t0_wall: float) -> None:
        import numpy as np

        t = self.t_us
        n = len(t)
        if start >= n - 1:
            start = 0
        t0 = int(t[start])
        last = start
        while not stop.wait(1.0 / self.fps_cap):
            due = t0 + int((self.clock() - t0_wall) * 1e6)
            i = int(np.searchsorted(t, due, side="right") - 1)
            i = min(max(i, start), n - 1)
            if i != last:
                last = i
                self.on_frame(i)
            if i >= n - 1:
                stop.set()
                self.on_end()
                return
