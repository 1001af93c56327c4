"""The control panel of one client: every GUI control, wired to `annotator.client.ClientSession`.

All text from people or files is escaped with `annotator.text.md` before it reaches markdown. Callbacks ignore
events without a client: viser fires `on_update` with `client=None` when the server itself sets a value.
"""

from __future__ import annotations

import html
import re

import numpy as np

from annotator import overlays as ov
from annotator.calibration_panel import status_word
from annotator.events import add_key_commands
from annotator.events import from_client as _from_client
from annotator.state import OVERLAYS
from annotator.text import (
    NO_CODE,
    OTHER_CODE,
    code_from_option,
    code_options,
    fmt_m,
    kind_from_label,
    kind_label,
    md,
    option_for_code,
    plain,
    where_text,
)
from geoloc.vocab import KINDS, MODES, STATUS_LABELS

NEW_OBJECT = "(new object: the next click starts one)"
NO_OBS = "(no observation)"
MAX_LIST = 30
MAX_OBS_OPTIONS = 100  # the selected object's observations listed for deletion: the newest (all cost every click)
# two rows of two: the four in one group needed 184 px where the 1280 px window leaves 143, and "+1 s" wrapped
STEP_BUTTONS = ("−1", "+1")
STEP_SECONDS_BUTTONS = ("−1 s", "+1 s")
# A is ours; viser's keyboard camera (W/A/S/D/Q/E, the arrows) never sees those keys (`annotator.viser_page`).
KEYS = [  # (label, hotkey, modifier, description, method)
    ("Next frame", "L", None, "L", "next_frame"),
    ("Previous frame", "J", None, "J", "prev_frame"),
    ("Forward 1 s", "L", "shift", "Shift + L", "next_second"),
    ("Back 1 s", "J", "shift", "Shift + J", "prev_second"),
    ("Play / pause", "K", None, "K or Space", "toggle_play"),
    ("Play / pause (space)", "space", None, "", "toggle_play"),
    ("New object", "N", None, "N", "new_object"),
    ("Delete observation (or reject this frame's proposal)", "delete", None, "Delete", "delete_key"),
    ("Accept all proposals", "A", None, "A", "accept_all_proposals"),
    ("Accept this frame's proposal", "enter", None, "Enter", "accept_frame_proposals"),
    ("Undo my last change", "Z", "cmd/ctrl", "Ctrl/Cmd + Z", "undo"),
    ("Redo", "Y", "cmd/ctrl", "Ctrl/Cmd + Y", "redo"),
    ("Fit frame to view", "F", None, "F", "fit"),
    ("Hide / show overlays", "H", None, "H", "toggle_overlays_hidden"),
]


def _html_table(head: list[str], rows: list[list[str]], numeric: set[str]) -> str:
    """A compact HTML table (escaped cells, figures right-aligned, every cell padded)."""
    def cell(tag, text, col):
        align = "right" if col in numeric else "left"
        return (f'<{tag} style="padding:1px 5px;text-align:{align};white-space:nowrap">'
                f"{html.escape(text)}</{tag}>")

    out = ['<table class="geoloc-objects" style="border-collapse:collapse;font-size:0.92em">',
           "<tr>" + "".join(cell("th", h, h) for h in head) + "</tr>"]
    out += ["<tr>" + "".join(cell("td", c, h) for c, h in zip(r, head, strict=True)) + "</tr>" for r in rows]
    return "".join(out) + "</table>"


def cameras_line(with_frames: int, in_rig: int) -> str:
    """"1 of the rig's 8 cameras has frames here" (the Navigate box's one line about the others)."""
    return f"{with_frames} of the rig's {in_rig} cameras {'has' if with_frames == 1 else 'have'} frames here"


def _id_from_option(text: str) -> int | None:
    m = re.match(r"#(\d+)\b", text or "")
    return int(m.group(1)) if m else None


