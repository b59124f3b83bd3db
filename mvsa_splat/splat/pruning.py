"""Prior-aware pruning: remove Gaussians that float in free space in front of a confident MVSA depth.

A Gaussian whose centre lies, in every training view that sees it with a confident prior, clearly
in front of the prior surface (z < prior_depth * (1 - margin)) sits where the prior says there is
nothing: a floater. Gaussians on or behind the surface (occluded ones) are kept, and so are those
that too few views see with a confident prior (nothing to say about them).

``floaters_in_front`` is the pure test; ``stack_prior_views`` / ``prior_views_of`` gather the fixed
priors and cameras of the training views once; ``prune_floaters`` removes the floaters from Splatfacto's parameters, their
optimiser states and the densification strategy's running state (gsplat's ``strategy.ops.remove``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Dict, List, NamedTuple, Optional, Sequence, Union

import torch
from nerfstudio.utils.rich_utils import CONSOLE

from mvsa.camera import resize_intrinsics
from mvsa.geometry import project, sample_image, transform_points
from mvsa_splat.splat.datamanager import nearest_resize


@dataclass
class PriorPruneConfig:
    """When and how strictly to prune Gaussians floating in front of the MVSA depth."""

    every: int = 100
    """Steps between two prunes; 0 turns prior-aware pruning off."""
    start: int = 300
    """First step that may prune (after Splatfacto's warm-up, once Gaussians have moved)."""
    stop: int = 15000
    """Last step that may prune (as Splatfacto's stop_split_at: the set of Gaussians is final after it)."""
    margin: float = 0.1
    """Relative margin: a Gaussian is in front of the prior when its depth < prior depth * (1 - margin)."""
    min_views: int = 2
    """A Gaussian is judged only when at least this many views see it with a confident, valid prior."""
    min_confidence: float = 0.5
    """Prior pixels with a confidence below this do not count (neither to prune nor to keep)."""
    max_views: int = 32
    """Training views checked per prune, spread evenly over them (bounds time and memory)."""

    def __post_init__(self) -> None:
        problems = [
            f"every {self.every} (steps, >= 0)" if self.every < 0 else "",
            f"margin {self.margin} (in [0, 1))" if not 0.0 <= self.margin < 1.0 else "",
            f"min-views {self.min_views} (>= 1)" if self.min_views < 1 else "",
            f"max-views {self.max_views} (>= 1)" if self.max_views < 1 else "",
        ]
        problems = [p for p in problems if p]
        if problems:
            raise ValueError(f"--pipeline.model.prior-prune: bad {', '.join(problems)}")

    def due(self, step: int) -> bool:
        """Whether step is a pruning step (every-th step from 0, within [start, stop])."""
        return self.every > 0 and self.start <= step <= self.stop and step % self.every == 0


class PriorViews(NamedTuple):
    """The fixed priors of the checked training views, stacked, on the model's device."""

    viewmats: torch.Tensor
    """[V, 4, 4] world -> OpenCV camera (gsplat's view matrices)."""
    Ks: torch.Tensor
    """[V, 3, 3] intrinsics at the maps' resolution, +0.5 pixel centres."""
    depth: torch.Tensor
    """[V, H, W] prior z-depth (nerfstudio units), 0 = invalid."""
    confidence: torch.Tensor
    """[V, H, W] prior confidence in [0, 1] (0 where masked out)."""


def evenly_spread(count: int, most: int) -> List[int]:
    """At most ``most`` indices of range(count), spread evenly and including the first and last."""
    if count <= most:
        return list(range(count))
    return torch.linspace(0, count - 1, most).round().long().unique().tolist()


def floaters_in_front(
    means: torch.Tensor,
    viewmats: torch.Tensor,
    Ks: torch.Tensor,
    prior_depth: torch.Tensor,
    prior_confidence: torch.Tensor,
    margin: float = 0.1,
    min_views: int = 2,
    min_confidence: float = 0.5,
    chunk: int = 65536,
) -> torch.Tensor:
    """Which Gaussians float in front of the prior: mask [N] bool.

    means [N, 3] (world); viewmats [V, 4, 4] (world -> OpenCV camera); Ks [V, 3, 3] at the priors'
    resolution (+0.5 pixel centres); prior_depth, prior_confidence [V, H, W] (depth 0 = invalid).
    True where the centre projects inside the image with positive depth in >= min_views views whose
    prior at that pixel (nearest) is valid with confidence >= min_confidence, and in every such view
    lies in front of it: z < prior_depth * (1 - margin). Processed ``chunk`` Gaussians at a time
    (memory ~ V * chunk * 8 floats).
    """
    views, height, width = prior_depth.shape
    if viewmats.shape != (views, 4, 4) or Ks.shape != (views, 3, 3) or prior_confidence.shape != prior_depth.shape:
        raise ValueError(
            f"floaters_in_front: viewmats {tuple(viewmats.shape)}, Ks {tuple(Ks.shape)}, prior_confidence "
            f"{tuple(prior_confidence.shape)} must be [V, 4, 4], [V, 3, 3], [V, H, W] for prior_depth {tuple(prior_depth.shape)}"
        )
    dtype = prior_depth.dtype
    # confident, valid prior depth; 0 elsewhere, so one nearest sample tells both
    usable = torch.where((prior_depth > 0) & (prior_confidence >= min_confidence), prior_depth, 0.0)  # [V, H, W]
    mask = torch.zeros(means.shape[0], dtype=torch.bool, device=means.device)
    for begin in range(0, means.shape[0], chunk):
        points = means[begin : begin + chunk].to(dtype)  # [n, 3]
        in_cameras = transform_points(viewmats.to(dtype), points.expand(views, -1, -1))  # [V, n, 3]
        uv, z = project(in_cameras, Ks.to(dtype))  # [V, n, 2], [V, n]
        prior, inside = sample_image(usable, uv[:, :, None, :], mode="nearest")  # [V, n, 1] each
        prior, inside = prior[..., 0], inside[..., 0]  # [V, n]
        judged = inside & (z > 0) & (prior > 0)  # [V, n]
        not_in_front = judged & ~(z < prior * (1.0 - margin))  # [V, n]
        mask[begin : begin + chunk] = (judged.sum(0) >= min_views) & ~not_in_front.any(0)
    return mask


def stack_prior_views(
    views: Sequence[Dict[str, torch.Tensor]],
    viewmats: torch.Tensor,
    Ks: torch.Tensor,
    max_views: int,
    device: Union[torch.device, str],
) -> Optional[PriorViews]:
    """The priors of at most max_views training views (spread evenly) that have maps, or None when none has.

    views: the datamanager's cached training data (``mvsa_depth`` / ``mvsa_confidence`` [H, W, 1],
    optional ``mask`` [H, W, 1]); viewmats [V, 4, 4], Ks [V, 3, 3] at the images' resolution (the
    Ks are rescaled to each map's resolution). Maps of different sizes are brought to the first one's.
    """
    chosen = [i for i in evenly_spread(len(views), max_views) if "mvsa_depth" in views[i]]
    if not chosen:
        return None
    size = tuple(views[chosen[0]]["mvsa_depth"].shape[:2])
    depths, confidences, intrinsics = [], [], []
    for i in chosen:
        depth, confidence = views[i]["mvsa_depth"], views[i]["mvsa_confidence"]  # [h, w, 1]
        image_size = tuple(views[i]["image"].shape[:2]) if "image" in views[i] else tuple(depth.shape[:2])
        if "mask" in views[i]:  # pixels the user masked out say nothing about free space
            keep = nearest_resize(views[i]["mask"].float().cpu(), tuple(depth.shape[:2])) > 0.5
            confidence = confidence * keep.to(confidence.device, confidence.dtype)
        depths.append(nearest_resize(depth, size)[..., 0].to(device, torch.float32))  # [H, W]
        confidences.append(nearest_resize(confidence, size)[..., 0].to(device, torch.float32))
        intrinsics.append(resize_intrinsics(Ks[i].to(device, torch.float32), image_size, size))  # [3, 3]
    return PriorViews(
        viewmats=viewmats[chosen].to(device, torch.float32),
        Ks=torch.stack(intrinsics),
        depth=torch.stack(depths),
        confidence=torch.stack(confidences),
    )


def prior_views_of(
    datamanager, viewmat_from_c2w: Callable[[torch.Tensor], torch.Tensor], max_views: int, device: Union[torch.device, str]
) -> Optional[PriorViews]:
    """stack_prior_views of a full-image datamanager's cached training views and cameras
    (nerfstudio camera-to-worlds [V, 3, 4] -> gsplat view matrices with the model's viewmat_from_c2w);
    None (with a warning) for a datamanager that caches no training views."""
    views = getattr(datamanager, "cached_train", None)
    if views is None:
        CONSOLE.print(f"[yellow]prior-aware pruning off: {type(datamanager).__name__} caches no training views (use mvsa-splatfacto's datamanager)")
        return None
    cameras = datamanager.train_dataset.cameras
    return stack_prior_views(views, viewmat_from_c2w(cameras.camera_to_worlds), cameras.get_intrinsics_matrices(), max_views, device)


@torch.no_grad()
def prune_floaters(
    params: Union[Dict[str, torch.nn.Parameter], torch.nn.ParameterDict],
    optimizers: Dict[str, torch.optim.Optimizer],
    state: Dict,
    prior: PriorViews,
    config: PriorPruneConfig,
    step: int,
) -> int:
    """Remove the Gaussians ``floaters_in_front`` flags from params (N rows each), their optimisers'
    states and the strategy's running state; prints and returns how many were removed."""
    from gsplat.strategy.ops import remove

    tick = time.perf_counter()
    mask = floaters_in_front(
        params["means"].detach(), prior.viewmats, prior.Ks, prior.depth, prior.confidence,
        config.margin, config.min_views, config.min_confidence,
    )
    count = int(mask.sum())
    if count:
        remove(params=params, optimizers=optimizers, state=state, mask=mask)
    CONSOLE.print(
        f"prior-aware pruning, step {step}: removed {count} of {mask.shape[0]} Gaussians in front of the MVSA depth "
        f"({len(prior.depth)} views, {time.perf_counter() - tick:.2f} s)"
    )
    return count
