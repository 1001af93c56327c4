"""Monte Carlo of one drive's self-calibrated latency: is its stated sigma the size of its spread, per noise source?

    python -m benchmarks.calibrate_mc [--scenario terrain] [--drive 1004] [--runs 20]
                                      [--sources all,clicks,gnss,heading]

The drive's calibration errors are held (those of `benchmarks.calibrate`'s coverage drive `--drive`: drawn from the
stated assumption for drives >= COVERAGE_SEED0, the issue's errors below it); the simulator's noise is drawn anew
in each of `--runs` runs (simulator seeds 0, 1, ...), and each run is calibrated without control points, exactly
as `benchmarks.calibrate` does. Per source of noise, the others switched off:
- `all`: 1 px clicks, the simulator's GNSS (RTK 2 cm) and heading (0.1 deg) noise;
- `clicks`: 1 px clicks, exact GNSS and heading;
- `gnss`: exact clicks and heading, the GNSS noise;
- `heading`: exact clicks and GNSS, the heading noise.
The fit always assumes 1 px clicks and the stated GNSS and heading noise (the track's own sigma_m, 1 cm where
the simulator's GNSS is exact), so its stated sigma is about the same in every case: compare each source's
spread with it and with the `clicks` case's spread. Reports the fitted latency's mean and standard deviation over
the runs against the mean stated sigma. A run takes 1-3 s on demo and 5-30 s on terrain.

`--scale-gnss A1,A2,...` instead draws one GNSS error (simulator seed 0, exact clicks, no heading noise) at each
amplitude A (m, 1-sigma per horizontal axis) and gives the fitted latency's change against A = 0, beside the
change the smallest amplitude predicts if the response were linear (its change times A / A1): where the two part,
the latency's minimum has moved to another basin.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks import calibrate as bench
from geoloc import simulate as sim
from geoloc.calibrate import calibrate
from geoloc.rig import load_rig

log = logging.getLogger("benchmarks.calibrate_mc")
SOURCES = {"all": (1.0, {}), "clicks": (1.0, {"gnss_sigma_m": 0.0, "heading_sigma_deg": 0.0}),
           "gnss": (0.0, {"heading_sigma_deg": 0.0}), "heading": (0.0, {"gnss_sigma_m": 0.0})}


def run_source(scenario: str, drive: int, runs: int, source: str, work: Path) -> dict:
    """The fitted latencies (ms) and stated sigmas over `runs` simulator seeds, for one source of noise."""
    rng = np.random.default_rng([drive, bench.SCENARIOS.index(scenario)])
    knobs, session_latency = (bench.draw_stated if drive >= bench.COVERAGE_SEED0 else bench.draw_errors)(rng)
    click_px, off = SOURCES[source]
    knobs = replace(knobs, **off)
    lat, sig = [], []
    for seed in range(runs):
        s = sim.simulate(scenario, work / f"{source}{seed}", seed=seed, knobs=knobs, render=False)
        rig = load_rig(s.out_dir / "rig.json")
        clicks = sim.add_click_noise(bench.pick_clicks(s.clicks_truth), click_px, seed=seed)
        cal = calibrate(rig, s.track, clicks, None, latency_ms=session_latency,
                        noise=replace(bench.PRIOR, pixel_px=1.0), loo=False).calibration
        lat.append(cal.latency_ms)
        sig.append(cal.latency_sigma_ms)
    return {"source": source, "mean_ms": float(np.mean(lat)), "sd_ms": float(np.std(lat, ddof=1)),
            "stated_ms": float(np.mean(sig)), "runs": runs}


def scale_gnss(scenario: str, drive: int, amplitudes, work: Path) -> list[tuple[float, float]]:
    """(amplitude m, fitted latency minus the fit at amplitude 0, ms) for one GNSS error drawn at seed 0."""
    rng = np.random.default_rng([drive, bench.SCENARIOS.index(scenario)])
    knobs, session_latency = (bench.draw_stated if drive >= bench.COVERAGE_SEED0 else bench.draw_errors)(rng)
    noise = replace(bench.PRIOR, pixel_px=1.0, gnss_m=bench.sim.Knobs().gnss_sigma_m)  # the same model in each

    def fit(a):
        s = sim.simulate(scenario, work / f"scale{a}", seed=0, knobs=replace(knobs, gnss_sigma_m=a,
                                                                           heading_sigma_deg=0.0), render=False)
        return calibrate(load_rig(s.out_dir / "rig.json"), s.track, bench.pick_clicks(s.clicks_truth), None,
                         latency_ms=session_latency, noise=noise, loo=False).calibration.latency_ms

    zero = fit(0.0)
    return [(a, fit(a) - zero) for a in amplitudes]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="terrain", choices=bench.SCENARIOS)
    ap.add_argument("--drive", type=int, default=bench.COVERAGE_SEED0 + 4,
                    help="the benchmark drive whose errors are held (default: coverage drive 1004)")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--sources", default=",".join(SOURCES))
    ap.add_argument("--scale-gnss", default=None, metavar="A1,A2,...",
                    help="amplitudes (m) of one drawn GNSS error, smallest first: the latency's response to each")
    args = ap.parse_args(argv)
    sources = [x for x in args.sources.split(",") if x]
    if not sources or any(x not in SOURCES for x in sources) or args.runs < 2:
        ap.error(f"--sources: a comma-separated subset of {','.join(SOURCES)}; --runs: at least 2")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    t0 = time.perf_counter()
    if args.scale_gnss:
        amps = sorted(float(a) for a in args.scale_gnss.split(",") if a)
        with tempfile.TemporaryDirectory(prefix="bench_calibrate_mc_") as tmp:
            got = scale_gnss(args.scenario, args.drive, amps, Path(tmp))
        for a, dl in got:
            log.info("%s drive %d, GNSS error x %.4f m: latency %+.2f ms (linear from the smallest: %+.2f ms)",
                     args.scenario, args.drive, a, dl, got[0][1] * a / got[0][0])
        log.info("Total %.0f s", time.perf_counter() - t0)
        return 0
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_calibrate_mc_") as tmp:
        for src in sources:
            rows.append(run_source(args.scenario, args.drive, args.runs, src, Path(tmp)))
            r = rows[-1]
            log.info("%s drive %d, %s: latency %.1f ms mean, spread %.1f ms over %d runs, stated sigma %.1f ms",
                     args.scenario, args.drive, src, r["mean_ms"], r["sd_ms"], r["runs"], r["stated_ms"])
    log.info("Total %.0f s", time.perf_counter() - t0)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
