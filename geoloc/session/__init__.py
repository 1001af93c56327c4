"""The annotation session store: analysts' objects and clicks on one recording, in SQLite (or PostgreSQL), never lost.

A session is a folder:

    session.json     where the recording lives and the settings (mode, latency_ms); written atomically
    session.sqlite   the store (SQLite, WAL mode, synchronous=FULL), read by `geoloc report --session`
    session.lock     held by the one server that has the session open (PID + host inside)

Tables (schema version `SCHEMA_VERSION`, in `PRAGMA user_version`; `MIGRATIONS` bring older files up to date):

- `objects`: id, kind (sign | marker), sign_code, note, created, created_by, deleted, and the review columns
  review_status (draft | needs_review | confirmed | rejected), review_reason, reviewed_by, reviewed_at.
- `observations`: id, object_id, camera, frame, t_us, u, v (the stored pixel, DriveWorks convention), analyst,
  created, deleted, and the estimate derived from the pixel (status, lat, lon, distance_m, range_m, cov_ee,
  cov_en, cov_nn), `source` (clicked | tracked: a proposal of `geoloc.assist` the analyst accepted, schema 4) and
  its `score` (NULL for a click). Triggers refuse any change of a stored pixel, source or score; estimates are
  recomputed from the pixels
  (`Session.recompute`) when the calibration, the track or the settings change.
- `audit`: append-only (triggers refuse UPDATE and DELETE): who, when, what, entity, old and new values as JSON.
  Rows of one user action share an `action_id`; undo and redo are new rows (`undo_of` / `redo_of` name the
  action they revert or repeat), so history is never rewritten.
- `comments`: append-only (triggers refuse UPDATE and DELETE): id, object_id, at, author, kind (`comment`, or the
  review action it came with: `reject`, `send_back`, ...), text. The thread of an object is its comments by time.
- `nvdb_marks` (schema 5): what the NVDB worklist said of an NVDB sign that no object is linked to: id, nvdb_id,
  mark (not_present | skipped | '' after an undo), marked_by, marked_at, note. Objects gain `nvdb_id` (the NVDB
  sign the analyst linked them to from the worklist; '' when not linked).
- `meta`: key/value (created, estimates_key, ...).

Every change is one transaction (BEGIN IMMEDIATE ... COMMIT) and is on disk when the method returns; callers show
"saved" only after that. Deleting is a flag (`deleted = 1`), so every delete can be undone.

Concurrency: one process writes (the annotator server; a second one is refused by `SessionLock`); inside it all
writes are serialised by a lock, and readers (the CLI) may read at any time thanks to WAL.
`Session` keeps an in-memory mirror of objects and observations so the app can answer without SQL; its object
records are frozen (a change replaces one) and each object's observations are also kept as read-only numpy
columns (`ObservationColumns`, grown as clicks come), so a read model can hold both without copying them.

PostgreSQL (`Session("postgresql://...")`, `annotator --db`, `pg.py`): the same tables, rules (plpgsql triggers)
and migration steps, for a team: several processes write one session (no session.lock); action ids come from a
sequence, clicks run side by side, edits go one at a time (an advisory lock), and each process's mirror follows
the others' commits (LISTEN/NOTIFY); a lost server is "reconnecting" until it is back. PostGIS views for QGIS.

Pure data: stdlib sqlite3 (psycopg for PostgreSQL) plus numpy/pandas for the estimate tables; no UI.

Where each part lives (every name is re-exported here, so `from geoloc.session import X` is the way in):

    config.py   session.json: read_config, write_config, recording_path, sqlite_path, DEFAULT_SETTINGS;
                the settings kept in the store: STORE_SETTINGS, store_part, merged_settings
    lock.py     session.lock: SessionLock, SessionBusy
    schema.py   the tables: SCHEMA_VERSION, MIGRATIONS, the row types (ObjectRow, ObservationRow, CommentRow,
                NvdbMarkRow)
    store.py    Session (the one interface: the mirror, every write and query), Change, open_session;
                `Session(path or URL)` is the dialect's class:
    store_sqlite.py   SqliteSession (session.sqlite), check_store (refusals that touch nothing), readonly_uri
    store_pg.py       PgSession (PostgreSQL: several writers, the mirror following them, reconnecting)
    undo.py     undo/redo replay from the audit log
    pg.py       the PostgreSQL SQL and driver: PG_MIGRATIONS, PgConnection, the NOTIFY Listener, the PostGIS views
    url.py      is_db_url, check_db_url, redact (no psycopg import: SQLite never loads it)
    errors.py   StoreError (store_error, store_problem), UndoError
"""

from geoloc.session.config import (
    DEFAULT_SETTINGS,
    SESSION_FORMAT,
    STORE_SETTINGS,
    merged_settings,
    read_config,
    recording_path,
    sqlite_path,
    store_part,
    write_config,
)
from geoloc.session.errors import ReviewedUndo, StoreError, UndoError, store_error, store_problem
from geoloc.session.lock import LOCK_HEARTBEAT_S, LOCK_STALE_S, SessionBusy, SessionLock
from geoloc.session.schema import (
    ESTIMATE_FIELDS,
    MIGRATIONS,
    NVDB_MARKS,
    OBJECT_FIELDS,
    SCHEMA_VERSION,
    CommentRow,
    NvdbMarkRow,
    ObjectRow,
    ObservationRow,
    now_iso,
)
from geoloc.session.store import Change, ObservationColumns, Session, observations_table, open_session
from geoloc.session.store_pg import PgSession
from geoloc.session.store_sqlite import SqliteSession, check_store, readonly_uri
from geoloc.session.url import check_db_url, is_db_url, redact

__all__ = [
    "DEFAULT_SETTINGS",
    "ESTIMATE_FIELDS",
    "LOCK_HEARTBEAT_S",
    "LOCK_STALE_S",
    "MIGRATIONS",
    "NVDB_MARKS",
    "OBJECT_FIELDS",
    "SCHEMA_VERSION",
    "SESSION_FORMAT",
    "STORE_SETTINGS",
    "Change",
    "CommentRow",
    "NvdbMarkRow",
    "ObjectRow",
    "ObservationColumns",
    "ObservationRow",
    "PgSession",
    "ReviewedUndo",
    "Session",
    "SessionBusy",
    "SessionLock",
    "SqliteSession",
    "StoreError",
    "UndoError",
    "check_db_url",
    "check_store",
    "is_db_url",
    "merged_settings",
    "redact",
    "now_iso",
    "observations_table",
    "open_session",
    "read_config",
    "readonly_uri",
    "recording_path",
    "sqlite_path",
    "store_error",
    "store_part",
    "store_problem",
    "write_config",
]
