"""NVDB (Nasjonal vegdatabank) sign objects: API Les V4 client, parsing, offline cache, V4-shaped data.

Client: `NvdbClient(base_url).fetch_objects(type_id, kartutsnitt=(minE, minN, maxE, maxN))` lists objects of
one type (95 Skiltpunkt, 96 Skiltplate) with `GET {base}/vegobjekter/api/v4/vegobjekter/{type}`, paging by
`metadata.neste` until a page returns nothing (the V4 end page repeats the previous cursor; any other
repeated cursor is an error, never an endless loop). Every request carries `X-Client`, `X-Kontaktperson`
(when given), one `X-Client-Session` UUID per run and `Accept: application/json`, a timeout, and goes
through a sliding-window rate limiter (at most `max_rps` requests in any 1 s window, no other delays).
429/502/503/504, timeouts and connection errors are retried with exponential backoff and jitter, honouring
`Retry-After`. Every failure is an `NvdbError` (an `InputError`) whose message names the URL and has the HTTP
status, the ProblemDetail title and detail and the `X-REQUEST-ID`.

Bounds (each a `NvdbClient` argument; a fetch ends with an `NvdbError` saying which one it hit):
* deadline: one request (connect, headers, whole body) takes at most `deadline_s` (60 s); `timeout_s` (30 s)
  bounds each read. A watchdog shuts the socket when the deadline passes, so a server dripping its headers or
  body a byte a second is cut off; a deadline hit is not retried.
* retry wait: the waits between the attempts of one request add up to at most `retry_wait_s` (60 s); a
  `Retry-After` beyond what is left is not waited (the error says so), and each wait is capped at
  `retry_after_max_s`.
* body: at most `max_body_bytes` (64 MiB) after decompression, read in chunks (`stream=True`); a bigger answer
  (a gzip bomb) is refused. Undecodable gzip/deflate, invalid JSON and JSON nested too deeply to read are errors.
* redirects: followed by hand, at most `max_redirects` (5); a redirect loop is named as one.
* page budget: per type, `objects_per_km2` (10,000) objects per km2 of kartutsnitt, at least `min_objects`
  (10,000), or the count the server reports in `metadata.antall` (plus one page of slack) when smaller; pages: that
  many objects at the page size plus the end page, never more than `max_pages` (100,000). A server handing out
  new cursors forever is stopped there.
* shape: every object part the parser reads is checked (`egenskaper` a list of objects with integer ids,
  `geometri` an object with a string `wkt`, relation lists, ...); a page with a badly shaped object is refused.

Parsing: `parse_objects(objects) -> DataFrame` with `SIGN_COLUMNS`, one row per object; positions in
EPSG:25833 (`e_utm33, n_utm33`), WGS84 (`lat, lon`) and NN2000 height `h` (NaN when NVDB says -999999). Both
WKT spellings (`POINT Z (` and V3's `POINT Z(`) are read, srid 4326 is latitude first. Plates (96) point to
their sign point (95) through relation 220004 (`parent_id`); points list their plates (`child_ids`, ids
joined by ";").

Cache: `fetch_to_cache(client, out_dir, types, bbox)` fetches everything into memory first, then writes the
raw pages (one JSON file per page, verbatim), `signs.csv` and last `query.json` (the query, base URL, fetch
time and page list), each atomically; a failed fetch writes nothing and leaves the previous cache as it was.
Without `refresh` a complete cache for the same query is reused offline. `load_cache(dir)` reads it back.

Test data: `build_v4_objects(signs)` turns a table of signs into real-looking V4 objects (type 95 points and
type 96 plates with relation 220004), `paginate_v4(objects, page_size, base_href)` cuts them into V4 pages.

Heights stay in NN2000 (EPSG:5973's vertical part); no geoid model is applied.
"""

from __future__ import annotations

import datetime as _dt
import email.utils
import hashlib
import json
import random
import re
import shutil
import socket
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import parse_qs, urljoin, urlsplit

import numpy as np
import pandas as pd
import requests
import urllib3
from requests.adapters import HTTPAdapter
from urllib3.connection import HTTPConnection, HTTPSConnection
from urllib3.connectionpool import HTTPConnectionPool, HTTPSConnectionPool

from geoloc import geodesy
from geoloc.errors import InputError
from geoloc.io import atomic_write_bytes, atomic_write_text

DEFAULT_BASE_URL = "https://nvdbapiles.atlas.vegvesen.no"
DEFAULT_X_CLIENT = "geoloc/0.1 (NTNU road-object geolocation)"
DEFAULT_INKLUDER = "metadata,egenskaper,geometri,lokasjon,relasjoner"
DEFAULT_SRID = 5973
RETRY_STATUSES = frozenset({429, 502, 503, 504})
# Bounds on every fetch (see the module docstring); each is a NvdbClient argument.
DEFAULT_DEADLINE_S = 60.0  # total time for one request: connect, headers and the whole body
DEFAULT_RETRY_WAIT_S = 60.0  # total time spent waiting between retries of one request
DEFAULT_MAX_BODY_BYTES = 64 * 1024 * 1024  # decompressed size of one answer
DEFAULT_MAX_REDIRECTS = 5
DEFAULT_OBJECTS_PER_KM2 = 10_000  # page budget: at most this many objects of one type per km2 of kartutsnitt ...
DEFAULT_MIN_OBJECTS = 10_000  # ... but never fewer than this many
DEFAULT_MAX_PAGES = 100_000  # absolute page cap (a query without kartutsnitt has only this)
_CHUNK = 64 * 1024

TYPE_SKILTPUNKT = 95
TYPE_SKILTPLATE = 96
TYPE_NAMES = {TYPE_SKILTPUNKT: "Skiltpunkt", TYPE_SKILTPLATE: "Skiltplate"}
REL_SKILTPLATE = 220004  # Skiltpunkt -> Skiltplate, "Assosierte Skiltplate" (KOMPOSISJON)
REL_SKILTPLATE_ASSOC = 200004  # the association inside that list
PROP_SKILTNUMMER = 5530
PROP_TEKST = 1910
PROP_ANSIKTSSIDE = 1894
PROP_GEOM = {TYPE_SKILTPUNKT: 4794, TYPE_SKILTPLATE: 4795}  # "Geometri, punkt"
UNKNOWN_HEIGHT = -999999.0

SIGN_COLUMNS = [
    "nvdb_id",
    "type_id",
    "versjon",
    "sist_modifisert",
    "egengeometri",
    "e_utm33",
    "n_utm33",
    "h",
    "lat",
    "lon",
    "skiltnummer",
    "tekst",
    "ansiktsside",
    "parent_id",
    "child_ids",
]
CACHE_FORMAT = "geoloc-nvdb-cache/1"

# One X-Client-Session per run (process); every client made in this run sends it unless told otherwise.
RUN_SESSION_ID = str(uuid.uuid4())


class NvdbError(InputError):
    """A failed NVDB request or an unusable answer (`status`, `title`, `detail`, `request_id`, `url`)."""

    def __init__(
        self,
        problem: str,
        url: str | None = None,
        status: int | None = None,
        title: str | None = None,
        detail: str | None = None,
        request_id: str | None = None,
    ):
        self.url = url
        self.status = status
        self.title = title
        self.detail = detail
        self.request_id = request_id
        super().__init__(problem, source=url)


# ----------------------------------------------------------------------------------------- coordinates


_TRANSFORMERS: dict[tuple[int, int], object] = {}


def _transform(src: int, dst: int, x, y):
    """pyproj with always_xy (lon, lat order for 4326); cached transformers."""
    from pyproj import Transformer

    key = (src, dst)
    if key not in _TRANSFORMERS:
        _TRANSFORMERS[key] = Transformer.from_crs(src, dst, always_xy=True)
    return _TRANSFORMERS[key].transform(np.asarray(x, float), np.asarray(y, float))


def _utm33_from_latlon(lat, lon):
    return geodesy.utm33_from_latlon(np.asarray(lat, float), np.asarray(lon, float))


def _latlon_from_utm33(e, n):
    return geodesy.latlon_from_utm33(np.asarray(e, float), np.asarray(n, float))


# ------------------------------------------------------------------------------------------ rate limit


