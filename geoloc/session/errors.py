"""Errors of the session store: a write that could not be made (`StoreError`, and the one-line reasons for it),
and an undo/redo that cannot be done (`UndoError`)."""

from __future__ import annotations

import errno
import sqlite3

from geoloc.errors import InputError


class StoreError(Exception):
    """A write the session store (or session folder) could not make: nothing of it was saved, and the in-memory
    mirror was reloaded from the file. `kind` is "full" (SQLITE_FULL, ENOSPC, EDQUOT), "readonly" (SQLITE_READONLY,
    EROFS, EACCES, EPERM), "offline" (the PostgreSQL server cannot be reached: the store is reconnecting) or "io"
    (anything else); str() is the line to show: "disk full: not saved", "read-only:
    not saved", or "not saved: <the error>". Not an `InputError`: nothing the analyst typed was wrong, and the
    same write works again once the disk has room (or the folder is writable) again."""

    def __init__(self, kind: str, detail: str):
        self.kind = kind
        self.detail = detail
        super().__init__(str(self))

    def __str__(self) -> str:
        if self.kind == "full":
            return "disk full: not saved (free space where the session is stored; saving resumes by itself)"
        if self.kind == "readonly":
            return "read-only: not saved (the session folder cannot be written)"
        if self.kind == "offline":
            return f"database unreachable: not saved; reconnecting (saving resumes by itself): {self.detail}"
        return f"not saved: {self.detail}"


_FULL_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}
_READONLY_ERRNOS = {errno.EROFS, errno.EACCES, errno.EPERM}


def store_error(exc: BaseException) -> StoreError:
    """The `StoreError` for an sqlite3 or OS error of a write (the real cause, not a failed rollback's)."""
    if isinstance(exc, StoreError):
        return exc
    if type(exc).__module__.startswith("psycopg"):  # the PostgreSQL store (psycopg is loaded only for it)
        from geoloc.session.pg import store_error_kind

        return StoreError(*store_error_kind(exc))
    if isinstance(exc, sqlite3.Error):
        code = (getattr(exc, "sqlite_errorcode", None) or 0) & 0xFF
        text = str(exc)
        if code == sqlite3.SQLITE_FULL or "disk is full" in text:
            return StoreError("full", text)
        if code == sqlite3.SQLITE_READONLY or "readonly database" in text:
            return StoreError("readonly", text)
        return StoreError("io", f"{type(exc).__name__}: {text}")
    if isinstance(exc, OSError):
        text = f"{exc.strerror or exc}" + (f" ({exc.filename})" if exc.filename else "")
        if exc.errno in _FULL_ERRNOS:
            return StoreError("full", text)
        if exc.errno in _READONLY_ERRNOS:
            return StoreError("readonly", text)
        return StoreError("io", text)
    return StoreError("io", f"{type(exc).__name__}: {exc}")


def store_problem(exc: BaseException) -> str:
    """What stops a session folder from being written, for a one-line start-up error."""
    se = store_error(exc)
    if se.kind == "full":
        return f"the disk is full ({se.detail})"
    if se.kind == "readonly":
        return f"the session folder is read-only ({se.detail})"
    return se.detail


class UndoError(InputError):
    """Nothing to undo/redo, or the change was overtaken by someone else's."""


class ReviewedUndo(UndoError):
    """The undo (or redo) would change an object a reviewer confirmed or rejected: it is not done unless asked
    again with `force=True` (the app asks the analyst first). `objects` lists (object id, review status)."""

    def __init__(self, message: str, objects: list[tuple[int, str]]):
        super().__init__(message)
        self.objects = objects
