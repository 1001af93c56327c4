"""Recordings: layout, validation with per-file/row messages, frame access, check-recording (geoloc.recording)."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from geoloc.errors import InputError
from geoloc.recording import open_recording, summary, write_frames_csv

RIG = Path(__file__).resolve().parents[2] / "shared/reference/rigs/naplab_ntnu_nobadcam_rig.json"
C1, C2 = "C1_front60Single", "C2_tricam60"
W, H = 1920, 1208  # the rig's image size: frames of another size are marked unreadable
T0 = 1_700_000_000_000_000
DT = 33_333
LAT0, LON0 = 63.4305, 10.3951


def coded_frame(i: int) -> np.ndarray:
    img = np.full((H, W, 3), 100, np.uint8)
    for b in range(8):
        img[:64, b * 240 : (b + 1) * 240] = 255 if (i >> b) & 1 else 0
    return img


def read_code(img) -> int:
    return sum((1 if img[32, b * 240 + 120].mean() > 127 else 0) << b for b in range(8))


def write_track_csv(path, t0=T0 - 1_000_000, n=40, rate_hz=5.0, speed=8.0, heading=45.0):
    """A straight 5 Hz track through (LAT0, LON0) starting at t0, written by the track module's writer."""
    from geoloc.geodesy import latlon_from_enu
    from geoloc.track import Track, write_track

    t = t0 + (np.arange(n) * 1e6 / rate_hz).astype(np.int64)
    d = speed * (t - t0) * 1e-6
    lat, lon = latlon_from_enu(LAT0, LON0, d * np.sin(np.radians(heading)), d * np.cos(np.radians(heading)))
    write_track(Track.from_arrays(t, lat, lon, heading_deg=np.full(n, heading)), path)
    return t


def make_recording(root: Path, n_frames: int = 5, cameras=(C1,), truth=False) -> dict[str, list[bytes]]:
    """rig.json (the real NAPLab rig), track.csv, JPEG camera folders with coded 1920x1208 frames."""
    root.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(RIG, root / "rig.json")
    write_track_csv(root / "track.csv")
    blobs = {}
    for cam in cameras:
        folder = root / "cameras" / cam
        folder.mkdir(parents=True)
        blobs[cam] = []
        for i in range(n_frames):
            ok, buf = cv2.imencode(".jpg", coded_frame(i), [cv2.IMWRITE_JPEG_QUALITY, 90])
            blobs[cam].append(buf.tobytes())
            (folder / f"{i:06d}.jpg").write_bytes(buf.tobytes())
        write_frames_csv(folder, T0 + np.arange(n_frames) * DT, [f"{i:06d}.jpg" for i in range(n_frames)])
    if truth:
        from geoloc.geodesy import utm33_from_latlon

        e, n = utm33_from_latlon(np.array([LAT0 + 1e-4, LAT0 + 2e-4]), np.array([LON0, LON0 + 1e-4]))
        (root / "truth.csv").write_text("object_id,kind,e_utm33,n_utm33,h\n"
                                        f"M1,marker,{e[0]:.3f},{n[0]:.3f},45.1\nS1,sign,{e[1]:.3f},{n[1]:.3f},45.3\n")
    return blobs


def fatal(root) -> InputError:
    with pytest.raises(InputError) as e:
        open_recording(root)
    return e.value


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    root = tmp_path_factory.mktemp("rec") / "drive1"
    blobs = make_recording(root, n_frames=5, cameras=(C1, C2), truth=True)
    (root / "recording.json").write_text(json.dumps({"name": "test drive", "description": "unit test"}))
    (root / "nvdb").mkdir()
    (root / "clicks_truth.csv").write_text("object_id,camera,frame,t_us,u,v,distance_m\n"
                                           f"M1,{C1},2,{T0 + 2 * DT},900.5,800.25,9.004\n")
    return root, blobs


# ------------------------------------------------------------------------------------------------ round trip


def test_round_trip_jpeg_recording(good):
    root, blobs = good
    with open_recording(root) as rec:
        assert rec.name == "test drive" and rec.meta["description"] == "unit test"
        assert list(rec.cameras) == [C1, C2]  # rig order; C4 has no frames and is left out
        assert rec.problems == []
        src = rec.cameras[C1]
        assert src.n_frames == 5 and src.t_us[0] == T0
        for i in (4, 0, 2):
            assert src.jpeg_bytes(i) == blobs[C1][i]  # the stored bytes, not re-encoded
            assert read_code(src.image(i)) == i
        pose = rec.frame_pose(C1, 3)
        assert pose.status.tolist() == [0] and abs(pose.heading_deg[0] - 45.0) < 1e-6
        assert len(rec.frame_pose(C2, np.arange(5))) == 5
        assert rec.truth["kind"].tolist() == ["marker", "sign"]
        assert rec.clicks_truth["frame"].tolist() == [2]
        assert rec.nvdb_dir == root / "nvdb"
        assert rec.rig.cameras[C1].model.width == 1920


