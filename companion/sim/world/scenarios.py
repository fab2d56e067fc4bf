"""Scenarios: seeded worlds (``build(name, seed) -> World``).  The same name and seed give the same
geometry, textures and target path, whatever the flight does.

* ``corridor``   indoor: a static irregular bin at the end of a featureless corridor (the paper's
                 trash-can flight).
* ``park-run``   outdoor: a person-sized target running a curved path, accelerating to 7 m/s.
* ``occlusion``  outdoor: the target crosses behind tree trunks and a hedge.
* ``distractors`` outdoor: look-alike people cross between the drone and the target.
* ``light``      outdoor: a jogging target under abrupt exposure changes (0.45x to 1.9x).
* ``orbit``      outdoor: the target circles the drone's start point (yaw tracking, no pursuit).

The drone starts at ``World.drone_start_ned_m`` facing north (+x), the target ahead.
"""

from __future__ import annotations

import math

import numpy as np

from companion.sim.world import textures as tx
from companion.sim.world.geometry import Body, Face, Ground, Path, World, box_faces, prism_faces, rect_face

SCENARIOS = ("corridor", "park-run", "occlusion", "distractors", "light", "orbit")
INDOOR = {"corridor"}


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def person_body(name: str, seed: int, path: Path, role: str, textures: dict, shirt=None, trousers=None,
                height_m: float = 1.75) -> Body:
    k = f"{name}_front"
    textures[k] = tx.person(seed, shirt, trousers)
    textures[f"{name}_side"] = tx.person(seed + 1, shirt, trousers, w=30)
    textures[f"{name}_top"] = textures[k][:20, :20].copy()
    textures[f"{name}_head"] = tx.skin(seed)
    body_h = height_m * 0.84
    faces = box_faces(0.45, 0.28, body_h, 0.0, {"front": k, "back": k, "side": f"{name}_side", "top": f"{name}_top"},
                      ppm=160 / body_h)
    hk = f"{name}_head"
    faces += box_faces(0.2, 0.22, height_m - body_h, body_h, {"front": hk, "back": hk, "side": hk, "top": hk},
                       ppm=24 / 0.22)
    return Body(name, faces, path, role)


def _park(seed: int, name: str, description: str) -> World:
    rng = np.random.default_rng(seed)
    g = tx.grass(seed)
    textures = {"grass": g, "grass_far": tx.blurred(g, 4),
                "treeline": tx.treeline(seed + 11, sky_bgr=(235, 200, 150))}
    ring = []
    n, R, hgt = 12, 120.0, 18.0
    tl = textures["treeline"]
    seg_w = 2 * R * math.tan(math.pi / n)
    for i in range(n):
        a = 2 * math.pi * i / n
        centre = np.array([R * math.cos(a), R * math.sin(a), 0.0])
        tangent = np.array([-math.sin(a), math.cos(a), 0.0])  # viewer inside looks outwards
        origin = centre - tangent * seg_w / 2 + np.array([0.0, 0.0, -hgt])
        ppm = tl.shape[0] / hgt
        # each segment shows a different part of the band (texture s offset)
        f = rect_face(origin, tangent, [0, 0, 1], seg_w, hgt, "treeline", ppm=ppm, two_sided=True)
        f.origin = f.origin - tangent * ((i * seg_w * ppm) % (tl.shape[1] - seg_w * ppm)) / ppm
        ring.append(f)
    return World(name=name, seed=seed, textures=textures, ground=Ground("grass", ppm=60.0, far_texture="grass_far"),
                 static_faces=ring, bodies=[], sky_bgr=(235, 200, 150), fog_bgr=(215, 205, 190),
                 fog_start_m=25.0, fog_end_m=110.0, drone_start_ned_m=np.array([0.0, 0.0, -1.8]),
                 description=description)


def _run_path(rng, t_end: float, v_max: float, ramp_s: float, start_ned, wait_s: float = 1.0,
              turn_amp: float = 0.45, dt: float = 0.01) -> Path:
    t = np.arange(0.0, t_end, dt)
    tm = np.maximum(0.0, t - wait_s)
    speed = v_max * _smoothstep(tm / ramp_s) * (1.0 - 0.15 * (1 - np.cos(2 * math.pi * tm / rng.uniform(9, 13))) / 2)
    p1, p2 = rng.uniform(9.0, 14.0), rng.uniform(17.0, 25.0)
    ph1, ph2 = rng.uniform(0, 2 * math.pi), rng.uniform(0, 2 * math.pi)
    heading = turn_amp * (np.sin(2 * math.pi * tm / p1 + ph1) - math.sin(ph1)) \
        + 0.6 * turn_amp * (np.sin(2 * math.pi * tm / p2 + ph2) - math.sin(ph2))
    path = Path.from_speed_heading(t, speed, heading, start_ned)
    # beyond the end: stay
    path.t_s = np.concatenate([path.t_s, [1e6]])
    path.pos_ned_m = np.concatenate([path.pos_ned_m, path.pos_ned_m[-1:]])
    path.yaw_rad = np.concatenate([path.yaw_rad, path.yaw_rad[-1:]])
    return path


