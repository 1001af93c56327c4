"""Frame sources: one camera's frames by index, from a JPEG folder or from a video with DriveWorks timestamps.

A `FrameSource` gives `n_frames`, the frame times `t_us` (int64 microseconds, strictly increasing),
`frame_at_time(t_us)`, `jpeg_bytes(i)` (JPEG bytes to send to a browser as they are) and `image(i)`
(BGR uint8, (H, W, 3), read-only: copy it before drawing on it). A frame that cannot be read is in
`unreadable` and both readers return None for it; the reason is appended to `problems`
("<file>: row 17: file 000016.jpg is missing"). Frames are only decoded when asked for, so a bad JPEG is
found (and marked) the first time it is read. An index outside 0..n_frames-1 raises IndexError.

`JpegFolderSource` reads `cameras/<name>/frames.csv` (`frame, t_us, file`) and serves the stored JPEG bytes
unchanged. `VideoSource` reads an OpenCV-readable video (raw H.264 `.h264` as DriveWorks records it, or
`.mp4`) with its DriveWorks `.timestamps` file. OpenCV cannot seek in a raw H.264 stream at all (it lands on
wrong frames) and seeks slowly in an mp4 (decode from the previous keyframe), so a video is decoded once,
sequentially, into a JPEG cache folder beside it (`cameras/.cache/<name>/`, built in a temporary folder
and renamed when complete, reused while the video is unchanged). Until that cache exists frames are decoded
straight from the video: fast forwards; a jump in a raw H.264 stream decodes from the IDR before the frame
(geoloc.annexb's picture index gives its byte offset; OpenCV reads a view of the file from there), in an mp4 by
OpenCV's own seek. Raw Annex-B streams are counted from their NAL headers (geoloc.annexb) so that every frame
keeps its timestamps line (a stream starting without a keyframe, an index column that skips a frame, a
truncated last picture). See docs/recording-format.md.
"""

from __future__ import annotations

import hashlib
import io
import json
import operator
import os
import shutil
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from geoloc.errors import InputError
from geoloc.io import MAX_ABS_T_US, atomic_write_text, read_csv_checked, replace_dir_atomically

CACHE_FORMAT = "geoloc-frame-cache"
CACHE_VERSION = 1
CACHE_JPEG_QUALITY = 90
MAX_LISTED = 20  # per kind of problem and file: list this many rows, then say how many more

_SOI = b"\xff\xd8\xff"
_EOI = b"\xff\xd9"


class _NoCache(Exception):
    """Raised inside a cache build to drop its folder without swapping it in (stopped, or nothing decoded)."""


@runtime_checkable
class FrameSource(Protocol):
    """What the app, the locator and the simulator need from one camera's frames."""

    camera: str
    n_frames: int
    t_us: np.ndarray
    unreadable: set[int]
    problems: list[str]

    def frame_at_time(self, t_us): ...

    def jpeg_bytes(self, i: int) -> bytes | None: ...

    def image(self, i: int) -> np.ndarray | None: ...

    def mark_unreadable(self, i: int, why: str = ...) -> None: ...

    def close(self) -> None: ...


def check_jpeg(data: bytes) -> str | None:
    """Cheap structural check of JPEG bytes (no decoding). None if plausible, else what is wrong."""
    if not data:
        return "is empty"
    if not data.startswith(_SOI):
        return "is not a JPEG (no start-of-image marker)"
    if _EOI not in data[-64:]:
        return "is truncated (no end-of-image marker)"
    return None


def listed_problems(rows: list, describe: Callable[[object], str], cap: int = MAX_LISTED) -> list[str]:
    """Messages for the first `cap` items, then one line saying how many more there are."""
    out = [describe(r) for r in rows[:cap]]
    if len(rows) > cap:
        out.append(f"... and {len(rows) - cap} more of the same kind")
    return out


def runs(indices: np.ndarray) -> list[tuple[int, int]]:
    """Sorted integer indices -> inclusive (first, last) runs of consecutive values."""
    idx = np.asarray(indices, dtype=np.int64)
    if idx.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(idx) != 1)
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [idx.size - 1]])
    return [(int(idx[s]), int(idx[e])) for s, e in zip(starts, ends, strict=True)]


