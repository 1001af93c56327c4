"""Frame sources: JPEG folders and videos with DriveWorks timestamps (geoloc.frames)."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from geoloc.errors import InputError
from geoloc.frames import JpegFolderSource, VideoSource, check_jpeg, read_timestamps, runs

W, H = 160, 96  # small frames: these tests are about indexing, not speed
T0 = 1_700_000_000_000_000
DT = 33_333


def coded_frame(i: int, w: int = W, h: int = H) -> np.ndarray:
    """A frame whose number is drawn as 8 black/white blocks along the top (survives JPEG and mp4v)."""
    img = np.full((h, w, 3), 100, np.uint8)
    bw = w // 8
    for b in range(8):
        img[: h // 4, b * bw : (b + 1) * bw] = 255 if (i >> b) & 1 else 0
    return img


def read_code(img: np.ndarray) -> int:
    h, w = img.shape[:2]
    bw = w // 8
    return sum((1 if img[h // 8, b * bw + bw // 2].mean() > 127 else 0) << b for b in range(8))


def write_jpeg_folder(folder, n: int, w: int = W, h: int = H, t0: int = T0) -> list[bytes]:
    folder.mkdir(parents=True, exist_ok=True)
    blobs = []
    rows = ["frame,t_us,file"]
    for i in range(n):
        ok, buf = cv2.imencode(".jpg", coded_frame(i, w, h), [cv2.IMWRITE_JPEG_QUALITY, 90])
        blobs.append(buf.tobytes())
        (folder / f"{i:06d}.jpg").write_bytes(blobs[-1])
        rows.append(f"{i},{t0 + i * DT},{i:06d}.jpg")
    (folder / "frames.csv").write_text("\n".join(rows) + "\n")
    return blobs


def write_video(path, n: int, w: int = W, h: int = H, n_ts: int | None = None, raw: bool = False):
    """An OpenCV-readable video of coded frames plus a DriveWorks timestamps file with `n_ts` lines.

    This OpenCV build cannot encode H.264, so the stream is mp4v in an mp4 container (`raw=False`) or, to stand
    in for a raw elementary stream such as DriveWorks' .h264, concatenated JPEGs (MJPEG, `raw=True`); OpenCV
    reads both under a .h264 name.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    if raw:
        data = b"".join(cv2.imencode(".jpg", coded_frame(i, w, h))[1].tobytes() for i in range(n))
        path.write_bytes(data)
    else:
        tmp = path.parent / f"_tmp_{path.stem}.mp4"
        vw = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), 30, (w, h))
        assert vw.isOpened()
        for i in range(n):
            vw.write(coded_frame(i, w, h))
        vw.release()
        shutil.move(tmp, path)
    n_ts = n if n_ts is None else n_ts
    ts = path.parent / (path.name + ".timestamps")
    ts.write_text("".join(f"{i} {T0 + i * DT}\n" for i in range(n_ts)))
    return ts


# ------------------------------------------------------------------------------------------------ JPEG folder


def test_jpeg_folder_round_trip_serves_stored_bytes(tmp_path):
    blobs = write_jpeg_folder(tmp_path / "C1", 6)
    src = JpegFolderSource(tmp_path / "C1", label="cameras/C1")
    assert src.camera == "C1" and src.n_frames == 6 and src.t_us.dtype == np.int64
    assert src.problems == [] and src.unreadable == set()
    for i in (3, 0, 5, 1):
        assert src.jpeg_bytes(i) == blobs[i]  # no re-encode
        img = src.image(i)
        assert img.shape == (H, W, 3) and img.dtype == np.uint8
        assert read_code(img) == i
    assert not src.image(2).flags.writeable
    with pytest.raises(IndexError):
        src.image(6)


