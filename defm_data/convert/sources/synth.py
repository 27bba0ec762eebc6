"""A procedural depth renderer: analytic ray casting of simple scenes at three metric regimes.

Each frame shows one *dominant* object (its shape is the frame's class) plus smaller distractors, on a floor
(and walls for rooms). Shapes differ in geometry only, so the class is learnable from depth alone:

    0 sphere  1 cube  2 cylinder  3 cone  4 pyramid  5 octahedron  6 prism  7 capsule  8 tetrahedron

Regimes (metres): tabletop ≈ 0.2–1.5, rooms ≈ 1–10, outdoor ≈ 5–100 (sky is invalid). Depth is planar z of a
pinhole camera (rays with z = 1 in the camera frame, so the ray parameter *is* planar depth).
The per-pixel class map uses 0 = background (floor, walls, ground), 1 + shape id for objects, 255 = no depth.
Everything is a pure function of (seed, regime, index).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SHAPES = ("sphere", "cube", "cylinder", "cone", "pyramid", "octahedron", "prism", "capsule", "tetrahedron")
REGIMES = ("tabletop", "rooms", "outdoor")
SEG_CLASSES = ("background",) + SHAPES
SEG_IGNORE = 255
INF = np.float32(np.inf)


@dataclass(frozen=True)
class Regime:
    cam_height: tuple[float, float]
    pitch_deg: tuple[float, float]
    obj_dist: tuple[float, float]  # distance of the dominant object from the camera
    obj_size: tuple[float, float]  # dominant object's radius-like size
    room: tuple[float, float] | None  # room half-width / depth range (None: open ground)
    max_depth: float
    noise_sigma: float  # relative model, see _sensor_noise


REGIME_PARAMS = {
    "tabletop": Regime((0.3, 0.6), (40, 65), (0.2, 0.8), (0.05, 0.1), None, 1.5, 1.0),
    "rooms": Regime((1.0, 1.8), (5, 25), (1.8, 4.5), (0.25, 0.6), (2.5, 9.0), 10.0, 1.0),
    "outdoor": Regime((1.5, 3.0), (0, 8), (12.0, 45.0), (2.0, 6.0), None, 100.0, 0.5),
}


def _convex_planes(shape: str) -> np.ndarray:
    """Half-spaces n·x <= d of unit-sized convex polyhedra (local frame, y up, resting on y = -1)."""
    if shape == "cube":
        n = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
        return np.c_[n, np.ones(6)]
    if shape == "pyramid":  # square base at y=-1, apex at y=1
        s = 1 / np.sqrt(5)
        n = np.array([[2 * s, s, 0], [-2 * s, s, 0], [0, s, 2 * s], [0, s, -2 * s], [0, -1, 0]])
        return np.c_[n, [s, s, s, s, 1]]
    if shape == "octahedron":
        n = np.array([[a, b, c] for a in (1, -1) for b in (1, -1) for c in (1, -1)], float) / np.sqrt(3)
        return np.c_[n, np.full(8, 1 / np.sqrt(3))]
    if shape == "prism":  # triangular prism along z
        n = np.array([[0.8660254, 0.5, 0], [-0.8660254, 0.5, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])
        return np.c_[n, [0.5, 0.5, 1, 1, 1]]
    if shape == "tetrahedron":
        # regular tetrahedron, shifted down so its base rests on y = -1 like the other shapes
        v = np.array([[0, 1, 0], [0.9428, -1 / 3, 0], [-0.4714, -1 / 3, 0.8165], [-0.4714, -1 / 3, -0.8165]])
        v[:, 1] -= 2 / 3
        planes = []
        for i in range(4):
            a, b, c = (v[j] for j in range(4) if j != i)
            n = np.cross(b - a, c - a)
            n /= np.linalg.norm(n)
            d = n @ a
            if n @ v[i] > d:
                n, d = -n, -d
            planes.append([*n, d])
        return np.array(planes)
    raise KeyError(shape)


def _hit_convex(o: np.ndarray, d: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """Entry t of rays o + t·d (o: (3,), d: (N,3)) into the convex polyhedron; inf where missed."""
    n, dist = planes[:, :3], planes[:, 3]
    denom = d @ n.T  # (N, P)
    num = dist - o @ n.T  # (P,)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = num / denom
    enter = np.where(denom < 0, t, -np.inf).max(axis=1)
    exit_ = np.where(denom > 0, t, np.inf).min(axis=1)
    outside_parallel = ((denom == 0) & (num < 0)).any(axis=1)
    hit = (enter <= exit_) & (exit_ > 0) & ~outside_parallel
    return np.where(hit, np.maximum(enter, 0), np.inf)


def _hit_sphere(o: np.ndarray, d: np.ndarray, c: np.ndarray, r: float) -> np.ndarray:
    oc = o - c
    a = (d * d).sum(1)
    b = 2 * (d @ oc)
    cc = oc @ oc - r * r
    disc = b * b - 4 * a * cc
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / (2 * a)
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def _hit_cylinder(o: np.ndarray, d: np.ndarray, r: float, h: float, cone: bool = False) -> np.ndarray:
    """Vertical cylinder (or cone with apex at y=h) of radius r over y ∈ [-h, h], with caps."""
    ox, oy, oz = o
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    if cone:
        # x² + z² = (r·(h − y)/(2h))²
        k = r / (2 * h)
        a = dx * dx + dz * dz - (k * dy) ** 2
        b = 2 * (ox * dx + oz * dz) + 2 * k * k * (h - oy) * dy
        c = ox * ox + oz * oz - (k * (h - oy)) ** 2
    else:
        a = dx * dx + dz * dz
        b = 2 * (ox * dx + oz * dz)
        c = np.full_like(a, ox * ox + oz * oz - r * r)
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        sq = np.sqrt(disc)
        ts = np.stack([(-b - sq) / (2 * a), (-b + sq) / (2 * a)])
    y = oy + ts * dy
    ok = (disc >= 0) & (ts > 0) & (y >= -h) & (y <= h)
    t_side = np.where(ok, ts, np.inf).min(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_cap = (-h - oy) / dy  # bottom cap (the cone has only this one)
        px, pz = ox + t_cap * dx, oz + t_cap * dz
        cap = np.where((t_cap > 0) & (px * px + pz * pz <= r * r), t_cap, np.inf)
        if not cone:
            t_top = (h - oy) / dy
            qx, qz = ox + t_top * dx, oz + t_top * dz
            cap = np.minimum(cap, np.where((t_top > 0) & (qx * qx + qz * qz <= r * r), t_top, np.inf))
    return np.minimum(t_side, cap)


def _hit_shape(shape: str, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Unit-sized shapes in their local frame (extent about [-1, 1]³, resting on y = -1)."""
    if shape == "sphere":
        return _hit_sphere(o, d, np.zeros(3), 1.0)
    if shape == "cylinder":
        return _hit_cylinder(o, d, 0.8, 1.0)
    if shape == "cone":
        return _hit_cylinder(o, d, 1.0, 1.0, cone=True)
    if shape == "capsule":
        body = _hit_cylinder(o, d, 0.55, 0.45)
        top = _hit_sphere(o, d, np.array([0, 0.45, 0.0]), 0.55)
        bottom = _hit_sphere(o, d, np.array([0, -0.45, 0.0]), 0.55)
        return np.minimum(body, np.minimum(top, bottom))
    return _hit_convex(o, d, _convex_planes(shape))


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