class _SourceBase:
    """Index checks, the unreadable set, problems and a small LRU of decoded images (thread-safe)."""

    kind = "frames"

    def __init__(self, camera: str, t_us: np.ndarray, label: str, lru_size: int, expected_size=None):
        self.camera = camera
        self.t_us = np.asarray(t_us, dtype=np.int64)
        self.t_us.setflags(write=False)
        self.n_frames = int(self.t_us.size)
        self.label = label
        self.unreadable: set[int] = set()
        self.problems: list[str] = []
        self.expected_size = None if expected_size is None else (int(expected_size[0]), int(expected_size[1]))
        self._lock = threading.RLock()
        self._lru: OrderedDict[int, np.ndarray] = OrderedDict()
        self._lru_size = int(lru_size)
        self._n_lazy = 0
        self._more_at: int | None = None

    # -- helpers ---------------------------------------------------------------------------------------
    def describe(self, i: int, why: str) -> str:
        """One problem line about frame `i`: "<label>: frame 17 <why>"."""
        return f"{self.label}: frame {i} {why}"

    def _index(self, i) -> int:
        i = operator.index(i)
        if not 0 <= i < self.n_frames:
            raise IndexError(f"{self.camera}: frame {i} is out of range 0..{self.n_frames - 1}")
        return i

    def _mark_unreadable(self, i: int, why: str) -> None:
        """Frame i found bad while reading: listed in `problems` (after MAX_LISTED such, only counted)."""
        with self._lock:
            if i in self.unreadable:
                return
            self.unreadable.add(i)
            self._n_lazy += 1
            if self._n_lazy <= MAX_LISTED:
                self.problems.append(self.describe(i, why))
                return
            line = f"{self.label}: ... and {self._n_lazy - MAX_LISTED} more unreadable frame(s) found while reading"
            if self._more_at is None:
                self._more_at = len(self.problems)
                self.problems.append(line)
            else:
                self.problems[self._more_at] = line

    def _check_size(self, i: int, img: np.ndarray) -> np.ndarray | None:
        if self.expected_size is not None:
            w, h = self.expected_size
            if img.shape[1] != w or img.shape[0] != h:
                self._mark_unreadable(i, f"is {img.shape[1]}x{img.shape[0]} pixels, the rig says {w}x{h}")
                return None
        img.setflags(write=False)
        return img

    # -- public ----------------------------------------------------------------------------------------
    def frame_at_time(self, t_us):
        """Index of the frame nearest in time to `t_us` (scalar -> int, array -> int64 array), clamped."""
        if self.n_frames == 0:
            raise IndexError(f"{self.camera}: no frames")
        t = np.asarray(t_us, dtype=np.int64)
        j = np.searchsorted(self.t_us, t)
        j = np.clip(j, 1, max(self.n_frames - 1, 1))
        prev = self.t_us[j - 1]
        nxt = self.t_us[np.minimum(j, self.n_frames - 1)]
        pick = np.where(np.abs(t - prev) <= np.abs(nxt - t), j - 1, j)
        pick = np.clip(pick, 0, self.n_frames - 1)
        return int(pick) if pick.ndim == 0 else pick.astype(np.int64)

    def image(self, i: int) -> np.ndarray | None:
        """Frame `i` as a read-only BGR uint8 array (H, W, 3), or None if it is unreadable."""
        i = self._index(i)
        with self._lock:
            if i in self.unreadable:
                return None
            img = self._lru.get(i)
            if img is not None:
                self._lru.move_to_end(i)
                return img
        img = self._decode(i)
        if img is None:
            return None
        img = self._check_size(i, img)
        if img is None:
            return None
        with self._lock:
            self._lru[i] = img
            while len(self._lru) > self._lru_size:
                self._lru.popitem(last=False)
        return img

    def mark_unreadable(self, i: int, why: str = "cannot be decoded") -> None:
        """Record that frame `i` is bad (e.g. a caller failed to decode its jpeg_bytes): added to `unreadable`
        and to `problems`; reading it returns None from then on."""
        self._mark_unreadable(self._index(i), why)
        with self._lock:
            self._lru.pop(i, None)

    def readable(self) -> np.ndarray:
        """Indices not (yet) known to be unreadable."""
        mask = np.ones(self.n_frames, dtype=bool)
        with self._lock:
            if self.unreadable:
                mask[np.fromiter(self.unreadable, dtype=np.int64)] = False
        return np.flatnonzero(mask)

    def close(self) -> None:
        with self._lock:
            self._lru.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __len__(self) -> int:
        return self.n_frames

    def _decode(self, i: int) -> np.ndarray | None:  # pragma: no cover - overridden
        raise NotImplementedError


# ======================================================================================================
# JPEG folder
# ======================================================================================================