def test_frame_at_time_is_nearest_and_clamped(tmp_path):
    write_jpeg_folder(tmp_path / "C1", 5)
    src = JpegFolderSource(tmp_path / "C1")
    assert src.frame_at_time(T0) == 0
    assert src.frame_at_time(T0 + 2 * DT + DT // 2 - 1) == 2
    assert src.frame_at_time(T0 + 2 * DT + DT // 2 + 1) == 3
    assert src.frame_at_time(T0 - 10**9) == 0 and src.frame_at_time(T0 + 10**9) == 4
    got = src.frame_at_time(np.array([T0 + DT, T0 + 4 * DT]))
    assert got.tolist() == [1, 4]


def test_missing_and_empty_files_are_unreadable_with_row(tmp_path):
    write_jpeg_folder(tmp_path / "C1", 5)
    (tmp_path / "C1" / "000002.jpg").unlink()
    (tmp_path / "C1" / "000004.jpg").write_bytes(b"")
    src = JpegFolderSource(tmp_path / "C1", label="cameras/C1")
    assert src.unreadable == {2, 4}
    assert "cameras/C1/frames.csv: row 4: file 000002.jpg is missing" in src.problems
    assert "cameras/C1/frames.csv: row 6: file 000004.jpg is empty" in src.problems
    assert src.image(2) is None and src.jpeg_bytes(4) is None
    assert read_code(src.image(3)) == 3


def test_undecodable_jpeg_is_found_lazily(tmp_path):
    write_jpeg_folder(tmp_path / "C1", 4)
    (tmp_path / "C1" / "000001.jpg").write_bytes(b"\xff\xd8\xff" + b"garbage" * 50 + b"\xff\xd9")
    src = JpegFolderSource(tmp_path / "C1", label="cameras/C1")
    assert src.unreadable == set()  # nothing is decoded at open time
    assert src.image(1) is None
    assert src.unreadable == {1}
    assert src.problems == ["cameras/C1/frames.csv: row 3: file 000001.jpg is not a decodable image"]


def test_truncated_and_non_jpeg_bytes(tmp_path):
    blobs = write_jpeg_folder(tmp_path / "C1", 3)
    (tmp_path / "C1" / "000000.jpg").write_bytes(blobs[0][: len(blobs[0]) // 2])
    (tmp_path / "C1" / "000001.jpg").write_bytes(b"\x89PNG\r\n\x1a\n....")
    src = JpegFolderSource(tmp_path / "C1", label="cameras/C1")
    assert src.jpeg_bytes(0) is None and src.image(1) is None
    assert any("row 2: file 000000.jpg is truncated" in p for p in src.problems)
    assert any("row 3: file 000001.jpg is not a JPEG" in p for p in src.problems)
    assert check_jpeg(blobs[2]) is None


def test_wrong_image_size_is_unreadable(tmp_path):
    write_jpeg_folder(tmp_path / "C1", 2)
    src = JpegFolderSource(tmp_path / "C1", label="cameras/C1", expected_size=(1920, 1208))
    assert src.image(0) is None
    assert src.problems == ["cameras/C1/frames.csv: row 2: file 000000.jpg is 160x96 pixels, the rig says 1920x1208"]


@pytest.mark.parametrize(
    "csv, where, words",
    [
        ("frame,t_us\n0,1\n", None, "missing column(s) 'file'"),
        ("frame,t_us,file\n0,100,a.jpg\n1,200,b.jpg\n2,150,c.jpg\n", "row 4", "timestamps out of order"),
        ("frame,t_us,file\n0,100,a.jpg\n1,100,b.jpg\n", "row 3", "not after the previous frame's 100"),
        ("frame,t_us,file\n0,100,a.jpg\n2,200,b.jpg\n", "row 3", "frame is 2, expected 1"),
        ("frame,t_us,file\n0,abc,a.jpg\n", "row 2", "not a finite number"),
    ],
)
def test_bad_frames_csv_raises_with_file_and_row(tmp_path, csv, where, words):
    (tmp_path / "C1").mkdir()
    (tmp_path / "C1" / "frames.csv").write_text(csv)
    with pytest.raises(InputError) as e:
        JpegFolderSource(tmp_path / "C1", label="cameras/C1")
    assert e.value.source == "cameras/C1/frames.csv"
    assert e.value.where == where
    assert words in str(e.value)


# ------------------------------------------------------------------------------------------------ timestamps


def test_read_timestamps(tmp_path):
    p = tmp_path / "C1.h264.timestamps"
    p.write_text("0 1000000\n1\t1033333\n\n2 1066666\n")
    idx, t, warns = read_timestamps(p)
    assert idx.tolist() == [0, 1, 2] and t.tolist() == [1000000, 1033333, 1066666] and warns == []
    p.write_text("0 1000000\n1 1033333\n5 1066666\n")
    assert "line 3: frame index 5 follows 1" in read_timestamps(p, "x.timestamps")[2][0]


@pytest.mark.parametrize(
    "text, where, words",
    [
        ("0 1000000\n1 1033333\n2 1020000\n", "line 3", "timestamps out of order"),
        ("0 1000000\n1 abc\n", "line 2", "two integers"),
        ("0 1000000 7\n", "line 1", "two integers"),
        ("\n", None, "empty"),
    ],
)
def test_bad_timestamps_raise_with_line(tmp_path, text, where, words):
    p = tmp_path / "C1.h264.timestamps"
    p.write_text(text)
    with pytest.raises(InputError) as e:
        read_timestamps(p, "cameras/C1.h264.timestamps")
    assert e.value.source == "cameras/C1.h264.timestamps" and e.value.where == where
    assert words in str(e.value)


# ------------------------------------------------------------------------------------------------ video


@pytest.mark.parametrize("raw", [False, True], ids=["mp4v-in-container", "raw-stream"])
def test_video_random_access_before_and_after_cache(tmp_path, raw):
    video = tmp_path / "cameras" / "C1.h264"
    write_video(video, 40, raw=raw)
    src = VideoSource(video, camera="C1", label="cameras/C1.h264", cache="off")
    assert src.n_frames == 40 and src.container is (not raw) and not src.cached
    for i in (7, 3, 39, 0, 20, 21, 22):  # jumps back and forth, then forwards
        assert read_code(src.image(i)) == i
    assert read_code(cv2.imdecode(np.frombuffer(src.jpeg_bytes(11), np.uint8), cv2.IMREAD_COLOR)) == 11
    assert src.build_cache()
    cache = tmp_path / "cameras" / ".cache" / "C1"
    manifest = json.loads((cache / "manifest.json").read_text())
    assert manifest["n_frames"] == 40 and len(list(cache.glob("*.jpg"))) == 40
    assert not [p for p in cache.parent.iterdir() if ".tmp-" in p.name]
    src.close()

    again = VideoSource(video, camera="C1", cache="off")  # reuses the cache without opening the video
    assert again.cached
    for i in (39, 0, 17):
        assert read_code(again.image(i)) == i
        assert again.jpeg_bytes(i) == (cache / f"{i:06d}.jpg").read_bytes()


def test_cache_is_rebuilt_when_the_video_changes(tmp_path):
    video = tmp_path / "C1.h264"
    write_video(video, 10)
    VideoSource(video, cache="build").close()
    write_video(video, 12)
    src = VideoSource(video, cache="off")
    assert not src.cached and src.n_frames == 12
    src.build_cache()
    assert read_code(src.image(11)) == 11


def test_auto_cache_builds_in_background_on_first_read(tmp_path):
    video = tmp_path / "cameras" / "C1.h264"
    write_video(video, 30)
    with VideoSource(video, camera="C1") as src:
        assert read_code(src.image(25)) == 25  # answered before the cache is complete
        assert src.build_cache()  # waits for the background build
        assert src.cached and read_code(src.image(3)) == 3


def test_close_during_background_build_leaves_no_partial_cache(tmp_path):
    video = tmp_path / "cameras" / "C1.h264"
    write_video(video, 60)
    src = VideoSource(video, camera="C1")
    src.image(0)
    src.close()
    cache_root = tmp_path / "cameras" / ".cache"
    left = [p.name for p in cache_root.iterdir()] if cache_root.exists() else []
    assert all(".tmp-" not in n for n in left)


def test_stale_partial_cache_of_a_dead_process_is_removed(tmp_path):
    video = tmp_path / "cameras" / "C1.h264"
    write_video(video, 3)
    stale = tmp_path / "cameras" / ".cache" / ".C1.tmp-999999999-abcd"
    stale.mkdir(parents=True)
    VideoSource(video, camera="C1", cache="off")
    assert not stale.exists()


def test_unwritable_cache_falls_back_to_decoding(tmp_path):
    video = tmp_path / "C1.h264"
    write_video(video, 5)
    (tmp_path / "blocker").write_text("a file where the cache folder would go")
    src = VideoSource(video, cache_dir=tmp_path / "blocker" / "C1")
    assert read_code(src.image(4)) == 4
    src.build_cache()
    assert not src.cached
    assert any("cannot write the frame cache" in p for p in src.problems)
    assert read_code(src.image(2)) == 2


def test_container_with_more_timestamps_than_frames_uses_common_prefix(tmp_path):
    video = tmp_path / "C1.h264"
    write_video(video, 10, n_ts=13)
    src = VideoSource(video, label="cameras/C1.h264", cache="off")
    assert src.n_frames == 10
    assert src.problems == ["cameras/C1.h264: the video has 10 frames but cameras/C1.h264.timestamps lists 13: "
                            "using the first 10 (3 timestamp(s), lines 11..13, have no frame)"]


def test_container_with_fewer_timestamps_than_frames(tmp_path):
    video = tmp_path / "C1.h264"
    write_video(video, 10, n_ts=8)
    src = VideoSource(video, cache="off")
    assert src.n_frames == 8 and "video frames 8..9 have no timestamp" in src.problems[0]
    assert read_code(src.image(7)) == 7


def test_raw_stream_shorter_than_timestamps_is_found_when_decoded(tmp_path):
    video = tmp_path / "C1.h264"
    write_video(video, 10, n_ts=12, raw=True)
    src = VideoSource(video, label="cameras/C1.h264", cache="off")
    assert src.n_frames == 12 and src.problems == []  # a raw stream's length is unknown until decoded
    assert src.image(11) is None
    assert {10, 11} <= src.unreadable
    assert any("the video has 10 frames but cameras/C1.h264.timestamps lists 12" in p for p in src.problems)
    src.build_cache()
    again = VideoSource(video, cache="off")
    assert again.n_frames == 10 and again.cached


def test_runs():
    assert runs(np.array([1, 2, 3, 7, 9, 10])) == [(1, 3), (7, 7), (9, 10)]
    assert runs(np.array([], dtype=int)) == []


def test_lazily_found_bad_frames_are_listed_then_counted(tmp_path):
    write_jpeg_folder(tmp_path / "C1", 25)
    src = JpegFolderSource(tmp_path / "C1", label="cameras/C1", expected_size=(1920, 1208))
    for i in range(25):
        assert src.image(i) is None
    assert len(src.unreadable) == 25 and len(src.problems) == 21
    assert src.problems[-1] == "cameras/C1/frames.csv: ... and 5 more unreadable frame(s) found while reading"


def test_video_of_the_wrong_size_is_one_problem(tmp_path):
    video = tmp_path / "C1.h264"
    write_video(video, 6)
    src = VideoSource(video, label="cameras/C1.h264", cache="off", expected_size=(1920, 1208))
    assert src.image(2) is None and src.image(4) is None
    assert src.unreadable == set(range(6))
    assert src.problems == ["cameras/C1.h264: the video's frames are 160x96 pixels, the rig says 1920x1208: "
                            "every frame is unreadable"]


def test_callers_can_mark_a_frame_unreadable(tmp_path):
    write_jpeg_folder(tmp_path / "C1", 3)
    src = JpegFolderSource(tmp_path / "C1", label="cameras/C1")
    assert src.image(1) is not None
    src.mark_unreadable(1, "could not be decoded by the app")
    assert src.image(1) is None and src.jpeg_bytes(1) is None
    assert src.problems == ["cameras/C1/frames.csv: row 3: file 000001.jpg could not be decoded by the app"]


def test_two_builders_of_the_same_cache_agree(tmp_path):
    import threading

    video = tmp_path / "cameras" / "C1.h264"
    write_video(video, 30)
    a, b = VideoSource(video, camera="C1", cache="off"), VideoSource(video, camera="C1", cache="off")
    threads = [threading.Thread(target=s.build_cache) for s in (a, b)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert a.cached and b.cached
    assert sorted(p.name for p in (tmp_path / "cameras" / ".cache").iterdir()) == ["C1"]
    assert read_code(a.image(29)) == 29 and read_code(b.image(0)) == 0
