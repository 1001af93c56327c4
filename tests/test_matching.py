"""Matching fused estimates to NVDB sign points: one-to-one Hungarian, radius, sign codes, outcomes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from pyproj import Geod, Transformer

from geoloc import matching, nvdb
from geoloc.errors import InputError

REF = Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "nvdb"
E0, N0 = 270000.0, 7040000.0


def nvdb_table(rows):
    """rows: (nvdb_id, de, dn, codes, egengeometri)."""
    poles = pd.DataFrame(rows, columns=["nvdb_id", "de", "dn", "skiltnummer", "egengeometri"])
    poles["e_utm33"] = E0 + poles["de"]
    poles["n_utm33"] = N0 + poles["dn"]
    return nvdb.parse_objects(nvdb.build_v4_objects(poles.drop(columns=["de", "dn"]), id_start=9000))


def est(rows):
    """rows: (object_id, de, dn, sigma, code)."""
    df = pd.DataFrame(rows, columns=["object_id", "de", "dn", "sigma_m", "sign_code"])
    return pd.DataFrame(
        {
            "object_id": df["object_id"],
            "e_utm33": E0 + df["de"],
            "n_utm33": N0 + df["dn"],
            "sigma_m": df["sigma_m"],
            "n_obs": 3,
            "sign_code": df["sign_code"],
        }
    )


def by_object(res):
    m = res[res["outcome"] == "matched"]
    return dict(zip(m["object_id"], m["nvdb_id"].astype(int), strict=True))


def test_sign_points_carry_their_plates_codes():
    t = nvdb_table([(1, 0, 0, "362.50;808.105", True), (2, 20, 0, "202", False)])
    pts = matching.sign_points(t)
    assert pts["nvdb_id"].tolist() == [1, 2] and pts["type_id"].tolist() == [95, 95]
    assert pts["sign_codes"].tolist() == ["362.50;808.105", "202"]
    assert pts["plate_ids"].tolist() == ["9000;9001", "9002"]
    assert pts["egengeometri"].tolist() == [True, False]
    assert [len(m) for m in pts["members"]] == [3, 2]


def test_plates_only_are_grouped_by_parent_or_coordinates():
    t = nvdb_table([(1, 0, 0, "362.50;808.105", True), (2, 20, 0, "202", False)])
    plates = t[t["type_id"] == 96]
    pts = matching.sign_points(plates)  # points absent, parents known
    assert sorted(pts["nvdb_id"]) == [1, 2] and set(pts["type_id"]) == {96}
    assert pts.set_index("nvdb_id").loc[1, "sign_codes"] == "362.50;808.105"
    assert pts["versjon"].isna().all()  # there is no point object to correct
    orphans = plates.assign(parent_id=pd.NA)
    pts = matching.sign_points(orphans)  # no parents: identical coordinates
    assert len(pts) == 2 and pts.set_index("nvdb_id").loc[9000, "plate_ids"] == "9000;9001"
    # the real V4 page: 32 plates, no relations, grouped by position
    real = nvdb.parse_objects(
        json.loads((REF / "v4_vegobjekter_96_kommune1151_srid4326_page1.json").read_text())["objekter"]
    )
    pts = matching.sign_points(real)
    assert len(pts) == len(real[["e_utm33", "n_utm33"]].round(2).drop_duplicates())
    big = pts[pts["plate_ids"].str.count(";") == 4]  # one pole with five plates
    assert len(big) == 1 and big["sign_codes"].iloc[0] == "701.1;713.V"


def test_equal_codes_are_preferred_over_distance():
    t = nvdb_table([(1, 0, 0, "202", True), (2, 4, 0, "362.50", True)])
    e = est([("a", 0.5, 0, 0.2, "362.50"), ("b", 3.5, 0, 0.2, "202")])
    res = matching.match_estimates(e, t)
    assert by_object(res) == {"a": 2, "b": 1}
    assert res["code_match"].dropna().tolist() == [True, True]
    # without codes the nearest win
    res = matching.match_estimates(e.drop(columns="sign_code"), t)
    assert by_object(res) == {"a": 1, "b": 2} and res["code_match"].isna().all()
    # a main-number code agrees with its sub-variants
    assert matching.codes_agree(frozenset({"362"}), frozenset({"362.50"})) is True
    assert matching.codes_agree(frozenset({"362.50"}), frozenset({"362.60"})) is False
    assert matching.codes_agree(frozenset(), frozenset({"202"})) is None


def test_a_wrong_code_still_matches_when_it_is_the_only_candidate():
    t = nvdb_table([(1, 0, 0, "202", True)])
    res = matching.match_estimates(est([("a", 1, 0, 0.2, "516")]), t)
    assert by_object(res) == {"a": 1} and res["code_match"].tolist() == [False]


def test_radius():
    t = nvdb_table([(1, 0, 0, "202", True)])
    res = matching.match_estimates(est([("a", 9.5, 0, 0.2, "202")]), t, radius_m=10)
    assert by_object(res) == {"a": 1}
    res = matching.match_estimates(est([("a", 10.5, 0, 0.2, "202")]), t, radius_m=10, extended_radius_m=None)
    assert set(res["outcome"]) == {"missing_in_nvdb", "not_seen"}
    res = matching.match_estimates(est([("a", 10.5, 0, 0.2, "202")]), t, radius_m=11)
    assert by_object(res) == {"a": 1}
    assert not res["extended"].iloc[0]


def test_extended_pass_needs_agreeing_codes():
    t = nvdb_table([(1, 0, 0, "202", True)])
    res = matching.match_estimates(est([("a", 14.0, 0, 0.2, "202")]), t)  # beyond 10 m, same code
    assert by_object(res) == {"a": 1} and bool(res["extended"].iloc[0])
    res = matching.match_estimates(est([("a", 14.0, 0, 0.2, "362.50")]), t)  # different code: no
    assert set(res["outcome"]) == {"missing_in_nvdb", "not_seen"}
    res = matching.match_estimates(est([("a", 14.0, 0, 0.2, "")]), t)  # unknown code: no
    assert set(res["outcome"]) == {"missing_in_nvdb", "not_seen"}
    res = matching.match_estimates(est([("a", 21.0, 0, 0.2, "202")]), t)  # beyond the extended radius
    assert set(res["outcome"]) == {"missing_in_nvdb", "not_seen"}


def test_one_to_one_and_globally_optimal():
    # greedy nearest-first would take a-1 (1.0 m) and leave b-2 (4.2 m): total 5.2 m; the optimum is 3.2 m
    t = nvdb_table([(1, 0, 0, "", True), (2, 3, 0, "", True)])
    res = matching.match_estimates(est([("a", 1.0, 0, 0.2, ""), ("b", -1.2, 0, 0.2, "")]), t)
    assert by_object(res) == {"a": 2, "b": 1}
    # two estimates, one sign: one match, one missing
    t1 = nvdb_table([(1, 0, 0, "202", True)])
    res = matching.match_estimates(est([("a", 1.0, 0, 0.2, "202"), ("b", 0.5, 0, 0.2, "202")]), t1)
    assert by_object(res) == {"b": 1}
    assert res.set_index("object_id").loc["a", "outcome"] == "missing_in_nvdb"
    assert res["nvdb_id"].dropna().tolist() == [1]


def test_offset_bearing_and_exceeds():
    t = nvdb_table([(1, 0, 0, "202", True), (2, 100, 0, "202", True), (3, 200, 0, "202", True)])
    e = est([("a", 1.2, 0.0, 0.2, "202"), ("b", 100.0, 1.2, 0.5, "202"), ("c", 199.5, 0.0, 0.1, "202")])
    res = matching.match_estimates(e, t, threshold_m=1.0).set_index("object_id")
    tr = Transformer.from_crs(25833, 4326, always_xy=True)
    geod = Geod(ellps="WGS84")
    for oid, (de, dn), pid in (("a", (1.2, 0.0), 1), ("b", (100.0, 1.2), 2)):
        ne, nn = E0 + (pid - 1) * 100, N0
        lo1, la1 = tr.transform(ne, nn)
        lo2, la2 = tr.transform(E0 + de, N0 + dn)
        az, _, d = geod.inv(lo1, la1, lo2, la2)
        assert res.loc[oid, "offset_m"] == pytest.approx(d, abs=1e-6)
        assert res.loc[oid, "bearing_deg"] == pytest.approx(az % 360, abs=1e-6)
    # true north differs from grid north west of 15 E: an eastward grid offset is not 90 deg here
    assert 80 < res.loc["a", "bearing_deg"] < 90
    assert res.loc["a", "limit_m"] == 1.0 and bool(res.loc["a", "exceeds"])  # 1.2 m > max(1, 0.6)
    assert res.loc["b", "limit_m"] == 1.5 and not bool(res.loc["b", "exceeds"])  # 1.2 m < 3 * 0.5
    assert not bool(res.loc["c", "exceeds"])


def test_bearing_on_the_central_meridian_is_grid_bearing():
    e, n = Transformer.from_crs(4326, 25833, always_xy=True).transform(15.0, 63.0)
    d, az = matching.offset_and_bearing([e, e], [n, n], [e, e + 2.0], [n + 2.0, n])
    assert az == pytest.approx([0.0, 90.0], abs=0.01) and d == pytest.approx([2.0, 2.0], rel=1e-3)


def test_not_seen_only_when_in_view():
    t = nvdb_table([(1, 0, 0, "202", True), (2, 50, 0, "206", True), (3, 500, 0, "516", True)])
    e = est([("a", 0.3, 0, 0.2, "202")])
    seen = (t["e_utm33"] < E0 + 100).to_numpy()  # 1 and 2 were in view, 3 never
    res = matching.match_estimates(e, t, seen_mask=seen).set_index("nvdb_id")
    assert res.loc[1, "outcome"] == "matched"
    assert res.loc[2, "outcome"] == "not_seen" and bool(res.loc[2, "seen"]) and bool(res.loc[2, "view_checked"])
    assert res.loc[3, "outcome"] == "out_of_view"
    # a plate seen makes its point seen; a Series is aligned by index
    only_plate = pd.Series(False, index=t.index)
    only_plate[t.index[(t["nvdb_id"] == 9001).to_numpy()]] = True  # the plate of point 2
    res = matching.match_estimates(e, t, seen_mask=only_plate).set_index("nvdb_id")
    assert res.loc[2, "outcome"] == "not_seen" and res.loc[3, "outcome"] == "out_of_view"
    # without view information every unmatched point is listed, marked as unchecked
    res = matching.match_estimates(e, t).set_index("nvdb_id")
    assert res.loc[3, "outcome"] == "not_seen" and not bool(res.loc[3, "view_checked"])
    with pytest.raises(InputError, match="seen_mask has 2 values"):
        matching.match_estimates(e, t, seen_mask=[True, False])


def test_estimates_without_position_and_extra_columns():
    t = nvdb_table([(1, 0, 0, "202", True)])
    e = est([("a", 0.3, 0, 0.2, "202"), ("b", np.nan, np.nan, np.nan, "")])
    e["review_status"] = ["confirmed", "draft"]
    e["lat"], e["lon"], e["status"] = 63.4, 10.4, ["ok", "no_observations"]
    res = matching.match_estimates(e, t).set_index("object_id")
    assert res.loc["b", "outcome"] == "no_position"
    assert res.loc["a", "review_status"] == "confirmed" and res.loc["b", "fuse_status"] == "no_observations"
    assert res.loc["a", "measured_lat"] == 63.4
    assert res.loc["a", "sist_modifisert"] == "2024-05-02T10:15:00"


def test_many_signs_fast_and_consistent():
    rng = np.random.default_rng(3)
    n = 2000
    de, dn = rng.uniform(0, 20000, n), rng.uniform(0, 200, n)
    t = nvdb_table([(i + 1, de[i], dn[i], "202", True) for i in range(n)])
    e = est([(f"o{i}", de[i] + rng.normal(0, 0.5), dn[i] + rng.normal(0, 0.5), 0.3, "202") for i in range(n)])
    res = matching.match_estimates(e, t)
    m = by_object(res)
    assert len(m) > 0.97 * n and len(set(m.values())) == len(m)  # one-to-one
    right = sum(1 for k, v in m.items() if v == int(k[1:]) + 1)
    assert right > 0.95 * n
