"""Import the road authority's road images (Vegbilder: Viatech ViaPhoto / ViaPPS, an image every ~20 m) as a
recording: `geoloc import-vegbilder FOLDER --out RECORDING [--position centreline]`.

What an image carries (../shared/reference/vegbilder/README.md says what is known and what is a hypothesis):
- EXIF GPS latitude / longitude / altitude, and in EXIF tag 40055 the ViaPhoto `ImageProperties` XML: `Date`
  (the capture time, to 0.1 us), `Heading`, `Speed`, and the ground-measurement calibration `CameraHeight`,
  `BaselineDistance`, `BaseLinePosition`, `BaseLineTickInterval`, `TiltPoint`, `Tilt`.
- Optionally a JSON file of the same name (the archive's index record): `senterlinjeposisjon` (the road centre
  line's point for the image, EPSG:25833 or 5973), `feltkode` (lane), `lenkeretning` (the road link's azimuth),
  `retningsnudd` (metering against the link), and for ViaPPS the GNSS block `exif_reflinkinfo` with roll,
  pitch and the RMS errors (`NorthRmsError`, `EastRmsError`, `HeadingRmsError`, ...).

The camera (a DriveWorks pinhole in the written rig.json, camera frame level, at CameraHeight above the ground)
------------------------------------------------------------------------------------------------------------
    fx = fy = BaselineDistance x BaseLineTickInterval      ground 10 m ahead is 190 px per metre across: f = 1900
    cy = BaseLinePosition - f x CameraHeight / BaselineDistance     the horizon row (383 in the test set): the
                                                             ground BaselineDistance ahead lands on BaseLinePosition
    cx = TiltPoint                                          the straight-ahead column (959)
Checked on Fy06_Fv286_hp01_F2_m4478.jpg (tests/test_vegbilder.py): the lane lines' vanishing point is at
(938, 359) by hand, 21 px left of TiltPoint and 24 px above the calibration's horizon; the lane lines come out
parallel (within 1.5 deg; their inner edges 3.9 and 3.7 m apart at ~10.8 and ~6.2 m, where ~3.5 m was expected
for this road) and the centre line's dashes 10.6 m + 2.9 m gap (the
Norwegian warning line is 9 + 3 m: the calibration's horizon makes distances ~12 % long in this image). So the
calibration is good to about 0.7 deg in pitch and yaw: that is the camera uncertainty the recording declares
(rig.json `geoloc.noise`, used by `geoloc.locate`); `geoloc calibrate-geometry` fits the correction from such a
vanishing point and known lengths in the image (geoloc.calibrate_geometry). `Tilt` (-0.0315) is kept but not
used: a roll of 1.8 deg is one reading, not checked. The JPEG (2692x1032) is two camera images side by side (a
seam at column 1346 with a ~10 px jump in the lane line); one pinhole over both is an approximation of a few pixels
near the seam.

Positions
---------
`position="gnss"` (default): EXIF GPS per image, heading from the XML, pitch/roll from the ViaPPS GNSS block
where given, sigma_m from its North/East RMS (else 2 m, an assumed consumer-GNSS figure) and its heading / pitch RMS
added to the declared camera yaw / pitch sigma. If two or more
images share one identical position (the archive's sanitised test set does), the import is refused with an
InputError naming them. `position="centreline"`: the image's `senterlinjeposisjon`, moved to the middle of
lane `feltkode` (odd lanes right of the centre line in the metering direction, even ones left; 3.5 m lanes),
heading the link's direction (reversed for `retningsnudd` and for even lanes); this is a ROAD-REFERENCE position,
not a GNSS fix, and the recording says so (sigma_m 1.5 m: where along the road the image was referenced and the
lane's real width are not known better). Timestamps are the XML `Date` (time zone not stated: read as UTC;
only differences matter here), so frames are at the images' real, irregular times.
"""

from __future__ import annotations

import json
import math
import re
import stat
import struct
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from geoloc.errors import InputError

__all__ = ["CAMERA", "VegbildeImage", "camera_properties", "import_vegbilder", "read_image", "read_exif"]

