"""Writing a simulated recording folder: frames rendered, recording.json described.

The driver (`geoloc.simulate.simulate`) computes the drive, builds the folder aside and swaps it in
(`geoloc.io.replace_dir_atomically`), and calls these: `format_clicks` (clicks_truth.csv's rounding), `write_frames`
(cameras/<name>/: JPEG frames through `render` and frames.csv; or, with `video="h264"`, a true H.264 Annex-B
stream cameras/<name>.h264 written by ffmpeg/libx264 with its DriveWorks .timestamps, as a NAPLab car records)
and `recording_meta` (recording.json). The JPEG folder stays the default: it needs no ffmpeg (`make run` on a
machine without it), and the pinned simulator outputs (tests/test_simulate.py) are JPEG drives.
The NVDB set is written by `geoloc.simulate.nvdb_out`.
"""

from __future__ import annotations

from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from geoloc.io import write_csv_atomic
from geoloc.simulate.scenarios import Scenario
from geoloc.simulate.scene import ANCHOR_LAT, ANCHOR_LON, GROUND_H_M
from geoloc.simulate.sensors import FRAME_RATE_HZ, MAX_CLICK_RANGE_M, T0_US, Knobs

JPEG_QUALITY = 85


def format_clicks(df: pd.DataFrame) -> pd.DataFrame:
    """clicks_truth as written: u, v and distance_m rounded to 4 decimals."""
    out = df.copy()
    out["u"] = out["u"].round(4)
    out["v"] = out["v"].round(4)
    out["distance_m"] = out["distance_m"].round(4)
    return out


VIDEO_FORMATS = ("h264",)
VIDEO_GOP = 30
VIDEO_BFRAMES = 2


def write_frames(cameras_dir: Path, sc: Scenario, rig_true, t_us: np.ndarray, seed: int, quality: int,
                 threads: int, say, video: str | None = None, fps: float = 30.0) -> dict:
    """Render every camera of `sc` at the frame times `t_us` into cameras_dir/<name>/ (JPEG), or into
    cameras_dir/<name>.h264 + .timestamps (`video="h264"`); {camera: frames written}."""
    from geoloc.simulate.render import build_textures

    say(f"{sc.name}: building textures")
    textures = build_textures(sc.world, seed, terrain=sc.terrain)
    n_frames = {}
    for c in sc.cameras:
        say(f"{sc.name}: rendering {len(t_us)} frames of {c}" + (f" into {c}.h264" if video else ""))
        if video:
            n_frames[c] = _render_video(sc, rig_true.camera(c), textures, t_us, cameras_dir, c, threads, fps)
        else:
            n_frames[c] = _render_camera(sc, rig_true.camera(c), textures, t_us, cameras_dir / c, quality, threads)
    return n_frames


def _rendered(sc: Scenario, cam, textures, t_us: np.ndarray, threads: int):
    """The camera's frames as BGR arrays, in order (rendered `threads` at a time)."""
    from geoloc.simulate.render import Renderer

    renderer = Renderer(sc.world, cam, textures, sc.terrain)
    t_s = (t_us - T0_US) * 1e-6
    e, n, h, _ = sc.pose_enu(t_s)
    z, pitch, roll = sc.attitude(t_s)

    def one(i):
        return renderer.render(float(e[i]), float(n[i]), float(h[i]), float(z[i]), float(pitch[i]), float(roll[i]))

    with ThreadPoolExecutor(max(1, threads)) as pool:
        pending = deque()
        for i in range(len(t_us)):
            pending.append(pool.submit(one, i))
            if len(pending) > 2 * threads:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


def _render_video(sc: Scenario, cam, textures, t_us: np.ndarray, cameras_dir: Path, name: str, threads: int,
                  fps: float) -> int:
    """One camera as a true H.264 elementary stream (GOP 30, B-frames) and its DriveWorks timestamps."""
    from geoloc.annexb import write_stream

    cameras_dir.mkdir(parents=True, exist_ok=True)
    video = cameras_dir / f"{name}.h264"
    write_stream(video, _rendered(sc, cam, textures, t_us, threads), cam.model.width, cam.model.height, fps=fps,
                 bframes=VIDEO_BFRAMES, gop=VIDEO_GOP)
    (cameras_dir / f"{name}.h264.timestamps").write_text("".join(f"{i} {int(t)}\n" for i, t in enumerate(t_us)))
    return len(t_us)


