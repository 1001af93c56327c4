"""How long an NVDB sign takes: `python -m benchmarks.worklist [--recording DIR] [--viewport 1600x900]`.

A scripted browser session (headless Chromium, the app as `make run` serves it: the demo drive at 5 fps) does for
every sign of the NVDB worklist what an analyst does: **G** (the next NVDB sign, at its best frame), one click on
the real base there (the simulator's exact base pixel, clicks_truth.csv, of the sign within 10 m of the NVDB
point), **A** (accept the proposals, once the panel shows them), **C** (confirm the object). When the app says a
click got no proposals it follows the app's advice: it types the frame the app suggests, clicks the base there,
and goes on. An NVDB sign with no real sign near it is marked **P** (not present). Every input counts, keys and
clicks alike (typing a frame number and Enter is one).

Per sign it reports the inputs and the seconds spent waiting for the app: from each input until the page shows the
app's answer (the sign's frame and message after G; "Saved" and then the proposals line after the click; the
accepted message after A; "confirmed" after C), split into the server's share (the time the app's handlers,
frame pump, proposal tracker and 3D fit ran within that wait; the tracker starts `settle_s`, 0.5 s, after the
last click on purpose, so that a burst of clicks costs one run, and that wait counts as the server's) and the
rest (the browser: transport and rendering, and the app's 0.15 s debounce before it redraws every tab). The
reference in the same run: a bare viser page's round trip (a button click until its markdown shows the server's
answer), median of 20. Target: at most 4 inputs and under 3 s of waiting per verified sign.
Report: benchmarks/out/worklist.md.
"""

from __future__ import annotations

import argparse
import functools
import re
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd

OUT = Path(__file__).resolve().parent / "out"
CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
HIDE_NOTIFICATIONS = ".mantine-Notifications-root { display: none !important; }"
NEAR_SIGN_M = 10.0  # the real sign of an NVDB point: the truth sign within this distance (the report's radius)
TARGET_INPUTS = 4
TARGET_WAIT_S = 3.0
WATCH = """(want) => { window.__seen = null; const ob = new MutationObserver(() => {
    if (window.__seen === null && document.body.innerText.includes(want)) { window.__seen = Date.now();
      ob.disconnect(); } });
  ob.observe(document.body, {subtree: true, childList: true, characterData: true});
  if (document.body.innerText.includes(want)) { window.__seen = Date.now(); ob.disconnect(); } }"""


def demo_recording(arg) -> Path:
    if arg:
        return Path(arg)
    out = OUT / "demo-5fps"
    if not (out / "rig.json").is_file():
        from annotator.app import DEMO_FRAME_STEP
        from geoloc.simulate import simulate

        print(f"simulating the demo drive at 5 fps into {out} (once, ~20 s) ...")
        simulate("demo", out, seed=0, frame_step=DEMO_FRAME_STEP)
    return out


class ServerTime:
    """Intervals (wall clock) during which the app's own code ran: the handlers of the inputs, the frame pump,
    the proposal tracker, the 3D fit and the panels' redraws. `within(t0, t1)` is their union inside a window."""

    def __init__(self):
        self._lock = threading.Lock()
        self.spans: list[tuple[float, float]] = []
        self._undo = []

    def wrap(self, cls, name: str) -> None:
        fn = getattr(cls, name)
        spans, lock = self.spans, self._lock

        @functools.wraps(fn)
        def timed(*a, **kw):
            t0 = time.time()
            try:
                return fn(*a, **kw)
            finally:
                with lock:
                    spans.append((t0, time.time()))

        setattr(cls, name, timed)
        self._undo.append((cls, name, fn))

    def wrap_proposals(self, cls) -> None:
        """The proposals of a click count from the click's request (`propose`) to the end of their run
        (`_propose_now`): the tracker waits `settle_s` after the last click on purpose, and that is the app's time."""
        queued: dict[int, float] = {}
        propose, run = cls.propose, cls._propose_now
        spans, lock = self.spans, self._lock

        @functools.wraps(propose)
        def timed_propose(wf, object_id, *a, **kw):
            queued.setdefault(int(object_id), time.time())
            return propose(wf, object_id, *a, **kw)

        @functools.wraps(run)
        def timed_run(wf, object_id, *a, **kw):
            t0 = queued.pop(int(object_id), time.time())
            try:
                return run(wf, object_id, *a, **kw)
            finally:
                with lock:
                    spans.append((t0, time.time()))

        cls.propose, cls._propose_now = timed_propose, timed_run
        self._undo += [(cls, "propose", propose), (cls, "_propose_now", run)]

    def restore(self) -> None:
        for cls, name, fn in reversed(self._undo):
            setattr(cls, name, fn)

    def within(self, t0: float, t1: float) -> float:
        with self._lock:
            cut = sorted((max(a, t0), min(b, t1)) for a, b in self.spans if b > t0 and a < t1)
        total, end = 0.0, t0
        for a, b in cut:
            if b > end:
                total += b - max(a, end)
                end = b
        return total


