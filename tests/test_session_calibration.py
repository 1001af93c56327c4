"""geoloc.session_calibration and the workflow's calibration (the app's Calibration tab without a browser): on an
exact synthetic drive whose camera and latency are off by a known amount, the session's own clicks and control
markers give back the injected correction; Apply recomputes every estimate with it (audited, kept in the store
with a copy in session.json), Revert and undo restore them bit for bit; the reports record the calibration used.
A fit whose inputs changed since is refused, said how; on one PostgreSQL store, an Apply, Revert, undo or redo in
one process reaches the other's estimates."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from annotator.text import outcome_text
from geoloc import simulate as sim
from geoloc.locate import locate_arrays
from geoloc.plots import control_residuals_png
from geoloc.recording import open_recording
from geoloc.session import DEFAULT_SETTINGS, Session, UndoError
from geoloc.session_calibration import FitRunner, fit_inputs, run_fit
from geoloc.workflow import SessionWorkflow, estimate_record

pytestmark = pytest.mark.shared  # the NAPLab rig in ../shared/reference/rigs: fails (never skips) without it

CAM = "C3_tricam120"
INJECTED = {"calib_roll_deg": 0.0, "calib_pitch_deg": 0.2, "calib_yaw_deg": -0.15, "cam_height_m": 0.0,
            "gnss_latency_ms": 60.0}


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """The demo drive, exact but for the injected camera pitch and yaw and the GNSS latency (50 Hz fixes)."""
    k = sim.Knobs(**{**sim.Knobs.zero().to_dict(), "gnss_rate_hz": 50.0, **INJECTED})
    s = sim.simulate("demo", tmp_path_factory.mktemp("demo") / "rec", seed=1, knobs=k, frame_step=6,
                     jpeg_quality=50)
    return s


def _session(drive, tmp_path, settings=None, db=None) -> SessionWorkflow:
    """A session of the drive with every frame's (5 fps) exact click on every object (markers as markers), stored
    as an analyst's observations, opened as the app and the CLI open it (`db`: in this PostgreSQL store)."""
    rec = open_recording(drive.out_dir)
    folder = tmp_path / "session"
    folder.mkdir(parents=True)
    store = Session(db or folder / "session.sqlite")
    clicks = drive.clicks_truth
    kinds = drive.truth.set_index("object_id")["kind"]
    for name, g in clicks.groupby("object_id"):
        loc = locate_arrays(rec.rig, rec.track, g["camera"].to_numpy(), g["t_us"].to_numpy(np.int64),
                            g[["u", "v"]].to_numpy(float))
        oid = None
        for k, r in enumerate(g.itertuples()):
            ch = store.add_observation("kari", oid, r.camera, int(r.frame), int(r.t_us), float(r.u), float(r.v),
                                       estimate_record(loc, k),
                                       None if oid else {"kind": kinds[name], "sign_code": "", "note": name})
            oid = ch.object_id
    from geoloc.session import write_config

    settings = dict(settings or DEFAULT_SETTINGS)
    write_config(folder, drive.out_dir, settings)
    return SessionWorkflow(folder, rec, store, settings)


def _fit(flow, analyst="kari"):
    assert flow.start_calibration_fit(analyst)
    assert flow.wait_calibration_fit(300)
    return flow.calibration_fit


def _positions(flow):
    flow.wait_3d(120)
    return {o.id: (o.lat, o.lon) for o in flow.session.live_observations()}, \
        {i: (f.lat, f.lon, f.sigma_m) for i, f in flow.fused.items()}


