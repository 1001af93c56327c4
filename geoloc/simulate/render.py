"""The simulator's frame renderer: a road scene drawn through a real DriveWorks camera model.

What a frame is made of
-----------------------
- Ground: a top-down texture of the whole road area (asphalt with lane markings, verges, parking areas), built
  once per world at `res_m` (5 cm) per texel in a frame rotated to fit the roads tightly, plus a Gaussian
  pyramid of it (5 levels, packed into one atlas image). Because the world is flat and the vehicle does not
  pitch or roll, each pixel's ray meets the ground at a point that is fixed in the rig frame: it is computed once
  per camera (exact camera model, `RigCamera.R_cam2rig`, `t_rig_m`). Per frame that point is moved to the world
  with the pose (a 2D rotation and translation) and the texture is sampled with one `cv2.remap`. Each pixel
  samples the pyramid level that matches its footprint on the ground (geometric mean of the two axes), so far
  asphalt does not sparkle.
- Sky and scenery: a 360 deg panorama (sky gradient, clouds, distant hills and a tree line) indexed by each
  ray's azimuth and elevation; only the azimuth shifts with the heading. It lives in the same atlas, so sky and
  ground come from the same remap call.
- Haze: ground colour is blended towards the horizon colour with distance (a fixed weight per pixel).
- Objects (sign poles with plates, orange control markers with their base plate, soft ground shadows): their 3D
  outlines are projected point by point through the camera model (edges subdivided, as the 120 deg f-theta lens
  bends straight lines) and filled with `cv2.fillPoly`, far to near. Plates carry a sign face (a small RGBA
  image drawn once per sign code) warped by the homography of the projected plate corners (front) or a grey
  back; cones are the convex hull of their projected circles.
- The car: pixels where the rig's `car-mask` is True are painted dark.

Speed: about 40-70 ms per 1920x1208 frame on one core (remap ~15 ms, map arithmetic ~15 ms, haze ~8 ms,
objects a few ms); `geoloc.simulate.writer` renders two frames at a time in threads (OpenCV and numpy release
the GIL).

Frames: world coordinates are a local ENU plane (metres); a pose is the rig origin (e, n) and the heading of the
rig's x axis in degrees clockwise from north, in that plane. Nothing here knows about latitudes, GNSS or time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from geoloc.ground import rig_to_pixel
from geoloc.world import level_to_rig

N_LEVELS = 5  # pyramid levels of the ground texture
PANO_PX_PER_DEG = 10.0  # panorama resolution (0.1 deg per texel)
PANO_EL_TOP_DEG = 85.0
PANO_EL_BOTTOM_DEG = -10.0
MAX_GROUND_M = 3000.0  # rays meeting the ground farther than this take the panorama (horizon haze)
MAX_TEXELS = 48_000_000  # the ground texture's texel budget (its resolution is coarsened beyond it)

# colours, BGR
HAZE = np.array([214, 206, 196], np.float32)
ASPHALT = (88, 88, 91)
ASPHALT_DARK = (74, 74, 77)
GRAVEL = (112, 122, 128)
GRASS = (58, 112, 84)
CONCRETE = (150, 152, 154)
KERB = (170, 172, 172)
WHITE_PAINT = (228, 230, 230)
YELLOW_PAINT = (30, 178, 222)
CAR_DARK = (38, 36, 34)
POLE = (168, 170, 172)
POLE_DARK = (110, 112, 115)
PLATE_BACK = (140, 142, 146)
ORANGE = (18, 102, 250)
ORANGE_DARK = (10, 70, 190)
CONE_BAND = (236, 238, 238)

# material ids of the ground label map
_GRASS, _GRAVEL, _CONCRETE, _KERB, _ASPHALT = 0, 1, 2, 3, 4
_PALETTE = np.array([GRASS, GRAVEL, CONCRETE, KERB, ASPHALT], np.float32)
_NOISE_AMP = np.array([16.0, 12.0, 6.0, 5.0, 5.0], np.float32)
_SHIFT = 3  # fixed-point bits for cv2 drawing (1/8 texel / pixel)


# --------------------------------------------------------------------------------------------- sign faces


def _face_canvas(n: int):
    return np.zeros((n, n, 3), np.uint8), np.zeros((n, n), np.uint8)


def _put_centered(img, mask, text, cy, scale, color, thick):
    font = cv2.FONT_HERSHEY_DUPLEX
    (w, h), _ = cv2.getTextSize(text, font, scale, thick)
    org = (int(img.shape[1] / 2 - w / 2), int(cy + h / 2))
    cv2.putText(img, text, org, font, scale, color, thick, cv2.LINE_AA)


def sign_face(code: str, n: int = 256) -> np.ndarray:
    """A simple drawing of a Norwegian sign face: (n, n, 4) BGRA, alpha = the plate's shape.

    362.xx speed limit (red ring, white, black number), 202 give way (inverted red triangle), 516 pedestrian
    crossing (blue square, white triangle, walker), 302 no entry (red disc, white bar), 142 children (red
    triangle, yellow), 372 no parking (blue disc, red ring and bar); anything else a white rectangle with the code.
    """
    img, mask = _face_canvas(n)
    c = n // 2
    red, white, black, blue, yellow = (40, 30, 205), (245, 245, 245), (20, 20, 20), (170, 80, 10), (20, 200, 245)
    aa = cv2.LINE_AA
    main = code.split(".")[0]
    if main == "362" or main == "372" or main == "302":
        r = int(n * 0.47)
        cv2.circle(mask, (c, c), r, 255, -1, aa)
        if main == "302":
            cv2.circle(img, (c, c), r, red, -1, aa)
            cv2.rectangle(img, (int(n * 0.18), int(n * 0.42)), (int(n * 0.82), int(n * 0.58)), white, -1, aa)
        elif main == "372":
            cv2.circle(img, (c, c), r, red, -1, aa)
            cv2.circle(img, (c, c), int(r * 0.78), blue, -1, aa)
            d = int(r * 0.55)
            cv2.line(img, (c - d, c - d), (c + d, c + d), red, int(n * 0.09), aa)
        else:
            cv2.circle(img, (c, c), r, red, -1, aa)
            cv2.circle(img, (c, c), int(r * 0.78), white, -1, aa)
            speed = code.split(".")[1] if "." in code else "50"
            _put_centered(img, mask, speed, c, n / 70.0, black, max(2, n // 28))
    elif main in ("202", "142"):
        if main == "202":  # inverted triangle
            pts = np.array([[0.04, 0.10], [0.96, 0.10], [0.50, 0.92]]) * n
            inner_col = white
        else:
            pts = np.array([[0.50, 0.06], [0.96, 0.86], [0.04, 0.86]]) * n
            inner_col = yellow
        cv2.fillPoly(mask, [np.round(pts).astype(np.int32)], 255, aa)
        cv2.fillPoly(img, [np.round(pts).astype(np.int32)], red, aa)
        ctr = pts.mean(axis=0)
        inner = ctr + (pts - ctr) * 0.68
        cv2.fillPoly(img, [np.round(inner).astype(np.int32)], inner_col, aa)
        if main == "142":
            for dx, s in ((-0.09, 1.0), (0.08, 0.8)):
                x = int(c + dx * n)
                top = int(0.45 * n + (1 - s) * 0.1 * n)
                cv2.circle(img, (x, top), int(0.035 * n * s), black, -1, aa)
                cv2.line(img, (x, top + int(0.04 * n)), (x, int(0.68 * n)), black, int(0.04 * n), aa)
                cv2.line(img, (x, int(0.68 * n)), (x - int(0.04 * n), int(0.76 * n)), black, int(0.03 * n), aa)
                cv2.line(img, (x, int(0.68 * n)), (x + int(0.04 * n), int(0.76 * n)), black, int(0.03 * n), aa)
    elif main == "516":
        m = int(n * 0.04)
        cv2.rectangle(mask, (m, m), (n - m, n - m), 255, -1, aa)
        cv2.rectangle(img, (m, m), (n - m, n - m), blue, -1, aa)
        tri = np.round(np.array([[0.5, 0.14], [0.88, 0.84], [0.12, 0.84]]) * n).astype(np.int32)
        cv2.fillPoly(img, [tri], white, aa)
        for k in range(4):  # zebra
            x0 = int((0.26 + k * 0.13) * n)
            cv2.rectangle(img, (x0, int(0.78 * n)), (x0 + int(0.07 * n), int(0.82 * n)), black, -1, aa)
        hx, hy = int(0.53 * n), int(0.36 * n)
        cv2.circle(img, (hx, hy), int(0.045 * n), black, -1, aa)
        body = [(hx - int(0.01 * n), hy + int(0.05 * n)), (hx - int(0.04 * n), int(0.58 * n))]
        cv2.line(img, body[0], body[1], black, int(0.05 * n), aa)
        cv2.line(img, body[1], (int(0.40 * n), int(0.74 * n)), black, int(0.04 * n), aa)
        cv2.line(img, body[1], (int(0.56 * n), int(0.74 * n)), black, int(0.04 * n), aa)
        cv2.line(img, (hx - int(0.02 * n), int(0.47 * n)), (int(0.62 * n), int(0.55 * n)), black, int(0.03 * n), aa)
        cv2.line(img, (hx - int(0.02 * n), int(0.47 * n)), (int(0.38 * n), int(0.52 * n)), black, int(0.03 * n), aa)
    else:
        m = int(n * 0.1)
        cv2.rectangle(mask, (m // 2, m), (n - m // 2, n - m), 255, -1, aa)
        cv2.rectangle(img, (m // 2, m), (n - m // 2, n - m), white, -1, aa)
        cv2.rectangle(img, (m // 2 + 4, m + 4), (n - m // 2 - 4, n - m - 4), black, max(2, n // 64), aa)
        _put_centered(img, mask, code[:6], c, n / 160.0, black, max(2, n // 64))
    return np.dstack([img, mask])


# ------------------------------------------------------------------------------------------- textures


def _smooth_noise(rng, shape, cell_px, dtype=np.float32):
    """Zero-mean, unit-ish noise with features about `cell_px` texels across (bicubic upsampling)."""
    h, w = shape
    sh, sw = max(2, int(h / cell_px) + 3), max(2, int(w / cell_px) + 3)
    small = rng.standard_normal((sh, sw)).astype(dtype)
    big = cv2.resize(small, (int(sw * cell_px), int(sh * cell_px)), interpolation=cv2.INTER_CUBIC)
    return big[:h, :w]


@dataclass
class GroundFrame:
    """Texture frame: a = (e-e0) cos t + (n-n0) sin t, b = -(e-e0) sin t + (n-n0) cos t;
    col = (a - a_min)/res, row = (b_max - b)/res."""

    e0: float
    n0: float
    theta: float
    a_min: float
    b_max: float
    res: float
    width: int
    height: int

    def to_tex(self, e, n):
        e = np.asarray(e, float) - self.e0
        n = np.asarray(n, float) - self.n0
        c, s = math.cos(self.theta), math.sin(self.theta)
        a = e * c + n * s
        b = -e * s + n * c
        return (a - self.a_min) / self.res, (self.b_max - b) / self.res


def _fit_frame(points_en: np.ndarray, res: float) -> GroundFrame:
    """The rotation (0..177 deg, 3 deg steps) that gives the smallest bounding box of the points."""
    p = points_en - points_en.mean(axis=0)
    best = None
    for deg in range(0, 180, 3):
        t = math.radians(deg)
        a = p[:, 0] * math.cos(t) + p[:, 1] * math.sin(t)
        b = -p[:, 0] * math.sin(t) + p[:, 1] * math.cos(t)
        area = (a.max() - a.min()) * (b.max() - b.min())
        if best is None or area < best[0]:
            best = (area, t, a.min(), a.max(), b.min(), b.max())
    _, t, amin, amax, bmin, bmax = best
    area = (amax - amin) * (bmax - bmin)
    res = max(res, math.sqrt(area / MAX_TEXELS))
    res = max(res, (amax - amin) / 32000.0, (bmax - bmin) / 32000.0)  # cv2.remap's coordinate limit
    w = int(math.ceil((amax - amin) / res)) + 1
    h = int(math.ceil((bmax - bmin) / res)) + 1
    e0, n0 = points_en.mean(axis=0)
    return GroundFrame(float(e0), float(n0), t, amin, bmax, res, w, h)


def _fixed(pts_tex: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(pts_tex) * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)


def _tex_pts(frame: GroundFrame, en: np.ndarray) -> np.ndarray:
    c, r = frame.to_tex(en[:, 0], en[:, 1])
    return np.stack([c, r], axis=1)


def _stroke(img, frame, en, closed, width_m, value, aa=False):
    thick = max(1, int(round(width_m / frame.res)))
    cv2.polylines(img, [_fixed(_tex_pts(frame, en))], closed, value, thick,
                  cv2.LINE_AA if aa else cv2.LINE_8, _SHIFT)


def build_ground(world, rng, res_m: float = 0.05):
    """(BGR texture, GroundFrame) of the world's roads and paved areas on grass."""
    pts = []
    margin = 30.0
    for road in world.roads:
        c = road.centerline(0.5)
        for d in (-road.width_m / 2 - margin, road.width_m / 2 + margin):
            pts.append(road.path.offset(d).sample(2.0)[:, :2])
        pts.append(c[:, :2])
    for area in world.areas:
        poly = np.asarray(area.polygon_en, float)
        lo, hi = poly.min(axis=0) - margin, poly.max(axis=0) + margin
        pts.append(np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]]))
    frame = _fit_frame(np.concatenate(pts), res_m)
    h, w = frame.height, frame.width
    mat = np.zeros((h, w), np.uint8)
    for area in world.areas:
        cv2.fillPoly(mat, [_fixed(_tex_pts(frame, np.asarray(area.polygon_en, float)))], _ASPHALT, cv2.LINE_8,
                     _SHIFT)
    for road in world.roads:
        c = road.centerline(0.25)[:, :2]
        if road.style == "urban":
            _stroke(mat, frame, c, road.closed, road.width_m + 2 * 2.6, _CONCRETE)
            _stroke(mat, frame, c, road.closed, road.width_m + 2 * 0.25, _KERB)
        else:
            _stroke(mat, frame, c, road.closed, road.width_m + 2 * 0.9, _GRAVEL)
        _stroke(mat, frame, c, road.closed, road.width_m, _ASPHALT)

    # colour = palette + material-specific noise (big blotches + fine grain), float32 in place
    tex = _PALETTE[mat]
    amp = _NOISE_AMP[mat]
    blot = _smooth_noise(rng, (h, w), 4.0 / frame.res) * 0.6 + _smooth_noise(rng, (h, w), 0.6 / frame.res) * 0.5
    grain = rng.standard_normal((h, w), dtype=np.float32) * 0.5
    noise = (blot + grain) * amp
    noise[mat == _GRASS] += _smooth_noise(rng, (h, w), 12.0 / frame.res)[mat == _GRASS] * 10.0
    tex += noise[:, :, None]
    # grass is greener in its blotches, not just brighter
    g = mat == _GRASS
    tex[g, 1] += noise[g] * 0.4
    del noise, blot, grain, amp
    np.clip(tex, 0, 255, out=tex)
    tex = tex.astype(np.uint8)
    tex = cv2.GaussianBlur(tex, (5, 5), 0.9)  # soften the label map's stair-stepped material edges
    # a flat border so that clamped look-ups beyond the texture do not streak
    b = 6
    for sl in ((slice(0, b), slice(None)), (slice(h - b, h), slice(None)), (slice(None), slice(0, b)),
               (slice(None), slice(w - b, w))):
        tex[sl] = GRASS

    # markings
    for road in world.roads:
        wl = road.line_width_m
        if road.edge_lines:
            for side in (-1, 1):
                en = road.path.offset(side * (road.width_m / 2 - 0.25)).sample(0.25)[:, :2]
                _stroke(tex, frame, en, road.closed, wl, WHITE_PAINT, aa=True)
        if road.centre_line != "none":
            colour = YELLOW_PAINT if "yellow" in road.centre_line else WHITE_PAINT
            c = road.centerline(0.1)
            s = c[:, 2]
            if road.centre_line.startswith("dashed"):
                on = (s % road.dash_period_m) < road.dash_length_m
                edges = np.flatnonzero(np.diff(np.r_[0, on.astype(np.int8), 0]))
                for a, z in zip(edges[::2], edges[1::2], strict=True):
                    if z - a >= 2:
                        _stroke(tex, frame, c[a:z, :2], False, wl, colour, aa=True)
            else:
                _stroke(tex, frame, c[:, :2], road.closed, wl, colour, aa=True)
        for cw in road.crossings:  # zebra crossings: stripes along the road
            s0, length = cw
            for k in np.arange(-road.width_m / 2 + 0.5, road.width_m / 2 - 0.4, 1.0):
                seg = road.path.offset(k + 0.25).sample_range(s0 - length / 2, s0 + length / 2, 0.1)[:, :2]
                _stroke(tex, frame, seg, False, 0.5, WHITE_PAINT, aa=True)
    for area in world.areas:
        for line in area.lines:
            _stroke(tex, frame, np.asarray(line, float), False, 0.1, WHITE_PAINT, aa=True)
    return tex, frame


