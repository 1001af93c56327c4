"""The Review tab of one browser tab: the selected object's review status and comments, reviewer mode, and the
filters of the object list.

Thin: the rules (which action is allowed, what reviewer mode shows next, what a filter keeps) are in
`geoloc.review`; every write goes through `Workspace.review` / `Workspace.comment` into `geoloc.session`
(one transaction each, in the audit log) via `ClientSession._write`, so the status line tells the truth. Every
text from people (comments, reasons, names, sign codes) is escaped with `annotator.text.md`.

Reviewer mode: "Next object needing review" (V) selects the next object of `geoloc.review.next_for_review`, jumps
to its best frame with every overlay switched on and zooms this analyst's map to it (`MapServer.set_focus`).
Confirm (C), reject (X, with the reason typed in *Reason*) and send back (B, with a *Comment* saying what to fix)
then move on to the next one by themselves.
"""

from __future__ import annotations

import re

import numpy as np

from annotator.events import add_key_commands, from_client
from annotator.state import OVERLAYS
from annotator.text import fmt_m, md, plain, where_text
from geoloc.errors import InputError
from geoloc.review import (
    ACTION_LABELS,
    NO_CODE,
    STATUS_LABELS,
    STATUSES,
    ObjectFilter,
    ReviewItem,
    actions_from,
    next_for_review,
    queue_position,
    review_items,
    status_counts,
)

# (label, hotkey, modifier, shown key, method)
REVIEW_KEYS = [
    ("Next object needing review", "V", None, "V", "next"),
    ("Confirm the object", "C", None, "C", "confirm"),
    ("Reject the object (reason in Reason)", "X", None, "X", "reject"),
    ("Send the object back (what to fix in Comment)", "B", None, "B", "send_back"),
    ("Send the object for review", "U", None, "U", "submit"),
]
ANY = "(any)"
STATUS_FILTERS = {ANY: (), "draft": ("draft",), "needs review": ("needs_review",), "confirmed": ("confirmed",),
                  "rejected": ("rejected",), "needs review or draft": ("needs_review", "draft"),
                  "not rejected": ("draft", "needs_review", "confirmed")}
KIND_FILTERS = {ANY: (), "sign": ("sign",), "marker": ("marker",)}
ERROR_STEPS = [ANY, "0.1 m", "0.2 m", "0.3 m", "0.5 m", "1 m", "2 m", "5 m"]
OFFSET_STEPS = [ANY, "0.5 m", "1 m", "2 m", "3 m", "5 m", "10 m"]
NO_PICK = "(pick one of the listed objects)"
MAX_LIST = 25
FOCUS_ZOOM = 19.0  # about 60 m across the panel's map: the object, its truth, its NVDB sign and the vehicle
STATUS_ICON = {"draft": "○", "needs_review": "◐", "confirmed": "✔", "rejected": "✖"}


def _metres(option: str) -> float | None:
    m = re.match(r"^([\d.]+) m$", option or "")
    return float(m.group(1)) if m else None


def _id_from_option(text: str) -> int | None:
    m = re.match(r"#(\d+)\b", text or "")
    return int(m.group(1)) if m else None


def nothing_left(items, include_drafts: bool) -> str:
    """What the reviewer is told when the queue is empty: true about the drafts that remain (a draft sent back is
    with its annotator, not in the queue; drafts may be left out of the queue)."""
    drafts = [i for i in items if i.status == "draft"]
    if not drafts:
        return "Nothing left to review: every object is confirmed or rejected."
    returned = sum(1 for i in drafts if i.returned)
    parts = []
    if returned:
        parts.append(f"{returned} sent back to its annotator" if returned == 1
                     else f"{returned} sent back to their annotators")
    rest = len(drafts) - returned
    if rest:
        parts.append(f"{rest} not in the queue" + (" (drafts not included)" if not include_drafts else
                                                    " (no usable observation)"))
    return (f"Nothing left to review now; {len(drafts)} draft{'s' if len(drafts) != 1 else ''} remain"
            f"{'s' if len(drafts) == 1 else ''}: " + ", ".join(parts) + ".")