class Panel:
    def __init__(self, cs):
        self.cs = cs
        gui = cs.client.gui
        ws = cs.ws
        self.gui = gui
        lay = cs.layout  # annotator.layout: sized from the window
        gui.configure_theme(control_width="medium" if lay.narrow else "large", show_logo=False,
                            show_share_button=False)
        try:
            gui.main_panel.dock_right()
            gui.main_panel.set_width(lay.controls_px)
        except AttributeError:  # older viser: the panel floats
            pass
        gui.set_panel_label("geoloc annotator")

        self.status = gui.add_markdown("**Starting…**")
        self.latency_warning = gui.add_markdown("")  # while the GNSS latency is unset or this drive cannot tell it
        self.who = gui.add_markdown("Analyst: *(not set)*")
        self.msg = gui.add_markdown(md(f"Recording: {ws.flow.recording.name}"))
        self._msg_line = ""  # the message line without the notice under it (`add_notice`)
        self._msg_text = ""  # what the message line says, unformatted (`replace_message`)

        with gui.add_folder("Navigate"):
            cams = list(ws.flow.cameras)
            missing = [n for n in ws.flow.rig.cameras if n not in ws.flow.cameras]
            # said once, in one short line; the names only in the dropdown's hint (they filled four lines)
            self.camera = gui.add_dropdown("Camera", cams, initial_value=cs.state.camera,
                                           hint=f"No frames in this recording for {', '.join(missing)}" if missing
                                           else None)
            if missing:
                gui.add_markdown(f"*{md(cameras_line(len(cams), len(ws.flow.rig.cameras)))}*")
            n = ws.flow.cameras[cs.state.camera].n_frames
            self.slider = gui.add_slider("Frame", 0, max(n - 1, 1), 1, 0)
            self.steps = gui.add_button_group("Step", STEP_BUTTONS)
            self.steps_s = gui.add_button_group("Step 1 s", STEP_SECONDS_BUTTONS)
            self.play = gui.add_button("Play", icon=None)
            self.frame_info = gui.add_markdown("")
            self.fit = gui.add_button("Fit frame to view")

        with gui.add_folder("Selected object"):
            self.select = gui.add_dropdown("Selected", [NEW_OBJECT], initial_value=NEW_OBJECT)
            self.editing = gui.add_markdown("")
            self.kind = gui.add_dropdown("Kind", [kind_label(k) for k in KINDS], initial_value=kind_label("sign"))
            self.code = gui.add_dropdown("Sign code", code_options(), initial_value=NO_CODE)
            self.code_text = gui.add_text("Code (free text)", "")
            self.note = gui.add_text("Note", "")
            self.new = gui.add_button("New object (N)")
            self.jump = gui.add_button("Jump to best frame")
            self.proposals = gui.add_markdown("")  # "12 proposed in frames 31-58 (accept all: A ...)"
            self.accept_all = gui.add_button("Accept all proposals (A)")
            self.auto_accept = gui.add_checkbox("Accept proposals automatically", bool(ws.flow.auto_accept))
            self.del_object = gui.add_button("Delete object", color="red")

        with gui.add_folder("Observations and undo"):
            self.obs = gui.add_dropdown("Observation", [NO_OBS], initial_value=NO_OBS)
            self.del_obs = gui.add_button("Delete observation (Del)")
            self.undo_redo = gui.add_button_group("My changes", ("Undo (Ctrl+Z)", "Redo (Ctrl+Y)"))

        with gui.add_folder("All objects"):
            self.table = gui.add_markdown("")

        with gui.add_folder("Overlays", expand_by_default=False):
            self.toggles = {}
            for key, label in OVERLAYS.items():
                self.toggles[key] = gui.add_checkbox(label, cs.state.overlays[key])
            gui.add_markdown(ov.legend_markdown())

        with gui.add_folder("Settings", expand_by_default=False):
            self.mode = gui.add_dropdown("Mode", list(MODES), initial_value=ws.flow.mode)
            self.latency = gui.add_number("GNSS latency (ms)", float(ws.flow.latency_ms), step=1.0)
            self._modes_shown = (ws.flow.mode, float(ws.flow.latency_ms))
            self.latency_from = gui.add_markdown("")
            self.apply = gui.add_button("Apply and recompute estimates")
            gui.add_markdown("Changing these recomputes every estimate from the stored pixels (the pixels are "
                             "never changed). Shared by all analysts of this session.")

        with gui.add_folder("Keyboard", expand_by_default=False):
            gui.add_markdown("\n".join(f"- **{md(k[3])}**: {md(k[0])}" for k in KEYS if k[3])
                             + "\n- **Shift + click**: centre and zoom in 2x · **wheel**: zoom · **right-drag**: pan"
                             + "\n- **Ctrl/Cmd + K**: all commands")
            self.change_name = gui.add_button("Change analyst name")

        problems = ws.flow.recording.problems + ws.flow.messages
        if problems:
            with gui.add_folder("Recording problems", expand_by_default=False):
                gui.add_markdown("\n".join(f"- {md(p, 300)}" for p in problems[:30]))

        self._wire()
        self._commands()

    # -- wiring -------------------------------------------------------------------------------------------
    def _wire(self) -> None:
        cs = self.cs

        def from_client(fn):
            return _from_client(fn, pass_event=True)

        self.camera.on_update(from_client(lambda e: cs.set_camera(self.camera.value)))
        self.slider.on_update(from_client(lambda e: cs.goto(int(self.slider.value), full=False, from_slider=True)))
        self.steps.on_click(from_client(lambda e: cs.step_button(self.steps.value)))
        self.steps_s.on_click(from_client(lambda e: cs.step_button(self.steps_s.value)))
        self.play.on_click(from_client(lambda e: cs.toggle_play()))
        self.fit.on_click(from_client(lambda e: cs.fit()))
        self.select.on_update(from_client(lambda e: cs.select(_id_from_option(self.select.value), jump=True)))
        self.kind.on_update(from_client(lambda e: cs.edit(kind=kind_from_label(self.kind.value))))
        self.code.on_update(from_client(self._code_chosen))
        self.code_text.on_update(from_client(lambda e: cs.edit_text("sign_code", self.code_text.value.strip())))
        self.note.on_update(from_client(lambda e: cs.edit_text("note", self.note.value)))
        self.new.on_click(from_client(lambda e: cs.new_object()))
        self.jump.on_click(from_client(lambda e: cs.jump_best()))
        self.accept_all.on_click(from_client(lambda e: cs.accept_all_proposals()))
        self.auto_accept.on_update(from_client(lambda e: cs.set_auto_accept(self.auto_accept.value)))
        self.del_object.on_click(from_client(lambda e: cs.delete_object()))
        self.obs.on_update(from_client(lambda e: cs.choose_observation(_id_from_option(self.obs.value))))
        self.del_obs.on_click(from_client(lambda e: cs.delete_observation()))
        self.undo_redo.on_click(from_client(lambda e: cs.undo(redo=self.undo_redo.value.startswith("Redo"))))
        for key, box in self.toggles.items():
            box.on_update(from_client(lambda e, key=key, box=box: cs.set_overlay(key, box.value)))
        self.apply.on_click(from_client(lambda e: cs.apply_settings(self.mode.value, self.latency.value)))
        self.change_name.on_click(from_client(lambda e: cs.ask_name()))

    def _code_chosen(self, event) -> None:
        code = code_from_option(self.code.value)
        if code is None:  # "other": the free-text field holds the code
            return
        self.code_text.value = code
        self.cs.edit(sign_code=code)

    def _commands(self) -> None:
        self.commands = add_key_commands(self.gui, KEYS, self.cs)

    # -- updates ------------------------------------------------------------------------------------------
    def set_status(self, state: str, detail: str = "") -> None:
        if state == "saving":
            text = "**… Saving**"
        elif state == "typing":
            text = "**✎ Not saved yet**: your typing is saved when you stop (under a second)"
        elif state == "error":
            text = f"**✖ NOT SAVED**: {md(detail, 300)}"
        else:
            c = self.cs.ws.flow.counts()
            when = self.cs.ws.flow.last_saved[11:19] or "—"
            cal = status_word(self.cs.ws.flow)
            text = (f"**✔ All changes saved** (last {when} UTC) · {c['objects']} objects, "
                    f"{c['observations']} observations" + (f" · {cal}" if cal else ""))
        self.status.content = text

    def set_message(self, text: str, kind: str = "info") -> None:
        icon = {"ok": "✔", "refused": "✖", "error": "✖"}.get(kind, "•")
        self._msg_text = text
        self._msg_line = f"**{icon}** {md(text, 400)}"
        self.msg.content = self._msg_line

    def replace_message(self, was: str, text: str, kind: str = "info") -> None:
        """Say `text` if the message line still says `was` (a message about a later action stays)."""
        if self._msg_text == was:
            self.set_message(text, kind)

    def add_notice(self, text: str) -> None:
        """A second line under the message (a background result about the last action, e.g. no proposals found):
        the message it follows, often the click's "Saved", stays readable; a later notice replaces this one."""
        line = self._msg_line
        self.msg.content = f"{line}\n\n**•** {md(text, 400)}" if line else f"**•** {md(text, 400)}"

    def set_analyst(self, name: str, reading: bool = False) -> None:
        """The analyst line; `reading`: the name this browser remembers is being read (a busy page answers late)."""
        if reading:
            self.who.content = "Analyst: *(reading the name this browser remembers…)*"
        else:
            self.who.content = f"Analyst: **{md(name, 80)}**" if name else "Analyst: *(not set: clicks are refused)*"

    def set_frame(self, info: dict, n_frames: int) -> None:
        if self.slider.max != max(n_frames - 1, 1):
            self.slider.max = max(n_frames - 1, 1)
        if int(self.slider.value) != info["frame"]:
            self.slider.value = info["frame"]
        kmh = info["speed_mps"] * 3.6
        speed = f"{kmh:.1f} km/h" if np.isfinite(kmh) else "no GNSS"
        bad = "" if info["readable"] else " · ✖ **unreadable frame**"
        self.frame_info.content = (f"Frame **{info['frame']}** / {n_frames - 1} · t = **{info['t_rel_s']:.3f} s** "
                                   f"({info['t_us']} µs) · speed **{speed}**{bad}")

    def set_playing(self, playing: bool) -> None:
        self.play.label = "Pause" if playing else "Play"

    def refresh_objects(self) -> None:
        """Object list, selection dropdown, the selected object's fields and its observations."""
        cs = self.cs
        ws = cs.ws
        side = cs.side  # the Review tab's filter (annotator.review_panel): it may ask for NVDB offsets
        filtered = side is not None and side.review.filter.active
        rows = ws.flow.object_rows(nvdb_offsets=filtered)  # the list shows no offset: no NVDB match per click
        sel = cs.state.selected
        opts = [NEW_OBJECT] + [f"#{r['id']} {r['kind']} {plain(r['code'], 12)}".rstrip() for r in rows]
        if list(self.select.options) != opts:
            self.select.options = opts
        want = next((o for o in opts if _id_from_option(o) == sel), NEW_OBJECT)
        if self.select.value != want:
            self.select.value = want
        has_truth = ws.flow.truth is not None
        # an HTML table with padded, right-aligned figures: a markdown table ran narrow columns together
        # ("0.230.09") in a 1280 px window
        head = ["", "#", "kind", "code", "obs", "σ m"] + (["err m"] if has_truth else []) + ["review", "by"]
        numeric = {"#", "obs", "σ m", "err m"}
        lines = [f"**{len(rows)} objects** (newest first" + ("; err = distance to CPOS truth" if has_truth else "")
                 + ")", ""]
        if filtered:
            every = len(rows)
            rows = side.filter_rows(rows)
            lines[0] = (f"**{len(rows)} of {every} objects** (filter: {md(side.review.filter.describe(), 200)}; "
                        "change it in Review → Filter)")
        body = []
        for r in rows[:MAX_LIST]:
            cells = ["▶" if r["id"] == sel else "", str(r["id"]), kind_label(r["kind"]), plain(r["code"], 20),
                     str(r["n_obs"]), fmt_m(r["sigma_m"])] + ([fmt_m(r["error_m"])] if has_truth else []) + [
                STATUS_LABELS.get(r["review"], plain(r["review"], 20)), plain(r["by"], 12)]
            body.append(cells)
        lines.append(_html_table(head, body, numeric))
        if len(rows) > MAX_LIST:
            lines.append(f"\n… and {len(rows) - MAX_LIST} more (pick them in *Selected*).")
        if not rows:
            lines = ["No objects yet: click the base of a sign or marker in the frame."] if not lines[0].startswith(
                "**0 of") else [lines[0]]
        self.table.content = "\n".join(lines)
        self._refresh_selected()

    def _refresh_selected(self) -> None:
        cs = self.cs
        ws = cs.ws
        sel = cs.state.selected
        view = ws.flow.view()
        obj = view.object(sel)
        if obj is None:
            kind, code, note = cs.state.new_kind, cs.state.new_code, cs.state.new_note
            last = cs.state.last_code
            self.editing.content = ("*Nothing selected: the next click starts a **new object** with these values.*"
                                    + (f" The last new object had sign code **{md(last, 20)}**: pick it again in "
                                       "*Sign code* to reuse it." if last and not code else ""))
            obs_opts = [NO_OBS]
        else:
            kind, code, note = obj.kind, obj.sign_code, obj.note
            f = view.fused.get(obj.id)
            fused = (f"fused ±{fmt_m(f.sigma_m)} m from {f.n_obs} obs"
                     + (f", {where_text(f)}" if where_text(f) else "")
                     + (f", {fmt_m(f.error_m)} m from truth {md(f.truth_id)}" if np.isfinite(f.error_m) else "")
                     ) if f else "no usable observation"
            where = (f"  \nPosition: lat **{f.lat:.7f}**, lon **{f.lon:.7f}** · UTM33 E **{f.e_utm33:.2f}** "
                     f"N **{f.n_utm33:.2f}**") if f else ""
            self.editing.content = (f"Editing **#{obj.id}** ({fused}); created by {md(obj.created_by)}. "
                                    f"Note: {md(obj.note) or '—'}{where}")
            obs = view.latest_observations(obj.id, MAX_OBS_OPTIONS)  # not all: a click costs the same
            obs_opts = [f"#{o['id']} {o['camera'][:3]} frame {o['frame']}: {fmt_m(o['range_m'], 1)} m "
                        f"±{fmt_m(o['sigma_m'])} ({plain(o['analyst'], 16)})" for o in obs] or [NO_OBS]
        if self.kind.value != kind_label(kind):
            self.kind.value = kind_label(kind)
        opt = option_for_code(code)
        if self.code.value != opt:
            self.code.value = opt
        if self.code_text.value != code:
            self.code_text.value = code
        if self.note.value != note:
            self.note.value = note
        self._refresh_proposals()
        if list(self.obs.options) != obs_opts:
            self.obs.options = obs_opts
        want = next((o for o in obs_opts if _id_from_option(o) == cs.state.selected_obs), obs_opts[0])
        if self.obs.value != want:
            self.obs.value = want

    def set_auto_accept(self, on: bool) -> None:
        if self.auto_accept.value != bool(on):
            self.auto_accept.value = bool(on)

    def _refresh_proposals(self) -> None:
        """The selected object's proposals: how many, in which frames, and the keys (the rings are in the frame)."""
        cs = self.cs
        line = cs.ws.proposals_line(cs.state) if cs.state.selected is not None else ""
        text = (f"**{md(line)}** (accept all: **A**; in a frame with a ring: accept it **Enter**, reject it "
                "**Del**)") if line else ""
        if not line and cs.state.selected is not None:  # the run found nothing: say so, and why
            none = cs.ws.no_proposals_text(cs.state.selected)
            text = f"**{md(none.split(':', 1)[0])}**:{md(none.split(':', 1)[1], 600)}" if none else ""
        if self.proposals.content != text:
            self.proposals.content = text
        self.set_auto_accept(cs.ws.flow.auto_accept)

    def set_modes(self, mode: str, latency: float) -> None:
        """Show the session's mode and latency. The inputs are set only when the session's values change (someone
        applied settings), not on every refresh: an analyst half-way through typing a latency would otherwise see
        it reset by another tab's click, and Apply would then apply the old value."""
        shown = (mode, float(latency))
        if shown != self._modes_shown:
            self._modes_shown = shown
            if self.mode.value != mode:
                self.mode.value = mode
            if float(self.latency.value) != float(latency):
                self.latency.value = float(latency)
        status = self.cs.ws.flow.latency_status()
        warning, source = latency_texts(status)
        if self.latency_warning.content != warning:
            self.latency_warning.content = warning
        if self.latency_from.content != source:
            self.latency_from.content = source


