"""Raw H.264 / H.265 Annex-B elementary streams (what DriveWorks records as `.h264`): count the pictures without
decoding them.

OpenCV (FFmpeg) decodes such a stream but reports no frame count and no decode errors, and it silently skips the
pictures before the first keyframe of a stream that starts mid-GOP: the first image it returns is then NOT the
frame of the first `.timestamps` line. `scan_stream` reads the NAL unit headers (start codes 00 00 01; no slice
data is parsed) and returns a `StreamIndex`:

    codec            "h264" or "h265" (from the first parameter-set NAL)
    n_pictures       coded pictures (access units) in the stream: the number of frames it holds
    first_key        decode-order number of the first IDR/IRAP picture (0 for a stream that starts with one;
                     None if there is none); the pictures before it cannot be decoded and the decoder skips them
    last_start       byte offset of the last picture's first slice NAL (where a truncated last frame begins)
    key_offsets      byte offsets of every keyframe's first NAL (an SPS/VPS before it included)

A picture starts at a slice NAL whose first_mb_in_slice (H.264) / first_slice_segment_in_pic_flag (H.265) says
it is the first slice of a picture: for H.264 that is the first bit after the NAL header (ue(v) 0 is the bit
"1"), for H.265 the first bit after the two header bytes. B-frames do not change the count (they are reordered,
not added). Anything that is not an Annex-B stream (no start code in the first bytes, e.g. MJPEG) gives None.

`write_stream` writes one (the simulator and the tests use it): BGR frames piped into Debian's `ffmpeg`
(libx264 / libx265, `-f h264|hevc`), a fixed GOP (keyint = min-keyint, no scene-cut keyframes) and B-frames
on or off. OpenCV here can decode H.264 and H.265 but encode neither, hence ffmpeg.
"""

from __future__ import annotations

import io
import mmap
import os
import shutil
import subprocess
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geoloc.errors import InputError

__all__ = ["StreamIndex", "StreamView", "ffmpeg_path", "parameter_sets", "scan_stream", "split_nals",
           "truncated_last_picture", "write_stream"]

_SC = b"\x00\x00\x01"


@dataclass
class StreamIndex:
    codec: str
    n_pictures: int
    first_key: int | None
    last_start: int
    size: int
    key_offsets: list[int] = field(default_factory=list)
    key_pictures: list[int] = field(default_factory=list)  # decode-order number of each keyframe

    def to_dict(self) -> dict:
        return {"codec": self.codec, "n_pictures": self.n_pictures, "first_key": self.first_key,
                "last_start": self.last_start, "size": self.size}


def _starts(buf) -> list[int]:
    """Offsets of the first byte after each start code (00 00 01; a 4-byte 00 00 00 01 is the same)."""
    out = []
    i = buf.find(_SC)
    while i >= 0:
        out.append(i + 3)
        i = buf.find(_SC, i + 3)
    return out


