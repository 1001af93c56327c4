"""Cross-site websocket hijacking in a real browser: a page from another origin cannot use the app.

An attacker's page (served from 127.0.0.2, another origin) opens a websocket to the app exactly as viser's own
client does. Before the Origin check it received the GUI and the frame and could store an observation.
"""

from __future__ import annotations

import http.server
import threading

import pytest
import viser

ATTACK_PAGE = """<!doctype html><title>not the app</title><script>
window.result = {opened: false, messages: 0, closed: false};
const ws = new WebSocket("ws://127.0.0.1:%(port)d", ["viser-v%(version)s"]);
ws.onopen = () => { window.result.opened = true; };
ws.onmessage = () => { window.result.messages += 1; };
ws.onclose = (e) => { window.result.closed = true; window.result.code = e.code; };
</script>"""


@pytest.fixture
def attacker_site(app):
    body = (ATTACK_PAGE % {"port": app.server.get_port(), "version": viser.__version__}).encode()

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.2", 0), Handler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield f"http://127.0.0.2:{srv.server_address[1]}/"
    srv.shutdown()
    srv.server_close()


def test_a_page_from_another_origin_gets_nothing(browser, app, attacker_site, e2e):
    context = browser.new_context()
    page = context.new_page()
    try:
        page.goto(attacker_site)
        page.wait_for_function("window.result && window.result.closed", timeout=30000)
        result = page.evaluate("window.result")
        assert result["opened"] is False and result["messages"] == 0, result
        assert app.clients.all() == [], "the foreign page became a client of the app"
    finally:
        context.close()
    # the app's own page on the same server still works (the check is not refusing everything)
    tab = e2e.Tab(browser, app, "Own origin")
    try:
        assert len(app.clients.all()) == 1
    finally:
        tab.close()
