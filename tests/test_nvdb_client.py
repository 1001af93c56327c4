"""The NVDB API Les V4 client against the local fake server (127.0.0.1 only): paging, faults, headers, rate."""

from __future__ import annotations

import time
import uuid
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import requests

from geoloc import nvdb
from geoloc.errors import InputError

try:
    from tests.nvdb_server import Faults, max_in_window, reference_pages, serve
except ImportError:  # pytest put tests/ itself on sys.path
    from nvdb_server import Faults, max_in_window, reference_pages, serve

REF = Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "nvdb"
BBOX = (269000.0, 7039000.0, 272000.0, 7042000.0)


def poles(n, seed=0, codes="362.50;808"):
    rng = np.random.default_rng(seed)
    return pd.DataFrame(
        {
            "e_utm33": 270000 + rng.uniform(0, 1000, n),
            "n_utm33": 7040000 + rng.uniform(0, 1000, n),
            "skiltnummer": [codes] * n,
            "egengeometri": [True, False] * (n // 2) + [True] * (n % 2),
        }
    )


def fast_client(url, **kw):
    kw.setdefault("backoff_s", 0.01)
    kw.setdefault("timeout_s", 5.0)
    return nvdb.NvdbClient(url, **kw)


def test_reference_pages_paging_to_the_end_page():
    pages = {96: reference_pages(REF, 96)}
    assert len(pages[96]) == 2
    with serve(pages=pages) as url:
        c = fast_client(url)
        got = c.fetch_pages(96, srid=4326)
        objs = [o for p in got for o in p.objects]
        reqs = url.state.requests
    assert len(objs) == 32 and len(got) == 2 and got[-1].objects == []
    assert len(reqs) == 2
    assert "start" not in reqs[0].query and reqs[1].query["start"] == "816864518:1"
    assert reqs[0].path == "/vegobjekter/api/v4/vegobjekter/96"
    assert reqs[0].query["srid"] == "4326" and reqs[0].query["inkluder"] == nvdb.DEFAULT_INKLUDER
    df = nvdb.parse_objects(objs)
    assert len(df) == 32 and (df["skiltnummer"] != "").all()


def test_objects_mode_kartutsnitt_and_paging_short_path():
    objs = nvdb.build_v4_objects(poles(30))
    sub = (270000.0, 7040000.0, 270500.0, 7041000.0)
    with serve(objects=objs) as url:
        got = fast_client(url + "/vegobjekter/api/v4").fetch_objects(96, kartutsnitt=sub, antall=7)
        n_req = url.state.count()
        reqs = url.state.requests
    df = nvdb.parse_objects(got)
    inside = (df["e_utm33"] <= 270500).all() and (df["e_utm33"] >= 270000).all()
    assert inside and len(df) > 0 and df["nvdb_id"].is_unique
    expected = int((poles(30)["e_utm33"] <= 270500).sum()) * 2
    assert len(df) == expected
    assert n_req == -(-expected // 7) + 1  # full pages + the end page
    assert reqs[0].query["kartutsnitt"] == "270000,7040000,270500,7041000"
    assert reqs[0].query["antall"] == "7"


def test_repeated_cursor_is_an_error_not_a_loop():
    objs = nvdb.build_v4_objects(poles(10))
    with serve(objects=objs, faults=Faults(repeat_cursor=True)) as url:
        with pytest.raises(nvdb.NvdbError, match="repeated the paging cursor"):
            fast_client(url).fetch_objects(96, antall=3)
        assert url.state.count() == 2


def test_429_burst_with_retry_after_is_recovered_and_honoured():
    objs = nvdb.build_v4_objects(poles(4))
    notes = []
    with serve(objects=objs, faults=Faults(status_first=[429, 429], retry_after="1")) as url:
        c = fast_client(url, notify=notes.append)
        t0 = time.monotonic()
        got = c.fetch_objects(95)
        dt = time.monotonic() - t0
        times = url.state.times()
    assert len(got) == 4
    assert c.retries == 2 and len(notes) == 2 and "429" in notes[0]
    assert times[1] - times[0] >= 1.0 and times[2] - times[1] >= 1.0  # waited the Retry-After each time
    assert dt < 4.0


def test_5xx_recovered_then_exhausted_with_a_clear_error():
    objs = nvdb.build_v4_objects(poles(4))
    with serve(objects=objs, faults=Faults(status_first=[502, 503, 504], retry_after=None)) as url:
        c = fast_client(url, max_retries=3)
        assert len(c.fetch_objects(95)) == 4
        assert c.retries == 3
    with serve(objects=objs, faults=Faults(always_status=503, retry_after=None)) as url:
        c = fast_client(url, max_retries=2)
        with pytest.raises(nvdb.NvdbError) as ei:
            c.fetch_objects(95)
        assert url.state.count() == 3
    msg = str(ei.value)
    assert "after 3 attempt(s)" in msg and "HTTP 503" in msg and "Service Unavailable" in msg
    assert "X-REQUEST-ID " in msg and "not given" not in msg
    assert isinstance(ei.value, InputError) and ei.value.status == 503 and len(ei.value.request_id) == 32
    assert "/vegobjekter/api/v4/vegobjekter/95" in msg  # names the request


def test_slow_answer_times_out_with_a_clear_error():
    objs = nvdb.build_v4_objects(poles(2))
    with serve(objects=objs, faults=Faults(slow_s=1.5)) as url:
        c = fast_client(url, timeout_s=0.3, max_retries=1)
        t0 = time.monotonic()
        with pytest.raises(nvdb.NvdbError, match=r"no answer within the 0.3 s timeout"):
            c.fetch_objects(95)
        assert time.monotonic() - t0 < 1.5
    # one slow answer only: recovered by the retry
    with serve(objects=objs, faults=Faults(slow_s=1.0, slow_requests={1})) as url:
        assert len(fast_client(url, timeout_s=0.3).fetch_objects(95)) == 2


def test_malformed_json_and_missing_objekter_are_clear_errors():
    objs = nvdb.build_v4_objects(poles(10))
    with serve(objects=objs, faults=Faults(malformed_on=2)) as url:
        with pytest.raises(nvdb.NvdbError, match=r"not valid JSON.*X-REQUEST-ID [0-9a-f]{32}"):
            fast_client(url).fetch_objects(96, antall=5)
    with serve(objects=objs, faults=Faults(no_objekter_on=1)) as url:
        with pytest.raises(nvdb.NvdbError, match=r"page 1 .*no 'objekter' list"):
            fast_client(url).fetch_objects(96)


def test_problem_detail_becomes_one_message_and_is_not_retried():
    with serve(objects=[]) as url:
        r = requests.get(url + "/vegobjekter/api/v4/vegobjekter/96", timeout=5)  # no X-Client
        assert r.status_code == 400 and r.json()["title"] == "Bad Request" and "X-REQUEST-ID" in r.headers
        c = fast_client(url)
        c.x_client = ""  # as if the header were missing
        with pytest.raises(nvdb.NvdbError) as ei:
            c.fetch_objects(96)
        assert url.state.count() == 2
    msg = str(ei.value)
    assert "HTTP 400 Bad Request: X-Client må være satt" in msg
    assert ei.value.status == 400 and ei.value.title == "Bad Request" and ei.value.request_id in msg
    assert msg.count("\n") == 0


def test_headers_sent():
    objs = nvdb.build_v4_objects(poles(6))
    with serve(objects=objs) as url:
        fast_client(url, contact="analyst@example.no").fetch_objects(96, antall=4)
        fast_client(url).fetch_objects(95)
        reqs = url.state.requests
    assert len(reqs) == 4 + 2
    for r in reqs:
        assert r.headers["X-Client"] == nvdb.DEFAULT_X_CLIENT
        assert r.headers["Accept"] == "application/json"
        uuid.UUID(r.headers["X-Client-Session"])
    assert len({r.headers["X-Client-Session"] for r in reqs}) == 1  # one per run
    assert reqs[0].headers["X-Client-Session"] == nvdb.RUN_SESSION_ID
    assert all(r.headers["X-Kontaktperson"] == "analyst@example.no" for r in reqs[:4])
    assert all("X-Kontaktperson" not in r.headers for r in reqs[4:])


def test_rate_limit_never_above_40_in_any_second_and_no_other_delay():
    objs = nvdb.build_v4_objects(poles(90, codes=""))  # 90 points, no plates
    with serve(objects=objs) as url:
        c = fast_client(url)
        t0 = time.monotonic()
        got = c.fetch_objects(95, antall=1)
        dt = time.monotonic() - t0
        times = url.state.times()
    assert len(got) == 90 and len(times) == 91
    assert max_in_window(times, 1.0) <= 40
    assert max_in_window(times, 1.0) >= 39  # it does use the allowance
    assert 2.0 <= dt < 2.8  # 91 requests: two full windows plus a little, nothing more


def test_rate_limiter_unit_with_a_fake_clock():
    now = [0.0]
    slept = []

    def sleep(s):
        slept.append(s)
        now[0] += s

    lim = nvdb.RateLimiter(3, 1.0, margin_s=0.0, clock=lambda: now[0], sleep=sleep)
    stamps = []
    for _ in range(7):
        lim.acquire()
        stamps.append(now[0])
        now[0] += 0.01
    assert stamps[:3] == pytest.approx([0.0, 0.01, 0.02])
    assert stamps[3] == pytest.approx(1.0) and stamps[6] == pytest.approx(2.0)
    assert max_in_window(stamps, 1.0) == 3


def test_retry_after_parsing():
    assert nvdb._parse_retry_after("2") == 2.0
    assert nvdb._parse_retry_after("0.5") == 0.5
    assert nvdb._parse_retry_after(None) is None and nvdb._parse_retry_after("soon") is None
    import email.utils

    later = email.utils.formatdate(time.time() + 30, usegmt=True)
    assert 25 <= nvdb._parse_retry_after(later) <= 31


def test_connection_refused_is_retried_then_a_clear_error():
    with serve(objects=[]) as url:
        pass  # closed: nothing listens there any more
    c = fast_client(url, max_retries=1)
    with pytest.raises(nvdb.NvdbError, match=r"after 2 attempt\(s\): connection failed"):
        c.fetch_objects(95)


def test_client_rejects_bad_settings():
    with pytest.raises(InputError):
        nvdb.NvdbClient("ftp://x")
    with pytest.raises(InputError):
        nvdb.NvdbClient("http://127.0.0.1:1", x_client=" ")
    with pytest.raises(InputError):
        nvdb.NvdbClient("http://127.0.0.1:1", timeout_s=0)
