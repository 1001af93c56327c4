"""The session store on SQLite and on PostgreSQL (for a team): commits per second and commit latency with 1, 4 and 16
concurrent analysts, how fast a change reaches another process (NOTIFY), and opening a 100,000-observation session.

    python -m benchmarks.store [--db postgresql://...] [--seconds 5] [--observations 100000]

- A click is `Session.add_observation` (the audit row with it, one transaction, committed when it returns: what
  the app waits for before it says "saved"); its latency is measured around that call.
- SQLite: one annotator process (the only writer a session.sqlite has), the analysts are threads in it (browser
  tabs). PostgreSQL: every analyst is an annotator process of its own with its own connection (the worst case for
  the store: each process also follows every other one's commits through LISTEN/NOTIFY); and, with 16, the
  analysts in 4 annotator processes of 4 each.
- "flat out": every analyst clicks again as soon as the last click returned (throughput); "paced": every analyst
  clicks every 0.25 s (each at its own phase), four times faster than anyone clicks the base of a sign (latency
  at a busy, real load).
- NOTIFY: from one process's commit returning to another process's mirror having it (its listener's callback).
- opening: `Session(...)` on a store with 100,000 observations (5,000 objects, 105,000 audit rows), mirror
  loaded; SQLite's figure is the reference in the same run (the machine is shared and noisy: compare ratios).

Without --db a throwaway cluster is started (tests/pgcluster.py: Debian's server binaries; fsync and
synchronous_commit on, as a real server). Target: p95 commit under 20 ms with 16 analysts on PostgreSQL.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
EST = {"status": "ok", "lat": 63.43, "lon": 10.39, "distance_m": 10.0, "range_m": 10.5, "cov_ee": 0.005,
       "cov_en": 0.0, "cov_nn": 0.005}
PACE_S = 0.25
ANALYSTS = (1, 4, 16)


def pct(a, q) -> float:
    a = np.asarray(a, float)
    return float(np.percentile(a, q)) if a.size else float("nan")


def _clicks(s, analyst: str, start_at: float, seconds: float, pace_s: float) -> list[float]:
    """Click for `seconds` from wall time `start_at`: a new sign every 20 clicks; latencies in seconds."""
    lat: list[float] = []
    oid = None
    while time.time() < start_at:
        time.sleep(0.001)
    end = start_at + seconds
    nxt = time.perf_counter()
    if pace_s:  # analysts do not click in step: each starts at its own phase of the pace
        time.sleep((int(analyst[1:]) * 0.618034) % 1.0 * pace_s)
        nxt = time.perf_counter()
    i = 0
    while time.time() < end:
        t0 = time.perf_counter()
        ch = s.add_observation(analyst, oid, "C3", i, 1000 + i, 10.0 + i % 100, 20.0, EST,
                               {"kind": "sign", "sign_code": "302"})
        lat.append(time.perf_counter() - t0)
        oid = None if i % 20 == 19 else ch.object_id
        i += 1
        if pace_s:
            nxt += pace_s
            time.sleep(max(0.0, nxt - time.perf_counter()))
    return lat


def _pg_worker(url: str, analysts: list[str], seconds: float, pace_s: float, ready, go, out) -> None:
    """An annotator process of its own (one store, one connection) with `analysts` clicking in it (threads, as
    browser tabs): open the store, say ready, click from the start time."""
    from geoloc.session import Session

    s = Session(url)
    try:
        ready.put(analysts)
        start_at = go.get(timeout=300)
        results: list[list[float]] = []
        threads = [threading.Thread(target=lambda a=a: results.append(_clicks(s, a, start_at, seconds, pace_s)))
                   for a in analysts]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        out.put([x for r in results for x in r])
    finally:
        s.close()


def run_pg(url: str, n: int, seconds: float, pace_s: float, processes: int | None = None) -> tuple[list[float], float]:
    """`n` analysts in `processes` annotator processes (default: one each)."""
    processes = processes or n
    ctx = mp.get_context("spawn")
    ready, go, out = ctx.Queue(), ctx.Queue(), ctx.Queue()
    groups = [[f"a{i}" for i in range(n) if i % processes == k] for k in range(processes)]
    procs = [ctx.Process(target=_pg_worker, args=(url, g, seconds, pace_s, ready, go, out)) for g in groups]
    for p in procs:
        p.start()
    for _ in procs:
        ready.get(timeout=300)
    start_at = time.time() + 0.5
    for _ in procs:
        go.put(start_at)
    lat: list[float] = []
    for _ in procs:
        lat += out.get(timeout=seconds + 300)
    for p in procs:
        p.join(timeout=30)
    return lat, seconds


def run_sqlite(path: Path, n: int, seconds: float, pace_s: float) -> tuple[list[float], float]:
    from geoloc.session import Session

    s = Session(path)
    start_at = time.time() + 0.3
    results: list[list[float]] = []
    threads = [threading.Thread(target=lambda i=i: results.append(_clicks(s, f"a{i}", start_at, seconds, pace_s)))
               for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    s.close()
    return [x for r in results for x in r], seconds


# -------------------------------------------------------------------------------------------- NOTIFY latency


def _notify_peer(url: str, n: int, ready, out) -> None:
    from geoloc.session import Session

    s = Session(url)
    got = {}
    done = threading.Event()

    def heard(ids):
        t = time.time()
        for i in ids:
            got.setdefault(i, t)
        if len(got) >= n:
            done.set()

    s.external_listeners.append(heard)
    ready.put("ready")
    done.wait(60 + n)
    out.put(got)
    s.close()


def bench_notify(url: str, n: int = 50) -> list[float]:
    from geoloc.session import Session

    ctx = mp.get_context("spawn")
    ready, out = ctx.Queue(), ctx.Queue()
    p = ctx.Process(target=_notify_peer, args=(url, n, ready, out))
    p.start()
    ready.get(timeout=120)
    s = Session(url)
    sent = {}
    for _ in range(n):
        ch = s.create_object("notifier")
        sent[ch.object_id] = time.time()
        time.sleep(0.05)
    got = out.get(timeout=120)
    p.join(timeout=30)
    s.close()
    return [got[i] - t for i, t in sent.items() if i in got] + [float("inf")] * sum(i not in got for i in sent)


# ------------------------------------------------------------------------------------- a 100,000-observation open


def _rows(n_obs: int, per_object: int = 20):
    n_obj = n_obs // per_object
    at = "2026-01-01T00:00:00.000+00:00"
    objects = [(i + 1, "sign", "302", "", at, "bench") for i in range(n_obj)]
    obs = [(i + 1, i // per_object + 1, "C3", i, 1000 + i, 10.0 + i % 100, 20.0, "bench", at, "ok", 63.43, 10.39,
            10.0, 10.5, 0.005, 0.0, 0.005) for i in range(n_obs)]
    audit = [(i + 1, at, "bench", "object.create", "object", i + 1, None, '{"kind": "sign"}') for i in range(n_obj)]
    audit += [(n_obj + i + 1, at, "bench", "observation.create", "observation", i + 1, None, '{"u": 1.0}')
              for i in range(n_obs)]
    return objects, obs, audit


OBS_COLS = ("id, object_id, camera, frame, t_us, u, v, analyst, created, status, lat, lon, distance_m, range_m, "
            "cov_ee, cov_en, cov_nn")
AUDIT_COLS = "action_id, at, analyst, what, entity, entity_id, old, new"


def bench_open(sqlite_path: Path, url: str, n_obs: int) -> dict:
    import sqlite3

    import psycopg

    from geoloc.session import Session

    objects, obs, audit = _rows(n_obs)
    Session(sqlite_path).close()
    c = sqlite3.connect(sqlite_path)
    with c:
        c.executemany("INSERT INTO objects (id, kind, sign_code, note, created, created_by) VALUES (?,?,?,?,?,?)",
                      objects)
        c.executemany(f"INSERT INTO observations ({OBS_COLS}) VALUES ({', '.join('?' * 17)})", obs)
        c.executemany(f"INSERT INTO audit ({AUDIT_COLS}) VALUES (?,?,?,?,?,?,?,?)", audit)
    c.close()
    Session(url).close()
    with psycopg.connect(url) as c:
        with c.cursor() as cur:
            with cur.copy("COPY objects (id, kind, sign_code, note, created, created_by) FROM STDIN") as cp:
                for r in objects:
                    cp.write_row(r)
            with cur.copy(f"COPY observations ({OBS_COLS}) FROM STDIN") as cp:
                for r in obs:
                    cp.write_row(r)
            with cur.copy(f"COPY audit ({AUDIT_COLS}) FROM STDIN") as cp:
                for r in audit:
                    cp.write_row(r)
            cur.execute("SELECT setval('action_ids', %s)", (len(audit),))
    out = {}
    for name, where in (("sqlite", sqlite_path), ("postgresql", url)):
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            s = Session(where)
            times.append(time.perf_counter() - t0)
            assert len(s.observations) == n_obs
            s.close()
        out[name] = min(times)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.store", description=__doc__.splitlines()[0])
    ap.add_argument("--db", help="a PostgreSQL database to use (its current schema gets fresh session tables); "
                                 "default: a throwaway cluster")
    ap.add_argument("--seconds", type=float, default=5.0, help="clicking time per run (default 5)")
    ap.add_argument("--observations", type=int, default=100_000)
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT / "tests"))
    from pgcluster import Cluster

    cluster = None if a.db else Cluster()
    tmp = Path(tempfile.mkdtemp(prefix="bench-store-"))

    def fresh_pg() -> str:
        if a.db:
            import psycopg

            with psycopg.connect(a.db, autocommit=True) as c:
                c.execute("DROP TABLE IF EXISTS audit, comments, observations, objects, nvdb_marks, meta, "
                          "geoloc_schema CASCADE")
                c.execute("DROP SEQUENCE IF EXISTS action_ids")
                c.execute("DROP FUNCTION IF EXISTS geoloc_refuse, geoloc_observation_pixels_fixed, "
                          "geoloc_observation_source_fixed CASCADE")
            return a.db
        return cluster.new_session_url()

    rows = []
    try:
        for pace in (0.0, PACE_S):
            for n in ANALYSTS:
                for store in ("sqlite", "postgresql", "postgresql, 4 processes"):
                    if store == "sqlite":
                        p = tmp / f"s-{n}-{pace}.sqlite"
                        lat, secs = run_sqlite(p, n, a.seconds, pace)
                    elif store == "postgresql":
                        lat, secs = run_pg(fresh_pg(), n, a.seconds, pace)
                    elif n > 4:
                        lat, secs = run_pg(fresh_pg(), n, a.seconds, pace, processes=4)
                    else:
                        continue
                    rows.append((("flat out" if not pace else f"paced {PACE_S:g} s"), n, store, len(lat) / secs,
                                 pct(lat, 50), pct(lat, 95), max(lat) if lat else float("nan")))
                    print(f"  {rows[-1][0]:>12} {n:>2} analysts {store:>24}: {rows[-1][3]:7.0f} clicks/s, "
                          f"p50 {rows[-1][4] * 1e3:6.1f} ms, p95 {rows[-1][5] * 1e3:6.1f} ms", flush=True)
        notify = bench_notify(fresh_pg())
        opened = bench_open(tmp / "big.sqlite", fresh_pg(), a.observations)
    finally:
        if cluster is not None:
            cluster.close()
        shutil.rmtree(tmp, ignore_errors=True)
    print()
    print("| load | analysts | store | clicks committed / s | p50 | p95 | max |")
    print("| --- | ---: | --- | ---: | ---: | ---: | ---: |")
    for load, n, store, cps, p50, p95, mx in rows:
        print(f"| {load} | {n} | {store} | {cps:.0f} | {p50 * 1e3:.1f} ms | {p95 * 1e3:.1f} ms | {mx * 1e3:.0f} ms |")
    print()
    pg16 = [r for r in rows if r[1] == 16 and r[2].startswith("postgresql")]
    for load, _n, _s, _c, _p50, p95, _mx in pg16:
        print(f"target p95 < 20 ms with 16 analysts on {_s} ({load}): {p95 * 1e3:.1f} ms "
              f"{'MET' if p95 < 0.020 else 'NOT MET'}")
    print(f"a change reaching another process (NOTIFY -> its mirror): p50 {pct(notify, 50) * 1e3:.1f} ms, "
          f"p95 {pct(notify, 95) * 1e3:.1f} ms, max {max(notify) * 1e3:.1f} ms "
          f"({'within 1 s' if max(notify) < 1.0 else 'NOT within 1 s'})")
    print(f"open a session of {a.observations} observations: SQLite {opened['sqlite']:.2f} s, PostgreSQL "
          f"{opened['postgresql']:.2f} s ({opened['postgresql'] / opened['sqlite']:.2f}x SQLite)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
