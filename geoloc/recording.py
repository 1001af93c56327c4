"""A recorded drive: a folder with the rig, the GNSS track, each camera's frames and optional truth.

    rig.json                      DriveWorks rig, unchanged
    track.csv                     GNSS track (geoloc.track)
    cameras/<sensor>/frames.csv   frame, t_us, file  (+ the JPEG files)      } one of the two per camera
    cameras/<sensor>.h264|.h265|.mp4  video + <video>.timestamps (DriveWorks)}
    truth.csv                     optional: object_id, kind (marker|sign), e_utm33, n_utm33, h (EPSG:25833)
    clicks_truth.csv              optional (simulator): object_id, camera, frame, t_us, u, v, distance_m
    nvdb/                         optional: cached NVDB pages and signs.csv
    recording.json                optional: name, description, simulator parameters

`open_recording(path)` validates it all. Fatal problems raise `InputError` naming the file and row: no or
broken rig.json / track.csv, timestamps out of order, frames.csv without its columns, a camera file or folder
named after no rig camera, no camera with frames, broken optional files. Everything else is a warning in
`Recording.problems` ("cameras/C1/frames.csv: row 17: file 000016.jpg is missing") and the recording opens, with
bad frames in the camera's `unreadable` set. Opening reads no image (10,000 frames open in a few tens of ms).
The full format: docs/recording-format.md.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from geoloc.errors import InputError
from geoloc.frames import MAX_LISTED, FrameSource, JpegFolderSource, VideoSource, listed_problems, runs
from geoloc.io import read_csv_checked

__all__ = ["Recording", "open_recording", "summary", "write_frames_csv", "VIDEO_SUFFIXES", "TRUTH_KINDS",
           "CLICKS_TRUTH_COLUMNS"]

VIDEO_SUFFIXES = (".h264", ".h265", ".mp4")
TRUTH_COLUMNS = ("object_id", "kind", "e_utm33", "n_utm33", "h")
TRUTH_KINDS = ("marker", "sign")
CLICKS_TRUTH_COLUMNS = ("object_id", "camera", "frame", "t_us", "u", "v", "distance_m")
TRUTH_FAR_M = 5_000.0  # a truth object further than this from every fix is reported (swapped e/n, wrong zone)


@dataclass
class Recording:
    """An opened recording. `cameras` holds only rig cameras that have frames (name -> FrameSource)."""

    path: Path
    name: str
    rig: object
    track: object
    cameras: dict[str, FrameSource]
    truth: pd.DataFrame | None = None
    clicks_truth: pd.DataFrame | None = None
    nvdb_dir: Path | None = None
    meta: dict = field(default_factory=dict)
    open_problems: list[str] = field(default_factory=list)

    @property
    def problems(self) -> list[str]:
        """Warnings found at open time plus those the cameras found since (e.g. undecodable JPEGs)."""
        out = list(self.open_problems)
        for src in self.cameras.values():
            out += src.problems
        return out

    def camera(self, name: str) -> FrameSource:
        try:
            return self.cameras[name]
        except KeyError:
            have = ", ".join(self.cameras) or "none"
            raise KeyError(f"no camera {name!r} with frames in {self.path} (cameras: {have})") from None

    def frame_t_us(self, camera: str, frame) -> np.ndarray | int:
        """Time stamp(s) of frame index(es) of `camera`."""
        src = self.camera(camera)
        t = src.t_us[np.asarray(frame, dtype=np.int64)]
        return int(t) if np.ndim(t) == 0 else t

    def frame_pose(self, camera: str, frame, latency_ms: float = 0.0):
        """The track's interpolated Pose at the time(s) of frame(s) `frame` of `camera` (status NO_POSE outside
        the track). `frame` may be an int or an array of ints; the Pose arrays always have length N."""
        return self.track.pose_at(np.atleast_1d(self.frame_t_us(camera, frame)), latency_ms)

    @property
    def duration_s(self) -> float:
        """From the first to the last frame over all cameras."""
        t0 = min(int(s.t_us[0]) for s in self.cameras.values())
        t1 = max(int(s.t_us[-1]) for s in self.cameras.values())
        return (t1 - t0) * 1e-6

    def close(self) -> None:
        for src in self.cameras.values():
            src.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self) -> str:
        cams = ", ".join(f"{k}: {v.n_frames}" for k, v in self.cameras.items())
        return f"Recording({str(self.path)!r}, cameras {{{cams}}}, {len(self.problems)} problem(s))"


# --------------------------------------------------------------------------------------------------- loading


def _rig_size(rig_cam) -> tuple[int, int] | None:
    model = getattr(rig_cam, "model", None)
    w, h = getattr(model, "width", None), getattr(model, "height", None)
    return (int(w), int(h)) if w and h else None


def _relabel(exc: InputError, path: Path, label: str) -> InputError:
    """The same error with the file named relative to the recording folder."""
    src = exc.source
    if src is not None and src == str(path):
        src = label
    return InputError(exc.problem, src, exc.where)


def _load_rig(path: Path):
    from geoloc.rig import load_rig

    try:
        return load_rig(path)
    except InputError as exc:
        raise _relabel(exc, path, "rig.json") from None


def _load_track(path: Path, max_gap_s: float = 1.0):
    from geoloc.track import load_track

    try:
        return load_track(path, max_gap_s=max_gap_s)
    except InputError as exc:
        raise _relabel(exc, path, "track.csv") from None


def _find_cameras(root: Path, rig_names: list[str]) -> tuple[dict[str, tuple[str, Path]], list[str]]:
    """cameras/ entries -> {camera: ("jpeg", folder) | ("video", file)}, and warnings. Raises for unknown names."""
    cam_dir = root / "cameras"
    problems: list[str] = []
    found: dict[str, tuple[str, Path]] = {}
    if not cam_dir.is_dir():
        raise InputError("no cameras/ folder (each camera's frames go in cameras/<sensor name>/ or in "
                         "cameras/<sensor name>.h264 with its .timestamps)", str(root))
    videos: dict[str, Path] = {}
    folders: dict[str, Path] = {}
    for e in sorted(cam_dir.iterdir()):
        n = e.name
        if n.startswith("."):
            continue  # .cache and temporary folders
        if e.is_dir():
            folders[n] = e
        elif n.endswith(".timestamps"):
            if not (cam_dir / n[: -len(".timestamps")]).is_file():
                problems.append(f"cameras/{n}: no video {n[: -len('.timestamps')]} beside it; ignored")
        elif e.suffix.lower() in VIDEO_SUFFIXES:
            videos.setdefault(e.name[: -len(e.suffix)], e)
        else:
            problems.append(f"cameras/{n}: not a camera folder or video; ignored")
    for name, p in list(folders.items()) + list(videos.items()):
        if name not in rig_names:
            kind = "folder" if p.is_dir() else "video"
            raise InputError(f"camera {kind} {name!r} is not a camera of rig.json (rig cameras: "
                             f"{', '.join(rig_names)})", f"cameras/{p.name}")
    for name in rig_names:
        if name in folders:
            found[name] = ("jpeg", folders[name])
            if name in videos:
                problems.append(f"cameras/{videos[name].name}: camera {name} also has a JPEG folder, which is "
                                "used; the video is ignored")
        elif name in videos:
            found[name] = ("video", videos[name])
    return found, problems


def _outside_track(src: FrameSource, track, label: str, describe) -> list[str]:
    """Warnings for frames whose time has no pose (before/after the track, or in a gap), grouped in runs."""
    pose = track.pose_at(src.t_us)
    bad = np.flatnonzero(pose.status != 0)
    if bad.size == 0:
        return []
    t0, t1 = int(track.t_us[0]), int(track.t_us[-1])
    out = []
    for a, b in runs(bad)[:MAX_LISTED]:
        ta, tb = int(src.t_us[a]), int(src.t_us[b])
        where = "outside the track" if tb < t0 or ta > t1 else "outside the track or in a gap of it"
        if a == b:
            out.append(f"{describe(a)}: frame t_us {ta} is {where} ({t0}..{t1})")
        else:
            out.append(f"{describe(a, b)}: {b - a + 1} frames, t_us {ta}..{tb}, are {where} ({t0}..{t1})")
    n_runs = len(runs(bad))
    if n_runs > MAX_LISTED:
        out.append(f"{label}: ... and {n_runs - MAX_LISTED} more runs of frames without a pose")
    return out


def _load_truth(path: Path, track, problems: list[str]) -> pd.DataFrame:
    src = "truth.csv"
    try:
        df = read_csv_checked(path, TRUTH_COLUMNS, numeric=("e_utm33", "n_utm33", "h"))
    except InputError as exc:
        raise InputError(exc.problem, src, exc.where) from None
    df["object_id"] = df["object_id"].str.strip()
    df["kind"] = df["kind"].str.strip().str.lower()
    empty = np.flatnonzero((df["object_id"] == "").to_numpy())
    if empty.size:
        raise InputError("object_id is empty", src, f"row {int(empty[0]) + 2}")
    bad = np.flatnonzero(~df["kind"].isin(TRUTH_KINDS).to_numpy())
    if bad.size:
        i = int(bad[0])
        raise InputError(f"kind is {df['kind'].iloc[i]!r}, not one of {', '.join(TRUTH_KINDS)}", src, f"row {i + 2}")
    dup = np.flatnonzero(df["object_id"].duplicated().to_numpy())
    if dup.size:
        i = int(dup[0])
        raise InputError(f"object_id {df['object_id'].iloc[i]!r} appears twice", src, f"row {i + 2}")
    e, n = df["e_utm33"].to_numpy(float), df["n_utm33"].to_numpy(float)
    bad = np.flatnonzero((e < 0) | (e > 1_200_000) | (n < 0) | (n > 9_400_000))
    if bad.size:
        i = int(bad[0])
        raise InputError(f"e_utm33={e[i]:.3f}, n_utm33={n[i]:.3f} is not a UTM zone 33 coordinate "
                         "(EPSG:25833 metres; are easting and northing swapped?)", src, f"row {i + 2}")
    if len(df):
        from geoloc import geodesy

        te, tn = geodesy.utm33_from_latlon(np.asarray(track.lat_deg), np.asarray(track.lon_deg))
        step = max(1, len(te) // 2000)
        te, tn = np.asarray(te)[::step], np.asarray(tn)[::step]
        d = np.sqrt(np.min((e[:, None] - te[None, :]) ** 2 + (n[:, None] - tn[None, :]) ** 2, axis=1))
        far = np.flatnonzero(d > TRUTH_FAR_M)
        problems += listed_problems(list(far), lambda i: f"{src}: row {i + 2}: object {df['object_id'].iloc[i]} is "
                            f"{d[i] / 1000:.1f} km from the nearest track fix")
    return df


def _load_clicks_truth(path: Path, cameras: dict[str, FrameSource], truth, problems: list[str]) -> pd.DataFrame:
    src = "clicks_truth.csv"
    try:
        df = read_csv_checked(path, CLICKS_TRUTH_COLUMNS, numeric=("frame", "t_us", "u", "v", "distance_m"),
                              integer=("frame", "t_us"))
    except InputError as exc:
        raise InputError(exc.problem, src, exc.where) from None
    df["object_id"] = df["object_id"].str.strip()
    df["camera"] = df["camera"].str.strip()
    known = df["camera"].isin(list(cameras)).to_numpy()
    unknown = np.flatnonzero(~known)
    problems += listed_problems(list(unknown), lambda i: f"{src}: row {i + 2}: camera {df['camera'].iloc[i]!r} has no "
                        "frames in this recording")
    bad_frame, bad_time = [], []
    for cam, rows in df[known].groupby("camera").groups.items():
        s = cameras[cam]
        rows = np.asarray(rows)
        fr = df.loc[rows, "frame"].to_numpy(np.int64)
        out = (fr < 0) | (fr >= s.n_frames)
        bad_frame += list(rows[out])
        ok = rows[~out]
        mism = df.loc[ok, "t_us"].to_numpy(np.int64) != s.t_us[df.loc[ok, "frame"].to_numpy(np.int64)]
        bad_time += list(ok[mism])
    problems += listed_problems(sorted(bad_frame), lambda i: f"{src}: row {i + 2}: frame {df['frame'].iloc[i]} is "
                                f"not a frame of camera {df['camera'].iloc[i]}")
    problems += listed_problems(sorted(bad_time), lambda i: f"{src}: row {i + 2}: t_us {df['t_us'].iloc[i]} is not the "
                        f"time of frame {df['frame'].iloc[i]} of camera {df['camera'].iloc[i]}")
    if truth is not None:
        stray = np.flatnonzero(~df["object_id"].isin(set(truth["object_id"])).to_numpy())
        problems += listed_problems(list(stray), lambda i: f"{src}: row {i + 2}: object_id {df['object_id'].iloc[i]!r} "
                            "is not in truth.csv")
    return df


def open_recording(path, cache: str = "auto") -> Recording:
    """Open and validate a recording folder (see the module docstring).

    `cache` is passed to each VideoSource: "auto" (build the JPEG frame cache in the background on first use),
    "build" (build it now), "off" (never write one).
    """
    root = Path(path)
    if not root.is_dir():
        raise InputError("not a folder (a recording is a folder with rig.json, track.csv and cameras/)", str(root))
    problems: list[str] = []
    if not (root / "rig.json").is_file():
        raise InputError("no rig.json: a recording needs its DriveWorks rig file", str(root))
    if not (root / "track.csv").is_file():
        raise InputError("no track.csv: a recording needs its GNSS track", str(root))
    rig = _load_rig(root / "rig.json")
    meta: dict = {}
    if (root / "recording.json").is_file():
        try:
            meta = json.loads((root / "recording.json").read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError) as exc:
            raise InputError(f"not valid JSON ({exc})", "recording.json") from None
        if not isinstance(meta, dict):
            raise InputError("must be a JSON object", "recording.json")
    # a track of sparse fixes (road images every ~20 m, geoloc.vegbilder) says how far apart its fixes may be
    gap = meta.get("track_max_gap_s", 1.0)
    if not isinstance(gap, (int, float)) or isinstance(gap, bool) or not gap > 0:
        raise InputError(f"must be a positive number of seconds, not {gap!r}", "recording.json", "track_max_gap_s")
    track = _load_track(root / "track.csv", float(gap))
    problems += [n.replace(str(root / "track.csv"), "track.csv") for n in getattr(track, "notes", []) if "gap" in n]

    rig_cams = dict(rig.cameras)
    found, cam_problems = _find_cameras(root, list(rig_cams))
    problems += cam_problems
    cameras: dict[str, FrameSource] = {}
    try:
        for name, (kind, p) in found.items():
            size = _rig_size(rig_cams[name])
            if kind == "jpeg":
                label = f"cameras/{name}"
                if not (p / "frames.csv").is_file():
                    problems.append(f"{label}/: no frames.csv; camera ignored")
                    continue
                src = JpegFolderSource(p, camera=name, label=label, expected_size=size)

                def describe(a, b=None, lab=f"{label}/frames.csv"):
                    return f"{lab}: row {a + 2}" if b is None else f"{lab}: rows {a + 2}-{b + 2}"
            else:
                label = f"cameras/{p.name}"
                ts = Path(str(p) + ".timestamps")
                if not ts.is_file():
                    problems.append(f"{label}: no timestamps file {ts.name} beside it; camera ignored")
                    continue
                src = VideoSource(p, camera=name, label=label, cache=cache, expected_size=size)

                def describe(a, b=None, lab=label):
                    return f"{lab}: frame {a}" if b is None else f"{lab}: frames {a}-{b}"
            if src.n_frames == 0:
                problems += src.problems
                problems.append(f"{label}: no frames; camera ignored")
                src.close()
                continue
            problems += _outside_track(src, track, label, describe)
            cameras[name] = src
        if not cameras:
            have = ", ".join(rig_cams)
            why = f"; {'; '.join(problems[:3])}" if problems else ""
            raise InputError(f"no camera with frames (rig cameras: {have}; put frames in cameras/<name>/ with "
                             f"frames.csv, or cameras/<name>.h264 with <name>.h264.timestamps){why}", str(root))
        truth = _load_truth(root / "truth.csv", track, problems) if (root / "truth.csv").is_file() else None
        clicks = None
        if (root / "clicks_truth.csv").is_file():
            clicks = _load_clicks_truth(root / "clicks_truth.csv", cameras, truth, problems)
    except BaseException:
        for s in cameras.values():
            s.close()
        raise
    nvdb = root / "nvdb"
    name = str(meta.get("name") or root.resolve().name)
    return Recording(path=root, name=name, rig=rig, track=track, cameras=cameras, truth=truth,
                     clicks_truth=clicks, nvdb_dir=nvdb if nvdb.is_dir() else None, meta=meta,
                     open_problems=problems)


def write_frames_csv(folder, t_us, files) -> Path:
    """Write `<folder>/frames.csv` (frame, t_us, file; atomically) for a JPEG camera folder; returns its path.

    For writers of recordings (the simulator, tests): frame numbers are 0..n-1 in the given order."""
    from geoloc.io import write_csv_atomic

    t = np.asarray(t_us, dtype=np.int64)
    files = [str(f) for f in files]
    if len(files) != t.size:
        raise ValueError(f"{t.size} times but {len(files)} files")
    df = pd.DataFrame({"frame": np.arange(t.size), "t_us": t, "file": files})
    return write_csv_atomic(df, Path(folder) / "frames.csv")


def summary(rec: Recording) -> str:
    """A few lines for people: cameras, frames, duration, track, truth, problems."""
    from geoloc import geodesy

    tr = rec.track
    e, n = geodesy.enu_from_latlon(tr.lat_deg[:-1], tr.lon_deg[:-1], tr.lat_deg[1:], tr.lon_deg[1:])
    length = float(np.sum(np.hypot(e, n)))
    lines = [f"recording {rec.name} ({rec.path})"]
    for name, s in rec.cameras.items():
        dur = (int(s.t_us[-1]) - int(s.t_us[0])) * 1e-6
        fps = (s.n_frames - 1) / dur if dur > 0 else float("nan")
        kind = getattr(s, "kind", "?")
        extra = ""
        if isinstance(s, VideoSource):
            extra = ", frame cache ready" if s.cached else ", no frame cache yet"
        lines.append(f"  camera {name}: {s.n_frames} frames ({kind}{extra}), {dur:.1f} s, {fps:.1f} fps, "
                     f"{len(s.unreadable)} unreadable")
    heading = "derived (course over ground)" if getattr(tr, "heading_derived", False) else "measured"
    lines.append(f"  track: {len(tr)} fixes, {tr.duration_s:.1f} s, {length:.0f} m, heading {heading}")
    lines.append(f"  frames span {rec.duration_s:.1f} s")
    if rec.truth is not None:
        kinds = rec.truth["kind"].value_counts().to_dict()
        lines.append(f"  truth: {len(rec.truth)} objects ({', '.join(f'{v} {k}' for k, v in kinds.items())})")
    else:
        lines.append("  truth: none")
    if rec.clicks_truth is not None:
        lines.append(f"  clicks_truth: {len(rec.clicks_truth)} rows")
    if rec.nvdb_dir is not None:
        lines.append(f"  nvdb: {os.path.relpath(rec.nvdb_dir, rec.path)}/")
    probs = rec.problems
    lines.append(f"  problems: {len(probs)}")
    lines += [f"    {p}" for p in probs]
    return "\n".join(lines)