CAMERA = "vegbilder"
GNSS = "gnss:vegbilder"
LANE_WIDTH_M = 3.5
DEFAULT_GNSS_SIGMA_M = 2.0  # ViaPhoto images without RMS fields: not stated; a consumer/SBAS GNSS figure
CENTRELINE_SIGMA_M = 1.5
CAL_PITCH_SIGMA_DEG = 0.75  # the calibration's horizon vs the lane vanishing point in the test image: 24 px
CAL_YAW_SIGMA_DEG = 0.65  # TiltPoint vs the lane vanishing point: 21 px
IDENTICAL_DEG = 1e-7  # positions closer than this (1 cm) are "the same position"
# the JSON record's fields the import reads, and the types they must have
JSON_TYPES = {"exif_imageproperties": (str,), "exif_reflinkinfo": (str,), "senterlinjeposisjon": (str,),
              "feltkode": (str, int), "exif_feltkode": (str, int), "lenkeretning": (int, float),
              "retningsnudd": (str,)}
CALIBRATION_KEYS = ("CameraHeight", "BaselineDistance", "BaseLinePosition", "BaseLineTickInterval", "TiltPoint",
                    "Tilt")

# ---------------------------------------------------------------------------------------------- EXIF / JPEG

_TYPES = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 7: 1, 9: 4, 10: 8}


def _jpeg_segments(data: bytes, label: str) -> tuple[bytes | None, tuple[int, int] | None]:
    """(the EXIF TIFF block, (width, height) from the frame header) of JPEG bytes."""
    if not data.startswith(b"\xff\xd8"):
        raise InputError("is not a JPEG file", label)
    i = 2
    exif = None
    size = None
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise InputError(f"broken JPEG marker at byte {i}", label)
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if length < 2:
            raise InputError(f"broken JPEG segment length {length} at byte {i}", label)
        body = data[i + 4 : i + 2 + length]
        if marker == 0xE1 and body.startswith(b"Exif\x00\x00") and exif is None:
            exif = body[6:]
        elif marker in (0xC0, 0xC1, 0xC2) and len(body) >= 5:
            h, w = struct.unpack(">HH", body[1:5])
            size = (int(w), int(h))
        if marker == 0xDA:
            break
        i += 2 + length
    return exif, size


def _ifd(tiff: bytes, offset: int, end: str) -> dict[int, object]:
    """One TIFF IFD: tag -> value (numbers as tuples of floats/ints, ASCII as str, bytes as bytes)."""
    out: dict[int, object] = {}
    if offset + 2 > len(tiff):
        return out
    (n,) = struct.unpack(end + "H", tiff[offset : offset + 2])
    for k in range(n):
        e = offset + 2 + 12 * k
        if e + 12 > len(tiff):
            break
        tag, typ, count = struct.unpack(end + "HHI", tiff[e : e + 8])
        size = _TYPES.get(typ, 1) * count
        if size > len(tiff):  # a count the block cannot hold: a cut or damaged EXIF
            raise struct.error(f"tag {tag} claims {count} values, more than the EXIF block holds")
        raw = tiff[e + 8 : e + 12] if size <= 4 else None
        if raw is None:
            (ptr,) = struct.unpack(end + "I", tiff[e + 8 : e + 12])
            raw = tiff[ptr : ptr + size]
        if typ == 2:
            out[tag] = raw.split(b"\x00", 1)[0].decode("latin-1").strip()
        elif typ == 3:
            out[tag] = struct.unpack(end + "H" * count, raw[: 2 * count])
        elif typ in (4, 9):
            out[tag] = struct.unpack(end + ("I" if typ == 4 else "i") * count, raw[: 4 * count])
        elif typ in (5, 10):
            v = struct.unpack(end + ("I" if typ == 5 else "i") * (2 * count), raw[: 8 * count])
            out[tag] = tuple(v[2 * j] / v[2 * j + 1] if v[2 * j + 1] else math.nan for j in range(count))
        else:
            out[tag] = bytes(raw)
    return out