def corridor(seed: int) -> World:
    rng = np.random.default_rng(seed)
    L, Wd, Hc = 16.0, 2.8, 2.8  # corridor length ahead, width, height
    x_back = -4.0
    fl = tx.floor_tiles(seed)
    textures = {"floor": fl, "floor_far": tx.blurred(fl, 4)}
    wall_ppm = 24.0
    length = L - x_back
    n = tx._smooth_noise(np.random.default_rng(seed + 1), int(Hc * wall_ppm), int(length * wall_ppm), (2, 8, 32), (0.4, 0.3, 0.3))
    textures["wall"] = tx.tint(n, (196, 201, 204), (214, 218, 220))  # almost featureless paint
    wl = textures["wall"].copy()
    wl[-6:] = (90, 90, 95)  # skirting board
    textures["wall"] = wl
    textures["ceiling"] = np.full((int(Wd * 10), int(length * 10), 3), (225, 228, 230), np.uint8)
    for x in range(15, textures["ceiling"].shape[1], 40):  # ceiling lights
        textures["ceiling"][8:20, x: x + 12] = (250, 252, 255)
    textures["end"] = tx.wall(seed + 3, 128)
    y = Wd / 2
    faces = [
        # left wall (y = -W/2), right wall (y = +W/2), ceiling, end wall, back wall
        rect_face([x_back, -y, -Hc], [1, 0, 0], [0, 0, 1], length, Hc, "wall", ppm=wall_ppm, two_sided=True, shade=0.92),
        rect_face([x_back, y, -Hc], [1, 0, 0], [0, 0, 1], length, Hc, "wall", ppm=wall_ppm, two_sided=True, shade=0.85),
        rect_face([x_back, -y, -Hc], [1, 0, 0], [0, 1, 0], length, Wd, "ceiling", ppm=10.0, two_sided=True),
        rect_face([L, -y, -Hc], [0, 1, 0], [0, 0, 1], Wd, Hc, "end", ppm=128 / Wd, two_sided=True, shade=0.8),
        rect_face([x_back, y, -Hc], [0, -1, 0], [0, 0, 1], Wd, Hc, "end", ppm=128 / Wd, two_sided=True, shade=0.7),
    ]
    colour = tuple(int(c) for c in rng.choice([(40, 110, 40), (140, 90, 30), (60, 60, 70), (30, 60, 160)]))
    textures["bin"] = tx.bin_texture(seed, body_bgr=colour)
    textures["lid"] = tx.concrete(seed + 5, 64, base=tuple(int(0.6 * c) for c in colour), contrast=20)
    radii = 0.30 * (1.0 + rng.uniform(-0.12, 0.12, 7))
    h = 1.1 + rng.uniform(-0.1, 0.1)
    bin_faces = prism_faces(radii, h, "bin", "lid", ppm=textures["bin"].shape[1] / (2 * math.pi * 0.3), rng=rng)
    x_t = L - 3.0 + rng.uniform(-0.5, 0.5)
    target = Body("bin", bin_faces, Path.static([x_t, rng.uniform(-0.3, 0.3), 0.0], rng.uniform(0, math.pi)), "target")
    return World(name="corridor", seed=seed, textures=textures,
                 ground=Ground("floor", ppm=100.0, far_texture="floor_far", far_split_m=6.0),
                 static_faces=faces, bodies=[target], sky_bgr=(60, 60, 60), fog_bgr=(200, 200, 200),
                 fog_start_m=0.0, fog_end_m=0.0, drone_start_ned_m=np.array([0.0, 0.0, -1.5]), indoor=True,
                 description="indoor: a static irregular bin at the end of a featureless corridor")


def park_run(seed: int) -> World:
    rng = np.random.default_rng(seed)
    w = _park(seed, "park-run", "outdoor: a person runs a curved path, accelerating to 7 m/s")
    path = _run_path(rng, 300.0, 7.0, 8.0, [7.0, 0.0, 0.0], wait_s=1.0)
    w.bodies.append(person_body("runner", seed, path, "target", w.textures, shirt=(30, 40, 200)))
    return w


