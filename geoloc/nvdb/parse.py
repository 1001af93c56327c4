"""Reading NVDB V4 objects into the sign table: shape checks, WKT points, srids, relations.

`parse_objects(objects) -> DataFrame` with `SIGN_COLUMNS`, one row per object; positions in EPSG:25833
(`e_utm33, n_utm33`), WGS84 (`lat, lon`) and NN2000 height `h` (NaN when NVDB says -999999). Both WKT spellings
(`POINT Z (` and V3's `POINT Z(`) are read, srid 4326 is latitude first; other srids (5972, 5975, any EPSG
code) go through `geodesy.latlon_from_crs`. Plates (96) point to their sign point (95) through relation 220004
(`parent_id`); points list their plates (`child_ids`, ids joined by ";", read back with `split_ids`).

Every object part the parser reads is shape-checked first (`object_problem`: `egenskaper` a list of objects
with integer ids, `geometri` an object with a string `wkt`, relation lists, ...); keys may be missing or null.
Heights stay in NN2000 (EPSG:5973's vertical part); no geoid model is applied.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from typing import NamedTuple

import numpy as np
import pandas as pd

from geoloc import geodesy
from geoloc.errors import InputError
from geoloc.nvdb.schema import (
    DEFAULT_SRID,
    PROP_ANSIKTSSIDE,
    PROP_GEOM,
    PROP_SKILTNUMMER,
    PROP_TEKST,
    REL_SKILTPLATE,
    UNKNOWN_HEIGHT,
)
from geoloc.vocab import TYPE_SKILTPLATE, TYPE_SKILTPUNKT

SIGN_COLUMNS = [
    "nvdb_id",
    "type_id",
    "versjon",
    "sist_modifisert",
    "egengeometri",
    "e_utm33",
    "n_utm33",
    "h",
    "lat",
    "lon",
    "skiltnummer",
    "tekst",
    "ansiktsside",
    "parent_id",
    "child_ids",
]


# ------------------------------------------------------------------------------------------ shape checks


MAX_ID_DIGITS = 19  # NVDB ids are 64-bit integers


def nvdb_object_id(v) -> int | None:
    """An NVDB object id as an int: a JSON integer or a string of digits, 1 .. 2**63 - 1; None for anything else
    (a bool, a float such as 1.5 or 1e400, a string of 100,000 digits: refused before converting anything)."""
    if isinstance(v, str):
        v = v.strip()
        if not (v.isascii() and v.isdigit() and len(v) <= MAX_ID_DIGITS):
            return None
        v = int(v)
    if not is_int(v) or not 0 < v < 2**63:
        return None
    return int(v)


def shown(v, n: int = 40) -> str:
    """A value for an error message: its repr, cut to `n` characters (an id of 100,000 digits is one line still)."""
    try:
        r = repr(v) if not isinstance(v, int) or abs(v) < 10**n else f"an integer of {len(str(abs(v)))} digits"
    except ValueError:  # more digits than Python converts
        r = "an integer of more than 4300 digits"
    return r if len(r) <= n else r[: n - 3] + "..."


def is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _kind(v) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean", type(None): "null"}.get(
        type(v), f"a {type(v).__name__}"
    )
_VALUE_PROPS = (PROP_SKILTNUMMER, PROP_TEKST, PROP_ANSIKTSSIDE, *PROP_GEOM.values())


def object_problem(o: dict) -> str | None:
    """What is wrong with the shape of the parts of one object that `parse_objects` reads, or None.

    Keys may be missing or null; when present they must have the V4 shape (egenskaper a list of objects with
    an integer id, geometri an object with a string wkt, relations lists of objects with id lists, ...).
    """

    def want(v, types, name: str, what: str) -> str | None:
        if v is None or (isinstance(v, types) and (types is bool or not isinstance(v, bool))):
            return None
        return f"'{name}' is {_kind(v)}, not {what}"

    md = o.get("metadata")
    if bad := want(md, dict, "metadata", "an object"):
        return bad
    md = md or {}
    t = md.get("type")
    if t is not None and not (isinstance(t, dict) and is_int(t.get("id"))):
        return f"'metadata.type' is {_kind(t)} without an integer 'id'"
    if (bad := want(md.get("versjon"), int, "metadata.versjon", "an integer")) or (
        bad := want(md.get("sist_modifisert"), str, "metadata.sist_modifisert", "a string")
    ):
        return bad
    if bad := want(o.get("href"), str, "href", "a string"):
        return bad
    eg = o.get("egenskaper")
    if bad := want(eg, list, "egenskaper", "a list"):
        return bad
    for j, p in enumerate(eg or []):
        if not isinstance(p, dict) or not is_int(p.get("id")):
            return f"'egenskaper[{j}]' is {_kind(p)}, not an object with an integer 'id'"
        verdi = p.get("verdi")
        if p["id"] in _VALUE_PROPS and (bad := want(verdi, str | int | float, f"egenskaper[{j}].verdi", "text")):
            return bad
    geo = o.get("geometri")
    if bad := want(geo, dict, "geometri", "an object"):
        return bad
    lok = o.get("lokasjon")
    if bad := want(lok, dict, "lokasjon", "an object"):
        return bad
    lgeo = (lok or {}).get("geometri")
    if bad := want(lgeo, dict, "lokasjon.geometri", "an object"):
        return bad
    for name, g in (("geometri", geo), ("lokasjon.geometri", lgeo)):
        if g is None:
            continue
        if (bad := want(g.get("wkt"), str, f"{name}.wkt", "a string")) or (
            bad := want(g.get("srid"), int | str, f"{name}.srid", "a number")
        ):
            return bad
    if bad := want((geo or {}).get("egengeometri"), bool, "geometri.egengeometri", "true or false"):
        return bad
    rel = o.get("relasjoner")
    if bad := want(rel, dict, "relasjoner", "an object"):
        return bad
    for side in ("foreldre", "barn"):
        lst = (rel or {}).get(side)
        if bad := want(lst, list, f"relasjoner.{side}", "a list"):
            return bad
        for j, r in enumerate(lst or []):
            name = f"relasjoner.{side}[{j}]"
            if not isinstance(r, dict):
                return f"'{name}' is {_kind(r)}, not an object"
            if bad := want(r.get("type"), dict, f"{name}.type", "an object"):
                return bad
            vo = r.get("vegobjekter")
            if bad := want(vo, list, f"{name}.vegobjekter", "a list"):
                return bad
            for v in vo or []:
                vid = v.get("id") if isinstance(v, dict) else v
                if not is_int(vid):
                    return f"'{name}.vegobjekter' holds {_kind(v)}, not an object id"
                if nvdb_object_id(vid) is None:
                    return f"'{name}.vegobjekter' holds {shown(vid)}, not an NVDB id (1 .. 2**63 - 1)"
    return None


# --------------------------------------------------------------------------------------------- parsing

_WKT_POINT = re.compile(
    r"^\s*POINT\s*(?P<dim>ZM|Z|M)?\s*\(\s*(?P<a>[-+0-9.eE]+)\s+(?P<b>[-+0-9.eE]+)(?:\s+(?P<c>[-+0-9.eE]+))?"
    r"(?:\s+(?P<d>[-+0-9.eE]+))?\s*\)\s*$",
    re.IGNORECASE,
)
_HREF_TYPE = re.compile(r"/vegobjekter/(\d+)/(\d+)(?:/(\d+))?/?$")
_SRID_ALIASES = {
    "UTM33": 5973,
    "UTM32": 5972,
    "UTM35": 5975,
    "WGS84": 4326,
    "25833": 5973,
    "25832": 5972,
    "25835": 5975,
}


def parse_wkt_point(wkt: str) -> tuple[float, float, float]:
    """(first, second, height) of a WKT point; height NaN when absent or -999999. ValueError otherwise."""
    m = _WKT_POINT.match(wkt or "")
    if not m:
        raise ValueError(f"not a WKT point: {str(wkt)[:80]!r}")
    a, b = float(m["a"]), float(m["b"])
    dim = (m["dim"] or "").upper()
    c = m["c"] if dim in ("Z", "ZM") or (dim == "" and m["c"] is not None) else None
    h = float(c) if c is not None else float("nan")
    if h <= UNKNOWN_HEIGHT + 0.5:
        h = float("nan")
    return a, b, h


def srid_code(srid) -> int:
    if srid is None:
        return DEFAULT_SRID
    s = str(srid).strip().upper()
    if s in _SRID_ALIASES:
        return _SRID_ALIASES[s]
    try:
        return int(s)
    except ValueError:
        raise ValueError(f"unknown srid {srid!r}") from None


def sign_code(skiltnummer_verdi) -> str:
    """The sign code: the first word of property 5530's value ("362.50 - Fartsgrense 50 km/t" -> "362.50")."""
    if skiltnummer_verdi is None:
        return ""
    s = str(skiltnummer_verdi).strip()
    return s.split()[0] if s else ""


