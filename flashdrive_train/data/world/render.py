"""A small vectorised pinhole renderer for the synthetic driving world.

The world is flat (z = 0). Every camera sits at the ego position at ``camera_height_m`` with zero
pitch and roll, so ground pixels are a fixed set of rays per camera: each frame only moves them by
the ego pose and looks their road coordinates (s along the centreline, d to the left) up. Objects
are boxes drawn far to near as anti-aliased rectangles, so apparent sizes change continuously with
distance (closing speed is visible across frames). Cues the tiny model must read at 64x64 (traffic
light colour, brake lamps, pedestrians, car bodies) are clamped to a minimum pixel size, a stylised
stand-in for a high-resolution camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .lights import LightState
from .road import RoadGeometry

# ---------------------------------------------------------------------------------------------
# cameras and render settings


@dataclass(frozen=True)
class CameraSpec:
    """One view: PhysicalAI-AV feature name, yaw offset from the ego heading (left positive) and FOV."""

    name: str
    yaw_deg: float
    hfov_deg: float


# The four views Alpamayo uses, in its camera-index order. The cross cameras look 60 degrees to the
# side (their 120-degree FOV still overlaps the front view), the tele camera is narrow.
DEFAULT_CAMERAS: tuple[CameraSpec, ...] = (
    CameraSpec("camera_cross_left_120fov", 60.0, 120.0),
    CameraSpec("camera_front_wide_120fov", 0.0, 120.0),
    CameraSpec("camera_cross_right_120fov", -60.0, 120.0),
    CameraSpec("camera_front_tele_30fov", 0.0, 30.0),
)


@dataclass
class RenderConfig:
    camera_height_m: float = 1.6
    near_m: float = 0.3
    max_ground_distance_m: float = 200.0
    max_object_distance_m: float = 160.0
    fog_distance_m: float = 220.0
    marking_width_m: float = 0.15
    dash_length_m: float = 3.0
    dash_period_m: float = 9.0
    stop_line_width_m: float = 0.5
    crosswalk_depth_m: float = 3.0
    crosswalk_stripe_m: float = 0.6
    grass_checker_m: float = 6.0  # ground texture: gives motion parallax in every view
    grass_checker_contrast: float = 12.0
    light_radius_m: float = 0.35
    # The light colour and brake lamps must stay readable at 64x64, and not only to the vision tower:
    # the decoder has to single the cue out among the image tokens. At 4 px (3 px lamps) a cue covers
    # about a fifth of a 16x16 px image token, like a high-resolution camera's view of the head.
    min_light_radius_px: float = 4.0
    brake_lamp_size_m: float = 0.35
    min_brake_lamp_px: float = 3.0
    min_line_px: float = 0.9
    min_object_px: float = 1.0
    min_pedestrian_px: float = 3.0  # a 0.5 m pedestrian is 1 px in the wide cameras at 20 m: too thin to read


# colours (RGB, 0-255): signal colours are saturated and used nowhere else
SKY_TOP = np.array([120.0, 160.0, 215.0])
SKY_HORIZON = np.array([200.0, 214.0, 230.0])
HAZE = np.array([192.0, 202.0, 212.0])
GRASS = np.array([92.0, 118.0, 68.0])
ASPHALT = np.array([82.0, 82.0, 88.0])
MARKING = np.array([236.0, 236.0, 236.0])
LIGHT_COLOURS = {
    LightState.GREEN: np.array([40.0, 235.0, 90.0]),
    LightState.YELLOW: np.array([250.0, 205.0, 15.0]),
    LightState.RED: np.array([245.0, 25.0, 25.0]),
}
BRAKE_LAMP = np.array([255.0, 30.0, 30.0])
WINDOW_SHADE = 0.45

# object kinds
KIND_PLAIN, KIND_CAR, KIND_SIGNAL, KIND_PEDESTRIAN = 0, 1, 2, 3


# ---------------------------------------------------------------------------------------------
# objects


@dataclass
class FrameObjects:
    """The boxes in view at one instant (world frame). ``state``: brake lamps on (cars), the
    ``LightState`` (signals), unused otherwise."""

    xy: np.ndarray  # [n, 2] box centre on the ground
    z0: np.ndarray  # [n] bottom height
    size: np.ndarray  # [n, 3] length (along yaw), width, height
    yaw: np.ndarray  # [n]
    colour: np.ndarray  # [n, 3]
    kind: np.ndarray  # [n] int
    state: np.ndarray  # [n] int


def _box_corners(obj: FrameObjects) -> np.ndarray:
    """[n, 8, 3] world corners of every box."""
    sx = np.array([1, 1, 1, 1, -1, -1, -1, -1], dtype=np.float64) * 0.5
    sy = np.array([1, 1, -1, -1, 1, 1, -1, -1], dtype=np.float64) * 0.5
    sz = np.array([0, 1, 0, 1, 0, 1, 0, 1], dtype=np.float64)
    lx = obj.size[:, 0:1] * sx
    ly = obj.size[:, 1:2] * sy
    c, s = np.cos(obj.yaw)[:, None], np.sin(obj.yaw)[:, None]
    x = obj.xy[:, 0:1] + c * lx - s * ly
    y = obj.xy[:, 1:2] + s * lx + c * ly
    z = obj.z0[:, None] + obj.size[:, 2:3] * sz
    return np.stack([x, y, z], axis=-1)


# the 12 edges of a box, as corner index pairs (see _box_corners' ordering)
_EDGES = np.array(
    [[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5], [2, 6], [3, 7]]
)


class Camera:
    """A zero-pitch pinhole camera: intrinsics and the ground rays of its lower half."""

    def __init__(self, spec: CameraSpec, height: int, width: int, rcfg: RenderConfig):
        self.spec = spec
        self.h, self.w = height, width
        self.yaw = math.radians(spec.yaw_deg)
        self.fx = 0.5 * width / math.tan(0.5 * math.radians(spec.hfov_deg))
        self.fy = self.fx  # square pixels
        self.cx, self.cy = 0.5 * (width - 1), 0.5 * (height - 1)
        self.cam_h = rcfg.camera_height_m
        vv, uu = np.mgrid[0:height, 0:width]
        depth = np.where(vv > self.cy + 1e-6, self.cam_h * self.fy / np.maximum(vv - self.cy, 1e-6), np.inf)
        # beyond max_ground_distance the ground is plain haze (painted into the background once)
        ground = depth <= rcfg.max_ground_distance_m
        self.ground_flat = np.flatnonzero(ground.ravel())
        z = depth.ravel()[self.ground_flat]
        xr = (uu.ravel()[self.ground_flat] - self.cx) * z / self.fx
        # ground points in the ego frame (x forward, y left) for ego yaw 0
        cy_, sy_ = math.cos(self.yaw), math.sin(self.yaw)
        self.ground_ego = np.stack([z * cy_ + xr * sy_, z * sy_ - xr * cy_], axis=-1)
        self.ground_depth = z
        self.lat_m_per_px = z / self.fx  # ground footprint of one pixel, across and along the view
        self.depth_m_per_px = z * z / (self.fy * self.cam_h)
        frac = (vv[:, 0] / max(height - 1, 1))[:, None]
        sky = SKY_TOP + (SKY_HORIZON - SKY_TOP) * np.clip(frac / max(self.cy / (height - 1), 1e-6), 0, 1)
        sky = np.broadcast_to(sky[:, None, :], (height, width, 3)).astype(np.float32).copy()
        sky[np.isfinite(depth)] = HAZE  # ground too far to draw
        self.sky = sky

    def to_camera(self, pts: np.ndarray, ego_xy: np.ndarray, ego_yaw: float) -> np.ndarray:
        """World points [..., 3] -> camera coordinates [..., 3] (x right, y down, z forward)."""
        phi = ego_yaw + self.yaw
        f = np.array([math.cos(phi), math.sin(phi)])
        r = np.array([math.sin(phi), -math.cos(phi)])
        rel = pts[..., :2] - ego_xy
        return np.stack([rel @ r, self.cam_h - pts[..., 2], rel @ f], axis=-1)


# ---------------------------------------------------------------------------------------------
# drawing primitives (float32 images, in place)


def fill_disc(img: np.ndarray, u: float, v: float, r: float, colour: np.ndarray) -> None:
    """Anti-aliased disc of radius r pixels."""
    h, w = img.shape[:2]
    i0, i1 = max(math.floor(v - r - 1), 0), min(math.ceil(v + r + 2), h)
    j0, j1 = max(math.floor(u - r - 1), 0), min(math.ceil(u + r + 2), w)
    if i1 <= i0 or j1 <= j0:
        return
    yy, xx = np.mgrid[i0:i1, j0:j1].astype(np.float32)
    a = np.clip(r + 0.5 - np.hypot(xx - u, yy - v), 0.0, 1.0)[..., None]
    region = img[i0:i1, j0:j1]
    region += a * (colour.astype(np.float32) - region)


# ---------------------------------------------------------------------------------------------
# ground


def _ground_colours(
    road: RoadGeometry, rays: _GroundRays, s: np.ndarray, d: np.ndarray, rcfg: RenderConfig
) -> np.ndarray:
    """Colour [P, 3] of the ground pixels at road coordinates (s, d), all cameras at once."""
    z, lat_px, depth_px = rays.depth, rays.lat_m_per_px, rays.depth_m_per_px
    on_road = (d > road.right_edge) & (d < road.left_edge)
    checker = ((np.floor(s / rcfg.grass_checker_m) + np.floor(d / rcfg.grass_checker_m)) % 2) * 2 - 1
    fade = np.exp(-z / 40.0)  # the checker would alias far away
    grass = GRASS[None, :] + (rcfg.grass_checker_contrast * checker * fade)[:, None]
    col = np.where(on_road[:, None], ASPHALT[None, :], grass)

    # markings keep at least ~one pixel of width so they never vanish at distance
    half = np.maximum(0.5 * rcfg.marking_width_m, 0.5 * rcfg.min_line_px * lat_px)
    paint = np.zeros_like(d, dtype=np.float32)
    for edge in (road.right_edge, road.left_edge):
        paint = np.maximum(paint, (np.abs(d - edge) < half).astype(np.float32))
    dashed = (np.mod(s, rcfg.dash_period_m) < rcfg.dash_length_m).astype(np.float32)
    dashed = np.where(depth_px > rcfg.dash_length_m, 0.4, dashed)  # dashes blur into a faint line
    for k in range(1, road.num_lanes):
        b = (k - 0.5) * road.lane_width
        paint = np.maximum(paint, (np.abs(d - b) < half) * dashed)
    half_s = np.maximum(0.5 * rcfg.stop_line_width_m, 0.5 * rcfg.min_line_px * depth_px)
    s_lo, s_hi = s.min() - 1.0, s.max() + 1.0
    for sl in road.stop_lines[(road.stop_lines > s_lo) & (road.stop_lines < s_hi)]:
        paint = np.maximum(paint, ((np.abs(s - sl) < half_s) & on_road).astype(np.float32))
    for sc in road.crosswalks[(road.crosswalks > s_lo - rcfg.crosswalk_depth_m) & (road.crosswalks < s_hi)]:
        inside = (s > sc) & (s < sc + rcfg.crosswalk_depth_m) & on_road
        stripes = (np.floor(d / rcfg.crosswalk_stripe_m) % 2 == 0) & (depth_px < rcfg.crosswalk_stripe_m)
        paint = np.maximum(paint, (inside & stripes).astype(np.float32) + (inside & ~stripes) * 0.35)
    col = col + paint[:, None] * (MARKING[None, :] - col)

    fog = 1.0 - np.exp(-z / rcfg.fog_distance_m)
    col = col + fog[:, None] * (HAZE[None, :] - col)
    return col.astype(np.float32)


# ---------------------------------------------------------------------------------------------
# objects


def _project_boxes(
    cam: Camera, obj: FrameObjects, ego_xy: np.ndarray, ego_yaw: float, near: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Screen bounding rectangles [n, 4] (u0, u1, v0, v1) of the part of each box in front of the
    near plane, whether any of it is, and the camera-space depth of each box centre."""
    pc = cam.to_camera(_box_corners(obj), ego_xy, ego_yaw)  # [n, 8, 3]
    a, b = pc[:, _EDGES[:, 0]], pc[:, _EDGES[:, 1]]  # [n, 12, 3]
    straddle = (a[..., 2] - near) * (b[..., 2] - near) < 0
    t = np.where(straddle, (near - a[..., 2]) / np.where(straddle, b[..., 2] - a[..., 2], 1.0), 0.0)
    cut = a + t[..., None] * (b - a)
    pts = np.concatenate([pc, cut], axis=1)  # [n, 20, 3]
    valid = np.concatenate([pc[..., 2] >= near, straddle], axis=1)
    zc = np.maximum(pts[..., 2], near)
    u = cam.cx + cam.fx * pts[..., 0] / zc
    v = cam.cy + cam.fy * pts[..., 1] / zc
    big = 1e9
    rect = np.stack(
        [
            np.where(valid, u, big).min(1),
            np.where(valid, u, -big).max(1),
            np.where(valid, v, big).min(1),
            np.where(valid, v, -big).max(1),
        ],
        axis=-1,
    )
    centre = cam.to_camera(
        np.concatenate([obj.xy, (obj.z0 + 0.5 * obj.size[:, 2])[:, None]], -1), ego_xy, ego_yaw
    )
    return rect, valid.any(1), centre[:, 2]


