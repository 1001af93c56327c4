"""A local fake of NVDB API Les V4 for tests, the demo and benchmarks (127.0.0.1 only, never the internet).

    with serve(objects=build_v4_objects(signs)) as base_url:      # or serve(pages={96: [page1, end_page]})
        NvdbClient(base_url).fetch_objects(96, kartutsnitt=bbox)

`serve()` yields the base URL as a `ServerUrl` (a str) that also carries `.state`: the request log
(`state.requests`, each with monotonic time `t`, path, query and headers), `state.times()` and the live
`state.faults` (a `Faults`, changeable while serving).

Served: `GET /vegobjekter/api/v4/vegobjekter/{type}` and the short form `/vegobjekter/{type}`.
* objects mode: the objects of that type whose point lies in `kartutsnitt` (when given), sorted by id,
  `antall` per page (capped at `sidestorrelse`), cursor `start=<last id>:1`; the end page has no objects and
  repeats the cursor, as the real V4 does. `srid=4326` rewrites geometries to latitude-first WGS84.
* pages mode: canned pages per type served in order: no `start` -> the first page; `start=T` -> the page
  after the first page whose `metadata.neste.start` is T (the end page when there is none). Query filters
  are ignored.
Every answer has an `X-REQUEST-ID`. Without `X-Client` the answer is 400 with a ProblemDetail, as V4's.

Fault modes (`Faults`): answer the first requests with given statuses (429 bursts with `Retry-After`, any
value, e.g. "100000"; 5xx), every request with one status, slow answers, malformed JSON or a page without
`objekter` on request k, a cursor that repeats forever, and broken servers that a client must survive:
* `drip="body"` / `drip="headers"`: a real page whose body (or whose status line and headers) leaves one byte
  every `drip_interval_s`;
* `endless_cursors`: every page holds `antall` new objects and a new cursor, forever (`report_antall`: also
  claim that many objects in `metadata.antall`);
* `gzip_bomb_mb`: a 200 answer, `Content-Encoding: gzip`, that many MB of zeros (a few hundred KB on the wire);
* `bad_gzip`: `Content-Encoding: gzip` on bytes that are not gzip;
* `redirect="loop"` (two URLs redirecting to each other) / `redirect="chain"` (a new URL every time);
* `deep_json`: a page whose `objekter` is a list nested that deep;
* `bad_egenskaper`: the first object of every page has `egenskaper: "not a list"`.
"""

from __future__ import annotations

import gzip
import json
import re
import threading
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import numpy as np

from geoloc import geodesy

PAGE_CAP = 1000
_PATH = re.compile(r"^(?:/vegobjekter/api/v4)?/vegobjekter/(\d+)/?$")
_WKT = re.compile(r"POINT\s*Z?\s*\(\s*([-+0-9.eE]+)\s+([-+0-9.eE]+)(?:\s+([-+0-9.eE]+))?\s*\)", re.I)


@dataclass
class Faults:
    """What goes wrong. Request numbers count every request to the vegobjekter endpoint, from 1."""

    status_first: list[int] = field(default_factory=list)  # statuses for requests 1..len, then normal answers
    retry_after: str | None = "1"  # Retry-After header on 429 and 503 answers (None: no header)
    always_status: int | None = None  # every request gets this status
    slow_s: float = 0.0  # wait this long before answering ...
    slow_requests: set[int] | None = None  # ... these requests (None: all)
    malformed_on: int | None = None  # request k answers truncated JSON
    no_objekter_on: int | None = None  # request k answers a page without "objekter"
    repeat_cursor: bool = False  # every page answers the same non-empty page and the same cursor
    require_x_client: bool = True
    drip: str | None = None  # "body" or "headers": send the answer one byte per drip_interval_s
    drip_interval_s: float = 1.0
    endless_cursors: bool = False  # new objects and a new cursor on every page, forever
    report_antall: int | None = None  # metadata.antall claimed on every page (endless_cursors)
    endless_page_objects: int | None = None  # objects per endless page (None: antall), sidestørrelse stays antall
    gzip_bomb_mb: int | None = None  # a gzip answer that decompresses to this many MB of zeros
    bad_gzip: bool = False  # Content-Encoding: gzip on bytes that are not gzip
    redirect: str | None = None  # "loop" (A -> B -> A) or "chain" (a new URL every time)
    deep_json: int | None = None  # objekter nested this deep: [[[...]]]
    bad_egenskaper: bool = False  # the first object of a page has egenskaper "not a list"


@dataclass
class Logged:
    t: float
    path: str
    query: dict
    headers: dict
    status: int = 0


