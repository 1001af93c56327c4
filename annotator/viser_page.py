"""The page viser serves at `/`, with one script of ours put first in its `<head>` (`start_viser` serves it).

Why: viser 1.1.1 calls `preventDefault()` in its `pointerdown` handler on scene nodes with a drag binding (the
frame's no-op left drag that keeps the view from orbiting, `annotator.frame_view`), and react-three-fiber registers
that handler as a *passive* listener, so Chromium logs "Unable to preventDefault inside passive event listener
invocation" as a console error on every click in the frame, which buries real errors. In a passive listener that call
does nothing anyway, so the script makes it do nothing silently: passive `pointerdown` listeners get an event whose
`preventDefault` is a no-op while they run (focus and everything else behave exactly as before); the rest of the
page is viser's, byte for byte. If viser's page has no `<head>` the page is served unchanged.

The same script tells the server when the first frame is on the screen (the frame first, the
controls and the map after it, not competing with it for the browser's one main thread). WebGL uploads the frame's
image as a texture in the animation frame that draws it; the script notes the first upload of an image of at least
`MIN_FRAME_PX` (the frame, not the 2x2 surround or a 1x1 placeholder) and, `FRAMES_AFTER_UPLOAD` animation frames
later (that frame composited), the time. The server asks for it as the localStorage item `FIRST_FRAME_KEY` (viser
puts a prefix of its own before the key), which the script answers from the page itself (null until then), so
every tab answers for its own page, never for another tab's.
"""

from __future__ import annotations

import gzip
import http
import json
import threading
from pathlib import Path

FIRST_FRAME_KEY = "geoloc-annotator-first-frame-drawn"  # the page answers it: ms since 1970 when it drew the frame
MIN_FRAME_PX = 200  # an uploaded image at least this wide and high is the frame
# the animation frame that uploads the texture draws it: the server hears of it then and sends the map's panel,
# whose messages the page handles after that frame's rendering. Two frames later, as it was, cost the map two
# software-rendered frames (0.1-0.5 s each on a busy machine) and did not show the frame any sooner.
FRAMES_AFTER_UPLOAD = 0

_PASSIVE_POINTERDOWN = (
    "(function(){var P=EventTarget.prototype,add=P.addEventListener,rm=P.removeEventListener,"
    "wrapped=new WeakMap();function passive(o){return !!(o&&typeof o==='object'&&o.passive);}"
    "P.addEventListener=function(t,fn,o){if(t==='pointerdown'&&passive(o)&&typeof fn==='function'){"
    "var w=wrapped.get(fn);if(!w){w=wrap(fn);wrapped.set(fn,w);}return add.call(this,t,w,o);}"
    "return add.call(this,t,fn,o);};"
    "function wrap(f){return function(e){e.preventDefault=function(){};"
    "try{return f.call(this,e);}finally{delete e.preventDefault;}};}"
    "P.removeEventListener=function(t,fn,o){"
    "return rm.call(this,t,(typeof fn==='function'&&wrapped.get(fn))||fn,o);};"
    "})();")
_FIRST_FRAME = (  # the WebGL hooks are removed once the frame's upload is seen
    "(function(){var KEY=" + json.dumps(FIRST_FRAME_KEY) + ",MIN=" + str(MIN_FRAME_PX)
    + ",AFTER=" + str(FRAMES_AFTER_UPLOAD) + ",drawnAt=null,hooked=[];"
    "function big(s){return !!s&&(s instanceof HTMLImageElement||(window.ImageBitmap&&s instanceof ImageBitmap))"
    "&&(s.naturalWidth||s.width)>=MIN&&(s.naturalHeight||s.height)>=MIN;}"
    "function seen(){hooked.forEach(function(h){h[0][h[1]]=h[2];});hooked=[];"
    "var n=0;(function tick(){if(++n>AFTER)drawnAt=Date.now();else requestAnimationFrame(tick);})();}"
    "[window.WebGLRenderingContext,window.WebGL2RenderingContext].forEach(function(C){if(!C)return;"
    "['texImage2D','texSubImage2D'].forEach(function(n){var P=C.prototype,f=P[n];if(!f)return;"
    "hooked.push([P,n,f]);P[n]=function(){if(big(arguments[arguments.length-1]))seen();"
    "return f.apply(this,arguments);};});});"
    "var get=Storage.prototype.getItem;Storage.prototype.getItem=function(k){"
    "if(typeof k==='string'&&k.slice(-KEY.length)===KEY)return drawnAt===null?null:String(drawnAt);"
    "return get.call(this,k);};"
    "})();")
# viser's keyboard camera controls (W/A/S/D/Q/E truck, dolly and elevate; the arrows orbit) listen on `document`; its
# command hotkeys (Mantine's `useHotkeys`) listen on `document.documentElement`, one step earlier on the way up.
# Stopping those keys there keeps the hotkeys (A accepts all proposals) and leaves the camera where it is: the frame
# view is a 2D tool. A key typed into a text field is left alone (viser's camera ignores those anyway).
CAMERA_KEYS = ("KeyW", "KeyA", "KeyS", "KeyD", "KeyQ", "KeyE", "ArrowUp", "ArrowDown", "ArrowLeft", "ArrowRight")
_NO_KEY_CAMERA = (
    "(function(){var K=" + json.dumps(dict.fromkeys(CAMERA_KEYS, 1), separators=(",", ":")) + ";"
    "function typing(t){return !!t&&(t.isContentEditable||/^(INPUT|TEXTAREA|SELECT)$/.test(t.tagName||''));}"
    "document.documentElement.addEventListener('keydown',function(e){"
    "if(K[e.code]===1&&!typing(e.target))e.stopPropagation();});"
    "})();")
# viser pads each tab of a dock strip by 0.9 em a side, so the side panel's four tabs (Review, Worklist, Analysis,
# Export) needed 261 px of its 260 at 1280x720 and Export wrapped onto a row of its own; 0.55 em leaves them ~30 px
# to spare. (viser sets that padding inline, hence !important.)
STYLE = "<style>[data-dock-strip]>[role=tab]{padding-left:0.55em!important;padding-right:0.55em!important}</style>"
SCRIPT = "<script>" + _PASSIVE_POINTERDOWN + _FIRST_FRAME + _NO_KEY_CAMERA + "</script>" + STYLE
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