def instrument() -> ServerTime:
    from annotator.client import ClientSession
    from annotator.review_panel import ReviewPanel
    from annotator.worklist_panel import WorklistPanel
    from geoloc.workflow import SessionWorkflow

    s = ServerTime()
    for name in ("on_pixel", "_render", "accept_all_proposals", "refresh", "goto"):
        s.wrap(ClientSession, name)
    for name in ("go", "refresh"):
        s.wrap(WorklistPanel, name)
    for name in ("act", "refresh"):
        s.wrap(ReviewPanel, name)
    s.wrap(SessionWorkflow, "_refine_3d")
    s.wrap_proposals(SessionWorkflow)
    return s


class Session:
    """The browser tab and what it waits for; every wait is recorded as (what, seconds, server seconds)."""

    def __init__(self, page, cs, server: ServerTime):
        self.page, self.cs, self.server = page, cs, server
        self.waits: list[tuple[str, float, float]] = []
        self.inputs = 0

    def blur(self) -> None:
        self.page.evaluate("document.activeElement && document.activeElement.blur()")

    def act(self, what: str, action, want: str | re.Pattern, timeout_s: float = 30.0) -> float:
        """One input (`action()`), then wait until the page shows `want`; the wait is recorded."""
        self.inputs += 1
        return self.wait_for(what, want, action, timeout_s)

    def wait_for(self, what: str, want, action=None, timeout_s: float = 30.0) -> float:
        text = want if isinstance(want, str) else None
        if text is not None:
            self.page.evaluate(WATCH, text)
        t0 = time.time()
        if action is not None:
            action()
        if text is not None:
            self.page.wait_for_function("window.__seen !== null", timeout=timeout_s * 1000, polling=20)
            t1 = self.page.evaluate("window.__seen") / 1000.0
        else:
            end = t0 + timeout_s
            while not want.search(self.page.inner_text("body")):
                if time.time() > end:
                    raise TimeoutError(f"waited {timeout_s:.0f} s for {want.pattern}")
                self.page.wait_for_timeout(20)
            t1 = time.time()
        dt = max(t1 - t0, 0.0)
        self.waits.append((what, dt, self.server.within(t0, t0 + dt)))
        return dt

    def screen_xy(self, u: float, v: float) -> tuple[float, float]:
        """Where DriveWorks pixel (u, v) of the frame is on the page (from the tab's camera, as it reported)."""
        cam = self.cs.client.camera
        p = self.cs.view.geom.local([[u, v]])[0]
        d, t = -float(cam.position[2]), np.tan(cam.fov / 2)
        boxes = [c.bounding_box() for c in self.page.locator("canvas").all()]
        b = max((x for x in boxes if x), key=lambda x: x["width"] * x["height"])
        x = (p[0] - cam.position[0]) / (d * t * b["width"] / b["height"])
        y = (p[1] - cam.position[1]) / (d * t)
        return b["x"] + (1 + x) / 2 * b["width"], b["y"] + (1 + y) / 2 * b["height"]

    def settled(self) -> None:
        """The frame pump idle and the camera fitted to the canvas (what a person sees before clicking)."""
        self.cs.pump.wait_idle(30)
        end = time.time() + 10
        while time.time() < end and abs(self.cs.view.fitted_aspect - (self.cs.client.camera.aspect or 0)) > 0.01:
            self.page.wait_for_timeout(20)
        self.page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")

    def click_base(self, u: float, v: float) -> None:
        x, y = self.screen_xy(u, v)
        self.page.mouse.move(x, y)
        self.page.mouse.click(x, y)

    def goto_frame(self, frame: int) -> None:
        box = self.page.locator("xpath=//label[normalize-space()='Frame']/ancestor::div"
                                "[.//input[not(@type='hidden')]][1]//input[not(@type='hidden')]").first
        box.fill(str(frame))
        box.press("Enter")


class _Shown:
    """A wait condition: the proposals run after the click is done (a run newer than `run`) and the page shows
    its outcome (the panel's "N proposed in frames" line, or "No proposals for #id")."""

    def __init__(self, s: Session, obj: int, run: int):
        self.s, self.obj, self.run, self.pattern = s, obj, run, f"proposals of #{obj}"

    def search(self, body: str) -> bool:
        ws = self.s.cs.ws
        out = ws.flow.proposal_outcome(self.obj)
        if out is None or out["run"] <= self.run:
            return False
        if not out["proposed"]:
            return f"No proposals for #{self.obj}" in body
        return ws.proposals_line(self.s.cs.state) in body


def _proposals_shown(s: Session, obj: int, run: int) -> _Shown:
    return _Shown(s, obj, run)