def occlusion(seed: int) -> World:
    rng = np.random.default_rng(seed)
    w = _park(seed, "occlusion", "outdoor: the target crosses behind tree trunks and a hedge")
    x_t = 9.0
    pts = [[x_t, -4.0, 0.0], [x_t, 8.0, 0.0], [x_t + 8.0, 12.0, 0.0], [x_t + 30.0, 12.0, 0.0]]
    path = Path.waypoints(pts, speed_mps=rng.uniform(1.8, 2.4), t0=1.0)
    path.t_s = np.concatenate([[0.0], path.t_s[:-1] + 1.0, [1e6]])
    path.pos_ned_m = np.concatenate([path.pos_ned_m[:1], path.pos_ned_m])
    path.yaw_rad = np.concatenate([path.yaw_rad[:1], path.yaw_rad])
    w.bodies.append(person_body("walker", seed, path, "target", w.textures, shirt=(30, 40, 200)))
    w.textures["bark"] = tx.concrete(seed + 9, 128, base=(40, 60, 80), contrast=50)
    w.textures["bark_top"] = tx.concrete(seed + 10, 32, base=(40, 90, 50), contrast=30)
    for i, y in enumerate([-0.5, 3.0 + rng.uniform(-0.3, 0.3)]):
        faces = prism_faces(np.full(6, 0.3), 3.5, "bark", "bark_top", ppm=60.0, rng=rng)
        w.bodies.append(Body(f"tree{i}", faces, Path.static([5.5, y, 0.0]), "occluder"))
    w.textures["hedge"] = tx.grass(seed + 12, 256)
    hedge = box_faces(2.0, 0.8, 1.9, 0.0, {"front": "hedge", "back": "hedge", "side": "hedge", "top": "hedge"}, ppm=120)
    w.bodies.append(Body("hedge", hedge, Path.static([6.5, 6.5, 0.0]), "occluder"))
    return w


def distractors(seed: int) -> World:
    rng = np.random.default_rng(seed)
    w = _park(seed, "distractors", "outdoor: look-alike people cross between the drone and the target")
    path = _run_path(rng, 300.0, 3.0, 4.0, [8.0, 0.0, 0.0], wait_s=1.0, turn_amp=0.25)
    shirt = (30, 40, 200)
    w.bodies.append(person_body("target", seed, path, "target", w.textures, shirt=shirt))
    for i in range(3):
        t_cross = 3.0 + 4.0 * i + rng.uniform(-0.5, 0.5)
        p_t, _ = path.at(t_cross)
        d = rng.uniform(2.0, 3.5)  # in front of the target (between it and the chasing drone)
        side = 1 if i % 2 == 0 else -1
        v = rng.uniform(1.5, 2.5)
        start = p_t + np.array([-d, -side * v * 2.0, 0.0])
        end = p_t + np.array([-d, side * v * 4.0, 0.0])
        pp = Path.waypoints([start, end], v)
        pp.t_s = np.concatenate([[0.0], pp.t_s[:-1] + (t_cross - 2.0), [1e6]])
        pp.pos_ned_m = np.concatenate([pp.pos_ned_m[:1], pp.pos_ned_m])
        pp.yaw_rad = np.concatenate([pp.yaw_rad[:1], pp.yaw_rad])
        look = tuple(int(np.clip(c + rng.integers(-25, 25), 0, 255)) for c in shirt)
        w.bodies.append(person_body(f"lookalike{i}", seed + 100 + i, pp, "distractor", w.textures, shirt=look))
    return w


def light(seed: int) -> World:
    rng = np.random.default_rng(seed)
    w = _park(seed, "light", "outdoor: a jogging target under abrupt exposure changes")
    w.name = "light"
    path = _run_path(rng, 300.0, 3.5, 5.0, [7.0, 0.0, 0.0], wait_s=1.0, turn_amp=0.3)
    w.bodies.append(person_body("jogger", seed, path, "target", w.textures, shirt=(30, 40, 200)))
    t, sched = 2.0, []
    while t < 120:
        sched.append((t, float(rng.choice([0.45, 0.6, 1.6, 1.9]))))
        sched.append((t + rng.uniform(1.0, 2.5), 1.0))
        t += rng.uniform(3.0, 5.0)
    w.exposure_schedule = sched
    return w


def orbit(seed: int) -> World:
    rng = np.random.default_rng(seed)
    w = _park(seed, "orbit", "outdoor: the target circles the drone's start point at 6 m")
    t = np.arange(0.0, 300.0, 0.01)
    r, v = 6.0, rng.uniform(1.5, 2.5)
    ang = np.where(t < 1.0, 0.0, (t - 1.0) * v / r)
    pos = np.stack([r * np.cos(ang), r * np.sin(ang), np.zeros_like(t)], axis=1)
    path = Path(np.concatenate([t, [1e6]]), np.concatenate([pos, pos[-1:]]),
                np.concatenate([ang + math.pi / 2, [ang[-1] + math.pi / 2]]))
    w.bodies.append(person_body("walker", seed, path, "target", w.textures, shirt=(30, 40, 200)))
    return w


_BUILDERS = {"corridor": corridor, "park-run": park_run, "occlusion": occlusion, "distractors": distractors,
             "light": light, "orbit": orbit}


def build(name: str, seed: int = 0) -> World:
    try:
        return _BUILDERS[name](int(seed))
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}") from None


def default_profile(name: str) -> str:
    return "indoor" if name in INDOOR else "outdoor"


__all__ = ["SCENARIOS", "build", "default_profile", "Face"]
