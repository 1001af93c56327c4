"""Import a DriveWorks (NAPLab) trip folder as a recording: `geoloc import-drive TRIP_DIR --out RECORDING_DIR`.

The trip layout the NAPLab tools write:

    rig.json                         camera sensors say  video=<name>.h264,timestamp=<name>.h264.timestamps
    <name>.h264, <name>.h264.timestamps
    GNSS text logs, one per receiver, lines like
        GPS[0] - 1690000000123456 lat: 63.4183 lon: 10.4023 alt: 52.1

The recording gets rig.json copied byte for byte, a track.csv from one GNSS log (heading derived from the course
over ground, `heading_source = derived`), and each camera's video and timestamps hard-linked (copied when a link
is impossible or `copy=True`) as cameras/<sensor name>.h264 (+ .timestamps). The videos are not exploded into
JPEG folders: the originals stay the only copy of the pixels, and a JPEG frame cache (cameras/.cache/<name>/) is
built at import so random access is fast (skip it with `build_cache=False`; it is then built on first use).
Everything is written into a temporary folder beside the output and renamed into place at the end
(`geoloc.io.replace_dir_atomically`). The videos are read by `geoloc.frames.VideoSource`: a raw H.264/H.265
Annex-B stream is counted from its NAL headers, so the report lists frames before the stream's first keyframe,
frame-count mismatches with the timestamps file (how many, where) and a last frame cut off by the end of the
file (found while the cache is built, then dropped).
"""

from __future__ import annotations

import json
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geoloc.errors import InputError
from geoloc.frames import VideoSource, read_timestamps
from geoloc.io import replace_dir_atomically

__all__ = ["GnssLog", "ImportReport", "find_gnss_logs", "import_drive", "parse_gnss_log", "rig_gnss_sensors"]

GPS_LINE = re.compile(
    r"GPS\[(?P<rx>\d+)\]\s*-?\s*(?P<t>\d+)\s+lat:\s*(?P<lat>[-+]?[\d.]+(?:[eE][-+]?\d+)?)\s*,?\s*"
    r"lon:\s*(?P<lon>[-+]?[\d.]+(?:[eE][-+]?\d+)?)(?:\s*,?\s*alt:\s*(?P<alt>[-+]?[\d.]+(?:[eE][-+]?\d+)?))?"
)
LOG_SUFFIXES = ("", ".txt", ".log", ".gnss", ".gps", ".dat", ".csv")
SHOW_JUNK = 5


# ---------------------------------------------------------------------------------------------- GNSS logs


@dataclass
class GnssLog:
    """One receiver's fixes from one text log (sorted by time, duplicates dropped)."""

    path: Path
    receiver: int
    t_us: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    alt: np.ndarray | None
    n_lines: int = 0
    junk: int = 0  # lines of the file that are not a usable fix (shared by all receivers of the file)
    junk_examples: list[str] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)  # what was removed from this receiver's fixes and why

    @property
    def name(self) -> str:
        return f"{self.path.name} GPS[{self.receiver}]"

    def __len__(self) -> int:
        return int(self.t_us.size)