class RateLimiter:
    """At most `max_calls` calls in any `window_s` window (sliding), waiting only when that would be exceeded.

    `margin_s` widens the window a little so that a server measuring arrival times (with its own scheduling
    jitter) never sees more than `max_calls` in one window.
    """

    def __init__(
        self,
        max_calls: int = 40,
        window_s: float = 1.0,
        margin_s: float = 0.02,
        clock=time.monotonic,
        sleep=time.sleep,
    ):
        if max_calls < 1:
            raise InputError(f"max requests per second must be at least 1, not {max_calls}", "NVDB client")
        self.max_calls = int(max_calls)
        self.window_s = float(window_s) + float(margin_s)
        self._clock = clock
        self._sleep = sleep
        self._times: deque[float] = deque()
        self._lock = threading.Lock()

    def acquire(self) -> float:
        """Block until a call is allowed; returns the time waited (s)."""
        waited = 0.0
        with self._lock:
            while True:
                now = self._clock()
                while self._times and now - self._times[0] >= self.window_s:
                    self._times.popleft()
                if len(self._times) < self.max_calls:
                    self._times.append(now)
                    return waited
                wait = self.window_s - (now - self._times[0])
                self._sleep(max(wait, 0.0))
                waited += max(wait, 0.0)


# ---------------------------------------------------------------------------------------------- client


@dataclass
class Page:
    """One fetched page: the request and the raw answer (bytes, verbatim) with its decoded JSON."""

    type_id: int
    url: str
    params: dict
    fetched_at: str
    body: bytes
    data: dict
    request_id: str | None = None

    @property
    def objects(self) -> list[dict]:
        return self.data["objekter"]


def _parse_retry_after(value: str | None) -> float | None:
    if not value:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=_dt.UTC)
    return max(0.0, (when - _dt.datetime.now(_dt.UTC)).total_seconds())


def _utc_now_iso() -> str:
    return _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def _first_line(exc) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _loads_answer(body: bytes, url: str, what: str, status=None, request_id=None):
    """json.loads for an NVDB answer; NvdbError (naming the URL) for invalid or too deeply nested JSON."""
    try:
        return json.loads(body)
    except RecursionError:
        raise NvdbError(
            f"NVDB answer is JSON nested too deeply to read ({len(body)} bytes, {what})", url, status,
            request_id=request_id,
        ) from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise NvdbError(
            f"NVDB answer is not valid JSON ({_first_line(exc)}; {len(body)} bytes, {what})", url, status,
            request_id=request_id,
        ) from None


def _describe_error_answer(resp: requests.Response) -> tuple[str, str | None, str | None]:
    """(one-line message, title, detail) for an HTTP error answer, from its ProblemDetail when it has one."""
    rid = resp.headers.get("X-REQUEST-ID")
    title = detail = None
    try:
        body = json.loads(resp.content)
    except (ValueError, UnicodeDecodeError, RecursionError):
        body = None
    if isinstance(body, dict):
        title = body.get("title") if isinstance(body.get("title"), str) else None
        detail = body.get("detail") if isinstance(body.get("detail"), str) else None
        if detail is None and isinstance(body.get("message"), str):
            detail = body["message"]
    else:
        text = resp.content[:400].decode("utf-8", "replace").strip().replace("\n", " ")
        detail = text[:200] if text else None
    if title:
        title = " ".join(title.split())[:200]
    if detail:
        detail = " ".join(detail.split())[:300]
    reason = title or resp.reason or ""
    msg = f"NVDB answered HTTP {resp.status_code}"
    if reason:
        msg += f" {reason}"
    if detail and detail != reason:
        msg += f": {detail}"
    msg += f" (X-REQUEST-ID {rid or 'not given'})"
    return msg, title, detail


# ------------------------------------------------------------------------------------- request deadline

_ACTIVE = threading.local()  # the _Watchdog of the request this thread has in flight


class _Watchdog:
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


class _WatchedHTTPConnection(HTTPConnection):
    def connect(self):
        super().connect()
        _watch(self)

    def request(self, *args, **kwargs):
        _watch(self)
        return super().request(*args, **kwargs)


class _WatchedHTTPSConnection(HTTPSConnection):
    def connect(self):
        super().connect()
        _watch(self)

    def request(self, *args, **kwargs):
        _watch(self)
        return super().request(*args, **kwargs)


class _WatchedHTTPPool(HTTPConnectionPool):
    ConnectionCls = _WatchedHTTPConnection


class _WatchedHTTPSPool(HTTPSConnectionPool):
    ConnectionCls = _WatchedHTTPSConnection


class _WatchedAdapter(HTTPAdapter):
    """requests' adapter whose connections the request deadline can shut (headers dripped included)."""

    def init_poolmanager(self, *args, **kwargs):
        super().init_poolmanager(*args, **kwargs)
        self.poolmanager.pool_classes_by_scheme = {"http": _WatchedHTTPPool, "https": _WatchedHTTPSPool}


def _new_session() -> requests.Session:
    s = requests.Session()
    a = _WatchedAdapter()
    s.mount("http://", a)
    s.mount("https://", a)
    return s


@dataclass
class _Transient:
    """A failed attempt worth retrying."""

    problem: str
    status: int | None = None
    request_id: str | None = None
    retry_after: float | None = None


def _mib(n: int) -> str:
    return f"{n / (1024 * 1024):g} MiB"


