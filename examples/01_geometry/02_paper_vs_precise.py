"""Paper vs precise: `geoloc.locate.locate(mode="paper" | "precise")` on one click, against CPOS truth.

The paper's method and the precise one on the same click, and how far each lands from the CPOS truth.

`mode="paper"` is Shami et al. as published: the nearest GNSS fix, a heading linear in u, the slant distance and
the spherical inverse haversine. `mode="precise"` (the default) uses the exact ray, the antenna lever arm, the
pose interpolated at the frame time and a WGS84 step. The click is a real base pixel of sign S01 from
`examples/small/clicks.csv`; its truth is in `examples/small/truth.csv` (EPSG:25833).

    .venv/bin/python examples/01_geometry/02_paper_vs_precise.py
"""

from pathlib import Path

import pandas as pd

from geoloc import geodesy
from geoloc.locate import locate
from geoloc.rig import load_rig
from geoloc.track import load_track

HERE = Path(__file__).resolve().parents[1]  # examples/
RIG = HERE.parents[1] / "shared/reference/rigs/naplab_ntnu_kia_niro_8cam_rig.json"
OBJECT_ID, T_US = "S01", 1_000_000


def main() -> None:
    rig = load_rig(RIG)
    track = load_track(HERE / "small" / "track.csv")
    clicks = pd.read_csv(HERE / "small" / "clicks.csv")
    click = clicks[(clicks["object_id"] == OBJECT_ID) & (clicks["t_us"] == T_US)]
    truth = pd.read_csv(HERE / "small" / "truth.csv").set_index("object_id").loc[OBJECT_ID]
    truth_lat, truth_lon = geodesy.latlon_from_utm33(truth["e_utm33"], truth["n_utm33"])
    print(f"click: {OBJECT_ID} t={T_US} us pixel=({click['u'].iloc[0]}, {click['v'].iloc[0]})")
    found = {}
    for mode in ("paper", "precise"):
        row = locate(rig, track, click, mode=mode).iloc[0]
        found[mode] = (row["lat"], row["lon"])
        error_m = geodesy.geodesic_distance_m(row["lat"], row["lon"], truth_lat, truth_lon)
        print(f"{mode}: lat={row['lat']:.7f} lon={row['lon']:.7f} error_m={float(error_m):.3f}")
    apart_m = geodesy.geodesic_distance_m(*found["paper"], *found["precise"])
    print(f"paper_to_precise_m: {float(apart_m):.3f}")


if __name__ == "__main__":
    main()
