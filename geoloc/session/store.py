"""The session store: `Session`, an open store with its in-memory mirror, and every write to it.

Every change is one transaction and is on disk when the method returns; callers show "saved" only after that; a
failed write raises `StoreError` and reloads the mirror from the store. Deleting is a flag (`deleted = 1`), so
every delete can be undone (`geoloc.session.undo`). Each write also appends its audit rows; `Change` says what a
write did. The tables are in `geoloc.session.schema`.

`Session` is the one interface, and everything both dialects share: the mirror, the checks, every write and
query. What differs between the dialects is a handful of hooks (open, migrate, begin, commit, recover, ...),
implemented once per dialect beside the class:

    store_sqlite.py   SqliteSession: a session.sqlite file, one writing process (SessionLock), WAL readers;
                      check_store and readonly_uri (refusals and read-only opens that touch nothing)
    store_pg.py       PgSession: a PostgreSQL database, several writing processes, the mirror following the
                      others' commits (LISTEN/NOTIFY), reconnecting, the PostGIS match table

`Session(path_or_url, readonly)` returns the dialect's class (a postgresql:// URL: PgSession; else SqliteSession),
so callers never name a dialect.
"""

from __future__ import annotations

import functools
import json
import logging
import threading
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType

import numpy as np
import pandas as pd

from geoloc.errors import InputError
from geoloc.session.config import STORE_SETTINGS, sqlite_path
from geoloc.session.errors import ReviewedUndo, StoreError, UndoError, store_error
from geoloc.session.schema import (
    ESTIMATE_FIELDS,
    NVDB_MARK_COLUMNS,
    NVDB_MARKS,
    OBJECT_COLUMNS,
    OBJECT_FIELDS,
    OBSERVATION_COLUMNS,
    OBSERVATION_SOURCES,
    SCHEMA_VERSION,
    CommentRow,
    NvdbMarkRow,
    ObjectRow,
    ObservationRow,
    now_iso,
)
from geoloc.session.undo import plan_replay, reviewed_in_plan, undo_stacks
from geoloc.session.url import is_db_url
from geoloc.vocab import KINDS, REVIEW_STATUSES

log = logging.getLogger(__name__)

SETTINGS_META = "settings"  # the meta key of the settings kept in the store (`STORE_SETTINGS`, JSON)
# the audit `what`s (after any "undo:" / "redo:") of a change of those settings: another process re-reads them
SETTINGS_WHATS = ("settings.update", "calibration.apply", "calibration.revert")
_FRAME_ORDER = ("observation_id", "object_id", "camera", "frame", "t_us", "u", "v", "analyst", "status", "source",
                "score", *ESTIMATE_FIELDS[1:])  # the columns of `Session.observations_frame`, in order


def _json(d) -> str | None:
    return None if d is None else json.dumps(d, ensure_ascii=False, sort_keys=True, allow_nan=True)


