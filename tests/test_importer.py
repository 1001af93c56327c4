"""DriveWorks/NAPLab trip import (geoloc.importer, `geoloc import-drive`) on a small trip made here.

The trip: the real NAPLab rig, two cameras of 1920x1208 frames with the frame number drawn in as 8 black/white
blocks, DriveWorks .timestamps files and GNSS text logs for two receivers with junk lines. This OpenCV build
cannot encode H.264, so C1's `.h264` holds an mp4v stream in an mp4 container and C2's a raw MJPEG stream (a
stand-in for a raw elementary stream); OpenCV reads both by content.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from geoloc.errors import InputError
from geoloc.importer import import_drive, parse_gnss_log
from geoloc.recording import open_recording

RIG = Path(__file__).resolve().parents[2] / "shared/reference/rigs/naplab_ntnu_nobadcam_rig.json"
C1, C2 = "C1_front60Single", "C2_tricam60"
W, H = 1920, 1208
N = 60
T0 = 1_690_000_000_000_000
DT = 33_333
LAT0, LON0 = 63.4183, 10.4023


def coded_frame(i: int) -> np.ndarray:
    img = np.full((H, W, 3), 100, np.uint8)
    for b in range(8):
        img[:64, b * 240 : (b + 1) * 240] = 255 if (i >> b) & 1 else 0
    return img


def read_code(img) -> int:
    return sum((1 if img[32, b * 240 + 120].mean() > 127 else 0) << b for b in range(8))


def drive_fixes():
    """5 Hz fixes: 2 s north-east (60 deg) at 5 m/s, 1 s stopped, 2 s south-east (150 deg); -> t, lat, lon."""
    from geoloc.geodesy import latlon_from_enu

    t = T0 - 1_000_000 + np.arange(26) * 200_000
    s = (t - t[0]) * 1e-6
    e = np.zeros(s.size)
    n = np.zeros(s.size)
    for k in range(1, s.size):
        if s[k] <= 2.0:
            hd, v = 60.0, 5.0
        elif s[k] <= 3.0:
            hd, v = 60.0, 0.0
        else:
            hd, v = 150.0, 5.0
        e[k] = e[k - 1] + v * 0.2 * np.sin(np.radians(hd))
        n[k] = n[k - 1] + v * 0.2 * np.cos(np.radians(hd))
    lat, lon = latlon_from_enu(LAT0, LON0, e, n)
    return t, s, lat, lon


def write_gnss_log(path, rx: int, t, lat, lon, junk=True, every=1):
    lines = ["# DriveWorks GNSS log"] if junk else []
    for k in range(0, t.size, every):
        lines.append(f"GPS[{rx}] - {t[k]} lat: {lat[k]:.9f} lon: {lon[k]:.9f} alt: {52.0 + 0.01 * k:.3f}")
        if junk and k == 4:
            lines.append(f"GPS[{rx}] - {t[k] + 1} lat: 0.000000 lon: 0.000000 alt: 0.0")  # no fix
            lines.append("GPS[0] - 1690000000 lat: 63.4")  # cut off
            lines.append("")
    path.write_text("\n".join(lines) + "\n")


def make_trip(trip: Path, match_names=True, n=N) -> Path:
    trip.mkdir(parents=True)
    shutil.copyfile(RIG, trip / "rig.json")
    tmp = trip / "_w.mp4"
    vw = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), 30, (W, H))
    assert vw.isOpened()
    for i in range(n):
        vw.write(coded_frame(i))
    vw.release()
    tmp.rename(trip / f"{C1}.h264")
    (trip / f"{C2}.h264").write_bytes(b"".join(cv2.imencode(".jpg", coded_frame(i))[1].tobytes() for i in range(n)))
    for cam in (C1, C2):
        (trip / f"{cam}.h264.timestamps").write_text("".join(f"{i} {T0 + i * DT}\n" for i in range(n)))
    t, _, lat, lon = drive_fixes()
    a, b = ("gnss50_vehicle.txt", "gnss52_vehicle.txt") if match_names else ("rx_a.log", "rx_b.log")
    write_gnss_log(trip / a, 0, t, lat, lon, junk=True, every=2)  # the rig's first GNSS sensor, fewer fixes
    write_gnss_log(trip / b, 1, t, lat, lon, junk=False)
    return trip


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    base = tmp_path_factory.mktemp("import")
    trip = make_trip(base / "trip")
    rep = import_drive(trip, base / "rec")
    return trip, base / "rec", rep


def test_import_writes_a_recording_that_opens(imported):
    trip, out, rep = imported
    assert (out / "rig.json").read_bytes() == (trip / "rig.json").read_bytes()  # unchanged, byte for byte
    assert rep.cameras == {C1: N, C2: N} and rep.cache_built and rep.problems == []
    assert (out / "cameras" / f"{C1}.h264").stat().st_ino == (trip / f"{C1}.h264").stat().st_ino  # hard link
    assert rep.linked
    meta = json.loads((out / "recording.json").read_text())
    assert meta["import"]["gnss_log"].endswith("gnss50_vehicle.txt")
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".rec.tmp")]
    with open_recording(out, cache="off") as rec:
        assert rec.problems == []
        for cam in (C1, C2):
            src = rec.cameras[cam]
            assert src.cached and src.n_frames == N and src.t_us[7] == T0 + 7 * DT
            for i in (0, 37, 59, 12):
                assert read_code(src.image(i)) == i, (cam, i)
                assert read_code(cv2.imdecode(np.frombuffer(src.jpeg_bytes(i), np.uint8), cv2.IMREAD_COLOR)) == i


def test_import_chooses_the_rigs_first_gnss_receiver_and_reports_junk(imported):
    _, _, rep = imported
    assert rep.gnss.startswith("gnss50_vehicle.txt GPS[0]: matches the rig's first GNSS sensor 'gnss50:vehicle'")
    assert rep.n_fixes == 13 and rep.junk_lines == 3
    assert rep.junk_examples[0].startswith("gnss50_vehicle.txt: line 1: not a 'GPS[i]")
    assert rep.junk_examples[1].startswith("gnss50_vehicle.txt: line 5: no fix (lat = lon = 0)")
    assert rep.junk_examples[2].startswith("gnss50_vehicle.txt: line 6: not a")
    text = "\n".join(rep.lines())
    assert "3 junk line(s)" in text and "hard-linked" in text


def test_import_derives_heading_and_holds_it_while_stopped(imported):
    _, out, _ = imported
    from geoloc.track import load_track

    tr = load_track(out / "track.csv")
    assert tr.heading_derived and set(tr.heading_source.tolist()) == {"derived"}
    s = (tr.t_us - tr.t_us[0]) * 1e-6
    np.testing.assert_allclose(tr.heading_deg[(s > 0.3) & (s < 1.7)], 60.0, atol=0.01)
    np.testing.assert_allclose(tr.heading_deg[(s > 2.3) & (s < 2.6)], 60.0, atol=0.01)  # stopped: held
    np.testing.assert_allclose(tr.heading_deg[(s > 3.7)], 150.0, atol=0.01)
    assert tr.height_m is not None


def test_receiver_with_most_fixes_when_no_log_is_named_after_the_rig(tmp_path):
    trip = make_trip(tmp_path / "trip", match_names=False, n=3)
    rep = import_drive(trip, tmp_path / "rec", build_cache=False, copy=True)
    assert rep.gnss.startswith("rx_b.log GPS[1]: the receiver with the most fixes (26;")
    assert not rep.linked and not rep.cache_built
    assert (tmp_path / "rec" / "cameras" / f"{C1}.h264").stat().st_ino != (trip / f"{C1}.h264").stat().st_ino
    rep2 = import_drive(trip, tmp_path / "rec2", gnss=trip / "rx_a.log", build_cache=False)
    assert rep2.gnss == "rx_a.log GPS[0]: chosen with --gnss (13 fixes)"


def test_existing_output_is_refused_unless_forced(imported, tmp_path):
    trip, out, _ = imported
    with pytest.raises(InputError, match="already exists"):
        import_drive(trip, out)
    target = tmp_path / "again"
    target.mkdir()
    (target / "old.txt").write_text("x")
    import_drive(trip, target, force=True, build_cache=False)
    assert not (target / "old.txt").exists() and (target / "track.csv").is_file()


def test_failed_import_leaves_nothing_behind(tmp_path, monkeypatch):
    trip = make_trip(tmp_path / "trip", n=3)
    import geoloc.track

    def boom(track, path):
        raise OSError("disk full")

    monkeypatch.setattr(geoloc.track, "write_track", boom)
    with pytest.raises(OSError):
        import_drive(trip, tmp_path / "rec")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trip"]


def test_stationary_trip_needs_a_heading(tmp_path):
    trip = tmp_path / "trip"
    trip.mkdir()
    shutil.copyfile(RIG, trip / "rig.json")
    (trip / f"{C1}.h264").write_bytes(b"".join(cv2.imencode(".jpg", coded_frame(i))[1].tobytes() for i in range(3)))
    (trip / f"{C1}.h264.timestamps").write_text("".join(f"{i} {T0 + i * DT}\n" for i in range(3)))
    (trip / "gnss.txt").write_text("".join(f"GPS[0] - {T0 - 400_000 + k * 200_000} lat: {LAT0} lon: {LON0} "
                                           "alt: 50.0\n" for k in range(6)))
    with pytest.raises(InputError, match="never moves.*--heading-deg"):
        import_drive(trip, tmp_path / "rec", build_cache=False)
    rep = import_drive(trip, tmp_path / "rec", build_cache=False, heading_deg=87.5)
    with open_recording(tmp_path / "rec", cache="off") as rec:
        assert rec.track.heading_deg.tolist() == [87.5] * 6 and not rec.track.heading_derived
    assert any("heading fixed at 87.5" in n for n in rep.notes)


@pytest.mark.parametrize(
    "breakage, words",
    [
        (lambda trip: (trip / "rig.json").unlink(), "no rig.json"),
        (lambda trip: [p.unlink() for p in trip.glob("*.txt")], "no GNSS log found"),
        (lambda trip: [p.unlink() for p in trip.glob("*.h264")], "no camera of rig.json has its video"),
        (lambda trip: (trip / f"{C1}.h264.timestamps").write_text(f"0 {T0}\n1 {T0 - 1}\n"), "line 2: timestamp"),
    ],
)
def test_unusable_trips_raise(tmp_path, breakage, words):
    trip = make_trip(tmp_path / "trip", n=3)
    breakage(trip)
    with pytest.raises(InputError, match=words):
        import_drive(trip, tmp_path / "rec", build_cache=False)
    assert not (tmp_path / "rec").exists()


def test_parse_gnss_log_sorts_and_drops_duplicates(tmp_path):
    p = tmp_path / "g.txt"
    p.write_text("GPS[0] - 3000000 lat: 63.1 lon: 10.1 alt: 5\n"
                 "GPS[0] - 1000000 lat: 63.0 lon: 10.0 alt: 5\n"
                 "GPS[0] - 1000000 lat: 63.05 lon: 10.0 alt: 5\n"
                 "GPS[2] - 2000000 lat: 63.2 lon: 10.2 alt: 7\n"
                 "GPS[0] - 2000000 lat: 91.0 lon: 10.0 alt: 5\n")
    logs = parse_gnss_log(p)
    assert [g.receiver for g in logs] == [0, 2]
    g = logs[0]
    assert g.t_us.tolist() == [1000000, 3000000] and g.lat.tolist() == [63.0, 63.1]
    assert g.junk == 1 and "line 5: latitude/longitude out of range" in g.junk_examples[0]
    assert any("sorted" in d for d in g.dropped) and any("repeated timestamp" in d for d in g.dropped)


def test_cli_import_drive(tmp_path, capsys):
    from geoloc.cli import main

    trip = make_trip(tmp_path / "trip")
    assert main(["import-drive", str(trip), "--out", str(tmp_path / "rec"), "--no-cache"]) == 0
    out = capsys.readouterr().out
    assert f"camera {C1}: {N} frames" in out and "GNSS: gnss50_vehicle.txt GPS[0]" in out
    assert main(["import-drive", str(trip), "--out", str(tmp_path / "rec")]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["check-recording", str(tmp_path / "rec")]) == 0
    assert "heading derived (course over ground)" in capsys.readouterr().out
