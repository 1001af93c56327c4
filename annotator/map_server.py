"""The side HTTP server beside viser: the live map page, its static files, the map's GeoJSON, map clicks, downloads.

viser's own server serves only its client bundle, so the map (shown in an `<iframe src=...>` in the panel, and
openable full-size in its own tab) lives here, on its own port on the same host as the app. A stdlib
`ThreadingHTTPServer` in a daemon thread; no framework.

    server = MapServer(provider, host="127.0.0.1", port=0, tiles_url=None, tiles_attribution=None).start()
    server.map_url(client_id="3")            # -> "http://127.0.0.1:PORT/map?client=<token of 3>", the iframe's src
    server.register_download("estimates", lambda: ("estimates.geojson", data, "application/geo+json"))
    server.set_focus("3", lat, lon, zoom=20)  # reviewer mode: that client's map jumps there once
    server.stop()

The data provider (the app implements it; `InMemoryMapData` is a simple one for tests and demos):

    class MapDataProvider(Protocol):
        def layers(self, client_id: str | None) -> dict[str, dict]: ...
        def version(self) -> int: ...
        def on_map_select(self, client_id: str | None, object_id) -> None: ...

* `layers(client_id)` returns {layer name: GeoJSON FeatureCollection dict} as that client should see them (the
  vehicle and its camera wedge are per client). Names the page draws: `track, vehicle, matches, nvdb, truth,
  estimates` (`annotator.map_page.LAYER_KEYS`; builders `track_layer`, `vehicle_layer`, ... make them). Features
  should carry a stable `id` so that only changed features are redrawn. Numbers must be finite (no NaN).
* `version()` is a counter that changes whenever anything `layers()` returns may have changed (any client's frame,
  any object). It is called on every poll of every page (every `POLL_MS`), so it must be cheap; `layers()` is
  called only when it changed (results are cached per client and version).
* `on_map_select(client_id, object_id)` is called (in a server thread) when the analyst clicks an estimate or a
  match line; `object_id` is the feature's `properties.object_id` (int or str) as the layer gave it, `client_id`
  the `?client=` of the page (None for a page opened without one). Select the object and jump to its best frame.

`client_id` is always a string matching `map_page.CLIENT_ID_RE` (`[A-Za-z0-9_.:-]{1,64}`) or None: the app puts
`str(client.client_id)` into the page URL and converts back.

Routes, and only these (anything else, including `..`, `%2e%2e`, double encoding, backslashes and absolute-form
targets, is 404; paths are compared exactly, never decoded or joined onto a folder):

    GET  /map[?client=ID]                     the map page (folium, offline)
    GET  /static/<file>                       a vendored file from the start-up whitelist (`static_assets`)
    GET  /api/version[?client=ID]             {"version": "...", "focus": {seq, lat, lon, zoom} | null}
    GET  /api/layers.geojson[?client=ID&known=name:hash,...]
                                              {"version": "...", "layers": {name: {"hash": h, "data": FC | null,
                                              ["delta": {"from": h0, "upsert": [features], "remove": [keys]}]}}}
                                              (data null = unchanged since the hash the page named, or a delta
                                              from it: only the features that changed, by `id`)
    POST /api/select                          JSON {"client": ID | null, "object_id": int | str} -> on_map_select
    POST /api/view                            JSON {"client": ID, "lat": x, "lon": y, "zoom": z}: where the
                                              analyst left the map in the app's panel -> on_map_view, if the
                                              provider has it (the app keeps it for a reload of the tab)
    GET  /download/<name>[?client=ID]         a registered export, with Content-Disposition: attachment

`register_download(name, producer, label=None, pass_client=False)`: `producer()` (or `producer(client_id)` with
`pass_client=True`) returns `(filename, bytes, content_type)`; it is called per request in a server thread. An
`InputError` it raises becomes a 409 with its message as text, anything else a 500. Registered downloads are listed
in the page's "Exports" box (label, else name).

Clients: the `?client=` of every URL this server hands out (`map_url`, `download_url`) is an unguessable token
(`client_token(client_id)`, `secrets.token_urlsafe`) that the server maps back to the app's client id before
calling the provider; a plain client id or unknown token is refused (403), and so is a download without one (every
export is attributed to, and audited for, the tab whose link was clicked).

Load and abuse: a threading server with a listen backlog of `REQUEST_QUEUE_SIZE`; the request line, headers and
body must arrive within `request_timeout_s` (default `REQUEST_TIMEOUT_S`; a slow client is dropped; a download
being produced is not cut); a non-numeric or repeated Content-Length, Transfer-Encoding, a short body and JSON
that is not JSON or nested too deeply are 400 with a message.

Security: binds only the given host (the app's; 127.0.0.1 by default). On a loopback host, requests whose `Host`
header is not a loopback name are refused (403: DNS rebinding; the loopback rule and names are `annotator.origins`');
pass `allowed_hosts` (the app passes its `AllowedOrigins.hosts`) for a reverse proxy or a wildcard bind. POST
needs `Content-Type: application/json` and, if an Origin is sent, this server's own (`Origin: null` is refused),
so other sites cannot post selections.
Pages carry a Content-Security-Policy allowing only this origin (plus the tile server's origin for images).
"""

