"""The NVDB worklist: the NVDB signs along a drive in driving order, each with the frame where it is best seen.

Ground-truth review walks NVDB, not the drive: for every NVDB sign point that a camera had in view, `plan_worklist`
picks the (camera, frame) where it is best seen and its projected pixel there, and orders the signs by the time of
that frame (driving order). The analyst then clicks the real base (an object linked to the NVDB id), marks the sign
"not present", or skips it; `worklist_status` joins the plan with those decisions and `next_item` walks it.

Best seen: over the drive sampled every `step_s` and every camera, the sign's base (the ground under the NVDB
position) projects inside the image, off the car mask, at a horizontal range in [MIN_RANGE_M, MAX_RANGE_M]; among
those, the one with the least `|range - BEST_RANGE_M| + CENTRE_WEIGHT_M * r`, r the pixel's distance from the image
centre over the half-diagonal (a close, central view: the base is large and the lens distortion small). The frame
is then the chosen camera's frame nearest that time, and the pixel is projected again at the frame's own time.

Pure: numpy and pandas over `geoloc.project`; no session, no UI.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from geoloc import geodesy
from geoloc import status as st
from geoloc.ground import on_car_mask
from geoloc.project import world_to_pixel

MIN_RANGE_M = 4.0
BEST_RANGE_M = 12.0
MAX_RANGE_M = 30.0
CENTRE_WEIGHT_M = 6.0
STATUSES = ("todo", "linked", "not_present", "skipped")  # what the worklist shows per sign
WORKLIST_COLUMNS = ["nvdb_id", "code", "sign_codes", "e_utm33", "n_utm33", "lat", "lon", "camera", "frame", "t_us",
                    "u", "v", "range_m"]


def plan_worklist(rig, track, cameras: dict, points: pd.DataFrame, latency_ms: float = 0.0, step_s: float = 0.2,
                  max_range_m: float = MAX_RANGE_M) -> pd.DataFrame:
    """One row per NVDB sign point seen along the drive (`WORKLIST_COLUMNS`), in driving order.

    `cameras`: name -> frame source (anything with `t_us`, the frame times, and `frame_at_time(t_us)`).
    `points`: `nvdb_id, e_utm33, n_utm33` (EPSG:25833) and optionally `sign_codes` (as `geoloc.matching.
    sign_points`, ';'-joined as in `sign_codes`; shown ' + '-joined in `code`). Signs never in view are left out
    (the report calls them out of view)."""
    if points is None or len(points) == 0 or not cameras:
        return pd.DataFrame(columns=WORKLIST_COLUMNS)
    e = points["e_utm33"].to_numpy(float)
    n = points["n_utm33"].to_numpy(float)
    lat, lon = geodesy.latlon_from_utm33(e, n)
    best = np.full(len(e), np.inf)
    best_cam = np.full(len(e), -1)
    best_t = np.zeros(len(e), dtype=np.int64)
    names = list(cameras)
    t0 = max(int(track.t_us[0]), min(int(cameras[c].t_us[0]) for c in names))
    t1 = min(int(track.t_us[-1]), max(int(cameras[c].t_us[-1]) for c in names))
    ok_pts = np.isfinite(lat) & np.isfinite(lon)
    for t in np.arange(t0, t1 + 1, int(step_s * 1e6), dtype=np.int64):
        for k, name in enumerate(names):
            src = cameras[name]
            if t < int(src.t_us[0]) or t > int(src.t_us[-1]):
                continue
            score = _view_score(rig, track, name, t, lat, lon, latency_ms, max_range_m) + np.where(ok_pts, 0, np.inf)
            better = score < best
            best[better], best_cam[better], best_t[better] = score[better], k, t
    rows = []
    for i in np.flatnonzero(np.isfinite(best)):
        name = names[best_cam[i]]
        src = cameras[name]
        frame = int(src.frame_at_time(int(best_t[i])))
        t_frame = int(src.t_us[frame])
        uv, status, rng = world_to_pixel(rig, track, name, t_frame, lat[i:i + 1], lon[i:i + 1], latency_ms=latency_ms)
        if status[0] != st.OK:  # the nearest frame's time moved it off the image: keep the sampled time's view
            uv, status, rng = world_to_pixel(rig, track, name, int(best_t[i]), lat[i:i + 1], lon[i:i + 1],
                                             latency_ms=latency_ms)
        codes = ""
        if "sign_codes" in points.columns and pd.notna(points["sign_codes"].iloc[i]):
            codes = str(points["sign_codes"].iloc[i])
        rows.append({"nvdb_id": str(int(points["nvdb_id"].iloc[i])), "code": codes.replace(";", " + "),
                     "sign_codes": codes, "e_utm33": e[i], "n_utm33": n[i],
                     "lat": float(lat[i]), "lon": float(lon[i]), "camera": name, "frame": frame, "t_us": t_frame,
                     "u": float(uv[0, 0]), "v": float(uv[0, 1]), "range_m": float(rng[0])})
    df = pd.DataFrame(rows, columns=WORKLIST_COLUMNS)
    return df.sort_values(["t_us", "nvdb_id"], kind="stable").reset_index(drop=True)


def _view_score(rig, track, camera: str, t_us: int, lat, lon, latency_ms: float, max_range_m: float) -> np.ndarray:
    """Per point: how well `camera` sees its base at `t_us` (lower is better; inf: not in view)."""
    cam = rig.camera(camera)
    uv, status, rng = world_to_pixel(rig, track, camera, t_us, lat, lon, latency_ms=latency_ms)
    ok = (status == st.OK) & (rng >= MIN_RANGE_M) & (rng <= max_range_m)
    if ok.any():
        ok[ok] = ~on_car_mask(cam, uv[ok])
    w, h = cam.model.width, cam.model.height
    r = np.hypot(uv[:, 0] - (w - 1) / 2, uv[:, 1] - (h - 1) / 2) / (0.5 * np.hypot(w, h))
    score = np.abs(rng - BEST_RANGE_M) + CENTRE_WEIGHT_M * r
    return np.where(ok, score, np.inf)


SUGGEST_RANGES_M = (12.0, 8.0, 18.0)  # where to click an object again: the best range first, then nearer, farther
SUGGEST_COLUMNS = ["camera", "frame", "t_us", "u", "v", "range_m"]


def suggest_frames(rig, track, cameras: dict, lat: float, lon: float, latency_ms: float = 0.0,
                   z_ground_m: float = 0.0, ranges_m=SUGGEST_RANGES_M, exclude=()) -> pd.DataFrame:
    """Frames in which to click the base of an object whose estimate is (lat, lon) (`z_ground_m` above the ground
    plane): for each wanted range in `ranges_m`, in that order, the frame of any camera where the point is in the
    image, off the car mask, within [MIN_RANGE_M, MAX_RANGE_M], with the least `|range - wanted| + CENTRE_WEIGHT_M
    * r` (as `plan_worklist`); no frame twice and none of `exclude` ((camera, frame) pairs, e.g. those already
    clicked). `SUGGEST_COLUMNS`, one row per wanted range that has a frame (fewer when the object is seen in few)."""
    rows, taken = [], {(str(c), int(f)) for c, f in exclude}
    cand = []
    for name, src in cameras.items():
        t = np.asarray(src.t_us, dtype=np.int64)
        if not len(t):
            continue
        cam = rig.camera(name)
        uv, status, rng = world_to_pixel(rig, track, name, t, np.full(len(t), float(lat)), np.full(len(t), float(lon)),
                                         z_ground_m, latency_ms)
        ok = (status == st.OK) & (rng >= MIN_RANGE_M) & (rng <= MAX_RANGE_M)
        if ok.any():
            ok[ok] = ~on_car_mask(cam, uv[ok])
        w, h = cam.model.width, cam.model.height
        r = np.hypot(uv[:, 0] - (w - 1) / 2, uv[:, 1] - (h - 1) / 2) / (0.5 * np.hypot(w, h))
        for j in np.flatnonzero(ok):
            if (str(name), int(j)) not in taken:
                cand.append((str(name), int(j), int(t[j]), float(uv[j, 0]), float(uv[j, 1]), float(rng[j]),
                             float(r[j])))
    for want in ranges_m:
        if not cand:
            break
        k = int(np.argmin([abs(c[5] - want) + CENTRE_WEIGHT_M * c[6] for c in cand]))
        rows.append(cand.pop(k)[:6])
    return pd.DataFrame(rows, columns=SUGGEST_COLUMNS)


def worklist_status(plan: pd.DataFrame, links: dict[str, int], marks: dict[str, str]) -> pd.DataFrame:
    """The plan with `status` (STATUSES) and `object_id` (the linked live object, or <NA>).

    `links`: NVDB id -> object id of the live objects linked to it (the newest when several); `marks`: NVDB id
    -> mark (`not_present` / `skipped`). A link wins over a mark (the sign was found after all)."""
    out = plan.copy()
    ids = out["nvdb_id"].astype(str)
    out["object_id"] = pd.array([links.get(i) for i in ids], dtype="Int64")
    out["status"] = [("linked" if i in links else marks.get(i, "") or "todo") for i in ids]
    return out


def worklist_of(view, plan: pd.DataFrame) -> pd.DataFrame:
    """`worklist_status` of `plan` (`plan_worklist`) in the state of a `geoloc.workflow.SessionView`: its live
    objects' NVDB links (the newest object when several are linked to one sign) and its marks."""
    links = {o.nvdb_id: o.id for o in view.objects.values() if o.nvdb_id}  # in id order: the newest wins
    return worklist_status(plan, links, dict(view.nvdb_marks))


