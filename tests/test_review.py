"""The review workflow's pure logic (geoloc.review): transitions, the reviewer's queue, the object-list filters."""

from __future__ import annotations

import math

import pytest

from geoloc.errors import InputError
from geoloc.review import (
    ACTIONS,
    ALLOWED_FROM,
    NO_CODE,
    STATUSES,
    ObjectFilter,
    ReviewItem,
    actions_from,
    comment_thread,
    next_for_review,
    queue_position,
    review_queue,
    status_counts,
    transition,
)


def test_every_allowed_transition_and_only_those():
    for action, to in ACTIONS.items():
        for s in STATUSES:
            extra = {"reason": "wrong pole"} if action == "reject" else {}
            extra.update({"comment": "click the base"} if action == "send_back" else {})
            if s in ALLOWED_FROM[action]:
                tr = transition(s, action, **extra)
                assert tr.new_status == to and tr.old_status == s and tr.action == action
            else:
                with pytest.raises(InputError, match="cannot"):
                    transition(s, action, **extra)


def test_reject_needs_a_reason_send_back_needs_a_comment():
    with pytest.raises(InputError, match="reason"):
        transition("needs_review", "reject", reason="  ")
    with pytest.raises(InputError, match="comment"):
        transition("needs_review", "send_back", comment="")
    tr = transition("needs_review", "reject", reason="not a sign")
    assert tr.reason == "not a sign" and tr.comment == "Rejected: not a sign"  # the reason goes into the thread too
    tr = transition("confirmed", "send_back", comment="base is hidden, use frame 40")
    assert tr.new_status == "draft" and tr.reason == "" and tr.comment.startswith("base is hidden")
    assert transition("draft", "confirm", comment=" ok ").comment == "ok"
    assert transition("draft", "submit").comment == ""
    with pytest.raises(InputError, match="unknown review action"):
        transition("draft", "approve")
    with pytest.raises(InputError, match="unknown review status"):
        transition("done", "confirm")
    assert len(transition("draft", "reject", reason="x" * 5000).reason) == 2000


def test_actions_from():
    assert actions_from("draft") == ["submit", "confirm", "reject", "send_back"]
    assert actions_from("needs_review") == ["confirm", "reject", "send_back"]
    assert actions_from("confirmed") == ["reject", "send_back", "reopen"]


def items():
    # id, status, n_obs, t (drive order)
    return [ReviewItem(1, "draft", 2, 500), ReviewItem(2, "needs_review", 3, 900),
            ReviewItem(3, "needs_review", 1, 100), ReviewItem(4, "confirmed", 4, 300),
            ReviewItem(5, "draft", 0, None), ReviewItem(6, "rejected", 1, 50),
            ReviewItem(7, "draft", 1, 200), ReviewItem(8, "needs_review", 2, 900)]


def test_queue_needs_review_first_then_drafts_along_the_drive():
    q = [i.object_id for i in review_queue(items())]
    assert q == [3, 2, 8, 7, 1]  # draft 5 has no observation: nothing to look at
    assert [i.object_id for i in review_queue(items(), include_drafts=False)] == [3, 2, 8]
    assert queue_position(items(), 8) == (3, 5)
    assert queue_position(items(), 4) == (0, 5)


def test_next_walks_along_the_drive_and_wraps():
    its = items()
    assert next_for_review(its) == 3
    assert next_for_review(its, after=3) == 2
    assert next_for_review(its, after=2) == 8  # same time: by id
    assert next_for_review(its, after=8) == 3  # wraps within "needs review" before any draft
    assert next_for_review(its, after=4) == 2  # a confirmed object (just decided) continues from its place
    # once nothing needs review, the drafts come
    decided = [ReviewItem(i.object_id, "confirmed" if i.status == "needs_review" else i.status, i.n_obs, i.t_us)
               for i in its]
    assert next_for_review(decided, after=2) == 7  # nothing after t=900: wraps to the first draft
    assert next_for_review(decided, after=7) == 1
    assert next_for_review(decided, include_drafts=False) is None
    assert next_for_review([]) is None
    assert next_for_review(its, after=999) == 3  # unknown id: from the start
    # a draft the reviewer sent back waits for its analyst
    back = [ReviewItem(7, "draft", 1, 200, returned=True), ReviewItem(1, "draft", 2, 500)]
    assert [i.object_id for i in review_queue(back)] == [1]


def test_status_counts():
    assert status_counts(i.status for i in items()) == {"draft": 3, "needs_review": 3, "confirmed": 1, "rejected": 1}


ROWS = [
    {"id": 1, "review": "draft", "kind": "sign", "code": "362.50", "error_m": 0.12, "nvdb_offset_m": 4.2},
    {"id": 2, "review": "needs_review", "kind": "sign", "code": "362", "error_m": 0.62, "nvdb_offset_m": 0.3},
    {"id": 3, "review": "confirmed", "kind": "marker", "code": "", "error_m": math.nan, "nvdb_offset_m": math.nan},
    {"id": 4, "review": "rejected", "kind": "sign", "code": "202", "error_m": 1.5, "nvdb_offset_m": 8.0},
    {"id": 5, "review_status": "needs_review", "kind": "sign", "sign_code": "516", "error_m": None},
]


def ids(f):
    return [r.get("id") for r in f.apply(ROWS)]


def test_filters():
    assert ids(ObjectFilter()) == [1, 2, 3, 4, 5] and not ObjectFilter().active
    assert ids(ObjectFilter(statuses=frozenset({"needs_review"}))) == [2, 5]
    assert ids(ObjectFilter(kinds=frozenset({"marker"}))) == [3]
    assert ids(ObjectFilter(sign_code="362")) == [1, 2]  # the main number matches its sub-numbers
    assert ids(ObjectFilter(sign_code="362.50")) == [1, 2]
    assert ids(ObjectFilter(sign_code="516")) == [5]
    assert ids(ObjectFilter(sign_code=NO_CODE)) == [3]
    assert ids(ObjectFilter(min_error_m=0.5)) == [2, 4]  # unknown errors never pass a threshold
    assert ids(ObjectFilter(min_nvdb_offset_m=1.0)) == [1, 4]
    f = ObjectFilter(statuses=frozenset({"draft", "needs_review"}), kinds=frozenset({"sign"}), min_nvdb_offset_m=1.0)
    assert ids(f) == [1] and f.active
    assert f.describe() == "status draft or needs review · kind sign · NVDB offset > 1.00 m"
    assert ObjectFilter().describe() == "all objects"
    with pytest.raises(InputError):
        ObjectFilter(statuses=frozenset({"approved"}))
    with pytest.raises(InputError):
        ObjectFilter(min_error_m=-1)
    with pytest.raises(InputError):
        ObjectFilter(min_error_m=math.nan)


def test_comment_thread_by_time_then_id():
    c = [{"id": 3, "at": "2024-05-02T10:00:01"}, {"id": 1, "at": "2024-05-02T10:00:02"},
         {"id": 2, "at": "2024-05-02T10:00:01"}]
    assert [x["id"] for x in comment_thread(c)] == [2, 3, 1]


def test_the_disagreement_filter_keeps_only_flagged_objects():
    f = ObjectFilter(disagreeing=True)
    assert f.active and "ground/3D disagreement" in f.describe()
    rows = [{"id": 1, "disagrees": True}, {"id": 2, "disagrees": False}, {"id": 3}]
    assert [r["id"] for r in f.apply(rows)] == [1]
    assert [r["id"] for r in ObjectFilter().apply(rows)] == [1, 2, 3]
