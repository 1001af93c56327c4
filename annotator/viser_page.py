"""The page viser serves at `/`, with one script of ours put first in its `<head>` (`start_viser` serves it).

Why: viser 1.1.1 calls `preventDefault()` in its `pointerdown` handler on scene nodes with a drag binding (the
frame's no-op left drag that keeps the view from orbiting, `annotator.frame_view`), and react-three-fiber registers
that handler as a *passive* listener, so Chromium logs "Unable to preventDefault inside passive event listener
invocation" as a console error on every click in the frame (issue 13 point 9). In a passive listener that call
does nothing anyway, so the script makes it do nothing silently: passive `pointerdown` listeners get an event whose
`preventDefault` is a no-op while they run (focus and everything else behave exactly as before); the rest of the
page is viser's, byte for byte. If viser's page has no `<head>` the page is served unchanged.
"""

from __future__ import annotations

import gzip
import http
import threading
from pathlib import Path

SCRIPT = ("<script>(function(){var P=EventTarget.prototype,add=P.addEventListener,rm=P.removeEventListener,"
          "wrapped=new WeakMap();function passive(o){return !!(o&&typeof o==='object'&&o.passive);}"
          "P.addEventListener=function(t,fn,o){if(t==='pointerdown'&&passive(o)&&typeof fn==='function'){"
          "var w=wrapped.get(fn);if(!w){w=wrap(fn);wrapped.set(fn,w);}return add.call(this,t,w,o);}"
          "return add.call(this,t,fn,o);};"
          "function wrap(f){return function(e){e.preventDefault=function(){};"
          "try{return f.call(this,e);}finally{delete e.preventDefault;}};}"
          "P.removeEventListener=function(t,fn,o){"
          "return rm.call(this,t,(typeof fn==='function'&&wrapped.get(fn))||fn,o);};"
          "})();</script>")
PATHS = ("/", "/index.html")

_lock = threading.Lock()
_cache: dict[bool, bytes] = {}


def viser_index() -> Path:
    import viser

    return Path(viser.__file__).parent / "client" / "build" / "index.html"


def patched_html(html: str) -> str:
    i = html.find("<head>")
    return html if i < 0 else html[: i + 6] + SCRIPT + html[i + 6:]


def page_bytes(gzipped: bool) -> bytes:
    with _lock:
        if gzipped not in _cache:
            data = patched_html(viser_index().read_text(encoding="utf-8")).encode("utf-8")
            _cache[gzipped] = gzip.compress(data, 6) if gzipped else data
        return _cache[gzipped]


def respond(request):
    """viser's page with our script for `GET /` (a websockets `Response`), else None (viser answers)."""
    if request.headers.get("Upgrade") == "websocket" or request.path.partition("?")[0] not in PATHS:
        return None
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    use_gzip = "gzip" in request.headers.get("Accept-Encoding", "")
    body = page_bytes(use_gzip)
    headers = Headers({"Content-Type": "text/html; charset=utf-8", "Content-Length": str(len(body)),
                       "Content-Encoding": "gzip" if use_gzip else "identity"})
    return Response(http.HTTPStatus.OK, "OK", headers, body)
