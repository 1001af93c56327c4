"""DriveWorks rig files (rig.json): cameras with their models and extrinsics, GNSS lever arms, car masks.

File layout: `{"rig": {"sensors": [...], "vehicle": ..., "vehicleio": ...}, "version": 7}`. Camera sensors
have a `protocol` starting with `camera.`; GNSS sensors `gps.` (or a name containing "gnss"); other sensors
(CAN, ...) are ignored but kept in `Rig.raw`, so a rig can be written back unchanged.

Frames and extrinsics
---------------------
- Rig frame: FLU (x forward, y left, z up), origin at the rear-axle midpoint on the ground.
- Camera frame: x right, y down, z forward (see geoloc/cameras.py).
- `nominalSensor2Rig_FLU {roll-pitch-yaw (deg), t (m)}` (or the older `sensor2Rig` / `nominalSensor2Rig`,
  read as the same structure), optional `correction_sensor_R_FLU {roll-pitch-yaw}` and `correction_rig_T` (m):
      R(rpy) = Rz(yaw) Ry(pitch) Rx(roll)             (scipy from_euler("xyz", rpy, degrees=True))
      R_cam2rig = R(rpy_nominal) @ R(rpy_correction) @ S,   S = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
      t_rig_m = t_nominal + correction_rig_T          (S takes camera RDF axes to FLU)
  Positive pitch tilts the camera down, positive yaw turns it left (tests/test_rig.py shows both on C1).
  Quaternion extrinsics are refused with an InputError (their component order is not documented).

Car mask
--------
A camera's `"car-mask": {"data/rle16-base64": ..., "resolution": [width, height]}` (at sensor level) decodes
as: base64 -> records of 3 bytes, each a little-endian uint16 run length followed by a uint8 value; the runs
fill the low-resolution mask row by row (row-major, top row first) and cover exactly width * height cells.
Value 1 is free image, value 0 the car: `car_mask()` is True where the value is 0, upscaled to the camera
image with nearest neighbour. (Worked out from the NAPLab rigs: 402 runs of alternating 1/0 summing to
480 * 302, the zeros at the bottom and the right edge. All eight NAPLab cameras, rear and sides included,
carry the very same mask, so it is probably a template rather than each camera's real bonnet outline.)
"""

from __future__ import annotations

import base64
import binascii
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from geoloc.cameras import MAX_IMAGE_SIDE_PX, CameraModel, camera_from_properties
from geoloc.errors import InputError

__all__ = ["GnssSensor", "Rig", "RigCamera", "S_RDF_TO_FLU", "load_rig", "rig_from_dict", "rotation_rpy_deg"]

S_RDF_TO_FLU = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
S_RDF_TO_FLU.setflags(write=False)

_EXTRINSIC_KEYS = ("nominalSensor2Rig_FLU", "sensor2Rig", "nominalSensor2Rig")
_CAR_MASK_DATA_KEY = "data/rle16-base64"


def rotation_rpy_deg(rpy_deg) -> np.ndarray:
    """R(rpy) = Rz(yaw) Ry(pitch) Rx(roll), angles in degrees (DriveWorks roll-pitch-yaw)."""
    return Rotation.from_euler("xyz", np.asarray(rpy_deg, dtype=float), degrees=True).as_matrix()


