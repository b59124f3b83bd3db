"""Image encoders of MVSAnywhere: the antialiased ResNet-18 matching encoder and DINOv2 ViT-B/14.

Module and attribute names follow the official state dict (``matching_model.net.*``,
``encoder.model.*``, ``cost_volume_net.model.*``) so that released checkpoints load with
``strict=True``. Everything is plain PyTorch: no timm, xformers, antialiased_cnns or torch.hub.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

# ---------------------------------------------------------------------------------------------
# Matching encoder: antialiased ResNet-18 stem + layer1 + two projection convs -> 16 ch at 1/4.
# ---------------------------------------------------------------------------------------------


class BlurPool(nn.Module):
    """Anti-aliased downsampling (Zhang 2019): a binomial low-pass filter, then stride.

    The filter is ``outer(a, a) / sum`` with ``a = [1, 3, 3, 1]`` (size 4), applied per channel
    after reflection padding ``(1, 2, 1, 2)`` (left, right, top, bottom).
    """

    def __init__(self, channels: int, filt_size: int = 4, stride: int = 2) -> None:
        super().__init__()
        if filt_size != 4:
            raise ValueError(f"BlurPool: only filt_size=4 is used by MVSAnywhere, got {filt_size}")
        self.channels = channels
        self.stride = stride
        self.pad_sizes = (1, 2, 1, 2)
        self.register_buffer("filt", self.make_filter(channels))

    @staticmethod
    def make_filter(channels: int, device: torch.device | str | None = None) -> torch.Tensor:
        a = torch.tensor([1.0, 3.0, 3.0, 1.0], device=device)
        filt = a[:, None] * a[None, :]
        filt = filt / filt.sum()
        return filt[None, None].repeat(channels, 1, 1, 1)  # [C, 1, 4, 4]

    def reset_buffers(self) -> None:
        self.filt = self.make_filter(self.channels, device=self.filt.device).to(self.filt.dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.pad(x, self.pad_sizes, mode="reflect")
        return F.conv2d(x, self.filt.to(x.dtype), stride=self.stride, groups=x.shape[1])


class ResNetBasicBlock(nn.Module):
    """torchvision-style ResNet basic block (stride 1, no downsample: ResNet-18 ``layer1``)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + x)


class MatchingEncoder(nn.Module):
    """Feature extractor for the cost volume: [B, 3, H, W] -> [B, C, H/4, W/4] (C = 16).

    ``net`` indices match the official ``ResnetMatchingEncoder``: 0 conv1, 1 bn1, 2 relu,
    3 (MaxPool(2, stride 1), BlurPool stride 2), 4 layer1, 5 conv1x1 128, 6 InstanceNorm,
    7 LeakyReLU(0.2), 8 conv3x3 C (replicate padding), 9 InstanceNorm.
    """

    def __init__(self, num_ch_out: int = 16) -> None:
        super().__init__()
        self.num_ch_out = num_ch_out
        self.net = nn.Sequential(
            nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False),
            nn.BatchNorm2d(64),
            nn.ReLU(inplace=True),
            nn.Sequential(nn.MaxPool2d(kernel_size=2, stride=1), BlurPool(64, filt_size=4, stride=2)),
            nn.Sequential(ResNetBasicBlock(64), ResNetBasicBlock(64)),
            nn.Conv2d(64, 128, 1),
            nn.InstanceNorm2d(128),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(128, num_ch_out, 3, padding=1, padding_mode="replicate"),
            nn.InstanceNorm2d(num_ch_out),
        )

    def forward(self, image_b3hw: torch.Tensor) -> torch.Tensor:
        # channels-last activations run the convolutions ~20 % faster on CPU (oneDNN)
        x = image_b3hw.contiguous(memory_format=torch.channels_last) if image_b3hw.device.type == "cpu" else image_b3hw
        return self.net(x).contiguous()


# ---------------------------------------------------------------------------------------------
# DINOv2 ViT (plain modules with DINOv2's names).
# ---------------------------------------------------------------------------------------------