def test_the_tab_fit_recovers_the_injected_correction_and_apply_revert_undo_restore(drive, tmp_path):
    flow = _session(drive, tmp_path)
    heard = []
    flow.listeners.append(lambda change, notice: heard.append(notice))
    try:
        pts = flow.calibration_controls()
        assert sorted(pts["truth_id"]) == ["M01", "M02", "M03"] and (pts["n_clicks"] > 10).all()
        assert flow.calibration.kind == "prior"
        before_obs, before_fused = _positions(flow)
        fit = _fit(flow)
        assert fit.state == "done", fit.problem
        cal = fit.calibration
        # the injected mounting error and latency, as the correction of the camera (exact clicks: to 0.01 deg)
        assert abs(cal.value(f"{CAM}.pitch_deg") - 0.2) < 0.01 and abs(cal.value(f"{CAM}.yaw_deg") + 0.15) < 0.01
        assert abs(cal.latency_ms - 60.0) < 2.0 and not fit.latency_unobservable
        assert fit.cameras[CAM]["pitch_sigma_deg"] > 0 and fit.lines[0].startswith("latency_ms=")
        assert (fit.control["residual_before_m"] > 0.1).all() and (fit.control["residual_after_m"] < 0.02).all()
        assert sorted(fit.control["truth_id"]) == ["M01", "M02", "M03"] and fit.n_control == 3
        assert fit.png[:8] == b"\x89PNG\r\n\x1a\n"
        # the fit changed nothing
        assert _positions(flow) == (before_obs, before_fused) and flow.calibration.kind == "prior"

        flow.apply_calibration("kari")
        saved = json.loads((flow.session_dir / "session.json").read_text())["settings"]
        assert saved["calibration"]["rig_sha256"] == cal.rig_out and saved["latency_source"] == "calibration"
        assert saved["latency_ms"] == pytest.approx(cal.latency_ms)
        assert flow.calibration.kind == "fitted" and flow.latency_ms == pytest.approx(cal.latency_ms)
        assert flow.rig is not flow.recording.rig
        applied_obs, applied_fused = _positions(flow)
        assert set(applied_obs) == set(before_obs) and all(applied_obs[k] != before_obs[k] for k in before_obs)
        # calibrated: every marker within a few cm of its truth (they were 0.1-0.4 m off)
        errs = {flow.fused[i].truth_id: flow.fused[i].error_m for i in pts["object_id"]}
        assert max(errs.values()) < 0.03, errs
        assert not flow.latency_status().doubtful
        # reports record it
        est = flow.estimates_frame()
        assert set(est["calibration"]) == {flow.calibration.label()} and "calibrated" in est["calibration"].iloc[0]

        flow.revert_calibration("kari")
        assert "calibration" not in json.loads((flow.session_dir / "session.json").read_text())["settings"]
        assert _positions(flow) == (before_obs, before_fused)  # bit for bit
        assert flow.calibration.kind == "prior" and flow.latency_source == "unset"

        flow.undo_last("kari")  # undo the revert: calibrated again
        assert _positions(flow) == (applied_obs, applied_fused)
        flow.undo_last("kari")  # undo the apply: as before
        assert _positions(flow) == (before_obs, before_fused)
        flow.undo_last("kari", redo=True)
        assert _positions(flow) == (applied_obs, applied_fused)
        log = flow.session.audit_log()
        whats = list(log["what"])
        for w in ("calibration.apply", "calibration.revert", "undo:calibration.revert", "undo:calibration.apply",
                  "redo:calibration.apply"):
            assert w in whats
        assert (log["what"] == "estimates.recompute").sum() >= 6
        row = log[log["what"] == "calibration.apply"].iloc[0]
        assert row["analyst"] == "kari"
        # the listeners heard codes, which the shell phrases
        assert "calibration fitted" in [outcome_text(n) for n in heard if n.code == "calibration_fitted"]
        said = [outcome_text(n) for n in heard if n.code == "calibration_changed"]
        assert said == ["kari applied a calibration: estimates recomputed",
                        "kari reverted the calibration: estimates recomputed",
                        "kari undid a calibration change: estimates recomputed",
                        "kari undid a calibration change: estimates recomputed",
                        "kari redid a calibration change: estimates recomputed"], said
    finally:
        flow.close()


def test_a_reopened_session_keeps_its_calibration_and_the_cli_reads_it(drive, tmp_path):
    from geoloc.workflow import open_workflow

    flow = _session(drive, tmp_path)
    try:
        fit = _fit(flow)
        flow.apply_calibration("kari")
        obs, fused = _positions(flow)
        label = flow.calibration.label()
    finally:
        flow.close()
    # the store holds the settings; session.json is a copy, so a stale copy does not undo the calibration
    saved = json.loads((tmp_path / "session" / "session.json").read_text())
    assert saved["settings"]["calibration"]["rig_sha256"] == fit.calibration.rig_out
    from geoloc.session import write_config

    write_config(tmp_path / "session", drive.out_dir, dict(DEFAULT_SETTINGS))
    again = open_workflow(tmp_path / "session", readonly=True)
    try:
        assert again.calibration.kind == "fitted" and again.calibration.label() == label
        assert again.rig.cameras[CAM].R_cam2rig.tolist() == fit.calibration.apply(again.recording.rig) \
            .cameras[CAM].R_cam2rig.tolist()
        assert not again.messages  # the stored estimates are current: no recompute needed
        assert _positions(again) == (obs, fused)
    finally:
        again.close()