def test_summary_lists_cameras_track_and_truth(good):
    root, _ = good
    with open_recording(root) as rec:
        text = summary(rec)
    assert f"camera {C1}: 5 frames (jpeg)" in text
    assert "track: 40 fixes" in text and "truth: 2 objects (1 marker, 1 sign)" in text and "problems: 0" in text


def test_video_camera_in_a_recording(tmp_path):
    root = tmp_path / "rec"
    make_recording(root, cameras=())
    (root / "cameras").mkdir()
    tmp = root / "cameras" / "_w.mp4"
    vw = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), 30, (W, H))
    for i in range(8):
        vw.write(coded_frame(i))
    vw.release()
    tmp.rename(root / "cameras" / f"{C1}.h264")  # mp4v inside a .h264 name: OpenCV reads it by content
    (root / "cameras" / f"{C1}.h264.timestamps").write_text("".join(f"{i} {T0 + i * DT}\n" for i in range(8)))
    with open_recording(root, cache="off") as rec:
        src = rec.cameras[C1]
        assert src.kind == "video" and src.n_frames == 8 and rec.problems == []
        assert [read_code(src.image(i)) for i in (6, 1, 7)] == [6, 1, 7]


def test_opening_10000_frames_is_fast(tmp_path):
    root = tmp_path / "rec"
    make_recording(root, cameras=())
    folder = root / "cameras" / C1
    folder.mkdir(parents=True)
    blob = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes()
    n = 10_000
    for i in range(n):
        (folder / f"{i:06d}.jpg").write_bytes(blob)
    t_us = T0 + np.arange(n) * DT
    write_frames_csv(folder, t_us, [f"{i:06d}.jpg" for i in range(n)])
    write_track_csv(root / "track.csv", t0=T0 - 1_000_000, n=2000)
    t = time.perf_counter()
    rec = open_recording(root)
    elapsed = time.perf_counter() - t
    assert rec.cameras[C1].n_frames == n and rec.problems == []
    # the 0.5 s target is measured by benchmarks/frames.py: a test on a loaded machine asserts no time
    print(f"\nopening 10000 frames took {elapsed:.2f} s")


# ------------------------------------------------------------------------------------------------ fatal problems


def test_missing_rig(tmp_path):
    make_recording(tmp_path / "r")
    (tmp_path / "r" / "rig.json").unlink()
    assert "no rig.json" in str(fatal(tmp_path / "r"))


def test_missing_track(tmp_path):
    make_recording(tmp_path / "r")
    (tmp_path / "r" / "track.csv").unlink()
    assert "no track.csv" in str(fatal(tmp_path / "r"))


def test_broken_rig(tmp_path):
    make_recording(tmp_path / "r")
    (tmp_path / "r" / "rig.json").write_text('{"rig": {"sensors": [')
    e = fatal(tmp_path / "r")
    assert e.source == "rig.json" and "not valid JSON" in str(e)


def test_broken_track(tmp_path):
    make_recording(tmp_path / "r")
    p = tmp_path / "r" / "track.csv"
    lines = p.read_text().splitlines()
    lines[3] = lines[3].replace(lines[3].split(",")[1], "nan", 1)
    p.write_text("\n".join(lines) + "\n")
    e = fatal(tmp_path / "r")
    assert e.source == "track.csv" and e.where == "row 4" and "lat" in str(e)


def test_timestamps_out_of_order(tmp_path):
    make_recording(tmp_path / "r")
    p = tmp_path / "r" / "cameras" / C1 / "frames.csv"
    lines = p.read_text().splitlines()
    lines[3] = f"2,{T0 - 5},000002.jpg"
    p.write_text("\n".join(lines) + "\n")
    e = fatal(tmp_path / "r")
    assert str(e).startswith(f"cameras/{C1}/frames.csv: row 4: t_us {T0 - 5} is not after the previous frame's")


