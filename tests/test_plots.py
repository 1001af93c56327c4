"""Error-analysis PNGs drawn with matplotlib: valid PNGs of the asked size with the data actually drawn, the same
bytes for the same input (also from several threads at once), different bytes for different data, and a chart
that says so when there is nothing to draw."""

from __future__ import annotations

import struct
import zlib
from concurrent.futures import ThreadPoolExecutor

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


def chunks(png: bytes) -> list[bytes]:
    """The chunk types of a PNG, in order (each chunk's CRC checked)."""
    out, pos = [], 8
    while pos < len(png):
        (n,) = struct.unpack(">I", png[pos:pos + 4])
        kind, data = png[pos + 4:pos + 8], png[pos + 8:pos + 8 + n]
        assert struct.unpack(">I", png[pos + 8 + n:pos + 12 + n])[0] == zlib.crc32(kind + data)
        out.append(kind)
        pos += 12 + n
    return out


def bgr(hex_color: str) -> tuple[int, int, int]:
    return tuple(int(hex_color[i:i + 2], 16) for i in (5, 3, 1))


def color_pixels(img, color, tol=30):
    return int(np.sum(np.all(np.abs(img.astype(int) - np.array(color)) <= tol, axis=2)))


def hue_pixels(img, color, tol=8):
    """Pixels of about the hue of `color` (BGR; any lightness: the points are drawn translucent)."""
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    h = int(cv2.cvtColor(np.uint8([[color]]), cv2.COLOR_BGR2HSV)[0, 0, 0])
    dh = np.abs(hsv[..., 0].astype(int) - h)
    return int(np.sum((np.minimum(dh, 180 - dh) <= tol) & (hsv[..., 1] > 60)))