def real_base(rec: Path, item, frame: int, camera: str):
    """The clicks_truth row of the real sign of NVDB point `item` in `frame` (None: no sign near it, or not in
    view there) and the sign's id."""
    truth = pd.read_csv(rec / "truth.csv")
    signs = truth[truth["kind"] == "sign"]
    d = np.hypot(signs["e_utm33"] - item["e_utm33"], signs["n_utm33"] - item["n_utm33"]).to_numpy()
    if not len(d) or d.min() > NEAR_SIGN_M:
        return None, None
    oid = signs["object_id"].iloc[int(np.argmin(d))]
    c = pd.read_csv(rec / "clicks_truth.csv")
    row = c[(c["object_id"] == oid) & (c["camera"] == camera) & (c["frame"] == frame)]
    return (row.iloc[0] if len(row) else None), oid


def bare_round_trip(browser, n: int = 20) -> list[float]:
    """A bare viser page: a button whose click sets a markdown's text; seconds from the click to the text shown."""
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    count = {"n": 0}
    md = server.gui.add_markdown("pong 0")
    btn = server.gui.add_button("Ping")

    @btn.on_click
    def _(event) -> None:
        count["n"] += 1
        md.content = f"pong {count['n']}"

    ctx = browser.new_context(viewport={"width": 1600, "height": 900})
    out = []
    try:
        page = ctx.new_page()
        page.goto(f"http://127.0.0.1:{server.get_port()}")
        page.get_by_role("button", name="Ping").wait_for(timeout=30000)
        page.add_style_tag(content=HIDE_NOTIFICATIONS)
        for k in range(n + 1):
            page.evaluate(WATCH, f"pong {k + 1}")
            t0 = time.time()
            page.get_by_role("button", name="Ping").click()
            page.wait_for_function("window.__seen !== null", timeout=30000, polling=20)
            if k:  # the first one warms up
                out.append(page.evaluate("window.__seen") / 1000.0 - t0)
    finally:
        ctx.close()
        server.stop()
    return out


def run(rec: Path, viewport=(1600, 900)) -> dict:
    from playwright.sync_api import sync_playwright

    from annotator.app import start

    tmp = Path(tempfile.mkdtemp(prefix="bench-worklist-"))
    server = instrument()
    app = start(tmp / "session", rec, port=0, analyst="bench", say=lambda m: None)
    rows = []
    try:
        plan = app.ws.flow.worklist()
        with sync_playwright() as p:
            b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            bare = bare_round_trip(b)
            ctx = b.new_context(viewport={"width": viewport[0], "height": viewport[1]})
            page = ctx.new_page()
            page.goto(app.url)
            page.get_by_text("All changes saved").first.wait_for(timeout=60000)
            page.add_style_tag(content=HIDE_NOTIFICATIONS)
            cs = app.clients.all()[-1]
            page.get_by_role("tab", name="Worklist").click()  # once, before the first sign
            page.get_by_text("NVDB signs:").first.wait_for(timeout=30000)
            s = Session(page, cs, server)
            for _, item in plan.iterrows():
                s.waits, s.inputs = [], 0
                rows.append(one_sign(s, rec, item))
            ctx.close()
            b.close()
    finally:
        app.stop()
        server.restore()
        shutil.rmtree(tmp, ignore_errors=True)
    return {"rows": rows, "bare": bare, "viewport": viewport}


