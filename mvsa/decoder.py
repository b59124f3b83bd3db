"""DPT head (Depth Anything style) with four depth and four sky outputs.

Input: four ViT token maps at 1/16 of the image. They are reassembled to 1/4, 1/8, 1/16 and 1/32
(transposed convs / identity / stride-2 conv), fused coarse to fine by RefineNet blocks into paths
at 1/16, 1/8, 1/4 and 1/2, and each head upsamples its path by 2, 1, 1/2, 1/4 (bilinear,
``align_corners=True``). Outputs are therefore at H x W, H/4, H/16 and floor(H/64) (not H/2^i).
Heads return raw logits; the model maps depth logits to metres and sky logits through a sigmoid.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence

import torch
import torch.nn.functional as F
from torch import nn


class ResidualConvUnit(nn.Module):
    """x + conv2(relu(conv1(relu(x)))) (no batch norm)."""

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.conv1(F.relu(x))
        out = self.conv2(F.relu(out))
        return out + x


class FeatureFusionBlock(nn.Module):
    """RefineNet fusion: (coarse [+ rcu1(skip)]) -> rcu2 -> resize -> 1x1 conv."""

    def __init__(self, features: int) -> None:
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, 1)
        self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None, size: tuple[int, int] | None = None) -> torch.Tensor:
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        if size is None:
            size = (x.shape[-2] * 2, x.shape[-1] * 2)
        # The official order is resize, then 1x1 conv. Bilinear weights sum to one, so the two
        # commute (bias included): the conv at the coarse size is up to 4x cheaper and never
        # holds the fine input and output at once. Results agree to float rounding.
        return upsample_bilinear(self.out_conv(x), size)


class Scratch(nn.Module):
    """Container named as in DPT (``scratch.layer*_rn``, ``scratch.refinenet*``)."""

    def __init__(self, in_channels: Sequence[int], features: int) -> None:
        super().__init__()
        for i, c in enumerate(in_channels, start=1):
            setattr(self, f"layer{i}_rn", nn.Conv2d(c, features, 3, padding=1, bias=False))
        for i in range(1, len(in_channels) + 1):
            setattr(self, f"refinenet{i}", FeatureFusionBlock(features))


def _head(features: int, head_features: int, scale: float) -> nn.Sequential:
    # Index layout (0 conv, 1 upsample, 2 conv, 3 relu, 4 conv, 5 identity) is the checkpoint's.
    return nn.Sequential(
        nn.Conv2d(features, features // 2, 3, padding=1),
        nn.Upsample(scale_factor=scale, mode="bilinear", align_corners=True),
        nn.Conv2d(features // 2, head_features, 3, padding=1),
        nn.ReLU(inplace=True),
        nn.Conv2d(head_features, 1, 1),
        nn.Identity(),
    )


HEAD_STRIP_ELEMENTS = 1 << 21
"""Upsampled elements (channels x rows x width) a head holds at once: its full-resolution
input would be 79 MB at 480x640, a strip is 8 MB."""


def _upsampled_rows(x: torch.Tensor, rows: torch.Tensor, out_height: int, out_width: int) -> torch.Tensor:
    """Rows ``rows`` of ``F.interpolate(x, (out_height, out_width), "bilinear", align_corners=True)``.

    x: [B, C, h, w] -> [B, C, len(rows), out_width]. Rows are linear blends of two input rows
    (align_corners: output row r samples input row r * (h - 1) / (out_height - 1)); the width
    is resized with the same interpolate call (an unchanged height maps rows to themselves).
    """
    h = x.shape[-2]
    scale = (h - 1) / (out_height - 1) if out_height > 1 else 0.0
    y = rows.to(torch.float32) * scale
    y0 = y.floor().long().clamp_(0, h - 1)
    y1 = (y0 + 1).clamp_(max=h - 1)
    wy = (y - y0).to(x.dtype).view(1, 1, -1, 1)
    top, bottom = x.index_select(2, y0), x.index_select(2, y1)  # [B, C, n, w]
    blended = torch.lerp(top, bottom, wy)
    return F.interpolate(blended, size=(len(rows), out_width), mode="bilinear", align_corners=True)


def upsample_bilinear(x: torch.Tensor, size: tuple[int, int], strip_elements: int = HEAD_STRIP_ELEMENTS) -> torch.Tensor:
    """``F.interpolate(x, size, mode="bilinear", align_corners=True)`` built in row strips.

    x: [B, C, h, w] -> [B, C, *size], in x's memory format. The whole-tensor call holds several
    full-size temporaries (100 MB for the 1/2-resolution path at 480x640); strips hold ~8 MB.
    """
    B, C = x.shape[:2]
    out_h, out_w = size
    if out_h <= x.shape[-2] or C * out_h * out_w <= strip_elements:
        return F.interpolate(x, size=size, mode="bilinear", align_corners=True)
    channels_last = x.dim() == 4 and x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous()
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    out = torch.empty((B, C, out_h, out_w), dtype=x.dtype, device=x.device, memory_format=fmt)
    step = max(1, strip_elements // (C * out_w))
    for r0 in range(0, out_h, step):
        r1 = min(out_h, r0 + step)
        out[:, :, r0:r1] = _upsampled_rows(x, torch.arange(r0, r1, device=x.device), out_h, out_w)
    return out


def _run_head(head: nn.Sequential, x: torch.Tensor, strip_elements: int = HEAD_STRIP_ELEMENTS) -> torch.Tensor:
    """conv3x3 -> bilinear resize -> conv3x3 -> ReLU -> conv1x1, in row strips when upsampling.

    An upsampling head never materialises its full-resolution input: each strip of output rows
    is built from the upsampled rows it needs (one halo row each side, zeros at the image
    border, as the conv's own padding) and convolved with ``padding=(0, 1)``.
    """
    x = head[0](x)  # [B, C, h, w]
    scale = head[1].scale_factor
    # With align_corners=True the scale only sets the output size: floor(size * scale).
    out_h, out_w = int(x.shape[-2] * scale), int(x.shape[-1] * scale)
    if out_h <= x.shape[-2]:  # same size or downsampling: small, run whole
        if (out_h, out_w) != tuple(x.shape[-2:]):
            x = F.interpolate(x, size=(out_h, out_w), mode="bilinear", align_corners=True)
        return head[4](head[3](head[2](x)))
    conv, last = head[2], head[4]
    B, C = x.shape[:2]
    step = max(1, strip_elements // (C * out_w))
    out = x.new_empty(B, last.out_channels, out_h, out_w)
    for r0 in range(0, out_h, step):
        r1 = min(out_h, r0 + step)
        lo, hi = max(0, r0 - 1), min(out_h, r1 + 1)
        strip = _upsampled_rows(x, torch.arange(lo, hi, device=x.device), out_h, out_w)  # [B, C, hi-lo, out_w]
        strip = F.pad(strip, (0, 0, lo - (r0 - 1), (r1 + 1) - hi))  # zero rows outside the image
        y = F.conv2d(strip, conv.weight, conv.bias, padding=(0, 1))  # [B, C', r1-r0, out_w]
        out[:, :, r0:r1] = last(F.relu_(y))
    return out


class DPTHead(nn.Module):
    """``depth_decoder``: DPT reassemble + fusion + 4 depth heads + 4 sky heads."""

    def __init__(
        self,
        in_channels: int = 768,
        features: int = 128,
        out_channels: Sequence[int] = (96, 192, 384, 768),
        head_features: int = 32,
        prediction_scale: float = 1.0,
    ) -> None:
        super().__init__()
        self.projects = nn.ModuleList([nn.Conv2d(in_channels, c, 1) for c in out_channels])
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(out_channels[0], out_channels[0], kernel_size=4, stride=4),
                nn.ConvTranspose2d(out_channels[1], out_channels[1], kernel_size=2, stride=2),
                nn.Identity(),
                nn.Conv2d(out_channels[3], out_channels[3], 3, stride=2, padding=1),
            ]
        )
        self.scratch = Scratch(out_channels, features)
        scales = [(16 * prediction_scale / 2**i) / 8 for i in range(4)]
        self.output_convs = nn.ModuleList([_head(features, head_features, s) for s in scales])
        self.sky_convs = nn.ModuleList([_head(features, head_features, s) for s in scales])

    def forward(
        self,
        feats: Sequence[tuple[torch.Tensor, torch.Tensor]],
        patch_h: int,
        patch_w: int,
        heads: Collection[str] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Raw logits ``log_depth_pred_s{i}_b1hw`` / ``sky_pred_s{i}_b1hw`` (i = 0..3).

        ``heads`` limits the outputs computed (None: all eight), e.g. a cascade's intermediate
        pass needs only ``log_depth_pred_s0_b1hw``.
        """
        layers = []
        for i, (tokens, _cls) in enumerate(feats):
            # [B, N, C] -> [B, C, h, w] as a channels-last view (no copy; faster convs on CPU)
            x = tokens.reshape(tokens.shape[0], patch_h, patch_w, tokens.shape[-1]).permute(0, 3, 1, 2)
            layers.append(self.resize_layers[i](self.projects[i](x)))
        s = self.scratch
        l1, l2, l3, l4 = s.layer1_rn(layers[0]), s.layer2_rn(layers[1]), s.layer3_rn(layers[2]), s.layer4_rn(layers[3])
        del layers
        path4 = s.refinenet4(l4, size=tuple(l3.shape[2:]))
        path3 = s.refinenet3(path4, l3, size=tuple(l2.shape[2:]))
        path2 = s.refinenet2(path3, l2, size=tuple(l1.shape[2:]))
        path1 = s.refinenet1(path2, l1)
        del l1, l2, l3, l4
        paths = [path1, path2, path3, path4]
        del path1, path2, path3, path4
        out: dict[str, torch.Tensor] = {}
        for i in range(4):  # finest first, each path freed once its heads have run
            path = paths[i]
            paths[i] = None
            for name, head_list in (("log_depth_pred", self.output_convs), ("sky_pred", self.sky_convs)):
                key = f"{name}_s{i}_b1hw"
                if heads is None or key in heads:
                    out[key] = _run_head(head_list[i], path).contiguous()
            del path
        # official key order: the four depth maps, then the four sky maps
        return {k: out[k] for k in sorted(out, key=lambda k: (not k.startswith("log_depth"), k))}
