"""Terrain: the height of the simulated ground as a function of road coordinates, and the car's attitude on it.

Road coordinates are those of a reference path (the car's drive path, a `Path2D`): `s_m` its arc length,
`d_m` metres to the LEFT of it. Heights `z_m` are local (metres up from the world's base plane, ellipsoidal
height `scene.GROUND_H_M`). The ground is

- the road surface: the centre line's height `GradeProfile.z_m(s)` (a piecewise-linear grade, so crests and sags
  are parabolic vertical curves), tilted across by the crossfall (`Terrain.crossfall(s)`, rise per metre to the
  left: +2 % on straights, falling to the right; banked 3 % towards the inside of curves, following the
  curvature so it turns smoothly through the clothoids), as a plane across the paved road and its shoulders;
- beside it, level with the shoulder's outer edge, except where a `RoadsideZone` digs a ditch (foreslope 2.4 m,
  bottom 1 m wide at u = 2.4-3.4 m beyond the shoulder, backslope 2 m) or raises an embankment (rising over
  1.5 m from u = 0.3 m, top 3 m wide at u = 1.8-4.8 m, falling over 3 m); zones taper in over `taper_m` at
  their ends. `u` = metres beyond the shoulder's outer edge.

Everything is vectorised numpy, smooth (C1) and deterministic; `Terrain.flattened()` is the same road plan with
every height zero (the `--flat` twin).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree

from geoloc.simulate.paths import Path2D

DITCH_BOTTOM_U_M = 2.9  # the middle of a ditch's bottom, metres beyond the shoulder's outer edge
BANK_TOP_U_M = 3.0  # a point on an embankment's top


def smoothstep(x):
    """0 below 0, 1 above 1, 3x^2 - 2x^3 between (C1)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def ditch_shape(u_m):
    """Ditch cross-section, 0 at the shoulder edge, -1 on the bottom (u = 2.4..3.4 m), back to 0 at u = 5.4 m."""
    return -(smoothstep(u_m / 2.4) - smoothstep((u_m - 3.4) / 2.0))


def bank_shape(u_m):
    """Embankment cross-section: 0 up to u = 0.3 m, 1 on its top (u = 1.8..4.8 m), back to 0 at u = 7.8 m."""
    return smoothstep((u_m - 0.3) / 1.5) - smoothstep((u_m - 4.8) / 3.0)


@dataclass(frozen=True)
class GradeProfile:
    """The road centre line's height from a grade (rise per metre) that is piecewise linear in s between knots
    (held constant beyond them); z(s_knots[0]) = 0."""

    s_knots_m: tuple
    grades: tuple

    @cached_property
    def _z_knots(self) -> np.ndarray:
        s, g = np.asarray(self.s_knots_m, float), np.asarray(self.grades, float)
        return np.concatenate([[0.0], np.cumsum(0.5 * (g[1:] + g[:-1]) * np.diff(s))])

    def grade(self, s_m):
        return np.interp(s_m, self.s_knots_m, self.grades)

    def z_m(self, s_m):
        s_m = np.asarray(s_m, float)
        s, g, z = np.asarray(self.s_knots_m, float), np.asarray(self.grades, float), self._z_knots
        i = np.clip(np.searchsorted(s, s_m, side="right") - 1, 0, len(s) - 1)
        ds = s_m - s[i]
        j = np.minimum(i + 1, len(s) - 1)
        span = np.where(j > i, s[j] - s[i], 1.0)
        curv = np.where((j > i) & (s_m >= s[0]), (g[j] - g[i]) / span, 0.0)
        return z[i] + g[i] * ds + 0.5 * curv * ds * ds


@dataclass(frozen=True)
class RoadsideZone:
    """A ditch (`kind="ditch"`, `amount_m` deep) or an embankment (`"bank"`, `amount_m` high) from s0 to s1 on
    one side (`side` +1 left, -1 right of the road), tapering in over `taper_m` at both ends."""

    s0_m: float
    s1_m: float
    side: int
    kind: str
    amount_m: float
    taper_m: float = 8.0

    def dz_m(self, s_m, u_m):
        w = smoothstep((s_m - self.s0_m) / self.taper_m) * smoothstep((self.s1_m - s_m) / self.taper_m)
        shape = ditch_shape(u_m) if self.kind == "ditch" else bank_shape(u_m)
        return self.amount_m * w * shape