def _relation_ids(entry) -> list[int]:
    vals = entry.get("vegobjekter") or []
    out = []
    for v in vals:
        if isinstance(v, dict):
            v = v.get("id")
        if v is not None:
            out.append(int(v))
    return out


def _is_plate_relation(entry, other_type: int) -> bool:
    t = (entry.get("type") or {}).get("id")
    return t == other_type or entry.get("listeid") == REL_SKILTPLATE or entry.get("id") == REL_SKILTPLATE


class _Row(NamedTuple):
    """One object read by `_object_row`: its `SIGN_COLUMNS` values before the position is converted."""

    nvdb_id: int
    type_id: int
    versjon: int | None
    sist_modifisert: str
    egengeometri: bool | None
    x: float  # the WKT point's first coordinate (in `srid`; latitude for 4326)
    y: float
    h: float
    srid: int
    skiltnummer: str
    tekst: str
    ansiktsside: str
    parent_id: int | None
    children: list[int]


def parse_objects(objects: Iterable[dict], type_id: int | None = None, source: str = "NVDB objects") -> pd.DataFrame:
    """NVDB vegobjekter (V4 or V3 JSON dicts) -> DataFrame with `SIGN_COLUMNS`, one row per object.

    `type_id` is used for objects that carry neither `metadata.type.id` nor a type in their `href`.
    Raises InputError naming the object for an object without id, type or point geometry.
    Steps: one `_Row` per object, positions of all rows at once (`_positions`), the table, the relations.
    """
    rows = [_object_row(o, i, type_id, source) for i, o in enumerate(objects)]
    e, n, lat, lon = _positions(rows, source)
    df = _sign_frame(rows, e, n, lat, lon)
    link_relations(df, [r.children for r in rows])
    return df