def one_sign(s: Session, rec: Path, item) -> dict:
    """G, a click on the base, A, C for one worklist sign (P when there is no sign there), as the module says."""
    nid = str(item["nvdb_id"])
    if s.cs.state.worklist_nvdb != nid:  # (after P the app moved on to this sign by itself)
        s.blur()
        s.act("G: the sign's frame", lambda: s.page.keyboard.press("G"), f"NVDB {nid} (")
    s.wait_for("  (its frame number shown)", f"Frame {int(item['frame'])} /")
    s.settled()
    base, oid = real_base(rec, item, s.cs.state.frame, s.cs.state.camera)
    out = {"nvdb_id": nid, "code": str(item["code"]), "sign": oid or "", "outcome": ""}
    if oid is None:  # nothing there: not present
        s.blur()
        s.act("P: not present", lambda: s.page.keyboard.press("P"), f"NVDB {nid} marked not present")
        out["outcome"] = "not present"
        return _finish(s, out)
    clicks = 0
    while True:
        if base is None:
            out["outcome"] = "base not in view"
            return _finish(s, out)
        ws = s.cs.ws
        obj = s.cs.state.selected if s.cs.state.selected is not None else max(ws.flow.session.objects, default=0) + 1
        n_obs = len(ws.flow.session.observations_of(obj)) if obj in ws.flow.session.objects else 0
        run = (ws.flow.proposal_outcome(obj) or {}).get("run", 0)
        s.act("click on the base", lambda b=base: s.click_base(float(b["u"]), float(b["v"])),
              f"#{obj} now {n_obs + 1} obs")
        clicks += 1
        assert s.cs.state.selected == obj and len(ws.flow.session.observations_of(obj)) == n_obs + 1
        s.wait_for("  (the proposals shown)", _proposals_shown(s, obj, run))
        said = s.page.inner_text("body")
        m = re.search(rf"No proposals for #{obj}:.*?Click its base in frame (\d+)", said, re.S)
        if m is None or clicks >= 3:
            break
        frame = int(m.group(1))  # as the app advises: that frame, and the base there
        s.act("type the suggested frame", lambda f=frame: s.goto_frame(f), f"Frame {frame} /")
        s.settled()
        base, _ = real_base(rec, item, s.cs.state.frame, s.cs.state.camera)
    s.blur()
    if len(s.cs.ws.flow.proposals_of(obj)):
        s.act("A: accept the proposals", lambda: s.page.keyboard.press("A"), f"accepted as observations of #{obj}")
    s.blur()
    s.act("C: confirm", lambda: s.page.keyboard.press("C"), f"#{obj} confirm → confirmed")
    f = s.cs.ws.flow.fused.get(s.cs.state.selected) if s.cs.state.selected else None
    if f is not None:
        t = pd.read_csv(rec / "truth.csv").set_index("object_id").loc[oid]
        out["error_m"] = float(np.hypot(f.e_utm33 - t["e_utm33"], f.n_utm33 - t["n_utm33"]))
        out["n_obs"] = f.n_obs
    out["outcome"] = "verified"
    return _finish(s, out)


def _finish(s: Session, out: dict) -> dict:
    out["inputs"] = s.inputs
    out["wait_s"] = sum(w for _, w, _ in s.waits)
    out["server_s"] = sum(x for _, _, x in s.waits)
    out["browser_s"] = out["wait_s"] - out["server_s"]
    out["steps"] = [(what, round(w, 3), round(x, 3)) for what, w, x in s.waits]
    return out


def report(r: dict, rec: Path) -> str:
    rows, bare = r["rows"], np.array(r["bare"], float)
    ver = [x for x in rows if x["outcome"] == "verified"]
    lines = [f"# How long an NVDB sign takes ({r['viewport'][0]}x{r['viewport'][1]}, recording {rec.name})", "",
             f"Bare viser page round trip (button click to its markdown shown), same run: median "
             f"{np.median(bare):.3f} s, p95 {np.percentile(bare, 95):.3f} s (n = {len(bare)}).", "",
             "| NVDB sign | code | real sign | outcome | inputs | waiting s | server s | browser s | error m |",
             "|---|---|---|---|---|---|---|---|---|"]
    for x in rows:
        err = f"{x['error_m']:.3f}" if "error_m" in x else ""
        lines.append(f"| {x['nvdb_id']} | {x['code']} | {x['sign']} | {x['outcome']} | {x['inputs']} | "
                     f"{x['wait_s']:.2f} | {x['server_s']:.2f} | {x['browser_s']:.2f} | {err} |")
    if ver:
        inp = np.array([x["inputs"] for x in ver])
        wait = np.array([x["wait_s"] for x in ver])
        lines += ["", f"Verified signs: {len(ver)}; inputs per sign median {np.median(inp):.0f}, max {inp.max()} "
                      f"(target <= {TARGET_INPUTS}: {'met' if inp.max() <= TARGET_INPUTS else 'NOT met'} for all; "
                      f"{int((inp <= TARGET_INPUTS).sum())} of {len(ver)}); waiting per sign median "
                      f"{np.median(wait):.2f} s, max {wait.max():.2f} s (target < {TARGET_WAIT_S:g} s: "
                      f"{int((wait < TARGET_WAIT_S).sum())} of {len(ver)}), of it server "
                      f"{np.median([x['server_s'] for x in ver]):.2f} s (median); waiting per sign over the bare "
                      f"page's round trip: {np.median(wait) / np.median(bare):.1f}x (median)."]
    lines += ["", "Steps (what was waited for, seconds, of which server):", ""]
    for x in rows:
        lines.append(f"- {x['nvdb_id']} ({x['outcome']}): " + "; ".join(f"{w} {t:.2f} ({sv:.2f})"
                                                                        for w, t, sv in x["steps"]))
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.worklist", description=__doc__.splitlines()[0])
    ap.add_argument("--recording", help="a recording with NVDB data (default: the demo at 5 fps, simulated once)")
    ap.add_argument("--viewport", default="1600x900")
    a = ap.parse_args(argv)
    rec = demo_recording(a.recording)
    w, h = (int(v) for v in a.viewport.lower().split("x"))
    r = run(rec, (w, h))
    text = report(r, rec)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "worklist.md").write_text(text, encoding="utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
