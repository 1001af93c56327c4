"""The map, review, analysis and export features of a running app, in one place for `annotator.app` to wire.

    features = MapFeatures(app, host, port=None, tiles_url=None, tiles_attribution=None).start()
    side = features.map_panel(cs)      # per browser tab: the side panel with its live map first,
    features.attach(cs, side)          # then its Review / Worklist / Analysis / Export tabs
    features.stop()

It owns the map side server (`annotator.map_server.MapServer`, same host as viser, its own port: by default the
app's port + 1, else any free one), its data provider over the session (`annotator.map_data.SessionMapData`) and
the downloads (`annotator.exports.Exports`).
"""

from __future__ import annotations

import threading

from annotator.exports import Exports
from annotator.map_data import SessionMapData
from annotator.map_server import MapServer
from geoloc.errors import InputError

POLL_MS = 250  # how often each map page asks whether anything changed (a cheap counter): a click shows within ~0.5 s


class MapFeatures:
    def __init__(self, app, host: str, port: int | None = None, tiles_url: str | None = None,
                 tiles_attribution: str | None = None, allowed_hosts=None):
        self.app = app
        self.host = host
        self.port = port
        self.data = SessionMapData(app.ws, app.clients)
        try:
            self._make = lambda p: MapServer(self.data, host=host, port=p, tiles_url=tiles_url,
                                             tiles_attribution=tiles_attribution, poll_ms=POLL_MS,
                                             allowed_hosts=allowed_hosts,
                                             title=f"geoloc map: {app.ws.flow.session_dir.name}")
            self._make(0)  # checks the tile URL template now, with a clear message
        except ValueError as exc:
            raise InputError(str(exc), where="--tiles") from None
        self.server: MapServer | None = None
        self.exports = Exports(app.ws, app.clients)

    def start(self) -> MapFeatures:
        tries = [self.port] if self.port else []
        if not self.port:
            try:
                tries.append(int(self.app.server.get_port()) + 1)
            except (AttributeError, TypeError, ValueError):
                pass
            tries.append(0)
        last = None
        for p in tries:
            srv = self._make(p)
            try:
                srv.start()
            except OSError as exc:
                last = exc
                continue
            self.server = srv
            break
        if self.server is None:
            raise InputError(f"cannot start the map server on {self.host}:{self.port} "
                             f"({getattr(last, 'strerror', None) or last})", where="--map-port")
        self.exports.register(self.server)
        # the map page's template (folium renders it in ~0.3 s) made now, not on the first tab's load
        threading.Thread(target=self.server.warm_up, name="map-page-warm-up", daemon=True).start()
        return self

    @property
    def url(self) -> str:
        return self.server.map_url() if self.server is not None else ""

    def map_panel(self, cs):
        """A browser tab's side panel with only its live map (`attach` adds the rest): the map page starts
        loading while the tab's controls are built."""
        from annotator.side_panel import SidePanel

        if self.server is not None:  # a reload: the map opens where this tab left it (ClientSession.start)
            server, cid = self.server, str(cs.state.client_id)
            cs.focus_map = lambda lat, lon, zoom: server.set_focus(cid, lat, lon, zoom=zoom)
            cs.wait_map_asked = lambda timeout_s: server.wait_page_asked(cid, timeout_s)
        return SidePanel(cs, self.server, self.data)

    def attach(self, cs, side=None):
        """Give a browser tab its side panel (and so its map, review, analysis and export tabs); `side` is the one
        `map_panel` made for it, if any."""
        side = side if side is not None else self.map_panel(cs)
        side.add_tabs()
        cs.side = side
        side.refresh()
        return side

    def stop(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None