def parse_gnss_log(path) -> list[GnssLog]:
    """All receivers found in one GNSS text log. Junk lines are counted and the first few kept with their line
    numbers; fixes with lat=lon=0 or out-of-range coordinates count as junk."""
    path = Path(path)
    per: dict[int, list[tuple[int, float, float, float | None]]] = {}
    junk = 0
    examples: list[str] = []
    n_lines = 0
    with open(path, encoding="utf-8", errors="replace") as f:
        for n, line in enumerate(f, start=1):
            n_lines = n
            s = line.strip()
            if not s:
                continue
            m = GPS_LINE.search(s)
            why = None
            if m is None:
                why = "not a 'GPS[i] - <t_us> lat: <deg> lon: <deg> alt: <m>' line"
            else:
                lat, lon = float(m["lat"]), float(m["lon"])
                alt = float(m["alt"]) if m["alt"] is not None else None
                if not (np.isfinite(lat) and np.isfinite(lon)) or abs(lat) > 90 or abs(lon) > 180:
                    why = "latitude/longitude out of range"
                elif lat == 0.0 and lon == 0.0:
                    why = "no fix (lat = lon = 0)"
                elif alt is not None and not np.isfinite(alt):
                    why = "altitude is not a number"
            if why:
                junk += 1
                if len(examples) < SHOW_JUNK:
                    examples.append(f"{path.name}: line {n}: {why}: {s[:80]!r}")
                continue
            per.setdefault(int(m["rx"]), []).append((int(m["t"]), lat, lon, alt))
    logs = []
    for rx, rows in sorted(per.items()):
        t = np.array([r[0] for r in rows], dtype=np.int64)
        lat = np.array([r[1] for r in rows])
        lon = np.array([r[2] for r in rows])
        alts = [r[3] for r in rows]
        dropped = []
        alt = None if any(a is None for a in alts) else np.array(alts, dtype=float)
        if alt is None and any(a is not None for a in alts):
            dropped.append("some fixes have no alt:, so the track has no height")
        order = np.argsort(t, kind="stable")
        if np.any(np.diff(t) < 0):
            dropped.append(f"{int(np.sum(np.diff(t) < 0))} fix(es) out of time order were sorted")
        t, lat, lon = t[order], lat[order], lon[order]
        alt = alt[order] if alt is not None else None
        keep = np.concatenate([[True], np.diff(t) > 0])
        if not keep.all():
            dropped.append(f"{int((~keep).sum())} fix(es) with a repeated timestamp were dropped (first kept)")
            t, lat, lon = t[keep], lat[keep], lon[keep]
            alt = alt[keep] if alt is not None else None
        logs.append(GnssLog(path, rx, t, lat, lon, alt, n_lines, junk, examples, dropped))
    return logs


def find_gnss_logs(trip_dir) -> list[Path]:
    """Text files in the trip folder (and its direct subfolders) that contain at least one GPS[i] line."""
    trip = Path(trip_dir)
    cands = [p for p in sorted(trip.iterdir()) if p.is_file()]
    for d in sorted(trip.iterdir()):
        if d.is_dir() and not d.name.startswith("."):
            cands += [p for p in sorted(d.iterdir()) if p.is_file()]
    out = []
    for p in cands:
        if p.suffix.lower() not in LOG_SUFFIXES or p.name.endswith(".timestamps"):
            continue
        try:
            with open(p, "rb") as f:
                head = f.read(1 << 16).decode("utf-8", errors="replace")
        except OSError:
            continue
        if GPS_LINE.search(head):
            out.append(p)
    return out


def rig_gnss_sensors(rig_json: dict) -> list[dict]:
    """The rig's GNSS sensors (raw dicts) in file order: protocol gps.* or "gnss" in the name (as geoloc.rig)."""
    sensors = (rig_json.get("rig") or {}).get("sensors") or []
    out = []
    for s in sensors:
        if not isinstance(s, dict):
            continue
        proto = str(s.get("protocol", ""))
        name = str(s.get("name", ""))
        if not proto.startswith("camera.") and (proto.startswith("gps.") or "gnss" in name.lower()):
            out.append(s)
    return out


