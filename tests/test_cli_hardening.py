"""Hostile files and paths: no command overwrites its own input or replaces a non-regular file, and hostile
inputs (huge times, deep JSON, huge cameras, pole tracks, formula-like ids, empty ids) end in one line, exit 2, or
in an honest status, never in a traceback, a warning or silent corruption."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import socket
import sqlite3
import warnings

import numpy as np
import pandas as pd
import pytest
from synth import RIG_8CAM, one_line_error, synthetic_track

from geoloc.cli import main
from geoloc.errors import InputError
from geoloc.io import check_output_dir, check_output_file, csv_text, read_csv_checked
from geoloc.track import Track, write_track

CAM = "C3_tricam120"
HDR = "object_id,camera,t_us,u,v\n"


@pytest.fixture()
def files(tmp_path):
    track = synthetic_track(duration_s=10.0, speed_mps=8.0)
    tp = tmp_path / "track.csv"
    write_track(track, tp)
    cp = tmp_path / "clicks.csv"
    cp.write_text(HDR + f"s1,{CAM},1000000,1200,760\ns1,{CAM},1500000,1250,780\ns2,{CAM},2000000,700,800\n")
    rp = tmp_path / "rig.json"
    rp.write_bytes(RIG_8CAM.read_bytes())
    return tmp_path, rp, tp, cp


def digest(paths):
    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest() for p in paths}


def run(argv, capsys):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a RuntimeWarning leaking to stderr fails the test
        code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def locate_argv(rp, tp, cp, out=None, *extra):
    return ["locate", "--rig", rp, "--track", tp, "--clicks", cp, "--quiet", *extra] + (
        ["--out", out] if out is not None else [])


# ------------------------------------------------------------------------------ point 2: outputs that are inputs


def _dotdot(tmp, rp, tp, cp):
    (tmp / "sub").mkdir()
    return f"{tmp}/sub/../clicks.csv"


def _hardlink(tmp, rp, tp, cp):
    os.link(cp, tmp / "hard.csv")
    return tmp / "hard.csv"


def _symlink(tmp, rp, tp, cp):
    os.symlink(tp, tmp / "link.csv")
    return tmp / "link.csv"


@pytest.mark.parametrize("make_out, needle", [
    (lambda tmp, rp, tp, cp: cp, "input"),
    (lambda tmp, rp, tp, cp: tp, "input"),
    (lambda tmp, rp, tp, cp: rp, "input"),
    (_dotdot, "input"),
    (_hardlink, "input"),
    (_symlink, "input"),
], ids=["clicks", "track", "rig", "clicks-via-dotdot", "hard-link-to-clicks", "symlink-to-track"])
def test_locate_refuses_to_overwrite_an_input(files, capsys, make_out, needle):
    tmp, rp, tp, cp = files
    out = make_out(tmp, rp, tp, cp)
    before = digest([rp, tp, cp])
    code, _, err = run(locate_argv(rp, tp, cp, out), capsys)
    one_line_error(code, err, "--out", needle, "refusing")
    assert digest([rp, tp, cp]) == before


def _fifo(tmp):
    os.mkfifo(tmp / "fifo")
    return tmp / "fifo"


def _socket(tmp):
    s = socket.socket(socket.AF_UNIX)
    s.bind(str(tmp / "sock"))
    s.close()
    return tmp / "sock"


def _other_symlink(tmp):
    (tmp / "other.csv").write_text("keep me\n")
    os.symlink(tmp / "other.csv", tmp / "link.csv")
    return tmp / "link.csv"


def _dangling_symlink(tmp):
    os.symlink(tmp / "nowhere.csv", tmp / "link.csv")
    return tmp / "link.csv"


def _folder(tmp):
    (tmp / "adir").mkdir()
    return tmp / "adir"


@pytest.mark.parametrize("make_out, needle", [
    (_fifo, "FIFO"), (_socket, "socket"), (_other_symlink, "symbolic link"),
    (_dangling_symlink, "symbolic link"), (_folder, "folder"),
], ids=["fifo", "socket", "symlink", "dangling-symlink", "folder"])
def test_locate_replaces_only_a_regular_file(files, capsys, make_out, needle):
    tmp, rp, tp, cp = files
    out = make_out(tmp)
    kind = os.lstat(out).st_mode
    code, _, err = run(locate_argv(rp, tp, cp, out), capsys)
    one_line_error(code, err, str(out), needle)
    assert os.lstat(out).st_mode == kind  # still the FIFO / socket / link / folder
    if out.name == "link.csv" and (tmp / "other.csv").exists():
        assert (tmp / "other.csv").read_text() == "keep me\n"


def test_out_under_an_existing_file_is_one_line(files, capsys):
    tmp, rp, tp, cp = files
    before = digest([cp])
    code, _, err = run(locate_argv(rp, tp, cp, cp / "out.csv"), capsys)
    one_line_error(code, err, "is a file, not a folder")
    assert digest([cp]) == before


def test_out_in_a_new_folder_is_still_written(files, capsys):
    tmp, rp, tp, cp = files
    code, _, err = run(locate_argv(rp, tp, cp, tmp / "new" / "deeper" / "out.csv"), capsys)
    assert code == 0, err
    assert len(pd.read_csv(tmp / "new" / "deeper" / "out.csv")) == 3


def _estimates(files, capsys, fuse=False):
    tmp, rp, tp, cp = files
    out = tmp / ("fused.csv" if fuse else "est.csv")
    assert run(locate_argv(rp, tp, cp, out, *(["--fuse"] if fuse else [])), capsys)[0] == 0
    truth = tmp / "truth.csv"
    truth.write_text("object_id,lat,lon\ns1,63.43,10.39\ns2,63.43,10.39\n")
    return out, truth


def _session(tmp):
    s = tmp / "session"
    s.mkdir()
    con = sqlite3.connect(s / "session.sqlite")
    con.execute("create table t (x)")
    con.commit()
    con.close()
    (s / "session.json").write_text("{}\n")
    return s


@pytest.mark.parametrize("case", [
    "evaluate-out-is-estimates", "evaluate-out-is-symlink-to-truth", "export-over-its-estimates",
    "export-out-is-a-file", "report-out-is-a-file", "report-out-is-the-nvdb-folder", "backup-zip-is-the-db",
    "backup-folder-is-the-session", "simulate-out-contains-rig", "simulate-out-is-rig", "import-out-is-the-trip",
    "nvdb-fetch-out-is-the-recording",
])
def test_every_writing_command_refuses_its_inputs(files, capsys, case):
    tmp, rp, tp, cp = files
    est, truth = _estimates(files, capsys)
    fused, _ = _estimates(files, capsys, fuse=True)
    nvdb_dir = tmp / "nvdb"
    nvdb_dir.mkdir()
    (nvdb_dir / "signs.csv").write_text("x\n")
    exp = tmp / "exp"
    exp.mkdir()
    (exp / "estimates.csv").write_bytes(fused.read_bytes())
    os.symlink(truth, tmp / "tlink.csv")
    session = _session(tmp)
    watched = [rp, tp, cp, est, truth, fused, exp / "estimates.csv", nvdb_dir / "signs.csv",
               session / "session.sqlite", session / "session.json"]
    argv = {
        "evaluate-out-is-estimates": ["evaluate", "--estimates", est, "--truth", truth, "--out", est],
        "evaluate-out-is-symlink-to-truth": ["evaluate", "--estimates", est, "--truth", truth, "--out",
                                             tmp / "tlink.csv"],
        "export-over-its-estimates": ["export-estimates", "--estimates", exp / "estimates.csv", "--out", exp],
        "export-out-is-a-file": ["export-estimates", "--estimates", fused, "--out", truth],
        "report-out-is-a-file": ["report", "--estimates", fused, "--nvdb", nvdb_dir, "--out", truth],
        "report-out-is-the-nvdb-folder": ["report", "--estimates", fused, "--nvdb", nvdb_dir, "--out", nvdb_dir],
        "backup-zip-is-the-db": ["backup", "--session", session, "--out", session / "session.sqlite"],
        "backup-folder-is-the-session": ["backup", "--session", session, "--out", session],
        "simulate-out-contains-rig": ["simulate", "stationary", "--no-render", "--quiet", "--rig", rp, "--out", tmp],
        "simulate-out-is-rig": ["simulate", "stationary", "--no-render", "--quiet", "--rig", rp, "--out", rp],
        "import-out-is-the-trip": ["import-drive", tmp, "--out", tmp, "--force"],
        "nvdb-fetch-out-is-the-recording": ["nvdb", "fetch", "--recording", tmp, "--base-url", "http://127.0.0.1:9",
                                            "--out", tmp],
    }[case]
    before = digest(watched)
    code, _, err = run(argv, capsys)
    one_line_error(code, err, "--out")
    assert digest(watched) == before
    assert os.path.islink(tmp / "tlink.csv")


def test_output_rules_in_the_library(tmp_path):
    a = tmp_path / "a.csv"
    a.write_text("x\n")
    with pytest.raises(InputError, match="input"):
        check_output_file(tmp_path / "." / "a.csv", [a])
    assert check_output_file(tmp_path / "b.csv", [a]) == tmp_path / "b.csv"
    with pytest.raises(InputError, match="contains the input"):
        check_output_dir(tmp_path, [a], replaces=True)
    assert check_output_dir(tmp_path, [a]) == tmp_path  # writing files into it is fine
    with pytest.raises(InputError, match="not a folder"):
        check_output_dir(a, [])


# ------------------------------------------------------------------ point 5: inputs that ended in tracebacks


@pytest.mark.parametrize("t_us", ["1e308", "9223372036854775808", "9223372036854775807", "-1e20",
                                  "9007199254740993"])
def test_click_times_beyond_2_53_are_refused_naming_the_row(files, capsys, t_us):
    tmp, rp, tp, cp = files
    cp.write_text(HDR + f"s1,{CAM},1000000,1200,760\ns1,{CAM},{t_us},1200,760\n")
    code, _, err = run(locate_argv(rp, tp, cp, tmp / "out.csv"), capsys)
    one_line_error(code, err, "clicks.csv", "row 3", "'t_us'", t_us)
    assert not (tmp / "out.csv").exists()


@pytest.mark.parametrize("t_us", ["9223372036854775807", "1e308"])
def test_track_times_beyond_2_53_are_refused_naming_the_row(files, capsys, t_us):
    tmp, rp, tp, cp = files
    tp.write_text(f"t_us,lat,lon,heading_deg\n0,63.4,10.4,35\n{t_us},63.41,10.41,35\n")
    code, _, err = run(locate_argv(rp, tp, cp), capsys)
    one_line_error(code, err, "track.csv", "row 3", "'t_us'")


def test_track_from_arrays_refuses_huge_times():
    with pytest.raises(InputError, match="2\\*\\*53"):
        Track({"t_us": np.array([0.0, 1e300]), "lat": np.array([63.0, 63.0]),
               "lon": np.array([10.0, 10.0]), "heading_deg": np.array([0.0, 0.0])}, source="arrays")


@pytest.mark.parametrize("text", ["[" * 100_000 + "]" * 100_000, '{"a":' * 100_000 + "1" + "}" * 100_000],
                         ids=["arrays", "objects"])
def test_deeply_nested_rig_is_one_line(files, capsys, text):
    tmp, rp, tp, cp = files
    rp.write_text(text)
    code, _, err = run(locate_argv(rp, tp, cp), capsys)
    one_line_error(code, err, "rig.json", "nested")


@pytest.mark.parametrize("scale", [104.2, 8.54], ids=["200000px", "16385px"])
def test_camera_larger_than_16384_px_is_refused_at_load(files, capsys, scale):
    """The same lens at `scale` times the resolution (a valid model: the polynomial scaled to match)."""
    tmp, rp, tp, cp = files
    d = json.loads(rp.read_text())
    props = next(s for s in d["rig"]["sensors"] if s["name"] == CAM)["properties"]
    props["width"], props["height"] = str(round(1920 * scale)), str(round(1208 * scale))
    props["cx"], props["cy"] = str(float(props["cx"]) * scale), str(float(props["cy"]) * scale)
    coeffs = [float(c) for c in props["bw-poly"].split()]
    props["bw-poly"] = " ".join(repr(c / scale**k) for k, c in enumerate(coeffs))
    rp.write_text(json.dumps(d))
    code, _, err = run(locate_argv(rp, tp, cp), capsys)
    one_line_error(code, err, "rig.json", CAM, "16384")


def test_car_mask_larger_than_16384_px_is_refused(files, capsys):
    tmp, rp, tp, cp = files
    d = json.loads(rp.read_text())
    s = next(s for s in d["rig"]["sensors"] if s["name"] == CAM)
    s["car-mask"] = {"data/rle16-base64": "", "resolution": [20_000, 20_000]}
    rp.write_text(json.dumps(d))
    one_line_error(*run(locate_argv(rp, tp, cp), capsys)[::2], "car-mask", "16384")


@pytest.mark.parametrize("oid", ["", "   "], ids=["empty", "blank"])
def test_empty_object_id_is_refused_naming_the_row(files, capsys, oid):
    tmp, rp, tp, cp = files
    cp.write_text(HDR + f"s1,{CAM},1000000,1200,760\n{oid},{CAM},1500000,1250,780\n")
    one_line_error(*run(locate_argv(rp, tp, cp, tmp / "o.csv"), capsys)[::2], "row 3", "object_id", "empty")


@pytest.mark.parametrize("oid", ['=HYPERLINK("http://x")', "+cmd", "-2+3", "@SUM(A1)"])
def test_formula_like_object_ids_are_guarded_in_every_output_csv(files, capsys, oid):
    tmp, rp, tp, cp = files
    quoted = '"' + oid.replace('"', '""') + '"'
    cp.write_text(HDR + f"{quoted},{CAM},1000000,1200,760\n{quoted},{CAM},1500000,1250,780\n")
    for extra, name in (([], "est.csv"), (["--fuse"], "fused.csv")):
        code, _, err = run(locate_argv(rp, tp, cp, tmp / name, *extra), capsys)
        assert code == 0, err
        with open(tmp / name, newline="") as f:
            ids = {row["object_id"] for row in csv.DictReader(f)}
        assert ids == {"'" + oid}
    # our own output reads back as written: evaluate matches the guarded id with the raw truth id
    (tmp / "truth.csv").write_text(f"object_id,lat,lon\n{quoted},63.43,10.39\n")
    code, _, err = run(["evaluate", "--estimates", tmp / "est.csv", "--truth", tmp / "truth.csv"], capsys)
    assert code == 0 and "no truth object" not in err, err


def test_csv_text_guards_formulas_and_writes_infinity_empty():
    df = pd.DataFrame({"object_id": ["=1+1", "-1.5", "ok", "\tx"], "x": [np.inf, -np.inf, 1.0, np.nan]})
    rows = list(csv.DictReader(csv_text(df).splitlines()))
    assert [r["object_id"] for r in rows] == ["'=1+1", "-1.5", "ok", "'\tx"]
    assert [r["x"] for r in rows] == ["", "", "1.0", ""]


def test_guarded_cells_read_back_as_written(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text(csv_text(pd.DataFrame({"object_id": ["=x", "@y", "plain"], "v": [1.0, 2.0, 3.0]})))
    df = read_csv_checked(p, required=["object_id"], numeric=["v"])
    assert list(df["object_id"]) == ["=x", "@y", "plain"]


def _pole_track(tmp):
    """A vehicle driving north 1 m short of the North Pole: what it sees ahead lies past the pole."""
    tp = tmp / "pole.csv"
    rows = "".join(f"{i * 200_000},{89.99999 + i * 1e-7:.7f},10.4,0\n" for i in range(30))
    tp.write_text("t_us,lat,lon,heading_deg\n" + rows)
    return tp


def test_positions_past_the_pole_get_status_no_position_and_empty_cells(files, capsys):
    tmp, rp, _, cp = files
    tp = _pole_track(tmp)
    cp.write_text(HDR + "".join(f"s1,{CAM},{t},1170,670\n" for t in (1_000_000, 2_000_000, 3_000_000)))
    for extra, name in (([], "est.csv"), (["--fuse"], "fused.csv")):
        code, _, err = run(locate_argv(rp, tp, cp, tmp / name, *extra), capsys)
        assert code == 0, err
        assert "Warning" not in err and len([ln for ln in err.splitlines() if ln.strip()]) == 1, err
        text = (tmp / name).read_text()
        assert "inf" not in text.lower() and "nan" not in text.lower()
        df = pd.read_csv(tmp / name)
        # per click: no position; fused: no observation with a position is left
        assert set(df["status"]) == ({"no_observations"} if extra else {"no_position"}), df
        assert df["lat"].isna().all() and df["e_utm33"].isna().all()


@pytest.mark.parametrize("flag, value", [("--latency-ms", "nan"), ("--latency-ms", "inf"),
                                         ("--latency-ms", "1e300"), ("--pixel-sigma-px", "-1"),
                                         ("--latency-sigma-ms", "nan")])
def test_absurd_numeric_options_are_usage_errors(files, capsys, flag, value):
    tmp, rp, tp, cp = files
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in locate_argv(rp, tp, cp)] + [flag, value])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and flag in err and "Traceback" not in err


@pytest.mark.parametrize("fuse", [False, True])
def test_huge_pixels_are_outside_the_image_without_a_warning_and_written_as_given(files, capsys, fuse):
    """u = 1e308 leaked numpy's 'overflow encountered in multiply' (rounding for output) and was written as inf."""
    tmp, rp, tp, cp = files
    cp.write_text(HDR + f"s1,{CAM},1000000,1e308,760\ns1,{CAM},1500000,1250,-1e308\ns2,{CAM},2000000,700,800\n")
    out = tmp / "est.csv"
    code, _, err = run(["locate", "--rig", rp, "--track", tp, "--clicks", cp, "--out", out]
                       + (["--fuse"] if fuse else []), capsys)
    assert code == 0 and "Warning" not in err, err
    if not fuse:
        df = pd.read_csv(out)
        assert list(df["status"][:2]) == ["outside_image", "outside_image"]
        assert df["u"][0] == 1e308 and df["v"][1] == -1e308


