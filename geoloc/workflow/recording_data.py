"""What the workflow reads once from the recording: the CPOS truth (`load_truth`), the NVDB cache with its sign
points (`load_nvdb` -> `NvdbData`), the drive's date and which NVDB rows a camera had in view."""


from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass

import numpy as np
import pandas as pd

from geoloc import geodesy
from geoloc.errors import InputError
from geoloc.vocab import (
    SEEN_RANGE_M,
)


def load_truth(recording) -> pd.DataFrame | None:
    """The recording's CPOS truth with WGS84 positions: `object_id, kind, lat, lon` and, where the recording has
    them, `h` and `height_above_road_m` (None without truth)."""
    t = recording.truth
    if t is None or len(t) == 0:
        return None
    lat, lon = geodesy.latlon_from_utm33(t["e_utm33"].to_numpy(float), t["n_utm33"].to_numpy(float))
    out = pd.DataFrame({"object_id": t["object_id"].astype(str).to_numpy(), "kind": t["kind"].astype(str),
                        "lat": lat, "lon": lon})
    if "h" in t.columns and recording.track.has_height:  # the base's height, in the track's height system
        out["h"] = pd.to_numeric(t["h"], errors="coerce").to_numpy(float)
    if "height_above_road_m" in t.columns:  # known (a simulated terrain): how the overlay stands it on the road
        out["height_above_road_m"] = pd.to_numeric(t["height_above_road_m"], errors="coerce").to_numpy(float)
    return out


@dataclass
class NvdbData:
    """A recording's NVDB cache, read once: the parsed rows (`signs`, points and plates), one row per sign point
    with its plates' codes (`points`, `geoloc.matching.sign_points`), `query.json`, and why it is missing."""

    signs: pd.DataFrame | None = None
    points: pd.DataFrame | None = None
    query: dict | None = None
    problem: str = ""

    @property
    def available(self) -> bool:
        return self.signs is not None and self.points is not None

    def overlay(self) -> pd.DataFrame | None:
        """The sign points for drawing: `nvdb_id, lat, lon, code` (plate codes joined by " + "), `own_geometry`."""
        p = self.points
        if p is None or len(p) == 0:
            return None
        lat, lon = geodesy.latlon_from_utm33(p["e_utm33"].to_numpy(float), p["n_utm33"].to_numpy(float))
        ok = np.isfinite(lat) & np.isfinite(lon)
        own = p["egengeometri"].astype(object).where(p["egengeometri"].notna(), True).astype(bool).to_numpy()
        code = p["sign_codes"].fillna("").astype(str).str.replace(";", " + ").to_numpy()
        return pd.DataFrame({"nvdb_id": p["nvdb_id"].to_numpy()[ok], "lat": lat[ok], "lon": lon[ok],
                             "code": code[ok], "own_geometry": own[ok]})


def load_nvdb(nvdb_dir) -> NvdbData:
    """`NvdbData` of a `geoloc nvdb fetch` folder (with `problem` set when there is none or it cannot be read)."""
    if nvdb_dir is None:
        return NvdbData(problem="the recording has no NVDB cache (nvdb/): run `geoloc nvdb fetch` for it")
    from geoloc.matching import sign_points
    from geoloc.nvdb import load_cache

    try:
        signs, query = load_cache(nvdb_dir)
        return NvdbData(signs, sign_points(signs), query)
    except (InputError, OSError, ValueError, KeyError) as exc:
        return NvdbData(problem=f"NVDB signs not available: {exc}")


def capture_date(track) -> str | None:
    """The drive's date (UTC, ISO) from the track's first time, when that is a plausible epoch time."""
    try:
        d = _dt.datetime.fromtimestamp(int(track.t_us[0]) / 1e6, _dt.UTC).date()
    except (OverflowError, OSError, ValueError, IndexError):
        return None
    return d.isoformat() if 2000 <= d.year <= 2100 else None


def seen_mask(rig, track, cameras, signs: pd.DataFrame, max_range_m: float = SEEN_RANGE_M) -> np.ndarray:
    """Which rows of the parsed NVDB table a camera had in view during the drive (`geoloc.project`)."""
    from geoloc.project import seen_by_cameras

    return seen_by_cameras(rig, track, signs["e_utm33"].to_numpy(float), signs["n_utm33"].to_numpy(float),
                           cameras=list(cameras), max_range_m=max_range_m)
