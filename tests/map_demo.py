"""Made-up live-map layers (`demo_layers`) for the map server's tests, the browser map tests and `benchmarks.map`.

Display data only, with no rig, camera or recording behind it, so it is not a drive simulation (that is
`geoloc.simulate`, which writes whole recordings): a winding track, signs beside it with estimates, CPOS truth,
NVDB points and match lines, built with the app's own layer builders (`annotator.map_page`). It lives with the
tests, beside `nvdb_server.py`, and the benchmark imports it from here as it does that one.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import pandas as pd

from annotator import map_page
from geoloc import geodesy
from geoloc.vocab import REVIEW_STATUSES


def demo_layers(n_objects: int = 12, duration_s: float = 120.0, rate_hz: float = 10.0, seed: int = 0,
                lat0: float = 63.4184, lon0: float = 10.4028, frame_s: float | None = None,
                sign_code_of: Iterable[str] | None = None) -> dict:
    """Made-up layers for the map's tests and benchmark: a winding drive of `duration_s` at `rate_hz`, `n_objects`
    signs beside it with estimates, truth, NVDB points (every fifth without egengeometri) and match lines, the
    vehicle at `frame_s` (default: 30 % of the way)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    speed = 11.0
    heading = np.radians(35.0 + 40.0 * np.sin(t / 45.0) + 25.0 * np.sin(t / 13.0))
    e = np.concatenate([[0.0], np.cumsum(speed / rate_hz * np.sin(heading[:-1]))])
    n = np.concatenate([[0.0], np.cumsum(speed / rate_hz * np.cos(heading[:-1]))])
    lat, lon = geodesy.latlon_from_enu(lat0, lon0, e, n)
    # signs 4-7 m beside the road at evenly spaced places
    idx = np.linspace(20, t.size - 20, n_objects).astype(int)
    side = np.where(rng.random(n_objects) < 0.5, -1.0, 1.0) * rng.uniform(4.0, 7.0, n_objects)
    te = e[idx] + side * np.cos(heading[idx])
    tn = n[idx] - side * np.sin(heading[idx])
    sig = rng.uniform(0.08, 0.45, n_objects)
    ee = te + rng.normal(0, 1, n_objects) * sig * 0.7
    en = tn + rng.normal(0, 1, n_objects) * sig * 0.7
    ve = te + rng.normal(0, 1.2, n_objects)
    vn = tn + rng.normal(0, 1.2, n_objects)
    tla, tlo = geodesy.latlon_from_enu(lat0, lon0, te, tn)
    ela, elo = geodesy.latlon_from_enu(lat0, lon0, ee, en)
    vla, vlo = geodesy.latlon_from_enu(lat0, lon0, ve, vn)
    codes = list(sign_code_of) if sign_code_of is not None else [
        ["362.50", "202", "516", "302", "372", "106.1"][k % 6] for k in range(n_objects)]
    statuses = np.array(REVIEW_STATUSES)[rng.integers(0, 4, n_objects)]
    ids = np.arange(1, n_objects + 1)
    err = geodesy.geodesic_distance_m(tla, tlo, ela, elo)
    fused = pd.DataFrame({"object_id": ids, "kind": "sign", "sign_code": codes[:n_objects], "lat": ela, "lon": elo,
                          "sigma_m": sig, "n_obs": rng.integers(1, 9, n_objects), "review_status": statuses,
                          "error_m": err, "note": ""})
    ve_u, vn_u = geodesy.utm33_from_latlon(vla, vlo)
    me_u, mn_u = geodesy.utm33_from_latlon(ela, elo)
    off = geodesy.geodesic_distance_m(vla, vlo, ela, elo)
    matched = np.arange(n_objects) % 7 != 3  # some estimates have no NVDB record
    matches = pd.DataFrame({"outcome": np.where(matched, "matched", "missing_in_nvdb"), "object_id": ids,
                            "nvdb_id": 80_000_000 + ids, "nvdb_e": ve_u, "nvdb_n": vn_u, "measured_e": me_u,
                            "measured_n": mn_u, "offset_m": off, "bearing_deg": 0.0, "exceeds": off > 1.0,
                            "sign_code": codes[:n_objects]})
    points = pd.DataFrame({"nvdb_id": 80_000_000 + ids[matched], "type_id": 95,
                           "egengeometri": (ids[matched] % 5 != 0), "lat": vla[matched], "lon": vlo[matched],
                           "sign_codes": [[c] for c, k in zip(codes, matched, strict=False) if k]})
    truth = pd.DataFrame({"object_id": ids, "kind": "sign", "lat": tla, "lon": tlo})
    k = int(t.size * 0.3) if frame_s is None else int(np.clip(frame_s * rate_hz, 0, t.size - 1))
    return {
        "track": map_page.track_layer(lat, lon),
        "vehicle": map_page.vehicle_layer(lat[k], lon[k], np.degrees(heading[k]), hfov_deg=120.0, camera="C3_tricam120",
                                 t_us=int(t[k] * 1e6)),
        "estimates": map_page.estimates_layer(fused, matches),
        "truth": map_page.truth_layer(truth),
        "nvdb": map_page.nvdb_layer(points),
        "matches": map_page.matches_layer(matches[matched]),
    }
