"""The RANSAC vote count of :func:`mvsa.classical_planes.fit_planes` as one numba kernel.

PyTorch scores every hypothesis of a point's group on every point at once: a gather of the hypotheses
[n, H, k] and a product of the same size (55 MB of float64 for 24 000 points and 96 hypotheses, a few hundred
times per capture view). This walks the points once per hypothesis and adds the votes in place: the same
residuals in the same order of operations, so the same supports.

Serial on purpose. With ``parallel=True`` (numba's threads taking the hypotheses) a whole outdoor/full precompute
took about 1 CPU-s more per frame, side by side (5.3-5.4 against 4.3 user s/frame), most likely in the hand-over
between numba's and PyTorch's thread pools, while the serial kernel takes ~10 ms a call.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True)
def ransac_support(
    rows: np.ndarray,  # [n, k] float64 the scored points' rows (rows . t = 1 on the plane)
    group: np.ndarray,  # [n] int64 their groups
    theta: np.ndarray,  # [G, H, k] float64 the hypotheses
    threshold: float,  # |residual| below this: a vote
    behind_weight: float,  # a residual above behind_factor x threshold: -behind_weight (0: off)
    behind_factor: float,
    out: np.ndarray,  # [G, H] float64, zeroed: the votes of each hypothesis
) -> None:
    num_points, k = rows.shape
    hypotheses = theta.shape[1]
    behind = behind_factor * threshold
    for h in range(hypotheses):
        for i in range(num_points):
            g = group[i]
            residual = rows[i, 0] * theta[g, h, 0]
            for j in range(1, k):
                residual += rows[i, j] * theta[g, h, j]
            residual -= 1.0
            if abs(residual) < threshold:
                out[g, h] += 1.0
            if behind_weight > 0.0 and residual > behind:
                out[g, h] -= behind_weight