def test_undo_of_an_apply_after_other_work_goes_back_in_order(drive, tmp_path):
    flow = _session(drive, tmp_path)
    try:
        _fit(flow)
        flow.apply_calibration("kari")
        oid = next(iter(flow.session.objects))
        flow.update_object("kari", oid, note="edited after calibrating")
        flow.undo_last("kari")  # the edit first
        assert flow.session.objects[oid].note != "edited after calibrating" and flow.calibration.kind == "fitted"
        flow.undo_last("kari")  # then the calibration
        assert flow.calibration.kind == "prior"
        r = flow.revert_calibration("kari")
        assert not r.ok and r.refusal == "not_calibrated" and r.change is None
        # someone else changed the calibration since: the redo is refused, nothing changes
        flow.apply_calibration("ola")
        with pytest.raises(UndoError, match="changed since"):
            flow.undo_last("kari", redo=True)
    finally:
        flow.close()


def test_latency_unobservable_is_said_not_silently_zero(drive, tmp_path):
    """Without control points and without the latency's signal (fit only the camera) the status still says what
    the latency rests on; a calibration whose latency was not observable says so in the status."""
    flow = _session(drive, tmp_path)
    try:
        st = flow.latency_status()
        assert st.unset and st.doubtful  # 0 ms assumed: said
        inputs = fit_inputs(flow)
        assert inputs.latency_source == "unset" and inputs.noise.latency_ms == 100.0
        none = type(inputs)(inputs.clicks, inputs.control.iloc[0:0], inputs.points.iloc[0:0], 0.0, "unset",
                            inputs.noise, 0)
        out = run_fit(none, flow.recording.rig, flow.track)
        assert out.state == "done"
        from dataclasses import replace

        fake = replace(out.calibration, meta={**out.calibration.meta, "unobservable": [
            {"parameter": "latency_ms", "sigma": 90.0, "assumed": 100.0, "reason": "constant speed"}]})
        flow.apply_calibration("kari", fake)
        st = flow.latency_status()
        assert st.source == "calibration" and st.observable is False and st.doubtful and "constant" in st.note
    finally:
        flow.close()


def test_a_second_run_while_one_runs_is_refused_and_bad_input_is_a_refusal(drive, tmp_path):
    flow = _session(drive, tmp_path)
    try:
        inputs = fit_inputs(flow)
        gate = __import__("threading").Event()
        r = FitRunner(on_done=lambda out: gate.set())
        assert r.start(inputs, flow.recording.rig, flow.track)
        assert not r.start(inputs, flow.recording.rig, flow.track)  # refused, not queued
        assert r.wait(300) and gate.wait(5) and r.outcome.done
        empty = type(inputs)(inputs.clicks.iloc[0:0], inputs.control.iloc[0:0], inputs.points.iloc[0:0], 0.0, "unset",
                             inputs.noise, 0)
        out = run_fit(empty, flow.recording.rig, flow.track)
        assert out.state == "refused" and out.problem_code == "no_clicks" and not out.done
    finally:
        flow.close()


def test_residual_plot_without_control_points_says_so():
    png = control_residuals_png(pd.DataFrame())
    assert png[:4] == b"\x89PNG"
    ctab = pd.DataFrame({"object_id": [1, 2], "truth_id": ["M01", "M02"], "residual_before_m": [0.3, 0.2],
                         "residual_after_m": [0.001, np.nan], "loo_error_m": [0.002, 0.003]})
    assert control_residuals_png(ctab) == control_residuals_png(ctab)  # deterministic bytes


