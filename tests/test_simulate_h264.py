"""`geoloc simulate --video h264`: the simulator writes each camera as a true H.264 elementary stream (ffmpeg /
libx264) with DriveWorks timestamps, and the recording opens with every frame at its time."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from geoloc import simulate as sim
from geoloc.annexb import scan_stream
from geoloc.errors import InputError
from geoloc.recording import open_recording

pytestmark = pytest.mark.shared  # the NAPLab rig in ../shared/reference/rigs


def test_simulated_h264_drive_matches_the_jpeg_drive(tmp_path):
    jpg = sim.simulate("demo", tmp_path / "jpg", seed=3, frame_step=30)
    vid = sim.simulate("demo", tmp_path / "vid", seed=3, frame_step=30, video="h264")
    cam = jpg.cameras[0]
    video = tmp_path / "vid" / "cameras" / f"{cam}.h264"
    assert not (tmp_path / "vid" / "cameras" / cam).exists()
    idx = scan_stream(video)
    assert idx.codec == "h264" and idx.n_pictures == jpg.n_frames[cam] == vid.n_frames[cam]
    assert idx.key_pictures[:2] == [0, 30] or idx.n_pictures <= 30
    meta = json.loads((tmp_path / "vid" / "recording.json").read_text())
    assert meta["video"]["format"] == "h264" and meta["video"]["gop"] == 30
    with open_recording(tmp_path / "jpg") as a, open_recording(tmp_path / "vid", cache="off") as b:
        sa, sb = a.cameras[cam], b.cameras[cam]
        assert b.problems == [] and type(sb).__name__ == "VideoSource"
        assert np.array_equal(sa.t_us, sb.t_us)
        for i in (0, sa.n_frames // 2, sa.n_frames - 1):
            ia = cv2.cvtColor(sa.image(i), cv2.COLOR_BGR2GRAY).astype(float)
            ib = cv2.cvtColor(sb.image(i), cv2.COLOR_BGR2GRAY).astype(float)
            assert np.abs(ia - ib).mean() < 6.0, i  # the same rendered frame, through two codecs
            other = cv2.cvtColor(sa.image((i + 5) % sa.n_frames), cv2.COLOR_BGR2GRAY).astype(float)
            assert np.abs(other - ib).mean() > np.abs(ia - ib).mean()  # and not a neighbouring one


def test_unknown_video_format_is_refused_before_anything_is_written(tmp_path):
    with pytest.raises(InputError, match="video"):
        sim.simulate("demo", tmp_path / "x", video="mjpeg")
    assert list(tmp_path.iterdir()) == []


def test_without_ffmpeg_h264_is_refused_and_jpeg_still_works(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    monkeypatch.delenv("GEOLOC_FFMPEG", raising=False)
    with pytest.raises(InputError, match="ffmpeg"):
        sim.simulate("demo", tmp_path / "x", frame_step=200, video="h264")
    s = sim.simulate("demo", tmp_path / "y", frame_step=200)  # the JPEG fallback needs no ffmpeg
    assert s.n_frames[s.cameras[0]] > 0
