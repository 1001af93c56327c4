"""`geoloc import-drive` on a trip whose videos are true H.264 Annex-B streams written by ffmpeg (libx264).

C1 has B-frames and a GOP of 30; C2 starts without a keyframe (the recorder started mid-GOP: its first 12
pictures precede the first IDR) and its file ends inside its last picture. The frames carry their number as
blocks (tests/test_importer.py's coded_frame), so every frame is checked against its timestamps line.
"""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest
from test_frames_h264 import drop_leading_pictures, pictures
from test_importer import C1, C2, DT, RIG, T0, H, W, coded_frame, drive_fixes, read_code, write_gnss_log

from geoloc.annexb import write_stream
from geoloc.importer import import_drive
from geoloc.recording import open_recording

N = 60


def make_h264_trip(trip):
    trip.mkdir(parents=True)
    shutil.copyfile(RIG, trip / "rig.json")
    write_stream(trip / f"{C1}.h264", (coded_frame(i) for i in range(N)), W, H, bframes=3, gop=30)
    (trip / f"{C1}.h264.timestamps").write_text("".join(f"{i} {T0 + i * DT}\n" for i in range(N)))
    v2 = trip / f"{C2}.h264"
    write_stream(v2, (coded_frame(i) for i in range(N + 12)), W, H, bframes=0, gop=30)
    drop_leading_pictures(v2, 18)  # frames 18..71 remain; the first IDR is old frame 30 = picture 12
    data = v2.read_bytes()
    last = pictures(data)[-1][0]
    v2.write_bytes(data[: last + (len(data) - last) // 3])  # and the file ends inside its last picture
    (trip / f"{C2}.h264.timestamps").write_text("".join(f"{i} {T0 + (i - 18) * DT}\n" for i in range(18, N + 12)))
    t, _, lat, lon = drive_fixes()
    write_gnss_log(trip / "gnss50_vehicle.txt", 0, t, lat, lon, junk=False)
    return trip


def test_import_of_true_h264_maps_every_frame_to_its_line_and_reports_the_damage(tmp_path):
    trip = make_h264_trip(tmp_path / "trip")
    rep = import_drive(trip, tmp_path / "rec")
    assert rep.cache_built
    text = "\n".join(rep.lines())
    assert f"camera {C1}: {N} frames" in text
    c2 = [p for p in rep.problems if C2 in p]
    assert any("starts without a keyframe" in p and "frames 0..11" in p for p in c2), rep.problems
    assert any("ends inside its last frame" in p for p in c2), rep.problems
    assert not [p for p in rep.problems if C1 in p]
    with open_recording(tmp_path / "rec", cache="off") as rec:
        a, b = rec.cameras[C1], rec.cameras[C2]
        assert a.cached and a.n_frames == N
        for i in (0, 29, 30, 31, 58, 59, 17):
            assert read_code(a.image(i)) == i
        # 72 frames written, 18 cut off the front, the truncated last one gone after the import: 53
        assert b.cached and b.n_frames == N + 12 - 18 - 1
        assert set(range(12)) <= b.unreadable and b.image(3) is None
        for i in (12, 13, 40, 52):
            assert read_code(b.image(i)) == i + 18  # line i was stamped for the recorder's frame i + 18
            assert b.t_us[i] == T0 + i * DT


def test_cli_import_drive_prints_the_problems(tmp_path):
    trip = make_h264_trip(tmp_path / "trip")
    r = subprocess.run([sys.executable, "-m", "geoloc.cli", "import-drive", str(trip), "--out", str(tmp_path / "rec")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "starts without a keyframe" in r.stdout and "ends inside its last frame" in r.stdout


def test_import_of_an_h265_camera_keeps_its_name_and_frames(tmp_path):
    import json

    trip = tmp_path / "trip"
    trip.mkdir()
    rig = json.loads(RIG.read_text())
    for s in rig["rig"]["sensors"]:
        if s["name"] == C1:
            s["parameter"] = f"video={C1}.h265,timestamp={C1}.h265.timestamps"
    (trip / "rig.json").write_text(json.dumps(rig))
    write_stream(trip / f"{C1}.h265", (coded_frame(i) for i in range(40)), W, H, codec="h265", bframes=2, gop=30)
    (trip / f"{C1}.h265.timestamps").write_text("".join(f"{i} {T0 + i * DT}\n" for i in range(40)))
    t, _, lat, lon = drive_fixes()
    write_gnss_log(trip / "gnss50_vehicle.txt", 0, t, lat, lon, junk=False)
    rep = import_drive(trip, tmp_path / "rec")
    assert rep.cameras == {C1: 40} and rep.problems == []
    assert (tmp_path / "rec" / "cameras" / f"{C1}.h265").is_file()
    with open_recording(tmp_path / "rec", cache="off") as rec:
        src = rec.cameras[C1]
        assert src.stream.codec == "h265" and src.cached
        for i in (0, 39, 30, 17):
            assert read_code(src.image(i)) == i


def _import_cli(trip, out):
    return subprocess.run([sys.executable, "-m", "geoloc.cli", "import-drive", str(trip), "--out", str(out)],
                          capture_output=True, text=True, timeout=300)


def _check_cli(rec):
    return subprocess.run([sys.executable, "-m", "geoloc.cli", "check-recording", str(rec)], capture_output=True,
                          text=True, timeout=300)


@pytest.mark.parametrize("content", ["empty", "random"])
def test_a_video_that_is_not_video_is_a_problem_not_a_healthy_camera(tmp_path, content):
    """A 0-byte C1 video, or 1 MiB of random bytes named .h264: it imported with "problems: 0" and
    check-recording reported a healthy camera of as many frames as its timestamps file has lines."""
    import os

    trip = make_h264_trip(tmp_path / "trip")
    (trip / f"{C1}.h264").write_bytes(b"" if content == "empty" else os.urandom(1 << 20))
    r = _import_cli(trip, tmp_path / "rec")
    assert r.returncode == 0, r.stderr
    want = "empty (0 bytes)" if content == "empty" else "no frame decodes"
    line = [x for x in r.stdout.splitlines() if C1 in x and want in x]
    assert line and "every frame is unreadable" in line[0], r.stdout
    assert "problems: 0" not in r.stdout
    c = _check_cli(tmp_path / "rec")
    assert c.returncode == 0 and f"{N} unreadable" in c.stdout and want in c.stdout, c.stdout
    with open_recording(tmp_path / "rec", cache="off") as rec:
        assert rec.cameras[C1].unreadable == set(range(N)) and rec.cameras[C1].image(0) is None


def test_a_timestamp_too_large_for_microseconds_is_one_line_naming_the_line(tmp_path):
    trip = make_h264_trip(tmp_path / "trip")
    ts = trip / f"{C1}.h264.timestamps"
    lines = ts.read_text().splitlines()
    lines[3] = "3 99999999999999999999"
    ts.write_text("\n".join(lines) + "\n")
    r = _import_cli(trip, tmp_path / "rec")
    err = r.stderr.strip()
    assert r.returncode == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert f"{C1}.h264.timestamps: line 4: timestamp 99999999999999999999" in err
    assert not (tmp_path / "rec").exists()


def test_the_only_stream_cut_to_200_bytes_names_the_trip_not_a_temporary_folder(tmp_path):
    """200 bytes of a full-size stream hold its parameter sets and no picture: with no other camera nothing is
    left to import, and the one line names the trip's video (it named the import's removed temporary folder)."""
    import numpy as np

    trip = tmp_path / "trip"
    trip.mkdir()
    shutil.copyfile(RIG, trip / "rig.json")
    rng = np.random.default_rng(0)
    frames = (rng.integers(0, 255, (1208, 1920, 3), dtype=np.uint8) for _ in range(4))
    write_stream(trip / f"{C1}.h264", frames, 1920, 1208, bframes=0, gop=30)
    v = trip / f"{C1}.h264"
    v.write_bytes(v.read_bytes()[:200])
    (trip / f"{C1}.h264.timestamps").write_text("".join(f"{i} {T0 + i * DT}\n" for i in range(4)))
    t, _, lat, lon = drive_fixes()
    write_gnss_log(trip / "gnss50_vehicle.txt", 0, t, lat, lon, junk=False)
    r = _import_cli(trip, tmp_path / "rec")
    err = r.stderr.strip()
    assert r.returncode == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert str(trip / f"{C1}.h264") in err and ".tmp-" not in err, err
    assert not (tmp_path / "rec").exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".rec")]


def test_out_inside_the_trip_folder_is_refused(tmp_path):
    trip = make_h264_trip(tmp_path / "trip")
    before = sorted(p.name for p in trip.iterdir())
    r = _import_cli(trip, trip / "rec")
    err = r.stderr.strip()
    assert r.returncode == 2 and len(err.splitlines()) == 1 and "inside the trip folder" in err, err
    assert sorted(p.name for p in trip.iterdir()) == before
