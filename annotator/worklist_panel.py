"""The NVDB worklist tab of one browser tab: walk the NVDB signs along the drive and say what is really there.

Thin: the plan (which signs, in which order, the frame each is best seen in) and the rules are in
`geoloc.worklist` and `geoloc.workflow` (`worklist`, `worklist_click`, `mark_nvdb`); the tab's side is in
`annotator.workspace` (`worklist_go`, `worklist_mark`). Every write is one transaction in the audit log, undoable.

Next NVDB sign (G) jumps to the next sign to do in driving order, at its best frame, with the sign ringed in the frame
and the map zoomed to it. Clicking its base then starts an object linked to that NVDB id (its code starts as NVDB's);
further clicks in other frames add observations as usual. Not present (P) and Skip (O) mark the sign and move on.
The report uses all three: linked objects are matched to their NVDB sign first, and the marks go into
`not_seen.csv` and `nvdb_review.csv`.
"""

from __future__ import annotations

from annotator.events import add_key_commands, from_client
from annotator.text import md, plain

# (label, hotkey, modifier, shown key, method)
WORKLIST_KEYS = [
    ("Next NVDB sign on the worklist", "G", None, "G", "next"),
    ("Mark the NVDB sign not present", "P", None, "P", "not_present"),
    ("Skip the NVDB sign", "O", None, "O", "skip"),
]
STATUS_TEXT = {"todo": "to do", "linked": "found", "not_present": "not present", "skipped": "skipped"}
STATUS_ICON = {"todo": "○", "linked": "✔", "not_present": "✖", "skipped": "↷"}
NO_PICK = "(pick an NVDB sign)"
MAX_LIST = 30
FOCUS_ZOOM = 19.0


