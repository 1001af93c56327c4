"""Error-analysis PNGs drawn with OpenCV: valid PNGs of the asked size with the data actually drawn."""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
import pytest

from geoloc import plots

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def decode(png: bytes) -> np.ndarray:
    assert png[:8] == PNG_MAGIC
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    return img


def color_pixels(img, bgr, tol=40):
    return int(np.sum(np.all(np.abs(img.astype(int) - np.array(bgr)) <= tol, axis=2)))


def hue_pixels(img, bgr, tol=8):
    """Pixels of about the hue of `bgr` (any lightness: the points are drawn translucent)."""
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    h = int(cv2.cvtColor(np.uint8([[bgr]]), cv2.COLOR_BGR2HSV)[0, 0, 0])
    dh = np.abs(hsv[..., 0].astype(int) - h)
    return int(np.sum((np.minimum(dh, 180 - dh) <= tol) & (hsv[..., 1] > 60)))


def sample(n=300, seed=1):
    rng = np.random.default_rng(seed)
    r = rng.uniform(4, 40, n)
    return r, np.abs(rng.normal(0, 0.05 + 0.01 * r))


def test_error_plot_is_a_1000x600_png_with_both_groups():
    r, e = sample()
    rf, ef = sample(30, 2)
    png = plots.error_plot_png(np.r_[r, rf], np.r_[e, ef], ["per observation"] * r.size + ["fused objects"] * rf.size,
                               "Error vs distance", "distance (m)")
    img = decode(png)
    assert img.shape == (600, 1000, 3)
    blue, orange = plots.PALETTE[0], plots.PALETTE[1]
    assert hue_pixels(img, blue) > 3000 and hue_pixels(img, orange) > 300  # both groups drawn
    assert np.mean(img) > 200  # mostly white background: readable
    assert color_pixels(img, (40, 40, 40), 30) > 1000  # text and ticks


def test_error_plot_sizes_edge_cases_and_checks():
    img = decode(plots.error_plot_png([], [], None, "nothing yet", "x", width=640, height=400))
    assert img.shape == (400, 640, 3)
    img = decode(plots.error_plot_png([1.0, np.nan, 3.0], [0.1, 0.2, np.inf], None, "Fejl ± σ, æøå", "speed (m/s)"))
    assert img.shape == (600, 1000, 3)
    decode(plots.error_plot_png([5.0] * 10, [0.0] * 10))  # degenerate ranges
    decode(plots.error_plot_png(np.arange(50.0), np.r_[np.zeros(49), 100.0]))  # an outlier beyond the y range
    with pytest.raises(ValueError):
        plots.error_plot_png([1, 2], [1])
    with pytest.raises(ValueError):
        plots.error_plot_png([1, 2], [1, 2], ["a"])


def test_nice_ticks_and_ascii():
    assert list(plots.nice_ticks(0, 37.2)) == [0, 10, 20, 30, 40]
    assert list(plots.nice_ticks(0, 1.1)) == [0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.2]
    t = plots.nice_ticks(0, 0.013)
    assert t[0] == 0 and t[-1] >= 0.013
    assert plots.ascii_text("Vegkryss ved Ørland ± 2°") == "Vegkryss ved Orland +- 2 deg"


def test_spread_plot_and_numbers():
    rng = np.random.default_rng(3)
    ids = np.repeat([f"S{i:02d}" for i in range(20)], 4)
    e = rng.normal(0, 0.2, ids.size)
    n = rng.normal(0, 0.2, ids.size)
    sp = plots.observation_spread(list(ids) + ["lonely"], np.r_[e, 1.0], np.r_[n, 2.0])
    assert len(sp) == 20 and set(sp["n_obs"]) == {4}  # an object seen once has no spread
    g = ids == "S00"
    d = np.hypot(e[g] - e[g].mean(), n[g] - n[g].mean())
    row = sp[sp["object_id"] == "S00"].iloc[0]
    assert row["rms_m"] == pytest.approx(np.sqrt(np.mean(d**2)))
    assert row["max_m"] == pytest.approx(d.max())
    img = decode(plots.spread_plot_png(ids, e, n))
    assert img.shape == (600, 1000, 3)
    assert hue_pixels(img, plots.PALETTE[3]) > 500  # the RMS diamonds
    assert decode(plots.spread_plot_png(["a"], [0.0], [0.0])).shape == (600, 1000, 3)  # nothing observed twice
    many = np.repeat(np.arange(300), 3)
    assert decode(plots.spread_plot_png(many, rng.normal(size=many.size), rng.normal(size=many.size))).shape == (
        600, 1000, 3)


def test_error_plots_set():
    r, e = sample(100)
    obs = pd.DataFrame({"range_m": r, "error_m": e, "speed_mps": np.linspace(2, 20, r.size)})
    fused = pd.DataFrame({"mean_range_m": [10.0, 20.0, 30.0], "error_m": [0.1, 0.2, 0.3]})
    out = plots.error_plots(obs, fused)
    assert set(out) == {"error_vs_distance.png", "error_vs_speed.png"}
    for png in out.values():
        assert decode(png).shape == (600, 1000, 3)
    assert set(plots.error_plots(None, fused)) == {"error_vs_distance.png"}
    assert plots.error_plots(None, None) == {}