def _object_row(o, i: int, type_id: int | None, source: str) -> _Row:
    """One object -> its `_Row`: id, shape check, type and version, properties, point geometry, relations."""
    if not isinstance(o, dict) or o.get("id") is None:
        raise InputError("object has no 'id'", source, f"object #{i + 1}")
    oid = nvdb_object_id(o["id"])
    if oid is None:
        raise InputError(f"object id {shown(o['id'])} is not an NVDB id (a whole number from 1 to 2**63 - 1)",
                         source, f"object #{i + 1}")
    problem = object_problem(o)
    if problem:
        raise InputError(problem, source, f"id {oid}")
    md = o.get("metadata") or {}
    tid, ver = _type_and_version(o, md, type_id, source, oid)
    props = {p["id"]: p for p in o.get("egenskaper") or [] if isinstance(p, dict) and "id" in p}
    x, y, h, srid, egen = _point(o, props, tid, source, oid)
    parent, kids = _plate_links(o.get("relasjoner") or {}, tid)
    return _Row(
        nvdb_id=oid,
        type_id=tid,
        versjon=None if ver is None else int(ver),
        sist_modifisert=str(md.get("sist_modifisert") or ""),
        egengeometri=None if egen is None else bool(egen),
        x=x,
        y=y,
        h=h,
        srid=srid,
        skiltnummer=sign_code((props.get(PROP_SKILTNUMMER) or {}).get("verdi")),
        tekst=str((props.get(PROP_TEKST) or {}).get("verdi") or ""),
        ansiktsside=str((props.get(PROP_ANSIKTSSIDE) or {}).get("verdi") or ""),
        parent_id=parent,
        children=kids,
    )


