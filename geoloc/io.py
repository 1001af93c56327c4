"""Crash-safe file writing and checked CSV reading.

Every file the project writes goes through `atomic_write_bytes`: the data is written to a temporary file in the
same folder, flushed to disk, then renamed over the target, so a crash never leaves half a file.
`read_csv_checked` reads a CSV and raises `InputError` naming the file, the row and the column for missing
columns, unparsable numbers and NaN.

The output rules live here too, so every command applies the same ones:

* `atomic_write_bytes` replaces only a regular file: an existing symlink, FIFO, socket, device or folder at the
  target is refused (`InputError`), and so is a path that runs through a file ("out.csv/x.csv").
* `check_output_file(out, inputs)` (a command calls it before any work) also refuses an output that is one of the
  command's inputs: the same file after resolving `..` and links (the same path, or the same st_dev/st_ino, which
  catches hard links). `check_output_dir(out, inputs, replaces=...)` does the same for a folder output: it must be a
  folder (or not exist yet), not an input, and, when the command replaces the whole folder, not contain an input.
* `replace_dir_atomically(dest)` is the one way a whole folder (a recording, a frame cache) is written: built in a
  temporary folder beside it and renamed into place when complete, so a reader sees the old folder or the new one,
  never half of one; it refuses to replace anything but a folder.
* `csv_text(df)` is the one way the project turns a table into CSV: text cells a spreadsheet would run as a formula
  (`= + - @`, tab or CR at the start, and not a number) get a leading `'`; NaN and +-inf are written as empty
  cells (the row's `status` says why there is no value).
* `now_iso()` is the one format of a stored time (UTC, ISO 8601 with milliseconds): sessions, calibrations.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import re
import shutil
import stat
import tempfile
import uuid
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pandas as pd

from geoloc.errors import InputError

# cells starting with one of these are run as a formula by spreadsheets (CSV injection)
FORMULA_START = ("=", "+", "-", "@", "\t", "\r")
_GUARDED = tuple("'" + c for c in FORMULA_START)
# |t_us| must stay below 2**53 us (about 285 years): every such integer is exact as a float
MAX_ABS_T_US = 2**53

_KIND = {stat.S_IFLNK: "a symbolic link", stat.S_IFIFO: "a FIFO (named pipe)", stat.S_IFSOCK: "a socket",
         stat.S_IFCHR: "a character device", stat.S_IFBLK: "a block device", stat.S_IFDIR: "a folder"}


def now_iso() -> str:
    """UTC time, ISO 8601 with milliseconds."""
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


def _kind(mode: int) -> str:
    return _KIND.get(stat.S_IFMT(mode), "not a regular file")


def _lstat(path: Path) -> os.stat_result | None:
    try:
        return os.lstat(path)
    except FileNotFoundError:
        return None
    except NotADirectoryError:
        raise InputError("a part of this path is a file, not a folder", str(path)) from None


def _check_parents(path: Path) -> None:
    """Refuse a path whose nearest existing ancestor is not a folder ("file.csv/out.csv")."""
    for parent in Path(os.path.abspath(path)).parents:
        st = _lstat(parent)
        if st is not None:
            if not stat.S_ISDIR(os.stat(parent).st_mode):
                raise InputError(f"cannot write here: {parent} is a file, not a folder", str(path))
            return


def check_replaceable(path: str | os.PathLike) -> Path:
    """`path` may be written by an atomic rename: it does not exist or is a regular file, under folders."""
    path = Path(path)
    _check_parents(path)
    st = _lstat(path)
    if st is not None and not stat.S_ISREG(st.st_mode):
        raise InputError(f"is {_kind(st.st_mode)}; refusing to replace anything but a regular file", str(path))
    return path


def _same(a: Path, b: Path) -> bool:
    """The same file or folder: equal after resolving `..` and links, or the same st_dev/st_ino (hard links)."""
    try:
        if a.resolve() == b.resolve():
            return True
    except (OSError, RuntimeError):
        pass
    try:
        return os.path.samestat(os.stat(a), os.stat(b))
    except (OSError, ValueError):
        return False


def _inputs(inputs) -> list[Path]:
    return [Path(p) for p in inputs if p is not None and str(p) != ""]


def check_output_file(path: str | os.PathLike, inputs: Iterable = (), what: str = "--out") -> Path:
    """Refuse an output file that is one of `inputs` (same file) or that is not a regular file (see module doc)."""
    path = Path(path)
    for inp in _inputs(inputs):
        if _same(path, inp):
            raise InputError(f"is the input {inp}; refusing to overwrite an input", f"{what} {path}")
    try:
        return check_replaceable(path)
    except InputError as exc:
        raise InputError(exc.problem, f"{what} {path}") from None


def check_output_dir(path: str | os.PathLike, inputs: Iterable = (), what: str = "--out",
                     replaces: bool = False) -> Path:
    """Refuse an output folder that is not a folder, is one of `inputs`, or (when the command replaces the whole
    folder, `replaces=True`) is a symbolic link or contains one of `inputs`."""
    path = Path(path)
    where = f"{what} {path}"
    try:
        _check_parents(path)
        st = _lstat(path)
    except InputError as exc:
        raise InputError(exc.problem, where) from None
    if st is not None:
        if stat.S_ISLNK(st.st_mode) and replaces:
            raise InputError("is a symbolic link; refusing to replace it (give the folder itself)", where)
        if not path.is_dir():
            raise InputError(f"is {_kind(os.stat(path).st_mode if path.exists() else st.st_mode)}, not a folder",
                             where)
    out = Path(os.path.abspath(path)).resolve()
    for inp in _inputs(inputs):
        if _same(path, inp):
            raise InputError(f"is the input {inp}; refusing to overwrite an input", where)
        if replaces:
            try:
                r = Path(os.path.abspath(inp)).resolve()
            except (OSError, RuntimeError):
                continue
            if out in r.parents:
                raise InputError(f"contains the input {inp}; the folder is replaced, refusing", where)
    return path


def _umask() -> int:
    """The process's umask, read without changing it (Linux: /proc/self/status); else set and restored once."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    old = os.umask(0o022)
    os.umask(old)
    return old


