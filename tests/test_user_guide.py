"""The user guide stays true to the app: every key the app binds is in its key table, and it has a section on
proposals (the keys A, Enter and Del were missing from the table, and proposals from the guide)."""

from __future__ import annotations

import re
from pathlib import Path

from annotator.panel import KEYS
from annotator.review_panel import REVIEW_KEYS
from annotator.worklist_panel import WORKLIST_KEYS

GUIDE = Path(__file__).resolve().parents[1] / "docs" / "user-guide.md"


def _key_table() -> dict[str, str]:
    text = GUIDE.read_text(encoding="utf-8")
    table = text.split("## Keyboard", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 2 and cells[0] not in ("key", "---"):
            for k in re.split(r" / |, ", cells[0]):
                rows[k] = cells[1]
    return rows


def test_every_bound_key_is_in_the_guides_key_table():
    rows = _key_table()
    for _label, _hotkey, _mod, shown, _method in KEYS + REVIEW_KEYS + WORKLIST_KEYS:
        if shown:
            assert shown in rows, f"{shown!r} is bound but not in docs/user-guide.md's key table"
    assert "proposal" in rows["A"] and "proposal" in rows["Enter"] and "proposal" in rows["Delete"]


def test_the_guide_has_a_section_on_proposals():
    text = GUIDE.read_text(encoding="utf-8")
    section = text.split("## Proposals", 1)[1].split("\n## ", 1)[0]
    for needed in ("**A**", "**Enter**", "**Del**", "Ctrl+Z", "No proposals"):
        assert needed in section, needed