class JpegFolderSource(_SourceBase):
    """`<folder>/frames.csv` (`frame, t_us, file`) and the JPEG files it names (paths relative to the folder).

    `frame` must be 0, 1, 2, ... in row order and `t_us` strictly increasing (else InputError naming the row).
    Missing or empty files are found at construction (one directory listing, no file is opened) and marked
    unreadable; a file that is not a decodable JPEG is marked when it is first read.
    """

    kind = "jpeg"

    def __init__(self, folder, camera: str | None = None, label: str | None = None, lru_size: int = 8,
                 expected_size=None):
        self.folder = Path(folder)
        camera = camera or self.folder.name
        csv_label = f"{label}/frames.csv" if label else str(self.folder / "frames.csv")
        try:
            df = read_csv_checked(self.folder / "frames.csv", ["frame", "t_us", "file"],
                                  numeric=["frame", "t_us"], integer=["frame", "t_us"])
        except InputError as exc:
            raise InputError(exc.problem, csv_label, exc.where) from None
        frame = df["frame"].to_numpy(np.int64)
        t = df["t_us"].to_numpy(np.int64)
        bad = np.flatnonzero(frame != np.arange(frame.size))
        if bad.size:
            r = int(bad[0])
            raise InputError(f"frame is {frame[r]}, expected {r} (frames are numbered 0, 1, 2, ... in row "
                             "order; keep a row for a lost image and let its file be missing)",
                             csv_label, f"row {r + 2}")
        bad = np.flatnonzero(np.diff(t) <= 0)
        if bad.size:
            r = int(bad[0]) + 1
            raise InputError(f"t_us {t[r]} is not after the previous frame's {t[r - 1]} "
                             "(timestamps out of order)", csv_label, f"row {r + 2}")
        super().__init__(camera, t, csv_label, lru_size, expected_size)
        self.files = [str(f).strip() for f in df["file"].tolist()]
        sizes: dict[str, int] = {}
        try:
            with os.scandir(self.folder) as it:
                for e in it:
                    if e.is_file():
                        sizes[e.name] = e.stat().st_size
        except OSError:
            pass
        missing, empty, outside = [], [], []
        root = self.folder.resolve()
        for r, f in enumerate(self.files):
            if not f:
                missing.append(r)
                continue
            if "/" in f or os.sep in f or f.startswith("."):
                p = (self.folder / f).resolve()
                if root not in p.parents:
                    outside.append(r)
                    continue
                try:
                    size = p.stat().st_size
                except OSError:
                    missing.append(r)
                    continue
            else:
                size = sizes.get(f)
                if size is None:
                    missing.append(r)
                    continue
            if size == 0:
                empty.append(r)
        kinds = ((missing, "is missing"), (empty, "is empty"), (outside, "is not inside the camera folder"))
        for rows, why in kinds:
            for r in rows:
                self.unreadable.add(r)
            self.problems += listed_problems(rows, lambda r, why=why: self.describe(r, why))

    def describe(self, i: int, why: str) -> str:
        return f"{self.label}: row {i + 2}: file {self.files[i]} {why}"

    def path(self, i: int) -> Path:
        return self.folder / self.files[self._index(i)]

    def jpeg_bytes(self, i: int) -> bytes | None:
        """The stored bytes of frame `i` (no re-encode), or None if the file is missing or not a JPEG."""
        i = self._index(i)
        if i in self.unreadable:
            return None
        try:
            data = (self.folder / self.files[i]).read_bytes()
        except OSError as exc:
            self._mark_unreadable(i, f"cannot be read ({exc.strerror or exc})")
            return None
        why = check_jpeg(data)
        if why:
            self._mark_unreadable(i, why)
            return None
        return data

    def _decode(self, i: int) -> np.ndarray | None:
        data = self.jpeg_bytes(i)
        if data is None:
            return None
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            self._mark_unreadable(i, "is not a decodable image")
        return img


# ======================================================================================================
# Video + DriveWorks timestamps
# ======================================================================================================


def read_timestamps(path, label: str | None = None) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """A DriveWorks `.timestamps` file -> (frame_index, t_us, warnings).

    One line per video frame, `<frame index> <timestamp in microseconds>` separated by white space; blank
    lines and lines starting with '#' are skipped. Line order is the video's frame order (the index column
    is only checked). A malformed line or a timestamp not after the previous one raises InputError
    naming the line.
    """
    path = Path(path)
    label = label or str(path)
    try:
        text = path.read_bytes().decode("utf-8", errors="replace")
    except FileNotFoundError:
        raise InputError("file not found", label) from None
    idx: list[int] = []
    ts: list[int] = []
    lines: list[int] = []
    for n, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        try:
            if len(parts) != 2 or max(len(parts[0]), len(parts[1])) > 40:
                raise ValueError
            a, b = int(parts[0]), int(parts[1])
        except ValueError:
            raise InputError(f"expected '<frame index> <timestamp_us>' (two integers), got {s[:80]!r}", label,
                             f"line {n}") from None
        for what, x in (("frame index", a), ("timestamp", b)):
            if abs(x) >= MAX_ABS_T_US:
                raise InputError(f"{what} {x} is at or beyond +-2**53 (whole numbers are exact only below; a "
                                 "timestamp is microseconds)", label, f"line {n}")
        idx.append(a)
        ts.append(b)
        lines.append(n)
    if not ts:
        raise InputError("no timestamps (the file is empty)", label)
    t = np.asarray(ts, dtype=np.int64)
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        k = int(bad[0]) + 1
        raise InputError(f"timestamp {t[k]} is not after the previous line's {t[k - 1]} "
                         "(timestamps out of order)", label, f"line {lines[k]}")
    warnings = []
    fi = np.asarray(idx, dtype=np.int64)
    jump = np.flatnonzero(np.diff(fi) != 1)
    if jump.size:
        k = int(jump[0]) + 1
        warnings.append(f"{label}: line {lines[k]}: frame index {fi[k]} follows {fi[k - 1]} "
                        f"({jump.size} such jump(s)); frames are taken in line order, one line per frame")
    if t.size >= 2:
        dt = float(np.median(np.diff(t)))
        if not 1_000 <= dt <= 1_000_000:
            warnings.append(f"{label}: the median frame interval is {dt:g}; timestamps should be "
                            "microseconds (expected 1000..1000000 between frames)")
    return fi, t, warnings


