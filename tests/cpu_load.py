"""Run a command N times while two busy processes load both cores (CI shares 2 cores: the suite must stay green).

    python tests/cpu_load.py --runs 3 -- .venv/bin/python -m pytest -q

The load is `stress-ng --cpu N` when /usr/bin/stress-ng exists, else N Python busy loops (multiprocessing). It is
stopped however this script ends (normal exit, a failed run, Ctrl+C, an exception). Each run's wall time and exit
code are printed; the exit status is non-zero if any run failed.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import shutil
import signal
import subprocess
import sys
import time

STRESS_NG = "/usr/bin/stress-ng"


def _busy(parent_pid: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops us; Ctrl+C must not leave a traceback here
    x = 0
    while True:
        for _ in range(2_000_000):
            x = (x * 1103515245 + 12345) & 0xFFFFFFFF
        if os.getppid() != parent_pid:  # the parent is gone (killed outright): do not load the machine forever
            return


def _stop_on_signals() -> None:
    """SIGTERM / SIGHUP end the script like Ctrl+C does, so the `with Load(...)` block stops the load."""
    def handler(signum, frame):
        raise SystemExit(128 + signum)

    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, handler)


class Load:
    """`n` busy processes for the duration of a `with` block."""

    def __init__(self, n: int, use_stress_ng: bool = True):
        self.n = n
        self.use_stress_ng = use_stress_ng and shutil.which(STRESS_NG) is not None
        self._procs: list = []
        self._stress: subprocess.Popen | None = None

    def __enter__(self) -> Load:
        if self.use_stress_ng:
            self._stress = subprocess.Popen([STRESS_NG, "--cpu", str(self.n), "--quiet"], start_new_session=True)
            what = f"stress-ng --cpu {self.n} (pid {self._stress.pid})"
        else:
            ctx = mp.get_context("spawn")
            self._procs = [ctx.Process(target=_busy, args=(os.getpid(),), daemon=True, name=f"cpu-load-{k}")
                           for k in range(self.n)]
            for p in self._procs:
                p.start()
            what = f"{self.n} Python busy loops (pids {', '.join(str(p.pid) for p in self._procs)})"
        print(f"cpu_load: started {what}", flush=True)
        return self

    def alive(self) -> int:
        if self._stress is not None:
            return self.n if self._stress.poll() is None else 0
        return sum(p.is_alive() for p in self._procs)

    def __exit__(self, *exc) -> None:
        if self._stress is not None:
            try:
                os.killpg(self._stress.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self._stress.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(self._stress.pid, signal.SIGKILL)
                self._stress.wait(10)
        for p in self._procs:
            p.terminate()
        for p in self._procs:
            p.join(10)
            if p.is_alive():
                p.kill()
                p.join(10)
        print("cpu_load: load stopped", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="how many times to run the command (default 3)")
    ap.add_argument("--procs", type=int, default=2, help="busy processes, one per core (default 2)")
    ap.add_argument("--python-loops", action="store_true", help="use Python busy loops even if stress-ng exists")
    ap.add_argument("cmd", nargs=argparse.REMAINDER, help="-- then the command to run")
    args = ap.parse_args(argv)
    cmd = args.cmd[1:] if args.cmd[:1] == ["--"] else args.cmd
    if not cmd:
        ap.error("give the command after --")
    results: list[tuple[int, float, int]] = []
    _stop_on_signals()
    with Load(args.procs, use_stress_ng=not args.python_loops) as load:
        for k in range(1, args.runs + 1):
            print(f"cpu_load: run {k}/{args.runs} under load ({load.alive()} busy): {' '.join(cmd)}", flush=True)
            t0 = time.monotonic()
            proc = subprocess.Popen(cmd)
            try:
                rc = proc.wait()
            except BaseException:  # stopped ourselves: stop the run too, then the load
                proc.terminate()
                try:
                    proc.wait(20)
                except subprocess.TimeoutExpired:
                    proc.kill()
                raise
            wall = time.monotonic() - t0
            results.append((k, wall, rc))
            print(f"cpu_load: run {k}/{args.runs}: {wall:.1f} s, exit code {rc}", flush=True)
    for k, wall, rc in results:
        print(f"cpu_load: run {k}: {wall:.1f} s wall, exit {rc}{'' if rc == 0 else '  FAILED'}")
    return 0 if all(rc == 0 for _, _, rc in results) else 1


if __name__ == "__main__":
    sys.exit(main())