from __future__ import annotations

import collections
import hashlib
import json
import logging
import math
import re
import secrets
import socket
import threading
import time
import traceback
import urllib.parse
from collections.abc import Callable, Iterable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Protocol, runtime_checkable

from annotator import map_page
from annotator.origins import AllowedOrigins, is_loopback, split_host
from annotator.static_assets import check_assets, load_assets
from geoloc.errors import InputError
from geoloc.export import finite_json, geojson_bytes

log = logging.getLogger(__name__)

DOWNLOAD_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
MAX_POST_BYTES = 4096
REQUEST_QUEUE_SIZE = 128  # the listen backlog: a burst of page loads and polls must not be dropped
REQUEST_TIMEOUT_S = 10.0  # a request's line, headers and body must all arrive within this (slowloris)
CACHE_CLIENTS = 64
HISTORY_PER_LAYER = 16  # recent contents per layer a page may still have (for deltas)


@runtime_checkable
class MapDataProvider(Protocol):
    def layers(self, client_id: str | None) -> dict[str, dict]: ...

    def version(self) -> int: ...

    def on_map_select(self, client_id: str | None, object_id) -> None: ...


class InMemoryMapData:
    """A thread-safe in-memory `MapDataProvider`: shared layers, optional per-client overrides, a version that
    bumps on every change, and a record of map selections (`selections`, plus an optional `on_select` callback)."""

    def __init__(self, layers: dict[str, dict] | None = None, on_select: Callable | None = None):
        self._lock = threading.Lock()
        self._shared: dict[str, dict] = dict(layers or {})
        self._per_client: dict[str, dict[str, dict]] = {}
        self._version = 1
        self.selections: list[tuple[str | None, object]] = []
        self.views: list[tuple[str | None, float, float, float]] = []  # what on_map_view heard
        self.on_select = on_select
        self.layer_calls = 0

    def set_layer(self, name: str, fc: dict, client_id: str | None = None) -> int:
        with self._lock:
            if client_id is None:
                self._shared[name] = fc
            else:
                self._per_client.setdefault(str(client_id), {})[name] = fc
            self._version += 1
            return self._version

    def layers(self, client_id: str | None) -> dict[str, dict]:
        with self._lock:
            self.layer_calls += 1
            out = dict(self._shared)
            if client_id is not None:
                out.update(self._per_client.get(str(client_id), {}))
            return out

    def version(self) -> int:
        return self._version

    def on_map_select(self, client_id: str | None, object_id) -> None:
        with self._lock:
            self.selections.append((client_id, object_id))
        if self.on_select is not None:
            self.on_select(client_id, object_id)

    def on_map_view(self, client_id: str | None, lat: float, lon: float, zoom: float) -> None:
        with self._lock:
            self.views.append((client_id, lat, lon, zoom))


class _Download:
    __slots__ = ("name", "producer", "label", "pass_client")

    def __init__(self, name, producer, label, pass_client):
        self.name, self.producer, self.label, self.pass_client = name, producer, label, pass_client


def content_disposition(filename: str) -> str:
    """`attachment` with an ASCII fallback name and the RFC 5987 UTF-8 name."""
    name = re.sub(r"[\x00-\x1f\x7f/\\]", "_", str(filename)).strip().strip(".") or "download"
    ascii_name = re.sub(r'[^A-Za-z0-9._ ()-]', "_", name)
    return f"attachment; filename=\"{ascii_name}\"; filename*=UTF-8''{urllib.parse.quote(name, safe='')}"


def _dumps(obj) -> bytes:
    """GeoJSON bytes; a provider's NaN/inf becomes null (with a warning) rather than breaking the map."""
    try:
        return geojson_bytes(obj)
    except ValueError:
        log.warning("map layer with a non-finite number: sent as null (layers must hold finite numbers)")
        return geojson_bytes(finite_json(obj))


