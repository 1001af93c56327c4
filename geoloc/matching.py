"""Fused sign estimates against NVDB sign points: a one-to-one assignment and what it says.

`sign_points(nvdb_signs)` reduces the parsed NVDB table (`geoloc.nvdb.parse_objects`) to sign points: every
type 95 Skiltpunkt with the codes of its plates (type 96, linked by relation 220004); plates whose point is
not in the table are grouped by their parent id, or by identical coordinates when they have none, into a
point that carries their set of codes (type_id 96: the plates themselves are what would be corrected).

`match_estimates(estimates, nvdb_points)` assigns estimates to sign points one-to-one within `radius_m`
(Hungarian, `scipy.optimize.linear_sum_assignment`, per connected group of candidates): first as many pairs as
possible, then the least total cost, where cost = distance + `code_penalty_m` when both sides know their sign
codes and none agree. Codes agree when equal or when one is the other's main number ("362" ~ "362.50").
An estimate with an `nvdb_link` (the NVDB id the analyst linked it to in the worklist, `geoloc.worklist`) is paired
with that sign point before anything else, whatever the distance; `linked` is True on such rows.
Outcomes, one row each:
* `matched`: `offset_m` (geodesic, metres) and `bearing_deg` (clockwise from true north, from the NVDB
  position to the measured one); `exceeds` = offset > `limit_m` = max(`threshold_m`, 3 sigma).
* `missing_in_nvdb`: an estimate with no sign point within the radius.
* `not_seen`: an unmatched sign point that was inside a camera's view during the drive (`seen_mask`, computed
  by the caller with `geoloc.project.seen_by_cameras`); without a `seen_mask` every unmatched point is
  `not_seen` with `view_checked` False.
* `out_of_view`: an unmatched sign point no camera saw; not reported as missing from the drive.
* `no_position`: an estimate without a finite position (e.g. fused from no observations).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from geoloc import geodesy
from geoloc.errors import InputError
from geoloc.vocab import (
    MATCH_RADIUS_M,
    MATCH_THRESHOLD_M,
    TYPE_SKILTPLATE,
    TYPE_SKILTPUNKT,
    codes_agree,
    normalize_codes,
)

OUTCOMES = ("matched", "missing_in_nvdb", "not_seen", "out_of_view", "no_position")
POINT_COLUMNS = [
    "nvdb_id",
    "type_id",
    "versjon",
    "sist_modifisert",
    "egengeometri",
    "e_utm33",
    "n_utm33",
    "h",
    "sign_codes",
    "plate_ids",
    "members",
]


def offset_and_bearing(e_from, n_from, e_to, n_to) -> tuple[np.ndarray, np.ndarray]:
    """Geodesic distance (m) and azimuth (degrees clockwise from true north, 0..360) between UTM33 points."""
    e_from, n_from, e_to, n_to = (np.atleast_1d(np.asarray(v, float)) for v in (e_from, n_from, e_to, n_to))
    if e_from.size == 0:
        return np.zeros(0), np.zeros(0)
    la1, lo1 = geodesy.latlon_from_utm33(e_from, n_from)
    la2, lo2 = geodesy.latlon_from_utm33(e_to, n_to)
    az, _, dist = geodesy.geodesic_inverse(la1, lo1, la2, lo2)
    az = np.mod(np.asarray(az, float), 360.0)
    dist = np.asarray(dist, float)
    az = np.where(dist > 0, az, np.nan)
    return dist, az


def sign_points(nvdb_signs: pd.DataFrame) -> pd.DataFrame:
    """NVDB rows (points and plates) -> one row per sign point; `members` lists the input row positions."""
    need = ["nvdb_id", "type_id", "e_utm33", "n_utm33"]
    missing = [c for c in need if c not in nvdb_signs.columns]
    if missing:
        raise InputError(f"NVDB table lacks column(s) {', '.join(missing)}", "NVDB signs")
    df = nvdb_signs.reset_index(drop=True)
    n = len(df)

    def col(name, default):
        return df[name].tolist() if name in df.columns else [default] * n

    ids = df["nvdb_id"].astype(np.int64).to_numpy()
    types = df["type_id"].astype(np.int64).to_numpy()
    e = df["e_utm33"].to_numpy(float)
    nn = df["n_utm33"].to_numpy(float)
    h = df["h"].to_numpy(float) if "h" in df.columns else np.full(n, np.nan)
    ver = col("versjon", pd.NA)
    mod = col("sist_modifisert", "")
    egen = col("egengeometri", pd.NA)
    code = col("skiltnummer", "")
    parent = col("parent_id", pd.NA)
    point_rows = {int(ids[k]): k for k in range(n) if types[k] != TYPE_SKILTPLATE}

    plates_of, groups = _group_plates(types, parent, point_rows, e, nn)
    out = {c: [] for c in POINT_COLUMNS}

    def add(nvdb_id, type_id, versjon, sist, eg, ee, en, eh, plates, members):
        codes = sorted({c for k in plates for c in normalize_codes(code[k])})
        out["nvdb_id"].append(int(nvdb_id))
        out["type_id"].append(int(type_id))
        out["versjon"].append(versjon)
        out["sist_modifisert"].append(sist)
        out["egengeometri"].append(eg)
        out["e_utm33"].append(ee)
        out["n_utm33"].append(en)
        out["h"].append(eh)
        out["sign_codes"].append(";".join(codes))
        out["plate_ids"].append(";".join(str(int(ids[k])) for k in sorted(plates, key=lambda k: ids[k])))
        out["members"].append(members)

    for pid, k in point_rows.items():
        plates = plates_of.get(pid, [])
        own = normalize_codes(code[k]) if types[k] != TYPE_SKILTPUNKT else frozenset()
        add(
            pid,
            types[k],
            ver[k],
            mod[k],
            egen[k],
            e[k],
            nn[k],
            h[k],
            plates + ([k] if own else []),
            [k] + plates,
        )
    for key, rows in groups.items():
        rows = sorted(rows, key=lambda k: ids[k])
        nvdb_id = key[1] if key[0] == "parent" else ids[rows[0]]
        egs = [egen[k] for k in rows if egen[k] is not None and not pd.isna(egen[k])]
        eg = bool(all(egs)) if egs else pd.NA
        add(
            nvdb_id,
            TYPE_SKILTPLATE,
            pd.NA,
            mod[rows[0]],
            eg,
            float(np.mean(e[rows])),
            float(np.mean(nn[rows])),
            float(np.nanmean(h[rows])) if np.isfinite(h[rows]).any() else np.nan,
            rows,
            rows,
        )
    res = pd.DataFrame(out)
    res["versjon"] = pd.array([None if pd.isna(v) else int(v) for v in res["versjon"]], dtype="Int64")
    res["egengeometri"] = pd.array(
        [None if pd.isna(v) else bool(v) for v in res["egengeometri"]], dtype="boolean"
    )
    res["e_utm33"] = res["e_utm33"].astype(float)
    res["n_utm33"] = res["n_utm33"].astype(float)
    res["h"] = res["h"].astype(float)
    return res


def _group_plates(types: np.ndarray, parent: list, point_rows: dict[int, int], e_m: np.ndarray, n_m: np.ndarray
                  ) -> tuple[dict[int, list[int]], dict[tuple, list[int]]]:
    """Plate rows by their sign point: (point id -> its plate rows, every point included; the plates whose point
    is not in the table, grouped by parent id or else by position to the cm -> their rows)."""
    groups: dict[tuple, list[int]] = {}
    plates_of: dict[int, list[int]] = {}
    for k in range(len(types)):
        if types[k] != TYPE_SKILTPLATE:
            continue
        p = parent[k]
        if p is not None and not pd.isna(p) and int(p) in point_rows:
            plates_of.setdefault(int(p), []).append(k)
        elif p is not None and not pd.isna(p):
            groups.setdefault(("parent", int(p)), []).append(k)
        else:
            groups.setdefault(("xy", round(float(e_m[k]), 2), round(float(n_m[k]), 2)), []).append(k)
    for pid in point_rows:
        plates_of.setdefault(pid, [])
    return plates_of, groups


def _seen_per_point(points: pd.DataFrame, nvdb_signs: pd.DataFrame, seen_mask) -> np.ndarray | None:
    if seen_mask is None:
        return None
    if isinstance(seen_mask, pd.Series):
        if not seen_mask.index.equals(nvdb_signs.index):
            seen_mask = seen_mask.reindex(nvdb_signs.index)
        mask = seen_mask.fillna(False).to_numpy(dtype=bool)
    else:
        mask = np.asarray(seen_mask, dtype=bool).reshape(-1)
    if mask.size != len(nvdb_signs):
        raise InputError(f"seen_mask has {mask.size} values for {len(nvdb_signs)} NVDB rows", "seen_mask")
    return np.array([bool(mask[m].any()) for m in points["members"]], dtype=bool)


def match_estimates(
    estimates: pd.DataFrame,
    nvdb_points: pd.DataFrame,
    radius_m: float = MATCH_RADIUS_M,
    threshold_m: float = MATCH_THRESHOLD_M,
    seen_mask=None,
    code_penalty_m: float | None = None,
    extended_radius_m: float | None = 20.0,
) -> pd.DataFrame:
    """One row per matched pair, unmatched estimate and unmatched NVDB sign point (see the module docstring).

    `estimates`: `object_id, e_utm33, n_utm33`, optionally `sigma_m, n_obs, sign_code` and other columns,
    which are carried along (`lat, lon` as `measured_lat, measured_lon`, `status` as `fuse_status`).
    `nvdb_points`: the parsed NVDB table (points and/or plates) or the output of `sign_points`.
    `seen_mask`: booleans aligned with the rows of `nvdb_points` (a Series is aligned by index).
    `code_penalty_m` defaults to `radius_m`, so an agreeing code wins over any distance within the radius.
    `extended_radius_m`: a second pass pairs what is still unmatched when the sign codes agree and the distance is
    within this larger radius (`extended` True on such rows; None switches it off). NVDB positions off by 10-20 m
    exist, and without this they would show up as one missing and one unseen sign instead of one correction.
    """
    if radius_m <= 0:
        raise InputError(f"radius must be positive, not {radius_m}", "match radius")
    need = ["object_id", "e_utm33", "n_utm33"]
    missing = [c for c in need if c not in estimates.columns]
    if missing:
        raise InputError(f"estimates lack column(s) {', '.join(missing)}", "estimates")
    penalty = float(radius_m if code_penalty_m is None else code_penalty_m)
    pts = nvdb_points if "members" in nvdb_points.columns else sign_points(nvdb_points)
    seen = (
        _seen_per_point(pts, nvdb_points, seen_mask)
        if "members" not in nvdb_points.columns
        else (None if seen_mask is None else np.asarray(seen_mask, dtype=bool))
    )
    est = estimates.reset_index(drop=True)
    est_codes = (
        [normalize_codes(v) for v in est["sign_code"]]
        if "sign_code" in est.columns
        else ([frozenset()] * len(est))
    )
    pairing = _pair(est, est_codes, pts, radius_m, extended_radius_m, penalty)
    records, extra_out = _match_records(est, est_codes, pts, seen, threshold_m, pairing)
    return _match_frame(records, extra_out)


class _Pairing(NamedTuple):
    """Which NVDB point each estimate got (-1: none), whether their codes agreed, whether in the extended pass,
    and which points were used."""

    pair_of_est: np.ndarray
    agree_of_est: dict[int, bool | None]
    extended: np.ndarray
    used: np.ndarray


def _xy(df: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    return df["e_utm33"].to_numpy(float), df["n_utm33"].to_numpy(float)


def _pair(est: pd.DataFrame, est_codes: list, pts: pd.DataFrame, radius_m: float, extended_radius_m: float | None,
          penalty: float) -> _Pairing:
    """Pass 1: any codes, within the radius. Pass 2: what is left, with AGREEING codes, within the extended radius
    (a sign registered 10-20 m off is still the same sign when its code says so)."""
    me, mn = _xy(est)
    pe, pn = _xy(pts)
    pt_codes = [normalize_codes(v) for v in pts["sign_codes"]]
    ok_est = np.isfinite(me) & np.isfinite(mn)
    ok_pt = np.isfinite(pe) & np.isfinite(pn)
    pair_of_est = np.full(len(est), -1)
    agree_of_est: dict[int, bool | None] = {}
    extended = np.zeros(len(est), dtype=bool)
    used = np.zeros(len(pts), dtype=bool)
    for i, j in _linked_pairs(est, pts, ok_est):  # pass 0: what the analyst linked in the worklist
        pair_of_est[i], agree_of_est[i], used[j] = j, codes_agree(est_codes[i], pt_codes[j]), True
    passes = [(radius_m, False)]
    if extended_radius_m is not None and extended_radius_m > radius_m:
        passes.append((float(extended_radius_m), True))
    for k, (r_m, need_agree) in enumerate(passes):
        eidx = np.flatnonzero(ok_est & (pair_of_est < 0))
        pidx = np.flatnonzero(ok_pt & ~used)
        ei, pj, cost, agree = match_candidates(me, mn, pe, pn, eidx, pidx, r_m, est_codes, pt_codes, penalty,
                                               need_agree)
        for i, j, a in assign_matches(ei, pj, cost, agree, len(est), len(pts)):
            pair_of_est[i] = j
            agree_of_est[i] = a
            used[j] = True
            extended[i] = k > 0
    return _Pairing(pair_of_est, agree_of_est, extended, used)


def _linked_pairs(est: pd.DataFrame, pts: pd.DataFrame, ok_est: np.ndarray) -> list[tuple[int, int]]:
    """(estimate row, point row) of the estimates whose `nvdb_link` names a sign point (first link per point)."""
    if "nvdb_link" not in est.columns:
        return []
    row_of = {int(v): j for j, v in enumerate(pts["nvdb_id"].to_numpy())}
    out, taken = [], set()
    for i, link in enumerate(est["nvdb_link"].to_numpy(object)):
        key = "" if link is None or (isinstance(link, float) and not np.isfinite(link)) else str(link).strip()
        j = row_of.get(int(key)) if key.isdigit() else None
        if j is not None and ok_est[i] and j not in taken:
            out.append((i, j))
            taken.add(j)
    return out


def _match_records(est: pd.DataFrame, est_codes: list, pts: pd.DataFrame, seen, threshold_m: float,
                   pairing: _Pairing) -> tuple[list[dict], list[str]]:
    """The rows of the result as dicts (matched pairs, then unmatched estimates, then unmatched points), and the
    names of the estimates' extra columns carried along."""
    me, mn = _xy(est)
    pe, pn = _xy(pts)
    ok_est = np.isfinite(me) & np.isfinite(mn)
    pair_of_est, agree_of_est, extended, used_pt = pairing
    sigma = est["sigma_m"].to_numpy(float) if "sigma_m" in est.columns else np.full(len(est), np.nan)
    matched_e = np.flatnonzero(pair_of_est >= 0)
    matched_p = pair_of_est[matched_e]
    off, brg = offset_and_bearing(pe[matched_p], pn[matched_p], me[matched_e], mn[matched_e])
    limit = np.maximum(threshold_m, 3.0 * np.nan_to_num(sigma, nan=0.0))
    extra = [
        c
        for c in est.columns
        if c not in ("object_id", "e_utm33", "n_utm33", "sigma_m", "n_obs", "sign_code")
    ]
    rename = {"lat": "measured_lat", "lon": "measured_lon", "status": "fuse_status"}
    records = []
    # column arrays once (per-row DataFrame access costs ~20 us a cell: 2,000 estimates would take a second)
    est_cols = {c: est[c].to_numpy() for c in ["object_id", *extra] + (["n_obs"] if "n_obs" in est.columns else [])}
    pt_cols = {c: pts[c].to_numpy() for c in ("nvdb_id", "type_id", "versjon", "sist_modifisert", "sign_codes",
                                              "plate_ids", "egengeometri") if c in pts.columns}

    def est_part(i):
        d = {
            "object_id": est_cols["object_id"][i],
            "sign_code": ";".join(sorted(est_codes[i])),
            "measured_e": me[i],
            "measured_n": mn[i],
            "sigma_m": sigma[i],
            "n_obs": est_cols["n_obs"][i] if "n_obs" in est_cols else np.nan,
            "limit_m": limit[i],
        }
        for c in extra:
            d[rename.get(c, c)] = est_cols[c][i]
        return d

    def pt_part(j):
        return {
            "nvdb_id": int(pt_cols["nvdb_id"][j]),
            "type_id": int(pt_cols["type_id"][j]),
            "versjon": pt_cols["versjon"][j],
            "sist_modifisert": pt_cols["sist_modifisert"][j] if "sist_modifisert" in pt_cols else "",
            "nvdb_codes": pt_cols["sign_codes"][j],
            "plate_ids": pt_cols["plate_ids"][j],
            "egengeometri": pt_cols["egengeometri"][j],
            "nvdb_e": pe[j],
            "nvdb_n": pn[j],
            "seen": None if seen is None else bool(seen[j]),
            "view_checked": seen is not None,
        }

    for k, (i, j) in enumerate(zip(matched_e, matched_p, strict=True)):
        r = {
            "outcome": "matched",
            **est_part(i),
            **pt_part(j),
            "offset_m": off[k],
            "bearing_deg": brg[k],
            "exceeds": bool(off[k] > limit[i]),
            "code_match": agree_of_est.get(int(i)),
            "extended": bool(extended[i]),
        }
        if "nvdb_link" in est.columns:
            r["linked"] = str(r.get("nvdb_link", "")).strip() == str(r["nvdb_id"])
        records.append(r)
    for i in np.flatnonzero(pair_of_est < 0):
        records.append({"outcome": "missing_in_nvdb" if ok_est[i] else "no_position", **est_part(i)})
    for j in np.flatnonzero(~used_pt):
        oc = "not_seen" if seen is None or seen[j] else "out_of_view"
        records.append({"outcome": oc, **pt_part(j)})

    return records, [rename.get(c, c) for c in extra] + (["linked"] if "nvdb_link" in est.columns else [])