@pytest.mark.filterwarnings("ignore:Queued a .* on a closed connection")  # the tab's last redraw after the stop
def test_the_calibration_tab_over_a_real_websocket(drive, tmp_path):
    """The app's Calibration tab driven through viser's protocol: it lists the markers with truth, Run fits in the
    background (a second Run meanwhile is refused), Apply recomputes the estimates and the status line says
    "calibrated", the tab's undo takes it back."""
    from waiting import wait_until

    from annotator.app import start
    from annotator.testing import WsClient

    _session(drive, tmp_path).close()
    app = start(tmp_path / "session", None, port=0, say=lambda m: None, analyst="kari")
    client = WsClient(app.url)
    try:
        client.ready(60)
        client.wait_for(lambda: client.markdown("Control points seen") and client.markdown("uncalibrated"), 60)
        table = client.markdown("Control points seen")
        assert all(m in table for m in ("M01", "M02", "M03"))
        before = {o.id: (o.lat, o.lon) for o in app.ws.flow.session.live_observations()}
        client.press("Run the calibration fit")
        client.press("Run the calibration fit")  # while the first runs: refused, said in the message line
        client.wait_for(lambda: client.markdown("**Fitted**"), 300)
        assert client.saw_markdown("A calibration fit is running already") or app.ws.flow.calibration_fit.run == 1
        assert app.ws.flow.calibration_fit.run == 1  # the second press started nothing
        client.wait_for(lambda: client.markdown("leave-one-out") and client.markdown("latency_ms="), 30)
        assert app.ws.flow.calibration.kind == "prior"  # nothing changes until Apply
        client.wait_for(lambda: not client.gui[client.uuid("Apply the calibration to the session")]["disabled"], 30)
        client.press("Apply the calibration to the session")
        client.wait_for(lambda: client.markdown("calibration applied"), 120)
        client.wait_for(lambda: client.markdown("**Applied**: this fit is the session's calibration"), 60)
        client.wait_for(lambda: (client.markdown("All changes saved") or "").endswith("calibrated"), 60)
        after = {o.id: (o.lat, o.lon) for o in app.ws.flow.session.live_observations()}
        assert all(after[k] != before[k] for k in before) and app.ws.flow.calibration.kind == "fitted"
        client.set("My changes", "Undo (Ctrl+Z)")
        client.wait_for(lambda: client.markdown("undone: applying the calibration"), 120)
        wait_until(lambda: app.ws.flow.calibration.kind == "prior", "the calibration undone")
        assert {o.id: (o.lat, o.lon) for o in app.ws.flow.session.live_observations()} == before
        client.wait_for(lambda: (client.markdown("All changes saved") or "").endswith("uncalibrated"), 60)
        # a click deleted since the fit: the tab says the fit is out of date, and Apply refuses it
        flow = app.ws.flow
        obs = flow.session.live_observations()[0]
        flow.remove_observation("kari", obs.id)
        client.wait_for(lambda: client.markdown("Out of date**: the fit is from before 1 change (1 click deleted)"),
                        60)
        n_audit = len(flow.session.audit_log())
        client.press("Apply the calibration to the session")
        said = client.wait_for(lambda: client.markdown("Not applied: the fit is from before 1 change"), 60)
        assert "1 click deleted" in said and "Run the calibration fit again" in said  # (escaped markdown)
        assert flow.calibration.kind == "prior" and len(flow.session.audit_log()) == n_audit
    finally:
        client.close()
        app.stop()


def test_apply_refuses_a_fit_whose_inputs_changed_and_says_how(drive, tmp_path):
    """A fit read the clicks, control points, latency and calibration of its moment; Apply of it after any of
    those changed is refused (`stale_fit`, with what changed) and changes nothing; an edit that does not enter the
    fit (a note) does not count; a new fit applies."""
    flow = _session(drive, tmp_path)
    try:
        fit = _fit(flow)
        assert fit.done and not flow.calibration_fit_staleness().stale
        oid = next(iter(flow.session.objects))
        flow.update_object("kari", oid, note="a note does not enter the fit")
        assert not flow.calibration_fit_staleness().stale
        before = _positions(flow)
        obs = flow.session.observations_of(oid)[0]
        flow.remove_observation("kari", obs.id)
        r = flow.apply_calibration("kari")
        assert not r.ok and r.refusal == "stale_fit" and r.change is None
        assert (r.stale.clicks_removed, r.stale.clicks_added, r.stale.n_changes) == (1, 0, 1)
        assert flow.calibration.kind == "prior" and "calibration" not in flow.settings
        assert "calibration.apply" not in set(flow.session.audit_log()["what"])
        flow.undo_last("kari")  # the click is back: the fit is current again
        assert not flow.calibration_fit_staleness().stale and _positions(flow) == before
        flow.apply_settings("kari", "precise", 25.0)  # a latency typed since
        st = flow.calibration_fit_staleness()
        assert st.latency_changed and st.n_changes == 1 and not flow.apply_calibration("kari").ok
        fit = _fit(flow)
        r = flow.apply_calibration("kari")
        assert r.ok and r.action == "apply" and r.n_estimates == len(flow.session.observations) and r.seconds > 0
        # applied: the calibration the fit saw is no longer the session's, so the same fit is not applied again
        assert flow.calibration_fit_applied and flow.calibration_fit_staleness().calibration_changed
        assert flow.apply_calibration("kari").refusal == "already_applied"
        assert flow.revert_calibration("kari").ok and not flow.calibration_fit_applied
        assert not flow.calibration_fit_staleness().stale  # back to what it was fitted on: it applies again
        assert flow.apply_calibration("kari").ok
        flow.remove_observation("kari", flow.session.observations_of(oid)[0].id)
        flow.remove_object("kari", [i for i in flow.calibration_controls()["object_id"]][0])
        st = flow.calibration_fit_staleness()
        assert st.control_removed == 1 and st.clicks_removed > 1
    finally:
        flow.close()