def build_panorama(rng) -> np.ndarray:
    """A 360 deg panorama, columns = bearing (0.1 deg, clockwise from north), rows = elevation (top first),
    repeated once horizontally (2 x 360 deg + 2 columns) so that azimuth + heading never needs a modulo."""
    ppd = PANO_PX_PER_DEG
    w = int(360 * ppd)
    h = int((PANO_EL_TOP_DEG - PANO_EL_BOTTOM_DEG) * ppd) + 1
    el = PANO_EL_TOP_DEG - np.arange(h, dtype=np.float32) / ppd
    az = np.radians(np.arange(w, dtype=np.float32) / ppd)
    # sky gradient
    t = np.clip(el / 50.0, 0, 1)[:, None, None] ** 0.6
    horizon = np.array([226, 218, 206], np.float32)
    zenith = np.array([196, 140, 86], np.float32)
    sky = horizon * (1 - t) + zenith * t
    sky = np.broadcast_to(sky, (h, w, 3)).copy()
    # clouds: smooth noise, periodic in azimuth (tiled before upsampling), wider than tall, thresholded softly
    cl = np.zeros((h, w), np.float32)
    for cell_w, cell_h, amp in ((240, 70, 1.0), (90, 30, 0.45), (30, 12, 0.2)):
        sh, sw = h // cell_h + 3, max(1, w // cell_w)
        small = rng.standard_normal((sh, sw)).astype(np.float32)
        tiled = np.concatenate([small, small, small], axis=1)
        big = cv2.resize(tiled, (3 * w, sh * cell_h), interpolation=cv2.INTER_CUBIC)
        cl += amp * big[:h, w : 2 * w]
    cl = np.clip((cl - 0.55) / 0.9, 0, 1) ** 1.5 * np.clip((el[:, None] - 3) / 12, 0, 1)
    sky += (np.array([246, 246, 244], np.float32) - sky) * cl[:, :, None] * 0.85
    # distant hills and a tree line (elevation profiles periodic in azimuth)
    def profile(base, n_waves, amp, jitter):
        p = np.full(w, base, np.float32)
        for k in range(1, n_waves + 1):
            p += float(amp / k**0.8 * rng.standard_normal()) * np.sin(k * az + rng.uniform(0, 2 * np.pi))
        p += np.convolve(np.r_[rng.standard_normal(w)], np.ones(5) / 5, mode="same").astype(np.float32) * jitter
        return p
    hills = profile(2.8, 8, 1.2, 0.0)
    trees = profile(1.2, 40, 0.5, 0.35)
    el_col = el[:, None]
    # soft (anti-aliased) silhouettes: coverage of each texel by the hill / tree profile
    hill_a = np.clip((hills[None, :] - el_col) * ppd + 0.5, 0, 1)[:, :, None]
    hill_col = np.array([160, 150, 138], np.float32)
    sky = sky * (1 - hill_a) + hill_col * hill_a
    tree_a = np.clip((trees[None, :] - el_col) * ppd + 0.5, 0, 1)[:, :, None]
    tree_shade = 1.0 + 0.25 * rng.standard_normal((h, w)).astype(np.float32)
    tree_col = np.array([64, 92, 70], np.float32)[None, None, :] * tree_shade[:, :, None]
    sky = sky * (1 - tree_a) + tree_col * tree_a
    # below the horizon: far ground fading into haze
    below = el_col < 0.0
    gf = np.clip(-el_col / 6.0, 0, 1)
    ground = HAZE[None, None, :] * (1 - gf[:, :, None] * 0.35) + np.array(GRASS, np.float32) * \
        (gf[:, :, None] * 0.35)
    sky = np.where(below[:, :, None], np.broadcast_to(ground, sky.shape), sky)
    pano = np.clip(sky, 0, 255).astype(np.uint8)
    pano = cv2.GaussianBlur(pano, (3, 3), 0)
    return np.concatenate([pano, pano, pano[:, :2]], axis=1)


