"""Campaigns over sessions kept in PostgreSQL (a team's drives live there as well as in folders): each drive's
session is a schema of the shared database, named by its URL on the command line like a session folder."""

from __future__ import annotations

import numpy as np
import pandas as pd

from geoloc import geodesy
from geoloc.cli import main
from geoloc.session import Session

E0, N0 = 270560.0, 7041700.0
SIGNS = {"A": (0.0, 0.0, "516"), "B": (8.0, 0.0, "516"), "C": (30.0, 1.0, "362.50")}


def pg_drive(url: str, offset, analyst: str) -> str:
    s = Session(url)
    try:
        for e, n, code in SIGNS.values():
            lat, lon = geodesy.latlon_from_utm33(np.array([E0 + e + offset[0]]), np.array([N0 + n + offset[1]]))
            est = {"status": "ok", "lat": float(lat[0]), "lon": float(lon[0]), "distance_m": 12.0, "range_m": 12.0,
                   "cov_ee": 0.05**2 / 2, "cov_en": 0.0, "cov_nn": 0.05**2 / 2}
            s.add_observation(analyst, None, "C3_tricam120", 10, 1_000_000, 900.0, 700.0, est,
                              {"kind": "sign", "sign_code": code})
    finally:
        s.close()
    return url


def test_campaign_merge_of_postgresql_sessions(pg_cluster, tmp_path, capsys):
    urls = [pg_drive(pg_cluster.new_session_url(), off, f"a{k}")
            for k, off in enumerate([(0.1, 0.0), (-0.1, 0.05), (0.0, -0.05)])]
    out = tmp_path / "campaign"
    assert main(["campaign", "merge", *urls, "--out", str(out)]) == 0
    signs = pd.read_csv(out / "signs.csv")
    assert len(signs) == 3 and (signs["n_drives"] == 3).all()
    a = signs.iloc[int(np.argmin(np.hypot(signs["e_utm33"] - E0, signs["n_utm33"] - N0)))]
    assert np.hypot(a["e_utm33"] - E0, a["n_utm33"] - N0) < 0.1
    members = pd.read_csv(out / "members.csv")
    assert len(members) == 9


def test_campaign_json_never_holds_a_database_password():
    from geoloc.session.url import redact

    assert "s3cret" not in redact("postgresql://kari:s3cret@db.example/geoloc?options=-csearch_path%3Dd1")
