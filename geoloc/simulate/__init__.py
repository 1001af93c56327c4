"""Drive simulator: scenarios with known truth, rendered through a real DriveWorks rig, written as recordings.

`simulate(scenario, out_dir, seed=0, camera="C3_tricam120", knobs=Knobs(), render=True) -> SimSummary` writes
a complete recording folder (see docs/recording-format.md and docs/simulator.md):

    rig.json            byte-for-byte copy of the NAPLab rig (the NOMINAL calibration)
    track.csv           5 Hz GNSS fixes of the rig's GNSS sensor, with noise, stamped late by the GNSS latency
    cameras/<name>/     frames.csv + JPEG frames (1920x1208, 30 fps) rendered through the TRUE camera
                        (or, video="h264", cameras/<name>.h264 + .timestamps: a true H.264 stream via ffmpeg)
    truth.csv           object_id, kind (marker|sign), e_utm33, n_utm33, h (EPSG:25833, ellipsoidal height)
    clicks_truth.csv    object_id, camera, frame, t_us, u, v, distance_m: the exact pixel of each object's base
                        in every frame where it is inside the image, off the car mask, in front and <= 40 m
    nvdb/               a simulated NVDB cache (V4 pages, query.json, signs.csv, truth_labels.csv)
    recording.json      scenario, seed, knobs, cameras, truth latency and calibration offsets, runs, description

The folder is built in a temporary folder beside `out_dir` and renamed into place at the end.

One concept per module:

    paths.py        road and drive geometry: Path2D (lines, arcs, clothoids), OffsetPath, SpeedProfile
    scene.py        the flat world (anchor, ground height), Road, Area, SimObject, World, truth_table
    scenarios.py    Scenario, Run and the five builders: stationary, approach, urban, highway, demo (SCENARIOS)
    sensors.py      Knobs, the true (perturbed) rig, the noisy late GNSS track, frame times, clicks_truth,
                    click noise, the seeded random streams
    nvdb_out.py     the simulated NVDB set (ok / displaced / centreline / missing / extra) as a cache folder
    render.py       the renderer: the world drawn through each camera model (terrain, roads, sign faces)
    writer.py       the frames (through render.py), recording.json (the folder is built aside and swapped in by
                    geoloc.io.replace_dir_atomically)
    __init__.py     this driver, `simulate`, and the public names

Truth versus what the recording says
------------------------------------
The world is a flat plane (a local ENU frame anchored at `ANCHOR_LAT, ANCHOR_LON`, near NTNU Trondheim, at
ellipsoidal height `GROUND_H_M`); the vehicle drives on it without pitch or roll. The TRUE camera used for the
frames and for `clicks_truth.csv` is the rig's nominal camera perturbed by the calibration knobs
(`RigCamera.with_extrinsics_offset(d_pitch_deg=calib_pitch_deg, d_yaw_deg=calib_yaw_deg,
d_t_m=(0, 0, cam_height_m))`), while `rig.json` keeps the nominal calibration: locating with the recording's rig
shows the calibration error, as it would on a real car. Likewise `track.csv` holds noisy, late-stamped fixes
(a fix measured at true time t is stamped t + latency) while the clicks come from the true pose at the exact
frame time. Click noise is not in the file: `add_click_noise` applies it (the benchmark does).

Pixels of objects come from `geoloc.project.pose_points_to_rig` and `geoloc.ground.rig_to_pixel` (the forward
model of `geoloc.locate`), evaluated at the true antenna pose: latitude, longitude and the heading from true
north at the vehicle.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from geoloc.errors import InputError
from geoloc.io import atomic_write_text, replace_dir_atomically, write_csv_atomic
from geoloc.rig import load_rig
from geoloc.simulate import writer
from geoloc.simulate.nvdb_out import nvdb_set, write_nvdb
from geoloc.simulate.scenarios import (
    DEFAULT_CAMERA,
    FRONT_CAMERAS,
    SCENARIOS,
    Scenario,
    get_scenario,
    scenario_names,
)
from geoloc.simulate.scene import ANCHOR_LAT, ANCHOR_LON, GROUND_H_M, truth_table
from geoloc.simulate.sensors import (
    FRAME_RATE_HZ,
    MAX_CLICK_RANGE_M,
    T0_US,
    Knobs,
    add_click_noise,
    compute_clicks_truth,
    frame_times,
    make_track,
    true_pose,
    true_rig,
)
from geoloc.simulate.writer import JPEG_QUALITY
from geoloc.track import Track, write_track

__all__ = [
    "ANCHOR_LAT", "ANCHOR_LON", "DEFAULT_CAMERA", "FRAME_RATE_HZ", "FRONT_CAMERAS", "GROUND_H_M", "JPEG_QUALITY",
    "Knobs", "MAX_CLICK_RANGE_M", "SCENARIOS", "SimSummary", "Scenario", "T0_US", "add_click_noise",
    "default_rig_path", "get_scenario", "scenario_names", "simulate", "true_pose", "true_rig",
]

RIG_FILE = "naplab_ntnu_kia_niro_8cam_rig.json"
DEFAULT_KNOBS = Knobs()  # the realistic defaults (frozen)


def default_rig_path() -> Path:
    """The NAPLab rig in ../shared/reference/rigs (read in place), or $GEOLOC_SIM_RIG."""
    env = os.environ.get("GEOLOC_SIM_RIG")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "shared" / "reference" / "rigs" / RIG_FILE


@dataclass
class SimSummary:
    scenario: str
    out_dir: Path
    seed: int
    cameras: list
    n_frames: dict  # camera -> frames written (0 when not rendered)
    n_clicks: int
    n_objects: int
    duration_s: float
    seconds: float
    rendered: bool
    truth_latency_ms: float
    knobs: Knobs
    track: Track | None = None
    truth: pd.DataFrame | None = None
    clicks_truth: pd.DataFrame | None = None
    meta: dict = field(default_factory=dict)

    def line(self) -> str:
        frames = ", ".join(f"{k}: {v}" for k, v in self.n_frames.items())
        return (f"{self.scenario}: {self.duration_s:.1f} s drive, {self.n_objects} objects, {self.n_clicks} "
                f"clicks_truth rows, frames {{{frames}}}, written to {self.out_dir} in {self.seconds:.1f} s")


@dataclass
class _Setup:
    """A checked request: the scenario with its cameras resolved against the rig, the rig as written and as it
    really is, and the frame decimation."""

    scenario: Scenario
    rig_path: Path
    rig: object  # geoloc.rig.Rig, nominal (rig.json)
    rig_true: object  # the same rig, cameras perturbed by the calibration knobs
    camera: str
    frame_step: int


@dataclass
class _Drive:
    """What a simulated drive wrote, kept in memory for the summary."""

    track: Track
    truth: pd.DataFrame
    clicks: pd.DataFrame
    n_frames: dict
    nvdb_meta: dict | None


def simulate(
    scenario: str,
    out_dir,
    seed: int = 0,
    camera: str = DEFAULT_CAMERA,
    knobs: Knobs = DEFAULT_KNOBS,
    render: bool = True,
    frame_step: int | None = None,
    jpeg_quality: int = JPEG_QUALITY,
    threads: int = 2,
    rig_path=None,
    progress=None,
    flat: bool = False,
    video: str | None = None,
) -> SimSummary:
    """Simulate `scenario` and write a recording to `out_dir` (replaced atomically if it exists).

    `camera` is the camera for the one-camera scenarios (urban, highway, demo); stationary and approach always
    use the three front cameras. `render=False` writes everything but the frames (cameras/ is left out; the
    benchmark needs only rig, track, truth and clicks_truth), and clicks_truth then covers every 30 fps frame.
    `frame_step` renders every Nth 30 fps frame (renumbered 0, 1, 2 ... at 30/N fps); default the scenario's
    (1; terrain: 6). `flat=True` simulates a terrain scenario's flat twin (same road plan and objects, every
    height zero, no pitch or roll); the other scenarios are flat anyway. `video="h264"` writes each camera as a
    true H.264 elementary stream cameras/<name>.h264 + .timestamps (ffmpeg/libx264, GOP 30, B-frames) instead
    of a JPEG folder; it needs ffmpeg (InputError before anything is written if it is missing).
    """
    t_start = time.perf_counter()
    say = progress or (lambda msg: None)
    setup = _check(scenario, camera, knobs, frame_step, rig_path, flat)
    if video is not None:
        from geoloc.annexb import ffmpeg_path

        if video not in writer.VIDEO_FORMATS:
            raise InputError(f"unknown video format {video!r} (use {', '.join(writer.VIDEO_FORMATS)})", where="video")
        if render and ffmpeg_path() is None:
            raise InputError("writing H.264 needs ffmpeg (Debian: apt-get install ffmpeg); without --video the "
                             "frames are written as JPEG", "ffmpeg")
    sc = setup.scenario
    out_dir = Path(out_dir)
    with replace_dir_atomically(out_dir) as tmp:
        drive = _write_drive(tmp, setup, knobs, seed, render, jpeg_quality, threads, say, video)
        meta = writer.recording_meta(sc, seed, setup.camera, knobs, render, setup.frame_step, jpeg_quality,
                                     drive.nvdb_meta, _lab_latency(setup.rig, drive.track, drive.clicks, knobs, seed),
                                     video)
        atomic_write_text(tmp / "recording.json", json.dumps(meta, indent=2) + "\n")
    return SimSummary(
        scenario=scenario, out_dir=out_dir, seed=int(seed), cameras=list(sc.cameras), n_frames=drive.n_frames,
        n_clicks=len(drive.clicks), n_objects=len(sc.world.objects), duration_s=sc.duration_s,
        seconds=time.perf_counter() - t_start, rendered=bool(render), truth_latency_ms=knobs.gnss_latency_ms,
        knobs=knobs, track=drive.track, truth=drive.truth, clicks_truth=drive.clicks, meta=meta,
    )


def _check(scenario: str, camera: str, knobs: Knobs, frame_step: int | None, rig_path, flat: bool = False) -> _Setup:
    """Every check of a request, before anything is written (InputError names the bad input)."""
    sc = get_scenario(scenario, camera, flat=flat)
    rig_path = Path(rig_path) if rig_path is not None else default_rig_path()
    if not rig_path.is_file():
        raise InputError("rig file not found (set GEOLOC_SIM_RIG or pass rig_path)", str(rig_path))
    rig = load_rig(rig_path)
    sc.cameras = [rig.camera(c).name for c in sc.cameras]  # InputError for unknown names; prefixes resolved
    camera = rig.camera(camera).name
    if knobs.gnss_rate_hz <= 0:
        raise InputError("must be positive", where="gnss_rate_hz")
    rig_t = true_rig(rig, knobs)
    step = int(frame_step or sc.frame_step)
    if step < 1:
        raise InputError("must be at least 1", where="frame_step")
    return _Setup(sc, rig_path, rig, rig_t, camera, step)


def _write_drive(tmp: Path, setup: _Setup, knobs: Knobs, seed: int, render: bool, jpeg_quality: int,
                 threads: int, say, video: str | None = None) -> _Drive:
    """Simulate the drive and write everything but recording.json into `tmp`."""
    sc = setup.scenario
    shutil.copyfile(setup.rig_path, tmp / "rig.json")
    track = make_track(sc, setup.rig, knobs, seed)
    write_track(track, tmp / "track.csv")
    truth = truth_table(sc.world, sc.terrain)
    write_csv_atomic(truth.round({"e_utm33": 4, "n_utm33": 4, "h": 4, "height_above_road_m": 4}), tmp / "truth.csv")
    t_frames = frame_times(sc, setup.frame_step if render else 1)
    clicks = pd.concat([compute_clicks_truth(sc, setup.rig_true, c, t_frames) for c in sc.cameras],
                       ignore_index=True)
    clicks = writer.format_clicks(clicks)
    write_csv_atomic(clicks, tmp / "clicks_truth.csv")
    n_frames = {c: 0 for c in sc.cameras}
    if render:
        n_frames = writer.write_frames(tmp / "cameras", sc, setup.rig_true, t_frames, seed, jpeg_quality,
                                       threads, say, video, FRAME_RATE_HZ / setup.frame_step)
    nvdb_meta = None
    if sc.nvdb and any(o.kind == "sign" for o in sc.world.objects):
        table, labels = nvdb_set(sc, seed)
        nvdb_meta = write_nvdb(tmp / "nvdb", table, labels, track.bbox_utm33(margin_m=60.0))
    return _Drive(track, truth, clicks, n_frames, nvdb_meta)


def _lab_latency(rig, track: Track, clicks: pd.DataFrame, knobs: Knobs, seed: int):
    """The car's GNSS latency as a lab would calibrate it: estimated from a clicked drive (here this drive's own
    clicks with click noise), never copied from the truth."""
    from geoloc.latency import estimate_latency

    return estimate_latency(rig, track, add_click_noise(clicks, knobs.click_sigma_px, seed=seed + 1))