class NvdbClient:
    """NVDB API Les V4 client (read only). See the module docstring for the behaviour and its bounds.

    `timeout_s` bounds connecting and each read; `deadline_s` the whole of one request (connect, headers, body);
    `max_body_bytes` the decompressed size of one answer; `max_redirects` the redirects followed per request.
    `max_retries` is the number of retries after the first attempt; `backoff_s` the first backoff (doubling,
    with jitter, capped at `backoff_max_s`); a `Retry-After` answer is waited at least that long (capped at
    `retry_after_max_s`), and all waits between the attempts of one request together stay within `retry_wait_s`:
    a retry that would need more is not made. Paging stops after the page budget (`objects_per_km2`,
    `min_objects`, `max_pages`). `session` may be any `requests.Session` (without this module's adapter the
    deadline is checked between body chunks only).
    """

    def __init__(
        self,
        base_url: str = DEFAULT_BASE_URL,
        x_client: str = DEFAULT_X_CLIENT,
        contact: str | None = None,
        timeout_s: float = 30.0,
        max_rps: int = 40,
        max_retries: int = 5,
        session: requests.Session | None = None,
        backoff_s: float = 0.5,
        backoff_max_s: float = 30.0,
        retry_after_max_s: float = 120.0,
        session_id: str | None = None,
        max_pages: int = DEFAULT_MAX_PAGES,
        sleep: Callable[[float], None] = time.sleep,
        notify: Callable[[str], None] | None = None,
        deadline_s: float = DEFAULT_DEADLINE_S,
        retry_wait_s: float = DEFAULT_RETRY_WAIT_S,
        max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
        max_redirects: int = DEFAULT_MAX_REDIRECTS,
        objects_per_km2: float = DEFAULT_OBJECTS_PER_KM2,
        min_objects: int = DEFAULT_MIN_OBJECTS,
    ):
        if not base_url or not re.match(r"^https?://", base_url):
            raise InputError(f"NVDB base URL must start with http:// or https://, not {base_url!r}", "NVDB client")
        if not x_client or not x_client.strip():
            raise InputError("X-Client must not be empty (NVDB refuses requests without it)", "NVDB client")
        for name, v in (("timeout", timeout_s), ("deadline", deadline_s), ("body cap", max_body_bytes)):
            if not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
                raise InputError(f"{name} must be a positive number, not {v}", "NVDB client")
        for name, v in (("retry wait budget", retry_wait_s), ("max redirects", max_redirects)):
            if not (isinstance(v, int | float) and np.isfinite(v) and v >= 0):
                raise InputError(f"{name} must be a number >= 0, not {v}", "NVDB client")
        if max_pages < 1 or min_objects < 1 or objects_per_km2 <= 0:
            raise InputError("the page budget (max_pages, min_objects, objects_per_km2) must be positive", "NVDB")
        self.base_url = base_url.rstrip("/")
        self.x_client = x_client.strip()
        self.contact = contact.strip() if contact else None
        self.timeout_s = float(timeout_s)
        self.deadline_s = float(deadline_s)
        self.retry_wait_s = float(retry_wait_s)
        self.max_body_bytes = int(max_body_bytes)
        self.max_redirects = int(max_redirects)
        self.max_retries = max(0, int(max_retries))
        self.backoff_s = float(backoff_s)
        self.backoff_max_s = float(backoff_max_s)
        self.retry_after_max_s = float(retry_after_max_s)
        self.session_id = session_id or RUN_SESSION_ID
        self.max_pages = int(max_pages)
        self.objects_per_km2 = float(objects_per_km2)
        self.min_objects = int(min_objects)
        self.session = session if session is not None else _new_session()
        self.limiter = RateLimiter(max_rps, 1.0)
        self._sleep = sleep
        self.notify = notify
        self.requests_sent = 0
        self.retries = 0

    # ---------------------------------------------------------------------------------------------- basics

    @property
    def headers(self) -> dict[str, str]:
        h = {"X-Client": self.x_client, "X-Client-Session": self.session_id, "Accept": "application/json"}
        if self.contact:
            h["X-Kontaktperson"] = self.contact
        return h

    def objects_url(self, type_id: int) -> str:
        base = self.base_url
        if base.endswith("/vegobjekter/api/v4"):
            return f"{base}/vegobjekter/{int(type_id)}"
        return f"{base}/vegobjekter/api/v4/vegobjekter/{int(type_id)}"

    def _backoff(self, attempt: int, retry_after: float | None) -> float:
        base = min(self.backoff_max_s, self.backoff_s * (2**attempt))
        delay = base / 2 + random.uniform(0, base / 2)
        if retry_after is not None:
            delay = max(delay, min(retry_after, self.retry_after_max_s) + random.uniform(0, 0.1 * self.backoff_s))
        return delay

    def get(self, url: str, params: dict | None = None) -> requests.Response:
        """GET with rate limit, deadline, body cap and bounded retries; a 2xx response (body read) or NvdbError."""
        try:
            full = requests.Request("GET", url, params=params).prepare().url
        except requests.RequestException as exc:
            raise NvdbError(f"not a usable URL ({type(exc).__name__}: {_first_line(exc)})", url) from None
        attempts = self.max_retries + 1
        waited = 0.0
        last = _Transient("no attempt made")
        stop = ""
        n = 0
        for attempt in range(attempts):
            self.limiter.acquire()
            self.requests_sent += 1
            n += 1
            result = self._attempt(full)
            if isinstance(result, requests.Response):
                return result
            last = result
            if attempt + 1 >= attempts:
                break
            delay = self._backoff(attempt, last.retry_after)
            left = self.retry_wait_s - waited
            if last.retry_after is not None and min(last.retry_after, self.retry_after_max_s) > left:
                stop = (
                    f"; NVDB asked to wait {last.retry_after:g} s (Retry-After), more than the "
                    f"{max(left, 0.0):.1f} s left of the {self.retry_wait_s:g} s retry wait budget: not retried"
                )
                break
            if left <= 0:
                stop = f"; the {self.retry_wait_s:g} s retry wait budget is used up: not retried"
                break
            delay = min(delay, left)
            self.retries += 1
            if self.notify is not None:
                self.notify(f"nvdb: {last.problem}; retry {attempt + 1} of {self.max_retries} in {delay:.1f} s")
            self._sleep(delay)
            waited += delay
        raise NvdbError(
            f"NVDB request failed after {n} attempt(s): {last.problem}{stop}", full, last.status,
            request_id=last.request_id,
        )

    def _attempt(self, url: str) -> requests.Response | _Transient:
        """One request (redirects followed by hand, at most `max_redirects`) within `deadline_s`."""
        t_end = time.monotonic() + self.deadline_s
        seen = [url]
        with _Watchdog(self.deadline_s) as wd:
            for _hop in range(self.max_redirects + 1):
                left = max(t_end - time.monotonic(), 0.001)
                t = min(self.timeout_s, left)
                try:
                    resp = self.session.get(
                        url, headers=self.headers, timeout=(t, t), stream=True, allow_redirects=False
                    )
                except requests.Timeout:
                    if wd.expired:
                        raise self._deadline_error(url) from None
                    return _Transient(f"no answer within the {self.timeout_s:g} s timeout")
                except (requests.ConnectionError, requests.exceptions.ChunkedEncodingError) as exc:
                    if wd.expired:
                        raise self._deadline_error(url) from None
                    return _Transient(f"connection failed ({type(exc).__name__}: {_first_line(exc)[:160]})")
                except requests.RequestException as exc:
                    raise NvdbError(f"request failed ({type(exc).__name__}: {_first_line(exc)[:160]})", url) from None
                if resp.is_redirect:
                    loc = resp.headers.get("Location", "")
                    resp.close()
                    nxt = urljoin(url, loc)
                    if urlsplit(nxt).scheme not in ("http", "https"):
                        raise NvdbError(f"NVDB redirected to {loc[:200]!r}, not an http(s) URL", url, resp.status_code)
                    if nxt in seen:
                        raise NvdbError(
                            f"redirect loop: after {len(seen) - 1} redirect(s) NVDB sent the client back to {nxt} "
                            f"(HTTP {resp.status_code}); stopped",
                            seen[0],
                            resp.status_code,
                        )
                    seen.append(nxt)
                    url = nxt
                    continue
                wd.attach(getattr(resp.raw, "connection", None) or getattr(resp.raw, "_connection", None))
                body = self._read_body(resp, url, wd, t_end)
                if isinstance(body, _Transient):
                    return body
                resp._content = body
                resp._content_consumed = True
                if 200 <= resp.status_code < 300:
                    return resp
                msg, title, detail = _describe_error_answer(resp)
                rid = resp.headers.get("X-REQUEST-ID")
                if resp.status_code not in RETRY_STATUSES:
                    raise NvdbError(msg, resp.url, resp.status_code, title, detail, rid)
                return _Transient(msg, resp.status_code, rid, _parse_retry_after(resp.headers.get("Retry-After")))
        raise NvdbError(
            f"more than {self.max_redirects} redirects (the last to {seen[-1]}); stopped", seen[0]
        )

    def _deadline_error(self, url: str) -> NvdbError:
        return NvdbError(
            f"no complete answer within the {self.deadline_s:g} s deadline for one request "
            "(the server is too slow or drips its answer); not retried",
            url,
        )

    def _read_body(self, resp: requests.Response, url: str, wd: _Watchdog, t_end: float) -> bytes | _Transient:
        """The decompressed body, read in chunks: at most `max_body_bytes`, before the deadline."""
        cap = self.max_body_bytes
        rid = resp.headers.get("X-REQUEST-ID")
        rid_txt = f"X-REQUEST-ID {rid or 'not given'}"
        enc = resp.headers.get("Content-Encoding", "").strip().lower()
        too_big = NvdbError(
            f"the answer is larger than the {_mib(cap)} cap on one (decompressed) body; refused ({rid_txt})",
            url,
            resp.status_code,
            request_id=rid,
        )
        cl = resp.headers.get("Content-Length", "").strip()
        buf = bytearray()
        try:
            if cl.isdigit() and int(cl) > cap and enc in ("", "identity"):
                raise too_big
            while True:
                chunk = resp.raw.read(_CHUNK, decode_content=True)
                if wd.expired or time.monotonic() > t_end:
                    raise self._deadline_error(url)
                if not chunk:
                    break
                buf += chunk
                if len(buf) > cap:
                    raise too_big
        except urllib3.exceptions.DecodeError as exc:
            if wd.expired:
                raise self._deadline_error(url) from None
            why = next((str(a) for a in exc.args if isinstance(a, Exception)), _first_line(exc))
            raise NvdbError(
                f"the answer is not valid {enc or 'encoded'} data (Content-Encoding {enc or 'none'}: "
                f"{why[:120]}; {rid_txt})",
                url,
                resp.status_code,
                request_id=rid,
            ) from None
        except (urllib3.exceptions.HTTPError, requests.RequestException, OSError) as exc:
            if wd.expired:
                raise self._deadline_error(url) from None
            if isinstance(exc, urllib3.exceptions.ReadTimeoutError | TimeoutError):
                return _Transient(f"no answer within the {self.timeout_s:g} s timeout", resp.status_code, rid)
            return _Transient(
                f"connection failed while reading the answer ({type(exc).__name__}: {_first_line(exc)[:160]})",
                resp.status_code,
                rid,
            )
        finally:
            resp.close()
        return bytes(buf)

    def get_json(self, url: str, params: dict | None = None) -> tuple[dict | list, requests.Response]:
        resp = self.get(url, params)
        rid = resp.headers.get("X-REQUEST-ID")
        data = _loads_answer(resp.content, resp.url, f"X-REQUEST-ID {rid or 'not given'}", resp.status_code, rid)
        return data, resp


    # ---------------------------------------------------------------------------------------------- paging

    def iter_pages(
        self,
        type_id: int,
        kartutsnitt: Sequence[float] | None = None,
        srid: int | str = DEFAULT_SRID,
        inkluder: str = DEFAULT_INKLUDER,
        antall: int | None = None,
        params: dict | None = None,
        progress: Callable[[str], None] | None = None,
    ) -> Iterator[Page]:
        """Every page for one object type, the final empty page included. Raises NvdbError on any bad page."""
        url = self.objects_url(type_id)
        base = {"srid": str(srid), "inkluder": inkluder}
        if kartutsnitt is not None:
            base["kartutsnitt"] = format_bbox(kartutsnitt)
        if antall is not None:
            base["antall"] = str(int(antall))
        base.update(params or {})
        cursors: set[str] = set()
        ids: set[int] = set()
        start = None
        n_total = 0
        area = _bbox_area_km2(kartutsnitt, srid) if kartutsnitt is not None else None
        budget = _Budget(self, area, None if antall is None else int(antall))
        for page_no in range(1, self.max_pages + 2):
            if page_no > budget.pages:
                raise NvdbError(
                    f"type {type_id}: NVDB kept handing out new paging cursors: more than {budget.pages} pages "
                    f"({n_total} objects), the page budget {budget.why}; stopped",
                    url,
                )
            q = dict(base)
            if start is not None:
                q["start"] = start
            data, resp = self.get_json(url, q)
            rid = resp.headers.get("X-REQUEST-ID")
            where = f"type {type_id} page {page_no} (X-REQUEST-ID {rid or 'not given'})"
            objs = _check_page(data, resp.url, where)
            if page_no == 1:
                budget.first_page(data["metadata"], len(objs))
            token = _next_cursor(data) if objs else None
            if token is not None and (token in cursors or token == start):
                raise NvdbError(
                    f"{where}: NVDB repeated the paging cursor {token!r} on a page with {len(objs)} objects; "
                    "stopped instead of looping forever",
                    resp.url,
                    request_id=rid,
                )
            for o in objs:
                oid = o["id"]
                if oid in ids:
                    raise NvdbError(f"{where}: object {oid} came twice; the paging is broken", resp.url, request_id=rid)
                ids.add(oid)
            n_total += len(objs)
            if n_total > budget.objects:
                raise NvdbError(
                    f"{where}: {n_total} objects of type {type_id} so far, more than {budget.objects}, "
                    f"the budget {budget.why}; stopped",
                    resp.url,
                    request_id=rid,
                )
            page = Page(int(type_id), resp.url, q, _utc_now_iso(), resp.content, data, rid)
            if progress is not None:
                progress(
                    f"nvdb: type {type_id} ({TYPE_NAMES.get(int(type_id), '?')}) page {page_no}: "
                    f"{len(objs)} objects, {n_total} in all"
                )
            yield page
            if not objs or token is None:  # the V4 end page (no objects), or no next page announced
                return
            cursors.add(token)
            start = token

    def fetch_pages(
        self,
        type_id: int,
        kartutsnitt=None,
        srid=DEFAULT_SRID,
        inkluder=DEFAULT_INKLUDER,
        antall=None,
        progress=None,
    ) -> list[Page]:
        return list(self.iter_pages(type_id, kartutsnitt, srid, inkluder, antall, progress=progress))

    def fetch_objects(
        self,
        type_id: int,
        kartutsnitt: Sequence[float] | None = None,
        srid: int | str = DEFAULT_SRID,
        inkluder: str = DEFAULT_INKLUDER,
        antall: int | None = None,
        progress: Callable[[str], None] | None = None,
    ) -> list[dict]:
        """All objects of `type_id` overlapping `kartutsnitt` (minE, minN, maxE, maxN in `srid`)."""
        out: list[dict] = []
        for page in self.iter_pages(type_id, kartutsnitt, srid, inkluder, antall, progress=progress):
            out.extend(page.objects)
        return out


