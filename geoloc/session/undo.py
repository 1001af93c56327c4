"""Undo and redo in the session store, read from the append-only audit log (history is never rewritten).

Each analyst has their own history. `undo_stacks` replays the audit log into (done, undone) action ids: undo
pops done onto undone, redo the reverse, a new undoable action clears undone. `plan_replay` works out which
rows an undo (or redo) of one action changes, and refuses it when someone changed them since; the store
(`Session.undo` / `Session.redo`) then writes that plan as a new action whose audit rows name the action they
revert (`undo_of`) or repeat (`redo_of`).
"""

from __future__ import annotations

import json
import sqlite3
from typing import TYPE_CHECKING

from geoloc.session.errors import UndoError

if TYPE_CHECKING:
    from geoloc.session.store import Session

# changes of session.json (the drive's calibration) are undone by the session workflow, which rewrites the file
# and recomputes the estimates: `next_session_replay` finds them, `log_session_change` records them
SESSION_UNDOABLE = ("calibration.apply", "calibration.revert")
UNDOABLE = ("object.create", "object.update", "object.delete", "observation.create", "observation.delete",
            "nvdb_mark.update") + SESSION_UNDOABLE
REVIEWED = ("confirmed", "rejected")  # an undo that would change such an object asks first (ReviewedUndo)


def undo_stacks(db: sqlite3.Connection, analyst: str) -> tuple[list[int], list[int]]:
    """(done, undone) action ids of `analyst`, from the audit log: undo pops done onto undone, redo the
    reverse, a new action clears undone."""
    rows = db.execute(
        "SELECT action_id, MAX(undo_of), MAX(redo_of), MIN(what) FROM audit WHERE analyst = ? "
        "GROUP BY action_id ORDER BY action_id", (analyst,)).fetchall()
    done: list[int] = []
    undone: list[int] = []
    for aid, undo_of, redo_of, what in rows:
        if undo_of is not None:
            if done and done[-1] == undo_of:
                done.pop()
            undone.append(undo_of)
        elif redo_of is not None:
            if undone and undone[-1] == redo_of:
                undone.pop()
            done.append(redo_of)
        elif what.split(":")[-1] in UNDOABLE:
            done.append(aid)
            undone.clear()
    return done, undone


def plan_replay(session: Session, action_id: int, forward: bool) -> tuple[list[tuple], list[tuple[int, int]]]:
    """What reverting (forward=False) or repeating (forward=True) action `action_id` changes: (plan, kept), plan
    a list of (what, entity, row, values before, values after), kept the (object id, number of its other
    observations) of each object an undo leaves in place because other observations still use it.

    A row whose entity already has the target values is skipped; one changed since by someone else is a
    conflict (UndoError). Undoing the creation of an object that other observations now use keeps the object
    (only this action's own observation goes), so nobody else's work disappears."""
    db = session._db
    rows = db.execute(
        "SELECT what, entity, entity_id, old, new FROM audit WHERE action_id = ? ORDER BY id",
        (action_id,)).fetchall()
    if any(entity == "session" for _w, entity, *_ in rows):
        raise UndoError("that change is of the session's settings: undo it in the app or its workflow")
    created_obs = {int(eid) for what, entity, eid, _o, _n in rows if what.endswith("observation.create")}
    plan, kept = [], []
    for what, entity, eid, old, new in (rows if forward else reversed(rows)):
        old = json.loads(old) if old else None
        new = json.loads(new) if new else None
        row = _mirror(session, entity).get(int(eid))
        if row is None:
            raise UndoError(f"{entity} {eid} no longer exists")
        if what.endswith(".create"):
            want_before, values = ({"deleted": 1}, {"deleted": 0}) if forward else ({"deleted": 0},
                                                                                    {"deleted": 1})
        else:
            want_before, values = (old, new) if forward else (new, old)
        if all(getattr(row, k) == v for k, v in values.items()):
            continue  # already so
        if not forward and what.endswith("object.create"):
            others = [o for o in session.observations_of(row.id) if o.id not in created_obs]
            if others:
                kept.append((int(row.id), len(others)))
                continue
        changed = [k for k, v in want_before.items() if getattr(row, k) != v]
        if changed:
            who = db.execute(
                "SELECT analyst FROM audit WHERE entity = ? AND entity_id = ? ORDER BY id DESC LIMIT 1",
                (entity, eid)).fetchone()
            label = {"object": f"#{eid}", "observation": f"observation {eid}"}.get(entity, f"NVDB mark {eid}")
            raise UndoError(f"cannot {'redo' if forward else 'undo'}: {label} was changed since"
                            f"{' by ' + who[0] if who else ''}")
        plan.append((what, entity, row, want_before, values))
    if not plan:
        raise UndoError(f"nothing left to {'redo' if forward else 'undo'} in that change")
    return plan, kept


def _mirror(session: Session, entity: str) -> dict:
    return {"object": session.objects, "observation": session.observations, "nvdb_mark": session.nvdb_marks}[entity]


def reviewed_in_plan(session: Session, plan: list[tuple]) -> list[tuple[int, str]]:
    """(object id, review status) of the confirmed or rejected objects a replay plan would change (directly, or
    through one of their observations), in id order."""
    ids = set()
    for _what, entity, row, _before, _values in plan:
        if entity == "object":
            ids.add(row.id)
        elif entity == "observation":
            ids.add(row.object_id)
    return [(i, session.objects[i].review_status) for i in sorted(ids)
            if i in session.objects and session.objects[i].review_status in REVIEWED]


def next_session_replay(session: Session, analyst: str, forward: bool) -> tuple[int, str, dict, dict] | None:
    """(action id, what, old, new) of the action `analyst` would undo (or, `forward`, redo) next when it is a
    change of session.json (`SESSION_UNDOABLE`); None when that action is of the store's rows (or there is none)."""
    done, undone = undo_stacks(session._db, analyst)
    stack = undone if forward else done
    if not stack:
        return None
    row = session._db.execute("SELECT what, old, new FROM audit WHERE action_id = ? ORDER BY id LIMIT 1",
                              (stack[-1],)).fetchone()
    if row is None or row[0] not in SESSION_UNDOABLE:
        return None
    return stack[-1], row[0], json.loads(row[1]) if row[1] else {}, json.loads(row[2]) if row[2] else {}


def log_session_change(session: Session, analyst: str, what: str, old: dict, new: dict, undo_of: int | None = None,
                       redo_of: int | None = None):
    """Record a change of session.json (`SESSION_UNDOABLE`, or its undo / redo, "undo:" / "redo:" + what, naming
    the action it reverts or repeats) as one action of the audit log; returns its `Change`."""
    analyst = session._analyst(analyst)

    def fn(ch, at):
        session._audit(ch, at, analyst, what, "session", None, old, new, undo_of=undo_of, redo_of=redo_of)
        base = what.split(":")[-1]
        if undo_of is not None or redo_of is not None:
            ch.replayed[base] = 1
        ch.message = base

    return session._run(fn)
