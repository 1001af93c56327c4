"""Terrain in the simulator: the road's heights and slopes, the vehicle's attitude on it, the truth heights, the
exact 3D projection of clicks_truth, the flat twin, determinism, and frames with a sign in a ditch."""

from __future__ import annotations

import filecmp
import math

import numpy as np
import pytest

from geoloc import geodesy
from geoloc import simulate as sim
from geoloc.ground import rig_to_pixel
from geoloc.rig import load_rig
from geoloc.simulate.scenarios import TERRAIN_SIGNS
from geoloc.simulate.sensors import FIX_DECIMALS
from geoloc.simulate.terrain import GradeProfile
from geoloc.world import level_to_enu, rig_to_level

RIG = sim.default_rig_path()
pytestmark = pytest.mark.shared  # the NAPLab rig in ../shared/reference/rigs: fails (never skips) without it


@pytest.fixture(scope="module")
def terrain_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("terrain")
    hilly = sim.simulate("terrain", root / "hilly", seed=2, render=False)
    flat = sim.simulate("terrain", root / "flat", seed=2, render=False, flat=True)
    return hilly, flat


def test_grade_profile_integrates_its_grade():
    p = GradeProfile((0.0, 50.0, 150.0), (0.0, 0.08, -0.04))
    s = np.linspace(-20.0, 200.0, 2201)
    slope = np.gradient(p.z_m(s), s)
    assert np.abs(slope[1:-1] - p.grade(s)[1:-1]).max() < 1e-3
    assert p.z_m(50.0) == pytest.approx(0.5 * 0.08 * 50.0)
    assert p.z_m(200.0) == pytest.approx(2.0 + 100 * 0.02 - 0.04 * 50.0)


def test_terrain_road_has_a_crest_a_sag_grades_up_to_8_percent_and_crossfall():
    t = sim.get_scenario("terrain").terrain
    s = np.linspace(0.0, t.ref.length, 5000)
    g = t.profile.grade(s)
    assert g.max() == pytest.approx(0.08) and g.min() == pytest.approx(-0.08) and np.abs(g).max() <= 0.08
    z = t.profile.z_m(s)
    crest = np.flatnonzero((g[:-1] > 0) & (g[1:] < 0))
    sag = np.flatnonzero((g[:-1] < 0) & (g[1:] > 0))
    assert len(crest) == 1 and len(sag) == 1 and z[crest[0]] > z[sag[0]] + 5.0
    x = t.crossfall(s)
    assert np.abs(x).min() < 0.005 and 0.02 <= np.abs(x).max() <= 0.03 + 1e-12
    k = t.ref.curvature(s)
    assert (x[k > 1 / 210.0] < -0.02).all()  # a left bend falls to the left (inside) ...
    assert (x[k < -1 / 210.0] > 0.02).all()  # ... a right bend to the right
    assert (x[np.abs(k) < 1e-9] == 0.02).all()  # straights fall to the right, 2 %


def test_attitude_on_an_8_percent_grade_is_nose_up_atan_0_08():
    t = sim.get_scenario("terrain").terrain
    z, pitch, roll = t.attitude(np.array([185.0]))  # on the straight, in the middle of the 8 % climb
    assert pitch[0] == pytest.approx(-math.degrees(math.atan(0.08)), abs=1e-7)  # positive pitch = nose DOWN
    assert roll[0] == pytest.approx(math.degrees(math.atan(0.02 / math.sqrt(1 + 0.08**2))), abs=1e-6)
    # the rig's forward axis climbs 8 %, its left axis rises 2 % (the road falls to the right): left side up
    fx, _, fz = rig_to_level(1.0, 0.0, 0.0, pitch, roll)
    _, ly, lz = rig_to_level(0.0, 1.0, 0.0, pitch, roll)
    assert fz[0] / fx[0] == pytest.approx(0.08, abs=1e-9) and lz[0] > 0.019 * ly[0]


@pytest.mark.parametrize("s_m", [30.0, 185.0, 300.0, 420.0, 520.0, 620.0, 750.0])
def test_the_rig_ground_plane_is_the_road_surface_under_the_car(s_m):
    """Points of the rig's z = 0 plane around the rig origin, taken to the world with the vehicle's pitch and
    roll, lie on the terrain (within the road's curvature over 2 m: a few mm)."""
    sc = sim.get_scenario("terrain")
    t = sc.terrain
    z0, pitch, roll = t.attitude(np.array([s_m]))
    e0, n0, hd = sc.path.at(s_m)
    x, y = np.meshgrid([-1.0, 0.0, 1.5, 2.5], [-1.2, 0.0, 1.2])
    lx, ly, lz = rig_to_level(x.ravel(), y.ravel(), 0.0, pitch, roll)
    de, dn = level_to_enu(lx, ly, hd)
    ground = t.z_at_en(e0 + de, n0 + dn)
    assert np.abs(z0 + lz - ground).max() < 0.005


