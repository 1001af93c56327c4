"""The map side server under load and abuse : a burst of 500 connections, slow headers, bad
Content-Length, deeply nested JSON, `Origin: null`, downloads without or with someone else's client id."""

from __future__ import annotations

import http.client
import socket
import threading

import pytest
from map_demo import demo_layers
from test_map_server import get, post_json, request, tok

from annotator import map_page
from annotator.map_server import InMemoryMapData, MapServer


@pytest.fixture()
def data():
    return InMemoryMapData(demo_layers(n_objects=4, duration_s=30.0))


@pytest.fixture()
def server(data):
    srv = MapServer(data, host="127.0.0.1", port=0, request_timeout_s=0.5).start()
    seen = []
    srv.register_download("backup", lambda cid: seen.append(cid) or ("b.zip", b"PK", "application/zip"),
                          pass_client=True)
    srv.register_download("plain", lambda: ("p.csv", b"a\n", "text/csv"))
    srv.seen = seen
    yield srv
    srv.stop()


def test_500_concurrent_requests_all_complete(data):
    srv = MapServer(data, host="127.0.0.1", port=0).start()
    try:
        n = 500
        go = threading.Barrier(n)
        results: list = []

        def one():
            go.wait()
            try:  # a refused or dropped connection shows as an error here, not as a wait
                c = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=30)
                c.request("GET", "/api/version", headers={"Host": f"127.0.0.1:{srv.port}"})
                r = c.getresponse()
                r.read()
                results.append(r.status)
                c.close()
            except OSError as exc:
                results.append(repr(exc))

        threads = [threading.Thread(target=one) for _ in range(n)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        assert results.count(200) == n, [r for r in results if r != 200][:5]
    finally:
        srv.stop()


def _dribble(port: int, payload: bytes, pace_s: float) -> tuple[int, bool]:
    """Send `payload` one byte at a time, `pace_s` apart (the attack itself); (bytes sent, closed by server)."""
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    sent = 0
    try:
        for b in payload:
            try:
                s.sendall(bytes([b]))
            except OSError:
                return sent, True
            sent += 1
            s.settimeout(pace_s)
            try:
                if s.recv(1024) == b"":
                    return sent, True
            except TimeoutError:
                pass
            except OSError:
                return sent, True
        return sent, False
    finally:
        s.close()


def test_slow_headers_are_dropped_after_the_request_timeout(server):
    line = f"GET /api/version HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n".encode()
    slow = line + b"X-Slow: " + b"a" * 400 + b"\r\n\r\n"  # 0.05 s a byte: 20+ s if never dropped
    sent, closed = _dribble(server.port, slow, 0.05)
    assert closed and sent < len(slow), f"still open after {sent} of {len(slow)} bytes"
    # an idle connection that never sends a byte is dropped too
    s = socket.create_connection(("127.0.0.1", server.port), timeout=20)
    try:
        assert s.recv(10) == b""
    finally:
        s.close()
    assert get(server, "/api/version")[0] == 200  # and the server still serves


@pytest.mark.parametrize("length", ["abc", "-1", "1e3", "+5", "5 5", "0x10", "1_000"])
def test_a_bad_content_length_is_400(server, length):
    status, _, body = request(server, "POST", "/api/select", None,
                              {"Content-Type": "application/json", "Content-Length": length})
    assert status == 400, (length, status, body)
    assert b"Content-Length" in body


def test_deeply_nested_json_is_400_not_500(server, data):
    for body in [b"[" * 4000, b'{"object_id": ' + b"[" * 2000 + b"]" * 2000 + b"}",
                 b'{"a":' * 600 + b"1" + b"}" * 600]:
        status, _, text = request(server, "POST", "/api/select", body, {"Content-Type": "application/json"})
        assert status == 400, (body[:20], status, text)
    assert data.selections == []


def test_post_from_null_or_foreign_origins_is_refused(server, data):
    t = tok(server, 3)
    port = server.port
    for origin in ["null", "http://evil.example", f"http://127.0.0.1:{port}.evil.example",
                   f"http://127.0.0.1:{port + 1}", f"file://127.0.0.1:{port}", ""]:
        assert post_json(server, {"client": t, "object_id": 1}, {"Origin": origin})[0] == 403, origin
    assert data.selections == []
    assert post_json(server, {"client": t, "object_id": 2}, {"Origin": f"http://127.0.0.1:{port}"})[0] == 200
    assert data.selections == [("3", 2)]


def test_client_ids_are_unguessable_tokens_and_another_tabs_id_is_refused(server, data):
    t3, t4 = tok(server, 3), tok(server, 4)
    assert t3 != t4 and len(t3) >= 20 and map_page.CLIENT_ID_RE.match(t3)
    assert tok(server, 3) == t3  # stable for the tab
    assert server.map_url(3).endswith(f"/map?client={t3}") and "client=3" not in server.map_url(3)
    # the tab's plain viser id (a small integer anyone can guess) is not accepted anywhere
    assert get(server, "/download/backup?client=3")[0] == 403
    assert post_json(server, {"client": "3", "object_id": 1})[0] == 403
    assert get(server, "/api/version?client=3")[0] == 403
    assert get(server, "/map?client=4")[0] == 403
    assert data.selections == [] and server.seen == []
    # the token attributes the export to its tab, and the page echoes the token, never the id
    assert get(server, f"/download/backup?client={t4}")[0] == 200 and server.seen == ["4"]
    page = get(server, f"/map?client={t3}")[2].decode()
    assert f'"client":"{t3}"' in page
    server.forget_client(3)
    assert get(server, f"/map?client={t3}")[0] == 403


def test_downloads_without_a_client_are_refused(server):
    for path in ["/download/backup", "/download/plain", "/download/backup?client="]:
        status, _, body = get(server, path)
        assert status == 403 and b"app tab" in body, path
    assert server.seen == []
    assert get(server, f"/download/plain?client={tok(server, 9)}")[0] == 200


def test_request_timeout_does_not_cut_a_slow_download(server):
    def slow(cid):  # an export that takes longer than the request timeout: the request had fully arrived
        threading.Event().wait(4 * server.request_timeout_s)
        return "s.bin", b"ok", "application/octet-stream"

    server.register_download("slow", slow, pass_client=True)
    status, _, body = get(server, f"/download/slow?client={tok(server, 5)}")
    assert status == 200 and body == b"ok"
