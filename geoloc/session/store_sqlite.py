"""The SQLite dialect of the session store: `SqliteSession`, a session.sqlite file.

One process writes (the annotator server; a second one is refused by `SessionLock`), every write is one
BEGIN IMMEDIATE ... COMMIT in WAL mode with synchronous=FULL, and readers (the CLI) may read at any time. A
read-only open creates nothing beside the file (`readonly_uri`), and a store that cannot be a session store is
refused before anything is touched (`check_store`). The shared logic is `geoloc.session.store.Session`.
"""

from __future__ import annotations

import os
import sqlite3
from pathlib import Path

import pandas as pd

from geoloc.errors import InputError
from geoloc.session.errors import store_error, store_problem
from geoloc.session.schema import MIGRATIONS, SCHEMA_VERSION, now_iso
from geoloc.session.store import Session
from geoloc.session.url import is_db_url

__all__ = ["SQLITE_HEADER", "SqliteSession", "check_store", "readonly_uri"]


class SqliteSession(Session):
    """A session.sqlite (WAL, synchronous=FULL), written by this process only."""

    @classmethod
    def handles(cls, db_path) -> bool:
        return not is_db_url(db_path)

    def _open(self, db_path) -> None:
        self._errors = (sqlite3.Error, OSError)
        readonly = self.readonly
        self.path = Path(db_path)
        # before connecting: a refused store gets no -wal, -shm or new file beside it
        check_store(self.path, must_exist=readonly)
        if readonly:
            try:
                self._db = sqlite3.connect(readonly_uri(self.path), uri=True, check_same_thread=False)
            except sqlite3.Error as exc:
                raise self._open_error(exc) from None
        else:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
            except (OSError, sqlite3.Error) as exc:
                raise self._open_error(exc) from None
        self._db.row_factory = sqlite3.Row
        try:
            if not readonly:
                self._db.execute("PRAGMA journal_mode=WAL")
                self._db.execute("PRAGMA synchronous=FULL")
                self._db.execute("PRAGMA foreign_keys=ON")
            self._migrate()
            self._load()
        except (sqlite3.Error, OSError) as exc:
            self._db.close()
            raise self._open_error(exc) from None

    def _open_error(self, exc: BaseException) -> InputError:
        """Opening for writing failed: say why in one line (disk full, read-only folder, not a store)."""
        if not self.readonly and store_error(exc).kind in ("full", "readonly"):
            return InputError(f"cannot open the session store for writing: {store_problem(exc)}", str(self.path))
        if not self.readonly and "unable to open database file" in str(exc):
            if self.path.parent.is_dir() and not os.access(self.path.parent, os.W_OK):
                return InputError("cannot open the session store for writing: the session folder is read-only",
                                  str(self.path))
            return InputError(f"cannot open the session store for writing ({exc})", str(self.path))
        return InputError(f"not a readable session store ({exc})", str(self.path))

    @property
    def location(self):
        return self.path

    @property
    def shared(self) -> bool:
        return False

    # -- schema ---------------------------------------------------------------------------------------
    @property
    def schema_version(self) -> int:
        return int(self._db.execute("PRAGMA user_version").fetchone()[0])

    def _migrate(self) -> None:
        have = self._db.execute("PRAGMA user_version").fetchone()[0]
        if not self._needs_migration(have):
            return
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                for v in range(have + 1, SCHEMA_VERSION + 1):
                    for stmt in MIGRATIONS[v]:
                        self._db.execute(stmt)
                    self._db.execute(f"PRAGMA user_version = {v}")
                if have == 0:
                    self._db.execute("INSERT INTO meta VALUES ('created', ?)", (now_iso(),))
                self._put_meta("schema_version", str(SCHEMA_VERSION))
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise

    def _put_meta(self, key: str, value: str) -> None:
        self._db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, value))

    # -- transactions -----------------------------------------------------------------------------------
    def _begin_write(self) -> None:
        self._db.execute("BEGIN IMMEDIATE")

    def _next_action(self) -> int:
        if self._last_action is None:  # one scan per open; we are the only writer (SessionLock)
            self._last_action = int(self._db.execute("SELECT COALESCE(MAX(action_id), 0) FROM audit").fetchone()[0])
        return self._last_action + 1

    def _commit_write(self, ch) -> None:
        self._db.execute("COMMIT")

    def _recover(self) -> None:
        """After a failed write: end the transaction if SQLite has not, and make the mirror what the file holds."""
        try:
            if self._db.in_transaction:
                self._db.execute("ROLLBACK")
        except sqlite3.Error:
            pass  # the file is still what was last committed; reloading below reads that
        try:
            self._load()
            self._stale = False
        except (sqlite3.Error, OSError):
            self._stale = True  # reloaded before the next write
        self.version += 1  # the mirror changed back: UIs that poll redraw

    # -- queries ----------------------------------------------------------------------------------------------
    def audit_log(self) -> pd.DataFrame:
        return pd.read_sql_query("SELECT * FROM audit ORDER BY id", self._db)


