"""Camera models: pixel <-> ray for the DriveWorks f-theta, OCamCalib (Scaramuzza) and pinhole models.

Conventions (the same for every model)
--------------------------------------
- Pixels (DriveWorks): `uv_px[..., 0] = u` (column, right), `uv_px[..., 1] = v` (row, down). Pixel CENTRES
  are at integer coordinates, so the image rectangle is [-0.5, width - 0.5] x [-0.5, height - 0.5] (edges
  included).
- Camera frame: x right, y down, z forward (along the optical axis). Rays are unit vectors `ray_cam (N, 3)`.
- Angles inside the models are radians; names carry units (`_px`, `_rad`, `_deg`).

Every model has attributes `width`, `height` (px) and the same two functions
    unproject(uv_px (N, 2)) -> (ray_cam (N, 3) unit vectors, status (N,) uint8)
    project(ray_cam (N, 3)) -> (uv_px (N, 2), status (N,) uint8)
(any leading shape works: (..., 2) -> (..., 3)), the wrappers `pixel_to_ray`, `ray_to_pixel` (just the
array), `hfov_deg`, `vfov_deg`, `max_angle_deg` and `describe()`; `unproject_components(uv (N, 2)) -> (x, y, z,
status)` is `unproject` as contiguous component arrays (what geoloc.locate computes with) and
`unproject_jacobian(uv)` the ray's derivatives for error propagation. Status codes come from `geoloc.status`:
    unproject  pixel outside the image rectangle (or NaN)    -> NaN ray, OUTSIDE_IMAGE
               pixel where the model is not valid             -> NaN ray, OUTSIDE_FIELD
    project    ray beyond the model's validated field         -> NaN pixel, OUTSIDE_FIELD; BEHIND_CAMERA if
                                                                 the ray also points at/behind the lens plane
                                                                 (z <= 0); zero or NaN rays -> OUTSIDE_FIELD
               ray inside the field landing outside the image -> its finite pixel, OUTSIDE_IMAGE
A model's valid field is what the image covers: radii up to the image corner farthest from the principal
point, angles up to the angle of that corner (`max_angle_deg`). A model whose mapping is not strictly
increasing over that range is refused at construction with `InputError` naming the parameter, so no silently
wrong number ever leaves this module.

Models and their parameters
---------------------------
FThetaCamera (DriveWorks `Model: "ftheta"`)
    width, height         image size (px)
    cx_px, cy_px          principal point (`cx`, `cy`)
    poly                  polynomial coefficients p0, p1, ... (ascending powers), p0 = 0
    poly_kind             "backward": pixel distance (px) -> angle (rad) (legacy `bw-poly`, or `polynomial`
                                      with `polynomial-type: pixeldistance-to-angle`)
                          "forward":  angle (rad) -> pixel distance (px)
                                      (`polynomial` with `polynomial-type: angle-to-pixeldistance`)
    c, d, e               A = [[c, d], [e, 1]] (`linear-c`, `linear-d`, `linear-e`; defaults 1, 0, 0)
    pixel <-> ray         [dx, dy] = A^-1 [u - cx, v - cy], r = |(dx, dy)|, theta = angle from the axis,
                          ray = (sin(theta) dx / r, sin(theta) dy / r, cos(theta)). The polynomial's missing
                          direction is inverted by a vectorised bracketed Newton iteration (~1e-13 px).
OcamCamera (OCamCalib calib_results.txt via `load_ocam_calib`, or DriveWorks `Model: "ocam"`)
    width, height         image size (px)
    xc_row_px, yc_col_px  centre as ROW, COLUMN (OCamCalib order; 0-based, same pixel-centre convention)
    pol                   a0, a1, ... of the cam2world ("ss") polynomial, a0 < 0
    c, d, e               OCam affine [[c, d], [e, 1]] acting on (row, column) offsets
    invpol                optional world2cam polynomial (angle -> rho): the start of the exact inversion
    The OCam frame is x down / y right / z backward; a ray (x, y, z) there is (y, x, -z) in the camera frame.
PinholeCamera (DriveWorks `Model: "pinhole"`)
    width, height, cx_px, cy_px, fx_px, fy_px, k1, k2, k3 (radial)
    xn = x/z, yn = y/z, r2 = xn^2 + yn^2, (xd, yd) = (xn, yn)(1 + k1 r2 + k2 r2^2 + k3 r2^3),
    u = fx xd + cx, v = fy yd + cy. Unprojection inverts the radial factor iteratively (Newton on the radius);
    without distortion (k1 = k2 = k3 = 0) it is the closed form normalise(xn, yn, 1), with an exact Jacobian.

How to add a model
------------------
1. Write a class deriving from `CameraModel` in this file, next to the others: set `model_name`, store the
   parameters (names with units), validate them in `__init__` (raise `InputError` via
   `ErrorContext.error(key, ...)`), and implement `unproject`, `project`, `principal_point_px` and
   `max_angle_deg` following the status rules above (`hfov_deg`, `vfov_deg`, `describe` and the wrappers
   come from the base class). List its parameters above.
2. Register it: write `_<name>_from_properties(properties, ctx)` and add it to `_PROPERTY_BUILDERS`, so
   `camera_from_properties` (and so `geoloc.rig`) builds it from a rig sensor's string properties.
3. Add an instance to `ROUND_TRIP_CAMERAS` in tests/test_cameras.py: the dense-grid pixel -> ray -> pixel
   round trip (< 1e-6 px), the ray round trip and the outside-image checks then run on it. Add a test against
   an independent implementation (e.g. OpenCV) if one exists.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from types import MappingProxyType

import numpy as np
from numpy.polynomial import polynomial as npoly

from geoloc.errors import InputError
from geoloc.status import BEHIND_CAMERA, OK, OUTSIDE_FIELD, OUTSIDE_IMAGE

__all__ = [
    "CameraModel",
    "ErrorContext",
    "FThetaCamera",
    "OcamCamera",
    "PinholeCamera",
    "camera_from_properties",
    "load_ocam_calib",
]

MAX_IMAGE_SIDE_PX = 16384  # image width and height accepted at rig load (per-pixel tables stay bounded)
_NEWTON_MAX_ITER = 40  # bracketed Newton: ~5-8 iterations in practice; bisection fallback keeps it safe
_NEWTON_RTOL = 1e-12
_EDGE_TOL_PX = 1e-9  # rounding slack for rays through the image edge in project()


# ----------------------------------------------------------------------------------------------------------
# Errors: where a parameter came from
# ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ErrorContext:
    """Names the origin of model parameters in `InputError`s.

    `error("cx", "...")` -> InputError("...", source, "<where>: <prefix>cx"). `names` maps a model's canonical
    parameter name to the key it had in the file (e.g. {"poly": "bw-poly"}).
    """

    source: str | None = None
    where: str | None = None
    prefix: str = ""
    names: Mapping[str, str] = field(default_factory=dict)

    def key(self, name: str) -> str:
        return self.prefix + self.names.get(name, name)

    def error(self, name: str, problem: str) -> InputError:
        key = self.key(name)
        return InputError(problem, self.source, f"{self.where}: {key}" if self.where else key)


_NO_CONTEXT = ErrorContext()


# ----------------------------------------------------------------------------------------------------------
# Shared numerics
# ----------------------------------------------------------------------------------------------------------


def _first_nonpositive(coeffs: np.ndarray, hi: float) -> float | None:
    """Smallest x in [0, hi] where the polynomial sum coeffs[i] x^i is <= 0; None if it is > 0 throughout.

    Uses the real roots of the polynomial rescaled to [0, 1] (exact) plus a dense sample (catches numerically
    awkward roots).
    """
    coeffs = np.asarray(coeffs, dtype=float)
    if npoly.polyval(0.0, coeffs) <= 0:
        return 0.0
    scaled = coeffs * hi ** np.arange(len(coeffs))  # p(hi s), s in [0, 1]
    candidates = []
    if len(scaled) > 1 and np.any(scaled[1:] != 0):
        trimmed = np.trim_zeros(scaled, "b")
        for root in npoly.polyroots(trimmed):
            if abs(root.imag) <= 1e-7 * max(1.0, abs(root)) and 0.0 <= root.real <= 1.0:
                candidates.append(root.real * hi)
    s = np.linspace(0.0, 1.0, 4097)
    bad = np.nonzero(npoly.polyval(s, scaled) <= 0)[0]
    if bad.size:
        candidates.append(s[bad[0]] * hi)
    return min(candidates) if candidates else None


def _solve_increasing(
    f: Callable[[np.ndarray], np.ndarray],
    df: Callable[[np.ndarray], np.ndarray],
    target: np.ndarray,
    x0: np.ndarray,
    hi: float,
    atol: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Solve f(x) = target for x in [0, hi], f strictly increasing there, vectorised.

    Newton from x0, kept inside a bracket [lo, up] that shrinks every step (a step leaving it is replaced by
    bisection), stopped when every step is below 1e-12 relative. Returns (x, ok); ok is False where the final
    residual exceeds `atol` (never expected inside the validated range).
    """
    x = np.clip(x0, 0.0, hi)
    lo = np.zeros_like(x)
    up = np.full_like(x, hi)
    for _ in range(_NEWTON_MAX_ITER):
        fx = f(x) - target
        below = fx < 0
        lo = np.where(below, x, lo)
        up = np.where(below | (fx == 0), up, x)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_new = x - fx / df(x)
        x_new = np.where(fx == 0, x, x_new)
        leave = ~((x_new >= lo) & (x_new <= up))  # also catches NaN
        x_new = np.where(leave, 0.5 * (lo + up), x_new)
        step = np.abs(x_new - x)
        x = x_new
        if np.all(step <= _NEWTON_RTOL * np.maximum(np.abs(x), 1e-300)):
            break
    ok = np.abs(f(x) - target) <= atol
    return x, ok


