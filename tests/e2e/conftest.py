"""Browser tests: Playwright driving Debian's Chromium (/usr/bin/chromium), never a downloaded browser.

They run in `make test` (marker `e2e`, registered here; `-m "not e2e"` leaves them out when iterating). The demo
recording is simulated once per run at 5 fps (`frame_step=6`: the same drive, fewer frames, ~15 s).

Tests that take a screenshot for the docs carry the marker `screenshot`; they write it under their tmp folder, check
it is a real picture, and copy it into $GEOLOC_SCREENSHOT_DIR only when that is set (`make screenshots` sets it to
docs/screenshots): a test never writes into the tracked tree.
"""

from __future__ import annotations

import os
import re
import shutil
import time
from pathlib import Path

import pytest
from waiting import wait_until

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
# viser's "software WebGL" notification would cover the top-left of the canvas and swallow clicks
HIDE_NOTIFICATIONS = ".mantine-Notifications-root { display: none !important; }"


def pytest_configure(config):
    config.addinivalue_line("markers", "e2e: end-to-end browser test (Playwright + Debian Chromium)")
    config.addinivalue_line("markers", "screenshot: takes a screenshot for the docs (`make screenshots`)")


def pytest_collection_modifyitems(config, items):
    here = Path(__file__).parent
    for item in items:
        if here in Path(item.fspath).parents:
            item.add_marker(pytest.mark.e2e)


@pytest.fixture(scope="session")
def browser():
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing: apt-get install -y chromium (never `playwright install`)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture(scope="session")
def demo_recording(tmp_path_factory):
    from geoloc.simulate import simulate

    out = tmp_path_factory.mktemp("demo") / "recording"
    simulate("demo", out, seed=0, frame_step=6)
    return out


@pytest.fixture
def app(demo_recording, tmp_path):
    from annotator.app import start

    a = start(tmp_path / "session", demo_recording, port=0, say=lambda m: None)
    yield a
    a.stop()


class Tab:
    """One browser tab on the app, with helpers that act through the page like an analyst."""

    def __init__(self, browser, app, name: str | None, viewport=(1600, 900)):
        self.app = app
        self.context = browser.new_context(viewport={"width": viewport[0], "height": viewport[1]})
        self.page = self.context.new_page()
        self.errors: list[str] = []  # the tab_factory fixture fails the test on any of these
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.on("console", self._console)
        self.page.on("requestfailed", lambda r: self.errors.append(
            f"request failed: {r.method} {r.url}: {r.failure}"))
        self.t_load = time.perf_counter()
        self.load(lambda: self.page.goto(app.url))
        if name:
            self.enter_name(name)

    def _console(self, msg) -> None:
        """Console errors, and Chromium's interventions (such as "Unable to preventDefault inside passive event
        listener"), which it prints as errors or warnings."""
        if msg.type == "error" or "[Intervention]" in msg.text or "preventDefault" in msg.text:
            self.errors.append(f"console {msg.type}: {msg.text}")

    def load(self, action) -> None:
        """Run `action` (goto / reload) and attach to the viser client it creates."""
        known = {cs.state.client_id for cs in self.app.clients.all()}
        n_errors = len(self.errors)
        action()
        # a reload aborts the old page's requests in flight (the map's poll): that is the navigation, not an error
        self.errors[n_errors:] = [e for e in self.errors[n_errors:]
                                  if not (e.startswith("request failed:") and "ERR_ABORTED" in e)]
        self.page.add_style_tag(content=HIDE_NOTIFICATIONS)
        self._cs = wait_until(lambda: [cs for cs in self.app.clients.all() if cs.state.client_id not in known],
                              "the tab's viser client to connect")[-1]

    def enter_name(self, name: str) -> None:
        self.page.get_by_role("dialog").locator("input").fill(name, timeout=30000)
        self.page.get_by_role("button", name="Start annotating").click()
        self.text(f"Analyst: {name}")

    @property
    def cs(self):
        """This tab's server-side ClientSession."""
        return self._cs

    def text(self, contains: str, timeout: float = 30.0):
        loc = self.page.get_by_text(re.compile(re.escape(contains))).first
        loc.wait_for(timeout=timeout * 1000)
        return loc

    def panel_text(self) -> str:
        return self.page.inner_text("body")

    def row_input(self, label: str):
        return self.page.locator(f"xpath=//label[normalize-space()='{label}']/ancestor::div"
                                 f"[.//input[not(@type='hidden')]][1]//input[not(@type='hidden')]").first

    def goto_frame(self, frame: int) -> None:
        box = self.row_input("Frame")
        box.fill(str(frame))
        box.press("Enter")
        self.text(f"Frame {frame} /")
        assert self.cs.pump.wait_idle(30)

    def canvas_box(self) -> dict:
        canvases = self.page.locator("canvas").all()
        return max((c.bounding_box() or {"width": 0, "height": 0} for c in canvases),
                   key=lambda b: b["width"] * b["height"])

    def screen_xy(self, u: float, v: float) -> tuple[float, float]:
        """Where DriveWorks pixel (u, v) of the frame is on the page, from the tab's camera (as it reported)."""
        import numpy as np

        cs = self.cs
        cam = cs.client.camera
        g = cs.view.geom
        p = g.local([[u, v]])[0]
        d = -float(cam.position[2])
        t = np.tan(cam.fov / 2)
        b = self.canvas_box()
        aspect = b["width"] / b["height"]
        x_ndc = (p[0] - cam.position[0]) / (d * t * aspect)
        y_ndc = (p[1] - cam.position[1]) / (d * t)
        return b["x"] + (1 + x_ndc) / 2 * b["width"], b["y"] + (1 + y_ndc) / 2 * b["height"]

    def click_pixel(self, u: float, v: float) -> None:
        x, y = self.screen_xy(u, v)
        self.page.mouse.click(x, y)

    def click_and_time(self, u: float, v: float, want: str, timeout_s: float = 10.0) -> float:
        """Click pixel (u, v); seconds from the click (page clock) until the page shows `want`."""
        self.page.evaluate("""(want) => { window.__seen = null; const ob = new MutationObserver(() => {
            if (window.__seen === null && document.body.innerText.includes(want)) {
              window.__seen = performance.now(); ob.disconnect(); } });
            ob.observe(document.body, {subtree: true, childList: true, characterData: true}); }""", want)
        x, y = self.screen_xy(u, v)
        self.page.mouse.move(x, y)
        t0 = self.page.evaluate("performance.now()")
        self.page.mouse.click(x, y)
        self.page.wait_for_function("window.__seen !== null", timeout=timeout_s * 1000)
        return (self.page.evaluate("window.__seen") - t0) / 1000.0

    def wait_fitted(self) -> None:
        """Wait until the tab's camera was fitted to the canvas aspect it reports, and the page drew after it."""
        b = self.canvas_box()

        def fitted():
            cam = self.cs.client.camera
            return cam.aspect and abs(cam.aspect - b["width"] / b["height"]) < 0.01 and \
                abs(self.cs.view.fitted_aspect - cam.aspect) < 0.01

        wait_until(fitted, "the tab's camera fitted to its canvas")
        self.next_paint()

    def next_paint(self) -> None:
        """Return once the page has drawn two more animation frames (what it had received is on the screen)."""
        self.page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")

    def canvas_png(self) -> bytes:
        """What the frame's canvas shows now."""
        b = self.canvas_box()
        return self.page.screenshot(clip={"x": b["x"], "y": b["y"], "width": b["width"], "height": b["height"]})

    def wait_canvas_changed(self, before: bytes, what: str) -> bytes:
        """Wait until the canvas shows something other than `before`, then until it holds still; return it."""
        wait_until(lambda: self.canvas_png() != before, what, interval_s=0.05)
        return self.wait_screen_settled(clip_canvas=True)

    def wait_screen_settled(self, clip_canvas: bool = False) -> bytes:
        """Wait until two screenshots in a row are identical (software WebGL has finished drawing); return it."""
        last = [None]

        def settled():
            png = self.canvas_png() if clip_canvas else self.page.screenshot()
            same = png == last[0]
            last[0] = png
            return png if same else None

        return wait_until(settled, "the page to stop changing (two identical screenshots in a row)", interval_s=0.05)

    def close(self) -> None:
        self.context.close()