def _type_and_version(o: dict, md: dict, type_id: int | None, source: str, oid: int) -> tuple[int, int | None]:
    """The object's type (metadata, else its href, else `type_id`) and version (metadata, else its href)."""
    href_m = _HREF_TYPE.search(str(o.get("href") or ""))
    tid = (md.get("type") or {}).get("id")
    if tid is None and href_m:
        tid = int(href_m.group(1))
    if tid is None:
        tid = type_id
    if tid is None:
        raise InputError("object has no type (no metadata.type.id, no type in its href)", source, f"id {oid}")
    ver = md.get("versjon")
    if ver is None and href_m and href_m.group(3):
        ver = int(href_m.group(3))
    return int(tid), ver


def _point(o: dict, props: dict, tid: int, source: str, oid: int) -> tuple[float, float, float, int, bool | None]:
    """(x, y, h, srid code, egengeometri) from `geometri`, else the geometry property, else `lokasjon.geometri`."""
    geo = o.get("geometri")
    wkt = srid = None
    egen = None
    if isinstance(geo, dict) and geo.get("wkt"):
        wkt, srid, egen = geo.get("wkt"), geo.get("srid"), geo.get("egengeometri")
    else:
        gp = props.get(PROP_GEOM.get(tid, -1))
        loc_geo = (o.get("lokasjon") or {}).get("geometri") or {}
        if gp is not None and gp.get("verdi"):
            wkt, srid, egen = gp["verdi"], DEFAULT_SRID, True
        elif loc_geo.get("wkt"):
            wkt, srid = loc_geo["wkt"], loc_geo.get("srid")
    if wkt is None:
        raise InputError("object has no geometry (ask for inkluder=geometri)", source, f"id {oid}")
    try:
        a, b, h = parse_wkt_point(wkt)
        code = srid_code(srid)
    except ValueError as exc:
        raise InputError(f"geometry: {exc}", source, f"id {oid}") from None
    return a, b, h, code, egen


def _plate_links(rel: dict, tid: int) -> tuple[int | None, list[int]]:
    """(parent sign point of a plate, plates of a sign point) from the object's relation 220004 lists."""
    parent = None
    kids: list[int] = []
    for r in rel.get("foreldre") or []:
        if isinstance(r, dict) and _is_plate_relation(r, TYPE_SKILTPUNKT) and tid == TYPE_SKILTPLATE:
            ids = _relation_ids(r)
            if ids:
                parent = ids[0]
    for r in rel.get("barn") or []:
        if isinstance(r, dict) and _is_plate_relation(r, TYPE_SKILTPLATE) and tid == TYPE_SKILTPUNKT:
            kids.extend(_relation_ids(r))
    return parent, kids