def no_data_pixels(img) -> int:
    """Pixels of the grey "no data" text in the middle of the chart."""
    h, w = img.shape[:2]
    return color_pixels(img[h // 3:2 * h // 3, w // 4:3 * w // 4], bgr(plots._NO_DATA), 12)


def notes(fig) -> list[str]:
    """The free texts written on a chart's plot area (the "no data" notice)."""
    return [t.get_text() for t in fig.axes[0].texts]


def sample(n=300, seed=1):
    rng = np.random.default_rng(seed)
    r = rng.uniform(4, 40, n)
    return r, np.abs(rng.normal(0, 0.05 + 0.01 * r))


def two_groups(seed=1):
    r, e = sample(seed=seed)
    rf, ef = sample(30, seed + 1)
    return np.r_[r, rf], np.r_[e, ef], ["per observation"] * r.size + ["fused objects"] * rf.size


def test_error_plot_is_a_1000x600_png_with_both_groups():
    x, e, g = two_groups()
    img = decode(plots.error_plot_png(x, e, g, "Error vs distance", "distance (m)"))
    assert img.shape == (600, 1000, 3)
    blue, orange = bgr(plots.PALETTE[0]), bgr(plots.PALETTE[1])
    assert hue_pixels(img, blue) > 3000 and hue_pixels(img, orange) > 300  # both groups drawn
    assert np.mean(img) > 200  # mostly white background: readable
    assert color_pixels(img, bgr(plots._INK)) > 1000  # title, labels and ticks
    fig = plots.error_figure(x, e, g, "Error vs distance", "distance (m)")
    assert notes(fig) == []
    ax = fig.axes[0]
    assert ax.get_xlabel() == "distance (m)" and ax.get_ylabel() == "error (m)"
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend[0].startswith("per observation: n=300, median ") and legend[0].endswith(" m")
    assert legend[1].startswith("fused objects: n=30, ") and legend[2] == "median per 5 m bin"


def test_same_input_same_bytes_other_input_other_bytes():
    x, e, g = two_groups()
    png = plots.error_plot_png(x, e, g, "Error vs distance", "distance (m)")
    assert plots.error_plot_png(x.copy(), e.copy(), list(g), "Error vs distance", "distance (m)") == png
    moved = e.copy()
    moved[0] += 0.3  # one point moved
    assert plots.error_plot_png(x, moved, g, "Error vs distance", "distance (m)") != png
    assert plots.error_plot_png(x, e, g, "Error vs speed", "distance (m)") != png
    rng = np.random.default_rng(3)
    ids = np.repeat([f"S{i:02d}" for i in range(10)], 3)
    en = rng.normal(0, 0.2, (2, ids.size))
    spread = plots.spread_plot_png(ids, en[0], en[1])
    assert plots.spread_plot_png(ids, en[0].copy(), en[1].copy()) == spread  # the jitter is seeded
    assert plots.spread_plot_png(ids, en[0] * 2, en[1]) != spread


def test_png_carries_no_version_or_time():
    png = plots.error_plot_png(*sample())
    kinds = chunks(png)
    assert kinds[0] == b"IHDR" and kinds[-1] == b"IEND"
    assert not {b"tEXt", b"iTXt", b"zTXt", b"tIME"} & set(kinds)
    assert b"matplotlib" not in png.lower()


def test_threads_draw_the_same_bytes_as_one_thread():
    """The app draws from a worker thread per browser tab: no shared pyplot state may leak between charts."""
    jobs = [two_groups(seed) for seed in (1, 5, 9, 13)]

    def draw(job):
        return plots.error_plot_png(*job, "Error", "distance (m)", width=500, height=300)

    alone = [draw(j) for j in jobs]
    with ThreadPoolExecutor(4) as pool:
        together = list(pool.map(draw, jobs * 2))
    assert together == alone * 2
    assert len(set(alone)) == 4


def test_no_data_says_so_and_sizes_edge_cases_and_checks():
    img = decode(plots.error_plot_png([], [], None, "nothing yet", "x", width=640, height=400))
    assert img.shape == (400, 640, 3)
    assert no_data_pixels(img) > 100 and notes(plots.error_figure([], [])) == ["no data"]
    assert notes(plots.error_figure([np.nan, 1.0], [0.1, np.inf])) == ["no data"]  # nothing finite is no data too
    img = decode(plots.error_plot_png([1.0, np.nan, 3.0], [0.1, 0.2, np.inf], None, "Fejl ± σ, æøå", "speed (m/s)"))
    assert img.shape == (600, 1000, 3)
    assert notes(plots.error_figure([1.0, np.nan, 3.0], [0.1, 0.2, np.inf])) == []
    decode(plots.error_plot_png([5.0] * 10, [0.0] * 10))  # degenerate ranges
    decode(plots.error_plot_png([-3.0, -1.0], [0.2, 0.1]))  # negative x
    img = decode(plots.error_plot_png(np.arange(50.0), np.r_[np.zeros(49), 100.0], ymax=1.0))
    top = img[:140]  # the outlier beyond the y range is a triangle on the top edge, not lost
    assert hue_pixels(top, bgr(plots.PALETTE[0])) > 30
    with pytest.raises(ValueError):
        plots.error_plot_png([1, 2], [1])
    with pytest.raises(ValueError):
        plots.error_plot_png([1, 2], [1, 2], ["a"])


def test_bin_edges_are_round():
    assert list(plots._bin_edges(0, 37.2, None)) == [0, 5, 10, 15, 20, 25, 30, 35, 40]
    assert list(plots._bin_edges(0, 40.0, None)) == [0, 5, 10, 15, 20, 25, 30, 35, 40]
    assert list(plots._bin_edges(0, 1.1, 0.5)) == [0, 0.5, 1.0, 1.5]
    e = plots._bin_edges(0, 0.013, None)
    assert e[0] == 0 and e[-1] >= 0.013 and 5 <= e.size <= 10
    assert list(plots._bin_edges(5.0, 5.0, None))[:1] == [5.0]  # no span: still one bin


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
    assert hue_pixels(img, bgr(plots.PALETTE[3])) > 500  # the RMS diamonds
    assert notes(plots.spread_figure(ids, e, n)) == []
    lonely = decode(plots.spread_plot_png(["a"], [0.0], [0.0]))  # nothing observed twice
    assert lonely.shape == (600, 1000, 3) and no_data_pixels(lonely) > 100
    assert notes(plots.spread_figure(["a"], [0.0], [0.0])) == ["no object observed twice"]
    assert hue_pixels(lonely, bgr(plots.PALETTE[3])) == 0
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
    assert out["error_vs_distance.png"] != out["error_vs_speed.png"]
    assert plots.error_plots(obs, fused) == out
    assert set(plots.error_plots(None, fused)) == {"error_vs_distance.png"}
    assert plots.error_plots(None, None) == {}