MATCH_COLUMNS = [
    "outcome",
    "object_id",
    "nvdb_id",
    "type_id",
    "versjon",
    "sign_code",
    "nvdb_codes",
    "code_match",
    "extended",
    "egengeometri",
    "nvdb_e",
    "nvdb_n",
    "measured_e",
    "measured_n",
    "offset_m",
    "bearing_deg",
    "sigma_m",
    "n_obs",
    "limit_m",
    "exceeds",
    "seen",
    "view_checked",
    "plate_ids",
    "sist_modifisert",
]


def _match_frame(records: list[dict], extra_out: list[str]) -> pd.DataFrame:
    """The result table: MATCH_COLUMNS then the carried extra columns, with nullable ints and booleans."""
    cols = MATCH_COLUMNS
    res = pd.DataFrame.from_records(records, columns=cols + [c for c in extra_out if c not in cols])
    res["nvdb_id"] = pd.array([None if pd.isna(v) else int(v) for v in res["nvdb_id"]], dtype="Int64")
    res["type_id"] = pd.array([None if pd.isna(v) else int(v) for v in res["type_id"]], dtype="Int64")
    res["versjon"] = pd.array([None if pd.isna(v) else int(v) for v in res["versjon"]], dtype="Int64")
    for c in ("code_match", "extended", "egengeometri", "exceeds", "seen"):
        res[c] = pd.array([None if v is None or pd.isna(v) else bool(v) for v in res[c]], dtype="boolean")
    for c in (
        "nvdb_e",
        "nvdb_n",
        "measured_e",
        "measured_n",
        "offset_m",
        "bearing_deg",
        "sigma_m",
        "limit_m",
    ):
        res[c] = res[c].astype(float)
    return res


