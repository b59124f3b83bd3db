"""Image-edge-aware segmentation and geodesic label propagation for :mod:`mvsa.classical`.

A segment is a 4-connected set of pixels whose neighbouring colours differ by less than a threshold:
on a weakly textured or uniformly painted face that is the face, bounded by the image edges where
the surface (normal, material, occlusion) changes. Everything runs on the tensors' device in plain
PyTorch: connected components by min-label propagation with pointer jumping (O(log) rounds on
convex regions, bounded by the region's geodesic diameter in the worst case). On CPU tensors, where numba is
installed, the same labels come from the kernels of :mod:`mvsa.classical_fused` (``backend="auto"``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mvsa.numba_kernels import compiled_or_none

__all__ = ["neighbour_links", "connected_components", "propagate_labels", "relabel_small", "split_flat_segments"]


def _blur(image: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of [C, H, W] (replicate borders); sigma <= 0 returns the image."""
    if sigma <= 0:
        return image
    radius = max(1, int(round(2.5 * sigma)))
    x = torch.arange(-radius, radius + 1, dtype=image.dtype, device=image.device)
    kernel = torch.exp(-0.5 * (x / sigma) ** 2)
    kernel = kernel / kernel.sum()
    channels = image.shape[0]
    padded = F.pad(image[None], (radius, radius, 0, 0), mode="replicate")
    image = F.conv2d(padded, kernel.view(1, 1, 1, -1).expand(channels, 1, 1, -1), groups=channels)
    padded = F.pad(image, (0, 0, radius, radius), mode="replicate")
    return F.conv2d(padded, kernel.view(1, 1, -1, 1).expand(channels, 1, -1, 1), groups=channels)[0]