def test_track_pitch_roll_and_height_follow_the_road(tmp_path):
    knobs = sim.Knobs.zero()
    s = sim.simulate("terrain", tmp_path / "t", knobs=knobs, render=False)
    sc = sim.get_scenario("terrain")
    t_s = (s.track.t_us - sim.T0_US) * 1e-6
    z, pitch, roll = sc.attitude(t_s)
    # exact up to the resolution the fixes are written with (geoloc.simulate.sensors.FIX_DECIMALS)
    res = {k: 0.5 * 10.0 ** -d + 1e-12 for k, d in FIX_DECIMALS.items()}
    assert np.allclose(s.track.pitch_deg, pitch, rtol=0, atol=res["pitch_deg"])
    assert np.allclose(s.track.roll_deg, roll, rtol=0, atol=res["roll_deg"])
    assert s.track.pitch_deg.min() < -4.5 and s.track.pitch_deg.max() > 4.5  # up 8 %, down 8 %
    assert s.track.roll_deg.min() < -1.6 and s.track.roll_deg.max() > 1.6  # banked both ways
    lever = load_rig(RIG).gnss_lever_arm_rig_m
    lz = rig_to_level(lever[0], lever[1], lever[2], pitch, roll)[2]
    assert np.allclose(s.track.height_m, sim.GROUND_H_M + z + lz, rtol=0, atol=res["height_m"])
    assert s.track.height_m.max() - s.track.height_m.min() > 12.0


def test_truth_h_and_height_above_road_are_what_was_placed(terrain_run):
    hilly, _ = terrain_run
    sc = sim.get_scenario("terrain")
    truth = hilly.truth.set_index("object_id")
    assert len(truth) == len(TERRAIN_SIGNS)
    for i, (_, _, where, amount, _) in enumerate(TERRAIN_SIGNS):
        row = truth.loc[f"S{i + 1:02d}"]
        obj = sc.world.objects[i]
        assert row["h"] == pytest.approx(sim.GROUND_H_M + float(np.ravel(sc.terrain.z_at_en(obj.e, obj.n))[0]),
                                         abs=1e-5)
        expected = {"shoulder": 0.0, "ditch": -amount, "bank": amount}[where]
        # the shoulder continues the road's crossfall (<= 3 % over 0.9 m + 0.3 m)
        assert row["height_above_road_m"] == pytest.approx(expected, abs=0.04), (i, where, amount)
    written = (hilly.out_dir / "truth.csv").read_text().splitlines()[0]
    assert written == "object_id,kind,e_utm33,n_utm33,h,height_above_road_m"


def test_clicks_truth_is_the_exact_projection_of_the_3d_base(terrain_run):
    """Recomputed here with explicit rotation matrices from the true antenna pose and the truth's 3D point."""
    hilly, _ = terrain_run
    sc = sim.get_scenario("terrain")
    rig_t = sim.true_rig(load_rig(RIG), hilly.knobs)
    cam = rig_t.camera(sim.DEFAULT_CAMERA)
    ct = hilly.clicks_truth
    truth = hilly.truth.set_index("object_id").loc[ct["object_id"]]
    lat, lon = geodesy.latlon_from_utm33(truth["e_utm33"].to_numpy(), truth["n_utm33"].to_numpy())
    pose = sim.true_pose(sc, rig_t, (ct["t_us"].to_numpy() - sim.T0_US) * 1e-6)
    east, north = geodesy.enu_from_latlon(pose.lat_deg, pose.lon_deg, lat, lon)
    up = truth["h"].to_numpy() - pose.height_m
    hr = np.radians(pose.heading_deg)
    f_level = np.stack([east * np.sin(hr) + north * np.cos(hr), -east * np.cos(hr) + north * np.sin(hr), up], 1)
    p, r = np.radians(pose.pitch_deg), np.radians(pose.roll_deg)
    one, zero = np.ones_like(p), np.zeros_like(p)
    ry = np.stack([np.stack([np.cos(p), zero, np.sin(p)], -1), np.stack([zero, one, zero], -1),
                   np.stack([-np.sin(p), zero, np.cos(p)], -1)], 1)
    rx = np.stack([np.stack([one, zero, zero], -1), np.stack([zero, np.cos(r), -np.sin(r)], -1),
                   np.stack([zero, np.sin(r), np.cos(r)], -1)], 1)
    level_from_rig = ry @ rx
    p_rig = rig_t.gnss_lever_arm_rig_m + np.einsum("nji,nj->ni", level_from_rig, f_level)
    uv, _ = rig_to_pixel(cam, p_rig)
    err = np.hypot(uv[:, 0] - ct["u"].to_numpy(), uv[:, 1] - ct["v"].to_numpy())
    assert len(ct) > 500 and err.max() < 0.01
    # and the heights matter: the same pixels on the flat road plane would be far off for a ditch sign
    assert np.abs(hilly.truth["height_above_road_m"]).max() > 1.0


