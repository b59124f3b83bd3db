"""Textures for synthetic scenes: scikit-image's bundled photographs plus procedural patterns.

Every texture is a square float32 RGB image in [0, 1] of size TEXTURE_SIZE with a mip pyramid, so the
renderer can pick a level from each pixel's footprint (no aliasing on far, high-frequency walls).
Procedural textures use fixed generators, so a scene looks the same on every machine.

``styled_texture(name, mode)`` gives the weak-texture variants of ``mvsa_splat synth --texture``:
``full`` the texture itself, ``low`` its mean colour plus LOW_CONTRAST x its detail (a faint
texture), ``none`` its mean colour only (uniform albedo, as a CAD render).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

TEXTURE_SIZE = 256
TEXTURE_MODES = ("full", "low", "none")
LOW_CONTRAST = 0.12
"""``low``: fraction of the texture's deviation from its mean colour that is kept."""


@dataclass(frozen=True)
class Material:
    """A texture with its physical tile size (world units covered by one texture repeat)."""

    name: str
    tile: float


def _square(image: np.ndarray) -> np.ndarray:
    """Centre-crop to a square and resize to TEXTURE_SIZE; float32 RGB in [0, 1]."""
    image = np.asarray(image)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    image = image[..., :3].astype(np.float32)
    if image.max() > 1.5:
        image = image / 255.0
    h, w = image.shape[:2]
    side = min(h, w)
    y0, x0 = (h - side) // 2, (w - side) // 2
    crop = np.ascontiguousarray(image[y0 : y0 + side, x0 : x0 + side])
    return cv2.resize(crop, (TEXTURE_SIZE, TEXTURE_SIZE), interpolation=cv2.INTER_AREA).clip(0.0, 1.0)