class ReviewPanel:
    """Built inside the caller's current GUI container (a tab of the side panel)."""

    def __init__(self, cs, map_data=None, map_server=None):
        self.cs = cs
        self.ws = cs.ws
        self.map_data = map_data
        self.map_server = map_server
        self.reviewing = False
        self.filter = ObjectFilter()
        gui = cs.client.gui
        self.gui = gui
        self.queue_md = gui.add_markdown("")
        self.mode = gui.add_button("Start reviewer mode (V)", hint="The next object needing review, in its best "
                                   "frame with every overlay")
        self.stop = gui.add_button("Stop reviewer mode", visible=False, color="gray")
        self.drafts = gui.add_checkbox("Queue includes drafts", True,
                                       hint="Reviewer mode walks objects sent for review first, then drafts")
        self.object_md = gui.add_markdown("")
        self.reason = gui.add_text("Reason", "", hint="Why it is rejected (needed to reject)")
        self.comment = gui.add_text("Comment", "", multiline=True,
                                    hint="What to fix when sending back; any remark otherwise")
        self.decide = gui.add_button_group("Decide", ("Confirm (C)", "Reject (X)", "Send back (B)"))
        self.other = gui.add_button_group("Also", ("For review (U)", "Reopen", "Add comment"))
        self.thread_md = gui.add_markdown("")
        with gui.add_folder("Filter the object list", expand_by_default=False):
            self.f_status = gui.add_dropdown("Status is", list(STATUS_FILTERS), initial_value=ANY)
            self.f_kind = gui.add_dropdown("Kind is", list(KIND_FILTERS), initial_value=ANY)
            self.f_code = gui.add_text("Code is", "", hint=f"e.g. 362 (also matches 362.50); {NO_CODE} = none")
            self.f_error = gui.add_dropdown("Error above", ERROR_STEPS, initial_value=ANY)
            self.f_offset = gui.add_dropdown("NVDB offset above", OFFSET_STEPS, initial_value=ANY)
            self.f_disagree = gui.add_checkbox("Only ground/3D disagreement", False,
                                               hint="objects whose base is probably off the road plane")
            self.filter_md = gui.add_markdown("")
            self.goto = gui.add_dropdown("Go to object", [NO_PICK], initial_value=NO_PICK)
        gui.add_markdown("Keys: " + " · ".join(f"**{k[3]}** {md(k[0].lower())}" for k in REVIEW_KEYS)
                         + ". Keys do nothing while you type in a field: click outside it first.")
        self._wire()
        self._commands()

    # -- wiring ---------------------------------------------------------------------------------------------
    def _wire(self) -> None:

        self.mode.on_click(from_client(self.start_reviewing))
        self.stop.on_click(from_client(self.stop_reviewing))
        self.drafts.on_update(from_client(self.refresh))
        self.decide.on_click(from_client(lambda: self.act({"Confirm (C)": "confirm", "Reject (X)": "reject",
                                                           "Send back (B)": "send_back"}[self.decide.value])))
        self.other.on_click(from_client(lambda: self._other(self.other.value)))
        for h in (self.f_status, self.f_kind, self.f_code, self.f_error, self.f_offset, self.f_disagree):
            h.on_update(from_client(self.filter_changed))
        self.goto.on_update(from_client(self._goto))

    def _commands(self) -> None:
        self.commands = add_key_commands(self.gui, REVIEW_KEYS, self)

    def _other(self, value: str) -> None:
        if value.startswith("For review"):
            self.submit()
        elif value == "Reopen":
            self.act("reopen")
        else:
            self.add_comment()

    # -- actions ----------------------------------------------------------------------------------------------
    def confirm(self) -> None:
        self.act("confirm")

    def reject(self) -> None:
        self.act("reject")

    def send_back(self) -> None:
        self.act("send_back")

    def submit(self) -> None:
        self.act("submit")

    def act(self, action: str) -> None:
        cs = self.cs
        oid = cs.state.selected
        if oid is None:
            cs.panel.set_message("Select an object first (or start reviewer mode: V).", "refused")
            return
        reason, comment = self.reason.value, self.comment.value
        out = cs._write(lambda: self.ws.review(cs.state, oid, action, reason=reason, comment=comment))
        if out is None:
            return
        self.reason.value = ""
        self.comment.value = ""
        if self.reviewing and action in ("confirm", "reject", "send_back"):
            self.next(after=oid, said=out)
        else:
            cs.refresh()

    def add_comment(self) -> None:
        cs = self.cs
        oid = cs.state.selected
        if oid is None:
            cs.panel.set_message("Select an object first.", "refused")
            return
        text = self.comment.value
        if cs._write(lambda: self.ws.comment(cs.state, oid, text)) is not None:
            self.comment.value = ""
            cs.refresh()

    # -- reviewer mode ----------------------------------------------------------------------------------------
    def items(self) -> list[ReviewItem]:
        return review_items(self.ws.flow.view())

    def start_reviewing(self) -> None:
        self.reviewing = True
        self.mode.visible = False
        self.stop.visible = True
        self.next(after=self.cs.state.selected)

    def stop_reviewing(self) -> None:
        self.reviewing = False
        self.mode.visible = True
        self.stop.visible = False
        self.cs.panel.set_message("Reviewer mode off.")
        self.refresh()

    def next(self, after=None, said: str = "") -> None:
        """Show the next object needing review (V): best frame, every overlay, the map zoomed to it."""
        cs = self.cs
        if not self.reviewing:
            self.reviewing = True
            self.mode.visible = False
            self.stop.visible = True
        items = self.items()
        if after is None:
            after = cs.state.selected
        oid = next_for_review(items, after, include_drafts=bool(self.drafts.value))
        if oid is None:
            cs.panel.set_message((said + " " if said else "") + nothing_left(items, bool(self.drafts.value)), "ok")
            cs.refresh()
            return
        self.show(oid, items, said)

    def show(self, oid: int, items=None, said: str = "") -> None:
        cs = self.cs
        st = cs.state
        changed = False
        for key in OVERLAYS:  # "all overlays": the reviewer sees truth, NVDB, ellipse and rings at once
            if not st.overlays.get(key):
                st.overlays[key] = True
                changed = True
                box = getattr(cs.panel, "toggles", {}).get(key)
                if box is not None and not box.value:
                    box.value = True
        self.focus_map(oid)
        cs.select(oid, jump=True)
        if changed:
            cs.redraw_overlays()
        pos, n = queue_position(items if items is not None else self.items(), oid, bool(self.drafts.value))
        o = self.ws.flow.live_object(oid)
        what = STATUS_LABELS.get(o.review_status, "") if o else ""
        cs.panel.set_message((said + " " if said else "") + f"Reviewing #{oid} ({what}; {pos} of {n} waiting): "
                             "C confirm · X reject · B send back · V skip.", "info")

    def focus_map(self, oid: int) -> None:
        if self.map_server is None or self.map_data is None:
            return
        where = self.map_data.focus_of(oid)
        if where is not None:
            self.map_server.set_focus(str(self.cs.state.client_id), where[0], where[1], zoom=FOCUS_ZOOM)

    # -- filters ----------------------------------------------------------------------------------------------
    def filter_changed(self) -> None:
        try:
            self.filter = ObjectFilter(frozenset(STATUS_FILTERS[self.f_status.value]),
                                       frozenset(KIND_FILTERS[self.f_kind.value]), self.f_code.value.strip(),
                                       _metres(self.f_error.value), _metres(self.f_offset.value),
                                       bool(self.f_disagree.value))
        except InputError as exc:
            self.cs.panel.set_message(exc.problem, "refused")
            return
        self.cs.refresh()

    def rows(self) -> list[dict]:
        """The object list's rows with `nvdb_offset_m` and `review`, filtered."""
        return self.filter.apply(self.ws.flow.object_rows())

    def filter_rows(self, rows: list[dict]) -> list[dict]:
        """For the main object list: keep the rows the filter keeps."""
        if not self.filter.active:
            return rows
        keep = {r["id"] for r in self.rows()}
        return [r for r in rows if r["id"] in keep]

    def _goto(self) -> None:
        oid = _id_from_option(self.goto.value)
        if oid is None:
            return
        if self.reviewing:
            self.show(oid)
        else:
            self.cs.select(oid, jump=True)

    # -- drawing ----------------------------------------------------------------------------------------------
    def refresh(self) -> None:
        cs = self.cs
        items = self.items()
        counts = status_counts(i.status for i in items)
        pos_n = queue_position(items, cs.state.selected if cs.state.selected is not None else -1,
                               bool(self.drafts.value))
        waiting = pos_n[1]
        mode = "**Reviewer mode on**" if self.reviewing else "Reviewer mode off"
        self.queue_md.content = (f"{mode} · **{waiting}** waiting for review · "
                                 + " · ".join(f"{STATUS_ICON[s]} {STATUS_LABELS[s]} {counts[s]}" for s in STATUSES))
        self._draw_object()
        self._draw_filter()

    def _draw_object(self) -> None:
        ws = self.ws
        cs = self.cs
        oid = cs.state.selected
        view = ws.flow.view()
        obj = view.object(oid)
        if obj is None:
            self.object_md.content = "*No object selected: pick one, click one on the map, or press V.*"
            self.thread_md.content = ""
            return
        f = view.fused.get(obj.id)
        s = obj.review_status
        who = f" by {md(obj.reviewed_by)} at {md(obj.reviewed_at[:19].replace('T', ' '))} UTC" if obj.reviewed_by \
            else ""
        reason = f" · reason: *{md(obj.review_reason)}*" if s == "rejected" and obj.review_reason else ""
        pos = (f"±{fmt_m(f.sigma_m)} m from {f.n_obs} obs" + (f", {where_text(f)}" if where_text(f) else "")
               + (f", {fmt_m(f.error_m)} m from truth" if np.isfinite(f.error_m) else "")
               ) if f else "no usable observation"
        off = self.map_data.offsets().get(obj.id) if self.map_data is not None else None
        nv = f" · NVDB offset {off:.2f} m" if off is not None else ""
        own = " · *you created it*" if obj.created_by == cs.state.analyst else ""
        allowed = ", ".join(ACTION_LABELS[a] for a in actions_from(s))
        self.object_md.content = (f"**#{obj.id}** {md(obj.kind)} {md(obj.sign_code)} · {pos}{nv}  \n"
                                  f"Status: **{STATUS_ICON[s]} {STATUS_LABELS[s]}**{who}{reason}{own}  \n"
                                  f"Allowed: {allowed}")
        comments = ws.flow.comments_of(obj.id)
        if comments:
            lines = [f"**Comments on #{obj.id}** (oldest first)"]
            for c in comments:
                tag = "" if c.kind == "comment" else f" *{md(ACTION_LABELS.get(c.kind, c.kind))}*"
                lines.append(f"- **{md(c.author, 40)}** {md(c.at[:16].replace('T', ' '))}{tag}: {md(c.text, 600)}")
            self.thread_md.content = "\n".join(lines)
        else:
            self.thread_md.content = f"*No comments on #{obj.id} yet.*"

    def _draw_filter(self) -> None:
        rows = self.rows()
        has_truth = self.ws.flow.truth is not None
        head = f"**{len(rows)}** shown: {md(self.filter.describe())}"
        lines = [head, "", "| # | status | kind | code | obs | σ m |" + (" err m |" if has_truth else "")
                 + " NVDB m |", "|---|---|---|---|---|---|" + ("---|" if has_truth else "") + "---|"]
        for r in rows[:MAX_LIST]:
            err = f" {fmt_m(r['error_m'])} |" if has_truth else ""
            lines.append(f"| {r['id']} | {STATUS_ICON.get(r['review'], '')} | {md(r['kind'])} | {md(r['code'], 16)} "
                         f"| {r['n_obs']} | {fmt_m(r['sigma_m'])} |{err} {fmt_m(r['nvdb_offset_m'])} |")
        if len(rows) > MAX_LIST:
            lines.append(f"\n… and {len(rows) - MAX_LIST} more (narrow the filter).")
        self.filter_md.content = "\n".join(lines) if rows else head
        opts = [NO_PICK] + [f"#{r['id']} {STATUS_LABELS.get(r['review'], '')} {plain(r['code'], 12)}".rstrip()
                            for r in rows[:200]]
        if list(self.goto.options) != opts:
            self.goto.options = opts
            self.goto.value = NO_PICK
