"""The dense heads, all reading F_out (the LLM's hidden states at the vision positions, un-patchified).

Every head has one contract (:class:`DenseHead`): ``forward(inputs)`` gives its raw output,
``loss(inputs, targets)`` its loss terms (a dict; the head's own total under its name), ``decode(raw,
inputs)`` what the API returns. The occupancy and flow heads also answer for a few voxels alone
(``at``), exactly as the full map would, so a question about one voxel does not pay for 640,000.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler
from diffusers.models.embeddings import TimestepEmbedding, Timesteps
from torch import nn

from drivepi.clients.wire import (
    CLASSES,
    FREE_LABEL,
    MOVABLE_CLASSES,
    NUM_WAYPOINTS,
    RANGE_MIN,
    VOXEL_SIZE,
    WAYPOINT_DT,
)

from . import losses
from .config import DrivePIConfig
from .encoder import LIDAR_ORIGIN, SEEN_CLEAR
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


def in_ego_clearance(voxels: torch.Tensor, grid: tuple[int, int, int]) -> torch.Tensor:
    """bool [N]: which grid indices [N, 3] lie in :func:`ego_clearance`."""
    inside = torch.ones(voxels.shape[0], dtype=torch.bool, device=voxels.device)
    for axis, span in enumerate(ego_clearance(grid)):
        inside &= (voxels[:, axis] >= span.start) & (voxels[:, axis] < span.stop)
    return inside


@dataclass
class HeadInputs:
    """What every dense head reads: F_out [B, C, X, Y] and the ego status and command of the B scenes.

    ``dense`` is the dense neck's map (:class:`DenseNeck`, when the model has one): what the occupancy head
    reads instead of F_out (``ColumnHead.reads_neck``). The flow head and the planner read F_out. ``motion``
    and ``returns`` are the flow and occupancy heads' LiDAR branch maps (:class:`LidarBranch`), when they have one.
    """

    features: torch.Tensor
    ego: torch.Tensor  # [B, 5]
    ego_mask: torch.Tensor  # [B] bool
    command: torch.Tensor  # [B] long
    dense: torch.Tensor | None = None  # [B, C, X, Y]
    motion: torch.Tensor | None = None  # [B, C_b, X·s, Y·s], at the occupancy grid's resolution
    returns: torch.Tensor | None = None  # [B, C_b, X·s, Y·s]
    agents: torch.Tensor | None = None  # [B, K, 11] the object head's decoded agents, once asked (DrivePI.agents)
    agent_counts: torch.Tensor | None = None  # [B, C] its calibrated counts per class, with them (heads.calibrated_counts)
    seen: torch.Tensor | None = None  # uint8 [B, Z, X, Y] how the LiDAR saw through each voxel (encoder.seen_through)
    motion_counts: torch.Tensor | None = None  # uint8 [B, T, X, Y] the motion image itself, which agent tracks read
    returns_counts: torch.Tensor | None = None  # uint8 [B, Z, X, Y] the newest sweep's returns per voxel (ObjectLidar)

    @property
    def voxel_features(self) -> torch.Tensor:
        """The dense neck's map, or F_out without a neck."""
        return self.features if self.dense is None else self.dense

    @classmethod
    def concat(cls, parts: Sequence[HeadInputs]) -> HeadInputs:
        """Several scenes' inputs as one batch (the parts themselves when there is one)."""
        if len(parts) == 1:
            return parts[0]
        return cls(*(None if any(getattr(p, f.name) is None for p in parts) else torch.cat([getattr(p, f.name) for p in parts])
                     for f in fields(cls)))


@dataclass
class DenseTargets:
    """Ground truth of the dense tasks for B scenes; a head whose target is None is not trained."""

    labels: torch.Tensor | None  # long [B, X, Y, Z], free = 16 (occupancy and flow)
    flow: torch.Tensor | None  # float [B, X, Y, Z, 2] m/s
    steps: torch.Tensor | None  # float [B, 6, 2] per-step displacements
    draws: int = 1  # noise draws per scene for the action head's diffusion loss (its condition is computed once)
    boxes: Sequence[torch.Tensor] | None = None  # per scene [M, 9] (x, y, z, l, w, h, yaw, vx, vy), the object head's
    box_labels: Sequence[torch.Tensor] | None = None  # per scene [M], movable class indices


class DenseHead(nn.Module):
    """The contract every dense head keeps (see the module docstring)."""

    def forward(self, inputs: HeadInputs) -> torch.Tensor:
        raise NotImplementedError

    def loss(self, inputs: HeadInputs, targets: DenseTargets) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def decode(self, raw: torch.Tensor, inputs: HeadInputs) -> torch.Tensor:
        raise NotImplementedError


class BranchBlock(nn.Conv2d):
    """A residual conv of a LiDAR branch; starts at zero, so a block added to a trained branch changes nothing."""


class BranchProjection(nn.Conv2d):
    """A LiDAR branch's 1×1 conv into its head's pixel features; starts at zero (the head starts as it was)."""


class LidarBranch(nn.Module):
    """A full-resolution LiDAR image [B, K, X, Y] (counts, read as log1p) → features added to a column head's pixels.

    A 3×3 stem and residual dilated 3×3 convolutions give a map [B, C_b, X, Y] (:meth:`map`, computed once per
    scene and kept in :class:`HeadInputs`); a zero-initialised 1×1 conv adds it to the head's pixel features,
    so a head given a branch predicts what it did until the branch is trained (tested).
    """

    def __init__(self, in_channels: int, channels: int, out_channels: int, dilations: tuple[int, ...]) -> None:
        super().__init__()
        self.stem = nn.Conv2d(in_channels, channels, 3, padding=1)
        self.blocks = nn.ModuleList(BranchBlock(channels, channels, 3, padding=d, dilation=d) for d in dilations)
        self.projection = BranchProjection(channels, out_channels, 1)

    def map(self, image: torch.Tensor) -> torch.Tensor:
        x = self.stem(torch.log1p(image.to(self.stem.weight.dtype)))
        for block in self.blocks:
            x = x + block(F.silu(x))
        return F.silu(x)

    def add(self, pixels: torch.Tensor, lidar_map: torch.Tensor) -> torch.Tensor:
        """Pixel features [B, C, X, Y] with the projected map added."""
        return pixels + self.projection(lidar_map)

    def add_at(self, pixels: torch.Tensor, lidar_map: torch.Tensor, scenes: torch.Tensor, at: torch.Tensor) -> torch.Tensor:
        """Pixel features [N, C] at ``at`` [N, 2] of scenes ``scenes`` [N] with the projected map added."""
        picked = lidar_map[scenes, :, at[:, 0], at[:, 1]]  # (N, C_b)
        return pixels + picked @ self.projection.weight.flatten(1).T + self.projection.bias


