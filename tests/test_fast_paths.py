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


def _gradients(function, x: torch.Tensor, weights: torch.Tensor, module: torch.nn.Module | None = None) -> dict:
    """Gradients of sum(function(x) * weights) w.r.t. x and module's parameters (those it uses)."""
    if module is not None:
        module.zero_grad(set_to_none=True)
    x = x.detach().clone().requires_grad_(True)
    (function(x) * weights).sum().backward()
    grads = {"input": x.grad}
    if module is not None:
        grads.update({name: p.grad.clone() for name, p in module.named_parameters() if p.grad is not None})
    return grads


def _assert_gradients_close(got: dict, expected: dict) -> None:
    """float32 gradients are sums of up to ~10^3 products, and the strips weight their rows from
    float32 source positions (as F.interpolate does for float32): measured <= 1e-6 of each tensor's
    largest gradient, so 1e-5 of it (plus 1e-5 relative); a wrong halo row, a dropped strip or a
    detach gives errors of the order of the gradient itself."""
    assert got.keys() == expected.keys()
    for name, reference in expected.items():
        assert reference.abs().max() > 0, name  # the weighted loss depends on it
        scale = float(reference.abs().max())
        torch.testing.assert_close(got[name], reference, rtol=1e-5, atol=1e-5 * scale, msg=lambda m: f"{name}: {m}")


@pytest.mark.parametrize("scale", [2.0, 1.0, 0.5, 0.25])
@pytest.mark.parametrize("strip_elements", [1, 700])
@pytest.mark.parametrize("channels_last", [False, True])
def test_head_in_strips_gradients_match_whole(scale, strip_elements, channels_last):
    """The strip head is also what training runs: input and parameter gradients equal the plain
    head's (every conv of it, the upsampling ones built strip by strip)."""
    torch.manual_seed(0)
    head = decoder._head(16, 8, scale)
    x = torch.randn(2, 16, 13, 17)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    weights = torch.randn(_reference_head(head, x).shape)
    got = _gradients(lambda x: decoder._run_head(head, x, strip_elements=strip_elements), x, weights, head)
    expected = _gradients(lambda x: _reference_head(head, x), x, weights, head)
    assert len(expected) == 1 + 6  # the input, three convs' weights and biases
    _assert_gradients_close(got, expected)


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


@pytest.mark.parametrize("size", [(26, 34), (27, 35), (13, 17), (1, 40)])
def test_upsample_in_strips_gradient_matches_interpolate(size):
    torch.manual_seed(1)
    x = torch.randn(2, 5, 13, 17)
    weights = torch.randn(2, 5, *size)
    got = _gradients(lambda x: decoder.upsample_bilinear(x, size, strip_elements=40), x, weights)
    expected = _gradients(lambda x: F.interpolate(x, size=size, mode="bilinear", align_corners=True), x, weights)
    _assert_gradients_close(got, expected)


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


def test_fusion_block_conv_before_resize_gradients_match_official_order():
    torch.manual_seed(2)
    block = decoder.FeatureFusionBlock(8)
    x, skip, weights = torch.randn(1, 8, 6, 7), torch.randn(1, 8, 6, 7), torch.randn(1, 8, 12, 14)

    def official(x):
        h = block.resConfUnit2(x + block.resConfUnit1(skip))
        return block.out_conv(F.interpolate(h, size=(12, 14), mode="bilinear", align_corners=True))

    got = _gradients(lambda x: block(x, skip, size=(12, 14)), x, weights, block)
    expected = _gradients(official, x, weights, block)
    assert len(expected) == 1 + 10  # the input, out_conv and the two units' two convs (weights, biases)
    _assert_gradients_close(got, expected)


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


@pytest.mark.parametrize("start_layer", [0, 1])
def test_cost_volume_mlp_rows_gradients_match_the_module(start_layer):
    """With autograd recorded, forward_rows (plain ops, the fused kernel has no backward) gives the
    nn.Sequential's gradients, for the input and every layer it runs; start_layer=1 is how the
    hero cost volume calls it (the first layer is folded into per-pixel / per-plane terms)."""
    from mvsa.cost_volume import MLP

    torch.manual_seed(4)
    mlp = MLP([46, 32, 32, 2])
    x = torch.randn(1000, mlp.widths[start_layer])
    weights = torch.randn(1000, 2)
    reference_layers = mlp.net[2 * start_layer:]
    got = _gradients(lambda x: mlp.forward_rows(x, start_layer=start_layer), x, weights, mlp)
    expected = _gradients(reference_layers, x, weights, mlp)
    assert got.keys() == expected.keys() and len(got) == 1 + 2 * (3 - start_layer)
    _assert_gradients_close(got, expected)