# ------------------------------------------------------------------------------------------------ opening


SQLITE_HEADER = b"SQLite format 3\x00"


def readonly_uri(path) -> str:
    """The `file:` URI that opens an SQLite store read-only and creates nothing beside it. With no -wal or -shm
    beside it (a store closed cleanly: all of it is in the file) `immutable`; with them (a store in use, or one
    whose writer was killed, its last commits still in the WAL) `mode=ro`, which reads through them. Plain
    `mode=ro` on a WAL store creates the -wal and -shm it lacks."""
    p = Path(path).resolve()
    if p.with_name(p.name + "-wal").exists() or p.with_name(p.name + "-shm").exists():
        return f"{p.as_uri()}?mode=ro"
    return f"{p.as_uri()}?mode=ro&immutable=1"


def check_store(path, must_exist: bool = True) -> None:
    """Refuse, with an `InputError` of one line, a session.sqlite that cannot be opened as a session store:
    missing (`must_exist`; beside a session.json that is a damaged session), empty (0 bytes), not an SQLite file,
    truncated or damaged (SQLite's quick_check), or written by a newer program. Reads only: a refusal leaves the
    folder exactly as it was (the annotator checks before it takes the session lock)."""
    path = Path(path)
    if not path.exists():
        if not must_exist:
            return
        if path.with_name("session.json").is_file():
            raise InputError("damaged session: session.json is here but its store session.sqlite is missing "
                             "(restore it from a backup; a session kept in PostgreSQL is opened with --db)",
                             str(path))
        raise InputError("no session store here", str(path))
    if not path.is_file():
        raise InputError("not a session store (not a regular file)", str(path))
    try:
        with open(path, "rb") as f:
            head = f.read(len(SQLITE_HEADER))
    except OSError as exc:
        raise InputError(f"cannot read the session store: {store_problem(exc)}", str(path)) from None
    if not head:
        raise InputError("damaged session: session.sqlite is empty (0 bytes: a copy or a disk that failed?); "
                         "restore it from a backup", str(path))
    if head != SQLITE_HEADER:
        raise InputError("not a readable session store (not an SQLite database)", str(path))
    try:
        con = sqlite3.connect(readonly_uri(path), uri=True)
        try:
            have = int(con.execute("PRAGMA user_version").fetchone()[0])
            if have > SCHEMA_VERSION:
                raise InputError(f"written by a newer program (schema {have}, this one knows up to "
                                 f"{SCHEMA_VERSION}); update geoloc", str(path))
            problem = con.execute("PRAGMA quick_check(1)").fetchone()[0]
        finally:
            con.close()
    except sqlite3.Error as exc:
        problem = str(exc)
    if problem != "ok":
        problem = " ".join(str(problem).split())  # quick_check's report has several lines
        raise InputError(f"damaged session store ({problem[:200]}: truncated or corrupted?); restore it from a "
                         "backup", str(path))
