"""The peer benchmark's set-up (not its timing): cameratransform and geoloc see the same camera, and geoloc
never depends on the benchmark-only peer."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def test_both_cameras_project_ground_points_to_the_same_pixels_and_locate_them(rig8):
    from benchmarks import peer
    from benchmarks.baseline import this_geoloc

    ct = peer._cameratransform()  # installed by make from requirements-bench.lock
    ctcam = peer.ct_camera(ct)
    g = this_geoloc()
    rig, rig8_, track = peer.geoloc_scene(g)
    pts = peer.ground_points(2000, seed=3)
    assert peer.check_same_pixels(g, rig, ctcam, pts) <= peer.PIXEL_AGREEMENT_PX
    lines, notes = peer.accuracy(g, rig, rig8_, track, ctcam, pts)
    assert notes["geoloc_max_m"] < 1e-7  # the WGS84 answer
    lo, hi = notes["ct_rel_pct"]
    assert 0.2 < lo < hi < 0.4  # its sphere: 0.25-0.38 % of the distance at 63.4 N
    assert notes["ct_ground_m"] < 1e-6  # its ground intersection is exact
    # the roll convention matters: with geoloc's roll sign the pixels move by far more than the agreement
    orientation = ct.SpatialOrientation(elevation_m=peer.HEIGHT_M, tilt_deg=90 - peer.PITCH_DOWN_DEG,
                                        roll_deg=peer.ROLL_DEG, heading_deg=peer.HEADING_DEG)
    bad = ct.Camera(ctcam.projection, orientation)
    uv_bad = bad.imageFromSpace(np.column_stack([pts["east"], pts["north"], np.zeros(len(pts["r"]))]))
    uv = g.ground.rig_to_pixel(rig.camera("pinhole"), np.column_stack([pts["x"], pts["y"], 0 * pts["x"]]))[0]
    assert np.abs(uv_bad - uv).max() > 1.0


def test_geoloc_and_annotator_never_import_cameratransform():
    for pkg in ("geoloc", "annotator"):
        hits = [p for p in (ROOT / pkg).rglob("*.py") if "cameratransform" in p.read_text(encoding="utf-8")]
        assert not hits, hits
    code = "import sys, geoloc.locate, geoloc.workflow, annotator.app; print('cameratransform' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "False"
