"""The offline NVDB cache folder: fetch once, then read the same signs again without the network.

`fetch_to_cache(client, out_dir, types, bbox)` fetches everything into memory first, then writes the
raw pages (one JSON file per page, verbatim), `signs.csv` and last `query.json` (the query, base URL, fetch
time and page list), each atomically; a failed fetch writes nothing and leaves the previous cache as it was.
Without `refresh` a complete cache for the same query is reused offline. `load_cache(dir)` reads it back.

Layout: `pages/<fetch id>/<type>_<n>.json` (the API's answers, byte for byte), `signs.csv` (`parse_objects`'s
table; `read_signs_csv` reads it back with the same dtypes) and `query.json` (`CACHE_FORMAT`; the page list with
each page's sha256, and the sha256 of signs.csv). Page folders of earlier fetches are removed once query.json
names the new one.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from geoloc.errors import InputError
from geoloc.io import atomic_write_bytes, atomic_write_text
from geoloc.nvdb.client import DEFAULT_INKLUDER, NvdbClient, Page, check_page, first_line, utc_now_iso
from geoloc.nvdb.parse import SIGN_COLUMNS, link_relations, parse_objects, split_ids
from geoloc.nvdb.schema import DEFAULT_SRID
from geoloc.vocab import TYPE_SKILTPLATE, TYPE_SKILTPUNKT

CACHE_FORMAT = "geoloc-nvdb-cache/1"


def read_signs_csv(path: str | Path) -> pd.DataFrame:
    """Read a `signs.csv` written by `fetch_to_cache` back into the `parse_objects` dtypes."""
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", str(path))
    text_cols = ["sist_modifisert", "skiltnummer", "tekst", "ansiktsside", "child_ids", "egengeometri"]
    try:
        df = pd.read_csv(
            path,
            dtype={c: str for c in text_cols},
            keep_default_na=False,
            na_values={"e_utm33": [""], "n_utm33": [""], "h": [""], "lat": [""], "lon": [""]},
        )
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise InputError(f"not a readable CSV ({str(exc).splitlines()[0]})", str(path)) from None
    missing = [c for c in SIGN_COLUMNS if c not in df.columns]
    if missing:
        raise InputError(f"missing column(s) {', '.join(missing)}; not a geoloc signs.csv", str(path))
    out = pd.DataFrame(index=df.index)
    try:
        out["nvdb_id"] = df["nvdb_id"].astype(np.int64)
        out["type_id"] = df["type_id"].astype(np.int64)
        out["versjon"] = pd.to_numeric(df["versjon"].replace("", np.nan)).astype("Int64")
        out["sist_modifisert"] = df["sist_modifisert"].astype(str)
        eg = df["egengeometri"].str.strip().str.lower().map({"true": True, "false": False, "": None})
        out["egengeometri"] = pd.array(eg.tolist(), dtype="boolean")
        for c in ("e_utm33", "n_utm33", "h", "lat", "lon"):
            out[c] = pd.to_numeric(df[c]).astype(float)
        for c in ("skiltnummer", "tekst", "ansiktsside"):
            out[c] = df[c].astype(str)
        out["parent_id"] = pd.to_numeric(df["parent_id"].replace("", np.nan)).astype("Int64")
        out["child_ids"] = df["child_ids"].astype(str)
    except (ValueError, TypeError) as exc:
        raise InputError(f"bad value ({exc})", str(path)) from None
    return out



def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _query_dict(types, bbox, srid, inkluder) -> dict:
    return {
        "types": [int(t) for t in types],
        "kartutsnitt": None if bbox is None else [round(float(v), 3) for v in bbox],
        "srid": str(srid),
        "inkluder": inkluder,
    }


def read_query(out_dir: str | Path) -> dict | None:
    """The cache's query.json, or None when there is none or it is unreadable."""
    p = Path(out_dir) / "query.json"
    try:
        q = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return q if isinstance(q, dict) and q.get("format") == CACHE_FORMAT else None


def _cache_is_complete(out_dir: Path, q: dict | None) -> bool:
    if not q or not q.get("complete"):
        return False
    return all((out_dir / p["file"]).is_file() for p in q.get("pages", []))


def _signs_from_pages(out_dir: Path, q: dict) -> pd.DataFrame:
    by_type: dict[int, list[dict]] = {}
    for p in q["pages"]:
        f = out_dir / p["file"]
        try:
            data = json.loads(f.read_bytes())
        except (OSError, ValueError, RecursionError) as exc:
            raise InputError(f"cached page is unreadable ({first_line(exc)})", str(f)) from None
        by_type.setdefault(int(p["type_id"]), []).extend(check_page(data, str(f), p["file"]))
    frames = [parse_objects(objs, type_id=t, source=str(out_dir)) for t, objs in by_type.items()]
    return _merge_types(frames)


def _merge_types(frames: list[pd.DataFrame]) -> pd.DataFrame:
    frames = [f for f in frames if len(f)]
    if not frames:
        return parse_objects([])
    df = pd.concat(frames, ignore_index=True)
    # Relations across types (plates' parents, points' children) are only known once both are in one table.
    kids = [split_ids(c) for c in df["child_ids"]]
    link_relations(df, kids)
    return df