def read_exif(path) -> dict:
    """The EXIF fields the import uses: gps_lat, gps_lon, gps_alt (deg, deg, m), datetime_original (str),
    image_properties (the XML text of tag 40055), width, height (from the JPEG frame header), and `jpeg_problem`
    (None, or what is wrong with the image data itself: cut short). InputError naming the file when its JPEG
    markers or EXIF cannot be read (cut short, damaged) or its GPS position is not a number."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot be read ({exc.strerror or exc})", str(path)) from None
    try:
        out = _read_exif(data, str(path))
    except (struct.error, IndexError, TypeError, ValueError, OverflowError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"its JPEG header or EXIF data is cut short or damaged ({exc})", str(path)) from None
    for key, name, limit in (("gps_lat", "latitude", 90.0), ("gps_lon", "longitude", 180.0),
                             ("gps_alt", "altitude", 1e5)):
        x = out.get(key)
        if x is not None and not (math.isfinite(x) and abs(x) <= limit):
            raise InputError(f"the EXIF GPS {name} is {x} (a rational with denominator 0, or out of range)",
                             str(path))
    from geoloc.frames import check_jpeg

    out["jpeg_problem"] = check_jpeg(data)
    return out


def _read_exif(data: bytes, label: str) -> dict:
    tiff, size = _jpeg_segments(data, label)
    out: dict = {"width": size[0] if size else None, "height": size[1] if size else None}
    if tiff is None or len(tiff) < 8:
        return out
    end = "<" if tiff[:2] == b"II" else ">"
    (ifd0,) = struct.unpack(end + "I", tiff[4:8])
    ifd = _ifd(tiff, ifd0, end)
    xml = ifd.get(40055)
    if isinstance(xml, bytes):
        out["image_properties"] = xml.decode("utf-8", "replace").lstrip("\ufeff").rstrip("\x00")
    if 0x8769 in ifd:
        ex = _ifd(tiff, int(ifd[0x8769][0]), end)
        if isinstance(ex.get(36867), str):
            out["datetime_original"] = ex[36867]
    if 0x8825 in ifd:
        gps = _ifd(tiff, int(ifd[0x8825][0]), end)

        def dms(v):
            return v[0] + v[1] / 60.0 + v[2] / 3600.0

        if 2 in gps and 4 in gps:
            lat, lon = dms(gps[2]), dms(gps[4])
            if str(gps.get(1, "N")).strip().upper() == "S":
                lat = -lat
            if str(gps.get(3, "E")).strip().upper() == "W":
                lon = -lon
            out["gps_lat"], out["gps_lon"] = lat, lon
        if 6 in gps:
            alt = gps[6][0]
            out["gps_alt"] = -alt if gps.get(5) in (b"\x01", (1,)) else alt
    return out


# ------------------------------------------------------------------------------------------------- images


@dataclass
class VegbildeImage:
    """One road image and what the import reads from it."""

    path: Path
    t_us: int
    width: int
    height: int
    calibration: dict  # CALIBRATION_KEYS -> float
    lat: float | None = None
    lon: float | None = None
    alt_m: float | None = None
    heading_deg: float | None = None
    speed_mps: float | None = None
    pitch_deg: float | None = None
    roll_deg: float | None = None
    gnss_sigma_m: float | None = None  # per-axis 1-sigma from the ViaPPS RMS fields
    heading_sigma_deg: float | None = None
    pitch_sigma_deg: float | None = None
    centreline: tuple[float, float, float] | None = None  # (lat, lon, height) of senterlinjeposisjon
    centreline_crs: str | None = None
    lane: int | None = None
    link_azimuth_deg: float | None = None
    reversed_metering: bool = False
    jpeg_problem: str | None = None  # the image data is cut short (its frame is unreadable): geoloc.frames.check_jpeg
    notes: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.path.name


def _xml_fields(text: str, label: str) -> dict:
    try:
        root = ET.fromstring(text.encode("utf-8") if isinstance(text, str) else text)
    except ET.ParseError as exc:
        raise InputError(f"the ImageProperties XML does not parse ({exc})", label) from None
    except RecursionError:
        raise InputError("the ImageProperties XML is nested too deeply to read", label) from None
    out = {"Date": root.get("Date")}
    for child in root.iter():
        tag = child.tag.split("}")[-1]
        if child.text is not None and tag not in out and len(child) == 0:
            out[tag] = child.text.strip()
    return out


def _num(d: dict, key: str, label: str, required: bool = True) -> float | None:
    v = d.get(key)
    if v is None or str(v).strip() == "":
        if required:
            raise InputError(f"ImageProperties has no {key}", label)
        return None
    try:
        x = float(str(v).replace(",", "."))
    except ValueError:
        raise InputError(f"ImageProperties {key} is {v!r}, not a number", label) from None
    if not math.isfinite(x):
        if required:
            raise InputError(f"ImageProperties {key} is {v!r}", label)
        return None
    return x


def _time_us(date: str | None, label: str) -> int:
    if not date:
        raise InputError("no capture time (ImageProperties Date)", label)
    m = re.fullmatch(r"(\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2})(?:\.(\d+))?", date.strip())
    if not m:
        raise InputError(f"capture time {date!r} is not YYYY-MM-DDThh:mm:ss[.ffffff]", label)
    t = datetime.strptime(m[1], "%Y-%m-%dT%H:%M:%S").replace(tzinfo=UTC)
    frac = (m[2] or "0")[:6].ljust(6, "0")
    return int(t.timestamp()) * 1_000_000 + int(frac)


def _point(text: str | None, label: str) -> tuple[str, float, float, float] | None:
    """'srid=25833;POINT Z( e n h )' -> (crs, x, y, z)."""
    if not text:
        return None
    m = re.match(r"\s*srid=(\d+);\s*POINT\s*Z?\s*\(\s*([-\d.eE+]+)\s+([-\d.eE+]+)(?:\s+([-\d.eE+]+))?\s*\)", text)
    if not m:
        raise InputError(f"senterlinjeposisjon {text[:60]!r} is not 'srid=N;POINT Z(x y z)'", label)
    return f"EPSG:{m[1]}", float(m[2]), float(m[3]), float(m[4] or "nan")


def read_image(path) -> VegbildeImage:
    """Read one Vegbilder JPEG and its JSON record (if any) -> VegbildeImage. InputError names the file."""
    path = Path(path)
    label = str(path)
    exif = read_exif(path)
    side = path.with_suffix(".json")
    rec: dict = {}
    if side.is_file():
        try:
            rec = json.loads(side.read_text(encoding="utf-8"))
        except RecursionError:
            raise InputError("its JSON record is nested too deeply to read", str(side)) from None
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot read its JSON record ({exc})", str(side)) from None
        if not isinstance(rec, dict):
            raise InputError("expected a JSON object", str(side))
        for key, types in JSON_TYPES.items():
            if rec.get(key) is not None and (not isinstance(rec[key], types) or isinstance(rec[key], bool)):
                want = " or ".join("a number" if t in (int, float) else "text" for t in types)
                raise InputError(f"{key} is {type(rec[key]).__name__} {json.dumps(rec[key])[:40]}, not {want}",
                                 str(side))
    xml = exif.get("image_properties") or rec.get("exif_imageproperties")
    if not xml:
        raise InputError("no ViaPhoto ImageProperties (EXIF tag 40055): not a Vegbilder image?", label)
    props = _xml_fields(xml, label)
    cal = {k: _num(props, k, label) for k in CALIBRATION_KEYS}
    if exif.get("width") is None:
        raise InputError("no JPEG frame header (image size unknown)", label)
    img = VegbildeImage(path=path, t_us=_time_us(props.get("Date"), label), width=exif["width"],
                        height=exif["height"], calibration=cal, jpeg_problem=exif.get("jpeg_problem"))
    img.lat, img.lon, img.alt_m = exif.get("gps_lat"), exif.get("gps_lon"), exif.get("gps_alt")
    if img.lat is None:
        img.lat, img.lon = _num(props, "dLatitude", label, False), _num(props, "dLongitude", label, False)
        img.alt_m = _num(props, "dAltitude", label, False)
    img.heading_deg = _num(props, "Heading", label, False)
    speed_kmh = _num(props, "Speed", label, False)
    img.speed_mps = None if speed_kmh is None else speed_kmh / 3.6
    gnss_xml = rec.get("exif_reflinkinfo")
    if gnss_xml:
        g = _xml_fields(gnss_xml, str(side))
        img.pitch_deg = _num(g, "Pitch", label, False)
        img.roll_deg = _num(g, "Roll", label, False)
        n_rms, e_rms = _num(g, "NorthRmsError", label, False), _num(g, "EastRmsError", label, False)
        if n_rms is not None and e_rms is not None:
            img.gnss_sigma_m = math.sqrt((n_rms * n_rms + e_rms * e_rms) / 2.0)
        img.heading_sigma_deg = _num(g, "HeadingRmsError", label, False)
        img.pitch_sigma_deg = _num(g, "PitchRmsError", label, False)
        sep = _num(g, "GeoidalSeparation", label, False)
        if sep is not None and img.alt_m is not None:
            img.alt_m += sep  # MSL altitude + geoid separation = ellipsoidal height (what track.csv holds)
    p = _point(rec.get("senterlinjeposisjon"), str(side))
    if p is not None:
        from geoloc.geodesy import latlon_from_crs

        crs, x, y, z = p
        crs = "EPSG:25833" if crs == "EPSG:5973" else crs  # 5973 = 25833 + NN2000 heights: same plane coordinates
        lat, lon = latlon_from_crs(crs, np.array([x]), np.array([y]))
        img.centreline = (float(np.asarray(lat).ravel()[0]), float(np.asarray(lon).ravel()[0]), z)
        img.centreline_crs = p[0]
    lane = str(rec.get("feltkode") or rec.get("exif_feltkode") or "")
    m = re.match(r"\s*(\d+)", lane)
    img.lane = int(m[1]) if m else None
    az = rec.get("lenkeretning")
    img.link_azimuth_deg = float(az) if isinstance(az, (int, float)) else None
    img.reversed_metering = str(rec.get("retningsnudd", "")).lower() == "snudd"
    return img


# ----------------------------------------------------------------------------------------------- the camera


def camera_properties(cal: dict, width: int, height: int) -> dict:
    """DriveWorks pinhole properties (strings) from one image's ground calibration (module docstring)."""
    f = cal["BaselineDistance"] * cal["BaseLineTickInterval"]
    cy = cal["BaseLinePosition"] - f * cal["CameraHeight"] / cal["BaselineDistance"]
    cx = cal["TiltPoint"]
    return {"Model": "pinhole", "width": str(int(width)), "height": str(int(height)), "cx": f"{cx:.3f}",
            "cy": f"{cy:.3f}", "fx": f"{f:.3f}", "fy": f"{f:.3f}", "distortion": "0 0 0"}


