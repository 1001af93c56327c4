"""Error-analysis charts as PNG bytes, drawn with OpenCV (no plotting library needed).

* `error_plot_png(x, err, groups, title, xlabel, ...)`: a scatter of error against `x` (distance, speed, ...) per
  group (e.g. "per observation" and "fused objects"), with the median and the 95th percentile per `x` bin as lines,
  axes with ticks, a grid and a legend giving each group's n, median and p95.
* `spread_plot_png(object_id, e_m, n_m, ...)`: the self-consistency check when there is no truth: for each object
  observed more than once, the distance of each observation from the object's mean position, objects ordered from
  the widest spread, with the per-object RMS marked and the median RMS over objects as a reference line.
* `observation_spread(object_id, e_m, n_m)`: the numbers behind the spread plot, one row per object.
* `error_plots(observations, fused)`: the session's standard set, `{"error_vs_distance.png": ..., ...}`.

Images are drawn at twice the size and reduced (area filter), which gives smooth antialiased lines and text. Text uses
OpenCV's Hershey font, so it is reduced to ASCII (a few Norwegian letters and symbols are spelled out).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence

import cv2
import numpy as np
import pandas as pd

WIDTH, HEIGHT = 1000, 600
_SS = 2  # supersampling factor
# tab10, as BGR
PALETTE = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148), (75, 86, 140),
           (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23)]
_INK = (40, 40, 40)
_GRID = (228, 228, 228)
_AXIS = (90, 90, 90)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_ASCII = {"±": "+-", "σ": "sigma", "ø": "o", "Ø": "O", "æ": "ae", "Æ": "AE", "å": "aa", "Å": "Aa", "µ": "u",
          "°": " deg", "–": "-", "—": "-", "×": "x", "≤": "<=", "≥": ">="}


def ascii_text(text) -> str:
    s = "".join(_ASCII.get(ch, ch) for ch in str(text))
    return s.encode("ascii", "replace").decode("ascii")


def nice_ticks(lo: float, hi: float, target: int = 6) -> np.ndarray:
    """Round tick values (1, 2, 2.5, 5 x 10^k steps) covering [lo, hi]."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        hi = lo + 1.0
    raw = (hi - lo) / max(target, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    start = math.floor(lo / step + 1e-9) * step
    stop = math.ceil(hi / step - 1e-9) * step
    return np.round(np.arange(start, stop + step / 2, step), 10)


def _fmt(v: float, step: float) -> str:
    decimals = max(0, -int(math.floor(math.log10(step))) if step > 0 else 0)
    if step * 10 ** decimals % 1 > 1e-6:  # e.g. 2.5
        decimals += 1
    return f"{v:.{decimals}f}"


def _stats(v: np.ndarray) -> tuple[float, float]:
    return (float(np.median(v)), float(np.percentile(v, 95))) if v.size else (math.nan, math.nan)


class _Canvas:
    """Drawing in output pixels on a supersampled image."""

    def __init__(self, width: int, height: int):
        self.w, self.h = width, height
        self.img = np.full((height * _SS, width * _SS, 3), 255, np.uint8)

    def _p(self, x, y):
        return int(round(x * _SS)), int(round(y * _SS))

    def text_size(self, s: str, size: float, thickness: int = 1) -> tuple[float, float]:
        (w, h), _ = cv2.getTextSize(ascii_text(s), _FONT, size * _SS, thickness * _SS)
        return w / _SS, h / _SS

    def text(self, s, x, y, size=0.5, color=_INK, thickness=1, ha="left", va="baseline"):
        s = ascii_text(s)
        w, h = self.text_size(s, size, thickness)
        x = x - {"left": 0, "center": w / 2, "right": w}[ha]
        y = y + {"baseline": 0, "middle": h / 2, "top": h}[va]
        cv2.putText(self.img, s, self._p(x, y), _FONT, size * _SS, color, thickness * _SS, cv2.LINE_AA)

    def vtext(self, s, x, y, size=0.5, color=_INK, thickness=1):
        """Text turned 90 degrees counter-clockwise, centred on (x, y)."""
        s = ascii_text(s)
        (w, h), base = cv2.getTextSize(s, _FONT, size * _SS, thickness * _SS)
        tile = np.full((h + base + 4, w + 4, 3), 255, np.uint8)
        cv2.putText(tile, s, (2, h + 2), _FONT, size * _SS, color, thickness * _SS, cv2.LINE_AA)
        tile = cv2.rotate(tile, cv2.ROTATE_90_COUNTERCLOCKWISE)
        th, tw = tile.shape[:2]
        cx, cy = self._p(x, y)
        x0, y0 = max(cx - tw // 2, 0), max(cy - th // 2, 0)
        region = self.img[y0:y0 + th, x0:x0 + tw]
        np.minimum(region, tile[:region.shape[0], :region.shape[1]], out=region)

    def line(self, x0, y0, x1, y1, color, thickness=1.0):
        cv2.line(self.img, self._p(x0, y0), self._p(x1, y1), color, max(1, int(round(thickness * _SS))),
                 cv2.LINE_AA)

    def polyline(self, xs, ys, color, thickness=1.0, dashed=False):
        pts = [self._p(x, y) for x, y in zip(xs, ys, strict=True)]
        t = max(1, int(round(thickness * _SS)))
        if not dashed:
            if len(pts) > 1:
                cv2.polylines(self.img, [np.array(pts, np.int32)], False, color, t, cv2.LINE_AA)
            return
        dash, gap = 7.0 * _SS, 5.0 * _SS
        carry = 0.0  # distance into the current dash/gap period
        for (ax, ay), (bx, by) in zip(pts[:-1], pts[1:], strict=True):
            seg = math.hypot(bx - ax, by - ay)
            pos = 0.0
            while pos < seg:
                phase = carry % (dash + gap)
                if phase < dash:
                    run = min(dash - phase, seg - pos)
                    f0, f1 = pos / seg, (pos + run) / seg
                    cv2.line(self.img, (int(ax + (bx - ax) * f0), int(ay + (by - ay) * f0)),
                             (int(ax + (bx - ax) * f1), int(ay + (by - ay) * f1)), color, t, cv2.LINE_AA)
                else:
                    run = min(dash + gap - phase, seg - pos)
                pos += run
                carry += run

    def circle(self, x, y, r, color, filled=True, thickness=1.0):
        cv2.circle(self.img, self._p(x, y), max(1, int(round(r * _SS))), color,
                   -1 if filled else max(1, int(round(thickness * _SS))), cv2.LINE_AA)

    def marker(self, x, y, r, color, shape="o"):
        if shape == "o":
            self.circle(x, y, r, color)
        elif shape == "^":
            pts = np.array([self._p(x, y - r), self._p(x - r, y + r * 0.8), self._p(x + r, y + r * 0.8)], np.int32)
            cv2.fillPoly(self.img, [pts], color, cv2.LINE_AA)
        elif shape == "D":
            pts = np.array([self._p(x, y - r), self._p(x + r, y), self._p(x, y + r), self._p(x - r, y)], np.int32)
            cv2.fillPoly(self.img, [pts], color, cv2.LINE_AA)

    def rect(self, x0, y0, x1, y1, color, filled=False, thickness=1.0):
        cv2.rectangle(self.img, self._p(x0, y0), self._p(x1, y1), color,
                      -1 if filled else max(1, int(round(thickness * _SS))), cv2.LINE_AA)

    def blend(self, draw, alpha: float):
        """Run `draw()` on a copy and mix it in with opacity `alpha` (translucent points)."""
        base = self.img.copy()
        draw()
        cv2.addWeighted(self.img, alpha, base, 1.0 - alpha, 0.0, dst=self.img)

    def png(self) -> bytes:
        small = cv2.resize(self.img, (self.w, self.h), interpolation=cv2.INTER_AREA)
        ok, buf = cv2.imencode(".png", small, [cv2.IMWRITE_PNG_COMPRESSION, 6])
        if not ok:  # pragma: no cover - OpenCV always encodes a uint8 BGR image
            raise RuntimeError("PNG encoding failed")
        return buf.tobytes()


class _Axes:
    def __init__(self, cv: _Canvas, box, xlim, ylim):
        self.cv = cv
        self.x0, self.y0, self.x1, self.y1 = box
        self.xlim, self.ylim = xlim, ylim

    def px(self, x):
        a, b = self.xlim
        return self.x0 + (np.asarray(x, float) - a) / (b - a) * (self.x1 - self.x0)

    def py(self, y):
        a, b = self.ylim
        return self.y1 - (np.asarray(y, float) - a) / (b - a) * (self.y1 - self.y0)

    def frame(self, xticks, yticks, xlabel, ylabel, xticklabels=None):
        cv = self.cv
        xstep = float(xticks[1] - xticks[0]) if len(xticks) > 1 else 1.0
        ystep = float(yticks[1] - yticks[0]) if len(yticks) > 1 else 1.0
        for i, t in enumerate(xticks):
            x = float(self.px(t))
            cv.line(x, self.y0, x, self.y1, _GRID)
            cv.line(x, self.y1, x, self.y1 + 5, _AXIS)
            label = xticklabels[i] if xticklabels is not None else _fmt(t, xstep)
            cv.text(label, x, self.y1 + 20, 0.45, _INK, ha="center")
        for t in yticks:
            y = float(self.py(t))
            cv.line(self.x0, y, self.x1, y, _GRID)
            cv.line(self.x0 - 5, y, self.x0, y, _AXIS)
            cv.text(_fmt(t, ystep), self.x0 - 9, y, 0.45, _INK, ha="right", va="middle")
        cv.line(self.x0, self.y1, self.x1, self.y1, _AXIS, 1.2)
        cv.line(self.x0, self.y0, self.x0, self.y1, _AXIS, 1.2)
        cv.text(xlabel, (self.x0 + self.x1) / 2, self.y1 + 46, 0.55, _INK, ha="center")
        cv.vtext(ylabel, 22, (self.y0 + self.y1) / 2, 0.55, _INK)


_LEGEND_SIZE, _LEGEND_ROW = 0.45, 21


def _legend_size(cv: _Canvas, entries) -> tuple[float, float]:
    return (max(cv.text_size(lbl, _LEGEND_SIZE)[0] for _, _, lbl in entries) + 52,
            _LEGEND_ROW * len(entries) + 10)


def _legend_corner(cv: _Canvas, entries, box, pxs, pys) -> float:
    """The right edge of the legend: top right of the plot, or top left when fewer points are hidden there."""
    w, h = _legend_size(cv, entries)
    pxs, pys = np.asarray(pxs, float), np.asarray(pys, float)
    in_top = pys <= box[1] + 8 + h
    right = int(np.sum(in_top & (pxs >= box[2] - 8 - w)))
    left = int(np.sum(in_top & (pxs <= box[0] + 8 + w)))
    return box[0] + 8 + w if left < right else box[2] - 8


def _legend(cv: _Canvas, entries, x_right, y_top):
    """entries: (kind, color, label) with kind 'o' (point), '-' (line), '--' (dashed line), 'D' (diamond)."""
    if not entries:
        return
    size = _LEGEND_SIZE
    row = _LEGEND_ROW
    width, height = _legend_size(cv, entries)
    x0 = x_right - width
    cv.rect(x0, y_top, x_right, y_top + height, (255, 255, 255), filled=True)
    cv.rect(x0, y_top, x_right, y_top + height, (200, 200, 200))
    for i, (kind, color, label) in enumerate(entries):
        cy = y_top + 5 + row * i + row / 2
        if kind == "o":
            cv.circle(x0 + 20, cy, 4.5, color)
        elif kind == "D":
            cv.marker(x0 + 20, cy, 5, color, "D")
        else:
            cv.polyline([x0 + 8, x0 + 34], [cy, cy], color, 2.0, dashed=(kind == "--"))
        cv.text(label, x0 + 42, cy, size, _INK, va="middle")


def _darker(color, f=0.7):
    return tuple(int(c * f) for c in color)


def error_plot_png(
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
) -> bytes:
    """Scatter of `err` against `x` per group, with the median and p95 per `x` bin; PNG bytes (`width` x `height`).

    `groups` labels each point (e.g. "per observation" / "fused objects"); None puts all in one group. Bins are
    `bin_width` wide (default: a round width giving about 8 bins); a bin is drawn with at least `min_bin_count`
    points. Non-finite points are left out. Points above the y range (default: 1.15 x the 99th percentile) are
    drawn as triangles on the top edge.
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
    names = list(dict.fromkeys(g.tolist()))
    yunit = re.search(r"\(([^()]+)\)\s*$", ylabel)
    yu = f" {yunit.group(1)}" if yunit else ""

    cv = _Canvas(width, height)
    box = (88, 62, width - 28, height - 72)
    if x.size:
        xt = nice_ticks(min(0.0, float(x.min())), float(x.max()) if x.max() > 0 else 1.0)
        top = ymax if ymax is not None else max(float(np.percentile(err, 99)) * 1.15, 1e-3)
        yt = nice_ticks(min(0.0, float(err.min())), top)
    else:
        xt, yt = nice_ticks(0, 10), nice_ticks(0, 1)
    ax = _Axes(cv, box, (float(xt[0]), float(xt[-1])), (float(yt[0]), float(yt[-1])))
    ax.frame(xt, yt, xlabel, ylabel)
    cv.text(title, box[0], 36, 0.72, _INK, 2)
    if not x.size:
        cv.text("no data", (box[0] + box[2]) / 2, (box[1] + box[3]) / 2, 0.8, (150, 150, 150), ha="center")
        return cv.png()

    if bin_width is None:
        span = float(xt[-1] - xt[0])
        bin_width = float(nice_ticks(0, span, 8)[1]) if span > 0 else 1.0
    edges = np.arange(xt[0], xt[-1] + bin_width * 0.999, bin_width)
    if edges.size < 2:
        edges = np.array([xt[0], xt[0] + bin_width])
    y_top = ax.ylim[1]
    entries = []
    drawn_x, drawn_y = [], []
    for k, name in enumerate(names):
        color = PALETTE[k % len(PALETTE)]
        sel = g == name
        gx, ge = x[sel], err[sel]
        inside = ge <= y_top
        pxs, pys = ax.px(gx[inside]), ax.py(ge[inside])
        drawn_x.append(pxs)
        drawn_y.append(pys)
        r = 3.2 if sel.sum() > 300 else 4.0

        def draw(pxs=pxs, pys=pys, color=color, r=r):
            for px, py in zip(pxs, pys, strict=True):
                cv.circle(float(px), float(py), r, color)
        cv.blend(draw, 0.45 if sel.sum() > 300 else 0.6)
        for px in ax.px(gx[~inside]):
            cv.marker(float(px), ax.y0 + 5, 5, color, "^")
        med, p95 = _stats(ge)
        entries.append(("o", color, f"{name}: n={ge.size}, median {med:.2f}{yu}, p95 {p95:.2f}{yu}"))
    # binned lines over the points
    for k, name in enumerate(names):
        color = _darker(PALETTE[k % len(PALETTE)])
        sel = g == name
        gx, ge = x[sel], err[sel]
        idx = np.clip(np.searchsorted(edges, gx, side="right") - 1, 0, edges.size - 2)
        centres, meds, p95s = [], [], []
        for b in range(edges.size - 1):
            v = ge[idx == b]
            if v.size >= min_bin_count:
                centres.append((edges[b] + edges[b + 1]) / 2)
                m, p = _stats(v)
                meds.append(min(m, y_top))
                p95s.append(min(p, y_top))
        if centres:
            cx = ax.px(centres)
            drawn_x += [cx, cx]
            drawn_y += [ax.py(meds), ax.py(p95s)]
            cv.polyline(cx, ax.py(meds), color, 2.4)
            cv.polyline(cx, ax.py(p95s), color, 2.0, dashed=True)
            for px, py in zip(cx, ax.py(meds), strict=True):
                cv.circle(float(px), float(py), 3.2, color)
    unit = re.search(r"\(([^()]+)\)\s*$", xlabel)
    bin_text = f"{bin_width:g} {unit.group(1)}" if unit else f"{bin_width:g}"
    entries += [("-", (70, 70, 70), f"median per {bin_text} bin"), ("--", (70, 70, 70), "p95 per bin")]
    _legend(cv, entries, _legend_corner(cv, entries, box, np.concatenate(drawn_x), np.concatenate(drawn_y)),
            box[1] + 8)
    return cv.png()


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


def spread_plot_png(
    object_id,
    e_m,
    n_m,
    title: str = "Self-consistency: spread of repeated observations",
    ylabel: str = "distance from the object's mean (m)",
    max_objects: int = 80,
    width: int = WIDTH,
    height: int = HEIGHT,
) -> bytes:
    """Per object (widest spread first, at most `max_objects`), the distances of its observations from their mean
    position as points, its RMS as a diamond, and the median RMS over all objects as a dashed line."""
    sp = observation_spread(object_id, e_m, n_m).sort_values("rms_m", ascending=False, kind="stable")
    shown = sp.head(max_objects)
    cv = _Canvas(width, height)
    box = (88, 62, width - 28, height - 84)
    cv.text(title, box[0], 36, 0.72, _INK, 2)
    m = len(shown)
    if m == 0:
        ax = _Axes(cv, box, (0, 1), (0, 1))
        ax.frame(nice_ticks(0, 1, 1)[:0], nice_ticks(0, 1), "object", ylabel)
        cv.text("no object observed twice", (box[0] + box[2]) / 2, (box[1] + box[3]) / 2, 0.8, (150, 150, 150),
                ha="center")
        return cv.png()
    allres = np.concatenate(shown["residuals_m"].to_list())
    yt = nice_ticks(0.0, max(float(np.percentile(allres, 99.5)) * 1.15, 1e-3))
    ax = _Axes(cv, box, (-0.5, m - 0.5), (float(yt[0]), float(yt[-1])))
    every = max(1, math.ceil(m / 25))
    ticks = np.arange(0, m, every)
    labels = [ascii_text(shown["object_id"].iloc[i])[:8] for i in ticks]
    ax.frame(ticks, yt, f"object (widest spread first; {len(sp)} objects observed 2+ times"
             + (f", {m} shown)" if m < len(sp) else ")"), ylabel, xticklabels=labels)
    color = PALETTE[0]
    rng = np.random.default_rng(0)
    top = ax.ylim[1]

    def draw():
        for i, res in enumerate(shown["residuals_m"]):
            jit = rng.uniform(-0.18, 0.18, res.size) if m < 60 else np.zeros(res.size)
            for r, j in zip(res, jit, strict=True):
                if r <= top:
                    cv.circle(float(ax.px(i + j)), float(ax.py(r)), 3.5, color)
    cv.blend(draw, 0.55)
    rms_color = PALETTE[3]
    for i, (rms, mx) in enumerate(zip(shown["rms_m"], shown["max_m"], strict=True)):
        cv.marker(float(ax.px(i)), float(ax.py(min(rms, top))), 5.5, rms_color, "D")
        if mx > top:
            cv.marker(float(ax.px(i)), ax.y0 + 5, 5, color, "^")
    med = float(np.median(sp["rms_m"]))
    cv.polyline([ax.x0, ax.x1], [float(ax.py(min(med, top)))] * 2, (70, 70, 70), 1.6, dashed=True)
    _legend(cv, [("o", color, "observation"), ("D", rms_color, "RMS per object"),
                 ("--", (70, 70, 70), f"median RMS over objects: {med:.2f} m")], box[2] - 8, box[1] + 8)
    return cv.png()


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
            out[key] = error_plot_png(np.concatenate(xs), np.concatenate(es), gs, title, xlabel)
    return out
