"""Live-map benchmark: `python -m benchmarks.map [--objects 2000] [--minutes 30] [--updates 20]`.

Serves made-up session data (`tests/map_demo.py`'s `demo_layers`: a winding drive of `--minutes` at 10 Hz, `--objects`
signs with estimates, 1-sigma circles, CPOS truth, NVDB points and match lines) from the real side server
(`annotator.map_server.MapServer`) to headless Debian Chromium (Playwright, software rendering) and measures:

* server side: building the layers, serialising them, the size of the first and of an incremental response, and
  the page build;
* browser: page load until every object is drawn; then, `--updates` times, one object added (a click in the frame)
  and the vehicle moved: wall time from the provider's change to the object being on the map (includes the up to
  400 ms poll interval), and the time the page spends applying the update (`lastApplyMs`, JS main thread);
* smoothness: the time a zoom step and a pan take to render (until the next animation frame) with all objects.

No assertion: it prints figures (the target: map update after a click under 1 s end to end, no full redraw).
"""

from __future__ import annotations

import argparse
import copy
import json
import random
import statistics
import time
import urllib.parse
import urllib.request

from annotator import map_page
from annotator.map_server import InMemoryMapData, MapServer
from geoloc.export import geojson_bytes
from tests.map_demo import demo_layers

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def pct(values, q):
    v = sorted(values)
    return v[min(len(v) - 1, int(round(q / 100 * (len(v) - 1))))]


def main(argv=None) -> int:
    """The whole benchmark, read top to bottom as the module docstring lists it (one long script on purpose)."""
    p = argparse.ArgumentParser(prog="python -m benchmarks.map", description=__doc__.splitlines()[0])
    p.add_argument("--objects", type=int, default=2000)
    p.add_argument("--minutes", type=float, default=30.0)
    p.add_argument("--updates", type=int, default=20)
    a = p.parse_args(argv)

    t0 = time.perf_counter()
    layers = demo_layers(n_objects=a.objects, duration_s=a.minutes * 60.0, rate_hz=10.0)
    t_build = time.perf_counter() - t0
    n_track_in = layers["track"]["features"][0]["properties"]["n_points"]
    n_track_out = sum(len(f["geometry"]["coordinates"]) for f in layers["track"]["features"])
    t0 = time.perf_counter()
    sizes = {k: len(geojson_bytes(v)) for k, v in layers.items()}
    t_ser = time.perf_counter() - t0
    print(f"data: {a.objects} objects, {a.minutes:g} min track ({n_track_in} fixes -> {n_track_out} points "
          f"after Douglas-Peucker 0.5 m); layers built in {t_build * 1e3:.0f} ms, serialised in {t_ser * 1e3:.0f} ms")
    print("layer sizes: " + ", ".join(f"{k} {v / 1024:.0f} KiB" for k, v in sizes.items()))

    data = InMemoryMapData(layers)
    from playwright.sync_api import sync_playwright

    with MapServer(data) as srv, sync_playwright() as pw:
        token = srv.client_token("bench")  # what the page's ?client= carries (the server refuses a bare client id)
        t0 = time.perf_counter()
        page_html = urllib.request.urlopen(srv.map_url("bench")).read()
        t_page = time.perf_counter() - t0
        body = urllib.request.urlopen(srv.url + f"/api/layers.geojson?client={token}").read()
        known = ",".join(f"{k}:{v['hash']}" for k, v in json.loads(body)["layers"].items())
        print(f"server: page {len(page_html) / 1024:.0f} KiB in {t_page * 1e3:.0f} ms; first layers response "
              f"{len(body) / 1024:.0f} KiB")

        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        t0 = time.perf_counter()
        page.goto(srv.map_url("bench"))
        page.wait_for_function(f"() => window.geolocLiveMap && geolocLiveMap.count('estimates') === {a.objects}",
                               timeout=120_000, polling=50)
        t_load = time.perf_counter() - t0
        first_apply = page.evaluate("() => geolocLiveMap.lastApplyMs")
        n_paths = page.evaluate("() => document.querySelectorAll('path').length")
        print(f"browser: page load to all {a.objects} objects drawn {t_load:.2f} s (applying the first data "
              f"{first_apply:.0f} ms), {n_paths} SVG paths")

        est = layers["estimates"]
        f0 = est["features"][0]
        lon0, lat0 = f0["geometry"]["coordinates"]
        page.evaluate(f"() => geolocLiveMap.map.setView([{lat0}, {lon0}], 18, {{animate: false}})")
        page.wait_for_timeout(500)
        wall, apply, incr = [], [], []
        rng = random.Random(0)
        fc = copy.deepcopy(est)
        for i in range(a.updates):
            new = copy.deepcopy(f0)
            oid = 1_000_000 + i
            new["id"] = new["properties"]["object_id"] = oid
            new["geometry"]["coordinates"] = [lon0 + 0.00002 * (i + 1), lat0 + 0.00001 * (i + 1)]
            fc["features"].append(new)
            veh = map_page.vehicle_layer(lat0 - 0.0001 + 0.000005 * i, lon0, 30.0, hfov_deg=120.0)
            page.wait_for_timeout(rng.uniform(0, map_page.POLL_MS))  # land anywhere within the poll interval
            t0 = time.perf_counter()
            data.set_layer("vehicle", veh, client_id="bench")
            data.set_layer("estimates", {"type": "FeatureCollection", "features": list(fc["features"])})
            page.wait_for_function(f"() => geolocLiveMap.count('estimates') === {a.objects + i + 1}",
                                   timeout=10_000, polling=10)
            wall.append(time.perf_counter() - t0)
            apply.append(page.evaluate("() => geolocLiveMap.lastApplyMs"))
            res = urllib.request.urlopen(srv.url + f"/api/layers.geojson?client={token}&known="
                                         + urllib.parse.quote(known)).read()
            incr.append(len(res))
            known = ",".join(f"{k}:{v['hash']}" for k, v in json.loads(res)["layers"].items())
        print(f"update (one new object + the vehicle moved), {a.updates} times: visible after "
              f"median {statistics.median(wall) * 1e3:.0f} ms, p95 {pct(wall, 95) * 1e3:.0f} ms, "
              f"max {max(wall) * 1e3:.0f} ms (poll every {map_page.POLL_MS} ms); applying it in the page "
              f"median {statistics.median(apply):.0f} ms, p95 {pct(apply, 95):.0f} ms; "
              f"response {statistics.median(incr) / 1024:.1f} KiB (only the changed features)")

        # smoothness with everything drawn: a zoom step and a pan, until the next frame is painted
        js = """async (kind) => {
            const m = geolocLiveMap.map;
            const t0 = performance.now();
            if (kind === 'zoom') m.setZoom(m.getZoom() + 0.5, {animate: false});
            else m.panBy([300, 120], {animate: false});
            await new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)));
            return performance.now() - t0;
        }"""
        page.evaluate(f"() => geolocLiveMap.map.setView([{lat0}, {lon0}], 15, {{animate: false}})")
        page.wait_for_timeout(300)
        zooms = [page.evaluate(js, "zoom") for _ in range(6)]
        pans = [page.evaluate(js, "pan") for _ in range(6)]
        print(f"zoom step rendered in median {statistics.median(zooms):.0f} ms (max {max(zooms):.0f}); "
              f"pan in median {statistics.median(pans):.0f} ms (max {max(pans):.0f}) with all layers shown")
        browser.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