def _rig_json(cal: dict, width: int, height: int, heading_rms_deg: float = 0.0, pitch_rms_deg: float = 0.0) -> dict:
    """One level camera at CameraHeight above the rig origin (on the ground under the GNSS position). Its declared
    pitch / yaw sigma: the calibration's, with the ViaPPS attitude RMS (largest over the images) added."""
    h = float(cal["CameraHeight"])
    pitch = math.hypot(CAL_PITCH_SIGMA_DEG, pitch_rms_deg)
    yaw = math.hypot(CAL_YAW_SIGMA_DEG, heading_rms_deg)
    return {
        "rig": {
            "sensors": [
                {"name": CAMERA, "protocol": "camera.virtual", "parameter": "",
                 "properties": camera_properties(cal, width, height),
                 "nominalSensor2Rig_FLU": {"roll-pitch-yaw": [0.0, 0.0, 0.0], "t": [0.0, 0.0, h]}},
                {"name": GNSS, "protocol": "gps.virtual", "parameter": "", "properties": None,
                 "nominalSensor2Rig_FLU": {"roll-pitch-yaw": [0.0, 0.0, 0.0], "t": [0.0, 0.0, 0.0]}},
            ],
            "vehicle": {"valid": False},
            "vehicleio": [],
        },
        "version": 7,
        "geoloc": {"source": "ViaPhoto ImageProperties ground calibration (geoloc.vegbilder)",
                   "calibration": dict(cal),
                   "noise": {"cam_pitch_deg": round(pitch, 4), "cam_yaw_deg": round(yaw, 4)}},
    }


