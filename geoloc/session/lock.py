"""session.lock: one server per session (an exclusive flock, plus PID, host and a heartbeat inside)."""

from __future__ import annotations

import fcntl
import json
import os
import socket
import threading
import time
from pathlib import Path

from geoloc.errors import InputError
from geoloc.session.errors import store_problem
from geoloc.session.schema import now_iso

LOCK_HEARTBEAT_S = 10.0
LOCK_STALE_S = 60.0


class SessionBusy(InputError):
    """Another live server holds the session."""


class SessionLock:
    """One server per session: `session.lock` holds an exclusive `flock` and says who holds it.

    The kernel drops an flock when its process dies (kill -9 included), so a lock left by a dead process on this
    host is taken over at once. The file also carries PID, host and a heartbeat (its mtime, touched every
    `LOCK_HEARTBEAT_S`): on a network file system where flock may not reach other hosts, a lock from another host
    that beat in the last `LOCK_STALE_S` seconds is refused too, and an older one is taken over as stale.
    """

    def __init__(self, session_dir, url: str = ""):
        self.path = Path(session_dir) / "session.lock"
        self.url = url
        self._fd: int | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.took_over: dict | None = None

    def _holder(self) -> dict:
        try:
            return json.loads(self.path.read_text(encoding="utf-8") or "{}")
        except (OSError, ValueError):
            return {}

    def acquire(self) -> SessionLock:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise InputError(f"cannot take the session lock: {store_problem(exc)}", str(self.path.parent)) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            h = self._holder()
            raise SessionBusy(
                f"this session is already open in another annotator (PID {h.get('pid', '?')} on host "
                f"{h.get('host', '?')}{', ' + h['url'] if h.get('url') else ''}, since {h.get('started', '?')}); "
                "use that one, or stop it first", str(self.path.parent)) from None
        h = self._holder()
        here = socket.gethostname()
        if h.get("host") and h.get("host") != here:
            try:
                age = time.time() - os.fstat(fd).st_mtime
            except OSError:
                age = LOCK_STALE_S + 1
            if age < LOCK_STALE_S:
                fcntl.flock(fd, fcntl.LOCK_UN)
                os.close(fd)
                raise SessionBusy(
                    f"this session is open on another host ({h.get('host')}, PID {h.get('pid', '?')}, lock "
                    f"refreshed {age:.0f} s ago); stop it there first", str(self.path.parent))
        if h.get("pid"):
            self.took_over = h  # a stale lock: its process is gone (or its host stopped beating)
        self._fd = fd
        try:
            self._write()
        except OSError as exc:
            self._fd = None
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)
            raise InputError(f"cannot take the session lock: {store_problem(exc)}", str(self.path.parent)) from None
        self._thread = threading.Thread(target=self._beat, name="session-lock-heartbeat", daemon=True)
        self._thread.start()
        return self

    def _write(self) -> None:
        info = {"pid": os.getpid(), "host": socket.gethostname(), "url": self.url, "started": now_iso()}
        data = (json.dumps(info) + "\n").encode()
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, data, 0)
        os.fsync(self._fd)

    def set_url(self, url: str) -> None:
        self.url = url
        if self._fd is not None:
            try:
                self._write()
            except OSError:  # the holder's URL is advice for the next one; the flock is what counts
                pass

    def _beat(self) -> None:
        while not self._stop.wait(LOCK_HEARTBEAT_S):
            try:
                os.utime(self.path)
            except OSError:
                pass

    def release(self) -> None:
        self._stop.set()
        if self._fd is not None:
            try:
                os.ftruncate(self._fd, 0)
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            finally:
                os.close(self._fd)
                self._fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()
