"""The scenarios (stationary, approach, urban, highway, demo, terrain): a world, a drive path, a speed profile,
cameras; `terrain` also has ground heights (geoloc.simulate.terrain), the other five are flat.

Each scenario is a small builder `name(camera) -> Scenario` reading like its description: road spec, object
placements (arc length along the road, metres left of it), speed phases. `SCENARIOS` maps names to builders;
docs/simulator.md tables what each one mirrors in the paper.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from geoloc.errors import InputError
from geoloc.simulate.paths import Path2D, SpeedProfile
from geoloc.simulate.scene import Area, Road, SimObject, World
from geoloc.simulate.terrain import BANK_TOP_U_M, DITCH_BOTTOM_U_M, GradeProfile, RoadsideZone, Terrain

FRONT_CAMERAS = ("C1_front60Single", "C2_tricam60", "C3_tricam120")
DEFAULT_CAMERA = "C3_tricam120"


@dataclass
class Run:
    """A named part of a drive (for the benchmark's error-vs-speed tables)."""

    name: str
    t_start_s: float
    t_end_s: float
    description: str
    objects: list = field(default_factory=list)  # object ids this run is about ([] = all)
    speed_kmh: str = ""


@dataclass
class Scenario:
    """One simulated drive: the world, the rig origin's path and speed profile, and what to record of it."""

    name: str
    description: str
    mirrors: str
    world: World
    path: Path2D  # the path of the rig origin (rear-axle midpoint)
    profile: SpeedProfile
    cameras: list  # cameras to render (and to compute clicks for)
    lead_s: float = 0.0  # frames start this long after the drive starts (GNSS fixes start at 0)
    tail_s: float = 0.0
    runs: list = field(default_factory=list)
    nvdb: dict | None = None  # how many displaced / centre-line / missing / extra signs to simulate
    frame_step: int = 1  # default frame decimation for rendering (1 = every 30 fps frame)
    terrain: Terrain | None = None  # ground heights around `path` (None: the flat world, no pitch or roll)

    @property
    def duration_s(self) -> float:
        return self.profile.duration_s

    def pose_enu(self, t_s):
        """Rig origin (e, n), heading (deg, local plane) and speed at drive time(s) t_s."""
        s, v, _ = self.profile.at(t_s)
        e, n, h = self.path.at(s)
        return e, n, h, v

    def attitude(self, t_s):
        """Rig origin height (m above GROUND_H_M), pitch_deg and roll_deg at drive time(s) t_s (zeros when flat)."""
        s, _, _ = self.profile.at(t_s)
        s = np.atleast_1d(s)
        if self.terrain is None:
            return np.zeros_like(s), np.zeros_like(s), np.zeros_like(s)
        return self.terrain.attitude(np.mod(s, self.path.length) if self.path.closed else s)


def _kmh_to_mps(speed_kmh):
    return speed_kmh / 3.6


FRONT_REF_X_M = 1.83  # the front cameras' mean position along the rig x axis (for "distance to the target")


def _sign(oid, path, s, lateral, code, facing="oncoming", size=0.6, center_h=2.0):
    """A sign pole at arc length s, `lateral` metres left of the path, its face towards the oncoming traffic of
    the direction of travel (`facing="oncoming"`) or of the opposite direction ("other")."""
    e, n, h = path.point(s, lateral)
    face = (h + 180.0) % 360.0 if facing == "oncoming" else h
    return SimObject(oid, "sign", e, n, code, face, center_h, size)


def _marker(oid, path, s, lateral):
    e, n, _ = path.point(s, lateral)
    return SimObject(oid, "marker", e, n)


def _parking_area(path: Path2D, s0, s1, half_width):
    """A rectangle along a straight path from s0 to s1, +- half_width, with parking bays along both sides."""
    corners = [path.point(s0, half_width), path.point(s1, half_width), path.point(s1, -half_width),
               path.point(s0, -half_width)]
    poly = np.array([[c[0], c[1]] for c in corners])
    lines = []
    depth = 5.0
    for side in (1, -1):
        edge = half_width - depth
        for s in np.arange(s0 + 3.0, s1 - 2.0, 2.6):
            a = path.point(s, side * half_width)
            b = path.point(s, side * edge)
            lines.append(np.array([[a[0], a[1]], [b[0], b[1]]]))
        a, b = path.point(s0 + 3.0, side * edge), path.point(s1 - 3.0, side * edge)
        lines.append(np.array([[a[0], a[1]], [b[0], b[1]]]))
    return Area(poly, lines)


def stationary(camera: str = DEFAULT_CAMERA) -> Scenario:
    """Vehicle parked; orange markers 9.004, 11.78 and 19.3 m ahead of the front cameras; all three front
    cameras. Mirrors the paper's Table 1."""
    heading = 72.0
    path = Path2D.build(0.0, 0.0, heading, [("line", 80.0)])
    dists = [(9.004, 0.6), (11.78, -0.6), (19.3, 0.0)]
    objs = [_marker(f"M{i + 1:02d}", path, 10.0 + FRONT_REF_X_M + d, lat) for i, (d, lat) in enumerate(dists)]
    area = _parking_area(path, -8.0, 60.0, 16.0)
    world = World([], [area], objs)
    prof = SpeedProfile(0.0, [("hold", 4.2)])
    start = Path2D.build(*path.point(10.0)[:2], heading, [("line", 1.0)])
    return Scenario(
        "stationary", "Parked vehicle, three orange control markers ahead at 9.004, 11.78 and 19.3 m "
        "(horizontal distance from the front cameras along the vehicle axis; M01 0.6 m left, M02 0.6 m right, "
        "M03 on the axis); 3 s of frames from each front camera.",
        "Table 1 (stationary vehicle, three front cameras, three distances)",
        world, start, prof, list(FRONT_CAMERAS), lead_s=0.6, tail_s=0.6,
        runs=[Run("stationary", 0.6, 3.6, "parked", ["M01", "M02", "M03"], "0")],
        nvdb=None,
    )


def approach(camera: str = DEFAULT_CAMERA) -> Scenario:
    """One drive across a parking lot with three markers 1.2 m right of the path: accelerate from rest towards
    M01 (15 m ahead) and stop 6 m before it; then pass M01 and approach M02 at 7 -> 11 km/h (accelerating between
    15 and 6 m), then M03 at 12 -> 20 km/h, and brake to a stop."""
    heading = 163.0
    path = Path2D.build(0.0, 0.0, heading, [("line", 150.0)])
    x = FRONT_REF_X_M
    lat = -1.2
    s_m1 = x + 15.0  # the car starts at arc length 0 of the path
    stop_a = s_m1 - x - 6.0
    s_m2 = stop_a + 3.0 + 10.0 + x + 15.0
    s_m3 = s_m2 - x - 6.0 + 6.0 + 14.0 + x + 15.0
    phases = [
        ("hold", 2.0),
        ("ramp_d", 4.5, 3.0),  # accelerate from rest ...
        ("to_s", stop_a, 0.0),  # ... and stop 6 m before M01
        ("hold", 2.0),
        ("ramp_d", 3.0, _kmh_to_mps(7.0)),
        ("hold_to", s_m2 - x - 15.0),
        ("to_s", s_m2 - x - 6.0, _kmh_to_mps(11.0)),  # 7 -> 11 km/h between 15 and 6 m before M02
        ("ramp_d", 6.0, _kmh_to_mps(12.0)),
        ("hold_to", s_m3 - x - 15.0),
        ("to_s", s_m3 - x - 6.0, _kmh_to_mps(20.0)),  # 12 -> 20 km/h between 15 and 6 m before M03
        ("ramp_d", 14.0, 0.0),
        ("hold", 1.0),
    ]
    prof = SpeedProfile(0.0, phases)
    objs = [_marker("M01", path, s_m1, lat), _marker("M02", path, s_m2, lat), _marker("M03", path, s_m3, lat)]
    area = _parking_area(path, -12.0, s_m3 + 30.0, 13.0)
    world = World([], [area], objs)
    # run windows from the profile: times when each marker is 15..6 m ahead (along track from the cameras)
    runs = []
    ts = np.arange(0, prof.duration_s, 0.01)
    s_car = prof.at(ts)[0]
    for oid, s_m, label, kmh in (("M01", s_m1, "accelerate from rest, stop at 6 m", "0-11"),
                                 ("M02", s_m2, "7-11 km/h", "7-11"), ("M03", s_m3, "12-20 km/h", "12-20")):
        ahead = s_m - (s_car + x)
        sel = np.flatnonzero((ahead <= 15.0) & (ahead >= 6.0 - 1e-6))
        runs.append(Run(f"approach {label}", float(ts[sel[0]]), float(ts[sel[-1]]),
                        f"{oid} from 15 m to 6 m ahead", [oid], kmh))
    return Scenario(
        "approach", "A parking-lot drive past three orange markers (1.2 m right of the path): from rest "
        "accelerate towards M01 and stop 6 m before it; then approach M02 accelerating 7 -> 11 km/h and M03 "
        "12 -> 20 km/h (between 15 and 6 m before each), then brake to a stop. All three front cameras.",
        "Fig. 'error vs distance' (moving towards the target) and 'error vs speed' (7-11, 12-20 km/h)",
        world, path, prof, list(FRONT_CAMERAS), lead_s=1.0, tail_s=0.6, runs=runs, nvdb=None,
    )


def urban(camera: str = DEFAULT_CAMERA) -> Scenario:
    """A 514 m campus loop (two-lane street, kerbs, pavements) with 13 signs, driven once at 15-30 km/h."""
    lane = -1.6  # the car drives 1.6 m right of the centre line; corners: 15 m radius at the centre line
    turn = ("turn", 15.0 - lane, 90, 8.0)
    spec = [("line", 150.0), turn, ("line", 60.0), turn, ("line", 150.0), turn, ("line", 60.0), turn]
    car = Path2D.build(-80.0, -41.6, 90.0, spec, closed=True)  # east first, anticlockwise
    centre = car.offset(-lane)
    road = Road(centre, width_m=6.5, style="urban", crossings=[(60.0, 3.0), (330.0, 3.0)])
    w = 3.25 + 0.9
    signs = [
        ("S01", 30.0, -w, "362.50", "oncoming"),
        ("S02", 56.0, -w, "516", "oncoming"),
        ("S03", 64.0, w, "516", "other"),
        ("S04", 110.0, -w, "142", "oncoming"),
        ("S05", 150.0 + 0.3 * 23.6, -w - 0.8, "202", "oncoming"),
        ("S06", 190.0, w, "372", "other"),
        ("S07", 230.0, -w, "302", "other"),
        ("S08", 262.0, -w, "362.50", "oncoming"),
        ("S09", 326.0, -w, "516", "oncoming"),
        ("S10", 334.0, w, "516", "other"),
        ("S11", 400.0, -w, "372", "oncoming"),
        ("S12", 445.0, w, "142", "other"),
        ("S13", 490.0, -w, "202", "oncoming"),
    ]
    objs = [_sign(oid, centre, s, lat, code, facing) for oid, s, lat, code, facing in signs]
    world = World([road], [], objs)
    v_str, v_crn = _kmh_to_mps(30.0), _kmh_to_mps(15.0)
    # straights and 90-degree corners along the car's own path: slow to 15 km/h over the 20 m before each
    # corner, hold it through the corner, speed up over the 18 m after it; after one lap, stop
    ends = np.cumsum([seg[0] for seg in car.segments])
    starts = ends - [seg[0] for seg in car.segments]
    curved = np.array([seg[1] != 0 or seg[2] != 0 for seg in car.segments])
    corners = [(starts[i], ends[i + 2]) for i in range(len(curved)) if curved[i] and (i == 0 or not curved[i - 1])]
    phases = [("hold", 1.0), ("ramp_d", 20.0, v_str)]
    for k, (corner_start, corner_end) in enumerate(corners):
        phases += [("hold_to", corner_start - 20.0), ("to_s", corner_start, v_crn), ("hold_to", corner_end)]
        if k + 1 < len(corners):
            phases.append(("ramp_d", 18.0, v_str))
    phases += [("ramp_d", 18.0, _kmh_to_mps(20.0)), ("ramp_d", 12.0, 0.0), ("hold", 1.0)]
    prof = SpeedProfile(0.0, phases)
    return Scenario(
        "urban", "A 514 m two-lane campus loop (kerbs, pavements, two zebra crossings) with 13 signs on both "
        "sides, driven once anticlockwise at 30 km/h on the straights and 15 km/h through the four corners.",
        "the urban drive around the NTNU campus (13 signs, Camera 3)",
        world, car, prof, [camera], lead_s=1.0, tail_s=1.0,
        runs=[Run("urban", 1.0, prof.duration_s - 1.0, "one lap", [], "15-30")],
        nvdb={"displaced": 3, "centreline": 2, "missing": 1, "extra": 1},
    )


def highway(camera: str = DEFAULT_CAMERA) -> Scenario:
    """An oval two-lane highway (two 200 m straights, two 90 m radius bends) with 16 signs, driven three laps at
    35, 45 and 60 km/h (the speed changes in the first 60 m of a lap)."""
    lane = -1.9  # bends: 90 m radius at the centre line, 40 m clothoid transitions
    turn = ("turn", 90.0 - lane, 180, 40.0)
    car = Path2D.build(0.0, -1.9, 20.0, [("line", 200.0), turn, ("line", 200.0), turn], closed=True)
    centre = car.offset(-lane)
    road = Road(centre, width_m=8.5, style="highway", centre_line="dashed_yellow", dash_length_m=4.0,
                dash_period_m=12.0)
    w = 4.25 + 1.6
    L = centre.length
    placements = np.linspace(25.0, L - 40.0, 16)
    codes = ["362.50", "202", "302", "142", "372", "362.50", "516", "202", "362.50", "142", "302", "372",
             "362.50", "202", "142", "302"]
    objs = []
    for i, (s, code) in enumerate(zip(placements, codes, strict=True)):
        left = i in (3, 9, 13)
        objs.append(_sign(f"S{i + 1:02d}", centre, float(s), w if left else -w, code,
                          "other" if left else "oncoming", size=0.8, center_h=2.2))
    world = World([road], [], objs)
    Lcar = car.length
    speeds = [_kmh_to_mps(35.0), _kmh_to_mps(45.0), _kmh_to_mps(60.0)]
    phases = [("hold_to", Lcar)]
    phases += [("ramp_d", 60.0, speeds[1]), ("hold_to", 2 * Lcar)]
    phases += [("ramp_d", 60.0, speeds[2]), ("hold_to", 3 * Lcar)]
    prof = SpeedProfile(speeds[0], phases)
    runs = []
    t_lap = [0.0]
    ts = np.arange(0, prof.duration_s, 0.01)
    s_car = prof.at(ts)[0]
    for k in (1, 2):
        t_lap.append(float(ts[np.searchsorted(s_car, k * Lcar)]))
    t_lap.append(prof.duration_s)
    for k, kmh in enumerate((35, 45, 60)):
        runs.append(Run(f"highway {kmh} km/h", t_lap[k] + 0.5, t_lap[k + 1] - 0.5, f"lap {k + 1} at {kmh} km/h",
                        [], str(kmh)))
    return Scenario(
        "highway", "An oval two-lane road (two 200 m straights joined by 90 m radius bends, 8.5 m wide, gravel "
        "shoulders) with 16 signs (13 on the right, 3 on the left facing the other way), three laps at 35, 45 "
        "and 60 km/h (speed changes in the first 60 m of laps 2 and 3).",
        "the EV14 highway drive (16 signs at 35 and 45 km/h; 60 km/h is the issue's target)",
        world, car, prof, [camera], lead_s=0.6, tail_s=0.6, runs=runs,
        nvdb={"displaced": 3, "centreline": 3, "missing": 1, "extra": 1},
    )


def demo(camera: str = DEFAULT_CAMERA) -> Scenario:
    """A 20 s drive down a street with a left bend, a zebra crossing, 5 signs and 3 markers."""
    lane = -1.6
    spec = [("line", 55.0), ("turn", 70.0 - lane, 45, 15.0), ("line", 90.0)]
    car = Path2D.build(-30.0, -61.6, 15.0, spec)
    centre = car.offset(-lane)
    road = Road(centre, width_m=6.5, style="urban", crossings=[(118.0, 3.0)])
    w = 3.25 + 0.9
    objs = [
        _sign("S01", centre, 28.0, -w, "362.50"),
        _sign("S02", centre, 70.0, -w, "142"),
        _sign("S03", centre, 114.0, -w, "516"),
        _sign("S04", centre, 122.0, w, "516", "other"),
        _sign("S05", centre, 160.0, -w, "202"),
        _marker("M01", centre, 45.0, -3.25 - 0.5),
        _marker("M02", centre, 96.0, -3.25 - 0.6),
        _marker("M03", centre, 140.0, -3.25 - 0.4),
    ]
    world = World([road], [], objs)
    prof = SpeedProfile(6.0, [("ramp_d", 30.0, 10.0), ("hold_to", 80.0), ("to_s", 112.0, 3.6),
                              ("ramp_d", 30.0, 9.0), ("hold_to", 178.0)])
    return Scenario(
        "demo", "A short street drive (about 20 s, C3 by default): a 45 degree left bend, a zebra crossing where "
        "the car slows to 13 km/h, 5 signs and 3 orange control markers.",
        "nothing in the paper: the web app's demo drive",
        world, car, prof, [camera], lead_s=0.6, tail_s=0.6,
        runs=[Run("demo", 0.6, prof.duration_s - 0.6, "street drive", [], "13-32")],
        nvdb={"displaced": 1, "centreline": 1, "missing": 1, "extra": 1},
    )


TERRAIN_SIGNS = (  # (s along the car's path, side, where, amount_m, code); where: shoulder | ditch | bank
    (45.0, "right", "shoulder", 0.0, "362.50"), (95.0, "right", "ditch", 0.8, "142"),
    (145.0, "right", "bank", 0.6, "202"), (185.0, "left", "ditch", 0.5, "302"),
    (225.0, "right", "ditch", 1.2, "516"), (270.0, "right", "shoulder", 0.0, "372"),
    (315.0, "right", "bank", 1.0, "362.50"), (355.0, "left", "bank", 0.7, "142"),
    (400.0, "right", "ditch", 1.0, "202"), (445.0, "right", "bank", 0.4, "302"),
    (490.0, "left", "shoulder", 0.0, "516"), (535.0, "right", "ditch", 0.6, "372"),
    (580.0, "right", "shoulder", 0.0, "362.50"), (625.0, "left", "ditch", 0.6, "142"),
    (670.0, "right", "bank", 0.8, "202"), (715.0, "right", "ditch", 0.9, "302"),
    (760.0, "left", "bank", 0.5, "516"), (805.0, "right", "shoulder", 0.0, "372"),
)


def terrain(camera: str = DEFAULT_CAMERA) -> Scenario:
    """A hilly two-lane country road at 60 km/h: an 8 % climb, a crest and a sag, crossfall and banking, signs
    on the shoulder, in ditches (0.5-1.2 m deep) and on embankments (0.4-1.0 m high)."""
    lane = -1.75  # right lane of a 7 m road; the car's path is the reference of the terrain's (s, d)
    car = Path2D.build(0.0, 0.0, 60.0, [("line", 250.0), ("turn", 200.0, -50, 40.0), ("line", 100.0),
                                        ("turn", 150.0, 70, 40.0), ("line", 150.0)])
    centre = car.offset(-lane)
    half, shoulder = 3.5, 0.9
    road = Road(centre, width_m=2 * half, style="highway", centre_line="dashed_yellow", dash_length_m=4.0,
                dash_period_m=12.0)
    profile = GradeProfile((0.0, 60.0, 140.0, 230.0, 390.0, 450.0, 560.0, 640.0, 700.0),
                           (0.0, 0.0, 0.08, 0.08, -0.08, -0.08, 0.04, 0.04, 0.0))
    zones = tuple(RoadsideZone(s - 14.0, s + 14.0, 1 if side == "left" else -1, where, amount)
                  for s, side, where, amount, _ in TERRAIN_SIGNS if where != "shoulder")
    ground = Terrain(car, -lane, half, shoulder, profile, zones)
    objs = []
    for i, (s, side, where, _, code) in enumerate(TERRAIN_SIGNS):
        u = {"shoulder": 0.3, "ditch": DITCH_BOTTOM_U_M, "bank": BANK_TOP_U_M}[where]
        lat = (half + shoulder + u) * (1 if side == "left" else -1)
        sign = _sign(f"S{i + 1:02d}", centre, s, lat, code, "other" if side == "left" else "oncoming", size=0.7)
        objs.append(replace(sign, base_z_m=float(np.ravel(ground.z_m(s, -lane + lat))[0])))
    world = World([road], [], objs)
    v = _kmh_to_mps(60.0)
    prof = SpeedProfile(v, [("hold_to", car.length)])
    return Scenario(
        "terrain", "A hilly two-lane country road (7 m, gravel shoulders) driven at 60 km/h: an 8 % climb, a crest "
        "and a sag (vertical curves of ~1000 m radius), 2 % crossfall banked to 3 % towards the inside of the two "
        "bends; 18 signs on the shoulder, in ditches 0.5-1.2 m deep and on embankments 0.4-1.0 m high.",
        "nothing in the paper (which assumes a flat road): bases off the road plane",
        world, car, prof, [camera], lead_s=0.6, tail_s=0.6,
        runs=[Run("terrain 60 km/h", 0.6, prof.duration_s - 0.6, "one pass", [], "60")],
        nvdb={"displaced": 3, "centreline": 2, "missing": 1, "extra": 1}, frame_step=6, terrain=ground,
    )


SCENARIOS = {"stationary": stationary, "approach": approach, "urban": urban, "highway": highway, "demo": demo,
             "terrain": terrain}


def scenario_names() -> list[str]:
    return list(SCENARIOS)


def flat_twin(sc: Scenario) -> Scenario:
    """The same scenario with every height zero: the same road plan and objects at the same horizontal
    positions, no pitch or roll (a flat scenario is its own twin)."""
    if sc.terrain is None:
        return sc
    flat = sc.terrain.flattened()
    objs = [replace(o, base_z_m=0.0) for o in sc.world.objects]
    return replace(sc, terrain=flat, world=replace(sc.world, objects=objs))


def get_scenario(name: str, camera: str = DEFAULT_CAMERA, flat: bool = False) -> Scenario:
    if name not in SCENARIOS:
        raise InputError(f"unknown scenario {name!r} (known: {', '.join(SCENARIOS)})", where="scenario")
    sc = SCENARIOS[name](camera)
    return flat_twin(sc) if flat else sc
