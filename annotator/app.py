"""`annotator [SESSION_DIR] [--recording DIR] [--host 127.0.0.1] [--port 8080] [--analyst NAME] [--map-port P]
[--tiles URL --tiles-attribution TEXT]`

Opens (or creates) a session folder, checks the recording, takes the session's lock, and serves the annotator
with viser. On first use of a session called `demo` without a recording, the simulator writes the `demo` drive
into SESSION_DIR/recording/ (5 fps, about 15 s). Exit status 2 with one line on stderr for a missing or broken
recording, a session that another annotator has open, or bad arguments.

Beside viser, on the same host, the live map server (`annotator.map_features`: map, review, analysis and
exports in each tab's side panel).

Wiring only: per-tab behaviour is in `annotator.client`, shared state in `annotator.workspace`, storage in
`geoloc.session`.
"""

from __future__ import annotations

import argparse
import atexit
import faulthandler
import logging
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from annotator.origins import AllowedOrigins, is_loopback, start_viser
from annotator.state import Clients
from annotator.text import NEW_SESSION_LATENCY, outcome_text
from annotator.workspace import Workspace
from geoloc.errors import InputError
from geoloc.session import (
    Session,
    SessionLock,
    StoreError,
    check_db_url,
    check_store,
    read_config,
    recording_path,
    sqlite_path,
    store_problem,
    write_config,
)
from geoloc.workflow import new_session_settings, open_workflow

log = logging.getLogger(__name__)

DEFAULT_SESSION = "sessions/demo"
# `make run`'s demo drive at 5 fps (every 6th 30 fps frame, as the browser tests use): the same drive, signs,
# markers and clicks, 0.7-1.8 m between frames, a sixth of the rendering (`make run` from a fresh clone in a minute)
DEMO_FRAME_STEP = 6
BROADCAST_DEBOUNCE_S = 0.15




def simulate_demo(dest: Path, say=print) -> None:
    from geoloc.simulate import simulate

    say(f"annotator: no recording in {dest} yet: simulating the demo drive there (about 15 s) ...")
    t0 = time.perf_counter()
    s = simulate("demo", dest, seed=0, frame_step=DEMO_FRAME_STEP, progress=lambda m: say(f"annotator:   {m}"))
    say(f"annotator: demo recording written ({sum(s.n_frames.values())} frames, {time.perf_counter() - t0:.0f} s)")


