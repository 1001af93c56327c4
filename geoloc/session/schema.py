"""The session file format: the SQLite tables, their migrations, and the rows the store mirrors in memory.

Schema version `SCHEMA_VERSION` is kept in `PRAGMA user_version`; `MIGRATIONS` bring older files up to date
(see the package docstring, `geoloc.session`, for what each table holds). Every stored time is `now_iso()`
(`geoloc.io`, re-exported here).
The PostgreSQL store has the same steps in its dialect (`geoloc.session.pg.PG_MIGRATIONS`): a new step goes into
both (tests/test_session_pg.py checks that they match).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoloc.io import now_iso  # noqa: F401 (re-exported: every stored time has this one format)

SCHEMA_VERSION = 5
OBJECT_FIELDS = ("kind", "sign_code", "note", "nvdb_id")  # what analysts edit
ESTIMATE_FIELDS = ("status", "lat", "lon", "distance_m", "range_m", "cov_ee", "cov_en", "cov_nn")

# version -> statements bringing a file from version-1 to version. Never edit a released step: add one.
MIGRATIONS: dict[int, list[str]] = {
    1: [
        """CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)""",
        """CREATE TABLE objects (
            id INTEGER PRIMARY KEY,
            kind TEXT NOT NULL CHECK (kind IN ('sign', 'marker')),
            sign_code TEXT NOT NULL DEFAULT '',
            note TEXT NOT NULL DEFAULT '',
            created TEXT NOT NULL,
            created_by TEXT NOT NULL,
            deleted INTEGER NOT NULL DEFAULT 0 CHECK (deleted IN (0, 1)))""",
        """CREATE TABLE observations (
            id INTEGER PRIMARY KEY,
            object_id INTEGER NOT NULL REFERENCES objects(id),
            camera TEXT NOT NULL,
            frame INTEGER NOT NULL,
            t_us INTEGER NOT NULL,
            u REAL NOT NULL,
            v REAL NOT NULL,
            analyst TEXT NOT NULL,
            created TEXT NOT NULL,
            deleted INTEGER NOT NULL DEFAULT 0 CHECK (deleted IN (0, 1)),
            status TEXT,
            lat REAL, lon REAL, distance_m REAL, range_m REAL, cov_ee REAL, cov_en REAL, cov_nn REAL)""",
        """CREATE INDEX observations_object ON observations(object_id)""",
        """CREATE TABLE audit (
            id INTEGER PRIMARY KEY AUTOINCREMENT,
            action_id INTEGER NOT NULL,
            at TEXT NOT NULL,
            analyst TEXT NOT NULL,
            what TEXT NOT NULL,
            entity TEXT NOT NULL,
            entity_id INTEGER,
            old TEXT,
            new TEXT,
            undo_of INTEGER,
            redo_of INTEGER)""",
        """CREATE INDEX audit_analyst ON audit(analyst, action_id)""",
        """CREATE TRIGGER audit_append_only_update BEFORE UPDATE ON audit
            BEGIN SELECT RAISE(ABORT, 'the audit log is append-only'); END""",
        """CREATE TRIGGER audit_append_only_delete BEFORE DELETE ON audit
            BEGIN SELECT RAISE(ABORT, 'the audit log is append-only'); END""",
        """CREATE TRIGGER observations_pixels_fixed
            BEFORE UPDATE OF object_id, camera, frame, t_us, u, v, analyst, created ON observations
            WHEN NEW.object_id IS NOT OLD.object_id OR NEW.camera IS NOT OLD.camera OR NEW.frame IS NOT OLD.frame
              OR NEW.t_us IS NOT OLD.t_us OR NEW.u IS NOT OLD.u OR NEW.v IS NOT OLD.v
              OR NEW.analyst IS NOT OLD.analyst OR NEW.created IS NOT OLD.created
            BEGIN SELECT RAISE(ABORT, 'stored clicks are never altered'); END""",
        """CREATE TRIGGER observations_no_delete BEFORE DELETE ON observations
            BEGIN SELECT RAISE(ABORT, 'observations are deleted by flag, never removed'); END""",
    ],
    2: [  # the review workflow (Annotator 2/2) and the NVDB report
        """ALTER TABLE objects ADD COLUMN review_status TEXT NOT NULL DEFAULT 'draft'
            CHECK (review_status IN ('draft', 'needs_review', 'confirmed', 'rejected'))""",
        """ALTER TABLE objects ADD COLUMN review_reason TEXT NOT NULL DEFAULT ''""",
        """ALTER TABLE objects ADD COLUMN reviewed_by TEXT NOT NULL DEFAULT ''""",
        """ALTER TABLE objects ADD COLUMN reviewed_at TEXT NOT NULL DEFAULT ''""",
    ],
    3: [  # comments on objects (review threads), append-only like the audit log
        """CREATE TABLE comments (
            id INTEGER PRIMARY KEY,
            object_id INTEGER NOT NULL REFERENCES objects(id),
            at TEXT NOT NULL,
            author TEXT NOT NULL,
            kind TEXT NOT NULL DEFAULT 'comment',
            text TEXT NOT NULL)""",
        """CREATE INDEX comments_object ON comments(object_id, at)""",
        """CREATE TRIGGER comments_append_only_update BEFORE UPDATE ON comments
            BEGIN SELECT RAISE(ABORT, 'comments are never altered'); END""",
        """CREATE TRIGGER comments_append_only_delete BEFORE DELETE ON comments
            BEGIN SELECT RAISE(ABORT, 'comments are never deleted'); END""",
    ],
    4: [  # proposals (geoloc.assist): an observation is clicked by the analyst or tracked from a click and accepted
        """ALTER TABLE observations ADD COLUMN source TEXT NOT NULL DEFAULT 'clicked'
            CHECK (source IN ('clicked', 'tracked'))""",
        """ALTER TABLE observations ADD COLUMN score REAL""",
        """CREATE TRIGGER observations_source_fixed BEFORE UPDATE OF source, score ON observations
            WHEN NEW.source IS NOT OLD.source OR NEW.score IS NOT OLD.score
            BEGIN SELECT RAISE(ABORT, 'stored clicks are never altered'); END""",
    ],
    5: [  # the NVDB worklist (geoloc.worklist): an object linked to the NVDB sign it is, and NVDB signs marked
        # "not present" (looked for in the frames, not there) or "skipped"; '' is no mark (a mark undone)
        """ALTER TABLE objects ADD COLUMN nvdb_id TEXT NOT NULL DEFAULT ''""",
        """CREATE TABLE nvdb_marks (
            id INTEGER PRIMARY KEY,
            nvdb_id TEXT NOT NULL UNIQUE,
            mark TEXT NOT NULL DEFAULT '' CHECK (mark IN ('', 'not_present', 'skipped')),
            marked_by TEXT NOT NULL DEFAULT '',
            marked_at TEXT NOT NULL DEFAULT '',
            note TEXT NOT NULL DEFAULT '')""",
    ],
}
OBSERVATION_SOURCES = ("clicked", "tracked")
NVDB_MARKS = ("not_present", "skipped")  # what the worklist can say of an NVDB sign besides linking an object


# ------------------------------------------------------------------------------------------ rows in memory


@dataclass(frozen=True)
class ObjectRow:
    """One object as the store's mirror holds it; frozen: a change replaces the record (`dataclasses.replace`), so
    what a reader was given never changes under it."""

    id: int
    kind: str
    sign_code: str
    note: str
    created: str
    created_by: str
    deleted: int = 0
    review_status: str = "draft"
    review_reason: str = ""
    reviewed_by: str = ""
    reviewed_at: str = ""
    nvdb_id: str = ""  # the NVDB sign this object is (set from the worklist); '' when not linked

    def public(self) -> dict:
        return {k: getattr(self, k) for k in OBJECT_FIELDS}


@dataclass
class ObservationRow:
    id: int
    object_id: int
    camera: str
    frame: int
    t_us: int
    u: float
    v: float
    analyst: str
    created: str
    deleted: int = 0
    status: str | None = None
    lat: float = float("nan")
    lon: float = float("nan")
    distance_m: float = float("nan")
    range_m: float = float("nan")
    cov_ee: float = float("nan")
    cov_en: float = float("nan")
    cov_nn: float = float("nan")
    source: str = "clicked"  # "tracked": a proposal (geoloc.assist) the analyst accepted
    score: float = float("nan")  # the proposal's image score (NaN for a click)

    @property
    def sigma_m(self) -> float:
        return float(np.sqrt(self.cov_ee + self.cov_nn))

    def record(self) -> dict:
        return {k: getattr(self, k) for k in ("object_id", "camera", "frame", "t_us", "u", "v", "analyst",
                                              "created")}


@dataclass
class CommentRow:
    id: int
    object_id: int
    at: str
    author: str
    kind: str
    text: str


@dataclass
class NvdbMarkRow:
    """What the worklist said of one NVDB sign: `mark` in NVDB_MARKS, or '' (none, e.g. after undo)."""

    id: int
    nvdb_id: str
    mark: str
    marked_by: str
    marked_at: str
    note: str = ""


OBJECT_COLUMNS = [f.name for f in ObjectRow.__dataclass_fields__.values()]
OBSERVATION_COLUMNS = [f.name for f in ObservationRow.__dataclass_fields__.values()]
NVDB_MARK_COLUMNS = [f.name for f in NvdbMarkRow.__dataclass_fields__.values()]
