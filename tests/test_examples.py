"""examples/<topic>/*.py: each runs with the venv's python from a foreign working directory, exits 0, and prints the
numbers its docstring promises (checked here against independent data: truth.csv, the stored NVDB page)."""

from __future__ import annotations

import ast
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from geoloc import geodesy
from geoloc.locate import locate_arrays
from geoloc.rig import load_rig
from geoloc.track import load_track

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
SCRIPTS = sorted(p.relative_to(EXAMPLES).as_posix() for p in EXAMPLES.glob("[0-9][0-9]_*/[0-9][0-9]_*.py"))
RIG = ROOT.parent / "shared/reference/rigs/naplab_ntnu_kia_niro_8cam_rig.json"
PAGE1 = ROOT.parent / "shared/reference/nvdb/v4_vegobjekter_96_kommune1151_srid4326_page1.json"
_OUT: dict[str, str] = {}


def run_example(name: str, tmp_path_factory) -> str:
    """stdout of one example, run once per test session in a fresh temporary directory."""
    if name not in _OUT:
        env = {k: v for k, v in os.environ.items() if "proxy" not in k.lower()}  # 127.0.0.1 only, never a proxy
        proc = subprocess.run([sys.executable, str(EXAMPLES / name)], cwd=tmp_path_factory.mktemp("example"),
                              capture_output=True, text=True, timeout=180, env=env)
        assert proc.returncode == 0, f"{name} exited {proc.returncode}:\n{proc.stderr}"
        _OUT[name] = proc.stdout
    return _OUT[name]


def number(out: str, key: str) -> float:
    m = re.search(rf"\b{key}[:=] ?(-?[0-9.]+)", out)
    assert m, f"no {key!r} in:\n{out}"
    return float(m.group(1))


def truth_latlon(object_id: str):
    t = pd.read_csv(EXAMPLES / "small" / "truth.csv").set_index("object_id").loc[object_id]
    return geodesy.latlon_from_utm33(t["e_utm33"], t["n_utm33"])


def test_the_examples_are_there_grouped_by_topic():
    assert SCRIPTS == ["01_geometry/01_click_to_position.py", "01_geometry/02_paper_vs_precise.py",
                       "02_nvdb/01_nvdb_sign_in_frame.py", "02_nvdb/02_fetch_nvdb_bbox.py",
                       "03_sessions/01_report_from_a_session.py", "03_sessions/02_workflow_end_to_end.py"]


@pytest.mark.parametrize("name", SCRIPTS)
def test_example_is_short_with_a_docstring_and_runs(name, tmp_path_factory):
    src = (EXAMPLES / name).read_text(encoding="utf-8")
    tree = ast.parse(src)
    assert len(src.splitlines()) < 60
    assert len(ast.get_docstring(tree) or "") > 80, "the docstring says what the example shows"
    assert "`geoloc." in (ast.get_docstring(tree) or "").splitlines()[0], "its first line names the API it shows"
    assert any(isinstance(n, ast.FunctionDef) and n.name == "main" for n in tree.body)
    assert 'if __name__ == "__main__":' in src
    assert len(run_example(name, tmp_path_factory).splitlines()) >= 3


def test_click_to_position_lands_on_the_clicked_sign(tmp_path_factory):
    out = run_example("01_geometry/01_click_to_position.py", tmp_path_factory)
    assert "status: ok" in out
    lat, lon = number(out, "lat"), number(out, "lon")
    error_m = float(geodesy.geodesic_distance_m(lat, lon, *truth_latlon("S01")))
    assert error_m < 0.5, out
    assert 10.0 < number(out, "distance_m") < 30.0  # the click is 6-25 m ahead of the camera
    assert 0.0 < number(out, "sigma_m") < 2.0


def test_paper_is_worse_than_precise_on_the_same_click(tmp_path_factory):
    out = run_example("01_geometry/02_paper_vs_precise.py", tmp_path_factory)
    paper = re.search(r"^paper: .*error_m=([0-9.]+)", out, re.M)
    precise = re.search(r"^precise: .*error_m=([0-9.]+)", out, re.M)
    assert paper and precise, out
    e_paper, e_precise = float(paper.group(1)), float(precise.group(1))
    assert e_precise < 0.5 and e_paper > 1.0 and e_paper > 3 * e_precise, out
    apart_m = number(out, "paper_to_precise_m")
    assert e_paper - e_precise - 0.01 <= apart_m <= e_paper + e_precise + 0.01  # triangle inequality via the truth


def test_nvdb_sign_projects_inside_the_frame_and_back(tmp_path_factory):
    out = run_example("02_nvdb/01_nvdb_sign_in_frame.py", tmp_path_factory)
    assert "status: ok" in out
    u, v = number(out, "u"), number(out, "v")
    rig, track = load_rig(RIG), load_track(EXAMPLES / "small" / "track.csv")
    model = rig.camera("C3_tricam120").model
    assert -0.5 <= u <= model.width - 0.5 and -0.5 <= v <= model.height - 0.5
    # the printed pixel, located again, is the record's position (to the 0.1 px printed)
    loc = locate_arrays(rig, track, "C3_tricam120", [2_000_000], [[u, v]])
    sign_lat, sign_lon = geodesy.latlon_from_utm33(number(out, "e_utm33"), number(out, "n_utm33"))
    assert float(geodesy.geodesic_distance_m(loc.lat[0], loc.lon[0], sign_lat, sign_lon)) < 0.05


def test_fetch_from_the_local_server_returns_the_stored_page(tmp_path_factory):
    out = run_example("02_nvdb/02_fetch_nvdb_bbox.py", tmp_path_factory)
    n_page = len(json.loads(PAGE1.read_text(encoding="utf-8"))["objekter"])
    assert number(out, "objects") == n_page == 32
    assert number(out, "requests") == 2  # the page, then the end page its cursor leads to
    assert "kartutsnitt=-76000%2C6615000%2C-72000%2C6621000" in out


def test_report_from_a_session_writes_the_corrections_it_counts(tmp_path_factory):
    out = run_example("03_sessions/01_report_from_a_session.py", tmp_path_factory)
    m = re.search(r"^(\d+) corrections for Datafangst in (.+)$", out, re.M)
    assert m, out
    corrections = json.loads((Path(m.group(2)) / "nvdb_corrections.geojson").read_text(encoding="utf-8"))
    assert int(m.group(1)) == len(corrections["features"]) >= 2  # the demo's displaced NVDB signs, confirmed
    assert corrections["crs"]["properties"]["name"].endswith("25833")


def test_the_workflow_end_to_end_fuses_every_sign_near_its_truth_and_reports(tmp_path_factory):
    out = run_example("03_sessions/02_workflow_end_to_end.py", tmp_path_factory)
    assert number(out, "objects") >= 3
    assert number(out, "median_error_m") < 0.3  # two clicks per sign from the simulator's exact base pixels
    m = re.search(r"^(\d+) corrections for Datafangst in (.+)$", out, re.M)
    assert m, out
    corrections = json.loads((Path(m.group(2)) / "nvdb_corrections.geojson").read_text(encoding="utf-8"))
    assert int(m.group(1)) == len(corrections["features"]) >= 2  # the demo's displaced NVDB signs
