"""Campaigns: the same physical signs seen on several drives, grouped across sessions and fused into one answer each.

    c = merge(["drives/d01", "drives/d02", ...])       # Session folders (anything `open_session` takes)
    write_campaign(c, "campaigns/ev14")                  # campaign.json, signs.csv, members.csv, review.csv
    c = read_campaign("campaigns/ev14")
    campaign_report(c, nvdb_dir, out_dir, analyst="Rita")   # the NVDB correction report of the fused signs

The folder format is in docs/campaign-format.md. Pure library: numpy, pandas and scipy; the sessions are read only
through `geoloc.session.open_session` (read-only) and `geoloc.workflow.session_estimates`, so any store behind
that interface works.

Grouping (`group_drives`)
-------------------------
Each drive contributes its live objects with a position that no reviewer rejected (one row each from
`session_estimates`: the drive's own fusion of its clicks, on the ground plane from the stored click estimates, or
with `method` "auto" the 3D point where the clicks allow it; `sigma_m` = sqrt(cov_ee + cov_nn)). Drives are taken
one at a time (the one with the most objects first, then in the order given); the first drive's objects are the
first signs. Every later drive's objects are assigned one-to-one to the signs so far with the Hungarian assignment
of `geoloc.matching` (its `match_candidates` and `assign_matches`: as many pairs as possible, then the least
total cost, per connected group of candidates), where a pair is a candidate when
* both are of the same kind,
* the distance is within `radius_m` and within the combined uncertainty
  max(`min_gate_m`, `gate_sigmas` * sqrt(sigma_obj^2 + sigma_sign^2 + spread_sign^2)) (spread_sign: the RMS
  distance of the sign's members so far from its centre, the between-drive scatter seen so far),
and the cost is the distance plus `code_penalty_m` when both know their sign codes and none agree (so an agreeing
code wins over any distance in the gate, as in NVDB matching). The objects left over start new signs. One drive
therefore never puts two of its objects into one sign. A disagreeing code can still be grouped (the same place,
nothing better): that sign goes to review.

Fusion across drives (`fuse_signs`): a random-effects model
-----------------------------------------------------------
Drive d's estimate of sign s is x_ds = x_s + b_ds + e_ds, per horizontal axis, with
* e_ds ~ N(0, v_ds), v_ds = sigma_ds^2 / 2 (the drive's own fusion of its clicks; isotropic), and
* b_ds ~ N(0, tau^2): the drive's between-drive error, shared by all clicks of that drive (its GNSS latency and
  calibration error, its GNSS bias at the time), which averaging the drive's own clicks does not remove; it is
  independent between drives.
tau^2 is estimated by the DerSimonian-Laird moment estimator: for sign s with k_s drives, weights w = 1/v,
Q_s = sum w |x - xbar_w|^2 (both axes), C_s = sum w - sum w^2 / sum w, and tau_s^2 = (Q_s - 2(k_s - 1)) / (2 C_s).
The campaign's tau^2 pools every sign seen on at least two drives, max(0, sum_s (Q_s - 2(k_s - 1)) / (2 sum_s
C_s)); a sign seen on at least `OWN_TAU_DRIVES` drives uses its own tau_s^2 where that is larger (signs far from
the road scatter more between drives: a pitch error moves them by D^2/h per radian). A drive's weight is then
w* = 1 / (v_ds + tau^2): the fused position is the w*-weighted mean of the drives' positions and its sigma
sqrt(2 / sum w*) (the same total horizontal 1-sigma as `sigma_m` everywhere). With many drives the fused sigma
falls like tau / sqrt(k) instead of the overconfident sigma / sqrt(k) of independent clicks; a sign seen once
keeps its drive's sigma inflated by tau. What the model cannot see is an error common to all drives (the fleet's
mean latency or calibration error): that stays in the fused position.

Each drive's own variance v_ds is honest about its calibration where its recording is there (`load_drive`): the
drive's calibration and latency (a fitted `geoloc.calibration.Calibration`, or the assumed prior) enter its
objects' sigma as errors shared by all its clicks, so a drive calibrated against control points weighs more and
an uncalibrated one carries its calibration's uncertainty (which averaging its clicks does not remove), instead of
leaving it all to tau. campaign.json records each drive's calibration and, from the fitted ones, their mean
correction (`fleet_calibration`): an error common to the fleet that no cross-drive model can see.

Conflicts go to review (`status` "review", one row per conflict in review.csv):
* `codes_disagree`: two members know their sign codes and none agree (`geoloc.vocab.codes_agree`);
* `spread_beyond_3_sigma`: a member is farther from the fused position of the sign's OTHER drives than
  `conflict_sigmas` (3) sigma of what that distance should be, sqrt(sigma_ds^2 + 2 tau^2 + 2 var(others' mean))
  (leave-one-out, so an outlier cannot hide by inflating tau). Its role in members.csv is then `outlier`, and
  the test is made once more with tau^2 and the others' means free of the outliers. Outliers are left out of the
  fused position (unless nothing else is left: two drives that disagree are both outliers).
Otherwise a sign is `ok` (two drives or more) or `single_drive`.

The review status of a fused sign (what `geoloc.report` takes): `needs_review` when in review, `confirmed` when
every member was confirmed, else `draft`. `campaign_report` feeds the fused signs to the one report pipeline,
`geoloc.workflow.nvdb_report`.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from geoloc import geodesy
from geoloc.errors import InputError
from geoloc.matching import assign_matches, match_candidates
from geoloc.vocab import codes_agree, normalize_codes

CAMPAIGN_FORMAT = "geoloc-campaign"
CAMPAIGN_FILE = "campaign.json"
SIGNS_FILE = "signs.csv"
MEMBERS_FILE = "members.csv"
REVIEW_FILE = "review.csv"
FILES = (CAMPAIGN_FILE, SIGNS_FILE, MEMBERS_FILE, REVIEW_FILE)

RADIUS_M = 5.0  # never group objects farther apart than this
GATE_SIGMAS = 5.0  # ... nor beyond this many combined sigmas (wider than the 3-sigma review flag on purpose)
MIN_GATE_M = 1.0  # ... but always within this (a drive's own sigma can be a few cm: its latency error is not in it)
CONFLICT_SIGMAS = 3.0
MIN_SIGMA_M = 0.01  # a drive's sigma is never taken below 1 cm (weights stay finite)
OWN_TAU_DRIVES = 3  # a sign seen on this many drives may use its own between-drive variance when larger

STATUSES = ("ok", "single_drive", "review")
CONFLICTS = ("codes_disagree", "spread_beyond_3_sigma")
ROLES = ("member", "outlier", "rejected", "no_position")
SIGN_COLUMNS = ["sign_id", "kind", "sign_code", "e_utm33", "n_utm33", "lat", "lon", "sigma_m", "n_drives", "drives",
                "spread_m", "between_drive_sigma_m", "max_offset_m", "n_obs", "status", "conflicts", "review_status"]
MEMBER_COLUMNS = ["session", "object_id", "sign_id", "role", "kind", "sign_code", "e_utm33", "n_utm33", "sigma_m",
                  "n_obs", "offset_m", "offset_sigmas", "review_status", "analyst"]
REVIEW_COLUMNS = ["sign_id", "conflict", "kind", "sign_code", "codes_seen", "n_drives", "drives", "spread_m",
                  "max_offset_m", "e_utm33", "n_utm33", "lat", "lon", "detail"]
_ROUND = {"e_utm33": 3, "n_utm33": 3, "lat": 9, "lon": 9, "sigma_m": 3, "spread_m": 3, "max_offset_m": 3,
          "between_drive_sigma_m": 3, "offset_m": 3, "offset_sigmas": 2}


# ------------------------------------------------------------------------------------------------ inputs


@dataclass
class Drive:
    """One session of a campaign: its name (unique in the campaign), where it came from, its recording and
    settings (from session.json, when it is a folder), its analysts, and its objects (`session_estimates`)."""

    name: str
    source: str
    recording: str
    settings: dict
    analysts: list[str]
    estimates: pd.DataFrame
    calibration: object = None  # the geoloc.calibration.Calibration its estimates assume (None: no recording)
    fingerprint: str = ""  # sha256 of its recording's track.csv ('' without one): the drive itself
    clicks: frozenset = frozenset()  # its live observations (camera, t_us, u, v, lat, lon): a copy has the same

    def meta(self) -> dict:
        n_pos = int(np.isfinite(self.estimates["e_utm33"].to_numpy(float)).sum())
        cal = self.calibration
        return {"name": self.name, "source": self.source, "recording": self.recording, "settings": self.settings,
                "analysts": self.analysts, "n_objects": len(self.estimates), "n_located": n_pos,
                "calibration": cal.summary() if cal is not None else None,
                "error_model": ERROR_MODEL_SHARED if cal is not None else ERROR_MODEL_INDEPENDENT}


ERROR_MODEL_SHARED = ("the drive's calibration and latency uncertainty shared by all its clicks "
                      "(geoloc.calibration)")
ERROR_MODEL_INDEPENDENT = "independent clicks (no recording to propagate the calibration's uncertainty through)"


def load_drive(session, name: str | None = None, method: str = "ground", calibration=None) -> Drive:
    """A session read read-only: a folder, its session.sqlite, what else `geoloc.session.open_session` takes, or
    an open store with the `Session` interface (used as is, left open).

    `method` "ground" (the default) fuses each object from its stored click estimates alone (no recording needed);
    "auto" or "3d" also uses the 3D point where the clicks allow it (`geoloc.triangulate`, as the app does), which
    needs the rig.json and track.csv of the session's recording (session.json; InputError without them). A
    paper-mode session stays on the ground plane, as in the app.

    Where the recording is there, each object's uncertainty counts the drive's calibration as an error shared by
    all its clicks (`geoloc.calibration`): `calibration` (a `Calibration`, e.g. `read_calibration(...)` of
    `geoloc calibrate`; its corrected rig and latency relocate the stored pixels), or the prior of the rig and the
    session's latency. `Drive.calibration` is what was used (None without a recording)."""
    from geoloc.session import merged_settings, open_session, read_config, recording_path
    from geoloc.vocab import FUSE_METHODS
    from geoloc.workflow import session_estimates

    if method not in FUSE_METHODS:
        raise InputError(f"fuse method must be one of {', '.join(FUSE_METHODS)}", "--method")

    own = not hasattr(session, "live_objects")
    text = str(session) if own else str(getattr(session, "path", "session"))
    recording, settings = "", {}
    if "://" not in text:  # a file or folder (a database URL has no session.json)
        p = Path(text)
        if not p.exists():
            raise InputError("no such session (folder or session.sqlite)", text)
        folder = p if p.is_dir() else p.parent
        cfg = read_config(folder)
        if cfg is not None:
            recording = str(recording_path(folder, cfg).resolve())
            settings = dict(cfg["settings"])
        name = name or (folder.resolve().name or text)
    s = open_session(session, readonly=True) if own else session
    try:
        if recording:  # the settings the estimates were computed with are the store's (session.json a copy)
            settings = merged_settings(settings, s.stored_settings)
        fusion = {}
        if settings.get("mode") != "paper":
            need = method != "ground" or calibration is not None
            if need or (recording and all((Path(recording) / f).is_file() for f in ("rig.json", "track.csv"))):
                fusion = _fusion_inputs(text, recording, settings, method, calibration)
        est = session_estimates(s, **fusion)
        live = s.live_observations()
        analysts = sorted({o.created_by for o in s.live_objects()} | {o.analyst for o in live} - {""})
        clicks = frozenset((o.camera, int(o.t_us), round(float(o.u), 4), round(float(o.v), 4), _key_deg(o.lat),
                            _key_deg(o.lon)) for o in live)
    finally:
        if own:
            s.close()
    if "://" in text:  # a database URL: never its password in campaign.json or a message
        from geoloc.session.url import redact

        text = redact(text)
    return Drive(name or text, text, recording, settings, analysts, est, fusion.get("calibration"),
                 _track_fingerprint(recording), clicks)