# --------------------------------------------------------------------------------------------------- import


@dataclass
class VegbilderReport:
    out: Path
    n_images: int
    position: str
    notes: list[str]
    problems: list[str]

    def lines(self) -> list[str]:
        what = ("road-reference positions (senterlinjeposisjon + lane offset), NOT GNSS" if self.position ==
                "centreline" else "the images' GNSS positions")
        out = [f"imported {self.n_images} road images into {self.out}", f"  positions: {what}"]
        out += [f"  note: {n}" for n in self.notes]
        out.append(f"  problems: {len(self.problems)}")
        out += [f"    {p}" for p in self.problems]
        return out


def _listing(names: list[str], cap: int = 8) -> str:
    s = ", ".join(names[:cap])
    return s + (f" and {len(names) - cap} more" if len(names) > cap else "")


def _identical_positions(images: list[VegbildeImage]) -> list[list[str]]:
    """Groups (of 2 or more file names) of images at one identical GNSS position."""
    groups: dict[tuple[int, int], list[str]] = {}
    for im in images:
        if im.lat is None or im.lon is None:
            continue
        key = (round(im.lat / IDENTICAL_DEG), round(im.lon / IDENTICAL_DEG))
        groups.setdefault(key, []).append(im.name)
    return [g for g in groups.values() if len(g) > 1]


