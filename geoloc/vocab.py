"""The shared vocabulary: every name, status and default that more than one module (or the app and the CLI) uses.

One definition each; everything else imports it from here.
"""

from __future__ import annotations

import math

# locating: the paper's method and ours (geoloc.locate)
MODES = ("precise", "paper")
DEFAULT_MODE = "precise"
MAX_LATENCY_MS = 2000.0  # the GNSS latency a session accepts, either sign
# how an object's clicks become one position (geoloc.triangulate): the 3D point where the clicks span enough
# parallax ("auto"), always the ground-plane fusion ("ground"), or always the 3D point when it can be found ("3d")
FUSE_METHODS = ("auto", "ground", "3d")

# what analysts annotate (geoloc.session) and the one spelling the UI shows for each
KINDS = ("sign", "marker")
KIND_LABELS = {"sign": "traffic sign", "marker": "control marker"}

# review (geoloc.review): statuses, the actions between them, and their labels everywhere (panel, map, exports)
REVIEW_STATUSES = ("draft", "needs_review", "confirmed", "rejected")
STATUS_LABELS = {"draft": "draft", "needs_review": "needs review", "confirmed": "confirmed", "rejected": "rejected"}
ACTIONS = {"submit": "needs_review", "confirm": "confirmed", "reject": "rejected", "send_back": "draft",
           "reopen": "needs_review"}
ACTION_LABELS = {"submit": "send for review", "confirm": "confirm", "reject": "reject", "send_back": "send back",
                 "reopen": "reopen for review"}
NO_CODE = "(none)"  # the sign-code filter / dropdown value for objects without a code

# matching estimates with NVDB (geoloc.matching, geoloc.report, the app's map) and with CPOS truth
MATCH_RADIUS_M = 10.0  # an NVDB sign point within this of an estimate can be its record
MATCH_THRESHOLD_M = 1.0  # a matched record farther than this from the estimate needs a correction
SEEN_RANGE_M = 30.0  # an NVDB sign farther than this from every camera position was not seen on the drive
TRUTH_MATCH_M = 5.0  # a fused object is compared with the nearest CPOS truth object of its kind within this

# NVDB object types (NVDB API Les V4 `vegobjekttyper`)
TYPE_SKILTPUNKT = 95  # sign point: the position of a sign assembly
TYPE_SKILTPLATE = 96  # sign plate: the sign number (`Skiltnummer`), a child of its sign point


# sign codes (the Norwegian sign numbers, e.g. "362.50"): how they are compared everywhere


def normalize_codes(value) -> frozenset[str]:
    """A sign-code cell ("362.50", "362.50;808", a list, NaN) -> a set of normalised codes."""
    if value is None:
        return frozenset()
    if isinstance(value, list | tuple | set | frozenset):
        items = value
    else:
        if isinstance(value, float) and math.isnan(value):
            return frozenset()
        items = str(value).replace(",", ";").split(";")
    return frozenset(c.strip().upper().replace(" ", "") for c in items if str(c).strip() and str(c) != "nan")


def codes_agree(a: frozenset[str], b: frozenset[str]) -> bool | None:
    """True if some code is in both (or one is the other's main number), False if none, None if unknown."""
    if not a or not b:
        return None
    for x in a:
        for y in b:
            if x == y or y.startswith(x + ".") or x.startswith(y + "."):
                return True
    return False


# Skiltnummer (Skiltforskriften / NVDB "Skiltnummer") of signs often met on a drive; free text is allowed too.
SIGN_CODES: list[tuple[str, str]] = [
    ("100.1", "Farlig høyresving"), ("100.2", "Farlig venstresving"), ("102.1", "Farlige svinger (høyre)"),
    ("102.2", "Farlige svinger (venstre)"), ("104.1", "Bratt bakke, stigning"), ("104.2", "Bratt bakke, fall"),
    ("106.1", "Smalere veg"), ("108", "Ujevn veg"), ("109", "Fartshump"), ("110", "Vegarbeid"),
    ("142", "Barn"),
    ("202", "Vikeplikt"), ("204", "Stopp"), ("206", "Forkjørsveg"), ("208", "Slutt på forkjørsveg"),
    ("210", "Forkjørskryss"), ("212", "Vikeplikt overfor møtende"), ("214", "Møtende har vikeplikt"),
    ("302", "Innkjøring forbudt"), ("306.0", "Forbudt for alle kjøretøy"), ("362", "Fartsgrense"),
    ("366", "Fartsgrensesone"), ("368", "Slutt på fartsgrensesone"), ("370", "Stans forbudt"),
    ("372", "Parkering forbudt"), ("516", "Gangfelt"), ("600", "Serviceskilt"),
    ("701.1", "Tabellorienteringstavle"), ("802", "Avstand (underskilt)"),
]