def _key_deg(x) -> float | None:
    x = float(x)
    return round(x, 9) if np.isfinite(x) else None


def _track_fingerprint(recording: str) -> str:
    """sha256 of a recording's track.csv: a drive's GNSS track is its own (a copy of the recording, or a second
    session of it, has the same); '' without one."""
    import hashlib

    if not recording:
        return ""
    try:
        return hashlib.sha256((Path(recording) / "track.csv").read_bytes()).hexdigest()
    except OSError:
        return ""


def same_drive(a: Drive, b: Drive) -> str:
    """Why two sessions are one drive ('' when they are not): the same recording (its track.csv identical), or
    at least half of the smaller one's observations identical in the other (a copy of the session). A campaign
    treats its sessions as independent drives, each with its own latency and calibration error: one drive
    counted twice would be taken for two that agree (a between-drive sigma of 0)."""
    if a.fingerprint and a.fingerprint == b.fingerprint:
        same = "the same recording" if a.recording == b.recording else "recordings with an identical track.csv"
        return f"{same} ({a.recording}" + ("" if a.recording == b.recording else f", {b.recording}") + ")"
    common = len(a.clicks & b.clicks)
    if common and common >= 0.5 * min(len(a.clicks), len(b.clicks)):
        return f"{common} of their observations ({len(a.clicks)} and {len(b.clicks)}) are identical"
    return ""


