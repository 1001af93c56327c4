"""Fetching and parsing NVDB sign objects from the local fake server (127.0.0.1), under the 40 requests/s limit.

    python -m benchmarks.nvdb [--objects 10000] [--page-size 40]

10,000 objects (2,500 sign points of type 95 with three plates each of type 96) are served by
`tests/nvdb_server.py` and fetched with `geoloc.nvdb.NvdbClient` at 40 objects per page: 250 full pages plus one
end page per type. Targets: the fetch under 10 s (so the client adds no delay of its own beyond the
rate limiter: 250 pages at 40/s need about 6 s), parsing under 1 s. Also prints the most requests the server saw
in any 1 s window (must be <= 40) and the time of a complete `fetch_to_cache` into a temporary folder.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import pandas as pd

from geoloc import nvdb
from tests.nvdb_server import max_in_window, serve


def make_objects(n_objects: int, seed: int = 7) -> list[dict]:
    n_poles = max(1, n_objects // 4)
    rng = np.random.default_rng(seed)
    codes = np.array(["362.50;808.105;202", "302;502;516", "372;550;206", "366;108;142"])
    poles = pd.DataFrame(
        {
            "e_utm33": 270000 + rng.uniform(0, 5000, n_poles),
            "n_utm33": 7040000 + rng.uniform(0, 5000, n_poles),
            "h": rng.uniform(5, 50, n_poles),
            "skiltnummer": codes[rng.integers(0, len(codes), n_poles)],
            "egengeometri": rng.random(n_poles) < 0.7,
        }
    )
    return nvdb.build_v4_objects(poles)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", type=int, default=10_000)
    ap.add_argument("--page-size", type=int, default=40)
    args = ap.parse_args(argv)

    objs = make_objects(args.objects)
    bbox = (269000.0, 7039000.0, 276000.0, 7046000.0)
    with serve(objects=objs) as url:
        client = nvdb.NvdbClient(url)
        t0 = time.perf_counter()
        fetched = []
        pages = 0
        for t in (95, 96):
            got = client.fetch_pages(t, kartutsnitt=bbox, antall=args.page_size)
            pages += sum(1 for p in got if p.objects)
            fetched += [o for p in got for o in p.objects]
        t_fetch = time.perf_counter() - t0
        n_req = url.state.count()
        peak = max_in_window(url.state.times(), 1.0)

        t0 = time.perf_counter()
        df = nvdb.parse_objects(fetched)
        t_parse = time.perf_counter() - t0

        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            info = nvdb.fetch_to_cache(nvdb.NvdbClient(url), d, bbox=bbox, antall=args.page_size)
            t_cache = time.perf_counter() - t0

    assert len(df) == len(objs) == len(info["signs"]), (len(df), len(objs))
    print(
        f"objects: {len(df)} ({int((df['type_id'] == 95).sum())} points, {int((df['type_id'] == 96).sum())} "
        f"plates) in {pages} pages of {args.page_size}, {n_req} requests"
    )
    print(
        f"fetch:   {t_fetch:6.2f} s  (target < 10 s; {n_req / t_fetch:5.1f} requests/s; "
        f"peak {peak} requests in any 1 s window, limit 40)"
    )
    print(f"parse:   {t_parse:6.3f} s  (target < 1 s; {len(df) / t_parse:,.0f} objects/s)")
    print(f"fetch_to_cache (fetch + parse + write pages, signs.csv, query.json): {t_cache:6.2f} s")
    ok = t_fetch < 10 and t_parse < 1 and peak <= 40
    print("targets met" if ok else "TARGETS MISSED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
