"""The annotator web app (viser): analysts click sign and marker bases in recorded frames; see docs/user-guide.md.

Modules: `app` (CLI and wiring), `client` (one browser tab), `panel` (its controls), `frame_view` (the frame,
click -> pixel, overlays), `overlays` (what to draw, via geoloc.project), `player` (frame delivery), `state`
(per-tab state), `workspace` (what all tabs share), `jpeg` (JPEG bytes through viser), `text` (escaping, sign
codes), `testing` (synthetic recording and a websocket client for tests and benchmarks).
"""
