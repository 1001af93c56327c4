"""The total deadline of one HTTP request: a watchdog that shuts the socket when the deadline passes.

The socket timeout only bounds each read, so a server dripping its headers or body a byte a second never trips
it. `new_session()` is a `requests.Session` whose connections register with the `Watchdog` of the request in
flight on this thread (`with Watchdog(seconds) as wd: session.get(...)`); when the deadline passes the watchdog
shuts the socket down, the blocked read returns at once, and the client (`geoloc.nvdb.client`) reports the
deadline (`wd.expired`).
"""

from __future__ import annotations

import socket
import threading

import requests
from requests.adapters import HTTPAdapter
from urllib3.connection import HTTPConnection, HTTPSConnection
from urllib3.connectionpool import HTTPConnectionPool, HTTPSConnectionPool

_ACTIVE = threading.local()  # the Watchdog of the request this thread has in flight


class Watchdog:
    """Shuts the socket of the request in flight when its total deadline passes.

    The socket timeout only bounds each read, so a server dripping one byte a second never trips it; shutting
    the socket down makes the blocked read return at once, and the client reports the deadline.
    """

    def __init__(self, seconds: float):
        self.expired = False
        self._conns: list = []
        self._lock = threading.Lock()
        self._timer = threading.Timer(max(seconds, 0.0), self._expire)
        self._timer.daemon = True

    def __enter__(self):
        _ACTIVE.watchdog = self
        self._timer.start()
        return self

    def __exit__(self, *exc):
        self._timer.cancel()
        _ACTIVE.watchdog = None
        return False

    def _expire(self):
        with self._lock:
            self.expired = True
            conns = list(self._conns)
        for c in conns:
            _shut(c)

    def attach(self, conn) -> None:
        """Watch `conn` (a urllib3 connection); shut it now if the deadline has already passed."""
        if conn is None:
            return
        with self._lock:
            self._conns.append(conn)
            expired = self.expired
        if expired:
            _shut(conn)


def _shut(conn) -> None:
    sock = getattr(conn, "sock", None)
    if sock is not None:
        try:
            sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass


def _watch(conn) -> None:
    wd = getattr(_ACTIVE, "watchdog", None)
    if wd is not None:
        wd.attach(conn)


class _Watched:
    """Mixed into urllib3's connection classes: every connect and request is watched (`_watch`)."""

    def connect(self):
        super().connect()
        _watch(self)

    def request(self, *args, **kwargs):
        _watch(self)
        return super().request(*args, **kwargs)


class _WatchedHTTPConnection(_Watched, HTTPConnection):
    pass


class _WatchedHTTPSConnection(_Watched, HTTPSConnection):
    pass


class _WatchedHTTPPool(HTTPConnectionPool):
    ConnectionCls = _WatchedHTTPConnection


class _WatchedHTTPSPool(HTTPSConnectionPool):
    ConnectionCls = _WatchedHTTPSConnection


class _WatchedAdapter(HTTPAdapter):
    """requests' adapter whose connections the request deadline can shut (headers dripped included)."""

    def init_poolmanager(self, *args, **kwargs):
        super().init_poolmanager(*args, **kwargs)
        self.poolmanager.pool_classes_by_scheme = {"http": _WatchedHTTPPool, "https": _WatchedHTTPSPool}


def new_session() -> requests.Session:
    s = requests.Session()
    a = _WatchedAdapter()
    s.mount("http://", a)
    s.mount("https://", a)
    return s

