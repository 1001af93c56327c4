"""Text that reaches the browser: escaping, the sign-code dropdown (its codes: `geoloc.vocab.SIGN_CODES`), and
the sentences that phrase the library's codes (a refused click, a new session's latency, what a command did and
what the listeners hear: `geoloc.workflow.OUTCOMES`, where a 3D estimate's base is).

viser renders markdown with raw HTML enabled (and `add_html` is raw HTML), so every text that comes from a person or
a file (notes, sign codes, analyst names, NVDB texts, file names) goes through `md()` before it is put into markdown:
HTML special characters become entities and markdown syntax characters are backslash-escaped, so `<script>` shows
as the text `<script>`. Scene labels and dropdown options are drawn as plain text by viser and need only
`plain()` (control characters removed, length capped).
"""

from __future__ import annotations

import html
import re

import numpy as np

from geoloc.vocab import ACTION_LABELS, NO_CODE, SIGN_CODES, STATUS_LABELS

OTHER_CODE = "(other: type below)"
# why a new session starts with its latency (`geoloc.workflow.new_session_settings`), in the start-up line
NEW_SESSION_LATENCY = {"declared": "from recording.json",
                       "unobservable": "NOT SET: the recording says this drive cannot tell it; 0 ms assumed",
                       "undeclared": "NOT SET: the recording declares none; 0 ms assumed"}
# what the Kind dropdown shows for each stored kind (geoloc.vocab.KINDS), the words of the user guide
KIND_LABELS = {"sign": "sign", "marker": "control marker"}


# a refused click (`geoloc.workflow.ClickResult.refusal`), in the analyst's words
REFUSAL_TEXT = {
    "no_analyst": "Not stored: enter your name first (Analyst, top of the panel).",
    "unreadable_frame": "Not stored: this frame could not be read, so there is nothing to click on.",
    "outside_image": "Not stored: the click is outside the image.",
    "outside_field": "Not stored: that pixel is outside the camera model's valid field of view.",
    "above_horizon": "Not stored: that point is above the horizon (its ray meets no ground within 500 m). "
                     "Click where the pole meets the ground.",
    "no_pose": "Not stored: there is no GNSS position at this frame's time.",
    "car_mask": "Not stored: that is the car's bonnet (the rig's car-mask). Click on the road.",
    "behind_camera": "Not stored: that point is behind the camera.",
}


def click_text(r) -> str:
    """What the panel says of a click (`geoloc.workflow.ClickResult`): why it was not stored, or what it stored."""
    if not r.ok:
        return REFUSAL_TEXT.get(r.refusal, f"Not stored: {r.refusal}")
    oid = r.change.object_id
    fused = f"; #{oid} now {r.n_obs} obs, ±{r.fused_sigma_m:.2f} m" if r.n_obs else ""
    return (f"Saved: {'new object ' if r.new_object else ''}#{oid} observation at ({r.u:.1f}, {r.v:.1f}) px: "
            f"{r.range_m:.1f} m from the camera, ±{r.sigma_m:.2f} m{fused}.")


def _proposals_accepted(v) -> str:
    oid = v["object_id"]
    fused = f"; #{oid} now {v['n_obs']} obs, ±{v['sigma_m']:.2f} m" if v["n_obs"] else ""
    return f"Saved: {v['accepted']} proposal(s) accepted as observations of #{oid}{fused}."


def _off_ground(v) -> str:
    why = "outside the image" if v["status"] == "outside_image" else str(v["status"]).replace("_", " ")
    return f"({v['u']:.1f}, {v['v']:.1f}) px: {why}"


CALIBRATION_CHANGE = {"apply": "applied a calibration", "revert": "reverted the calibration",
                      "undo": "undid a calibration change", "redo": "redid a calibration change"}