def video_fingerprint(path) -> dict:
    """Size and a hash of the first and last MiB: identifies a video without reading all of it."""
    path = Path(path)
    size = path.stat().st_size
    h = hashlib.sha1()
    with open(path, "rb") as f:
        h.update(f.read(1 << 20))
        if size > 2 << 20:
            f.seek(size - (1 << 20))
            h.update(f.read())
    return {"size": size, "sha1_head_tail": h.hexdigest()}


def is_container(path) -> bool:
    """True for ISO-BMFF (mp4/mov) files, whose frame count and seeking OpenCV can trust; False for raw
    streams (OpenCV reports a wrong frame count for raw H.264 and its seeking lands on wrong frames)."""
    with open(path, "rb") as f:
        head = f.read(12)
    return head[4:8] == b"ftyp"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


def _remove_stale_builds(cache_dir: Path) -> None:
    """Remove temporary cache folders left by a build whose process died (`.<name>.tmp-<pid>-*`)."""
    parent = cache_dir.parent
    if not parent.is_dir():
        return
    prefix = f".{cache_dir.name}."
    try:
        entries = [e for e in os.scandir(parent) if e.name.startswith(prefix)]
    except OSError:
        return
    for e in entries:
        rest = e.name[len(prefix):]
        if rest.startswith("tmp-"):
            try:
                pid = int(rest.split("-")[1])
            except (IndexError, ValueError):
                continue
            if pid == os.getpid() or _pid_alive(pid):
                continue
        elif not rest.startswith("old-"):
            continue
        shutil.rmtree(e.path, ignore_errors=True)


