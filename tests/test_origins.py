"""The app port refuses foreign `Host` and `Origin` headers (cross-site websocket hijacking, DNS rebinding).

Real viser servers on 127.0.0.1 and a raw websocket client sending the headers an attacker's page would.
"""

from __future__ import annotations

import http.client

import pytest
import viser
import websockets.exceptions
import websockets.sync.client

from annotator.origins import AllowedOrigins, is_loopback, normalise_origin, split_host, start_viser

SUBPROTOCOL = f"viser-v{viser.__version__}"


@pytest.fixture
def guarded():
    server = start_viser(AllowedOrigins("127.0.0.1", ["https://annotate.example.org"]), host="127.0.0.1", port=0,
                         verbose=False)
    server.gui.add_markdown("session data: SECRET-MARKER")
    yield server
    server.stop()


def ws_connect(port: int, origin: str | None, host: str | None = None):
    """A websocket handshake to 127.0.0.1:port as a page at `origin` would send it, naming `host` in `Host`."""
    import socket

    headers = {} if origin is None else {"Origin": origin}
    sock = socket.create_connection(("127.0.0.1", port), timeout=20)
    return websockets.sync.client.connect(f"ws://{host or f'127.0.0.1:{port}'}", sock=sock,
                                          additional_headers=headers, subprotocols=[SUBPROTOCOL], open_timeout=20,
                                          compression=None, max_size=None)


def received_text(conn, n: int = 50) -> bytes:
    """What the server sends a fresh client first (viser's GUI replay), as bytes."""
    out = b""
    for _ in range(n):
        try:
            msg = conn.recv(timeout=5)
        except TimeoutError:
            break
        out += _plain(msg if isinstance(msg, bytes) else msg.encode())
        if b"SECRET-MARKER" in out:
            break
    return out


def _plain(msg: bytes) -> bytes:
    """viser's binary messages carry zstd frames: decompress the first one so the text in it can be found."""
    import zstandard

    at = msg.find(b"\x28\xb5\x2f\xfd")
    if at < 0:
        return msg
    return msg[:at] + zstandard.ZstdDecompressor().decompressobj().decompress(msg[at:])


def get(port: int, path: str = "/", host: str | None = None, origin: str | None = None):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=20)
    conn.putrequest("GET", path, skip_host=True)
    conn.putheader("Host", host if host is not None else f"127.0.0.1:{port}")
    if origin is not None:
        conn.putheader("Origin", origin)
    conn.endheaders()
    r = conn.getresponse()
    body = r.read()
    conn.close()
    return r.status, body


def test_the_own_origin_gets_the_session(guarded):
    port = guarded.get_port()
    for origin in (f"http://127.0.0.1:{port}", f"http://localhost:{port}", "https://annotate.example.org", None):
        with ws_connect(port, origin) as conn:
            assert b"SECRET-MARKER" in received_text(conn), origin


@pytest.mark.parametrize("origin", ["http://evil.example", "null", "http://127.0.0.2:{port}",
                                    "http://127.0.0.1:{other}", "https://127.0.0.1:{port}",
                                    "http://annotate.example.org", "http://127.0.0.1:{port}.evil.example",
                                    "file://", ""])
def test_a_foreign_origin_is_refused_before_any_data(guarded, origin):
    port = guarded.get_port()
    origin = origin.format(port=port, other=port + 1)
    with pytest.raises(websockets.exceptions.InvalidStatus) as exc:
        ws_connect(port, origin)
    assert exc.value.response.status_code == 403
    assert b"SECRET-MARKER" not in (exc.value.response.body or b"")


@pytest.mark.parametrize("host", ["evil.example", "evil.example:{port}", "127.0.0.1.nip.io:{port}"])
def test_a_foreign_host_is_refused_on_http_and_websocket(guarded, host):
    """DNS rebinding: the attacker's name resolves to 127.0.0.1, so the browser sends `Host: evil.example`."""
    port = guarded.get_port()
    host = host.format(port=port)
    status, body = get(port, "/", host=host)
    assert status == 403 and b"<script" not in body
    with pytest.raises(websockets.exceptions.InvalidStatus) as exc:
        ws_connect(port, None, host=host)
    assert exc.value.response.status_code == 403


@pytest.mark.parametrize("host", ["127.0.0.1:{port}@evil.example", "[::1]:{port}@evil.example",
                                  "localhost:{port}/x", "127.0.0.1:{port} x", "127.0.0.1:{port}:{port}"])
def test_a_host_header_that_is_not_host_and_port_is_refused(guarded, host):
    """Read as the text before its last colon, `Host: 127.0.0.1:PORT@evil.example` was loopback."""
    port = guarded.get_port()
    status, body = get(port, "/", host=host.format(port=port))
    assert status == 403 and b"<script" not in body


def test_the_own_host_gets_the_client_bundle(guarded):
    port = guarded.get_port()
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"[::1]:{port}", "annotate.example.org"):
        status, body = get(port, "/", host=host)
        assert status == 200 and b"<script" in body, host


def test_policy_rules():
    p = AllowedOrigins("127.0.0.1", ["https://Proxy.Example.org:8443/"])
    assert p.origins == {"https://proxy.example.org:8443"}
    assert p.host_ok("proxy.example.org:8443") and p.host_ok("LOCALHOST:1") and p.host_ok("[::1]:80")
    assert not p.host_ok(None) and not p.host_ok("") and not p.host_ok("127.0.0.2:80")
    assert p.origin_ok("http://127.0.0.1:8080", 8080) and not p.origin_ok("http://127.0.0.1:8080", 8081)
    assert p.origin_ok(None, 8080) and not p.origin_ok("null", 8080) and not p.origin_ok("http://x", None)
    assert not AllowedOrigins("192.0.2.7").host_ok("localhost")  # a non-loopback bind does not answer to localhost
    assert AllowedOrigins("0.0.0.0").host_ok("localhost:8080")
    assert split_host("[::1]:8080") == "::1" and split_host("Example.org:80") == "example.org"
    assert split_host("::1") == "::1" and split_host("localhost") == "localhost"
    for bad in ("127.0.0.1:8080@evil.example", "127.0.0.1:80:80", "127.0.0.1:x", "[::1]x", "a b", "127.0.0.1:123456"):
        assert split_host(bad) == "" and not p.host_ok(bad), bad
    assert normalise_origin("HTTP://a.b:80") == "http://a.b"
    assert is_loopback("127.3.4.5") and is_loopback("[::1]") and not is_loopback("0.0.0.0")
    for bad in ("ftp://a", "http://a/path", "a.b", "http://u:p@a"):
        with pytest.raises(ValueError):
            normalise_origin(bad)


def test_the_annotator_refuses_a_bad_allow_origin(capsys, tmp_path):
    from annotator.app import main

    assert main([str(tmp_path / "s"), "--allow-origin", "not-an-origin"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--allow-origin" in err[0]
