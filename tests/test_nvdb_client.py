"""The NVDB API Les V4 client against the local fake server (127.0.0.1 only): paging, faults, headers, rate."""

from __future__ import annotations

import json
import re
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
        slept = []
        c = fast_client(url, notify=notes.append, sleep=slept.append)
        got = c.fetch_objects(95)
        assert url.state.count() == 4  # two 429s, the page, the end page
    assert len(got) == 4
    assert c.retries == 2 and len(notes) == 2 and "429" in notes[0]
    # waited the Retry-After (1 s, plus at most 10 % of the 0.01 s backoff as jitter) before each retry, no more
    assert len(slept) == 2 and all(1.0 <= s <= 1.001 for s in slept)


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
        with pytest.raises(nvdb.NvdbError, match=r"no answer within the 0.3 s timeout"):
            c.fetch_objects(95)  # waiting the 1.5 s out would have got the answer: no error
        assert url.state.count() == 2  # the first attempt and its one retry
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


def test_rate_limit_never_above_40_in_any_second():
    # the moments the limiter lets each request go (real clock), counted in every 1 s window; no bound on the total
    # time (that is a benchmark). Not the server's arrival times: on a loaded machine a request sent in time can be
    # handled late and bunch up with the next second's, which says nothing about the client.
    objs = nvdb.build_v4_objects(poles(90, codes=""))  # 90 points, no plates
    slept = []
    with serve(objects=objs) as url:
        c = fast_client(url, sleep=slept.append)
        sent = []
        real_acquire = c.limiter.acquire

        def acquire():
            waited = real_acquire()
            sent.append(c.limiter._times[-1])  # the moment the limiter granted this request
            return waited

        c.limiter.acquire = acquire
        got = c.fetch_objects(95, antall=1)
        n_arrived = len(url.state.times())
    assert len(got) == 90 and len(sent) == n_arrived == 91
    assert max_in_window(sent, 1.0) <= 40
    assert c.retries == 0 and slept == []  # the client's own waits (retries) never came into it


def test_the_client_waits_only_for_the_rate_limit_and_only_when_the_window_is_full():
    # the client's limiter on a fake clock that only its waits move: 91 requests at 40 per (1 s + 20 ms margin)
    now = [0.0]
    waits = []

    def sleep(s):
        waits.append(s)
        now[0] += s

    objs = nvdb.build_v4_objects(poles(90, codes=""))
    with serve(objects=objs) as url:
        c = fast_client(url, sleep=lambda s: pytest.fail(f"the client slept {s} s outside the rate limiter"))
        c.limiter = nvdb.RateLimiter(40, 1.0, clock=lambda: now[0], sleep=sleep)
        stamps = []
        real_acquire = c.limiter.acquire

        def acquire():
            waited = real_acquire()
            stamps.append(now[0])
            return waited

        c.limiter.acquire = acquire
        assert len(c.fetch_objects(95, antall=1)) == 90
        assert url.state.count() == 91
    assert waits == pytest.approx([1.02, 1.02])  # request 41 and request 81 wait for a free slot, nothing else
    assert stamps == pytest.approx([0.0] * 40 + [1.02] * 40 + [2.04] * 11)  # 40 at once: the allowance is used
    assert max_in_window(stamps, 1.02) == 40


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
    assert nvdb.client._parse_retry_after("2") == 2.0
    assert nvdb.client._parse_retry_after("0.5") == 0.5
    assert nvdb.client._parse_retry_after(None) is None and nvdb.client._parse_retry_after("soon") is None
    import email.utils

    later = email.utils.formatdate(time.time() + 30, usegmt=True)
    assert 25 <= nvdb.client._parse_retry_after(later) <= 31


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


# ---------------------------------------------------------------- bounds: broken and hostile servers


SMALL_BOX = (270000.0, 7040000.0, 271000.0, 7041000.0)  # 1 km2


@pytest.mark.parametrize("where", ["body", "headers"])
def test_a_dripping_server_ends_at_the_total_deadline(where):
    # one byte every 0.2 s never trips the 5 s per-read timeout; the 1 s deadline for the whole request does
    objs = nvdb.build_v4_objects(poles(4))
    with serve(objects=objs, faults=Faults(drip=where, drip_interval_s=0.2)) as url:
        c = fast_client(url, deadline_s=1.0)
        with pytest.raises(nvdb.NvdbError, match=r"no complete answer within the 1 s deadline") as ei:
            c.fetch_objects(96)
        assert url.state.count() == 1  # not retried
    assert "/vegobjekter/api/v4/vegobjekter/96" in str(ei.value) and ei.value.url.startswith(url)


