"""Six surround cameras: nuScenes mounting and intrinsics (scaled to the configured resolution) and a
per-pixel ray-cast renderer — z-buffered by construction, class colours with sun shading, a sky and
distance haze — whose images are encoded as JPEG."""

from __future__ import annotations

import functools
import io
from dataclasses import dataclass

import numpy as np

from drivepi.clients.wire import CAMERA_NAMES, Camera
from drivepi.model.world.builder import World
from drivepi.model.world.config import CameraConfig
from drivepi.model.world.geometry import range_pairs, rotate
from drivepi.model.world.raycast import GROUND, cast_rays

# What each class is painted in the synthetic camera images (nuScenes-lidarseg colours), indexed by label.
# The embedded model was trained on pictures painted so: this is the world's look, not the BEV legend's
# palette (render.CLASS_COLORS), and changing it changes what the cameras show the model.
CAMERA_CLASS_COLORS = np.array(
    [
        [255, 158, 0], [255, 99, 71], [255, 140, 0], [255, 127, 80], [233, 150, 70], [220, 20, 60],
        [255, 61, 99], [0, 0, 230], [47, 79, 79], [112, 128, 144], [0, 207, 191], [175, 0, 75],
        [75, 0, 75], [112, 180, 60], [222, 184, 135], [0, 175, 0], [255, 255, 255],
    ],
    dtype=np.uint8,
)

# nuScenes calibration, rounded: optical-axis yaw (deg, ego frame), position (m) and focal length (px)
# at the native 1600 px width. The back camera is the wide one.
NUSCENES_RIG = {
    "CAM_FRONT": (0.0, (1.70, 0.02, 1.51), 1266.4),
    "CAM_FRONT_RIGHT": (-56.4, (1.55, -0.49, 1.50), 1260.8),
    "CAM_FRONT_LEFT": (55.2, (1.52, 0.49, 1.51), 1272.6),
    "CAM_BACK": (180.0, (0.03, 0.00, 1.58), 809.2),
    "CAM_BACK_LEFT": (108.6, (1.04, 0.48, 1.59), 1256.7),
    "CAM_BACK_RIGHT": (-110.8, (1.01, -0.48, 1.56), 1259.5),
}
NATIVE_WIDTH = 1600
NEAR = 0.1
SKY_HORIZON, SKY_ZENITH = np.array([205, 215, 225.0]), np.array([110, 150, 205.0])
HAZE = np.array([190, 198, 208], dtype=np.float32)
PAINT = np.array([235, 235, 225], dtype=np.float32)


@dataclass(frozen=True)
class CameraRig:
    """Names, intrinsics [C,3,3], cam_to_ego [C,4,4] (camera x right, y down, z forward), and per
    camera the unit ray of every pixel ``directions`` [C,H*W,3] (ego frame) and its ``sky`` colour.

    Example::

        rig = camera_rig(CameraConfig())
        rig.intrinsics[0]       # CAM_FRONT at 352×192
    """

    names: tuple[str, ...]
    intrinsics: np.ndarray
    cam_to_ego: np.ndarray
    directions: np.ndarray
    sky: np.ndarray


@functools.lru_cache(maxsize=4)
def camera_rig(config: CameraConfig) -> CameraRig:
    """The nuScenes rig at ``config``'s resolution; cached, as every scene of a config shares it."""
    scale = config.width / NATIVE_WIDTH
    u, v = np.meshgrid(np.arange(config.width) + 0.5, np.arange(config.height) + 0.5)  # [H,W] pixel centres
    intrinsics, extrinsics, directions = [], [], []
    for name in CAMERA_NAMES:
        yaw_deg, position, focal = NUSCENES_RIG[name]
        yaw = np.deg2rad(yaw_deg)
        c, s = np.cos(yaw), np.sin(yaw)
        # Columns: camera x (right), y (down), z (optical axis) in the ego frame.
        rotation = np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])
        cam_to_ego = np.eye(4)
        cam_to_ego[:3, :3], cam_to_ego[:3, 3] = rotation, position
        f = focal * scale
        camera = np.array([[f, 0.0, config.width / 2], [0.0, f, config.height / 2], [0.0, 0.0, 1.0]])
        rays = np.stack([(u - camera[0, 2]) / f, (v - camera[1, 2]) / f, np.ones_like(u)], axis=-1).reshape(-1, 3)  # [H*W,3]
        rays = rotate(rotation, rays)  # [H*W,3] ego frame
        intrinsics.append(camera)
        extrinsics.append(cam_to_ego)
        directions.append(rays / np.linalg.norm(rays, axis=1, keepdims=True))
    directions_array = np.stack(directions).astype(np.float32)
    up = np.clip(directions_array[..., 2:] * 3.0, 0.0, 1.0)
    sky = (SKY_HORIZON * (1 - up) + SKY_ZENITH * up).astype(np.float32)  # [C,H*W,3]
    rig = CameraRig(CAMERA_NAMES, np.stack(intrinsics), np.stack(extrinsics), directions_array, sky)
    for array in (rig.intrinsics, rig.cam_to_ego, rig.directions, rig.sky):
        array.flags.writeable = False  # shared by every caller of the cache
    return rig


# The 12 edges of a box as index pairs into its 8 corners (corner 2c at the bottom, 2c + 1 on top).
_EDGES = np.array(
    [(2 * c, 2 * c + 1) for c in range(4)]
    + [(2 * c, 2 * ((c + 1) % 4)) for c in range(4)]
    + [(2 * c + 1, 2 * ((c + 1) % 4) + 1) for c in range(4)]
)


