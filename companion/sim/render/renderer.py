"""Synthetic pinhole camera: renders a :class:`companion.sim.world.World` as the body-fixed camera
sees it, and says where the target truly is in the image.

Promises: the image follows ``PinholeCamera`` exactly (intrinsics K, optical frame -> body FRD with
the mount pitch, camera at the body origin); every planar face is drawn by one homography
(texture -> image, ``cv2.warpPerspective`` on the face's bounding box only) clipped at the near
plane; the ground is the plane z_ned = 0 (a fine texture near, a blurred one far, fog towards the
horizon).  Then exposure gain (the scenario's schedule), motion blur from the camera's body rates
over the exposure time, and Gaussian sensor noise.  ``render`` is a pure function of
(t, pose, rates, seq) and the seed: the same inputs give the same pixels.

The true box is the box of the target's projected (near-clipped) vertices, clipped to the image;
None when no part is in the image or when less than ``min_visible`` of it is visible (occluders).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from companion.frames import PinholeCamera
from companion.sim.world.geometry import Body, Face, World

NEAR_M = 0.05
CAMERA_MIN_HEIGHT_M = 0.08


@dataclass
class RenderResult:
    image_bgr: np.ndarray
    truth_box_xywh_px: tuple[float, float, float, float] | None
    in_image_box_xywh_px: tuple[float, float, float, float] | None  # ignoring occlusion
    visible_fraction: float  # of the target's silhouette (0 when out of the image)


def clip_poly(poly: np.ndarray, fn) -> np.ndarray:
    """Sutherland-Hodgman: keep the part of polygon ``poly`` (n, d) where ``fn(p) >= 0`` (fn linear)."""
    if len(poly) == 0:
        return poly
    vals = np.array([fn(p) for p in poly])
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        fa, fb = vals[i], vals[(i + 1) % n]
        if fa >= 0:
            out.append(a)
        if (fa >= 0) != (fb >= 0):
            t = fa / (fa - fb)
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, poly.shape[1]))


def _tile3(tex: np.ndarray) -> np.ndarray:
    return np.tile(tex, (3, 3, 1))


class Renderer:
    def __init__(self, world: World, camera: PinholeCamera, *, noise_std: float = 2.0, exposure_s: float = 0.008,
                 seed: int = 0, min_visible: float = 0.5, noise_bank: int = 4):
        self.world = world
        self.cam = camera
        self.W, self.H = camera.width_px, camera.height_px
        self.K = camera.K
        self.Kinv = np.linalg.inv(self.K)
        self.exposure_s = float(exposure_s)
        self.min_visible = float(min_visible)
        self._shaded: dict[tuple[str, float], np.ndarray] = {}
        g = world.ground
        near = world.textures[g.texture]
        far = world.textures[g.far_texture] if g.far_texture else near
        # Ground textures tiled 3x3: the camera always sits in the middle tile, so no wrap-around
        # border is needed (cv2's BORDER_WRAP costs twice BORDER_REPLICATE).
        self._ground_near = _tile3(near)
        self._near_tile_m = near.shape[1] / g.ppm
        far_small = cv2.resize(far, (max(8, far.shape[1] // 8), max(8, far.shape[0] // 8)), interpolation=cv2.INTER_AREA)
        self._far_ppm = g.ppm / 8.0
        self._ground_far = _tile3(far_small)
        self._far_tile_m = far_small.shape[1] / self._far_ppm
        self._sky_img = np.empty((self.H, self.W, 3), np.uint8)
        self._sky_img[:] = world.sky_bgr
        self._fog_img = np.empty((self.H, self.W, 3), np.uint8)
        self._fog_img[:] = world.fog_bgr
        rng = np.random.default_rng(seed + 7919)
        self._noise = []
        if noise_std > 0:
            for _ in range(noise_bank):
                n = rng.normal(0.0, noise_std, (self.H, self.W, 3))
                self._noise.append((np.clip(n, 0, 255).astype(np.uint8), np.clip(-n, 0, 255).astype(np.uint8)))

    # ------------------------------------------------------------------ geometry
    def _pose(self, cam_pos_ned, R_frd_to_ned):
        R_cam_to_ned = np.asarray(R_frd_to_ned, float) @ self.cam.R_cam_to_frd
        c = np.array(cam_pos_ned, float)
        c[2] = min(c[2], -CAMERA_MIN_HEIGHT_M)  # a landed (or crashed) drone's camera sits above the skids
        return c, R_cam_to_ned, R_cam_to_ned.T

    def _project_face(self, f: Face, c, R_n2c):
        """Near-clipped image polygon of a face (m, 2), or None."""
        if not f.two_sided and np.dot(f.normal, c - f.vertices[0]) <= 0:
            return None  # back face
        vc = (f.vertices - c) @ R_n2c.T
        vc = clip_poly(vc, lambda p: p[2] - NEAR_M)
        if len(vc) < 3:
            return None
        uv = (vc @ self.K.T)
        uv = uv[:, :2] / uv[:, 2:3]
        return np.clip(uv, -1e5, 1e5)

    def _texture(self, key: str, shade: float) -> np.ndarray:
        k = (key, round(shade, 2))
        t = self._shaded.get(k)
        if t is None:
            base = self.world.textures[key]
            t = base if abs(shade - 1.0) < 1e-3 else cv2.convertScaleAbs(base, alpha=shade)
            self._shaded[k] = t
        return t

    def _warp_into(self, img, src, H_src_to_img, poly_uv, border):
        x0 = int(max(0, math.floor(poly_uv[:, 0].min())))
        y0 = int(max(0, math.floor(poly_uv[:, 1].min())))
        x1 = int(min(self.W, math.ceil(poly_uv[:, 0].max()) + 1))
        y1 = int(min(self.H, math.ceil(poly_uv[:, 1].max()) + 1))
        if x1 <= x0 or y1 <= y0:
            return
        T = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1.0]])
        w, h = x1 - x0, y1 - y0
        warped = cv2.warpPerspective(src, T @ H_src_to_img, (w, h), flags=cv2.INTER_LINEAR, borderMode=border)
        mask = np.zeros((h, w), np.uint8)
        pts = np.round((poly_uv - [x0, y0]) * 16).astype(np.int32)
        cv2.fillConvexPoly(mask, pts, 255, lineType=cv2.LINE_AA, shift=4)
        roi = img[y0:y1, x0:x1]
        cv2.copyTo(warped, mask, roi)

    def _draw_face(self, img, f: Face, c, R_n2c):
        uv = self._project_face(f, c, R_n2c)
        if uv is None:
            return
        # texture pixel (s, t, 1) -> world origin + s/ppm e1 + t/ppm e2 -> image
        Hm = self.K @ R_n2c @ np.stack([f.e1 / f.ppm, f.e2 / f.ppm, f.origin - c], axis=1)
        tex = self._texture(f.texture, f.shade)
        border = cv2.BORDER_REPLICATE
        if f.tile:
            # repeat the texture over the face once (cached) instead of cv2's slower BORDER_WRAP
            rel = f.vertices - f.origin
            s_px, t_px = rel @ f.e1 * f.ppm, rel @ f.e2 * f.ppm
            h, w = tex.shape[:2]
            if s_px.min() > -1 and t_px.min() > -1 and s_px.max() < 64 * w and t_px.max() < 64 * h:
                ks, kt = int(s_px.max() // w) + 1, int(t_px.max() // h) + 1
                key = (f.texture, round(f.shade, 2), ks, kt)
                big = self._shaded.get(key)
                if big is None:
                    big = np.tile(tex, (kt, ks, 1)) if (ks, kt) != (1, 1) else tex
                    self._shaded[key] = big
                tex = big
            else:
                border = cv2.BORDER_WRAP
        self._warp_into(img, tex, Hm, uv, border)

    def _image_rect(self):
        W, H = self.W, self.H
        return np.array([[0.0, 0.0], [W, 0.0], [W, H], [0.0, H]])

    def _draw_ground(self, img, c, R_c2n):
        h = -c[2]
        if h <= 0.01:
            return
        r = R_c2n[2] @ self.Kinv  # d_z(u, v) = r . (u, v, 1): downward component of the ray
        A = np.array([[h, 0.0, c[0]], [0.0, h, c[1]], [0.0, 0.0, 1.0]])
        M_img_to_ground = A @ R_c2n @ self.Kinv  # pixel -> ground (x, y, 1), homogeneous
        g = self.world.ground
        split = h / g.far_split_m
        rect = self._image_rect()
        for level in ("near", "far"):
            if level == "near":
                poly = clip_poly(rect, lambda p: r[0] * p[0] + r[1] * p[1] + r[2] - split)
                tex, ppm, tile_m = self._ground_near, g.ppm, self._near_tile_m
            else:
                poly = clip_poly(rect, lambda p: r[0] * p[0] + r[1] * p[1] + r[2] - 1e-6)
                poly = clip_poly(poly, lambda p: split - (r[0] * p[0] + r[1] * p[1] + r[2]))
                tex, ppm, tile_m = self._ground_far, self._far_ppm, self._far_tile_m
            if len(poly) < 3:
                continue
            ref = (np.floor(c[:2] / tile_m) - 1.0) * tile_m  # camera in the middle tile
            S = np.array([[ppm, 0.0, -ppm * ref[0]], [0.0, ppm, -ppm * ref[1]], [0.0, 0.0, 1.0]])
            H_tex_to_img = np.linalg.inv(S @ M_img_to_ground)
            self._warp_into(img, tex, H_tex_to_img, poly, cv2.BORDER_REPLICATE)
        # fog towards the horizon: alpha from the ray's downward component, on a coarse grid
        w = self.world
        if w.fog_end_m > w.fog_start_m:
            dz_fog = h / w.fog_start_m
            poly = clip_poly(rect, lambda p: r[0] * p[0] + r[1] * p[1] + r[2] - 1e-6)
            poly = clip_poly(poly, lambda p: 1.3 * dz_fog - (r[0] * p[0] + r[1] * p[1] + r[2]))
            if len(poly) >= 3:
                x0, y0 = max(0, int(poly[:, 0].min())), max(0, int(poly[:, 1].min()))
                x1, y1 = min(self.W, int(poly[:, 0].max()) + 1), min(self.H, int(poly[:, 1].max()) + 1)
                if x1 > x0 and y1 > y0:
                    st = 4
                    uu = np.arange(x0, x1 + st, st, dtype=np.float32)
                    vv = np.arange(y0, y1 + st, st, dtype=np.float32)
                    dz = r[0] * uu[None, :] + r[1] * vv[:, None] + r[2]
                    dist = h / np.maximum(dz, 1e-6)
                    a = np.clip((dist - w.fog_start_m) / (w.fog_end_m - w.fog_start_m), 0, 1).astype(np.float32)
                    a[dz <= 1e-6] = 0.0
                    a = cv2.resize(a, ((len(uu) - 1) * st + 1, (len(vv) - 1) * st + 1), interpolation=cv2.INTER_LINEAR)
                    a = np.ascontiguousarray(a[: y1 - y0, : x1 - x0])
                    roi = img[y0:y1, x0:x1]
                    fog = self._fog_img[y0:y1, x0:x1]
                    img[y0:y1, x0:x1] = cv2.blendLinear(fog, roi, a, 1.0 - a)

    # ------------------------------------------------------------------ truth
    def target_truth(self, t: float, cam_pos_ned, R_frd_to_ned):
        """(truth box or None, in-image box or None, visible fraction)."""
        c, R_c2n, R_n2c = self._pose(cam_pos_ned, R_frd_to_ned)
        return self._truth(self.world.target, t, c, R_n2c)

    def _body_polys(self, body: Body, t, c, R_n2c):
        polys = []
        for f in body.world_faces(t):
            uv = self._project_face(f, c, R_n2c)
            if uv is not None:
                polys.append(uv)
        return polys

    def _truth(self, target: Body, t, c, R_n2c):
        polys = self._body_polys(target, t, c, R_n2c)
        if not polys:
            return None, None, 0.0
        allp = np.concatenate(polys)
        x0, y0 = max(0.0, allp[:, 0].min()), max(0.0, allp[:, 1].min())
        x1, y1 = min(float(self.W), allp[:, 0].max()), min(float(self.H), allp[:, 1].max())
        if x1 - x0 < 1.0 or y1 - y0 < 1.0:
            return None, None, 0.0
        box = (float(x0), float(y0), float(x1 - x0), float(y1 - y0))
        # visibility: target silhouette vs nearer bodies, on a quarter-resolution mask
        s = 0.25
        Wl, Hl = int(self.W * s) + 1, int(self.H * s) + 1
        tm = np.zeros((Hl, Wl), np.uint8)
        for p in polys:
            cv2.fillConvexPoly(tm, np.round(p * s * 16).astype(np.int32), 1, shift=4)
        area = int(tm.sum())
        if area == 0:
            return box, box, 1.0 if (x1 - x0) * (y1 - y0) < 64 else 0.0
        d_t = float(np.linalg.norm(target.centre(t) - c))
        om = np.zeros_like(tm)
        for b in self.world.bodies:
            if b is target or float(np.linalg.norm(b.centre(t) - c)) >= d_t:
                continue
            for p in self._body_polys(b, t, c, R_n2c):
                cv2.fillConvexPoly(om, np.round(p * s * 16).astype(np.int32), 1, shift=4)
        vis = float((tm & (1 - om)).sum()) / area
        return (box if vis >= self.min_visible else None), box, vis

    # ------------------------------------------------------------------ render
    def render(self, t: float, cam_pos_ned, R_frd_to_ned, omega_frd_radps=None, seq: int = 0) -> RenderResult:
        c, R_c2n, R_n2c = self._pose(cam_pos_ned, R_frd_to_ned)
        w = self.world
        img = self._sky_img.copy()
        self._draw_ground(img, c, R_c2n)
        for f in w.static_faces:
            self._draw_face(img, f, c, R_n2c)
        bodies = sorted(w.bodies, key=lambda b: -float(np.linalg.norm(b.centre(t) - c)))
        for b in bodies:
            faces = b.world_faces(t)
            faces.sort(key=lambda f: -float(np.linalg.norm(f.vertices.mean(axis=0) - c)))
            for f in faces:
                self._draw_face(img, f, c, R_n2c)
        gain = w.exposure_gain(t)
        if abs(gain - 1.0) > 1e-3:
            lut = np.clip(np.arange(256) * gain, 0, 255).astype(np.uint8)
            img = cv2.LUT(img, lut)
        if omega_frd_radps is not None and self.exposure_s > 0:
            wc = self.cam.gyro_frd_to_cam(np.asarray(omega_frd_radps, float))
            du, dv = self.cam.fx_px * wc[1], self.cam.fy_px * wc[0]  # flow at the principal point
            kx, ky = int(round(abs(du) * self.exposure_s)), int(round(abs(dv) * self.exposure_s))
            if kx >= 2 or ky >= 2:
                img = cv2.blur(img, (max(1, kx), max(1, ky)))
        if self._noise:
            pos, neg = self._noise[seq % len(self._noise)]
            cv2.add(img, pos, dst=img)
            cv2.subtract(img, neg, dst=img)
        truth, in_img, vis = self._truth(w.target, t, c, R_n2c)
        return RenderResult(img, truth, in_img, vis)
