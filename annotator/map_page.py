"""The live map page (folium, offline) and the GeoJSON layers it shows.

The page is built with folium following the verified offline recipe (`../shared/notes/viser.md`): `tiles=None`,
folium's CDN `default_js` / `default_css` cleared, and the vendored Leaflet 1.9.4 from `static/` loaded instead
(no jQuery: only folium's own popups use it, and this page makes its own). folium lays out the map, one
`FeatureGroup` per layer (so Leaflet's layer control toggles them), the optional tile layer (`tiles_url`, a
`{z}/{x}/{y}` template, with attribution) and the legend; the data arrives as GeoJSON from the side server
(`annotator.map_server`) and is drawn by our small script `static/geoloc/livemap.js`. The layers as they were when
the page was asked for come inside it (`initial_json`, a `<script type="application/json" id="geoloc-initial">`),
so the map is drawn as soon as the scripts have run; then the script polls `/api/version`, fetches only the layers
whose content changed and swaps the changed features in place, so the analyst's zoom and pan are never touched.
Clicking an estimate POSTs `/api/select`.

Nothing a person or a file wrote is put into the page's HTML: every text reaches the browser as JSON data (the first
layers in the page, too, in a non-executable JSON script element with `<`, `>` and `&` escaped) and the script
shows it with `textContent` (popups, tooltips, the legend, the downloads box), so `<script>` in a sign code or note
shows as text.

Layers (`LAYERS`, drawn bottom to top), and the builders the app calls to make them:

* `track`: `track_layer(lat, lon)`, the GNSS track, Douglas-Peucker simplified to 0.5 m for display;
* `vehicle`: `vehicle_layer(lat, lon, heading_deg, hfov_deg, azimuth_deg)`, the vehicle at the client's frame and
  the camera's field-of-view wedge (`geoloc.project.camera_view` and `fov_wedge_latlon`);
* `matches`: `matches_layer(match_df)`, NVDB record -> estimate lines labelled with the offset (rows of
  `geoloc.matching.match_estimates`);
* `nvdb`: `nvdb_layer(points)`, NVDB sign points (`geoloc.matching.sign_points`); `egengeometri: false` hollow, dashed;
* `truth`: `truth_layer(truth_df)`, CPOS truth points;
* `estimates`: `estimates_layer(fused_df, matches=None, selected_id=None)`, estimates with 1-sigma circles,
  coloured by review status.

Feature properties the script reads: `object_id` (estimates: the id posted on click), `review_status`, `sigma_m`,
`selected`, `n_obs`, `sign_code`, `kind`, `error_m`, `nvdb_offset_m`, `note`; `nvdb_id`, `egengeometri`; `offset_m`.
"""

from __future__ import annotations

import html
import json
import re
from collections.abc import Sequence

import numpy as np
import pandas as pd

from annotator.text import fmt_m
from geoloc import geodesy
from geoloc.export import estimates_geojson, jsonable, positions, simplify_track
from geoloc.project import fov_wedge_latlon
from geoloc.vocab import STATUS_LABELS

STATUS_COLORS = {"draft": "#8e44ad", "needs_review": "#e67e22", "confirmed": "#1e9e4a", "rejected": "#c0392b"}
COLORS = {"track": "#4a4f57", "vehicle": "#111111", "fov": "#f5b700", "truth": "#00a3a3", "nvdb": "#1f5fbf",
          "matches": "#6b4fa0", "selected": "#000000"}
# (key, name in the layer control), bottom to top
LAYERS = [("track", "GNSS track"), ("vehicle", "Vehicle and camera view"), ("matches", "NVDB -> estimate offsets"),
          ("nvdb", "NVDB sign points"), ("truth", "CPOS truth"), ("estimates", "Estimates (1-sigma circles)")]
LAYER_KEYS = tuple(k for k, _ in LAYERS)
CLIENT_ID_RE = re.compile(r"^[A-Za-z0-9_.:-]{1,64}$")
DEFAULT_CENTER = (63.4305, 10.3951)  # Trondheim
MAX_ZOOM = 22
POLL_MS = 400
LABEL_MIN_ZOOM = 17  # offset labels show from this zoom on
INITIAL_ID = "geoloc-initial"
TOKEN_SLOT = "geoloc-client-token-slot"  # where the map server puts a client's token into a page it keeps
INITIAL_SLOT = "geoloc-initial-data-slot"  # where it puts the client's first layers