def _cull(world: World, intrinsics: np.ndarray, cam_to_ego: np.ndarray, width: int, height: int, far: float):
    """Candidate (box, pixel) pairs: each box meets the pixels of its projected bounding rectangle.

    A box reaching behind the camera is clipped at the near plane first (its visible part is the hull of
    the corners in front and the points where its edges cross the plane), so that walls beside the
    camera do not claim the whole image.
    """
    boxes = world.boxes
    corners_xy = boxes.corners_xy()  # [N,4,2]
    levels = np.stack([boxes.bottoms(), boxes.tops()], axis=1)  # [N,2]
    corners = np.concatenate(
        [np.repeat(corners_xy, 2, axis=1), np.tile(levels, (1, 4))[..., None]], axis=2
    )  # [N,8,3]: each footprint corner at the bottom and at the top
    in_camera = rotate(cam_to_ego[:3, :3].T, corners - cam_to_ego[:3, 3])  # [N,8,3] camera frame
    start, end = in_camera[:, _EDGES[:, 0]], in_camera[:, _EDGES[:, 1]]  # [N,12,3]
    crosses = (start[..., 2] > NEAR) != (end[..., 2] > NEAR)
    fraction = (NEAR - start[..., 2]) / np.where(crosses, end[..., 2] - start[..., 2], 1.0)
    clipped = start + fraction[..., None] * (end - start)  # [N,12,3] on the near plane where crosses
    points = np.concatenate([in_camera, clipped], axis=1)  # [N,20,3]
    valid = np.concatenate([in_camera[..., 2] > NEAR, crosses], axis=1)
    depth = np.where(valid, points[..., 2], 1.0)
    u = intrinsics[0, 0] * points[..., 0] / depth + intrinsics[0, 2]
    v = intrinsics[1, 1] * points[..., 1] / depth + intrinsics[1, 2]
    bounds = [
        np.where(valid, u, np.inf).min(axis=1), np.where(valid, u, -np.inf).max(axis=1),
        np.where(valid, v, np.inf).min(axis=1), np.where(valid, v, -np.inf).max(axis=1),
    ]
    low_u, high_u, low_v, high_v = (np.clip(b, -2.0, max(width, height) + 2.0) for b in bounds)
    distance = np.linalg.norm(boxes.centers - cam_to_ego[:3, 3], axis=1) - np.linalg.norm(boxes.sizes, axis=1) / 2
    low_u = np.clip(np.floor(low_u).astype(np.int64), 0, width)
    low_v = np.clip(np.floor(low_v).astype(np.int64), 0, height)
    high_u = np.clip(np.ceil(high_u).astype(np.int64), -1, width - 1)
    high_v = np.clip(np.ceil(high_v).astype(np.int64), -1, height - 1)
    high_u[~valid.any(axis=1) | (distance > far)] = -1
    box, column, row = range_pairs(low_u, high_u, low_v, high_v)
    return box, row * width + column


def render_image(world: World, rig: CameraRig, index: int, config: CameraConfig) -> np.ndarray:
    """Camera ``index`` of ``rig`` looking at ``world``: uint8 [H,W,3]."""
    intrinsics, cam_to_ego, directions = rig.intrinsics[index], rig.cam_to_ego[index], rig.directions[index]
    origin = cam_to_ego[:3, 3]
    box_index, pixel_index = _cull(world, intrinsics, cam_to_ego, config.width, config.height, config.far)
    hits = cast_rays(origin, directions, world.boxes, box_index, pixel_index, config.far)

    colour = rig.sky[index].copy()  # [H*W,3]
    boxes = world.boxes
    on_box = np.flatnonzero(hits.target >= 0)
    target = hits.target[on_box]
    sunlit = np.clip(rotate(world.sun[None].astype(np.float32), hits.normal[on_box])[:, 0], 0.0, 1.0)
    brightness = (boxes.tints[target] * (0.45 + 0.55 * sunlit)).astype(np.float32)
    colour[on_box] = CAMERA_CLASS_COLORS[boxes.labels[target]] * brightness[:, None]
    ground = np.flatnonzero(hits.target == GROUND)
    points = origin[None] + hits.distance[ground, None] * directions[ground]
    labels, paint = world.ground.classify(points[:, 0], points[:, 1])
    shade = np.float32(0.55 + 0.45 * max(float(world.sun[2]), 0.0))
    colour[ground] = np.where(paint[:, None], PAINT, CAMERA_CLASS_COLORS[labels]) * shade
    # Aerial perspective: far surfaces fade towards the haze colour (the sky, at infinite distance, keeps its own).
    haze = np.where(np.isfinite(hits.distance), 1.0 - np.exp(-np.minimum(hits.distance, config.far) / 150.0), 0.0)
    colour += (HAZE - colour) * haze[:, None].astype(np.float32)
    return np.clip(colour, 0, 255).astype(np.uint8).reshape(config.height, config.width, 3)  # [H,W,3]


def encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    from PIL import Image  # only the cameras need Pillow; import it when they run

    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="JPEG", quality=quality)
    return buffer.getvalue()


def render_cameras(world: World, config: CameraConfig) -> list[Camera]:
    """All six cameras as wire :class:`Camera` objects with JPEG images."""
    rig = camera_rig(config)
    cameras = []
    for index, name in enumerate(rig.names):
        image = render_image(world, rig, index, config)
        jpeg = encode_jpeg(image, config.jpeg_quality)
        cameras.append(Camera(name, jpeg, rig.intrinsics[index].copy(), rig.cam_to_ego[index].copy()))
    return cameras
