"""The dense heads, all reading F_out (the LLM's hidden states at the vision positions, un-patchified).

Every head has the same contract: ``forward`` (features → raw outputs), ``loss`` (raw outputs + targets
→ scalar terms) and ``decode`` (raw outputs → what the API returns).
"""

from __future__ import annotations

import math

import torch
from diffusers import DDIMScheduler
from diffusers.models.embeddings import TimestepEmbedding, Timesteps
from torch import nn

from drivepi.clients.wire import FREE_LABEL, NUM_WAYPOINTS, RANGE_MIN, VOXEL_SIZE, WAYPOINT_DT

from . import losses
from .config import DrivePIConfig
from .preprocess import EGO_FEATURES, NO_COMMAND

# The ego car (nuScenes' Renault Zoe, x from the rear axle) up to its roof LiDAR. Occupancy describes the
# surroundings: as in Occ3D, these voxels are never occupied, and a ray from the LiDAR starts inside them.
EGO_CLEARANCE_MIN = (-0.742, -0.925, 0.2)  # m, above the road surface voxel
EGO_CLEARANCE_MAX = (3.342, 0.925, 2.2)  # m, the LiDAR sits at 1.84 m


def ego_clearance(grid: tuple[int, int, int]) -> tuple[slice, slice, slice]:
    """Index slices of the voxels whose centre lies in the space the ego car and its LiDAR take up."""
    return tuple(
        slice(max(0, math.ceil((low - origin) / VOXEL_SIZE - 0.5)), min(n, math.floor((high - origin) / VOXEL_SIZE - 0.5) + 1))
        for low, high, origin, n in zip(EGO_CLEARANCE_MIN, EGO_CLEARANCE_MAX, RANGE_MIN, grid)
    )