def _fc(features: list) -> dict:
    return {"type": "FeatureCollection", "features": features}


def _point(lon, lat) -> dict:
    return {"type": "Point", "coordinates": [round(float(lon), 9), round(float(lat), 9)]}


# ------------------------------------------------------------------------------------------------- layers


def track_layer(lat, lon, tolerance_m: float = 0.5) -> dict:
    """The GNSS track as LineString features (one per part between gaps), simplified to `tolerance_m`."""
    parts = simplify_track(lat, lon, tolerance_m)
    n_in = int(np.isfinite(np.asarray(lat, float)).sum())
    feats = []
    for k, (la, lo) in enumerate(parts):
        if la.size < 2:
            continue
        coords = [[round(float(x), 8), round(float(y), 8)] for x, y in zip(lo, la, strict=True)]
        feats.append({"type": "Feature", "id": f"track:{k}", "geometry": {"type": "LineString", "coordinates": coords},
                      "properties": {"part": k, "n_points": n_in, "n_shown": len(coords)}})
    return _fc(feats)


def _wedge_ring(lat, lon, azimuth_deg, hfov_deg, range_m) -> list[list[float]]:
    """`geoloc.project.fov_wedge_latlon`'s arc closed at the camera as a counter-clockwise GeoJSON ring ([lon, lat]
    pairs, RFC 7946 winding)."""
    la, lo = fov_wedge_latlon(lat, lon, azimuth_deg, hfov_deg, range_m)
    arc = [[round(float(x), 9), round(float(y), 9)] for x, y in zip(lo, la, strict=True)]
    apex = [round(float(lon), 9), round(float(lat), 9)]
    return [apex] + arc[::-1] + [apex]  # the arc runs clockwise (azimuth grows): reversed for counter-clockwise


def vehicle_layer(lat, lon, heading_deg, hfov_deg=None, azimuth_deg=None, range_m=25.0, camera: str = "",
                  t_us: int | None = None, frame: int | None = None, label: str = "") -> dict:
    """The vehicle at a frame and, when `hfov_deg` is given, the camera's view wedge around the ground
    `azimuth_deg` of its optical axis (`geoloc.project.camera_view`'s; None: straight ahead, `heading_deg`)."""
    feats = []
    if hfov_deg is not None and np.isfinite(hfov_deg):
        az = float(heading_deg if azimuth_deg is None else azimuth_deg)
        feats.append({"type": "Feature", "id": "fov",
                      "geometry": {"type": "Polygon", "coordinates": [_wedge_ring(lat, lon, az, hfov_deg, range_m)]},
                      "properties": {"part": "fov", "camera": camera, "hfov_deg": jsonable(hfov_deg, 1)}})
    feats.append({"type": "Feature", "id": "vehicle", "geometry": _point(lon, lat),
                  "properties": {"part": "vehicle", "camera": camera, "heading_deg": jsonable(heading_deg, 1),
                                 "t_us": jsonable(t_us), "frame": jsonable(frame), "label": label}})
    return _fc(feats)


def estimates_layer(fused: pd.DataFrame, matches: pd.DataFrame | None = None, selected_id=None) -> dict:
    """Fused estimates (`geoloc.export.estimates_geojson`) with `nvdb_offset_m` from `matches` (rows of
    `geoloc.matching.match_estimates` with outcome `matched`) and `selected` set on `selected_id`."""
    df = fused
    if matches is not None and len(matches) and "offset_m" in matches.columns:
        m = matches[matches["outcome"] == "matched"] if "outcome" in matches.columns else matches
        # by the id as text of an integer: a match table with unmatched rows holds its ids as floats (3.0)
        off = dict(zip(map(_id_key, m["object_id"]), m["offset_m"].astype(float), strict=True))
        df = fused.assign(nvdb_offset_m=[off.get(_id_key(o), np.nan) for o in fused["object_id"]])
    fc = estimates_geojson(df)
    # the popup shows these texts, made from the unrounded values by the panel's own `fmt_m` (the GeoJSON's
    # values are rounded to mm: formatting those again would say 0.09 where the panel says 0.08)
    texts = {}
    for r in df.to_dict("records"):
        texts[_id_key(r.get("object_id"))] = {c: _m_text(r.get(c)) for c in ("sigma_m", "error_m", "nvdb_offset_m")}
    for f in fc["features"]:
        p = f["properties"]
        key = _id_key(p["object_id"])
        p["selected"] = selected_id is not None and key == _id_key(selected_id)
        p["texts"] = {**texts.get(key, {}),
                      "review_status": STATUS_LABELS.get(p.get("review_status"), p.get("review_status"))}
    return fc