def _writer(method):
    """A write whose checks read the mirror before `_run` (update_object, undo, ...): the dialect's
    `_checked_write` runs it. In a PostgreSQL store other processes write too, so the transaction (with the
    session's advisory lock: such writes go one at a time over all processes, and the mirror brought up to date)
    starts before those checks, and `_run` inside goes on in it; a method that then writes nothing (a no-op, a
    refused input) ends it. Writes that only add rows (clicks, new objects) take no lock: they run side by side.
    In a SQLite store (the only writer is this process) the method just runs."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        return self._checked_write(method, *args, **kwargs)

    return wrapper


class ObservationColumns:
    """One object's live observations as numpy columns (`FIELDS`, in id order), grown in place as clicks come:
    reading them costs the same for an object of 10 observations as for one of 10,000, where building them from
    the mirror's rows cost a Python loop over all of them on every click. The store drops an object's columns
    whenever one of its observations changes other than by being added (and all of them when it reloads)."""

    FIELDS = ("id", "object_id", "camera", "frame", "t_us", "u", "v", "analyst", "status", "source", "score",
              *ESTIMATE_FIELDS[1:])
    _TEXT = ("camera", "analyst", "status", "source")
    _INT = ("id", "object_id", "frame", "t_us")

    def __init__(self, rows: Iterable[ObservationRow]):
        rows = list(rows)
        self.n = len(rows)
        self._snapshot: Mapping[str, np.ndarray] | None = None  # `columns()` while `n` stays
        cap = max(16, 2 * self.n)
        self._a: dict[str, np.ndarray] = {}
        for f in self.FIELDS:
            dtype = object if f in self._TEXT else np.int64 if f in self._INT else float
            a = np.empty(cap, dtype=dtype)
            a[: self.n] = [self._value(o, f) for o in rows]
            self._a[f] = a

    @staticmethod
    def _value(o: ObservationRow, f: str):
        return (o.status or "") if f == "status" else getattr(o, f)

    def append(self, o: ObservationRow) -> None:
        if self.n == len(self._a["id"]):
            for f, a in self._a.items():
                b = np.empty(2 * len(a), dtype=a.dtype)
                b[: self.n] = a[: self.n]
                self._a[f] = b
        for f, a in self._a.items():
            a[self.n] = self._value(o, f)
        self.n += 1
        self._snapshot = None

    def columns(self) -> Mapping[str, np.ndarray]:
        """{field: array} of the live observations, read-only: views of the buffers that an append never writes
        inside (it writes past them, or into new buffers), so they hold what they held, after any later click:
        an immutable snapshot shared by every reader (`geoloc.workflow.view.SessionView.observations`) at no
        copy. Made once per size."""
        snap = self._snapshot
        if snap is None:
            n = self.n
            cols = {}
            for f, a in self._a.items():
                v = a[:n]
                v.flags.writeable = False
                cols[f] = v
            snap = self._snapshot = MappingProxyType(cols)
        return snap


def observations_table(parts: Iterable[Mapping[str, np.ndarray]]) -> pd.DataFrame:
    """`ObservationColumns` of some objects as one `Session.observations_frame` table (their rows in the order
    given, plus `sigma_m`)."""
    parts = list(parts)
    if not parts:
        parts = [ObservationColumns([]).columns()]
    cols = {"observation_id" if f == "id" else f: np.concatenate([p[f] for p in parts])
            for f in ObservationColumns.FIELDS}
    df = pd.DataFrame({k: cols[k] for k in _FRAME_ORDER})
    df["sigma_m"] = np.sqrt(df["cov_ee"] + df["cov_nn"])
    return df


@dataclass
class Change:
    """What a write did: the action id, the audit rows written, and the objects whose estimate changed."""

    action_id: int
    audit_ids: list[int] = field(default_factory=list)
    objects: set[int] = field(default_factory=set)
    observation_id: int | None = None
    object_id: int | None = None
    message: str = ""
    replayed: dict[str, int] = field(default_factory=dict)  # an undo / redo: audit `what` -> rows it replayed
    kept: list[tuple[int, int]] = field(default_factory=list)  # an undo: (object id, its other observations) of
    # each object left in place because other observations still use it


class Session:
    """An open session store. All writes are serialised and committed before they return.

    `Session(db_path, readonly)` opens a session.sqlite (`SqliteSession`) or, for a postgresql:// URL, a
    database (`PgSession`); the hooks below are what each dialect implements."""

    _dialects: list[type[Session]] = []  # the dialect classes, registered by defining them (store_sqlite, store_pg)
    #: the StoreError (kind, text) of a write while the mirror could not be re-read after a failed one
    STALE: tuple[str, str] = ("io", "the session store could not be re-read after a failed write")

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if Session in cls.__bases__:  # a dialect; a subclass of one (a test double, ...) is not another
            Session._dialects.append(cls)

    def __new__(cls, db_path=None, readonly: bool = False):
        if cls is Session:  # the dialect of this store (geoloc.session imports both modules, so both are here)
            cls = next(d for d in Session._dialects if d.handles(db_path))
        return super().__new__(cls)

    def __init__(self, db_path, readonly: bool = False):
        self.readonly = readonly
        self._lock = threading.RLock()
        self._columns_lock = threading.Lock()  # `_columns` (built by readers, grown by writers)
        self.version = 0  # bumped on every change (for UIs that poll)
        self.last_saved: str = ""
        self._counts: tuple[int, dict] | None = None
        self._last_action: int | None = None
        self.write_problem: StoreError | None = None  # the last write failed (until one succeeds again)
        self._stale = False  # the mirror could not be reloaded after a failed write
        # called with the ids of the objects another process changed (PostgreSQL; never for SQLite)
        self.external_listeners: list[Callable[[set[int]], None]] = []
        self.connection_state = ""  # PostgreSQL: "connected" or "reconnecting"; SQLite: ""
        # the settings the stored estimates are computed with (`STORE_SETTINGS`), as the store holds them (None:
        # it holds none yet); `settings_version` counts their changes, another process's included (PostgreSQL)
        self.stored_settings: dict | None = None
        self.settings_version = 0
        self.gis_problem = ""  # PostgreSQL: why the PostGIS views could not be made ('' when they were)
        self._tx_open = False  # a write transaction is open before `_run` (PostgreSQL, see _writer)
        self._errors: tuple = (OSError,)  # the exceptions of a failing store (the dialect adds its driver's)
        self._open(db_path)

    # -- what each dialect implements -------------------------------------------------------------------------
    @classmethod
    def handles(cls, db_path) -> bool:
        """Whether this dialect opens `db_path` (a path or a URL)."""
        raise NotImplementedError

    def _open(self, db_path) -> None:
        """Connect (`self._db`, `self.path`), bring the schema up to date (`_migrate`) and fill the mirror."""
        raise NotImplementedError

    @property
    def location(self):
        """What to open this store again with: the session.sqlite path, or the PostgreSQL URL (with its password;
        `path` is the URL without it, for messages)."""
        raise NotImplementedError

    @property
    def shared(self) -> bool:
        """A PostgreSQL store (several processes write it), not a session.sqlite file."""
        raise NotImplementedError

    @property
    def schema_version(self) -> int:
        raise NotImplementedError

    def _migrate(self) -> None:
        raise NotImplementedError

    def _put_meta(self, key: str, value: str) -> None:
        raise NotImplementedError

    def _begin_write(self) -> None:
        """Start the transaction of one write."""
        raise NotImplementedError

    def _next_action(self) -> int:
        """The action id of the write under way."""
        raise NotImplementedError

    def _commit_write(self, ch: Change | None) -> None:
        raise NotImplementedError

    def _recover(self) -> None:
        """After a failed write: end the transaction, and make the mirror what the store holds (or set _stale)."""
        raise NotImplementedError

    def audit_log(self) -> pd.DataFrame:
        """Every audit row, in order (the columns of the audit table)."""
        raise NotImplementedError

    def _checked_write(self, method, *args, **kwargs):
        """Run a `_writer` method (see there); the single writer of a SQLite store just runs it."""
        return method(self, *args, **kwargs)

    def _missing_object(self, object_id: int) -> ObjectRow | None:
        """An object the mirror does not hold: made by another process a moment ago (PostgreSQL), else None."""
        return None

    def _hold_object(self, object_id: int) -> None:
        """A click on an existing object: keep it from being deleted by another writer until COMMIT (PostgreSQL;
        a SQLite store has no other writer)."""

    def _wrote(self) -> None:
        """A write was committed (PostgreSQL: the connection is known good again)."""

    def publish_nvdb_matches(self, matches: pd.DataFrame) -> bool:
        """Replace the NVDB matches a GIS reads beside the store (PostgreSQL with PostGIS, `PgSession`). False
        when there is nowhere to publish, as for every SQLite store."""
        return False

    # -- schema and the mirror ---------------------------------------------------------------------------
    def _needs_migration(self, have: int) -> bool:
        """Whether a store at schema `have` must be brought up to date (both stores): refused when it is newer
        than this program, or older and open read-only."""
        if have > SCHEMA_VERSION:
            raise InputError(f"written by a newer program (schema {have}, this one knows up to "
                             f"{SCHEMA_VERSION}); update geoloc", str(self.path))
        if have == SCHEMA_VERSION:
            return False
        if self.readonly:
            raise InputError(f"schema {have} is older than {SCHEMA_VERSION}: open it once in the annotator to "
                             "upgrade it", str(self.path))
        return True

    def _load(self) -> None:
        self._counts = None
        self._last_action = None
        self._n_audit = int(self._db.execute("SELECT COUNT(*) FROM audit").fetchone()[0])
        self._audit_pending = 0  # audit rows of the write under way (counted once it is committed)
        self.objects: dict[int, ObjectRow] = {}
        self.observations: dict[int, ObservationRow] = {}
        cur = self._db.execute(f"SELECT {', '.join(OBJECT_COLUMNS)} FROM objects")
        for r in cur:
            self.objects[r[0]] = ObjectRow(*r)
        cur = self._db.execute(f"SELECT {', '.join(OBSERVATION_COLUMNS)} FROM observations")
        nan = float("nan")
        for r in cur:
            vals = [nan if (x is None and i >= 11) else x for i, x in enumerate(r)]
            self.observations[r[0]] = ObservationRow(*vals)
        self._by_object: dict[int, list[int]] = {}
        with self._columns_lock:
            self._columns: dict[int, ObservationColumns] = {}
        for o in self.observations.values():
            self._by_object.setdefault(o.object_id, []).append(o.id)
        self.comments: dict[int, list[CommentRow]] = {}
        for r in self._db.execute("SELECT id, object_id, at, author, kind, text FROM comments ORDER BY at, id"):
            self.comments.setdefault(int(r[1]), []).append(CommentRow(*r))
        self.nvdb_marks: dict[int, NvdbMarkRow] = {}
        for r in self._db.execute(f"SELECT {', '.join(NVDB_MARK_COLUMNS)} FROM nvdb_marks"):
            self.nvdb_marks[int(r[0])] = NvdbMarkRow(*r)
        self._load_settings()

    def _load_settings(self) -> bool:
        """Read the stored settings into `stored_settings`; True (and `settings_version` bumped) when they changed."""
        raw = self.meta(SETTINGS_META)
        got = None
        if raw:
            try:
                got = json.loads(raw)
            except ValueError:
                got = None
            if not isinstance(got, dict) or not isinstance(got.get("mode"), str):
                raise InputError("the settings kept in the store are not readable JSON settings", str(self.path),
                                 f"meta.{SETTINGS_META}")
            got = {k: got[k] for k in STORE_SETTINGS if got.get(k) is not None}
        if got == self.stored_settings:
            return False
        self.stored_settings = got
        self.settings_version += 1
        return True

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- meta -------------------------------------------------------------------------------------------
    def meta(self, key: str, default: str | None = None) -> str | None:
        r = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return default if r is None else r[0]

    # -- transactions -----------------------------------------------------------------------------------
    def _begin(self) -> None:
        self._audit_pending = 0
        if self.readonly:
            raise InputError("the session is open read-only", str(self.path))
        self._begin_write()

    def _audit(self, ch: Change, at: str, analyst: str, what: str, entity: str, entity_id, old, new,
               undo_of=None, redo_of=None) -> None:
        cur = self._db.execute(
            "INSERT INTO audit (action_id, at, analyst, what, entity, entity_id, old, new, undo_of, redo_of) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (ch.action_id, at, analyst, what, entity, entity_id, _json(old), _json(new), undo_of, redo_of))
        ch.audit_ids.append(int(cur.lastrowid))
        self._audit_pending += 1

    def _commit(self, ch: Change | None = None) -> None:
        self._commit_write(ch)
        self._n_audit += self._audit_pending
        self._audit_pending = 0
        self.version += 1
        self.last_saved = now_iso()

    def _run(self, fn: Callable[[Change, str], None]) -> Change:
        """Run `fn(change, now)` inside one write transaction. On any error: roll back (SQLite may have done so
        itself, e.g. on SQLITE_FULL), reload the mirror from the store, and raise; a failed write of the store
        (disk full, read-only, I/O, the database gone) raises `StoreError` naming the real cause, and
        `write_problem` holds it until a write succeeds again."""
        with self._lock:
            try:
                if self._stale:
                    self._recover()
                    if self._stale:
                        raise StoreError(*self.STALE)
                self._begin()
                ch = Change(self._next_action())
                fn(ch, now_iso())
                self._commit(ch)
            except BaseException as exc:
                self._failed(exc)
            self._last_action = ch.action_id
            self.write_problem = None
            self._wrote()
            return ch

    def _failed(self, exc: BaseException):
        """A write failed: recover (roll back, reload the mirror) and raise; a failure of the store itself as the
        `StoreError` naming the real cause, kept in `write_problem` until a write succeeds again."""
        self._recover()
        if isinstance(exc, StoreError):
            self.write_problem = exc
            raise exc
        if isinstance(exc, self._errors):
            self.write_problem = store_error(exc)
            if self.write_problem.kind == "offline":
                self.connection_state = "reconnecting"
            raise self.write_problem from exc
        raise exc

    def _tell(self, changed: set[int]) -> None:
        """Call the external listeners with the objects another process changed (a PostgreSQL store)."""
        for fn in list(self.external_listeners):
            try:
                fn(changed)
            except Exception as exc:  # a broken listener must not break the store
                log.exception("session listener failed: %r", exc)

    @staticmethod
    def _analyst(analyst: str) -> str:
        a = (analyst or "").strip()
        if not a:
            raise InputError("an analyst name is needed for every change", where="analyst")
        return a[:80]

    @staticmethod
    def _check_object_fields(fields: dict) -> dict:
        out = {}
        for k, v in fields.items():
            if k not in OBJECT_FIELDS:
                raise InputError(f"unknown object field {k!r}", where=k)
            v = "" if v is None else str(v)
            if k == "kind" and v not in KINDS:
                raise InputError(f"kind must be one of {', '.join(KINDS)}, not {v!r}", where="kind")
            if k == "nvdb_id":
                v = v.strip()
                if v and not v.isdigit():
                    raise InputError(f"an NVDB id is a number, not {v!r}", where="nvdb_id")
            out[k] = v[:2000] if k == "note" else v[:40]
        return out

    # -- objects ------------------------------------------------------------------------------------------
    def _insert_object(self, ch: Change, at: str, analyst: str, kind: str, sign_code: str, note: str,
                       nvdb_id: str = "") -> int:
        f = self._check_object_fields({"kind": kind, "sign_code": sign_code, "note": note, "nvdb_id": nvdb_id})
        cur = self._db.execute(
            "INSERT INTO objects (kind, sign_code, note, created, created_by, nvdb_id) VALUES (?, ?, ?, ?, ?, ?)",
            (f["kind"], f["sign_code"], f["note"], at, analyst, f["nvdb_id"]))
        oid = int(cur.lastrowid)
        row = ObjectRow(oid, f["kind"], f["sign_code"], f["note"], at, analyst, nvdb_id=f["nvdb_id"])
        new = {**row.public(), "created": at, "created_by": analyst}
        if not new["nvdb_id"]:
            del new["nvdb_id"]  # the audit rows of unlinked objects read as before schema 5
        self._audit(ch, at, analyst, "object.create", "object", oid, None, new)
        self.objects[oid] = row
        self._by_object.setdefault(oid, [])
        ch.objects.add(oid)
        ch.object_id = oid
        return oid

    def create_object(self, analyst: str, kind: str = "sign", sign_code: str = "", note: str = "",
                      nvdb_id: str = "") -> Change:
        analyst = self._analyst(analyst)
        return self._run(lambda ch, at: self._insert_object(ch, at, analyst, kind, sign_code, note, nvdb_id))

    def _live_object(self, object_id: int) -> ObjectRow:
        obj = self.objects.get(int(object_id))
        if obj is None:
            obj = self._missing_object(object_id)
        if obj is None or obj.deleted:
            raise InputError(f"object #{object_id} does not exist (or was deleted)", where="object_id")
        return obj

    @_writer
    def update_object(self, analyst: str, object_id: int, **fields) -> Change:
        """Edit kind / sign_code / note. A no-op edit writes nothing (and returns a Change without audit rows)."""
        analyst = self._analyst(analyst)
        fields = self._check_object_fields(fields)
        with self._lock:
            obj = self._live_object(object_id)
            old = {k: getattr(obj, k) for k in fields if getattr(obj, k) != fields[k]}
            if not old:
                return Change(0)
            new = {k: fields[k] for k in old}

            def fn(ch, at):
                self._set_object(obj, new)
                self._audit(ch, at, analyst, "object.update", "object", obj.id, old, new)
                ch.objects.add(obj.id)

            return self._run(fn)

    def _set_object(self, obj: ObjectRow, values: dict) -> None:
        """Write `values` into object `obj.id`; the mirror gets a new record (`ObjectRow` is frozen: a read model
        holding the old one keeps what it saw), made from the mirror's current one (an undo may set one object
        twice from the records it planned with)."""
        cols = ", ".join(f"{k} = ?" for k in values)
        self._db.execute(f"UPDATE objects SET {cols} WHERE id = ?", (*values.values(), obj.id))
        self.objects[obj.id] = replace(self.objects[obj.id], **values)

    @_writer
    def delete_object(self, analyst: str, object_id: int) -> Change:
        """Flag an object (and so its observations) deleted."""
        analyst = self._analyst(analyst)
        with self._lock:
            obj = self._live_object(object_id)

            def fn(ch, at):
                self._set_object(obj, {"deleted": 1})
                self._audit(ch, at, analyst, "object.delete", "object", obj.id, {"deleted": 0}, {"deleted": 1})
                ch.objects.add(obj.id)

            return self._run(fn)

    @_writer
    def set_review(self, analyst: str, object_id: int, status: str, reason: str = "") -> Change:
        """Review status of an object (draft / needs_review / confirmed / rejected with a reason)."""
        analyst = self._analyst(analyst)
        if status not in REVIEW_STATUSES:
            raise InputError(f"review status must be one of {', '.join(REVIEW_STATUSES)}", where="review_status")
        if status == "rejected" and not reason.strip():
            raise InputError("a rejection needs a reason", where="review_reason")
        with self._lock:
            obj = self._live_object(object_id)

            def fn(ch, at):
                keys = ("review_status", "review_reason", "reviewed_by", "reviewed_at")
                old = {k: getattr(obj, k) for k in keys}
                new = {"review_status": status, "review_reason": reason[:2000], "reviewed_by": analyst,
                       "reviewed_at": at}
                self._set_object(obj, new)
                self._audit(ch, at, analyst, "object.review", "object", obj.id, old, new)
                ch.objects.add(obj.id)

            return self._run(fn)

    @_writer
    def review(self, analyst: str, object_id: int, action: str, reason: str = "", comment: str = "") -> Change:
        """One review action (`geoloc.review.ACTIONS`: submit, confirm, reject, send_back, reopen) checked by
        `geoloc.review.transition`: the new status, who and when, and its comment (the reason of a rejection, what
        to fix when sending back) in one transaction, all in the audit log (`object.review`, `comment.create`)."""
        from geoloc.review import transition

        analyst = self._analyst(analyst)
        with self._lock:
            obj = self._live_object(object_id)
            tr = transition(obj.review_status, action, reason, comment)

            def fn(ch, at):
                keys = ("review_status", "review_reason", "reviewed_by", "reviewed_at")
                old = {k: getattr(obj, k) for k in keys}
                new = {"review_status": tr.new_status, "review_reason": tr.reason, "reviewed_by": analyst,
                       "reviewed_at": at}
                self._set_object(obj, new)
                self._audit(ch, at, analyst, "object.review", "object", obj.id, old, {**new, "action": action})
                if tr.comment:
                    self._insert_comment(ch, at, analyst, obj.id, tr.comment, kind=action)
                ch.objects.add(obj.id)
                ch.object_id = obj.id
                ch.message = f"{action}: #{obj.id} {tr.old_status} -> {tr.new_status}"

            return self._run(fn)

    # -- comments -------------------------------------------------------------------------------------------
    def _insert_comment(self, ch: Change, at: str, analyst: str, object_id: int, text: str,
                        kind: str = "comment") -> int:
        text = (text or "").strip()
        if not text:
            raise InputError("the comment is empty", where="comment")
        text = text[:2000]
        cur = self._db.execute("INSERT INTO comments (object_id, at, author, kind, text) VALUES (?, ?, ?, ?, ?)",
                               (int(object_id), at, analyst, kind, text))
        cid = int(cur.lastrowid)
        self._audit(ch, at, analyst, "comment.create", "comment", cid, None,
                    {"object_id": int(object_id), "kind": kind, "text": text})
        # the mirror changes only after COMMIT succeeded (a rollback reloads it from the file)
        self.comments.setdefault(int(object_id), []).append(CommentRow(cid, int(object_id), at, analyst, kind, text))
        return cid

    @_writer
    def add_comment(self, analyst: str, object_id: int, text: str) -> Change:
        """A comment on an object, by `analyst`, now (append-only; in the audit log as `comment.create`)."""
        analyst = self._analyst(analyst)
        with self._lock:
            obj = self._live_object(object_id)

            def fn(ch, at):
                self._insert_comment(ch, at, analyst, obj.id, text)
                ch.object_id = obj.id

            return self._run(fn)

    def comments_of(self, object_id: int) -> list[CommentRow]:
        """The object's comment thread, oldest first."""
        return list(self.comments.get(int(object_id), []))

    # -- observations ---------------------------------------------------------------------------------------
    @staticmethod
    def _clean_estimate(estimate: dict) -> dict:
        est = {k: estimate.get(k) for k in ESTIMATE_FIELDS}
        est = {k: (None if isinstance(x, float) and not np.isfinite(x) else x) for k, x in est.items()}
        for k in ESTIMATE_FIELDS[1:]:
            if est[k] is not None:
                est[k] = float(est[k])
        return est

    def _insert_observation(self, ch: Change, at: str, analyst: str, oid: int, camera: str, frame: int, t_us: int,
                            u: float, v: float, est: dict, source: str = "clicked", score=None) -> int:
        """One observation row (and its audit row); the mirror follows (a rollback reloads it from the file)."""
        score = None if score is None or not np.isfinite(float(score)) else float(score)
        cur = self._db.execute(
            "INSERT INTO observations (object_id, camera, frame, t_us, u, v, analyst, created, status, lat, "
            "lon, distance_m, range_m, cov_ee, cov_en, cov_nn, source, score) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, "
            "?, ?, ?, ?, ?, ?, ?, ?)",
            (int(oid), str(camera), int(frame), int(t_us), float(u), float(v), analyst, at,
             *[est[k] for k in ESTIMATE_FIELDS], source, score))
        obs_id = int(cur.lastrowid)
        nan = float("nan")
        row = ObservationRow(obs_id, int(oid), str(camera), int(frame), int(t_us), float(u), float(v),
                             analyst, at, 0, *[nan if est[k] is None else est[k] for k in ESTIMATE_FIELDS],
                             source=source, score=nan if score is None else score)
        audit = {**row.record(), **{k: est[k] for k in ("status", "lat", "lon")}}
        if source != "clicked":
            audit.update(source=source, score=score)
        self._audit(ch, at, analyst, "observation.create", "observation", obs_id, None, audit)
        self.observations[obs_id] = row
        self._by_object.setdefault(int(oid), []).append(obs_id)
        with self._columns_lock:
            if int(oid) in self._columns:
                self._columns[int(oid)].append(row)
        ch.objects.add(int(oid))
        ch.observation_id = obs_id
        ch.object_id = int(oid)
        return obs_id

    def add_observation(self, analyst: str, object_id: int | None, camera: str, frame: int, t_us: int,
                        u: float, v: float, estimate: dict, new_object: dict | None = None) -> Change:
        """Store one click (and, when `object_id` is None, the new object it starts, from `new_object`'s kind /
        sign_code / note / nvdb_id) as one action. `estimate` holds ESTIMATE_FIELDS for the pixel."""
        analyst = self._analyst(analyst)
        if not (np.isfinite(u) and np.isfinite(v)):
            raise InputError("the pixel is not finite", where="u, v")
        est = self._clean_estimate(estimate)

        def fn(ch, at):
            oid = object_id
            if oid is None:
                no = new_object or {}
                oid = self._insert_object(ch, at, analyst, no.get("kind", "sign"), no.get("sign_code", ""),
                                          no.get("note", ""), no.get("nvdb_id", ""))
            else:
                self._live_object(oid)
                self._hold_object(oid)
            self._insert_observation(ch, at, analyst, oid, camera, frame, t_us, u, v, est)

        return self._run(fn)

    def add_observations(self, analyst: str, object_id: int, rows: Iterable[dict]) -> Change:
        """Store several observations of live object `object_id` as ONE action (one undo takes them all back).
        Each row: camera, frame, t_us, u, v, `estimate` (ESTIMATE_FIELDS), `source` ("clicked" or "tracked",
        default "tracked") and `score` (NaN / None for none)."""
        analyst = self._analyst(analyst)
        rows = list(rows)
        if not rows:
            raise InputError("nothing to store", where="rows")
        clean = []
        for r in rows:
            u, v = float(r["u"]), float(r["v"])
            if not (np.isfinite(u) and np.isfinite(v)):
                raise InputError("the pixel is not finite", where="u, v")
            source = r.get("source", "tracked")
            if source not in OBSERVATION_SOURCES:
                raise InputError(f"source must be one of {', '.join(OBSERVATION_SOURCES)}", where="source")
            clean.append((str(r["camera"]), int(r["frame"]), int(r["t_us"]), u, v,
                          self._clean_estimate(r["estimate"]), source, r.get("score")))

        def fn(ch, at):
            self._live_object(object_id)
            self._hold_object(object_id)
            ids = [self._insert_observation(ch, at, analyst, object_id, *c) for c in clean]
            ch.observation_id = ids[-1]
            ch.message = f"{len(ids)} observation(s) of #{int(object_id)}"

        return self._run(fn)

    @_writer
    def delete_observation(self, analyst: str, observation_id: int) -> Change:
        analyst = self._analyst(analyst)
        with self._lock:
            obs = self.observations.get(int(observation_id))
            if obs is None or obs.deleted:
                raise InputError(f"observation {observation_id} does not exist (or was deleted)")

            def fn(ch, at):
                self._set_obs(obs, {"deleted": 1})
                self._audit(ch, at, analyst, "observation.delete", "observation", obs.id, {"deleted": 0},
                            {"deleted": 1})
                ch.objects.add(obs.object_id)
                ch.observation_id = obs.id

            return self._run(fn)

    # -- the NVDB worklist's marks ----------------------------------------------------------------------------
    def mark_of(self, nvdb_id) -> NvdbMarkRow | None:
        """The mark row of NVDB sign `nvdb_id` (None when it was never marked; `mark` '' when undone)."""
        key = str(nvdb_id).strip()
        return next((m for m in self.nvdb_marks.values() if m.nvdb_id == key), None)

    def nvdb_mark_map(self) -> dict[str, str]:
        """NVDB id -> mark, of the signs that carry one now."""
        return {m.nvdb_id: m.mark for m in self.nvdb_marks.values() if m.mark}

    @_writer
    def set_nvdb_mark(self, analyst: str, nvdb_id, mark: str, note: str = "") -> Change:
        """Mark NVDB sign `nvdb_id` as `not_present` (looked for, not there) or `skipped`, or clear the mark
        (`mark=''`). One undoable action (`nvdb_mark.update`); a no-op writes nothing."""
        analyst = self._analyst(analyst)
        key = str(nvdb_id).strip()
        if not (key.isascii() and key.isdigit() and len(key) <= 19):  # NVDB ids are 64-bit integers
            raise InputError(f"an NVDB id is a number of at most 19 digits, not {key[:40]!r}", where="nvdb_id")
        if mark not in ("", *NVDB_MARKS):
            raise InputError(f"mark must be one of {', '.join(NVDB_MARKS)} (or empty), not {mark!r}", where="mark")
        with self._lock:
            row = self.mark_of(key)
            if row is not None and row.mark == mark:
                return Change(0)
            if row is None and not mark:
                return Change(0)

            def fn(ch, at):
                nonlocal row
                if row is None:
                    cur = self._db.execute("INSERT INTO nvdb_marks (nvdb_id) VALUES (?)", (key,))
                    row = NvdbMarkRow(int(cur.lastrowid), key, "", "", "")
                    self.nvdb_marks[row.id] = row
                old = {"mark": row.mark, "marked_by": row.marked_by, "marked_at": row.marked_at,
                       "note": row.note}
                new = {"mark": mark, "marked_by": analyst, "marked_at": at, "note": (note or "")[:2000]}
                self._set_mark(row, new)
                self._audit(ch, at, analyst, "nvdb_mark.update", "nvdb_mark", row.id, old,
                            {**new, "nvdb_id": key})
                ch.message = f"NVDB {key}: {mark or 'mark cleared'}"

            return self._run(fn)

    def _set_mark(self, row: NvdbMarkRow, values: dict) -> None:
        values = {k: v for k, v in values.items() if k in NVDB_MARK_COLUMNS}
        cols = ", ".join(f"{k} = ?" for k in values)
        self._db.execute(f"UPDATE nvdb_marks SET {cols} WHERE id = ?", (*values.values(), row.id))
        for k, v in values.items():
            setattr(row, k, v)

    def _set_row(self, entity: str, row, values: dict) -> None:
        {"object": self._set_object, "observation": self._set_obs, "nvdb_mark": self._set_mark}[entity](row, values)

    def _set_obs(self, obs: ObservationRow, values: dict) -> None:
        cols = ", ".join(f"{k} = ?" for k in values)
        self._db.execute(f"UPDATE observations SET {cols} WHERE id = ?", (*values.values(), obs.id))
        for k, v in values.items():
            setattr(obs, k, v)
        self._drop_columns(obs.object_id)

    # -- undo / redo (the rules in geoloc.session.undo) ------------------------------------------------------
    def _replay(self, analyst: str, action_id: int, forward: bool, force: bool = False) -> Change:
        """Revert (forward=False) or repeat (forward=True) action `action_id` as a new action (see
        `geoloc.session.undo.plan_replay` for what it changes and when it refuses). A plan that touches an object
        a reviewer confirmed or rejected raises `ReviewedUndo` unless `force`; forced, the audit log gets a
        `review.overridden` row per such object in the same action."""
        plan, kept = plan_replay(self, action_id, forward)
        reviewed = reviewed_in_plan(self, plan)
        tag = "redo" if forward else "undo"
        if reviewed and not force:
            names = ", ".join(f"#{oid} is {status}" for oid, status in reviewed)
            raise ReviewedUndo(f"{tag} would change reviewed work ({names}): reopen it first, or {tag} anyway",
                               reviewed)
        links = {"undo_of": None if forward else action_id, "redo_of": action_id if forward else None}

        def fn(ch, at):
            for oid, status in reviewed:
                self._audit(ch, at, analyst, "review.overridden", "object", oid, {"review_status": status},
                            {"by": tag}, **links)
            for what, entity, row, before, values in plan:
                self._set_row(entity, row, values)
                self._audit(ch, at, analyst, f"{tag}:{what}", entity, row.id, before, values, **links)
                if entity == "object":
                    ch.objects.add(row.id)
                elif entity == "observation":
                    ch.objects.add(row.object_id)
            ch.message = "; ".join([", ".join(sorted({w for w, *_ in plan}))]
                                   + [f"#{oid} stays: it has {n} other observation(s)" for oid, n in kept])
            for w, *_ in plan:
                ch.replayed[w] = ch.replayed.get(w, 0) + 1
            ch.kept = list(kept)

        return self._run(fn)

    @_writer
    def undo(self, analyst: str, force: bool = False) -> Change:
        """Revert `analyst`'s last action (that is not undone yet) by writing the inverse change. Raises
        `ReviewedUndo` when that would change a confirmed or rejected object, unless `force`."""
        analyst = self._analyst(analyst)
        with self._lock:
            done, _ = undo_stacks(self._db, analyst)
            if not done:
                raise UndoError("nothing of yours to undo")
            return self._replay(analyst, done[-1], forward=False, force=force)

    @_writer
    def redo(self, analyst: str, force: bool = False) -> Change:
        analyst = self._analyst(analyst)
        with self._lock:
            _, undone = undo_stacks(self._db, analyst)
            if not undone:
                raise UndoError("nothing of yours to redo")
            return self._replay(analyst, undone[-1], forward=True, force=force)

    # -- estimates -------------------------------------------------------------------------------------------
    @_writer
    def recompute(self, analyst: str, locate_fn: Callable[[pd.DataFrame], dict], key: str,
                  reason: str = "") -> Change | None:
        """Recompute every observation's estimate from its stored pixel with `locate_fn(df)` (df columns id,
        camera, frame, t_us, u, v -> dict of ESTIMATE_FIELDS arrays) and remember `key` (what the estimates were
        computed with). Pixels are never touched. Returns None when `key` is already current."""
        with self._lock:
            if self.meta("estimates_key") == key:
                return None
            redo = self._recomputed(locate_fn)
            return self._run(lambda ch, at: self._write_recomputed(ch, at, analyst, redo, key, reason))

    def _recomputed(self, locate_fn: Callable[[pd.DataFrame], dict]) -> tuple[list, list]:
        """(observations, rows to UPDATE) of every observation located again by `locate_fn` (see `recompute`)."""
        obs = list(self.observations.values())
        df = pd.DataFrame({
            "id": [o.id for o in obs], "camera": [o.camera for o in obs],
            "frame": np.array([o.frame for o in obs], dtype=np.int64),
            "t_us": np.array([o.t_us for o in obs], dtype=np.int64),
            "u": np.array([o.u for o in obs], dtype=float), "v": np.array([o.v for o in obs], dtype=float)})
        est = locate_fn(df) if len(df) else {k: [] for k in ESTIMATE_FIELDS}

        def clean(x):
            if isinstance(x, (float, np.floating)):
                return None if not np.isfinite(x) else float(x)
            return x

        return obs, [tuple(clean(est[k][i]) for k in ESTIMATE_FIELDS) + (o.id,) for i, o in enumerate(obs)]

    def _write_recomputed(self, ch: Change, at: str, analyst: str, redo: tuple[list, list], key: str,
                          reason: str) -> None:
        """Inside a write: store `_recomputed`'s estimates and `key`, audited as estimates.recompute."""
        obs, rows = redo
        old_key = self.meta("estimates_key")
        self._db.executemany(
            f"UPDATE observations SET {', '.join(f'{k} = ?' for k in ESTIMATE_FIELDS)} WHERE id = ?", rows)
        self._put_meta("estimates_key", key)
        self._audit(ch, at, analyst or "system", "estimates.recompute", "session", None,
                    {"key": old_key}, {"key": key, "reason": reason, "n_observations": len(rows)})
        nan = float("nan")
        for r, o in zip(rows, obs, strict=True):
            for k, x in zip(ESTIMATE_FIELDS, r[:-1], strict=True):
                setattr(o, k, nan if x is None else x)
        with self._columns_lock:
            self._columns = {}
        ch.objects.update(o.object_id for o in obs)

    @_writer
    def change_settings(self, analyst: str, what: str, old: dict, new: dict, settings: dict,
                        locate_fn: Callable[[pd.DataFrame], dict], key: str, reason: str = "",
                        undo_of: int | None = None, redo_of: int | None = None,
                        check: Callable[[dict | None], None] | None = None) -> Change:
        """Change the settings the stored estimates are computed with, in one transaction (all of it or
        nothing): the audit row `what` (old -> new; an "undo:" / "redo:" one names the action it reverts or
        repeats), `settings` (their `STORE_SETTINGS`) kept in the store, and every estimate recomputed from its
        stored pixel with `locate_fn` for `key` (as `recompute`; skipped when `key` is current). `check(stored)`
        sees the stored settings as they are just before the write (another process may have changed them: on
        PostgreSQL this runs under the session's lock, the mirror brought up to date) and raises to refuse."""
        analyst = self._analyst(analyst)
        keep = {k: settings[k] for k in STORE_SETTINGS if settings.get(k) is not None}
        with self._lock:
            if check is not None:
                check(self.stored_settings)
            redo = None if self.meta("estimates_key") == key else self._recomputed(locate_fn)

            def fn(ch, at):
                self._audit(ch, at, analyst, what, "session", None, old, new, undo_of=undo_of, redo_of=redo_of)
                self._put_meta(SETTINGS_META, _json(keep))
                if redo is not None:
                    self._write_recomputed(ch, at, analyst, redo, key, reason)
                if undo_of is not None or redo_of is not None:
                    ch.replayed[what.split(":")[-1]] = 1

            ch = self._run(fn)
            if keep != self.stored_settings:
                self.stored_settings = keep
                self.settings_version += 1
            return ch

    def log_event(self, analyst: str, what: str, detail: dict | None = None) -> Change:
        """Record something that changes nothing in the store (an export, ...) in the audit log."""
        analyst = self._analyst(analyst)
        return self._run(lambda ch, at: self._audit(ch, at, analyst, what, "session", None, None, detail or {}))

    def log_settings(self, analyst: str, old: dict, new: dict) -> Change:
        """Record a settings change (session.json) in the audit log."""
        analyst = self._analyst(analyst)
        return self._run(lambda ch, at: self._audit(ch, at, analyst, "settings.update", "session", None, old,
                                                    new))

    # -- queries ----------------------------------------------------------------------------------------------
    def live_objects(self) -> list[ObjectRow]:
        return [o for o in self.objects.values() if not o.deleted]

    def observations_of(self, object_id: int, include_deleted: bool = False) -> list[ObservationRow]:
        out = [self.observations[i] for i in self._by_object.get(int(object_id), [])]
        return out if include_deleted else [o for o in out if not o.deleted]

    def observation_columns(self, object_id: int) -> Mapping[str, np.ndarray]:
        """The live observations of object `object_id` as read-only numpy columns (`ObservationColumns.FIELDS`,
        id order), kept up to date as clicks are added: the per-click reads of fusion and drawing cost no loop over
        the object's observations."""
        return self.observation_columns_of((object_id,))[int(object_id)]

    def observation_columns_of(self, object_ids: Iterable[int]) -> dict[int, Mapping[str, np.ndarray]]:
        """`observation_columns` of each of `object_ids`, in one hold of the columns' lock (a read model takes
        those of every live object at once: each costs a dict look-up once it is made, so a click costs the same
        however many objects the session has)."""
        out = {}
        with self._columns_lock:  # not the store's lock: a slow commit must not hold up drawing
            for oid in object_ids:
                oid = int(oid)
                cols = self._columns.get(oid)
                if cols is None:
                    cols = self._columns[oid] = ObservationColumns(self.observations_of(oid))
                out[oid] = cols.columns()
        return out

    def _drop_columns(self, object_id: int) -> None:
        with self._columns_lock:
            self._columns.pop(int(object_id), None)

    def latest_observations_of(self, object_id: int, n: int) -> list[ObservationRow]:
        """The `n` newest live observations of an object, newest first (without reading the older ones)."""
        out: list[ObservationRow] = []
        for i in reversed(self._by_object.get(int(object_id), [])):
            o = self.observations[i]
            if not o.deleted:
                out.append(o)
                if len(out) == n:
                    break
        return sorted(out, key=lambda o: -o.id)

    def live_observations(self) -> list[ObservationRow]:
        return [o for o in self.observations.values()
                if not o.deleted and not self.objects[o.object_id].deleted]

    def observations_frame(self, object_ids: Iterable[int] | None = None) -> pd.DataFrame:
        """Live observations (of `object_ids`, default all) as a `locate()`-style estimates DataFrame."""
        if object_ids is not None:
            ids = [oid for oid in object_ids if oid in self.objects and not self.objects[oid].deleted]
            if ids and len(ids) <= 8:  # a click's object or a few: their kept columns, no loop over their rows
                return observations_table(self.observation_columns_of(ids).values())
            obs = [o for oid in ids for o in self.observations_of(oid)]
        else:
            obs = self.live_observations()
        cols = {
            "observation_id": [o.id for o in obs], "object_id": [o.object_id for o in obs],
            "camera": [o.camera for o in obs], "frame": [o.frame for o in obs], "t_us": [o.t_us for o in obs],
            "u": [o.u for o in obs], "v": [o.v for o in obs], "analyst": [o.analyst for o in obs],
            "status": [o.status or "" for o in obs], "source": [o.source for o in obs],
            "score": np.array([o.score for o in obs], dtype=float),
        }
        for k in ESTIMATE_FIELDS[1:]:
            cols[k] = np.array([getattr(o, k) for o in obs], dtype=float)
        df = pd.DataFrame(cols)
        df["sigma_m"] = np.sqrt(df["cov_ee"] + df["cov_nn"])
        return df

    def audit_analyst(self, audit_id: int) -> str | None:
        r = self._db.execute("SELECT analyst FROM audit WHERE id = ?", (int(audit_id),)).fetchone()
        return None if r is None else str(r[0])

    def counts(self) -> dict:
        """Live objects, live observations and audit rows of what is committed, from the mirror (cached until the
        next change). Never a query, and never a wait for the store's lock: a status line asks for them, and it
        must answer while the database is gone (or a write waits for it). While a write is under way its rows are
        in the mirror before they are committed, so the counts of the last commit are given then."""
        version = self.version
        cached = self._counts
        if cached is not None and cached[0] == version:
            return dict(cached[1])
        if not self._lock.acquire(blocking=False):
            if cached is not None:
                return dict(cached[1])
            return self._count_mirror()  # (only before the first count: a write already under way)
        try:
            c = self._count_mirror()
            self._counts = (self.version, c)
        finally:
            self._lock.release()
        return dict(c)

    def _count_mirror(self) -> dict:
        objects = dict(self.objects)
        obs = list(self.observations.values())
        return {"objects": sum(1 for o in objects.values() if not o.deleted),
                "observations": sum(1 for o in obs if not o.deleted and o.object_id in objects
                                    and not objects[o.object_id].deleted),
                "audit": self._n_audit}


# ------------------------------------------------------------------------------------------------ opening


def open_session(session, readonly: bool = False, db: str | None = None) -> Session:
    """A Session from a session folder, a session.sqlite path, a postgresql:// URL, or a Session (returned as
    is); `db` (a postgresql:// URL) keeps the store there instead of the folder's session.sqlite."""
    if isinstance(session, Session):
        return session
    if db:
        return Session(db, readonly=readonly)
    if is_db_url(session):
        return Session(session, readonly=readonly)
    p = Path(session)
    if p.is_dir() or p.suffix != ".sqlite":
        p = sqlite_path(p)
    return Session(p, readonly=readonly)