def _fusion_inputs(source: str, recording: str, settings: dict, method: str, calibration=None) -> dict:
    """The rig and track of a session's recording and the calibration to assume (`session_estimates` keyword
    arguments): the given one (its corrected rig, its latency; the stored pixels are located again), else the
    prior of the rig with the session's latency."""
    from geoloc.calibration import Calibration
    from geoloc.rig import load_rig
    from geoloc.track import load_track

    what = f"--method {method}" if calibration is None else "a drive's calibration"
    if not recording:
        raise InputError(f"{what} needs the session's recording (no session.json here)"
                         + ("; use --method ground" if calibration is None else ""), source)
    rec = Path(recording)
    for f in ("rig.json", "track.csv"):
        if not (rec / f).is_file():
            raise InputError(f"{what} needs the recording's {f}, which is not there"
                             + ("; use --method ground" if calibration is None else ""), str(rec / f))
    rig, track = load_rig(rec / "rig.json"), load_track(rec / "track.csv")
    latency = float(settings.get("latency_ms", 0.0))
    mode = str(settings.get("mode", "precise"))
    if calibration is None:
        return {"rig": rig, "track": track, "method": method, "latency_ms": latency, "mode": mode,
                "calibration": Calibration.prior(rig, latency)}
    return {"rig": calibration.apply(rig), "track": track, "method": method, "latency_ms": calibration.latency_ms,
            "mode": mode, "calibration": calibration, "relocate": True}


def _source(session) -> str:
    return str(getattr(session, "path", session)) if hasattr(session, "live_objects") else str(session)


def _unique_names(sessions) -> list[str]:
    """Each session's name: its folder's name, or the path as given where two folders share a name."""
    names = []
    for s in map(_source, sessions):
        names.append(None if "://" in s else (Path(s) if Path(s).is_dir() else Path(s).parent).resolve().name)
    count = Counter(names)
    return [_source(s) if n is None or count[n] > 1 else n for s, n in zip(sessions, names, strict=True)]


# ------------------------------------------------------------------------------------------------ grouping


@dataclass
class _Obj:
    """The objects of all drives that take part in grouping, as flat arrays."""

    drive: np.ndarray  # index into the drive list
    row: np.ndarray  # row in that drive's estimates
    kind: np.ndarray
    codes: list
    e: np.ndarray
    n: np.ndarray
    sigma: np.ndarray


