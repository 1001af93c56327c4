"""Click to position: `geoloc.locate.locate_arrays`, one pixel to latitude/longitude, distance and sigma.

One click on the base of a sign -> its latitude/longitude, distance and 1-sigma uncertainty.

The pixel (u, v) is in the frame of camera C3_tricam120 of the real NAPLab rig (read in place from
../shared/reference/rigs/), taken at time t_us of the bundled 12 s drive `examples/small/track.csv`. The pixel's
ray meets the ground plane, and the offset from the GNSS antenna moves the interpolated vehicle position
(`geoloc.locate.locate_arrays`, precise mode, the default).

    .venv/bin/python examples/01_geometry/01_click_to_position.py
"""

from pathlib import Path

from geoloc import status
from geoloc.locate import locate_arrays
from geoloc.rig import load_rig
from geoloc.track import load_track

HERE = Path(__file__).resolve().parents[1]  # examples/
RIG = HERE.parents[1] / "shared/reference/rigs/naplab_ntnu_kia_niro_8cam_rig.json"
CAMERA = "C3_tricam120"
T_US = 1_000_000  # the frame 1 s into the drive
U_PX, V_PX = 1209.5, 689.35  # the base of sign S01 in that frame (a row of examples/small/clicks.csv)


def main() -> None:
    rig = load_rig(RIG)
    track = load_track(HERE / "small" / "track.csv")
    loc = locate_arrays(rig, track, CAMERA, [T_US], [[U_PX, V_PX]])
    print(f"click: {CAMERA} t={T_US} us pixel=({U_PX}, {V_PX})")
    print(f"status: {status.names(loc.status)[0]}")
    print(f"position: lat={loc.lat[0]:.7f} lon={loc.lon[0]:.7f}")
    print(f"distance_m: {loc.distance_m[0]:.2f} (bearing {loc.bearing_deg[0]:.1f} deg)")
    print(f"sigma_m: {loc.sigma_m[0]:.3f}")


if __name__ == "__main__":
    main()
