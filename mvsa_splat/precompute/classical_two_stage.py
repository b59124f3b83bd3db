"""Two-stage ``--model classical`` over a capture: every view's seeding sweep, then each view's completion.

``mvsa.classical.Classical`` seeds its planes with the confident depths of its own plane sweep; beside an
occluder many of them carry the occluder's depth. Over a capture, each view can check its seeds against
its sources' *own* sweeps (``Classical.predict(src_sweep_depths=...)``, COLMAP / ACMM geometric
consistency). This wrapper gives the estimator (``mvsa_splat.precompute.estimator.Estimator``) those
extra arguments per batch: each frame is swept once with its own sources (stage 1, lazily, the first time
a reference or a source needs it), its sweep depth is kept on the sweep grid (160x120 floats per frame),
and its full sweep result is reused when the frame itself is completed (stage 2), so the two stages cost
no more sweeps than the single-frame flow.
"""

from __future__ import annotations

import numpy as np
import torch

from mvsa_splat.precompute.estimator import FrameLoader
from mvsa_splat.precompute.feature_cache import FeatureCache

SWEEP_IMAGE_CACHE_BYTES = 256 * 2**20


class TwoStageClassical:
    """``Classical`` with ``frame_kwargs(refs, sources)`` for the estimator (see the module docstring)."""

    kind = "classical"

    def __init__(self, model, capture, poses: np.ndarray, frame_sources: dict[int, list[int]],
                 references: list[int], resolution_hw: tuple[int, int], device) -> None:
        self.model = model
        self.config = model.config
        self.poses = poses  # [N, 4, 4] world_T_cam
        self.frame_sources = frame_sources  # sources of every frame that is a reference or a source
        self.references = set(references)  # frames that will be completed (their full sweep is kept until then)
        self.device = torch.device(device)
        # its own loader and cache: the depth phase's loader records each frame's full-size K when it
        # loads the frame, which a shared cache entry made here would skip
        self.loader = FrameLoader(capture, tuple(resolution_hw), FeatureCache(SWEEP_IMAGE_CACHE_BYTES), 1)
        self.sweeps: dict[int, object] = {}  # frame -> its sweep's MVSAPrediction, until the frame is completed
        self.sweep_depths: dict[int, torch.Tensor] = {}  # frame -> sweep depth [hs, ws] (0 = none)

    def predict(self, *args, **kwargs):
        return self.model.predict(*args, **kwargs)

    def _inputs(self, index: int, sources: list[int]):
        dev = self.device
        image, K = self.loader.model_image(index)
        loaded = [self.loader.model_image(s) for s in sources]
        return (image[None].to(dev),  # [1, 3, h, w] uint8
                torch.stack([img for img, _ in loaded])[None].to(dev),  # [1, M, 3, h, w]
                torch.from_numpy(K[None]).float().to(dev),  # [1, 3, 3]
                torch.from_numpy(self.poses[[index]]).float().to(dev),  # [1, 4, 4]
                torch.from_numpy(np.stack([self.poses[s] for s in sources]))[None].float().to(dev),  # [1, M, 4, 4]
                torch.from_numpy(np.stack([k for _, k in loaded]))[None].float().to(dev))  # [1, M, 3, 3]

    def sweep_depth(self, index: int) -> torch.Tensor:
        """Frame ``index``'s seeding sweep depth [hs, ws], swept once with its own sources."""
        if index not in self.sweep_depths:
            ref, src, K, pose, src_pose, src_K = self._inputs(index, self.frame_sources[index])
            swept = self.model.sweep_views(ref, src, K, pose, src_pose, num_refinements=1, src_K=src_K)
            if index in self.references:
                self.sweeps[index] = swept
            self.sweep_depths[index] = swept.outputs[-1]["depth_bhw"][0].float()
        return self.sweep_depths[index]

    def frame_kwargs(self, refs: list[int], sources: list[list[int]]) -> dict:
        """``src_sweep_depths`` [B, M, hs, ws] for these references, and (one reference swept with these
        sources) its own ``sweep``."""
        neighbours = torch.stack([torch.stack([self.sweep_depth(s) for s in srcs]) for srcs in sources])
        kwargs = {"src_sweep_depths": neighbours.to(self.device)}
        if len(refs) == 1 and list(self.frame_sources.get(refs[0], [])) == list(sources[0]):
            self.sweep_depth(refs[0])
            swept = self.sweeps.pop(refs[0], None)
            if swept is not None:
                kwargs["sweep"] = swept
        return kwargs

    def close(self) -> None:
        self.loader.close()