def _flatten(a: np.ndarray, n: int, what: str) -> tuple[np.ndarray, tuple[int, ...]]:
    a = np.asarray(a, dtype=float)
    if a.ndim == 0 or a.shape[-1] != n:
        raise ValueError(f"{what} must have shape (..., {n}), got {a.shape}")
    return a.reshape(-1, n), a.shape[:-1]


FAR_PX = 1e9  # a pixel farther out than this is as far outside every image (at most 16384 px a side) as this one


def _columns(uv_px) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) pixels as two contiguous (N,) arrays u, v: arithmetic on the strided columns of an (N, 2) array
    runs in numpy's slow loops, so one transposing copy pays for itself at the second operation. Pixels beyond
    +-`FAR_PX` are brought to it (NaN stays NaN): squared on the way in (a click at u = 1e308) they overflowed."""
    uv = np.ascontiguousarray(np.asarray(uv_px, dtype=np.float64).reshape(-1, 2).T)
    if not np.fmax.reduce(np.abs(uv), axis=None, initial=0.0) <= FAR_PX:
        uv = np.clip(uv, -FAR_PX, FAR_PX)
    return uv


def _image_corners_px(width: int, height: int) -> np.ndarray:
    return np.array(
        [[-0.5, -0.5], [width - 0.5, -0.5], [-0.5, height - 0.5], [width - 0.5, height - 0.5]], dtype=float
    )


def _positive_int(value: float, name: str, ctx: ErrorContext) -> int:
    if not (np.isfinite(value) and value == int(value) and value > 0):
        raise ctx.error(name, f"{value!r} is not a positive whole number of pixels")
    if value > MAX_IMAGE_SIDE_PX:
        raise ctx.error(name, f"{int(value)} px is larger than the {MAX_IMAGE_SIDE_PX} px a side geoloc accepts")
    return int(value)


def _unprojected(ray: np.ndarray, inside: np.ndarray, valid: np.ndarray, lead: tuple[int, ...]):
    """The common end of every `unproject`: status OUTSIDE_IMAGE / OUTSIDE_FIELD / OK, NaN rays where not OK,
    and the caller's leading shape restored."""
    status = np.where(inside, np.where(valid, OK, OUTSIDE_FIELD), OUTSIDE_IMAGE).astype(np.uint8)
    ray[status != OK] = np.nan
    return ray.reshape(*lead, 3), status.reshape(lead)


def _status_components(x, y, z, inside: np.ndarray, valid: np.ndarray):
    """`_unprojected` for component arrays (N,): the status, and NaN components where it is not OK."""
    status = np.where(inside, np.where(valid, OK, OUTSIDE_FIELD), OUTSIDE_IMAGE).astype(np.uint8)
    bad = np.flatnonzero(status != OK)
    if bad.size:
        x[bad] = y[bad] = z[bad] = np.nan
    return x, y, z, status


