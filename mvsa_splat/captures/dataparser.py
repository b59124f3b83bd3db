"""The map nerfstudio's dataparser applies to a capture's poses, from the capture's own frame.

nerfstudio reports ``dataparser_transform`` / ``dataparser_scale`` relative to the *original* data
frame: it composes the file's ``applied_transform`` (or, for a ``colmap/sparse/0`` capture without
one, the transform it assumes) and multiplies in ``applied_scale``. The poses in the file, which are
the `Capture`'s poses, are already in the applied frame, so both are taken out again here, from what
the capture reader parsed (never by reading transforms.json a second time).

Pure NumPy and duck-typed on the dataparser outputs, so both the datamanager and mesh extraction
use it without importing each other.
"""

from __future__ import annotations

import numpy as np


def _as_float64(value) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor, possibly on a GPU
        value = value.detach().cpu().numpy()
    return np.asarray(value, dtype=np.float64)


def dataparser_map(capture, dataparser_outputs) -> tuple[np.ndarray, float]:
    """(transform [3, 4] float64, scale) with ``p_ns = scale * (R p + t)`` for a point ``p`` in the
    capture's frame and units (``transform = [R | t]``); ``scale`` turns capture lengths (depths)
    into nerfstudio lengths.

    ``capture``: a `Capture` (its ``applied_transform`` [4, 4] and ``applied_scale`` or None);
    ``dataparser_outputs``: anything with ``dataparser_transform`` [3, 4] and ``dataparser_scale``.
    """
    transform = np.eye(4)
    transform[:3, :] = _as_float64(dataparser_outputs.dataparser_transform)[:3, :]
    scale = float(dataparser_outputs.dataparser_scale)
    if capture.applied_transform is not None:
        transform = transform @ np.linalg.inv(_as_float64(capture.applied_transform))
    if capture.applied_scale is not None:
        scale /= float(capture.applied_scale)
    return transform[:3], scale
