"""Two-stage ``--model classical`` over a capture: every view's seeding sweep, then each view's completion.

``mvsa.classical.Classical`` seeds its planes with the confident depths of its own plane sweep; beside an
occluder many of them carry the occluder's depth. Over a capture, each view can check its seeds against
its sources' *own* sweeps (``Classical.predict(src_sweep_depths=...)``, COLMAP / ACMM geometric
consistency). This wrapper gives the estimator (``mvsa_splat.precompute.estimator.Estimator``) those
extra arguments per batch: each frame is swept once with its own sources (stage 1, lazily, the first time
a reference or a source needs it), its sweep depth is kept on the sweep grid (160x120 floats per frame),
and its full sweep result is reused when the frame itself is completed (stage 2), so the two stages cost
no more sweeps than the single-frame flow.

With ``geometric_weight`` > 0, each reference's candidates are also checked against its sources' *own
completions* (``Classical.predict(src_completed_depths=...)``, ACMM's geometric consistency): every frame
that is a source is first completed on its own (stage 2a, its depth kept on the completion grid, <= 320x240
floats per frame), then each reference is completed with those (stage 2b). That is one more completion per
source frame, and still one sweep per frame.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from mvsa_splat.precompute.estimator import FrameLoader
from mvsa_splat.precompute.feature_cache import FeatureCache

SWEEP_IMAGE_CACHE_BYTES = 256 * 2**20
MAX_REUSABLE = 12
"""References whose stage-2a work (about 15 MB each at 320x240) is kept for their stage 2b at once; the
estimator completes references in order and a reference's sources are its neighbours, so only a few wait."""


class TwoStageClassical:
    """``Classical`` with ``frame_kwargs(refs, sources)`` for the estimator (see the module docstring)."""

    kind = "classical"

    def __init__(self, model, capture, poses: np.ndarray, frame_sources: dict[int, list[int]],
                 references: list[int], resolution_hw: tuple[int, int], device,
                 select_sources: Callable[[int], list[int]]) -> None:
        self.model = model
        self.config = model.config
        self.poses = poses  # [N, 4, 4] world_T_cam
        # sources of the references (the estimator's own lists) and of the frames swept or completed so far: with
        # the geometric check a source's own completion sweeps *its* sources too, which a run over some frames
        # (--frames) has not selected, so those are looked up on demand (``select_sources``)
        self.frame_sources = dict(frame_sources)
        self.select_sources = select_sources
        self.references = set(references)  # frames that will be completed (their full sweep is kept until then)
        self.device = torch.device(device)
        # its own loader and cache: the depth phase's loader records each frame's full-size K when it
        # loads the frame, which a shared cache entry made here would skip
        self.loader = FrameLoader(capture, tuple(resolution_hw), FeatureCache(SWEEP_IMAGE_CACHE_BYTES), 1)
        self.sweeps: dict[int, object] = {}  # frame -> its sweep's MVSAPrediction, until its last completion
        self.sweep_depths: dict[int, torch.Tensor] = {}  # frame -> sweep depth [hs, ws] (0 = none)
        self.geometric = self.config.geometric_weight > 0
        # frames that are some reference's source: with the geometric check each is completed on its own first
        self.sourced = {s for r in references for s in self._sources(r)} if self.geometric else set()
        self.first_completions: dict[int, torch.Tensor] = {}  # frame -> its own completion [hc, wc] (stage 2a)
        # reference -> what its stage-2a call computed that the votes do not change (its fill sweep and its
        # completion state), so that stage 2b only re-selects
        self.reusable: dict[int, dict] = {}

    def predict(self, *args, **kwargs):
        return self.model.predict(*args, **kwargs)

    def _sources(self, index: int) -> list[int]:
        if index not in self.frame_sources:
            self.frame_sources[index] = list(self.select_sources(index))
        return self.frame_sources[index]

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
            ref, src, K, pose, src_pose, src_K = self._inputs(index, self._sources(index))
            swept = self.model.sweep_views(ref, src, K, pose, src_pose, num_refinements=1, src_K=src_K)
            if index in self.references or index in self.sourced:
                self.sweeps[index] = swept
            self.sweep_depths[index] = swept.outputs[-1]["depth_bhw"][0].float()
        return self.sweep_depths[index]

    def _release(self, index: int) -> None:
        """Drop a frame's full sweep once nothing will complete it again."""
        if index not in self.references and (index not in self.sourced or index in self.first_completions):
            self.sweeps.pop(index, None)

    def first_completion(self, index: int) -> torch.Tensor:
        """Frame ``index`` completed with its own sources and their sweeps (stage 2a): depth [hc, wc]."""
        if index not in self.first_completions:
            sources = self._sources(index)
            neighbours = torch.stack([self.sweep_depth(s) for s in sources])[None].to(self.device)
            self.sweep_depth(index)
            swept = self.sweeps.get(index)
            ref, src, K, pose, src_pose, src_K = self._inputs(index, sources)
            pred = self.model.predict(ref, src, K, pose, src_pose, num_refinements=1, src_K=src_K,
                                      src_sweep_depths=neighbours, sweep=swept)
            last = pred.outputs[-1]
            self.first_completions[index] = last["depth_bhw"][0].float()
            if index in self.references:
                self.reusable[index] = {"fill": last["fill"], "states": last["states"]}
                while len(self.reusable) > MAX_REUSABLE:  # e.g. references done in an earlier run: recomputed if needed
                    self.reusable.pop(next(iter(self.reusable)))
            self._release(index)
        return self.first_completions[index]

    def frame_kwargs(self, refs: list[int], sources: list[list[int]]) -> dict:
        """``src_sweep_depths`` [B, M, hs, ws] for these references, with the geometric check
        ``src_completed_depths`` [B, M, hc, wc], and (one reference swept with these sources) its own ``sweep``."""
        neighbours = torch.stack([torch.stack([self.sweep_depth(s) for s in srcs]) for srcs in sources])
        kwargs = {"src_sweep_depths": neighbours.to(self.device)}
        if self.geometric:
            completed = torch.stack([torch.stack([self.first_completion(s) for s in srcs]) for srcs in sources])
            kwargs["src_completed_depths"] = completed.to(self.device)
        if len(refs) == 1 and list(self.frame_sources.get(refs[0], [])) == list(sources[0]):
            self.sweep_depth(refs[0])
            swept = self.sweeps.get(refs[0])
            if swept is not None:
                kwargs["sweep"] = swept
            if refs[0] in self.reusable:  # stage 2a of this reference ran with the same sources and sweeps
                kwargs.update(self.reusable.pop(refs[0]))
        for ref in refs:  # its last completion is this call
            self.references.discard(ref)
            self._release(ref)
        return kwargs

    def close(self) -> None:
        self.loader.close()
