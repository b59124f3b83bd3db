"""Memory- and speed-saving paths of the network (DPT heads in strips, fused cost-volume MLP) agree with the plain ops."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from mvsa import decoder


def _reference_head(head: torch.nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    x = head[0](x)
    size = (int(x.shape[-2] * head[1].scale_factor), int(x.shape[-1] * head[1].scale_factor))
    if size != tuple(x.shape[-2:]):
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
    return head[4](head[3](head[2](x)))


@pytest.mark.parametrize("scale", [2.0, 1.0, 0.5, 0.25])
@pytest.mark.parametrize("strip_elements", [1, 700, decoder.HEAD_STRIP_ELEMENTS])
@pytest.mark.parametrize("channels_last", [False, True])
def test_head_in_strips_matches_whole(scale, strip_elements, channels_last):
    torch.manual_seed(0)
    head = decoder._head(16, 8, scale).eval()
    x = torch.randn(2, 16, 13, 17)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        expected = _reference_head(head, x)
        got = decoder._run_head(head, x, strip_elements=strip_elements)
    assert got.shape == expected.shape
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("size", [(26, 34), (27, 35), (13, 17), (7, 9), (1, 40)])
@pytest.mark.parametrize("channels_last", [False, True])
def test_upsample_in_strips_matches_interpolate(size, channels_last):
    torch.manual_seed(1)
    x = torch.randn(2, 5, 13, 17)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    expected = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
    got = decoder.upsample_bilinear(x, size, strip_elements=40)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
    assert got.is_contiguous(memory_format=torch.channels_last if channels_last else torch.contiguous_format)


def test_fusion_block_conv_before_resize_matches_official_order():
    torch.manual_seed(2)
    block = decoder.FeatureFusionBlock(8).eval()
    x, skip = torch.randn(1, 8, 6, 7), torch.randn(1, 8, 6, 7)
    with torch.inference_mode():
        h = x + block.resConfUnit1(skip)
        h = block.resConfUnit2(h)
        expected = block.out_conv(F.interpolate(h, size=(12, 14), mode="bilinear", align_corners=True))
        got = block(x, skip, size=(12, 14))
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("grad", [False, True])
def test_cost_volume_mlp_rows_match_the_module(grad):
    """The hero MLP on row-major activations (fused oneDNN linear + LeakyReLU on CPU when no
    autograd is recorded, plain ops otherwise) equals the nn.Sequential it replaces."""
    from mvsa.cost_volume import MLP

    torch.manual_seed(3)
    mlp = MLP([46, 32, 32, 2])
    x = torch.randn(1000, 46)
    with torch.set_grad_enabled(grad):
        got = mlp.forward_rows(x)
        expected = mlp(x)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
    if grad:
        got.sum().backward()
        assert mlp.net[0].weight.grad is not None