def neighbour_links(image: torch.Tensor, threshold: float, sigma: float = 0.0,
                    span_threshold: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Which 4-neighbours belong together: (right [H, W-1], down [H-1, W]) bool.

    ``image`` [C, H, W] float in [0, 1]; two neighbours are linked when every channel of the
    (optionally blurred) image differs by less than ``threshold`` and, with ``span_threshold`` > 0, the
    unblurred image differs by less than that across the pair's span (the pixel before the first and the one
    after the second): an antialiased or blurred step between two faces splits into small steps that a
    neighbour test links one by one, while the span still sees the whole step.
    """
    blurred = _blur(image, sigma)
    right = (blurred[:, :, 1:] - blurred[:, :, :-1]).abs().amax(0) < threshold  # [H, W-1]
    down = (blurred[:, 1:, :] - blurred[:, :-1, :]).abs().amax(0) < threshold  # [H-1, W]
    if span_threshold > 0 and min(image.shape[-2:]) >= 2:
        padded = F.pad(image[None], (1, 1, 1, 1), mode="replicate")[0]  # [C, H+2, W+2]
        inner = padded[:, 1:-1]
        right &= (inner[:, :, 3:] - inner[:, :, :-3]).abs().amax(0) < span_threshold
        inner = padded[:, :, 1:-1]
        down &= (inner[:, 3:] - inner[:, :-3]).abs().amax(0) < span_threshold
    return right, down


def _neighbour_min(labels: torch.Tensor, right: torch.Tensor, down: torch.Tensor, big: int) -> torch.Tensor:
    """Per pixel the smallest label among itself and its linked 4-neighbours ([H, W] long)."""
    out = labels.clone()
    fill = torch.full_like(labels[:, :1], big)
    from_right = torch.where(right, labels[:, 1:], big)  # value each pixel sees on its right
    from_left = torch.where(right, labels[:, :-1], big)
    out = torch.minimum(out, torch.cat((from_right, fill), 1))
    out = torch.minimum(out, torch.cat((fill, from_left), 1))
    fill = torch.full_like(labels[:1], big)
    from_down = torch.where(down, labels[1:], big)
    from_up = torch.where(down, labels[:-1], big)
    out = torch.minimum(out, torch.cat((from_down, fill), 0))
    return torch.minimum(out, torch.cat((fill, from_up), 0))


@compiled_or_none
def _fused_kernels():
    """(components, grow_labels) of mvsa.classical_fused when numba imports and compiles here, else None (the
    PyTorch rounds)."""
    import numpy as np

    from mvsa.classical_fused import components, grow_labels

    links = np.ones((2, 1), np.bool_)
    components(links, links.T.copy(), np.empty((2, 2), np.int64))
    grow_labels(np.array([[0, -1]], np.int64), np.zeros((1, 2), np.int64), 4)
    return components, grow_labels


def _use_fused(backend: str, *tensors: torch.Tensor):
    if backend not in ("auto", "numba", "torch"):
        raise ValueError(f"backend must be 'auto', 'numba' or 'torch', not {backend!r}")
    if backend == "torch" or any(t.device.type != "cpu" for t in tensors):
        return None
    kernels = _fused_kernels()
    if backend == "numba" and kernels is None:
        raise RuntimeError("backend='numba' but numba is not installed or its kernels do not compile here")
    return kernels


def connected_components(right: torch.Tensor, down: torch.Tensor, max_rounds: int = 4096,
                         backend: str = "auto") -> torch.Tensor:
    """Component id of every pixel ([H, W] long, ids 0..K-1 in order of first pixel) from the links.

    ``backend``: "auto" (numba's union-find on CPU tensors where it is installed, else PyTorch), "numba" or
    "torch"; the labels are the same."""
    height, width = down.shape[0] + 1, right.shape[1] + 1
    kernels = _use_fused(backend, right, down)
    if kernels is not None:
        out = torch.empty(height, width, dtype=torch.long)
        kernels[0](right.contiguous().numpy(), down.contiguous().numpy(), out.numpy())
        return out
    big = height * width
    labels = torch.arange(big, device=right.device).view(height, width)
    for _ in range(max_rounds):
        hooked = _neighbour_min(labels, right, down, big)
        # pointer jumping: a label is a pixel index of the same component; follow it twice
        flat = hooked.flatten()
        flat = flat[flat]
        flat = flat[flat]
        hooked = flat.view(height, width)
        if torch.equal(hooked, labels):
            break
        labels = hooked
    _, compact = torch.unique(labels.flatten(), return_inverse=True)
    return compact.view(height, width)


def relabel_small(labels: torch.Tensor, min_pixels: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Components with fewer than ``min_pixels`` pixels become -1; others renumbered 0..S-1.

    Returns (labels [H, W] long, pixel count of each kept segment [S]).
    """
    counts = torch.bincount(labels.flatten())
    keep = counts >= min_pixels
    new_id = torch.cumsum(keep.long(), 0) - 1
    new_id = torch.where(keep, new_id, torch.full_like(new_id, -1))
    return new_id[labels], counts[keep]


def propagate_labels(labels: torch.Tensor, region: torch.Tensor, max_rounds: int = 4096,
                     backend: str = "auto") -> torch.Tensor:
    """Fill the -1 pixels of ``labels`` from labelled 4-neighbours of the same ``region`` id.

    Geodesic nearest-seed growth (each round extends every labelled area by one pixel, a tie taking
    the larger label), so a label never crosses from one region into another: pixels of a face are
    filled only from seeds on that face. Pixels whose region holds no seed stay -1. ``backend`` as
    :func:`connected_components` (numba: a breadth-first front, the same labels).
    """
    kernels = _use_fused(backend, labels, region)
    if kernels is not None:
        out = labels.to(torch.long).clone().contiguous()
        kernels[1](out.numpy(), region.to(torch.long).contiguous().numpy(), max_rounds)
        return out.to(labels.dtype)
    labels = labels.clone()
    for _ in range(max_rounds):
        empty = labels < 0
        if not bool(empty.any()):
            break
        grown = labels.clone()
        for dim, step in ((0, 1), (0, -1), (1, 1), (1, -1)):
            shifted = torch.roll(labels, step, dims=dim)
            same = torch.roll(region, step, dims=dim) == region
            # torch.roll wraps around: the wrapped row/column is not a neighbour
            edge = torch.zeros_like(same)
            index = 0 if step > 0 else -1
            edge.select(dim, index).fill_(True)
            take = empty & same & ~edge & (shifted > grown)
            grown = torch.where(take, shifted, grown)
        if torch.equal(grown, labels):
            break
        labels = grown
    return labels


def split_flat_segments(segments: torch.Tensor, right: torch.Tensor, down: torch.Tensor, min_pixels: int,
                        min_cover: float) -> torch.Tensor:
    """Cut each segment along finer links where the cut leaves large pieces, else keep it whole.

    ``segments`` [H, W] long (-1 = none), ``right`` [H, W-1] / ``down`` [H-1, W] the finer links (a lower
    threshold, no blur). The finer components inside a segment are its pieces; a segment is split when
    its pieces of at least ``min_pixels`` cover ``min_cover`` of it and there are two or more: the uniform
    facets of a faceted wall or backdrop are large pieces, whereas faint texture or noise cut at the same
    threshold crumbles into crumbs and keeps the segment whole. The crumbs of a split segment join the
    geodesically nearest large piece of that segment. Returns segment ids 0..S'-1 (-1 as given).
    """
    same_right = segments[:, 1:] == segments[:, :-1]
    same_down = segments[1:] == segments[:-1]
    pieces = connected_components(right & same_right, down & same_down)  # [H, W] within segments
    large = torch.bincount(pieces.flatten())[pieces] >= min_pixels  # [H, W]
    valid = segments >= 0
    num_segments = int(segments.max()) + 1 if bool(valid.any()) else 0
    if num_segments == 0:
        return segments
    seg = segments[valid]
    total = torch.bincount(seg, minlength=num_segments)
    covered = torch.bincount(seg, weights=large[valid].double(), minlength=num_segments)
    # pieces per segment: each large piece's first pixel is counted once
    heads = torch.unique(pieces[valid & large])
    piece_segment = torch.zeros(int(pieces.max()) + 1, dtype=torch.long, device=segments.device)
    piece_segment[pieces[valid]] = seg
    count = torch.bincount(piece_segment[heads], minlength=num_segments)
    split = (covered >= min_cover * total) & (count >= 2)  # [S]
    if not bool(split.any()):
        return segments
    in_split = valid & split[segments.clamp_min(0)]
    key = torch.where(in_split, pieces + num_segments, segments)  # disjoint from the unsplit segment ids
    key = torch.where(in_split & ~large, torch.full_like(key, -1), key)
    # regions: a split segment's own id; -1 for the unsplit ones and -2 for pixels of no segment (never filled)
    region = torch.where(in_split, segments, torch.where(valid, -1, -2))
    key = propagate_labels(key, region)
    # a guard only: a segment is connected and a split one holds large pieces, so every crumb was reached
    key = torch.where(in_split & (key < 0), segments, key)
    kept = key >= 0
    _, compact = torch.unique(key[kept], return_inverse=True)
    out = torch.full_like(segments, -1)
    out[kept] = compact
    return out