@dataclass
class Frame:
    depth: np.ndarray  # float32 metres, 0 = invalid
    seg: np.ndarray  # uint8 class map
    label: int
    fx: float
    fy: float
    cx: float
    cy: float


def render(seed: int, regime: str, index: int, *, width: int = 160, height: int = 128, hfov_deg: float = 70.0,
           artifacts: bool = True, label: int | None = None) -> Frame:
    if regime not in REGIME_PARAMS:
        raise ValueError(f"unknown regime {regime!r}; expected one of {REGIMES}")
    p = REGIME_PARAMS[regime]
    rng = np.random.default_rng([seed, REGIMES.index(regime), index])
    label = int(rng.integers(len(SHAPES))) if label is None else label
    fx = fy = (width / 2) / np.tan(np.radians(hfov_deg) / 2)
    cx, cy = (width - 1) / 2, (height - 1) / 2
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    # camera frame: x right, y down, z forward; rays scaled so z_cam = 1 → ray parameter = planar depth
    d_cam = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1).reshape(-1, 3)
    # world frame: y up. Camera pitched down by `pitch`, at height h.
    h = rng.uniform(*p.cam_height)
    pitch = np.radians(rng.uniform(*p.pitch_deg))
    # flip y (down → up), then rotate about x so that forward (0, 0, 1) becomes (0, −sin p, cos p)
    cam_to_world = _rot_x(pitch) @ np.diag([1.0, -1.0, 1.0])
    d = d_cam @ cam_to_world.T
    o = np.array([0.0, h, 0.0])
    n = d.shape[0]
    t_best = np.full(n, np.inf)
    cls = np.zeros(n, np.uint8)
    # ground / floor (y = 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(d[:, 1] < 0, -h / d[:, 1], np.inf)
    t_best = np.minimum(t_best, t_floor)
    if p.room is not None:
        half_w = rng.uniform(p.room[0] * 0.6, p.room[0])
        back = rng.uniform(max(p.obj_dist[1] + 1.5, p.room[1] * 0.6), p.room[1])
        ceiling = rng.uniform(2.4, 3.2)
        planes = [(0, half_w), (0, -half_w), (2, back), (1, ceiling)]
        for axis, pos in planes:
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (pos - o[axis]) / d[:, axis]
            t_best = np.minimum(t_best, np.where(t > 0, t, np.inf))
    # objects: the dominant one centred ahead, distractors smaller and off-centre
    forward = cam_to_world @ np.array([0.0, 0.0, 1.0])
    yaw_dir = np.arctan2(forward[0], forward[2])
    # the dominant object sits where the optical axis meets the floor (when the camera looks down enough)
    if pitch > np.radians(10):
        dist = float(np.clip(h / np.tan(pitch) * rng.uniform(0.85, 1.15), *p.obj_dist))
    else:
        dist = rng.uniform(*p.obj_dist)
    # sized relative to its distance so it fills a good part of the view (the class must be visible in a crop):
    # its width spans about 40-70 % of the image width
    size = float(np.clip(dist * rng.uniform(0.28, 0.5) * np.tan(np.radians(hfov_deg) / 2) / np.tan(np.radians(35)),
                         p.obj_size[0], p.obj_size[1] * 4))
    objects = [(label, dist, rng.uniform(-0.06, 0.06), size)]
    for _ in range(int(rng.integers(0, 2))):
        objects.append((int(rng.integers(len(SHAPES))), rng.uniform(p.obj_dist[0], p.obj_dist[1] * 1.6),
                        rng.uniform(-0.6, 0.6), rng.uniform(*p.obj_size) * rng.uniform(0.3, 0.55)))
    for shape_id, dist, angle, size in objects:
        a = yaw_dir + angle
        centre = np.array([dist * np.sin(a), size, dist * np.cos(a)])  # resting on the floor
        rot = _rot_y(rng.uniform(0, 2 * np.pi))
        stretch = np.array([1.0, rng.uniform(0.8, 1.3), 1.0]) * size
        # to the local frame: x_l = R^T (x − c) / s (per axis) — ray parameter t is unchanged
        o_l = (rot.T @ (o - centre)) / stretch
        d_l = (d @ rot) / stretch
        t = _hit_shape(SHAPES[shape_id], o_l, d_l)
        closer = t < t_best
        t_best = np.where(closer, t, t_best)
        cls = np.where(closer, np.uint8(shape_id + 1), cls)
    depth = t_best.reshape(height, width)
    seg = cls.reshape(height, width)
    depth = np.where(np.isfinite(depth) & (depth <= p.max_depth), depth, 0.0).astype(np.float32)
    if artifacts:
        depth = _sensor_noise(depth, rng, regime, fx)
    seg = np.where(depth > 0, seg, np.uint8(SEG_IGNORE)).astype(np.uint8)
    return Frame(depth, seg, label, fx, fy, cx, cy)