@dataclass
class SceneTextures:
    """Everything per world: the ground atlas (pyramid levels stacked vertically), the panorama, the frame."""

    atlas: np.ndarray
    level_rows: list  # (y0, height, width) of each level in the atlas
    pano_y0: int
    pano_shape: tuple
    frame: GroundFrame
    faces: dict  # sign code -> list of BGRA pyramid levels
    hmap: object = None  # HeightMap of a terrain world (None: flat)


def build_textures(world, seed: int, res_m: float = 0.05, terrain=None) -> SceneTextures:
    """The ground atlas, panorama and sign faces of `world`; with a (not flat) `terrain` also its height map,
    and the ground hill-shaded by it."""
    rng = np.random.default_rng([int(seed), 0x6E0])
    tex, frame = build_ground(world, rng, res_m)
    hmap = None
    if terrain is not None and not terrain.is_flat:
        hmap = build_heightmap(terrain, frame)
        shade_ground(tex, hmap)
    levels = [tex]
    for _ in range(1, N_LEVELS):
        levels.append(cv2.pyrDown(levels[-1]))
    pano = build_panorama(rng)
    pad = 4
    width = max(max(lv.shape[1] for lv in levels), pano.shape[1])
    height = sum(lv.shape[0] + pad for lv in levels) + pano.shape[0]
    atlas = np.empty((height, width, 3), np.uint8)
    atlas[:] = GRASS
    rows = []
    y = 0
    for lv in levels:
        atlas[y : y + lv.shape[0], : lv.shape[1]] = lv
        rows.append((y, lv.shape[0], lv.shape[1]))
        y += lv.shape[0] + pad
    atlas[y : y + pano.shape[0], : pano.shape[1]] = pano
    faces = {}
    for obj in world.objects:
        if obj.kind == "sign" and obj.code not in faces:
            f = sign_face(obj.code)
            pyr = [f]
            while pyr[-1].shape[0] > 8:
                pyr.append(cv2.pyrDown(pyr[-1]))
            faces[obj.code] = pyr
    return SceneTextures(atlas, rows, y, pano.shape[:2], frame, faces, hmap)