@dataclass(frozen=True)
class Terrain:
    """Ground height z(s, d) around a road (see the module doc); `ref` is the car's path."""

    ref: Path2D
    centre_d_m: float  # the road centre line's d (metres left of ref)
    half_width_m: float  # paved half width
    shoulder_m: float
    profile: GradeProfile
    zones: tuple = field(default_factory=tuple)
    crossfall_straight: float = 0.02  # rise per metre to the left on straights (the road falls to the right)
    crossfall_curve: float = 0.03  # banking at full curvature, falling towards the inside
    k_full: float = 1.0 / 200.0  # curvature (1/m) from which the full banking applies

    @property
    def is_flat(self) -> bool:
        return (not any(self.profile.grades) and self.crossfall_straight == 0 and self.crossfall_curve == 0
                and not any(z.amount_m for z in self.zones))

    def flattened(self) -> Terrain:
        """The same road and zones with every height zero."""
        return replace(self, profile=GradeProfile(self.profile.s_knots_m, tuple(0.0 for _ in self.profile.grades)),
                       zones=tuple(replace(z, amount_m=0.0) for z in self.zones), crossfall_straight=0.0,
                       crossfall_curve=0.0)

    def crossfall(self, s_m):
        """Rise per metre to the left across the road at s (banking follows the curvature, positive = left)."""
        k = self.ref.curvature(s_m)
        f = np.clip(k / self.k_full, -1.0, 1.0)
        xs, xc = self.crossfall_straight, self.crossfall_curve
        return np.where(f > 0, xs + (-xc - xs) * f, xs + (xc - xs) * (-f))

    def _edge_m(self) -> float:
        return self.half_width_m + self.shoulder_m

    def road_z_m(self, s_m, d_m):
        """Height of the paved road surface at its nearest point to (s, d) (d clamped to the pavement)."""
        dd = np.clip(np.asarray(d_m, float) - self.centre_d_m, -self.half_width_m, self.half_width_m)
        return self.profile.z_m(s_m) + self.crossfall(s_m) * dd + 0.0

    def z_m(self, s_m, d_m):
        """Ground height at road coordinates (s, d), vectorised."""
        s_m = np.asarray(s_m, float)
        dd = np.asarray(d_m, float) - self.centre_d_m
        edge = self._edge_m()
        z = self.profile.z_m(s_m) + self.crossfall(s_m) * np.clip(dd, -edge, edge)
        u = np.abs(dd) - edge
        z, s_b, dd_b, u_b = np.broadcast_arrays(z, s_m, dd, u)
        z = z.copy()
        for zone in self.zones:  # each only where it is (a ditch or bank ends 8 m beyond the shoulder)
            on_side = (dd_b > 0) if zone.side > 0 else (dd_b < 0)
            at = on_side & (s_b > zone.s0_m) & (s_b < zone.s1_m) & (u_b < 8.0)
            z[at] += zone.dz_m(s_b[at], u_b[at])
        return z + 0.0

    def height_above_road_m(self, s_m, d_m):
        return self.z_m(s_m, d_m) - self.road_z_m(s_m, d_m)

    def attitude(self, s_m):
        """(z_m, pitch_deg, roll_deg) of a vehicle whose rig origin is on the ref path at s, its x axis along
        the path: the road plane under it. Conventions: level = Ry(pitch) Rx(roll) rig, positive pitch is nose
        DOWN (so climbing a grade g gives pitch = -atan(g)), positive roll lifts the left side."""
        s_m = np.asarray(s_m, float)
        h = 0.01
        g = (self.z_m(s_m + h, 0.0) - self.z_m(s_m - h, 0.0)) / (2 * h)
        c = self.crossfall(s_m)
        pitch = -np.degrees(np.arctan(g))
        roll = np.degrees(np.arctan(c / np.sqrt(1.0 + g * g)))
        return self.z_m(s_m, 0.0), pitch + 0.0, roll + 0.0

    @cached_property
    def _tree(self):
        s = np.linspace(0.0, self.ref.length, max(2, int(math.ceil(self.ref.length / 0.1)) + 1))
        e, n, hd = self.ref.at(s)
        hr = np.radians(hd)
        return cKDTree(np.stack([e, n], axis=1)), s, e, n, np.sin(hr), np.cos(hr)

    @cached_property
    def _coarse_tree(self):
        _, _, pe, pn, _, _ = self._tree
        return cKDTree(np.stack([pe[::50], pn[::50]], axis=1))

    def road_coords(self, e_m, n_m, exact: bool = True):
        """(s, d) of local ENU points: the nearest point of the ref path and the signed distance to the left of
        it. The nearest of samples 0.1 m apart, projected onto its tangent (good to ~0.1 mm), then (`exact`)
        twice onto the path's own tangent at that s."""
        e_m, n_m = np.asarray(e_m, float), np.asarray(n_m, float)
        tree, s_grid, pe, pn, sh, ch = self._tree
        de, dn = e_m.ravel(), n_m.ravel()
        pts = np.stack([de, dn], axis=1)
        step = 50  # first the nearest of every 50th sample (5 m; quick for far points), then the fine samples
        dist, i = self._coarse_tree.query(pts)
        i = i * step
        near = dist < 40.0
        if near.any():
            i[near] = tree.query(pts[near])[1]
        s = np.clip(s_grid[i] + (de - pe[i]) * sh[i] + (dn - pn[i]) * ch[i], 0.0, self.ref.length)
        d = -(de - pe[i]) * ch[i] + (dn - pn[i]) * sh[i]
        for _ in range(2 if exact else 0):
            qe, qn, hd = self.ref.at(s)
            hr = np.radians(hd)
            s = np.clip(s + (de - qe) * np.sin(hr) + (dn - qn) * np.cos(hr), 0.0, self.ref.length)
            qe, qn, hd = self.ref.at(s)
            hr = np.radians(hd)
            d = -(de - qe) * np.cos(hr) + (dn - qn) * np.sin(hr)
        return s.reshape(e_m.shape), d.reshape(e_m.shape)

    def z_at_en(self, e_m, n_m, exact: bool = True):
        """Ground height at local ENU points."""
        return self.z_m(*self.road_coords(e_m, n_m, exact))

    def describe(self) -> dict:
        """recording.json's summary of the terrain."""
        return {
            "flat": self.is_flat, "grade_knots": [[float(s), float(g)] for s, g in
                                                  zip(self.profile.s_knots_m, self.profile.grades, strict=True)],
            "crossfall_straight": self.crossfall_straight, "crossfall_curve": self.crossfall_curve,
            "half_width_m": self.half_width_m, "shoulder_m": self.shoulder_m,
            "zones": [{"s0_m": z.s0_m, "s1_m": z.s1_m, "side": "left" if z.side > 0 else "right", "kind": z.kind,
                       "amount_m": z.amount_m} for z in self.zones],
            "note": "s = arc length along the car's path, heights relative to the road; see docs/simulator.md",
        }