def _grow(lo: np.ndarray, hi: np.ndarray, minimum: float) -> tuple[np.ndarray, np.ndarray]:
    """Widen spans narrower than ``minimum`` pixels about their middle."""
    mid, half = 0.5 * (lo + hi), 0.5 * np.maximum(hi - lo, minimum)
    return mid - half, mid + half


def _coverages(lo: np.ndarray, hi: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-pixel coverage [m, n] of m continuous spans (pixel j spans [j-0.5, j+0.5]) and the
    first/last+1 pixel each touches."""
    j = np.arange(n, dtype=np.float32)[None, :]
    cov = np.clip(np.minimum(hi[:, None], j + 0.5) - np.maximum(lo[:, None], j - 0.5), 0.0, 1.0)
    first = np.clip(np.floor(lo + 0.5), 0, n).astype(np.int64)
    last = np.clip(np.ceil(hi + 0.5), 0, n).astype(np.int64)
    return cov.astype(np.float32), first, last


def _blend(
    img: np.ndarray, cy: np.ndarray, cx: np.ndarray, i0: int, i1: int, j0: int, j1: int, colour: np.ndarray
) -> None:
    if i1 <= i0 or j1 <= j0:
        return
    a = (cy[i0:i1, None] * cx[None, j0:j1])[..., None]
    region = img[i0:i1, j0:j1]
    region += a * (colour - region)


def _draw_objects(
    img: np.ndarray, cam: Camera, obj: FrameObjects, ego_xy: np.ndarray, ego_yaw: float, rcfg: RenderConfig
) -> None:
    if len(obj.kind) == 0:
        return
    rect, ok, depth = _project_boxes(cam, obj, ego_xy, ego_yaw, rcfg.near_m)
    h, w = img.shape[:2]
    ok &= (rect[:, 1] > -0.5) & (rect[:, 0] < w - 0.5) & (rect[:, 3] > -0.5) & (rect[:, 2] < h - 0.5)
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return
    idx = idx[np.argsort(-depth[idx], kind="stable")]  # painter's order: far to near
    rect = np.clip(rect[idx], -2.0 * max(h, w), 3.0 * max(h, w))
    min_px = np.where(obj.kind[idx] == KIND_PEDESTRIAN, rcfg.min_pedestrian_px, rcfg.min_object_px)
    u0, u1 = _grow(rect[:, 0], rect[:, 1], min_px)
    v0, v1 = _grow(rect[:, 2], rect[:, 3], min_px)
    # windows: the upper part of a car body, darker, so a car reads as a car
    inset = 0.12 * (u1 - u0)
    lamps, lamp_owner = _brake_lamp_rects(cam, obj, idx, ego_xy, ego_yaw, rcfg)
    m = len(idx)
    cx, jx0, jx1 = _coverages(
        np.concatenate([u0, u0 + inset, lamps[:, 0]]), np.concatenate([u1, u1 - inset, lamps[:, 1]]), w
    )
    cy, iy0, iy1 = _coverages(
        np.concatenate([v0, v0, lamps[:, 2]]), np.concatenate([v1, v0 + 0.4 * (v1 - v0), lamps[:, 3]]), h
    )
    lamp_rows: list[list[int]] = [[] for _ in range(m)]
    for q, owner in enumerate(lamp_owner):
        lamp_rows[owner].append(2 * m + q)
    colours = obj.colour[idx].astype(np.float32)
    kinds = obj.kind[idx]
    for r, i in enumerate(idx):
        _blend(img, cy[r], cx[r], iy0[r], iy1[r], jx0[r], jx1[r], colours[r])
        if kinds[r] == KIND_CAR:
            _blend(
                img,
                cy[m + r],
                cx[m + r],
                iy0[m + r],
                iy1[m + r],
                jx0[m + r],
                jx1[m + r],
                colours[r] * WINDOW_SHADE,
            )
            for q in lamp_rows[r]:
                _blend(img, cy[q], cx[q], iy0[q], iy1[q], jx0[q], jx1[q], BRAKE_LAMP)
        elif kinds[r] == KIND_SIGNAL:
            zc = max(depth[i], rcfg.near_m)
            rad = max(rcfg.light_radius_m * cam.fx / zc, rcfg.min_light_radius_px)
            fill_disc(
                img,
                0.5 * (u0[r] + u1[r]),
                0.5 * (v0[r] + v1[r]),
                rad,
                LIGHT_COLOURS[LightState(obj.state[i])],
            )


def _brake_lamp_rects(
    cam: Camera, obj: FrameObjects, idx: np.ndarray, ego_xy: np.ndarray, ego_yaw: float, rcfg: RenderConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Screen squares [k, 4] of the two rear lamps of each braking car in ``idx`` whose rear faces
    the camera, and the row in ``idx`` each belongs to."""
    sel = np.flatnonzero((obj.kind[idx] == KIND_CAR) & (obj.state[idx] != 0))
    if len(sel) == 0:
        return np.zeros((0, 4)), np.zeros(0, dtype=np.int64)
    i = idx[sel]
    length, width, height = obj.size[i, 0], obj.size[i, 1], obj.size[i, 2]
    fwd = np.stack([np.cos(obj.yaw[i]), np.sin(obj.yaw[i])], -1)
    side = np.stack([-fwd[:, 1], fwd[:, 0]], -1)
    rear = obj.xy[i] - 0.5 * length[:, None] * fwd
    facing = ((np.asarray(ego_xy) - rear) * -fwd).sum(-1) > 0
    z = (obj.z0[i] + 0.6 * height)[:, None]
    lamps = np.stack(
        [np.concatenate([rear + sgn * 0.35 * width[:, None] * side, z], -1) for sgn in (1.0, -1.0)], 1
    )
    pc = cam.to_camera(lamps, ego_xy, ego_yaw).reshape(-1, 3)  # [2k, 3]
    owner = np.repeat(sel, 2)
    good = np.repeat(facing, 2) & (pc[:, 2] >= rcfg.near_m)
    pc, owner = pc[good], owner[good]
    u = cam.cx + cam.fx * pc[:, 0] / pc[:, 2]
    v = cam.cy + cam.fy * pc[:, 1] / pc[:, 2]
    half = 0.5 * np.maximum(rcfg.brake_lamp_size_m * cam.fx / pc[:, 2], rcfg.min_brake_lamp_px)
    return np.stack([u - half, u + half, v - half, v + half], -1), owner


# ---------------------------------------------------------------------------------------------
# frames


class _GroundRays:
    """The ground rays of several cameras, concatenated so each frame shades them in one pass."""

    def __init__(self, cameras: list[Camera]):
        self.ego = np.concatenate([c.ground_ego for c in cameras])
        self.depth = np.concatenate([c.ground_depth for c in cameras])
        self.lat_m_per_px = np.concatenate([c.lat_m_per_px for c in cameras])
        self.depth_m_per_px = np.concatenate([c.depth_m_per_px for c in cameras])
        self.bounds = np.cumsum([0] + [len(c.ground_flat) for c in cameras])


def render_frames(
    road: RoadGeometry,
    cameras: list[Camera],
    ego_xy: np.ndarray,
    ego_yaw: np.ndarray,
    ego_s: np.ndarray,
    objects: list[FrameObjects],
    rcfg: RenderConfig,
) -> list[np.ndarray]:
    """Render every camera at every timestep. Returns one uint8 [T, H, W, 3] array per camera."""
    t_count = len(ego_yaw)
    out = [np.empty((t_count, c.h, c.w, 3), dtype=np.uint8) for c in cameras]
    rays = _GroundRays(cameras)
    for t in range(t_count):
        c, s = math.cos(ego_yaw[t]), math.sin(ego_yaw[t])
        pts = rays.ego @ np.array([[c, s], [-s, c]]) + ego_xy[t]
        gs, gd = road.project(pts, float(ego_s[t]))
        colours = _ground_colours(road, rays, gs, gd, rcfg)
        for k, cam in enumerate(cameras):
            img = cam.sky.copy()
            img.reshape(-1, 3)[cam.ground_flat] = colours[rays.bounds[k] : rays.bounds[k + 1]]
            _draw_objects(img, cam, objects[t], ego_xy[t], float(ego_yaw[t]), rcfg)
            out[k][t] = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    return out
