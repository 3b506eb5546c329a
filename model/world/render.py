"""Pictures a person can check at a glance: a bird's-eye view of the ground-truth occupancy with flow
arrows and the ego trajectory, and a contact sheet of the six cameras. Also the one class palette.

Pillow is imported only inside the functions that decode or write images.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from drivepi.clients.wire import FREE_LABEL, GRID_SHAPE, RANGE_MIN, VOXEL_SIZE, Scene
from drivepi.model.world.groundtruth import GROUND_LEVEL, GroundTruth

# nuScenes-lidarseg colours for the 16 OpenOcc classes, and white for free (index 16).
CLASS_COLORS = np.array(
    [
        [255, 158, 0], [255, 99, 71], [255, 140, 0], [255, 127, 80], [233, 150, 70], [220, 20, 60],
        [255, 61, 99], [0, 0, 230], [47, 79, 79], [112, 128, 144], [0, 207, 191], [175, 0, 75],
        [75, 0, 75], [112, 180, 60], [222, 184, 135], [0, 175, 0], [255, 255, 255],
    ],
    dtype=np.uint8,
)
SHEET_ORDER = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"), ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"))
_RANGE_MAX = (RANGE_MIN[0] + GRID_SHAPE[0] * VOXEL_SIZE, RANGE_MIN[1] + GRID_SHAPE[1] * VOXEL_SIZE)


def _to_pixels(xy: np.ndarray, scale: int) -> np.ndarray:
    """Ego-frame xy [N,2] → BEV (row, col) [N,2]: forward is up, left is left."""
    return np.stack([(_RANGE_MAX[0] - xy[:, 0]), (_RANGE_MAX[1] - xy[:, 1])], axis=1) * (scale / VOXEL_SIZE)


def _draw_line(image: np.ndarray, start: np.ndarray, end: np.ndarray, colour: tuple[int, int, int], width: int = 1) -> None:
    steps = int(np.abs(end - start).max() * 2) + 2
    t = np.linspace(0.0, 1.0, steps)[:, None]
    points = np.rint(start + (end - start) * t).astype(np.int64)  # [steps,2] (row, col)
    for dr in range(-(width // 2), width - width // 2):
        for dc in range(-(width // 2), width - width // 2):
            rows, cols = points[:, 0] + dr, points[:, 1] + dc
            inside = (rows >= 0) & (rows < image.shape[0]) & (cols >= 0) & (cols < image.shape[1])
            image[rows[inside], cols[inside]] = colour


def bev_image(truth: GroundTruth, scale: int = 3, arrow_stride: int = 3) -> np.ndarray:
    """Top-most non-free voxel per column in class colour (objects darker when lower), flow arrows for moving
    voxels (0.5 s of motion), the ego box and its 3 s trajectory. uint8 [200·scale, 200·scale, 3]."""
    labels = truth.labels
    occupied = labels != FREE_LABEL
    top = GRID_SHAPE[2] - 1 - np.argmax(occupied[:, :, ::-1], axis=2)  # [X,Y] highest occupied level
    column = np.take_along_axis(labels, top[..., None], axis=2)[..., 0]
    column[~occupied.any(axis=2)] = FREE_LABEL
    # The ground layer keeps its colour; objects darken towards their base so heights read at a glance.
    shade = np.where((column == FREE_LABEL) | (top <= GROUND_LEVEL), 1.0, 0.6 + 0.4 * top / (GRID_SHAPE[2] - 1))
    colour = (CLASS_COLORS[column] * shade[..., None]).astype(np.uint8)[::-1, ::-1]  # rows: x down→up
    image = np.repeat(np.repeat(colour, scale, axis=0), scale, axis=1)

    flow = np.take_along_axis(truth.flow, top[..., None, None], axis=2)[:, :, 0]  # [X,Y,2] at the top voxel
    speed = np.linalg.norm(flow, axis=-1)
    grid = np.zeros(speed.shape, dtype=bool)
    grid[::arrow_stride, ::arrow_stride] = True
    for i, j in np.argwhere(grid & (speed > 0.3)):
        centre = np.array([RANGE_MIN[0] + VOXEL_SIZE * (i + 0.5), RANGE_MIN[1] + VOXEL_SIZE * (j + 0.5)])
        start, end = _to_pixels(np.stack([centre, centre + 0.5 * flow[i, j]]), scale)
        _draw_line(image, start, end, (0, 0, 0))

    ego = np.array([[-0.75, 0.925], [3.33, 0.925], [3.33, -0.925], [-0.75, -0.925], [-0.75, 0.925]])
    outline = _to_pixels(ego, scale)
    for start, end in zip(outline[:-1], outline[1:]):
        _draw_line(image, start, end, (20, 20, 20), width=2)
    path = _to_pixels(np.vstack([[0.0, 0.0], truth.trajectory.astype(np.float64)]), scale)
    for start, end in zip(path[:-1], path[1:]):
        _draw_line(image, start, end, (230, 0, 0), width=2)
    for point in path[1:]:
        _draw_line(image, point - 2, point + 2, (120, 0, 0), width=3)
    return image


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


def save_png(path: str | Path, image: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(image).save(path, format="PNG")