def match_candidates(me, mn, pe, pn, eidx, pidx, radius_m, est_codes, pt_codes, penalty, need_agree):
    """Candidate (estimate, point) pairs within `radius_m`, their costs and code agreement."""
    ei, pj, cost, agree = [], [], [], []
    if len(eidx) == 0 or len(pidx) == 0:
        return ei, pj, cost, agree
    tree = cKDTree(np.column_stack([pe[pidx], pn[pidx]]))
    lists = tree.query_ball_point(np.column_stack([me[eidx], mn[eidx]]), r=radius_m)
    for i, cand in zip(eidx, lists, strict=True):
        for c in cand:
            j = pidx[c]
            a = codes_agree(est_codes[i], pt_codes[j])
            if need_agree and a is not True:
                continue
            d = float(np.hypot(me[i] - pe[j], mn[i] - pn[j]))
            ei.append(int(i))
            pj.append(int(j))
            cost.append(d + (penalty if a is False else 0.0))
            agree.append(a)
    return ei, pj, cost, agree


def assign_matches(ei, pj, cost, agree, ne, npt):
    """One-to-one pairs (i, j, agree): per connected group of candidates, as many pairs as possible, then the
    least total cost (Hungarian)."""
    if not ei:
        return []
    ei_a, pj_a, cost_a = np.asarray(ei), np.asarray(pj), np.asarray(cost)
    graph = coo_matrix((np.ones(len(ei_a)), (ei_a, ne + pj_a)), shape=(ne + npt, ne + npt))
    _, label = connected_components(graph, directed=False)
    comp = label[ei_a]
    big = 1e6 + 10.0 * cost_a.sum()
    lookup = {(i, j): a for i, j, a in zip(ei, pj, agree, strict=True)}
    out = []
    for c in np.unique(comp):
        sel = np.flatnonzero(comp == c)
        rows = np.unique(ei_a[sel])
        cols = np.unique(pj_a[sel])
        m = np.full((len(rows), len(cols)), big)
        m[np.searchsorted(rows, ei_a[sel]), np.searchsorted(cols, pj_a[sel])] = cost_a[sel]
        r, k = linear_sum_assignment(m)
        for rr, kk in zip(r, k, strict=True):
            if m[rr, kk] < big:
                i, j = int(rows[rr]), int(cols[kk])
                out.append((i, j, lookup[(i, j)]))
    return out