def next_item(items: pd.DataFrame, after_t_us: int | None = None, include_skipped: bool = False) -> int | None:
    """Row position of the next sign to do after time `after_t_us` along the drive, wrapping around; `todo` signs
    first, then (with `include_skipped`, or when no todo is left) the skipped ones. None when nothing is left."""
    if items is None or len(items) == 0:
        return None
    t = items["t_us"].to_numpy(np.int64)
    status = items["status"].to_numpy(object)
    groups = [("todo",), ("todo", "skipped")] if include_skipped else [("todo",), ("skipped",)]
    for want in groups:
        cand = np.flatnonzero(np.isin(status, want))
        if not len(cand):
            continue
        if after_t_us is None:
            return int(cand[0])
        later = cand[t[cand] > int(after_t_us)]
        return int(later[0] if len(later) else cand[0])
    return None


def progress_text(items: pd.DataFrame) -> str:
    """'12 NVDB signs: 5 found, 1 not present, 2 skipped, 4 to do'."""
    if items is None or len(items) == 0:
        return "No NVDB sign was in a camera's view along this drive."
    c = items["status"].value_counts()
    return (f"{len(items)} NVDB signs: {int(c.get('linked', 0))} found, {int(c.get('not_present', 0))} not present, "
            f"{int(c.get('skipped', 0))} skipped, {int(c.get('todo', 0))} to do")
