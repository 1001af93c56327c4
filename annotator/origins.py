"""Who may talk to the app's two servers: the `Host` and `Origin` checks of viser's port and the map server's.

A browser page from any other site can open a websocket to `ws://127.0.0.1:8080` (browsers do not apply the
same-origin policy to websockets) and a DNS-rebinding page can make its own name point at 127.0.0.1; with no
authentication, either could read and write the session. So both servers answer only requests whose

* `Host` names this server: the bound address, its `localhost` / `127.0.0.1` / `[::1]` aliases when bound to
  loopback, the machine's own names and addresses when bound to a wildcard (`0.0.0.0`, `::`), and the host of every
  `--allow-origin` (a reverse proxy that keeps the browser's `Host`);
* `Origin`, when the request has one (browsers send it on every websocket handshake and every cross-origin or POST
  request), is one of this server's own origins (`http://<allowed host>:<the port the request came in on>`) or an
  `--allow-origin` given exactly (`https://annotate.example.org`). `Origin: null` (sandboxed frames, `file://`
  pages) is refused. A request without `Origin` is not from a web page's script and is allowed (tests, `curl`).

Everything else gets 403 before any session data is sent. How the check sits in front of viser: viser starts its
server through `websockets.asyncio.server.serve(..., process_request=...)` and has no hook of its own, so
`start_viser` wraps that call while viser starts, putting `AllowedOrigins.refusal` before viser's own
`process_request` (which serves the client bundle); it fails closed (refuses to start) if viser starts its server
some other way. There is still NO authentication: anyone who can reach an allowed address can use the app.
"""

from __future__ import annotations

import ipaddress
import re
import socket
import threading
import urllib.parse
from collections.abc import Iterable
from dataclasses import dataclass, field

LOOPBACK_NAMES = frozenset({"localhost", "localhost.localdomain", "127.0.0.1", "::1"})
WILDCARD_HOSTS = frozenset({"0.0.0.0", "::", ""})


def is_loopback(host: str) -> bool:
    """True for `localhost`, 127.0.0.0/8 and ::1 (with or without brackets)."""
    h = host.strip().strip("[]").lower()
    if h in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def _machine_names() -> set[str]:
    names = {socket.gethostname().lower(), socket.getfqdn().lower()}
    for name in list(names):
        try:
            names.update(a[4][0].lower() for a in socket.getaddrinfo(name, None))
        except OSError:
            pass
    return {n for n in names if n}


_HOST_PORT = re.compile(r"(?:\[([0-9a-f:.]+)\]|([a-z0-9._-]+))(?::([0-9]{1,5}))?")


def split_host(host_header: str) -> str:
    """The host name of a `Host` header value (`[::1]:8080` -> `::1`, `Example.org:80` -> `example.org`), or of a
    bare host name or IPv6 address; '' for anything that is not `host[:port]` (RFC 9110), which no server
    answers to. Read loosely (the text before the last colon), `127.0.0.1:8080@evil.example` was loopback."""
    h = host_header.strip().lower()
    m = _HOST_PORT.fullmatch(h)
    if m:
        return m.group(1) or m.group(2)
    try:
        return h if ipaddress.IPv6Address(h) else ""
    except ValueError:
        return ""


def normalise_origin(origin: str) -> str:
    """`scheme://host[:port]` in lower case with a default port dropped; raises ValueError for anything else."""
    p = urllib.parse.urlsplit(origin.strip())
    if p.scheme not in ("http", "https") or not p.hostname or p.path not in ("", "/") or p.query or p.fragment \
            or p.username or p.password:
        raise ValueError(f"not an origin (scheme://host[:port]): {origin!r}")
    port = p.port
    host = p.hostname.lower()
    host = f"[{host}]" if ":" in host else host
    default = {"http": 80, "https": 443}[p.scheme]
    return f"{p.scheme}://{host}" + ("" if port in (None, default) else f":{port}")


@dataclass
class AllowedOrigins:
    """The `Host` / `Origin` policy of one server bound to `bind_host` (see the module docstring)."""

    bind_host: str
    extra_origins: Iterable[str] = ()
    hosts: set[str] = field(init=False)
    origins: set[str] = field(init=False)

    def __post_init__(self):
        self.origins = {normalise_origin(o) for o in self.extra_origins}
        bind = self.bind_host.strip().strip("[]").lower()
        hosts = {bind}
        if is_loopback(bind):
            hosts |= LOOPBACK_NAMES
        elif bind in WILDCARD_HOSTS:
            hosts |= LOOPBACK_NAMES | _machine_names()
        hosts |= {split_host(urllib.parse.urlsplit(o).netloc) for o in self.origins}
        self.hosts = hosts - {""}

    def host_ok(self, host_header: str | None) -> bool:
        return bool(host_header) and split_host(host_header) in self.hosts

    def origin_ok(self, origin: str | None, port: int | None) -> bool:
        """`origin` is None when the request has no `Origin` header; `port` is the port the request came in on."""
        if origin is None:
            return True
        try:
            o = normalise_origin(origin)
        except ValueError:
            return False  # "null" and anything malformed
        if o in self.origins:
            return True
        p = urllib.parse.urlsplit(o)
        return p.scheme == "http" and (p.hostname or "") in self.hosts and port is not None and p.port == port

    def refusal(self, host_header: str | None, origin: str | None, port: int | None) -> str | None:
        """Why a request must be refused (403), or None when it may go on."""
        if not self.host_ok(host_header):
            return f"forbidden: Host {host_header!r} is not this server"
        if not self.origin_ok(origin, port):
            return f"forbidden: Origin {origin!r} may not use this server"
        return None


# --------------------------------------------------------------------------------------------- viser's port

_PATCH_LOCK = threading.Lock()


def start_viser(policy: AllowedOrigins, **viser_kwargs):
    """`viser.ViserServer(**viser_kwargs)` with `policy` checked on every HTTP request and websocket handshake."""
    import http

    import viser
    import websockets.asyncio.server as ws_server

    from annotator import viser_page

    original = ws_server.serve
    wrapped: list[bool] = []

    def guarded_serve(handler, *args, process_request=None, **kwargs):
        wrapped.append(True)

        def check(connection, request):
            try:
                port = int(connection.local_address[1])
            except (AttributeError, IndexError, TypeError, ValueError):
                port = None
            hosts, origins = request.headers.get_all("Host"), request.headers.get_all("Origin")
            if len(hosts) != 1 or len(origins) > 1:
                why = "forbidden: one Host header and at most one Origin header, please"
            else:
                why = policy.refusal(hosts[0], origins[0] if origins else None, port)
            if why is not None:
                return connection.respond(http.HTTPStatus.FORBIDDEN, why + "\n")
            if process_request is None:
                return None
            return viser_page.respond(request) or process_request(connection, request)

        return original(handler, *args, process_request=check, **kwargs)

    with _PATCH_LOCK:
        ws_server.serve = guarded_serve
        try:
            server = viser.ViserServer(**viser_kwargs)
        finally:
            ws_server.serve = original
    if not wrapped:
        server.stop()
        raise RuntimeError("this viser version starts its server without websockets.asyncio.server.serve: the "
                           "Origin/Host check cannot be installed (see annotator/origins.py)")
    return server
