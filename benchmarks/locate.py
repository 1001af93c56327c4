"""Throughput of `geoloc.locate` in both modes against pyproj.Geod.fwd and a plain numpy haversine, same run.

    python -m benchmarks.locate [--n 1000000] [--runs 7] [--base DIR]

End to end means from pixels and frame times to lat/lon: camera model, extrinsics, pose interpolation, lever arm,
ground intersection, uncertainty propagation and the WGS84 step (precise), or nearest fix, Eq. 1 heading, slant
distance and the inverse haversine (paper). The clicks are random pixels in the lower half of NAPLab C3_tricam120
(f-theta) at random times of a 60 s, 5 Hz synthetic drive (so every click has its own pose). Each figure is the
median of `--runs` round-robin runs (the cases take turns, so load that comes and goes hits them alike).
`--base DIR` also times the geoloc of another checkout (e.g. a git worktree of an older commit) in the same runs.
Targets: precise / Geod.fwd >= 1.5; paper >= 3 M clicks/s or >= 2x Geod.fwd.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
from pyproj import Geod

from benchmarks.baseline import load_geoloc, this_geoloc

RIG = Path(__file__).resolve().parents[1].parent / "shared/reference/rigs/naplab_ntnu_kia_niro_8cam_rig.json"


def round_robin(cases: dict, runs: int) -> dict:
    """Median wall seconds of each case over `runs` rounds in which every case runs once, in turn."""
    for fn in cases.values():
        fn()  # warm-up (tables, pyproj objects, page faults)
    times = {k: [] for k in cases}
    for _ in range(runs):
        for k, fn in cases.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in times.items()}


def make_inputs(n: int, seed: int = 1, g=None):
    """(track, t_us, uv); `g` is the geoloc namespace that builds the track (this checkout's by default)."""
    rng = np.random.default_rng(seed)
    t_fix = np.arange(0, 60_000_001, 200_000, dtype=np.int64)  # 5 Hz, 60 s
    s = t_fix / 1e6
    north = 12.0 * s + 0.05 * s**2
    east = 3.0 * np.sin(s / 10)
    lat0, lon0 = 63.4305, 10.3951
    lat = lat0 + north / 6386672.0
    lon = lon0 + east / (6395284.0 * np.cos(np.radians(lat0)))
    heading = np.degrees(np.arctan2(np.gradient(east), np.gradient(north))) % 360
    track_cls = (g or this_geoloc()).track.Track
    track = track_cls.from_arrays(t_fix, lat, lon, heading_deg=heading)
    t_us = rng.integers(t_fix[0] + 1, t_fix[-1] - 1, n)
    uv = np.column_stack([rng.uniform(0, 1919, n), rng.uniform(700, 1000, n)])
    return track, t_us, uv


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--base", help="another geoloc checkout to time alongside (e.g. a git worktree of a commit)")
    args = ap.parse_args(argv)
    n = args.n
    versions = [("", this_geoloc())] + ([(None, load_geoloc(args.base))] if args.base else [])
    cases = {}
    for label, g in versions:
        sfx = "" if label == "" else f" [{g.label}]"
        rig = g.rig.load_rig(RIG)
        track, t_us, uv = make_inputs(n, g=g)
        loc = g.locate.locate_arrays
        cases[f"precise (end to end){sfx}"] = lambda loc=loc, rig=rig, tr=track, t=t_us, uv=uv: loc(
            rig, tr, "C3_tricam120", t, uv)
        if label == "":
            cases["precise, position only"] = lambda loc=loc, rig=rig, tr=track, t=t_us, uv=uv: loc(
                rig, tr, "C3_tricam120", t, uv, uncertainty=False)
        cases[f"paper (end to end){sfx}"] = lambda loc=loc, rig=rig, tr=track, t=t_us, uv=uv: loc(
            rig, tr, "C3_tricam120", t, uv, mode="paper")
        if label == "":
            ok = loc(rig, track, "C3_tricam120", t_us[:10000], uv[:10000]).status == 0
    lat = np.full(n, 63.43)
    lon = np.full(n, 10.39)
    az = np.random.default_rng(2).uniform(0, 360, n)
    dist = np.random.default_rng(3).uniform(3, 30, n)
    geod = Geod(ellps="WGS84")

    def haversine():
        r = 6371008.8
        p1, l1, th, d = np.radians(lat), np.radians(lon), np.radians(az), dist / r
        p2 = np.arcsin(np.sin(p1) * np.cos(d) + np.cos(p1) * np.sin(d) * np.cos(th))
        return p2, l1 + np.arctan2(np.sin(th) * np.sin(d) * np.cos(p1), np.cos(d) - np.sin(p1) * np.sin(p2))

    cases["pyproj.Geod.fwd alone"] = lambda: geod.fwd(lon, lat, az, dist)
    cases["numpy haversine alone"] = haversine
    load0 = os.getloadavg()[0]
    res = round_robin(cases, args.runs)
    geod_t = res["pyproj.Geod.fwd alone"]
    print(f"N = {n:,} clicks (C3_tricam120, {ok.mean():.0%} of them on the ground and off the car mask); median of "
          f"{args.runs} round-robin runs; load average {load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the end")
    print(f"{'what':<36} {'seconds':>8} {'M clicks/s':>11} {'x Geod.fwd':>11}")
    for k, v in res.items():
        print(f"{k:<36} {v:8.3f} {n / v / 1e6:11.2f} {geod_t / v:11.2f}")
    print(f"ratio precise / Geod.fwd     = {geod_t / res['precise (end to end)']:.2f}  (target >= 1.5)")
    print(f"ratio paper / numpy haversine = {res['numpy haversine alone'] / res['paper (end to end)']:.2f}")
    print(f"paper throughput = {n / res['paper (end to end)'] / 1e6:.2f} M clicks/s, "
          f"{geod_t / res['paper (end to end)']:.2f}x Geod.fwd  (target >= 3 M/s or >= 2x)")


if __name__ == "__main__":
    main()