def new_file_mode(path: Path) -> int:
    """The mode a written file gets: the one it replaces keeps its mode, a new one gets 0666 less the umask, as
    `open()` gives (a temporary file is 0600: every report and CSV was readable by its owner only)."""
    try:
        st = os.stat(path)
    except OSError:
        return 0o666 & ~_umask()
    return stat.S_IMODE(st.st_mode)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write `data` to `path` via a temporary file and an atomic rename (only over a regular file). The file gets
    `new_file_mode`."""
    path = check_replaceable(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mode = new_file_mode(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, mode)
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


ZIP_FILE_MODE = 0o644  # what a file in one of our zips extracts with (unzip applies the stored mode)


def zip_write(z, src: str | os.PathLike, arcname: str) -> None:
    """Add file `src` to the open `zipfile.ZipFile` `z` as `arcname`, stored as a regular file with mode
    `ZIP_FILE_MODE` whatever its mode on disk (a temporary copy's 0600 extracted as 0600)."""
    import zipfile

    info = zipfile.ZipInfo.from_file(src, arcname)
    info.external_attr = (stat.S_IFREG | ZIP_FILE_MODE) << 16
    info.compress_type = z.compression
    with open(src, "rb") as f:
        z.writestr(info, f.read(), compress_type=z.compression, compresslevel=z.compresslevel)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


TMP_DIR_TAG = "tmp"  # a folder being built: .<name>.tmp-<pid>-<hex>
OLD_DIR_TAG = "old"  # a replaced folder about to be removed: .<name>.old-<hex>


def _check_dir_replaceable(dest: Path) -> None:
    """`dest` may be swapped for a new folder: it does not exist or is a folder itself (not a link to one)."""
    _check_parents(dest)
    st = _lstat(dest)
    if st is not None and not stat.S_ISDIR(st.st_mode):
        raise InputError(f"is {_kind(st.st_mode)}; refusing to replace anything but a folder", str(dest))


@contextmanager
def replace_dir_atomically(dest: str | os.PathLike,
                           keep_existing: Callable[[Path], bool] | None = None) -> Iterator[Path]:
    """Yield a new empty folder `.<name>.tmp-<pid>-<hex>` beside `dest` to fill; when the block ends without an
    error, rename it to `dest`. A folder already at `dest` is renamed aside (`.<name>.old-<hex>`) first and
    removed after, so `dest` is at every moment the old folder or the complete new one. When the block raises,
    the temporary folder is removed, `dest` is left as it was, and the error goes on.

    Refused (`InputError`, before anything is made): a `dest` that exists and is not a folder (a file, a
    symbolic link, ...) or whose path runs through a file. `keep_existing(dest)`, when given, is asked just
    before the swap: True means the folder now at `dest` is as good as the new one (another process finished
    the same work first), and the new one is removed instead of swapped in; it is asked again if another
    process renamed its folder into place in between (the rename then fails). The file contents are the
    caller's to flush (`atomic_write_bytes` does); the renames are atomic on one file system.
    """
    dest = Path(dest)
    _check_dir_replaceable(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.parent / f".{dest.name}.{TMP_DIR_TAG}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    old = None
    try:
        yield tmp
        if keep_existing is not None and dest.exists() and keep_existing(dest):
            shutil.rmtree(tmp, ignore_errors=True)
            return
        _check_dir_replaceable(dest)
        if dest.exists():
            old = dest.parent / f".{dest.name}.{OLD_DIR_TAG}-{uuid.uuid4().hex[:8]}"
            os.replace(dest, old)
        try:
            os.replace(tmp, dest)
        except OSError:  # another process renamed its folder into place since
            if keep_existing is None or not dest.exists() or not keep_existing(dest):
                raise
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and not dest.exists():
            os.replace(old, dest)  # put the old folder back: the swap did not happen
            old = None
        raise
    finally:
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def csv_safe_cell(value):
    """A text cell a spreadsheet would run as a formula gets a leading `'` (numbers such as "-1.5" stay);
    +-inf becomes None (an empty cell)."""
    if isinstance(value, str) and value.startswith(FORMULA_START):
        try:
            float(value)
            return value
        except ValueError:
            return "'" + value
    if isinstance(value, float) and math.isinf(value):
        return None
    return value


def csv_safe(df: pd.DataFrame) -> pd.DataFrame:
    """A copy with formula-like text cells guarded and +-inf replaced by NaN (written as empty cells)."""
    out = df.copy()
    for c in out.columns:
        col = out[c]
        if pd.api.types.is_float_dtype(col):
            vals = col.to_numpy(dtype=float)
            if np.isinf(vals).any():
                out[c] = np.where(np.isinf(vals), np.nan, vals)
        elif col.dtype == object or pd.api.types.is_string_dtype(col):
            risky = col.map(lambda v: (isinstance(v, str) and v.startswith(FORMULA_START))
                            or (isinstance(v, float) and math.isinf(v))).to_numpy(dtype=bool)
            if risky.any():
                out[c] = col.where(~risky, col[risky].map(csv_safe_cell))
    return out


def csv_unguard(col: pd.Series) -> pd.Series:
    """Undo `csv_safe_cell` on text read back: "'=x" -> "=x" (so our own outputs read back as written)."""
    guarded = col.map(lambda v: isinstance(v, str) and v.startswith(_GUARDED)).to_numpy(dtype=bool)
    if not guarded.any():
        return col
    return col.where(~guarded, col[guarded].str.slice(1))


def csv_text(df: pd.DataFrame, float_format: str | None = None) -> str:
    """The one way the project writes a table as CSV: `csv_safe(df)`, no index, `\n` line ends, empty NaN."""
    return csv_safe(df).to_csv(index=False, float_format=float_format, lineterminator="\n", na_rep="")


def write_csv_atomic(df: pd.DataFrame, path: str | os.PathLike, float_format: str | None = None) -> Path:
    """Write a DataFrame as CSV (`csv_text`), atomically."""
    return atomic_write_text(path, csv_text(df, float_format=float_format))


_CONTROL = re.compile("[\x00-\x1f\x7f]")  # C0 control characters and DEL: never part of an identifier


def read_csv_checked(
    path: str | os.PathLike,
    required: Iterable[str],
    numeric: Iterable[str] = (),
    optional_numeric: Iterable[str] = (),
    integer: Iterable[str] = (),
    nonempty: Iterable[str] = (),
) -> pd.DataFrame:
    """Read a CSV and check it.

    `required` columns must exist; `numeric` (a subset of required) must parse as finite numbers in every row;
    `optional_numeric` columns, where present, must parse as numbers (empty cells become NaN and are allowed);
    `integer` columns must hold whole numbers below +-`MAX_ABS_T_US` (2**53: exact as floats); `nonempty` text
    columns must not be empty or blank. Text cells guarded by `csv_safe_cell` ("'=x") read back as written ("=x").
    Rows are numbered as in a spreadsheet: the header is row 1, the first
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
    for c in nonempty:
        if c in df.columns:
            blank = (df[c].str.strip() == "").to_numpy()
            if blank.any():
                i = int(np.flatnonzero(blank)[0])
                raise InputError(f"column {c!r} is empty", src, f"row {i + 2}")
            control = df[c].str.contains(_CONTROL, regex=True).to_numpy()
            if control.any():  # an identifier with a NUL byte or a line break is not one (nor safe to write out)
                i = int(np.flatnonzero(control)[0])
                ch = _CONTROL.search(df[c].iloc[i]).group()
                raise InputError(f"column {c!r} has a control character ({ch!r}) in {df[c].iloc[i][:40]!r}", src,
                                 f"row {i + 2}")
    number_cols = set(numeric) | set(optional_numeric)
    for c in df.columns:
        if c not in number_cols:
            df[c] = csv_unguard(df[c])
    raw_text = {}
    for c in list(numeric) + [c for c in optional_numeric if c in df.columns]:
        raw_text[c] = df[c]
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
        shown = raw_text.get(c, df[c].astype(str))
        frac = np.flatnonzero(vals != np.round(vals))
        if frac.size:
            i = int(frac[0])
            raise InputError(f"column {c!r} has {shown.iloc[i].strip()!r}, not a whole number", src,
                             f"row {i + 2}")
        big = np.flatnonzero(np.abs(vals) >= MAX_ABS_T_US)
        if big.size:
            i = int(big[0])
            raise InputError(f"column {c!r} has {shown.iloc[i].strip()!r}, at or beyond +-2**53 (whole numbers "
                             "are exact only below)", src, f"row {i + 2}")
        df[c] = vals.astype(np.int64)
    return df


def round_floats(values, digits: int):
    """`values` (an array or a Series) rounded to `digits` decimals, those too large to have any (|x| >= 1e15)
    kept as they are: numpy rounds by multiplying by 10**digits, which overflowed 1e308 into inf (and warned)."""
    a = np.asarray(values, dtype=float)
    small = np.abs(np.nan_to_num(a, nan=0.0)) < 1e15
    out = np.where(small, np.round(np.where(small, a, 0.0), digits), a)
    return pd.Series(out, index=values.index, name=values.name) if isinstance(values, pd.Series) else out


def json_safe(obj):
    """A copy of a JSON-like structure with numpy scalars as Python ones and non-finite numbers as None (what
    json.dumps of campaign.json and calibration.json takes)."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def round_columns(df: pd.DataFrame, digits: dict[str, int]) -> pd.DataFrame:
    """A copy of `df` with each float column named in `digits` rounded to that many decimals (for output files)."""
    out = df.copy()
    for c, d in digits.items():
        if c in out.columns and pd.api.types.is_float_dtype(out[c]):
            out[c] = round_floats(out[c], d)
    return out