def test_endless_cursors_stop_at_the_page_budget_from_the_box():
    with serve(objects=nvdb.build_v4_objects(poles(3)), faults=Faults(endless_cursors=True)) as url:
        c = fast_client(url, objects_per_km2=40, min_objects=20)
        with pytest.raises(nvdb.NvdbError, match=r"more than 40, the budget derived from the 1 km2 kartutsnitt"):
            c.fetch_objects(96, kartutsnitt=SMALL_BOX, antall=10)
        assert url.state.count() == 5  # 50 objects > 40: stopped on page 5, not at 100,000 pages
    # one object a page while the page size is 10: the page count is what runs out (20 objects: 2 pages + end)
    with serve(objects=[], faults=Faults(endless_cursors=True, endless_page_objects=1)) as url:
        c = fast_client(url, objects_per_km2=1, min_objects=20)
        with pytest.raises(nvdb.NvdbError, match=r"new paging cursors: more than 3 pages \(3 objects\)"):
            c.fetch_objects(95, kartutsnitt=SMALL_BOX, antall=10)
        assert url.state.count() == 3


def test_endless_cursors_stop_at_the_count_the_server_reported():
    with serve(objects=[], faults=Faults(endless_cursors=True, report_antall=25)) as url:
        with pytest.raises(nvdb.NvdbError, match=r"from the 25 objects NVDB reported \(metadata.antall\)"):
            fast_client(url).fetch_objects(96, kartutsnitt=SMALL_BOX, antall=10)
        assert url.state.count() == 4  # 25 + one page of slack = 35 < 40


def test_the_page_budget_lets_an_honest_fetch_through():
    objs = nvdb.build_v4_objects(poles(30))  # 90 objects in the box, pages of 7
    with serve(objects=objs) as url:
        c = fast_client(url, objects_per_km2=30, min_objects=30)  # type 96 holds exactly 60
        assert len(c.fetch_objects(96, kartutsnitt=BBOX, antall=7)) == 60


def test_a_gzip_bomb_is_refused_at_the_body_cap():
    # 200 MB of zeros, about 200 KB on the wire, against a 16 MiB cap
    with serve(objects=[], faults=Faults(gzip_bomb_mb=200)) as url:
        assert len(url.state.bomb(200)) < 1_000_000
        c = fast_client(url, max_body_bytes=16 * 1024 * 1024)
        with pytest.raises(nvdb.NvdbError, match=r"larger than the 16 MiB cap on one \(decompressed\) body") as ei:
            c.fetch_objects(96)
        assert url.state.count() == 1
    assert ei.value.url.startswith(url)


def test_a_body_over_the_cap_without_compression_is_refused():
    objs = nvdb.build_v4_objects(poles(20))
    with serve(objects=objs) as url:
        with pytest.raises(nvdb.NvdbError, match=r"larger than the 0.0\d+ MiB cap"):
            fast_client(url, max_body_bytes=5000).fetch_objects(96)


def test_bad_gzip_is_a_clear_error_naming_the_url():
    with serve(objects=[], faults=Faults(bad_gzip=True)) as url:
        with pytest.raises(nvdb.NvdbError, match=r"not valid gzip data \(Content-Encoding gzip: .*X-REQUEST-ID") as ei:
            fast_client(url).fetch_objects(96)
    assert ei.value.url.startswith(url + "/vegobjekter/api/v4/vegobjekter/96")


def test_redirect_loop_and_endless_redirects_are_capped():
    with serve(objects=[], faults=Faults(redirect="loop")) as url:
        with pytest.raises(nvdb.NvdbError, match=r"redirect loop: after 2 redirect\(s\)") as ei:
            fast_client(url).fetch_objects(96)
        assert url.state.count() == 3
    assert ei.value.url.startswith(url) and ei.value.status == 302
    with serve(objects=[], faults=Faults(redirect="chain")) as url:
        with pytest.raises(nvdb.NvdbError, match=r"more than 3 redirects \(the last to .*hop=4\)"):
            fast_client(url, max_redirects=3).fetch_objects(96)
        assert url.state.count() == 4


def test_deeply_nested_json_is_a_clear_error():
    with serve(objects=[], faults=Faults(deep_json=100_000)) as url:
        with pytest.raises(nvdb.NvdbError, match=r"nested too deeply .*X-REQUEST-ID [0-9a-f]{32}") as ei:
            fast_client(url).fetch_objects(96)
    assert ei.value.url.startswith(url)


def test_a_page_with_egenskaper_not_a_list_is_refused():
    objs = nvdb.build_v4_objects(poles(3))
    with serve(objects=objs, faults=Faults(bad_egenskaper=True)) as url:
        with pytest.raises(nvdb.NvdbError, match=r"page 1 .*: object \d+ \(#1\): 'egenskaper' is a string, not a list"):
            fast_client(url).fetch_objects(96)