def test_the_flat_twin_has_every_height_zero_and_the_same_horizontal_truth(terrain_run):
    hilly, flat = terrain_run
    for col in ("object_id", "e_utm33", "n_utm33"):
        assert hilly.truth[col].equals(flat.truth[col])
    assert (flat.truth["h"] == sim.GROUND_H_M).all() and (flat.truth["height_above_road_m"] == 0.0).all()
    assert (flat.track.pitch_deg == 0.0).all() and (flat.track.roll_deg == 0.0).all()
    assert np.abs(hilly.truth["h"] - sim.GROUND_H_M).max() > 10.0
    assert flat.meta["terrain"]["flat"] and not hilly.meta["terrain"]["flat"]
    # a base deep in a ditch is hidden behind the ditch's near edge in some frames where the flat twin sees it
    n_hilly = hilly.clicks_truth["object_id"].value_counts()
    n_flat = flat.clicks_truth["object_id"].value_counts()
    assert n_hilly["S05"] < n_flat["S05"]  # the 1.2 m ditch
    assert (n_hilly.reindex(n_flat.index, fill_value=0) <= n_flat).all()


def test_terrain_same_seed_same_files_nvdb_heights_follow_the_ground(terrain_run, tmp_path):
    hilly, _ = terrain_run
    again = sim.simulate("terrain", tmp_path / "again", seed=2, render=False)
    files = sorted(str(p.relative_to(hilly.out_dir)) for p in hilly.out_dir.rglob("*") if p.is_file())
    _, mismatch, errors = filecmp.cmpfiles(hilly.out_dir, again.out_dir, files, shallow=False)
    assert mismatch == [] and errors == []
    import pandas as pd

    signs = pd.read_csv(hilly.out_dir / "nvdb" / "signs.csv")
    assert signs["h"].max() - signs["h"].min() > 10.0


def test_rendered_terrain_frame_draws_the_pole_at_its_3d_base(tmp_path):
    """A rendered terrain frame shows each near sign's pole just above its clicks_truth pixel (the 3D base,
    in a ditch or on a bank) and not a pole's width beside it: the frame differs from the same view without
    objects there."""
    import cv2

    from geoloc.simulate.render import Renderer, build_textures

    s = sim.simulate("terrain", tmp_path / "r", seed=1, frame_step=45)
    sc = sim.get_scenario("terrain")
    rig_t = sim.true_rig(load_rig(RIG), s.knobs)
    cam = rig_t.camera(sim.DEFAULT_CAMERA)
    tx = build_textures(sc.world, 1, terrain=sc.terrain)
    renderer = Renderer(sc.world, cam, tx, sc.terrain)
    ct = s.clicks_truth[s.clicks_truth["distance_m"].between(6.0, 15.0)]
    above = s.truth.set_index("object_id")["height_above_road_m"]
    checked, off_road = 0, 0
    for frame, rows in ct.groupby("frame"):
        t_s = (int(rows["t_us"].iloc[0]) - sim.T0_US) * 1e-6
        pose = sim.true_pose(sc, rig_t, t_s)
        bg, _ = renderer.terrain_view.background(tx, float(pose.e_m[0]), float(pose.n_m[0]), float(pose.z_m[0]),
                                                 float(pose.local_heading_deg[0]), float(pose.pitch_deg[0]),
                                                 float(pose.roll_deg[0]))
        img = cv2.imread(str(s.out_dir / "cameras" / cam.name / f"{frame:06d}.jpg")).astype(int)
        bg = bg.astype(int)
        for _, r in rows.iterrows():
            u, v = int(round(r["u"])), int(round(r["v"]))
            width = 0.06 * 1000.0 / r["distance_m"]
            on = [np.abs(img[v - k, u] - bg[v - k, u]).sum() for k in range(3, 10)]
            off = [np.abs(img[v - k, u + int(3 * width) + 6] - bg[v - k, u + int(3 * width) + 6]).sum()
                   for k in range(3, 10)]
            assert np.median(on) > 40, (frame, r["object_id"], on)
            assert np.median(off) < 25, (frame, r["object_id"], off)
            checked += 1
            off_road += abs(above[r["object_id"]]) > 0.3
    assert checked >= 4 and off_road >= 2
