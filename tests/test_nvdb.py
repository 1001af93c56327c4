"""NVDB parsing (the real V4 page and V3 object, read in place from ../shared) and the V4 data builders."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from pyproj import Transformer

from geoloc import nvdb
from geoloc.errors import InputError

REF = Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "nvdb"
V4_PAGE = REF / "v4_vegobjekter_96_kommune1151_srid4326_page1.json"
V4_END = REF / "v4_vegobjekter_96_kommune1151_page2_end.json"
V3_OBJ = REF / "v3_vegobjekter_95_skiltpunkt_inkluder_alle.json"
EGENSKAPER_CSV = REF / "skiltplate_96_egenskaper_observed_in_v4_sample.csv"


def _load(p):
    return json.loads(p.read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def v4_signs():
    return nvdb.parse_objects(_load(V4_PAGE)["objekter"])


def test_real_v4_page_parses_to_32_plates_with_sign_numbers(v4_signs):
    df = v4_signs
    assert list(df.columns) == nvdb.SIGN_COLUMNS
    assert len(df) == 32
    assert (df["type_id"] == 96).all()  # from the href: the V4 sample has no metadata
    assert df["nvdb_id"].is_unique
    assert (df["skiltnummer"] != "").all()
    raw = {o["id"]: o for o in _load(V4_PAGE)["objekter"]}
    for _, row in df.iterrows():
        verdi = next(p["verdi"] for p in raw[row["nvdb_id"]]["egenskaper"] if p["id"] == 5530)
        assert row["skiltnummer"] == verdi.split()[0]
    by_id = df.set_index("nvdb_id")
    assert by_id.loc[142101712, "skiltnummer"] == "366"
    assert by_id.loc[142101714, "skiltnummer"] == "906H"
    assert by_id.loc[79821641, "skiltnummer"] == "U722.2"
    assert by_id.loc[340439999, "skiltnummer"] == "808.105"
    assert by_id.loc[79821600, "tekst"] == "Steng gass@620@@611@@807.2@"
    assert by_id.loc[79821600, "ansiktsside"] == "Trafikk mot metreringsretning"
    # every plate has property 5530 in the sample (the derived CSV says 32 of 32)
    counts = pd.read_csv(EGENSKAPER_CSV).set_index("egenskap_id")["objects_with_it_of_32"]
    assert counts.loc[5530] == 32 and len(df) == 32


def test_real_v4_page_latitude_first_heights_and_egengeometri(v4_signs):
    by_id = v4_signs.set_index("nvdb_id")
    p = by_id.loc[142101712]  # "POINT Z (59.29755475 4.89153005 -999999)", egengeometri true
    assert p["lat"] == pytest.approx(59.29755475, abs=1e-9)
    assert p["lon"] == pytest.approx(4.89153005, abs=1e-9)
    assert np.isnan(p["h"])
    assert p["egengeometri"] is True or bool(p["egengeometri"]) is True
    # its own geometry (property 4795) stays in UTM33: the 4326 point lands within 10 cm of it
    assert p["e_utm33"] == pytest.approx(-74296.2762238824, abs=0.1)
    assert p["n_utm33"] == pytest.approx(6616917.88737048, abs=0.1)
    q = by_id.loc[79821600]  # road-network position with a height
    assert bool(q["egengeometri"]) is False
    assert q["h"] == pytest.approx(2.28613548)
    assert pd.isna(q["versjon"]) and pd.isna(q["parent_id"])
    assert int(v4_signs["h"].isna().sum()) == 28  # the 28 with own geometry have -999999


def test_v3_object_parses():
    df = nvdb.parse_objects(_load(V3_OBJ)["objekter"])
    assert len(df) == 1
    r = df.iloc[0]
    assert r["nvdb_id"] == 78735745 and r["type_id"] == 95 and r["versjon"] == 1
    assert r["e_utm33"] == pytest.approx(88206.76856) and r["n_utm33"] == pytest.approx(6783844.94758)
    assert r["h"] == pytest.approx(259.86262)
    assert bool(r["egengeometri"]) is False
    lon, lat = Transformer.from_crs(25833, 4326, always_xy=True).transform(88206.76856, 6783844.94758)
    assert r["lat"] == pytest.approx(lat, abs=1e-9) and r["lon"] == pytest.approx(lon, abs=1e-9)
    assert r["child_ids"] == ""  # its child is a Variabelt skilt (97), not a plate


def test_wkt_spellings_and_unknown_height():
    assert nvdb.parse_wkt_point("POINT Z(1.5 2.5 3.5)") == (1.5, 2.5, 3.5)
    assert nvdb.parse_wkt_point("POINT Z (1.5 2.5 3.5)") == (1.5, 2.5, 3.5)
    assert nvdb.parse_wkt_point("point z ( -74296.27 6616917.88  12 )")[:2] == (-74296.27, 6616917.88)
    a, b, h = nvdb.parse_wkt_point("POINT (10 20)")
    assert (a, b) == (10, 20) and np.isnan(h)
    assert np.isnan(nvdb.parse_wkt_point("POINT Z (10 20 -999999)")[2])
    with pytest.raises(ValueError):
        nvdb.parse_wkt_point("LINESTRING Z (1 2 3, 4 5 6)")


def test_bad_objects_raise_input_error_naming_the_object():
    good = _load(V3_OBJ)["objekter"][0]
    bad = dict(good, geometri={"wkt": "LINESTRING (1 2, 3 4)", "srid": 5973})
    with pytest.raises(InputError, match="id 78735745.*not a WKT point"):
        nvdb.parse_objects([bad])
    with pytest.raises(InputError, match="no geometry"):
        nvdb.parse_objects([{"id": 5, "href": "x/vegobjekter/96/5", "egenskaper": []}])
    with pytest.raises(InputError, match="no type"):
        nvdb.parse_objects([{"id": 5, "geometri": {"wkt": "POINT (1 2)", "srid": 5973}}])
    df = nvdb.parse_objects([{"id": 5, "geometri": {"wkt": "POINT (1 2)", "srid": 5973}}], type_id=96)
    assert df["type_id"].tolist() == [96]


def test_relations_plate_to_point_both_directions():
    point = {
        "id": 1,
        "metadata": {"type": {"id": 95}, "versjon": 2},
        "geometri": {"wkt": "POINT Z(100 200 5)", "srid": 5973, "egengeometri": True},
        "relasjoner": {"barn": [{"listeid": 220004, "type": {"id": 96}, "vegobjekter": [10, 11]}]},
    }
    p10 = {
        "id": 10,
        "metadata": {"type": {"id": 96}, "versjon": 1},
        "geometri": {"wkt": "POINT Z (100 200 5)", "srid": 5973, "egengeometri": False},
        "egenskaper": [{"id": 5530, "verdi": "362.50 - Fartsgrense 50 km/t"}],
    }
    p11 = dict(p10, id=11, relasjoner={"foreldre": [{"listeid": 220004, "type": {"id": 95}, "vegobjekter": [1]}]})
    p12 = dict(p10, id=12, relasjoner={"foreldre": [{"type": {"id": 95}, "vegobjekter": [{"id": 1}]}]})
    df = nvdb.parse_objects([point, p10, p11, p12]).set_index("nvdb_id")
    assert df.loc[10, "parent_id"] == 1  # only the point names it
    assert df.loc[11, "parent_id"] == 1 and df.loc[12, "parent_id"] == 1
    assert df.loc[1, "child_ids"] == "10;11;12"
    assert nvdb.split_ids(df.loc[1, "child_ids"]) == [10, 11, 12]
    assert df.loc[10, "skiltnummer"] == "362.50"


def test_build_v4_objects_pole_rows_round_trip_through_parse():
    poles = pd.DataFrame(
        {
            "nvdb_id": [500, 501],
            "e_utm33": [270000.123, 270050.0],
            "n_utm33": [7040000.456, 7040010.0],
            "h": [12.5, np.nan],
            "skiltnummer": ["362.50;808.105", "202"],
            "egengeometri": [True, False],
            "versjon": [3, 1],
        }
    )
    objs = nvdb.build_v4_objects(poles, id_start=1000)
    assert [o["metadata"]["type"]["id"] for o in objs] == [95, 96, 96, 95, 96]
    plate = objs[1]
    assert plate["relasjoner"]["foreldre"][0]["listeid"] == 220004
    assert plate["relasjoner"]["foreldre"][0]["vegobjekter"] == [500]
    assert any(p["id"] == 4795 for p in plate["egenskaper"])  # own geometry when egengeometri is true
    assert not any(p["id"] == 4795 for p in objs[4]["egenskaper"])
    assert objs[0]["relasjoner"]["barn"][0]["vegobjekter"] == [1000, 1001]
    df = nvdb.parse_objects(objs).set_index("nvdb_id")
    assert df.loc[500, "child_ids"] == "1000;1001"
    assert df.loc[1001, "skiltnummer"] == "808.105" and df.loc[1001, "parent_id"] == 500
    assert df.loc[500, "versjon"] == 3 and df.loc[1000, "versjon"] == 3
    assert df.loc[500, "e_utm33"] == pytest.approx(270000.123, abs=1e-3)
    assert df.loc[500, "h"] == pytest.approx(12.5) and np.isnan(df.loc[501, "h"])
    assert bool(df.loc[501, "egengeometri"]) is False and bool(df.loc[1002, "egengeometri"]) is False
    # and as srid 4326 (latitude first), the same place within a millimetre
    df4 = nvdb.parse_objects(nvdb.build_v4_objects(poles, srid=4326, id_start=1000)).set_index("nvdb_id")
    assert objs[0]["geometri"]["srid"] == 5973
    assert np.allclose(df4["e_utm33"], df["e_utm33"], atol=1e-3)
    assert np.allclose(df4["n_utm33"], df["n_utm33"], atol=1e-3)


def test_build_v4_objects_from_parsed_table_is_stable(v4_signs):
    objs = nvdb.build_v4_objects(v4_signs.assign(versjon=1))
    again = nvdb.parse_objects(objs)
    pd.testing.assert_series_equal(again["skiltnummer"], v4_signs["skiltnummer"], check_dtype=False)
    assert np.allclose(again["e_utm33"], v4_signs["e_utm33"], atol=2e-3)
    assert again["egengeometri"].tolist() == v4_signs["egengeometri"].tolist()


def test_paginate_v4_pages_and_end_page():
    objs = nvdb.build_v4_objects(
        pd.DataFrame(
            {"e_utm33": np.arange(5) * 10.0 + 270000, "n_utm33": np.full(5, 7040000.0), "skiltnummer": ["202"] * 5}
        )
    )
    pages = nvdb.paginate_v4(objs, page_size=4, base_href="http://h/vegobjekter/api/v4/vegobjekter/95")
    assert [p["metadata"]["returnert"] for p in pages] == [4, 4, 2, 0]
    assert sum(len(p["objekter"]) for p in pages) == 10
    assert pages[-1]["objekter"] == []
    assert pages[-1]["metadata"]["neste"]["start"] == pages[-2]["metadata"]["neste"]["start"]  # V4: repeated
    assert all(p["metadata"]["sidestørrelse"] == 4 for p in pages)
    # same shape as the real end page
    real_end = _load(V4_END)
    assert set(real_end) == set(pages[-1]) and set(real_end["metadata"]) == set(pages[-1]["metadata"])


def test_bbox_parsing():
    assert nvdb.parse_bbox("-74500,6616800,-74100,6618600") == (-74500.0, 6616800.0, -74100.0, 6618600.0)
    for bad in ("1,2,3", "a,b,c,d", "5,5,1,1"):
        with pytest.raises(InputError):
            nvdb.parse_bbox(bad)
    assert nvdb.format_bbox((1.25, 2, 3.5, 4)) == "1.25,2,3.5,4"


# the package layout (geoloc/nvdb/): every name the single module had is still there, defined once

OLD_PUBLIC_NAMES = (
    "CACHE_FORMAT DEFAULT_BASE_URL DEFAULT_DEADLINE_S DEFAULT_INKLUDER DEFAULT_MAX_BODY_BYTES DEFAULT_MAX_PAGES "
    "DEFAULT_MAX_REDIRECTS DEFAULT_MIN_OBJECTS DEFAULT_OBJECTS_PER_KM2 DEFAULT_RETRY_WAIT_S DEFAULT_SRID "
    "DEFAULT_X_CLIENT PAGE_SIZE_ASSUMED PROP_ANSIKTSSIDE PROP_GEOM PROP_SKILTNUMMER PROP_TEKST REL_SKILTPLATE "
    "REL_SKILTPLATE_ASSOC RETRY_STATUSES RUN_SESSION_ID SIGN_COLUMNS TYPE_NAMES TYPE_SKILTPLATE TYPE_SKILTPUNKT "
    "UNKNOWN_HEIGHT NvdbClient NvdbError Page RateLimiter build_v4_objects fetch_to_cache format_bbox load_cache "
    "paginate_v4 parse_bbox parse_objects parse_wkt_point read_query read_signs_csv sign_code split_ids"
).split()


def test_the_package_still_offers_every_name_of_the_old_module():
    missing = [n for n in OLD_PUBLIC_NAMES if not hasattr(nvdb, n)]
    assert missing == []
    assert sorted(nvdb.__all__) == sorted(OLD_PUBLIC_NAMES)


def test_each_concept_lives_in_its_own_module_and_the_type_ids_are_the_vocabulary_s():
    from geoloc import vocab

    homes = {
        nvdb.NvdbClient: "geoloc.nvdb.client",
        nvdb.RateLimiter: "geoloc.nvdb.client",
        nvdb.parse_objects: "geoloc.nvdb.parse",
        nvdb.fetch_to_cache: "geoloc.nvdb.cache",
        nvdb.load_cache: "geoloc.nvdb.cache",
        nvdb.build_v4_objects: "geoloc.nvdb.v4_pages",
        nvdb.paginate_v4: "geoloc.nvdb.v4_pages",
    }
    assert {f.__name__: f.__module__ for f in homes} == {f.__name__: m for f, m in homes.items()}
    assert (nvdb.TYPE_SKILTPUNKT, nvdb.TYPE_SKILTPLATE) == (vocab.TYPE_SKILTPUNKT, vocab.TYPE_SKILTPLATE) == (95, 96)
    package = Path(nvdb.__file__).parent
    redefined = [f.name for f in package.glob("*.py") if "\nTYPE_SKILTP" in f.read_text(encoding="utf-8")]
    assert redefined == []  # imported from geoloc.vocab, not defined a second time