def feature_key(f: dict) -> str | None:
    """The key the page uses for a feature: "id:<id>" (None without an id)."""
    fid = f.get("id")
    if fid is None or isinstance(fid, bool):
        return None
    return f"id:{fid}"


class _Layer:
    """One layer serialised: its content hash and bytes, and per feature (when every feature has a unique `id`)
    the key, hash and bytes, so that a page can be sent only the features that changed."""

    __slots__ = ("hash", "body", "fkeys", "fbytes")

    def __init__(self, h: str, body: bytes, fkeys: dict | None, fbytes: dict | None):
        self.hash, self.body, self.fkeys, self.fbytes = h, body, fkeys, fbytes

    @classmethod
    def of(cls, fc: dict) -> _Layer:
        feats = fc.get("features") if isinstance(fc, dict) else None
        if not isinstance(feats, list) or set(fc) - {"type", "features"}:
            body = _dumps(fc)
            return cls(hashlib.sha1(body).hexdigest()[:16], body, None, None)
        parts = [_dumps(f) for f in feats]
        body = b'{"type":"FeatureCollection","features":[' + b",".join(parts) + b"]}"
        h = hashlib.sha1(body).hexdigest()[:16]
        keys = [feature_key(f) for f in feats]
        if any(k is None for k in keys) or len(set(keys)) != len(keys):
            return cls(h, body, None, None)
        fkeys = {k: hashlib.sha1(b).hexdigest()[:16] for k, b in zip(keys, parts, strict=True)}
        return cls(h, body, fkeys, dict(zip(keys, parts, strict=True)))

    def delta_from(self, old: dict) -> tuple[list[bytes], list[str]] | None:
        """(features to add or replace, keys to remove) turning the content `old` (key -> hash) into this one;
        None when sending everything is as small."""
        if self.fkeys is None:
            return None
        upsert = [self.fbytes[k] for k, fh in self.fkeys.items() if old.get(k) != fh]
        remove = [k for k in old if k not in self.fkeys]
        if len(upsert) + len(remove) > max(32, len(self.fkeys) // 3):
            return None
        return upsert, remove


class _HTTPServer(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = REQUEST_QUEUE_SIZE

    def __init__(self, addr, handler, map_server: MapServer, family=socket.AF_INET):
        self.address_family = family
        self.map_server = map_server
        self.open_sockets: set = set()
        self.sockets_lock = threading.Lock()
        self.deadlines: dict = {}  # socket -> monotonic time by which its request must have arrived
        self._reaper_stop = threading.Event()
        super().__init__(addr, handler)
        self._reaper = threading.Thread(target=self._reap, name="geoloc-map-server-reaper", daemon=True)
        self._reaper.start()

    def set_deadline(self, sock, seconds: float | None) -> None:
        with self.sockets_lock:
            if seconds is None:
                self.deadlines.pop(sock, None)
            else:
                self.deadlines[sock] = time.monotonic() + seconds

    def _reap(self) -> None:
        """Drop connections whose request did not arrive in time (a per-read timeout alone lets a client that
        sends one byte every few seconds hold a thread for ever)."""
        step = max(0.02, min(0.5, self.map_server.request_timeout_s / 5))
        while not self._reaper_stop.wait(step):
            now = time.monotonic()
            with self.sockets_lock:
                late = [s for s, t in self.deadlines.items() if t <= now]
                for s in late:
                    del self.deadlines[s]
            for s in late:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def server_close(self):
        self._reaper_stop.set()
        super().server_close()

    def process_request(self, request, client_address):
        with self.sockets_lock:
            self.open_sockets.add(request)
        super().process_request(request, client_address)

    def shutdown_request(self, request):
        with self.sockets_lock:
            self.open_sockets.discard(request)
            self.deadlines.pop(request, None)
        super().shutdown_request(request)

    def handle_error(self, request, client_address):
        import sys

        exc = sys.exc_info()[1]
        if isinstance(exc, (ConnectionError, TimeoutError, socket.timeout)):
            return  # a browser went away or a kept-alive connection was closed: normal
        log.error("map server: error serving %s\n%s", client_address, traceback.format_exc())

    def close_open_connections(self) -> None:
        """End kept-alive connections too, so nothing is served after stop()."""
        with self.sockets_lock:
            socks = list(self.open_sockets)
            self.open_sockets.clear()
        for s in socks:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass


class MapServer:
    """See the module docstring."""

    def __init__(self, data_provider: MapDataProvider, host: str = "127.0.0.1", port: int = 0,
                 tiles_url: str | None = None, tiles_attribution: str | None = None, *, static_root=None,
                 allowed_hosts: Iterable[str] | None = None, poll_ms: int = map_page.POLL_MS,
                 title: str = "geoloc map", request_timeout_s: float = REQUEST_TIMEOUT_S):
        for m in ("layers", "version", "on_map_select"):
            if not callable(getattr(data_provider, m, None)):
                raise TypeError(f"data_provider lacks {m}()")
        self.provider = data_provider
        self.host = host
        self._req_port = int(port)
        self.tiles_url = map_page.check_tiles_url(tiles_url)
        self.tiles_attribution = tiles_attribution
        self.poll_ms = int(poll_ms)
        self.title = title
        self.request_timeout_s = float(request_timeout_s)
        self._tokens: dict[str, str] = {}  # unguessable token in the page URL -> the app's client id
        self._token_of: dict[str, str] = {}
        self._static_root = static_root
        self.assets: dict = {}
        # host names a request's `Host` may carry (as `annotator.origins.split_host` gives them), "*" for any
        if allowed_hosts is not None:
            self.allowed_hosts = {split_host(h) for h in allowed_hosts} - {""}
        elif is_loopback(host):
            self.allowed_hosts = set(AllowedOrigins(host).hosts)  # the app's loopback policy: its aliases too
        else:
            self.allowed_hosts = {"*"}
        self._downloads: dict[str, _Download] = {}
        self._focus: dict[str | None, dict] = {}
        self._focus_seq = 0
        self._asked: dict[str, threading.Event] = {}  # client id -> set once its map page was asked for
        self._rev = 0
        self._lock = threading.Lock()
        self._cache: collections.OrderedDict = collections.OrderedDict()
        self._history: dict[str, collections.OrderedDict] = {}
        self._pages: dict[tuple, str] = {}  # rendered map pages, see _page_html
        self._httpd: _HTTPServer | None = None
        self._thread: threading.Thread | None = None

    # -- life cycle -----------------------------------------------------------------------------------------
    def start(self) -> MapServer:
        if self._httpd is not None:
            return self
        self.assets = load_assets(self._static_root)
        check_assets(self.assets)
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        self._httpd = _HTTPServer((self.host, self._req_port), _Handler, self, family)
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.05},
                                        name="geoloc-map-server", daemon=True)
        self._thread.start()
        log.info("map server on %s", self.url)
        return self

    def stop(self) -> None:
        httpd, self._httpd = self._httpd, None
        if httpd is None:
            return
        httpd.shutdown()
        httpd.server_close()
        httpd.close_open_connections()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._thread = None

    def __enter__(self) -> MapServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def port(self) -> int:
        if self._httpd is None:
            raise RuntimeError("map server not started")
        return int(self._httpd.server_address[1])

    @property
    def bound_host(self) -> str:
        if self._httpd is None:
            raise RuntimeError("map server not started")
        return str(self._httpd.server_address[0])

    @property
    def url(self) -> str:
        """Base URL, e.g. http://127.0.0.1:8081 (a wildcard host is shown as 127.0.0.1: pass the name the
        analyst's browser uses to `map_url(host=...)`)."""
        return self.base_url()

    @property
    def frame_host(self) -> str:
        """The host name for the map in the app's page (`iframe_url`): for a loopback server, the other loopback
        name than the app's own address (`localhost` beside `127.0.0.1`). A page from another site gets a
        browser process of its own (Chromium's site isolation), so the map's scripts and layout run beside the
        frame's canvas instead of taking turns with it on one main thread: on 2 cores with software WebGL the
        map was live 0.5-1 s sooner. Any other server keeps its own name."""
        h = self.host.strip("[]").lower()
        other = {"": "localhost", "0.0.0.0": "localhost", "127.0.0.1": "localhost",  # the app shows 127.0.0.1
                 "localhost": "127.0.0.1", "::": "127.0.0.1", "::1": "127.0.0.1"}.get(h)
        if other is None or not ({other, "*"} & self.allowed_hosts):
            return self.host
        return other

    def iframe_url(self, client_id) -> str:
        """The map page for the app's side panel (`frame_host`); `map_url` is the same page on the app's host."""
        return self.map_url(client_id, host=self.frame_host)

    def base_url(self, host: str | None = None) -> str:
        h = host or self.host
        if h in ("", "0.0.0.0"):
            h = "127.0.0.1"
        elif h == "::":
            h = "::1"
        if ":" in h and not h.startswith("["):
            h = f"[{h}]"
        return f"http://{h}:{self.port}"

    def client_token(self, client_id) -> str:
        """The unguessable token that stands for `client_id` in this server's URLs (made on first use). Only
        its token identifies a tab: another tab's small integer id is refused, so nobody can select in, or
        export as, someone else's tab."""
        cid = _check_client(str(client_id))
        with self._lock:
            tok = self._token_of.get(cid)
            if tok is None:
                tok = secrets.token_urlsafe(18)
                self._token_of[cid] = tok
                self._tokens[tok] = cid
            return tok

    def forget_client(self, client_id) -> None:
        """The tab is gone: its token no longer works."""
        with self._lock:
            self._asked.pop(str(client_id), None)
            tok = self._token_of.pop(str(client_id), None)
            if tok is not None:
                self._tokens.pop(tok, None)

    def client_of(self, token: str) -> str | None:
        """The client id a token stands for (None: not a token of this server)."""
        with self._lock:
            return self._tokens.get(token)

    def map_url(self, client_id=None, host: str | None = None) -> str:
        q = "" if client_id is None else "?" + urllib.parse.urlencode({"client": self.client_token(client_id)})
        return f"{self.base_url(host)}/map{q}"

    def download_url(self, name: str, client_id=None, host: str | None = None) -> str:
        q = "" if client_id is None else "?" + urllib.parse.urlencode({"client": self.client_token(client_id)})
        return f"{self.base_url(host)}/download/{name}{q}"

    # -- what the app calls ---------------------------------------------------------------------------------
    def register_download(self, name: str, producer: Callable, label: str | None = None,
                          pass_client: bool = False) -> None:
        if not DOWNLOAD_NAME_RE.match(name):
            raise ValueError(f"download name must match {DOWNLOAD_NAME_RE.pattern}: {name!r}")
        if not callable(producer):
            raise TypeError("producer must be callable")
        with self._lock:
            self._downloads[name] = _Download(name, producer, label, pass_client)
            self._rev += 1

    def unregister_download(self, name: str) -> None:
        with self._lock:
            self._downloads.pop(name, None)
            self._rev += 1

    def downloads(self) -> list[tuple[str, str]]:
        with self._lock:
            return [(d.name, d.label or d.name) for d in self._downloads.values()]

    def warm_up(self) -> None:
        """Render the map page's template for the provider's current bounds (what the first page asks for)."""
        try:
            _, _, fcs = self._layers(None)
            self._page_html(None, map_page.layer_bounds(fcs))
        except Exception as exc:  # the first page renders it then
            log.warning("map page warm-up failed: %s", exc)

    def _page_asked(self, client_id: str) -> threading.Event:
        with self._lock:
            return self._asked.setdefault(str(client_id), threading.Event())

    def wait_page_asked(self, client_id, timeout_s: float) -> bool:
        """Wait until the browser has asked for that client's map page (its iframe is in the page): the app builds
        the tab's controls after that, so the browser's main thread does not make the map wait for them."""
        return self._page_asked(_check_client(str(client_id))).wait(timeout_s)

    def set_focus(self, client_id, lat: float, lon: float, zoom: float | None = 20) -> None:
        """Make that client's map (None: pages without a client) centre on (lat, lon) once, at `zoom` (None keeps
        the analyst's zoom)."""
        if not (math.isfinite(lat) and math.isfinite(lon)):
            raise ValueError("focus needs a finite lat, lon")
        key = None if client_id is None else _check_client(str(client_id))
        with self._lock:
            self._focus_seq += 1
            self._focus[key] = {"seq": self._focus_seq, "lat": float(lat), "lon": float(lon),
                                "zoom": None if zoom is None else float(zoom)}

    # -- request helpers --------------------------------------------------------------------------------------
    def _version_text(self) -> str:
        return f"{int(self.provider.version())}.{self._rev}"

    def _layers(self, client_id):
        """(version text, {name: _Layer}, {name: dict}) for a client, cached per provider version."""
        version = self._version_text()  # read before the data: a change in between shows at the next poll
        with self._lock:
            hit = self._cache.get(client_id)
            if hit is not None and hit[0] == version:
                self._cache.move_to_end(client_id)
                return hit
        fcs = self.provider.layers(client_id) or {}
        ser = {str(name): _Layer.of(fc) for name, fc in fcs.items()}
        entry = (version, ser, fcs)
        with self._lock:
            self._cache[client_id] = entry
            self._cache.move_to_end(client_id)
            while len(self._cache) > CACHE_CLIENTS:
                self._cache.popitem(last=False)
            for name, lay in ser.items():  # remember recent contents, to answer with deltas
                if lay.fkeys is None:
                    continue
                hist = self._history.setdefault(name, collections.OrderedDict())
                hist[lay.hash] = lay.fkeys
                hist.move_to_end(lay.hash)
                while len(hist) > HISTORY_PER_LAYER:
                    hist.popitem(last=False)
        return entry

    def _page_html(self, token: str | None, bounds) -> str:
        """The folium page for a client token: rendered once per first view, downloads and tiles (folium takes
        0.2 s a page), with the token put into that copy."""
        key = (None if bounds is None else tuple(round(v, 6) for corner in bounds for v in corner),
               tuple(self.downloads()))
        with self._lock:
            tpl = self._pages.get(key)
        if tpl is None:
            tpl = map_page.build_map_page(
                map_page.TOKEN_SLOT, tiles_url=self.tiles_url, tiles_attribution=self.tiles_attribution,
                bounds=bounds, downloads=list(key[1]), poll_ms=self.poll_ms, title=self.title,
                initial_json=map_page.INITIAL_SLOT)
            with self._lock:
                self._pages[key] = tpl
                while len(self._pages) > 8:
                    self._pages.pop(next(iter(self._pages)))
        # the slot is a JSON string in the page's config: a page without a token gets null there
        return tpl.replace(f'"{map_page.TOKEN_SLOT}"', "null" if token is None else f'"{token}"')

    def _previous(self, name: str, h: str) -> dict | None:
        with self._lock:
            return self._history.get(name, {}).get(h)

    def _focus_for(self, client_id):
        with self._lock:
            return self._focus.get(client_id)


