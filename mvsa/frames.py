"""Which source views a reference frame is matched against: the official ``dense_offline`` policy.

MVSAnywhere's test tuples come from DeepVideoMVS' keyframe logic (official
``tools/tuple_generator.py`` with ``frame_tuple_type = dense_offline`` and
``tools/keyframe_buffer.py``):

1. Walk away from the reference alternately forwards and backwards in capture order
   (``ref+1, ref-1, ref+2, ref-2, ...``) and accept a frame as a keyframe when its DVMVS pose
   distance (:func:`mvsa.geometry.pose_distance`) to *every* keyframe already kept (the reference
   included) is at least ``keyframe_distance`` (0.1). Stop after 60 keyframes.
2. Score the keyframes with the DVMVS penalty (:func:`mvsa.geometry.dvmvs_penalty`, optimal
   translation 0.15, optimal rotation 0) and keep the ``num_sources`` (7) lowest.
3. The dataset then orders the sources by ascending pose distance to the reference.

The thresholds are in pose units (metres for the datasets MVSAnywhere was tested on), so a COLMAP
capture at an arbitrary scale gets arbitrary tuples. ``mode="scale_free"`` measures translations
in units of the capture's own typical baseline instead (the median distance from a camera to its
nearest neighbour, mapped to ``reference_baseline``), so multiplying every pose translation by any
factor selects the same frames. Rotation distances are unitless and are left alone.

``mode="official"`` reproduces the official code, including two quirks of
``OfflineKeyframeBuffer.get_best_measurement_frames_for_0index``: the penalties are computed
relative to the *first accepted keyframe* (the list is sliced ``[1:]`` before its element 0 is
taken as the reference), and at most ``(number of keyframes - 1)`` sources come out of step 2.
``mode="scale_free"`` ranks against the reference itself and has no such cap.

When fewer keyframes than ``num_sources`` exist the official generator pads the tuple with
*random* earlier frames; here the padding is deterministic: the not yet chosen frames with the
lowest penalty relative to the reference. With ``N - 1 < num_sources`` frames available all of them
are returned (no repeats).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np

from mvsa.geometry import dvmvs_penalty, relative_pose_distance

__all__ = [
    "SourceSelectionError",
    "DVMVSThresholds",
    "typical_baseline",
    "translation_unit",
    "select_sources",
    "select_all_sources",
]


class SourceSelectionError(ValueError):
    """The poses cannot give a source set (too few frames, bad shapes, non-finite reference)."""


@dataclass(frozen=True)
class DVMVSThresholds:
    """The DVMVS test-time constants of the official ``DVMVS_Config``."""

    keyframe_distance: float = 0.1
    """A frame becomes a keyframe when its pose distance to every kept keyframe is at least this."""
    optimal_translation: float = 0.15
    """Baseline (pose units) with zero translation penalty; shorter ones cost 5x more."""
    optimal_rotation: float = 0.0
    """Rotation measure with zero rotation penalty."""
    buffer_size: int = 30
    """``test_keyframe_buffer_size``; the offline tuple search keeps up to twice this many."""


def _as_poses(world_T_cams) -> np.ndarray:
    try:
        import torch

        if isinstance(world_T_cams, torch.Tensor):
            world_T_cams = world_T_cams.detach().cpu().double().numpy()
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    poses = np.asarray(world_T_cams, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise SourceSelectionError(
            f"world_T_cams must have shape [N, 4, 4] (camera-to-world), got {list(poses.shape)}"
        )
    return poses


def _camera_centres(poses: np.ndarray) -> np.ndarray:
    return poses[:, :3, 3]


def typical_baseline(world_T_cams) -> float:
    """Median distance from each camera centre to its nearest other camera centre (pose units).

    Coincident duplicates (distance 0) are ignored; frames with non-finite poses are skipped.
    Returns 0 when fewer than two distinct finite camera centres exist.
    """
    poses = _as_poses(world_T_cams)
    centres = _camera_centres(poses)
    centres = centres[np.isfinite(poses).all(axis=(1, 2))]
    if len(centres) < 2:
        return 0.0
    nearest = np.full(len(centres), np.inf)
    # blocks of rows keep memory at O(block * N) for captures with thousands of frames
    block = 512
    for start in range(0, len(centres), block):
        chunk = centres[start : start + block]
        dist = np.linalg.norm(chunk[:, None, :] - centres[None, :, :], axis=-1)
        dist[dist <= 0] = np.inf
        nearest[start : start + block] = dist.min(axis=1)
    nearest = nearest[np.isfinite(nearest)]
    return float(np.median(nearest)) if len(nearest) else 0.0


def translation_unit(world_T_cams, reference_baseline: float = 0.05) -> float:
    """Pose units per scale-free unit: ``typical_baseline / reference_baseline`` (1 when the capture
    has no baseline). The ``translation_scale`` of :func:`select_sources`; estimate it once per capture."""
    baseline = typical_baseline(world_T_cams)
    return baseline / reference_baseline if baseline > 0 else 1.0


def _distances_from(poses: np.ndarray, index: int, translation_scale: float):
    """Pose distance from frame ``index`` to all frames: (combined, rotation, translation) [N]."""
    rel = np.linalg.inv(poses[index])[None] @ poses  # [N, 4, 4]
    if translation_scale != 1.0:
        rel = rel.copy()
        rel[:, :3, 3] /= translation_scale
    return relative_pose_distance(rel)


def _official_keyframes(
    poses: np.ndarray, ref_index: int, thresholds: DVMVSThresholds, translation_scale: float
) -> list[int]:
    """Step 1: the offline keyframe buffer, as a list of frame indices (reference first)."""
    n = len(poses)
    finite = np.isfinite(poses).all(axis=(1, 2))
    capacity = 2 * thresholds.buffer_size
    buffer: deque[int] = deque([ref_index], maxlen=capacity)
    min_dist = _distances_from(poses, ref_index, translation_scale)[0]  # to the kept keyframes
    forward, backward = ref_index + 1, ref_index - 1
    go_forward = True
    exhausted_forward = exhausted_backward = False
    added = 0
    while not (exhausted_forward and exhausted_backward):
        if go_forward:
            go_forward = False
            if forward >= n:
                exhausted_forward = True
                continue
            candidate, forward = forward, forward + 1
        else:
            go_forward = True
            if backward < 0:
                exhausted_backward = True
                continue
            candidate, backward = backward, backward - 1
        # a frame with an unavailable (non-finite) pose is not a keyframe candidate
        if not finite[candidate] or not (min_dist[candidate] >= thresholds.keyframe_distance):
            continue
        buffer.append(candidate)
        added += 1
        if added >= capacity:
            break
        dist = _distances_from(poses, candidate, translation_scale)[0]
        min_dist = np.minimum(min_dist, np.where(np.isfinite(dist), dist, np.inf))
    return list(buffer)


def _penalties(
    poses: np.ndarray,
    anchor: int,
    indices: list[int],
    thresholds: DVMVSThresholds,
    translation_scale: float,
) -> np.ndarray:
    _, rotation, translation = _distances_from(poses, anchor, translation_scale)
    idx = np.asarray(indices, dtype=np.int64)
    return dvmvs_penalty(
        translation[idx],
        rotation[idx],
        thresholds.optimal_translation,
        thresholds.optimal_rotation,
    )


def select_sources(
    world_T_cams,
    ref_index: int,
    num_sources: int = 7,
    mode: Literal["scale_free", "official"] = "scale_free",
    *,
    reference_baseline: float = 0.05,
    translation_scale: float | None = None,
    thresholds: DVMVSThresholds = DVMVSThresholds(),
) -> list[int]:
    """Indices of the source views for frame ``ref_index`` of a capture, best first.

    Args:
        world_T_cams: [N, 4, 4] camera-to-world poses (NumPy or torch) in capture order; the order
            matters, since keyframes are searched outwards from the reference.
        ref_index: the reference frame.
        num_sources: how many sources to return (fewer when the capture has fewer other frames).
        mode: ``"official"`` (thresholds in pose units, exactly as the official code) or
            ``"scale_free"`` (translations in units of the capture's typical baseline).
        reference_baseline: scale-free mode: the pose-unit length the capture's typical
            nearest-neighbour baseline is mapped to (the official thresholds were tuned on metric
            video where consecutive keyframes are ~5 cm apart).
        translation_scale: scale-free mode: use this many pose units per normalised unit instead
            of estimating it from the poses (:func:`translation_unit`); pass the same value for
            every reference of a capture to save the estimate.
        thresholds: the DVMVS constants.

    Returns:
        ``num_sources`` distinct frame indices (never ``ref_index``), sorted by ascending pose
        distance to the reference, as the official dataset orders them.
    """
    poses = _as_poses(world_T_cams)
    n = len(poses)
    if not 0 <= ref_index < n:
        raise SourceSelectionError(f"ref_index {ref_index} is out of range for {n} poses")
    if n < 2:
        raise SourceSelectionError(
            f"source selection needs at least 2 frames (a reference and a source), got {n}"
        )
    if num_sources < 1:
        raise SourceSelectionError(f"num_sources must be >= 1, got {num_sources}")
    if not np.isfinite(poses[ref_index]).all():
        raise SourceSelectionError(f"the pose of reference frame {ref_index} is not finite")
    if mode not in ("official", "scale_free"):
        raise SourceSelectionError(f"mode must be 'scale_free' or 'official', got {mode!r}")

    if mode == "official":
        scale = 1.0
    elif translation_scale is not None:
        if not translation_scale > 0:
            raise SourceSelectionError(f"translation_scale must be > 0, got {translation_scale}")
        scale = float(translation_scale)
    else:
        scale = translation_unit(poses, reference_baseline)

    keyframes = _official_keyframes(poses, ref_index, thresholds, scale)
    if mode == "official":
        # the official ranking: drop buffer element 0, rank against the new element 0
        candidates = keyframes[1:]
        chosen: list[int] = []
        if candidates:
            count = min(num_sources, len(candidates) - 1)
            penalties = _penalties(poses, candidates[0], candidates, thresholds, scale)
            order = np.argpartition(penalties, count - 1)[:count] if count > 0 else []
            chosen = [candidates[i] for i in order]
    else:
        candidates = [k for k in keyframes if k != ref_index]
        chosen = []
        if candidates:
            penalties = _penalties(poses, ref_index, candidates, thresholds, scale)
            order = np.argsort(penalties, kind="stable")[:num_sources]
            chosen = [candidates[i] for i in order]

    if len(chosen) < num_sources:
        # deterministic padding: best remaining frames by penalty w.r.t. the reference
        finite = np.isfinite(poses).all(axis=(1, 2))
        rest = [i for i in range(n) if i != ref_index and i not in chosen and finite[i]]
        if rest:
            pen = _penalties(poses, ref_index, rest, thresholds, scale)
            order = np.argsort(pen, kind="stable")[: num_sources - len(chosen)]
            chosen += [rest[i] for i in order]
    if not chosen:
        raise SourceSelectionError(
            f"no frame other than {ref_index} has a finite pose; cannot select sources"
        )

    # the dataset's order: ascending combined pose distance to the reference
    combined = _distances_from(poses, ref_index, scale)[0]
    chosen.sort(key=lambda i: (combined[i], i))
    return [int(i) for i in chosen]


def select_all_sources(
    world_T_cams,
    num_sources: int = 7,
    mode: Literal["scale_free", "official"] = "scale_free",
    *,
    reference_baseline: float = 0.05,
    thresholds: DVMVSThresholds = DVMVSThresholds(),
) -> list[list[int]]:
    """:func:`select_sources` for every frame of a capture (the baseline is estimated once)."""
    poses = _as_poses(world_T_cams)
    scale = translation_unit(poses, reference_baseline) if mode == "scale_free" else None
    return [
        select_sources(
            poses,
            i,
            num_sources,
            mode,
            reference_baseline=reference_baseline,
            translation_scale=scale,
            thresholds=thresholds,
        )
        for i in range(len(poses))
    ]
