"""Throughput of `geoloc.locate` in both modes against pyproj.Geod.fwd and a plain numpy haversine, same run.

    python -m benchmarks.locate [--n 1000000] [--repeat 7]

End to end means from pixels and frame times to lat/lon: camera model, extrinsics, pose interpolation, lever arm,
ground intersection, uncertainty propagation and the WGS84 step (precise), or nearest fix, Eq. 1 heading, slant
distance and the inverse haversine (paper). The clicks are random pixels in the lower half of NAPLab C3_tricam120
on a 60 s, 5 Hz synthetic drive. Targets (issue 2): precise / Geod.fwd >= 1.0; paper >= 3 M clicks/s.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from pyproj import Geod

from geoloc.locate import locate_arrays
from geoloc.rig import load_rig
from geoloc.track import Track

RIG = Path(__file__).resolve().parents[1].parent / "shared/reference/rigs/naplab_ntnu_kia_niro_8cam_rig.json"


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def make_inputs(n: int, seed: int = 1):
    rng = np.random.default_rng(seed)
    t_fix = np.arange(0, 60_000_001, 200_000, dtype=np.int64)  # 5 Hz, 60 s
    s = t_fix / 1e6
    north = 12.0 * s + 0.05 * s**2
    east = 3.0 * np.sin(s / 10)
    lat0, lon0 = 63.4305, 10.3951
    lat = lat0 + north / 6386672.0
    lon = lon0 + east / (6395284.0 * np.cos(np.radians(lat0)))
    heading = np.degrees(np.arctan2(np.gradient(east), np.gradient(north))) % 360
    track = Track.from_arrays(t_fix, lat, lon, heading_deg=heading)
    t_us = rng.integers(t_fix[0] + 1, t_fix[-1] - 1, n)
    uv = np.column_stack([rng.uniform(0, 1919, n), rng.uniform(700, 1000, n)])
    return track, t_us, uv


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args(argv)
    rig = load_rig(RIG)
    track, t_us, uv = make_inputs(args.n)
    n = args.n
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

    res = {
        "precise (end to end)": best_of(lambda: locate_arrays(rig, track, "C3_tricam120", t_us, uv), args.repeat),
        "paper (end to end)": best_of(
            lambda: locate_arrays(rig, track, "C3_tricam120", t_us, uv, mode="paper"), args.repeat),
        "pyproj.Geod.fwd alone": best_of(lambda: geod.fwd(lon, lat, az, dist), args.repeat),
        "numpy haversine alone": best_of(haversine, args.repeat),
    }
    ok = locate_arrays(rig, track, "C3_tricam120", t_us[:10000], uv[:10000]).status == 0
    print(f"N = {n:,} clicks (C3_tricam120, {ok.mean():.0%} of them on the ground and off the car mask)")
    print(f"{'what':<24} {'seconds':>8} {'M clicks/s':>11}")
    for k, v in res.items():
        print(f"{k:<24} {v:8.3f} {n / v / 1e6:11.2f}")
    geod_t = res["pyproj.Geod.fwd alone"]
    print(f"ratio precise / Geod.fwd     = {geod_t / res['precise (end to end)']:.2f}  (target >= 1.0)")
    print(f"ratio paper / Geod.fwd       = {geod_t / res['paper (end to end)']:.2f}")
    print(f"ratio paper / numpy haversine = {res['numpy haversine alone'] / res['paper (end to end)']:.2f}")
    print(f"paper throughput = {n / res['paper (end to end)'] / 1e6:.2f} M clicks/s  (target >= 3)")


if __name__ == "__main__":
    main()
