"""Crash-safe file writing and checked CSV reading.

Every file the project writes goes through `atomic_write_bytes`: the data is written to a temporary file in the
same folder, flushed to disk, then renamed over the target, so a crash never leaves half a file.
`read_csv_checked` reads a CSV and raises `InputError` naming the file, the row and the column for missing
columns, unparsable numbers and NaN.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pandas as pd

from geoloc.errors import InputError


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write `data` to `path` via a temporary file and an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def write_csv_atomic(df: pd.DataFrame, path: str | os.PathLike, float_format: str | None = None) -> Path:
    """Write a DataFrame as CSV (no index), atomically."""
    return atomic_write_text(path, df.to_csv(index=False, float_format=float_format, lineterminator="\n"))


def read_csv_checked(
    path: str | os.PathLike,
    required: Iterable[str],
    numeric: Iterable[str] = (),
    optional_numeric: Iterable[str] = (),
    integer: Iterable[str] = (),
) -> pd.DataFrame:
    """Read a CSV and check it.

    `required` columns must exist; `numeric` (a subset of required) must parse as finite numbers in every row;
    `optional_numeric` columns, where present, must parse as numbers (empty cells become NaN and are allowed);
    `integer` columns must hold whole numbers. Rows are numbered as in a spreadsheet: the header is row 1, the first
    data row is row 2. Column names are stripped of surrounding white space.
    """
    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise InputError("file not found", src)
    try:
        df = pd.read_csv(path, dtype=str, keep_default_na=False, skipinitialspace=True)
    except pd.errors.EmptyDataError:
        raise InputError("file is empty", src) from None
    except (pd.errors.ParserError, UnicodeDecodeError) as exc:
        raise InputError(f"not a readable CSV ({str(exc).splitlines()[0]})", src) from None
    df.columns = [str(c).strip() for c in df.columns]
    missing = [c for c in required if c not in df.columns]
    if missing:
        have = ", ".join(df.columns)
        raise InputError(f"missing column(s) {', '.join(map(repr, missing))} (columns are: {have})", src)
    for c in list(numeric) + [c for c in optional_numeric if c in df.columns]:
        allow_empty = c not in numeric
        raw = df[c].str.strip()
        vals = pd.to_numeric(raw.replace("", np.nan), errors="coerce")
        bad = vals.isna() & ~((raw == "") & allow_empty)
        bad |= ~np.isfinite(vals.fillna(0.0).to_numpy(dtype=float))
        if bad.any():
            i = int(np.flatnonzero(bad.to_numpy())[0])
            raise InputError(f"column {c!r} has {raw.iloc[i]!r}, not a finite number", src, f"row {i + 2}")
        df[c] = vals.astype(float)
    for c in integer:
        if c not in df.columns:
            continue
        vals = df[c].to_numpy(dtype=float)
        frac = np.flatnonzero(vals != np.round(vals))
        if frac.size:
            i = int(frac[0])
            raise InputError(f"column {c!r} has {vals[i]!r}, not a whole number", src, f"row {i + 2}")
        df[c] = vals.astype(np.int64)
    return df