LATENCY_FROM = {"recording": "declared by the recording (recording.json)", "estimated": "estimated from the clicks",
                "calibration": "from the calibration", "analyst": "typed in here",
                "unset": "**not set** (0 ms assumed)"}


def latency_texts(status) -> tuple[str, str]:
    """(the warning under the status line, "" when the latency is trusted; the Settings line saying where it
    comes from) for a `geoloc.latency.LatencyStatus`."""
    source = f"*Latency {status.latency_ms:g} ms: {LATENCY_FROM.get(status.source, status.source)}.*"
    if not status.doubtful:
        return "", source
    why = ("not set: 0 ms is assumed" if status.unset else f"{status.latency_ms:g} ms, {LATENCY_FROM[status.source]}")
    cannot = " This drive cannot tell it from the clicks (no acceleration or turns while signs are in view)." \
        if status.observable is False else ""
    if status.told_by == "calibration" and status.observable is False:
        cannot = (" The calibration could not tell it from this drive: it is its assumption, not a measurement "
                  "(control points, or speed changes and turns while objects are in view, make it observable).")
    cost = ""
    if status.speed_mps > 0:
        cost = (f" Each 100 ms of latency error moves every estimate {status.shift_m(100.0):.1f} m along the drive "
                f"(its median speed, {status.speed_mps * 3.6:.0f} km/h), all clicks alike: more clicks do not "
                "reduce it" + (" (the fused ± counts ±100 ms of it)." if status.unset else "."))
    fix = " Set it under *Settings* from the car's calibration" + ("." if status.observable is False
                                                                     else ", or estimate it under *Analysis*.")
    return f"**⚠ GNSS latency {why}.**{cost}{cannot}{fix}", source


__all__ = ["Panel", "NEW_OBJECT", "NO_OBS", "OTHER_CODE", "KEYS"]
