"""The NVDB cache (`fetch_to_cache`, `load_cache`) and `geoloc nvdb fetch`: offline reuse, refresh, and a failed
fetch that writes nothing and leaves the previous cache intact."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from geoloc import nvdb
from geoloc.errors import InputError

try:
    from tests.nvdb_server import Faults, serve
except ImportError:
    from nvdb_server import Faults, serve

BBOX = (269000.0, 7039000.0, 272000.0, 7042000.0)


def objects(n=12, seed=1):
    rng = np.random.default_rng(seed)
    poles = pd.DataFrame(
        {
            "e_utm33": 270000 + rng.uniform(0, 1000, n),
            "n_utm33": 7040000 + rng.uniform(0, 1000, n),
            "h": rng.uniform(5, 30, n),
            "skiltnummer": ["362.50;808.105"] * n,
            "egengeometri": rng.random(n) < 0.5,
        }
    )
    return nvdb.build_v4_objects(poles)


def snapshot(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def client(url):
    return nvdb.NvdbClient(url, backoff_s=0.01, max_retries=1, timeout_s=5)


def test_fetch_writes_pages_query_and_signs(tmp_path):
    objs = objects()
    with serve(objects=objs) as url:
        info = nvdb.fetch_to_cache(client(url), tmp_path, bbox=BBOX, antall=5)
    assert not info["reused"] and info["n_objects"] == {"95": 12, "96": 24}
    q = json.loads((tmp_path / "query.json").read_text())
    assert q["complete"] and q["query"]["types"] == [95, 96] and q["query"]["srid"] == "5973"
    assert q["query"]["kartutsnitt"] == list(BBOX) and q["base_url"] == url and q["fetched_at"].endswith("Z")
    assert len(q["pages"]) == info["n_pages"] == 3 + 1 + 5 + 1
    for p in q["pages"]:
        raw = (tmp_path / p["file"]).read_bytes()
        page = json.loads(raw)
        assert page["metadata"]["returnert"] == p["returnert"] == len(page["objekter"])
        assert "kartutsnitt=" in p["url"] and len(p["x_request_id"]) == 32
    signs, q2 = nvdb.load_cache(tmp_path)
    assert q2 == q and len(signs) == 36 and list(signs.columns) == nvdb.SIGN_COLUMNS
    pd.testing.assert_frame_equal(signs, info["signs"], check_dtype=False)
    plates = signs[signs["type_id"] == 96]
    assert (plates["skiltnummer"].isin(["362.50", "808.105"])).all() and plates["parent_id"].notna().all()
    assert not any(p.name.endswith(".tmp") for p in tmp_path.rglob("*"))


def test_existing_cache_is_reused_offline_and_refresh_refetches(tmp_path):
    objs = objects()
    with serve(objects=objs) as url:
        nvdb.fetch_to_cache(client(url), tmp_path, bbox=BBOX)
    before = snapshot(tmp_path)
    # the server is gone: the same query is answered from the cache
    info = nvdb.fetch_to_cache(client(url), tmp_path, bbox=BBOX)
    assert info["reused"] and info["requests"] == 0 and len(info["signs"]) == 36
    assert snapshot(tmp_path) == before
    with serve(objects=objs[:3]) as url2:
        info = nvdb.fetch_to_cache(client(url2), tmp_path, bbox=BBOX, refresh=True)
        assert url2.state.count() == 4
    assert not info["reused"] and len(nvdb.load_cache(tmp_path)[0]) == 3
    assert len(list((tmp_path / "pages").iterdir())) == 1  # the old pages were removed


def test_a_failed_fetch_writes_nothing(tmp_path):
    objs = objects()
    for faults in (Faults(malformed_on=3), Faults(no_objekter_on=5), Faults(always_status=503, retry_after=None)):
        out = tmp_path / f"c{len(list(tmp_path.iterdir()))}"
        with serve(objects=objs, faults=faults) as url:
            with pytest.raises(nvdb.NvdbError):
                nvdb.fetch_to_cache(client(url), out, bbox=BBOX, antall=5)
        assert not (out / "signs.csv").exists() and not (out / "query.json").exists()
        assert not out.exists() or not any(out.rglob("*"))


def test_a_failed_refresh_keeps_the_previous_cache_intact(tmp_path):
    objs = objects()
    with serve(objects=objs) as url:
        nvdb.fetch_to_cache(client(url), tmp_path, bbox=BBOX, antall=5)
    before = snapshot(tmp_path)
    for faults in (Faults(malformed_on=7), Faults(no_objekter_on=2), Faults(repeat_cursor=True)):
        with serve(objects=objs, faults=faults) as url:
            with pytest.raises(nvdb.NvdbError):
                nvdb.fetch_to_cache(client(url), tmp_path, bbox=BBOX, antall=5, refresh=True)
        assert snapshot(tmp_path) == before
    assert len(nvdb.load_cache(tmp_path)[0]) == 36


def test_another_query_fetches_anew_and_no_bbox_needs_a_cache(tmp_path):
    objs = objects()
    with serve(objects=objs) as url:
        nvdb.fetch_to_cache(client(url), tmp_path, bbox=BBOX)
        small = (270000.0, 7040000.0, 270300.0, 7041000.0)
        info = nvdb.fetch_to_cache(client(url), tmp_path, bbox=small)
        assert not info["reused"] and 0 < len(info["signs"]) < 36
        assert nvdb.fetch_to_cache(client(url), tmp_path)["reused"]  # no bbox: whatever is cached
    with pytest.raises(InputError, match="no bounding box"):
        nvdb.fetch_to_cache(client(url), tmp_path / "empty")
    with pytest.raises(InputError, match="no NVDB cache"):
        nvdb.load_cache(tmp_path / "empty")


def test_signs_csv_out_of_step_is_rebuilt_from_the_pages(tmp_path):
    with serve(objects=objects()) as url:
        info = nvdb.fetch_to_cache(client(url), tmp_path, bbox=BBOX)
    (tmp_path / "signs.csv").write_text("nvdb_id\n1\n")  # as if a crash came between the two writes
    signs, _ = nvdb.load_cache(tmp_path)
    pd.testing.assert_frame_equal(signs, info["signs"], check_dtype=False)


def test_cli_nvdb_fetch_bbox_and_errors(tmp_path, capsys):
    from geoloc.cli import main

    out = tmp_path / "nvdb"
    with serve(objects=objects()) as url:
        rc = main(
            [
                "nvdb",
                "fetch",
                "--bbox",
                ",".join(map(str, BBOX)),
                "--base-url",
                url,
                "--out",
                str(out),
                "--contact",
                "a@b.no",
                "--page-size",
                "10",
            ]
        )
        assert rc == 0
        assert url.state.requests[0].headers["X-Kontaktperson"] == "a@b.no"
    err = capsys.readouterr().err
    assert "type 96 (Skiltplate) page 3" in err and "24 of type 96" in err
    assert len(nvdb.load_cache(out)[0]) == 36
    # offline, same query: reused
    assert main(["nvdb", "fetch", "--bbox", ",".join(map(str, BBOX)), "--base-url", url, "--out", str(out)]) == 0
    assert "from the cache" in capsys.readouterr().err
    # a failed fetch: one line, exit 2
    rc = main(
        [
            "nvdb",
            "fetch",
            "--bbox",
            ",".join(map(str, BBOX)),
            "--base-url",
            url,
            "--out",
            str(out),
            "--refresh",
            "--timeout",
            "1",
            "--retries",
            "1",
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("geoloc nvdb: error: ") and "connection failed" in err[-1]
    assert len(nvdb.load_cache(out)[0]) == 36
    for argv in (
        ["--bbox", "1,2,3"],
        ["--bbox", "0,0,1,1"],
        ["--bbox", "0,0,1,1", "--out", str(out), "--types", "95,x"],
    ):
        assert main(["nvdb", "fetch", *argv]) == 2
        line = capsys.readouterr().err.strip()
        assert line.count("\n") == 0 and "error" in line


def test_cli_nvdb_fetch_recording_bbox_from_track(tmp_path, capsys):
    from synth import synthetic_track

    from geoloc.cli import main
    from geoloc.track import write_track

    rec = tmp_path / "rec"
    rec.mkdir()
    track = synthetic_track(duration_s=10, lat0=63.4305, lon0=10.3951)
    write_track(track, rec / "track.csv")
    minE, minN, maxE, maxN = track.bbox_utm33(50.0)
    inside = pd.DataFrame(
        {
            "e_utm33": [(minE + maxE) / 2, maxE + 500],
            "n_utm33": [(minN + maxN) / 2, maxN],
            "skiltnummer": ["202", "206"],
        }
    )
    with serve(objects=nvdb.build_v4_objects(inside)) as url:
        assert main(["nvdb", "fetch", "--recording", str(rec), "--base-url", url]) == 0
        kart = url.state.requests[0].query["kartutsnitt"]
    assert [float(v) for v in kart.split(",")] == pytest.approx([minE, minN, maxE, maxN], abs=1e-3)
    signs, _ = nvdb.load_cache(rec / "nvdb")
    assert signs["skiltnummer"].tolist() == ["", "202"]
    assert main(["nvdb", "fetch", "--recording", str(tmp_path / "nope")]) == 2
    assert "not a folder" in capsys.readouterr().err


BROKEN_SERVERS = {
    "drip body": Faults(drip="body", drip_interval_s=0.2),
    "drip headers": Faults(drip="headers", drip_interval_s=0.2),
    "endless cursors": Faults(endless_cursors=True, report_antall=25),
    "gzip bomb": Faults(gzip_bomb_mb=200),
    "bad gzip": Faults(bad_gzip=True),
    "redirect loop": Faults(redirect="loop"),
    "redirect chain": Faults(redirect="chain"),
    "deep json": Faults(deep_json=100_000),
    "bad egenskaper": Faults(bad_egenskaper=True),
    "huge retry-after": Faults(always_status=429, retry_after="100000"),
}


@pytest.fixture(scope="module")
def cached(tmp_path_factory):
    out = tmp_path_factory.mktemp("cache") / "nvdb"
    with serve(objects=objects()) as url:
        nvdb.fetch_to_cache(client(url), out, bbox=BBOX, antall=5)
    return out


@pytest.mark.parametrize("kind", list(BROKEN_SERVERS))
def test_cli_fetch_from_a_broken_server_is_one_line_exit_2_and_keeps_the_cache(kind, cached, capsys):
    from geoloc.cli import main

    before = snapshot(cached)
    with serve(objects=objects(), faults=BROKEN_SERVERS[kind]) as url:
        argv = ["nvdb", "fetch", "--bbox", ",".join(map(str, BBOX)), "--base-url", url, "--out", str(cached)]
        rc = main([*argv, "--refresh", "--page-size", "10", "--deadline", "1", "--max-body-mb", "16"])
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]
    assert rc == 2 and "Traceback" not in err
    assert last.startswith("geoloc nvdb: error: http://127.0.0.1:") and "/vegobjekter/" in last
    assert snapshot(cached) == before