def _norm(s: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", s.lower()).strip("_")


def _sensor_keys(sensor: dict) -> list[str]:
    keys = [_norm(str(sensor.get("name", "")))]
    params = _parse_parameter(str(sensor.get("parameter", "")))
    if params.get("file"):
        keys.append(_norm(Path(params["file"]).stem))
    return [k for k in keys if k]


def _parse_parameter(s: str) -> dict[str, str]:
    out = {}
    for part in s.split(","):
        if "=" in part:
            k, v = part.split("=", 1)
            out[k.strip()] = v.strip()
    return out


def choose_receiver(logs: list[GnssLog], rig_json: dict, forced: Path | None = None) -> tuple[GnssLog, str]:
    """The receiver to use and why: `forced` file, else the log named after the rig's first GNSS sensor,
    else the receiver with the most fixes."""
    if not logs:
        raise InputError("no GNSS fixes found")
    if forced is not None:
        mine = [g for g in logs if g.path.resolve() == forced.resolve()]
        if not mine:
            raise InputError("has no 'GPS[i] - <t_us> lat: .. lon: .. alt: ..' lines", str(forced))
        g = max(mine, key=len)
        return g, f"{g.name}: chosen with --gnss ({len(g)} fixes)"
    sensors = rig_gnss_sensors(rig_json)
    if sensors:
        first = sensors[0]
        keys = _sensor_keys(first)
        match = [g for g in logs if any(k in _norm(g.path.stem) for k in keys)]
        if match:
            g = max(match, key=len)
            return g, (f"{g.name}: matches the rig's first GNSS sensor {first.get('name')!r} by file name "
                       f"({len(g)} fixes)")
    g = max(logs, key=len)
    others = ", ".join(f"{o.name} {len(o)}" for o in logs if o is not g)
    why = "no log is named after the rig's first GNSS sensor" if sensors else "the rig has no GNSS sensor"
    return g, f"{g.name}: the receiver with the most fixes ({len(g)}; {why}{'; others: ' + others if others else ''})"


# --------------------------------------------------------------------------------------------------- import


@dataclass
class ImportReport:
    out: Path
    cameras: dict[str, int]  # camera -> frames
    gnss: str  # which receiver and why
    n_fixes: int
    heading: str  # "derived" (course over ground) or "fixed" (--heading-deg)
    junk_lines: int
    junk_examples: list[str]
    linked: bool
    cache_built: bool
    notes: list[str]
    problems: list[str]

    def lines(self) -> list[str]:
        out = [f"imported into {self.out}"]
        for c, n in self.cameras.items():
            out.append(f"  camera {c}: {n} frames")
        out.append(f"  GNSS: {self.gnss}")
        how = "derived from the course over ground" if self.heading == "derived" else "fixed (--heading-deg)"
        out.append(f"  track: {self.n_fixes} fixes, heading {how}")
        if self.junk_lines:
            out.append(f"  GNSS log: {self.junk_lines} junk line(s) skipped, e.g.:")
            out += [f"    {e}" for e in self.junk_examples]
        out.append(f"  videos {'hard-linked' if self.linked else 'copied'}; frame cache "
                   f"{'built' if self.cache_built else 'not built (built on first use)'}")
        out += [f"  note: {n}" for n in self.notes]
        out.append(f"  problems: {len(self.problems)}")
        out += [f"    {p}" for p in self.problems]
        return out


def link_or_copy(src: Path, dst: Path, copy: bool) -> bool:
    """Hard link src to dst (True), or copy it (False) when asked or when linking is not possible."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    if not copy:
        try:
            os.link(src, dst)
            return True
        except OSError:
            pass
    shutil.copyfile(src, dst)
    with open(dst, "rb") as f:
        os.fsync(f.fileno())
    return False


def _fsync_tree(root: Path) -> None:
    for d, _, files in os.walk(root):
        for name in files:
            try:
                with open(os.path.join(d, name), "rb") as f:
                    os.fsync(f.fileno())
            except OSError:
                pass


def import_drive(trip_dir, out_dir, gnss: str | os.PathLike | None = None, copy: bool = False,
                 build_cache: bool = True, force: bool = False, heading_deg: float | None = None,
                 progress=None) -> ImportReport:
    """Import a NAPLab/DriveWorks trip folder as a recording (see the module docstring).

    `gnss` forces the GNSS log to use; `heading_deg` gives a constant heading for a trip in which the vehicle
    never moves (the heading cannot be derived then). Raises InputError for an unusable trip; `out_dir` must not
    exist unless `force`. Every check runs before anything is written; the recording is then built in a folder
    beside `out_dir` and swapped in (`geoloc.io.replace_dir_atomically`).
    """
    from geoloc.recording import open_recording
    from geoloc.rig import load_rig

    trip, out = _check_folders(trip_dir, out_dir, force)
    rig = load_rig(trip / "rig.json")  # validates the rig the same way the recording will
    notes: list[str] = []
    videos = _find_videos(trip, rig, notes)
    log, why = _choose_gnss_log(trip, rig.raw, gnss, notes)
    track = _gnss_track(log, heading_deg, notes)
    _check_clocks(videos, track, notes)
    cache_built = False
    with replace_dir_atomically(out) as tmp:
        meta = {
            "name": trip.resolve().name,
            "description": f"imported from the DriveWorks trip {trip.resolve()} by geoloc import-drive",
            "import": {"trip_dir": str(trip.resolve()), "gnss_log": str(log.path.resolve()),
                       "gnss_receiver": log.receiver, "gnss_choice": why, "gnss_junk_lines": log.junk,
                       "heading": "fixed" if heading_deg is not None else "derived",
                       "videos": {n: v[0].name for n, v in videos.items()}},
        }
        dsts, linked_all = _write_recording(tmp, trip, track, videos, meta, copy)
        if build_cache:
            _build_caches(dsts, progress)
            cache_built = True
        try:
            with open_recording(tmp, cache="off") as rec:
                problems = rec.problems
                counts = {n: s.n_frames for n, s in rec.cameras.items()}
                usable = sum(s.n_frames - len(s.unreadable) for s in rec.cameras.values())
        except InputError as exc:  # nothing usable after all: say it of the trip's files, not of the folder
            raise InputError(_in_trip(exc.problem, tmp, trip, videos, dsts), str(trip)) from None  # being built
        if usable <= 0:
            raise InputError("no camera has a frame that decodes: " + "; ".join(
                _in_trip(p, tmp, trip, videos, dsts) for p in problems), str(trip))
        _fsync_tree(tmp)
    problems = [p.replace(str(tmp), str(out)) for p in problems]
    return ImportReport(out=out, cameras=counts, gnss=why, n_fixes=len(track),
                        heading="fixed" if heading_deg is not None else "derived", junk_lines=log.junk,
                        junk_examples=log.junk_examples, linked=linked_all, cache_built=cache_built, notes=notes,
                        problems=problems)


def _in_trip(text: str, tmp: Path, trip: Path, videos: dict, dsts: dict) -> str:
    """`text` (a problem of the recording being built in `tmp`) naming the trip's own files instead: that folder
    is removed when the import fails."""
    for name, (vp, tp, _) in videos.items():
        dst = dsts.get(name)
        if dst is not None:
            text = text.replace(f"cameras/{dst.name}.timestamps", str(tp)).replace(f"cameras/{dst.name}", str(vp))
    return text.replace(f"{tmp}: ", "").replace(str(tmp), str(trip))


def _check_folders(trip_dir, out_dir, force: bool) -> tuple[Path, Path]:
    """The trip is a folder with a rig.json; the output is not the trip and does not exist (unless `force`)."""
    trip = Path(trip_dir)
    out = Path(out_dir)
    if not trip.is_dir():
        raise InputError("not a folder", str(trip))
    if not (trip / "rig.json").is_file():
        raise InputError("no rig.json in the trip folder", str(trip))
    if out.exists() and not force:
        raise InputError("already exists (pass --force to replace it)", str(out))
    if out.resolve() == trip.resolve():
        raise InputError("the output folder must not be the trip folder", str(out))
    if trip.resolve() in out.resolve().parents:
        raise InputError(f"is inside the trip folder {trip}: the import would write into its input; give a folder "
                         "elsewhere", str(out))
    return trip, out


def _find_videos(trip: Path, rig, notes: list[str]) -> dict[str, tuple[Path, Path, int]]:
    """Camera -> (video, timestamps, number of timestamps): the rig's camera sensors with a video= parameter whose
    files exist in the trip (the others are skipped with a note). None at all is an InputError."""
    videos: dict[str, tuple[Path, Path, int]] = {}
    for name, cam in rig.cameras.items():
        params = dict(cam.parameters)
        v = params.get("video")
        if not v:
            notes.append(f"camera {name}: no video= in its rig parameter; skipped")
            continue
        vp = trip / v
        tp = trip / params.get("timestamp", v + ".timestamps")
        if not vp.is_file():
            notes.append(f"camera {name}: video {v} not found in the trip; skipped")
            continue
        if not tp.is_file():
            notes.append(f"camera {name}: timestamps {tp.name} not found in the trip; skipped")
            continue
        _, t, warns = read_timestamps(tp, str(tp))
        notes += warns
        videos[name] = (vp, tp, int(t.size))
    if not videos:
        raise InputError("no camera of rig.json has its video and timestamps file in the trip folder "
                         f"({'; '.join(notes)})", str(trip))
    return videos


def _choose_gnss_log(trip: Path, rig_json: dict, gnss, notes: list[str]) -> tuple[GnssLog, str]:
    """The receiver's log to use (the forced one, or the one `choose_receiver` picks) and why."""
    forced = Path(gnss) if gnss else None
    if forced is not None and not forced.is_file():
        raise InputError("GNSS log not found", str(forced))
    paths = find_gnss_logs(trip)
    if forced is not None and forced.resolve() not in [p.resolve() for p in paths]:
        paths.append(forced)
    logs = [g for p in paths for g in parse_gnss_log(p)]
    if not logs:
        raise InputError("no GNSS log found (a text file with lines like 'GPS[0] - <t_us> lat: <deg> lon: <deg> "
                         "alt: <m>')", str(trip))
    log, why = choose_receiver(logs, rig_json, forced)
    notes += [f"{log.name}: {d}" for d in log.dropped]
    if len(log) < 2:
        raise InputError(f"receiver GPS[{log.receiver}] has {len(log)} usable fix(es); a track needs 2",
                         str(log.path))
    return log, why


def _gnss_track(log: GnssLog, heading_deg: float | None, notes: list[str]):
    """The track of `log`: heading derived from the course over ground, or fixed at `heading_deg`."""
    from geoloc.track import Track

    src_label = str(log.path)
    if heading_deg is not None:
        notes.append(f"heading fixed at {heading_deg:g} deg for every fix (--heading-deg)")
        return Track.from_arrays(log.t_us, log.lat, log.lon, heading_deg=np.full(len(log), float(heading_deg)),
                                 height_m=log.alt, source=src_label, heading_source=np.full(len(log), "measured"))
    try:
        return Track.from_arrays(log.t_us, log.lat, log.lon, heading_deg=None, height_m=log.alt, source=src_label)
    except InputError as exc:
        if "never moves" in exc.problem:
            raise InputError(exc.problem + "; give the heading with --heading-deg", exc.source) from None
        raise


def _check_clocks(videos: dict[str, tuple[Path, Path, int]], track, notes: list[str]) -> None:
    """A note for each camera none of whose frame times falls within the track (a different clock?)."""
    t0, t1 = int(track.t_us[0]), int(track.t_us[-1])
    for name, (_, tp, _) in videos.items():
        _, t, _ = read_timestamps(tp, str(tp))
        inside = np.mean((t >= t0) & (t <= t1))
        if inside == 0:
            notes.append(f"camera {name}: no frame time falls within the GNSS track ({t0}..{t1}); "
                         "check that both use the same clock (microseconds)")


def _write_recording(tmp: Path, trip: Path, track, videos: dict[str, tuple[Path, Path, int]], meta: dict,
                     copy: bool) -> tuple[dict[str, Path], bool]:
    """Fill the recording folder `tmp`: rig.json (byte for byte), track.csv, the videos linked (or copied) as
    cameras/<name>.h264|.h265|.mp4 with their timestamps copied, recording.json. Returns (camera -> video in `tmp`,
    whether every video was hard-linked)."""
    from geoloc.track import write_track

    shutil.copyfile(trip / "rig.json", tmp / "rig.json")
    write_track(track, tmp / "track.csv")
    dsts: dict[str, Path] = {}
    linked_all = True
    for name, (vp, tp, _) in videos.items():
        suffix = vp.suffix.lower() if vp.suffix.lower() in (".mp4", ".h265") else ".h264"
        dst = dsts[name] = tmp / "cameras" / f"{name}{suffix}"
        linked_all &= link_or_copy(vp, dst, copy)
        link_or_copy(tp, Path(str(dst) + ".timestamps"), copy=True)  # small; never shared
    (tmp / "recording.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    return dsts, linked_all


def _build_caches(dsts: dict[str, Path], progress) -> None:
    """Decode each video once into its JPEG frame cache (cameras/.cache/<name>/), reporting progress."""
    for name, vid in dsts.items():
        src = VideoSource(vid, camera=name, label=f"cameras/{vid.name}", cache="off")
        cb = None
        if progress:
            def cb(done, total, name=name):
                progress(f"{name}: {done}/{total} frames cached")
        src.build_cache(cb)
        src.close()