@dataclass
class App:
    """A running annotator: the workspace, the viser server and the connected clients."""

    ws: Workspace
    server: object
    lock: SessionLock | None
    clients: Clients = field(default_factory=Clients)
    ask_name: bool = True
    features: object = None  # annotator.map_features.MapFeatures: map server, review, analysis, exports

    def __post_init__(self):
        self._dirty = threading.Event()
        self._stop = threading.Event()
        self.ws.flow.listeners.append(self._heard)
        self._thread = threading.Thread(target=self._broadcast, name="annotator-broadcast", daemon=True)
        self._thread.start()
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    def _heard(self, change, notice) -> None:
        """A listener of the workflow: every tab redraws from the read model (the broadcast thread); the notice
        goes to the log, phrased."""
        self._dirty.set()
        if log.isEnabledFor(logging.DEBUG):
            log.debug("%s", outcome_text(notice))

    @property
    def url(self) -> str:
        host = self.server.get_host()
        shown = "127.0.0.1" if host in ("0.0.0.0", "") else host
        if ":" in shown:
            shown = f"[{shown}]"
        return f"http://{shown}:{self.server.get_port()}"

    def _connect(self, client) -> None:
        """A new tab: its frame at once (`ClientSession`), the rest in a thread of its own, after the browser has
        drawn that frame (a callback thread of viser's small pool must not wait for a browser)."""
        from annotator.client import ClientSession

        cs = ClientSession(self.ws, client, ask_name=self.ask_name)
        self.clients.add(client.client_id, cs)
        threading.Thread(target=self._start_client, args=(cs,), name=f"start-{client.client_id}",
                         daemon=True).start()

    def _start_client(self, cs) -> None:
        """Once the frame is drawn: the side panel with its map (the map page loads meanwhile, in a browser
        process of its own), the controls (`ClientSession.start`), then the side panel's tabs. Built together
        with the frame, they kept the browser busy until it showed 2-3 s late (measured on 2 cores)."""
        side = None

        def map_first() -> None:
            nonlocal side
            if self.features is not None and not cs.closed:
                try:
                    side = self.features.map_panel(cs)
                except Exception as exc:  # the frame and the controls work without the side panel
                    log.warning("the map panel of client %s failed: %r", cs.state.client_id, exc)

        cs.start(after_frame=map_first)
        if self.features is None or cs.closed:
            return
        try:
            self.features.attach(cs, side)
        except Exception as exc:
            log.warning("the map panel of client %s failed: %r", cs.state.client_id, exc)

    def _disconnect(self, client) -> None:
        cs = self.clients.remove(client.client_id)
        if cs is not None:
            cs.close()
        if self.features is not None and self.features.server is not None:
            self.features.server.forget_client(client.client_id)  # its map/download token stops working

    def _broadcast(self) -> None:
        """Everyone's lists follow everyone's changes (well within 2 s)."""
        while not self._stop.is_set():
            if not self._dirty.wait(0.5):
                continue
            time.sleep(BROADCAST_DEBOUNCE_S)
            self._dirty.clear()
            v = self.ws.flow.version
            for cs in self.clients.all():
                if cs.state.seen_version < v:
                    try:
                        cs.refresh()
                    except Exception as exc:  # one broken tab must not stop the others' updates
                        log.warning("refreshing client %s failed: %r", cs.state.client_id, exc)

    def stop(self) -> None:
        """Stop serving: no new callbacks, wait for those in flight (their changes are committed), close."""
        self._stop.set()
        sessions = self.clients.all()
        for cs in sessions:
            cs.close()
        for cs in sessions:
            cs.wait_idle(5.0)
        self.server.stop()
        if self.features is not None:
            self.features.stop()
        self.ws.close()
        if self.lock is not None:
            self.lock.release()


class SharedStore:
    """In place of the session lock when the store is a PostgreSQL database (`--db`): several annotators, on
    this machine or others, serve one session, each from a session folder of its own (recording and settings)."""

    took_over = None

    def set_url(self, url: str) -> None:
        pass

    def release(self) -> None:
        pass


def open_workspace(session_dir, recording=None, say=print, simulate_missing_demo: bool = True,
                   default_analyst: str = "", db: str | None = None) -> tuple[Workspace, SessionLock]:
    """Resolve and open the recording, lock the session, open the store (session.sqlite, or the PostgreSQL
    database `db`, which several annotators share: no lock then). Raises InputError (SessionBusy)."""
    from geoloc.recording import open_recording

    session_dir = Path(session_dir)
    cfg = read_config(session_dir)
    if cfg is not None:
        stored = recording_path(session_dir, cfg)
        if recording is not None and Path(recording).resolve() != stored.resolve():
            raise InputError(f"this session belongs to the recording {stored}; start a new session folder for "
                             f"{recording}", str(session_dir / "session.json"))
        rec_dir = stored
    else:
        rec_dir = Path(recording) if recording is not None else session_dir / "recording"
        if recording is None and not rec_dir.exists():
            if simulate_missing_demo and session_dir.name == "demo":
                simulate_demo(rec_dir, say)
            else:
                raise InputError("no recording: pass --recording DIR (a recording folder, see "
                                 "docs/recording-format.md)", str(session_dir))
    rec = open_recording(rec_dir)
    if db:
        check_db_url(db)
    else:  # a damaged store is refused before the lock: the refusal leaves the folder as it was
        check_store(sqlite_path(session_dir), must_exist=cfg is not None)
    lock = SharedStore() if db else SessionLock(session_dir).acquire()
    try:
        if lock.took_over:
            h = lock.took_over
            say(f"annotator: note: took over a stale lock (PID {h.get('pid')} on {h.get('host')} is gone)")
        session = Session(db or sqlite_path(session_dir))
        if cfg is None:  # after the store: a session.json always has its store beside it
            settings, why = new_session_settings(rec.meta)
            try:
                cfg = write_config(session_dir, rec_dir, settings)
            except BaseException:
                session.close()
                raise
            say(f"annotator: new session in {session_dir} (GNSS latency {settings['latency_ms']:g} ms: "
                f"{NEW_SESSION_LATENCY[why]})")
        if db:
            say(f"annotator: store {session.path} (PostgreSQL, shared"
                + (f"; no PostGIS views: {session.gis_problem})" if session.gis_problem else "; PostGIS views)"))
        t0 = time.perf_counter()
        ws = Workspace(open_workflow(session_dir, default_analyst=default_analyst, recording=rec, session=session))
        ws.stats.add("open_workspace", time.perf_counter() - t0)
    except BaseException:
        lock.release()
        raise
    return ws, lock