# what a command did and what the listeners hear (`geoloc.workflow.Outcome`, its code one of `OUTCOMES`), from its
# values; "" where the panel says nothing (the option was so already)
OUTCOME_TEXT = {
    "review.saved": lambda v: f"Saved: #{v['object_id']} {ACTION_LABELS[v['action']]} → {STATUS_LABELS[v['status']]}.",
    "comment.saved": lambda v: f"Saved: comment on #{v['object_id']}.",
    "proposals.accepted": _proposals_accepted,
    "auto_accept.set": lambda v: ("Proposals are now accepted automatically." if v["on"]
                                  else "Proposals are no longer accepted automatically."),
    "auto_accept.unchanged": lambda v: "",
    "settings.saved": lambda v: (f"Settings saved ({v['mode']}, latency {v['latency_ms']:g} ms); {v['recomputed']} "
                                 f"estimates recomputed from the stored pixels in {v['seconds'] * 1000:.0f} ms."),
    "settings.unchanged": lambda v: "Settings unchanged.",
    "pixel.ground": lambda v: (f"({v['u']:.1f}, {v['v']:.1f}) px: ground {v['range_m']:.1f} m from the camera, "
                               f"±{v['sigma_m']:.2f} m"),
    "pixel.off_ground": _off_ground,
    # the listeners' notices (the app logs them; every tab redraws from the read model)
    "clicked": lambda v: f"{v['analyst']} clicked #{v['object_id']}",
    "edited": lambda v: f"{v['analyst']} edited #{v['object_id']}",
    "observation_deleted": lambda v: f"{v['analyst']} deleted observation {v['observation_id']}",
    "object_deleted": lambda v: f"{v['analyst']} deleted #{v['object_id']}",
    "replayed": lambda v: f"{v['analyst']} {'redid' if v['redo'] else 'undid'} a change",
    "reviewed": lambda v: f"{v['analyst']}: {ACTION_LABELS.get(v['action'], v['action'])} #{v['object_id']}",
    "commented": lambda v: f"{v['analyst']} commented on #{v['object_id']}",
    "nvdb_marked": lambda v: f"{v['analyst']} marked NVDB {v['nvdb_id']} {v['mark'] or 'unmarked'}",
    "proposals_found": lambda v: f"{v['n']} proposals for #{v['object_id']}",
    "proposals_taken": lambda v: f"{v['analyst']} accepted {v['n']} proposals of #{v['object_id']}",
    "proposal_rejected": lambda v: f"a proposal of #{v['object_id']} rejected",
    "auto_accept_changed": lambda v: (f"{v['analyst']} turned automatic accepting of proposals "
                                      f"{'on' if v['on'] else 'off'}"),
    "settings_changed": lambda v: f"{v['analyst']} changed the settings: estimates recomputed",
    "latency_estimated": lambda v: "latency estimated",
    "estimates_3d": lambda v: "3D estimates updated",
    "changed_elsewhere": lambda v: "changed in another annotator",
    "reloaded": lambda v: "reloaded from the store",
    "not_saved": lambda v: f"NOT SAVED: {v['problem']}",
    "calibration_fitted": lambda v: "calibration fitted",
    "calibration_changed": lambda v: f"{v['analyst']} {CALIBRATION_CHANGE[v['action']]}: estimates recomputed",
}


def outcome_text(o) -> str:
    """The sentence of a `geoloc.workflow.Outcome` (what a command did, what the listeners hear)."""
    return OUTCOME_TEXT[o.code](o.values)


def where_text(f) -> str:
    """Where a fused estimate's base is (`geoloc.workflow.Fused`): "base 0.80 m below the road (3D)" for a 3D
    estimate, "" for a ground-plane one."""
    dz = f.height_above_road_m
    if f.method != "3d" or not np.isfinite(dz):
        return ""
    if abs(dz) < 0.05:
        return "base at road level (3D)"
    return f"base {abs(dz):.2f} m {'below' if dz < 0 else 'above'} the road (3D)"


def kind_label(kind: str) -> str:
    return KIND_LABELS.get(kind, kind)


def kind_from_label(label: str) -> str:
    return next((k for k, v in KIND_LABELS.items() if v == label), label)


def code_options() -> list[str]:
    return [NO_CODE] + [f"{c} {name}" for c, name in SIGN_CODES] + [OTHER_CODE]


def option_for_code(code: str) -> str:
    """The dropdown option showing `code` (OTHER_CODE for a free-text code)."""
    if not code:
        return NO_CODE
    for c, name in SIGN_CODES:
        if c == code:
            return f"{c} {name}"
    return OTHER_CODE


def code_from_option(option: str) -> str | None:
    """The code of a dropdown option; None for OTHER_CODE (keep the free text)."""
    if option == NO_CODE:
        return ""
    if option == OTHER_CODE:
        return None
    return option.split(" ", 1)[0]


_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f]")
_MD_SPECIAL = re.compile(r"([\\`*_{}\[\]()#+\-.!|~>])")


def plain(text, limit: int = 200) -> str:
    """Text for places viser draws as plain text (labels, dropdown options, notifications)."""
    s = _CONTROL.sub(" ", str(text if text is not None else ""))
    return s if len(s) <= limit else s[: limit - 1] + "…"


def md(text, limit: int = 500) -> str:
    """Text safe inside viser markdown (raw HTML is rendered there): HTML-escaped, markdown-escaped, one line."""
    s = plain(text, limit).replace("\n", " ").replace("\r", " ")
    s = html.escape(s, quote=False)
    return _MD_SPECIAL.sub(r"\\\1", s)


def fmt_m(x, digits: int = 2) -> str:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return "–"
    return "–" if x != x else f"{x:.{digits}f}"
