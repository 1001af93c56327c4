"""True H.264 / H.265 Annex-B elementary streams written by ffmpeg (libx264 / libx265), read by the frame source.

Every stream holds coded frames (the frame number drawn as blocks, tests/test_frames.py's coded_frame), so each
test checks that frame i shows the number of the timestamps line i, not just that something decoded. ffmpeg is
a CI dependency (.ci/run installs it): without it these tests fail, they are not skipped.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_frames import DT, T0, coded_frame, read_code

from geoloc.annexb import scan_stream, split_nals, write_stream
from geoloc.frames import VideoSource

W, H = 160, 96
GOP = 30


def write_h264(path, n: int, bframes: int = 0, codec: str = "h264", first: int = 0, n_ts: int | None = None,
               index=None):
    """A stream of coded frames first..first+n-1 with a GOP of 30, and its timestamps (one line per frame, or
    `n_ts` lines, or the frame indices `index`)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_stream(path, (coded_frame(first + i, W, H) for i in range(n)), W, H, codec=codec, bframes=bframes,
                 gop=GOP)
    index = list(range(n if n_ts is None else n_ts)) if index is None else list(index)
    ts = path.parent / (path.name + ".timestamps")
    ts.write_text("".join(f"{k} {T0 + k * DT}\n" for k in index))
    return ts


def pictures(data: bytes, codec: str = "h264") -> list[tuple[int, int]]:
    """(offset of the NAL's start code, NAL type) of every first slice of a picture."""
    out = []
    for s, _ in split_nals(data):
        t = data[s] & 0x1F if codec == "h264" else (data[s] >> 1) & 0x3F
        first = data[s + 1] & 0x80 if codec == "h264" else data[s + 2] & 0x80
        if ((codec == "h264" and t in (1, 5)) or (codec == "h265" and t <= 31)) and first:
            out.append((s - 3 if data[s - 4 : s - 3] != b"\x00" else s - 4, t))
    return out


def drop_leading_pictures(path, k: int) -> None:
    """Keep the parameter sets, drop the first k coded pictures: a stream that starts mid-GOP (no keyframe)."""
    data = path.read_bytes()
    pics = pictures(data)
    headers = b"".join(b"\x00\x00\x00\x01" + data[s:e] for s, e in split_nals(data[: pics[0][0]])
                       if data[s] & 0x1F in (7, 8))
    path.write_bytes(headers + data[pics[k][0]:])


@pytest.mark.parametrize("bframes", [0, 3], ids=["no-bframes", "bframes"])
def test_every_frame_maps_to_its_timestamps_line(tmp_path, bframes):
    video = tmp_path / "cameras" / "C1.h264"
    write_h264(video, 75, bframes=bframes)
    data = video.read_bytes()
    assert data[:4] == b"\x00\x00\x00\x01" and b"ftyp" not in data[:16]  # a raw Annex-B stream, not mp4
    idx = scan_stream(video)
    assert idx.codec == "h264" and idx.n_pictures == 75 and idx.first_key == 0
    assert idx.key_pictures == [0, 30, 60]  # GOP 30
    if bframes:
        assert any(data[s] & 0x1F == 1 and data[s + 1] & 0x80 for s, _ in split_nals(data))
    src = VideoSource(video, camera="C1", label="cameras/C1.h264", cache="off")
    assert src.n_frames == 75 and src.n_video_frames == 75 and src.problems == []
    for i in (40, 3, 74, 0, 31, 29, 30, 59, 60):  # jumps back and forth across GOPs
        assert read_code(src.image(i)) == i, i
        # before the cache, a jump decodes from the IDR before the frame (a view of the file from there)
        assert src._cap_pos == i + 1 and src._cap_view is not None
    assert src.build_cache()
    for i in range(75):
        assert read_code(src.image(i)) == i
    src.close()
    again = VideoSource(video, camera="C1", cache="off")
    assert again.cached and again.n_frames == 75 and again.problems == []
    assert read_code(again.image(74)) == 74


@pytest.mark.parametrize("bframes", [0, 3], ids=["no-bframes", "bframes"])
def test_stream_starting_without_a_keyframe_keeps_every_line_on_its_frame(tmp_path, bframes):
    video = tmp_path / "C1.h264"
    write_h264(video, 90, bframes=bframes)
    drop_leading_pictures(video, 10)  # now frames 10..89 (decode order); the first keyframe is old frame 30
    ts = video.parent / (video.name + ".timestamps")
    ts.write_text("".join(f"{k} {T0 + k * DT}\n" for k in range(10, 90)))  # the recorder's lines for them
    idx = scan_stream(video)
    assert idx.n_pictures == 80 and idx.first_key == 20
    for cache in ("off", "build"):
        src = VideoSource(video, camera="C1", cache=cache)
        assert src.n_frames == 80 and src.lead == 20
        assert src.unreadable >= set(range(20))
        assert any("starts without a keyframe" in p and "frames 0..19" in p for p in src.problems)
        for i in (20, 79, 45, 21):
            assert read_code(src.image(i)) == i + 10, (cache, i)  # line i is the frame the recorder stamped
        assert src.image(5) is None
        assert src.t_us[20] == T0 + 30 * DT
        src.close()