def _objects(drives: list[Drive]) -> tuple[_Obj, list[tuple[int, int, str]]]:
    """The groupable objects (located, not rejected) and the others as (drive, row, role)."""
    take, other = [], []
    for d, dr in enumerate(drives):
        est = dr.estimates
        e, n = est["e_utm33"].to_numpy(float), est["n_utm33"].to_numpy(float)
        rejected = est["review_status"].astype(str).str.lower().eq("rejected").to_numpy()
        for r in range(len(est)):
            if rejected[r]:
                other.append((d, r, "rejected"))
            elif not (np.isfinite(e[r]) and np.isfinite(n[r])):
                other.append((d, r, "no_position"))
            else:
                take.append((d, r))
    cols = {k: [] for k in ("drive", "row", "kind", "codes", "e", "n", "sigma")}
    for d, r in take:
        row = drives[d].estimates.iloc[r]
        cols["drive"].append(d)
        cols["row"].append(r)
        cols["kind"].append(str(row["kind"]))
        cols["codes"].append(normalize_codes(row["sign_code"]))
        cols["e"].append(float(row["e_utm33"]))
        cols["n"].append(float(row["n_utm33"]))
        s = float(row["sigma_m"])
        cols["sigma"].append(max(s, MIN_SIGMA_M) if np.isfinite(s) else MIN_SIGMA_M)
    obj = _Obj(np.asarray(cols["drive"], int), np.asarray(cols["row"], int), np.asarray(cols["kind"], object),
               cols["codes"], np.asarray(cols["e"], float), np.asarray(cols["n"], float),
               np.asarray(cols["sigma"], float))
    return obj, other


def _sign_state(members: list[int], obj: _Obj) -> tuple[float, float, float, float, frozenset]:
    """Centre (inverse-variance mean), its sigma, the members' RMS distance from it, and the sign's codes (the
    most common non-empty code set) of a sign being grouped."""
    m = np.asarray(members)
    w = 1.0 / obj.sigma[m] ** 2
    e = float(np.sum(w * obj.e[m]) / w.sum())
    n = float(np.sum(w * obj.n[m]) / w.sum())
    sig = float(np.sqrt(1.0 / w.sum()))
    spread = float(np.sqrt(np.mean((obj.e[m] - e) ** 2 + (obj.n[m] - n) ** 2))) if len(m) > 1 else 0.0
    known = [obj.codes[i] for i in m if obj.codes[i]]
    codes = Counter(known).most_common(1)[0][0] if known else frozenset()
    return e, n, sig, spread, codes


def group_drives(obj: _Obj, n_drives: int, radius_m: float = RADIUS_M, gate_sigmas: float = GATE_SIGMAS,
                 min_gate_m: float = MIN_GATE_M, code_penalty_m: float | None = None) -> np.ndarray:
    """A sign label (0, 1, ...) per object of `obj` (see the module docstring)."""
    if radius_m <= 0 or gate_sigmas <= 0 or min_gate_m < 0:
        raise InputError("radius, gate sigmas must be positive and the minimum gate not negative", "campaign merge")
    penalty = float(radius_m if code_penalty_m is None else code_penalty_m)
    label = np.full(len(obj.e), -1)
    signs: list[list[int]] = []
    per_drive = np.bincount(obj.drive, minlength=n_drives)
    order = sorted(range(n_drives), key=lambda d: (-per_drive[d], d))
    for d in order:
        idx = np.flatnonzero(obj.drive == d)
        if len(idx) == 0:
            continue
        if signs:
            state = [_sign_state(m, obj) for m in signs]
            se = np.array([s[0] for s in state])
            sn = np.array([s[1] for s in state])
            ssig = np.array([s[2] for s in state])
            sspread = np.array([s[3] for s in state])
            scodes = [s[4] for s in state]
            skind = np.array([obj.kind[m[0]] for m in signs], dtype=object)
            ei, pj, cost, agree = match_candidates(obj.e, obj.n, se, sn, idx, np.arange(len(signs)), radius_m,
                                              obj.codes, scodes, penalty, False)
            keep = []
            for k, (i, j) in enumerate(zip(ei, pj, strict=True)):
                dist = float(np.hypot(obj.e[i] - se[j], obj.n[i] - sn[j]))
                gate = max(min_gate_m, gate_sigmas * float(np.sqrt(obj.sigma[i] ** 2 + ssig[j] ** 2
                                                                     + sspread[j] ** 2)))
                if obj.kind[i] == skind[j] and dist <= gate:
                    keep.append(k)
            pairs = assign_matches([ei[k] for k in keep], [pj[k] for k in keep], [cost[k] for k in keep],
                            [agree[k] for k in keep], len(obj.e), len(signs))
            for i, j, _ in pairs:
                label[i] = j
        for i in idx:  # assign after the whole drive was matched (its objects never join each other)
            if label[i] >= 0:
                signs[label[i]].append(int(i))
        for i in idx:
            if label[i] < 0:
                label[i] = len(signs)
                signs.append([int(i)])
    return label


# ------------------------------------------------------------------------------------------------ fusion


def _q_c(m: np.ndarray, obj: _Obj) -> tuple[float, float]:
    """The DerSimonian-Laird terms of one sign's members `m`: Q - 2(k - 1) and 2 C (both axes)."""
    w = 2.0 / obj.sigma[m] ** 2  # per axis: v = sigma^2 / 2
    e = np.sum(w * obj.e[m]) / w.sum()
    n = np.sum(w * obj.n[m]) / w.sum()
    q = float(np.sum(w * ((obj.e[m] - e) ** 2 + (obj.n[m] - n) ** 2)))
    return q - 2.0 * (len(m) - 1), 2.0 * float(w.sum() - np.sum(w**2) / w.sum())


