"""mvsa.classical: the flat-segment cut (``flat_edge_threshold``), which splits a segment of uniform facets.

A uniformly painted faceted wall or backdrop (as CAD renders, or the objects scene's studio backdrop) shades each
facet a few 8-bit levels apart: below ``edge_threshold``, so the facets merge into one segment that no plane fits.
"""

from __future__ import annotations

import pytest
import torch
from test_classical import _edge_sweep, _inputs, _tau, _views

from mvsa.classical import ClassicalConfig, complete_depth, near_edge, segment_layers
from mvsa.classical_segments import (connected_components, neighbour_links, propagate_labels, relabel_small,
                                     split_flat_segments)
from mvsa_splat.captures.synthetic.scenes import SceneBuilder


def _facets(levels, width=12, height=10):
    """[3, height, len(levels) * width]: vertical uniform facets at the given 8-bit levels."""
    row = torch.tensor(levels, dtype=torch.float32).repeat_interleave(width) / 255.0
    return row.view(1, 1, -1).expand(3, height, -1).contiguous()


def _cut(image, threshold=0.003, min_pixels=40, cover=0.9):
    coarse, _ = relabel_small(connected_components(*neighbour_links(image, 0.012, 1.0, 0.04)), min_pixels)
    return coarse, split_flat_segments(coarse, *neighbour_links(image, threshold, 0.0, 2 * threshold), min_pixels, cover)


def test_uniform_facets_a_level_apart_are_cut_and_texture_is_not():
    image = _facets([100, 101, 103, 104, 106])  # steps of 1-2 levels: one segment before the cut
    coarse, cut = _cut(image)
    assert int(coarse.max()) == 0
    assert int(cut.max()) == 4
    for k in range(5):  # each facet is exactly one segment
        facet = cut[:, 12 * k: 12 * (k + 1)]
        assert int(facet.min()) == int(facet.max()) == k

    # faint texture at the same contrast crumbles at that threshold: the segment stays whole
    g = torch.Generator().manual_seed(0)
    textured = (image + torch.randint(-2, 3, image.shape[1:], generator=g).float() / 255.0).clamp(0, 1)
    coarse, cut = _cut(textured)
    assert int(coarse.max()) == 0 and torch.equal(cut, coarse)

    # crumbs inside a cut segment (a few pixels a level off) join their facet instead of losing their segment
    spotted = image.clone()
    spotted[:, 4, 5] += 1 / 255.0
    spotted[:, 2:4, 30] -= 1 / 255.0
    _, cut = _cut(spotted)
    assert int(cut.max()) == 4 and int(cut.min()) == 0
    assert int(cut[4, 5]) == int(cut[0, 0]) and int(cut[2, 30]) == int(cut[0, 30])


def test_pixels_of_no_segment_stay_unlabelled():
    image = _facets([100, 101, 103])
    coarse, _ = _cut(image)
    coarse[0, :3] = -1  # as a segment below the size limit
    cut = split_flat_segments(coarse, *neighbour_links(image, 0.003, 0.0, 0.006), 40, 0.9)
    assert bool((cut[0, :3] == -1).all()) and int((cut < 0).sum()) == 3 and int(cut.max()) == 2


def _backdrop():
    b = SceneBuilder()
    b.frustum([0, 0, 0], 3.0, 3.0, 3.0, b.material("plaster_blue", 1.0), segments=40, caps=False, inward=True)
    b.quad([-4, -4, 0], [4, -4, 0], [4, 4, 0], [-4, 4, 0], b.material("wood", 1.0))
    return b.build("backdrop")


def test_a_faceted_backdrop_gets_its_facets_planes():
    """A 40-facet cylinder seen from inside, texture none: with the cut each facet is a segment seeded on its own
    edges, and the faces between the (coarse) edges come out right; without it, they cannot."""
    K, views = _views(_backdrop(), [[0.0, -1.5, 1.4], [-0.4, -1.6, 1.5], [0.4, -1.4, 1.3], [0.8, -1.6, 1.5]],
                      [0.0, 3.0, 1.2])
    truth = torch.from_numpy(views[0][1]).double()
    image = torch.from_numpy(views[0][0]).permute(2, 0, 1).float() / 255.0
    valid = truth > 0
    off = ClassicalConfig(flat_edge_threshold=0.0)
    interior = valid & ~near_edge(image, off)  # between the steps edge_threshold sees
    assert interior.float().mean() > 0.5
    tau = {}
    for config in (ClassicalConfig(), off):
        layers = segment_layers(image, config)
        depth, score, _ = _edge_sweep(image, truth, config, layers=layers)  # seeds on the edges and the cuts
        out = complete_depth(_inputs(K, views, depth, score, oriented=True), config)
        tau[config.flat_edge_threshold] = _tau(out["depth"].double(), truth, interior)
        assert int(layers[1].max()) >= int(layers[0].max())
    assert tau[ClassicalConfig().flat_edge_threshold] > 0.9, tau
    assert tau[0.0] < 0.6, tau


@pytest.mark.parametrize("shape, link", [((1, 1), 0.5), ((1, 9), 0.5), ((9, 1), 0.5), ((30, 40), 0.55),
                                         ((30, 40), 0.9), ((120, 160), 0.97)])
def test_numba_segments_are_the_pytorch_rounds(shape, link):
    """The compiled connected components and label growth (mvsa.classical_fused) give exactly the labels of the
    PyTorch rounds, max_rounds and region ids < 0 included."""
    pytest.importorskip("numba")
    height, width = shape
    g = torch.Generator().manual_seed(height * 1000 + width)
    right = torch.rand(height, width - 1, generator=g) < link
    down = torch.rand(height - 1, width, generator=g) < link
    labels = connected_components(right, down, backend="torch")
    assert torch.equal(connected_components(right, down, backend="numba"), labels)
    seeds = torch.where(torch.rand(shape, generator=g) < 0.02, torch.randint(0, 40, shape, generator=g),
                        torch.full(shape, -1))
    region = torch.where(torch.rand(shape, generator=g) < 0.1, torch.full_like(labels, -1), labels)
    for rounds in (4096, 3):
        expected = propagate_labels(seeds, region, rounds, backend="torch")
        assert torch.equal(propagate_labels(seeds, region, rounds, backend="numba"), expected)
    with pytest.raises(ValueError, match="backend"):
        connected_components(right, down, backend="cuda")
