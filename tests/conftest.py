"""Shared fixtures. Helpers and paths live in `synth.py` (importable by name from any test)."""

from __future__ import annotations

import pytest
from synth import RIG_8CAM


@pytest.fixture(scope="session")
def rig8():
    from geoloc.rig import load_rig

    return load_rig(RIG_8CAM)
