"""Tests that read ../shared fail, never skip, when it is missing: a pytest run in a subprocess with $GEOLOC_SHARED
pointed at a folder that does not exist."""

from __future__ import annotations

import os
import re
import subprocess
import sys

from synth import ROOT


def test_tests_reading_shared_fail_with_a_clear_message_without_it(tmp_path):
    missing = tmp_path / "no-shared-here"
    env = {**os.environ, "GEOLOC_SHARED": str(missing)}
    # test_geodesy: some tests read GeographicLib's set in ../shared (marked by hand), the others need nothing;
    # test_rig: every test reads the rig (marked from the module's paths and the rig8 fixture)
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rfs",
                        "tests/test_geodesy.py", "tests/test_rig.py"], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=600)
    out = r.stdout + r.stderr
    assert r.returncode == 1, out
    assert f"../shared not found at {missing}: the tests read the reference data there" in out
    summary = out.strip().splitlines()[-1]
    n_errors = int(re.search(r"(\d+) errors?", summary).group(1))  # failed in set-up
    n_passed = int(re.search(r"(\d+) passed", summary).group(1))  # the tests that need nothing from ../shared
    assert "skipped" not in summary and "failed" not in summary and n_errors >= 3 and n_passed >= 3, summary
    assert all("../shared not found" in line for line in out.splitlines() if line.startswith("ERROR")), out