def start(session_dir, recording=None, host: str = "127.0.0.1", port: int = 8080, analyst: str = "",
          say=print, ask_name: bool = True, simulate_missing_demo: bool = True, with_map: bool = True,
          map_port: int | None = None, tiles_url: str | None = None, tiles_attribution: str | None = None,
          allow_origins: tuple[str, ...] = (), db: str | None = None) -> App:
    """Open everything and start serving (the app, and beside it the live map server on the same host, its own
    port); returns the running App (call .stop()). Both refuse foreign `Host` and `Origin` headers
    (`annotator.origins`); `allow_origins` adds origins such as a reverse proxy's `https://annotate.example.org`."""
    try:
        policy = AllowedOrigins(host, allow_origins)
    except ValueError as exc:
        raise InputError(str(exc), where="--allow-origin") from None
    ws, lock = open_workspace(session_dir, recording, say, simulate_missing_demo, analyst, db)
    try:
        server = start_viser(policy, host=host, port=port, label="geoloc annotator", verbose=False)
    except OSError as exc:
        lock.release()
        ws.close()
        raise InputError(f"cannot listen on {host}:{port} ({exc.strerror or exc})", where="--host/--port") from None
    from annotator.frame_view import VIEW_DISTANCE, FrameGeometry, fit_fov

    cam = ws.flow.rig.camera(next(iter(ws.flow.cameras))).model
    server.initial_camera.up = (0.0, -1.0, 0.0)
    server.initial_camera.position = (0.0, 0.0, -VIEW_DISTANCE)
    server.initial_camera.look_at = (0.0, 0.0, 0.0)
    server.initial_camera.fov = fit_fov(FrameGeometry(cam.width, cam.height), 16 / 9)
    # Nothing in the scene is lit (the frame, points, lines, labels), so no environment map: with one, viser keeps
    # the canvas at 5 % opacity until the map's HDR image has loaded and fades it in over 5 frames, which hid the
    # frame for 0.5-1.5 s after it was drawn (measured with a screencast).
    server.scene.configure_environment_map(None)
    app = App(ws, server, lock, ask_name=ask_name)
    if with_map:
        from annotator.map_features import MapFeatures

        try:
            app.features = MapFeatures(app, host, map_port, tiles_url, tiles_attribution,
                                       allowed_hosts=policy.hosts).start()
        except InputError:
            app.stop()
            raise
    lock.set_url(app.url)
    return app


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="annotator",
        description="Click the base of traffic signs and control markers in recorded frames and see their "
                    "positions at once. Serves a web app (no authentication: keep it on localhost or behind an "
                    "authenticating reverse proxy).")
    p.add_argument("session", nargs="?", default=DEFAULT_SESSION,
                   help=f"session folder (created if missing; default {DEFAULT_SESSION})")
    p.add_argument("--recording", help="recording folder (only when creating the session)")
    p.add_argument("--db", default=None, metavar="postgresql://...",
                   help="keep the store in this PostgreSQL database instead of SESSION/session.sqlite; several "
                        "annotators (each with a session folder of its own) can serve one database")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; the next free one if busy)")
    p.add_argument("--analyst", default="", help="analyst name for every browser (otherwise each one is asked)")
    p.add_argument("--map-port", type=int, default=None,
                   help="port of the live map server on the same host (default: the app's port + 1, else any free)")
    p.add_argument("--tiles", default=None, metavar="URL",
                   help="background map tiles, a {z}/{x}/{y} URL template (e.g. the Norwegian mapping authority's "
                        "topographic cache); without it the map has a plain background and works offline")
    p.add_argument("--tiles-attribution", default=None, metavar="TEXT",
                   help="attribution shown for --tiles (e.g. '© Kartverket')")
    p.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                   help="a further origin (scheme://host[:port]) whose pages may use the app, e.g. the address of "
                        "an authenticating reverse proxy; repeatable. Pages from any other origin are refused")
    return p


