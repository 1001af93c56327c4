"""Error-analysis charts as PNG bytes, drawn with matplotlib (Agg).

* `error_plot_png(x, err, groups, title, xlabel, ...)`: a scatter of error against `x` (distance, speed, ...) per
  group (e.g. "per observation" and "fused objects"), with the median and the 95th percentile per `x` bin as lines,
  and a legend giving each group's n, median and p95.
* `spread_plot_png(object_id, e_m, n_m, ...)`: the self-consistency check when there is no truth: for each object
  observed more than once, the distance of each observation from the object's mean position, objects ordered from
  the widest spread, with the per-object RMS marked and the median RMS over objects as a reference line.
* `error_figure`, `spread_figure`: the same charts as a matplotlib `Figure` (the PNG functions save these).
* `observation_spread(object_id, e_m, n_m)`: the numbers behind the spread plot, one row per object.
* `error_plots(observations, fused)`: the session's standard set, `{"error_vs_distance.png": ..., ...}`.
* `control_residuals_png(control)`: a calibration's control points, their error before and after it and left out.

Only matplotlib's object-oriented API is used (a `Figure` per call on its own `FigureCanvasAgg`, styles set on the
artists, never pyplot or `rcParams`), so charts can be drawn from several threads of the app at once. The PNG bytes
are a function of the input alone: the random jitter is seeded and the PNG carries no software/version metadata,
so a report zip built twice from the same session is byte-identical.
"""

from __future__ import annotations

import io
import math
import re
from collections.abc import Sequence

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import FixedLocator, FuncFormatter, MaxNLocator, NullLocator

WIDTH, HEIGHT = 1000, 600
DPI = 100
# matplotlib's tab10 ("C0".."C9") as hex RGB
PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22",
           "#17becf"]
_INK = "#282828"
_REF = "#464646"  # reference lines (median RMS; legend keys of the binned lines)
_NO_DATA = "#969696"
_TITLE_SIZE, _LABEL_SIZE, _TICK_SIZE, _LEGEND_SIZE = 14, 11.5, 10, 9.5


def _stats(v: np.ndarray) -> tuple[float, float]:
    return (float(np.median(v)), float(np.percentile(v, 95))) if v.size else (math.nan, math.nan)


def _unit(label: str) -> str | None:
    """The unit in a trailing "(...)" of an axis label: "distance (m)" -> "m"."""
    m = re.search(r"\(([^()]+)\)\s*$", label)
    return m.group(1) if m else None


def _darker(hex_color: str, f: float = 0.7) -> tuple[float, float, float]:
    return tuple(int(hex_color[i:i + 2], 16) / 255 * f for i in (1, 3, 5))


def _figure(width: int, height: int, title: str, xlabel: str, ylabel: str):
    fig = Figure(figsize=(width / DPI, height / DPI), dpi=DPI, facecolor="white", layout="constrained")
    FigureCanvasAgg(fig)
    fig.get_layout_engine().set(h_pad=0.06, w_pad=0.08)
    ax = fig.add_subplot()
    ax.set_title(title, loc="left", fontsize=_TITLE_SIZE, fontweight="bold", color=_INK)
    ax.set_xlabel(xlabel, fontsize=_LABEL_SIZE, color=_INK)
    ax.set_ylabel(ylabel, fontsize=_LABEL_SIZE, color=_INK)
    ax.tick_params(labelsize=_TICK_SIZE, colors=_INK)
    ax.grid(True, color="#e4e4e4", linewidth=0.8)
    ax.set_axisbelow(True)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    return fig, ax


def _legend(ax, handles) -> None:
    """The legend between the title and the plot, so it never hides a point: one row of up to 3 entries, else
    two columns (the groups, then the binned lines)."""
    ncols = len(handles) if len(handles) <= 3 else 2
    rows = math.ceil(len(handles) / ncols)
    ax.legend(handles=handles, loc="lower left", bbox_to_anchor=(0.0, 1.0), borderaxespad=0.3, ncols=ncols,
              fontsize=_LEGEND_SIZE, frameon=False, handlelength=2.6, columnspacing=2.5)
    ax.set_title(ax.get_title(loc="left"), loc="left", fontsize=_TITLE_SIZE, fontweight="bold", color=_INK,
                 pad=8 + rows * 1.75 * _LEGEND_SIZE)