def test_a_track_sigma_beyond_any_gnss_is_one_line_naming_the_row(files, capsys):
    """track sigma_m = 1e308 leaked 'overflow encountered in square' from the uncertainty."""
    tmp, rp, tp, cp = files
    t = pd.read_csv(tp)
    t["sigma_m"] = 0.02
    t.loc[3, "sigma_m"] = 1e308
    t.to_csv(tp, index=False)
    code, _, err = run(["locate", "--rig", rp, "--track", tp, "--clicks", cp, "--out", tmp / "e.csv"], capsys)
    one_line_error(code, err, str(tp), "row 5", "sigma_m", "1e+308")


@pytest.mark.parametrize("oid", ["s\x001", "s1\r", "a\nb"])
def test_a_control_character_in_an_object_id_is_refused_naming_the_row(files, capsys, oid):
    tmp, rp, tp, cp = files
    with open(cp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["object_id", "camera", "t_us", "u", "v"])
        w.writerow(["ok", CAM, 1000000, 1200, 760])
        w.writerow([oid, CAM, 1500000, 1250, 780])
    code, _, err = run(["locate", "--rig", rp, "--track", tp, "--clicks", cp, "--out", tmp / "e.csv"], capsys)
    one_line_error(code, err, str(cp), "row 3", "control character")
    assert not (tmp / "e.csv").exists()