def _between_drive_var(obj: _Obj, label: np.ndarray, use: np.ndarray) -> float:
    """tau^2 (per axis, m^2): the pooled DerSimonian-Laird estimate over signs with two members or more."""
    num, den = 0.0, 0.0
    for s in np.unique(label):
        m = np.flatnonzero((label == s) & use)
        if len(m) >= 2:
            a, b = _q_c(m, obj)
            num, den = num + a, den + b
    return max(0.0, num / den) if den > 0 else 0.0


def _sign_tau2(m: np.ndarray, obj: _Obj, pooled: float) -> float:
    """The between-drive variance used for one sign: the pooled one, or the sign's own DL estimate when it has
    at least `OWN_TAU_DRIVES` drives and that is larger (signs far from the road scatter more, e.g. by pitch)."""
    if len(m) < OWN_TAU_DRIVES:
        return pooled
    a, b = _q_c(m, obj)
    return max(pooled, a / b if b > 0 else 0.0)


def _mean(m: np.ndarray, obj: _Obj, tau2: float) -> tuple[float, float, float]:
    """The random-effects mean of members `m` and its variance per axis."""
    w = 1.0 / (obj.sigma[m] ** 2 / 2.0 + tau2)
    return float(np.sum(w * obj.e[m]) / w.sum()), float(np.sum(w * obj.n[m]) / w.sum()), float(1.0 / w.sum())


def _leave_one_out(m: np.ndarray, obj: _Obj, pooled: float, skip: np.ndarray) -> np.ndarray:
    """Per member of a sign: its distance from the fused position of the sign's OTHER members (those not in
    `skip`), in sigmas of what that distance should be, sqrt(sigma_d^2 + 2 tau^2 + 2 var(others' mean))."""
    out = np.zeros(len(m))
    for k, i in enumerate(m):
        rest = m[(m != i) & ~skip[m]]
        if len(rest) == 0:
            rest = m[m != i]
        if len(rest) == 0:
            continue
        t2 = _sign_tau2(rest, obj, pooled)
        e, n, var = _mean(rest, obj, t2)
        out[k] = np.hypot(obj.e[i] - e, obj.n[i] - n) / np.sqrt(obj.sigma[i] ** 2 + 2.0 * t2 + 2.0 * var)
    return out


def fuse_signs(obj: _Obj, label: np.ndarray, conflict_sigmas: float = CONFLICT_SIGMAS) -> dict:
    """The random-effects fusion of every sign (see the module docstring): the pooled tau^2, per sign its fused
    position, sigma and tau^2, and per object its offset from the fused sign, its leave-one-out offset in sigmas
    and whether it is an outlier."""
    n_obj = len(label)
    outlier = np.zeros(n_obj, dtype=bool)
    pooled = _between_drive_var(obj, label, ~outlier)
    groups = [np.flatnonzero(label == s) for s in range(int(label.max()) + 1)] if n_obj else []
    nsig = np.zeros(n_obj)
    for rnd in range(2):
        for m in groups:
            if len(m) > 1:
                nsig[m] = _leave_one_out(m, obj, pooled, outlier)
        flagged = nsig > conflict_sigmas
        if rnd == 0 and flagged.any():  # again, with tau^2 and the others' means free of the outliers
            outlier = flagged
            pooled = _between_drive_var(obj, label, ~outlier)
            continue
        outlier = flagged
        break
    fused, offs = {}, np.zeros(n_obj)
    for s, m in enumerate(groups):
        good = m[~outlier[m]]
        good = good if len(good) else m
        t2 = _sign_tau2(good, obj, pooled)
        e, n, var = _mean(good, obj, t2)
        fused[s] = (e, n, float(np.sqrt(2.0 * var)), t2)
        offs[m] = np.hypot(obj.e[m] - e, obj.n[m] - n)
    return {"tau2": pooled, "fused": fused, "offset_m": offs, "offset_sigmas": nsig, "outlier": outlier}


# ------------------------------------------------------------------------------------------------ the campaign


@dataclass
class Campaign:
    """A merged campaign: the fused signs, which object of which session is which sign, the conflicts, and the
    facts of the merge (`meta`: the sessions, the parameters, tau)."""

    signs: pd.DataFrame
    members: pd.DataFrame
    review: pd.DataFrame
    meta: dict = field(default_factory=dict)

    def line(self) -> str:
        c = self.signs["status"].value_counts()
        return (f"{len(self.signs)} signs from {len(self.meta.get('sessions', []))} sessions: "
                f"{int(c.get('ok', 0))} ok, {int(c.get('single_drive', 0))} on one drive only, "
                f"{int(c.get('review', 0))} to review; between-drive sigma "
                f"{self.meta.get('between_drive_sigma_m', float('nan')):.3f} m per axis")