def _ray_angle_rad(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(angle from +z, |(x, y)|, usable) for rays (N, 3); usable = finite and non-zero."""
    rho = np.hypot(xyz[:, 0], xyz[:, 1])
    usable = np.all(np.isfinite(xyz), axis=1) & ((rho > 0) | (xyz[:, 2] != 0))
    return np.arctan2(rho, xyz[:, 2]), rho, usable


def _field_status(
    angle_rad: np.ndarray, z: np.ndarray, usable: np.ndarray, max_angle_rad: float
) -> np.ndarray:
    status = np.full(angle_rad.shape, OK, dtype=np.uint8)
    beyond = ~(angle_rad <= max_angle_rad * (1 + 1e-12))
    status[beyond] = np.where(z[beyond] <= 0, BEHIND_CAMERA, OUTSIDE_FIELD)
    status[~usable] = OUTSIDE_FIELD
    return status


# ----------------------------------------------------------------------------------------------------------
# Base class
# ----------------------------------------------------------------------------------------------------------


class CameraModel:
    """What every camera model provides; see the module docstring for the conventions and status rules."""

    model_name: str = "?"
    width: int
    height: int

    def unproject(self, uv_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def project(self, ray_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    @property
    def principal_point_px(self) -> tuple[float, float]:
        raise NotImplementedError

    @property
    def max_angle_deg(self) -> float:
        """Largest validated angle between a ray and the optical axis (that of the farthest image corner)."""
        raise NotImplementedError

    # -- shared ----------------------------------------------------------------------------------------------

    def unproject_components(self, uv_px: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`unproject` for (N, 2) pixels as three contiguous (N,) ray components and the status: (x, y, z,
        status). The layout the locate pipeline computes with (component arrays beat (N, 3) rows there); models
        that can build the components directly override it and skip the stacking."""
        ray, status = self.unproject(np.asarray(uv_px, dtype=np.float64).reshape(-1, 2))
        x, y, z = np.ascontiguousarray(ray.T)
        return x, y, z, status

    def pixel_to_ray(self, uv_px: np.ndarray) -> np.ndarray:
        """`unproject` without the status: the unit rays (NaN where a pixel has none).

        >>> cam = PinholeCamera(1920, 1080, 959.5, 539.5, 1000.0, 1000.0)
        >>> print(cam.pixel_to_ray(np.array([[959.5, 539.5], [2500.0, 0.0]])))  # the axis; outside the image
        [[ 0.  0.  1.]
         [nan nan nan]]
        """
        return self.unproject(uv_px)[0]

    def ray_to_pixel(self, ray_cam: np.ndarray) -> np.ndarray:
        """`project` without the status: the pixels (NaN for a ray beyond the model's field).

        >>> cam = PinholeCamera(1920, 1080, 959.5, 539.5, 1000.0, 1000.0)
        >>> print(cam.ray_to_pixel(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])))  # the axis; behind the lens
        [[959.5 539.5]
         [  nan   nan]]
        """
        return self.project(ray_cam)[0]

    def in_image(self, uv_px: np.ndarray, tol_px: float = 0.0) -> np.ndarray:
        """True where a pixel lies inside the image rectangle [-0.5, W-0.5] x [-0.5, H-0.5] (edges included).

        `project` uses tol_px = 1e-9 so that a ray through an edge pixel is not flagged by rounding.

        >>> cam = PinholeCamera(1920, 1080, 959.5, 539.5, 1000.0, 1000.0)
        >>> cam.in_image(np.array([[-0.5, 0.0], [1919.5, 1079.5], [1919.6, 0.0], [np.nan, 0.0]])).tolist()
        [True, True, False, False]
        """
        uv = np.asarray(uv_px, dtype=float)
        return self._inside(uv[..., 0], uv[..., 1], tol_px)

    def _inside(self, u, v, tol_px: float = 0.0):
        """`in_image` on the column arrays u, v."""
        lo = -0.5 - tol_px
        inside = u >= lo
        inside &= u <= self.width - lo - 1
        inside &= v >= lo
        inside &= v <= self.height - lo - 1
        return inside

    #: pixel spacing of the cached Jacobian grid used by `unproject_jacobian`
    JACOBIAN_GRID_PX = 8

    @cached_property
    def _jacobian_grid(self) -> tuple[np.ndarray, int]:
        """d(ray_cam)/du and d(ray_cam)/dv by central differences at the centres of an 8 px grid, as one
        (cells, 6) table (NaN where invalid), and the number of grid columns."""
        step = self.JACOBIAN_GRID_PX
        us = -0.5 + step / 2 + step * np.arange(int(np.ceil(self.width / step)))
        vs = -0.5 + step / 2 + step * np.arange(int(np.ceil(self.height / step)))
        uu, vv = np.meshgrid(np.minimum(us, self.width - 0.75), np.minimum(vs, self.height - 0.75))
        uv = np.stack([uu.ravel(), vv.ravel()], axis=1)
        h = 0.25
        du = (self.unproject(uv + [h, 0])[0] - self.unproject(uv - [h, 0])[0]) / (2 * h)
        dv = (self.unproject(uv + [0, h])[0] - self.unproject(uv - [0, h])[0]) / (2 * h)
        table = np.ascontiguousarray(np.concatenate([du, dv], axis=1), dtype=np.float32)  # 7 digits: plenty for
        table.setflags(write=False)  # error propagation, and half the memory traffic of the gather
        return table, len(us)

    def unproject_jacobian(self, uv_px: np.ndarray) -> np.ndarray:
        """(N,6): d ray_cam / du (columns 0-2) and d ray_cam / dv (3-5), for error propagation.

        Looked up in a table computed once per model (every 8 px, central differences of `unproject`): within 0.6 %
        of the exact derivative on the NAPLab cameras (median 0.25 % on the 120 deg C3), at the cost of one gather
        from a cache-sized table instead of two more unprojections per click.
        """
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        table, n_cols = self._jacobian_grid
        n_rows = len(table) // n_cols
        inv = 1.0 / self.JACOBIAN_GRID_PX
        j = np.fmin(np.fmax((uv[:, 0] + 0.5) * inv, 0.0), n_cols - 1).astype(np.intp)  # fmax: NaN -> 0
        i = np.fmin(np.fmax((uv[:, 1] + 0.5) * inv, 0.0), n_rows - 1).astype(np.intp)
        return table[i * n_cols + j]

    def _edge_angle_deg(self, uv_a: tuple[float, float], uv_b: tuple[float, float]) -> float:
        """Angle between the rays of two edge pixels on opposite sides of the principal point.

        Both rays lie in one plane with the optical axis (every model maps a line through the principal point
        to a plane through the axis), so the angle between them is the sum of their angles from the axis;
        unlike arccos(a . b) that stays right for fisheyes seeing more than 180 deg.
        """
        rays, status = self.unproject(np.array([uv_a, uv_b], dtype=float))
        if np.any(status != OK):
            return float("nan")
        return float(np.degrees(np.sum(np.arctan2(np.hypot(rays[:, 0], rays[:, 1]), rays[:, 2]))))

    @cached_property
    def hfov_deg(self) -> float:
        """Angle between the rays of the left/right image edges (u = -0.5, W-0.5) on the principal row."""
        u0, v0 = self.principal_point_px
        if not (-0.5 <= u0 <= self.width - 0.5 and -0.5 <= v0 <= self.height - 0.5):
            return float("nan")
        return self._edge_angle_deg((-0.5, v0), (self.width - 0.5, v0))

    @cached_property
    def vfov_deg(self) -> float:
        """Angle between the rays of the top/bottom image edges (v = -0.5, H-0.5) on the principal column."""
        u0, v0 = self.principal_point_px
        if not (-0.5 <= u0 <= self.width - 0.5 and -0.5 <= v0 <= self.height - 0.5):
            return float("nan")
        return self._edge_angle_deg((u0, -0.5), (u0, self.height - 0.5))

    def describe(self) -> dict:
        """Summary for `geoloc rig`: model name, size, principal point, fields of view."""
        cx, cy = self.principal_point_px
        return {
            "model": self.model_name,
            "width": self.width,
            "height": self.height,
            "principal_point_px": [round(float(cx), 3), round(float(cy), 3)],
            "hfov_deg": round(self.hfov_deg, 3),
            "vfov_deg": round(self.vfov_deg, 3),
            "max_angle_deg": round(self.max_angle_deg, 3),
        }

    def __repr__(self) -> str:
        cx, cy = self.principal_point_px
        return (
            f"{type(self).__name__}({self.width}x{self.height}, principal point ({cx:.2f}, {cy:.2f}) px, "
            f"hfov {self.hfov_deg:.1f} deg)"
        )


# ----------------------------------------------------------------------------------------------------------
# f-theta
# ----------------------------------------------------------------------------------------------------------


class FThetaCamera(CameraModel):
    """DriveWorks f-theta: a radial polynomial between pixel distance and ray angle, plus the linear map A.

    `poly_kind="backward"` (pixel distance px -> angle rad; `bw-poly` / `pixeldistance-to-angle`) or
    `"forward"` (angle rad -> pixel distance px; `angle-to-pixeldistance`). At construction the polynomial's
    derivative must be strictly positive from 0 out to the largest image radius (the image corner farthest
    from the principal point, measured in A^-1 space), else `InputError` naming the polynomial key and
    where it fails.

    Pixel -> ray -> pixel and ray -> pixel -> ray are round trips (the tests hold them to < 1e-6 px on a dense
    grid of every model):

    >>> cam = FThetaCamera(3848, 2168, 1927.0, 1081.5, [0.0, 5.35e-4, 0.0, 2.0e-11], "backward")
    >>> print(cam.ray_to_pixel(cam.pixel_to_ray(np.array([[100.25, 2000.75]]))))
    [[ 100.25 2000.75]]
    >>> ray = np.array([[0.2, 0.1, 1.0]]) / np.linalg.norm([0.2, 0.1, 1.0])
    >>> uv, status = cam.project(ray)
    >>> ray_back, status_back = cam.unproject(uv)
    >>> bool(np.allclose(ray_back, ray, atol=1e-12)), status.tolist(), status_back.tolist()
    (True, [0], [0])
    """

    model_name = "ftheta"

    def __init__(
        self,
        width: int,
        height: int,
        cx_px: float,
        cy_px: float,
        poly,
        poly_kind: str = "backward",
        c: float = 1.0,
        d: float = 0.0,
        e: float = 0.0,
        *,
        ctx: ErrorContext = _NO_CONTEXT,
    ):
        self.width = _positive_int(width, "width", ctx)
        self.height = _positive_int(height, "height", ctx)
        self.cx_px, self.cy_px = float(cx_px), float(cy_px)
        self.poly = np.array(poly, dtype=float)
        self.poly_kind = poly_kind
        self.c, self.d, self.e = float(c), float(d), float(e)
        self.poly.setflags(write=False)
        if poly_kind not in ("backward", "forward"):
            raise ValueError(f"poly_kind must be 'backward' or 'forward', got {poly_kind!r}")
        if self.poly.ndim != 1 or len(self.poly) < 2 or not np.all(np.isfinite(self.poly)):
            raise ctx.error("poly", f"needs at least 2 finite coefficients, got {list(self.poly)}")
        det = self.c - self.d * self.e
        if not (np.isfinite(det) and abs(det) > 1e-9):
            raise ctx.error("linear-c", f"A = [[c, d], [e, 1]] is singular (c - d e = {det})")
        self.A = np.array([[self.c, self.d], [self.e, 1.0]])
        self.A_inv = np.array([[1.0, -self.d], [-self.e, self.c]]) / det
        self.A.setflags(write=False)
        self.A_inv.setflags(write=False)
        self._a_is_identity = bool(np.array_equal(self.A_inv, np.eye(2)))

        corners = (_image_corners_px(self.width, self.height) - [self.cx_px, self.cy_px]) @ self.A_inv.T
        self.r_max_px = float(np.max(np.hypot(corners[:, 0], corners[:, 1])))
        self._dpoly = npoly.polyder(self.poly)
        p0_tol = 1e-9 if poly_kind == "backward" else 1e-6
        if abs(self.poly[0]) > p0_tol:
            raise ctx.error(
                "poly",
                f"constant term must be 0 (the optical axis maps to the principal point), "
                f"got {self.poly[0]!r}",
            )
        if poly_kind == "backward":
            bad = _first_nonpositive(self._dpoly, self.r_max_px)
            if bad is not None:
                raise ctx.error(
                    "poly",
                    f"pixel-distance -> angle polynomial is not increasing at r = {bad:.1f} px "
                    f"(derivative {npoly.polyval(bad, self._dpoly):.3g} rad/px), inside the image "
                    f"(largest image radius {self.r_max_px:.1f} px)",
                )
            self.theta_max_rad = float(npoly.polyval(self.r_max_px, self.poly))
            if not self.theta_max_rad < math.pi:
                raise ctx.error(
                    "poly",
                    f"angle at the largest image radius is {math.degrees(self.theta_max_rad):.1f}"
                    " deg, beyond 180 deg",
                )
        else:
            bad = _first_nonpositive(self._dpoly, math.pi)
            limit = math.pi if bad is None else bad
            if npoly.polyval(limit, self.poly) < self.r_max_px:
                why = (
                    "never reaches"
                    if bad is None
                    else f"stops increasing at {math.degrees(bad):.2f} deg before"
                )
                raise ctx.error(
                    "poly",
                    f"angle -> pixel-distance polynomial {why} the largest image radius "
                    f"{self.r_max_px:.1f} px (it reaches {npoly.polyval(limit, self.poly):.1f} px)",
                )
            theta, ok = _solve_increasing(
                self._fw,
                self._dfw,
                np.array([self.r_max_px]),
                np.array([self.r_max_px / self.poly[1]]),
                limit,
                atol=1e-9 * self.r_max_px,
            )
            self.theta_max_rad = float(theta[0])
        self._theta_atol = 1e-10

    # polynomial in both directions (angle in rad, distance in px)
    def _fw(self, x):
        return npoly.polyval(x, self.poly)

    def _dfw(self, x):
        return npoly.polyval(x, self._dpoly)

    def _angle_from_radius(self, r_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.poly_kind == "backward":
            return npoly.polyval(r_px, self.poly), np.ones(r_px.shape, bool)
        return _solve_increasing(
            self._fw,
            self._dfw,
            r_px,
            r_px / self.poly[1],
            self.theta_max_rad,
            atol=1e-9 * max(self.r_max_px, 1.0),
        )

    def _radius_from_angle(self, theta_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.poly_kind == "forward":
            return npoly.polyval(theta_rad, self.poly), np.ones(theta_rad.shape, bool)
        return _solve_increasing(
            self._fw, self._dfw, theta_rad, theta_rad / self.poly[1], self.r_max_px, atol=self._theta_atol
        )

    @property
    def principal_point_px(self) -> tuple[float, float]:
        return self.cx_px, self.cy_px

    @property
    def max_angle_deg(self) -> float:
        return math.degrees(self.theta_max_rad)

    def unproject(self, uv_px):
        uv, lead = _flatten(uv_px, 2, "uv_px")
        x, y, z, status = self.unproject_components(uv)
        return np.column_stack([x, y, z]).reshape(*lead, 3), status.reshape(lead)

    def unproject_components(self, uv_px):
        u, v = _columns(uv_px)
        inside = self._inside(u, v)
        dx = u - self.cx_px
        dy = v - self.cy_px
        if not self._a_is_identity:
            a = self.A_inv
            dx, dy = a[0, 0] * dx + a[0, 1] * dy, a[1, 0] * dx + a[1, 1] * dy
        r = np.sqrt(dx * dx + dy * dy)  # not np.hypot: 3x slower, and pixel offsets can neither over- nor underflow
        valid = inside & (r <= self.r_max_px * (1 + 1e-12))
        r_use = np.where(valid, r, 0.0)
        theta, ok = self._angle_from_radius(r_use)
        valid &= ok
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(r_use > 0, np.sin(theta) / r_use, 0.0)
        return _status_components(s * dx, s * dy, np.cos(theta), inside, valid)

    def project(self, ray_cam):
        xyz, lead = _flatten(ray_cam, 3, "ray_cam")
        theta, rho, usable = _ray_angle_rad(xyz)
        status = _field_status(theta, xyz[:, 2], usable, self.theta_max_rad)
        good = status == OK
        r, ok = self._radius_from_angle(np.where(good, np.minimum(theta, self.theta_max_rad), 0.0))
        status[good & ~ok] = OUTSIDE_FIELD
        with np.errstate(divide="ignore", invalid="ignore"):
            k = np.where(rho > 0, r / rho, 0.0)
        uv = (xyz[:, :2] * k[:, None]) @ self.A.T + [self.cx_px, self.cy_px]
        uv[status != OK] = np.nan
        status[(status == OK) & ~self.in_image(uv, _EDGE_TOL_PX)] = OUTSIDE_IMAGE
        return uv.reshape(*lead, 2), status.reshape(lead)

    def describe(self) -> dict:
        out = super().describe()
        out["polynomial"] = {"kind": self.poly_kind, "coefficients": [float(p) for p in self.poly]}
        out["linear_cde"] = [self.c, self.d, self.e]
        return out


# ----------------------------------------------------------------------------------------------------------
# OCamCalib (Scaramuzza)
# ----------------------------------------------------------------------------------------------------------


class OcamCamera(CameraModel):
    """Scaramuzza's OCamCalib omnidirectional model.

    unproject is OCamCalib's cam2world with `pol`. project starts from OCamCalib's world2cam (`invpol`, when
    given; otherwise from a lookup table of the cam2world mapping) and then REFINES it with a few Newton steps
    on cam2world, so project(unproject(p)) returns p to < 1e-6 px (invpol alone is only approximately inverse
    to pol: about 0.005 px on the reference 1920x1208 file). `project(rays, exact=False)` gives the raw invpol
    result.

    The ray angle from the optical axis, phi(rho) = atan2(rho, -pol(rho)), must increase strictly from 0 out
    to the largest image radius; else `InputError` naming `pol`. Fisheye lenses can see beyond 90 deg;
    such rays (z < 0 in the camera frame) are valid as long as they are inside `max_angle_deg`.
    """

    model_name = "ocam"

    def __init__(
        self,
        width: int,
        height: int,
        xc_row_px: float,
        yc_col_px: float,
        pol,
        c: float = 1.0,
        d: float = 0.0,
        e: float = 0.0,
        invpol=None,
        *,
        ctx: ErrorContext = _NO_CONTEXT,
    ):
        self.width = _positive_int(width, "width", ctx)
        self.height = _positive_int(height, "height", ctx)
        self.xc_row_px, self.yc_col_px = float(xc_row_px), float(yc_col_px)
        self.c, self.d, self.e = float(c), float(d), float(e)
        self.pol = np.array(pol, dtype=float)
        self.invpol = None if invpol is None else np.array(invpol, dtype=float)
        if self.pol.ndim != 1 or len(self.pol) < 1 or not np.all(np.isfinite(self.pol)):
            raise ctx.error("pol", f"needs finite coefficients, got {list(self.pol)}")
        if not self.pol[0] < 0:
            raise ctx.error(
                "pol",
                f"a0 must be negative (the centre ray looks along -z of the OCam frame), got {self.pol[0]!r}",
            )
        if self.invpol is not None and (self.invpol.ndim != 1 or not np.all(np.isfinite(self.invpol))):
            raise ctx.error("invpol", f"needs finite coefficients, got {list(self.invpol)}")
        det = self.c - self.d * self.e
        if not (np.isfinite(det) and abs(det) > 1e-9):
            raise ctx.error("c", f"affine [[c, d], [e, 1]] is singular (c - d e = {det})")
        self.M = np.array([[self.c, self.d], [self.e, 1.0]])  # (x_ocam, y_ocam) -> (row, col) offsets
        self.M_inv = np.array([[1.0, -self.d], [-self.e, self.c]]) / det
        for a in (self.pol, self.M, self.M_inv) + (() if self.invpol is None else (self.invpol,)):
            a.setflags(write=False)

        corners = _image_corners_px(self.width, self.height)[:, ::-1] - [self.xc_row_px, self.yc_col_px]
        corners = corners @ self.M_inv.T
        self.rho_max_px = float(np.max(np.hypot(corners[:, 0], corners[:, 1])))
        self._dpol = npoly.polyder(self.pol) if len(self.pol) > 1 else np.zeros(1)
        # phi'(rho) = g(rho) / (rho^2 + pol^2) with g = rho pol' - pol = sum (i - 1) a_i rho^i
        g = self.pol * (np.arange(len(self.pol)) - 1.0)
        bad = _first_nonpositive(g, self.rho_max_px)
        if bad is not None:
            raise ctx.error(
                "pol",
                f"ray angle stops increasing at rho = {bad:.1f} px "
                f"(angle {math.degrees(self._phi(bad)):.1f} deg), "
                f"inside the image (largest image radius {self.rho_max_px:.1f} px)",
            )
        self.phi_max_rad = float(self._phi(self.rho_max_px))
        self._rho_table = np.linspace(0.0, self.rho_max_px, 2049)
        self._phi_table = self._phi(self._rho_table)

    def _phi(self, rho):
        return np.arctan2(rho, -npoly.polyval(rho, self.pol))

    def _dphi(self, rho):
        p = npoly.polyval(rho, self.pol)
        return (rho * npoly.polyval(rho, self._dpol) - p) / (rho * rho + p * p)

    @property
    def principal_point_px(self) -> tuple[float, float]:
        return self.yc_col_px, self.xc_row_px

    @property
    def max_angle_deg(self) -> float:
        return math.degrees(self.phi_max_rad)

    def unproject(self, uv_px):
        uv, lead = _flatten(uv_px, 2, "uv_px")
        inside = self.in_image(uv)
        rc = uv[:, ::-1] - [self.xc_row_px, self.yc_col_px]  # (row, col) offsets
        xy = rc @ self.M_inv.T  # OCam sensor-plane (x down, y right)
        rho = np.hypot(xy[:, 0], xy[:, 1])
        valid = inside & (rho <= self.rho_max_px * (1 + 1e-12))
        z = npoly.polyval(rho, self.pol)
        ray = np.column_stack([xy[:, 1], xy[:, 0], -z])  # OCam (x down, y right, z back) -> RDF
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        return _unprojected(ray, inside, valid, lead)

    def project(self, ray_cam, exact: bool = True):
        """Rays -> pixels. `exact=True` (default): the exact inverse of `unproject`; False: raw invpol."""
        xyz, lead = _flatten(ray_cam, 3, "ray_cam")
        phi, n, usable = _ray_angle_rad(xyz)
        status = _field_status(phi, xyz[:, 2], usable, self.phi_max_rad)
        good = status == OK
        phi_use = np.where(good, np.minimum(phi, self.phi_max_rad), 0.0)
        if self.invpol is not None:
            # OCamCalib world2cam: theta = atan(Z / n) with Z = -z (OCam z backward), i.e. phi - pi/2
            rho0 = npoly.polyval(phi_use - math.pi / 2, self.invpol)
        else:
            rho0 = np.interp(phi_use, self._phi_table, self._rho_table)
        if exact or self.invpol is None:
            rho, ok = _solve_increasing(self._phi, self._dphi, phi_use, rho0, self.rho_max_px, atol=1e-10)
            status[good & ~ok] = OUTSIDE_FIELD
        else:
            rho = rho0
        with np.errstate(divide="ignore", invalid="ignore"):
            k = np.where(n > 0, rho / n, 0.0)
        xy_ocam = np.column_stack([xyz[:, 1] * k, xyz[:, 0] * k])  # (x down, y right)
        rc = xy_ocam @ self.M.T + [self.xc_row_px, self.yc_col_px]
        uv = rc[:, ::-1].copy()
        uv[status != OK] = np.nan
        status[(status == OK) & ~self.in_image(uv, _EDGE_TOL_PX)] = OUTSIDE_IMAGE
        return uv.reshape(*lead, 2), status.reshape(lead)

    def describe(self) -> dict:
        out = super().describe()
        out["pol"] = [float(a) for a in self.pol]
        out["affine_cde"] = [self.c, self.d, self.e]
        return out


def load_ocam_calib(path) -> OcamCamera:
    """Read an OCamCalib `calib_results.txt`.

    Data lines (comment lines start with '#', blank lines ignored), in order: `pol` (count, a0..aN), `invpol`
    (count, coefficients), centre `xc yc` (ROW COLUMN, 0-based), affine `c d e`, size `height width`.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise InputError(f"cannot read: {err.strerror}", str(path)) from err
    except UnicodeDecodeError as err:
        raise InputError("not a text file", str(path)) from err
    lines = [(i + 1, ln.strip()) for i, ln in enumerate(text.splitlines())]
    data = [(no, ln) for no, ln in lines if ln and not ln.startswith("#")]
    names = ("pol", "invpol", "center", "affine", "size")
    if len(data) < len(names):
        raise InputError(
            f"expected {len(names)} data lines ({', '.join(names)}), found {len(data)}", str(path)
        )
    values = {}
    for name, (no, ln) in zip(names, data, strict=False):
        where = f"line {no} ({name})"
        try:
            values[name] = [float(t) for t in ln.split()]
        except ValueError:
            bad = next(t for t in ln.split() if not _is_float(t))
            raise InputError(f"{bad!r} is not a number", str(path), where) from None
        if not np.all(np.isfinite(values[name])):
            raise InputError("contains a non-finite number", str(path), where)
        if name in ("pol", "invpol"):
            count = values[name][0]
            coeffs = values[name][1:]
            if count != int(count) or int(count) != len(coeffs) or count < 1:
                raise InputError(f"says {count:g} coefficients but has {len(coeffs)}", str(path), where)
            values[name] = coeffs
        else:
            expected = {"center": 2, "affine": 3, "size": 2}[name]
            if len(values[name]) != expected:
                raise InputError(f"expected {expected} numbers, got {len(values[name])}", str(path), where)
    line_of = {name: f"line {no} ({name})" for name, (no, _) in zip(names, data, strict=False)}
    ctx = ErrorContext(
        source=str(path),
        names={**line_of, "c": line_of["affine"], "width": line_of["size"], "height": line_of["size"]},
    )
    (xc, yc), (c, d, e), (height, width) = values["center"], values["affine"], values["size"]
    return OcamCamera(width, height, xc, yc, values["pol"], c, d, e, invpol=values["invpol"], ctx=ctx)


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


# ----------------------------------------------------------------------------------------------------------
# Pinhole
# ----------------------------------------------------------------------------------------------------------


class PinholeCamera(CameraModel):
    """DriveWorks pinhole with radial distortion k1, k2, k3 (no tangential terms).

    The distorted radius D(r) = r (1 + k1 r^2 + k2 r^4 + k3 r^6) (normalised units) must increase strictly up
    to the image corner farthest from the principal point, else `InputError`. Unprojection solves D(r) = r_d
    by a bracketed Newton iteration (iterative undistortion), exact to ~1e-15 in normalised units.

    The optical axis meets the principal point; a ray behind the lens has no pixel (status BEHIND_CAMERA):

    >>> from geoloc.status import BEHIND_CAMERA, OK
    >>> cam = PinholeCamera(1920, 1080, 959.5, 539.5, 1000.0, 1000.0, k1=-0.1)
    >>> uv, status = cam.project(np.array([[0.0, 0.0, 1.0], [0.3, -0.1, 1.0], [0.0, 0.0, -1.0]]))
    >>> print(uv)
    [[ 959.5  539.5]
     [1256.5  440.5]
     [   nan    nan]]
    >>> status.tolist() == [OK, OK, BEHIND_CAMERA]
    True
    >>> ray, _ = cam.unproject(uv[:2])  # and back: the unit rays of the same directions
    >>> print(np.round(ray[1] / ray[1, 2], 12))
    [ 0.3 -0.1  1. ]
    """

    model_name = "pinhole"

    def __init__(
        self,
        width: int,
        height: int,
        cx_px: float,
        cy_px: float,
        fx_px: float,
        fy_px: float,
        k1: float = 0.0,
        k2: float = 0.0,
        k3: float = 0.0,
        *,
        ctx: ErrorContext = _NO_CONTEXT,
    ):
        self.width = _positive_int(width, "width", ctx)
        self.height = _positive_int(height, "height", ctx)
        self.cx_px, self.cy_px = float(cx_px), float(cy_px)
        self.fx_px, self.fy_px = float(fx_px), float(fy_px)
        self.k = (float(k1), float(k2), float(k3))
        for name, f in (("fx", self.fx_px), ("fy", self.fy_px)):
            if not (np.isfinite(f) and f > 0):
                raise ctx.error(name, f"focal length must be positive, got {f!r}")
        self._D = np.array([0.0, 1.0, 0.0, self.k[0], 0.0, self.k[1], 0.0, self.k[2]])
        self._dD = npoly.polyder(self._D)
        corners = (_image_corners_px(self.width, self.height) - [self.cx_px, self.cy_px]) / [
            self.fx_px,
            self.fy_px,
        ]
        self.rd_max = float(np.max(np.hypot(corners[:, 0], corners[:, 1])))
        # find the undistorted radius that reaches the farthest corner while D is still increasing
        hi = max(1.0, 2 * self.rd_max)
        while npoly.polyval(hi, self._D) < self.rd_max and hi < 1e6:
            hi *= 2
        bad = _first_nonpositive(self._dD, hi)
        limit = hi if bad is None else bad
        if npoly.polyval(limit, self._D) < self.rd_max:
            raise ctx.error(
                "distortion",
                f"radial distortion (k1, k2, k3) = {self.k} stops increasing at normalised radius "
                f"{limit:.3f} "
                f"({math.degrees(math.atan(limit)):.1f} deg), before the farthest image corner",
            )
        r, _ = _solve_increasing(
            self._dist, self._ddist, np.array([self.rd_max]), np.array([self.rd_max]), limit, atol=1e-12
        )
        self.ru_max = float(r[0])
        # without distortion the radial factor is 1: no iterative undistortion, and the Jacobian is exact
        self._undistorted = self.k == (0.0, 0.0, 0.0)

    def _dist(self, r):
        return npoly.polyval(r, self._D)

    def _ddist(self, r):
        return npoly.polyval(r, self._dD)

    @property
    def principal_point_px(self) -> tuple[float, float]:
        return self.cx_px, self.cy_px

    @property
    def max_angle_deg(self) -> float:
        return math.degrees(math.atan(self.ru_max))

    def unproject(self, uv_px):
        uv, lead = _flatten(uv_px, 2, "uv_px")
        if self._undistorted:
            x, y, z, status = self.unproject_components(uv)
            return np.column_stack([x, y, z]).reshape(*lead, 3), status.reshape(lead)
        return self._unproject_newton(uv, lead)

    def unproject_components(self, uv_px):
        if not self._undistorted:
            return super().unproject_components(uv_px)
        u, v = _columns(uv_px)
        # D(r) = r: the ray is (xn, yn, 1) normalised. Every pixel inside the image is inside the field, since
        # rd_max is the radius of the image corner farthest from the principal point (so `valid` = `inside`).
        inside = self._inside(u, v)
        xn = (u - self.cx_px) * (1.0 / self.fx_px)
        yn = (v - self.cy_px) * (1.0 / self.fy_px)
        with np.errstate(invalid="ignore"):  # infinite pixels: NaN rays, and OUTSIDE_IMAGE says why
            z = 1.0 / np.sqrt(xn * xn + yn * yn + 1.0)
            return _status_components(xn * z, yn * z, z, inside, inside)

    def unproject_jacobian(self, uv_px):
        """Exact for an undistorted pinhole (ray = q/|q|, q = (xn, yn, 1): d ray/du = z/fx (1 - x^2, -x y,
        -x z), d ray/dv = z/fy (-x y, 1 - y^2, -y z) for the unit ray (x, y, z)); the base class's table
        otherwise."""
        if not self._undistorted:
            return super().unproject_jacobian(uv_px)
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        xn = (uv[:, 0] - self.cx_px) * (1.0 / self.fx_px)
        yn = (uv[:, 1] - self.cy_px) * (1.0 / self.fy_px)
        z = 1.0 / np.sqrt(xn * xn + yn * yn + 1.0)
        x, y = xn * z, yn * z
        ku, kv = z * (1.0 / self.fx_px), z * (1.0 / self.fy_px)
        xy = x * y
        return np.column_stack([ku * (1.0 - x * x), -ku * xy, -ku * x * z,
                                -kv * xy, kv * (1.0 - y * y), -kv * y * z])

    def _unproject_newton(self, uv, lead):
        """The general unprojection: the radial factor inverted by a bracketed Newton iteration."""
        inside = self.in_image(uv)
        xyd = (uv - [self.cx_px, self.cy_px]) / [self.fx_px, self.fy_px]
        rd = np.hypot(xyd[:, 0], xyd[:, 1])
        valid = inside & (rd <= self.rd_max * (1 + 1e-12))
        rd_use = np.where(valid, rd, 0.0)
        ru, ok = _solve_increasing(self._dist, self._ddist, rd_use, rd_use, self.ru_max, atol=1e-12)
        valid &= ok
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(rd_use > 0, ru / rd_use, 1.0)
        ray = np.column_stack([xyd * s[:, None], np.ones(len(uv))])
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        return _unprojected(ray, inside, valid, lead)

    def project(self, ray_cam):
        xyz, lead = _flatten(ray_cam, 3, "ray_cam")
        angle, _, usable = _ray_angle_rad(xyz)
        status = _field_status(angle, xyz[:, 2], usable, math.atan(self.ru_max))
        good = status == OK
        z = np.where(good, xyz[:, 2], 1.0)
        xn, yn = xyz[:, 0] / z, xyz[:, 1] / z
        r2 = xn * xn + yn * yn
        k1, k2, k3 = self.k
        f = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        uv = np.column_stack([self.fx_px * xn * f + self.cx_px, self.fy_px * yn * f + self.cy_px])
        uv[~good] = np.nan
        status[good & ~self.in_image(uv, _EDGE_TOL_PX)] = OUTSIDE_IMAGE
        return uv.reshape(*lead, 2), status.reshape(lead)

    def describe(self) -> dict:
        out = super().describe()
        out["focal_px"] = [self.fx_px, self.fy_px]
        out["k1_k2_k3"] = list(self.k)
        return out


# ----------------------------------------------------------------------------------------------------------
# Building a model from a DriveWorks rig sensor's `properties` (all values are strings)
# ----------------------------------------------------------------------------------------------------------


def _number(props: Mapping, key: str, ctx: ErrorContext, default: float | None = None) -> float:
    if key not in props or props[key] is None:
        if default is not None:
            return default
        raise ctx.error(key, "missing")
    value = props[key]
    if isinstance(value, bool) or not isinstance(value, str | int | float):
        raise ctx.error(key, f"{value!r} is not a number")
    try:
        x = float(value.strip() if isinstance(value, str) else value)
    except ValueError:
        raise ctx.error(key, f"{value!r} is not a number") from None
    if not math.isfinite(x):
        raise ctx.error(key, f"{value!r} is not a finite number")
    return x


def _numbers(props: Mapping, key: str, ctx: ErrorContext) -> list[float]:
    if key not in props or props[key] is None:
        raise ctx.error(key, "missing")
    value = props[key]
    tokens = value.split() if isinstance(value, str) else value
    if not isinstance(tokens, list | tuple) or not tokens:
        raise ctx.error(key, f"{value!r} is not a space-separated list of numbers")
    out = []
    for t in tokens:
        try:
            x = float(t)
        except (TypeError, ValueError):
            raise ctx.error(key, f"{t!r} is not a number (in {value!r})") from None
        if not math.isfinite(x):
            raise ctx.error(key, f"{t!r} is not a finite number (in {value!r})")
        out.append(x)
    return out


_POLYNOMIAL_TYPES = {"pixeldistance-to-angle": "backward", "angle-to-pixeldistance": "forward"}


def _ftheta_from_properties(props: Mapping, ctx: ErrorContext) -> FThetaCamera:
    """`polynomial` (+ `polynomial-type`, default pixeldistance-to-angle) if present, else `bw-poly`."""
    if "polynomial" in props:
        key = "polynomial"
        ptype = str(props.get("polynomial-type", "pixeldistance-to-angle")).strip()
        if ptype not in _POLYNOMIAL_TYPES:
            raise ctx.error("polynomial-type", f"{ptype!r} is not one of {', '.join(_POLYNOMIAL_TYPES)}")
        kind = _POLYNOMIAL_TYPES[ptype]
    elif "bw-poly" in props:
        key, kind = "bw-poly", "backward"
    else:
        raise ctx.error("bw-poly", "missing (an ftheta camera needs 'bw-poly' or 'polynomial')")
    poly = _numbers(props, key, ctx)
    cde = [_number(props, f"linear-{k}", ctx, default) for k, default in (("c", 1.0), ("d", 0.0), ("e", 0.0))]
    model_ctx = ErrorContext(ctx.source, ctx.where, ctx.prefix, {"poly": key})
    return FThetaCamera(
        _number(props, "width", ctx),
        _number(props, "height", ctx),
        _number(props, "cx", ctx),
        _number(props, "cy", ctx),
        poly,
        kind,
        *cde,
        ctx=model_ctx,
    )


def _ocam_from_properties(props: Mapping, ctx: ErrorContext) -> OcamCamera:
    """DriveWorks `Model: "ocam"`: c, cx, cy, d, e, poly, width, height.

    DriveWorks does not document how its OCam parameters map to OCamCalib's row/column. We read them as
    `cx` = u = COLUMN (= OCamCalib yc), `cy` = v = ROW (= OCamCalib xc), i.e. cx/cy mean what they mean for
    every other DriveWorks model, and `c, d, e` and `poly` verbatim as OCamCalib's (affine on (row, col),
    `poly` = `pol` a0..a4; DW_OCAM_POLY_LENGTH is 5, the length of OCamCalib's `pol`). tests/test_cameras.py
    writes one calibration both ways and shows the two readings differ by tens of degrees, so a file written
    the other way would be visible at once (its principal point would be mirrored across the image diagonal).
    """
    names = {"pol": "poly"}
    model_ctx = ErrorContext(ctx.source, ctx.where, ctx.prefix, names)
    return OcamCamera(
        _number(props, "width", ctx),
        _number(props, "height", ctx),
        _number(props, "cy", ctx),
        _number(props, "cx", ctx),
        _numbers(props, "poly", ctx),
        _number(props, "c", ctx),
        _number(props, "d", ctx),
        _number(props, "e", ctx),
        ctx=model_ctx,
    )


def _pinhole_from_properties(props: Mapping, ctx: ErrorContext) -> PinholeCamera:
    """`cx, cy, fx, fy, width, height`; radial terms as `distortion: "k1 k2 k3"` or as `k1`, `k2`, `k3`."""
    if "distortion" in props:
        k = _numbers(props, "distortion", ctx)
        if len(k) > 3:
            raise ctx.error("distortion", f"expected at most 3 radial coefficients (k1 k2 k3), got {len(k)}")
        k = k + [0.0] * (3 - len(k))
        names = {}
    else:
        k = [_number(props, f"k{i}", ctx, 0.0) for i in (1, 2, 3)]
        names = {"distortion": "k1"}
    return PinholeCamera(
        _number(props, "width", ctx),
        _number(props, "height", ctx),
        _number(props, "cx", ctx),
        _number(props, "cy", ctx),
        _number(props, "fx", ctx),
        _number(props, "fy", ctx),
        *k,
        ctx=ErrorContext(ctx.source, ctx.where, ctx.prefix, names),
    )


_PROPERTY_BUILDERS: Mapping[str, Callable[[Mapping, ErrorContext], CameraModel]] = MappingProxyType(
    {"ftheta": _ftheta_from_properties, "ocam": _ocam_from_properties, "pinhole": _pinhole_from_properties}
)


def camera_from_properties(
    properties: Mapping, source: str | None = None, where: str | None = None
) -> CameraModel:
    """Build the camera model a rig sensor's `properties` describe (`Model`: ftheta, ocam or pinhole).

    Values are strings as DriveWorks writes them. Errors name `source`, `where` and the key, e.g.
    "rig.json: rig.sensors[2] (C3_tricam120): properties.cx: 'abc' is not a number".

    >>> props = {"Model": "pinhole", "width": "1920", "height": "1080", "cx": "959.5", "cy": "539.5",
    ...          "fx": "1000", "fy": "1000", "distortion": "-0.1 0.01"}
    >>> cam = camera_from_properties(props)
    >>> type(cam).__name__, cam.width, cam.height, round(cam.hfov_deg, 2)
    ('PinholeCamera', 1920, 1080, 93.76)
    >>> camera_from_properties(dict(props, cx="abc"), source="rig.json", where="rig.sensors[0] (C1)")
    Traceback (most recent call last):
    ...
    geoloc.errors.InputError: rig.json: rig.sensors[0] (C1): properties.cx: 'abc' is not a number
    """
    ctx = ErrorContext(source=None if source is None else str(source), where=where, prefix="properties.")
    if not isinstance(properties, Mapping):
        raise InputError(
            f"expected an object, got {type(properties).__name__}",
            ctx.source,
            f"{where}: properties" if where else "properties",
        )
    if "Model" not in properties:
        raise ctx.error("Model", f"missing (one of {', '.join(_PROPERTY_BUILDERS)})")
    model = str(properties["Model"]).strip()
    builder = _PROPERTY_BUILDERS.get(model.lower())
    if builder is None:
        raise ctx.error("Model", f"unknown camera model {model!r} (known: {', '.join(_PROPERTY_BUILDERS)})")
    return builder(properties, ctx)
