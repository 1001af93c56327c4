"""Regenerate the small bundled example (examples/small/): a 12 s drive past four objects near NTNU, Trondheim.

    .venv/bin/python examples/make_small.py

Writes `track.csv` (5 Hz GNSS fixes of the NAPLab rig's antenna), `clicks.csv` (the base pixel of each object in
C3_tricam120 every 5th frame while it is 6-25 m ahead, with 0.5 px of click noise) and `truth.csv` (EPSG:25833).
The rig is the real NAPLab rig, read in place from ../shared/reference/rigs/. Deterministic.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from geoloc import geodesy
from geoloc.io import write_csv_atomic
from geoloc.project import world_to_pixel
from geoloc.rig import load_rig
from geoloc.track import Track, write_track

HERE = Path(__file__).resolve().parent
RIG = HERE.parents[1] / "shared/reference/rigs/naplab_ntnu_kia_niro_8cam_rig.json"
CAM = "C3_tricam120"
LAT0, LON0 = 63.41840, 10.40280


def main():
    rng = np.random.default_rng(7)
    rig = load_rig(RIG)
    t_s = np.arange(0, 12.0001, 0.2)
    speed = 6.0 + 0.5 * t_s  # accelerating from 6 m/s
    heading = 35.0 + 1.5 * t_s  # a gentle right-hand curve
    dist = np.concatenate([[0], np.cumsum((speed[1:] + speed[:-1]) / 2 * 0.2)])
    h = np.radians(heading)
    e = np.concatenate([[0], np.cumsum(np.diff(dist) * np.sin((h[1:] + h[:-1]) / 2))])
    n = np.concatenate([[0], np.cumsum(np.diff(dist) * np.cos((h[1:] + h[:-1]) / 2))])
    lat, lon = geodesy.latlon_from_enu(LAT0, LON0, e, n)
    track = Track.from_arrays((t_s * 1e6).astype(np.int64), lat, lon, heading_deg=heading, speed_mps=speed,
                              sigma_m=np.full(t_s.size, 0.02))
    objects = pd.DataFrame({"object_id": ["S01", "S02", "M01", "S03"], "kind": ["sign", "sign", "marker", "sign"],
                            "along_m": [25.0, 45.0, 60.0, 85.0], "side_m": [-4.0, 4.5, -2.5, -5.0]})
    ie = np.interp(objects["along_m"], dist, e)
    i_n = np.interp(objects["along_m"], dist, n)
    ih = np.radians(np.interp(objects["along_m"], dist, heading))
    oe = ie - objects["side_m"] * np.cos(ih)  # side > 0: to the left
    on = i_n + objects["side_m"] * np.sin(ih)
    olat, olon = geodesy.latlon_from_enu(LAT0, LON0, oe, on)
    rows = []
    for frame in range(0, int(12 * 30), 5):
        t_us = int(round(frame / 30 * 1e6))
        uv, status, rng_m = world_to_pixel(rig, track, CAM, t_us, olat, olon)
        for k in np.flatnonzero((status == 0) & (rng_m > 6) & (rng_m < 25)):
            u, v = uv[k] + rng.normal(0, 0.5, 2)
            rows.append({"object_id": objects["object_id"][k], "camera": CAM, "t_us": t_us,
                         "u": round(u, 2), "v": round(v, 2)})
    out = HERE / "small"
    write_track(track, out / "track.csv")
    write_csv_atomic(pd.DataFrame(rows), out / "clicks.csv")
    te, tn = geodesy.utm33_from_latlon(olat, olon)
    truth = pd.DataFrame({"object_id": objects["object_id"], "kind": objects["kind"], "e_utm33": np.round(te, 3),
                          "n_utm33": np.round(tn, 3), "h": 45.0})
    write_csv_atomic(truth, out / "truth.csv")
    print(f"wrote {len(rows)} clicks of {len(objects)} objects to {out}")


if __name__ == "__main__":
    main()
