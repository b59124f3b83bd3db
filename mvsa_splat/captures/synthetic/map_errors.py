"""MVSA-like gross errors for oracle maps: small blobs of wrong depth, as a failed match leaves them.

A multi-view stereo network rarely fails on a single pixel: a wrong match (a repeated texture, a
reflection, an occlusion edge) puts a whole patch at a wrong depth. :func:`outlier_blobs` draws such
patches: sparse random seeds, each dilated to a disc and carrying one depth factor for the disc.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np

OUTLIER_FACTOR_RANGES = ((0.7, 0.9), (1.1, 1.4))
"""Depth factors of an outlier blob: uniform over these ranges, i.e. [0.7, 1.4] without the 10 % around
1 that would not be a gross error at all."""


def disc_offsets(radius: int) -> np.ndarray:
    """(dy, dx) offsets [A, 2] of the pixels within ``radius`` of a centre (A = 13 for radius 2)."""
    span = np.arange(-radius, radius + 1)
    dy, dx = np.meshgrid(span, span, indexing="ij")
    inside = dy**2 + dx**2 <= radius**2
    return np.stack([dy[inside], dx[inside]], axis=-1)


def outlier_blobs(
    valid: np.ndarray,  # [H, W] bool
    fraction: float,
    rng: np.random.Generator,
    radius: int = 2,
) -> Tuple[np.ndarray, np.ndarray]:
    """Blobs covering about ``fraction`` of the valid pixels, and a depth factor per blob.

    Seeds are drawn on a grid padded by ``radius`` (so that image borders are covered as often as the
    interior), each with probability ``p = 1 - (1 - fraction) ** (1 / A)`` for a disc of A pixels: a
    pixel is then covered by at least one seed's disc with probability ``fraction``. Where discs
    overlap, the larger factor wins (patches merge into irregular shapes).

    Returns (mask [H, W] bool, within ``valid``; factor [H, W] float32, 1 outside the mask).
    """
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"outlier_fraction={fraction}: must be in [0, 1)")
    height, width = valid.shape
    offsets = disc_offsets(radius)  # [A, 2]
    p_seed = 1.0 - (1.0 - fraction) ** (1.0 / len(offsets))
    padded = (height + 2 * radius, width + 2 * radius)
    seeds = rng.random(padded) < p_seed  # [H + 2r, W + 2r]
    low_or_high = rng.random(padded) < 0.5
    (lo_a, lo_b), (hi_a, hi_b) = OUTLIER_FACTOR_RANGES
    unit = rng.random(padded)
    seed_factor = np.where(low_or_high, lo_a + unit * (lo_b - lo_a), hi_a + unit * (hi_b - hi_a))
    seed_factor = np.where(seeds, seed_factor, 0.0)  # [H + 2r, W + 2r], 0 = no seed
    factor = np.zeros((height, width))
    for dy, dx in offsets:  # a pixel takes the largest factor of the seeds whose disc covers it
        rows, cols = radius + dy, radius + dx
        factor = np.maximum(factor, seed_factor[rows : rows + height, cols : cols + width])
    mask = (factor > 0) & valid
    return mask, np.where(mask, factor, 1.0).astype(np.float32)