def _heading_of_lane(im: VegbildeImage) -> float | None:
    """Driving direction from the road link: metering direction (link azimuth, reversed when `snudd`), reversed
    again for even lanes (they run against the metering)."""
    if im.link_azimuth_deg is None or im.lane is None:
        return None
    h = im.link_azimuth_deg + (180.0 if im.reversed_metering else 0.0) + (180.0 if im.lane % 2 == 0 else 0.0)
    return h % 360.0


def _max_gap_s(t_us: np.ndarray) -> float:
    """Images are ~20 m apart, seconds at road speed: the track may interpolate across its longest gap (whole
    seconds, at least 10 s)."""
    longest = float(np.diff(t_us).max()) * 1e-6 if len(t_us) > 1 else 0.0
    return float(max(10.0, math.ceil(longest + 1.0)))


def _centreline_track(images: list[VegbildeImage], notes: list[str]):
    from geoloc.geodesy import destination_local
    from geoloc.track import Track, derive_heading_deg

    missing = [im.name for im in images if im.centreline is None or im.lane is None]
    if missing:
        raise InputError("--position centreline needs each image's JSON record with senterlinjeposisjon and "
                         f"feltkode; missing for {_listing(missing)}", str(images[0].path.parent))
    t = np.array([im.t_us for im in images], dtype=np.int64)
    lat = np.array([im.centreline[0] for im in images])
    lon = np.array([im.centreline[1] for im in images])
    cog = derive_heading_deg(t, lat, lon) if len(images) > 1 else None
    heading = np.array([_heading_of_lane(im) if _heading_of_lane(im) is not None else np.nan for im in images])
    if cog is not None:
        cog = np.asarray(cog[0] if isinstance(cog, tuple) else cog, dtype=float)
        bad = np.isnan(heading)
        heading[bad] = cog[bad]
        diff = np.abs((heading - cog + 180.0) % 360.0 - 180.0)
        if np.nanmax(diff) > 30.0:
            k = int(np.nanargmax(diff))
            notes.append(f"{images[k].name}: the road link's direction ({heading[k]:.1f} deg for lane "
                         f"{images[k].lane}) and the course between the centre-line points ({cog[k]:.1f} deg) "
                         "differ by more than 30 deg; the course is used")
            heading = np.where(diff > 30.0, cog, heading)
    if np.isnan(heading).any():
        raise InputError("cannot tell the driving direction (no lenkeretning and a single image)",
                         str(images[0].path))
    # the middle of lane k: (ceil(k/2) - 0.5) lane widths right of the centre line, in the driving direction
    offset = np.array([(math.ceil(im.lane / 2) - 0.5) * LANE_WIDTH_M for im in images])
    right = np.radians(heading + 90.0)
    lat2, lon2 = destination_local(lat, lon, offset * np.sin(right), offset * np.cos(right))
    notes.append("positions are ROAD-REFERENCE positions (senterlinjeposisjon moved to the middle of the lane "
                 f"by feltkode, {LANE_WIDTH_M:g} m lanes), not GNSS; sigma {CENTRELINE_SIGMA_M:g} m")
    height = np.array([im.centreline[2] for im in images])
    return Track.from_arrays(t, lat2, lon2, heading_deg=heading % 360.0,
                             height_m=height if np.isfinite(height).all() else None,
                             sigma_m=np.full(len(images), CENTRELINE_SIGMA_M), source="vegbilder centreline",
                             max_gap_s=_max_gap_s(t),
                             heading_source=np.full(len(images), "derived"))