def _bbox_area_km2(bbox: Sequence[float], srid) -> float:
    """The kartutsnitt's area in km2 (metres for UTM srids; degrees taken as 111 km, an upper bound, for 4326)."""
    b = [float(v) for v in bbox]
    w, h = abs(b[2] - b[0]), abs(b[3] - b[1])
    try:
        code = _srid_code(srid)
    except ValueError:
        code = DEFAULT_SRID
    if code == 4326:
        return w * h * 111.32**2
    return w * h / 1e6


class _Budget:
    """How many objects and pages one type's paging may take.

    From the box: `objects_per_km2` per km2 of kartutsnitt, at least `min_objects`; tightened to the count the
    server reports (`metadata.antall` on the first page) when it reports one. Pages: that many objects at the
    page size (the `antall` asked for, else the server's `sidestørrelse`) plus the end page, at most `max_pages`.
    """

    def __init__(self, client: NvdbClient, area_km2: float | None, antall: int | None):
        self.client = client
        self.per_page = antall if antall and antall > 0 else None
        if area_km2 is None:
            self.objects = _UNBOUNDED
            self.why = f"(max_pages {client.max_pages}, no kartutsnitt to derive one from)"
        else:
            self.objects = max(client.min_objects, int(np.ceil(area_km2 * client.objects_per_km2)))
            self.why = (
                f"derived from the {area_km2:.3g} km2 kartutsnitt ({client.objects_per_km2:g} objects per km2, "
                f"at least {client.min_objects})"
            )
        self.pages = client.max_pages if area_km2 is None else self._pages()

    def _pages(self) -> int:
        per = self.per_page or PAGE_SIZE_ASSUMED
        return int(min(self.client.max_pages, -(-self.objects // max(per, 1)) + 1))

    def first_page(self, md: dict, n: int) -> None:
        size = md.get("sidestørrelse", md.get("sidestorrelse"))
        if self.per_page is None and _is_int(size) and size > 0:
            self.per_page = int(size)
        total = md.get("antall")
        if _is_int(total) and total >= 0:
            slack = max(self.per_page or n, 10)  # objects added while paging
            if total + slack < self.objects:
                self.objects = int(total) + slack
                self.why = f"from the {total} objects NVDB reported (metadata.antall) plus {slack}"
        if self.objects < _UNBOUNDED:
            self.pages = self._pages()


_UNBOUNDED = 10**12
PAGE_SIZE_ASSUMED = 1000  # V4's page size cap, used for the page budget when neither antall nor sidestørrelse is known


def format_bbox(bbox: Sequence[float]) -> str:
    b = [float(v) for v in bbox]
    if len(b) != 4 or not all(np.isfinite(b)):
        raise InputError(f"a bounding box needs 4 finite numbers minE,minN,maxE,maxN, not {bbox!r}", "kartutsnitt")
    if b[0] >= b[2] or b[1] >= b[3]:
        raise InputError(f"bounding box {b} is empty: need minE < maxE and minN < maxN", "kartutsnitt")
    return ",".join(f"{v:.3f}".rstrip("0").rstrip(".") for v in b)


def parse_bbox(text: str) -> tuple[float, float, float, float]:
    parts = [p.strip() for p in str(text).split(",")]
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise InputError(f"bounding box {text!r} is not 4 numbers minE,minN,maxE,maxN", "--bbox") from None
    if len(vals) != 4:
        raise InputError(f"bounding box {text!r} has {len(vals)} numbers, not 4 (minE,minN,maxE,maxN)", "--bbox")
    format_bbox(vals)
    return tuple(vals)  # type: ignore[return-value]


def _check_page(data, url: str, where: str) -> list[dict]:
    if not isinstance(data, dict):
        raise NvdbError(f"{where}: the answer is a JSON {type(data).__name__}, not an object with 'objekter'", url)
    objs = data.get("objekter")
    if not isinstance(objs, list):
        raise NvdbError(
            f"{where}: the page has no 'objekter' list (keys: {', '.join(map(str, data)) or 'none'}); "
            "the API schema may have changed",
            url,
        )
    md = data.get("metadata")
    if not isinstance(md, dict) or not isinstance(md.get("returnert"), int):
        raise NvdbError(f"{where}: the page has no metadata.returnert; the API schema may have changed", url)
    if md["returnert"] != len(objs):
        raise NvdbError(f"{where}: metadata.returnert is {md['returnert']} but the page holds {len(objs)} objects", url)
    for i, o in enumerate(objs):
        if not isinstance(o, dict) or not _is_int(o.get("id")):
            raise NvdbError(f"{where}: object #{i + 1} has no integer 'id'", url)
        problem = _object_problem(o)
        if problem:
            raise NvdbError(f"{where}: object {o['id']} (#{i + 1}): {problem}; refused", url)
    return objs


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _kind(v) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean", type(None): "null"}.get(
        type(v), f"a {type(v).__name__}"
    )


_VALUE_PROPS = (PROP_SKILTNUMMER, PROP_TEKST, PROP_ANSIKTSSIDE, *PROP_GEOM.values())


def _object_problem(o: dict) -> str | None:
    """What is wrong with the shape of the parts of one object that `parse_objects` reads, or None.

    Keys may be missing or null; when present they must have the V4 shape (egenskaper a list of objects with
    an integer id, geometri an object with a string wkt, relations lists of objects with id lists, ...).
    """

    def want(v, types, name: str, what: str) -> str | None:
        if v is None or (isinstance(v, types) and (types is bool or not isinstance(v, bool))):
            return None
        return f"'{name}' is {_kind(v)}, not {what}"

    md = o.get("metadata")
    if bad := want(md, dict, "metadata", "an object"):
        return bad
    md = md or {}
    t = md.get("type")
    if t is not None and not (isinstance(t, dict) and _is_int(t.get("id"))):
        return f"'metadata.type' is {_kind(t)} without an integer 'id'"
    if (bad := want(md.get("versjon"), int, "metadata.versjon", "an integer")) or (
        bad := want(md.get("sist_modifisert"), str, "metadata.sist_modifisert", "a string")
    ):
        return bad
    if bad := want(o.get("href"), str, "href", "a string"):
        return bad
    eg = o.get("egenskaper")
    if bad := want(eg, list, "egenskaper", "a list"):
        return bad
    for j, p in enumerate(eg or []):
        if not isinstance(p, dict) or not _is_int(p.get("id")):
            return f"'egenskaper[{j}]' is {_kind(p)}, not an object with an integer 'id'"
        verdi = p.get("verdi")
        if p["id"] in _VALUE_PROPS and (bad := want(verdi, str | int | float, f"egenskaper[{j}].verdi", "text")):
            return bad
    geo = o.get("geometri")
    if bad := want(geo, dict, "geometri", "an object"):
        return bad
    lok = o.get("lokasjon")
    if bad := want(lok, dict, "lokasjon", "an object"):
        return bad
    lgeo = (lok or {}).get("geometri")
    if bad := want(lgeo, dict, "lokasjon.geometri", "an object"):
        return bad
    for name, g in (("geometri", geo), ("lokasjon.geometri", lgeo)):
        if g is None:
            continue
        if (bad := want(g.get("wkt"), str, f"{name}.wkt", "a string")) or (
            bad := want(g.get("srid"), int | str, f"{name}.srid", "a number")
        ):
            return bad
    if bad := want((geo or {}).get("egengeometri"), bool, "geometri.egengeometri", "true or false"):
        return bad
    rel = o.get("relasjoner")
    if bad := want(rel, dict, "relasjoner", "an object"):
        return bad
    for side in ("foreldre", "barn"):
        lst = (rel or {}).get(side)
        if bad := want(lst, list, f"relasjoner.{side}", "a list"):
            return bad
        for j, r in enumerate(lst or []):
            name = f"relasjoner.{side}[{j}]"
            if not isinstance(r, dict):
                return f"'{name}' is {_kind(r)}, not an object"
            if bad := want(r.get("type"), dict, f"{name}.type", "an object"):
                return bad
            vo = r.get("vegobjekter")
            if bad := want(vo, list, f"{name}.vegobjekter", "a list"):
                return bad
            for v in vo or []:
                if not (_is_int(v) or isinstance(v, dict) and _is_int(v.get("id"))):
                    return f"'{name}.vegobjekter' holds {_kind(v)}, not an object id"
    return None


def _next_cursor(data: dict) -> str | None:
    neste = (data.get("metadata") or {}).get("neste")
    if not isinstance(neste, dict):
        return None
    token = neste.get("start")
    if token:
        return str(token)
    href = neste.get("href")
    if href:
        vals = parse_qs(urlsplit(href).query).get("start")
        if vals:
            return vals[0]
    return None


# --------------------------------------------------------------------------------------------- parsing

_WKT_POINT = re.compile(
    r"^\s*POINT\s*(?P<dim>ZM|Z|M)?\s*\(\s*(?P<a>[-+0-9.eE]+)\s+(?P<b>[-+0-9.eE]+)(?:\s+(?P<c>[-+0-9.eE]+))?"
    r"(?:\s+(?P<d>[-+0-9.eE]+))?\s*\)\s*$",
    re.IGNORECASE,
)
_HREF_TYPE = re.compile(r"/vegobjekter/(\d+)/(\d+)(?:/(\d+))?/?$")
_SRID_ALIASES = {
    "UTM33": 5973,
    "UTM32": 5972,
    "UTM35": 5975,
    "WGS84": 4326,
    "25833": 5973,
    "25832": 5972,
    "25835": 5975,
}


def parse_wkt_point(wkt: str) -> tuple[float, float, float]:
    """(first, second, height) of a WKT point; height NaN when absent or -999999. ValueError otherwise."""
    m = _WKT_POINT.match(wkt or "")
    if not m:
        raise ValueError(f"not a WKT point: {str(wkt)[:80]!r}")
    a, b = float(m["a"]), float(m["b"])
    dim = (m["dim"] or "").upper()
    c = m["c"] if dim in ("Z", "ZM") or (dim == "" and m["c"] is not None) else None
    h = float(c) if c is not None else float("nan")
    if h <= UNKNOWN_HEIGHT + 0.5:
        h = float("nan")
    return a, b, h


def _srid_code(srid) -> int:
    if srid is None:
        return DEFAULT_SRID
    s = str(srid).strip().upper()
    if s in _SRID_ALIASES:
        return _SRID_ALIASES[s]
    try:
        return int(s)
    except ValueError:
        raise ValueError(f"unknown srid {srid!r}") from None


def sign_code(skiltnummer_verdi) -> str:
    """The sign code: the first word of property 5530's value ("362.50 - Fartsgrense 50 km/t" -> "362.50")."""
    if skiltnummer_verdi is None:
        return ""
    s = str(skiltnummer_verdi).strip()
    return s.split()[0] if s else ""


def _relation_ids(entry) -> list[int]:
    vals = entry.get("vegobjekter") or []
    out = []
    for v in vals:
        if isinstance(v, dict):
            v = v.get("id")
        if v is not None:
            out.append(int(v))
    return out


def _is_plate_relation(entry, other_type: int) -> bool:
    t = (entry.get("type") or {}).get("id")
    return t == other_type or entry.get("listeid") == REL_SKILTPLATE or entry.get("id") == REL_SKILTPLATE


def parse_objects(objects: Iterable[dict], type_id: int | None = None, source: str = "NVDB objects") -> pd.DataFrame:
    """NVDB vegobjekter (V4 or V3 JSON dicts) -> DataFrame with `SIGN_COLUMNS`, one row per object.

    `type_id` is used for objects that carry neither `metadata.type.id` nor a type in their `href`.
    Raises InputError naming the object for an object without id, type or point geometry.
    """
    rows_id, rows_type, rows_ver, rows_mod, rows_egen = [], [], [], [], []
    xs, ys, hs, srids = [], [], [], []
    codes, texts, faces, parents, children = [], [], [], [], []
    for i, o in enumerate(objects):
        if not isinstance(o, dict) or o.get("id") is None:
            raise InputError("object has no 'id'", source, f"object #{i + 1}")
        try:
            oid = int(o["id"])
        except (TypeError, ValueError):
            raise InputError(f"object id {o.get('id')!r} is not an integer", source, f"object #{i + 1}") from None
        problem = _object_problem(o)
        if problem:
            raise InputError(problem, source, f"id {oid}")
        md = o.get("metadata") or {}
        href_m = _HREF_TYPE.search(str(o.get("href") or ""))
        tid = (md.get("type") or {}).get("id")
        if tid is None and href_m:
            tid = int(href_m.group(1))
        if tid is None:
            tid = type_id
        if tid is None:
            raise InputError("object has no type (no metadata.type.id, no type in its href)", source, f"id {oid}")
        tid = int(tid)
        ver = md.get("versjon")
        if ver is None and href_m and href_m.group(3):
            ver = int(href_m.group(3))
        props = {}
        for p in o.get("egenskaper") or []:
            if isinstance(p, dict) and "id" in p:
                props[p["id"]] = p
        geo = o.get("geometri")
        wkt = srid = None
        egen = None
        if isinstance(geo, dict) and geo.get("wkt"):
            wkt, srid, egen = geo.get("wkt"), geo.get("srid"), geo.get("egengeometri")
        else:
            gp = props.get(PROP_GEOM.get(tid, -1))
            loc_geo = (o.get("lokasjon") or {}).get("geometri") or {}
            if gp is not None and gp.get("verdi"):
                wkt, srid, egen = gp["verdi"], DEFAULT_SRID, True
            elif loc_geo.get("wkt"):
                wkt, srid = loc_geo["wkt"], loc_geo.get("srid")
        if wkt is None:
            raise InputError("object has no geometry (ask for inkluder=geometri)", source, f"id {oid}")
        try:
            a, b, h = parse_wkt_point(wkt)
            code = _srid_code(srid)
        except ValueError as exc:
            raise InputError(f"geometry: {exc}", source, f"id {oid}") from None
        parent = None
        kids: list[int] = []
        rel = o.get("relasjoner") or {}
        for r in rel.get("foreldre") or []:
            if isinstance(r, dict) and _is_plate_relation(r, TYPE_SKILTPUNKT) and tid == TYPE_SKILTPLATE:
                ids = _relation_ids(r)
                if ids:
                    parent = ids[0]
        for r in rel.get("barn") or []:
            if isinstance(r, dict) and _is_plate_relation(r, TYPE_SKILTPLATE) and tid == TYPE_SKILTPUNKT:
                kids.extend(_relation_ids(r))
        rows_id.append(oid)
        rows_type.append(tid)
        rows_ver.append(None if ver is None else int(ver))
        rows_mod.append(str(md.get("sist_modifisert") or ""))
        rows_egen.append(None if egen is None else bool(egen))
        xs.append(a)
        ys.append(b)
        hs.append(h)
        srids.append(code)
        codes.append(sign_code((props.get(PROP_SKILTNUMMER) or {}).get("verdi")))
        texts.append(str((props.get(PROP_TEKST) or {}).get("verdi") or ""))
        faces.append(str((props.get(PROP_ANSIKTSSIDE) or {}).get("verdi") or ""))
        parents.append(parent)
        children.append(kids)

    n = len(rows_id)
    x = np.asarray(xs, float)
    y = np.asarray(ys, float)
    sr = np.asarray(srids, dtype=np.int64)
    e = np.full(n, np.nan)
    nn = np.full(n, np.nan)
    lat = np.full(n, np.nan)
    lon = np.full(n, np.nan)
    for code in np.unique(sr):
        m = sr == code
        if code in (5973, 25833):
            e[m], nn[m] = x[m], y[m]
            lat[m], lon[m] = _latlon_from_utm33(x[m], y[m])
        elif code == 4326:  # NVDB writes latitude first
            lat[m], lon[m] = x[m], y[m]
            e[m], nn[m] = _utm33_from_latlon(x[m], y[m])
        else:
            src = {5972: 25832, 5975: 25835}.get(int(code), int(code))
            try:
                lo, la = _transform(src, 4326, x[m], y[m])
            except Exception as exc:  # pyproj.exceptions.CRSError and friends
                raise InputError(f"cannot transform srid {code}: {exc}", source) from None
            lat[m], lon[m] = la, lo
            e[m], nn[m] = _utm33_from_latlon(la, lo)

    df = pd.DataFrame(
        {
            "nvdb_id": np.asarray(rows_id, dtype=np.int64),
            "type_id": np.asarray(rows_type, dtype=np.int64),
            "versjon": pd.array(rows_ver, dtype="Int64"),
            "sist_modifisert": pd.array(rows_mod, dtype=str),
            "egengeometri": pd.array(rows_egen, dtype="boolean"),
            "e_utm33": e,
            "n_utm33": nn,
            "h": np.asarray(hs, float),
            "lat": lat,
            "lon": lon,
            "skiltnummer": pd.array(codes, dtype=str),
            "tekst": pd.array(texts, dtype=str),
            "ansiktsside": pd.array(faces, dtype=str),
            "parent_id": pd.array(parents, dtype="Int64"),
            "child_ids": pd.array([""] * n, dtype=str),
        }
    )
    _link_relations(df, children)
    return df


def _link_relations(df: pd.DataFrame, children: list[list[int]]) -> None:
    """Plates' parent_id from points' child lists, points' child_ids from plates' parent_id (in place)."""
    ids = df["nvdb_id"].to_numpy()
    types = df["type_id"].to_numpy()
    pos = {int(i): k for k, i in enumerate(ids)}
    kids: dict[int, set[int]] = {}
    parent = df["parent_id"].to_numpy(dtype=object, na_value=None).copy()
    for k, lst in enumerate(children):
        if types[k] == TYPE_SKILTPUNKT and lst:
            kids.setdefault(int(ids[k]), set()).update(lst)
            for c in lst:
                j = pos.get(int(c))
                if j is not None and parent[j] is None and types[j] == TYPE_SKILTPLATE:
                    parent[j] = int(ids[k])
    for j, p in enumerate(parent):
        if p is not None and types[j] == TYPE_SKILTPLATE:
            kids.setdefault(int(p), set()).add(int(ids[j]))
    df["parent_id"] = pd.array(list(parent), dtype="Int64")
    col = [""] * len(df)
    for k in range(len(df)):
        if types[k] == TYPE_SKILTPUNKT:
            col[k] = ";".join(str(c) for c in sorted(kids.get(int(ids[k]), ())))
    df["child_ids"] = pd.array(col, dtype=str)


def split_ids(text) -> list[int]:
    """ "1;2;3" -> [1, 2, 3] ("" or NaN -> [])."""
    if text is None or (isinstance(text, float) and np.isnan(text)):
        return []
    return [int(t) for t in str(text).replace(",", ";").split(";") if t.strip()]


def read_signs_csv(path: str | Path) -> pd.DataFrame:
    """Read a `signs.csv` written by `fetch_to_cache` back into the `parse_objects` dtypes."""
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", str(path))
    text_cols = ["sist_modifisert", "skiltnummer", "tekst", "ansiktsside", "child_ids", "egengeometri"]
    try:
        df = pd.read_csv(
            path,
            dtype={c: str for c in text_cols},
            keep_default_na=False,
            na_values={"e_utm33": [""], "n_utm33": [""], "h": [""], "lat": [""], "lon": [""]},
        )
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise InputError(f"not a readable CSV ({str(exc).splitlines()[0]})", str(path)) from None
    missing = [c for c in SIGN_COLUMNS if c not in df.columns]
    if missing:
        raise InputError(f"missing column(s) {', '.join(missing)}; not a geoloc signs.csv", str(path))
    out = pd.DataFrame(index=df.index)
    try:
        out["nvdb_id"] = df["nvdb_id"].astype(np.int64)
        out["type_id"] = df["type_id"].astype(np.int64)
        out["versjon"] = pd.to_numeric(df["versjon"].replace("", np.nan)).astype("Int64")
        out["sist_modifisert"] = df["sist_modifisert"].astype(str)
        eg = df["egengeometri"].str.strip().str.lower().map({"true": True, "false": False, "": None})
        out["egengeometri"] = pd.array(eg.tolist(), dtype="boolean")
        for c in ("e_utm33", "n_utm33", "h", "lat", "lon"):
            out[c] = pd.to_numeric(df[c]).astype(float)
        for c in ("skiltnummer", "tekst", "ansiktsside"):
            out[c] = df[c].astype(str)
        out["parent_id"] = pd.to_numeric(df["parent_id"].replace("", np.nan)).astype("Int64")
        out["child_ids"] = df["child_ids"].astype(str)
    except (ValueError, TypeError) as exc:
        raise InputError(f"bad value ({exc})", str(path)) from None
    return out


# ----------------------------------------------------------------------------------------------- cache


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _query_dict(types, bbox, srid, inkluder) -> dict:
    return {
        "types": [int(t) for t in types],
        "kartutsnitt": None if bbox is None else [round(float(v), 3) for v in bbox],
        "srid": str(srid),
        "inkluder": inkluder,
    }


def read_query(out_dir: str | Path) -> dict | None:
    """The cache's query.json, or None when there is none or it is unreadable."""
    p = Path(out_dir) / "query.json"
    try:
        q = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return q if isinstance(q, dict) and q.get("format") == CACHE_FORMAT else None


def _cache_is_complete(out_dir: Path, q: dict | None) -> bool:
    if not q or not q.get("complete"):
        return False
    return all((out_dir / p["file"]).is_file() for p in q.get("pages", []))


def _signs_from_pages(out_dir: Path, q: dict) -> pd.DataFrame:
    by_type: dict[int, list[dict]] = {}
    for p in q["pages"]:
        f = out_dir / p["file"]
        try:
            data = json.loads(f.read_bytes())
        except (OSError, ValueError, RecursionError) as exc:
            raise InputError(f"cached page is unreadable ({_first_line(exc)})", str(f)) from None
        by_type.setdefault(int(p["type_id"]), []).extend(_check_page(data, str(f), p["file"]))
    frames = [parse_objects(objs, type_id=t, source=str(out_dir)) for t, objs in by_type.items()]
    return _merge_types(frames)


def _merge_types(frames: list[pd.DataFrame]) -> pd.DataFrame:
    frames = [f for f in frames if len(f)]
    if not frames:
        return parse_objects([])
    df = pd.concat(frames, ignore_index=True)
    # Relations across types (plates' parents, points' children) are only known once both are in one table.
    kids = [split_ids(c) for c in df["child_ids"]]
    _link_relations(df, kids)
    return df


def load_cache(out_dir: str | Path) -> tuple[pd.DataFrame, dict | None]:
    """(signs DataFrame, query.json dict or None) from a cache folder; re-parses the pages if needed."""
    out_dir = Path(out_dir)
    q = read_query(out_dir)
    signs = out_dir / "signs.csv"
    if q is not None and _cache_is_complete(out_dir, q):
        meta = q.get("signs_csv") or {}
        if signs.is_file() and meta.get("sha256") == _sha256(signs.read_bytes()):
            return read_signs_csv(signs), q
        return _signs_from_pages(out_dir, q), q
    if signs.is_file():
        return read_signs_csv(signs), q
    raise InputError(
        "no NVDB cache here (no complete query.json and no signs.csv); run `geoloc nvdb fetch` first",
        str(out_dir),
    )


def fetch_to_cache(
    client: NvdbClient,
    out_dir: str | Path,
    types: Sequence[int] = (TYPE_SKILTPUNKT, TYPE_SKILTPLATE),
    bbox: Sequence[float] | None = None,
    refresh: bool = False,
    srid: int | str = DEFAULT_SRID,
    inkluder: str = DEFAULT_INKLUDER,
    antall: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Fetch `types` in `bbox` into the cache folder `out_dir` (see the module docstring); returns a summary.

    Summary keys: `reused` (bool), `out_dir`, `signs` (the DataFrame), `query` (the query.json dict),
    `n_objects` {type: count}, `n_pages`, `requests`, `seconds`.
    """
    out_dir = Path(out_dir)
    types = [int(t) for t in types]
    if not types:
        raise InputError("no object types to fetch", "--types")
    want = _query_dict(types, bbox, srid, inkluder)
    old = read_query(out_dir)
    if not refresh and _cache_is_complete(out_dir, old):
        same = old["query"] == want or (bbox is None and old["query"]["types"] == want["types"])
        if same:
            signs, q = load_cache(out_dir)
            if progress:
                progress(f"nvdb: using the cache in {out_dir} (fetched {q['fetched_at']}); --refresh refetches")
            return {
                "reused": True,
                "out_dir": out_dir,
                "signs": signs,
                "query": q,
                "n_objects": q.get("n_objects", {}),
                "n_pages": len(q["pages"]),
                "requests": 0,
                "seconds": 0.0,
            }
        if progress:
            progress(f"nvdb: the cache in {out_dir} is for another query; fetching anew")
    if bbox is None:
        raise InputError("no bounding box given and no cache to reuse", str(out_dir))

    t0 = time.perf_counter()
    sent0 = client.requests_sent
    fetched_at = _utc_now_iso()
    pages: list[Page] = []
    frames = []
    for t in types:
        tp = list(client.iter_pages(t, bbox, srid, inkluder, antall, progress=progress))
        pages.extend(tp)
        frames.append(parse_objects([o for p in tp for o in p.objects], type_id=t, source=client.objects_url(t)))
    signs = _merge_types(frames)

    # Everything is in memory and parsed: now write. New pages go into a fresh folder, query.json commits.
    fetch_id = fetched_at.replace(":", "").replace("-", "") + "-" + uuid.uuid4().hex[:6]
    page_meta = []
    counters: dict[int, int] = {}
    for p in pages:
        counters[p.type_id] = counters.get(p.type_id, 0) + 1
        rel = f"pages/{fetch_id}/{p.type_id}_{counters[p.type_id]:04d}.json"
        atomic_write_bytes(out_dir / rel, p.body)
        page_meta.append(
            {
                "file": rel,
                "type_id": p.type_id,
                "url": p.url,
                "returnert": len(p.objects),
                "fetched_at": p.fetched_at,
                "x_request_id": p.request_id,
                "sha256": _sha256(p.body),
            }
        )
    csv_text = signs.to_csv(index=False, lineterminator="\n")
    atomic_write_text(out_dir / "signs.csv", csv_text)
    n_objects = {str(t): int((signs["type_id"] == t).sum()) for t in types}
    q = {
        "format": CACHE_FORMAT,
        "query": want,
        "base_url": client.base_url,
        "x_client": client.x_client,
        "x_client_session": client.session_id,
        "fetched_at": fetched_at,
        "complete": True,
        "n_objects": n_objects,
        "pages": page_meta,
        "signs_csv": {"file": "signs.csv", "rows": len(signs), "sha256": _sha256(csv_text.encode("utf-8"))},
        "note": "heights are NN2000 (EPSG:5973); positions EPSG:25833; pages are the API's answers verbatim",
    }
    atomic_write_text(out_dir / "query.json", json.dumps(q, indent=2, ensure_ascii=False) + "\n")
    # Old page folders (earlier fetches, crashed attempts) are no longer referenced.
    for d in (out_dir / "pages").iterdir():
        if d.is_dir() and d.name != fetch_id:
            shutil.rmtree(d, ignore_errors=True)
    return {
        "reused": False,
        "out_dir": out_dir,
        "signs": signs,
        "query": q,
        "n_objects": n_objects,
        "n_pages": len(pages),
        "requests": client.requests_sent - sent0,
        "seconds": time.perf_counter() - t0,
    }


# ---------------------------------------------------------------------------------------- V4 test data

_SIGN_NAMES = {
    "362": "Fartsgrense",
    "364": "Slutt på særskilt fartsgrense",
    "366": "Fartsgrensesone",
    "368": "Slutt på fartsgrensesone",
    "372": "Parkering forbudt",
    "202": "Vikeplikt",
    "206": "Stopp",
    "302": "Innkjøring forbudt",
    "502": "Rundkjøring",
    "516": "Gangfelt",
    "550": "Parkering",
    "108": "Ujevn veg",
    "142": "Barn",
    "600": "Serviceskilt",
    "808": "Underskilt",
    "906H": "Hindermarkering, hinder til høyre",
}


def _skiltnummer_value(code: str) -> str:
    code = str(code).strip()
    main = code.split(".")[0]
    if main == "362" and "." in code:
        return f"{code} - Fartsgrense {int(code.split('.')[1])} km/t"
    return f"{code} - {_SIGN_NAMES.get(code, _SIGN_NAMES.get(main, 'Skilt'))}"


def _wkt(e, n, h, srid: int) -> str:
    hv = UNKNOWN_HEIGHT if h is None or not np.isfinite(h) else float(h)
    if srid == 4326:
        lat, lon = _latlon_from_utm33(np.array([e]), np.array([n]))
        return f"POINT Z ({float(lat[0]):.8f} {float(lon[0]):.8f} {hv:.3f})"
    return f"POINT Z ({float(e):.3f} {float(n):.3f} {hv:.3f})"


def _codes_of(value) -> list[str]:
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return []
    if isinstance(value, list | tuple | set | frozenset):
        return [str(v).strip() for v in value if str(v).strip()]
    return [c.strip() for c in str(value).replace(",", ";").split(";") if c.strip()]


@dataclass
class _V4Builder:
    base_href: str
    srid: int
    sist_modifisert: str
    startdato: str
    out: list[dict] = field(default_factory=list)

    def obj(self, oid: int, tid: int, versjon: int, e, n, h, egen: bool, props: list[dict], rel: dict) -> dict:
        wkt = _wkt(e, n, h, self.srid)
        if egen:
            props = props + [
                {
                    "id": PROP_GEOM[tid],
                    "navn": "Geometri, punkt",
                    "egenskapstype": "Geometri",
                    "verdi": _wkt(e, n, h, DEFAULT_SRID),
                    "kvalitet": {
                        "datafangstmetode": "ukj",
                        "nøyaktighet": 100,
                        "synbarhet": 99,
                        "maksimaltAvvik": -1,
                    },
                }
            ]
        o = {
            "id": int(oid),
            "href": f"{self.base_href}/vegobjekter/{tid}/{int(oid)}/{int(versjon)}",
            "metadata": {
                "type": {"id": tid, "navn": TYPE_NAMES[tid]},
                "versjon": int(versjon),
                "startdato": self.startdato,
                "sist_modifisert": self.sist_modifisert,
            },
            "egenskaper": props,
            "geometri": {"wkt": wkt, "srid": self.srid, "egengeometri": bool(egen)},
            "relasjoner": rel,
        }
        self.out.append(o)
        return o


def _plate_props(code: str, tekst: str = "", ansiktsside: str = "") -> list[dict]:
    props = [
        {
            "id": PROP_SKILTNUMMER,
            "navn": "Skiltnummer",
            "egenskapstype": "Tekstenum",
            "verdi": _skiltnummer_value(code),
        }
    ]
    if tekst:
        props.append({"id": PROP_TEKST, "navn": "Tekst", "egenskapstype": "Tekst", "verdi": tekst})
    props.append(
        {
            "id": PROP_ANSIKTSSIDE,
            "navn": "Ansiktsside, rettet mot",
            "egenskapstype": "Tekstenum",
            "verdi": ansiktsside or "Trafikk med metreringsretning",
        }
    )
    return props


def _barn(ids: list[int]) -> dict:
    if not ids:
        return {}
    return {
        "barn": [
            {
                "listeid": REL_SKILTPLATE,
                "id": REL_SKILTPLATE_ASSOC,
                "type": {"id": TYPE_SKILTPLATE, "navn": "Skiltplate"},
                "vegobjekter": [int(i) for i in ids],
            }
        ]
    }


def _foreldre(pid) -> dict:
    if pid is None:
        return {}
    return {
        "foreldre": [
            {
                "listeid": REL_SKILTPLATE,
                "id": REL_SKILTPLATE,
                "type": {"id": TYPE_SKILTPUNKT, "navn": "Skiltpunkt"},
                "vegobjekter": [int(pid)],
            }
        ]
    }


def build_v4_objects(
    signs: pd.DataFrame,
    srid: int = DEFAULT_SRID,
    id_start: int = 900_000_001,
    base_href: str = DEFAULT_BASE_URL + "/vegobjekter/api/v4",
    sist_modifisert: str = "2024-05-02T10:15:00",
    startdato: str = "2015-06-01",
) -> list[dict]:
    """A table of signs -> real-looking NVDB V4 objects (dicts), for the fake server and the drive simulator.

    Two input shapes:
    * the `parse_objects` schema (has `type_id`): one object per row; plates link to `parent_id`.
    * one row per sign pole (no `type_id`): `e_utm33, n_utm33` (or `lat, lon`), optional `h`, `skiltnummer`
      (codes joined by ";" or a list), `egengeometri` (default True), `nvdb_id` (the point's id), `versjon`
      (default 1), `tekst`, `ansiktsside`, `plate_ids` (";"-joined). Each row becomes a type 95 point and one
      type 96 plate per code, linked by relation 220004; plates share the point's position and egengeometri.
    Ids are allocated from `id_start` where the table gives none. Geometry in `srid` (5973 or 4326).
    """
    if srid not in (5973, 4326):
        raise InputError(f"srid must be 5973 or 4326, not {srid}", "build_v4_objects")
    df = signs.reset_index(drop=True)
    if "e_utm33" not in df.columns or "n_utm33" not in df.columns:
        if "lat" in df.columns and "lon" in df.columns:
            e, n = _utm33_from_latlon(df["lat"].to_numpy(float), df["lon"].to_numpy(float))
            df = df.assign(e_utm33=e, n_utm33=n)
        else:
            raise InputError("signs need e_utm33, n_utm33 or lat, lon", "build_v4_objects")
    b = _V4Builder(base_href.rstrip("/"), srid, sist_modifisert, startdato)
    used = set()
    for c in ("nvdb_id", "plate_ids"):
        if c in df.columns:
            for v in df[c]:
                used.update(split_ids(v) if c == "plate_ids" else ([] if pd.isna(v) else [int(v)]))
    next_id = [int(id_start)]

    def new_id() -> int:
        while next_id[0] in used:
            next_id[0] += 1
        used.add(next_id[0])
        return next_id[0]

    def get(row, col, default=None):
        v = row.get(col, default)
        if v is None or (not isinstance(v, list | tuple) and pd.isna(v)):
            return default
        return v

    if "type_id" in df.columns:
        kids: dict[int, list[int]] = {}
        ids = [int(v) if pd.notna(v) else new_id() for v in df.get("nvdb_id", pd.Series([None] * len(df)))]
        for k, row in df.iterrows():
            if int(row["type_id"]) == TYPE_SKILTPLATE and get(row, "parent_id") is not None:
                kids.setdefault(int(row["parent_id"]), []).append(ids[k])
        for k, row in df.iterrows():
            tid = int(row["type_id"])
            if tid not in TYPE_NAMES:
                raise InputError(f"type_id {tid} is neither 95 nor 96", "build_v4_objects", f"row {k}")
            egen = bool(get(row, "egengeometri", True))
            if tid == TYPE_SKILTPUNKT:
                ch = sorted(set(kids.get(ids[k], [])) | set(split_ids(get(row, "child_ids", ""))))
                props, rel = [], _barn(ch)
            else:
                props = _plate_props(get(row, "skiltnummer", ""), get(row, "tekst", ""), get(row, "ansiktsside", ""))
                rel = _foreldre(get(row, "parent_id"))
            b.obj(
                ids[k],
                tid,
                int(get(row, "versjon", 1)),
                row["e_utm33"],
                row["n_utm33"],
                get(row, "h"),
                egen,
                props,
                rel,
            )
        return b.out

    for _, row in df.iterrows():
        pid = int(get(row, "nvdb_id")) if get(row, "nvdb_id") is not None else new_id()
        codes = _codes_of(get(row, "skiltnummer", ""))
        given = split_ids(get(row, "plate_ids", ""))
        plate_ids = [given[i] if i < len(given) else new_id() for i in range(len(codes))]
        egen = bool(get(row, "egengeometri", True))
        ver = int(get(row, "versjon", 1))
        e, n, h = row["e_utm33"], row["n_utm33"], get(row, "h")
        b.obj(pid, TYPE_SKILTPUNKT, ver, e, n, h, egen, [], _barn(plate_ids))
        for code, plid in zip(codes, plate_ids, strict=True):
            b.obj(
                plid,
                TYPE_SKILTPLATE,
                ver,
                e,
                n,
                h,
                egen,
                _plate_props(code, get(row, "tekst", ""), get(row, "ansiktsside", "")),
                _foreldre(pid),
            )
    return b.out


def paginate_v4(objects: Sequence[dict], page_size: int = 1000, base_href: str = "", query: str = "") -> list[dict]:
    """Cut objects into V4 pages: pages with `metadata.returnert/sidestørrelse/neste{start, href}`, then the
    V4 end page (no objects, `returnert` 0, the previous cursor repeated). The cursor is "<last id>:1"."""
    if page_size < 1:
        raise InputError(f"page size must be at least 1, not {page_size}", "paginate_v4")
    pages = []
    neste = None
    sep = "&" if query else ""
    for i in range(0, len(objects), page_size):
        chunk = list(objects[i : i + page_size])
        token = f"{chunk[-1]['id']}:1"
        neste = {"start": token, "href": f"{base_href}?{query}{sep}start={token}&antall={page_size}"}
        pages.append(
            {
                "objekter": chunk,
                "metadata": {"returnert": len(chunk), "sidestørrelse": page_size, "neste": dict(neste)},
            }
        )
    end = {"objekter": [], "metadata": {"returnert": 0, "sidestørrelse": page_size}}
    if neste is not None:
        end["metadata"]["neste"] = dict(neste)
    pages.append(end)
    return pages