@pytest.mark.parametrize(
    "change, problem",
    [
        ({"metadata": []}, "'metadata' is a list, not an object"),
        ({"metadata": {"type": 96}}, "'metadata.type' is a int without an integer 'id'"),
        ({"metadata": {"versjon": "2"}}, "'metadata.versjon' is a string, not an integer"),
        ({"egenskaper": [1]}, "'egenskaper[0]' is a int, not an object with an integer 'id'"),
        ({"egenskaper": [{"id": 5530, "verdi": {"x": 1}}]}, "'egenskaper[0].verdi' is an object, not text"),
        ({"geometri": "POINT (1 2)"}, "'geometri' is a string, not an object"),
        ({"geometri": {"wkt": 5, "srid": 5973}}, "'geometri.wkt' is a int, not a string"),
        ({"geometri": {"wkt": "POINT (1 2)", "egengeometri": "ja"}}, "'geometri.egengeometri' is a string"),
        ({"relasjoner": {"foreldre": {"a": 1}}}, "'relasjoner.foreldre' is an object, not a list"),
        ({"relasjoner": {"barn": [{"vegobjekter": ["x"]}]}}, "'relasjoner.barn[0].vegobjekter' holds a string"),
    ],
)
def test_every_part_the_parser_reads_is_shape_checked(change, problem):
    o = dict(nvdb.build_v4_objects(poles(1))[1], **change)
    assert nvdb.parse.object_problem(o) == problem or nvdb.parse.object_problem(o).startswith(problem)
    with pytest.raises(InputError, match=re.escape(problem)):
        nvdb.parse_objects([o])
    page = {"objekter": [o], "metadata": {"returnert": 1}}
    with pytest.raises(nvdb.NvdbError, match=re.escape(problem)):
        nvdb.client.check_page(page, "http://x/", "page 1")


def test_a_huge_retry_after_is_not_waited_and_the_error_says_so():
    slept = []
    with serve(objects=[], faults=Faults(always_status=429, retry_after="100000")) as url:
        c = fast_client(url, sleep=slept.append)
        with pytest.raises(nvdb.NvdbError) as ei:
            c.fetch_objects(96)
        assert url.state.count() == 1
    assert slept == [] and ei.value.status == 429
    msg = str(ei.value)
    assert "Retry-After" in msg and "100000 s" in msg and "60 s retry wait budget" in msg and "HTTP 429" in msg


def test_the_total_wait_across_retries_is_capped():
    slept = []
    with serve(objects=[], faults=Faults(always_status=429, retry_after="1")) as url:
        c = fast_client(url, sleep=slept.append, retry_wait_s=2.5, max_retries=10)
        with pytest.raises(nvdb.NvdbError, match=r"more than the 0.\d s left of the 2.5 s retry wait budget"):
            c.fetch_objects(96)
        assert url.state.count() == 3  # waited about 1 s twice; a third wait would pass 2.5 s
    assert len(slept) == 2 and sum(slept) <= 2.5
    with serve(objects=[], faults=Faults(always_status=503, retry_after=None)) as url:
        slept.clear()
        c = fast_client(url, sleep=slept.append, backoff_s=1.0, retry_wait_s=2.0, max_retries=10)
        with pytest.raises(nvdb.NvdbError, match=r"the 2 s retry wait budget is used up"):
            c.fetch_objects(96)
    assert sum(slept) == pytest.approx(2.0) and len(slept) < 10


@pytest.mark.parametrize("bad", [10**4000, 2**63, 0, -5], ids=["4001 digits", "2**63", "0", "-5"])
def test_an_object_id_beyond_64_bits_ends_the_fetch_in_one_short_line(bad):
    """An NVDB id of thousands of digits is refused by the page check, its message cut short (the whole number
    printed was one line of as many characters), before any of it is converted or stored."""
    objs = nvdb.build_v4_objects(poles(2))
    objs[0]["id"] = bad
    page = {"objekter": objs, "metadata": {"returnert": len(objs), "sidestørrelse": 1000}}
    with serve(pages={96: [page]}) as url:
        with pytest.raises(nvdb.NvdbError, match=r"object #1 has the id .* not an NVDB id") as ei:
            fast_client(url).fetch_objects(96)
    assert len(str(ei.value)) < 400 and "\n" not in str(ei.value)


@pytest.mark.parametrize("raw", ['"' + "9" * 100_000 + '"', "9" * 100_000, "1e400", "1.5", "true"],
                         ids=["string of 100000 digits", "100000 digits", "1e400", "1.5", "true"])
def test_ids_that_are_no_nvdb_ids_are_input_errors_of_one_short_line(raw):
    o = nvdb.build_v4_objects(poles(1))[1]
    text = json.dumps({"objekter": [dict(o, id=0)], "metadata": {"returnert": 1}}).replace('"id": 0', f'"id": {raw}', 1)
    try:
        page = json.loads(text)
    except ValueError:  # more digits than Python reads: the client says the answer is not JSON (test_nvdb_client)
        assert raw == "9" * 100_000
        return
    with pytest.raises((InputError, nvdb.NvdbError)) as ei:
        nvdb.client.check_page(page, "http://x/", "page 1")
    with pytest.raises(InputError) as ei2:
        nvdb.parse_objects(page["objekter"])
    for e in (ei.value, ei2.value):
        assert len(str(e)) < 400 and "Traceback" not in str(e)