def _gnss_track(images: list[VegbildeImage], notes: list[str]):
    from geoloc.track import Track

    missing = [im.name for im in images if im.lat is None]
    if missing:
        raise InputError(f"no GNSS position in {_listing(missing)} (try --position centreline)",
                         str(images[0].path.parent))
    same = _identical_positions(images)
    if same:
        g = max(same, key=len)
        im = next(i for i in images if i.name == g[0])
        raise InputError(f"{len(g)} images have the identical GNSS position {im.lat:.8f} N {im.lon:.8f} E "
                         f"({_listing(g)}): sanitised or frozen positions cannot locate anything; give "
                         "--position centreline to place each image on the road centre line of its JSON record "
                         "(a road-reference position, not GNSS)", str(images[0].path.parent))
    t = np.array([im.t_us for im in images], dtype=np.int64)

    def col(name, default=None):
        v = [getattr(im, name) for im in images]
        if all(x is None for x in v):
            return None
        return np.array([default if x is None else x for x in v], dtype=float)

    sigma = col("gnss_sigma_m", DEFAULT_GNSS_SIGMA_M)
    if sigma is None:
        sigma = np.full(len(images), DEFAULT_GNSS_SIGMA_M)
        notes.append(f"no GNSS RMS fields: position sigma {DEFAULT_GNSS_SIGMA_M:g} m assumed")
    heading = col("heading_deg")
    return Track.from_arrays(t, col("lat"), col("lon"), heading_deg=heading, height_m=col("alt_m"),
                             speed_mps=col("speed_mps"), pitch_deg=col("pitch_deg", 0.0),
                             roll_deg=col("roll_deg", 0.0), sigma_m=sigma, source="vegbilder EXIF GPS",
                             max_gap_s=_max_gap_s(t),
                             heading_source=None if heading is None else np.full(len(images), "measured"))


def _image_files(folder: Path) -> tuple[list[Path], list[str]]:
    """The folder's .jpg / .jpeg files (not its subfolders), and a problem for each such name that is no regular
    file: a symbolic link that loops or points nowhere, one to a device (/dev/zero would be read for ever) or a
    FIFO, a folder. They are left out, and said so."""
    paths, problems = [], []
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() not in (".jpg", ".jpeg"):
            continue
        link = p.is_symlink()
        try:
            target = p.resolve(strict=True) if link else p
            mode = target.stat().st_mode
        except (OSError, RuntimeError) as exc:
            why = "loops" if isinstance(exc, RuntimeError) or getattr(exc, "errno", None) == 40 else \
                "points to nothing"
            problems.append(f"{p}: a symbolic link that {why}; left out")
            continue
        if not stat.S_ISREG(mode):
            kind = "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "a FIFO" if stat.S_ISFIFO(mode) \
                else "a folder" if stat.S_ISDIR(mode) else "not a regular file"
            problems.append(f"{p}: {'a symbolic link to ' + str(target) + ', ' if link else ''}{kind}, not an "
                            "image file; left out")
            continue
        paths.append(p)
    return paths, problems


