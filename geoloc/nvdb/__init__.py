"""NVDB (Nasjonal vegdatabank) sign objects: read NVDB API Les V4, parse the signs, keep an offline cache.

One module per concept; every name below is re-exported here, so `from geoloc.nvdb import X` and `nvdb.X` work:

* `schema.py`: the V4 object model: type names, property and relation ids, default srid, unknown height.
* `client.py`: `NvdbClient` (paging, retries, rate limit and the bounds on every fetch: deadline, page budget,
  body cap, redirects), `NvdbError`, `RateLimiter`, `Page`, `format_bbox` / `parse_bbox`.
* `deadline.py`: the watchdog that ends one request at its total deadline (a server dripping bytes).
* `parse.py`: `parse_objects` -> the sign table (`SIGN_COLUMNS`); the shape checks, WKT points, srids, relations.
* `cache.py`: `fetch_to_cache`, `load_cache`: the offline cache folder (raw pages, signs.csv, query.json).
* `v4_pages.py`: V4 API pages made from a table (`build_v4_objects`, `paginate_v4`): for the simulator, the fake
  server and the benchmark.

Only `client.py` (through `deadline.py`) touches the network. Object types 95 / 96 are `geoloc.vocab`'s.
"""

from __future__ import annotations

from geoloc.nvdb.cache import CACHE_FORMAT, fetch_to_cache, load_cache, read_query, read_signs_csv
from geoloc.nvdb.client import (
    DEFAULT_BASE_URL,
    DEFAULT_DEADLINE_S,
    DEFAULT_INKLUDER,
    DEFAULT_MAX_BODY_BYTES,
    DEFAULT_MAX_PAGES,
    DEFAULT_MAX_REDIRECTS,
    DEFAULT_MIN_OBJECTS,
    DEFAULT_OBJECTS_PER_KM2,
    DEFAULT_RETRY_WAIT_S,
    DEFAULT_X_CLIENT,
    PAGE_SIZE_ASSUMED,
    RETRY_STATUSES,
    RUN_SESSION_ID,
    NvdbClient,
    NvdbError,
    Page,
    RateLimiter,
    format_bbox,
    parse_bbox,
)
from geoloc.nvdb.parse import SIGN_COLUMNS, parse_objects, parse_wkt_point, sign_code, split_ids
from geoloc.nvdb.schema import (
    DEFAULT_SRID,
    PROP_ANSIKTSSIDE,
    PROP_GEOM,
    PROP_SKILTNUMMER,
    PROP_TEKST,
    REL_SKILTPLATE,
    REL_SKILTPLATE_ASSOC,
    TYPE_NAMES,
    UNKNOWN_HEIGHT,
)
from geoloc.nvdb.v4_pages import build_v4_objects, paginate_v4
from geoloc.vocab import TYPE_SKILTPLATE, TYPE_SKILTPUNKT

__all__ = [
    "CACHE_FORMAT",
    "DEFAULT_BASE_URL",
    "DEFAULT_DEADLINE_S",
    "DEFAULT_INKLUDER",
    "DEFAULT_MAX_BODY_BYTES",
    "DEFAULT_MAX_PAGES",
    "DEFAULT_MAX_REDIRECTS",
    "DEFAULT_MIN_OBJECTS",
    "DEFAULT_OBJECTS_PER_KM2",
    "DEFAULT_RETRY_WAIT_S",
    "DEFAULT_SRID",
    "DEFAULT_X_CLIENT",
    "PAGE_SIZE_ASSUMED",
    "PROP_ANSIKTSSIDE",
    "PROP_GEOM",
    "PROP_SKILTNUMMER",
    "PROP_TEKST",
    "REL_SKILTPLATE",
    "REL_SKILTPLATE_ASSOC",
    "RETRY_STATUSES",
    "RUN_SESSION_ID",
    "SIGN_COLUMNS",
    "TYPE_NAMES",
    "TYPE_SKILTPLATE",
    "TYPE_SKILTPUNKT",
    "UNKNOWN_HEIGHT",
    "NvdbClient",
    "NvdbError",
    "Page",
    "RateLimiter",
    "build_v4_objects",
    "fetch_to_cache",
    "format_bbox",
    "load_cache",
    "paginate_v4",
    "parse_bbox",
    "parse_objects",
    "parse_wkt_point",
    "read_query",
    "read_signs_csv",
    "sign_code",
    "split_ids",
]