def _check_client(client_id: str) -> str:
    if not map_page.CLIENT_ID_RE.match(client_id):
        raise ValueError(f"bad client id {client_id!r}")
    return client_id


class _BadRequest(Exception):
    pass


class _Forbidden(Exception):
    pass


class _Handler(BaseHTTPRequestHandler):
    server_version = "geoloc-map"
    sys_version = ""
    protocol_version = "HTTP/1.1"
    timeout = 60  # an idle kept-alive connection is closed after this many seconds

    @property
    def ms(self) -> MapServer:
        return self.server.map_server

    def log_message(self, fmt, *args):  # quiet: the app's console is for the analyst
        log.debug("%s %s", self.address_string(), fmt % args)

    # -- plumbing -------------------------------------------------------------------------------------------
    def _send(self, status: int, body: bytes = b"", ctype: str = "text/plain; charset=utf-8",
              headers: dict | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Referrer-Policy", "no-referrer")
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _text(self, status: int, text: str) -> None:
        self._send(status, (text + "\n").encode("utf-8"), headers={"Cache-Control": "no-store"})

    def _json(self, obj, status: int = 200) -> None:
        self._send(status, json.dumps(obj, allow_nan=False, separators=(",", ":")).encode("utf-8"),
                   "application/json", {"Cache-Control": "no-store"})

    def _not_found(self) -> None:
        self._text(404, "not found")

    def _host_ok(self) -> bool:
        allowed = self.ms.allowed_hosts
        host = self.headers.get("Host")
        return "*" in allowed or (bool(host) and split_host(host) in allowed)

    def _route(self) -> tuple[str, dict] | None:
        raw = self.path
        if not raw.startswith("/") or raw.startswith("//"):
            return None
        path, _, query = raw.partition("?")
        try:
            params = urllib.parse.parse_qs(query, keep_blank_values=True, max_num_fields=8, strict_parsing=False)
        except ValueError:
            raise _BadRequest("bad query") from None
        return path, {k: v[-1] for k, v in params.items()}

    def _client(self, params) -> str | None:
        """The app's client id for the `?client=` token (None without one); a token this server did not give
        out (e.g. another tab's plain client id) is refused."""
        return self._resolve(params.get("client"))

    def _resolve(self, token) -> str | None:
        if token is None or token == "":
            return None
        if not isinstance(token, str) or not map_page.CLIENT_ID_RE.match(token):
            raise _BadRequest("bad client id")
        cid = self.ms.client_of(token)
        if cid is None:
            raise _Forbidden("unknown client token: open the map from the app's side panel")
        return cid

    # -- a deadline for each request (slowloris) ----------------------------------------------------------
    def setup(self):
        super().setup()
        self.connection.settimeout(self.ms.request_timeout_s)

    def handle_one_request(self):
        # the request line, the headers and (for POST) the body must arrive within request_timeout_s; the
        # idle wait for the next request on a kept-alive connection counts too
        self.server.set_deadline(self.connection, self.ms.request_timeout_s)
        try:
            super().handle_one_request()
        finally:
            self.server.set_deadline(self.connection, None)

    def _arrived(self) -> None:
        """The whole request is in: what follows (producing a download) may take as long as it needs."""
        self.server.set_deadline(self.connection, None)

    def _guard(self, fn) -> None:
        try:
            if not self._host_ok():
                self._text(403, "host not allowed")
                return
            fn()
        except _BadRequest as exc:
            self.close_connection = True  # what follows on this connection cannot be trusted either
            self._text(400, str(exc))
        except _Forbidden as exc:
            self._text(403, str(exc))
        except (BrokenPipeError, ConnectionResetError):
            pass
        except Exception:  # a bug must not kill the server thread; say so and log it
            log.error("map server error on %s %s\n%s", self.command, self.path, traceback.format_exc())
            try:
                self._text(500, "internal error")
            except OSError:
                pass

    # -- GET --------------------------------------------------------------------------------------------------
    def do_GET(self):  # noqa: N802 - http.server's name
        self._guard(self._get)

    def do_HEAD(self):  # noqa: N802
        self._guard(self._get)

    def _get(self):
        self._arrived()
        r = self._route()
        if r is None:
            return self._not_found()
        path, params = r
        if path == "/map":
            return self._page(params)
        if path.startswith("/static/"):
            asset = self.ms.assets.get(path[len("/static/"):])
            if asset is None:
                return self._not_found()
            if self.headers.get("If-None-Match") == asset.etag:
                return self._send(304, b"", asset.content_type, {"ETag": asset.etag, "Cache-Control": "no-cache"})
            return self._send(200, asset.data, asset.content_type, {"ETag": asset.etag, "Cache-Control": "no-cache"})
        if path == "/api/version":
            client = self._client(params)
            return self._json({"version": self.ms._version_text(), "focus": self.ms._focus_for(client)})
        if path == "/api/layers.geojson":
            return self._layers(params)
        if path.startswith("/download/"):
            name = path[len("/download/"):]
            with self.ms._lock:
                d = self.ms._downloads.get(name) if DOWNLOAD_NAME_RE.match(name) else None
            if d is None:
                return self._not_found()
            return self._download(d, params)
        if path in ("/api/select", "/api/view"):
            return self._text(405, "POST only")
        return self._not_found()

    def _csp(self) -> str:
        img = "'self' data:"
        if self.ms.tiles_url:
            u = urllib.parse.urlsplit(self.ms.tiles_url)
            netloc = u.netloc
            if "{" in netloc:  # e.g. {s}.tile.example.org: any subdomain of the rest
                netloc = "*." + netloc.split(".", 1)[1] if "." in netloc else netloc
            img += f" {u.scheme}://{netloc}"
        return ("default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
                f"img-src {img}; connect-src 'self'; object-src 'none'; base-uri 'none'; form-action 'none'")

    def _page(self, params):
        """The map page, with this client's current layers in it (`map_page.INITIAL_ID`): the page draws them as
        soon as its scripts have run, without waiting for two API round trips first."""
        client = self._client(params)
        if client is not None:
            self.ms._page_asked(client).set()
        _, _, fcs = self.ms._layers(client)
        page = self.ms._page_html(params.get("client") or None, map_page.layer_bounds(fcs))
        focus = json.dumps(self.ms._focus_for(client)).encode()
        initial = b'{"focus":' + focus + b',"layers":' + self._layers_body(client, {}) + b"}"
        body = page.encode("utf-8").replace(map_page.INITIAL_SLOT.encode(), map_page.script_json_bytes(initial), 1)
        self._send(200, body, "text/html; charset=utf-8",
                   {"Cache-Control": "no-store", "Content-Security-Policy": self._csp()})

    def _layers(self, params):
        client = self._client(params)
        known = {}
        for part in (params.get("known") or "").split(","):
            name, _, h = part.partition(":")
            if name and h:
                known[name] = h
        self._send(200, self._layers_body(client, known), "application/json", {"Cache-Control": "no-store"})

    def _layers_body(self, client, known: dict[str, str]) -> bytes:
        """The `/api/layers.geojson` answer for a client that has the layer contents `known` {name: hash}."""
        version, ser, _ = self.ms._layers(client)
        chunks = [b'{"version":', json.dumps(version).encode(), b',"layers":{']
        for i, (name, lay) in enumerate(ser.items()):
            if i:
                chunks.append(b",")
            chunks += [json.dumps(name).encode(), b':{"hash":', json.dumps(lay.hash).encode()]
            have = known.get(name)
            old = self.ms._previous(name, have) if have and have != lay.hash else None
            delta = lay.delta_from(old) if old is not None else None
            if have == lay.hash:
                chunks.append(b',"data":null}')
            elif delta is not None:
                upsert, remove = delta
                chunks += [b',"data":null,"delta":{"from":', json.dumps(have).encode(), b',"upsert":[',
                           b",".join(upsert), b'],"remove":', json.dumps(remove).encode(), b"}}"]
            else:
                chunks += [b',"data":', lay.body, b"}"]
        chunks.append(b"}}")
        return b"".join(chunks)

    def _download(self, d: _Download, params):
        client = self._client(params)
        if client is None:  # every export is attributed to the tab whose link was clicked (and audited)
            raise _Forbidden("downloads need the link of an app tab (open them from the app's Export tab)")
        t0 = time.perf_counter()
        try:
            filename, data, ctype = d.producer(client) if d.pass_client else d.producer()
        except InputError as exc:
            return self._text(409, f"cannot export {d.name}: {exc}")
        if isinstance(data, str):
            data = data.encode("utf-8")
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise TypeError(f"download producer {d.name!r} returned {type(data).__name__}, not bytes")
        log.info("download %s (%d bytes) in %.0f ms", d.name, len(data), (time.perf_counter() - t0) * 1e3)
        self._send(200, bytes(data), str(ctype or "application/octet-stream"),
                   {"Content-Disposition": content_disposition(filename), "Cache-Control": "no-store"})

    # -- POST -------------------------------------------------------------------------------------------------
    def do_POST(self):  # noqa: N802
        self._guard(self._post)

    def _length(self) -> int:
        if self.headers.get("Transfer-Encoding"):
            self.close_connection = True
            raise _BadRequest("send a Content-Length (no Transfer-Encoding)")
        raw = self.headers.get_all("Content-Length") or []
        if not raw:
            return 0
        if len(set(raw)) != 1 or not raw[0].strip().isdigit() or not raw[0].strip().isascii():
            self.close_connection = True
            raise _BadRequest("bad Content-Length")
        return int(raw[0].strip())

    def _origin_ok(self) -> bool:
        """POST only from this server's own pages: the Origin (sent by every browser on a POST) must be
        http://<the Host asked for>; `null` (sandboxed frames, file: pages, some redirects) and others are not."""
        origin = self.headers.get("Origin")
        if origin is None:
            return True  # not a browser (curl, a test): no other site's page can post without an Origin
        u = urllib.parse.urlsplit(origin.strip())
        return (u.scheme in ("http", "https") and bool(u.netloc) and u.path in ("", "/")
                and u.netloc.lower() == (self.headers.get("Host") or "").strip().lower())

    def _post(self):
        r = self._route()
        length = self._length()
        if r is None or r[0] not in ("/api/select", "/api/view"):
            self._drain(length)
            return self._not_found()
        if length > MAX_POST_BYTES:
            self.close_connection = True
            return self._text(413, "too large")
        body = self.rfile.read(length)
        if len(body) != length:
            self.close_connection = True
            raise _BadRequest("the body is shorter than its Content-Length")
        self._arrived()
        ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
        if ctype != "application/json":
            return self._text(415, "send application/json")
        if not self._origin_ok():
            return self._text(403, "cross-origin request refused")
        try:
            msg = json.loads(body or b"{}")
        except (ValueError, UnicodeDecodeError, RecursionError):
            raise _BadRequest("body is not JSON (or nested too deeply)") from None
        if not isinstance(msg, dict):
            raise _BadRequest("body must be a JSON object")
        if r[0] == "/api/view":
            return self._view(msg)
        oid = msg.get("object_id")
        if isinstance(oid, bool) or not (isinstance(oid, int) or (isinstance(oid, str) and 0 < len(oid) <= 64
                                                                   and oid.isprintable())):
            raise _BadRequest("object_id must be an integer or a short string (no NUL or other control character)")
        client = self._resolve(msg.get("client"))
        self.ms.provider.on_map_select(client, oid)
        self._json({"ok": True})

    def _view(self, msg: dict):
        vals = [msg.get(k) for k in ("lat", "lon", "zoom")]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in vals) \
                or not (-90 <= vals[0] <= 90 and -180 <= vals[1] <= 180 and 0 <= vals[2] <= map_page.MAX_ZOOM):
            raise _BadRequest("lat, lon and zoom must be finite numbers in range")
        client = self._resolve(msg.get("client"))
        fn = getattr(self.ms.provider, "on_map_view", None)
        if client is not None and fn is not None:
            fn(client, float(vals[0]), float(vals[1]), float(vals[2]))
        self._json({"ok": True})

    def _drain(self, length: int) -> None:
        if 0 < length <= MAX_POST_BYTES:
            self.rfile.read(length)
        elif length:
            self.close_connection = True