def _positions(rows: list[_Row], source: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(e_utm33, n_utm33, lat, lon) of every row, one vectorised conversion per srid."""
    n = len(rows)
    x = np.asarray([r.x for r in rows], float)
    y = np.asarray([r.y for r in rows], float)
    sr = np.asarray([r.srid for r in rows], dtype=np.int64)
    e = np.full(n, np.nan)
    nn = np.full(n, np.nan)
    lat = np.full(n, np.nan)
    lon = np.full(n, np.nan)
    for code in np.unique(sr):
        m = sr == code
        if code in (5973, 25833):
            e[m], nn[m] = x[m], y[m]
            lat[m], lon[m] = geodesy.latlon_from_utm33(x[m], y[m])
        elif code == 4326:  # NVDB writes latitude first
            lat[m], lon[m] = x[m], y[m]
            e[m], nn[m] = geodesy.utm33_from_latlon(x[m], y[m])
        else:
            src = {5972: 25832, 5975: 25835}.get(int(code), int(code))
            try:
                la, lo = geodesy.latlon_from_crs(f"EPSG:{src}", x[m], y[m])
            except Exception as exc:  # pyproj.exceptions.CRSError and friends
                raise InputError(f"cannot transform srid {code}: {exc}", source) from None
            lat[m], lon[m] = la, lo
            e[m], nn[m] = geodesy.utm33_from_latlon(la, lo)
    return e, nn, lat, lon


def _sign_frame(rows: list[_Row], e, n, lat, lon) -> pd.DataFrame:
    """The `SIGN_COLUMNS` table of the rows (child_ids still empty: `link_relations` fills them)."""
    return pd.DataFrame(
        {
            "nvdb_id": np.asarray([r.nvdb_id for r in rows], dtype=np.int64),
            "type_id": np.asarray([r.type_id for r in rows], dtype=np.int64),
            "versjon": pd.array([r.versjon for r in rows], dtype="Int64"),
            "sist_modifisert": pd.array([r.sist_modifisert for r in rows], dtype=str),
            "egengeometri": pd.array([r.egengeometri for r in rows], dtype="boolean"),
            "e_utm33": e,
            "n_utm33": n,
            "h": np.asarray([r.h for r in rows], float),
            "lat": lat,
            "lon": lon,
            "skiltnummer": pd.array([r.skiltnummer for r in rows], dtype=str),
            "tekst": pd.array([r.tekst for r in rows], dtype=str),
            "ansiktsside": pd.array([r.ansiktsside for r in rows], dtype=str),
            "parent_id": pd.array([r.parent_id for r in rows], dtype="Int64"),
            "child_ids": pd.array([""] * len(rows), dtype=str),
        }
    )


def link_relations(df: pd.DataFrame, children: list[list[int]]) -> None:
    """Plates' parent_id from points' child lists, points' child_ids from plates' parent_id (in place)."""
    ids = df["nvdb_id"].to_numpy()
    types = df["type_id"].to_numpy()
    pos = {int(i): k for k, i in enumerate(ids)}
    kids: dict[int, set[int]] = {}
    parent = df["parent_id"].to_numpy(dtype=object, na_value=None).copy()
    for k, lst in enumerate(children):
        if types[k] == TYPE_SKILTPUNKT and lst:
            kids.setdefault(int(ids[k]), set()).update(lst)
            for c in lst:
                j = pos.get(int(c))
                if j is not None and parent[j] is None and types[j] == TYPE_SKILTPLATE:
                    parent[j] = int(ids[k])
    for j, p in enumerate(parent):
        if p is not None and types[j] == TYPE_SKILTPLATE:
            kids.setdefault(int(p), set()).add(int(ids[j]))
    df["parent_id"] = pd.array(list(parent), dtype="Int64")
    col = [""] * len(df)
    for k in range(len(df)):
        if types[k] == TYPE_SKILTPUNKT:
            col[k] = ";".join(str(c) for c in sorted(kids.get(int(ids[k]), ())))
    df["child_ids"] = pd.array(col, dtype=str)


def split_ids(text) -> list[int]:
    """ "1;2;3" -> [1, 2, 3] ("" or NaN -> [])."""
    if text is None or (isinstance(text, float) and np.isnan(text)):
        return []
    return [int(t) for t in str(text).replace(",", ";").split(";") if t.strip()]