STOP_REPORT_AFTER_S = 30.0  # every thread's stack goes to stderr when stopping takes longer than this
STOP_POLL_S = 0.2  # how often the main thread looks for a stop request


class StopRequest:
    """The signal handler that asks the app to stop, and whether one was asked (`bool(stop)`).

    It only appends to a list: a handler takes no lock. `make run` stopped by SIGTERM to its process group gives the
    app two SIGTERMs (the group's, then the one make forwards), and a signal that lands while the previous handler
    runs runs its handler inside it; a handler calling `threading.Event.set` then waited for the Event's lock that
    its own thread held, and the app never stopped."""

    def __init__(self) -> None:
        self.signals: list[int] = []

    def __call__(self, signum, frame) -> None:
        self.signals.append(signum)

    def __bool__(self) -> bool:
        return bool(self.signals)



def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if not is_loopback(args.host):
        print(f"annotator: WARNING: listening on {args.host}, not localhost. The app has NO authentication: "
              "anyone who can reach this address can read and change the session. Put it behind an "
              "authenticating reverse proxy.", file=sys.stderr)
    try:
        app = start(args.session, args.recording, args.host, args.port, args.analyst.strip(), map_port=args.map_port,
                    tiles_url=args.tiles, tiles_attribution=args.tiles_attribution,
                    allow_origins=tuple(args.allow_origin), db=args.db)
    except InputError as exc:
        print(f"annotator: error: {exc}", file=sys.stderr)
        return 2
    except (StoreError, OSError) as exc:  # a full disk or read-only folder at start-up: one line, no traceback
        print(f"annotator: error: {args.session}: cannot start: {store_problem(exc)}", file=sys.stderr)
        return 2
    stop = StopRequest()
    signal.signal(signal.SIGTERM, stop)
    if hasattr(signal, "SIGUSR1"):  # `kill -USR1 PID`: every thread's stack on stderr, even if Python is stuck
        faulthandler.register(signal.SIGUSR1, all_threads=True)
    c = app.ws.flow.counts()
    print(f"annotator: session {args.session}: {c['objects']} objects, {c['observations']} observations; "
          f"recording {app.ws.flow.recording.path}")
    if app.features is not None:
        print(f"annotator: live map at {app.features.url} (also in the side panel of every browser tab)")
    print(f"annotator: open {app.url} in a browser (Ctrl+C stops)", flush=True)
    try:
        while not stop:
            time.sleep(STOP_POLL_S)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGINT, stop)  # a second Ctrl+C does not cut the stop short
        # a stop that hangs says where, on stderr, instead of leaving a silent process: armed until the interpreter
        # has joined its threads (atexit runs after that), so a thread that never ends is named too
        faulthandler.dump_traceback_later(STOP_REPORT_AFTER_S, exit=False)
        atexit.register(faulthandler.cancel_dump_traceback_later)
        app.stop()
        print("annotator: stopped; every change is saved.", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
