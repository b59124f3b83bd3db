"""The cost-volume branch: a convolutional patchifier and a second DINOv2 ViT-B fed by the mono ViT.

``CostVolumePatchEmbed`` turns the cost volume [B, D, H/4, W/4] into ViT tokens at 1/16 of the
image, mixing in the mono features of blocks 0 and 2 at 1/4 and 1/8 (projected, then upsampled by
transposed convs). ``CostVolumeViT`` runs those tokens through a ViT whose blocks 2, 5, 8, 11 are
preceded by ``x += ReLU(Linear([cls; tokens]))`` of mono blocks 4, 5, 8, 11, and returns the
tokens after blocks 2, 5, 8, 11 (no final norm) for the DPT head.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from mvsa.encoders import VisionTransformer


class ResidualBlock(nn.Module):
    """SimpleRecon basic block: two 3x3 convs with bias, LeakyReLU(0.2), no normalisation.

    The skip is a 1x1 conv when only the channels change and a 3x3 stride-2 conv when the block
    downsamples (``downsample.0``; ``downsample.1`` is the identity "norm").
    """

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, padding=1)
        self.relu = nn.LeakyReLU(0.2, inplace=True)
        self.downsample: nn.Module | None = None
        if in_ch != out_ch or stride != 1:
            skip = nn.Conv2d(in_ch, out_ch, 1) if stride == 1 else nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1)
            self.downsample = nn.Sequential(skip, nn.Identity())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.conv1(x))
        out = self.conv2(out)
        out = out + (x if self.downsample is None else self.downsample(x))
        return self.relu(out)


class CostVolumePatchEmbed(nn.Module):
    """Cost volume [B, D, h, w] (h = H/4) + mono layers 0, 1 -> tokens [B, (h/4)(w/4), E]."""

    def __init__(
        self,
        num_ch_cv: int = 64,
        embed_dim: int = 768,
        num_ch_outs: Sequence[int] = (128, 256),
        num_ch_proj: Sequence[int] = (96, 192),
    ) -> None:
        super().__init__()
        self.embed_dim = embed_dim
        outs = list(num_ch_outs) + [embed_dim]
        self.convs = nn.ModuleDict()
        for i in range(3):
            in_ch = num_ch_cv if i == 0 else outs[i - 1]
            self.convs[f"ds_conv_{i}"] = ResidualBlock(in_ch, outs[i], stride=1 if i == 0 else 2)
            if i < 2:
                self.convs[f"conv_{i}"] = nn.Sequential(
                    ResidualBlock(num_ch_proj[i] + outs[i], outs[i]), ResidualBlock(outs[i], outs[i])
                )
        self.projects = nn.ModuleList([nn.Conv2d(embed_dim, c, 1) for c in num_ch_proj])
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(num_ch_proj[0], num_ch_proj[0], kernel_size=4, stride=4),
                nn.ConvTranspose2d(num_ch_proj[1], num_ch_proj[1], kernel_size=2, stride=2),
            ]
        )

    def forward(self, cost_volume: torch.Tensor, mono_feats: Sequence[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        B, _, h, w = cost_volume.shape
        gh, gw = h * 4 // 16, w * 4 // 16  # mono token grid
        x = cost_volume
        for i in range(3):
            x = self.convs[f"ds_conv_{i}"](x)
            if i < 2:
                tokens = mono_feats[i][0]  # [B, gh*gw, E]
                img = tokens.reshape(B, gh, gw, self.embed_dim).permute(0, 3, 1, 2)
                img = self.resize_layers[i](self.projects[i](img))
                x = self.convs[f"conv_{i}"](torch.cat([x, img], dim=1))
        return x.flatten(2).transpose(1, 2)  # [B, gh*gw, E]


class CostVolumeViT(nn.Module):
    """``cost_volume_net``: patchifier + ViT-B with mono-feature fusion before selected blocks."""

    def __init__(
        self,
        num_ch_cv: int = 64,
        fused_blocks: Sequence[int] = (2, 5, 8, 11),
        output_blocks: Sequence[int] = (2, 5, 8, 11),
        num_ch_outs: Sequence[int] = (128, 256),
        num_ch_proj: Sequence[int] = (96, 192),
        **vit_kwargs,
    ) -> None:
        super().__init__()
        self.model = VisionTransformer(**vit_kwargs)
        dim = self.model.embed_dim
        self.fused_blocks = tuple(fused_blocks)
        self.output_blocks = tuple(output_blocks)
        self.cv_feat_fusers = nn.ModuleList(
            [nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True)) for _ in self.fused_blocks]
        )
        self.patch_embed = CostVolumePatchEmbed(num_ch_cv, dim, num_ch_outs, num_ch_proj)

    def forward(
        self, cost_volume: torch.Tensor, mono_feats: Sequence[tuple[torch.Tensor, torch.Tensor]]
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """``mono_feats``: the 6 mono (tokens, cls) pairs; 0-1 feed the patchifier, 2-5 the fusers."""
        n_embed = len(mono_feats) - len(self.fused_blocks)
        embed_layers, fuse_layers = mono_feats[:n_embed], mono_feats[n_embed:]
        _, _, h, w = cost_volume.shape
        x = self.patch_embed(cost_volume, embed_layers)
        x = torch.cat([self.model.cls_token.expand(x.shape[0], -1, -1).to(x.dtype), x], dim=1)
        # The official code hands DINOv2 the size of the 14/16-resized image as floats.
        pos = self.model.interpolate_pos_encoding(x.shape[1], h * 4 * 14 / 16, w * 4 * 14 / 16)
        x = x + pos.to(x.dtype)

        outputs = []
        for i, block in enumerate(self.model.blocks):
            if i in self.fused_blocks:
                j = self.fused_blocks.index(i)
                tokens, cls = fuse_layers[j]
                x = x + self.cv_feat_fusers[j](torch.cat([cls[:, None], tokens], dim=1))
            x = block(x)
            if i in self.output_blocks:
                outputs.append((x[:, 1:], x[:, 0]))
            if i >= max(self.output_blocks):
                break
        return outputs