def import_vegbilder(folder, out_dir, position: str = "gnss", copy: bool = False, force: bool = False
                     ) -> VegbilderReport:
    """Import every Vegbilder JPEG of `folder` (not its subfolders) as a recording in `out_dir` (see the module
    docstring). Every check runs before anything is written; the folder is built aside and renamed into place."""
    from geoloc.importer import link_or_copy
    from geoloc.io import atomic_write_text, replace_dir_atomically
    from geoloc.recording import open_recording, write_frames_csv
    from geoloc.track import write_track

    if position not in ("gnss", "centreline"):
        raise InputError(f"--position must be gnss or centreline, not {position!r}", where="--position")
    folder, out = Path(folder), Path(out_dir)
    if not folder.is_dir():
        raise InputError("not a folder", str(folder))
    if out.exists() and not force:
        raise InputError("already exists (pass --force to replace it)", str(out))
    if folder.resolve() == out.resolve() or folder.resolve() in out.resolve().parents:
        raise InputError(f"is inside the input folder {folder}: the import would write into its input; give a "
                         "folder elsewhere", str(out))
    paths, problems = _image_files(folder)
    if not paths:
        raise InputError("no .jpg images in the folder" + (f" ({'; '.join(problems)})" if problems else ""),
                         str(folder))
    images = sorted((read_image(p) for p in paths), key=lambda im: (im.t_us, im.name))
    problems += [f"{im.path}: {im.jpeg_problem}: its frame is unreadable" for im in images if im.jpeg_problem]
    for a, b in zip(images, images[1:], strict=False):
        if a.t_us == b.t_us:
            raise InputError(f"{a.name} and {b.name} have the same capture time; a recording needs one time per "
                             "frame", str(folder))
    sizes = {(im.width, im.height) for im in images}
    if len(sizes) > 1:
        raise InputError(f"images of different sizes ({sorted(sizes)}): one camera per import", str(folder))
    cals = {tuple(im.calibration[k] for k in CALIBRATION_KEYS) for im in images}
    notes: list[str] = []
    if len(cals) > 1:
        notes.append(f"{len(cals)} different ground calibrations in the folder; the first image's is used")
    if len(images) < 2:
        raise InputError("a recording needs at least 2 images (the track interpolates between them)", str(folder))
    track = _centreline_track(images, notes) if position == "centreline" else _gnss_track(images, notes)
    cal = images[0].calibration
    w, h = images[0].width, images[0].height
    with replace_dir_atomically(out) as tmp:
        att = (max((im.heading_sigma_deg or 0.0) for im in images), max((im.pitch_sigma_deg or 0.0) for im in images))
        atomic_write_text(tmp / "rig.json", json.dumps(_rig_json(cal, w, h, *att), indent=1) + "\n")
        write_track(track, tmp / "track.csv")
        cam_dir = tmp / "cameras" / CAMERA
        cam_dir.mkdir(parents=True)
        for im in images:
            link_or_copy(im.path, cam_dir / im.name, copy)
        write_frames_csv(cam_dir, np.array([im.t_us for im in images], dtype=np.int64), [im.name for im in images])
        meta = {
            "name": folder.resolve().name,
            "description": f"road images (Vegbilder) imported from {folder.resolve()} by geoloc import-vegbilder",
            "camera": CAMERA,
            "track_max_gap_s": track.max_gap_s,
            "position_source": ("road reference: senterlinjeposisjon + lane offset (not GNSS)"
                                if position == "centreline" else "GNSS (EXIF GPS)"),
            "import": {"folder": str(folder.resolve()), "position": position, "images": [im.name for im in images],
                       "calibration": dict(cal), "time": "ImageProperties Date, read as UTC",
                       "notes": notes},
        }
        atomic_write_text(tmp / "recording.json", json.dumps(meta, indent=2) + "\n")
        with open_recording(tmp, cache="off") as rec:  # (a cut image's frame is found unreadable when read)
            problems += [p.replace(str(tmp), str(out)) for p in rec.problems]
    return VegbilderReport(out=out, n_images=len(images), position=position, notes=notes, problems=problems)