@pytest.mark.parametrize("bframes", [0, 3], ids=["no-bframes", "bframes"])
def test_truncated_last_frame_is_dropped_with_a_warning(tmp_path, bframes):
    video = tmp_path / "C1.h264"
    write_h264(video, 40, bframes=bframes)
    data = video.read_bytes()
    last = pictures(data)[-1][0]
    video.write_bytes(data[: last + (len(data) - last) // 2])  # the recorder died inside the last picture
    src = VideoSource(video, camera="C1", cache="build")
    bad = [p for p in src.problems if "ends inside" in p]
    assert len(bad) == 1, src.problems
    if bframes:
        # with B-frames the last picture in decode order is a B shown before the final P: that one is lost
        damaged = 38
        assert "video frame 38" in bad[0]
        assert read_code(src.image(39)) == 39
    else:
        damaged = 39
        assert "dropped" in bad[0]
    assert damaged in src.unreadable and src.image(damaged) is None
    for i in range(damaged):
        assert read_code(src.image(i)) == i
    manifest = json.loads((tmp_path / ".cache" / "C1" / "manifest.json").read_text())
    assert manifest["truncated_picture"] == damaged
    src.close()
    again = VideoSource(video, camera="C1", cache="off")  # the finding is kept with the cache
    assert any("ends inside" in p for p in again.problems)
    if bframes:
        assert again.n_frames == 40 and damaged in again.unreadable
    else:  # reopened, the dropped frame is gone: 39 frames, and the 40th timestamp is said to have none
        assert again.n_frames == 39 and any("1 timestamp(s), lines 40..40" in p for p in again.problems)


def test_complete_stream_is_not_called_truncated(tmp_path):
    video = tmp_path / "C1.h264"
    write_h264(video, 40, bframes=3)
    src = VideoSource(video, camera="C1", cache="build")
    assert src.problems == [] and src.unreadable == set() and src.n_frames == 40


def test_more_timestamps_than_frames_is_reported_not_shifted(tmp_path):
    video = tmp_path / "C1.h264"
    write_h264(video, 50, n_ts=53)
    src = VideoSource(video, camera="C1", cache="off")
    assert src.n_frames == 50
    msg = [p for p in src.problems if "the video has 50 frames" in p]
    assert msg and "lists 53" in msg[0] and "3 timestamp(s), lines 51..53" in msg[0]
    assert read_code(src.image(49)) == 49


def test_timestamps_missing_a_frame_keep_each_line_on_its_indexed_frame(tmp_path):
    """The recorder lost the timestamp of frame 17 (its index column jumps 16 -> 18): frame 18's line must
    still show frame 18, not frame 17 (a silent shift), and the report says which video frame has no line."""
    video = tmp_path / "C1.h264"
    index = [k for k in range(50) if k != 17]
    write_h264(video, 50, index=index)
    src = VideoSource(video, camera="C1", cache="off")
    assert src.n_frames == 49
    msg = [p for p in src.problems if "skips 1 video frame(s) (17)" in p]
    assert msg and len(src.problems) == 1, src.problems  # not also "taken in line order"
    assert read_code(src.image(16)) == 16 and read_code(src.image(17)) == 18 and read_code(src.image(48)) == 49
    assert src.t_us[17] == T0 + 18 * DT
    src.build_cache()
    assert read_code(src.image(17)) == 18 and read_code(src.image(30)) == 31


def test_h265_stream_is_read_too(tmp_path):
    video = tmp_path / "C1.h265"
    write_h264(video, 40, codec="h265", bframes=2)
    idx = scan_stream(video)
    assert idx.codec == "h265" and idx.n_pictures == 40 and idx.first_key == 0
    src = VideoSource(video, camera="C1", cache="off")
    assert src.n_frames == 40 and src.problems == []
    for i in (39, 0, 20, 33):
        assert read_code(src.image(i)) == i
    assert src.build_cache() and read_code(src.image(7)) == 7


def test_frames_written_are_the_frames_read(tmp_path):
    """The encoder helper itself: the stream decodes to the coded frames (guards the other tests' premise)."""
    video = tmp_path / "x.h264"
    write_h264(video, 5)
    src = VideoSource(video, cache="off")
    img = src.image(2)
    assert img.shape == (H, W, 3)
    assert np.abs(img.astype(int) - coded_frame(2, W, H).astype(int)).mean() < 8
