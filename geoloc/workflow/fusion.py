"""Recomputing and fusing: stored pixels located again (`locate_observations`, keyed by `estimates_key`), one
fused row per object (`fuse_objects`, ground plane or 3D) and the committed session's estimates for a reader
that has no workflow (`session_estimates`)."""


from __future__ import annotations

import hashlib
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pandas as pd

from geoloc import status as st
from geoloc.locate import locate_arrays
from geoloc.session import (
    ESTIMATE_FIELDS,
    Session,
    open_session,
)
from geoloc.workflow.records import (
    ESTIMATE_REPORT_COLUMNS,
    FUSED_COLUMNS,
)


def estimates_key(rig_path, track_path, mode: str, latency_ms: float) -> str:
    """What observation estimates depend on besides their pixels: the calibration, the track and the settings."""
    h = hashlib.sha256()
    for p in (rig_path, track_path):
        try:
            h.update(Path(p).read_bytes())
        except OSError:
            h.update(b"-")
    h.update(f"{mode}|{float(latency_ms):.6f}|v1".encode())
    return h.hexdigest()[:32]


def locate_observations(rig, track, df: pd.DataFrame, mode: str, latency_ms: float) -> dict:
    """`ESTIMATE_FIELDS` arrays for stored clicks (columns camera, t_us, u, v), through `geoloc.locate`."""
    n = len(df)
    out = {k: np.full(n, np.nan) for k in ESTIMATE_FIELDS[1:]}
    status = np.full(n, "unknown_camera", dtype=object)
    cams = df["camera"].astype(str).to_numpy()
    known = np.isin(cams, list(rig.cameras))
    if known.any():
        loc = locate_arrays(rig, track, cams[known], df["t_us"].to_numpy(np.int64)[known],
                            df[["u", "v"]].to_numpy(float)[known], mode, latency_ms)
        status[known] = st.names(loc.status)
        for k in out:
            out[k][known] = getattr(loc, k)
    out["status"] = status
    return out


def fuse_objects(session: Session, object_ids: Iterable[int] | None = None, rig=None, track=None,
                 method: str = "ground", latency_ms: float = 0.0, calibration=None, mode: str = "precise",
                 relocate: bool = False) -> pd.DataFrame:
    """One fused row per object of its live `ok` observations (objects without any get no row): the ground-plane
    fusion (`geoloc.locate.fuse`), and with `rig`, `track` and `method` "auto" or "3d" the 3D point where the clicks
    allow it (`geoloc.triangulate.fuse_3d`, adding `height_m, height_above_road_m, method, parallax_deg`).

    With `calibration` (a `geoloc.calibration.Calibration`; needs `rig` and `track`) the fusion's uncertainty counts
    that calibration's as an error shared by every click of the drive (`fuse_3d`), for `method` "ground" too;
    `rig` is then the corrected rig (`calibration.apply`) and `latency_ms` its latency. `relocate`: locate the
    stored pixels again with `rig`, `mode` and `latency_ms` first (the stored estimates were made with another
    calibration: a read-only reader such as a campaign cannot recompute the store)."""
    from geoloc.locate import fuse

    obs = session.observations_frame(object_ids)
    if relocate and rig is not None and len(obs):
        loc = locate_observations(rig, track, obs, mode, latency_ms)
        for k, v in loc.items():
            obs[k] = v
    obs = obs[obs["status"] == "ok"].reset_index(drop=True)
    if obs.empty:
        return pd.DataFrame(columns=FUSED_COLUMNS)
    if rig is None or (method == "ground" and calibration is None):
        return fuse(obs)
    from geoloc.triangulate import fuse_3d

    noise = calibration.noise() if calibration is not None and calibration.kind != "prior" else None
    kw = {} if noise is None else {"noise": noise}
    return fuse_3d(rig, track, obs, method, latency_ms=latency_ms, calibration=calibration, **kw)


def session_estimates(session, rig=None, track=None, method: str = "ground", latency_ms: float = 0.0,
                      calibration=None, mode: str = "precise", relocate: bool = False) -> pd.DataFrame:
    """One fused row per live object, for reports: `ESTIMATE_REPORT_COLUMNS` (plus note, review_reason,
    reviewed_at, fuse_status, method, height_m, height_above_road_m, parallax_deg, and nvdb_link: the NVDB id the
    object was linked to in the worklist, '' when none). `session` is a Session, a
    session folder or a session.sqlite path (opened read-only). Objects without a usable observation keep NaN
    positions and n_obs 0. `rig`, `track`, `method`, `latency_ms`, `calibration`, `mode`, `relocate`: as
    `fuse_objects` (3D where it can be; the calibration's uncertainty; pixels located again). With a calibration
    the rows carry `calibration` (its one-line label) and `sigma_calibration_m` (its part of `sigma_m`)."""
    own = not isinstance(session, Session)
    s = open_session(session, readonly=True) if own else session
    try:
        objs = s.live_objects()
        fused = fuse_objects(s, None, rig, track, method, latency_ms, calibration, mode, relocate
                             ).set_index("object_id") if objs else pd.DataFrame()
        rows = []
        for o in sorted(objs, key=lambda o: o.id):
            f = fused.loc[o.id] if o.id in fused.index else None

            def g(k, f=f):
                return float(f[k]) if f is not None and pd.notna(f[k]) else float("nan")

            rows.append({
                "object_id": o.id, "kind": o.kind, "sign_code": o.sign_code, "e_utm33": g("e_utm33"),
                "n_utm33": g("n_utm33"), "lat": g("lat"), "lon": g("lon"), "sigma_m": g("sigma_m"),
                "n_obs": int(f["n_obs"]) if f is not None else 0, "review_status": o.review_status,
                "analyst": o.created_by, "reviewed_by": o.reviewed_by, "note": o.note,
                "review_reason": o.review_reason, "reviewed_at": o.reviewed_at,
                "fuse_status": str(f["status"]) if f is not None else "no_observations",
                "method": str(f["method"]) if f is not None and "method" in f.index else "ground",
                "height_m": g("height_m") if f is not None and "height_m" in f.index else float("nan"),
                "height_above_road_m": g("height_above_road_m") if f is not None and "height_above_road_m" in f.index
                else float("nan"),
                "parallax_deg": g("parallax_deg") if f is not None and "parallax_deg" in f.index else float("nan"),
                "nvdb_link": o.nvdb_id,
            })
        cols = ESTIMATE_REPORT_COLUMNS + ["note", "review_reason", "reviewed_at", "fuse_status", "method",
                                          "height_m", "height_above_road_m", "parallax_deg", "nvdb_link"]
        out = pd.DataFrame(rows, columns=cols)
        if calibration is not None:
            sc = fused["sigma_calibration_m"] if "sigma_calibration_m" in fused.columns else pd.Series(dtype=float)
            out["sigma_calibration_m"] = [float(sc.get(o, np.nan)) for o in out["object_id"]]
            out["calibration"] = calibration.label()
        return out
    finally:
        if own:
            s.close()