class WorklistPanel:
    """Built inside the caller's current GUI container (a tab of the side panel)."""

    def __init__(self, cs, map_server=None):
        self.cs = cs
        self.ws = cs.ws
        self.map_server = map_server
        gui = cs.client.gui
        self.gui = gui
        self.progress_md = gui.add_markdown("")
        self.current_md = gui.add_markdown("")
        self.buttons = gui.add_button_group("Worklist", ("Next (G)", "Not present (P)", "Skip (O)"))
        self.leave = gui.add_button("Leave the worklist", color="gray", visible=False)
        self.goto = gui.add_dropdown("Go to NVDB sign", [NO_PICK], initial_value=NO_PICK)
        self.list_md = gui.add_markdown("")
        gui.add_markdown("Keys: " + " · ".join(f"**{k[3]}** {md(k[0][0].lower() + k[0][1:])}" for k in WORKLIST_KEYS)
                         + ". On a worklist sign with nothing selected, a click on its base starts an object linked "
                           "to it; N starts an unlinked object instead.")
        self.buttons.on_click(from_client(lambda: {"Next (G)": self.next, "Not present (P)": self.not_present,
                                                   "Skip (O)": self.skip}[self.buttons.value]()))
        self.leave.on_click(from_client(self.leave_worklist))
        self.goto.on_update(from_client(self._goto))
        self.commands = add_key_commands(gui, WORKLIST_KEYS, self)

    # -- actions ----------------------------------------------------------------------------------------------
    def next(self) -> None:
        self.go(None)

    def go(self, nvdb_id: str | None, said: str = "") -> None:
        cs = self.cs
        if not self.ws.flow.nvdb_data.available:
            cs.panel.set_message(f"No NVDB worklist: {self.ws.flow.nvdb_data.problem or 'no NVDB data'}.", "refused")
            return
        cs.flush_text()
        row = self.ws.worklist_go(cs.state, nvdb_id)
        if row is None:
            cs.state.worklist_nvdb = None
            cs.panel.set_message((said + " " if said else "") + "The worklist is done: every NVDB sign along the "
                                 "drive is found, marked not present, or skipped.", "ok")
            cs.refresh()
            return
        cs.state.overlays["nvdb"] = True
        box = getattr(cs.panel, "toggles", {}).get("nvdb")
        if box is not None and not box.value:
            box.value = True
        if row["camera"] != cs.state.camera:
            cs.set_camera(row["camera"])
        cs.pump.request(int(row["frame"]), full=True)
        if self.map_server is not None:
            self.map_server.set_focus(str(cs.state.client_id), float(row["lat"]), float(row["lon"]), zoom=FOCUS_ZOOM)
        what = (f"#{int(row['object_id'])} is linked to it: click to add observations"
                if row["status"] == "linked" else "click its base to start an object linked to it")
        whose = "its linked object's own estimate is" if row.get("from_estimate") else "NVDB's position is"
        cs.panel.set_message((said + " " if said else "") + f"NVDB {row['nvdb_id']} ({plain(row['code'], 30)}), "
                             f"{STATUS_TEXT[row['status']]}: {whose} best seen in frame {int(row['frame'])} of "
                             f"{row['camera']} at {row['range_m']:.0f} m: {what}. P not present · O skip · G next.",
                             "info")
        cs.refresh()

    def not_present(self) -> None:
        self._mark("not_present")

    def skip(self) -> None:
        self._mark("skipped")

    def _mark(self, mark: str) -> None:
        cs = self.cs
        if cs.state.worklist_nvdb is None:
            cs.panel.set_message("No NVDB sign on the worklist yet: press G for the next one.", "refused")
            return
        said = cs._write(lambda: self.ws.worklist_mark(cs.state, mark))
        if said is not None:
            self.go(None, said)

    def leave_worklist(self) -> None:
        self.cs.state.worklist_nvdb = None
        self.cs.panel.set_message("Left the worklist: clicks work as before (G comes back).")
        self.cs.refresh()

    def _goto(self) -> None:
        v = self.goto.value
        if v == NO_PICK:
            return
        self.go(v.split()[0])

    # -- drawing ----------------------------------------------------------------------------------------------
    def refresh(self) -> None:
        from geoloc.worklist import progress_text

        ws = self.ws
        if not ws.flow.nvdb_data.available:
            self.progress_md.content = f"*No NVDB worklist: {md(ws.flow.nvdb_data.problem or 'no NVDB data')}.*"
            return
        items = ws.flow.worklist()
        self.progress_md.content = f"**{md(progress_text(items))}**"
        cur = self.cs.state.worklist_nvdb
        self.leave.visible = cur is not None
        row = items[items["nvdb_id"] == cur] if cur is not None else items.iloc[:0]
        if len(row):
            r = row.iloc[0]
            link = f" · linked to **#{int(r['object_id'])}**" if r["status"] == "linked" else ""
            seen = self.ws.linked_view(int(r["object_id"])) if r["status"] == "linked" else {}
            if seen:  # after the first click: where the click's own estimate is seen best, not NVDB's position
                frames = [(seen["camera"], seen["frame"], seen["range_m"])] + seen["others"]
                where = (" · click it again in frame " + ", ".join(f"{f} ({m:.0f} m)" for _c, f, m in frames)
                         + f" ({md(seen['camera'])}, from its own estimate)")
            else:
                where = f" · best frame {int(r['frame'])} ({md(r['camera'])}, {r['range_m']:.0f} m)"
            self.current_md.content = (f"On **NVDB {md(r['nvdb_id'])}** {md(r['code'])}: "
                                       f"{STATUS_ICON[r['status']]} {STATUS_TEXT[r['status']]}{link}{where}")
        else:
            self.current_md.content = "*Not on the worklist: press G for the next NVDB sign along the drive.*"
        lines = ["| | NVDB id | code | frame | status |", "|---|---|---|---|---|"]
        for _, r in items.head(MAX_LIST).iterrows():
            here = "▶" if r["nvdb_id"] == cur else ""
            obj = f" #{int(r['object_id'])}" if r["status"] == "linked" else ""
            lines.append(f"| {here} | {md(r['nvdb_id'])} | {md(r['code'], 20)} | {int(r['frame'])} | "
                         f"{STATUS_ICON[r['status']]} {STATUS_TEXT[r['status']]}{obj} |")
        if len(items) > MAX_LIST:
            lines.append(f"\n… and {len(items) - MAX_LIST} more (Go to NVDB sign lists them all).")
        self.list_md.content = "\n".join(lines) if len(items) else ""
        opts = [NO_PICK] + [f"{r['nvdb_id']} {plain(r['code'], 16)} ({STATUS_TEXT[r['status']]})"
                            for _, r in items.iterrows()]
        if list(self.goto.options) != opts:
            self.goto.options = opts
            self.goto.value = NO_PICK
