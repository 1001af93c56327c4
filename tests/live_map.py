"""The live map's frame in a browser page, for the browser tests (importable by name, as `waiting` is)."""

from __future__ import annotations

from waiting import wait_until


def live_map_frame(page, what: str = "the live map to draw its track", timeout_s: float = 30.0, also: str = "true"):
    """The Playwright Frame of the page's live map (the side panel's iframe, or a page holding one) once it has
    drawn its track and the JS condition `also` holds. Playwright's sync API attaches an out-of-process frame
    only while it runs its event loop: every look waits a moment through the page (a plain sleep would not)."""
    def drawn():
        page.wait_for_timeout(20)
        for f in page.frames:
            if "/map?client=" in f.url:
                try:
                    if f.evaluate(f"() => !!(window.geolocLiveMap && geolocLiveMap.count('track') > 0 && ({also}))"):
                        return f
                except Exception:  # still loading, or reloaded meanwhile
                    pass
        return None

    return wait_until(drawn, what, timeout_s, interval_s=0.05)
