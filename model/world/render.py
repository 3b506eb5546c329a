"""Pictures a person can check at a glance: a bird's-eye view of an occupancy grid (ground truth or a
prediction) with flow arrows, the ego and its trajectory, optionally sliced in height and with a legend;
and a contact sheet of the six cameras. Also the one class palette.

Pillow is imported only inside the functions that decode or write images.

Example::

    scene, truth = generate_scene(0)
    picture = bev_picture(truth.labels, truth.flow, truth.trajectory, z_min=-1.0, z_max=2.0, title="truth")
    png = encode_png(picture)
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from drivepi.clients.wire import (
    CLASSES,
    FREE_LABEL,
    GRID_SHAPE,
    MOVABLE_CLASSES,
    RANGE_MIN,
    VOXEL_SIZE,
    Scene,
)
from drivepi.model.world.groundtruth import GROUND_LEVEL

# The Occ3D / OpenOcc occupancy palette (as SurroundOcc, Occ3D and FlashOcc draw nuScenes occupancy), by class
# name, and white for free: every picture of occupancy in the literature uses these colours.
_PALETTE = {
    "barrier": (255, 120, 50), "bicycle": (255, 192, 203), "bus": (255, 255, 0), "car": (0, 150, 245),
    "construction_vehicle": (0, 255, 255), "motorcycle": (200, 180, 0), "pedestrian": (255, 0, 0),
    "traffic_cone": (255, 240, 150), "trailer": (135, 60, 0), "truck": (160, 32, 240),
    "driveable_surface": (255, 0, 255), "other_flat": (139, 137, 137), "sidewalk": (75, 0, 75),
    "terrain": (150, 240, 80), "manmade": (230, 230, 250), "vegetation": (0, 175, 0), "free": (255, 255, 255),
}
CLASS_COLORS = np.array([_PALETTE[name] for name in CLASSES], dtype=np.uint8)  # [17, 3], indexed by label
SHEET_ORDER = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"), ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"))
Z_MIN = RANGE_MIN[2]
Z_MAX = round(RANGE_MIN[2] + GRID_SHAPE[2] * VOXEL_SIZE, 6)  # 5.4 m, the top of the grid
_RANGE_MAX = (RANGE_MIN[0] + GRID_SHAPE[0] * VOXEL_SIZE, RANGE_MIN[1] + GRID_SHAPE[1] * VOXEL_SIZE)
_EGO_BOX = np.array([[-0.75, 0.925], [3.33, 0.925], [3.33, -0.925], [-0.75, -0.925], [-0.75, 0.925]])  # rear axle at 0
_MIN_ARROW_SPEED = 0.3  # m/s; slower voxels get no arrow (sensor noise, parked cars)
# The trajectory is pure blue, the colour furthest from every class colour (car's blue is 150 away).
_EGO, _PATH, _WAYPOINT, _ARROW = (20, 20, 20), (0, 0, 255), (0, 0, 120), (0, 0, 0)
DEFAULT_Z_MIN = 0.2  # the bottom of the default band of the HTTP picture: above the ground layer [-0.2, 0.2) m
LEGEND_WIDTH = 190


def height_levels(z_min: float = Z_MIN, z_max: float = Z_MAX) -> tuple[int, int]:
    """The grid levels [k0, k1) whose voxels overlap the height band [z_min, z_max) metres (ego frame).

    Raises ValueError naming the field when the band leaves the grid or is empty.
    """
    if not Z_MIN <= z_min < Z_MAX:
        raise ValueError(f"z_min: {z_min} m is outside the grid's heights [{Z_MIN}, {Z_MAX}) m")
    if not Z_MIN < z_max <= Z_MAX:
        raise ValueError(f"z_max: {z_max} m is outside the grid's heights ({Z_MIN}, {Z_MAX}] m")
    if z_min >= z_max:
        raise ValueError(f"z_min: {z_min} m must be below z_max ({z_max} m)")
    # A small tolerance, so a band edge on a voxel boundary (0.2 / 0.4 = 0.49999…) does not take in its neighbour.
    k0 = math.floor((z_min - Z_MIN) / VOXEL_SIZE + 1e-6)
    k1 = math.ceil((z_max - Z_MIN) / VOXEL_SIZE - 1e-6)
    return k0, k1


def _to_pixels(xy: np.ndarray, scale: int) -> np.ndarray:
    """Ego-frame xy [N,2] → BEV (row, col) [N,2]: forward is up, left is left."""
    return np.stack([(_RANGE_MAX[0] - xy[:, 0]), (_RANGE_MAX[1] - xy[:, 1])], axis=1) * (scale / VOXEL_SIZE)


def _draw_segments(image: np.ndarray, starts: np.ndarray, ends: np.ndarray, colour: tuple[int, int, int],
                   width: int = 1) -> None:
    """Rasterise N segments (row, col) [N,2] → [N,2] at once, clipped to the image."""
    if not len(starts):
        return
    steps = int(np.abs(ends - starts).max() * 2) + 2
    t = np.linspace(0.0, 1.0, steps)[None, :, None]  # (1, steps, 1)
    points = np.rint(starts[:, None] + (ends - starts)[:, None] * t).astype(np.int64).reshape(-1, 2)  # (N·steps, 2)
    for dr in range(-(width // 2), width - width // 2):
        for dc in range(-(width // 2), width - width // 2):
            rows, cols = points[:, 0] + dr, points[:, 1] + dc
            inside = (rows >= 0) & (rows < image.shape[0]) & (cols >= 0) & (cols < image.shape[1])
            image[rows[inside], cols[inside]] = colour


def _arrow_segments(starts: np.ndarray, ends: np.ndarray, head: float) -> tuple[np.ndarray, np.ndarray]:
    """Shaft plus two head strokes per arrow, as (starts, ends) [3N,2] in pixels."""
    direction = ends - starts
    length = np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-6)
    back = -direction / length * np.minimum(head, length)  # (N, 2) from the tip towards the tail
    side = np.stack([-back[:, 1], back[:, 0]], axis=1) * 0.6
    return np.concatenate([starts, ends, ends]), np.concatenate([ends, ends + back + side, ends + back - side])


def bev_image(labels: np.ndarray, flow: np.ndarray | None = None, trajectory: np.ndarray | None = None, *,
              z_min: float = Z_MIN, z_max: float = Z_MAX, scale: int = 3, arrow_stride: int = 3) -> np.ndarray:
    """A bird's-eye view of an occupancy grid, forward up: uint8 [200·scale, 200·scale, 3].

    Per column, the top-most non-free voxel within the height band [z_min, z_max) in its class colour
    (objects darker when lower); arrows for voxels of movable classes that move (0.5 s of motion); the ego
    box; and the trajectory (cumulative ego-frame waypoints [6,2]) when given. ``labels`` uint8 [X,Y,Z],
    ``flow`` [X,Y,Z,2] m/s.
    """
    k0, k1 = height_levels(z_min, z_max)
    band = labels[:, :, k0:k1]  # (X, Y, k1-k0)
    occupied = band != FREE_LABEL
    top = band.shape[2] - 1 - np.argmax(occupied[:, :, ::-1], axis=2)  # (X, Y) highest occupied level in the band
    column = np.take_along_axis(band, top[..., None], axis=2)[..., 0]
    column[~occupied.any(axis=2)] = FREE_LABEL
    level = top + k0  # (X, Y) absolute level, so a voxel's shade does not depend on the band
    # The ground layer keeps its colour; objects darken towards their base so heights read at a glance.
    shade = np.where((column == FREE_LABEL) | (level <= GROUND_LEVEL), 1.0, 0.6 + 0.4 * level / (GRID_SHAPE[2] - 1))
    colour = (CLASS_COLORS[column] * shade[..., None]).astype(np.uint8)[::-1, ::-1]  # rows: x down→up
    image = np.repeat(np.repeat(colour, scale, axis=0), scale, axis=1)

    if flow is not None:
        top_flow = np.take_along_axis(flow[:, :, k0:k1], top[..., None, None], axis=2)[:, :, 0].astype(np.float64)
        # Only movable classes have a velocity to show; a static class's flow is the model's noise.
        moving = (column < len(MOVABLE_CLASSES)) & (np.linalg.norm(top_flow, axis=-1) > _MIN_ARROW_SPEED)
        sampled = np.zeros(moving.shape, dtype=bool)
        sampled[::arrow_stride, ::arrow_stride] = True
        cells = np.argwhere(moving & sampled)  # (N, 2) voxel (i, j)
        centres = np.asarray(RANGE_MIN[:2]) + VOXEL_SIZE * (cells + 0.5)  # (N, 2) ego-frame metres
        tips = centres + 0.5 * top_flow[cells[:, 0], cells[:, 1]]
        _draw_segments(image, *_arrow_segments(_to_pixels(centres, scale), _to_pixels(tips, scale), 1.5 * scale),
                       _ARROW)

    if trajectory is not None:
        path = _to_pixels(np.vstack([[0.0, 0.0], np.asarray(trajectory, dtype=np.float64)]), scale)
        _draw_segments(image, path[:-1], path[1:], _PATH, width=2)
        _draw_segments(image, path[1:] - 2, path[1:] + 2, _WAYPOINT, width=3)
    outline = _to_pixels(_EGO_BOX, scale)
    _draw_segments(image, outline[:-1], outline[1:], _EGO, width=2)
    # A forward arrow in the box (rear axle to bumper), over the trajectory's start.
    heading = _to_pixels(np.array([[-0.3, 0.0], [_EGO_BOX[1, 0] - 0.2, 0.0]]), scale)
    _draw_segments(image, *_arrow_segments(heading[:1], heading[1:], 2.0 * scale), _EGO, width=2)
    return image


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except (TypeError, ImportError, OSError):  # Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def bev_picture(labels: np.ndarray, flow: np.ndarray | None = None, trajectory: np.ndarray | None = None, *,
                z_min: float = Z_MIN, z_max: float = Z_MAX, title: str = "occupancy", scale: int = 3) -> np.ndarray:
    """``bev_image`` with a legend panel on its right: the class colours, the markers, the height band and a
    10 m scale bar. uint8 [200·scale, 200·scale + LEGEND_WIDTH, 3]."""
    from PIL import Image, ImageDraw

    bev = bev_image(labels, flow, trajectory, z_min=z_min, z_max=z_max, scale=scale)
    height = bev.shape[0]
    canvas = Image.new("RGB", (bev.shape[1] + LEGEND_WIDTH, height), (246, 246, 246))
    canvas.paste(Image.fromarray(bev), (0, 0))
    draw = ImageDraw.Draw(canvas)
    font, bold = _font(12), _font(14)
    x, y = bev.shape[1] + 10, 8
    draw.text((x, y), title, fill=(0, 0, 0), font=bold)
    y += 20
    draw.text((x, y), f"height {z_min:.1f} … {z_max:.1f} m", fill=(60, 60, 60), font=font)
    # Rows of 15 px fit the 16 classes, free and the markers into the 600 px of the default scale.
    row = max(12, min(15, (height - 120) // (len(CLASSES) + 5)))
    y += row + 6
    for name, colour in zip((*CLASSES, "free"), CLASS_COLORS):
        draw.rectangle((x, y + 1, x + 11, y + 11), fill=tuple(int(c) for c in colour), outline=(120, 120, 120))
        draw.text((x + 18, y), name, fill=(0, 0, 0), font=font)
        y += row
    y += 4
    draw.rectangle((x, y + 1, x + 11, y + 11), outline=_EGO, width=2)
    draw.line((x + 6, y + 9, x + 6, y + 4), fill=_EGO)
    draw.line((x + 4, y + 6, x + 6, y + 4, x + 8, y + 6), fill=_EGO)
    draw.text((x + 18, y), "ego, heading up (forward)", fill=(0, 0, 0), font=font)
    y += row
    draw.line((x, y + 6, x + 11, y + 6), fill=_PATH, width=2)
    draw.rectangle((x + 4, y + 4, x + 7, y + 8), fill=_WAYPOINT)
    draw.text((x + 18, y), "trajectory (0.5 s steps)", fill=(0, 0, 0), font=font)
    y += row
    draw.line((x, y + 6, x + 11, y + 6), fill=_ARROW)
    draw.line((x + 8, y + 3, x + 11, y + 6, x + 8, y + 9), fill=_ARROW)
    draw.text((x + 18, y), "flow (0.5 s of motion)", fill=(0, 0, 0), font=font)
    y += row + 6
    bar = round(10.0 / VOXEL_SIZE * scale)
    draw.line((x, y + 6, x + bar, y + 6), fill=(0, 0, 0), width=3)
    draw.text((x + bar + 6, y), "10 m", fill=(0, 0, 0), font=font)
    return np.asarray(canvas)


def contact_sheet(scene: Scene) -> np.ndarray:
    """The six camera images in the nuScenes arrangement (front row on top), uint8 [2H, 3W, 3]."""
    from PIL import Image, ImageDraw

    images = {cam.name: np.asarray(Image.open(io.BytesIO(cam.image)).convert("RGB")) for cam in scene.cameras}
    height, width = next(iter(images.values())).shape[:2]
    sheet = np.zeros((2 * height, 3 * width, 3), dtype=np.uint8)
    for r, names in enumerate(SHEET_ORDER):
        for c, name in enumerate(names):
            if name in images and images[name].shape[:2] == (height, width):
                sheet[r * height : (r + 1) * height, c * width : (c + 1) * width] = images[name]
    canvas = Image.fromarray(sheet)
    draw = ImageDraw.Draw(canvas)
    for r, names in enumerate(SHEET_ORDER):
        for c, name in enumerate(names):
            draw.text((c * width + 4, r * height + 3), name, fill=(255, 255, 255))
    return np.asarray(canvas)


def encode_png(image: np.ndarray) -> bytes:
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(image).save(out, format="PNG")
    return out.getvalue()


def save_png(path: str | Path, image: np.ndarray) -> None:
    Path(path).write_bytes(encode_png(image))
