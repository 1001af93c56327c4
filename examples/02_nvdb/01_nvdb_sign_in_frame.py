"""NVDB sign in a frame: `geoloc.nvdb.parse_objects` and `geoloc.project.world_to_pixel`.

Where an NVDB sign appears in a camera frame: its record's position projected into the pixels of C3_tricam120.

The stored real V4 page (../shared/reference/nvdb/, Utsira) lies some 540 km from the bundled Trondheim drive, so
the record here is MADE UP: one type 96 Skiltplate in the V4 shape, placed beside the road of
`examples/small/track.csv`. `geoloc.nvdb.parse_objects` reads it as it reads real pages (e_utm33, n_utm33, lat,
lon), and `geoloc.project.world_to_pixel` puts its base (height 0 above the ground) into the frame at t_us.

    .venv/bin/python examples/02_nvdb/01_nvdb_sign_in_frame.py
"""

from pathlib import Path

from geoloc import status
from geoloc.nvdb import parse_objects
from geoloc.project import world_to_pixel
from geoloc.rig import load_rig
from geoloc.track import load_track

HERE = Path(__file__).resolve().parents[1]  # examples/
RIG = HERE.parents[1] / "shared/reference/rigs/naplab_ntnu_kia_niro_8cam_rig.json"
CAMERA = "C3_tricam120"
T_US = 2_000_000  # the frame 2 s into the drive
RECORD = {  # a made-up V4 record (srid 5973: UTM33 east, north, NN2000 height)
    "id": 900000001,
    "href": "https://nvdbapiles.atlas.vegvesen.no/vegobjekter/96/900000001/1",
    "metadata": {"type": {"id": 96, "navn": "Skiltplate"}, "versjon": 1},
    "egenskaper": [{"id": 5530, "navn": "Skiltnummer", "verdi": "302 - Innkjøring forbudt"}],
    "geometri": {"wkt": "POINT Z (270662.000 7040466.000 45.000)", "srid": 5973, "egengeometri": True},
}


def main() -> None:
    rig = load_rig(RIG)
    track = load_track(HERE / "small" / "track.csv")
    sign = parse_objects([RECORD]).iloc[0]
    print(f"NVDB {sign['nvdb_id']} sign {sign['skiltnummer']}: e_utm33={sign['e_utm33']:.2f} "
          f"n_utm33={sign['n_utm33']:.2f}")
    uv_px, st, range_m = world_to_pixel(rig, track, CAMERA, T_US, sign["lat"], sign["lon"])
    model = rig.camera(CAMERA).model
    print(f"frame: {CAMERA} t={T_US} us, image {model.width}x{model.height} px")
    print(f"pixel: u={uv_px[0, 0]:.1f} v={uv_px[0, 1]:.1f}")
    print(f"status: {status.names(st)[0]}, range_m: {range_m[0]:.2f}")


if __name__ == "__main__":
    main()
