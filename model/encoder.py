"""The multi-modal BEV encoder (BEVFusion-style, in place of the paper's UniLION).

LiDAR: a pillar feature net over multi-sweep points (the time lag is a point feature, which is where
motion, and so flow, comes from) plus a height × time-lag histogram per pillar, scattered to BEV.
Cameras: a small CNN and lift-splat (a depth distribution per pixel lifts features along the pixel's
ray, using the given intrinsics and camera→ego transform, and sum-pools them into BEV cells).
The two BEV maps are concatenated and fused by convolutions into F_bev [B, C, X, Y].
"""

from __future__ import annotations

import math

import torch
from torch import nn

from drivepi.clients.wire import RANGE_MIN, VOXEL_SIZE

from .config import DrivePIConfig
from .preprocess import SceneBatch

_Z_MIN, _Z_MAX = RANGE_MIN[2] - 1.0, 6.4  # height band the encoders look at (grid plus margin)


def conv_block(in_channels: int, out_channels: int, stride: int = 1) -> nn.Sequential:
    # GroupNorm, not BatchNorm: a scene's features must not depend on what it was batched with.
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
        nn.GroupNorm(8, out_channels),
        nn.ReLU(inplace=True),
    )


class ResidualBlock(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.body = nn.Sequential(conv_block(channels, channels), nn.Conv2d(channels, channels, 3, padding=1, bias=False),
                                  nn.GroupNorm(8, channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x + self.body(x))


class BEVGrid:
    """Maps ego-frame x, y to flat BEV cell indices (x is the first BEV axis, as in the occupancy grid)."""

    def __init__(self, config: DrivePIConfig) -> None:
        self.size = config.bev_size
        self.cell = config.occupancy_grid[0] * VOXEL_SIZE / config.bev_size
        self.origin = (RANGE_MIN[0], RANGE_MIN[1])

    def index(self, xyz: torch.Tensor, batch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat indices b·X·Y + ix·Y + iy for points [P, 3], and a mask of those inside the grid."""
        ix = torch.floor((xyz[:, 0] - self.origin[0]) / self.cell).long()
        iy = torch.floor((xyz[:, 1] - self.origin[1]) / self.cell).long()
        inside = (ix >= 0) & (ix < self.size) & (iy >= 0) & (iy < self.size) & (xyz[:, 2] >= _Z_MIN) & (xyz[:, 2] < _Z_MAX)
        return (batch * self.size + ix) * self.size + iy, inside


class LidarPillarEncoder(nn.Module):
    def __init__(self, config: DrivePIConfig) -> None:
        super().__init__()
        self.grid = BEVGrid(config)
        self.height_bins, self.time_bins, self.max_time_lag = config.lidar_height_bins, config.lidar_time_bins, config.max_time_lag
        # Point features: x, y, z, intensity, time lag, offsets from the pillar centre (x, y).
        self.point_net = nn.Sequential(nn.Linear(7, config.pillar_channels), nn.LayerNorm(config.pillar_channels), nn.ReLU())
        in_channels = config.pillar_channels + self.height_bins * self.time_bins
        self.bev_net = nn.Sequential(conv_block(in_channels, config.bev_channels), ResidualBlock(config.bev_channels))

    def forward(self, points: torch.Tensor, point_batch: torch.Tensor, batch_size: int) -> torch.Tensor:
        size, dtype = self.grid.size, self.point_net[0].weight.dtype
        flat, inside = self.grid.index(points, point_batch)
        points, flat = points[inside].to(dtype), flat[inside]
        cell_xy = torch.stack([(flat // size) % size, flat % size], dim=1).to(dtype)  # (P, 2) ix, iy
        centre = torch.tensor(self.grid.origin, dtype=dtype, device=points.device) + (cell_xy + 0.5) * self.grid.cell
        features = self.point_net(torch.cat([points, points[:, :2] - centre], dim=1))  # (P, C_p)
        num_cells = batch_size * size * size
        pillars = features.new_zeros(num_cells, features.shape[1])
        pillars.scatter_reduce_(0, flat[:, None].expand_as(features), features, reduce="amax", include_self=True)
        # Height × time-lag histogram: which heights were hit in which sweeps, a direct motion cue.
        z_bin = ((points[:, 2] - _Z_MIN) / (_Z_MAX - _Z_MIN) * self.height_bins).long().clamp(0, self.height_bins - 1)
        t_bin = (points[:, 4] / self.max_time_lag * self.time_bins).long().clamp(0, self.time_bins - 1)
        histogram = features.new_zeros(num_cells * self.height_bins * self.time_bins)
        histogram.index_add_(0, (flat * self.height_bins + z_bin) * self.time_bins + t_bin, torch.ones_like(points[:, 0]))
        histogram = torch.log1p(histogram.view(num_cells, -1))  # (B·X·Y, hb·tb)
        bev = torch.cat([pillars, histogram], dim=1).view(batch_size, size, size, -1).permute(0, 3, 1, 2)  # (B, C, X, Y)
        return self.bev_net(bev.contiguous())


class CameraLiftSplat(nn.Module):
    stride = 16

    def __init__(self, config: DrivePIConfig) -> None:
        super().__init__()
        self.grid = BEVGrid(config)
        channels = config.camera_channels
        self.backbone = nn.Sequential(
            conv_block(3, 16, 2), conv_block(16, 32, 2), conv_block(32, channels, 2), conv_block(channels, channels, 2)
        )
        self.depth_and_context = nn.Conv2d(channels, config.depth_bins + channels, 1)
        self.depth_range = (config.depth_min, config.depth_max, config.depth_bins)
        self.bev_net = nn.Sequential(conv_block(channels, config.bev_channels), ResidualBlock(config.bev_channels))

    def frustum(self, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor, feat_hw: tuple[int, int]) -> torch.Tensor:
        """Ego-frame xyz of every (depth bin, feature pixel) of every camera: [N, D, h, w, 3]."""
        h, w = feat_hw
        dtype, device = intrinsics.dtype, intrinsics.device
        v, u = torch.meshgrid(
            (torch.arange(h, device=device, dtype=dtype) + 0.5) * self.stride,
            (torch.arange(w, device=device, dtype=dtype) + 0.5) * self.stride,
            indexing="ij",
        )
        pixels = torch.stack([u, v, torch.ones_like(u)], dim=-1)  # (h, w, 3)
        rays = torch.einsum("nij,hwj->nhwi", torch.linalg.inv(intrinsics.float()).to(dtype), pixels)  # (N, h, w, 3)
        depths = torch.linspace(*self.depth_range, device=device, dtype=dtype)
        cam_points = rays[:, None] * depths[None, :, None, None, None]  # (N, D, h, w, 3)
        rotation, translation = cam_to_ego[:, :3, :3], cam_to_ego[:, :3, 3]
        return torch.einsum("nij,ndhwj->ndhwi", rotation, cam_points) + translation[:, None, None, None, :]

    def forward(self, batch: SceneBatch) -> torch.Tensor:
        b, m = batch.camera_mask.shape
        size, dtype = self.grid.size, self.depth_and_context.weight.dtype
        # To [0, 1] in float32 first, then the model's dtype: what the float32 images of older caches gave.
        images = (batch.images.float() / 255.0).to(dtype).flatten(0, 1)  # (B·M, 3, H, W)
        features = self.depth_and_context(self.backbone((images - 0.45) / 0.25))  # (B·M, D + C, h, w)
        num_depths = self.depth_range[2]
        depth = features[:, :num_depths].softmax(dim=1)
        context = features[:, num_depths:]
        lifted = depth[:, :, None] * context[:, None]  # (B·M, D, C, h, w)
        lifted = lifted.permute(0, 1, 3, 4, 2)  # (B·M, D, h, w, C)
        xyz = self.frustum(batch.intrinsics.flatten(0, 1).to(dtype), batch.cam_to_ego.flatten(0, 1).to(dtype),
                           tuple(features.shape[-2:]))
        scene_index = torch.arange(b, device=xyz.device).repeat_interleave(m)  # (B·M,)
        flat, inside = self.grid.index(xyz.reshape(-1, 3), scene_index[:, None].expand(-1, xyz[0].numel() // 3).reshape(-1))
        inside &= batch.camera_mask.flatten().repeat_interleave(xyz[0].numel() // 3)
        bev = lifted.new_zeros(b * size * size, lifted.shape[-1])
        bev.index_add_(0, flat[inside], lifted.reshape(-1, lifted.shape[-1])[inside])
        bev = bev.view(b, size, size, -1).permute(0, 3, 1, 2)  # (B, C, X, Y)
        return self.bev_net(bev.contiguous())


class BEVEncoder(nn.Module):
    """Both branches fused into F_bev [B, C, X, Y]; a branch that is off or has no input gives zeros."""

    def __init__(self, config: DrivePIConfig) -> None:
        super().__init__()
        self.config = config
        self.lidar = LidarPillarEncoder(config) if config.use_lidar else None
        self.camera = CameraLiftSplat(config) if config.use_cameras else None
        channels = config.bev_channels
        self.fuse = nn.Sequential(conv_block(2 * channels, channels), ResidualBlock(channels), ResidualBlock(channels))

    def forward(self, batch: SceneBatch) -> torch.Tensor:
        b, size, channels = batch.batch_size, self.config.bev_size, self.config.bev_channels
        dtype = self.fuse[0][0].weight.dtype
        zeros = torch.zeros(b, channels, size, size, device=batch.ego.device, dtype=dtype)
        lidar = self.lidar(batch.points, batch.point_batch, b) if self.lidar is not None else zeros
        camera = self.camera(batch) if self.camera is not None and batch.camera_mask.any() else zeros
        # A scene without a modality gets exact zeros for it, whatever it was batched with.
        has_points = torch.bincount(batch.point_batch, minlength=b) > 0
        lidar = lidar * has_points.to(dtype)[:, None, None, None]
        camera = camera * batch.camera_mask.any(dim=1).to(dtype)[:, None, None, None]
        return self.fuse(torch.cat([lidar, camera], dim=1))


def _count_image(flat: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
    """uint8 counts of the flat indices ``flat`` into an image of ``shape``, saturating at 255."""
    counts = torch.bincount(flat, minlength=math.prod(shape))
    return counts.clamp(max=255).to(torch.uint8).view(shape)


def _grid_index(points: torch.Tensor, axis: int) -> torch.Tensor:
    """The occupancy-grid index of each point along ``axis`` (may fall outside the grid)."""
    return torch.floor((points[:, axis] - RANGE_MIN[axis]) / VOXEL_SIZE).long()


MOTION_Z_MIN, MOTION_Z_MAX = 0.3, 3.0  # m above the road: what agents are hit at, not the road itself


def motion_image(batch: SceneBatch, grid: tuple[int, int], time_bins: int, max_time_lag: float) -> torch.Tensor:
    """uint8 [B, time_bins, X, Y]: LiDAR returns 0.3–3 m above the road per occupancy column and time-lag bin.

    The sweeps are in the current ego frame, so the static world lands in the same column in every bin and an
    agent moves across bins: the flow head reads its track at the grid's own 0.4 m (F_bev's cells are 0.8 m,
    and the LLM's tokens coarser). Counts saturate at 255; a frame of one sweep fills bin 0 alone.
    """
    points = batch.points
    ix, iy = _grid_index(points, 0), _grid_index(points, 1)
    t = (points[:, 4] / max_time_lag * time_bins).long()
    keep = ((ix >= 0) & (ix < grid[0]) & (iy >= 0) & (iy < grid[1]) & (points[:, 2] >= MOTION_Z_MIN)
            & (points[:, 2] < MOTION_Z_MAX) & (t >= 0) & (t < time_bins))
    flat = ((batch.point_batch[keep] * time_bins + t[keep]) * grid[0] + ix[keep]) * grid[1] + iy[keep]
    return _count_image(flat, (batch.batch_size, time_bins, grid[0], grid[1]))


NEWEST_SWEEP_LAG = 0.025  # s: the keyframe's own sweep (time lag 0), not the older ones 0.05 s apart


def voxel_returns(batch: SceneBatch, grid: tuple[int, int, int]) -> torch.Tensor:
    """uint8 [B, Z, X, Y]: the newest sweep's LiDAR returns in each occupancy voxel (saturating at 255).

    A return is a surface where it lands, in any world: the occupancy head reads them voxel by voxel (F_bev
    bins heights over 0.8 m cells, and the LLM's tokens are coarser still). The newest sweep alone, so a
    moving object is not smeared and a one-sweep frame (a nuScenes keyframe) reads as a ten-sweep one does.
    """
    points = batch.points
    index = [_grid_index(points, axis) for axis in range(3)]
    keep = points[:, 4] < NEWEST_SWEEP_LAG
    for axis, n in enumerate(grid):
        keep &= (index[axis] >= 0) & (index[axis] < n)
    ix, iy, iz = (i[keep] for i in index)
    flat = ((batch.point_batch[keep] * grid[2] + iz) * grid[0] + ix) * grid[1] + iy
    return _count_image(flat, (batch.batch_size, grid[2], grid[0], grid[1]))


LIDAR_ORIGIN = (0.94, 0.0, 1.84)  # m: nuScenes' LIDAR_TOP in the ego frame, where the newest sweep's rays start
SEEN_RAY_STEP = VOXEL_SIZE  # m between the samples of a ray: about one a voxel it crosses
SEEN_BEYOND = 2 * VOXEL_SIZE  # m: a ray counts a voxel as seen through only this far short of its return
SEEN_MIN_RAYS = 2  # rays that must pass a voxel: one ray grazing its corner is weak evidence of free space
GROUND_LAYER = int(-RANGE_MIN[2] // VOXEL_SIZE)  # the voxel layer holding z = 0, the road's surface
# The levels of the seen-through image (``seen_through``): what the completion rules may do at a voxel.
SEEN_THROUGH = 1  # passed by rays: the fill behind (heads.fill_behind) leaves it free
SEEN_CLEAR = 2  # and away from every return and above the road: what the occupancy head draws there is carved


def seen_through(batch: SceneBatch, grid: tuple[int, int, int], returns: torch.Tensor | None = None,
                 chunk: int = 4096) -> torch.Tensor:
    """uint8 [B, Z, X, Y]: ``SEEN_THROUGH`` at the voxels ``SEEN_MIN_RAYS`` rays of the newest sweep passed
    through (sampled every ``SEEN_RAY_STEP`` from the LiDAR) at least ``SEEN_BEYOND`` short of their return, and
    where no return lands; ``SEEN_CLEAR`` where, besides, no return lands in the 3×3 voxels around it at its
    height and it lies above the road's layer; 0 elsewhere. ``returns`` is the batch's :func:`voxel_returns`,
    when already made.

    What the LiDAR saw through is free, whatever a completion rule guesses there. Next to a return (a surface)
    a voxel is often partly an object's, which a ray can pass beside, and the road's layer holds the ground a
    ray grazes before its return: those are only kept from the fill. Written by hand: no library marches rays
    through a voxel grid in torch."""
    points = batch.points
    keep = points[:, 4] < NEWEST_SWEEP_LAG
    ends, scenes = points[keep, :3].float(), batch.point_batch[keep]
    origin = torch.tensor(LIDAR_ORIGIN, device=points.device)
    ray = ends - origin
    length = ray.norm(dim=1).clamp(min=1e-6)
    unit = ray / length[:, None]
    size = (batch.batch_size, grid[2], grid[0], grid[1])
    low = torch.tensor(RANGE_MIN, device=points.device)
    high = torch.tensor(grid, device=points.device)
    passes = []  # the flat voxel of each (ray, voxel it passes) pair
    for start in range(0, len(ends), chunk):
        part = slice(start, start + chunk)
        reach = length[part] - SEEN_BEYOND
        if not len(reach) or reach.max() <= 0:
            continue
        distance = torch.arange(0.0, float(reach.max()), SEEN_RAY_STEP, device=points.device)  # (S,)
        before = distance[None] < reach[:, None]  # (n, S): a prefix of each ray's samples
        samples = origin + unit[part, None] * distance[None, :, None]  # (n, S, 3)
        index = torch.floor((samples[before] - low) / VOXEL_SIZE).long()  # a ray's samples stay in a row, in order
        ray_of = torch.arange(len(reach), device=points.device)[:, None].expand_as(before)[before]
        inside = ((index >= 0) & (index < high)).all(dim=1)
        flat = ((scenes[part][ray_of] * grid[2] + index[:, 2]) * grid[0] + index[:, 0]) * grid[1] + index[:, 1]
        # A ray is in a voxel for one run of its samples (they run away from the LiDAR): count the run once.
        first = torch.ones_like(inside)
        first[1:] = (flat[1:] != flat[:-1]) | (ray_of[1:] != ray_of[:-1])
        passes.append(flat[first & inside])
    passed = torch.cat(passes) if passes else torch.zeros(0, dtype=torch.long, device=points.device)
    rays = torch.bincount(passed, minlength=math.prod(size))
    returned = (voxel_returns(batch, grid) if returns is None else returns) > 0
    seen = (rays.view(size) >= SEEN_MIN_RAYS) & ~returned
    near = nn.functional.max_pool2d(returned.float(), 3, stride=1, padding=1) > 0  # each height a channel
    clear = seen & ~near
    clear[:, : GROUND_LAYER + 1] = False
    return seen.to(torch.uint8) + clear.to(torch.uint8)
