"""What a multi-view depth estimator returns (the MVSA network and the plane sweep alike)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch


@dataclass
class MVSAPrediction:
    """Depth for a batch of reference frames.

    Every map is at the resolution of the images given to ``predict`` unless its name says
    otherwise. Depth is z along the optical axis of the OpenCV reference camera, in the units of
    the poses.
    """

    depth: torch.Tensor
    """[B, H, W] final depth (last pass), at the input image resolution."""
    sky: torch.Tensor | None
    """[B, H, W] sky probability of the last pass (None for estimators without a sky head)."""
    depth_ranges: list[tuple[torch.Tensor, torch.Tensor]]
    """(min_depth [B], max_depth [B]) used by each pass, first pass first."""
    outputs: list[dict[str, torch.Tensor]] = field(default_factory=list)
    """Per pass: the raw network-resolution outputs (e.g. ``depth_pred_s0_b1hw`` ... ``s3``,
    ``sky_pred_s*_b1hw``, ``lowest_cost_bhw``, ``overall_mask_bhw``, ``cost_volume_bdhw``)."""

    @property
    def num_passes(self) -> int:
        return len(self.depth_ranges)