def _id_key(v) -> str:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    return str(int(f)) if f.is_integer() else str(v)


def _m_text(v) -> str | None:
    s = fmt_m(v)
    return None if s == "–" else s + " m"


def truth_layer(truth: pd.DataFrame) -> dict:
    """CPOS truth points (`object_id` and `lat, lon` or `e_utm33, n_utm33`)."""
    lat, lon, e, n = positions(truth, "truth")
    feats = []
    recs = truth.to_dict("records")
    for i in np.flatnonzero(np.isfinite(lat) & np.isfinite(lon)):
        r = recs[i]
        props = {"object_id": jsonable(r.get("object_id")), "kind": jsonable(r.get("kind")),
                 "e_utm33": jsonable(e[i], 3), "n_utm33": jsonable(n[i], 3)}
        feats.append({"type": "Feature", "id": f"truth:{props['object_id']}", "geometry": _point(lon[i], lat[i]),
                      "properties": props})
    return _fc(feats)


def _codes_text(v) -> str:
    if isinstance(v, (list, tuple, set, frozenset)):
        return ", ".join(sorted(str(x) for x in v))
    v = jsonable(v)
    return "" if v is None else str(v)


def nvdb_layer(points: pd.DataFrame) -> dict:
    """NVDB sign points (`geoloc.matching.sign_points` rows: `nvdb_id, egengeometri, e_utm33, n_utm33,
    sign_codes`, or `lat, lon`)."""
    lat, lon, e, n = positions(points, "NVDB points")
    feats = []
    recs = points.to_dict("records")
    for i in np.flatnonzero(np.isfinite(lat) & np.isfinite(lon)):
        r = recs[i]
        eg = jsonable(r.get("egengeometri"))
        props = {"nvdb_id": jsonable(r.get("nvdb_id")), "type_id": jsonable(r.get("type_id")),
                 "sign_code": _codes_text(r.get("sign_codes", r.get("sign_code"))),
                 "egengeometri": None if eg is None else bool(eg),
                 "e_utm33": jsonable(e[i], 3), "n_utm33": jsonable(n[i], 3)}
        feats.append({"type": "Feature", "id": f"nvdb:{props['nvdb_id']}:{i}", "geometry": _point(lon[i], lat[i]),
                      "properties": props})
    return _fc(feats)


def matches_layer(matches: pd.DataFrame) -> dict:
    """Lines from each matched NVDB record to its estimate (`geoloc.matching.match_estimates` rows with
    `nvdb_e, nvdb_n, measured_e, measured_n, offset_m`)."""
    if matches is None or not len(matches):
        return _fc([])
    m = matches[matches["outcome"] == "matched"] if "outcome" in matches.columns else matches
    cols = ("nvdb_e", "nvdb_n", "measured_e", "measured_n")
    if not len(m) or not all(c in m.columns for c in cols):
        return _fc([])
    ne, nn, me, mn = (m[c].to_numpy(float) for c in cols)
    ok = np.isfinite(ne) & np.isfinite(nn) & np.isfinite(me) & np.isfinite(mn)
    la1, lo1 = geodesy.latlon_from_utm33(ne, nn)
    la2, lo2 = geodesy.latlon_from_utm33(me, mn)
    la1, lo1, la2, lo2 = (np.atleast_1d(a) for a in (la1, lo1, la2, lo2))
    recs = m.to_dict("records")
    feats = []
    for i in np.flatnonzero(ok):
        r = recs[i]
        props = {"object_id": jsonable(r.get("object_id")), "nvdb_id": jsonable(r.get("nvdb_id")),
                 "offset_m": jsonable(r.get("offset_m"), 3), "bearing_deg": jsonable(r.get("bearing_deg"), 1),
                 "exceeds": jsonable(r.get("exceeds")), "sign_code": jsonable(r.get("sign_code"))}
        geom = {"type": "LineString", "coordinates": [[round(float(lo1[i]), 9), round(float(la1[i]), 9)],
                                                      [round(float(lo2[i]), 9), round(float(la2[i]), 9)]]}
        feats.append({"type": "Feature", "id": f"match:{props['object_id']}:{props['nvdb_id']}", "geometry": geom,
                      "properties": props})
    return _fc(feats)