class ServerState:
    def __init__(self, objects=None, pages=None, faults: Faults | None = None):
        self.faults = faults or Faults()
        self.requests: list[Logged] = []
        self.lock = threading.Lock()
        self.by_type: dict[int, list[dict]] = {}
        self.coords: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.pages = {int(k): list(v) for k, v in (pages or {}).items()}
        self._filtered: dict[tuple, list[dict]] = {}
        self._bombs: dict[int, bytes] = {}
        for o in objects or []:
            self.by_type.setdefault(_type_of(o), []).append(o)
        for t, objs in self.by_type.items():
            objs.sort(key=lambda o: o["id"])
            e = np.empty(len(objs))
            n = np.empty(len(objs))
            for i, o in enumerate(objs):
                e[i], n[i] = _point_utm33(o)
            self.coords[t] = (np.array([o["id"] for o in objs], dtype=np.int64), e, n)

    def bomb(self, mb: int) -> bytes:
        """gzip of `mb` MB of zeros (made once, in 1 MB pieces)."""
        with self.lock:
            if mb not in self._bombs:
                import io

                buf = io.BytesIO()
                zero = bytes(1 << 20)
                with gzip.GzipFile(fileobj=buf, mode="wb", compresslevel=9) as g:
                    for _ in range(mb):
                        g.write(zero)
                self._bombs[mb] = buf.getvalue()
            return self._bombs[mb]

    def times(self) -> np.ndarray:
        with self.lock:
            return np.array([r.t for r in self.requests])

    def count(self) -> int:
        with self.lock:
            return len(self.requests)

    def filtered(self, t: int, bbox) -> list[dict]:
        key = (t, bbox)
        if key not in self._filtered:
            objs = self.by_type.get(t, [])
            if bbox is None or not objs:
                sel = objs
            else:
                _, e, n = self.coords[t]
                m = (e >= bbox[0]) & (e <= bbox[2]) & (n >= bbox[1]) & (n <= bbox[3])
                sel = [o for o, k in zip(objs, m, strict=True) if k]
            self._filtered[key] = sel
        return self._filtered[key]


def _type_of(o: dict) -> int:
    t = ((o.get("metadata") or {}).get("type") or {}).get("id")
    if t is None:
        m = re.search(r"/vegobjekter/(\d+)/", o.get("href", ""))
        t = m.group(1) if m else None
    if t is None:
        raise ValueError(f"object {o.get('id')} has no type")
    return int(t)


def _point_utm33(o: dict) -> tuple[float, float]:
    g = o.get("geometri") or {}
    m = _WKT.search(g.get("wkt", ""))
    if not m:
        return float("nan"), float("nan")
    a, b = float(m.group(1)), float(m.group(2))
    if int(g.get("srid", 5973)) == 4326:  # latitude first
        e, n = geodesy.utm33_from_latlon(a, b)
        return float(e), float(n)
    return a, b


def _to_4326(objs: list[dict]) -> list[dict]:
    out = []
    for o in objs:
        g = o.get("geometri") or {}
        m = _WKT.search(g.get("wkt", ""))
        if not m or int(g.get("srid", 5973)) == 4326:
            out.append(o)
            continue
        lat, lon = geodesy.latlon_from_utm33(float(m.group(1)), float(m.group(2)))
        h = m.group(3) or "-999999"
        o = dict(o)
        o["geometri"] = dict(g, wkt=f"POINT Z ({lat:.8f} {lon:.8f} {h})", srid=4326)
        out.append(o)
    return out


def reference_pages(folder: str | Path, type_id: int) -> list[dict]:
    """The canned V4 pages for `type_id` in a folder (files `v4_*_{type}_*.json`, by their `pageN` number)."""
    def order(f: Path):
        m = re.search(r"page(\d+)", f.name)
        return (int(m.group(1)) if m else 10**9, f.name)

    files = sorted(Path(folder).glob(f"v4_*_{int(type_id)}_*.json"), key=order)
    return [json.loads(f.read_text(encoding="utf-8")) for f in files]


def max_in_window(times, window_s: float = 1.0) -> int:
    """The largest number of timestamps in any half-open window [t, t + window_s)."""
    t = np.sort(np.asarray(times, float))
    if t.size == 0:
        return 0
    j = np.searchsorted(t, t + window_s, side="left")
    return int((j - np.arange(t.size)).max())


