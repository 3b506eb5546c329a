"""The spatial projector: BEV features → N vision tokens at the LLM's width, and back for the heads.

Each K×K patch of F_bev becomes one token: its mean-pooled feature queries the K² features of the patch
through multi-head cross-attention (as in HiRes-LLaVA / TokenPacker), then a Linear maps it to the LLM
width. The paper does not say how a token carries its place on the grid; we add a fixed 2D sin-cos
embedding of the patch's (row, column), so that text coordinates like <OCC>(83, 99, 5)</OCC> can find
their token by content rather than through 1D RoPE order alone.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .config import DrivePIConfig


def sincos_embedding(row: torch.Tensor, col: torch.Tensor, dim: int) -> torch.Tensor:
    """Fixed 2D sin-cos embedding [N, dim] of N (row, column) pairs: half the channels encode the row, half the column."""
    if dim % 4:
        raise ValueError(f"embedding width {dim} must be a multiple of 4")
    quarter = dim // 4
    frequencies = 1.0 / (10000 ** (torch.arange(quarter, dtype=torch.float64) / quarter))
    row_angles = row.double().flatten()[:, None] * frequencies  # (N, dim/4)
    col_angles = col.double().flatten()[:, None] * frequencies
    embedding = torch.cat([row_angles.sin(), row_angles.cos(), col_angles.sin(), col_angles.cos()], dim=1).float()
    return embedding * (4 / math.sqrt(dim))  # near a token embedding's size: neither content nor place drowns


def sincos_2d(rows: int, cols: int, dim: int) -> torch.Tensor:
    """:func:`sincos_embedding` of every cell of a rows × cols grid, row-major: [rows·cols, dim]."""
    row, col = torch.meshgrid(torch.arange(rows), torch.arange(cols), indexing="ij")
    return sincos_embedding(row, col, dim)


def patchify(bev: torch.Tensor, patch: int) -> torch.Tensor:
    """[B, C, X, Y] → [B, N, K², C] with tokens in row-major (patch row, patch column) order."""
    b, c, x, y = bev.shape
    grid = bev.view(b, c, x // patch, patch, y // patch, patch)  # (B, C, Px, K, Py, K)
    return grid.permute(0, 2, 4, 3, 5, 1).reshape(b, (x // patch) * (y // patch), patch * patch, c)


def unpatchify(tokens: torch.Tensor, patch: int, side: int) -> torch.Tensor:
    """[B, N, K²·C] → [B, C, X, Y]; the inverse of :func:`patchify`."""
    b, n, kkc = tokens.shape
    c, num_patches = kkc // (patch * patch), side // patch
    grid = tokens.view(b, num_patches, num_patches, patch, patch, c)  # (B, Px, Py, K, K, C)
    return grid.permute(0, 5, 1, 3, 2, 4).reshape(b, c, side, side)


class SpatialProjector(nn.Module):
    def __init__(self, config: DrivePIConfig) -> None:
        super().__init__()
        channels, width, k = config.bev_channels, config.text_config.hidden_size, config.patch_size
        self.patch = k
        self.attention = nn.MultiheadAttention(channels, config.projector_heads, batch_first=True)
        self.within_patch = nn.Parameter(torch.zeros(k * k, channels))  # where a feature sits inside its patch
        self.norm = nn.LayerNorm(channels)
        self.to_llm = nn.Linear(channels, width)
        self.side, self.width = config.bev_size // k, width

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        patches = patchify(bev, self.patch)  # (B, N, K², C)
        b, n, kk, c = patches.shape
        keys = self.norm(patches + self.within_patch).reshape(b * n, kk, c)
        query = self.norm(patches.mean(dim=2)).reshape(b * n, 1, c)
        pooled, _ = self.attention(query, keys, keys, need_weights=False)  # (B·N, 1, C)
        tokens = self.to_llm(pooled.view(b, n, c) + patches.mean(dim=2))  # (B, N, C_l)
        # Computed per call (400×C_l, negligible) rather than kept as a buffer that checkpoints would carry.
        position = sincos_2d(self.side, self.side, self.width)
        return tokens + position.to(tokens)


class BEVSkip(nn.Conv2d):
    """The 1×1 conv that adds F_bev to F_out; its own class so weight init can start it at zero."""

    def __init__(self, channels: int) -> None:
        super().__init__(channels, channels, 1)


class BEVDecoder(nn.Module):
    """Hidden states at the vision positions → F_out [B, C, X, Y] (Linear C_l → K²·C, un-patchify).

    With ``use_bev_skip``, F_bev joins through a 1×1 conv (U-Net style): the LLM's tokens say what the
    scene means, the encoder's map keeps where its edges are. The conv starts at zero, so a checkpoint
    trained without the skip loads with the skip on and predicts exactly what it did before.
    """

    def __init__(self, config: DrivePIConfig) -> None:
        super().__init__()
        self.patch, self.side = config.patch_size, config.bev_size
        self.expand = nn.Linear(config.text_config.hidden_size, config.patch_size ** 2 * config.bev_channels)
        self.skip = BEVSkip(config.bev_channels) if config.use_bev_skip else None

    def forward(self, vision_hidden: torch.Tensor, bev: torch.Tensor | None = None) -> torch.Tensor:
        features = unpatchify(self.expand(vision_hidden), self.patch, self.side)
        if self.skip is None:
            return features
        if bev is None:
            raise ValueError("this model's heads read F_bev too (use_bev_skip); pass the encoder's map")
        return features + self.skip(bev.to(features.dtype))


class VoxelFeatureProjection(nn.Linear):
    """F_out at a written voxel's BEV cell → the LLM width; its own class so weight init starts it at zero."""