def test_video_timestamps_out_of_order(tmp_path):
    root = tmp_path / "r"
    make_recording(root, cameras=())
    (root / "cameras").mkdir()
    (root / "cameras" / f"{C1}.h264").write_bytes(b"\x00\x00\x00\x01")
    (root / "cameras" / f"{C1}.h264.timestamps").write_text(f"0 {T0}\n1 {T0 + DT}\n2 {T0 + DT}\n")
    e = fatal(root)
    assert e.source == f"cameras/{C1}.h264.timestamps" and e.where == "line 3" and "out of order" in str(e)


def test_no_camera_with_frames(tmp_path):
    make_recording(tmp_path / "r", cameras=())
    (tmp_path / "r" / "cameras").mkdir()
    assert "no camera with frames" in str(fatal(tmp_path / "r"))


def test_no_cameras_folder(tmp_path):
    make_recording(tmp_path / "r", cameras=())
    assert "no cameras/ folder" in str(fatal(tmp_path / "r"))


def test_frames_csv_with_missing_columns(tmp_path):
    make_recording(tmp_path / "r")
    (tmp_path / "r" / "cameras" / C1 / "frames.csv").write_text("frame,time\n0,1\n")
    e = fatal(tmp_path / "r")
    assert e.source == f"cameras/{C1}/frames.csv" and "missing column(s) 't_us', 'file'" in str(e)


def test_camera_folder_not_in_rig(tmp_path):
    make_recording(tmp_path / "r")
    (tmp_path / "r" / "cameras" / "C9_nonsense").mkdir()
    e = fatal(tmp_path / "r")
    assert e.source == "cameras/C9_nonsense" and "not a camera of rig.json" in str(e) and C1 in str(e)


def test_video_not_in_rig(tmp_path):
    make_recording(tmp_path / "r")
    (tmp_path / "r" / "cameras" / "C3_tricam120.h264").write_bytes(b"")
    assert fatal(tmp_path / "r").source == "cameras/C3_tricam120.h264"


def test_bad_truth(tmp_path):
    make_recording(tmp_path / "r", truth=True)
    p = tmp_path / "r" / "truth.csv"
    p.write_text(p.read_text().replace("sign,", "pole,"))
    e = fatal(tmp_path / "r")
    assert (e.source, e.where) == ("truth.csv", "row 3") and "'pole', not one of marker, sign" in str(e)


def test_truth_with_swapped_coordinates(tmp_path):
    make_recording(tmp_path / "r")
    (tmp_path / "r" / "truth.csv").write_text("object_id,kind,e_utm33,n_utm33,h\nM1,marker,7034000,270000,40\n")
    e = fatal(tmp_path / "r")
    assert e.where == "row 2" and "swapped" in str(e)


def test_bad_recording_json(tmp_path):
    make_recording(tmp_path / "r")
    (tmp_path / "r" / "recording.json").write_text("{name: 1}")
    assert fatal(tmp_path / "r").source == "recording.json"


# ------------------------------------------------------------------------------------------------ warnings


def test_missing_frame_file_still_opens(tmp_path):
    make_recording(tmp_path / "r", n_frames=6)
    (tmp_path / "r" / "cameras" / C1 / "000002.jpg").unlink()
    with open_recording(tmp_path / "r") as rec:
        assert rec.problems == [f"cameras/{C1}/frames.csv: row 4: file 000002.jpg is missing"]
        src = rec.cameras[C1]
        assert src.unreadable == {2} and src.image(2) is None and read_code(src.image(3)) == 3


def test_unreadable_image_is_marked_on_first_read(tmp_path):
    make_recording(tmp_path / "r", n_frames=4)
    (tmp_path / "r" / "cameras" / C1 / "000001.jpg").write_bytes(b"\xff\xd8\xff" + b"\x00" * 500 + b"\xff\xd9")
    with open_recording(tmp_path / "r") as rec:
        assert rec.problems == []
        assert rec.cameras[C1].image(1) is None
        assert rec.problems == [f"cameras/{C1}/frames.csv: row 3: file 000001.jpg is not a decodable image"]
        assert rec.cameras[C1].unreadable == {1}


def test_frames_outside_the_track(tmp_path):
    root = tmp_path / "r"
    make_recording(root, n_frames=5)
    write_track_csv(root / "track.csv", t0=T0 + 2 * DT - 10, n=10)  # starts between frames 1 and 2
    with open_recording(root) as rec:
        assert len(rec.problems) == 1
        p = rec.problems[0]
        assert p.startswith(f"cameras/{C1}/frames.csv: rows 2-3: 2 frames, t_us {T0}..{T0 + DT}, are outside the track")
        assert rec.frame_pose(C1, 0).status.tolist() == [4]  # NO_POSE