def _readonly(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class GnssSensor:
    """A GNSS sensor: `t_rig_m` its lever arm in the rig frame (m), `R_sensor2rig` its orientation."""

    name: str
    t_rig_m: np.ndarray
    R_sensor2rig: np.ndarray


@dataclass(frozen=True, eq=False)
class RigCamera:
    """One camera of a rig: its model and its pose in the rig frame.

    name          sensor name (e.g. "C1_front60Single")
    model         the camera model (geoloc.cameras): pixel <-> ray in the camera frame (RDF)
    R_cam2rig     (3, 3) rotation: ray_rig = R_cam2rig @ ray_cam
    t_rig_m       (3,) camera centre in the rig frame (FLU, m); t_rig_m[2] is its height above flat ground
    rpy_deg       (3,) combined roll, pitch, yaw (deg) of R(nominal) @ R(correction), for display and for the
                  paper's camera yaw
    parameter     the raw `parameter` string, e.g. "video=C1.h264,timestamp=C1.h264.timestamps"
    parameters    that string parsed into a dict ({"video": "C1.h264", "timestamp": ...})
    car_mask_lowres  the decoded car mask at the rig's stored resolution (True = car), or None
    """

    name: str
    model: CameraModel
    R_cam2rig: np.ndarray
    t_rig_m: np.ndarray
    rpy_deg: np.ndarray
    parameter: str = ""
    parameters: Mapping[str, str] = field(default_factory=dict)
    car_mask_lowres: np.ndarray | None = None

    def __post_init__(self):
        for name in ("R_cam2rig", "t_rig_m", "rpy_deg"):
            object.__setattr__(self, name, _readonly(getattr(self, name)))
        if self.car_mask_lowres is not None:
            m = np.array(self.car_mask_lowres, dtype=bool)
            m.setflags(write=False)
            object.__setattr__(self, "car_mask_lowres", m)

    @classmethod
    def from_rpy(cls, name: str, model: CameraModel, rpy_deg, t_rig_m, **kwargs) -> RigCamera:
        """A camera whose R_cam2rig is R(rpy_deg) @ S (no separate correction)."""
        return cls(name, model, rotation_rpy_deg(rpy_deg) @ S_RDF_TO_FLU, t_rig_m, rpy_deg, **kwargs)

    @property
    def axis_rig(self) -> np.ndarray:
        """Unit optical axis (camera +z) in the rig frame."""
        return self.R_cam2rig[:, 2].copy()

    @property
    def yaw_deg(self) -> float:
        """Azimuth of the optical axis in the rig frame (deg), measured from rig +x (forward), positive LEFT
        (towards +y) as DriveWorks' yaw. Headings/bearings in geoloc are clockwise from north, so a world
        bearing of the axis is `heading_deg - yaw_deg`."""
        a = self.R_cam2rig[:, 2]
        return math.degrees(math.atan2(a[1], a[0]))

    @property
    def pitch_down_deg(self) -> float:
        """Depression of the optical axis below the rig's horizontal plane (deg, positive = looking down)."""
        a = self.R_cam2rig[:, 2]
        return math.degrees(math.atan2(-a[2], math.hypot(a[0], a[1])))

    @cached_property
    def _car_mask_full(self) -> np.ndarray | None:
        if self.car_mask_lowres is None:
            return None
        h_lo, w_lo = self.car_mask_lowres.shape
        rows = np.minimum(
            ((np.arange(self.model.height) + 0.5) * h_lo / self.model.height).astype(int), h_lo - 1
        )
        cols = np.minimum(
            ((np.arange(self.model.width) + 0.5) * w_lo / self.model.width).astype(int), w_lo - 1
        )
        full = self.car_mask_lowres[rows[:, None], cols[None, :]]
        full.setflags(write=False)
        return full

    def car_mask(self) -> np.ndarray | None:
        """(height, width) bool, True where the car (bonnet) covers the image; None when the rig has no mask.

        Nearest-neighbour upscaling of the stored mask; decoded once and cached (read-only array).
        """
        return self._car_mask_full

    def with_extrinsics_offset(
        self, d_roll_deg: float = 0.0, d_pitch_deg: float = 0.0, d_yaw_deg: float = 0.0, d_t_m=(0.0, 0.0, 0.0)
    ) -> RigCamera:
        """A copy with the combined roll/pitch/yaw offset by the given angles and the position by `d_t_m`.

        R_cam2rig' = R(rpy_deg + d_rpy) @ S, t' = t + d_t (models a calibration error in the simulator).
        """
        rpy = self.rpy_deg + np.array([d_roll_deg, d_pitch_deg, d_yaw_deg], dtype=float)
        out = replace(
            self,
            R_cam2rig=rotation_rpy_deg(rpy) @ S_RDF_TO_FLU,
            t_rig_m=self.t_rig_m + np.asarray(d_t_m, dtype=float),
            rpy_deg=rpy,
        )
        return out

    def with_model(self, model: CameraModel) -> RigCamera:
        """A copy with another camera model (same pose, mask, parameters)."""
        return replace(self, model=model)

    def describe(self) -> dict:
        """Summary for `geoloc rig`."""
        return {
            "name": self.name,
            **self.model.describe(),
            "t_rig_m": [round(float(x), 4) for x in self.t_rig_m],
            "rpy_deg": [round(float(x), 4) for x in self.rpy_deg],
            "yaw_deg": round(self.yaw_deg, 4),
            "pitch_down_deg": round(self.pitch_down_deg, 4),
            "car_mask": self.car_mask_lowres is not None,
        }


@dataclass(frozen=True, eq=False)
class Rig:
    """A loaded rig: `cameras` (name -> RigCamera, file order), `gnss` (name -> GnssSensor), `source`,
    `raw` (the parsed file)."""

    cameras: dict[str, RigCamera]
    gnss: dict[str, GnssSensor]
    source: str
    raw: dict

    def camera(self, name: str) -> RigCamera:
        """The camera called `name`; a unique prefix ("C1" for "C1_front60Single") also works."""
        if name in self.cameras:
            return self.cameras[name]
        matches = [n for n in self.cameras if n.startswith(name)] if name else []
        if len(matches) == 1:
            return self.cameras[matches[0]]
        known = ", ".join(self.cameras) or "none"
        if len(matches) > 1:
            raise InputError(f"camera name {name!r} is ambiguous: {', '.join(matches)}", self.source)
        raise InputError(f"no camera named {name!r} (known: {known})", self.source)

    @property
    def gnss_lever_arm_rig_m(self) -> np.ndarray:
        """The first GNSS sensor's position in the rig frame (m); zeros when the rig has none."""
        for sensor in self.gnss.values():
            return sensor.t_rig_m.copy()
        return np.zeros(3)

    def describe(self) -> dict:
        return {
            "source": self.source,
            "cameras": [cam.describe() for cam in self.cameras.values()],
            "gnss": [{"name": g.name, "t_rig_m": [float(x) for x in g.t_rig_m]} for g in self.gnss.values()],
        }


# ----------------------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------------------


def load_rig(path) -> Rig:
    """Read a DriveWorks rig.json. Every problem raises InputError naming the file and the key path."""
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise InputError(f"cannot read: {err.strerror}", source) from err
    except UnicodeDecodeError as err:
        raise InputError("not a UTF-8 text file", source) from err
    try:
        d = json.loads(text)
    except json.JSONDecodeError as err:
        raise InputError(
            f"not valid JSON: {err.msg} at line {err.lineno} column {err.colno}", source
        ) from None
    except RecursionError:
        raise InputError("JSON nested too deeply to read (a rig.json is a few levels deep)", source) from None
    return rig_from_dict(d, source)


def rig_from_dict(d: dict, source: str = "rig") -> Rig:
    """Build a Rig from a parsed rig.json dict (kept as `Rig.raw`)."""
    source = str(source)
    if not isinstance(d, dict):
        raise InputError(f"expected a JSON object at the top, got {type(d).__name__}", source)
    rig = d.get("rig")
    if not isinstance(rig, dict):
        raise InputError("missing" if rig is None else "expected an object", source, "rig")
    sensors = rig.get("sensors")
    if not isinstance(sensors, list):
        raise InputError("missing" if sensors is None else "expected a list", source, "rig.sensors")
    cameras: dict[str, RigCamera] = {}
    gnss: dict[str, GnssSensor] = {}
    for i, sensor in enumerate(sensors):
        where = f"rig.sensors[{i}]"
        if not isinstance(sensor, dict):
            raise InputError("expected an object", source, where)
        name = sensor.get("name")
        if not isinstance(name, str) or not name:
            raise InputError("missing or not a string", source, f"{where}: name")
        where = f"{where} ({name})"
        protocol = sensor.get("protocol")
        if not isinstance(protocol, str):
            raise InputError("missing or not a string", source, f"{where}: protocol")
        if protocol.startswith("camera."):
            if name in cameras:
                raise InputError(f"duplicate camera name {name!r}", source, f"{where}: name")
            cameras[name] = _camera_from_sensor(sensor, name, source, where)
        elif protocol.startswith("gps.") or "gnss" in name.lower():
            R, t, _ = _extrinsics(sensor, source, where)
            gnss[name] = GnssSensor(name, _readonly(t), _readonly(R))
    return Rig(cameras=cameras, gnss=gnss, source=source, raw=d)


def _camera_from_sensor(sensor: dict, name: str, source: str, where: str) -> RigCamera:
    if "properties" not in sensor or sensor["properties"] is None:
        raise InputError("missing", source, f"{where}: properties")
    model = camera_from_properties(sensor["properties"], source, where)
    R_nominal, t, rpy = _extrinsics(sensor, source, where)
    R_cam2rig = R_nominal @ S_RDF_TO_FLU
    parameter = sensor.get("parameter", "")
    if not isinstance(parameter, str):
        raise InputError(f"expected a string, got {parameter!r}", source, f"{where}: parameter")
    mask = _car_mask(sensor["car-mask"], source, f"{where}: car-mask") if "car-mask" in sensor else None
    return RigCamera(
        name=name,
        model=model,
        R_cam2rig=R_cam2rig,
        t_rig_m=t,
        rpy_deg=rpy,
        parameter=parameter,
        parameters=_parse_parameter(parameter),
        car_mask_lowres=mask,
    )


def _parse_parameter(parameter: str) -> dict[str, str]:
    """ "video=C1.h264,timestamp=C1.h264.timestamps" -> {"video": "C1.h264", "timestamp": "..."}."""
    out = {}
    for item in parameter.split(","):
        item = item.strip()
        if item:
            key, _, value = item.partition("=")
            out[key.strip()] = value.strip()
    return out


def _vector(value, n: int, source: str, where: str) -> np.ndarray:
    if not isinstance(value, list | tuple) or len(value) != n:
        raise InputError(f"expected a list of {n} numbers, got {value!r}", source, where)
    out = []
    for x in value:
        try:
            if isinstance(x, bool):
                raise ValueError
            v = float(x)
        except (TypeError, ValueError):
            raise InputError(f"{x!r} is not a number", source, where) from None
        if not math.isfinite(v):
            raise InputError(f"{x!r} is not a finite number", source, where)
        out.append(v)
    return np.array(out)


def _extrinsics(sensor: dict, source: str, where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R(nominal) @ R(correction), t_nominal + correction_rig_T, combined rpy_deg) of a sensor."""
    key = next((k for k in _EXTRINSIC_KEYS if k in sensor), None)
    if key is None:
        raise InputError(
            f"missing ({' or '.join(_EXTRINSIC_KEYS)})", source, f"{where}: {_EXTRINSIC_KEYS[0]}"
        )
    pose = sensor[key]
    if not isinstance(pose, dict):
        raise InputError("expected an object", source, f"{where}: {key}")
    if "roll-pitch-yaw" not in pose:
        if "quaternion" in pose:
            raise InputError(
                "quaternion extrinsics are not supported (component order undocumented); give roll-pitch-yaw",
                source,
                f"{where}: {key}.quaternion",
            )
        raise InputError("missing", source, f"{where}: {key}.roll-pitch-yaw")
    if "t" not in pose:
        raise InputError("missing", source, f"{where}: {key}.t")
    rpy_nominal = _vector(pose["roll-pitch-yaw"], 3, source, f"{where}: {key}.roll-pitch-yaw")
    t = _vector(pose["t"], 3, source, f"{where}: {key}.t")
    R = rotation_rpy_deg(rpy_nominal)
    rpy = rpy_nominal
    correction = sensor.get("correction_sensor_R_FLU")
    if correction is not None:
        if not isinstance(correction, dict) or "roll-pitch-yaw" not in correction:
            raise InputError(
                'expected {"roll-pitch-yaw": [...]}', source, f"{where}: correction_sensor_R_FLU"
            )
        rpy_corr = _vector(
            correction["roll-pitch-yaw"], 3, source, f"{where}: correction_sensor_R_FLU.roll-pitch-yaw"
        )
        if np.any(rpy_corr != 0):
            R = R @ rotation_rpy_deg(rpy_corr)
            rpy = Rotation.from_matrix(R).as_euler("xyz", degrees=True)
    if sensor.get("correction_rig_T") is not None:
        t = t + _vector(sensor["correction_rig_T"], 3, source, f"{where}: correction_rig_T")
    return R, t, rpy


def _car_mask(value, source: str, where: str) -> np.ndarray:
    """Decode a `car-mask` object to a bool (height, width) array at its stored resolution (True = car)."""
    if not isinstance(value, dict):
        raise InputError("expected an object", source, where)
    if _CAR_MASK_DATA_KEY not in value:
        raise InputError("missing", source, f"{where}.{_CAR_MASK_DATA_KEY}")
    res = value.get("resolution")
    if (
        not isinstance(res, list)
        or len(res) != 2
        or not all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in res)
    ):
        raise InputError(f"expected [width, height] in pixels, got {res!r}", source, f"{where}.resolution")
    width, height = res
    if max(width, height) > MAX_IMAGE_SIDE_PX:
        raise InputError(f"{width}x{height} is larger than the {MAX_IMAGE_SIDE_PX} px a side geoloc accepts", source,
                         f"{where}.resolution")
    data_where = f"{where}.{_CAR_MASK_DATA_KEY}"
    try:
        raw = base64.b64decode(value[_CAR_MASK_DATA_KEY], validate=True)
    except (binascii.Error, TypeError, ValueError) as err:
        raise InputError(f"not valid base64 ({err})", source, data_where) from None
    if len(raw) % 3:
        raise InputError(f"{len(raw)} bytes is not a whole number of 3-byte runs", source, data_where)
    runs = np.frombuffer(raw, dtype=np.dtype([("count", "<u2"), ("value", "u1")]))
    total = int(runs["count"].sum(dtype=np.int64))
    if total != width * height:
        raise InputError(
            f"runs cover {total} cells, resolution {width}x{height} needs {width * height}",
            source,
            data_where,
        )
    if np.any(runs["value"] > 1):
        raise InputError(
            f"run values must be 0 or 1, found {sorted(set(runs['value'].tolist()))}", source, data_where
        )
    return np.repeat(runs["value"] == 0, runs["count"]).reshape(height, width)
