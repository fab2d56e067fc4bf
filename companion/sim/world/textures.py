"""Textures for the synthetic world: procedural (seeded, always available) and, when the shared
data folder exists, real photographs read from it at run time (never copied into the repo).

All textures are BGR uint8.  Every function is a pure function of its seed.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

SHARED_SOT = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "sot"


def _smooth_noise(rng: np.random.Generator, h: int, w: int, scales=(4, 16, 64), weights=(0.5, 0.3, 0.2)) -> np.ndarray:
    """Multi-octave value noise in [0, 1], (h, w) float32; tileable (wrap-around upsampling)."""
    out = np.zeros((h, w), np.float32)
    for s, wt in zip(scales, weights):
        gh, gw = max(2, h // s), max(2, w // s)
        g = rng.random((gh, gw), dtype=np.float32)
        g = np.pad(g, ((0, 1), (0, 1)), mode="wrap")
        up = cv2.resize(g, (w + w // gw, h + h // gh), interpolation=cv2.INTER_CUBIC)[:h, :w]
        out += wt * up
    out -= out.min()
    return out / max(1e-6, float(out.max()))


def tint(gray01: np.ndarray, dark_bgr, light_bgr) -> np.ndarray:
    g = gray01[..., None]
    img = (1 - g) * np.asarray(dark_bgr, np.float32) + g * np.asarray(light_bgr, np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def grass(seed: int, size: int = 1024) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = _smooth_noise(rng, size, size, (3, 12, 48, 192), (0.35, 0.3, 0.2, 0.15))
    img = tint(n, (30, 80, 35), (90, 170, 110))
    # paths / dry patches
    dry = _smooth_noise(rng, size, size, (128,), (1.0,)) > 0.8
    img[dry] = (0.6 * img[dry] + 0.4 * np.array([90, 150, 170])).astype(np.uint8)
    return img


def concrete(seed: int, size: int = 512, base=(120, 125, 128), contrast: float = 40.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = _smooth_noise(rng, size, size, (2, 8, 32), (0.5, 0.3, 0.2))
    img = np.asarray(base, np.float32) + contrast * (n[..., None] - 0.5)
    return np.clip(img, 0, 255).astype(np.uint8)


def floor_tiles(seed: int, size: int = 512, tile_px: int = 128) -> np.ndarray:
    img = concrete(seed, size, base=(150, 160, 165), contrast=25.0)
    img[::tile_px, :] = (90, 95, 100)
    img[:, ::tile_px] = (90, 95, 100)
    return img


def wall(seed: int, size: int = 256) -> np.ndarray:
    """An almost featureless painted wall (the corridor)."""
    return concrete(seed, size, base=(205, 210, 212), contrast=8.0)


def person(seed: int, shirt_bgr=None, trousers_bgr=None, w: int = 48, h: int = 160) -> np.ndarray:
    """Front/back of a person's body (torso and legs) as a texture, w x h px for 0.45 x 1.5 m."""
    rng = np.random.default_rng(seed)
    shirt = np.asarray(shirt_bgr if shirt_bgr is not None else rng.integers(30, 230, 3), np.float32)
    trousers = np.asarray(trousers_bgr if trousers_bgr is not None else rng.integers(20, 120, 3), np.float32)
    img = np.zeros((h, w, 3), np.float32)
    split = int(0.47 * h)
    img[:split] = shirt
    img[split:] = trousers
    img[split:, w // 2 - 1: w // 2 + 1] *= 0.6  # gap between the legs
    img[: int(0.3 * h), :4] *= 0.85  # arms
    img[: int(0.3 * h), -4:] *= 0.85
    n = _smooth_noise(rng, h, w, (2, 8), (0.6, 0.4))
    img *= (0.8 + 0.35 * n)[..., None]
    # a stripe or logo so that appearance features have something to hold on to
    y = int(rng.uniform(0.12, 0.3) * h)
    img[y: y + max(2, h // 25)] = 255 - shirt
    return np.clip(img, 0, 255).astype(np.uint8)


def skin(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = np.array([120, 150, 200], np.float32) * rng.uniform(0.5, 1.1)
    img = np.full((24, 24, 3), base, np.float32)
    img[:8] = base * 0.35  # hair
    return np.clip(img, 0, 255).astype(np.uint8)


def bin_texture(seed: int, w: int = 256, h: int = 128, body_bgr=(40, 110, 40)) -> np.ndarray:
    """A rubbish bin's side: body colour, vertical ribs, a label and grime."""
    rng = np.random.default_rng(seed)
    n = _smooth_noise(rng, h, w, (2, 8, 32), (0.4, 0.4, 0.2))
    img = np.asarray(body_bgr, np.float32) * (0.75 + 0.5 * n[..., None])
    img[:, ::16] *= 0.6
    img[int(0.3 * h): int(0.45 * h), w // 3: w // 3 + 40] = (230, 230, 230)
    img[: int(0.08 * h)] *= 0.5  # rim
    return np.clip(img, 0, 255).astype(np.uint8)


def stripes(seed: int, w: int = 128, h: int = 128, a=(40, 40, 200), b=(230, 230, 230), period: int = 16) -> np.ndarray:
    img = np.empty((h, w, 3), np.uint8)
    img[:] = a
    for x in range(0, w, period):
        img[:, x: x + period // 2] = b
    return img


def treeline(seed: int, w: int = 2048, h: int = 256, sky_bgr=(230, 210, 185)) -> np.ndarray:
    """Far background band: trees and buildings against the sky (bottom = ground level)."""
    rng = np.random.default_rng(seed)
    img = np.empty((h, w, 3), np.float32)
    img[:] = sky_bgr
    top = (0.35 + 0.25 * _smooth_noise(rng, 1, w, (8, 64), (0.6, 0.4))[0]) * h
    mask = np.arange(h)[:, None] >= top.astype(int)[None, :]
    img[mask] = (40, 85, 55)
    n = _smooth_noise(rng, h, w, (2, 6, 24), (0.4, 0.4, 0.2))
    img[mask] *= (0.6 + 0.8 * n[mask])[..., None]
    for _ in range(6):  # buildings
        x0 = int(rng.integers(0, w - 120))
        bw = int(rng.integers(40, 120))
        bh = int(rng.integers(h // 3, int(0.8 * h)))
        img[h - bh:, x0: x0 + bw] = rng.integers(120, 200, 3)
        img[h - bh::12, x0: x0 + bw] *= 0.7
    return np.clip(img, 0, 255).astype(np.uint8)


def photo(name: str, index: int = 0, size: tuple[int, int] | None = None) -> np.ndarray | None:
    """A frame of a shared SOT sequence (read at run time), or None if the data is absent."""
    d = SHARED_SOT / name / "img"
    if not d.is_dir():
        return None
    files = sorted(d.iterdir())
    if not files:
        return None
    img = cv2.imread(str(files[index % len(files)]), cv2.IMREAD_COLOR)
    if img is None:
        return None
    if size is not None:
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    return img


def blurred(img: np.ndarray, factor: int = 8) -> np.ndarray:
    """The texture as seen from far away (a mip level), same size: less aliasing near the horizon."""
    h, w = img.shape[:2]
    small = cv2.resize(img, (max(1, w // factor), max(1, h // factor)), interpolation=cv2.INTER_AREA)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