# --------------------------------------------------------------------------------------------- cameras


class CameraView:
    """Per-camera static arrays: which atlas texel each pixel samples, as a linear function of the pose."""

    def __init__(self, cam, tx: SceneTextures):
        self.cam = cam
        model = cam.model
        self.width, self.height = W, H = model.width, model.height
        uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        ray, _ = model.unproject(np.stack([uu, vv], axis=-1).reshape(-1, 2))
        d = ray @ np.asarray(cam.R_cam2rig).T
        t = np.asarray(cam.t_rig_m, float)
        dz = d[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(dz < -1e-9, -t[2] / dz, np.nan)
        gx = t[0] + s * d[:, 0]
        gy = t[1] + s * d[:, 1]
        dist = np.hypot(gx - t[0], gy - t[1])
        ground = np.isfinite(dist) & (dist < MAX_GROUND_M)
        res = tx.frame.res
        # footprint per pixel -> pyramid level
        GX, GY = gx.reshape(H, W), gy.reshape(H, W)
        with np.errstate(invalid="ignore"):
            lu = np.hypot(np.gradient(GX, axis=1), np.gradient(GY, axis=1))
            lv = np.hypot(np.gradient(GX, axis=0), np.gradient(GY, axis=0))
            g = np.sqrt(lu * lv).reshape(-1)
            lev = np.floor(np.log2(np.maximum(g, 1e-9) / res) + 0.7)
        lev = np.where(np.isfinite(lev), lev, N_LEVELS - 1)
        lev = np.clip(lev, 0, N_LEVELS - 1).astype(np.int64)
        lev[~ground] = 0
        scale = np.where(ground, 0.5 ** lev, 0.0)
        y0 = np.array([r[0] for r in tx.level_rows], float)[lev]
        lh = np.array([r[1] for r in tx.level_rows], float)[lev]
        lw = np.array([r[2] for r in tx.level_rows], float)[lev]
        gx0 = np.where(ground, gx, 0.0)
        gy0 = np.where(ground, gy, 0.0)
        self.P = (gx0 * scale / res).astype(np.float32).reshape(H, W)
        self.Q = (gy0 * scale / res).astype(np.float32).reshape(H, W)
        self.S = scale.astype(np.float32).reshape(H, W)
        # panorama pixels
        sky = ~ground
        ppd = PANO_PX_PER_DEG
        az = np.degrees(np.arctan2(d[:, 1], d[:, 0]))  # left positive
        el = np.degrees(np.arcsin(np.clip(dz, -1, 1)))
        az_col = np.mod(-az, 360.0) * ppd
        pano_row = tx.pano_y0 + (PANO_EL_TOP_DEG - np.clip(el, PANO_EL_BOTTOM_DEG, PANO_EL_TOP_DEG)) * ppd
        self.K = sky.astype(np.float32).reshape(H, W)
        self.AZ = np.where(sky, az_col, 0.0).astype(np.float32).reshape(H, W)
        self.YR = np.where(sky, pano_row, y0).astype(np.float32).reshape(H, W)
        ph, pw = tx.pano_shape
        self.col_lo = np.zeros((H, W), np.float32)
        self.col_hi = np.where(sky, 2 * 360 * ppd, lw - 1).astype(np.float32).reshape(H, W)
        self.row_lo = np.where(sky, tx.pano_y0, y0).astype(np.float32).reshape(H, W)
        self.row_hi = np.where(sky, tx.pano_y0 + ph - 1, y0 + lh - 1).astype(np.float32).reshape(H, W)
        invalid = ~np.isfinite(d).all(axis=1)
        if invalid.any():  # pixels outside the model's field (none for the NAPLab cameras): sky colour
            self.AZ.reshape(-1)[invalid] = 0
            self.YR.reshape(-1)[invalid] = tx.pano_y0
        # haze weight (ground only); the panorama carries its own
        hz = np.where(ground, 0.82 * (1.0 - np.exp(-np.nan_to_num(dist, nan=0.0) / 700.0)), 0.0)
        self.haze_w = hz.astype(np.float32).reshape(H, W)
        self.keep_w = (1.0 - self.haze_w).astype(np.float32)
        self.haze_img = np.empty((H, W, 3), np.uint8)
        self.haze_img[:] = np.round(HAZE).astype(np.uint8)
        mask = cam.car_mask()
        self.car_mask = None if mask is None or not mask.any() else mask.astype(np.uint8)
        if self.car_mask is not None:
            shade = np.linspace(1.15, 0.8, H, dtype=np.float32)[:, None, None]
            car = np.clip(np.array(CAR_DARK, np.float32)[None, None, :] * shade, 0, 255)
            self.car_img = np.broadcast_to(car, (H, W, 3)).astype(np.uint8)
        self.ground_dist = np.where(ground, dist, np.inf).reshape(H, W)

    # -- per frame

    def background(self, tx: SceneTextures, e: float, n: float, heading_deg: float) -> np.ndarray:
        f = tx.frame
        phi = math.radians(heading_deg) + f.theta
        s, c = math.sin(phi), math.cos(phi)
        ct, st = math.cos(f.theta), math.sin(f.theta)
        a0 = (e - f.e0) * ct + (n - f.n0) * st
        b0 = -(e - f.e0) * st + (n - f.n0) * ct
        ccol = (a0 - f.a_min) / f.res
        crow = (f.b_max - b0) / f.res
        hshift = (heading_deg % 360.0) * PANO_PX_PER_DEG
        col = cv2.addWeighted(self.P, s, self.Q, -c, 0.0)
        col += cv2.addWeighted(self.S, ccol, self.K, hshift, 0.0)
        col += self.AZ
        row = cv2.addWeighted(self.P, -c, self.Q, -s, 0.0)
        row += cv2.scaleAdd(self.S, crow, self.YR)
        np.clip(col, self.col_lo, self.col_hi, out=col)
        np.clip(row, self.row_lo, self.row_hi, out=row)
        img = cv2.remap(tx.atlas, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        img = cv2.blendLinear(img, self.haze_img, self.keep_w, self.haze_w)
        return img

    def finish(self, img: np.ndarray) -> np.ndarray:
        if self.car_mask is not None:
            cv2.copyTo(self.car_img, self.car_mask, img)
        return img


# --------------------------------------------------------------------------------------------- objects


def _circle(center, r, n, z=0.0):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([center[0] + r * np.cos(a), center[1] + r * np.sin(a), np.full(n, z)], axis=1)


class ObjectPainter:
    """Projects and paints the world's objects into a frame for one camera."""

    def __init__(self, cam, tx: SceneTextures, world, terrain=None):
        self.cam = cam
        self.terrain = terrain
        self.tx = tx
        self.objects = list(world.objects)
        self.W, self.H = cam.model.width, cam.model.height
        self.R = np.asarray(cam.R_cam2rig, float)
        self.t = np.asarray(cam.t_rig_m, float)

    def _to_rig(self, pts_enu, e, n, heading_deg, tilt=None, dz_m=0.0):
        """Local ENU points (z above the object's base, `dz_m` the base's height) -> rig frame; `tilt` =
        (z of the rig origin, pitch_deg, roll_deg) or None on flat ground."""
        h = math.radians(heading_deg)
        s, c = math.sin(h), math.cos(h)
        de = pts_enu[:, 0] - e
        dn = pts_enu[:, 1] - n
        if tilt is None:
            return np.stack([de * s + dn * c, -de * c + dn * s, pts_enu[:, 2]], axis=1)
        x, y, z = level_to_rig(de * s + dn * c, -de * c + dn * s, pts_enu[:, 2] + dz_m - tilt[0], tilt[1], tilt[2])
        return np.stack([x, y, z], axis=1)

    def _project(self, pts_rig):
        """Pixels of rig points; NaN for points behind or too close to the camera plane / outside the field."""
        v = (pts_rig - self.t) @ self.R
        uv, _ = rig_to_pixel(self.cam, pts_rig)
        bad = (v[:, 2] <= 0.05) | ~np.isfinite(uv).all(axis=1)
        uv = uv.copy()
        uv[bad] = np.nan
        return uv

    def _fill(self, img, uv, color, alpha=1.0):
        uv = uv[np.isfinite(uv).all(axis=1)]
        if len(uv) < 3:
            return
        if not _on_screen(uv, self.W, self.H):
            return
        # DriveWorks pixel centres are integers, as are OpenCV's: no half-pixel shift
        pts = np.round(uv * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)
        if alpha >= 1.0:
            cv2.fillPoly(img, [pts], color, cv2.LINE_AA, _SHIFT)
            return
        x0, y0 = np.floor(uv.min(axis=0)).astype(int) - 2
        x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 2
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, self.W), min(y1, self.H)
        if x1 <= x0 or y1 <= y0:
            return
        roi = img[y0:y1, x0:x1]
        m = np.zeros(roi.shape[:2], np.uint8)
        off = np.array([x0, y0]) * (1 << _SHIFT)
        cv2.fillPoly(m, [pts - off.reshape(1, 1, 2).astype(np.int32)], 255, cv2.LINE_AA, _SHIFT)
        a = (m.astype(np.float32) * (alpha / 255.0))[:, :, None]
        roi[:] = np.clip(roi * (1 - a) + np.array(color, np.float32) * a, 0, 255).astype(np.uint8)

    def paint(self, img, e, n, heading_deg, max_range_m=120.0, tilt=None, depth=None):
        """Paint the objects far to near; `tilt` (z0, pitch_deg, roll_deg) on terrain, where `depth` (per pixel
        ray length to the ground, m) hides what the ground is in front of (a base behind a ditch's edge)."""
        cam_e = e + self.t[0] * math.sin(math.radians(heading_deg)) - self.t[1] * math.cos(math.radians(heading_deg))
        cam_n = n + self.t[0] * math.cos(math.radians(heading_deg)) + self.t[1] * math.sin(math.radians(heading_deg))
        order = []
        for obj in self.objects:
            d = math.hypot(obj.e - cam_e, obj.n - cam_n)
            if d <= max_range_m:
                order.append((d, obj))
        order.sort(key=lambda x: -x[0])
        for d, obj in order:
            before = img.copy() if depth is not None and self._base_hidden(obj, e, n, heading_deg, tilt, depth, d) \
                else None
            if obj.kind == "sign":
                self._sign(img, obj, e, n, heading_deg, tilt, cam_e, cam_n)
            else:
                self._marker(img, obj, e, n, heading_deg, tilt)
            if before is not None:
                np.copyto(img, before, where=(depth < d - 0.4)[:, :, None])
        return img

    def _base_hidden(self, obj, e, n, hd, tilt, depth, d) -> bool:
        """Whether the ground in front hides the object's base (then what the ground hides is restored)."""
        uv = self._project(self._to_rig(np.array([[obj.e, obj.n, 0.0]]), e, n, hd, tilt, obj.base_z_m))[0]
        if not np.isfinite(uv).all():
            return True
        u, v = int(round(uv[0])), int(round(uv[1]))
        if not (0 <= u < self.W and 0 <= v < self.H):
            return True
        return bool(depth[v, u] < d - 0.4)

    def _shadow(self, img, obj, e, n, hd, tilt, r):
        ring = _circle((obj.e + 0.08, obj.n - 0.05), r, 24)
        if tilt is not None and self.terrain is not None:  # the shadow lies on the ground around the base
            ring[:, 2] = self.terrain.z_at_en(ring[:, 0], ring[:, 1]) - obj.base_z_m + 0.01
        self._fill(img, self._project(self._to_rig(ring, e, n, hd, tilt, obj.base_z_m)), (40, 42, 44), alpha=0.35)

    def _marker(self, img, obj, e, n, hd, tilt):
        self._shadow(img, obj, e, n, hd, tilt, 0.28)
        # the survey disc / base plate, then a small cone on it (convex pieces, drawn bottom-up)
        plate = _circle((obj.e, obj.n), 0.2, 32, 0.005)
        self._fill(img, self._project(self._to_rig(plate, e, n, hd, tilt, obj.base_z_m)), ORANGE_DARK)
        disc = _circle((obj.e, obj.n), 0.17, 32, 0.01)
        self._fill(img, self._project(self._to_rig(disc, e, n, hd, tilt, obj.base_z_m)), ORANGE)
        ch = 0.30

        def ring(z):
            return _circle((obj.e, obj.n), 0.12 * (1 - z / ch) + 0.012, 24, z)

        def hull(a, b):
            uv = self._project(self._to_rig(np.concatenate([a, b]), e, n, hd, tilt, obj.base_z_m))
            uv = uv[np.isfinite(uv).all(axis=1)]
            if len(uv) >= 3:
                return cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2).astype(float)
            return uv

        self._fill(img, hull(ring(0.0), ring(0.11)), ORANGE_DARK)
        self._fill(img, hull(ring(0.10), ring(0.17)), CONE_BAND)
        self._fill(img, hull(ring(0.16), ring(ch - 0.005)), ORANGE)

    def _sign(self, img, obj, e, n, hd, tilt, cam_e, cam_n):
        self._shadow(img, obj, e, n, hd, tilt, 0.22)
        top = obj.plate_center_h_m + obj.plate_size_m / 2
        # the pole as a vertical strip facing the camera
        to_cam = np.array([cam_e - obj.e, cam_n - obj.n])
        dist = np.linalg.norm(to_cam)
        if dist < 1e-3:
            return
        side = np.array([-to_cam[1], to_cam[0]]) / dist
        r = obj.pole_radius_m
        z = np.linspace(0.0, top, 14)
        left = np.stack([obj.e + side[0] * r + 0 * z, obj.n + side[1] * r + 0 * z, z], axis=1)
        right = np.stack([obj.e - side[0] * r + 0 * z, obj.n - side[1] * r + 0 * z, z], axis=1)
        pole_uv = self._project(self._to_rig(np.concatenate([left, right[::-1]]), e, n, hd, tilt, obj.base_z_m))
        # the plate: centre in front of the pole along the face normal
        fh = math.radians(obj.face_heading_deg)
        normal = np.array([math.sin(fh), math.cos(fh)])
        right_dir = np.array([-math.cos(fh), math.sin(fh)])  # the face's right as seen by someone facing it
        front = float(normal @ to_cam) > 0
        pc = np.array([obj.e, obj.n]) + normal * (r + 0.02)
        hs = obj.plate_size_m / 2
        zc = obj.plate_center_h_m
        corners = []
        for sx, sz in ((-1, 1), (1, 1), (1, -1), (-1, -1)):  # tl, tr, br, bl as seen from the front
            xy = pc + right_dir * (sx * hs)
            corners.append([xy[0], xy[1], zc + sz * hs])
        corners = np.array(corners)
        if front:
            self._fill(img, pole_uv, POLE)
            self._plate(img, obj, corners, e, n, hd, tilt, True)
        else:
            self._plate(img, obj, corners, e, n, hd, tilt, False)
            self._fill(img, pole_uv, POLE_DARK)

    def _plate(self, img, obj, corners, e, n, hd, tilt, front):
        uv = self._project(self._to_rig(corners, e, n, hd, tilt, obj.base_z_m))
        if not np.isfinite(uv).all() or not _on_screen(uv, self.W, self.H):
            return
        size_px = max(np.linalg.norm(uv[1] - uv[0]), np.linalg.norm(uv[3] - uv[0]))
        if size_px < 1.0:
            return
        pyr = self.tx.faces[obj.code]
        lvl = 0
        while lvl + 1 < len(pyr) and pyr[lvl + 1].shape[0] >= 1.5 * size_px:
            lvl += 1
        face = pyr[lvl]
        nf = face.shape[0]
        src = np.array([[0, 0], [nf - 1, 0], [nf - 1, nf - 1], [0, nf - 1]], np.float32)
        x0, y0 = np.floor(uv.min(axis=0)).astype(int) - 1
        x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 2
        x0c, y0c = max(x0, 0), max(y0, 0)
        x1c, y1c = min(x1, self.W), min(y1, self.H)
        if x1c <= x0c or y1c <= y0c:
            return
        dst = (uv - [x0c, y0c]).astype(np.float32)
        M = cv2.getPerspectiveTransform(src, dst)
        warped = cv2.warpPerspective(face, M, (x1c - x0c, y1c - y0c), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))
        a = warped[:, :, 3:4].astype(np.float32) / 255.0
        roi = img[y0c:y1c, x0c:x1c]
        if front:
            colour = warped[:, :, :3].astype(np.float32)
        else:
            colour = np.array(PLATE_BACK, np.float32)[None, None, :]
        roi[:] = np.clip(roi * (1 - a) + colour * a, 0, 255).astype(np.uint8)