class ColumnHead(DenseHead):
    """Upsample ×s → 3×3 conv → per-pixel MLP to Z·channels: FlashOcc's channel-to-height layout.

    ``at`` evaluates it for a few pixels only: a 5×5 window of F_out around each pixel's cell, padded by
    replication (what the bilinear upsampling does at the map's edge), upsampled, and the conv's zero
    padding restored where the window leaves the map. The result equals the full map's to float error.
    """

    window = 2  # cells each side of the pixel's cell: covers the 3×3 conv's reach after bilinear ×2
    reads_neck = True  # the dense neck's map (HeadInputs.voxel_features), else F_out itself
    image = ""  # the LiDAR image (PrefixState field) its branch reads; its map is HeadInputs' field of that name

    def __init__(self, config: DrivePIConfig, channels: int) -> None:
        super().__init__()
        c, self.z, self.channels = config.bev_channels, config.occupancy_grid[2], channels
        self.scale = config.upsample_factor
        self.upsample = nn.Upsample(scale_factor=self.scale, mode="bilinear", align_corners=False)
        self.final_conv = nn.Conv2d(c, c, 3, padding=1)
        self.lidar: LidarBranch | None = None  # set by a head that reads a LiDAR image

    @property
    def columns(self) -> nn.Module:
        """The per-pixel MLP C → Z·channels (named as each head's checkpoints name it)."""
        raise NotImplementedError

    def source(self, inputs: HeadInputs) -> torch.Tensor:
        """The map this head reads: the dense neck's, or F_out for a head that does not read the neck."""
        return inputs.voxel_features if self.reads_neck else inputs.features

    def lidar_map(self, image: torch.Tensor | None) -> torch.Tensor | None:
        """The branch's map of a scene's LiDAR image (None without a branch or an image)."""
        return None if self.lidar is None or image is None else self.lidar.map(image)

    def read_lidar_map(self, inputs: HeadInputs) -> torch.Tensor | None:
        """The branch's map as ``inputs`` carry it (None without a branch or a map)."""
        return getattr(inputs, self.image, None) if self.lidar is not None else None

    def pixel_features(self, inputs: HeadInputs) -> torch.Tensor:
        """What the per-pixel MLP reads, [B, C, X·s, Y·s]."""
        x = self.final_conv(self.upsample(self.source(inputs)))
        lidar_map = self.read_lidar_map(inputs)
        return x if lidar_map is None else self.lidar.add(x, lidar_map)

    def forward(self, inputs: HeadInputs) -> torch.Tensor:
        x = self.pixel_features(inputs).permute(0, 2, 3, 1)  # (B, X, Y, C)
        b, gx, gy, _ = x.shape
        return self.columns(x).view(b, gx, gy, self.z, self.channels)  # (B, X, Y, Z, channels)

    def pixel_features_at(self, inputs: HeadInputs, scenes: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
        """:meth:`pixel_features` at ``pixels`` [N, 2] of scenes ``scenes`` [N] alone, [N, C]."""
        features = self.source(inputs)
        w, s = self.window, self.scale
        side = 2 * w + 1
        padded = F.pad(features, (w, w, w, w), mode="replicate")
        cells = pixels // s  # the pixel's cell; window rows cells-w … cells+w of the map = cells … cells+2w padded
        offsets = torch.arange(side, device=features.device)
        rows = (cells[:, 0, None] + offsets)[:, :, None]  # (N, side, 1)
        cols = (cells[:, 1, None] + offsets)[:, None, :]  # (N, 1, side)
        windows = padded[scenes[:, None, None], :, rows, cols].permute(0, 3, 1, 2)  # (N, C, side, side)
        up = self.upsample(windows)  # (N, C, side·s, side·s); pixel p of the window is map pixel (cells−w)·s + p
        start = (cells - w) * s
        grid = torch.tensor(features.shape[2:], device=features.device) * s
        span = torch.arange(side * s, device=features.device)
        inside_rows = ((start[:, 0, None] + span) >= 0) & ((start[:, 0, None] + span) < grid[0])
        inside_cols = ((start[:, 1, None] + span) >= 0) & ((start[:, 1, None] + span) < grid[1])
        up = up * (inside_rows[:, None, :, None] & inside_cols[:, None, None, :]).to(up.dtype)  # conv pads with 0
        centre = pixels - start  # (N, 2), the pixel inside its window
        n = torch.arange(len(pixels), device=features.device)
        patches = torch.stack([up[n, :, centre[:, 0] + di, centre[:, 1] + dj] for di in (-1, 0, 1) for dj in (-1, 0, 1)], -1)
        conv = self.final_conv
        return torch.einsum("ncq,ocq->no", patches, conv.weight.flatten(2)) + conv.bias  # (N, C) at the pixel

    def at(self, inputs: HeadInputs, scenes: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
        """Raw output [N, Z, channels] at ``pixels`` [N, 2] (grid i, j) of scenes ``scenes`` [N]."""
        x = self.pixel_features_at(inputs, scenes, pixels)
        lidar_map = self.read_lidar_map(inputs)
        if lidar_map is not None:
            x = self.lidar.add_at(x, lidar_map, scenes, pixels)
        return self.columns(x).view(-1, self.z, self.channels)


class OccupancyHead(ColumnHead):
    """FlashOcc's BEVOCCHead2D (channel-to-height): 3×3 conv, Linear(C, 2C) → Softplus → Linear(2C, Z·classes)."""

    image = "returns"
    returns_dilations = (1, 2)  # a return says where a surface is: a local view (2 m) is enough

    def __init__(self, config: DrivePIConfig) -> None:
        super().__init__(config, config.num_classes)
        c = config.bev_channels
        self.predicter = nn.Sequential(nn.Linear(c, 2 * c), nn.Softplus(), nn.Linear(2 * c, self.z * self.channels))
        if config.use_voxel_returns:
            self.lidar = LidarBranch(self.z, config.returns_channels, c, self.returns_dilations)

    @property
    def columns(self) -> nn.Module:
        return self.predicter

    def loss(self, inputs: HeadInputs, targets: DenseTargets) -> dict[str, torch.Tensor]:
        """Focal + geo/sem scene-class affinity + Lovász terms (as "occ/focal", …), and their sum under "occ"."""
        if targets.labels is None:
            return {}
        terms = losses.occupancy_loss(self(inputs), targets.labels.long(), lovasz_max_voxels=200_000)
        return {name if name == "occ" else f"occ/{name}": value for name, value in terms.items()}

    def decode(self, raw: torch.Tensor, inputs: HeadInputs | None = None) -> torch.Tensor:
        labels = raw.argmax(dim=-1).to(torch.uint8)  # (B, X, Y, Z)
        labels[(slice(None), *ego_clearance(tuple(labels.shape[1:])))] = FREE_LABEL
        return labels


class FlowHead(ColumnHead):
    """Per-voxel (vx, vy): an MLP on the same upsampled features, channel-to-height like the occupancy head.

    It reads F_out unless ``flow_reads_neck``: on the neck it fits the training scenes better but held-out
    mAVE is worse (docs/training.md, runs 12 and 16). With ``motion_time_bins`` its LiDAR branch reads the
    motion image (``encoder.motion_image``; dilations 1 … 16, a 26 m view, so a pixel sees where its object
    was sweep by sweep — for a 10 m trailer moving along its length that is only at its ends): F_out told it
    that cars move, not which ones (docs/training.md, runs 19 and 20).
    """

    image = "motion"
    motion_dilations = (1, 2, 4, 8, 16)

    def __init__(self, config: DrivePIConfig) -> None:
        super().__init__(config, 2)
        c = config.bev_channels
        self.static_weight = config.flow_static_weight
        self.reads_neck = config.flow_reads_neck
        self.mlp = nn.Sequential(nn.Linear(c, 2 * c), nn.SiLU(), nn.Linear(2 * c, self.z * self.channels))
        if config.motion_time_bins:
            self.lidar = LidarBranch(config.motion_time_bins, config.motion_channels, c, self.motion_dilations)

    @property
    def columns(self) -> nn.Module:
        return self.mlp

    def loss(self, inputs: HeadInputs, targets: DenseTargets) -> dict[str, torch.Tensor]:
        """L1 weighted 1.0 on moving voxels and on every agent's (a movable class, parked or not), and
        ``flow_static_weight`` on the static world's occupied voxels (free ignored), plus 1 − cos of the
        direction on moving ones: the L1 alone let the speed come out right with the heading wrong.

        Parked agents weigh as much as moving ones because mAVE scores both: at 0.01 the head learned that
        cars move and gave parked cars 3.6 m/s (docs/training.md, run 15)."""
        if targets.flow is None or targets.labels is None:
            return {}
        raw, labels = self(inputs), targets.labels.long()
        agents = (labels < len(MOVABLE_CLASSES)) | (targets.flow.float().norm(dim=-1) > losses.FLOW_DYNAMIC_THRESHOLD)
        magnitude = losses.flow_loss(raw, targets.flow, labels, dynamic_mask=agents, static_weight=self.static_weight)
        direction = losses.flow_direction_loss(raw, targets.flow, labels)
        return {"flow": magnitude + direction, "flow/l1": magnitude, "flow/direction": direction}

    def decode(self, raw: torch.Tensor, inputs: HeadInputs | None = None) -> torch.Tensor:
        return raw.float()  # all but agents' voxels are zeroed with the occupancy labels (drivepi.agents_only)


class NeckFuse(nn.Conv2d):
    """The neck's 1×1 conv over [F_out, F_bev]; starts as F_out's identity (so the heads start as they were)."""

    def __init__(self, in_channels: int, channels: int) -> None:
        super().__init__(in_channels, channels, 1)


class NeckOutput(nn.Conv2d):
    """A neck block's last conv; starts at zero, so the block starts as the identity."""


class NeckBlock(nn.Module):
    """Residual 3×3 conv → GroupNorm → SiLU → 3×3 conv, dilated to widen the view."""

    def __init__(self, channels: int, dilation: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation)
        self.norm = nn.GroupNorm(8, channels)
        self.out = NeckOutput(channels, channels, 3, padding=dilation, dilation=dilation)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.out(F.silu(self.norm(self.conv(x))))


class DenseNeck(nn.Module):
    """A BEV backbone between F_out and the occupancy head (the role FlashOcc's BEV encoder plays).

    The head alone sees a 3×3 window of F_out, where the tiny LLM's tokens are coarse; the neck reads F_out
    and the encoder's F_bev together through dilated residual blocks (dilations 1, 2, 4, 8: a ~60-cell view).
    It starts as the identity on F_out, so a model trained without it loads with it and predicts exactly
    what it did.
    """

    dilations = (1, 2, 4, 8)

    def __init__(self, config: DrivePIConfig) -> None:
        super().__init__()
        c = config.bev_channels
        self.fuse = NeckFuse(2 * c if config.use_bev_skip else c, c)
        self.blocks = nn.Sequential(*(NeckBlock(c, self.dilations[i % len(self.dilations)])
                                      for i in range(config.dense_neck_blocks)))

    def forward(self, features: torch.Tensor, bev: torch.Tensor | None) -> torch.Tensor:
        x = features if bev is None else torch.cat([features, bev.to(features.dtype)], dim=1)
        return self.blocks(self.fuse(x))


class SpatialCondition(nn.Linear):
    """Where things are, for the planner: a 5×5 grid of its pooled scene map → the condition (starts at zero)."""


class ActionDiffusionHead(DenseHead):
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
        # Mean and max over the map say what is there, not where: a turn's geometry (how far the junction
        # is) needs the layout, so with ``use_spatial_plan`` a coarse grid of the map joins the condition.
        self.layout = nn.Sequential(nn.AdaptiveAvgPool2d(5), nn.Flatten(), SpatialCondition(25 * c, hidden)) \
            if config.use_spatial_plan else None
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

    def condition(self, inputs: HeadInputs) -> torch.Tensor:
        pooled = self.pool(inputs.features)
        scene = self.scene(torch.cat([pooled.mean(dim=(2, 3)), pooled.amax(dim=(2, 3))], dim=1))  # (B, hidden)
        if self.layout is not None:
            scene = scene + self.layout(pooled)
        ego = inputs.ego.to(inputs.features.dtype)
        ego_in = torch.cat([ego * inputs.ego_mask[:, None], inputs.ego_mask[:, None].to(ego.dtype)], dim=1)
        return scene + self.ego(ego_in) + self.command(inputs.command)

    @staticmethod
    def anchor(ego: torch.Tensor, ego_mask: torch.Tensor) -> torch.Tensor:
        """Constant-velocity per-step displacements [B, 6, 2] from the ego velocity."""
        step = ego[:, :2] * ego_mask[:, None] * WAYPOINT_DT
        return step[:, None, :].expand(-1, NUM_WAYPOINTS, -1)

    def denoise(self, noisy: torch.Tensor, timestep: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        t = self.time_embed(self.time_proj(timestep).to(condition.dtype))
        out = self.denoiser(torch.cat([noisy.flatten(1), condition + t], dim=1))
        return out.view(-1, NUM_WAYPOINTS, 2)  # (B, 6, 2) clean residual, scaled

    def forward(self, inputs: HeadInputs, num_samples: int = 1, generator: torch.Generator | None = None,
                noise: torch.Tensor | None = None) -> torch.Tensor:
        """Sampled per-step displacements [B, S, 6, 2]; ``noise`` [B, S, 6, 2] if given, else drawn from ``generator``."""
        features = inputs.features
        condition = self.condition(inputs).repeat_interleave(num_samples, dim=0)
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
        return self.anchor(inputs.ego.to(features.dtype), inputs.ego_mask)[:, None] + residual

    def loss(self, inputs: HeadInputs, targets: DenseTargets) -> dict[str, torch.Tensor]:
        """L1 of the denoised trajectory at random truncated noise levels (target: per-step displacements)."""
        if targets.steps is None:
            return {}
        clean = (targets.steps - self.anchor(inputs.ego.to(targets.steps.dtype), inputs.ego_mask)) / self.residual_scale
        clean = clean.repeat_interleave(targets.draws, dim=0)
        timestep = torch.randint(0, self.truncate_step, (clean.shape[0],), device=clean.device)
        noisy = self.scheduler.add_noise(clean, torch.randn_like(clean), timestep)
        predicted = self.denoise(noisy, timestep, self.condition(inputs).repeat_interleave(targets.draws, dim=0))
        return {"action": losses.action_loss(predicted * self.residual_scale, clean * self.residual_scale)}

    def decode(self, raw: torch.Tensor, inputs: HeadInputs | None = None) -> torch.Tensor:
        """Per-step displacements → cumulative ego-frame waypoints (what the API returns)."""
        return raw.float().cumsum(dim=-2)


class ObjectLidar(nn.Module):
    """The object head's own LiDAR branch: the newest sweep's returns per voxel and the motion image, counts at the
    occupancy grid's resolution (read as log1p), → features [B, C, X/s, Y/s] added to the head's stem at its cells.

    A 3×3 stem at full resolution, a stride-s 3×3 conv down to the head's cells, and residual dilated 3×3 convs;
    the projection starts at zero, so a trained head given the branch predicts what it did until the branch learns.
    Why: the head otherwise sees the LiDAR only through the occupancy and flow heads' branch maps, learned for
    voxels and flow and averaged over its 0.8 m cells, and it named the wrong class at most of its centres on trucks,
    buses and two-wheelers (200 world scenes, centres scoring 0.3 or more on a seen truck: 244 of another class
    against 294 right), whose sizes, which the returns show, tell them apart.
    """

    dilations = (1, 2)

    def __init__(self, in_channels: int, channels: int, out_channels: int, stride: int) -> None:
        super().__init__()
        self.stem = nn.Conv2d(in_channels, channels, 3, padding=1)
        self.down = nn.Conv2d(channels, channels, 3, stride=stride, padding=1)
        self.blocks = nn.ModuleList(BranchBlock(channels, channels, 3, padding=d, dilation=d) for d in self.dilations)
        self.projection = BranchProjection(channels, out_channels, 1)

    def forward(self, returns: torch.Tensor, motion: torch.Tensor) -> torch.Tensor:
        counts = torch.cat([returns, motion], dim=1).to(self.stem.weight.dtype)
        x = F.silu(self.down(F.silu(self.stem(torch.log1p(counts)))))
        for block in self.blocks:
            x = x + block(F.silu(x))
        return self.projection(F.silu(x))


class CentreHeatmap(nn.Conv2d):
    """The object head's heatmap conv; its bias starts at a 10 % prior (CenterNet's), so the first steps are not
    spent unlearning a 50 % score on every empty cell."""


class ObjectHead(DenseHead):
    """Agents as boxes from their centres in the bird's-eye view (CenterPoint's centre heatmap): for each movable
    class a heatmap of agent centres, and at each centre its box (``losses.BOX_CODE``: the offset inside its cell,
    z, the three sizes, the yaw), at F_out's resolution (0.8 m on the tiny preset).

    It reads the dense neck's map and both LiDAR branch maps (pooled to that resolution): what the occupancy and
    flow heads read, so it needs no features of its own. Occupancy says *where* agents are voxel by voxel, but
    neighbours merge into one connected group, a group's class is a vote of its voxels, and an agent's far side,
    which no LiDAR ray reaches, is often left free; a centre and a box per agent, trained on the boxes, is what
    counting and naming agents needs (a caption's "Nearby" and "In the grid"), and what completes them
    (:func:`complete_agents`).

    ``forward`` gives [B, classes + BOX_CODE (+ 2), X, Y] (heatmap logits, the box code, and with
    ``config.object_velocity`` the velocity); ``decode`` the ``max_objects`` strongest centres [B, K, 9 or 11]
    (``AGENT_FIELDS``), a peak being a cell that is its class's maximum over its 3×3 neighbourhood.
    """

    dilations = (1, 2, 4)
    max_objects = 64
    velocity_weight = 0.2  # of the velocity's L1 (m/s) beside the box code's: CenterPoint's code weight for it

    def __init__(self, config: DrivePIConfig) -> None:
        super().__init__()
        c, self.classes = config.bev_channels, len(MOVABLE_CLASSES)
        self.scale = config.upsample_factor
        self.cell = VOXEL_SIZE * self.scale
        branches = config.returns_channels * config.use_voxel_returns + config.motion_channels * bool(config.motion_time_bins)
        # The maps it reads come at their own scales (the motion branch's at ~10× the neck's): each group of 16
        # channels is normalised first, and every conv after.
        self.input_norm = nn.GroupNorm((c + branches) // 16, c + branches)
        self.stem = nn.Conv2d(c + branches, c, 3, padding=1)
        self.stem_norm = nn.GroupNorm(8, c)
        self.blocks = nn.ModuleList(nn.Conv2d(c, c, 3, padding=d, dilation=d) for d in self.dilations)
        self.norms = nn.ModuleList(nn.GroupNorm(8, c) for _ in self.dilations)
        self.heatmap = CentreHeatmap(c, self.classes, 1)
        self.box = nn.Conv2d(c, losses.BOX_CODE, 1)
        self.lidar = (ObjectLidar(config.occupancy_grid[2] + config.motion_time_bins, config.object_lidar_channels, c,
                                  self.scale) if config.object_lidar_channels else None)
        # A conv of its own, not two more box-code channels, so a trained head without it loads unchanged; it
        # starts at zero (standing still) rather than at random speeds.
        self.velocity = nn.Conv2d(c, 2, 1) if config.object_velocity else None
        if self.velocity is not None:
            nn.init.zeros_(self.velocity.weight)
            nn.init.zeros_(self.velocity.bias)

    def maps(self, inputs: HeadInputs) -> torch.Tensor:
        """What it reads, [B, C + C_b…, X, Y]: the neck's map and the LiDAR branch maps pooled to its cells."""
        pooled = [F.avg_pool2d(m, self.scale) for m in (inputs.returns, inputs.motion) if m is not None]
        return torch.cat([inputs.voxel_features, *pooled], dim=1)

    def forward(self, inputs: HeadInputs) -> torch.Tensor:
        x = F.silu(self.stem_norm(self.stem(self.input_norm(self.maps(inputs)))))
        if self.lidar is not None:
            x = x + self.lidar(inputs.returns_counts, inputs.motion_counts)
        for block, norm in zip(self.blocks, self.norms):
            x = x + F.silu(norm(block(x)))
        return torch.cat([self.heatmap(x), self.box(x), *([] if self.velocity is None else [self.velocity(x)])], dim=1)

    def loss(self, inputs: HeadInputs, targets: DenseTargets) -> dict[str, torch.Tensor]:
        """The centre heatmap's focal loss and the L1 of the box code (and velocity) at the true centres
        ("objects/…"), summed as "objects"."""
        if targets.boxes is None:
            return {}
        raw = self(inputs)
        heat, code = raw[:, : self.classes], raw[:, self.classes :]
        wanted, picked, truth = [], [], []
        for scene, (boxes, labels) in enumerate(zip(targets.boxes, targets.box_labels)):
            heatmap, centres, box_code, velocity = losses.centre_targets(boxes, labels, tuple(heat.shape[1:]),
                                                                         RANGE_MIN[:2], self.cell)
            wanted.append(heatmap)
            picked.append(code[scene, :, centres[:, 1], centres[:, 2]].T)
            truth.append(box_code if self.velocity is None else torch.cat([box_code, velocity], dim=1))
        focal = losses.centre_focal_loss(heat, torch.stack(wanted))
        picked_code = torch.cat(picked)
        if len(picked_code):
            error = (picked_code - torch.cat(truth)).abs()
            box_l1, velocity_l1 = error[:, : losses.BOX_CODE].mean(), error[:, losses.BOX_CODE :].mean()
        else:  # no agent: graph-connected zeros
            box_l1 = velocity_l1 = code.sum() * 0.0
        terms = {"objects/heatmap": focal, "objects/box": box_l1}
        if self.velocity is not None:
            terms["objects/velocity"] = velocity_l1
        weights = {"objects/velocity": self.velocity_weight}
        return {"objects": sum(weights.get(name, 1.0) * term for name, term in terms.items()), **terms}

    def peaks(self, raw: torch.Tensor) -> torch.Tensor:
        """[B, C, X, Y]: the heatmap's scores at its peaks (its class's 3×3 maxima), zero elsewhere."""
        scores = torch.sigmoid(raw[:, : self.classes].float())
        return scores * (scores == F.max_pool2d(scores, 3, stride=1, padding=1))

    def decode(self, raw: torch.Tensor, inputs: HeadInputs | None = None, max_objects: int | None = None) -> torch.Tensor:
        peaks = self.peaks(raw)  # (B, C, X, Y)
        b, c, nx, ny = peaks.shape
        score, index = peaks.flatten(1).topk(min(max_objects or self.max_objects, c * nx * ny), dim=1)  # (B, K)
        label, cell = index // (nx * ny), index % (nx * ny)
        code = raw[:, self.classes :].float().flatten(2).gather(2, cell[:, None].expand(-1, raw.shape[1] - c, -1))
        x = RANGE_MIN[0] + (cell // ny + code[:, 0]) * self.cell
        y = RANGE_MIN[1] + (cell % ny + code[:, 1]) * self.cell
        sizes = code[:, 3:6].clamp(max=4.0).exp()  # (B, 3, K): ≤ 55 m, so a wild code cannot fill the grid
        yaw = torch.atan2(code[:, 6], code[:, 7])
        velocity = code[:, losses.BOX_CODE :].unbind(1)  # (vx, vy) with a velocity conv, else nothing
        return torch.stack([x, y, label.float(), score, code[:, 2], *sizes.unbind(1), yaw, *velocity], dim=-1)  # (B, K, 9 | 11)


def calibrated_counts(peaks: torch.Tensor, bins: Sequence[float], chances: Sequence[Sequence[float]]) -> torch.Tensor:
    """[B, C]: agents per class that the heatmap ``peaks`` [B, C, X, Y] (:meth:`ObjectHead.peaks`) add up to, each
    peak counting as its chance of being an agent: ``chances`` [C][len(bins) − 1] by the bin of ``bins`` (rising
    edges; a peak below the first counts nothing) its score falls in, as ``calibration.fit_count_chances``
    measures them. The raw scores are no such chances: a scene holds thousands of peaks scoring 0.01–0.15, so
    their sum counts nothing sensible, and the focal loss leaves the stronger ones off too."""
    edges = torch.as_tensor(bins, dtype=peaks.dtype, device=peaks.device)
    table = torch.as_tensor(chances, dtype=peaks.dtype, device=peaks.device)  # (C, bins − 1)
    index = torch.bucketize(peaks, edges, right=True) - 1  # edges[i] <= score < edges[i + 1]
    counted = index >= 0
    index = index.clamp(0, table.shape[1] - 1)  # a score of 1.0 is in the last bin
    classes = torch.arange(table.shape[0], device=peaks.device)[None, :, None, None].expand_as(index)
    return (table[classes, index] * counted).sum(dim=(2, 3))


# The agents' columns (DrivePI.agents): ObjectHead.decode gives the last two only with config.object_velocity.
AGENT_FIELDS = ("x", "y", "class", "score", "z", "length", "width", "height", "yaw", "vx", "vy")


def in_footprint(offset: torch.Tensor, agents: torch.Tensor) -> torch.Tensor:
    """Whether each bird's-eye ``offset`` [..., 2] (metres from a box's centre) lies within the length and width of
    its box ``agents`` [..., ≥9] (``AGENT_FIELDS``), turned by the box's yaw."""
    cos, sin = agents[..., 8].cos(), agents[..., 8].sin()
    along, across = offset[..., 0] * cos + offset[..., 1] * sin, -offset[..., 0] * sin + offset[..., 1] * cos
    return (along.abs() <= agents[..., 5] / 2) & (across.abs() <= agents[..., 6] / 2)


def agent_index_at(points: torch.Tensor, agents: torch.Tensor, threshold: float) -> torch.Tensor:
    """The index of the strongest agent box holding each of ``points`` [N, 3] (metres), among ``agents`` [N, K, ≥9]
    (each point's scene's, ``ObjectHead.decode``) scoring ``threshold`` or more; −1 where none holds it."""
    offset = points[:, None, :] - agents[..., [0, 1, 4]]  # (N, K, 3)
    inside = (in_footprint(offset[..., :2], agents) & (offset[..., 2].abs() <= agents[..., 7] / 2)
              & (agents[..., 3] >= threshold))
    score = torch.where(inside, agents[..., 3], torch.full_like(agents[..., 3], -1.0))
    best = score.argmax(dim=1)
    return torch.where(inside.any(dim=1), best, torch.full_like(best, -1))


def agents_at(points: torch.Tensor, agents: torch.Tensor, threshold: float) -> torch.Tensor:
    """The class of the strongest agent box holding each of ``points`` [N, 3] (:func:`agent_index_at`); −1 where none."""
    index = agent_index_at(points, agents, threshold)
    label = agents[torch.arange(len(points), device=points.device), index.clamp(min=0), 2].long()
    return torch.where(index >= 0, label, torch.full_like(label, -1))


def voxel_centres(voxels: torch.Tensor) -> torch.Tensor:
    """Metres [N, D] of the centres of voxel indices [N, 3] or bird's-eye cell indices [N, 2] (i, j)."""
    low = torch.tensor(RANGE_MIN[: voxels.shape[-1]], device=voxels.device)
    return low + VOXEL_SIZE * (voxels.float() + 0.5)


def complete_agents(labels: torch.Tensor, agents: torch.Tensor, threshold: float) -> torch.Tensor:
    """Occupancy labels [B, X, Y, Z] with the free voxels inside each agent box (``agents`` [B, K, ≥9] scoring
    ``threshold`` or more) given that agent's class, outside the ego's clearance: an agent's far side and inside,
    which no LiDAR ray reaches, are the occupancy head's likeliest misses. Equal to :func:`agents_at` voxel by
    voxel (tested), which the answers about one voxel use."""
    labels = labels.clone()
    grid = tuple(labels.shape[1:])
    for scene in range(labels.shape[0]):
        boxes = agents[scene, agents[scene, :, 3] >= threshold]
        columns = box_columns(boxes, threshold, grid[:2]).to(labels.device)
        if not len(columns):
            continue
        voxels = column_voxels(columns, grid[2])
        voxels = voxels[~in_ego_clearance(voxels, grid)]
        found = agents_at(voxel_centres(voxels), boxes[None].expand(len(voxels), -1, -1), threshold)
        current = labels[scene][tuple(voxels.T)]
        fill = (found >= 0) & (current == FREE_LABEL)
        labels[scene][tuple(voxels[fill].T)] = found[fill].to(labels.dtype)
    return labels


def agent_velocities(labels: torch.Tensor, flow: torch.Tensor, agents: torch.Tensor, threshold: float) -> torch.Tensor:
    """[B, K, 2]: each agent box scoring ``threshold`` or more moving as the occupancy and flow heads draw it, the
    median flow (``flow`` [B, X, Y, Z, 2]) of the agent voxels of ``labels`` [B, X, Y, Z] inside the box (the
    strongest box holding a voxel takes it); zero where the box holds none, and for weaker boxes. A rigid agent
    moves as one: its unseen far side moves as the voxels the LiDAR saw."""
    velocities = torch.zeros(*agents.shape[:2], 2, device=agents.device)
    for scene in range(len(labels)):
        voxels = torch.nonzero(labels[scene] < len(MOVABLE_CLASSES))
        velocities[scene] = box_medians(voxels, flow[scene][tuple(voxels.T)], agents[scene], threshold)
    return velocities


def box_medians(voxels: torch.Tensor, flow: torch.Tensor, agents: torch.Tensor, threshold: float) -> torch.Tensor:
    """[K, 2]: the median of ``flow`` [N, 2] at agent ``voxels`` [N, 3] inside each of one scene's boxes ``agents``
    [K, ≥9] scoring ``threshold`` or more (zero for the others and for boxes holding none)."""
    medians = torch.zeros(len(agents), 2, device=agents.device)
    if not len(voxels):
        return medians
    index = agent_index_at(voxel_centres(voxels), agents[None].expand(len(voxels), -1, -1), threshold)
    for box in index[index >= 0].unique().tolist():
        medians[box] = flow[index == box].float().median(dim=0).values
    return medians


# What agent_tracks measures: pedestrians, whose walk of ~0.5 m over the sweeps is a voxel or so, finer than the
# flow head reads (tuning scenes, seed 2000: its box medians gave 37 % of pedestrians the right moving state, the
# track 94 %). A car's older returns lie metres outside its box; there the flow head is right 95 % of the time.
TRACKED_CLASSES = (MOVABLE_CLASSES.index("pedestrian"),)
TRACK_MARGIN = 0.5  # m around a box where its older returns are looked for: a walker's 0.45 s at up to ~1.8 m/s
TRACK_RECENTRES = 1  # times a box's window is moved onto its newest returns before its track is fitted
TRACK_MIN_SPEED = 0.4  # m/s: slower tracks are a standing body's noise (0.2 m/s at the median); the box keeps its own
TRACK_BASELINE_BINS = 2  # the track needs returns this many time bins (0.2 s) older than the newest, or more


def fit_tracks(weight: torch.Tensor, moments: torch.Tensor, max_time_lag: float) -> torch.Tensor:
    """[..., 2] m/s: how returns move across the time-lag bins, from their count in each bin ``weight`` [..., T]
    and the sums ``moments`` [..., T, 2] of their cells' indices (i, j): minus the slope of the returns' centroid
    against the bins' lag (bins up to ``max_time_lag``), each bin weighted by its returns (least squares) — an
    older return lies where the agent was, behind it. NaN where the newest bin or every bin ``TRACK_BASELINE_BINS``
    older holds no return (a one-sweep frame). Counts and index sums are whole numbers, exact in float32, so the
    map's and one voxel's tracks agree."""
    bins = weight.shape[-1]
    lag = (torch.arange(bins, device=weight.device) + 0.5) * (max_time_lag / bins)  # (T,)
    total = weight.sum(dim=-1, keepdim=True).clamp(min=1)
    centroid = moments * VOXEL_SIZE / weight.clamp(min=1)[..., None]  # (..., T, 2) m
    mean_lag = (weight * lag).sum(dim=-1, keepdim=True) / total
    mean_centroid = (weight[..., None] * centroid).sum(dim=-2, keepdim=True) / total[..., None]
    spread = weight * (lag - mean_lag)
    slope = ((spread[..., None] * (centroid - mean_centroid)).sum(dim=-2)
             / (spread * (lag - mean_lag)).sum(dim=-1).clamp(min=1e-9)[..., None])
    tracked = (weight[..., 0] > 0) & (weight[..., TRACK_BASELINE_BINS:].sum(dim=-1) > 0)
    return torch.where(tracked[..., None], -slope, torch.full_like(slope, math.nan))


def agent_tracks(motion: torch.Tensor, agents: torch.Tensor, threshold: float, max_time_lag: float) -> torch.Tensor:
    """[B, K, 2]: each ``TRACKED_CLASSES`` box of ``agents`` [B, K, ≥9] scoring ``threshold`` or more moving as its
    returns within ``TRACK_MARGIN`` of it do in the motion image ``motion`` [B, T, X, Y] (``encoder.motion_image``,
    time-lag bins up to ``max_time_lag``; :func:`fit_tracks`), the window first moved onto the centroid of the newest
    sweep's returns in it: a box a few tenths off its body cuts the trail on one side and skews the track (on 24 tuning scenes the
    named pedestrians' velocity error fell 0.41 → 0.28 m/s on average so). NaN for the other boxes and where
    untracked."""
    tracks = torch.full((*agents.shape[:2], 2), math.nan, device=agents.device)
    grid = tuple(motion.shape[2:])
    classes = torch.tensor(TRACKED_CLASSES, device=agents.device)
    low = torch.tensor(RANGE_MIN[:2], device=agents.device)
    for scene, box in torch.nonzero((agents[..., 3] >= threshold) & torch.isin(agents[..., 2].long(), classes)).tolist():
        row = agents[scene, box].clone()
        row[5:7] += 2 * TRACK_MARGIN
        for moved in range(TRACK_RECENTRES + 1):
            cells = box_columns(row[None], threshold, grid).to(agents.device)
            cells = cells[in_footprint(voxel_centres(cells) - row[:2], row)]
            counts = motion[scene][:, cells[:, 0], cells[:, 1]].float()  # (T, N)
            if moved == TRACK_RECENTRES or not counts[0].any():
                break
            row[:2] = low + ((counts[0] @ cells.float()) / counts[0].sum() + 0.5) * VOXEL_SIZE
        tracks[scene, box] = fit_tracks(counts.sum(dim=1), counts @ cells.float(), max_time_lag)
    return tracks


WALK_WINDOW = 2  # cells each side of a column whose returns column_tracks reads: a 2 m square, a walker and its trail
# The slowest column track a voxel takes (walking): a square of 2 m holds more than one body's returns, and what
# the ego's moving view of a standing one shifts. On the 24 tuning scenes' columns drawn as pedestrians, at 0.4 /
# 0.6 / 0.8 m/s: 84 / 77 / 66 % of the walkers' said walking, 21 / 6 / 5 % of the standing ones'.
WALK_MIN_SPEED = 0.6


def column_tracks(motion: torch.Tensor, max_time_lag: float) -> torch.Tensor:
    """[B, X, Y, 2]: how the returns of the motion image ``motion`` [B, T, X, Y] in the (2·``WALK_WINDOW`` + 1)²
    cells centred on each voxel column (fewer at the map's edge) move across the sweeps (:func:`fit_tracks`)."""
    counts = motion.float()
    b, bins, x, y = counts.shape
    size = 2 * WALK_WINDOW + 1
    ones = torch.ones(1, 1, size, size, device=motion.device)

    def window(image: torch.Tensor) -> torch.Tensor:  # [B, T, X, Y] summed over each column's window → [B, X, Y, T]
        return F.conv2d(image.reshape(b * bins, 1, x, y), ones, padding=WALK_WINDOW).view(b, bins, x, y).permute(0, 2, 3, 1)

    i = torch.arange(x, device=motion.device, dtype=counts.dtype)[:, None]
    j = torch.arange(y, device=motion.device, dtype=counts.dtype)[None, :]
    return fit_tracks(window(counts), torch.stack([window(counts * i), window(counts * j)], dim=-1), max_time_lag)


def column_tracks_at(motion: torch.Tensor, scenes: torch.Tensor, cells: torch.Tensor, max_time_lag: float) -> torch.Tensor:
    """[N, 2]: :func:`column_tracks` at the columns ``cells`` [N, 2] of scenes ``scenes`` [N] alone."""
    reach = torch.arange(-WALK_WINDOW, WALK_WINDOW + 1, device=cells.device)
    window = cells[:, None, :] + torch.cartesian_prod(reach, reach)  # (N, W, 2)
    inside = _in_grid(window, tuple(motion.shape[2:]))
    clamped = torch.minimum(window.clamp(min=0), torch.tensor(motion.shape[2:], device=cells.device) - 1)
    counts = motion[scenes[:, None], :, clamped[..., 0], clamped[..., 1]].float() * inside[..., None]  # (N, W, T)
    moments = (counts[..., None] * window[:, :, None, :].float()).sum(dim=1)  # (N, T, 2)
    return fit_tracks(counts.sum(dim=1), moments, max_time_lag)


def track_velocities(agents: torch.Tensor, motion: torch.Tensor, threshold: float, max_time_lag: float) -> torch.Tensor:
    """``agents`` [B, K, 11] (``AGENT_FIELDS``) with the velocity of each box whose :func:`agent_tracks` shows a walk
    (``TRACK_MIN_SPEED`` or faster) replaced by the track's."""
    tracks = agent_tracks(motion, agents, threshold, max_time_lag)
    walks = ~tracks.isnan().any(dim=-1) & (tracks.norm(dim=-1) >= TRACK_MIN_SPEED)
    agents = agents.clone()
    agents[..., 9:11] = torch.where(walks[..., None], tracks.to(agents.dtype), agents[..., 9:11])
    return agents


def box_columns(agents: torch.Tensor, threshold: float, grid: tuple[int, int]) -> torch.Tensor:
    """The bird's-eye cells [N, 2] (i, j) any of one scene's boxes ``agents`` [K, ≥9] scoring ``threshold`` or more
    may cover, on a ``grid`` (X, Y) of voxel columns: where :func:`complete_agents` and ``DrivePI._box_velocities``
    look for the boxes' voxels."""
    boxes = agents[agents[:, 3] >= threshold]
    half_diagonal = boxes[:, 5:7].norm(dim=1) / 2  # how far a box of any yaw reaches in x and y
    centre = boxes[:, :2] - torch.tensor(RANGE_MIN[:2], device=agents.device)
    low = ((centre - half_diagonal[:, None]) / VOXEL_SIZE).floor().long().clamp(min=0)
    high = torch.minimum(((centre + half_diagonal[:, None]) / VOXEL_SIZE).floor().long(),
                         torch.tensor(grid, device=agents.device) - 1)
    cells = [torch.cartesian_prod(torch.arange(int(lo[0]), int(hi[0]) + 1, device=agents.device),
                                  torch.arange(int(lo[1]), int(hi[1]) + 1, device=agents.device))
             for lo, hi in zip(low, high) if (hi >= lo).all()]
    return torch.unique(torch.cat(cells).reshape(-1, 2), dim=0) if cells else torch.zeros(0, 2, dtype=torch.long)


def column_voxels(columns: torch.Tensor, heights: int) -> torch.Tensor:
    """The voxels [N · heights, 3] of bird's-eye ``columns`` [N, 2], column by column, bottom up."""
    z = torch.arange(heights, device=columns.device)
    return torch.cat([columns[:, None].expand(-1, heights, -1), z[None, :, None].expand(len(columns), -1, 1)],
                     dim=-1).reshape(-1, 3)


# What fill_behind extends: the agents and traffic cones, solids a ray's first return shows only the front of (a
# cone has no box of the object head's). Static structure is not: extending it gained nothing on tuning scenes.
BEHIND_CLASSES = (*range(len(MOVABLE_CLASSES)), CLASSES.index("traffic_cone"))


def cells_behind(cells: torch.Tensor, step: int) -> torch.Tensor:
    """The bird's-eye cells [N, 2] ``step`` voxels further from the LiDAR than ``cells`` [N, 2] (i, j), along the
    ray from the LiDAR (``encoder.LIDAR_ORIGIN``) through each cell's centre: where a ray that ends in a cell would
    go on to."""
    low, lidar = (torch.tensor(xy, device=cells.device) for xy in (RANGE_MIN[:2], LIDAR_ORIGIN[:2]))
    ray = voxel_centres(cells) - lidar  # never zero: the LiDAR is at no cell's centre
    beyond = lidar + ray * (1.0 + step * VOXEL_SIZE / ray.norm(dim=1, keepdim=True))
    return ((beyond - low) / VOXEL_SIZE).floor().long()


def _flat(voxels: torch.Tensor, grid: tuple[int, int, int]) -> torch.Tensor:
    return (voxels[:, 0] * grid[1] + voxels[:, 1]) * grid[2] + voxels[:, 2]


def _unflat(flat: torch.Tensor, grid: tuple[int, int, int]) -> torch.Tensor:
    return torch.stack([flat // (grid[1] * grid[2]), flat // grid[2] % grid[1], flat % grid[2]], dim=1)


def _in_grid(cells: torch.Tensor, grid: tuple[int, ...]) -> torch.Tensor:
    return ((cells >= 0) & (cells < torch.tensor(grid[:2], device=cells.device))).all(dim=-1)


def fill_behind(labels: torch.Tensor, flow: torch.Tensor, drawn: torch.Tensor, depth: int,
                seen: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``labels`` [B, X, Y, Z] and ``flow`` [B, X, Y, Z, 2] with every voxel still free, outside the ego's clearance
    and not ``seen`` through by the LiDAR (nonzero in [B, Z, X, Y], ``encoder.seen_through``), that lies 1 … ``depth``
    voxels behind a voxel ``drawn`` [B, X, Y, Z] (the occupancy head's labels) of a ``BEHIND_CLASSES`` class
    (:func:`cells_behind`, at the same height) given that voxel's class and flow: a solid's far side. Where several
    voxels reach one, the nearest step wins, then the lowest voxel index. Equal to :func:`behind_sources` voxel by
    voxel (tested), which the answers about one voxel use."""
    labels, flow = labels.clone(), flow.clone()
    grid = tuple(labels.shape[1:])
    size = grid[0] * grid[1] * grid[2]
    classes = torch.tensor(BEHIND_CLASSES, dtype=drawn.dtype, device=drawn.device)
    for scene in range(len(labels)):
        sources = torch.nonzero(torch.isin(drawn[scene], classes))
        if not len(sources):
            continue
        best = torch.full((size,), (depth + 1) * size, dtype=torch.long, device=labels.device)
        for step in range(1, depth + 1):
            cells = cells_behind(sources[:, :2], step)
            inside = _in_grid(cells, grid)
            target = torch.cat([cells[inside], sources[inside, 2:]], dim=1)
            best.scatter_reduce_(0, _flat(target, grid), step * size + _flat(sources[inside], grid), reduce="amin")
        reached = torch.nonzero(best < (depth + 1) * size)[:, 0]
        voxels, source = _unflat(reached, grid), _unflat(best[reached] % size, grid)
        fill = (labels[scene][tuple(voxels.T)] == FREE_LABEL) & ~in_ego_clearance(voxels, grid)
        if seen is not None:
            fill &= seen[scene, voxels[:, 2], voxels[:, 0], voxels[:, 1]] == 0
        voxels, source = voxels[fill], source[fill]
        labels[scene][tuple(voxels.T)] = drawn[scene][tuple(source.T)]
        flow[scene][tuple(voxels.T)] = flow[scene][tuple(source.T)]
    return labels, flow


def carve_seen(labels: torch.Tensor, seen: torch.Tensor) -> torch.Tensor:
    """``labels`` [B, X, Y, Z] free wherever ``seen`` [B, Z, X, Y] (``encoder.seen_through``) says the newest
    sweep saw clear through (``SEEN_CLEAR``). On tuning scenes a fifth of the voxels drawn occupied there were
    occupied in truth (docs/training.md): the head blurs surfaces forward along the rays, which RayIoU, the depth a
    ray first meets, reads."""
    return labels.masked_fill((seen == SEEN_CLEAR).permute(0, 2, 3, 1), FREE_LABEL)


def behind_sources(voxels: torch.Tensor, depth: int, grid: tuple[int, int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """For each of ``voxels`` [N, 3], the voxels [N, W, 3] at its height that :func:`fill_behind` could fill it from
    (``depth`` steps reach at most ``depth`` + 1 cells away) and the priority [N, W] of each (step · voxels + index,
    the lower wins; −1 where one does not reach it or lies off the grid). The caller keeps those of a
    ``BEHIND_CLASSES`` class and takes the lowest."""
    reach = torch.arange(-depth - 1, depth + 2, device=voxels.device)
    offsets = torch.cartesian_prod(reach, reach)  # (W, 2)
    cells = voxels[:, None, :2] + offsets  # (N, W, 2)
    candidates = torch.cat([cells, voxels[:, None, 2:].expand(-1, len(offsets), 1)], dim=-1)
    size = grid[0] * grid[1] * grid[2]
    flat = _flat(candidates.reshape(-1, 3), grid).view(cells.shape[:2])
    priority = torch.full(cells.shape[:2], (depth + 1) * size, dtype=torch.long, device=voxels.device)
    for step in range(1, depth + 1):
        lands = (cells_behind(cells.reshape(-1, 2), step).view(cells.shape) == voxels[:, None, :2]).all(dim=-1)
        priority = torch.where(lands, torch.minimum(priority, step * size + flat), priority)
    priority = torch.where(_in_grid(cells, grid) & (priority < (depth + 1) * size), priority, torch.full_like(priority, -1))
    return candidates, priority


def fill_agent_flow(flow: torch.Tensor, drawn: torch.Tensor, completed: torch.Tensor, agents: torch.Tensor,
                    threshold: float) -> torch.Tensor:
    """``flow`` [B, X, Y, Z, 2] with the voxels :func:`complete_agents` filled (``drawn`` → ``completed`` labels)
    moving at their box's velocity (``agents`` [B, K, 11], ``AGENT_FIELDS`` vx, vy): the flow head's own flow
    there, where it never saw the agent, is the likelier wrong (tuning scenes: mAVE 1.25 with it, 1.19 so)."""
    flow = flow.clone()
    for scene in range(len(flow)):
        filled = torch.nonzero(completed[scene] != drawn[scene])
        if not len(filled):
            continue
        index = agent_index_at(voxel_centres(filled), agents[scene][None].expand(len(filled), -1, -1), threshold)
        flow[scene][tuple(filled.T)] = agents[scene, index.clamp(min=0), 9:11].to(flow.dtype)
    return flow


def walking(label: torch.Tensor, tracks: torch.Tensor) -> torch.Tensor:
    """Where a voxel of class ``label`` […] moves as its column's returns do (``tracks`` […, 2], :func:`column_tracks`):
    a ``TRACKED_CLASSES`` voxel whose column shows a walk (``WALK_MIN_SPEED`` or faster)."""
    walk = ~tracks.isnan().any(dim=-1) & (tracks.norm(dim=-1) >= WALK_MIN_SPEED)
    return torch.isin(label, torch.tensor(TRACKED_CLASSES, device=label.device)) & walk


def walk_flow(labels: torch.Tensor, flow: torch.Tensor, tracks: torch.Tensor) -> torch.Tensor:
    """``flow`` [B, X, Y, Z, 2] with every voxel of ``labels`` [B, X, Y, Z] :func:`walking` by its column's track
    (``tracks`` [B, X, Y, 2], :func:`column_tracks`) moving at it: a walk of ~0.5 m over the sweeps is a voxel or
    so, finer than the flow head reads (tuning scenes: pedestrians' AVE 0.83 → 0.30)."""
    column = tracks[:, :, :, None, :].expand(*labels.shape, 2)
    return torch.where(walking(labels, column)[..., None], column.to(flow.dtype), flow)
