"""geoloc against its closest peer, cameratransform 1.2.1, on the same pixels in one process.

    python -m benchmarks.peer [--sizes 100000 1000000] [--runs 5] [--accuracy-n 20000] [--base DIR]

The scene: an exact pinhole (f = 1000 px, 1920x1080, principal point (959.5, 539.5), no distortion) 1.5 m above
flat ground, 7 deg down and rolled 0.5 deg, at a standing vehicle near Trondheim heading 30 deg, its GNSS antenna
straight below the camera; ground points 5-60 m ahead within +-40 deg of the axis. cameratransform gets the same
camera in its conventions (tilt = 90 - pitch down, roll = -geoloc's roll, the same principal point, heading and
GPS position); before anything is timed, both must project the same ground points to the same pixels (to 1e-6
px), so both answer the same question.

Accuracy: the pixels of those ground points back to WGS84 by each, against the truth from pyproj.Geod.fwd
(GeographicLib), per distance band. Throughput at each size: median over `--runs` round-robin runs of the wall
and the CPU time of geoloc's `locate_arrays` (with its covariance, and position only), cameratransform's
`gpsFromImage`, the same pixels through geoloc's f-theta NAPLab C3_tricam120 (which the peer has no model for),
and pyproj.Geod.fwd alone on as many points as the reference. BLAS runs single-threaded (OPENBLAS_NUM_THREADS,
OMP_NUM_THREADS, MKL_NUM_THREADS default to 1 here; set them to override). `--base DIR` also times the geoloc of
another checkout (a `git worktree` of an older commit) in the same runs: before/after in one process.

cameratransform is the benchmark-only `bench` extra (requirements-bench.lock; `make` installs it into .venv);
geoloc itself never imports it. Without it this benchmark says so and exits with status 2.
Report: benchmarks/out/peer.md.
"""

from __future__ import annotations

import os

_BLAS_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
for _var in _BLAS_VARS:  # before numpy is imported: its BLAS reads them once
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from pyproj import Geod  # noqa: E402

from benchmarks.baseline import load_geoloc, this_geoloc  # noqa: E402

OUT = Path(__file__).resolve().parent / "out"
RIG_8CAM = Path(__file__).resolve().parents[1].parent / "shared/reference/rigs/naplab_ntnu_kia_niro_8cam_rig.json"
LAT0, LON0, HEADING_DEG = 63.4305, 10.3951, 30.0
WIDTH, HEIGHT, F_PX, CX, CY = 1920, 1080, 1000.0, 959.5, 539.5
HEIGHT_M, PITCH_DOWN_DEG, ROLL_DEG = 1.5, 7.0, 0.5
T_US = 500_000  # one frame time on a standing vehicle's two-fix track
BANDS_M = [(5, 10), (10, 20), (20, 40), (40, 60)]
PIXEL_AGREEMENT_PX = 1e-6


def _cameratransform():
    try:
        import cameratransform
    except ModuleNotFoundError as err:
        if err.name != "cameratransform":
            print(f"benchmarks.peer: cameratransform is installed but cannot import {err.name!r}, which it needs "
                  "(requirements-bench.lock installs it without dependencies: requirements.lock must have them)",
                  file=sys.stderr)
        else:
            print("benchmarks.peer: cameratransform is not installed; it is the benchmark-only `bench` extra, "
                  "pinned in requirements-bench.lock: run `make .venv/.installed` (or `.venv/bin/pip install "
                  "--no-deps --require-hashes -r requirements-bench.lock`)", file=sys.stderr)
        raise SystemExit(2) from None
    return cameratransform


def ct_camera(ct):
    cam = ct.Camera(
        ct.RectilinearProjection(focallength_px=F_PX, image=(WIDTH, HEIGHT), center=(CX, CY)),
        ct.SpatialOrientation(elevation_m=HEIGHT_M, tilt_deg=90.0 - PITCH_DOWN_DEG, roll_deg=-ROLL_DEG,
                              heading_deg=HEADING_DEG),
    )
    cam.setGPSpos(LAT0, LON0)
    return cam


