"""Where a session's store is: a `postgresql://` URL (the PostgreSQL store, `geoloc.session.pg`) or a path (SQLite).

Kept apart from `pg` so that telling them apart needs no psycopg import (the SQLite store never loads it)."""

from __future__ import annotations

from urllib.parse import urlsplit, urlunsplit

from geoloc.errors import InputError


def is_db_url(x) -> bool:
    """True for a `postgresql://` (or `postgres://`) URL."""
    return isinstance(x, str) and x.split("://", 1)[0] in ("postgresql", "postgres") and "://" in x


def redact(url: str) -> str:
    """The URL without its password (for messages and logs)."""
    try:
        p = urlsplit(url)
        password = p.password
    except ValueError:
        return "postgresql://..."
    if password is None:
        return url
    netloc = p.netloc.replace(f":{password}@", ":***@")
    return urlunsplit((p.scheme, netloc, p.path, p.query, p.fragment))


def check_db_url(db: str) -> str:
    """`db` when it is a postgresql:// URL, else the InputError for `--db`."""
    if not is_db_url(db):
        raise InputError(f"--db takes a postgresql://user@host/database URL, not {db!r}", where="--db")
    return db