def merge(sessions, radius_m: float = RADIUS_M, gate_sigmas: float = GATE_SIGMAS, min_gate_m: float = MIN_GATE_M,
          conflict_sigmas: float = CONFLICT_SIGMAS, name: str = "", method: str = "ground",
          calibrations: dict | None = None) -> Campaign:
    """Group and fuse the objects of `sessions` (at least two; see the module docstring; `method`: how each drive
    fuses its own clicks, see `load_drive`). `calibrations`: {session (as given, its folder's name, or its resolved
    path): Calibration} for the drives that have one (the others assume the prior). InputError for a session that
    is missing or unreadable, given twice, the same drive as another (`same_drive`), has no located object, or
    shares no sign with the others, and for a calibration naming no session."""
    sessions = list(sessions)
    if len(sessions) < 2:
        raise InputError("a campaign merges at least two sessions", "campaign merge")
    seen: dict[str, str] = {}
    for s in map(_source, sessions):
        key = s if "://" in s else str(Path(s).resolve())
        if key in seen:
            raise InputError("given twice", s)
        seen[key] = s
    names = _unique_names(sessions)
    cals = _calibrations_by_session(sessions, names, calibrations or {})
    drives = [load_drive(s, n, method, c) for s, n, c in zip(sessions, names, cals, strict=True)]
    for i, a in enumerate(drives):
        for b in drives[i + 1:]:
            why = same_drive(a, b)
            if why:
                raise InputError(f"is the same drive as {b.source}: {why}; a campaign fuses independent drives, so "
                                 "give each drive once", a.source)
    obj, other = _objects(drives)
    for d, dr in enumerate(drives):
        if not (obj.drive == d).any():
            raise InputError("has no located object to merge (nothing clicked, or all rejected)", dr.source)
    label = group_drives(obj, len(drives), radius_m, gate_sigmas, min_gate_m)
    shared = np.bincount(label)[label] > 1
    for d, dr in enumerate(drives):
        if not shared[obj.drive == d].any():
            raise InputError("shares no sign with the other sessions (a different road, or another area?)",
                             dr.source)
    fz = fuse_signs(obj, label, conflict_sigmas)
    signs, review = _sign_tables(obj, label, fz, drives, conflict_sigmas)
    members = _member_table(obj, label, fz, drives, other)
    tau = float(np.sqrt(fz["tau2"]))
    meta = {"format": CAMPAIGN_FORMAT, "version": 1, "name": name, "created": _now(),
            "sessions": [dr.meta() for dr in drives],
            "parameters": {"method": method, "radius_m": radius_m, "gate_sigmas": gate_sigmas,
                           "min_gate_m": min_gate_m, "conflict_sigmas": conflict_sigmas,
                           "fusion": "random effects: DerSimonian-Laird between-drive variance pooled over the "
                           "campaign (a sign's own where larger, from 3 drives); see geoloc/campaign.py"},
            "between_drive_sigma_m": tau,
            "calibration": fleet_calibration(drives),
            "counts": {"signs": len(signs), **{s: int((signs["status"] == s).sum()) for s in STATUSES},
                       "review_rows": len(review), "objects": len(members)}}
    return Campaign(signs, members, review, meta)


def fleet_calibration(drives: list[Drive]) -> dict:
    """What the drives' calibrations say together (campaign.json `calibration`): how many were fitted, and per
    parameter the mean of the fitted corrections with its standard error, weighted by their variances. A mean
    well beyond its standard error is an error common to the fleet (the same car, the same mounting, the same
    receiver), which every uncalibrated drive carries too and which no fusion across drives can see: calibrate
    those drives, or apply it to them."""
    fitted = [d for d in drives if d.calibration is not None and d.calibration.kind != "prior"]
    out = {"n_drives": len(drives), "n_calibrated": len(fitted),
           "n_prior": sum(1 for d in drives if d.calibration is not None and d.calibration.kind == "prior"),
           "n_unmodelled": sum(1 for d in drives if d.calibration is None), "mean_of_fitted": {}}
    names = sorted({n for d in fitted for n in d.calibration.fitted})
    for n in names:
        vals, var = [], []
        for d in fitted:
            c = d.calibration
            if n in c.fitted:
                vals.append(c.latency_ms if n == "latency_ms" else c.value(n))
                var.append(max(c.sigma(n) ** 2, 1e-12))
        w = 1.0 / np.asarray(var)
        mean = float(np.sum(w * np.asarray(vals)) / w.sum())
        se = float(np.sqrt(1.0 / w.sum()))
        spread = float(np.std(vals, ddof=1)) if len(vals) > 1 else float("nan")
        out["mean_of_fitted"][n] = {"mean": mean, "standard_error": se, "spread": spread, "n": len(vals),
                                    "beyond_3_se": bool(n != "latency_ms" and abs(mean) > 3 * se)}
    return out


def _calibrations_by_session(sessions, names, calibrations: dict) -> list:
    """Each session's calibration from {key: Calibration}, a key being the session as given, its name or its
    resolved path."""
    out, used = [], set()
    for s, n in zip(sessions, names, strict=True):
        src = _source(s)
        keys = [src, n] + ([str(Path(src).resolve())] if "://" not in src else [])
        hit = next((k for k in keys if k in calibrations), None)
        out.append(calibrations.get(hit) if hit is not None else None)
        if hit is not None:
            used.add(hit)
    unknown = [k for k in calibrations if k not in used]
    if unknown:
        raise InputError(f"a calibration is given for {unknown[0]!r}, which is none of the sessions", "--calibration")
    return out


def _now() -> str:
    from geoloc.session import now_iso

    return now_iso()


