"""The PostgreSQL dialect of the session store: `PgSession`, a session kept in a database, for a team.

The same tables, rules (plpgsql triggers) and migration steps as session.sqlite (`geoloc.session.pg` holds the
SQL, the connection and the NOTIFY listener). Several processes write one session (no session.lock): action ids
come from a sequence, clicks run side by side, edits go one at a time (an advisory lock, `_checked_write`), and
each process's mirror follows the others' commits (`_sync`, woken by LISTEN/NOTIFY); a lost server is
"reconnecting" until it is back. The shared logic is `geoloc.session.store.Session`; psycopg is imported only when
such a store is opened.
"""

from __future__ import annotations

import os

import numpy as np
import pandas as pd

from geoloc.errors import InputError
from geoloc.session.errors import StoreError
from geoloc.session.schema import (
    NVDB_MARK_COLUMNS,
    OBJECT_COLUMNS,
    OBSERVATION_COLUMNS,
    SCHEMA_VERSION,
    CommentRow,
    NvdbMarkRow,
    ObjectRow,
    ObservationRow,
    now_iso,
)
from geoloc.session.store import SETTINGS_WHATS, Change, Session
from geoloc.session.url import is_db_url

__all__ = ["PgSession"]


class PgSession(Session):
    """A session in a PostgreSQL database (`Session("postgresql://...")`), written by several processes."""

    STALE = ("offline", "the session database cannot be read now")

    @classmethod
    def handles(cls, db_path) -> bool:
        return is_db_url(db_path)

    def _open(self, db_path) -> None:
        from geoloc.session import pg  # psycopg is loaded only for a PostgreSQL store

        self._pgmod = pg
        self._errors = (pg.psycopg.Error, OSError)
        self._untold: set[int] = set()  # objects others changed, not yet told to external_listeners
        self._told_settings = 0  # the `settings_version` the external listeners last heard of
        self.url = str(db_path)
        self.path = pg.redact(self.url)
        try:
            self._db = pg.PgConnection(self.url, self.readonly)
        except pg.psycopg.Error as exc:
            raise InputError(f"cannot connect to the session database ({pg.first_line(exc)})", self.path) from None
        try:
            self._migrate()
            self._load()
            if not self.readonly:
                self.gis_problem = pg.create_gis_views(self._db)
        except pg.psycopg.Error as exc:
            self._db.close()
            raise InputError(f"not a usable session database ({pg.first_line(exc)})", self.path) from None
        self.connection_state = "connected"
        self._token = f"{os.getpid()}.{id(self)}"
        self._listener = None
        if not self.readonly:
            self._listener = pg.Listener(self.url, self._db.schema, self._token, self._on_notice, self._on_lost,
                                         self._on_back)
            self._listener.start()
            self._listener.listening.wait(10)

    @property
    def location(self):
        return self.url

    @property
    def shared(self) -> bool:
        return True

    def _load(self) -> None:
        # first: rows changed while reading below are read again by the next _sync (idempotent)
        self._sync_xmin = self._db.execute("SELECT pg_snapshot_xmin(pg_current_snapshot())::text").fetchone()[0]
        self._seen_ids: dict[int, int] = {}
        super()._load()

    def close(self) -> None:
        if self._listener is not None:
            self._listener.stop()
        super().close()

    # -- schema ---------------------------------------------------------------------------------------
    @property
    def schema_version(self) -> int:
        return self._schema_have()

    def _schema_have(self) -> int:
        """The schema version in `geoloc_schema` (0: a database without the session's tables)."""
        t = self._db.execute("SELECT to_regclass(quote_ident(current_schema()) || '.geoloc_schema')").fetchone()[0]
        if t is None:
            return 0
        return int(self._db.execute("SELECT COALESCE(MAX(version), 0) FROM geoloc_schema").fetchone()[0])

    def _migrate(self) -> None:
        pg = self._pgmod
        have = self._schema_have()
        if not self._needs_migration(have):
            return
        with self._lock:
            self._db.execute("BEGIN")
            try:
                self._db.execute(pg.LOCK_SQL)  # two processes opening a new database at once: one migrates
                self._db.execute(pg.SCHEMA_TABLE)
                have = self._schema_have()
                for v in range(have + 1, SCHEMA_VERSION + 1):
                    for stmt in pg.PG_MIGRATIONS[v]:
                        self._db.execute(stmt)
                if have < SCHEMA_VERSION:
                    self._db.execute("DELETE FROM geoloc_schema")
                    self._db.execute("INSERT INTO geoloc_schema VALUES (?)", (SCHEMA_VERSION,))
                    if have == 0:
                        self._db.execute("INSERT INTO meta VALUES ('created', ?)", (now_iso(),))
                    self._put_meta("schema_version", str(SCHEMA_VERSION))
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise

    def _put_meta(self, key: str, value: str) -> None:
        self._db.execute("INSERT INTO meta VALUES (?, ?) ON CONFLICT (key) DO UPDATE SET value = EXCLUDED.value",
                         (key, value))

    # -- transactions: several writers, the mirror following the others, reconnecting -----------------------------
    def _checked_write(self, method, *args, **kwargs):
        if self.readonly or self._tx_open:
            return method(self, *args, **kwargs)
        with self._lock:
            try:
                self._begin_tx(locked=True)
            except BaseException as exc:
                self._failed(exc)
            try:
                return method(self, *args, **kwargs)
            finally:
                if self._tx_open:
                    self._end_read()

    def _begin_write(self) -> None:
        self._begin_tx(locked=False)

    def _next_action(self) -> int:
        return self._next_action_id  # several processes write: the database hands out action ids (taken at BEGIN)

    def _begin_tx(self, locked: bool) -> None:
        """BEGIN and the action id this write will use, in one round trip; `locked` (writes that check the mirror
        first, see `_writer`): with the session's advisory lock, and the mirror brought up to date with what others
        committed. A connection found dead is reopened once (nothing was sent yet)."""
        pg = self._pgmod
        if self._tx_open:
            return
        for attempt in (0, 1):
            try:
                if self._db.broken:
                    self._reconnect()
                self._next_action_id = int(self._db.execute(pg.BEGIN_LOCKED_SQL if locked else pg.BEGIN_SQL)
                                           .fetchone()[0])
                break
            except pg.psycopg.Error as exc:
                if attempt or not pg.is_connection_error(exc):
                    raise
                self._reconnect()
        self._tx_open = True
        if locked:
            self._sync()  # what it brings in is told by the listener (it hears the NOTIFY of those changes too)

    def _commit_write(self, ch: Change | None) -> None:
        pg = self._pgmod
        try:
            if ch is not None and ch.audit_ids:  # the NOTIFY reaches the other processes' listeners at COMMIT
                self._db.execute(self._db.notify_commit(self._token))
            else:
                self._db.execute("COMMIT")
        except pg.psycopg.Error as exc:
            self._tx_open = False
            if ch is None or not pg.is_connection_error(exc):
                raise
            # the answer to COMMIT was lost: it may have been saved. Look, once connected again.
            self._reconnect()
            r = self._db.execute("SELECT 1 FROM audit WHERE action_id = ? LIMIT 1", (ch.action_id,)).fetchone()
            if r is None:
                raise
        self._tx_open = False
        if ch is not None and ch.audit_ids and self._db.last_xid is not None:  # not to be read back by _sync
            for aid in ch.audit_ids:
                self._seen_ids[aid] = self._db.last_xid

    def _wrote(self) -> None:
        self.connection_state = "connected"

    def _missing_object(self, object_id: int) -> ObjectRow | None:
        if not self._tx_open:
            return None
        self._sync()  # made by another process a moment ago
        return self.objects.get(int(object_id))

    def _hold_object(self, object_id: int) -> None:
        """PostgreSQL, a click on an existing object (no advisory lock): the object row is held FOR SHARE until
        COMMIT, so a delete in another process waits for the click, or came first and the click is refused."""
        r = self._db.execute("SELECT deleted FROM objects WHERE id = ? FOR SHARE", (int(object_id),)).fetchone()
        if r is None or r[0]:
            raise InputError(f"object #{object_id} does not exist (or was deleted)", where="object_id")

    def _end_read(self) -> None:
        """End a write transaction in which nothing was written (a no-op or a refused input)."""
        self._tx_open = False
        try:
            self._db.execute("ROLLBACK")
        except self._pgmod.psycopg.Error:
            pass

    def _recover(self) -> None:
        """After a failed write: roll back (a dead connection is reopened), and reload the mirror."""
        pg = self._pgmod
        self._tx_open = False
        try:
            if self._db.in_transaction and not self._db.broken:
                self._db.execute("ROLLBACK")
        except pg.psycopg.Error:
            pass
        try:
            if self._db.broken:
                self._reconnect()
            self._load()
            self._stale = False
        except (pg.psycopg.Error, StoreError):
            self._stale = True
        self.version += 1

    def _reconnect(self) -> None:
        """A new connection for the writes, or StoreError("offline") while the server cannot be reached."""
        pg = self._pgmod
        self._db.close()
        self._tx_open = False
        try:
            self._db = pg.PgConnection(self.url, self.readonly)
        except pg.psycopg.Error as exc:
            self.connection_state = "reconnecting"
            raise StoreError("offline", pg.first_line(exc)) from None

    def _sync(self) -> set[int]:
        """Bring the mirror up to date with what others committed since the last look: reload the rows their audit
        rows name. Returns the ids of the objects concerned.

        Writers run side by side, so audit ids do not arrive in order; each audit row carries the id of the
        transaction that wrote it (`xid`), and every transaction older than a snapshot's xmin has ended: rows of
        such transactions that were not there at the last look never come. So: read the rows with xid >= the last
        look's xmin, skip those already seen, and remember the new xmin."""
        got = self._db.execute(
            "WITH s AS (SELECT pg_snapshot_xmin(pg_current_snapshot()) AS xmin) "
            "SELECT s.xmin::text, a.id, a.what, a.entity, a.entity_id, a.xid::text "
            "FROM s LEFT JOIN audit a ON a.xid >= ?::xid8 ORDER BY a.id", (self._sync_xmin,)).fetchall()
        xmin = int(got[0][0])
        seen = self._seen_ids
        rows = [r[1:5] for r in got if r[1] is not None and r[1] not in seen]
        self._n_audit += len(rows)
        for r in got:
            if r[1] is not None:
                seen[r[1]] = int(r[5])
        self._seen_ids = {i: x for i, x in seen.items() if x >= xmin}
        self._sync_xmin = str(xmin)
        if not rows:
            return set()
        if any(r[1] == "estimates.recompute" for r in rows):
            self._load()  # the settings too
            self.version += 1
            self._untold |= set(self.objects)
            return set(self.objects)
        if any(entity == "session" and what.split(":")[-1] in SETTINGS_WHATS for _id, what, entity, _e in rows):
            self._load_settings()  # told by `_on_notice` when they changed (settings_version)
        ids: dict[str, set[int]] = {"object": set(), "observation": set(), "comment": set(), "nvdb_mark": set()}
        for _id, _what, entity, eid in rows:
            if entity in ids and eid is not None:
                ids[entity].add(int(eid))
        changed: set[int] = set()
        if ids["object"]:
            for r in self._db.execute(f"SELECT {', '.join(OBJECT_COLUMNS)} FROM objects WHERE id = ANY(?)",
                                      (sorted(ids["object"]),)):
                row = ObjectRow(*r)
                if row.id not in self.objects:
                    self._by_object.setdefault(row.id, [])
                self.objects[row.id] = row  # a new record (frozen): a reader keeps the one it was given
                changed.add(row.id)
        if ids["observation"]:
            nan = float("nan")
            for r in self._db.execute(
                    f"SELECT {', '.join(OBSERVATION_COLUMNS)} FROM observations WHERE id = ANY(?)",
                    (sorted(ids["observation"]),)):
                row = ObservationRow(*[nan if (x is None and i >= 11) else x for i, x in enumerate(r)])
                have = self.observations.get(row.id)
                if have is None:
                    self.observations[row.id] = row
                    self._by_object.setdefault(row.object_id, []).append(row.id)
                else:
                    have.__dict__.update(row.__dict__)
                self._drop_columns(row.object_id)
                changed.add(row.object_id)
        if ids["comment"]:
            for r in self._db.execute("SELECT id, object_id, at, author, kind, text FROM comments WHERE id = ANY(?)",
                                      (sorted(ids["comment"]),)):
                thread = self.comments.setdefault(int(r[1]), [])
                if all(c.id != r[0] for c in thread):
                    thread.append(CommentRow(*r))
                    thread.sort(key=lambda c: (c.at, c.id))
                changed.add(int(r[1]))
        if ids["nvdb_mark"]:
            for r in self._db.execute(f"SELECT {', '.join(NVDB_MARK_COLUMNS)} FROM nvdb_marks WHERE id = ANY(?)",
                                      (sorted(ids["nvdb_mark"]),)):
                self.nvdb_marks[int(r[0])] = NvdbMarkRow(*r)
        self._counts = None
        self.version += 1
        self._untold |= changed
        return changed

    def _on_notice(self) -> None:
        """The listener heard another process commit: follow it now (a write under way syncs by itself)."""
        with self._lock:
            if not self._tx_open and not self._db.broken:
                try:
                    self._sync()
                except self._pgmod.psycopg.Error:
                    pass
            told, self._untold = self._untold, set()
            settings = self.settings_version != self._told_settings
            self._told_settings = self.settings_version
        if told or settings:
            self._tell(told)

    def _on_lost(self) -> None:
        self.connection_state = "reconnecting"
        self.write_problem = StoreError("offline", "the connection to the session database was lost")
        self.version += 1
        self._tell(set())

    def _on_back(self) -> None:
        with self._lock:
            try:
                self._reconnect()
                self._load()
                self._stale = False
            except (StoreError, self._pgmod.psycopg.Error):
                return
            self.connection_state = "connected"
            self.write_problem = None
            self.version += 1
        self._tell(set(self.objects))

    # -- derived data for GIS ---------------------------------------------------------------------------------------
    def publish_nvdb_matches(self, matches: pd.DataFrame) -> bool:
        """PostgreSQL with PostGIS views: replace the table behind `gis_nvdb_matches` with `matches` (the
        `matched` and `missing_in_nvdb` rows of `geoloc.matching.match_estimates`). Derived data, not audited; a
        failure is left for the next publish. False when there is nowhere to publish."""
        if self.readonly or self.gis_problem:
            return False
        pg = self._pgmod
        at = now_iso()

        def val(r, k):
            x = r.get(k)
            if x is None or (isinstance(x, float) and not np.isfinite(x)) or x is pd.NA:
                return None
            if k == "nvdb_codes" and not isinstance(x, str):
                return " + ".join(sorted(str(c) for c in x)) if hasattr(x, "__iter__") else str(x)
            if k in ("nvdb_id", "sign_code"):
                return str(x)
            if k == "code_match":
                return bool(x)
            if k in ("object_id", "n_obs"):
                return int(x)
            return float(x) if k not in ("outcome",) else str(x)

        rows = []
        for r in matches.to_dict("records"):
            if val(r, "object_id") is None or val(r, "measured_e") is None or val(r, "measured_n") is None:
                continue
            rows.append(tuple(val(r, k) for k in pg.MATCH_COLUMNS[:-1]) + (at,))
        cols = ", ".join(pg.MATCH_COLUMNS)
        with self._lock:
            try:
                self._db.execute("BEGIN; LOCK TABLE gis_nvdb_match_rows IN EXCLUSIVE MODE; "
                                 "DELETE FROM gis_nvdb_match_rows")
                if rows:
                    self._db.executemany(f"INSERT INTO gis_nvdb_match_rows ({cols}) VALUES "
                                         f"({', '.join('?' * len(pg.MATCH_COLUMNS))})", rows)
                self._db.execute("COMMIT")
                return True
            except pg.psycopg.Error:
                self._end_read()
                return False

    # -- queries ----------------------------------------------------------------------------------------------
    def audit_log(self) -> pd.DataFrame:
        # pandas reads only sqlite3 and SQLAlchemy connections; the columns of SQLite's audit table
        cur = self._db.execute("SELECT id, action_id, at, analyst, what, entity, entity_id, old, new, undo_of, "
                               "redo_of FROM audit ORDER BY id")
        return pd.DataFrame.from_records(cur.fetchall(), columns=[d.name for d in cur.description],
                                         coerce_float=True)