@pytest.fixture
def tab_factory(browser, app):
    tabs = []

    def make(name="kari", **kw):
        t = Tab(browser, app, name, **kw)
        tabs.append(t)
        return t

    yield make
    for t in tabs:
        assert not t.errors, t.errors
        t.close()


def clicks_truth(recording, object_id):
    import pandas as pd

    c = pd.read_csv(recording / "clicks_truth.csv")
    return c[c["object_id"] == object_id]


def truth_of(recording, object_id):
    import pandas as pd

    t = pd.read_csv(recording / "truth.csv")
    return t[t["object_id"] == object_id].iloc[0]


def check_png(path: Path, min_bytes: int = 20_000) -> None:
    """Assert `path` is a real, non-trivial PNG: the signature, a size, and more than a handful of colours."""
    import cv2
    import numpy as np

    data = Path(path).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    assert len(data) > min_bytes, f"{path} has only {len(data)} bytes"
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[0] > 200 and img.shape[1] > 200, f"{path} does not decode to a picture"
    colours = np.unique(img[::4, ::4].reshape(-1, 3), axis=0)
    assert len(colours) > 50, f"{path} is nearly blank ({len(colours)} colours)"


def copy_screenshot(src: Path, name: str) -> Path | None:
    """Check the screenshot a test took under its tmp folder; copy it into $GEOLOC_SCREENSHOT_DIR if that is set
    (`make screenshots`), and nowhere otherwise. Returns where it was copied, or None."""
    check_png(src)
    out = os.environ.get("GEOLOC_SCREENSHOT_DIR")
    if not out:
        return None
    dest = Path(out) / name
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dest)
    return dest


@pytest.fixture(scope="session")
def e2e():
    """The helpers above, for the test modules (conftest modules are not importable by name)."""
    from types import SimpleNamespace

    return SimpleNamespace(Tab=Tab, clicks_truth=clicks_truth, truth_of=truth_of, copy_screenshot=copy_screenshot)