def load_cache(out_dir: str | Path) -> tuple[pd.DataFrame, dict | None]:
    """(signs DataFrame, query.json dict or None) from a cache folder; re-parses the pages if needed."""
    out_dir = Path(out_dir)
    q = read_query(out_dir)
    signs = out_dir / "signs.csv"
    if q is not None and _cache_is_complete(out_dir, q):
        meta = q.get("signs_csv") or {}
        if signs.is_file() and meta.get("sha256") == _sha256(signs.read_bytes()):
            return read_signs_csv(signs), q
        return _signs_from_pages(out_dir, q), q
    if signs.is_file():
        return read_signs_csv(signs), q
    raise InputError(
        "no NVDB cache here (no complete query.json and no signs.csv); run `geoloc nvdb fetch` first",
        str(out_dir),
    )


def fetch_to_cache(
    client: NvdbClient,
    out_dir: str | Path,
    types: Sequence[int] = (TYPE_SKILTPUNKT, TYPE_SKILTPLATE),
    bbox: Sequence[float] | None = None,
    refresh: bool = False,
    srid: int | str = DEFAULT_SRID,
    inkluder: str = DEFAULT_INKLUDER,
    antall: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Fetch `types` in `bbox` into the cache folder `out_dir` (see the module docstring); returns a summary.

    Summary keys: `reused` (bool), `out_dir`, `signs` (the DataFrame), `query` (the query.json dict),
    `n_objects` {type: count}, `n_pages`, `requests`, `seconds`.
    """
    out_dir = Path(out_dir)
    types = [int(t) for t in types]
    if not types:
        raise InputError("no object types to fetch", "--types")
    want = _query_dict(types, bbox, srid, inkluder)
    reused = None if refresh else _reuse(out_dir, want, bbox is None, progress)
    if reused is not None:
        return reused
    if bbox is None:
        raise InputError("no bounding box given and no cache to reuse", str(out_dir))

    t0 = time.perf_counter()
    sent0 = client.requests_sent
    fetched_at = utc_now_iso()
    pages: list[Page] = []
    frames = []
    for t in types:
        tp = list(client.iter_pages(t, bbox, srid, inkluder, antall, progress=progress))
        pages.extend(tp)
        frames.append(parse_objects([o for p in tp for o in p.objects], type_id=t, source=client.objects_url(t)))
    signs = _merge_types(frames)
    # Everything is in memory and parsed: only now is anything written.
    q = _write_cache(out_dir, client, want, fetched_at, pages, signs)
    return {
        "reused": False,
        "out_dir": out_dir,
        "signs": signs,
        "query": q,
        "n_objects": q["n_objects"],
        "n_pages": len(pages),
        "requests": client.requests_sent - sent0,
        "seconds": time.perf_counter() - t0,
    }


def _reuse(out_dir: Path, want: dict, no_bbox: bool, progress) -> dict | None:
    """The summary of the complete cache in `out_dir` when it answers `want` (any box when none is given)."""
    old = read_query(out_dir)
    if not _cache_is_complete(out_dir, old):
        return None
    if not (old["query"] == want or (no_bbox and old["query"]["types"] == want["types"])):
        if progress:
            progress(f"nvdb: the cache in {out_dir} is for another query; fetching anew")
        return None
    signs, q = load_cache(out_dir)
    if progress:
        progress(f"nvdb: using the cache in {out_dir} (fetched {q['fetched_at']}); --refresh refetches")
    return {
        "reused": True,
        "out_dir": out_dir,
        "signs": signs,
        "query": q,
        "n_objects": q.get("n_objects", {}),
        "n_pages": len(q["pages"]),
        "requests": 0,
        "seconds": 0.0,
    }


def _write_cache(out_dir: Path, client: NvdbClient, want: dict, fetched_at: str, pages: list[Page], signs) -> dict:
    """Write the pages into a fresh folder, then signs.csv, then query.json (the commit); returns query.json's dict."""
    fetch_id = fetched_at.replace(":", "").replace("-", "") + "-" + uuid.uuid4().hex[:6]
    page_meta = []
    counters: dict[int, int] = {}
    for p in pages:
        counters[p.type_id] = counters.get(p.type_id, 0) + 1
        rel = f"pages/{fetch_id}/{p.type_id}_{counters[p.type_id]:04d}.json"
        atomic_write_bytes(out_dir / rel, p.body)
        page_meta.append(
            {
                "file": rel,
                "type_id": p.type_id,
                "url": p.url,
                "returnert": len(p.objects),
                "fetched_at": p.fetched_at,
                "x_request_id": p.request_id,
                "sha256": _sha256(p.body),
            }
        )
    csv_text = signs.to_csv(index=False, lineterminator="\n")
    atomic_write_text(out_dir / "signs.csv", csv_text)
    q = {
        "format": CACHE_FORMAT,
        "query": want,
        "base_url": client.base_url,
        "x_client": client.x_client,
        "x_client_session": client.session_id,
        "fetched_at": fetched_at,
        "complete": True,
        "n_objects": {str(t): int((signs["type_id"] == t).sum()) for t in want["types"]},
        "pages": page_meta,
        "signs_csv": {"file": "signs.csv", "rows": len(signs), "sha256": _sha256(csv_text.encode("utf-8"))},
        "note": "heights are NN2000 (EPSG:5973); positions EPSG:25833; pages are the API's answers verbatim",
    }
    atomic_write_text(out_dir / "query.json", json.dumps(q, indent=2, ensure_ascii=False) + "\n")
    # Old page folders (earlier fetches, crashed attempts) are no longer referenced.
    for d in (out_dir / "pages").iterdir():
        if d.is_dir() and d.name != fetch_id:
            shutil.rmtree(d, ignore_errors=True)
    return q