def _sign_id(k: int) -> str:
    return f"C{k + 1:04d}"


def _sign_order(obj: _Obj, label: np.ndarray) -> list[int]:
    """The signs in the order of their ids: by the first session (in the order given) that has them, then by
    that session's object order."""
    first = {int(s): int(np.flatnonzero(label == s).min()) for s in np.unique(label)}
    return sorted(first, key=lambda s: (obj.drive[first[s]], obj.row[first[s]]))


def _code_text(codes_list: list[frozenset], raw: list[str]) -> str:
    """The sign's code: the most common non-empty code among its members (as the analyst typed it)."""
    known = [r for c, r in zip(codes_list, raw, strict=True) if c]
    return Counter(known).most_common(1)[0][0] if known else ""


def _sign_tables(obj: _Obj, label: np.ndarray, fz: dict, drives: list[Drive], conflict_sigmas: float
                 ) -> tuple[pd.DataFrame, pd.DataFrame]:
    rows, review = [], []
    for k, s in enumerate(_sign_order(obj, label)):
        m = np.flatnonzero(label == s)
        e, n, sig, t2 = fz["fused"][s]
        lat, lon = geodesy.latlon_from_utm33(np.array([e]), np.array([n]))
        est = [drives[obj.drive[i]].estimates.iloc[obj.row[i]] for i in m]
        raw = [str(r["sign_code"]) if pd.notna(r["sign_code"]) else "" for r in est]
        codes = [obj.codes[i] for i in m]
        known = [c for c in codes if c]
        disagree = any(codes_agree(a, b) is False for a_i, a in enumerate(known) for b in known[a_i + 1:])
        off = fz["offset_m"][m]
        spread = float(np.sqrt(np.sum(off**2) / (len(m) - 1))) if len(m) > 1 else float("nan")
        conflicts = []
        if disagree:
            conflicts.append("codes_disagree")
        if fz["outlier"][m].any():
            conflicts.append("spread_beyond_3_sigma")
        status = "review" if conflicts else ("ok" if len(m) > 1 else "single_drive")
        statuses = [str(r["review_status"]).lower() for r in est]
        rstat = "needs_review" if conflicts else ("confirmed" if all(x == "confirmed" for x in statuses)
                                                  else "draft")
        names = [drives[obj.drive[i]].name for i in m]
        row = {"sign_id": _sign_id(k), "kind": obj.kind[m[0]], "sign_code": _code_text(codes, raw),
               "e_utm33": e, "n_utm33": n, "lat": float(lat[0]), "lon": float(lon[0]), "sigma_m": sig,
               "n_drives": len(m), "drives": ";".join(names), "spread_m": spread,
               "between_drive_sigma_m": float(np.sqrt(t2)), "max_offset_m": float(off.max()),
               "n_obs": int(sum(int(r["n_obs"]) for r in est)), "status": status, "conflicts": ";".join(conflicts),
               "review_status": rstat}
        rows.append(row)
        for c in conflicts:
            if c == "codes_disagree":
                detail = "; ".join(f"{nm}#{int(r['object_id'])}: {rc or '(none)'}"
                                   for nm, r, rc in zip(names, est, raw, strict=True))
            else:
                bad = [j for j, i in enumerate(m) if fz["outlier"][i]]
                detail = "; ".join(f"{names[j]}#{int(est[j]['object_id'])} {off[j]:.2f} m from the sign, "
                                   f"{fz['offset_sigmas'][m[j]]:.1f} sigma from the other drives" for j in bad)
                detail += f" (limit {conflict_sigmas:g} sigma)"
            review.append({**{c2: row[c2] for c2 in REVIEW_COLUMNS if c2 in row}, "conflict": c,
                           "codes_seen": ";".join(sorted({x for x in raw if x})), "detail": detail})
    return (pd.DataFrame(rows, columns=SIGN_COLUMNS), pd.DataFrame(review, columns=REVIEW_COLUMNS))


def _member_table(obj: _Obj, label: np.ndarray, fz: dict, drives: list[Drive], other) -> pd.DataFrame:
    sid = {s: _sign_id(k) for k, s in enumerate(_sign_order(obj, label))}
    rows = []

    def base(d, r):
        x = drives[d].estimates.iloc[r]
        return {"session": drives[d].name, "object_id": int(x["object_id"]), "kind": x["kind"],
                "sign_code": x["sign_code"], "e_utm33": float(x["e_utm33"]), "n_utm33": float(x["n_utm33"]),
                "sigma_m": float(x["sigma_m"]), "n_obs": int(x["n_obs"]), "review_status": x["review_status"],
                "analyst": x["analyst"]}

    for i in range(len(label)):
        rows.append({**base(obj.drive[i], obj.row[i]), "sign_id": sid[int(label[i])],
                     "role": "outlier" if fz["outlier"][i] else "member", "offset_m": float(fz["offset_m"][i]),
                     "offset_sigmas": float(fz["offset_sigmas"][i])})
    for d, r, role in other:
        rows.append({**base(d, r), "sign_id": "", "role": role, "offset_m": np.nan, "offset_sigmas": np.nan})
    df = pd.DataFrame(rows, columns=MEMBER_COLUMNS)
    order_of = {dr.name: k for k, dr in enumerate(drives)}
    df["_d"] = df["session"].map(order_of)
    return df.sort_values(["_d", "object_id"], kind="stable").drop(columns="_d").reset_index(drop=True)