class OccupancyHead(nn.Module):
    """FlashOcc's BEVOCCHead2D (channel-to-height): 3×3 conv, Linear(C, 2C) → Softplus → Linear(2C, Z·classes)."""

    def __init__(self, config: DrivePIConfig) -> None:
        super().__init__()
        c, self.z, self.num_classes = config.bev_channels, config.occupancy_grid[2], config.num_classes
        self.upsample = nn.Upsample(scale_factor=config.upsample_factor, mode="bilinear", align_corners=False)
        self.final_conv = nn.Conv2d(c, c, 3, padding=1)
        self.predicter = nn.Sequential(nn.Linear(c, 2 * c), nn.Softplus(), nn.Linear(2 * c, self.z * self.num_classes))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        x = self.final_conv(self.upsample(features)).permute(0, 2, 3, 1)  # (B, X, Y, C)
        b, gx, gy, _ = x.shape
        return self.predicter(x).view(b, gx, gy, self.z, self.num_classes)  # (B, X, Y, Z, classes)

    def loss(self, logits: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
        """Focal + geo/sem scene-class affinity + Lovász terms, and their sum under "occ"."""
        return losses.occupancy_loss(logits, target.long(), lovasz_max_voxels=200_000)

    def decode(self, logits: torch.Tensor) -> torch.Tensor:
        labels = logits.argmax(dim=-1).to(torch.uint8)  # (B, X, Y, Z)
        labels[(slice(None), *ego_clearance(tuple(labels.shape[1:])))] = FREE_LABEL
        return labels


class FlowHead(nn.Module):
    """Per-voxel (vx, vy): an MLP on the same upsampled features, channel-to-height like the occupancy head."""

    def __init__(self, config: DrivePIConfig) -> None:
        super().__init__()
        c, self.z = config.bev_channels, config.occupancy_grid[2]
        self.upsample = nn.Upsample(scale_factor=config.upsample_factor, mode="bilinear", align_corners=False)
        self.final_conv = nn.Conv2d(c, c, 3, padding=1)
        self.mlp = nn.Sequential(nn.Linear(c, 2 * c), nn.SiLU(), nn.Linear(2 * c, self.z * 2))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        x = self.final_conv(self.upsample(features)).permute(0, 2, 3, 1)  # (B, X, Y, C)
        b, gx, gy, _ = x.shape
        return self.mlp(x).view(b, gx, gy, self.z, 2)  # (B, X, Y, Z, 2)

    def loss(self, flow: torch.Tensor, target: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """L1 weighted 1.0 on dynamic and 0.01 on static occupied voxels (free ignored)."""
        return losses.flow_loss(flow, target, labels.long())

    def decode(self, flow: torch.Tensor, labels: torch.Tensor, free_label: int) -> torch.Tensor:
        # Free space has no velocity; zeroing it keeps the payload honest and sparse-friendly.
        return flow.float() * (labels != free_label)[..., None]


class ActionDiffusionHead(nn.Module):
    """Truncated DDIM denoiser over 6×2 per-step displacements (as DiffusionDrive), conditioned on F_out.

    The anchor is the constant-velocity rollout of the ego status (zeros when none is given); the
    denoiser predicts the clean residual from the anchor, starting from a slightly noised anchor and
    running ``diffusion_inference_steps`` DDIM steps below ``diffusion_truncate_step``.
    """

    residual_scale = 4.0  # metres per step ↔ unit variance of the diffused residual

    def __init__(self, config: DrivePIConfig) -> None:
        super().__init__()
        c, hidden = config.bev_channels, config.action_hidden
        self.truncate_step = config.diffusion_truncate_step
        self.pool = nn.Sequential(nn.Conv2d(c, c, 3, stride=2, padding=1), nn.SiLU(), nn.Conv2d(c, c, 3, stride=2, padding=1))
        self.scene = nn.Sequential(nn.Linear(2 * c, hidden), nn.SiLU(), nn.Linear(hidden, hidden))
        self.ego = nn.Sequential(nn.Linear(EGO_FEATURES + 1, hidden), nn.SiLU(), nn.Linear(hidden, hidden))
        self.command = nn.Embedding(NO_COMMAND + 1, hidden)
        self.time_proj = Timesteps(hidden, flip_sin_to_cos=True, downscale_freq_shift=0)
        self.time_embed = TimestepEmbedding(hidden, hidden)
        self.denoiser = nn.Sequential(
            nn.Linear(NUM_WAYPOINTS * 2 + hidden, hidden), nn.SiLU(),
            nn.Linear(hidden, hidden), nn.SiLU(),
            nn.Linear(hidden, NUM_WAYPOINTS * 2),
        )
        # On the CPU whatever the default device: from_pretrained builds modules under "meta", and the
        # scheduler's tables are plain tensors, not buffers, so nothing would ever materialise them.
        with torch.device("cpu"):
            self.scheduler = DDIMScheduler(
                num_train_timesteps=config.diffusion_train_steps, prediction_type="sample", clip_sample=False
            )
        # Evenly spaced steps whose last `inference_steps` fall below the truncation point.
        self.scheduler.set_timesteps(config.diffusion_train_steps * config.diffusion_inference_steps // self.truncate_step)
        self.inference_timesteps = [int(t) for t in self.scheduler.timesteps if t < self.truncate_step]

    def condition(self, features: torch.Tensor, ego: torch.Tensor, ego_mask: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
        pooled = self.pool(features)
        scene = self.scene(torch.cat([pooled.mean(dim=(2, 3)), pooled.amax(dim=(2, 3))], dim=1))  # (B, hidden)
        ego_in = torch.cat([ego * ego_mask[:, None], ego_mask[:, None].to(ego.dtype)], dim=1)
        return scene + self.ego(ego_in) + self.command(command)

    @staticmethod
    def anchor(ego: torch.Tensor, ego_mask: torch.Tensor) -> torch.Tensor:
        """Constant-velocity per-step displacements [B, 6, 2] from the ego velocity."""
        step = ego[:, :2] * ego_mask[:, None] * WAYPOINT_DT
        return step[:, None, :].expand(-1, NUM_WAYPOINTS, -1)

    def denoise(self, noisy: torch.Tensor, timestep: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        t = self.time_embed(self.time_proj(timestep).to(condition.dtype))
        out = self.denoiser(torch.cat([noisy.flatten(1), condition + t], dim=1))
        return out.view(-1, NUM_WAYPOINTS, 2)  # (B, 6, 2) clean residual, scaled

    def forward(self, features: torch.Tensor, ego: torch.Tensor, ego_mask: torch.Tensor, command: torch.Tensor,
                num_samples: int = 1, generator: torch.Generator | None = None,
                noise: torch.Tensor | None = None) -> torch.Tensor:
        """Sampled per-step displacements [B, S, 6, 2]; ``noise`` [B, S, 6, 2] if given, else drawn from ``generator``."""
        condition = self.condition(features, ego, ego_mask, command).repeat_interleave(num_samples, dim=0)
        b = features.shape[0]
        if noise is None:
            noise = torch.randn(b, num_samples, NUM_WAYPOINTS, 2, generator=generator, device="cpu")
        noise = noise.reshape(b * num_samples, NUM_WAYPOINTS, 2).to(features)  # (B·S, 6, 2)
        start = torch.tensor([self.inference_timesteps[0]])
        sample = self.scheduler.add_noise(torch.zeros_like(noise), noise, start)
        for t in self.inference_timesteps:
            timestep = torch.full((b * num_samples,), t, device=features.device)
            predicted = self.denoise(sample, timestep, condition)
            sample = self.scheduler.step(predicted, t, sample).prev_sample
        residual = sample.view(b, num_samples, NUM_WAYPOINTS, 2) * self.residual_scale
        return self.anchor(ego, ego_mask)[:, None] + residual

    def loss(self, features: torch.Tensor, ego: torch.Tensor, ego_mask: torch.Tensor, command: torch.Tensor,
             target_steps: torch.Tensor) -> torch.Tensor:
        """L1 of the denoised trajectory at a random truncated noise level (target: per-step displacements)."""
        clean = (target_steps - self.anchor(ego, ego_mask)) / self.residual_scale
        timestep = torch.randint(0, self.truncate_step, (clean.shape[0],), device=clean.device)
        noisy = self.scheduler.add_noise(clean, torch.randn_like(clean), timestep)
        predicted = self.denoise(noisy, timestep, self.condition(features, ego, ego_mask, command))
        return losses.action_loss(predicted * self.residual_scale, clean * self.residual_scale)

    @staticmethod
    def decode(steps: torch.Tensor) -> torch.Tensor:
        """Per-step displacements → cumulative ego-frame waypoints (what the API returns)."""
        return steps.float().cumsum(dim=-2)
