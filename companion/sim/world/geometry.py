"""The simulated world: textured planar faces, rigid bodies that move along seeded paths, light.

Everything in world NED metres (the ground is the plane z = 0, up is -z), times in scenario seconds
``t`` (0 when the scenario starts moving).  A :class:`Face` is a planar convex polygon with a
texture mapped by an origin and two in-plane unit axes (texture pixel (s, t) lies at
``origin + s / ppm * e1 + t / ppm * e2``).  A :class:`Body` is a set of faces in its own frame
(x forward, y right, z down; origin on the ground under its centre) placed by a :class:`Path`
(position and heading as pure functions of t).  Pure data + pure functions: the renderer and the
metrics read the same geometry, so the true image box is the box of the projected vertices.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Face:
    vertices: np.ndarray  # (n, 3) convex planar polygon, metres (body or world frame)
    texture: str  # key into World.textures
    origin: np.ndarray  # (3,) where texture pixel (0, 0) lies
    e1: np.ndarray  # (3,) unit, texture s axis
    e2: np.ndarray  # (3,) unit, texture t axis
    ppm: float  # texture pixels per metre
    tile: bool = False  # repeat the texture (walls, floors) instead of clamping
    two_sided: bool = False  # environment faces are seen from both sides
    shade: float = 1.0  # constant brightness factor (cheap lighting)

    @functools.cached_property
    def normal(self) -> np.ndarray:
        """Outward normal: textures are laid upright as seen from outside (e1 = the viewer's
        right, e2 = down), so outward = e2 x e1.  (Cached: e1 and e2 are never changed after a
        face is made; a transformed face is a new one.)"""
        a, b = self.e2, self.e1
        n = np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])
        return n / math.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])

    def transformed(self, R: np.ndarray, p: np.ndarray) -> "Face":
        return Face(self.vertices @ R.T + p, self.texture, R @ self.origin + p, R @ self.e1, R @ self.e2,
                    self.ppm, self.tile, self.two_sided, self.shade)


def rect_face(origin, e1, e2, w_m: float, h_m: float, texture: str, tex_wh_px: tuple[int, int] | None = None,
              ppm: float | None = None, **kw) -> Face:
    """A rectangle from ``origin`` spanning ``w_m`` along e1 and ``h_m`` along e2.  With
    ``tex_wh_px`` the texture is stretched over it; with ``ppm`` it is laid at that density."""
    o = np.asarray(origin, float)
    e1 = np.asarray(e1, float) / np.linalg.norm(e1)
    e2 = np.asarray(e2, float) / np.linalg.norm(e2)
    if ppm is None:
        assert tex_wh_px is not None
        ppm = tex_wh_px[0] / w_m  # stretch: width fits; height assumed in proportion
    verts = np.array([o, o + w_m * e1, o + w_m * e1 + h_m * e2, o + h_m * e2])
    return Face(verts, texture, o, e1, e2, float(ppm), **kw)


def box_faces(w_m: float, d_m: float, h_m: float, z0_m: float, textures: dict[str, str],
              ppm: float, shades=(1.0, 0.8, 0.65, 0.9, 0.75)) -> list[Face]:
    """Outward faces of a box centred on the body's z axis, from height z0 (up, metres) to z0 + h.
    ``textures``: keys 'front', 'back', 'side', 'top'.  Body frame x fwd, y right, z down."""
    x0, x1 = -d_m / 2, d_m / 2
    y0, y1 = -w_m / 2, w_m / 2
    zt, zb = -(z0_m + h_m), -z0_m  # top (more negative), bottom
    down = np.array([0.0, 0.0, 1.0])
    out = [
        # front (+x), seen from ahead: s along -y... keep texture upright: t axis down.
        Face(np.array([[x1, y1, zt], [x1, y0, zt], [x1, y0, zb], [x1, y1, zb]]), textures["front"],
             np.array([x1, y1, zt]), np.array([0.0, -1.0, 0.0]), down, ppm, shade=shades[0]),
        Face(np.array([[x0, y0, zt], [x0, y1, zt], [x0, y1, zb], [x0, y0, zb]]), textures["back"],
             np.array([x0, y0, zt]), np.array([0.0, 1.0, 0.0]), down, ppm, shade=shades[1]),
        Face(np.array([[x0, y1, zt], [x1, y1, zt], [x1, y1, zb], [x0, y1, zb]]), textures["side"],
             np.array([x0, y1, zt]), np.array([1.0, 0.0, 0.0]), down, ppm, shade=shades[2]),
        Face(np.array([[x1, y0, zt], [x0, y0, zt], [x0, y0, zb], [x1, y0, zb]]), textures["side"],
             np.array([x1, y0, zt]), np.array([-1.0, 0.0, 0.0]), down, ppm, shade=shades[3]),
        Face(np.array([[x0, y0, zt], [x1, y0, zt], [x1, y1, zt], [x0, y1, zt]]), textures["top"],
             np.array([x0, y0, zt]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), ppm, shade=shades[4]),
    ]
    return out


def prism_faces(radii_m: np.ndarray, h_m: float, texture_side: str, texture_top: str, ppm: float,
                rng: np.random.Generator | None = None) -> list[Face]:
    """An upright irregular prism (a bin, a post): polygon of ``radii_m`` around the z axis."""
    n = len(radii_m)
    ang = np.arange(n) * 2 * math.pi / n
    if rng is not None:
        ang = ang + rng.uniform(-0.2, 0.2, n) * (2 * math.pi / n)
    ring = np.stack([radii_m * np.cos(ang), radii_m * np.sin(ang)], axis=1)
    faces = []
    s_acc = 0.0
    for i in range(n):
        a, b = ring[i], ring[(i + 1) % n]
        e1 = np.array([a[0] - b[0], a[1] - b[1], 0.0])  # viewer's right seen from outside
        L = float(np.linalg.norm(e1))
        e1 /= L
        verts = np.array([[b[0], b[1], -h_m], [a[0], a[1], -h_m], [a[0], a[1], 0.0], [b[0], b[1], 0.0]])
        origin = np.array([b[0], b[1], -h_m]) - e1 * s_acc  # texture continues around the prism
        mid_ang = math.atan2(a[1] + b[1], a[0] + b[0])
        faces.append(Face(verts, texture_side, origin, e1, np.array([0.0, 0.0, 1.0]), ppm, tile=True,
                          shade=0.65 + 0.35 * (0.5 + 0.5 * math.cos(mid_ang - 2.2))))
        s_acc += L
    top = np.array([[p[0], p[1], -h_m] for p in ring[::-1]])
    faces.append(Face(top, texture_top, np.array([-1.0, -1.0, -h_m]), np.array([1.0, 0.0, 0.0]),
                      np.array([0.0, -1.0, 0.0]), ppm, tile=True, shade=1.05))
    return faces


@dataclass
class Path:
    """Position (NED, body origin on the ground) and heading of a body as functions of t,
    sampled on a fine grid and interpolated linearly (a pure function of the seed)."""

    t_s: np.ndarray  # (N,)
    pos_ned_m: np.ndarray  # (N, 3)
    yaw_rad: np.ndarray  # (N,)

    def at(self, t: float) -> tuple[np.ndarray, float]:
        t = float(np.clip(t, self.t_s[0], self.t_s[-1]))
        i = int(np.clip(np.searchsorted(self.t_s, t) - 1, 0, len(self.t_s) - 2))
        a = (t - self.t_s[i]) / (self.t_s[i + 1] - self.t_s[i])
        p = (1 - a) * self.pos_ned_m[i] + a * self.pos_ned_m[i + 1]
        dy = math.atan2(math.sin(self.yaw_rad[i + 1] - self.yaw_rad[i]), math.cos(self.yaw_rad[i + 1] - self.yaw_rad[i]))
        return p, float(self.yaw_rad[i] + a * dy)

    def speed_at(self, t: float, h: float = 0.05) -> float:
        p0, _ = self.at(t - h)
        p1, _ = self.at(t + h)
        return float(np.linalg.norm(p1 - p0) / (2 * h))

    @staticmethod
    def static(pos_ned_m, yaw_rad: float = 0.0) -> "Path":
        p = np.asarray(pos_ned_m, float)
        return Path(np.array([0.0, 1e6]), np.stack([p, p]), np.array([yaw_rad, yaw_rad]))

    @staticmethod
    def from_speed_heading(t_s: np.ndarray, speed_mps: np.ndarray, heading_rad: np.ndarray, start_ned_m) -> "Path":
        dt = np.diff(t_s, prepend=t_s[0])
        vn = speed_mps * np.cos(heading_rad)
        ve = speed_mps * np.sin(heading_rad)
        pos = np.zeros((len(t_s), 3))
        pos[:, 0] = start_ned_m[0] + np.cumsum(vn * dt)
        pos[:, 1] = start_ned_m[1] + np.cumsum(ve * dt)
        pos[:, 2] = start_ned_m[2]
        return Path(np.asarray(t_s, float), pos, np.asarray(heading_rad, float))

    @staticmethod
    def waypoints(points_ned, speed_mps: float, t0: float = 0.0, dt: float = 0.01) -> "Path":
        """Straight legs between waypoints at constant speed, then stay."""
        P = np.asarray(points_ned, float)
        seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
        T = np.concatenate([[0.0], np.cumsum(seg / speed_mps)]) + t0
        ts = np.arange(0.0, T[-1] + 1.0, dt)
        pos = np.stack([np.interp(ts, T, P[:, k]) for k in range(3)], axis=1)
        d = np.diff(P, axis=0)
        yaws = np.arctan2(d[:, 1], d[:, 0])
        idx = np.clip(np.searchsorted(T, ts) - 1, 0, len(yaws) - 1)
        ts = np.concatenate([ts, [1e6]])
        pos = np.concatenate([pos, pos[-1:]])
        yaw = np.concatenate([yaws[idx], yaws[idx][-1:]])
        return Path(ts, pos, yaw)


@dataclass
class Body:
    name: str
    faces: list[Face]  # body frame, outward normals
    path: Path
    role: str = "object"  # "target", "distractor", "occluder", "object"

    def pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        p, yaw = self.path.at(t)
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return R, p

    def world_faces(self, t: float) -> list[Face]:
        R, p = self.pose(t)
        return [f.transformed(R, p) for f in self.faces]

    @functools.cached_property
    def _vertices(self) -> np.ndarray:
        """Every face's vertices in the body frame (a body's faces are fixed once it is made)."""
        return np.concatenate([f.vertices for f in self.faces])

    def world_vertices(self, t: float) -> np.ndarray:
        R, p = self.pose(t)
        return self._vertices @ R.T + p

    def centre(self, t: float) -> np.ndarray:
        v = self.world_vertices(t)
        return 0.5 * (v.min(axis=0) + v.max(axis=0))

    @functools.cached_property
    def _radius_xy(self) -> float:
        return float(np.max(np.linalg.norm(self._vertices[:, :2], axis=1)))

    def radius_xy(self) -> float:
        return self._radius_xy


@dataclass
class Ground:
    texture: str
    ppm: float  # texture pixels per metre (tiled)
    far_texture: str | None = None  # pre-blurred copy used beyond far_split_m (less aliasing)
    far_split_m: float = 10.0


@dataclass
class World:
    name: str
    seed: int
    textures: dict[str, np.ndarray]  # BGR uint8
    ground: Ground
    static_faces: list[Face]  # environment (walls, ceiling, background): drawn before objects
    bodies: list[Body]
    sky_bgr: tuple[int, int, int] = (235, 206, 160)
    fog_bgr: tuple[int, int, int] = (200, 200, 200)
    fog_start_m: float = 30.0
    fog_end_m: float = 150.0
    drone_start_ned_m: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -1.7]))
    drone_start_yaw_rad: float = 0.0
    exposure_schedule: list[tuple[float, float]] = field(default_factory=list)  # (t_from, gain)
    indoor: bool = False
    description: str = ""
    collision_radius_m: float = 0.25  # drone's radius for collisions

    @property
    def target(self) -> Body:
        return next(b for b in self.bodies if b.role == "target")

    def exposure_gain(self, t: float) -> float:
        g = 1.0
        for t0, gain in self.exposure_schedule:
            if t >= t0:
                g = gain
        return g

    def collision(self, pos_ned_m: np.ndarray, t: float) -> str | None:
        """Name of what the drone at ``pos_ned_m`` touches (bodies as vertical cylinders,
        environment faces as planes within their polygon), or None."""
        r = self.collision_radius_m
        for b in self.bodies:
            _, p = b.pose(t)
            v = b.world_vertices(t)
            top = float(-v[:, 2].min())
            d = float(np.linalg.norm(pos_ned_m[:2] - p[:2]))
            if d < b.radius_xy() + r and -pos_ned_m[2] < top + r:
                return b.name
        for f in self.static_faces:
            if f.two_sided and abs(f.normal[2]) < 0.5:  # walls only
                dist = float(np.dot(pos_ned_m - f.origin, f.normal))
                if abs(dist) < r:
                    # inside the wall's extent?
                    s = np.dot(pos_ned_m - f.origin, f.e1)
                    tt = np.dot(pos_ned_m - f.origin, f.e2)
                    ss = (f.vertices - f.origin) @ f.e1
                    ts = (f.vertices - f.origin) @ f.e2
                    if ss.min() <= s <= ss.max() and ts.min() <= tt <= ts.max():
                        return "wall"
        return None
