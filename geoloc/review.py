"""The review workflow, pure: which status changes are allowed, the reviewer's queue, and the object-list filters.

No SQL and no UI: the session store (`geoloc.session.Session.review`) asks `transition()` and then writes the new
status, the comment and the audit rows in one transaction; the app (`annotator.review_panel`) asks
`review_items(view)` (of the session's read model), `next_for_review()` and `ObjectFilter.apply()`.

Statuses (`STATUSES`) and the actions between them (`ACTIONS`):

| action     | to           | from                          | needs        |
|------------|--------------|-------------------------------|--------------|
| submit     | needs_review | draft                         |              |
| confirm    | confirmed    | draft, needs_review, rejected |              |
| reject     | rejected     | draft, needs_review, confirmed| a reason     |
| send_back  | draft        | draft, needs_review, confirmed, rejected | a comment (what to fix) |
| reopen     | needs_review | confirmed, rejected           |              |

Only `confirmed` objects go into the NVDB corrections (`geoloc.report`); `rejected` ones are left out of matching.

The reviewer's queue (`review_queue`): objects in `needs_review` first, then (with `include_drafts`) drafts that
have at least one usable observation and were not sent back (a returned draft waits for its analyst to fix it and
send it for review again); within each group in the order of the drive (the time of the object's best
observation), so that walking the queue moves along the road. `next_for_review(items, after)` gives the first
object of the first non-empty group that comes after `after` along the drive, wrapping around: an object the
reviewer skips comes back at the end of the round, and one they decided leaves the queue.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from geoloc.errors import InputError
from geoloc.vocab import ACTION_LABELS, ACTIONS, NO_CODE, STATUS_LABELS, codes_agree, normalize_codes
from geoloc.vocab import REVIEW_STATUSES as STATUSES

ALLOWED_FROM = {
    "submit": ("draft",),
    "confirm": ("draft", "needs_review", "rejected"),
    "reject": ("draft", "needs_review", "confirmed"),
    "send_back": ("draft", "needs_review", "confirmed", "rejected"),
    "reopen": ("confirmed", "rejected"),
}
MAX_TEXT = 2000


@dataclass(frozen=True)
class Transition:
    """What a review action writes: the new status, the reason kept on the object, and the comment to add."""

    action: str
    old_status: str
    new_status: str
    reason: str
    comment: str


def _text(s) -> str:
    return ("" if s is None else str(s)).strip()[:MAX_TEXT]


def transition(current: str, action: str, reason: str = "", comment: str = "") -> Transition:
    """Check one review action on an object now in status `current`; InputError says why it is refused.

    `reason` is required to reject (it stays on the object as `review_reason`); `comment` is required to send an
    object back (it says what to fix) and optional otherwise; both are stored as a comment on the object."""
    if current not in STATUSES:
        raise InputError(f"unknown review status {current!r}", where="review_status")
    if action not in ACTIONS:
        raise InputError(f"unknown review action {action!r} (use {', '.join(ACTIONS)})", where="action")
    if current not in ALLOWED_FROM[action]:
        raise InputError(f"cannot {ACTION_LABELS[action]} an object that is {STATUS_LABELS[current]}",
                         where="review_status")
    reason, comment = _text(reason), _text(comment)
    if action == "reject" and not reason:
        raise InputError("a rejection needs a reason (type it in Reason first)", where="review_reason")
    if action == "send_back" and not comment:
        raise InputError("sending an object back needs a comment saying what to fix (type it in Comment first)",
                         where="comment")
    new = ACTIONS[action]
    keep_reason = reason if new == "rejected" else ""
    if action == "reject" and not comment:
        comment = f"Rejected: {reason}"
    return Transition(action, current, new, keep_reason, comment)


def actions_from(status: str) -> list[str]:
    """The actions allowed on an object in `status`, in `ACTIONS` order."""
    return [a for a, froms in ALLOWED_FROM.items() if status in froms]


# --------------------------------------------------------------------------------------------------- the queue


@dataclass(frozen=True)
class ReviewItem:
    """One object as the queue sees it. `t_us`: time of its best observation (None when it has none); `returned`:
    a draft a reviewer sent back (it left the queue until its analyst sends it for review again)."""

    object_id: int
    status: str
    n_obs: int = 0
    t_us: int | None = None
    returned: bool = False


def review_items(view) -> list[ReviewItem]:
    """Every live object of a `geoloc.workflow.SessionView` as the queue sees it, in id order: its `t_us` is the
    time of its most precise observation (`SessionView.best_observation`: the frame the app jumps to), so the
    queue runs along the drive; `returned`: a draft a reviewer sent back."""
    items = []
    for oid, o in view.objects.items():
        f = view.fused.get(oid)
        k = view.best_observation(oid)
        t_us = None if k is None else int(view.observations_of(oid)["t_us"][k])
        items.append(ReviewItem(oid, o.review_status, f.n_obs if f is not None else 0, t_us,
                                returned=o.review_status == "draft" and bool(o.reviewed_by)))
    return items


def _group(item: ReviewItem, include_drafts: bool) -> int | None:
    if item.status == "needs_review":
        return 0
    if include_drafts and item.status == "draft" and item.n_obs > 0 and not item.returned:
        return 1
    return None


def _drive_key(item: ReviewItem) -> tuple:
    t = item.t_us if item.t_us is not None else math.inf
    return (t, item.object_id)


def review_queue(items: Iterable[ReviewItem], include_drafts: bool = True) -> list[ReviewItem]:
    """Objects waiting for a reviewer, in review order (see the module docstring)."""
    keyed = [(g, _drive_key(i), i) for i in items if (g := _group(i, include_drafts)) is not None]
    keyed.sort(key=lambda x: (x[0], x[1]))
    return [i for _, _, i in keyed]


def next_for_review(items: Sequence[ReviewItem], after: ReviewItem | int | None = None,
                    include_drafts: bool = True) -> int | None:
    """The object the reviewer should look at next, or None when nothing waits.

    `after`: the object they are on (an item, or an id looked up in `items`), so the walk continues along the
    drive from there; its own status does not matter (it may just have been confirmed)."""
    queue = review_queue(items, include_drafts)
    if not queue:
        return None
    first_group = _group(queue[0], include_drafts)
    group = [i for i in queue if _group(i, include_drafts) == first_group]
    if isinstance(after, int) and not isinstance(after, bool):
        after = next((i for i in items if i.object_id == after), None)
    if after is not None:
        here = _drive_key(after)
        for i in group:
            if _drive_key(i) > here:
                return i.object_id
    return group[0].object_id


def queue_position(items: Sequence[ReviewItem], object_id: int, include_drafts: bool = True) -> tuple[int, int]:
    """(1-based position of `object_id` in the queue or 0 when it is not in it, queue length)."""
    q = review_queue(items, include_drafts)
    pos = next((k + 1 for k, i in enumerate(q) if i.object_id == object_id), 0)
    return pos, len(q)


def status_counts(statuses: Iterable[str]) -> dict[str, int]:
    out = {s: 0 for s in STATUSES}
    for s in statuses:
        out[s] = out.get(s, 0) + 1
    return out


# ------------------------------------------------------------------------------------------------- filters


def _finite(x) -> float | None:
    try:
        f = float(x)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


@dataclass(frozen=True)
class ObjectFilter:
    """Which objects the list shows. Empty sets / None / "" mean "any".

    `sign_code`: "362" matches "362" and "362.50" (codes agree up to the main number, as in NVDB matching);
    `NO_CODE` matches objects without a code. `min_error_m`: only objects whose error against CPOS truth is
    known and above it. `min_nvdb_offset_m`: only objects matched to an NVDB sign that is further than it.
    `disagreeing`: only objects whose ground-plane and 3D estimates disagree by more than 3 sigma (the base is
    probably off the road plane: check it)."""

    statuses: frozenset[str] = field(default_factory=frozenset)
    kinds: frozenset[str] = field(default_factory=frozenset)
    sign_code: str = ""
    min_error_m: float | None = None
    min_nvdb_offset_m: float | None = None
    disagreeing: bool = False

    def __post_init__(self):
        bad = set(self.statuses) - set(STATUSES)
        if bad:
            raise InputError(f"unknown review status {sorted(bad)[0]!r} in the filter", where="status filter")
        for name in ("min_error_m", "min_nvdb_offset_m"):
            v = getattr(self, name)
            if v is not None and (_finite(v) is None or float(v) < 0):
                raise InputError(f"{name} must be a number of metres >= 0", where=name)

    @property
    def active(self) -> bool:
        return bool(self.statuses or self.kinds or self.sign_code.strip() or self.min_error_m is not None
                    or self.min_nvdb_offset_m is not None or self.disagreeing)

    def matches(self, row: dict) -> bool:
        """`row`: `review` (or `review_status`), `kind`, `code` (or `sign_code`), `error_m`, `nvdb_offset_m`."""
        status = row.get("review", row.get("review_status", "draft"))
        if self.statuses and status not in self.statuses:
            return False
        if self.kinds and row.get("kind") not in self.kinds:
            return False
        want = self.sign_code.strip()
        if want:
            code = str(row.get("code", row.get("sign_code", "")) or "").strip()
            if want == NO_CODE:
                if code:
                    return False
            elif not code or not codes_agree(normalize_codes(want), normalize_codes(code)):
                return False
        if self.min_error_m is not None:
            e = _finite(row.get("error_m"))
            if e is None or e <= self.min_error_m:
                return False
        if self.min_nvdb_offset_m is not None:
            o = _finite(row.get("nvdb_offset_m"))
            if o is None or o <= self.min_nvdb_offset_m:
                return False
        if self.disagreeing and not row.get("disagrees", False):
            return False
        return True

    def apply(self, rows: Iterable[dict]) -> list[dict]:
        return [r for r in rows if self.matches(r)]

    def describe(self) -> str:
        """One line for people, e.g. "status needs review or draft · sign code 362 · error > 0.50 m"."""
        parts = []
        if self.statuses:
            parts.append("status " + " or ".join(STATUS_LABELS[s] for s in STATUSES if s in self.statuses))
        if self.kinds:
            parts.append("kind " + " or ".join(sorted(self.kinds)))
        if self.sign_code.strip():
            parts.append(f"sign code {self.sign_code.strip()}")
        if self.min_error_m is not None:
            parts.append(f"error > {self.min_error_m:.2f} m")
        if self.min_nvdb_offset_m is not None:
            parts.append(f"NVDB offset > {self.min_nvdb_offset_m:.2f} m")
        if self.disagreeing:
            parts.append("ground/3D disagreement")
        return " · ".join(parts) if parts else "all objects"


def comment_thread(comments: Iterable, key=None) -> list:
    """Comments oldest first (by time, then id): the thread of one object. Items: dicts or objects with `at`, `id`."""
    def k(c):
        if isinstance(c, dict):
            return (str(c.get("at", "")), int(c.get("id", 0)))
        return (str(getattr(c, "at", "")), int(getattr(c, "id", 0)))
    return sorted(comments, key=key or k)