def _render_camera(sc: Scenario, cam, textures, t_us: np.ndarray, folder: Path, quality: int, threads: int) -> int:
    """One camera's JPEG frames (rendered `threads` at a time, in order of submission) and its frames.csv."""
    from geoloc.simulate.render import Renderer

    folder.mkdir(parents=True, exist_ok=True)
    renderer = Renderer(sc.world, cam, textures, sc.terrain)
    t_s = (t_us - T0_US) * 1e-6
    e, n, h, _ = sc.pose_enu(t_s)
    z, pitch, roll = sc.attitude(t_s)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)]

    def one(i):
        img = renderer.render(float(e[i]), float(n[i]), float(h[i]), float(z[i]), float(pitch[i]), float(roll[i]))
        ok, buf = cv2.imencode(".jpg", img, params)
        if not ok:
            raise RuntimeError(f"JPEG encoding failed for frame {i}")
        (folder / f"{i:06d}.jpg").write_bytes(buf.tobytes())
        return i

    if threads > 1:
        with ThreadPoolExecutor(threads) as pool:
            pending = deque()
            for i in range(len(t_us)):
                pending.append(pool.submit(one, i))
                if len(pending) > 2 * threads:
                    pending.popleft().result()
            while pending:
                pending.popleft().result()
    else:
        for i in range(len(t_us)):
            one(i)
    frames = pd.DataFrame({"frame": np.arange(len(t_us)), "t_us": t_us,
                           "file": [f"{i:06d}.jpg" for i in range(len(t_us))]})
    write_csv_atomic(frames, folder / "frames.csv")
    return len(t_us)


def recording_meta(sc: Scenario, seed: int, camera: str, knobs: Knobs, render: bool, frame_step: int,
                   jpeg_quality: int, nvdb_meta: dict | None, latency_cal, video: str | None = None) -> dict:
    """recording.json: what was simulated, the knobs, the truth the files do not say, the runs, the NVDB counts.

    `latency_cal` is the `geoloc.latency` estimate from this drive's clicks (the GNSS latency as a lab would
    calibrate it, never copied from the truth); its value is None where the drive cannot tell (a parked car).
    """
    return {
        "name": f"simulated {sc.name} (seed {seed})",
        "gnss_latency_ms": round(latency_cal.latency_ms, 1) if latency_cal.observable else None,
        "gnss_latency_note": "estimated with geoloc.latency from this drive's clicks (1 px noise): "
                             + latency_cal.message,
        "description": sc.description,
        "simulated": True,
        "simulator": "geoloc.simulate",
        "scenario": sc.name,
        "mirrors": sc.mirrors,
        "seed": int(seed),
        "camera": camera if len(sc.cameras) == 1 else sc.cameras[-1],
        "cameras": list(sc.cameras),
        "rendered": bool(render),
        "frame_rate_hz": FRAME_RATE_HZ / (frame_step if render else 1),
        "jpeg_quality": int(jpeg_quality) if render else None,
        "knobs": knobs.to_dict(),
        "truth": {
            "gnss_latency_ms": knobs.gnss_latency_ms,
            "calibration_offset": {"d_roll_deg": knobs.calib_roll_deg, "d_pitch_deg": knobs.calib_pitch_deg,
                                   "d_yaw_deg": knobs.calib_yaw_deg, "d_height_m": knobs.cam_height_m,
                                   "note": "true camera = rig.json camera .with_extrinsics_offset(...)"},
            "anchor": {"lat": ANCHOR_LAT, "lon": ANCHOR_LON, "ground_h_m": GROUND_H_M},
            "max_click_range_m": MAX_CLICK_RANGE_M,
        },
        "t0_us": int(T0_US),
        "duration_s": round(sc.duration_s, 3),
        "runs": [{"name": r.name, "t_start_us": int(T0_US + round(r.t_start_s * 1e6)),
                  "t_end_us": int(T0_US + round(r.t_end_s * 1e6)), "description": r.description,
                  "objects": r.objects, "speed_kmh": r.speed_kmh} for r in sc.runs],
        "nvdb": nvdb_meta,
    } | ({"terrain": sc.terrain.describe()} if sc.terrain is not None else {}) | (
        {"video": {"format": video, "encoder": "ffmpeg libx264", "gop": VIDEO_GOP, "bframes": VIDEO_BFRAMES},
         "jpeg_quality": None} if video and render else {})
