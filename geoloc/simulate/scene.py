"""The simulated world: its local frame, its roads, paved areas and objects, and the truth table of the objects.

The world is a plane: a local ENU frame anchored at `ANCHOR_LAT, ANCHOR_LON` (near NTNU, Trondheim) at
ellipsoidal height `GROUND_H_M`. Everything here is in that plane (metres east, north); a terrain scenario adds
heights above it (`geoloc.simulate.terrain`, and each object's `base_z_m`). `geoloc.simulate.render` draws a `World` and
`geoloc.simulate.scenarios` builds one per scenario.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from geoloc import geodesy
from geoloc.simulate.paths import Path2D

ANCHOR_LAT, ANCHOR_LON = 63.43, 10.40  # the local ENU frame's origin (NTNU Gloshaugen, Trondheim)
GROUND_H_M = 90.0  # ellipsoidal height of the (flat) ground; roughly 50 m above sea level + 40 m geoid
GEOID_N_M = 39.7  # stand-in geoid separation for NVDB's NN2000 heights (no geoid model is used)


@dataclass
class Road:
    path: Path2D  # the centre line
    width_m: float = 6.5
    style: str = "urban"  # urban: kerbs and pavements; highway: gravel shoulders
    centre_line: str = "dashed_yellow"  # dashed_yellow | solid_yellow | dashed_white | none
    edge_lines: bool = True
    line_width_m: float = 0.10
    dash_length_m: float = 3.0
    dash_period_m: float = 12.0
    crossings: list = field(default_factory=list)  # zebra crossings: (s_m, length_m along the road)

    @property
    def closed(self) -> bool:
        return self.path.closed

    def centerline(self, step: float) -> np.ndarray:
        return self.path.sample(step)


@dataclass
class Area:
    """A paved area (parking lot): polygon (N, 2) in ENU and white lines (list of (M, 2) polylines)."""

    polygon_en: np.ndarray
    lines: list = field(default_factory=list)


@dataclass
class SimObject:
    object_id: str
    kind: str  # "sign" | "marker"
    e: float
    n: float
    code: str = ""  # NVDB sign code (signs)
    face_heading_deg: float = 0.0  # where the plate's face points (clockwise from north)
    plate_center_h_m: float = 2.0
    plate_size_m: float = 0.6
    pole_radius_m: float = 0.03
    base_z_m: float = 0.0  # the base's height above the base plane GROUND_H_M (terrain scenarios; else 0)


@dataclass
class World:
    roads: list
    areas: list
    objects: list


def object_latlon(world: World):
    """(lat, lon) arrays of the world's objects, in the order of `world.objects`."""
    e = np.array([o.e for o in world.objects])
    n = np.array([o.n for o in world.objects])
    return geodesy.latlon_from_enu(ANCHOR_LAT, ANCHOR_LON, e, n)


def truth_table(world: World, terrain=None) -> pd.DataFrame:
    """truth.csv: object_id, kind, e_utm33, n_utm33, h (EPSG:25833, ellipsoidal height of the base); with a
    `terrain` (geoloc.simulate.terrain.Terrain) also height_above_road_m, the base's height above the paved road
    surface at its nearest point."""
    lat, lon = object_latlon(world)
    e33, n33 = geodesy.utm33_from_latlon(lat, lon)
    table = pd.DataFrame({
        "object_id": [o.object_id for o in world.objects], "kind": [o.kind for o in world.objects],
        "e_utm33": e33, "n_utm33": n33, "h": GROUND_H_M + np.array([o.base_z_m for o in world.objects], float),
    })
    if terrain is not None:
        s, d = terrain.road_coords(np.array([o.e for o in world.objects]), np.array([o.n for o in world.objects]))
        table["height_above_road_m"] = table["h"].to_numpy() - GROUND_H_M - terrain.road_z_m(s, d)
    return table

