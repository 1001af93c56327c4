"""The second panel of one browser tab, docked at the left of the frame (the controls are at the right): the live
map, and under it the Review, Analysis and Export tabs, so the map stays in view while reviewing. Analysts can
minimise it to a rail, float it or dock it elsewhere like any viser panel.

* Map: the live map of `annotator.map_server` in an `<iframe src=...>` (this analyst's `?client=` so the vehicle,
  the selection and map clicks are theirs; on the server's other loopback name, so the browser runs it in a
  process of its own: `MapServer.frame_host`) and a link opening it full size in a new browser tab (second monitor).
* Review: `annotator.review_panel.ReviewPanel` (status, comments, reviewer mode, filters).
* Worklist: `annotator.worklist_panel.WorklistPanel` (the NVDB signs along the drive: found, not present, skipped).
* Analysis: `annotator.analysis_panel.AnalysisPanel` (error plots, spread, latency).
* Export: links to the map server's `/download/...` routes (plain HTTP downloads, see `annotator.exports`).

Only our own URLs go into the HTML here, and they are escaped anyway.
"""

from __future__ import annotations

import html
import logging
import threading
import time

from annotator.analysis_panel import AnalysisPanel
from annotator.exports import DOWNLOADS
from annotator.review_panel import ReviewPanel
from annotator.worklist_panel import WorklistPanel

log = logging.getLogger(__name__)

MAP_HEIGHT_PX = 320
PANEL_WIDTH_PX = 360


def iframe_html(url: str, height_px: int = MAP_HEIGHT_PX) -> str:
    u = html.escape(url, quote=True)
    return (f'<iframe class="geoloc-map-frame" src="{u}" title="Live map" loading="eager" '
            f'style="width:100%;height:{int(height_px)}px;border:1px solid #ccc;border-radius:4px" '
            'referrerpolicy="no-referrer"></iframe>')


def link_html(url: str, text: str, cls: str = "geoloc-link", download: bool = False, new_tab: bool = False) -> str:
    attrs = f' class="{html.escape(cls)}" href="{html.escape(url, quote=True)}"'
    if new_tab:
        attrs += ' target="_blank" rel="noopener noreferrer"'
    if download:
        attrs += " download"
    return f"<a{attrs}>{html.escape(text)}</a>"


def exports_html(map_server, client_id: str, unavailable: dict[str, str] | None = None) -> str:
    """Links to the downloads. They open in a new browser tab: a download leaves the app as it is (the tab closes
    by itself), and an export that cannot be made shows its reason there instead of replacing the app."""
    items = []
    for name, label in DOWNLOADS:
        why = (unavailable or {}).get(name)
        if why:
            items.append(f'<li style="margin:0.35em 0">{html.escape(label)}: <i>{html.escape(why)}</i></li>')
            continue
        url = map_server.download_url(name, client_id)
        items.append(f'<li style="margin:0.35em 0">'
                     f'{link_html(url, label, "geoloc-export", download=True, new_tab=True)}</li>')
    return ('<ul style="padding-left:1.1em;margin:0.3em 0" class="geoloc-exports" data-names="'
            + html.escape(",".join(n for n, _ in DOWNLOADS)) + '">' + "".join(items) + "</ul>")


class SidePanel:
    """Made in two steps, so that the frame shows first: the panel with its live map as soon as the tab has drawn its
    first frame, so the map page loads while the controls are built; `add_tabs` (Review, Worklist, Analysis, Export)
    after the controls."""

    def __init__(self, cs, map_server=None, map_data=None):
        self.cs = cs
        gui = cs.client.gui
        self.gui = gui
        self.map_server = map_server
        self.map_data = map_data
        cid = str(cs.state.client_id)
        self.panel = gui.add_panel()
        try:  # placed before it has content: moving a panel later remounts it, and the map iframe loaded twice
            self.panel.dock_left()
            self.panel.set_width(cs.layout.side_px)  # annotator.layout: from the window's width
        except (AttributeError, ValueError):
            pass
        self.map_html = None
        with self.panel.add_tab("Live map"):
            if map_server is not None:
                self.map_url = map_server.map_url(cid)
                self.map_html = gui.add_html(iframe_html(map_server.iframe_url(cid), cs.layout.map_px))
                gui.add_html('<div style="font-size:0.85em;margin:0.25em 0.6em 0.4em">'
                             + link_html(self.map_url, "Open the map in a new browser tab ↗", "geoloc-map-link",
                                         new_tab=True)
                             + " · click an estimate on the map to select it here</div>")
            else:
                gui.add_markdown("*The map is not available (no map server).*")
            # the tabs now, their contents in add_tabs: a tab group added to this tab later remounted the map
            self.tabs = gui.add_tab_group()
            self._tab = {name: self.tabs.add_tab(name) for name in ("Review", "Worklist", "Analysis", "Export")}
        self._filled = False
        self._dirty = threading.Event()

    def add_tabs(self) -> None:
        """The contents of the Review, Worklist, Analysis and Export tabs, and the worker that redraws them."""
        if self._filled:
            return
        self._filled = True
        gui, cid = self.gui, str(self.cs.state.client_id)
        with self._tab["Review"]:
            self.review = ReviewPanel(self.cs, self.map_data, self.map_server)
        with self._tab["Worklist"]:
            self.worklist = WorklistPanel(self.cs, self.map_server)
        with self._tab["Analysis"]:
            self.analysis = AnalysisPanel(self.cs)
        with self._tab["Export"]:
            self._exports(gui, self.map_server, cid)
        self._worker = threading.Thread(target=self._refresher, name=f"side-panel-{cid}", daemon=True)
        self._worker.start()

    def _exports(self, gui, map_server, cid: str) -> None:
        if map_server is not None:
            gui.add_markdown("Downloads (plain HTTP from the map server; the NVDB report takes only "
                             "**confirmed** signs into the corrections, see its README.txt):")
            md = self.review.map_data
            unavailable = {"nvdb-report": md.nvdb_problem} if md is not None and not md.nvdb_available else {}
            self.exports = gui.add_html(exports_html(map_server, cid, unavailable))
        else:
            gui.add_markdown("*Exports need the map server.*")
        gui.add_markdown("The same from the command line: `geoloc report --session SESSION`, "
                         "`geoloc export-estimates --session SESSION --out DIR`, "
                         "`geoloc backup --session SESSION --out FILE.zip`.")

    def enlarge(self, on: bool) -> None:
        """Widen this panel over most of the window (Analysis: a plot to read), or back to its width."""
        lay = self.cs.layout
        try:
            self.panel.set_width(max(lay.side_px, int(lay.window_w * 0.62)) if on else lay.side_px)
        except (AttributeError, ValueError):
            pass

    def refresh(self) -> None:
        """Redraw the Review tab soon, off the caller's thread (latest wins): the click, select and frame paths of
        the tab never wait for it."""
        self._dirty.set()

    def _refresher(self) -> None:
        while not self.cs.closed:
            if not self._dirty.wait(1.0):
                continue
            self._dirty.clear()
            try:
                self.review.refresh()
                self.worklist.refresh()
            except Exception as exc:  # a failed redraw must not stop the next ones
                if not self.cs.closed:
                    log.warning("side panel refresh failed: %r", exc)
            time.sleep(0.05)

    def filter_rows(self, rows: list[dict]) -> list[dict]:
        return self.review.filter_rows(rows)