def geoloc_scene(g):
    """(pinhole rig, NAPLab rig, track) built by the geoloc namespace `g` (this checkout's or a base's)."""
    model = g.cameras.PinholeCamera(WIDTH, HEIGHT, CX, CY, F_PX, F_PX)
    cam = g.rig.RigCamera.from_rpy("pinhole", model, [ROLL_DEG, PITCH_DOWN_DEG, 0.0], [0.0, 0.0, HEIGHT_M])
    rig = g.rig.Rig({"pinhole": cam}, {}, "benchmarks.peer", {})
    track = g.track.Track.from_arrays(np.array([0, 2 * T_US]), np.full(2, LAT0), np.full(2, LON0),
                                      heading_deg=np.full(2, HEADING_DEG))
    return rig, g.rig.load_rig(RIG_8CAM), track


def ground_points(n: int, seed: int):
    """n ground points: (x forward, y left) in the rig frame, their east/north from the antenna, and the truth
    lat/lon by pyproj.Geod.fwd (the geodesic from the antenna at that azimuth and distance)."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(5.0, 60.0, n)
    b = rng.uniform(-40.0, 40.0, n)  # clockwise from the axis
    br = np.radians(b)
    az = HEADING_DEG + b
    lon, lat, _ = Geod(ellps="WGS84").fwd(np.full(n, LON0), np.full(n, LAT0), az, r)
    return {"x": r * np.cos(br), "y": -r * np.sin(br), "east": r * np.sin(np.radians(az)),
            "north": r * np.cos(np.radians(az)), "r": r, "lat": lat, "lon": lon}


def _pixels(g, cam, pts):
    p = np.column_stack([pts["x"], pts["y"], np.zeros(len(pts["x"]))])
    return g.ground.rig_to_pixel(cam, p)


def check_same_pixels(g, rig, ctcam, pts) -> float:
    uv_g, st_g = _pixels(g, rig.camera("pinhole"), pts)
    uv_c = ctcam.imageFromSpace(np.column_stack([pts["east"], pts["north"], np.zeros(len(pts["r"]))]))
    if not (st_g == 0).all():
        raise SystemExit(f"benchmarks.peer: {int((st_g != 0).sum())} ground points fall outside the pinhole image")
    diff = float(np.max(np.abs(uv_g - uv_c)))
    if not diff <= PIXEL_AGREEMENT_PX:
        raise SystemExit(f"benchmarks.peer: geoloc and cameratransform project the same ground points to pixels "
                         f"up to {diff:.3g} px apart: the two cameras differ (conventions?), nothing timed")
    return diff


def _errors_m(lat, lon, pts) -> np.ndarray:
    return Geod(ellps="WGS84").inv(lon, lat, pts["lon"], pts["lat"])[2]


def accuracy(g, rig, rig8, track, ctcam, pts) -> tuple[list[str], dict]:
    uv, _ = _pixels(g, rig.camera("pinhole"), pts)
    n = len(uv)
    t = np.full(n, T_US)
    loc = g.locate.locate_arrays(rig, track, "pinhole", t, uv)
    gps = ctcam.gpsFromImage(uv)
    space = ctcam.spaceFromImage(uv)
    ct_ground_m = float(np.max(np.hypot(space[:, 0] - pts["east"], space[:, 1] - pts["north"])))
    uv3, seen3 = _c3_pixels(g, rig8, pts)
    loc3 = g.locate.locate_arrays(rig8, track, "C3_tricam120", t, uv3)
    ok3 = seen3 & (loc3.status == 0)
    errs = {"geoloc, pinhole": (_errors_m(loc.lat, loc.lon, pts), loc.status == 0),
            "cameratransform, pinhole": (_errors_m(gps[:, 0], gps[:, 1], pts), np.isfinite(gps[:, 0])),
            "geoloc, f-theta C3 (its own pixels of the points)": (_errors_m(loc3.lat, loc3.lon, pts), ok3)}
    head = "| what | n | " + " | ".join(f"{a}-{b} m: median / max" for a, b in BANDS_M) + " |"
    lines = [head, "| --- " * (2 + len(BANDS_M)) + "|"]
    for name, (e, ok) in errs.items():
        cells = []
        for a, b in BANDS_M:
            sel = ok & (pts["r"] >= a) & (pts["r"] < b)
            cells.append(f"{_fmt_m(np.median(e[sel]))} / {_fmt_m(e[sel].max())}" if sel.any() else "-")
        lines.append(f"| {name} | {int(ok.sum()):,} | " + " | ".join(cells) + " |")
    all_ct = errs["cameratransform, pinhole"][0]
    rel = all_ct / pts["r"]
    notes = {"ct_ground_m": ct_ground_m, "ct_rel_pct": (100 * rel.min(), 100 * rel.max()),
             "geoloc_max_m": float(np.max(errs["geoloc, pinhole"][0])), "c3_ok": (int(ok3.sum()), n)}
    return lines, notes


def _fmt_m(x: float) -> str:
    if x < 1e-6:
        return f"{x * 1e9:.1f} nm"
    if x < 1e-3:
        return f"{x * 1e6:.1f} um"
    return f"{x:.3f} m"


def _c3_pixels(g, rig8, pts):
    """The ground points' pixels in NAPLab C3_tricam120 (the rig origin is not the antenna there), and which
    of them it sees off its car mask."""
    lever = rig8.gnss_lever_arm_rig_m
    n = len(pts["x"])
    p3 = np.column_stack([pts["x"] + lever[0], pts["y"] + lever[1], np.zeros(n)])
    uv3, st3 = g.ground.rig_to_pixel(rig8.camera("C3_tricam120"), p3)
    return np.nan_to_num(uv3, nan=-1e9), st3 == 0


def timed_cases(gs, ctcam, n: int, seed: int):
    """{name: callable} for one size, every geoloc version with its own rig and track."""
    pts = ground_points(n, seed)
    g0 = gs[0][1]
    uv, _ = _pixels(g0, g0.scene[0].camera("pinhole"), pts)
    uv3, seen3 = _c3_pixels(g0, g0.scene[1], pts)
    t = np.full(n, T_US)
    cases = {"cameratransform gpsFromImage (pinhole)": lambda: ctcam.gpsFromImage(uv)}
    for label, g in gs:
        rig, rig8, track = g.scene
        sfx = "" if label is None else f" [{label}]"
        loc = g.locate.locate_arrays
        cases[f"geoloc locate_arrays, pinhole, with uncertainty{sfx}"] = (
            lambda loc=loc, rig=rig, track=track: loc(rig, track, "pinhole", t, uv))
        if label is None:
            cases[f"geoloc locate_arrays, pinhole, position only{sfx}"] = (
                lambda loc=loc, rig=rig, track=track: loc(rig, track, "pinhole", t, uv, uncertainty=False))
        cases[f"geoloc locate_arrays, f-theta C3, with uncertainty{sfx}"] = (
            lambda loc=loc, rig8=rig8, track=track: loc(rig8, track, "C3_tricam120", t, uv3))
    geod = Geod(ellps="WGS84")
    lon, lat = np.full(n, LON0), np.full(n, LAT0)
    az = HEADING_DEG + np.degrees(np.arctan2(-pts["y"], pts["x"]))
    cases["pyproj.Geod.fwd alone (reference)"] = lambda: geod.fwd(lon, lat, az, pts["r"])
    ok3 = g0.locate.locate_arrays(g0.scene[1], g0.scene[2], "C3_tricam120", t, uv3).status == 0
    return cases, float((ok3 & seen3).mean())


def round_robin(cases: dict, runs: int) -> dict:
    """Median wall and CPU seconds of each case over `runs` rounds, the cases taking turns in every round."""
    for fn in cases.values():
        fn()  # warm-up: caches (Jacobian tables, pyproj objects) and page faults
    wall = {k: [] for k in cases}
    cpu = {k: [] for k in cases}
    for _ in range(runs):
        for k, fn in cases.items():
            w0, c0 = time.perf_counter(), time.process_time()
            fn()
            cpu[k].append(time.process_time() - c0)
            wall[k].append(time.perf_counter() - w0)
    return {k: (float(np.median(wall[k])), float(np.median(cpu[k])), float(min(wall[k])), float(max(wall[k])))
            for k in cases}


def _blas() -> str:
    try:
        info = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        name = f"{info.get('name', '?')} {info.get('version', '')}".strip()
    except Exception:  # older numpy: no dict mode
        name = "?"
    threads = ", ".join(f"{v}={os.environ.get(v)}" for v in _BLAS_VARS)
    return f"numpy {np.__version__} with {name}; {threads}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--accuracy-n", type=int, default=20_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--base", help="another geoloc checkout to time alongside (e.g. a git worktree of a commit)")
    args = ap.parse_args(argv)
    ct = _cameratransform()
    ctcam = ct_camera(ct)
    load0 = os.getloadavg()
    gs = [(None, this_geoloc())]
    if args.base:
        b = load_geoloc(args.base)
        gs.append((b.label, b))
    for _, g in gs:
        g.scene = geoloc_scene(g)
    g0 = gs[0][1]
    rig, rig8, track = g0.scene
    pts = ground_points(args.accuracy_n, args.seed)
    diff = check_same_pixels(g0, rig, ctcam, pts)
    acc_lines, notes = accuracy(g0, rig, rig8, track, ctcam, pts)
    lines = ["# geoloc and cameratransform on the same pixels (benchmarks/peer.py)", "",
             f"cameratransform {ct.__version__}; {_blas()}; load average at start "
             f"{load0[0]:.1f} / {load0[1]:.1f} / {load0[2]:.1f} (1 / 5 / 15 min)", "",
             f"Same camera check: {args.accuracy_n:,} ground points 5-60 m ahead projected by both to pixels "
             f"{diff:.1e} px apart at most.", "",
             "## Accuracy against pyproj.Geod (WGS84 geodesic) truth", ""] + acc_lines + [
             "",
             f"cameratransform's ground point (spaceFromImage) is exact (max {_fmt_m(notes['ct_ground_m'])} off "
             f"in its local plane); its GPS step is a sphere: {notes['ct_rel_pct'][0]:.3f}-"
             f"{notes['ct_rel_pct'][1]:.3f} % of the distance. geoloc max {_fmt_m(notes['geoloc_max_m'])}. "
             f"C3: {notes['c3_ok'][0]:,} of {notes['c3_ok'][1]:,} points in its image and off the car mask.", ""]
    for n in args.sizes:
        cases, ok3 = timed_cases(gs, ctcam, n, args.seed + 1)
        res = round_robin(cases, args.runs)
        ct_w, ct_c = res["cameratransform gpsFromImage (pinhole)"][:2]
        geod_w, geod_c = res["pyproj.Geod.fwd alone (reference)"][:2]
        lines += [f"## Throughput, {n:,} points (median of {args.runs} round-robin runs)", "",
                  "| what | wall s | CPU s | M points/s (wall) | x cameratransform, wall / CPU | "
                  "x Geod.fwd, wall / CPU |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for k, (w, c, _lo, _hi) in res.items():
            lines.append(f"| {k} | {w:.4f} | {c:.4f} | {n / w / 1e6:.2f} | {ct_w / w:.2f} / {ct_c / c:.2f} | "
                         f"{geod_w / w:.2f} / {geod_c / c:.2f} |")
        lines += ["", f"The C3 rows take the same ground points through C3's own pixels ({ok3:.1%} of them in its "
                  "image, off its car mask; C3 sits 1.86 m ahead of the antenna, 1.33 m high).", ""]
    load1 = os.getloadavg()
    lines.append(f"Load average at the end {load1[0]:.1f} / {load1[1]:.1f} / {load1[2]:.1f}.")
    text = "\n".join(lines)
    OUT.mkdir(exist_ok=True)
    (OUT / "peer.md").write_text(text + "\n", encoding="utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