def _on_screen(uv, w, h, margin=50):
    lo = np.nanmin(uv, axis=0)
    hi = np.nanmax(uv, axis=0)
    return hi[0] >= -margin and hi[1] >= -margin and lo[0] <= w + margin and lo[1] <= h + margin and \
        (hi - lo).max() < 4 * (w + h)


class Renderer:
    """Renders frames of `world` through one (true) rig camera: `render(e, n, heading_deg) -> BGR image`; over
    terrain (textures built with one) also the rig origin's height z and the vehicle's pitch and roll."""

    def __init__(self, world, cam, textures: SceneTextures, terrain=None):
        self.textures = textures
        self.terrain_view = TerrainView(cam, textures, textures.hmap) if textures.hmap is not None else None
        self.view = self.terrain_view.flat if self.terrain_view is not None else CameraView(cam, textures)
        self.painter = ObjectPainter(cam, textures, world, terrain if self.terrain_view is not None else None)

    def render(self, e: float, n: float, heading_deg: float, z: float = 0.0, pitch_deg: float = 0.0,
               roll_deg: float = 0.0) -> np.ndarray:
        if self.terrain_view is None:
            img = self.view.background(self.textures, e, n, heading_deg)
            self.painter.paint(img, e, n, heading_deg)
            return self.view.finish(img)
        img, depth = self.terrain_view.background(self.textures, e, n, z, heading_deg, pitch_deg, roll_deg)
        self.painter.paint(img, e, n, heading_deg, tilt=(z, pitch_deg, roll_deg), depth=depth)
        return self.view.finish(img)


