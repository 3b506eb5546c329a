"""Scene → tensors: JPEG decode and resize (intrinsics scaled to match), LiDAR cropping, ego status.

A missing modality becomes empty tensors (no points, or a camera mask of zeros); the encoder turns
those into zero BEV features.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
import torch

from drivepi.clients.wire import COMMANDS, RANGE_MIN, VOXEL_SIZE, Scene, WireError

from .config import DrivePIConfig
from .world.ego import on_ego_footprint

NO_COMMAND = len(COMMANDS)  # command index when the scene gives none
EGO_FEATURES = 5  # vx, vy, ax, ay, yaw_rate


@dataclass
class SceneBatch:
    """Tensors for a batch of B scenes; LiDAR points are flattened with a batch index (scatter-friendly)."""

    points: torch.Tensor  # [P, 5] x, y, z, intensity, time_lag
    point_batch: torch.Tensor  # [P] long, scene index of each point
    images: torch.Tensor  # [B, M, 3, H, W] uint8 RGB, M = most cameras in any scene (a quarter of float32's bytes)
    intrinsics: torch.Tensor  # [B, M, 3, 3], scaled to H, W
    cam_to_ego: torch.Tensor  # [B, M, 4, 4]
    camera_mask: torch.Tensor  # [B, M] bool
    ego: torch.Tensor  # [B, 5]
    ego_mask: torch.Tensor  # [B] bool, whether ego status was given
    command: torch.Tensor  # [B] long in 0..3 (3 = none)

    @property
    def batch_size(self) -> int:
        return self.ego.shape[0]

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (getattr(self, n) for n in self.__dataclass_fields__))

    @staticmethod
    def collate(batches: list[SceneBatch]) -> SceneBatch:
        """Join preprocessed batches into one (padding cameras to the most any scene has)."""
        num_cameras = max(b.camera_mask.shape[1] for b in batches)

        def pad(t: torch.Tensor, fill: torch.Tensor) -> torch.Tensor:
            missing = num_cameras - t.shape[1]
            return t if missing == 0 else torch.cat([t, fill.expand(t.shape[0], missing, *fill.shape[2:])], dim=1)

        offsets = torch.tensor([0] + [b.batch_size for b in batches]).cumsum(0)
        first = batches[0]
        return SceneBatch(
            points=torch.cat([b.points for b in batches]),
            point_batch=torch.cat([b.point_batch + offsets[i] for i, b in enumerate(batches)]),
            images=torch.cat([pad(b.images, first.images[:1, :1] * 0) for b in batches]),
            intrinsics=torch.cat([pad(b.intrinsics, torch.eye(3)[None, None]) for b in batches]),
            cam_to_ego=torch.cat([pad(b.cam_to_ego, torch.eye(4)[None, None]) for b in batches]),
            camera_mask=torch.cat([pad(b.camera_mask, torch.zeros(1, 1, dtype=torch.bool)) for b in batches]),
            ego=torch.cat([b.ego for b in batches]),
            ego_mask=torch.cat([b.ego_mask for b in batches]),
            command=torch.cat([b.command for b in batches]),
        )

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> SceneBatch:
        def move(t: torch.Tensor) -> torch.Tensor:
            return t.to(device, dtype) if dtype is not None and t.is_floating_point() else t.to(device)

        return SceneBatch(**{name: move(getattr(self, name)) for name in self.__dataclass_fields__})


MAX_IMAGE_PIXELS = 40_000_000  # a camera frame: nuScenes' are 1600×900 (1.4 M)


def decode_image(data: bytes, size: tuple[int, int], name: str) -> tuple[np.ndarray, float, float]:
    """JPEG/PNG bytes → RGB uint8 array [3, H, W] at ``size`` (H, W), plus the x and y scale factors."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as image:
            # Pillow only warns between its pixel limit and twice it: refuse before decoding instead.
            if image.width * image.height > MAX_IMAGE_PIXELS:
                raise WireError(name, f"{image.width}×{image.height} pixels is more than {MAX_IMAGE_PIXELS:,}")
            rgb = image.convert("RGB")
            width, height = rgb.size
            resized = rgb.resize((size[1], size[0]), Image.Resampling.BILINEAR)
    except WireError:
        raise
    except (UnidentifiedImageError, OSError, ValueError, Image.DecompressionBombError) as exc:
        raise WireError(name, f"cannot be decoded as an image ({exc})") from exc
    except Exception as exc:  # a damaged container surfaces as whatever the decoder raises (SyntaxError for PNG)
        raise WireError(name, f"cannot be decoded as an image ({type(exc).__name__})") from exc
    array = np.asarray(resized, dtype=np.uint8).transpose(2, 0, 1)  # (3, H, W)
    return array, size[1] / width, size[0] / height


