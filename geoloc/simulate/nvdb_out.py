"""The simulated NVDB set of a scenario: which signs NVDB has right, displaced, on the centre line, missing or
extra (`nvdb_set`), written as an ordinary `geoloc.nvdb` cache folder (`write_nvdb`: V4 pages, query.json,
signs.csv, truth_labels.csv). The V4 objects come from `geoloc.nvdb.build_v4_objects` and `paginate_v4`.
"""

from __future__ import annotations

import hashlib
import json
import math
import zlib
from pathlib import Path

import numpy as np
import pandas as pd

from geoloc import geodesy, nvdb
from geoloc.io import atomic_write_bytes, atomic_write_text, write_csv_atomic
from geoloc.simulate.scenarios import Scenario
from geoloc.simulate.scene import ANCHOR_LAT, ANCHOR_LON, GEOID_N_M, GROUND_H_M
from geoloc.simulate.sensors import random_stream

NVDB_TYPES = (95, 96)
NVDB_SRID = 5973
NVDB_FETCHED_AT = "2024-05-02T08:00:00Z"


def nvdb_set(sc: Scenario, seed: int) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(signs table for nvdb.build_v4_objects, labels) for the scenario's signs.

    Labels (`nvdb/truth_labels.csv`): `ok` (NVDB position within ~0.3 m of the truth), `displaced` (2-15 m off),
    `centreline` (egengeometri false, on the road centre line), `missing` (a real sign NVDB lacks), `extra` (an
    NVDB sign that does not exist on the road).
    """
    spec = sc.nvdb or {}
    signs = [o for o in sc.world.objects if o.kind == "sign"]
    road = sc.world.roads[0] if sc.world.roads else None
    rng = random_stream(seed, "nvdb")
    order = list(rng.permutation(len(signs)))
    label = {}
    for kind in ("missing", "displaced", "centreline"):
        for _ in range(int(spec.get(kind, 0))):
            if order:
                label[signs[order.pop(0)].object_id] = kind
    rows, labels = [], []
    base_id = 910_000_000 + (zlib.crc32(sc.name.encode()) % 1000) * 1000
    for i, o in enumerate(signs):
        kind = label.get(o.object_id, "ok")
        pid = base_id + 10 * (i + 1)
        e, n = o.e, o.n
        egen = True
        if kind == "missing":
            labels.append({"object_id": o.object_id, "nvdb_id": "", "label": kind, "offset_m": np.nan,
                           "egengeometri": ""})
            continue
        if kind == "ok":
            de, dn = rng.normal(0.0, 0.12, 2)
        elif kind == "displaced":
            d = rng.uniform(2.0, 15.0)
            a = rng.uniform(0, 2 * np.pi)
            de, dn = d * math.sin(a), d * math.cos(a)
        else:  # centre line
            s = road.path.nearest_s(o.e, o.n)
            ce, cn, _ = road.path.point(s, 0.0)
            de, dn = ce - o.e + rng.normal(0, 0.05), cn - o.n + rng.normal(0, 0.05)
            egen = False
        rows.append((pid, o.code, e + de, n + dn, egen, o.base_z_m))
        labels.append({"object_id": o.object_id, "nvdb_id": pid, "label": kind,
                       "offset_m": round(math.hypot(de, dn), 3), "egengeometri": egen})
    for k in range(int(spec.get("extra", 0))):
        # an NVDB-only sign on the right verge, half way between two real signs
        s_vals = sorted(road.path.nearest_s(o.e, o.n) for o in signs)
        gaps = np.diff(s_vals)
        j = int(np.argsort(gaps)[-1 - k])
        s = 0.5 * (s_vals[j] + s_vals[j + 1])
        e, n, _ = road.path.point(s, -(road.width_m / 2 + 1.0))
        pid = base_id + 900 + 10 * k
        z = float(np.ravel(sc.terrain.z_at_en(e, n))[0]) if sc.terrain is not None else 0.0
        rows.append((pid, "362.50" if k % 2 == 0 else "372", e, n, True, z))
        labels.append({"object_id": "", "nvdb_id": pid, "label": "extra", "offset_m": np.nan,
                       "egengeometri": True})
    lat, lon = geodesy.latlon_from_enu(ANCHOR_LAT, ANCHOR_LON, np.array([r[2] for r in rows]),
                                       np.array([r[3] for r in rows]))
    e33, n33 = geodesy.utm33_from_latlon(lat, lon)
    table = pd.DataFrame({
        "nvdb_id": [r[0] for r in rows], "skiltnummer": [r[1] for r in rows], "e_utm33": e33, "n_utm33": n33,
        "h": GROUND_H_M - GEOID_N_M + np.array([r[5] for r in rows], float), "egengeometri": [r[4] for r in rows],
        "plate_ids": [str(r[0] + 1) for r in rows],
    })
    return table, pd.DataFrame(labels, columns=["object_id", "nvdb_id", "label", "offset_m", "egengeometri"])


def write_nvdb(folder: Path, table: pd.DataFrame, labels: pd.DataFrame, bbox) -> dict:
    """Write the NVDB set as a `geoloc.nvdb` cache folder: V4 pages per type, query.json, signs.csv."""
    folder.mkdir(parents=True, exist_ok=True)
    base = nvdb.DEFAULT_BASE_URL + "/vegobjekter/api/v4"
    objs = nvdb.build_v4_objects(table, srid=NVDB_SRID, base_href=base)
    kart = ",".join(f"{v:.3f}" for v in bbox)
    inkluder = nvdb.DEFAULT_INKLUDER
    page_meta = []
    for t in NVDB_TYPES:
        of_type = [o for o in objs if o["metadata"]["type"]["id"] == t]
        href = f"{base}/vegobjekter/{t}"
        query = f"kartutsnitt={kart}&srid={NVDB_SRID}&inkluder={inkluder}"
        pages = nvdb.paginate_v4(of_type, page_size=40, base_href=href, query=query)
        start = None
        for k, page in enumerate(pages, start=1):
            body = (json.dumps(page, ensure_ascii=False, separators=(",", ":")) + "\n").encode("utf-8")
            rel = f"pages/sim/{t}_{k:04d}.json"
            atomic_write_bytes(folder / rel, body)
            url = f"{href}?{query}&antall=40" + (f"&start={start}" if start else "")
            start = (page["metadata"].get("neste") or {}).get("start")
            page_meta.append({"file": rel, "type_id": t, "url": url, "returnert": len(page["objekter"]),
                              "fetched_at": NVDB_FETCHED_AT, "x_request_id": f"sim-{t}-{k}",
                              "sha256": hashlib.sha256(body).hexdigest()})
    q = {
        "format": nvdb.CACHE_FORMAT,
        "query": {"types": list(NVDB_TYPES), "kartutsnitt": [round(float(v), 3) for v in bbox],
                  "srid": str(NVDB_SRID), "inkluder": inkluder},
        "base_url": nvdb.DEFAULT_BASE_URL, "x_client": "geoloc simulator", "x_client_session": "simulated",
        "fetched_at": NVDB_FETCHED_AT, "complete": True,
        "n_objects": {str(t): sum(1 for o in objs if o["metadata"]["type"]["id"] == t) for t in NVDB_TYPES},
        "pages": page_meta,
        "note": "SIMULATED by geoloc.simulate (not NVDB data); labels in truth_labels.csv; heights NN2000 ~ "
                f"ellipsoidal - {GEOID_N_M} m",
    }
    atomic_write_text(folder / "query.json", json.dumps(q, indent=2, ensure_ascii=False) + "\n")
    signs, _ = nvdb.load_cache(folder)
    csv_text = signs.to_csv(index=False, lineterminator="\n")
    atomic_write_text(folder / "signs.csv", csv_text)
    q["signs_csv"] = {"file": "signs.csv", "rows": len(signs),
                      "sha256": hashlib.sha256(csv_text.encode("utf-8")).hexdigest()}
    atomic_write_text(folder / "query.json", json.dumps(q, indent=2, ensure_ascii=False) + "\n")
    write_csv_atomic(labels, folder / "truth_labels.csv")
    counts = labels["label"].value_counts().to_dict()
    return {"labels_file": "nvdb/truth_labels.csv", "counts": {k: int(v) for k, v in counts.items()},
            "n_objects": q["n_objects"]}
