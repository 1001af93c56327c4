"""One browser tab: its frame view, its panel, its frame pump and player, and what its analyst does.

Every action that writes goes: status "Saving…" -> `Workspace` (which commits through `geoloc.session`) -> status
"All changes saved" (or "NOT SAVED" with the reason), so the status line never claims more than is on disk.
"""

from __future__ import annotations

import json
import math
import threading
import time
from typing import TYPE_CHECKING

import viser

from annotator import jpeg, overlays
from annotator.events import SerialQueue
from annotator.frame_view import FrameGeometry, FrameView
from annotator.layout import layout_for
from annotator.panel import Panel
from annotator.player import FramePump, Player
from annotator.state import ClientState
from annotator.text import click_text, md, outcome_text
from annotator.viser_page import FIRST_FRAME_KEY
from annotator.workspace import Workspace
from geoloc.errors import InputError
from geoloc.session import ReviewedUndo, StoreError

if TYPE_CHECKING:
    from annotator.side_panel import SidePanel

LOCAL_STORAGE_KEY = "geoloc-annotator-analyst"
PLACE_KEY = "geoloc-annotator-place"  # {"session", "camera", "frame", "selected", "map_view"}: a reload comes back
MAP_ZOOM_RANGE = (5.0, 22.0)  # a remembered map view outside these zooms is not restored