def test_single_frame_outside_the_track(tmp_path):
    root = tmp_path / "r"
    make_recording(root, n_frames=3)
    write_track_csv(root / "track.csv", t0=T0 + DT - 10, n=10)
    with open_recording(root) as rec:
        assert rec.problems == [f"cameras/{C1}/frames.csv: row 2: frame t_us {T0} is outside the track "
                                f"({T0 + DT - 10}..{T0 + DT - 10 + 9 * 200_000})"]


def test_clicks_truth_problems(tmp_path):
    root = tmp_path / "r"
    make_recording(root, truth=True)
    (root / "clicks_truth.csv").write_text("object_id,camera,frame,t_us,u,v,distance_m\n"
                                           f"M1,{C1},1,{T0 + DT},10,20,9\n"
                                           f"M1,{C2},1,{T0 + DT},10,20,9\n"
                                           f"M1,{C1},9,{T0 + DT},10,20,9\n"
                                           f"M1,{C1},2,{T0 + DT},10,20,9\n"
                                           f"X7,{C1},3,{T0 + 3 * DT},10,20,9\n")
    with open_recording(root) as rec:
        assert rec.problems == [
            f"clicks_truth.csv: row 3: camera '{C2}' has no frames in this recording",
            f"clicks_truth.csv: row 4: frame 9 is not a frame of camera {C1}",
            f"clicks_truth.csv: row 5: t_us {T0 + DT} is not the time of frame 2 of camera {C1}",
            "clicks_truth.csv: row 6: object_id 'X7' is not in truth.csv",
        ]


def test_clicks_truth_missing_column_is_fatal(tmp_path):
    make_recording(tmp_path / "r")
    (tmp_path / "r" / "clicks_truth.csv").write_text("object_id,camera,frame,u,v\n")
    e = fatal(tmp_path / "r")
    assert e.source == "clicks_truth.csv" and "'t_us'" in str(e)


def test_stray_files_and_a_folder_without_frames_csv_are_warnings(tmp_path):
    make_recording(tmp_path / "r", cameras=(C1, C2))
    (tmp_path / "r" / "cameras" / C2 / "frames.csv").unlink()
    (tmp_path / "r" / "cameras" / "notes.txt").write_text("hello")
    with open_recording(tmp_path / "r") as rec:
        assert list(rec.cameras) == [C1]
        assert set(rec.problems) == {"cameras/notes.txt: not a camera folder or video; ignored",
                                     f"cameras/{C2}/: no frames.csv; camera ignored"}


def test_many_missing_files_are_summarised(tmp_path):
    make_recording(tmp_path / "r", n_frames=30)
    for i in range(25):
        (tmp_path / "r" / "cameras" / C1 / f"{i:06d}.jpg").unlink()
    with open_recording(tmp_path / "r") as rec:
        assert len(rec.cameras[C1].unreadable) == 25
        assert len(rec.problems) == 21 and rec.problems[-1] == "... and 5 more of the same kind"


# ------------------------------------------------------------------------------------------------ CLI


def test_check_recording_cli(good, capsys):
    from geoloc.cli import main

    root, _ = good
    assert main(["check-recording", str(root)]) == 0
    out = capsys.readouterr().out
    assert f"camera {C1}: 5 frames" in out and "problems: 0" in out


def test_check_recording_cli_fatal_is_one_line_exit_2(tmp_path, capsys):
    from geoloc.cli import main

    make_recording(tmp_path / "r")
    (tmp_path / "r" / "cameras" / C1 / "frames.csv").write_text("frame\n0\n")
    assert main(["check-recording", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"cameras/{C1}/frames.csv" in err[0] and "missing column" in err[0]


def test_damaged_mp4_is_a_warning_and_the_other_cameras_open(tmp_path):
    root = tmp_path / "r"
    make_recording(root, cameras=(C1,))
    bad = root / "cameras" / f"{C2}.mp4"
    bad.write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"\x00" * 100)  # an mp4 header and nothing else
    (root / "cameras" / f"{C2}.mp4.timestamps").write_text(f"0 {T0}\n1 {T0 + DT}\n")
    with open_recording(root, cache="off") as rec:
        assert list(rec.cameras) == [C1]
        assert f"cameras/{C2}.mp4: OpenCV cannot open this video (damaged or unfinished file?)" in rec.problems
        assert f"cameras/{C2}.mp4: no frames; camera ignored" in rec.problems