# ------------------------------------------------------------------------------------------------ files


def _rounded(df: pd.DataFrame) -> pd.DataFrame:
    from geoloc.io import round_columns

    return round_columns(df, _ROUND)


def write_campaign(campaign: Campaign, out_dir) -> Path:
    """Write the campaign folder (docs/campaign-format.md): built beside `out_dir` and renamed into place, so a
    reader sees the old campaign or the complete new one (`geoloc.io.replace_dir_atomically`)."""
    from geoloc.io import atomic_write_text, json_safe, replace_dir_atomically, write_csv_atomic

    out_dir = Path(out_dir)
    with replace_dir_atomically(out_dir) as tmp:
        atomic_write_text(tmp / CAMPAIGN_FILE, json.dumps(json_safe(campaign.meta), indent=2) + "\n")
        write_csv_atomic(_rounded(campaign.signs), tmp / SIGNS_FILE)
        write_csv_atomic(_rounded(campaign.members), tmp / MEMBERS_FILE)
        write_csv_atomic(_rounded(campaign.review), tmp / REVIEW_FILE)
    return out_dir


def read_campaign(campaign_dir) -> Campaign:
    """A campaign folder back (InputError naming the file for anything missing or malformed)."""
    from geoloc.io import read_csv_checked

    d = Path(campaign_dir)
    if not d.is_dir():
        raise InputError("no such campaign folder", str(d))
    p = d / CAMPAIGN_FILE
    try:
        meta = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"not a campaign folder (no {CAMPAIGN_FILE})", str(d)) from None
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise InputError(f"not readable JSON ({exc})", str(p)) from None
    if not isinstance(meta, dict) or meta.get("format") != CAMPAIGN_FORMAT:
        raise InputError(f"not a campaign file (no \"format\": \"{CAMPAIGN_FORMAT}\")", str(p))
    signs = read_csv_checked(d / SIGNS_FILE, required=["sign_id", "e_utm33", "n_utm33", "sigma_m", "status"],
                             numeric=["e_utm33", "n_utm33", "sigma_m"], nonempty=["sign_id"],
                             optional_numeric=["lat", "lon", "n_drives", "spread_m", "max_offset_m", "n_obs"])
    members = read_csv_checked(d / MEMBERS_FILE, required=["session", "object_id", "sign_id", "role"],
                               optional_numeric=["e_utm33", "n_utm33", "sigma_m", "n_obs", "offset_m",
                                                 "offset_sigmas"])
    review = read_csv_checked(d / REVIEW_FILE, required=["sign_id", "conflict"])
    for c in ("sign_code", "drives", "conflicts", "kind", "review_status"):
        if c not in signs.columns:
            signs[c] = ""
    return Campaign(signs, members, review, meta)


def campaign_estimates(campaign: Campaign) -> pd.DataFrame:
    """The fused signs as the estimates table of a report (`object_id` = the sign id, `analyst` = the sessions'
    analysts, `note` = the drives and the conflicts)."""
    s = campaign.signs
    analysts = {m["name"]: ",".join(m.get("analysts", [])) for m in campaign.meta.get("sessions", [])}
    who = [",".join(sorted({a for dn in str(dr).split(";") for a in analysts.get(dn, "").split(",") if a}))
           for dr in s["drives"]]
    note = [f"campaign sign on {int(k)} drive(s): {dr}" + (f"; review: {c}" if c else "")
            for k, dr, c in zip(s["n_drives"], s["drives"], s["conflicts"], strict=True)]
    return pd.DataFrame({"object_id": s["sign_id"].astype(str), "kind": s.get("kind", "sign"),
                         "sign_code": s["sign_code"], "e_utm33": s["e_utm33"].astype(float),
                         "n_utm33": s["n_utm33"].astype(float), "lat": s["lat"].astype(float),
                         "lon": s["lon"].astype(float), "sigma_m": s["sigma_m"].astype(float),
                         "n_obs": s["n_obs"], "review_status": s["review_status"], "analyst": who,
                         "reviewed_by": "", "note": note})


def default_nvdb_dir(campaign: Campaign) -> Path | None:
    """The NVDB cache of the first session's recording that has one (`RECORDING/nvdb`), or None."""
    for m in campaign.meta.get("sessions", []):
        rec = m.get("recording") or ""
        if rec and (Path(rec) / "nvdb").is_dir():
            return Path(rec) / "nvdb"
    return None


def campaign_report(campaign: Campaign, nvdb_dir, out_dir, analyst: str, name: str = "", **kw) -> dict:
    """The NVDB correction report of a campaign's fused signs, through the one report pipeline
    (`geoloc.workflow.nvdb_report`; keyword arguments go there). Without a view check: the signs NVDB has that
    no drive measured are listed as not seen with `view_checked` False."""
    from geoloc.nvdb import load_cache
    from geoloc.workflow import load_nvdb, nvdb_report

    nvdb = load_nvdb(nvdb_dir)
    if not nvdb.available:
        load_cache(nvdb_dir)  # raises the InputError that says what is wrong with the folder
        raise InputError(nvdb.problem, str(nvdb_dir))
    return nvdb_report(campaign_estimates(campaign), nvdb, out_dir, name or campaign.meta.get("name") or "campaign",
                       analyst, **kw)
