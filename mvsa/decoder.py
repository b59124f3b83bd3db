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
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(x)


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


def _run_head(head: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    x = head[0](x)
    scale = head[1].scale_factor
    # With align_corners=True the scale only sets the output size: floor(size * scale).
    size = (int(x.shape[-2] * scale), int(x.shape[-1] * scale))
    if size != tuple(x.shape[-2:]):
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
    return head[4](head[3](head[2](x)))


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
