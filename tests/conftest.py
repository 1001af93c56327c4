"""Shared fixtures. Helpers and paths live in `synth.py` (importable by name from any test).

Tests that read the reference data in ../shared (`synth.SHARED`, or $GEOLOC_SHARED) carry the marker `shared`, set
by hand (`pytest.mark.shared`) or here for every test that uses the `rig8`, `recording`, `demo_recording` or `sim_rec`
fixtures,
lives in a module holding a path inside ../shared, or builds recordings with `annotator.testing.make_recording`.
Without ../shared they FAIL in set-up saying so: a skipped test would pass vacuously, and CI always has it.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from synth import RIG_8CAM, SHARED, new_workflow

SHARED_FIXTURES = {"rig8", "recording", "demo_recording", "sim_rec"}


def pytest_configure(config):
    config.addinivalue_line("markers", "shared: reads the reference data in ../shared (fails without it)")


def _reads_shared(item) -> bool:
    if SHARED_FIXTURES & set(getattr(item, "fixturenames", ())):
        return True
    mod = getattr(item, "module", None)
    if mod is None:
        return False
    for v in vars(mod).values():
        if isinstance(v, Path) and (v == SHARED or SHARED in v.parents):
            return True
        if getattr(v, "__module__", None) == "annotator.testing" and getattr(v, "__name__", "") == "make_recording":
            return True
    return False


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("shared") is None and _reads_shared(item):
            item.add_marker(pytest.mark.shared)


def pytest_runtest_setup(item):
    if item.get_closest_marker("shared") is not None and not SHARED.is_dir():
        pytest.fail(f"../shared not found at {SHARED}: the tests read the reference data there "
                    "(clone the repository beside shared/, or point $GEOLOC_SHARED at it)", pytrace=False)


@pytest.fixture(scope="session")
def rig8():
    from geoloc.rig import load_rig

    return load_rig(RIG_8CAM)


@pytest.fixture(scope="module")
def sim_rec(tmp_path_factory):
    """A 40-frame simulated recording (`annotator.testing.make_recording`: signs S1.., CPOS truth), one per module."""
    from annotator.testing import make_recording
    from geoloc.recording import open_recording

    r = open_recording(make_recording(tmp_path_factory.mktemp("sim") / "rec", n_frames=40))
    yield r
    r.close()


@pytest.fixture
def sim_flow(sim_rec, tmp_path):
    """A new SQLite session's workflow on `sim_rec`, default settings, in the test's own folder."""
    f = new_workflow(sim_rec, tmp_path)
    yield f
    f.close()


# -- the PostgreSQL store: one throwaway cluster for the run (tests/pgcluster.py), a fresh database per test ----


@pytest.fixture(scope="session")
def pg_cluster():
    from pgcluster import Cluster

    c = Cluster()
    try:
        yield c
    finally:
        c.close()


@pytest.fixture
def pg_url(pg_cluster):
    """The URL of a fresh, empty session in the test cluster (a schema of its own in a shared database)."""
    return pg_cluster.new_session_url()


@pytest.fixture(params=["sqlite", "postgresql"])
def store_location(request, tmp_path):
    """Where a session store goes, once per store: a session.sqlite path, then a PostgreSQL database URL."""
    if request.param == "sqlite":
        return tmp_path / "session.sqlite"
    return request.getfixturevalue("pg_url")
