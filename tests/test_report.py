"""NVDB correction reports: Datafangst GeoJSON like the reference examples, coordinates through pyproj, review
filtering, the Skriv file, `geoloc report`, and a simulated drive end to end (fetch, cache, match, report)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from pyproj import Transformer

from geoloc import geodesy, nvdb, report
from geoloc.errors import InputError

try:
    from tests.nvdb_server import serve
except ImportError:
    from nvdb_server import serve

REF = Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "nvdb"
E0, N0 = 270000.0, 7040000.0
TO_WGS84 = Transformer.from_crs(25833, 4326, always_xy=True)
TO_UTM = Transformer.from_crs(4326, 25833, always_xy=True)


def ref(name):
    return json.loads((REF / name).read_text(encoding="utf-8"))


def scene():
    """NVDB: 1 correct, 2 displaced 3 m, 3 on the centre line (egengeometri false), 4 displaced but unreviewed,
    5 not measured; estimates: those four plus 'new' (not in NVDB) and 'bad' (rejected in review)."""
    poles = pd.DataFrame(
        {
            "nvdb_id": [1, 2, 3, 4, 5],
            "e_utm33": E0 + np.array([0.0, 100.0, 200.0, 300.0, 400.0]),
            "n_utm33": N0 + np.array([0.1, 3.0, -4.0, 2.5, 0.0]),
            "skiltnummer": ["362.50;808.105", "202", "516", "206", "302"],
            "egengeometri": [True, True, False, True, True],
            "versjon": [2, 1, 4, 1, 1],
        }
    )
    signs = nvdb.parse_objects(nvdb.build_v4_objects(poles, id_start=8000))
    est = pd.DataFrame(
        {
            "object_id": ["s1", "s2", "s3", "s4", "new", "bad"],
            "e_utm33": E0 + np.array([0.05, 100.0, 200.0, 300.0, 600.0, 400.3]),
            "n_utm33": N0 + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
            "sigma_m": [0.12, 0.15, 0.2, 0.1, 0.3, 0.2],
            "n_obs": [4, 5, 3, 6, 2, 2],
            "sign_code": ["362.50", "202", "516", "206", "550", "302"],
            "review_status": ["confirmed", "confirmed", "confirmed", "needs_review", "confirmed", "rejected"],
            "analyst": ["kari", "kari", "ola", "ola", "kari", "ola"],
            "reviewed_by": ["per", "per", "per", "", "per", "per"],
        }
    )
    return signs, est


def write(tmp_path, **kw):
    signs, est = scene()
    kw.setdefault("capture_date", "2025-06-01")
    s = report.write_report(est, signs, tmp_path, "drive-07", "analyst A", **kw)
    return s, signs, est


def features(tmp_path):
    return json.loads((tmp_path / report.CORRECTIONS).read_text())["features"]


def test_corrections_follow_the_datafangst_examples(tmp_path):
    s, signs, _ = write(tmp_path)
    fc = json.loads((tmp_path / report.CORRECTIONS).read_text())
    ex2 = ref("datafangst2_upload_example_epsg25833.geojson")
    ex1 = ref("datafangst1_import_existing_object_CORRECT.geojson")["features"][0]["properties"]
    ex1g = ref("datafangst1_import_existing_with_changed_geometry_CORRECT.geojson")
    assert fc["type"] == ex2["type"] == "FeatureCollection" and fc["crs"] == ex2["crs"]
    assert set(fc) == set(ex2)
    assert fc["features"], "something to correct"
    for f in fc["features"]:
        assert set(f) == set(ex2["features"][0]) and type(f["id"]) is type(ex2["features"][0]["id"])
        assert f["type"] == "Feature" and f["geometry"]["type"] == "Point"
        assert set(f["geometry"]) == set(ex1g["geometry"])
        props = f["properties"]
        for k, v in ex1.items():  # every property of the official CORRECT example, with the same type
            assert k in props and type(props[k]) is type(v), k
        for k, v in ex1g["properties"].items():
            assert type(props[k]) is type(v), k
        assert props["operation"] == "CORRECT" and props["tag"] == str(props["nvdbId"])
        ga = props["geometryAttributes"]
        assert set(ga) == {"captureDate", "measurementMethod", "accuracy"}
        assert all(isinstance(v, str) for v in ga.values()) and ga["captureDate"] == "2025-06-01"
        assert set(props) - set(ex1) == {"geometryAttributes"}
        for word in ("off by", "observations", "sigma", "drive-07", "analyst"):
            assert word in props["comment"]


def test_what_is_corrected_and_what_is_not(tmp_path):
    s, signs, _ = write(tmp_path)
    fs = features(tmp_path)
    ids = [(f["properties"]["typeId"], f["properties"]["nvdbId"]) for f in fs]
    # 2 (displaced) with its own-geometry plate, 3 (centre line: its plate follows the point)
    assert ids == [(95, 2), (96, 8002), (95, 3)]
    v = {f["properties"]["nvdbId"]: f["properties"]["nvdbVersion"] for f in fs}
    assert v[2] == 1 and v[3] == 4
    f3 = next(f for f in fs if f["properties"]["nvdbId"] == 3)
    assert "road-network" in f3["properties"]["comment"] and "analyst ola" in f3["properties"]["comment"]
    assert f3["properties"]["geometryAttributes"]["accuracy"] == "20"
    assert s["matched"] == 4 and s["corrected_signs"] == 2 and s["corrections_written"] == 3
    assert s["left_out"] == {"not_confirmed": 1, "version_unknown": 0} and s["left_out_ids"]["not_confirmed"] == ["s4"]
    assert s["missing_in_nvdb"] == 1 and s["not_seen"] == 1 and s["rejected"] == 1
    rv = pd.read_csv(tmp_path / report.REVIEW, dtype={"skiltnummer": str})
    assert list(rv.columns[: len(report.REVIEW_COLUMNS)]) == report.REVIEW_COLUMNS
    st = dict(zip(rv["object_id"].fillna("-"), rv["status"], strict=True))
    assert st == {
        "s1": "ok",
        "s2": "correction",
        "s3": "correction",
        "s4": "left_out_not_confirmed",
        "new": "missing_in_nvdb",
        "-": "not_seen",
    }
    row = rv.set_index("object_id").loc["s2"]
    assert row["nvdb_id"] == 2 and row["skiltnummer"] == "202" and row["offset_m"] == pytest.approx(3.0, abs=0.02)
    assert row["analyst"] == "kari" and row["reviewed_by"] == "per" and row["versjon"] == 1
    readme = (tmp_path / report.README).read_text()
    assert "Left out: 1 not confirmed in review" in readme and "3 Datafangst features" in readme
    ns = pd.read_csv(tmp_path / report.NOT_SEEN)
    assert ns["nvdb_id"].tolist() == [5] and ns["skiltnummer"].astype(str).tolist() == ["302"]


def test_include_unreviewed(tmp_path):
    s, _, _ = write(tmp_path, include_unreviewed=True)
    assert [f["properties"]["nvdbId"] for f in features(tmp_path)] == [2, 8002, 3, 4, 8004]
    assert s["left_out"]["not_confirmed"] == 0
    assert "Unreviewed estimates were included" in (tmp_path / report.README).read_text()


def test_no_review_column_means_nothing_is_corrected(tmp_path):
    signs, est = scene()
    est = est.drop(columns=["review_status"]).assign(status="ok")  # the fusion status is not a review
    s = report.write_report(est, signs, tmp_path, "d", "a")
    assert features(tmp_path) == [] and s["left_out"]["not_confirmed"] == 3 and s["rejected"] == 0


def test_coordinates_round_trip_through_pyproj(tmp_path):
    _, _, est = write(tmp_path)
    by_obj = est.set_index("object_id")
    f2 = next(f for f in features(tmp_path) if f["properties"]["nvdbId"] == 2)
    e, n = f2["geometry"]["coordinates"]
    assert (e, n) == (
        pytest.approx(by_obj.loc["s2", "e_utm33"], abs=1e-3),
        pytest.approx(by_obj.loc["s2", "n_utm33"], abs=1e-3),
    )
    lon, lat = TO_WGS84.transform(e, n)
    e2, n2 = TO_UTM.transform(lon, lat)
    assert (e2, n2) == (pytest.approx(e, abs=1e-6), pytest.approx(n, abs=1e-6))
    miss = json.loads((tmp_path / report.MISSING).read_text())
    assert miss["type"] == "FeatureCollection" and "crs" not in miss  # RFC 7946: WGS84, no crs member
    (f,) = miss["features"]
    lon, lat = f["geometry"]["coordinates"]
    assert -180 <= lon <= 180 and -90 <= lat <= 90 and lat > 60  # lon, lat order (Trondheim is 63 N, 10 E)
    e, n = TO_UTM.transform(lon, lat)
    assert e == pytest.approx(by_obj.loc["new", "e_utm33"], abs=1e-3)
    assert n == pytest.approx(by_obj.loc["new", "n_utm33"], abs=1e-3)
    assert f["properties"]["object_id"] == "new" and f["properties"]["sign_code"] == "550"


def test_skriv_endringssett_is_marked_unvalidated(tmp_path):
    write(tmp_path, skriv=True, read_time="2025-06-02T08:30:00Z")
    es = json.loads((tmp_path / report.ENDRINGSSETT).read_text())
    assert "UNVALIDATED" in report.ENDRINGSSETT and "UNVALIDATED" in es["eksternRef"]
    assert "validator" in es["_geoloc_warning"]
    objs = es["delvisKorriger"]["vegobjekter"]
    assert [(o["typeId"], o["nvdbId"], o["versjon"]) for o in objs] == [(95, 2, 1), (96, 8002, 1), (95, 3, 4)]
    assert objs[0]["validering"]["lestFraNvdb"] == "2025-06-02T08:30:00"
    (eg,) = objs[0]["egenskaper"]
    assert eg["typeId"] == 4794 and eg["operasjon"] == "oppdater" and eg["geometri"]["srid"] == 5973
    assert eg["geometri"]["wkt"].startswith("POINT (")
    assert objs[1]["egenskaper"][0]["typeId"] == 4795
    assert "validator" in (tmp_path / report.README).read_text()
    write(tmp_path)  # without --skriv the stale file goes
    assert not (tmp_path / report.ENDRINGSSETT).exists()


def test_unknown_versions_are_left_out_with_the_reason(tmp_path):
    real = nvdb.parse_objects(ref("v4_vegobjekter_96_kommune1151_srid4326_page1.json")["objekter"])
    p = real.set_index("nvdb_id").loc[79821600]  # a road-network plate; the page has no metadata.versjon
    est = pd.DataFrame(
        {
            "object_id": ["x"],
            "e_utm33": [p["e_utm33"] + 1.0],
            "n_utm33": [p["n_utm33"]],
            "sigma_m": [0.1],
            "n_obs": [3],
            "sign_code": ["600"],
            "review_status": ["confirmed"],
        }
    )
    s = report.write_report(est, real, tmp_path, "utsira", "a")
    assert s["left_out"]["version_unknown"] == 1 and features(tmp_path) == []
    assert "version is unknown" in (tmp_path / report.README).read_text()


def test_bad_arguments(tmp_path):
    signs, est = scene()
    with pytest.raises(InputError, match="session name"):
        report.write_report(est, signs, tmp_path, " ", "a")
    with pytest.raises(InputError, match="ISO date"):
        report.write_report(est, signs, tmp_path, "s", "a", capture_date="1 June")
    assert not any(tmp_path.iterdir())


def test_cli_report(tmp_path, capsys):
    from geoloc.cli import main

    signs, est = scene()
    with serve(
        objects=nvdb.build_v4_objects(
            pd.DataFrame(
                {
                    "nvdb_id": signs[signs.type_id == 95]["nvdb_id"],
                    "e_utm33": signs[signs.type_id == 95]["e_utm33"],
                    "n_utm33": signs[signs.type_id == 95]["n_utm33"],
                    "skiltnummer": ["362.50;808.105", "202", "516", "206", "302"],
                    "egengeometri": [True, True, False, True, True],
                    "versjon": [2, 1, 4, 1, 1],
                }
            ),
            id_start=8000,
        )
    ) as url:
        assert (
            main(
                [
                    "nvdb",
                    "fetch",
                    "--bbox",
                    f"{E0 - 100},{N0 - 100},{E0 + 700},{N0 + 100}",
                    "--base-url",
                    url,
                    "--out",
                    str(tmp_path / "nvdb"),
                ]
            )
            == 0
        )
    lat, lon = geodesy.latlon_from_utm33(est["e_utm33"].to_numpy(), est["n_utm33"].to_numpy())
    fused = est.drop(columns=["e_utm33", "n_utm33"]).assign(lat=lat, lon=lon, status="ok")
    fused.to_csv(tmp_path / "fused.csv", index=False)
    capsys.readouterr()
    rc = main(
        [
            "report",
            "--estimates",
            str(tmp_path / "fused.csv"),
            "--nvdb",
            str(tmp_path / "nvdb"),
            "--out",
            str(tmp_path / "rep"),
            "--session-name",
            "drive-07",
            "--analyst",
            "A",
            "--skriv",
            "--capture-date",
            "2025-06-01",
        ]
    )
    assert rc == 0
    err = capsys.readouterr().err
    assert "2 to correct" in err or "3 to correct" in err
    assert "camera view not checked" in err
    fs = features(tmp_path / "rep")
    assert [f["properties"]["nvdbId"] for f in fs] == [2, 8002, 3]
    es = json.loads((tmp_path / "rep" / report.ENDRINGSSETT).read_text())
    assert es["delvisKorriger"]["vegobjekter"][0]["validering"]["lestFraNvdb"]  # the cache's fetch time
    # bad input: one line, exit 2
    for argv, what in (
        (["--estimates", str(tmp_path / "nope.csv"), "--nvdb", str(tmp_path / "nvdb")], "file not found"),
        (["--estimates", str(tmp_path / "fused.csv"), "--nvdb", str(tmp_path / "empty")], "no NVDB cache"),
        (["--estimates", str(tmp_path / "fused.csv")], "--nvdb DIR is needed"),
        (["--session", str(tmp_path / "nosession"), "--nvdb", str(tmp_path / "nvdb")], "no such session"),
    ):
        assert main(["report", *argv, "--out", str(tmp_path / "r2")]) == 2
        line = capsys.readouterr().err.strip()
        assert line.count("\n") == 0 and what in line, line
    (tmp_path / "dup.csv").write_text("object_id,e_utm33,n_utm33\na,1,2\na,1,2\n")
    assert (
        main(
            [
                "report",
                "--estimates",
                str(tmp_path / "dup.csv"),
                "--nvdb",
                str(tmp_path / "nvdb"),
                "--out",
                str(tmp_path / "r3"),
            ]
        )
        == 2
    )
    assert "row 3" in capsys.readouterr().err


def test_simulated_drive_end_to_end(tmp_path, rig8):
    """A drive past signs beside the road: fetch from the fake NVDB, cache, match with the camera view, report."""
    from synth import synthetic_track

    from geoloc.project import seen_by_cameras

    track = synthetic_track(duration_s=20, heading0_deg=30.0)
    e, n = geodesy.utm33_from_latlon(track.lat_deg, track.lon_deg)
    hd = np.radians(30.0)
    fwd = np.array([np.sin(hd), np.cos(hd)])
    right = np.array([np.cos(hd), -np.sin(hd)])
    start = np.array([e[0], n[0]])

    def at(s, side):
        return start + s * fwd + side * right

    truth = {"ok": at(30, 4), "moved": at(70, 4), "centre": at(110, 4), "unrev": at(150, -4), "new": at(185, 4)}
    nv = {
        "ok": truth["ok"] + [0.1, 0.0],
        "moved": truth["moved"] + 3.0 * fwd,
        "centre": at(110, 0),
        "unrev": truth["unrev"] + 2.0 * right,
        "unseen": at(90, -4),
        "far": at(100, 300),
    }
    codes = {
        "ok": "362.50",
        "moved": "202",
        "centre": "516",
        "unrev": "206",
        "unseen": "302",
        "far": "550",
        "new": "138",
    }
    keys = list(nv)
    poles = pd.DataFrame(
        {
            "nvdb_id": np.arange(1, len(keys) + 1),
            "e_utm33": [nv[k][0] for k in keys],
            "n_utm33": [nv[k][1] for k in keys],
            "skiltnummer": [codes[k] for k in keys],
            "egengeometri": [k != "centre" for k in keys],
            "versjon": 1,
        }
    )
    rng = np.random.default_rng(5)
    tk = list(truth)
    est = pd.DataFrame(
        {
            "object_id": tk,
            "e_utm33": [truth[k][0] + rng.normal(0, 0.05) for k in tk],
            "n_utm33": [truth[k][1] + rng.normal(0, 0.05) for k in tk],
            "sigma_m": 0.15,
            "n_obs": 4,
            "sign_code": [codes[k] for k in tk],
            "review_status": ["confirmed" if k != "unrev" else "draft" for k in tk],
        }
    )
    bbox = track.bbox_utm33(400.0)
    with serve(objects=nvdb.build_v4_objects(poles, id_start=7000)) as url:
        info = nvdb.fetch_to_cache(nvdb.NvdbClient(url), tmp_path / "nvdb", bbox=bbox, antall=3)
    signs, q = nvdb.load_cache(tmp_path / "nvdb")
    assert len(signs) == 2 * len(keys) and info["n_pages"] == 2 * (2 + 1)
    seen = seen_by_cameras(rig8, track, signs["e_utm33"], signs["n_utm33"], max_range_m=30.0)
    s = report.write_report(est, signs, tmp_path / "rep", "sim", "A", seen_mask=seen, read_time=q["fetched_at"])
    ids = {k: i + 1 for i, k in enumerate(keys)}
    fs = features(tmp_path / "rep")
    corrected = {f["properties"]["nvdbId"] for f in fs if f["properties"]["typeId"] == 95}
    assert corrected == {ids["moved"], ids["centre"]}  # displaced and centre-line; the correct one is not
    for f in fs:
        if f["properties"]["nvdbId"] == ids["moved"]:
            got = np.array(f["geometry"]["coordinates"])
            assert np.hypot(*(got - truth["moved"])) < 0.3
    assert s["left_out"]["not_confirmed"] == 1  # the unreviewed displaced one
    miss = json.loads((tmp_path / "rep" / report.MISSING).read_text())["features"]
    assert [f["properties"]["object_id"] for f in miss] == ["new"]
    ns = pd.read_csv(tmp_path / "rep" / report.NOT_SEEN)
    assert ns["nvdb_id"].tolist() == [ids["unseen"]]  # "far" was never in view: not reported
    assert s["out_of_view"] == 1 and s["view_checked"]


def test_run_report_leaves_markers_out(tmp_path, capsys):
    """`run_report` (the `--estimates` path): a table with a `kind` column is matched on its signs only."""
    from geoloc.cli import nvdb as cli_nvdb

    signs, est = scene()
    nv = tmp_path / "rec" / "nvdb"
    with serve(
        objects=nvdb.build_v4_objects(
            pd.DataFrame(
                {"nvdb_id": [2], "e_utm33": [E0 + 100.0], "n_utm33": [N0 + 3.0], "skiltnummer": ["202"], "versjon": [1]}
            ),
            id_start=8000,
        )
    ) as url:
        nvdb.fetch_to_cache(nvdb.NvdbClient(url), nv, bbox=(E0 - 500, N0 - 500, E0 + 500, N0 + 500))
    est = est.assign(kind=["sign", "sign", "sign", "marker", "sign", "sign"])
    s = cli_nvdb.run_report(est, nv, tmp_path / "rep", "kari-drive", "A")
    err = capsys.readouterr().err
    assert "1 objects that are not signs" in err and "camera view not checked" in err
    assert s["corrected_signs"] == 1 and (tmp_path / "rep" / report.README).is_file()
    fs = features(tmp_path / "rep")
    assert [f["properties"]["nvdbId"] for f in fs] == [2, 8000]
    assert "session kari-drive" in fs[0]["properties"]["comment"]


def test_a_sign_displaced_beyond_the_radius_gets_a_hint(tmp_path):
    signs = nvdb.parse_objects(
        nvdb.build_v4_objects(
            pd.DataFrame(
                {"nvdb_id": [1], "e_utm33": [E0 + 14.0], "n_utm33": [N0], "skiltnummer": ["202"], "versjon": [1]}
            )
        )
    )
    est = pd.DataFrame(
        {
            "object_id": ["a"],
            "e_utm33": [E0],
            "n_utm33": [N0],
            "sigma_m": [0.1],
            "n_obs": [3],
            "sign_code": ["202"],
            "review_status": ["confirmed"],
        }
    )
    # the same code 14 m away: paired by the extended (code-agreeing) pass and corrected
    s = report.write_report(est, signs, tmp_path, "s", "a")
    assert s["corrected_signs"] == 1
    rv = pd.read_csv(tmp_path / report.REVIEW).set_index("object_id")
    assert "matched beyond 10 m by its sign code" in rv.loc["a", "note"]
    # a different code: nothing pairs them; the review row points at the unmatched sign 14 m away
    est2 = est.assign(sign_code=["362.50"])
    s = report.write_report(est2, signs, tmp_path, "s", "a")
    assert s["missing_in_nvdb"] == 1 and s["not_seen"] == 1
    s = report.write_report(est2, signs, tmp_path, "s", "a", radius_m=15.0)
    assert s["corrected_signs"] == 1
