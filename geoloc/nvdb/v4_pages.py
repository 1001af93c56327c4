"""V4 API pages made from a table: for the simulator, the fake server and the benchmark.

`build_v4_objects(signs)` turns a table of signs into real-looking NVDB API Les V4 objects (type 95 sign points
and type 96 plates linked by relation 220004, with `metadata`, `egenskaper` and `geometri` as the real API writes
them); `paginate_v4(objects, page_size, base_href)` cuts them into V4 pages, the end page included. Not used to
read NVDB: `geoloc.nvdb.parse` reads what these make exactly as it reads the real answers.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from geoloc import geodesy
from geoloc.errors import InputError
from geoloc.nvdb.client import DEFAULT_BASE_URL
from geoloc.nvdb.parse import split_ids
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
from geoloc.vocab import TYPE_SKILTPLATE, TYPE_SKILTPUNKT

_SIGN_NAMES = {
    "362": "Fartsgrense",
    "364": "Slutt på særskilt fartsgrense",
    "366": "Fartsgrensesone",
    "368": "Slutt på fartsgrensesone",
    "372": "Parkering forbudt",
    "202": "Vikeplikt",
    "206": "Stopp",
    "302": "Innkjøring forbudt",
    "502": "Rundkjøring",
    "516": "Gangfelt",
    "550": "Parkering",
    "108": "Ujevn veg",
    "142": "Barn",
    "600": "Serviceskilt",
    "808": "Underskilt",
    "906H": "Hindermarkering, hinder til høyre",
}


def _skiltnummer_value(code: str) -> str:
    code = str(code).strip()
    main = code.split(".")[0]
    if main == "362" and "." in code:
        return f"{code} - Fartsgrense {int(code.split('.')[1])} km/t"
    return f"{code} - {_SIGN_NAMES.get(code, _SIGN_NAMES.get(main, 'Skilt'))}"


def _wkt(e, n, h, srid: int) -> str:
    hv = UNKNOWN_HEIGHT if h is None or not np.isfinite(h) else float(h)
    if srid == 4326:
        lat, lon = geodesy.latlon_from_utm33(np.array([e], float), np.array([n], float))
        return f"POINT Z ({float(lat[0]):.8f} {float(lon[0]):.8f} {hv:.3f})"
    return f"POINT Z ({float(e):.3f} {float(n):.3f} {hv:.3f})"


def _codes_of(value) -> list[str]:
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return []
    if isinstance(value, list | tuple | set | frozenset):
        return [str(v).strip() for v in value if str(v).strip()]
    return [c.strip() for c in str(value).replace(",", ";").split(";") if c.strip()]


@dataclass
class _V4Builder:
    base_href: str
    srid: int
    sist_modifisert: str
    startdato: str
    out: list[dict] = field(default_factory=list)

    def obj(self, oid: int, tid: int, versjon: int, e, n, h, egen: bool, props: list[dict], rel: dict) -> dict:
        wkt = _wkt(e, n, h, self.srid)
        if egen:
            props = props + [
                {
                    "id": PROP_GEOM[tid],
                    "navn": "Geometri, punkt",
                    "egenskapstype": "Geometri",
                    "verdi": _wkt(e, n, h, DEFAULT_SRID),
                    "kvalitet": {
                        "datafangstmetode": "ukj",
                        "nøyaktighet": 100,
                        "synbarhet": 99,
                        "maksimaltAvvik": -1,
                    },
                }
            ]
        o = {
            "id": int(oid),
            "href": f"{self.base_href}/vegobjekter/{tid}/{int(oid)}/{int(versjon)}",
            "metadata": {
                "type": {"id": tid, "navn": TYPE_NAMES[tid]},
                "versjon": int(versjon),
                "startdato": self.startdato,
                "sist_modifisert": self.sist_modifisert,
            },
            "egenskaper": props,
            "geometri": {"wkt": wkt, "srid": self.srid, "egengeometri": bool(egen)},
            "relasjoner": rel,
        }
        self.out.append(o)
        return o


def _plate_props(code: str, tekst: str = "", ansiktsside: str = "") -> list[dict]:
    props = [
        {
            "id": PROP_SKILTNUMMER,
            "navn": "Skiltnummer",
            "egenskapstype": "Tekstenum",
            "verdi": _skiltnummer_value(code),
        }
    ]
    if tekst:
        props.append({"id": PROP_TEKST, "navn": "Tekst", "egenskapstype": "Tekst", "verdi": tekst})
    props.append(
        {
            "id": PROP_ANSIKTSSIDE,
            "navn": "Ansiktsside, rettet mot",
            "egenskapstype": "Tekstenum",
            "verdi": ansiktsside or "Trafikk med metreringsretning",
        }
    )
    return props


def _barn(ids: list[int]) -> dict:
    if not ids:
        return {}
    return {
        "barn": [
            {
                "listeid": REL_SKILTPLATE,
                "id": REL_SKILTPLATE_ASSOC,
                "type": {"id": TYPE_SKILTPLATE, "navn": "Skiltplate"},
                "vegobjekter": [int(i) for i in ids],
            }
        ]
    }


def _foreldre(pid) -> dict:
    if pid is None:
        return {}
    return {
        "foreldre": [
            {
                "listeid": REL_SKILTPLATE,
                "id": REL_SKILTPLATE,
                "type": {"id": TYPE_SKILTPUNKT, "navn": "Skiltpunkt"},
                "vegobjekter": [int(pid)],
            }
        ]
    }


def build_v4_objects(
    signs: pd.DataFrame,
    srid: int = DEFAULT_SRID,
    id_start: int = 900_000_001,
    base_href: str = DEFAULT_BASE_URL + "/vegobjekter/api/v4",
    sist_modifisert: str = "2024-05-02T10:15:00",
    startdato: str = "2015-06-01",
) -> list[dict]:
    """A table of signs -> real-looking NVDB V4 objects (dicts), for the fake server and the drive simulator.

    Two input shapes:
    * the `parse_objects` schema (has `type_id`): one object per row; plates link to `parent_id`.
    * one row per sign pole (no `type_id`): `e_utm33, n_utm33` (or `lat, lon`), optional `h`, `skiltnummer`
      (codes joined by ";" or a list), `egengeometri` (default True), `nvdb_id` (the point's id), `versjon`
      (default 1), `tekst`, `ansiktsside`, `plate_ids` (";"-joined). Each row becomes a type 95 point and one
      type 96 plate per code, linked by relation 220004; plates share the point's position and egengeometri.
    Ids are allocated from `id_start` where the table gives none. Geometry in `srid` (5973 or 4326).
    """
    if srid not in (5973, 4326):
        raise InputError(f"srid must be 5973 or 4326, not {srid}", "build_v4_objects")
    df = signs.reset_index(drop=True)
    if "e_utm33" not in df.columns or "n_utm33" not in df.columns:
        if "lat" in df.columns and "lon" in df.columns:
            e, n = geodesy.utm33_from_latlon(df["lat"].to_numpy(float), df["lon"].to_numpy(float))
            df = df.assign(e_utm33=e, n_utm33=n)
        else:
            raise InputError("signs need e_utm33, n_utm33 or lat, lon", "build_v4_objects")
    b = _V4Builder(base_href.rstrip("/"), srid, sist_modifisert, startdato)
    ids = _IdAllocator(df, id_start)
    if "type_id" in df.columns:
        _objects_from_table(df, b, ids)
    else:
        _objects_from_poles(df, b, ids)
    return b.out


class _IdAllocator:
    """New object ids from `id_start` upwards, skipping every id the table already uses (`nvdb_id`, `plate_ids`)."""

    def __init__(self, df: pd.DataFrame, id_start: int):
        self.used = set()
        for c in ("nvdb_id", "plate_ids"):
            if c in df.columns:
                for v in df[c]:
                    self.used.update(split_ids(v) if c == "plate_ids" else ([] if pd.isna(v) else [int(v)]))
        self.next = int(id_start)

    def new(self) -> int:
        while self.next in self.used:
            self.next += 1
        self.used.add(self.next)
        return self.next


def _get(row, col, default=None):
    """A row's value, `default` when the column is missing or the cell is empty (None / NaN / NA)."""
    v = row.get(col, default)
    if v is None or (not isinstance(v, list | tuple) and pd.isna(v)):
        return default
    return v


def _objects_from_table(df: pd.DataFrame, b: _V4Builder, alloc: _IdAllocator) -> None:
    """The `parse_objects` schema: one object per row; points list their plates (from both directions)."""
    kids: dict[int, list[int]] = {}
    ids = [int(v) if pd.notna(v) else alloc.new() for v in df.get("nvdb_id", pd.Series([None] * len(df)))]
    for k, row in df.iterrows():
        if int(row["type_id"]) == TYPE_SKILTPLATE and _get(row, "parent_id") is not None:
            kids.setdefault(int(row["parent_id"]), []).append(ids[k])
    for k, row in df.iterrows():
        tid = int(row["type_id"])
        if tid not in TYPE_NAMES:
            raise InputError(f"type_id {tid} is neither 95 nor 96", "build_v4_objects", f"row {k}")
        egen = bool(_get(row, "egengeometri", True))
        if tid == TYPE_SKILTPUNKT:
            ch = sorted(set(kids.get(ids[k], [])) | set(split_ids(_get(row, "child_ids", ""))))
            props, rel = [], _barn(ch)
        else:
            props = _plate_props(_get(row, "skiltnummer", ""), _get(row, "tekst", ""), _get(row, "ansiktsside", ""))
            rel = _foreldre(_get(row, "parent_id"))
        ver = int(_get(row, "versjon", 1))
        b.obj(ids[k], tid, ver, row["e_utm33"], row["n_utm33"], _get(row, "h"), egen, props, rel)


def _objects_from_poles(df: pd.DataFrame, b: _V4Builder, alloc: _IdAllocator) -> None:
    """One row per pole: a type 95 point and one type 96 plate per code, all at the point's position."""
    for _, row in df.iterrows():
        pid = int(_get(row, "nvdb_id")) if _get(row, "nvdb_id") is not None else alloc.new()
        codes = _codes_of(_get(row, "skiltnummer", ""))
        given = split_ids(_get(row, "plate_ids", ""))
        plate_ids = [given[i] if i < len(given) else alloc.new() for i in range(len(codes))]
        egen = bool(_get(row, "egengeometri", True))
        ver = int(_get(row, "versjon", 1))
        e, n, h = row["e_utm33"], row["n_utm33"], _get(row, "h")
        b.obj(pid, TYPE_SKILTPUNKT, ver, e, n, h, egen, [], _barn(plate_ids))
        tekst, face = _get(row, "tekst", ""), _get(row, "ansiktsside", "")
        for code, plid in zip(codes, plate_ids, strict=True):
            b.obj(plid, TYPE_SKILTPLATE, ver, e, n, h, egen, _plate_props(code, tekst, face), _foreldre(pid))


def paginate_v4(objects: Sequence[dict], page_size: int = 1000, base_href: str = "", query: str = "") -> list[dict]:
    """Cut objects into V4 pages: pages with `metadata.returnert/sidestørrelse/neste{start, href}`, then the
    V4 end page (no objects, `returnert` 0, the previous cursor repeated). The cursor is "<last id>:1"."""
    if page_size < 1:
        raise InputError(f"page size must be at least 1, not {page_size}", "paginate_v4")
    pages = []
    neste = None
    sep = "&" if query else ""
    for i in range(0, len(objects), page_size):
        chunk = list(objects[i : i + page_size])
        token = f"{chunk[-1]['id']}:1"
        neste = {"start": token, "href": f"{base_href}?{query}{sep}start={token}&antall={page_size}"}
        pages.append(
            {
                "objekter": chunk,
                "metadata": {"returnert": len(chunk), "sidestørrelse": page_size, "neste": dict(neste)},
            }
        )
    end = {"objekter": [], "metadata": {"returnert": 0, "sidestørrelse": page_size}}
    if neste is not None:
        end["metadata"]["neste"] = dict(neste)
    pages.append(end)
    return pages