def _sensor_noise(depth: np.ndarray, rng: np.random.Generator, regime: str, f: float) -> np.ndarray:
    """Axial noise (Kinect-like indoors, stereo-like outdoors), edge dropout and a few random holes."""
    d = depth.copy()
    valid = d > 0
    if regime == "outdoor":
        sigma = 0.0002 * d * d  # stereo-like: σ_z ∝ z² (2 cm at 10 m, 2 m at 100 m)
    else:
        sigma = 0.0012 + 0.0019 * (d - 0.4) ** 2
    d = np.where(valid, d + rng.normal(size=d.shape) * sigma, 0.0)
    # flying pixels: drop half of the pixels at strong depth discontinuities
    gy, gx = np.gradient(np.where(valid, depth, 0.0))
    edge = np.hypot(gx, gy) > 0.2 * np.maximum(depth, 1e-3)
    d[edge & (rng.random(d.shape) < 0.5)] = 0.0
    # a few elliptical holes
    h, w = d.shape
    yy, xx = np.mgrid[0:h, 0:w]
    for _ in range(int(rng.poisson(0.8))):
        cy, cx = rng.uniform(0, h), rng.uniform(0, w)
        ry, rx = rng.uniform(2, max(2.0, h / 14)), rng.uniform(2, max(2.0, w / 14))  # tiny frames: 2 px holes
        d[((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1] = 0.0
    d[d < 0] = 0.0
    return d.astype(np.float32)