def split_nals(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of each NAL unit's bytes (start code excluded, trailing zero bytes dropped)."""
    starts = _starts(data)
    out = []
    for k, s in enumerate(starts):
        e = starts[k + 1] - 3 if k + 1 < len(starts) else len(data)
        while e > s and data[e - 1] == 0:
            e -= 1
        out.append((s, e))
    return out


def _codec(buf, starts: list[int]) -> str | None:
    for s in starts[:8]:
        if s + 1 >= len(buf):
            break
        b0, b1 = buf[s], buf[s + 1]
        if b0 & 0x80:
            return None  # forbidden_zero_bit set: not a NAL unit
        if (b0 >> 1) & 0x3F in (32, 33, 34) and b1 == 0x01:  # VPS / SPS / PPS with nuh_temporal_id_plus1 = 1
            return "h265"
        if b0 & 0x1F in (7, 8, 9, 5, 1, 6):
            return "h264"
    return None


def scan_stream(path) -> StreamIndex | None:
    """The picture index of the Annex-B stream at `path` (see the module docstring), or None if it is not one."""
    path = Path(path)
    size = path.stat().st_size
    if size < 4:
        return None
    with open(path, "rb") as f:
        head = f.read(4)
        if not (head.startswith(_SC) or head == b"\x00\x00\x00\x01"):
            return None
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            starts = _starts(buf)
            codec = _codec(buf, starts)
            if codec is None:
                return None
            n = 0
            first_key = None
            last_start = 0
            key_offsets: list[int] = []
            key_pictures: list[int] = []
            pending_ps = None  # offset of the parameter sets just before a keyframe
            for s in starts:
                if s + 2 >= size:
                    continue
                b0 = buf[s]
                if codec == "h264":
                    t = b0 & 0x1F
                    if t in (7, 8):
                        if pending_ps is None:
                            pending_ps = s - 3
                        continue
                    if t not in (1, 5):
                        continue
                    first = bool(buf[s + 1] & 0x80)
                    key = t == 5
                else:
                    t = (b0 >> 1) & 0x3F
                    if t in (32, 33, 34):
                        if pending_ps is None:
                            pending_ps = s - 3
                        continue
                    if t > 31:
                        continue
                    first = bool(buf[s + 2] & 0x80)
                    key = 16 <= t <= 23
                if not first:
                    continue
                if key:
                    if first_key is None:
                        first_key = n
                    key_offsets.append(pending_ps if pending_ps is not None else s - 3)
                    key_pictures.append(n)
                pending_ps = None
                last_start = s - 3
                n += 1
    return StreamIndex(codec, n, first_key, last_start, size, key_offsets, key_pictures)


# a child process decodes with OpenCV so that FFmpeg's decoder errors (written to stderr; OpenCV reports none)
# can be read: prints one digest line per decoded frame
_DECODE_SCRIPT = r"""
import sys, cv2
cap = cv2.VideoCapture(sys.argv[1])
while True:
    ok, img = cap.read()
    if not ok:
        break
    small = cv2.resize(img, (16, 16), interpolation=cv2.INTER_AREA)
    print(small.tobytes().hex(), flush=True)
"""
MAX_TAIL_BYTES = 256 << 20  # the truncation check decodes the last GOP twice: only when it is this small
_DECODE_ERRORS = ("error while decoding", "concealing", "bytestream", "Invalid NAL", "invalid data",
                  "Error splitting", "decode_slice_header error", "out of range")


def _decode_digests(path: Path, timeout_s: float = 120.0) -> tuple[list[str], bool]:
    """(one digest per frame OpenCV decodes from `path`, whether FFmpeg reported a decoding error)."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", _DECODE_SCRIPT, str(path)], capture_output=True, text=True,
                       timeout=timeout_s)
    return r.stdout.split(), any(w.lower() in r.stderr.lower() for w in _DECODE_ERRORS)


def truncated_last_picture(path, index: StreamIndex, workdir) -> int | None:
    """The display-order number of the last coded picture if the file ends inside it, else None.

    The last GOP (parameter sets + the bytes from the last keyframe) is decoded twice in a child process, with
    and without the last picture: a decoder error only with it means the picture is cut short. Its display
    position is where the two decodes first differ (with B-frames the last picture in decode order need not be
    the last one shown). Not checked (None) when the last keyframe is more than MAX_TAIL_BYTES from the end."""
    path = Path(path)
    if not index.key_offsets or index.n_pictures < 2:
        return None
    k0 = index.key_offsets[-1]
    if index.size - k0 > MAX_TAIL_BYTES:  # no keyframe near the end (e.g. intra refresh): not checked
        return None
    with open(path, "rb") as f:
        head = f.read(1 << 20)
        f.seek(k0)
        gop = f.read()
    last = index.last_start - k0
    if last <= 0:
        return None
    headers = b""
    for s, e in split_nals(head):  # the stream's first parameter sets (a later keyframe may not repeat them)
        if _is_param_set(head[s:e], index.codec):
            headers += b"\x00\x00\x00\x01" + head[s:e]
        elif _is_vcl(head[s:e], index.codec):
            break
    workdir = Path(workdir)
    a, b = workdir / f".{path.name}.tail-a", workdir / f".{path.name}.tail-b"
    try:
        a.write_bytes(headers + gop)
        b.write_bytes(headers + gop[:last])
        da, err_a = _decode_digests(a)
        db, err_b = _decode_digests(b)
    finally:
        a.unlink(missing_ok=True)
        b.unlink(missing_ok=True)
    if not err_a or err_b or len(da) != len(db) + 1:
        return None
    j = next((k for k in range(len(db)) if da[k] != db[k]), len(db))
    return index.key_pictures[-1] + j


def _is_param_set(nal: bytes, codec: str) -> bool:
    if not nal:
        return False
    if codec == "h264":
        return nal[0] & 0x1F in (7, 8)
    return (nal[0] >> 1) & 0x3F in (32, 33, 34)


def _is_vcl(nal: bytes, codec: str) -> bool:
    if not nal:
        return False
    if codec == "h264":
        return nal[0] & 0x1F in (1, 5)
    return (nal[0] >> 1) & 0x3F <= 31


def ffmpeg_path() -> str | None:
    """The ffmpeg executable ($GEOLOC_FFMPEG, else `ffmpeg` on PATH), or None."""
    return os.environ.get("GEOLOC_FFMPEG") or shutil.which("ffmpeg")


def write_stream(path, frames: Iterable[np.ndarray], width: int, height: int, fps: float = 30.0,
                 codec: str = "h264", bframes: int = 0, gop: int = 30, crf: int = 23, preset: str = "veryfast") -> Path:
    """Encode BGR uint8 frames (height, width, 3) into a raw Annex-B elementary stream at `path` with ffmpeg.

    `codec` "h264" (libx264) or "h265" (libx265); `bframes` 0 turns B-frames off; a keyframe every `gop`
    frames exactly. The file is written to a temporary name beside `path` and renamed when ffmpeg succeeded.
    InputError if ffmpeg is missing or fails."""
    exe = ffmpeg_path()
    if exe is None:
        raise InputError("ffmpeg not found (Debian: apt-get install ffmpeg; or set GEOLOC_FFMPEG)", "ffmpeg")
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    if codec == "h264":
        enc = ["-c:v", "libx264", "-bf", str(int(bframes)), "-x264-params",
               f"keyint={gop}:min-keyint={gop}:scenecut=0:log-level=error", "-f", "h264"]
    elif codec == "h265":
        enc = ["-c:v", "libx265", "-x265-params",
               f"keyint={gop}:min-keyint={gop}:scenecut=0:bframes={int(bframes)}:log-level=error", "-f", "hevc"]
    else:
        raise ValueError(f"codec must be 'h264' or 'h265', not {codec!r}")
    cmd = [exe, "-hide_banner", "-loglevel", "error", "-nostdin", "-y", "-f", "rawvideo", "-pix_fmt", "bgr24",
           "-s", f"{int(width)}x{int(height)}", "-r", f"{fps:g}", "-i", "-", *enc[:-2], "-preset", preset,
           "-crf", str(int(crf)), "-pix_fmt", "yuv420p", *enc[-2:], str(tmp)]
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        for img in frames:
            img = np.ascontiguousarray(img, dtype=np.uint8)
            if img.shape != (height, width, 3):
                raise ValueError(f"frame is {img.shape}, expected {(height, width, 3)}")
            proc.stdin.write(img.tobytes())
        proc.stdin.close()
        err = proc.stderr.read().decode("utf-8", "replace")
        rc = proc.wait()
    except BaseException:
        proc.kill()
        proc.wait()
        tmp.unlink(missing_ok=True)
        raise
    if rc != 0:
        tmp.unlink(missing_ok=True)
        raise InputError(f"ffmpeg failed (exit {rc}): {err.strip().splitlines()[-1] if err.strip() else ''}",
                         str(path))
    os.replace(tmp, path)
    return path


def parameter_sets(path, codec: str) -> bytes:
    """The stream's first parameter-set NAL units (SPS/PPS, H.265 also VPS), each with a 4-byte start code."""
    with open(path, "rb") as f:
        head = f.read(1 << 20)
    out = b""
    for s, e in split_nals(head):
        if _is_param_set(head[s:e], codec):
            out += b"\x00\x00\x00\x01" + head[s:e]
        elif _is_vcl(head[s:e], codec):
            break
    return out


class StreamView(io.RawIOBase):
    """A read-only file-like view of `prefix` followed by the file's bytes from `offset` on: what OpenCV decodes
    to start at a keyframe (cv2.VideoCapture accepts a buffered stream) without copying the file."""

    def __init__(self, path, offset: int, prefix: bytes = b""):
        super().__init__()
        self._f = open(path, "rb")  # noqa: SIM115 - closed by close()
        self._offset = int(offset)
        self._prefix = bytes(prefix)
        self._size = os.fstat(self._f.fileno()).st_size - self._offset + len(self._prefix)
        self._pos = 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def seek(self, pos: int, whence: int = 0) -> int:
        base = {0: 0, 1: self._pos, 2: self._size}[whence]
        self._pos = max(0, base + int(pos))
        return self._pos

    def readinto(self, b) -> int:
        n = len(b)
        done = 0
        if self._pos < len(self._prefix):
            chunk = self._prefix[self._pos : self._pos + n]
            b[: len(chunk)] = chunk
            done = len(chunk)
            self._pos += done
        if done < n:
            self._f.seek(self._offset + self._pos - len(self._prefix))
            got = self._f.readinto(memoryview(b)[done:])
            done += got or 0
            self._pos += got or 0
        return done

    def close(self) -> None:
        if not self.closed:
            self._f.close()
        super().close()