@pytest.mark.filterwarnings("ignore:Queued a .* on a closed connection")
def test_a_calibration_applied_in_one_process_reaches_the_other_on_postgresql(drive, tmp_path, pg_url):
    """Two workflows (two processes of a team session: a folder each) on one PostgreSQL store: an Apply in one
    recomputes the store's estimates, and the other hears it (NOTIFY), takes the calibration and fuses with it,
    without reopening; Revert, undo and redo of either follow the same way, and an undo after the other process
    changed the calibration is refused."""
    from waiting import wait_until

    a = _session(drive, tmp_path / "a", db=pg_url)
    (tmp_path / "b").mkdir()
    b = open_workflow_at(drive, tmp_path / "b", pg_url)
    try:
        before = _positions(a)
        assert _positions(b) == before and b.calibration.kind == "prior"

        def same(got, want):  # the clicks' positions bit for bit; the fused ones to rounding (0.1 mm; the 3D
            # least squares and the calibration's covariance, read back from JSON, sum in their own order)
            return got[0] == want[0] and got[1].keys() == want[1].keys() and all(
                np.allclose(got[1][k][:2], want[1][k][:2], rtol=0, atol=1e-9)
                and got[1][k][2] == pytest.approx(want[1][k][2], rel=1e-9) for k in got[1])

        def follows(flow, want, kind):
            wait_until(lambda: flow.calibration.kind == kind and flow.wait_3d(60) and same(_positions(flow), want),
                       f"the other process's estimates {kind}", timeout_s=120)

        fit = _fit(a)
        assert a.apply_calibration("kari").ok
        applied = _positions(a)
        assert not same(applied, before)
        follows(b, applied, "fitted")
        assert b.calibration.label() == a.calibration.label()
        assert b.latency_ms == pytest.approx(fit.calibration.latency_ms)
        assert b.rig.cameras[CAM].R_cam2rig.tolist() == a.rig.cameras[CAM].R_cam2rig.tolist()
        # its folder's session.json follows too
        saved = json.loads((tmp_path / "b" / "session" / "session.json").read_text())["settings"]
        assert saved["calibration"]["rig_sha256"] == fit.calibration.rig_out

        a.undo_last("kari")  # undo of Apply on PostgreSQL: both back to the rig as given
        assert same(_positions(a), before)
        follows(b, before, "prior")
        a.undo_last("kari", redo=True)
        assert same(_positions(a), applied)
        follows(b, applied, "fitted")

        r = b.revert_calibration("ola")  # Revert in the other process
        assert r.ok and r.action == "revert"
        follows(a, before, "prior")
        b.undo_last("ola")  # and its undo
        follows(a, applied, "fitted")
        b.undo_last("ola", redo=True)
        follows(a, before, "prior")
        # kari's last change (the redo of the apply) was changed since by ola: kari's undo is refused
        with pytest.raises(UndoError, match="changed since"):
            a.undo_last("kari")
        assert a.calibration.kind == "prior" and same(_positions(a), before)
        log = a.session.audit_log()
        whats = [(w, x) for w, x in zip(log["analyst"], log["what"], strict=True) if "calibration" in x]
        assert whats == [("kari", "calibration.apply"), ("kari", "undo:calibration.apply"),
                         ("kari", "redo:calibration.apply"), ("ola", "calibration.revert"),
                         ("ola", "undo:calibration.revert"), ("ola", "redo:calibration.revert")]
        # one transaction each: the settings change and its recompute share an action id
        acts = log.groupby("action_id")["what"].apply(set)
        assert all({"estimates.recompute"} < w for w in acts if any("calibration" in x for x in w))
    finally:
        a.close()
        b.close()


def open_workflow_at(drive, root, db) -> SessionWorkflow:
    """Another process's workflow on the store `db`: a folder of its own with a new session's settings."""
    from geoloc.session import write_config

    folder = root / "session"
    folder.mkdir()
    write_config(folder, drive.out_dir, dict(DEFAULT_SETTINGS))
    return SessionWorkflow(folder, open_recording(drive.out_dir), Session(db), dict(DEFAULT_SETTINGS))
