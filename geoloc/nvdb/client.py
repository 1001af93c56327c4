"""NVDB API Les V4 HTTP client (read only): the bounded fetch of object pages, its errors and its rate limit.

`NvdbClient(base_url).fetch_objects(type_id, kartutsnitt=(minE, minN, maxE, maxN))` lists objects of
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

Pages are checked before they are handed on (`check_page`: an `objekter` list as long as
`metadata.returnert`, every object shaped as `geoloc.nvdb.parse` reads it).
"""

from __future__ import annotations

import datetime as _dt
import email.utils
import json
import random
import re
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from urllib.parse import parse_qs, urljoin, urlsplit

import numpy as np
import requests
import urllib3

from geoloc.errors import InputError
from geoloc.nvdb.deadline import Watchdog, new_session
from geoloc.nvdb.parse import is_int, nvdb_object_id, object_problem, shown, srid_code
from geoloc.nvdb.schema import DEFAULT_SRID, TYPE_NAMES

DEFAULT_BASE_URL = "https://nvdbapiles.atlas.vegvesen.no"
DEFAULT_X_CLIENT = "geoloc/0.1 (NTNU road-object geolocation)"
DEFAULT_INKLUDER = "metadata,egenskaper,geometri,lokasjon,relasjoner"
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


def utc_now_iso() -> str:
    return _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def first_line(exc) -> str:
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
            f"NVDB answer is not valid JSON ({first_line(exc)}; {len(body)} bytes, {what})", url, status,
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
        self.session = session if session is not None else new_session()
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
            raise NvdbError(f"not a usable URL ({type(exc).__name__}: {first_line(exc)})", url) from None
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
        with Watchdog(self.deadline_s) as wd:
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
                    return _Transient(f"connection failed ({type(exc).__name__}: {first_line(exc)[:160]})")
                except requests.RequestException as exc:
                    raise NvdbError(f"request failed ({type(exc).__name__}: {first_line(exc)[:160]})", url) from None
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

    def _read_body(self, resp: requests.Response, url: str, wd: Watchdog, t_end: float) -> bytes | _Transient:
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
            why = next((str(a) for a in exc.args if isinstance(a, Exception)), first_line(exc))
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
                f"connection failed while reading the answer ({type(exc).__name__}: {first_line(exc)[:160]})",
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
            objs = check_page(data, resp.url, where)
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
            page = Page(int(type_id), resp.url, q, utc_now_iso(), resp.content, data, rid)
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
        code = srid_code(srid)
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
        if self.per_page is None and is_int(size) and size > 0:
            self.per_page = int(size)
        total = md.get("antall")
        if is_int(total) and total >= 0:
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



def check_page(data, url: str, where: str) -> list[dict]:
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
        if not isinstance(o, dict) or not is_int(o.get("id")):
            raise NvdbError(f"{where}: object #{i + 1} has no integer 'id'", url)
        if nvdb_object_id(o["id"]) is None:
            raise NvdbError(f"{where}: object #{i + 1} has the id {shown(o['id'])}, not an NVDB id (1 .. 2**63 - 1)",
                            url)
        problem = object_problem(o)
        if problem:
            raise NvdbError(f"{where}: object {o['id']} (#{i + 1}): {problem}; refused", url)
    return objs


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