def layer_bounds(layers: dict) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """((south, west), (north, east)) of the track, else of every feature; None when there is nothing."""
    def coords(fc):
        out = []

        def walk(c):
            if isinstance(c, (list, tuple)) and c and isinstance(c[0], (int, float)):
                out.append(c[:2])
            elif isinstance(c, (list, tuple)):
                for x in c:
                    walk(x)
        for f in (fc or {}).get("features", []):
            g = f.get("geometry") or {}
            walk(g.get("coordinates", []))
        return out

    pts = coords(layers.get("track"))
    if not pts:
        pts = [p for fc in layers.values() for p in coords(fc)]
    if not pts:
        return None
    a = np.asarray(pts, float)
    a = a[np.isfinite(a).all(axis=1)]
    if not a.size:
        return None
    return (float(a[:, 1].min()), float(a[:, 0].min())), (float(a[:, 1].max()), float(a[:, 0].max()))


# --------------------------------------------------------------------------------------------------- page


def legend_entries() -> list[dict]:
    """What the legend shows: [{"label", "kind" (dot|ring|line|dashed|area|hollow), "color"}]."""
    out = [{"label": f"estimate: {STATUS_LABELS[s]}", "kind": "dot", "color": c} for s, c in STATUS_COLORS.items()]
    out += [
        {"label": "1-sigma circle", "kind": "ring", "color": "#777777"},
        {"label": "CPOS truth", "kind": "ring", "color": COLORS["truth"]},
        {"label": "NVDB sign point", "kind": "dot", "color": COLORS["nvdb"]},
        {"label": "NVDB, egengeometri: false", "kind": "hollow", "color": COLORS["nvdb"]},
        {"label": "NVDB -> estimate (offset)", "kind": "dashed", "color": COLORS["matches"]},
        {"label": "GNSS track", "kind": "line", "color": COLORS["track"]},
        {"label": "vehicle + camera view", "kind": "area", "color": COLORS["fov"]},
    ]
    return out


def _legend_html() -> str:
    rows = []
    for e in legend_entries():
        rows.append(f'<li><span class="geoloc-swatch geoloc-swatch-{html.escape(e["kind"])}" '
                    f'style="--c:{html.escape(e["color"])}"></span>{html.escape(e["label"])}</li>')
    return ('<details class="geoloc-legend" id="geoloc-legend" open><summary>Legend</summary><ul>'
            + "".join(rows) + "</ul></details>")


def script_json_bytes(data: bytes) -> bytes:
    """JSON text (bytes) made safe inside a <script> element: `<`, `>` and `&` can only stand inside its strings,
    where the escapes mean the same characters."""
    return data.replace(b"<", b"\\u003c").replace(b">", b"\\u003e").replace(b"&", b"\\u0026")


def _script_json(obj) -> str:
    """JSON safe inside a <script> element."""
    s = json.dumps(obj, ensure_ascii=True, allow_nan=False, separators=(",", ":"))
    return script_json_bytes(s.encode("ascii")).decode("ascii")


def check_tiles_url(url: str | None) -> str | None:
    """A tile URL template must be http(s) with {z}, {x} and {y} (and no quotes or angle brackets)."""
    if url is None or url == "":
        return None
    if not re.match(r"^https?://[^\s\"'<>`]+$", url) or not all(k in url for k in ("{z}", "{x}", "{y}")):
        raise ValueError(f"tile URL template must be http(s)://... with {{z}}, {{x}} and {{y}}: {url!r}")
    return url


