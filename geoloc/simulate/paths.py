"""Where the simulated car goes and when: plane curves for roads and drive paths, and speed profiles along them.

`Path2D` (lines, arcs, clothoids; position and heading at an arc length) and `OffsetPath` (a parallel curve, for
lanes, kerbs and sign positions) are the road geometry; `SpeedProfile` (phases of constant acceleration) gives the
arc length at a drive time. Headings are degrees clockwise from north in the local plane; lengths are metres.
"""

from __future__ import annotations

import math

import numpy as np

_GL_X, _GL_W = np.polynomial.legendre.leggauss(24)  # Gauss-Legendre nodes for clothoid positions


class Path2D:
    """A smooth plane curve in the local ENU plane: straight lines, circular arcs and clothoids.

    Built from a start point, a start heading (deg clockwise from north) and segments `(length_m, k0, k1)`:
    the curvature (1/radius, positive turning LEFT) changes linearly from k0 to k1 along the segment (k0 == k1:
    a line or an arc). `at(s)` gives position and heading at arc length s, vectorised: exact for lines and arcs,
    24-point Gauss-Legendre for clothoids (error far below a micrometre). Curvature is continuous where the
    `build` spec uses `turn` (clothoid in, arc, clothoid out), as on real roads: a sudden curvature jump makes
    the yaw rate jump, which no 5 Hz track interpolation can follow.
    """

    def __init__(self, e0: float, n0: float, heading0_deg: float, segments, closed: bool = False):
        self.segments = [(float(seg[0]), float(seg[1]), float(seg[-1])) for seg in segments]
        self.e0, self.n0, self.heading0_deg = float(e0), float(n0), float(heading0_deg)
        self.closed = closed
        starts = []
        s, e, n, h = 0.0, self.e0, self.n0, math.radians(self.heading0_deg)
        for L, k0, k1 in self.segments:
            starts.append((s, e, n, h, k0, (k1 - k0) / L if L > 0 else 0.0))
            e, n, h = (float(np.ravel(x)[0]) for x in self._advance(e, n, h, k0, (k1 - k0) / L if L > 0
                                                                       else 0.0, np.array([L])))
            s += L
        self._starts = np.array(starts, float).reshape(-1, 6)
        self.length = s
        self.end = (e, n, math.degrees(h))

    @classmethod
    def build(cls, e0, n0, heading0_deg, spec, closed=False) -> Path2D:
        """`spec` items: ("line", length_m); ("arc", radius_m, angle_deg) (positive angle = left);
        ("turn", radius_m, angle_deg, transition_m): clothoid from straight to the radius over transition_m,
        the arc, and a clothoid back to straight, turning `angle_deg` in all."""
        segs = []
        for item in spec:
            if item[0] == "line":
                segs.append((item[1], 0.0, 0.0))
            elif item[0] == "arc":
                r, ang = item[1], item[2]
                k = math.copysign(1.0 / r, ang)
                segs.append((abs(math.radians(ang)) * r, k, k))
            elif item[0] == "turn":
                r, ang, lt = item[1], item[2], item[3]
                k = math.copysign(1.0 / r, ang)
                arc_angle = abs(math.radians(ang)) - lt / r  # each clothoid turns k*lt/2
                if arc_angle < 0:
                    raise ValueError(f"{item}: transitions longer than the turn")
                segs += [(lt, 0.0, k), (arc_angle * r, k, k), (lt, k, 0.0)]
            else:
                raise ValueError(f"unknown path item {item}")
        return cls(e0, n0, heading0_deg, segs, closed)

    @staticmethod
    def _advance(e, n, h, k, dk, ds):
        """Position and heading after ds along a segment starting at (e, n, h) with curvature k + dk*s."""
        ds = np.asarray(ds, float)
        h1 = h - (k * ds + 0.5 * dk * ds * ds)
        e = np.asarray(e, float)
        n = np.asarray(n, float)
        h = np.asarray(h, float)
        k = np.asarray(k, float)
        dk = np.asarray(dk, float)
        straight = (np.abs(k) < 1e-12) & (np.abs(dk) < 1e-15)
        arc = ~straight & (np.abs(dk) < 1e-15)
        ksafe = np.where(arc, k, 1.0)
        e1 = np.where(straight, e + ds * np.sin(h), e + (np.cos(h1) - np.cos(h)) / ksafe)
        n1 = np.where(straight, n + ds * np.cos(h), n + (np.sin(h) - np.sin(h1)) / ksafe)
        clo = ~straight & ~arc
        if np.any(clo):
            tau = 0.5 * ds[..., None] * (_GL_X + 1.0)  # (N, 24)
            hh = h[..., None] - (k[..., None] * tau + 0.5 * dk[..., None] * tau * tau)
            w = 0.5 * ds[..., None] * _GL_W
            ec = e + np.sum(w * np.sin(hh), axis=-1)
            nc = n + np.sum(w * np.cos(hh), axis=-1)
            e1 = np.where(clo, ec, e1)
            n1 = np.where(clo, nc, n1)
        return e1, n1, h1

    def at(self, s):
        """(e, n, heading_deg) at arc length(s) s (clipped to the path, wrapped on a closed path)."""
        s = np.atleast_1d(np.asarray(s, float))
        if self.closed:
            s = np.mod(s, self.length)
        s = np.clip(s, 0.0, self.length)
        i = np.clip(np.searchsorted(self._starts[:, 0], s, side="right") - 1, 0, len(self._starts) - 1)
        s0, e, n, h, k, dk = (self._starts[i, j] for j in range(6))
        e1, n1, h1 = self._advance(e, n, h, k, dk, s - s0)
        return e1, n1, np.degrees(h1) % 360.0

    def curvature(self, s):
        s = np.atleast_1d(np.asarray(s, float))
        if self.closed:
            s = np.mod(s, self.length)
        i = np.clip(np.searchsorted(self._starts[:, 0], s, side="right") - 1, 0, len(self._starts) - 1)
        return self._starts[i, 4] + self._starts[i, 5] * (s - self._starts[i, 0])

    def point(self, s: float, lateral_m: float = 0.0):
        """(e, n, heading_deg) of the point `lateral_m` to the left of arc length s."""
        e, n, h = self.at(s)
        hr = math.radians(float(h[0]))
        return float(e[0]) - lateral_m * math.cos(hr), float(n[0]) + lateral_m * math.sin(hr), float(h[0])

    def offset(self, d: float) -> OffsetPath:
        """The parallel curve `d` metres to the left, parametrised by THIS path's arc length."""
        return OffsetPath(self, d)

    def _s_grid(self, s0, s1, step):
        return np.linspace(s0, s1, max(2, int(math.ceil(abs(s1 - s0) / step)) + 1))

    def sample(self, step: float) -> np.ndarray:
        """(N, 3): e, n, s every `step` metres of arc length (both ends included)."""
        return self.sample_range(0.0, self.length, step)

    def sample_range(self, s0: float, s1: float, step: float) -> np.ndarray:
        s = self._s_grid(s0, s1, step)
        e, n, _ = self.at(s)
        return np.stack([e, n, s], axis=1)

    def nearest_s(self, e: float, n: float, step: float = 0.05) -> float:
        p = self.sample(step)
        return float(p[np.argmin((p[:, 0] - e) ** 2 + (p[:, 1] - n) ** 2), 2])