def _problem(status: int, title: str, detail: str, instance: str) -> dict:
    return {"type": "about:blank", "title": title, "status": status, "detail": detail, "instance": instance}


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server_version = "FakeNVDB/4"
    timeout = 10
    wbufsize = 1 << 16  # headers and body leave in one write (flushed per request) ...
    disable_nagle_algorithm = True  # ... and at once: no 40 ms delayed-ACK stalls on keep-alive

    def log_message(self, format, *args):  # quiet
        pass

    def _send(self, status: int, body: bytes, headers: dict | None = None):
        drip = self.server.state.faults.drip if status == 200 else None  # type: ignore[attr-defined]
        try:
            if drip == "headers":
                self._headers_buffer = []
            self.send_response(status)
            self.send_header("Content-Type", "application/json;charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.send_header("X-REQUEST-ID", uuid.uuid4().hex)
            for k, v in (headers or {}).items():
                self.send_header(k, v)
            if drip is None:
                self.end_headers()
                self.wfile.write(body)
                return
            if drip == "headers":
                self._headers_buffer.append(b"\r\n")
                head = b"".join(self._headers_buffer)
                self._headers_buffer = []
                self._drip(head + body)
            else:
                self.end_headers()
                self.wfile.flush()
                self._drip(body)
        except (BrokenPipeError, ConnectionResetError, OSError):
            self.close_connection = True

    def _drip(self, data: bytes):
        """One byte every drip_interval_s until done or the client hangs up."""
        interval = self.server.state.faults.drip_interval_s  # type: ignore[attr-defined]
        self.close_connection = True
        for i in range(len(data)):
            self.wfile.write(data[i : i + 1])
            self.wfile.flush()
            time.sleep(interval)

    def _json(self, status: int, obj, headers=None):
        self._send(status, json.dumps(obj, ensure_ascii=False).encode("utf-8"), headers)

    def do_GET(self):  # noqa: N802 (http.server's naming)
        state: ServerState = self.server.state  # type: ignore[attr-defined]
        t = time.monotonic()
        parts = urlsplit(self.path)
        query = {k: v[-1] for k, v in parse_qs(parts.query).items()}
        with state.lock:
            rec = Logged(t, parts.path, query, dict(self.headers.items()))
            state.requests.append(rec)
            k = len(state.requests)
        f = state.faults
        m = _PATH.match(parts.path)
        if not m:
            rec.status = 404
            return self._json(404, _problem(404, "Not Found", f"no such resource {parts.path}", parts.path))
        if f.require_x_client and not self.headers.get("X-Client"):
            rec.status = 400
            return self._json(
                400,
                _problem(400, "Bad Request", "X-Client må være satt for å bruke NVDB API Les V4", parts.path),
            )
        if f.slow_s > 0 and (f.slow_requests is None or k in f.slow_requests):
            time.sleep(f.slow_s)
        status = f.always_status
        if status is None and k <= len(f.status_first):
            status = f.status_first[k - 1]
        if status is not None and status >= 400:
            rec.status = status
            hdr = {"Retry-After": f.retry_after} if status in (429, 503) and f.retry_after is not None else {}
            titles = {
                429: "Too Many Requests",
                500: "Internal Server Error",
                502: "Bad Gateway",
                503: "Service Unavailable",
                504: "Gateway Timeout",
            }
            detail = "For mange forespørsler" if status == 429 else "Tjenesten er midlertidig utilgjengelig"
            return self._json(status, _problem(status, titles.get(status, "Error"), detail, parts.path), hdr)
        rec.status = 200
        if f.malformed_on == k:
            return self._send(200, b'{"objekter": [{"id": 1, "href": "http://x/vegobjekter/96/1", "egenska')
        if f.no_objekter_on == k:
            return self._json(200, {"metadata": {"returnert": 0, "sidestørrelse": PAGE_CAP}})
        if f.redirect is not None:
            hop = int(query.get("hop", "0"))
            nxt = (1 - hop) if f.redirect == "loop" else hop + 1
            q = dict(query, hop=str(nxt))
            rec.status = 302
            return self._send(302, b"", {"Location": parts.path + "?" + "&".join(f"{a}={b}" for a, b in q.items())})
        if f.gzip_bomb_mb:
            return self._send(200, state.bomb(f.gzip_bomb_mb), {"Content-Encoding": "gzip"})
        if f.bad_gzip:
            return self._send(200, b"\x1f\x8bthis is not gzip at all" * 20, {"Content-Encoding": "gzip"})
        if f.deep_json:
            d = f.deep_json
            body = b'{"objekter": ' + b"[" * d + b"]" * d + b', "metadata": {"returnert": 1}}'
            return self._send(200, body)
        type_id = int(m.group(1))
        base_href = f"http://{self.server.server_address[0]}:{self.server.server_address[1]}" + parts.path
        if type_id in state.pages:
            return self._json(200, self._canned(state, type_id, query))
        try:
            page = self._page(state, type_id, query, base_href)
        except ValueError as exc:
            rec.status = 400
            return self._json(400, _problem(400, "Bad Request", str(exc), parts.path))
        return self._json(200, page)

    def _canned(self, state: ServerState, type_id: int, query: dict) -> dict:
        pages = state.pages[type_id]
        start = query.get("start")
        if start is None:
            return pages[0]
        for i, p in enumerate(pages):
            if ((p.get("metadata") or {}).get("neste") or {}).get("start") == start:
                if i + 1 < len(pages):
                    return pages[i + 1]
                break
        return {
            "objekter": [],
            "metadata": {"returnert": 0, "sidestørrelse": PAGE_CAP, "neste": {"start": start, "href": ""}},
        }

    def _page(self, state: ServerState, type_id: int, query: dict, base_href: str) -> dict:
        bbox = None
        if "kartutsnitt" in query:
            try:
                b = tuple(float(v) for v in query["kartutsnitt"].split(","))
            except ValueError:
                raise ValueError(f"Ugyldig kartutsnitt {query['kartutsnitt']!r}") from None
            if len(b) != 4:
                raise ValueError(f"Ugyldig kartutsnitt {query['kartutsnitt']!r}")
            bbox = b
        try:
            antall = min(int(query.get("antall", PAGE_CAP)), PAGE_CAP)
        except ValueError:
            raise ValueError(f"Ugyldig antall {query.get('antall')!r}") from None
        if antall < 1:
            raise ValueError("antall må være minst 1")
        start = query.get("start")
        if state.faults.endless_cursors:
            return self._endless(state, type_id, query, base_href, antall)
        objs = state.filtered(type_id, bbox)
        ids = np.array([o["id"] for o in objs], dtype=np.int64)
        if state.faults.repeat_cursor:
            i0 = 0
        elif start:
            try:
                after = int(start.split(":")[0])
            except ValueError:
                raise ValueError(f"Ugyldig start {start!r}") from None
            i0 = int(np.searchsorted(ids, after, side="right"))
        else:
            i0 = 0
        chunk = objs[i0 : i0 + antall]
        if query.get("srid", "5973").upper() in ("4326", "WGS84"):
            chunk = _to_4326(chunk)
        token = f"{chunk[-1]['id']}:1" if chunk else (start or "0:1")
        if state.faults.bad_egenskaper and chunk:
            chunk = [dict(chunk[0], egenskaper="not a list"), *chunk[1:]]
        q = {k: v for k, v in query.items() if k != "start"}
        q["start"] = token
        href = base_href + "?" + "&".join(f"{k}={v}" for k, v in q.items())
        return {
            "objekter": chunk,
            "metadata": {
                "returnert": len(chunk),
                "sidestørrelse": antall,
                "neste": {"start": token, "href": href},
            },
        }


    def _endless(self, state: ServerState, type_id: int, query: dict, base_href: str, antall: int) -> dict:
        """`antall` new objects after the cursor's id and a new cursor: a server that never ends."""
        start = query.get("start")
        after = int(start.split(":")[0]) if start else 0
        objs = state.by_type.get(type_id) or [
            {
                "id": 1,
                "href": f"{base_href}/1/1",
                "metadata": {"type": {"id": type_id, "navn": "?"}, "versjon": 1},
                "egenskaper": [],
                "geometri": {"wkt": "POINT Z (270000 7040000 10)", "srid": 5973, "egengeometri": True},
            }
        ]
        n = state.faults.endless_page_objects or antall
        chunk = [dict(objs[i % len(objs)], id=after + 1 + i) for i in range(n)]
        token = f"{after + n}:1"
        neste = {"start": token, "href": f"{base_href}?start={token}"}
        md = {"returnert": n, "sidestørrelse": antall, "neste": neste}
        if state.faults.report_antall is not None:
            md["antall"] = state.faults.report_antall
        return {"objekter": chunk, "metadata": md}


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    block_on_close = False
    allow_reuse_address = True

    def handle_error(self, request, client_address):  # a client hanging up mid-answer is no server error
        import sys

        if not isinstance(sys.exc_info()[1], ConnectionError):
            super().handle_error(request, client_address)


class ServerUrl(str):
    """The base URL (a str) with the server's `state` attached."""

    state: ServerState


@contextmanager
def serve(objects=None, pages: dict | None = None, faults: Faults | None = None, host: str = "127.0.0.1"):
    """Run the fake NVDB on `host` at a free port for the `with` block; yields the base URL (`ServerUrl`)."""
    state = ServerState(objects, pages, faults)
    httpd = _Server((host, 0), _Handler)
    httpd.state = state  # type: ignore[attr-defined]
    thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    url = ServerUrl(f"http://{host}:{httpd.server_address[1]}")
    url.state = state
    try:
        yield url
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join(timeout=5)