def build_map_page(client_id: str | None = None, *, static_prefix: str = "/static", api_prefix: str = "/api",
                   download_prefix: str = "/download", tiles_url: str | None = None,
                   tiles_attribution: str | None = None, tiles_max_native_zoom: int = 18,
                   bounds=None, downloads: Sequence[tuple[str, str]] = (), poll_ms: int = POLL_MS,
                   title: str = "geoloc map", initial_json: str | None = None) -> str:
    """The map page's HTML. `client_id` (checked against `CLIENT_ID_RE`) goes with every API call so selections
    reach the right analyst; `bounds` ((south, west), (north, east)) is the first view (else the first data);
    `downloads` [(name, label)] are listed as links to `download_prefix/<name>`; `initial_json` (made safe with
    `script_json_bytes`, or a slot the caller fills so) is {"focus": ..., "layers": /api/layers.geojson's answer},
    drawn at once."""
    import folium
    from branca.element import CssLink, Element, JavascriptLink

    if client_id is not None and not CLIENT_ID_RE.match(str(client_id)):
        raise ValueError(f"bad client id {client_id!r}")
    tiles_url = check_tiles_url(tiles_url)
    center = DEFAULT_CENTER
    if bounds is not None:
        (s, w), (n, e) = bounds
        center = ((s + n) / 2, (w + e) / 2)
    m = folium.Map(location=list(center), zoom_start=17, tiles=None, control_scale=True, maxZoom=MAX_ZOOM,
                   zoomSnap=0.25, zoomDelta=0.5)
    m.default_js = []
    m.default_css = []
    # folium >= 1.0 inlines a glyphicons stylesheet whose fonts come from a CDN; it serves Awesome Markers only,
    # which this page does not use, so it is left out (older folium has no such attribute: setting it is harmless)
    m.glyphicons_css = ""
    root = m.get_root()
    root.title = html.escape(title)
    head = root.header
    head.add_child(Element('<link rel="icon" href="data:,">'), name="geoloc_icon")
    head.add_child(CssLink(f"{static_prefix}/leaflet/leaflet.css"), name="leaflet_css")
    head.add_child(CssLink(f"{static_prefix}/geoloc/livemap.css"), name="geoloc_css")
    head.add_child(JavascriptLink(f"{static_prefix}/leaflet/leaflet.js"), name="leaflet")
    head.add_child(JavascriptLink(f"{static_prefix}/geoloc/livemap.js"), name="geoloc_js")
    if initial_json is not None:
        head.add_child(Element(f'<script type="application/json" id="{INITIAL_ID}">{initial_json}</script>'),
                       name="geoloc_initial")
    if tiles_url:
        attribution = html.escape(tiles_attribution or "map tiles")
        folium.TileLayer(tiles=tiles_url, attr=attribution, name="background", max_zoom=MAX_ZOOM,
                         max_native_zoom=int(tiles_max_native_zoom), overlay=False, control=False).add_to(m)
    groups = {}
    for key, name in LAYERS:
        groups[key] = folium.FeatureGroup(name=name, show=True).add_to(m)
    folium.LayerControl(collapsed=True, position="topright").add_to(m)
    root.html.add_child(Element(_legend_html()), name="geoloc_legend")
    cfg = {
        "client": client_id, "api": api_prefix, "download": download_prefix, "pollMs": int(poll_ms),
        "bounds": None if bounds is None else [[float(v) for v in bounds[0]], [float(v) for v in bounds[1]]],
        "fitOnData": bounds is None, "statusColors": STATUS_COLORS, "statusLabels": STATUS_LABELS,
        "colors": COLORS, "labelMinZoom": LABEL_MIN_ZOOM, "order": list(LAYER_KEYS),
        "downloads": [{"name": n, "label": lbl} for n, lbl in downloads],
    }
    m.add_child(_LiveScript(m.get_name(), {k: g.get_name() for k, g in groups.items()}, cfg), name="geoloc_live")
    return root.render()


def _live_script_class():
    from branca.element import MacroElement
    from jinja2 import Template

    class LiveScript(MacroElement):
        """Starts livemap.js once folium's map and feature groups exist (the last child of the map)."""

        _template = Template("{% macro script(this, kwargs) %}\nGeolocLiveMap.start({{ this.map_var }}, "
                             "{{ this.groups_js }}, {{ this.cfg_js }});\n{% endmacro %}")

        def __init__(self, map_var: str, groups: dict[str, str], cfg: dict):
            super().__init__()
            self._name = "GeolocLiveMap"
            self.map_var = map_var
            self.groups_js = "{" + ", ".join(f"{_script_json(k)}: {v}" for k, v in groups.items()) + "}"
            self.cfg_js = _script_json(cfg)

    return LiveScript


def _LiveScript(map_var: str, groups: dict[str, str], cfg: dict):  # noqa: N802 - reads like the class it makes
    for v in [map_var, *groups.values()]:
        if not re.match(r"^[A-Za-z_][A-Za-z0-9_]*$", v):
            raise ValueError(f"unexpected folium variable name {v!r}")
    return _live_script_class()(map_var, groups, cfg)