class PatchEmbed(nn.Module):
    """Non-overlapping ``patch_size`` patches -> tokens: [B, 3, H, W] -> [B, (H/p)(W/p), D]."""

    def __init__(self, patch_size: int = 14, in_chans: int = 3, embed_dim: int = 768) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    """Multi-head self-attention through ``F.scaled_dot_product_attention``."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, C // self.num_heads).permute(2, 0, 3, 1, 4)
        x = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])  # [B, heads, N, C/heads]
        return self.proj(x.transpose(1, 2).reshape(B, N, C))


class LayerScale(nn.Module):
    def __init__(self, dim: int, init_value: float = 1.0) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init_value))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale (DINOv2 ``Block`` at inference)."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class VisionTransformer(nn.Module):
    """DINOv2 ViT (``dinov2_vitb14``: 518 px training size, i.e. a 37x37 position grid).

    The positional embedding is resized to the token grid as DINOv2 does it: bicubic,
    no antialiasing, with ``scale_factor = ((h0 + 0.1) / 37, (w0 + 0.1) / 37)``.
    """

    def __init__(
        self,
        embed_dim: int = 768,
        depth: int = 12,
        num_heads: int = 12,
        mlp_ratio: float = 4.0,
        patch_size: int = 14,
        pos_grid: int = 37,
        interpolate_offset: float = 0.1,
    ) -> None:
        super().__init__()
        self.embed_dim = embed_dim
        self.patch_size = patch_size
        self.pos_grid = pos_grid
        self.interpolate_offset = interpolate_offset
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, pos_grid * pos_grid + 1, embed_dim))
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim))  # unused at inference; kept for the state dict
        self.patch_embed = PatchEmbed(patch_size, 3, embed_dim)
        self.blocks = nn.ModuleList([Block(embed_dim, num_heads, mlp_ratio) for _ in range(depth)])
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)

    def interpolate_pos_encoding(self, num_tokens: int, image_h: float, image_w: float) -> torch.Tensor:
        """Position embedding [1, 1 + h0*w0, D] for an image of ``image_h x image_w`` pixels.

        ``image_h``/``image_w`` may be floats (the cost-volume ViT passes ``H_m*4*14/16``);
        ``h0 = image_h // patch`` as in DINOv2.
        """
        n_pos = self.pos_embed.shape[1] - 1
        if num_tokens - 1 == n_pos and image_h == image_w:
            return self.pos_embed
        pos_embed = self.pos_embed.float()
        class_pos = pos_embed[:, :1]
        grid = pos_embed[:, 1:]
        dim = grid.shape[-1]
        h0 = image_h // self.patch_size
        w0 = image_w // self.patch_size
        m = self.pos_grid
        scale = (float(h0 + self.interpolate_offset) / m, float(w0 + self.interpolate_offset) / m)
        grid = grid.reshape(1, m, m, dim).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, scale_factor=scale, mode="bicubic", antialias=False)
        if grid.shape[-2] != int(h0) or grid.shape[-1] != int(w0):
            raise RuntimeError(f"position grid {tuple(grid.shape[-2:])} != token grid {(int(h0), int(w0))}")
        grid = grid.permute(0, 2, 3, 1).reshape(1, -1, dim)
        return torch.cat([class_pos, grid], dim=1).to(self.pos_embed.dtype)

    def prepare_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """[B, 3, H, W] -> [B, 1 + N, D]: patch tokens, cls token and position embedding."""
        _, _, h, w = x.shape
        tokens = self.patch_embed(x)
        tokens = torch.cat([self.cls_token.expand(tokens.shape[0], -1, -1), tokens], dim=1)
        return tokens + self.interpolate_pos_encoding(tokens.shape[1], h, w).to(tokens.dtype)

    def get_intermediate_layers(
        self, x: torch.Tensor, layers: Sequence[int], norm: bool = True
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(patch tokens [B, N, D], cls [B, D]) after each block in ``layers`` (final norm applied)."""
        x = self.prepare_tokens(x)
        wanted = set(layers)
        outputs = []
        for i, block in enumerate(self.blocks):
            x = block(x)
            if i in wanted:
                outputs.append(self.norm(x) if norm else x)
            if i >= max(wanted):
                break
        if len(outputs) != len(wanted):
            raise ValueError(f"layers {list(layers)} out of range for a {len(self.blocks)}-block ViT")
        return [(out[:, 1:], out[:, 0]) for out in outputs]


class MonoEncoder(nn.Module):
    """The monocular prior: DINOv2 on the reference image resized by 14/16.

    Returns one ``(tokens [B, (H/16)(W/16), D], cls [B, D])`` pair per block in ``layers``.
    """

    def __init__(self, layers: Sequence[int] = (0, 2, 4, 5, 8, 11), **vit_kwargs) -> None:
        super().__init__()
        self.layers = tuple(layers)
        self.model = VisionTransformer(**vit_kwargs)

    def forward(self, image_b3hw: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        x = F.interpolate(image_b3hw, scale_factor=14 / 16, mode="bilinear", align_corners=False)
        return self.model.get_intermediate_layers(x, self.layers, norm=True)


def vit_token_grid(height: int, width: int, patch_size: int = 14) -> tuple[int, int]:
    """Token grid of the mono ViT for a model input of ``height x width`` pixels."""
    return math.floor(height * 14 / 16) // patch_size, math.floor(width * 14 / 16) // patch_size