def _no_data(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", fontsize=16, color=_NO_DATA)


def _png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    # No "Software" (matplotlib version) chunk: the bytes depend on the data only.
    fig.savefig(buf, format="png", dpi=DPI, facecolor="white", metadata={"Software": None})
    return buf.getvalue()


def _bin_edges(lo: float, hi: float, bin_width: float | None) -> np.ndarray:
    """Bin edges covering [lo, hi]: `bin_width` wide, or a round width (1, 2, 2.5, 5 x 10^k) giving about 8 bins."""
    if not hi > lo:
        hi = lo + 1.0
    if bin_width is None:
        ticks = MaxNLocator(nbins=8, steps=[1, 2, 2.5, 5, 10]).tick_values(lo, hi)
        bin_width = float(ticks[1] - ticks[0])
    start = math.floor(lo / bin_width + 1e-9) * bin_width
    n = max(1, math.ceil((hi - start) / bin_width - 1e-9))
    return np.round(start + bin_width * np.arange(n + 1), 10)


def error_plot_png(*args, **kw) -> bytes:
    """`error_figure(...)` as PNG bytes (`width` x `height` pixels)."""
    return _png(error_figure(*args, **kw))


def error_figure(
    x: Sequence[float],
    err: Sequence[float],
    groups: Sequence | None = None,
    title: str = "Error",
    xlabel: str = "distance (m)",
    ylabel: str = "error (m)",
    bin_width: float | None = None,
    min_bin_count: int = 3,
    width: int = WIDTH,
    height: int = HEIGHT,
    ymax: float | None = None,
) -> Figure:
    """Scatter of `err` against `x` per group, with the median and p95 per `x` bin, `width` x `height` pixels.

    `groups` labels each point (e.g. "per observation" / "fused objects"); None puts all in one group. Bins are
    `bin_width` wide (default: a round width giving about 8 bins); a bin is drawn with at least `min_bin_count`
    points. Non-finite points are left out; with none left the chart says "no data". Points above the y range
    (default: 1.15 x the 99th percentile) are drawn as triangles on the top edge.
    """
    x = np.asarray(x, float).ravel()
    err = np.asarray(err, float).ravel()
    if x.shape != err.shape:
        raise ValueError(f"x has {x.size} values, err {err.size}")
    g = np.asarray(["all"] * x.size if groups is None else [str(v) for v in groups], dtype=object)
    if g.size != x.size:
        raise ValueError(f"groups has {g.size} labels for {x.size} points")
    ok = np.isfinite(x) & np.isfinite(err)
    x, err, g = x[ok], err[ok], g[ok]

    fig, ax = _figure(width, height, title, xlabel, ylabel)
    if not x.size:
        ax.set_xlim(0, 10)
        ax.set_ylim(0, 1)
        _no_data(ax, "no data")
        return fig

    edges = _bin_edges(min(0.0, float(x.min())), float(x.max()), bin_width)
    bin_width = float(edges[1] - edges[0])
    y_lo = min(0.0, float(err.min()))
    y_top = ymax if ymax is not None else max(float(np.percentile(err, 99)) * 1.15, 1e-3)
    if y_top <= y_lo:
        y_top = y_lo + 1e-3
    ax.set_xlim(edges[0], edges[-1])
    ax.set_ylim(y_lo, y_top)
    yu = f" {_unit(ylabel)}" if _unit(ylabel) else ""

    handles = []
    for k, name in enumerate(dict.fromkeys(g.tolist())):
        color = PALETTE[k % len(PALETTE)]
        line_color = _darker(color)
        sel = g == name
        gx, ge = x[sel], err[sel]
        inside = ge <= y_top
        many = sel.sum() > 300
        ax.scatter(gx[inside], ge[inside], s=22 if many else 30, color=color, alpha=0.45 if many else 0.6,
                   linewidths=0, clip_on=False, zorder=2)
        if (~inside).any():  # beyond the y range: a triangle on the top edge
            ax.scatter(gx[~inside], np.full((~inside).sum(), y_top), marker="^", s=50, color=color, clip_on=False,
                       zorder=4)
        idx = np.clip(np.searchsorted(edges, gx, side="right") - 1, 0, edges.size - 2)
        centres, meds, p95s = [], [], []
        for b in range(edges.size - 1):
            v = ge[idx == b]
            if v.size >= min_bin_count:
                m, p = _stats(v)
                centres.append((edges[b] + edges[b + 1]) / 2)
                meds.append(min(m, y_top))
                p95s.append(min(p, y_top))
        if centres:
            ax.plot(centres, meds, "-o", color=line_color, linewidth=2.4, markersize=4, zorder=3)
            ax.plot(centres, p95s, "--", color=line_color, linewidth=2.0, zorder=3)
        med, p95 = _stats(ge)
        handles.append(Line2D([], [], linestyle="none", marker="o", markersize=7, color=color,
                              label=f"{name}: n={ge.size}, median {med:.2f}{yu}, p95 {p95:.2f}{yu}"))
    unit = _unit(xlabel)
    bin_text = f"{bin_width:g} {unit}" if unit else f"{bin_width:g}"
    handles += [Line2D([], [], color=_REF, linewidth=2.2, label=f"median per {bin_text} bin"),
                Line2D([], [], color=_REF, linewidth=2.0, linestyle="--", label="p95 per bin")]
    _legend(ax, handles)
    return fig


def observation_spread(object_id, e_m, n_m) -> pd.DataFrame:
    """Per object with at least 2 finite observations: n_obs, rms_m, median_m, max_m of the horizontal distances
    of its observations from their mean position (`e_m, n_m` in any metric plane, e.g. UTM33)."""
    df = pd.DataFrame({"object_id": list(object_id), "e": np.asarray(e_m, float), "n": np.asarray(n_m, float)})
    df = df[np.isfinite(df["e"]) & np.isfinite(df["n"])]
    rows = []
    for oid, grp in df.groupby("object_id", sort=False):
        if len(grp) < 2:
            continue
        d = np.hypot(grp["e"] - grp["e"].mean(), grp["n"] - grp["n"].mean()).to_numpy()
        rows.append({"object_id": oid, "n_obs": len(grp), "rms_m": float(np.sqrt(np.mean(d * d))),
                     "median_m": float(np.median(d)), "max_m": float(d.max()), "residuals_m": d})
    return pd.DataFrame(rows, columns=["object_id", "n_obs", "rms_m", "median_m", "max_m", "residuals_m"])


def spread_plot_png(*args, **kw) -> bytes:
    """`spread_figure(...)` as PNG bytes (`width` x `height` pixels)."""
    return _png(spread_figure(*args, **kw))


def spread_figure(
    object_id,
    e_m,
    n_m,
    title: str = "Self-consistency: spread of repeated observations",
    ylabel: str = "distance from the object's mean (m)",
    max_objects: int = 80,
    width: int = WIDTH,
    height: int = HEIGHT,
) -> Figure:
    """Per object (widest spread first, at most `max_objects`), the distances of its observations from their mean
    position as points, its RMS as a diamond, and the median RMS over all objects as a dashed line. With no object
    observed twice the chart says so."""
    sp = observation_spread(object_id, e_m, n_m).sort_values("rms_m", ascending=False, kind="stable")
    shown = sp.head(max_objects)
    m = len(shown)
    xlabel = "object" if m == 0 else (f"object (widest spread first; {len(sp)} objects observed 2+ times"
                                      + (f", {m} shown)" if m < len(sp) else ")"))
    fig, ax = _figure(width, height, title, xlabel, ylabel)
    if m == 0:
        ax.set_xticks([])
        ax.set_ylim(0, 1)
        _no_data(ax, "no object observed twice")
        return fig

    allres = np.concatenate(shown["residuals_m"].to_list())
    top = max(float(np.percentile(allres, 99.5)) * 1.15, 1e-3)
    ax.set_xlim(-0.5, m - 0.5)
    ax.set_ylim(0.0, top)
    rng = np.random.default_rng(0)
    xs, ys = [], []
    for i, res in enumerate(shown["residuals_m"]):
        jit = rng.uniform(-0.18, 0.18, res.size) if m < 60 else np.zeros(res.size)
        xs.append(i + jit[res <= top])
        ys.append(res[res <= top])
    color, rms_color = PALETTE[0], PALETTE[3]
    ax.scatter(np.concatenate(xs), np.concatenate(ys), s=30, color=color, alpha=0.55, linewidths=0, zorder=2,
               label="observation")
    idx = np.arange(m)
    ax.scatter(idx, np.minimum(shown["rms_m"].to_numpy(float), top), marker="D", s=40, color=rms_color, zorder=3,
               label="RMS per object")
    beyond = shown["max_m"].to_numpy(float) > top
    if beyond.any():  # an observation beyond the y range: a triangle on the top edge
        ax.scatter(idx[beyond], np.full(beyond.sum(), top), marker="^", s=50, color=color, clip_on=False, zorder=4)
    med = float(np.median(sp["rms_m"]))
    ax.axhline(min(med, top), color=_REF, linestyle="--", linewidth=1.6, zorder=3,
               label=f"median RMS over objects: {med:.2f} m")
    every = max(1, math.ceil(m / 25))
    ticks = np.arange(0, m, every)
    ax.set_xticks(ticks, [str(shown["object_id"].iloc[i])[:8] for i in ticks])
    ax.grid(False, axis="x")
    if m > 20:
        ax.tick_params(axis="x", labelrotation=45)
    _legend(ax, ax.get_legend_handles_labels()[0])
    return fig


def _first(df: pd.DataFrame, names) -> str | None:
    return next((c for c in names if c in df.columns and df[c].notna().any()), None)


def error_plots(observations: pd.DataFrame | None = None, fused: pd.DataFrame | None = None) -> dict[str, bytes]:
    """The standard error-analysis PNGs of a session with truth.

    `observations`: per-click rows with `error_m` and `range_m` (or `distance_m`), optionally `speed_mps`;
    `fused`: per-object rows with `error_m` and `mean_range_m` (or `range_m`), optionally `speed_mps`.
    Returns `error_vs_distance.png` and, when some speed is known, `error_vs_speed.png`.
    """
    out = {}
    for key, xcols, xlabel, title in (
        ("error_vs_distance.png", ("range_m", "distance_m", "mean_range_m"), "horizontal distance from the camera (m)",
         "Error against CPOS truth vs distance"),
        ("error_vs_speed.png", ("speed_mps", "mean_speed_mps"), "vehicle speed (m/s)",
         "Error against CPOS truth vs speed"),
    ):
        xs, es, gs = [], [], []
        for df, label, order in ((observations, "per observation", xcols), (fused, "fused objects",
                                 ("mean_range_m",) + xcols if key == "error_vs_distance.png" else xcols)):
            if df is None or "error_m" not in df.columns:
                continue
            c = _first(df, order)
            if c is None:
                continue
            xs.append(pd.to_numeric(df[c], errors="coerce").to_numpy(float))
            es.append(pd.to_numeric(df["error_m"], errors="coerce").to_numpy(float))
            gs += [label] * len(df)
        if xs:
            out[key] = error_plot_png(np.concatenate(xs), np.concatenate(es), gs, title, xlabel, "error (m)")
    return out


def control_residuals_png(control: pd.DataFrame, width: int = 900, height: int = 520) -> bytes:
    """Per control point, the error of its own fused position before the fit, after it, and with the fit made
    without its truth (leave-one-out), in cm on a log axis (before is decimetres, after millimetres): `control` is
    `geoloc.calibrate.CalibrationResult.control` (object_id, residual_before_m, residual_after_m, loo_error_m),
    optionally with truth_id (the app's Calibration tab)."""
    fig, ax = _figure(width, height, "Control points: error before and after the calibration", "control point",
                      "error of its own fused position (cm, log scale)")
    if control is None or not len(control):
        _no_data(ax, "no control points: the fit used the clicks' own consistency")
        return _png(fig)
    names = [f"#{o}" + (f" ({t})" if t else "") for o, t in
             zip(control["object_id"], control.get("truth_id", [""] * len(control)), strict=True)]
    x = np.arange(len(control))
    series = [("before (rig as given)", "residual_before_m", PALETTE[3]),
              ("after (calibrated)", "residual_after_m", PALETTE[2]),
              ("leave-one-out (fit without its truth)", "loo_error_m", PALETTE[0])]
    w = 0.27
    handles = []
    for k, (label, col, color) in enumerate(series):
        v = np.maximum(control[col].to_numpy(float) * 100.0, 0.01)  # cm; floor for the log axis
        bars = ax.bar(x + (k - 1) * w, v, w, color=color, label=label)
        handles.append(bars)
        for xi, vi in zip(x + (k - 1) * w, v, strict=True):
            if np.isfinite(vi):
                ax.text(xi, vi * 1.08, f"{vi:.1f}" if vi >= 1 else f"{vi:.2f}", ha="center", va="bottom",
                        fontsize=8.5, color="#282828")
    ax.set_yscale("log")
    lo, hi = ax.get_ylim()
    hi *= 1.4  # room for the top bar's value under the legend
    ax.set_ylim(lo, hi)
    ticks = [t for t in (0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000) if lo <= t <= hi]
    ax.yaxis.set_major_locator(FixedLocator(ticks))
    ax.yaxis.set_minor_locator(NullLocator())
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    ax.set_xticks(x, names, fontsize=10)
    _legend(ax, handles)
    return _png(fig)