class OffsetPath:
    """The curve `d` metres to the left of a `Path2D`, parametrised by the base path's arc length s (so its
    own arc length differs by the factor 1 - k d in bends). Used to draw roads, lines and kerbs."""

    def __init__(self, base: Path2D, d: float):
        self.base = base
        self.d = float(d)
        self.closed = base.closed
        self.length = base.length

    def at(self, s):
        e, n, h = self.base.at(s)
        hr = np.radians(h)
        return e - self.d * np.cos(hr), n + self.d * np.sin(hr), h

    def point(self, s: float, lateral_m: float = 0.0):
        return self.base.point(s, self.d + lateral_m)

    def offset(self, d: float) -> OffsetPath:
        return OffsetPath(self.base, self.d + d)

    def sample(self, step: float) -> np.ndarray:
        return self.sample_range(0.0, self.length, step)

    def sample_range(self, s0: float, s1: float, step: float) -> np.ndarray:
        s = self.base._s_grid(s0, s1, step)
        e, n, _ = self.at(s)
        return np.stack([e, n, s], axis=1)

    def nearest_s(self, e: float, n: float, step: float = 0.05) -> float:
        p = self.sample(step)
        return float(p[np.argmin((p[:, 0] - e) ** 2 + (p[:, 1] - n) ** 2), 2])


class SpeedProfile:
    """Speed along the path as phases of constant acceleration, starting at `v0_mps` at time 0.

    Phases: ("hold", seconds) keep the speed; ("ramp", seconds, v_end) change it linearly over a time;
    ("ramp_d", metres, v_end) change it linearly over a distance; ("to_s", s_m, v_end) change it linearly so
    that v_end is reached at arc length s_m; ("hold_to", s_m) keep the speed until arc length s_m.
    """

    def __init__(self, v0_mps: float, phases):
        t, s, v = 0.0, 0.0, float(v0_mps)
        rows = []
        for ph in phases:
            kind = ph[0]
            if kind == "hold":
                dur, v1 = float(ph[1]), v
            elif kind == "ramp":
                dur, v1 = float(ph[1]), float(ph[2])
            elif kind in ("ramp_d", "to_s"):
                dist = float(ph[1]) if kind == "ramp_d" else float(ph[1]) - s
                v1 = float(ph[2])
                if dist <= 0 or v + v1 <= 0:
                    raise ValueError(f"phase {ph}: no distance to cover")
                dur = 2 * dist / (v + v1)
            elif kind == "hold_to":
                dist = float(ph[1]) - s
                if dist < 0 or v <= 0:
                    raise ValueError(f"phase {ph}: cannot hold to a point behind or while stopped")
                dur, v1 = dist / v, v
            else:
                raise ValueError(f"unknown phase {ph}")
            a = (v1 - v) / dur if dur > 0 else 0.0
            rows.append((t, s, v, a))
            s += v * dur + 0.5 * a * dur * dur
            t += dur
            v = v1
        rows.append((t, s, v, 0.0))
        self._rows = np.array(rows, float)
        self.duration_s = t
        self.distance_m = s

    def at(self, t_s):
        """(s, v, a) at time(s) t (seconds from the start; held constant after the last phase)."""
        t_s = np.asarray(t_s, float)
        r = self._rows
        i = np.clip(np.searchsorted(r[:, 0], t_s, side="right") - 1, 0, len(r) - 1)
        tau = t_s - r[i, 0]
        a = r[i, 3]
        before = t_s < 0
        tau = np.where(before, 0.0, tau)
        return r[i, 1] + r[i, 2] * tau + 0.5 * a * tau * tau, r[i, 2] + a * tau, a