def _tileable_noise(rng: np.random.Generator, cells: int, octaves: int = 4) -> np.ndarray:
    """Multi-octave value noise [S, S] in [0, 1] that wraps around (tiles without seams)."""
    size = TEXTURE_SIZE
    total = np.zeros((size, size), np.float32)
    amplitude, weight = 1.0, 0.0
    for octave in range(octaves):
        n = cells * 2**octave
        grid = rng.random((n, n)).astype(np.float32)
        tiled = np.tile(grid, (3, 3))  # resize the 3x3 tiling, keep the middle: wraps at the borders
        big = cv2.resize(tiled, (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)
        total += amplitude * big[size : 2 * size, size : 2 * size]
        weight += amplitude
        amplitude *= 0.5
    total /= weight
    return ((total - total.min()) / max(float(np.ptp(total)), 1e-6)).astype(np.float32)


def _tint(gray: np.ndarray, dark: tuple[float, float, float], light: tuple[float, float, float]) -> np.ndarray:
    g = gray[..., None]
    return (np.asarray(dark, np.float32) * (1.0 - g) + np.asarray(light, np.float32) * g).astype(np.float32)


def _gray(image: np.ndarray) -> np.ndarray:
    return _square(image).mean(axis=2)


def _procedural(name: str) -> np.ndarray:
    rng = np.random.default_rng(sum(map(ord, name)) * 7919)  # fixed per texture name
    size = TEXTURE_SIZE
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    if name.startswith("plaster"):
        tones = {"plaster_warm": ((0.62, 0.55, 0.45), (0.93, 0.88, 0.80)),
                 "plaster_blue": ((0.35, 0.45, 0.58), (0.72, 0.80, 0.90)),
                 "plaster_green": ((0.38, 0.50, 0.36), (0.75, 0.85, 0.70))}[name]
        return _tint(_tileable_noise(rng, 8, 5), *tones)
    if name == "wood":
        noise = _tileable_noise(rng, 3, 4)
        rings = 0.5 + 0.5 * np.sin(2 * np.pi * (6 * yy + 1.5 * noise))
        planks = ((np.floor(yy * 4) % 2) * 0.15)[..., None]
        return (_tint(rings * 0.7 + 0.3 * noise, (0.35, 0.20, 0.10), (0.75, 0.52, 0.30)) - planks).clip(0, 1)
    if name == "checker":
        checks = ((np.floor(xx * 8) + np.floor(yy * 8)) % 2).astype(np.float32)
        hue = _tileable_noise(rng, 2, 3)
        base = np.stack([0.3 + 0.6 * hue, 0.8 - 0.5 * hue, 0.4 + 0.3 * np.roll(hue, 64, 0)], axis=2)
        return (base * (0.45 + 0.55 * checks[..., None])).clip(0, 1).astype(np.float32)
    if name == "fabric":
        noise = _tileable_noise(rng, 8, 3)
        weave = 0.5 + 0.25 * np.sin(2 * np.pi * 32 * xx) * np.sin(2 * np.pi * 32 * yy)
        return _tint((0.6 * weave + 0.4 * noise).clip(0, 1), (0.25, 0.10, 0.12), (0.80, 0.45, 0.40))
    if name == "facade":
        # wall noise with a 3 x 4 grid of windows per tile (dark glass with frames)
        wall = _tint(_tileable_noise(rng, 6, 4), (0.50, 0.45, 0.40), (0.85, 0.80, 0.70))
        wx, wy = (xx * 3) % 1.0, (yy * 4) % 1.0
        window = (wx > 0.2) & (wx < 0.8) & (wy > 0.2) & (wy < 0.75)
        glass = _tint(_tileable_noise(rng, 16, 2), (0.08, 0.10, 0.15), (0.35, 0.45, 0.55))
        return np.where(window[..., None], glass, wall).astype(np.float32)
    if name == "asphalt":
        return _tint(_tileable_noise(rng, 32, 3), (0.15, 0.15, 0.16), (0.45, 0.45, 0.46))
    raise KeyError(name)


def _photo(name: str) -> np.ndarray:
    import skimage.data as data

    tinted = {
        "brick": ((0.35, 0.12, 0.08), (0.90, 0.55, 0.42)),
        "gravel": ((0.25, 0.22, 0.18), (0.85, 0.80, 0.72)),
        "grass": ((0.10, 0.25, 0.05), (0.55, 0.80, 0.35)),
        "camera": ((0.10, 0.10, 0.20), (0.95, 0.90, 0.85)),
        "coins": ((0.20, 0.15, 0.05), (0.95, 0.85, 0.55)),
        "moon": ((0.10, 0.10, 0.12), (0.90, 0.90, 0.95)),
    }
    loaders = {
        "immunohistochemistry": data.immunohistochemistry,
        "hubble": data.hubble_deep_field,
        "colorwheel": data.colorwheel,
    }
    if name in tinted:
        return _tint(_gray(getattr(data, name)()), *tinted[name])
    loader = loaders.get(name) or getattr(data, name)
    return _square(loader())


PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry", "hubble", "retina", "colorwheel",
          "brick", "gravel", "grass", "camera", "coins", "moon")
PROCEDURAL = ("plaster_warm", "plaster_blue", "plaster_green", "wood", "checker", "fabric", "facade", "asphalt")


@lru_cache(maxsize=None)
def texture(name: str) -> np.ndarray:
    """Texture [S, S, 3] float32 in [0, 1] by name (a scikit-image photo or a procedural pattern)."""
    if name in PROCEDURAL:
        return _procedural(name)
    if name in PHOTOS:
        return _photo(name)
    raise KeyError(f"unknown texture {name!r}; known: {', '.join(PHOTOS + PROCEDURAL)}")


def mip_pyramid(image: np.ndarray) -> list[np.ndarray]:
    """[S, S, 3] -> list of levels [S >> l, S >> l, 3] down to 1x1 (box filtered)."""
    levels = [image]
    while levels[-1].shape[0] > 1:
        prev = levels[-1]
        levels.append(0.25 * (prev[0::2, 0::2] + prev[1::2, 0::2] + prev[0::2, 1::2] + prev[1::2, 1::2]))
    return levels


def styled_texture(name: str, mode: str = "full") -> np.ndarray:
    """Texture [S, S, 3] of ``name`` in a --texture mode: full, low (faint) or none (uniform mean colour)."""
    if mode not in TEXTURE_MODES:
        raise ValueError(f"unknown texture mode {mode!r}; use one of {', '.join(TEXTURE_MODES)}")
    image = texture(name)
    if mode == "full":
        return image
    mean = image.reshape(-1, 3).mean(axis=0)
    if mode == "none":
        return np.broadcast_to(mean, image.shape).astype(np.float32)
    return (mean + LOW_CONTRAST * (image - mean)).clip(0.0, 1.0).astype(np.float32)
