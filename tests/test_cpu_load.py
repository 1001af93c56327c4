"""tests/cpu_load.py (make load-test): runs a command under load, says how each run went, always stops the load."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

from waiting import wait_until

SCRIPT = Path(__file__).with_name("cpu_load.py")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie child of nobody's is gone for our purpose
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def test_exit_status_says_whether_every_run_passed():
    ok = subprocess.run([sys.executable, SCRIPT, "--runs", "2", "--python-loops", "--", sys.executable, "-c", "0"],
                        capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0 and ok.stdout.count("exit 0") == 2 and "load stopped" in ok.stdout
    bad = subprocess.run([sys.executable, SCRIPT, "--runs", "1", "--python-loops", "--", sys.executable, "-c",
                          "raise SystemExit(3)"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 1 and "exit 3  FAILED" in bad.stdout


def test_sigterm_stops_the_run_and_the_load():
    proc = subprocess.Popen([sys.executable, SCRIPT, "--runs", "1", "--python-loops", "--", sys.executable, "-c",
                             "import time; time.sleep(600)"], stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        pids = [int(p) for p in re.findall(r"\d+", line.split("pids", 1)[1])]
        assert len(pids) == 2 and all(_alive(p) for p in pids), line
        wait_until(lambda: "run 1/1" in proc.stdout.readline(), "the run to start")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) != 0
        wait_until(lambda: not any(_alive(p) for p in pids), "the busy loops to stop", timeout_s=30)
    finally:
        if proc.poll() is None:
            proc.kill()