def _crop_points(points: np.ndarray, grid_extent: float) -> np.ndarray:
    """Keep points over the BEV area and the grid's height range (with a metre of margin below/above)."""
    lo = np.array(RANGE_MIN)
    keep = (
        (points[:, 0] >= lo[0]) & (points[:, 0] < lo[0] + grid_extent)
        & (points[:, 1] >= lo[1]) & (points[:, 1] < lo[1] + grid_extent)
        & (points[:, 2] >= lo[2] - 1.0) & (points[:, 2] < 6.4)
    )
    return points[keep]


EGO_BODY_MIN_Z = 0.3  # m: above this, a return on the ego car's footprint is the car itself


def _drop_ego_returns(points: np.ndarray) -> np.ndarray:
    """Drop returns on the ego car's own body and the sensor's housing (on its footprint, above the road).

    A real LIDAR_TOP sweep holds thousands (the nuScenes sample: 8,526 of 34,688 points, within a metre of
    the sensor), the world's none; left in, they are a dense blob the model reads as a car around itself.
    """
    return points[~(on_ego_footprint(points) & (points[:, 2] > EGO_BODY_MIN_Z))]


def preprocess(scenes: list[Scene], config: DrivePIConfig) -> SceneBatch:
    """Scenes → a SceneBatch on the CPU; raises WireError naming the camera whose image is bad."""
    height, width = config.image_size
    grid_extent = config.occupancy_grid[0] * VOXEL_SIZE
    num_cameras = max([len(s.cameras) for s in scenes] + [1])
    batch = len(scenes)
    images = np.zeros((batch, num_cameras, 3, height, width), dtype=np.uint8)
    intrinsics = np.tile(np.eye(3, dtype=np.float32), (batch, num_cameras, 1, 1))
    cam_to_ego = np.tile(np.eye(4, dtype=np.float32), (batch, num_cameras, 1, 1))
    camera_mask = np.zeros((batch, num_cameras), dtype=bool)
    ego = np.zeros((batch, EGO_FEATURES), dtype=np.float32)
    ego_mask = np.zeros(batch, dtype=bool)
    command = np.full(batch, NO_COMMAND, dtype=np.int64)
    points, point_batch = [], []
    for b, scene in enumerate(scenes):
        if scene.lidar_points is not None and len(scene.lidar_points):
            kept = _drop_ego_returns(_crop_points(np.asarray(scene.lidar_points, dtype=np.float32), grid_extent))
            points.append(kept)
            point_batch.append(np.full(len(kept), b, dtype=np.int64))
        for m, camera in enumerate(scene.cameras):
            images[b, m], scale_x, scale_y = decode_image(camera.image, (height, width), f"cameras[{m}].image")
            k = np.asarray(camera.intrinsics, dtype=np.float32).copy()
            k[0] *= scale_x  # fx, skew, cx follow the horizontal resize
            k[1] *= scale_y
            intrinsics[b, m] = k
            cam_to_ego[b, m] = camera.cam_to_ego
            camera_mask[b, m] = True
        if scene.ego is not None:
            ego[b] = [*scene.ego.velocity, *scene.ego.acceleration, scene.ego.yaw_rate]
            ego_mask[b] = True
            if scene.ego.command is not None:
                command[b] = COMMANDS.index(scene.ego.command)
    return SceneBatch(
        points=torch.from_numpy(np.concatenate(points) if points else np.zeros((0, 5), np.float32)),
        point_batch=torch.from_numpy(np.concatenate(point_batch) if point_batch else np.zeros(0, np.int64)),
        images=torch.from_numpy(images),
        intrinsics=torch.from_numpy(intrinsics),
        cam_to_ego=torch.from_numpy(cam_to_ego),
        camera_mask=torch.from_numpy(camera_mask),
        ego=torch.from_numpy(ego),
        ego_mask=torch.from_numpy(ego_mask),
        command=torch.from_numpy(command),
    )
