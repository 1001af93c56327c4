"""The library speaks in codes, the shell phrases them: the workflow's commands return typed results (a
`ClickResult` with a refusal code, an `Outcome` with a code of `OUTCOMES` and its values), never a sentence; the
listeners hear `Outcome`s; every code has its sentence in `annotator.text`, the one place for the app's wording."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import pandas as pd
import pytest

from annotator.text import OUTCOME_TEXT, REFUSAL_TEXT, outcome_text
from geoloc.workflow import OUTCOMES, REFUSALS, Outcome

CAM = "C3_tricam120"
WORKFLOW = Path(__file__).resolve().parents[1] / "geoloc" / "workflow"


def test_every_code_has_its_sentence_in_the_shell_and_no_sentence_lacks_a_code():
    assert set(OUTCOME_TEXT) == set(OUTCOMES)
    assert set(REFUSAL_TEXT) == set(REFUSALS)


def test_an_outcome_with_an_unknown_code_is_refused_and_a_known_one_is_read_only():
    with pytest.raises(ValueError, match="OUTCOMES"):
        Outcome("Saved: comment on #3.")
    values = {"object_id": 3}
    o = Outcome("comment.saved", values)
    values["object_id"] = 4
    assert o.values["object_id"] == 3 and outcome_text(o) == "Saved: comment on #3."
    with pytest.raises(TypeError):
        o.values["object_id"] = 5


def _sentences(tree: ast.AST):
    """(line, source) of each place that returns a sentence or hands one to the listeners."""
    def sentence(node) -> bool:
        if isinstance(node, ast.JoinedStr):
            return True
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            return " " in node.value.strip()
        if isinstance(node, (ast.BinOp, ast.IfExp)):
            return any(sentence(n) for n in ast.iter_child_nodes(node))
        return False

    for node in ast.walk(tree):
        if isinstance(node, ast.Return) and node.value is not None and sentence(node.value):
            yield node.lineno, ast.unparse(node)
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                and node.func.attr in ("_notify", "_after") and len(node.args) > 1 and sentence(node.args[1])):
            yield node.lineno, ast.unparse(node)
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Attribute) and t.attr == "message"
                                                for t in node.targets):
            yield node.lineno, ast.unparse(node)


def test_the_workflow_package_returns_no_sentences_and_tells_its_listeners_none():
    checked, found = 0, []
    for p in sorted(WORKFLOW.glob("*.py")):
        checked += 1
        found += [f"{p.name}:{line}: {src}" for line, src in _sentences(ast.parse(p.read_text()))]
    assert checked >= 12 and not found, "\n".join(found)


def test_the_scan_finds_a_sentence():  # the test above could not fail if the scan found nothing
    src = ('def f(self, oid):\n    self._notify(None, f"{oid} done")\n    return "Saved: all."\n'
           'def g(ch):\n    ch.message = "x"\n')
    assert len(list(_sentences(ast.parse(src)))) == 3
    assert not list(_sentences(ast.parse('def f(self):\n    self._notify(None, Outcome("reloaded"))\n'
                                         '    return ""\n')))


def _truth(sim_rec, object_id="S1"):
    c = pd.read_csv(Path(sim_rec.path) / "clicks_truth.csv")
    return c[(c["object_id"] == object_id) & (c["camera"] == CAM) & (c["distance_m"] > 6)].sort_values("frame")


def test_commands_return_outcomes_the_shell_phrases_as_before(sim_rec, sim_flow):
    heard = []
    sim_flow.listeners.append(lambda change, notice: heard.append(notice))
    c = _truth(sim_rec)
    r0 = c.iloc[0]
    frame, u, v = int(r0["frame"]), float(r0["u"]), float(r0["v"])
    click = sim_flow.add_click("kari", CAM, frame, u, v)
    assert click.ok
    oid = click.change.object_id

    got = {}

    def run(name, out):
        assert isinstance(out, Outcome) and out.code in OUTCOMES, (name, out)
        got[name] = out
        return outcome_text(out)

    ground = run("probe", sim_flow.pixel_info(CAM, frame, u, v))
    assert ground == (f"({u:.1f}, {v:.1f}) px: ground {got['probe'].values['range_m']:.1f} m from the camera, "
                      f"±{got['probe'].values['sigma_m']:.2f} m")
    assert got["probe"].values["range_m"] == pytest.approx(click.range_m)
    assert run("outside", sim_flow.pixel_info(CAM, frame, -50.0, 10.0)) == "(-50.0, 10.0) px: outside the image"
    sky = run("sky", sim_flow.pixel_info(CAM, frame, u, 5.0))
    assert got["sky"].code == "pixel.off_ground" and math.isnan(got["sky"].values["range_m"])
    assert sky == f"({u:.1f}, 5.0) px: {got['sky'].values['status'].replace('_', ' ')}"

    assert run("submit", sim_flow.review_object("kari", oid, "submit")) == \
        f"Saved: #{oid} send for review → needs review."
    assert got["submit"].values["status"] == "needs_review" and got["submit"].change is not None
    assert run("comment", sim_flow.add_comment("rita", oid, "base hidden by snow?")) == f"Saved: comment on #{oid}."

    assert run("auto on", sim_flow.set_auto_accept("kari", True)) == "Proposals are now accepted automatically."
    assert run("auto again", sim_flow.set_auto_accept("kari", True)) == ""  # the panel says nothing: it was so
    assert got["auto again"].code == "auto_accept.unchanged"
    assert run("auto off", sim_flow.set_auto_accept("kari", False)) == "Proposals are no longer accepted automatically."

    saved = run("settings", sim_flow.apply_settings("kari", "precise", 40.0))
    assert saved.startswith("Settings saved (precise, latency 40 ms); 1 estimates recomputed from the stored "
                            "pixels in ") and saved.endswith(" ms.")
    assert run("same", sim_flow.apply_settings("kari", "precise", 40.0)) == "Settings unchanged."

    # proposals: two frames of the same sign, where the truth puts its base, accepted as the worker's would be
    more = c.iloc[[2, 4]]
    with sim_flow.lock:
        sim_flow._proposals[oid] = pd.DataFrame({"camera": CAM, "frame": more["frame"].astype(int).to_numpy(),
                                                 "t_us": [sim_flow.frame_t_us(CAM, int(f)) for f in more["frame"]],
                                                 "u": more["u"].to_numpy(float), "v": more["v"].to_numpy(float),
                                                 "score": 0.9})
    accepted = run("accept", sim_flow.accept_proposals("kari", oid))
    f = sim_flow.fused[oid]
    assert accepted == (f"Saved: 2 proposal(s) accepted as observations of #{oid}; #{oid} now 3 obs, "
                        f"±{f.sigma_m:.2f} m.")
    assert got["accept"].change.action_id and f.n_obs == 3

    # what the listeners heard: codes, each phrased by the shell; none of them a sentence from these commands
    assert heard and all(isinstance(n, Outcome) and n.code in OUTCOMES for n in heard)
    codes = {n.code for n in heard}
    assert {"clicked", "reviewed", "commented", "auto_accept_changed", "settings_changed",
            "proposals_taken"} <= codes and "note" not in codes
    assert all(isinstance(outcome_text(n), str) for n in heard)
    assert outcome_text(next(n for n in heard if n.code == "clicked")) == f"kari clicked #{oid}"


def test_an_undo_that_keeps_an_object_says_so_from_codes(sim_rec, sim_flow):
    from annotator.workspace import replay_text

    c = _truth(sim_rec)
    a = sim_flow.add_click("ana", CAM, int(c.iloc[0]["frame"]), float(c.iloc[0]["u"]), float(c.iloc[0]["v"]))
    sim_flow.add_click("bo", CAM, int(c.iloc[3]["frame"]), float(c.iloc[3]["u"]), float(c.iloc[3]["v"]),
                       a.change.object_id)
    ch = sim_flow.undo_last("ana")
    assert ch.kept == [(a.change.object_id, 1)]
    assert replay_text(ch).endswith(f"#{a.change.object_id} stays: it has 1 other observation(s)")