class ClientSession:
    def __init__(self, ws: Workspace, client: viser.ClientHandle, ask_name: bool = True):
        self.ws = ws
        self.client = client
        first_cam = next(iter(ws.flow.cameras))
        self.state = ClientState(client.client_id, camera=first_cam)
        self._ask_name = ask_name
        self.started = threading.Event()  # set when start() is done (the frame drawn, the panel built, name asked)
        self._navigated = False  # the analyst moved before start() was done: keep that frame
        self._closed = False
        self._lock = threading.RLock()
        self._pending: dict[str, str] = {}  # typed text not yet saved (saved 0.8 s after the last key)
        self._pending_target: int | None = None
        self._pending_timer: threading.Timer | None = None
        self._busy = 0  # callbacks in flight (App.stop waits for them before closing the store)
        self._idle = threading.Condition()
        # Map / Review / Analysis / Export (annotator.side_panel), given by `MapFeatures.attach`; None without a map
        self.side: SidePanel | None = None
        self.probe: dict | None = None  # the values of the last Alt+click's `SessionWorkflow.pixel_info`
        self.clicks = SerialQueue(f"clicks-{client.client_id}")  # this tab's clicks, one at a time, in order
        self.map_view: tuple[float, float, float] | None = None  # (lat, lon, zoom) where the side panel's map is
        self.restored_map_view: tuple[float, float, float] | None = None  # the one before a reload, if any
        self.focus_map = None  # focus_map(lat, lon, zoom): centre this tab's map there once (`MapFeatures`)
        self.wait_map_asked = None  # wait_map_asked(timeout_s): until the browser asked for the map's page
        self._told_run: dict[int, int] = {}  # object id -> the proposals run whose "none found" was said
        self._runs_before = ws.flow.proposal_runs  # runs that ended before this tab opened are not news to it
        # at connect the canvas is the whole window (no panel docked yet): the panels are sized from it
        cam = client.camera
        self.layout = layout_for(getattr(cam, "image_width", None), getattr(cam, "image_height", None))
        model = ws.flow.rig.camera(first_cam).model
        self.geom = FrameGeometry(model.width, model.height)
        data, _ = self._frame_bytes(first_cam, 0, full=True)
        self.view = FrameView(client, self.geom, data, self.on_pixel, self.on_probe,  # the frame before the panel
                              queue_pixel=self.queue_pixel)
        self.view.fit()
        client.flush()
        self.panel: Panel | None = None  # built by start(), once the browser has drawn the frame
        self.pump = FramePump(self._render, name=f"frames-{client.client_id}")
        self.player = Player(ws.flow.cameras[first_cam].t_us, self._play_frame, self._play_end)
        client.camera.on_update(lambda cam: self._camera_moved())

    # -- start-up ----------------------------------------------------------------------------------------
    def start(self, after_frame=None) -> None:
        """The controls, the stored place and the analyst's name, once the browser has drawn the first frame:
        built together with it, the panel kept the browser's main thread busy and the frame showed a second
        late. `after_frame()` runs once the frame is drawn, before the panel is built (the app
        puts the live map there). Clicks on the frame meanwhile wait for this (`_enter`)."""
        try:
            self._start(after_frame)
        finally:
            self.started.set()  # also when it failed: waiting callbacks go on (and say what is wrong)

    def _start(self, after_frame) -> None:
        self.wait_first_frame()
        if after_frame is not None:
            after_frame()  # the side panel's map starts loading now, while the place is read
        place = self._stored_place() if self._ask_name else None
        if place is not None:
            self.restored_map_view = self.map_view = place["map_view"]
            if self.restored_map_view is not None and self.focus_map is not None:
                self.focus_map(*self.restored_map_view)  # the map opens there (its page asks for the focus)
            if self._navigated:
                place = None
        if self.wait_map_asked is not None:  # the map's frame is in the page: it loads in a process of its own
            self.wait_map_asked(self.MAP_ASKED_TIMEOUT_S)  # while the browser's main thread builds the controls
        self.panel = Panel(self)
        self.view.fit()
        self.panel.set_status("saved")
        self.panel.set_modes(self.ws.flow.mode, self.ws.flow.latency_ms)
        if place is not None:  # a reload: the frame and the selection it had
            if place["camera"] != self.state.camera:
                self.set_camera(place["camera"])
            self.state.selected = place["selected"]
        self.refresh()
        if not self._navigated:  # frame info and overlays (the same JPEG bytes are not sent twice)
            self.pump.request(place["frame"] if place is not None else 0, full=True)
        name = self.ws.flow.default_analyst
        if not name and self._ask_name:
            self.panel.set_analyst("", reading=True)
            name = (self._browser_item(LOCAL_STORAGE_KEY) or "").strip()
        if name:
            self.set_analyst(name, remember=False)
        else:
            self.panel.set_analyst("")
            if self._ask_name:
                self.ask_name()

    FIRST_FRAME_TIMEOUT_S = 8.0  # a browser that never reports the frame drawn gets its panel after this anyway
    MAP_ASKED_TIMEOUT_S = 2.0  # the controls wait at most this long for the map's frame to be in the page
    FIRST_FRAME_POLL_S = 0.05

    def wait_first_frame(self, timeout_s: float | None = None) -> bool:
        """Wait until the browser has drawn the first frame (the page's `viser_page.FIRST_FRAME_KEY`, asked as a
        localStorage item); False after `timeout_s` or when there is no browser behind this client (a test
        double). Each ask is a round trip the browser answers between its animation frames."""
        end = time.monotonic() + (self.FIRST_FRAME_TIMEOUT_S if timeout_s is None else timeout_s)
        while not self._closed:
            left = end - time.monotonic()
            if left <= 0:
                return False
            try:
                if self.client.local_storage.get_item(FIRST_FRAME_KEY, timeout=left):
                    return True
            except TimeoutError:
                return False
            except (RuntimeError, AttributeError):
                return False  # no browser behind this client: nothing to wait for
            time.sleep(self.FIRST_FRAME_POLL_S)
        return False

    def _browser_item(self, key: str) -> str | None:
        """An item of this browser's localStorage, waited for however long the page takes to answer (a busy page
        answered the name after the 3 s this waited, and a reload asked for the name again); None when there is
        none, the tab closed, or there is no browser behind this client (a test double)."""
        try:
            return self.client.local_storage.get_item(key, timeout=None)
        except (RuntimeError, TimeoutError, AttributeError):
            return None

    def _stored_place(self) -> dict | None:
        """Where this browser was in this session before the reload (camera, frame, selection), if still valid."""
        try:
            raw = self._browser_item(PLACE_KEY)
            p = json.loads(raw) if raw else None
        except ValueError:
            return None
        if not isinstance(p, dict) or p.get("session") != str(self.ws.flow.session_dir.resolve()):
            return None
        cam = p.get("camera")
        if cam not in self.ws.flow.cameras or not isinstance(p.get("frame"), int):
            return None
        frame = max(0, min(p["frame"], self.ws.flow.cameras[cam].n_frames - 1))
        sel = p.get("selected")
        o = self.ws.flow.live_object(sel) if isinstance(sel, int) else None
        mv = p.get("map_view")
        ok = isinstance(mv, list) and len(mv) == 3 and all(isinstance(x, (int, float)) and math.isfinite(x)
                                                           for x in mv)
        view = tuple(float(x) for x in mv) if ok and MAP_ZOOM_RANGE[0] <= mv[2] <= MAP_ZOOM_RANGE[1] else None
        return {"camera": cam, "frame": frame, "selected": sel if o is not None else None,
                "map_view": view}

    def remember_place(self) -> None:
        """Keep the tab's camera, frame and selection in the browser (localStorage) for a reload; sent only when
        they changed."""
        st = self.state
        value = json.dumps({"session": str(self.ws.flow.session_dir.resolve()), "camera": st.camera, "frame": st.frame,
                            "selected": st.selected,
                            "map_view": None if self.map_view is None else [round(x, 7) for x in self.map_view]})
        if value == getattr(self, "_place_sent", None) or self._closed:
            return
        self._place_sent = value
        try:
            self.client.local_storage.set_item(PLACE_KEY, value)
        except AttributeError:
            pass

    def map_viewed(self, lat: float, lon: float, zoom: float) -> None:
        """The side panel's map was moved there (`annotator.map_data`): kept with the place, for a reload."""
        self.map_view = (float(lat), float(lon), float(zoom))
        if self.started.is_set():
            self.remember_place()

    def ask_name(self) -> None:
        gui = self.client.gui
        with gui.add_modal("Who is annotating?") as modal:
            gui.add_markdown("Your name is stored with every click and change you make in this session "
                             "(remembered in this browser).")
            box = gui.add_text("Your name", self.state.analyst)
            ok = gui.add_button("Start annotating")
            why = gui.add_markdown("")

            @ok.on_click
            def _(event) -> None:
                name = box.value.strip()
                if not name:
                    why.content = "**✖ Type your name first**: it goes with every click you make."
                    return
                self.set_analyst(name)
                modal.close()

    def set_analyst(self, name: str, remember: bool = True) -> None:
        name = name.strip()[:80]
        self.state.analyst = name
        self.panel.set_analyst(name)
        if remember:
            try:
                self.client.local_storage.set_item(LOCAL_STORAGE_KEY, name)
            except AttributeError:
                pass
        self.panel.set_message(f"Welcome, {name}. Click the base of a sign or marker (where it meets the ground).",
                               "info")

    @property
    def closed(self) -> bool:
        """The tab is gone (`close` was called): its background work stops."""
        return self._closed

    def close(self) -> None:
        self.flush_text()  # typed text is saved, not lost
        self._closed = True
        self.clicks.stop()
        self.player.stop()
        self.pump.stop()

    def _enter(self) -> bool:
        """A callback may run (False once the tab is closed); one arriving before `start` has built the panel (a
        click on the frame in the first second) waits for it."""
        if not self.started.is_set():
            self.started.wait(self.FIRST_FRAME_TIMEOUT_S + 10.0)
        with self._idle:
            if self._closed:
                return False
            self._busy += 1
            return True

    def _leave(self) -> None:
        with self._idle:
            self._busy -= 1
            self._idle.notify_all()

    def wait_idle(self, timeout: float = 5.0) -> bool:
        """Wait until no callback of this tab is running, no click is queued and the frame pump is idle."""
        end = time.monotonic() + timeout
        if not self.clicks.wait_idle(timeout):
            return False
        with self._idle:
            while self._busy:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._idle.wait(left)
        return self.pump.wait_idle(max(end - time.monotonic(), 0.0), include_settle=False)

    # -- frames -------------------------------------------------------------------------------------------
    def _frame_bytes(self, camera: str, frame: int, full: bool) -> tuple[bytes, bool]:
        data = self.ws.frame_jpeg(camera, frame)
        if data is None:
            return jpeg.placeholder_jpeg(f"Frame {frame} of {camera}\ncannot be read"), False
        if not full:
            small = jpeg.reduced_jpeg(data)
            if small is None:  # undecodable after all
                return jpeg.placeholder_jpeg(f"Frame {frame} of {camera}\ncannot be decoded"), False
            return small, True
        return data, True

    def _render(self, frame: int, full: bool) -> None:
        if self._closed:
            return
        t0 = time.perf_counter()
        st = self.state
        with st.lock:
            cam = st.camera
            frame = max(0, min(int(frame), self.ws.flow.cameras[cam].n_frames - 1))
            st.frame = frame
        data, readable = self._frame_bytes(cam, frame, full)
        if readable and full and frame in self.ws.flow.cameras[cam].unreadable:
            readable = False
        st.frame_readable = readable
        self.view.show(data)
        self.redraw_overlays()
        info = self.ws.flow.frame_info(cam, frame)
        info["readable"] = readable
        self.panel.set_frame(info, self.ws.flow.cameras[cam].n_frames)
        if not readable:
            why = self.ws.frame_problem(cam, frame)
            self.panel.set_message(f"Frame {frame} cannot be read ({why}); the app works on, step to another "
                                   "frame.", "error")
        self.ws.stats.add("frame_full" if full else "frame_reduced", time.perf_counter() - t0)
        if full and self.started.is_set():
            self.remember_place()

    def _camera_moved(self) -> None:
        self.view.maybe_refit()
        scale = self.view.label_scale(self.state.label_scale)
        if abs(math.log(scale / self.state.label_scale)) > 0.2:  # zoomed: labels need more / less image room
            self.state.label_scale = scale
            self.redraw_overlays()

    def redraw_overlays(self) -> None:
        t0 = time.perf_counter()
        st = self.state
        layers = overlays.compute(self.ws.flow, st) if st.frame_readable and not st.overlays_hidden else []
        overlays.place_labels(layers, st.label_scale, (self.geom.width, self.geom.height))
        self.view.draw(layers)
        self.ws.stats.add("overlays", time.perf_counter() - t0)

    def goto(self, frame: int, full: bool = True, from_slider: bool = False) -> None:
        """Show `frame`: reduced size first when the slider is being dragged (the full frame follows when it
        stops), full size otherwise. A frame beyond either end shows the end, and says so."""
        self._navigated = True
        cam = self.state.camera
        n = self.ws.flow.cameras[cam].n_frames
        if not 0 <= frame < n:
            shown = max(0, min(frame, n - 1))
            self.panel.set_message(f"There is no frame {frame}: {cam} has frames 0-{n - 1}. Showing frame {shown}.",
                                   "refused")
            frame, full = shown, True
        self.pump.request(frame, full=full and not from_slider)

    def step(self, frames: int = 0, seconds: float = 0.0) -> None:
        st = self.state
        if seconds:
            target = self.ws.flow.step_frames(st.camera, st.frame, seconds)
        else:
            target = st.frame + frames
        target = max(0, min(target, self.ws.flow.cameras[st.camera].n_frames - 1))
        self._navigated = True
        self.pump.request(target, full=True)

    def step_button(self, label: str) -> None:
        {"−1 s": lambda: self.step(seconds=-1.0), "−1": lambda: self.step(-1), "+1": lambda: self.step(1),
         "+1 s": lambda: self.step(seconds=1.0)}.get(label, lambda: None)()

    def next_frame(self):
        self.step(1)

    def prev_frame(self):
        self.step(-1)

    def next_second(self):
        self.step(seconds=1.0)

    def prev_second(self):
        self.step(seconds=-1.0)

    def set_camera(self, name: str) -> None:
        if name not in self.ws.flow.cameras or name == self.state.camera:
            return
        was_playing = self.player.playing
        self.player.stop()
        st = self.state
        with st.lock:
            t = self.ws.flow.frame_t_us(st.camera, st.frame)
            st.camera = name
            st.frame = self.ws.flow.frame_at_time(name, t)
        model = self.ws.flow.rig.camera(name).model
        self.geom = FrameGeometry(model.width, model.height)
        self.view.set_geometry(self.geom)
        self.player = Player(self.ws.flow.cameras[name].t_us, self._play_frame, self._play_end)
        if self.panel.camera.value != name:
            self.panel.camera.value = name
        self.pump.request(st.frame, full=True)
        if was_playing:
            self.player.start(st.frame)

    def fit(self) -> None:
        self.view.fit()

    # -- playback -----------------------------------------------------------------------------------------
    def toggle_play(self) -> None:
        if self.player.playing:
            self.player.stop()
            self.state.playing = False
            self.panel.set_playing(False)
            self.pump.request(self.state.frame, full=True)
        else:
            self.state.playing = True
            self.panel.set_playing(True)
            self.player.start(self.state.frame)

    def _play_frame(self, i: int) -> None:
        self.pump.request(i, full=False)

    def _play_end(self) -> None:
        self.state.playing = False
        self.panel.set_playing(False)

    # -- writing -------------------------------------------------------------------------------------------
    def _write(self, fn, ok_kind: str = "ok"):
        """Run a writing action with the status line telling the truth; InputErrors become messages."""
        if not self._enter():
            return None
        try:
            return self._write_inner(fn, ok_kind)
        finally:
            self._leave()

    def _settled(self) -> None:
        """The status line after an action: all saved, or, while the store refuses writes, why not."""
        problem = self.ws.flow.write_problem
        if problem is not None:
            self.panel.set_status("error", str(problem))
        else:
            self.panel.set_status("saved")

    def _not_saved(self, exc: StoreError, what: str = "The last change") -> None:
        """The store refused the write (disk full, read-only): it reloaded, so show what is on disk and why."""
        self.panel.set_status("error", str(exc))
        self.panel.set_message(f"{what} was NOT saved: {exc}", "error")
        try:
            self.client.add_notification("NOT SAVED", str(exc), auto_close_seconds=6.0, color="red")
        except (AttributeError, TypeError):
            pass
        self.refresh()

    def _write_inner(self, fn, ok_kind: str):
        self.panel.set_status("saving")
        try:
            out = fn()
        except ReviewedUndo:  # the caller asks the analyst (`undo`)
            raise
        except InputError as exc:
            self._settled()
            self.panel.set_message(exc.problem if exc.problem else str(exc), "refused")
            return None
        except StoreError as exc:
            self._not_saved(exc)
            return None
        except Exception as exc:  # sqlite errors, disk full, ...: say so loudly
            self.panel.set_status("error", f"{type(exc).__name__}: {exc}")
            self.panel.set_message(f"The last change was NOT saved: {exc}", "error")
            raise
        self.panel.set_status("saved")
        if isinstance(out, str) and out:
            self.panel.set_message(out, ok_kind)
        return out

    def queue_pixel(self, u: float, v: float, t0: float | None = None) -> None:
        """A browser's click at DriveWorks pixel (u, v), from viser's event loop (must not block): queued behind the
        tab's earlier clicks, on the camera and frame the tab shows now (the analyst may step on meanwhile)."""
        with self.state.lock:
            where = (self.state.camera, self.state.frame)
        if not self.clicks.put(lambda: self.on_pixel(u, v, t0, where)) and not self._closed:
            threading.Thread(target=self._flooded, daemon=True).start()

    def _flooded(self) -> None:
        if self.panel is not None:
            self.panel.set_message(f"Not stored: {self.clicks.pending} clicks are still waiting to be saved; this "
                                   "one was dropped. Wait for them, then click again.", "refused")

    def on_pixel(self, u: float, v: float, t0: float | None = None, where: tuple[str, int] | None = None) -> None:
        """A click on the frame at DriveWorks pixel (u, v) (of `where`, the camera and frame it was made on; default
        the tab's current ones)."""
        if not self._enter():
            return
        try:
            self._on_pixel(u, v, t0, where)
        finally:
            self._leave()

    def on_probe(self, u: float, v: float) -> None:
        """Alt+click at DriveWorks pixel (u, v): its ground distance, from the workflow; nothing is stored."""
        if not self._enter():
            return
        try:
            st = self.state
            info = self.ws.flow.pixel_info(st.camera, st.frame, u, v)
            self.probe = dict(info.values)
            self.panel.set_message(f"Under the pointer {outcome_text(info)} (Alt+click: not stored).", "info")
        finally:
            self._leave()

    def _on_pixel(self, u: float, v: float, t0: float | None, where: tuple[str, int] | None = None) -> None:
        t0 = time.perf_counter() if t0 is None else t0
        if not self.state.analyst and not self.started.is_set():  # the page has not answered with the name yet
            self.panel.set_message("Not stored: this browser has not given the app your name yet (the page is "
                                   "busy); click again in a moment.", "refused")
            return
        if self._pending:
            self.flush_text()
        res = None

        def fn():
            nonlocal res
            res = self.ws.click(self.state, u, v, where)
            return None

        self.panel.set_status("saving")
        try:
            fn()
        except InputError as exc:
            self._settled()
            self.panel.set_message(exc.problem, "refused")
            return
        except StoreError as exc:
            self._not_saved(exc, "The click")
            return
        except Exception as exc:
            self.panel.set_status("error", f"{type(exc).__name__}: {exc}")
            self.panel.set_message(f"The click was NOT saved: {exc}", "error")
            raise
        if not res.ok:
            self._settled()
            self.panel.set_message(click_text(res), "refused")
            try:
                self.client.add_notification("Click not stored", click_text(res), auto_close_seconds=4.0,
                                             color="red")
            except (AttributeError, TypeError):
                pass
            self.ws.stats.add("click_refused", time.perf_counter() - t0)
            return
        if self.clicks.pending > 1:  # more of this tab's clicks wait: the last of them draws (and says) it all,
            self.ws.stats.add("click", time.perf_counter() - t0)  # so a burst costs one redraw, not one per click
            return
        with self.client.atomic():
            self.redraw_overlays()
            self.panel.set_status("saved")
            self.panel.set_message(click_text(res), "ok")
            self.panel.refresh_objects()
        self.state.seen_version = self.ws.flow.version
        self.ws.stats.add("click", time.perf_counter() - t0)
        self.remember_place()
        if self.side is not None:  # the Review tab (after the click is shown: not on its latency path)
            self.side.refresh()

    def edit(self, **fields) -> None:
        self.flush_text()
        out = self._write(lambda: self.ws.edit_object(self.state, **fields))
        if out is not None:
            self.refresh()

    TYPING_SETTLE_S = 0.8

    def edit_text(self, field: str, value: str) -> None:
        """Typing in a text field: saved once the analyst stops typing (one audit entry, not one per key)."""
        with self._lock:
            if self._pending and self._pending_target != self.state.selected:
                self._flush_locked()
            self._pending[field] = value
            self._pending_target = self.state.selected
            if self._pending_timer is not None:
                self._pending_timer.cancel()
            self._pending_timer = threading.Timer(self.TYPING_SETTLE_S, self.flush_text)
            self._pending_timer.daemon = True
            self._pending_timer.start()
        if self.state.selected is not None:
            self.panel.set_status("typing")

    def flush_text(self) -> None:
        with self._lock:
            self._flush_locked()

    def _flush_locked(self) -> None:
        if self._pending_timer is not None:
            self._pending_timer.cancel()
            self._pending_timer = None
        pending, target = self._pending, self._pending_target
        self._pending = {}
        if not pending:
            return
        out = self._write(lambda: self.ws.edit_object(self.state, target, **pending))
        if out is not None:
            self.refresh()

    def new_object(self) -> None:
        self.flush_text()
        self.state.selected = None
        self.state.selected_obs = None
        self.state.worklist_nvdb = None  # a new object of one's own, not the worklist's NVDB sign
        self.panel.set_message("The next click starts a new object (set its kind and sign code first if you like).")
        self.refresh()

    def select(self, object_id: int | None, jump: bool = False) -> None:
        self.flush_text()
        st = self.state
        if self.ws.flow.live_object(object_id) is None:
            object_id = None
        st.selected = object_id
        st.selected_obs = None
        self.refresh()
        if jump and object_id is not None:
            self.jump_best()
        else:
            self.redraw_overlays()

    def jump_best(self) -> None:
        if self.state.selected is None:
            self.panel.set_message("Select an object first.", "refused")
            return
        best = self.ws.flow.view().best_frame(self.state.selected)
        if best is None:
            self.panel.set_message(f"#{self.state.selected} has no usable observation yet.", "info")
            self.redraw_overlays()
            return
        cam, frame = best
        if cam != self.state.camera:
            self.set_camera(cam)
        self.pump.request(frame, full=True)
        self.panel.set_message(f"#{self.state.selected}: its most precise observation is frame {frame} of {cam}.")

    def choose_observation(self, obs_id: int | None) -> None:
        self.state.selected_obs = obs_id

    def delete_observation(self) -> None:
        self.flush_text()
        if self._write(lambda: self.ws.delete_observation(self.state)) is not None:
            self.refresh()

    def delete_object(self) -> None:
        self.flush_text()
        if self._write(lambda: self.ws.delete_object(self.state)) is not None:
            self.refresh()

    def undo(self, redo: bool = False, force: bool = False) -> None:
        """Ctrl+Z / Ctrl+Y. An undo that would change a confirmed or rejected object is not done: the tab says so
        and asks (`ask_reviewed_undo`); "Undo anyway" calls this again with `force=True`."""
        self.flush_text()
        try:
            out = self._write(lambda: self.ws.undo(self.state, redo=redo, force=force))
        except ReviewedUndo as exc:
            self._settled()
            self.ask_reviewed_undo(exc, redo)
            return
        if out is not None:
            self.refresh()

    def ask_reviewed_undo(self, exc: ReviewedUndo, redo: bool) -> None:
        what = "Redo" if redo else "Undo"
        objs = ", ".join(f"#{oid} ({status})" for oid, status in exc.objects) or "a reviewed object"
        self.panel.set_message(f"{what} not done: it would change reviewed work, {objs}. Choose in the dialog.",
                               "refused")
        gui = self.client.gui
        with gui.add_modal(f"{what} a reviewed change?") as modal:
            gui.add_markdown(md(f"{what} would change {objs}, which a reviewer already decided on. "
                                f"Doing it anyway is recorded in the audit log (review.overridden)."))
            anyway = gui.add_button(f"{what} anyway", color="red")
            keep = gui.add_button("Keep it as reviewed")

            @anyway.on_click
            def _(event) -> None:
                modal.close()
                self.undo(redo=redo, force=True)

            @keep.on_click
            def _(event) -> None:
                modal.close()
                self.panel.set_message(f"{what} cancelled: the reviewed work is kept.", "info")

    def redo(self) -> None:
        self.undo(redo=True)

    # -- proposals: where the workflow found the selected object's base in other frames ---------------
    def accept_all_proposals(self) -> None:
        """A: every proposal of the selected object becomes an observation (one action: one undo)."""
        self.flush_text()
        if self._write(lambda: self.ws.accept_all(self.state)) is not None:
            self.refresh()

    def accept_frame_proposals(self) -> None:
        """Enter: this frame's proposal of the selected object becomes an observation."""
        self.flush_text()
        if self._write(lambda: self.ws.accept_here(self.state)) is not None:
            self.refresh()

    def delete_key(self) -> None:
        """Del: reject this frame's proposal when there is one, else delete the chosen observation."""
        if len(self.ws.proposals_here(self.state)):
            if self._write(lambda: self.ws.reject_here(self.state), ok_kind="info") is not None:
                self.refresh()
        else:
            self.delete_observation()

    def set_auto_accept(self, on: bool) -> None:
        if self._write(lambda: self.ws.auto_accept_to(self.state, on)) is None:
            self.panel.set_auto_accept(self.ws.flow.auto_accept)  # refused (no name yet): the box shows the truth

    def toggle_overlays_hidden(self) -> None:
        """H: hide every overlay (to see the base under the markers), H again shows them (viser 1.1.1 tells the
        server of key presses only, not releases, so this is a toggle rather than hold-to-hide)."""
        st = self.state
        st.overlays_hidden = not st.overlays_hidden
        self.redraw_overlays()
        self.panel.set_message("Overlays hidden: press H to show them again." if st.overlays_hidden
                               else "Overlays shown (H hides them).", "info")

    def set_overlay(self, key: str, on: bool) -> None:
        self.state.overlays[key] = bool(on)
        self.redraw_overlays()

    def apply_settings(self, mode: str, latency_ms: float, latency_source: str = "analyst") -> None:
        if not self.state.analyst:
            self.panel.set_message("Enter your name first.", "refused")
            return
        if self._write(lambda: self.ws.apply_settings(self.state, mode, latency_ms, latency_source)) is not None:
            self.refresh()

    def _tell_no_proposals(self) -> None:
        """Once per proposals run of the selected object that found nothing: say so under the message line, and why
        (the click's message said nothing of proposals, and only A later said there were none to accept); the
        click's own "Saved" line stays above it."""
        sel = self.state.selected
        run = self.ws.flow.proposal_outcome(sel)
        if run is None or run["proposed"] or self._told_run.get(sel) == run["run"] \
                or run["run"] <= self._runs_before or run.get("analyst") != self.state.analyst:
            return
        self._told_run[sel] = run["run"]
        text = self.ws.no_proposals_text(sel)
        if text:
            self.panel.add_notice(text)

    # -- refresh ------------------------------------------------------------------------------------------
    def refresh(self) -> None:
        """Lists, fields, status and overlays from the shared state (after anyone's change)."""
        if self._closed or self.panel is None:
            return
        with self.client.atomic():
            self.state.seen_version = self.ws.flow.version
            self.panel.refresh_objects()
            self.panel.set_modes(self.ws.flow.mode, self.ws.flow.latency_ms)
            self._settled()
            self.redraw_overlays()
            self._tell_no_proposals()
            if self.side is not None:
                self.side.refresh()
        if self.started.is_set():
            self.remember_place()
