"""The annotator against its targets, with a real server, a real websocket client and headless Chromium.

    python -m benchmarks.annotator [--recording DIR] [--clicks 200] [--frames 200] [--no-browser]

- click handling, server side (pixel -> estimate -> fusion -> commit -> overlay and panel update queued):
  p95 < 20 ms. Measured inside the server for clicks sent by a websocket client (annotator.testing.WsClient,
  viser's own wire protocol), one at a time, each waiting for its "Saved" message (also reported: the round trip
  seen by the client).
- frame change, server side (stored JPEG bytes -> image node, overlays, frame info): p95 < 33 ms for 1920x1208
  frames; while the slider is dragged reduced-size frames ("latest wins"), then the full frame when it stops.
- a session with 10,000 observations opens in < 2 s (store + fusion + warm-up, then the first tab's panel).
- headless Chromium (software rendering): page load to first frame < 3 s median (measured beside a bare viser
  page with one image, loaded in turn in the same run), the side panel's map drawn < 4 s; click to label
  visible < 500 ms.

The recording is the `demo` drive: --recording, else sessions/demo/recording, else simulated once into
benchmarks/out/demo-recording. Figures are printed as a table for the README.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]


def pct(a, q) -> float:
    a = np.asarray(a, float)
    return float(np.percentile(a, q)) if a.size else float("nan")


def ms(x) -> str:
    return f"{x * 1000:.1f} ms"


def find_recording(arg) -> Path:
    if arg:
        return Path(arg)
    for p in (ROOT / "sessions/demo/recording", ROOT / "benchmarks/out/demo-recording"):
        if (p / "rig.json").is_file():
            return p
    from geoloc.simulate import simulate

    out = ROOT / "benchmarks/out/demo-recording"
    print(f"simulating the demo drive into {out} (once; about a minute) ...")
    simulate("demo", out, seed=0)
    return out


def bench_clicks_and_frames(rec: Path, n_clicks: int, n_frames: int) -> dict:
    from annotator.app import start
    from annotator.testing import WsClient

    tmp = Path(tempfile.mkdtemp(prefix="bench-annotator-"))
    app = start(tmp / "session", rec, port=0, analyst="bench", say=lambda m: None)
    out = {}
    try:
        c = WsClient(app.url)
        c.ready()
        c.wait_for(lambda: c.markdown("All changes saved"), 20)
        cs = app.clients.all()[0]
        stats = app.ws.stats
        clicks = pd.read_csv(rec / "clicks_truth.csv")
        clicks = clicks[clicks["distance_m"] < 30].sample(n=min(n_clicks, len(clicks)), random_state=0)
        clicks = clicks.sort_values("frame")
        rtt = []
        for k, r in enumerate(clicks.itertuples()):
            if cs.state.frame != int(r.frame):
                c.set("Frame", int(r.frame))
                c.wait_for(lambda r=r: c.markdown(f"Frame **{int(r.frame)}**"), 10)
                cs.pump.wait_idle(10)
            if k % 20 == 0:  # a new object now and then, as an analyst would
                c.command("New object")
                c.wait_for(lambda: cs.state.selected is None, 5)
            t0 = time.perf_counter()
            c.click(float(r.u) + np.sin(k), float(r.v) + np.cos(k))
            c.wait_for(lambda k=k: c.markdown(f"{k + 1} observations") and c.markdown("All changes saved"), 10)
            rtt.append(time.perf_counter() - t0)
        srv = stats.values("click")
        out["click_server_p50"], out["click_server_p95"] = pct(srv, 50), pct(srv, 95)
        out["click_server_max"] = float(srv.max())
        out["click_store_p95"] = pct(stats.values("click_store"), 95)
        out["click_rtt_p50"], out["click_rtt_p95"] = pct(rtt, 50), pct(rtt, 95)
        out["n_clicks"] = len(srv)

        # frame changes: step through frames one by one and by seeking (the first look at each frame included)
        stats.clear()
        n_src = app.ws.flow.cameras[cs.state.camera].n_frames
        c.set("Frame", 0)
        cs.pump.wait_idle(10)
        rng = np.random.default_rng(0)
        targets = list(range(1, min(n_frames // 2, n_src - 1) + 1)) + list(rng.integers(0, n_src, n_frames // 2))
        rtt = []
        for f in targets:
            t0 = time.perf_counter()
            step = f == cs.state.frame + 1
            if step:
                c.command("Next frame")  # the hotkey: full frame at once
            else:
                c.set("Frame", int(f))  # a slider jump: reduced frame at once, the full one 0.25 s later
            c.wait_for(lambda f=f: c.markdown(f"Frame **{int(f)}**"), 10)
            if step:
                rtt.append(time.perf_counter() - t0)
            cs.pump.wait_idle(10)
        full = stats.values("frame_full")
        out["frame_full_p50"], out["frame_full_p95"] = pct(full, 50), pct(full, 95)
        out["frame_reduced_p95"] = pct(stats.values("frame_reduced"), 95)
        out["frame_rtt_p95"] = pct(rtt, 95)
        out["n_frames"] = len(full)

        # scrubbing: 60 slider positions at 20 per second (as the browser sends them while dragging)
        stats.clear()
        t_send = time.perf_counter()
        for k in range(60):
            c.set("Frame", int((k * 7) % n_src))
            time.sleep(0.05)
        last = int((59 * 7) % n_src)
        c.wait_for(lambda: cs.state.frame == last and len(stats.values("frame_full")) >= 1, 10)
        cs.pump.wait_idle(10)
        out["scrub_reduced_sent"] = len(stats.values("frame_reduced"))
        out["scrub_reduced_p95"] = pct(stats.values("frame_reduced"), 95)
        out["scrub_full_after_stop"] = time.perf_counter() - t_send - 60 * 0.05
        c.close()
    finally:
        app.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def make_big_session(rec: Path, session_dir: Path, n_obs: int = 10_000, per_object: int = 20) -> None:
    """A session with `n_obs` real observations (clicks_truth pixels with 1 px noise), 20 per object."""
    from geoloc.recording import open_recording
    from geoloc.session import Session, sqlite_path, write_config
    from geoloc.workflow import locate_observations

    r = open_recording(rec)
    clicks = r.clicks_truth
    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(clicks), n_obs)
    df = clicks.iloc[idx].reset_index(drop=True)
    df = df.assign(u=df["u"] + rng.normal(0, 1, n_obs), v=df["v"] + rng.normal(0, 1, n_obs))
    est = locate_observations(r.rig, r.track, df, "precise", 100.0)
    write_config(session_dir, rec, {"mode": "precise", "latency_ms": 100.0})
    s = Session(sqlite_path(session_dir))
    oid = None
    for i in range(n_obs):
        if i % per_object == 0:
            oid = None
        e = {k: est[k][i] for k in est}
        ch = s.add_observation(f"analyst{i % 3}", oid, str(df["camera"][i]), int(df["frame"][i]),
                               int(df["t_us"][i]), float(df["u"][i]), float(df["v"][i]), e,
                               {"kind": "sign", "sign_code": "142"})
        oid = ch.object_id
    s.close()
    r.close()


def bench_big_session(rec: Path, n_obs: int) -> dict:
    from annotator.app import start
    from annotator.testing import WsClient

    tmp = Path(tempfile.mkdtemp(prefix="bench-annotator-big-"))
    out = {}
    try:
        t0 = time.perf_counter()
        make_big_session(rec, tmp / "session", n_obs)
        out["big_build_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        app = start(tmp / "session", None, port=0, analyst="bench", say=lambda m: None)
        out["big_open_s"] = time.perf_counter() - t0
        try:
            t1 = time.perf_counter()
            c = WsClient(app.url)
            c.ready()
            c.wait_for(lambda: c.markdown(f"{n_obs} observations"), 20)
            out["big_first_tab_s"] = time.perf_counter() - t1
            out["big_n_objects"] = app.ws.flow.session.counts()["objects"]
            c.close()
        finally:
            app.stop()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def make_object_session(rec: Path, session_dir: Path, n_obs: int) -> tuple[int, str, int, float, float]:
    """A session whose object #1 has `n_obs` observations, all in the frame that is then clicked (the worst case:
    what a flood of clicks at one base leaves), at the clicks_truth pixel of a sign near 10 m with 1 px noise; and
    (its id, the camera, frame, u, v of that pixel)."""
    from geoloc.recording import open_recording
    from geoloc.session import Session, sqlite_path, write_config
    from geoloc.workflow import locate_observations

    r = open_recording(rec)
    clicks = r.clicks_truth
    sign = clicks[clicks["object_id"] == clicks["object_id"].iloc[0]]
    near = sign.iloc[int(np.argmin(np.abs(sign["distance_m"].to_numpy() - 10.0)))]
    rng = np.random.default_rng(0)
    df = pd.DataFrame({"camera": str(near["camera"]), "frame": int(near["frame"]), "t_us": int(near["t_us"]),
                       "u": float(near["u"]) + rng.normal(0, 1, n_obs),
                       "v": float(near["v"]) + rng.normal(0, 1, n_obs)})
    est = locate_observations(r.rig, r.track, df, "precise", 100.0)
    write_config(session_dir, rec, {"mode": "precise", "latency_ms": 100.0})
    s = Session(sqlite_path(session_dir))
    oid = None
    for i in range(n_obs):
        ch = s.add_observation("analyst", oid, str(df["camera"][i]), int(df["frame"][i]), int(df["t_us"][i]),
                               float(df["u"][i]), float(df["v"][i]), {k: est[k][i] for k in est},
                               {"kind": "sign", "sign_code": "142"})
        oid = ch.object_id
    s.close()
    r.close()
    return oid, str(near["camera"]), int(near["frame"]), float(near["u"]), float(near["v"])


def _cpu_timed(fn, into: list):
    """`fn` (a tab's click handler), recording the CPU time of the thread that runs it: the click's own work,
    which the machine's load does not inflate as it inflates wall time."""
    def timed(*args, **kw):
        t0 = time.thread_time()
        try:
            return fn(*args, **kw)
        finally:
            into.append(time.thread_time() - t0)

    return timed


def bench_click_cost(rec: Path, sizes=(10, 100, 1000), n_clicks: int = 40, flood_s: float = 6.0,
                     flood_hz: float = 8.0) -> dict:
    """Clicks into one object that already has 10, 100, 1000 observations (one app each, all running, a second
    tab watching each): the server-side time of a click, the sizes taking turns click by click so that each is
    timed under the same load (one at a time, each waiting for its "Saved"); then per size a flood (`flood_hz`
    clicks per second for `flood_s`, not waiting): how far behind the last click's confirmation and the other
    tab's count are when the flood stops."""
    from annotator.app import start
    from annotator.testing import WsClient

    out = {}
    tmp = Path(tempfile.mkdtemp(prefix="bench-annotator-obj-"))
    apps, tabs, cpu = {}, {}, {}
    try:
        for n_obs in sizes:
            where = make_object_session(rec, tmp / f"session{n_obs}", n_obs)
            apps[n_obs] = start(tmp / f"session{n_obs}", None, port=0, analyst="bench", say=lambda m: None)
            c = WsClient(apps[n_obs].url)
            c.ready()
            cs = apps[n_obs].clients.all()[0]  # the clicking tab's session (the watching tab connects after it)
            other = WsClient(apps[n_obs].url)
            for x in (c, other):
                x.ready()
                x.wait_for(lambda x=x, n_obs=n_obs: x.saved_count() == n_obs, 60)
            oid, cam, frame, u, v = where
            cs.set_camera(cam)
            cs.select(oid)
            cs.goto(frame)
            cs.pump.wait_idle(10)
            apps[n_obs].ws.stats.clear()
            cpu[n_obs] = []
            cs._on_pixel = _cpu_timed(cs._on_pixel, cpu[n_obs])
            tabs[n_obs] = (c, other, u, v)
        for k in range(n_clicks):
            for n_obs in sizes:
                c, _, u, v = tabs[n_obs]
                c.click(u + np.sin(k), v + np.cos(k))
                c.wait_for(lambda c=c, want=n_obs + k + 1: c.saved_count() == want, 60)
        for n_obs in sizes:
            srv = apps[n_obs].ws.stats.values("click")
            out[f"obj{n_obs}_click_p50"], out[f"obj{n_obs}_click_p95"] = pct(srv, 50), pct(srv, 95)
            out[f"obj{n_obs}_cpu_p50"], out[f"obj{n_obs}_cpu_p95"] = pct(cpu[n_obs], 50), pct(cpu[n_obs], 95)
        n_flood = int(flood_s * flood_hz)
        for n_obs in sizes:
            c, other, u, v = tabs[n_obs]
            want = n_obs + n_clicks + n_flood
            t0 = time.perf_counter()
            for k in range(n_flood):
                time.sleep(max(0.0, t0 + k / flood_hz - time.perf_counter()))
                c.click(u + np.sin(k) * 2, v + np.cos(k) * 2)
            t_end = time.perf_counter()
            c.wait_for(lambda c=c, want=want: c.saved_count() == want, 300)
            out[f"obj{n_obs}_flood_self_lag_s"] = time.perf_counter() - t_end
            other.wait_for(lambda other=other, want=want: other.saved_count() == want, 300)
            out[f"obj{n_obs}_flood_other_lag_s"] = time.perf_counter() - t_end
    finally:
        for c, other, _, _ in tabs.values():
            c.close()
            other.close()
        for app in apps.values():
            app.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    return out


class Screencast:
    """Chromium's own screencast (CDP Page.startScreencast): every composited frame with its timestamp, so what
    the page shows is timed without slowing it down (a screenshot costs a forced render of its own)."""

    def __init__(self, context, page, width: int):
        self.cdp = context.new_cdp_session(page)
        self.frames: list[tuple[float, str]] = []
        self.scale = 800 / width
        self.stopped = False
        self.cdp.on("Page.screencastFrame", self._on)
        self.cdp.send("Page.startScreencast", {"format": "jpeg", "quality": 60, "maxWidth": 800, "maxHeight": 800})

    def _on(self, ev) -> None:
        if self.stopped:  # a frame still on its way when the page closed: acking it raised TargetClosedError
            return
        self.frames.append((ev["metadata"]["timestamp"], ev["data"]))
        try:
            self.cdp.send("Page.screencastFrameAck", {"sessionId": ev["sessionId"]})
        except Exception:  # the page is closing (Playwright's TargetClosedError): nothing more to ack
            self.stopped = True

    def image(self, k: int):
        import base64

        import cv2

        return cv2.imdecode(np.frombuffer(base64.b64decode(self.frames[k][1]), np.uint8), cv2.IMREAD_COLOR)

    def first(self, page, since_k: int, pred, timeout_s: float = 10.0, after: float = 0.0) -> tuple[float | None, int]:
        """(timestamp, index) of the first frame from index `since_k` on, captured at or after the wall-clock time
        `after`, for which `pred(image)` holds."""
        end = time.time() + timeout_s
        k = since_k
        while time.time() < end:
            page.wait_for_timeout(30)
            while k < len(self.frames):
                if self.frames[k][0] >= after and pred(self.image(k)):
                    return self.frames[k][0], k
                k += 1
        return None, k

    def stop(self) -> None:
        """Stop the screencast and detach, so that no frame arrives for a page about to close."""
        self.stopped = True
        try:
            self.cdp.send("Page.stopScreencast")
            self.cdp.detach()
        except Exception:  # the page is gone already
            pass


def bare_viser(rec: Path, environment_map: bool = True):
    """The reference for page load: a bare viser server showing one frame of the recording (the same JPEG bytes,
    node and camera fit as the app), nothing else; viser's default environment map on, or off as in the app."""
    import viser

    from annotator import jpeg
    from annotator.frame_view import VIEW_DISTANCE, FrameGeometry, fit_fov
    from geoloc.recording import open_recording

    r = open_recording(rec)
    cam = next(iter(r.cameras))
    model = r.rig.camera(cam).model
    data = r.cameras[cam].jpeg_bytes(0)
    r.close()
    geom = FrameGeometry(model.width, model.height)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    server.initial_camera.up = (0.0, -1.0, 0.0)
    server.initial_camera.position = (0.0, 0.0, -VIEW_DISTANCE)
    server.initial_camera.look_at = (0.0, 0.0, 0.0)
    server.initial_camera.fov = fit_fov(geom, 16 / 9)
    if not environment_map:
        server.scene.configure_environment_map(None)
    jpeg.add_jpeg_image(server.scene, "/frame", data, geom.rw, geom.rh, cast_shadow=False, receive_shadow=False)
    return server


def _shows_frame(img) -> bool:
    """The middle of the canvas (left 3/4 of the page) shows a picture: no longer empty white (a canvas still
    faded in is nearly white), and not one flat colour either (under load the screencast's very first frame can be
    a black page before anything was drawn)."""
    h, w = img.shape[:2]
    mid = img[int(h * 0.4):int(h * 0.6), int(w * 0.3):int(w * 0.45)]
    return mid.mean() < 235 and mid.std() > 8


def _map_live_at(page, timeout_s: float = 20.0) -> float | None:
    """Wall-clock seconds when the side panel's live map drew its first data (livemap.js `liveAt`)."""
    end = time.time() + timeout_s
    while time.time() < end:
        for f in page.frames:
            if "/map?client=" in f.url:
                try:
                    at = f.evaluate("() => window.geolocLiveMap ? geolocLiveMap.liveAt : null")
                except Exception:  # still loading
                    at = None
                if at:
                    return at / 1000.0
        page.wait_for_timeout(50)
    return None


def bench_page_load(rec: Path, n: int = 5) -> dict:
    """Navigation to first frame, app against a bare viser page with one image (loaded in turn, same browser,
    same run; the bare page as viser makes it, and with its environment map off as the app has it), and
    navigation to the side panel's live map drawn."""
    from playwright.sync_api import sync_playwright

    from annotator.app import start

    args = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync"]
    tmp = Path(tempfile.mkdtemp(prefix="bench-annotator-load-"))
    app = start(tmp / "session", rec, port=0, analyst="bench", say=lambda m: None)
    bare = bare_viser(rec)
    bare_flat = bare_viser(rec, environment_map=False)
    out = {"app": [], "bare": [], "bare_flat": [], "map": []}
    pages = (("app", app.url), ("bare", f"http://127.0.0.1:{bare.get_port()}"),
             ("bare_flat", f"http://127.0.0.1:{bare_flat.get_port()}"))
    try:
        with sync_playwright() as p:
            b = p.chromium.launch(executable_path="/usr/bin/chromium", args=args)
            for k in range(n + 1):  # the first round warms the browser and the servers up, and is not counted
                for which, url in pages:
                    ctx = b.new_context(viewport={"width": 1600, "height": 900})
                    page = ctx.new_page()
                    cast = Screencast(ctx, page, 1600)
                    t0 = time.time()
                    page.goto(url)  # returns at the page's load event: nothing of it can be drawn before that
                    ts, _ = cast.first(page, 0, _shows_frame, 20, after=time.time())
                    if k:
                        out[which].append(ts - t0 if ts else float("nan"))
                    if which == "app":
                        at = _map_live_at(page)
                        if k:
                            out["map"].append(at - t0 if at else float("nan"))
                    cast.stop()
                    ctx.close()
            b.close()
    finally:
        bare_flat.stop()
        bare.stop()
        app.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    a, r, f, m = (np.array(out[k], float) for k in ("app", "bare", "bare_flat", "map"))
    return {"load_app_s": a.round(2).tolist(), "load_bare_s": r.round(2).tolist(),
            "load_bare_flat_s": f.round(2).tolist(), "load_map_s": m.round(2).tolist(), "n_loads": n,
            "page_to_first_frame_s": float(np.median(a)), "page_to_first_frame_max_s": float(np.max(a)),
            "bare_first_frame_s": float(np.median(r)), "bare_flat_first_frame_s": float(np.median(f)),
            "map_live_s": float(np.median(m)), "map_live_max_s": float(np.max(m)),
            "load_ratio": float(np.median(a) / np.median(r)), "load_ratio_flat": float(np.median(a) / np.median(f)),
            "map_ratio": float(np.median(m) / np.median(r))}


def bench_browser(rec: Path, n_clicks: int = 10) -> dict:
    """Page load, click to label and map timings in headless Chromium. One function on purpose: it is one timed
    browser session, step after step, read top to bottom."""
    from playwright.sync_api import sync_playwright

    from annotator.app import start

    args = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync"]
    vw, vh = 1600, 900
    tmp = Path(tempfile.mkdtemp(prefix="bench-annotator-web-"))
    app = start(tmp / "session", rec, port=0, analyst="bench", say=lambda m: None)
    out = {}
    try:
        with sync_playwright() as p:
            b = p.chromium.launch(executable_path="/usr/bin/chromium", args=args)
            ctx = b.new_context(viewport={"width": vw, "height": vh})
            page = ctx.new_page()
            cast = Screencast(ctx, page, vw)
            page.goto(app.url)
            cast.first(page, 0, _shows_frame, 20)
            page.add_style_tag(content=".mantine-Notifications-root{display:none !important}")
            cs = app.clients.all()[-1]
            clicks = pd.read_csv(rec / "clicks_truth.csv")
            clicks = clicks[(clicks["distance_m"] < 25) & (clicks["distance_m"] > 6)].sample(n_clicks, random_state=1)
            dom, canvas = [], []
            for k, r in enumerate(clicks.sort_values("frame").itertuples()):
                box = page.locator("xpath=//label[normalize-space()='Frame']/ancestor::div"
                                   "[.//input[not(@type='hidden')]][1]//input[not(@type='hidden')]").first
                box.fill(str(int(r.frame)))
                box.press("Enter")
                page.get_by_text(f"Frame {int(r.frame)} /").first.wait_for()
                cs.pump.wait_idle(10)
                time.sleep(1.0)
                cam = cs.client.camera
                pt = cs.view.geom.local([[r.u, r.v]])[0]
                d = -float(cam.position[2])
                t = np.tan(cam.fov / 2)
                cb = max((c.bounding_box() for c in page.locator("canvas").all()),
                         key=lambda bb: bb["width"] * bb["height"])
                x = cb["x"] + (1 + pt[0] / (d * t * cb["width"] / cb["height"])) / 2 * cb["width"]
                y = cb["y"] + (1 + pt[1] / (d * t)) / 2 * cb["height"]
                # the new label appears up and to the right of the click
                s = cast.scale
                x0, x1, y0, y1 = int(x * s), int((x + 160) * s), int(max(y - 40, 0) * s), int(y * s)
                page.wait_for_timeout(300)
                before = cast.image(len(cast.frames) - 1)[y0:y1, x0:x1].astype(int) if cast.frames else None
                want = f"{k + 1} observations"
                page.evaluate("""(want) => { window.__seen = null; const ob = new MutationObserver(() => {
                    if (window.__seen === null && document.body.innerText.includes(want)) {
                      window.__seen = performance.now(); ob.disconnect(); } });
                    ob.observe(document.body, {subtree: true, childList: true, characterData: true}); }""", want)
                page.mouse.move(x, y)
                k0 = len(cast.frames)
                tp = page.evaluate("performance.now()")
                t_click = time.time()
                page.mouse.click(x, y)
                def changed(img, before=before, box=(y0, y1, x0, x1)):
                    return before is not None and np.abs(
                        img[box[0]:box[1], box[2]:box[3]].astype(int) - before).max() > 80

                ts, _ = cast.first(page, k0, changed, 5)
                if ts is not None:
                    canvas.append(ts - t_click)
                page.wait_for_function("window.__seen !== null", timeout=10000)
                dom.append((page.evaluate("window.__seen") - tp) / 1000)
            out["click_to_label_dom_p50"], out["click_to_label_dom_max"] = pct(dom, 50), float(np.max(dom))
            out["click_to_label_canvas_p50"] = pct(canvas, 50)
            out["click_to_label_canvas_max"] = float(np.max(canvas)) if canvas else float("nan")
            out["n_browser_clicks"] = len(dom)
            out["n_canvas_timed"] = len(canvas)
            cast.stop()
            b.close()
    finally:
        app.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.annotator", description=__doc__.splitlines()[0])
    ap.add_argument("--recording")
    ap.add_argument("--clicks", type=int, default=200)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--observations", type=int, default=10_000)
    ap.add_argument("--no-browser", action="store_true")
    ap.add_argument("--page-load-only", action="store_true", help="only the page-load rows (app vs bare viser)")
    ap.add_argument("--object-sizes-only", action="store_true",
                    help="only the rows of clicks into an object with 10, 100, 1000 observations")
    ap.add_argument("--object-sizes", default="10,100,1000", help="the object sizes (observations), comma separated")
    ap.add_argument("--loads", type=int, default=5, help="page loads of each page timed (after one warm-up)")
    a = ap.parse_args(argv)
    rec = find_recording(a.recording)
    print(f"recording: {rec}")
    sizes = tuple(int(x) for x in a.object_sizes.split(","))
    if a.object_sizes_only:
        r = bench_click_cost(rec, sizes)
        _print_rows(_object_rows(r, sizes))
        return 0
    if a.page_load_only:
        r = bench_page_load(rec, a.loads)
        print(f"app loads {r['load_app_s']}, bare viser {r['load_bare_s']}, bare viser without environment "
              f"map {r['load_bare_flat_s']}, map live {r['load_map_s']}")
        _print_rows(_load_rows(r))
        return 0
    r = bench_clicks_and_frames(rec, a.clicks, a.frames)
    r.update(bench_big_session(rec, a.observations))
    r.update(bench_click_cost(rec, sizes))
    if not a.no_browser:
        r.update(bench_page_load(rec, a.loads))
        r.update(bench_browser(rec))
    rows = [
        ("click, server side (p50 / p95 / max)",
         f"{ms(r['click_server_p50'])} / {ms(r['click_server_p95'])} / {ms(r['click_server_max'])}",
         "p95 < 20 ms", r["click_server_p95"] < 0.020),
        ("  of which locate + commit + fuse (p95)", ms(r["click_store_p95"]), "", None),
        ("click round trip, websocket client (p50 / p95)", f"{ms(r['click_rtt_p50'])} / {ms(r['click_rtt_p95'])}",
         "", None),
        ("frame change 1920x1208, server side (p50 / p95)",
         f"{ms(r['frame_full_p50'])} / {ms(r['frame_full_p95'])}", "p95 < 33 ms", r["frame_full_p95"] < 0.033),
        ("next-frame hotkey round trip, websocket client (p95)", ms(r["frame_rtt_p95"]), "", None),
        ("scrub: 60 slider moves in 3 s -> reduced frames sent (p95 each)",
         f"{r['scrub_reduced_sent']} ({ms(r['scrub_reduced_p95'])})", "latest wins", None),
        ("scrub: full frame after the slider stops", ms(r["scrub_full_after_stop"]), "", None),
        (f"session with {a.observations} observations ({r['big_n_objects']} objects): open",
         f"{r['big_open_s']:.2f} s", "< 2 s", r["big_open_s"] < 2.0),
        ("  then first tab ready (panel, lists, frame)", f"{r['big_first_tab_s']:.2f} s", "", None),
    ] + _object_rows(r, sizes)
    if not a.no_browser:
        rows += _load_rows(r) + [
            (f"Chromium: click to label in the panel (median / max of {r['n_browser_clicks']})",
             f"{ms(r['click_to_label_dom_p50'])} / {ms(r['click_to_label_dom_max'])}", "< 500 ms",
             r["click_to_label_dom_max"] < 0.5),
            (f"Chromium: click to label drawn in the canvas (median / max of {r['n_canvas_timed']}, screencast)",
             f"{ms(r['click_to_label_canvas_p50'])} / {ms(r['click_to_label_canvas_max'])}", "< 500 ms",
             r["click_to_label_canvas_max"] < 0.5),
        ]
    _print_rows(rows)
    return 0


def _object_rows(r: dict, sizes=(10, 100, 1000)) -> list:
    rows = []
    base = r.get(f"obj{sizes[0]}_cpu_p50", float("nan"))
    for n in sizes:
        if f"obj{n}_click_p50" not in r:
            continue
        ratio = r[f"obj{n}_cpu_p50"] / base
        rows += [(f"click into an object of {n} observations (all in the clicked frame), server side: CPU p50 / p95 "
                  f"(wall p50); CPU p50 ratio to {sizes[0]} observations (the sizes take turns, click by click)",
                  f"{ms(r[f'obj{n}_cpu_p50'])} / {ms(r[f'obj{n}_cpu_p95'])} ({ms(r[f'obj{n}_click_p50'])}); "
                  f"{ratio:.2f}", "ratio < 1.5", ratio < 1.5),
                 ("  then 8 clicks/s for 6 s into it: the last click's confirmation / the other tab's count, after "
                  "the last click", f"{r[f'obj{n}_flood_self_lag_s']:.2f} s / {r[f'obj{n}_flood_other_lag_s']:.2f} s",
                  "< 1 s", max(r[f"obj{n}_flood_self_lag_s"], r[f"obj{n}_flood_other_lag_s"]) < 1.0)]
    return rows


def _load_rows(r: dict) -> list:
    n = r["n_loads"]
    return [
        (f"Chromium: page load to first frame (median / max of {n})",
         f"{r['page_to_first_frame_s']:.2f} s / {r['page_to_first_frame_max_s']:.2f} s", "median < 3 s",
         r["page_to_first_frame_s"] < 3.0),
        ("  bare viser page with the same one frame, same run (median)", f"{r['bare_first_frame_s']:.2f} s", "",
         None),
        ("  the same without its environment map, as the app (median)", f"{r['bare_flat_first_frame_s']:.2f} s", "",
         None),
        ("  ratio app / bare viser; app / bare viser without environment map (medians)",
         f"{r['load_ratio']:.2f}; {r['load_ratio_flat']:.2f}", "", None),
        (f"Chromium: page load to the side panel's map drawn (median / max of {n})",
         f"{r['map_live_s']:.2f} s / {r['map_live_max_s']:.2f} s", "median < 4 s", r["map_live_s"] < 4.0),
        ("  ratio map drawn / bare viser's first frame (medians)", f"{r['map_ratio']:.2f}", "", None),
    ]


def _print_rows(rows) -> None:
    print()
    print("| measure | result | target | met |")
    print("|---|---|---|---|")
    for name, val, target, ok in rows:
        print(f"| {name} | {val} | {target} | {'' if ok is None else ('yes' if ok else 'NO')} |")


if __name__ == "__main__":
    raise SystemExit(main())