class VideoSource(_SourceBase):
    """A video (raw H.264 or mp4, read with OpenCV) and its DriveWorks `.timestamps` file.

    `cache`: "auto" (default) starts building the JPEG cache in a background thread the first time a frame
    is read; "build" builds it now (blocking); "off" never writes one (read-only folders fall back to this).
    If the video and the timestamps disagree on the number of frames, the common prefix is used and a problem
    is reported (for a raw stream the true count is only known once it has been decoded to the end).
    """

    kind = "video"

    def __init__(self, video, timestamps=None, camera: str | None = None, label: str | None = None,
                 cache: str = "auto", cache_dir=None, jpeg_quality: int = CACHE_JPEG_QUALITY,
                 lru_size: int = 8, expected_size=None):
        if cache not in ("auto", "build", "off"):
            raise ValueError(f"cache must be 'auto', 'build' or 'off', not {cache!r}")
        self.video = Path(video)
        self.timestamps_path = Path(timestamps) if timestamps else Path(str(self.video) + ".timestamps")
        camera = camera or self.video.name.split(".")[0]
        label = label or str(self.video)
        self.ts_label = f"{label}.timestamps" if timestamps is None else str(self.timestamps_path)
        if not self.video.is_file():
            raise InputError("video file not found", label)
        self.frame_index, t, warnings = read_timestamps(self.timestamps_path, self.ts_label)
        self.cache_dir = Path(cache_dir) if cache_dir else self.video.parent / ".cache" / camera
        self.jpeg_quality = int(jpeg_quality)
        self._cache_mode = cache
        self._fingerprint = video_fingerprint(self.video)
        self.container = is_container(self.video)
        self._cache_ready = False  # complete cache in self.cache_dir
        self._partial_dir: Path | None = None  # cache being built: frames < self._built are in it
        self._built = 0
        self._builder: threading.Thread | None = None
        self._stop = threading.Event()
        self._cap = None
        self._cap_view = None
        self._ps: bytes | None = None  # the stream's first parameter sets (for decoding from a later IDR)
        self._cap_pos = 0
        self._cap_lock = threading.Lock()
        self.n_video_frames: int | None = None  # None: not known yet (raw stream, no cache)
        self._size_reported = False

        # raw Annex-B H.264/H.265: pictures counted from the NAL headers (geoloc.annexb); the decoder skips the
        # `lead` pictures before the first keyframe, so decoder output k is picture k + lead
        self.stream = None
        self.lead = 0
        self._pic: np.ndarray | None = None  # timestamps line -> picture (display order); None: line i is picture i
        self._truncated: int | None = None  # picture cut short by the end of the file (found by the cache build)
        _remove_stale_builds(self.cache_dir)
        manifest = self._read_manifest()
        if not self.container:
            self.stream = self._stream_from(manifest)
        if self.stream is not None:
            first = self.stream.first_key
            self.lead = self.stream.n_pictures if first is None else int(first)
            self.n_video_frames = self.stream.n_pictures
        if manifest is not None:
            self._cache_ready = True
            self.n_video_frames = int(manifest["n_frames"]) + self.lead
            self._truncated = manifest.get("truncated_picture")
        open_problem = None
        if manifest is None and self.container:
            cap = cv2.VideoCapture(str(self.video))
            if cap.isOpened():
                n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
                self.n_video_frames = n if n > 0 else None
            else:
                self.n_video_frames = 0
                open_problem = f"{label}: OpenCV cannot open this video (damaged or unfinished file?)"
            cap.release()
        n_ts = int(t.size)
        mismatch = self.n_video_frames is not None and self.n_video_frames != n_ts and not open_problem
        if mismatch:
            self._pic = self._pictures_by_index(self.frame_index, self.n_video_frames)
        n = n_ts if self.n_video_frames is None or self._pic is not None else min(n_ts, self.n_video_frames)
        super().__init__(camera, t[:n], label, lru_size, expected_size)
        self.frame_index = self.frame_index[:n]
        if self._pic is not None:  # the index column is followed, not "taken in line order": say only that
            warnings = [w for w in warnings if "taken in line order" not in w]
        self.problems += warnings
        if open_problem:
            self.problems.append(open_problem)
        elif mismatch:
            self.problems.append(self._index_message(self.n_video_frames, n_ts) if self._pic is not None
                                 else self._count_message(self.n_video_frames, n_ts))
        self._report_stream()
        if manifest is not None:
            for i in manifest.get("unreadable", []):
                if i < self.n_frames:
                    self.unreadable.add(int(i))
        elif not open_problem:
            self._probe()
        if cache == "build":
            self.build_cache()

    def _probe(self) -> None:
        """No frame cache yet: decode the first and the last frame now. A file that is no video (0 bytes, random
        bytes named .h264) or whose pictures do not decode would otherwise pass as a healthy camera of as many
        frames as its timestamps file lists, until someone looked at a frame. The last frame is tried where it
        can be reached cheaply (an mp4, or an H.264 stream from the keyframe before it); otherwise the cache
        build, which decodes every frame, finds a damaged end."""
        if self.n_frames == 0:
            return
        if self._fingerprint["size"] == 0:
            self.problems.append(f"{self.label}: the video file is empty (0 bytes): no frame can be decoded, "
                                 "every frame is unreadable")
            self.unreadable.update(range(self.n_frames))
            return
        readable = np.setdiff1d(np.arange(self.n_frames), np.fromiter(self.unreadable, dtype=np.int64))
        if not readable.size:
            return  # already said why (no keyframe, ...)
        first, last = int(readable[0]), int(readable[-1])
        said = len(self.problems)
        try:
            if self._decode_direct(self._k(first)) is None:
                del self.problems[said:]  # one line says it all
                kind = "an H.264/H.265 stream" if self.stream is not None else "a video OpenCV can read"
                self.problems.append(f"{self.label}: no frame decodes (not even frame {first}, the first that "
                                     f"should: not {kind}, or damaged): every frame is unreadable")
                self.unreadable.update(range(self.n_frames))
                return
            cheap = self.container or self._seek_point(self._k(last)) is not None
            if last != first and cheap and last < self.n_frames and last not in self.unreadable \
                    and self._decode_direct(self._k(last)) is None and last < self.n_frames:
                self._mark_unreadable(last, "does not decode (the file may be cut short)")
        finally:
            with self._cap_lock:
                self._release_capture()

    def _stream_from(self, manifest: dict | None):
        """The stream index: from the cache manifest when it has one, else scanned now (headers only)."""
        from geoloc.annexb import StreamIndex, scan_stream

        m = (manifest or {}).get("stream")
        if isinstance(m, dict):
            try:
                return StreamIndex(m["codec"], int(m["n_pictures"]), m["first_key"], int(m["last_start"]),
                                   int(m["size"]))
            except (KeyError, TypeError, ValueError):
                pass
        try:
            return scan_stream(self.video)
        except OSError:
            return None

    @staticmethod
    def _pictures_by_index(frame_index: np.ndarray, n_video: int) -> np.ndarray | None:
        """Line -> video frame by the timestamps' index column, when the column is usable for that: strictly
        increasing, within the video, and not simply 0, 1, 2, ... (then line order is the same thing)."""
        idx = np.asarray(frame_index, dtype=np.int64) - int(frame_index[0])
        if idx.size == 0 or np.any(np.diff(idx) <= 0) or idx[-1] >= n_video:
            return None
        if np.array_equal(idx, np.arange(idx.size)):
            return None
        return idx

    def _index_message(self, n_video: int, n_ts: int) -> str:
        missing = np.setdiff1d(np.arange(n_video), self._pic)
        where = ", ".join(f"{a}" if a == b else f"{a}..{b}" for a, b in runs(missing)[:MAX_LISTED])
        return (f"{self.label}: the video has {n_video} frames but {self.ts_label} lists {n_ts}: its index "
                f"column skips {missing.size} video frame(s) ({where}), which have no timestamp and are left "
                "out; every line keeps the frame its index names")

    def _report_stream(self) -> None:
        """Frames before the stream's first keyframe and a truncated last picture: unreadable, said once."""
        if self.stream is None:
            return
        lost = np.flatnonzero(self._pictures() < self.lead).tolist()
        if lost:
            self.unreadable.update(lost)
            if self.stream.first_key is None:
                why = "the stream has no keyframe (IDR), so no frame can be decoded"
            else:
                why = (f"the stream starts without a keyframe: its first {self.lead} frame(s) come before the "
                       "first IDR and cannot be decoded")
            self.problems.append(f"{self.label}: {why}: frames {lost[0]}..{lost[-1]} (timestamps lines "
                                 f"{lost[0] + 1}..{lost[-1] + 1}) are unreadable; the others keep their lines")
        self._report_truncated()

    def _report_truncated(self) -> None:
        if self._truncated is None or self.stream is None:
            return
        p = int(self._truncated)
        if p == self.stream.n_pictures - 1:
            self.problems.append(f"{self.label}: the file ends inside its last frame (video frame {p}): that "
                                 "frame is dropped")
        else:
            self.problems.append(f"{self.label}: the file ends inside the last coded picture, shown as video "
                                 f"frame {p} (B-frames reorder): that frame is unreadable")
        self.unreadable.update(np.flatnonzero(self._pictures() == p).tolist())

    def _pictures(self) -> np.ndarray:
        """Video frame (display order) of every timestamps line."""
        return np.arange(self.n_frames) if self._pic is None else self._pic[: self.n_frames]

    def _picture(self, i: int) -> int:
        """Video frame (display order) of timestamps line i (0-based)."""
        return int(i) if self._pic is None else int(self._pic[i])

    def _k(self, i: int) -> int:
        """Decoder output number (cache file number) of frame i; negative before the first keyframe."""
        return self._picture(i) - self.lead

    def _count_message(self, n_video: int, n_ts: int) -> str:
        if n_video < n_ts:
            return (f"{self.label}: the video has {n_video} frames but {self.ts_label} lists {n_ts}: "
                    f"using the first {n_video} ({n_ts - n_video} timestamp(s), lines {n_video + 1}..{n_ts}, "
                    "have no frame)")
        return (f"{self.label}: the video has {n_video} frames but {self.ts_label} lists {n_ts}: "
                f"using the first {n_ts} ({n_video - n_ts} frame(s) left out: video frames {n_ts}..{n_video - 1} "
                "have no timestamp)")

    # -- cache -----------------------------------------------------------------------------------------
    @property
    def cached(self) -> bool:
        """True when the complete JPEG cache is there."""
        return self._cache_ready

    def _read_manifest(self) -> dict | None:
        try:
            m = json.loads((self.cache_dir / "manifest.json").read_text())
        except (OSError, ValueError):
            return None
        ok = (isinstance(m, dict) and m.get("format") == CACHE_FORMAT and m.get("version") == CACHE_VERSION
              and m.get("video_fingerprint") == self._fingerprint and isinstance(m.get("n_frames"), int))
        return m if ok else None

    def _cache_file(self, directory: Path, i: int) -> Path:
        return directory / f"{i:06d}.jpg"

    def _cached_bytes(self, i: int) -> bytes | None:
        """JPEG bytes of frame i from the complete or the partial cache, else None."""
        i = self._k(i)
        if i < 0:
            return None
        for _ in range(2):  # the partial folder may be renamed to the final one between check and read
            with self._lock:
                if self._cache_ready:
                    d = self.cache_dir
                elif self._partial_dir is not None and i < self._built:
                    d = self._partial_dir
                else:
                    return None
            try:
                return self._cache_file(d, i).read_bytes()
            except FileNotFoundError:
                continue
        return None

    def build_cache(self, progress: Callable[[int, int], None] | None = None) -> bool:
        """Decode the whole video once into the JPEG cache (blocking). True if the cache is then complete.

        If a background build is running, waits for it. `progress(done, total)` is called now and then.
        """
        with self._lock:
            if self._cache_ready:
                return True
            t = self._builder
            if t is None:
                self._builder = threading.current_thread()
        if t is not None:
            t.join()
            return self._cache_ready
        self._build(progress)
        return self._cache_ready

    def start_cache(self) -> None:
        """Start building the cache in a background thread (no-op if built, building, or cache='off')."""
        with self._lock:
            if self._cache_ready or self._builder is not None or self._cache_mode == "off":
                return
            self._builder = threading.Thread(target=self._build, name=f"frame-cache-{self.camera}",
                                             daemon=True)
            self._builder.start()

    def _build(self, progress=None) -> None:
        try:
            self._build_inner(progress)
        finally:
            with self._lock:
                if threading.current_thread() is self._builder:
                    self._builder = None

    def _build_inner(self, progress=None) -> None:
        """Decode the video into a new cache folder and swap it in (`geoloc.io.replace_dir_atomically`); a valid
        cache another process completed meanwhile is kept instead. A folder that cannot be written turns the
        cache off (frames are then decoded from the video); a stopped build, or a video of which no frame
        decodes, leaves no folder behind."""
        entered = False
        built = None  # (frames, (width, height)) once the new cache is in place
        truncated = None
        try:
            with replace_dir_atomically(self.cache_dir, keep_existing=lambda _d: self._read_manifest() is not None
                                        ) as tmp:
                entered = True
                with self._lock:
                    self._partial_dir = tmp
                    self._built = 0
                k, size, ok_all = self._decode_into(tmp, progress)
                truncated = None
                if self.stream is not None and k > 0 and not self._stop.is_set():
                    from geoloc.annexb import truncated_last_picture

                    truncated = truncated_last_picture(self.video, self.stream, tmp)
                    if truncated is not None and truncated == self.stream.n_pictures - 1 \
                            and truncated - self.lead == k - 1:
                        self._cache_file(tmp, k - 1).unlink(missing_ok=True)  # dropped: the file ends in it
                        k -= 1
                        with self._lock:
                            self._built = min(self._built, k)
                if self._stop.is_set() or not ok_all or k == 0:
                    if not ok_all or k == 0:
                        with self._lock:
                            self._cache_mode = "off"
                            self.problems.append(f"{self.label}: OpenCV could not decode any frame of this video")
                            self.unreadable.update(range(self.n_frames))
                    raise _NoCache
                manifest = {"format": CACHE_FORMAT, "version": CACHE_VERSION, "video": self.video.name,
                            "video_fingerprint": self._fingerprint, "n_frames": k,
                            "jpeg_quality": self.jpeg_quality,
                            "width": size[0] if size else None, "height": size[1] if size else None,
                            "unreadable": [], "created_unix": int(time.time())}
                if self.stream is not None:
                    manifest["stream"] = self.stream.to_dict()
                    manifest["truncated_picture"] = truncated
                atomic_write_text(tmp / "manifest.json", json.dumps(manifest, indent=1) + "\n")
                built = (k, size)
        except _NoCache:
            pass
        except (OSError, InputError) as exc:
            if entered:
                raise
            with self._lock:
                self._cache_mode = "off"
                self.problems.append(f"{self.label}: cannot write the frame cache in {self.cache_dir.parent} "
                                     f"({getattr(exc, 'strerror', None) or exc}); frames are decoded from the "
                                     "video (slow random access)")
        finally:
            # a reader that looked in the partial folder just before the swap retries (see _cached_bytes)
            with self._lock:
                self._partial_dir = None
                if built is None:
                    self._built = 0
                else:
                    self._cache_ready = True
                    if truncated is not None:
                        self._truncated = truncated
                        self._report_truncated()
                    self._after_count(built[0] + self.lead)
        if built is not None and progress:
            progress(built[0], built[0])

    def _decode_into(self, folder: Path, progress=None) -> tuple[int, tuple[int, int] | None, bool]:
        """Decode the video sequentially into `folder` (000000.jpg, ...; two encoder threads), counting
        `_built` as frames land. Returns (frames written, (width, height) of the last, whether OpenCV opened it);
        stops early when `_stop` is set."""
        cap = cv2.VideoCapture(str(self.video))
        ok_all = cap.isOpened()
        params = [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality]

        def write(k: int, img: np.ndarray) -> tuple[int, int]:
            ok, buf = cv2.imencode(".jpg", img, params)
            if not ok:
                raise RuntimeError(f"JPEG encoding failed for frame {k}")
            with open(self._cache_file(folder, k), "wb") as f:
                f.write(buf.tobytes())
                f.flush()
                os.fsync(f.fileno())
            return img.shape[1], img.shape[0]

        pending: deque = deque()
        size = None
        k = 0
        last_report = 0.0
        total = self.n_video_frames or self.n_frames
        try:
            with ThreadPoolExecutor(max_workers=2, thread_name_prefix=f"cache-{self.camera}") as pool:
                while ok_all and not self._stop.is_set():
                    ok, img = cap.read()
                    if not ok:
                        break
                    pending.append(pool.submit(write, k, img))
                    k += 1
                    while pending and (pending[0].done() or len(pending) > 6):
                        size = pending.popleft().result()
                        with self._lock:
                            self._built += 1
                    if progress and time.monotonic() - last_report > 0.5:
                        last_report = time.monotonic()
                        progress(self._built, max(total, k))
                while pending:
                    size = pending.popleft().result()
                    with self._lock:
                        self._built += 1
        finally:
            cap.release()
        return k, size, ok_all

    def _after_count(self, n_video: int) -> None:
        """The true number of video frames is now known: report a mismatch, mark frames past the end."""
        known = self.n_video_frames
        self.n_video_frames = n_video
        if known == n_video:
            return
        n_ts = int(self.frame_index.size)
        if n_video != n_ts:
            self.problems.append(self._count_message(n_video, n_ts))
        self.unreadable.update(np.flatnonzero(self._pictures() >= n_video).tolist())

    def _check_size(self, i: int, img: np.ndarray) -> np.ndarray | None:
        if self.expected_size is not None and (img.shape[1], img.shape[0]) != self.expected_size:
            w, h = self.expected_size
            with self._lock:
                if not self._size_reported:
                    self._size_reported = True
                    self.problems.append(f"{self.label}: the video's frames are {img.shape[1]}x{img.shape[0]} "
                                         f"pixels, the rig says {w}x{h}: every frame is unreadable")
                self.unreadable.update(range(self.n_frames))
            return None
        img.setflags(write=False)
        return img

    # -- direct decoding (no cache yet) ----------------------------------------------------------------
    def _seek_point(self, k: int) -> tuple[int, int] | None:
        """(byte offset, decoder output number) of the last H.264 IDR at or before output k, or None. An IDR is a
        clean start in display order too (no picture after it is shown before it), so decoding from there gives
        outputs k0, k0 + 1, ...; H.265 CRA/RADL leading pictures are not, so H.265 is read from the start."""
        st = self.stream
        if st is None or st.codec != "h264" or not st.key_offsets:
            return None
        outs = np.asarray(st.key_pictures, dtype=np.int64) - self.lead
        g = int(np.searchsorted(outs, k, side="right")) - 1
        if g < 0 or outs[g] < 0:
            return None
        return int(st.key_offsets[g]), int(outs[g])

    def _open_capture(self, k: int) -> bool:
        """(Re)open the decoder for output k: at the IDR before it when the stream index allows (an OpenCV
        capture on a view of the file from that byte, the stream's parameter sets in front), else at the start."""
        self._release_capture()
        seek = None if self.container else self._seek_point(k)
        if seek is None:
            self._cap = cv2.VideoCapture(str(self.video))
            self._cap_pos = 0
        else:
            from geoloc.annexb import StreamView, parameter_sets

            if self._ps is None:
                self._ps = parameter_sets(self.video, self.stream.codec)
            view = io.BufferedReader(StreamView(self.video, seek[0], self._ps), buffer_size=1 << 20)
            self._cap = cv2.VideoCapture(view, cv2.CAP_FFMPEG, [])
            self._cap_view = view  # the capture reads from it: keep it alive
            self._cap_pos = seek[1]
        if not self._cap.isOpened():
            self._cap = None
            return False
        return True

    def _decode_direct(self, i: int) -> np.ndarray | None:
        with self._cap_lock:
            back = i < self._cap_pos
            far = i - self._cap_pos > 30
            reopen = self._cap is None or back
            if not reopen and far and not self.container:
                seek = self._seek_point(i)
                reopen = (seek[1] > self._cap_pos) if seek is not None else self.stream is None
            if reopen:
                if not self._open_capture(i):
                    self._mark_unreadable(i, "cannot be decoded: OpenCV cannot open the video")
                    return None
            if self.container and (back or far):
                # mp4 seeking is frame-exact in OpenCV (from the previous keyframe); raw H.264 seeking is not
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, i)
                self._cap_pos = i
            while self._cap_pos < i:
                if not self._cap.grab():
                    return self._past_end(self._cap_pos)
                self._cap_pos += 1
            ok, img = self._cap.read()
            if not ok:
                return self._past_end(i)
            self._cap_pos += 1
            return img

    def _release_capture(self) -> None:
        if self._cap is not None:
            self._cap.release()
        self._cap = None
        if self._cap_view is not None:
            self._cap_view.close()
        self._cap_view = None

    def _past_end(self, first_missing: int) -> None:
        self._release_capture()
        with self._lock:
            if self.n_video_frames is None or self.n_video_frames > first_missing + self.lead:
                self._after_count(first_missing + self.lead)
        return None

    def _decode(self, i: int) -> np.ndarray | None:
        data = self._cached_bytes(i)
        if data is not None:
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if img is not None:
                return img
        if self._cache_mode == "auto":
            self.start_cache()
        k = self._k(i)
        if k < 0:
            self._mark_unreadable(i, "comes before the stream's first keyframe")
            return None
        return self._decode_direct(k)

    def jpeg_bytes(self, i: int) -> bytes | None:
        """JPEG bytes of frame `i`: the cached file as it is, or (before the cache) the frame encoded now."""
        i = self._index(i)
        if i in self.unreadable:
            return None
        data = self._cached_bytes(i)
        if data is not None:
            return data
        img = self.image(i)
        if img is None:
            return None
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        return buf.tobytes() if ok else None

    def close(self) -> None:
        """Stop a background cache build (its partial folder is removed) and release the video."""
        self._stop.set()
        with self._lock:
            t = self._builder
        if t is not None and t is not threading.current_thread():
            t.join()
        self._stop.clear()
        with self._cap_lock:
            self._release_capture()
        super().close()