# --------------------------------------------------------------------------------------------- terrain

HEIGHT_RES_M = 0.25  # the height map's cell (renderer only; truth and clicks use the exact terrain)
LOWRES = 8  # terrain rays are marched on every 8th pixel (blocks of 8 x 8) and their lengths interpolated
SKY_T = 1.0e4


@dataclass
class HeightMap:
    """Terrain heights on a grid aligned with the ground texture's frame: cell (i, j) is texture texel
    (i * k, j * k), k = res_m / frame.res."""

    z: np.ndarray  # float32 (rows, cols), metres above the base plane
    res_m: float
    k: float
    z_max: float

    def sample(self, col_tex, row_tex):
        """Bilinear heights at texture coordinates (1-D arrays), through cv2.remap in rows of 4096."""
        n = col_tex.size
        m = -(-n // 4096) * 4096
        c = np.zeros(m, np.float32)
        r = np.zeros(m, np.float32)
        c[:n], r[:n] = col_tex / self.k, row_tex / self.k
        out = cv2.remap(self.z, c.reshape(-1, 4096), r.reshape(-1, 4096), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(-1)[:n]


def build_heightmap(terrain, frame: GroundFrame) -> HeightMap:
    """The terrain's heights (and its shading of the ground texture) on the texture frame's grid."""
    res = max(HEIGHT_RES_M, frame.res)
    k = res / frame.res
    rows, cols = int(frame.height / k) + 2, int(frame.width / k) + 2
    z = np.empty((rows, cols), np.float32)
    ct, st = math.cos(frame.theta), math.sin(frame.theta)
    a = frame.a_min + np.arange(cols) * res
    for i0 in range(0, rows, 256):
        b = frame.b_max - np.arange(i0, min(rows, i0 + 256)) * res
        A, B = np.meshgrid(a, b)
        z[i0 : i0 + len(b)] = terrain.z_at_en(frame.e0 + A * ct - B * st, frame.n0 + A * st + B * ct, exact=False)
    return HeightMap(z, res, k, float(z.max()))


def shade_ground(tex: np.ndarray, hmap: HeightMap) -> None:
    """Hill-shade the ground texture in place from the height map (light from the upper left of the texture),
    so ditches and embankments show."""
    gy, gx = np.gradient(hmap.z, hmap.res_m)
    nz = 1.0 / np.sqrt(1.0 + gx * gx + gy * gy)
    shade = np.clip(1.0 + 1.6 * (-0.55 * gx + 0.45 * gy) * nz, 0.55, 1.3).astype(np.float32)
    h, w = tex.shape[:2]
    for r0 in range(0, h, 1024):
        r1 = min(h, r0 + 1024)
        rows = (np.arange(r0, r1, dtype=np.float32) / hmap.k)[:, None]
        cols = (np.arange(w, dtype=np.float32) / hmap.k)[None, :]
        s = cv2.remap(shade, np.broadcast_to(cols, (r1 - r0, w)).copy(), np.broadcast_to(rows, (r1 - r0, w)).copy(),
                      cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        tex[r0:r1] = np.clip(tex[r0:r1] * s[:, :, None], 0, 255).astype(np.uint8)


def _attitude_matrix(heading_deg, pitch_deg, roll_deg) -> np.ndarray:
    """3x3: rig vector -> local ENU (level = Ry(pitch) Rx(roll) rig, then the heading)."""
    p, r, h = math.radians(pitch_deg), math.radians(roll_deg), math.radians(heading_deg)
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    rh = np.array([[math.sin(h), -math.cos(h), 0], [math.cos(h), math.sin(h), 0], [0, 0, 1]])
    return rh @ ry @ rx


class TerrainView:
    """Per-camera arrays for frames over terrain: every pixel's rig ray (full resolution and every 4th), and
    its panorama look-up. Per frame: rays marched against the height map (geometric steps, then regula falsi),
    their lengths interpolated to full resolution, ground texture or panorama sampled with one remap."""

    def __init__(self, cam, tx: SceneTextures, hmap: HeightMap):
        self.cam, self.hmap = cam, hmap
        W, H = cam.model.width, cam.model.height
        self.width, self.height = W, H
        uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        d = self._rays(np.stack([uu, vv], axis=-1).reshape(-1, 2))
        self.d = [d[:, i].astype(np.float32).reshape(H, W) for i in range(3)]
        lu = np.arange(W // LOWRES) * LOWRES + (LOWRES - 1) / 2.0
        lv = np.arange(H // LOWRES) * LOWRES + (LOWRES - 1) / 2.0
        LU, LV = np.meshgrid(lu, lv)
        self.low_shape = LU.shape
        self.d_low = self._rays(np.stack([LU, LV], axis=-1).reshape(-1, 2))
        self.px_rad = float(np.radians(cam.model.hfov_deg) / W) if hasattr(cam.model, "hfov_deg") else 1.0 / 1000
        az = np.arctan2(d[:, 1], d[:, 0])
        el = np.degrees(np.arcsin(np.clip(d[:, 2], -1, 1)))
        ppd = PANO_PX_PER_DEG
        self.az_col = (np.mod(-np.degrees(az), 360.0) * ppd).astype(np.float32).reshape(H, W)
        self.pano_row = (tx.pano_y0 + (PANO_EL_TOP_DEG - el) * ppd).astype(np.float32).reshape(H, W)
        self.cos_az = (np.cos(az) * ppd).astype(np.float32).reshape(H, W)  # pano rows per degree of pitch
        self.sin_az = (np.sin(az) * ppd).astype(np.float32).reshape(H, W)
        self.flat = CameraView(cam, tx)  # haze colour, car mask

    def _rays(self, uv):
        ray, _ = self.cam.model.unproject(uv)
        d = ray @ np.asarray(self.cam.R_cam2rig).T
        return np.nan_to_num(d / np.linalg.norm(d, axis=1, keepdims=True), nan=0.0)

    def _march(self, tx: SceneTextures, c, D):
        """Ray lengths to the first terrain hit (SKY_T where none within MAX_GROUND_M) of rays c + t D."""
        f, hm = tx.frame, self.hmap
        ct, st = math.cos(f.theta), math.sin(f.theta)

        def height_minus(t, idx):
            e = c[0] + t * D[idx, 0]
            n = c[1] + t * D[idx, 1]
            col = ((e - f.e0) * ct + (n - f.n0) * st - f.a_min) / f.res
            row = (f.b_max - (-(e - f.e0) * st + (n - f.n0) * ct)) / f.res
            return c[2] + t * D[idx, 2] - hm.sample(col, row)

        out = np.full(len(D), SKY_T)
        idx = np.flatnonzero(D[:, 2] < (hm.z_max + 1.0 - c[2]) / 5.0 + 0.2)  # the rest climb above every hill
        t0 = np.full(idx.size, 0.3)
        f0 = height_minus(t0, idx)
        t = 0.3
        while idx.size and t < MAX_GROUND_M:
            t = min(t * 1.2 + 0.05, MAX_GROUND_M)
            t1 = np.full(idx.size, t)
            f1 = height_minus(t1, idx)
            hit = f1 <= 0
            if hit.any():
                a, b, fa, fb, ih = t0[hit], t1[hit], f0[hit], f1[hit], idx[hit]
                for _ in range(4):  # regula falsi on the bracket
                    m = b - fb * (b - a) / np.where(fb - fa == 0, -1e-9, fb - fa)
                    fm = height_minus(m, ih)
                    left = fm > 0
                    a, fa = np.where(left, m, a), np.where(left, fm, fa)
                    b, fb = np.where(left, b, m), np.where(left, fb, fm)
                out[ih] = np.where(np.abs(fa) < np.abs(fb), a, b)
            keep = ~hit & (c[2] + t1 * D[idx, 2] > -50.0)
            idx, t0, f0 = idx[keep], t1[keep], f1[keep]
        return out

    def background(self, tx: SceneTextures, e, n, z, heading_deg, pitch_deg, roll_deg):
        """(BGR image, per-pixel ray length to the ground in m, inf for the sky)."""
        R = _attitude_matrix(heading_deg, pitch_deg, roll_deg)
        c = np.array([e, n, z]) + R @ np.asarray(self.cam.t_rig_m, float)
        D = self.d_low @ R.T
        t_low = self._march(tx, c, D).reshape(self.low_shape).astype(np.float32)
        H, W = self.height, self.width
        lo_w, lo_h = self.low_shape[1] * LOWRES, self.low_shape[0] * LOWRES
        t_full = np.full((H, W), SKY_T, np.float32)
        t_full[:lo_h, :lo_w] = cv2.resize(t_low, (lo_w, lo_h), interpolation=cv2.INTER_LINEAR)
        sky = t_full > 0.5 * SKY_T
        # pyramid level from the ground footprint (per low-res ray), nearest-upsampled
        graze = np.maximum(np.abs(D[:, 2]), 0.03).reshape(self.low_shape)
        g = t_low * (1.0 / 1000.0) / np.sqrt(graze)
        lev_low = np.clip(np.floor(np.log2(np.maximum(g, 1e-9) / tx.frame.res) + 0.7), 0, N_LEVELS - 1)
        lev = np.zeros((H, W), np.uint8)
        lev[:lo_h, :lo_w] = cv2.resize(lev_low.astype(np.uint8), (lo_w, lo_h), interpolation=cv2.INTER_NEAREST)
        col, row = self._ground_coords(tx, R, c, t_full, lev)
        hshift = (heading_deg % 360.0) * PANO_PX_PER_DEG
        scol = self.az_col + np.float32(hshift)
        srow = self.pano_row + self.cos_az * np.float32(pitch_deg) - self.sin_az * np.float32(roll_deg)
        np.clip(srow, tx.pano_y0, tx.pano_y0 + tx.pano_shape[0] - 1, out=srow)
        np.copyto(col, scol, where=sky)
        np.copyto(row, srow, where=sky)
        img = cv2.remap(tx.atlas, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        hz = np.where(t_low > 0.5 * SKY_T, 0.0, 0.82 * (1.0 - np.exp(-t_low / 700.0))).astype(np.float32)
        haze = np.zeros((H, W), np.float32)
        haze[:lo_h, :lo_w] = cv2.resize(hz, (lo_w, lo_h))
        img = cv2.blendLinear(img, self.flat.haze_img, 1.0 - haze, haze)
        return img, np.where(sky, np.inf, t_full)

    def _ground_coords(self, tx: SceneTextures, R, c, t_full, lev):
        """Atlas (col, row) of each pixel's ground point c + t d at its pyramid level."""
        f = tx.frame
        ct, st = math.cos(f.theta), math.sin(f.theta)
        # texture column / row are affine in (e, n): col = (A . (e, n) + a0) / res, row = (b_max - B . (e, n)) / res
        A = np.array([ct, st]) / f.res
        Bv = np.array([-st, ct]) / f.res
        ca = A @ (c[:2] - [f.e0, f.n0]) - f.a_min / f.res
        cb = f.b_max / f.res - Bv @ (c[:2] - [f.e0, f.n0])
        ga = (A[0] * R[0] + A[1] * R[1]).astype(np.float32)  # d(col)/dt per rig direction component
        gb = (Bv[0] * R[0] + Bv[1] * R[1]).astype(np.float32)
        dcol = self.d[0] * ga[0] + self.d[1] * ga[1] + self.d[2] * ga[2]
        drow = self.d[0] * gb[0] + self.d[1] * gb[1] + self.d[2] * gb[2]
        scale = np.array([0.5**k for k in range(N_LEVELS)], np.float32)[lev]
        y0 = np.array([r[0] for r in tx.level_rows], np.float32)[lev]
        lh = np.array([r[1] for r in tx.level_rows], np.float32)[lev]
        lw = np.array([r[2] for r in tx.level_rows], np.float32)[lev]
        col = (np.float32(ca) + t_full * dcol) * scale
        row = (np.float32(cb) - t_full * drow) * scale
        np.clip(col, 0, lw - 1, out=col)
        np.clip(row, 0, lh - 1, out=row)
        row += y0
        return col, row
