"""The BEV renderer on hand-built grids: height bands, what each column shows, arrows, the legend."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from drivepi.clients.wire import CLASSES, FREE_LABEL, GRID_SHAPE
from drivepi.model.world.render import (
    CLASS_COLORS,
    LEGEND_WIDTH,
    bev_image,
    bev_picture,
    encode_png,
    height_levels,
)

TRAJECTORY = (0, 0, 255)

ROAD, TRUCK, TREE, CAR, BARRIER = (CLASSES.index(name) for name in
                                   ("driveable_surface", "truck", "vegetation", "car", "barrier"))
CELL = (150, 100)  # 20.2 m ahead, 0.2 m left: far from the ego box
PIXEL = (GRID_SHAPE[0] - 1 - CELL[0], GRID_SHAPE[1] - 1 - CELL[1])  # forward is up, left is left


def shaded(label: int, level: int) -> np.ndarray:
    return (CLASS_COLORS[label] * (0.6 + 0.4 * level / (GRID_SHAPE[2] - 1))).astype(np.uint8)


@pytest.fixture(scope="module")
def grid() -> np.ndarray:
    """Road on the ground layer everywhere; at CELL a truck on levels 3–6 under a tree crown at level 12."""
    labels = np.full(GRID_SHAPE, FREE_LABEL, dtype=np.uint8)
    labels[:, :, 2] = ROAD
    labels[CELL[0], CELL[1], 3:7] = TRUCK
    labels[CELL[0], CELL[1], 12] = TREE
    return labels


def test_height_levels_are_the_voxels_a_band_overlaps():
    assert height_levels() == (0, GRID_SHAPE[2])
    assert height_levels(-0.2, 0.2) == (2, 3)  # exactly the ground layer, no neighbour from rounding
    assert height_levels(0.2, 5.4) == (3, 16)
    assert height_levels(0.0, 0.1) == (2, 3)
    for z_min, z_max, field in ((-1.5, 2.0, "z_min"), (5.4, 5.4, "z_min"), (0.0, 5.5, "z_max"),
                                (-1.0, -1.0, "z_max"), (2.0, 1.0, "z_min"), (1.0, 1.0, "z_min")):
        with pytest.raises(ValueError, match=f"^{field}: "):
            height_levels(z_min, z_max)


@pytest.mark.parametrize(("band", "expected"), [
    ((-1.0, 5.4), lambda: shaded(TREE, 12)),  # the top of the column
    ((-1.0, 2.0), lambda: shaded(TRUCK, 6)),  # below the crown: the truck's roof
    ((0.2, 0.6), lambda: shaded(TRUCK, 3)),  # one level, through the truck
    ((3.0, 5.4), lambda: shaded(TREE, 12)),
    ((4.2, 5.4), lambda: CLASS_COLORS[FREE_LABEL]),  # above everything
    ((-0.2, 0.2), lambda: CLASS_COLORS[ROAD]),  # the ground layer keeps its full colour
])
def test_each_column_shows_its_top_voxel_within_the_band(grid, band, expected):
    image = bev_image(grid, z_min=band[0], z_max=band[1], scale=1)
    assert image.shape == (*GRID_SHAPE[:2], 3) and image.dtype == np.uint8
    assert image[PIXEL].tolist() == expected().tolist()
    road = CLASS_COLORS[ROAD if band[0] < 0.2 else FREE_LABEL]  # the ground layer spans [-0.2, 0.2) m
    assert image[10, 10].tolist() == road.tolist()  # a plain road column elsewhere


def test_arrows_show_moving_voxels_of_movable_classes_only(grid):
    labels = grid.copy()
    flow = np.zeros((*GRID_SHAPE, 2), dtype=np.float16)
    car, barrier = (60, 40), (60, 160)  # 16 m behind, 24 m right and left
    labels[car[0], car[1], 3], labels[barrier[0], barrier[1], 3] = CAR, BARRIER
    flow[car[0], car[1], 3] = flow[barrier[0], barrier[1], 3] = (8.0, 0.0)  # a static class's flow is noise
    image = bev_image(labels, flow, scale=3, arrow_stride=1)

    def arrow_pixels(cell: tuple[int, int]) -> int:
        row, col = 3 * (GRID_SHAPE[0] - cell[0]), 3 * (GRID_SHAPE[1] - cell[1])
        window = image[row - 35:row + 3, col - 6:col + 3]  # the 4 m (0.5 s) the car moves forward, i.e. up
        return int((window.sum(axis=-1) == 0).sum())

    assert arrow_pixels(car) > 25 and arrow_pixels(barrier) == 0


def test_picture_adds_a_legend_and_encodes_as_png(grid):
    trajectory = np.cumsum(np.full((6, 2), (2.0, 0.1)), axis=0)  # [6, 2]
    picture = bev_picture(grid, None, trajectory, z_min=-1.0, z_max=2.0, title="test")
    assert picture.shape == (600, 600 + LEGEND_WIDTH, 3)
    assert (picture[:, :600] == bev_image(grid, None, trajectory, z_max=2.0)).all()
    legend = picture[:, 600:].reshape(-1, 3)
    for label in (CAR, TRUCK, TREE, ROAD):  # every class has its swatch
        assert (legend == CLASS_COLORS[label]).all(axis=-1).sum() >= 80, CLASSES[label]
    # The trajectory is drawn: blue pixels ahead of the ego, none behind.
    blue = (picture[:, :600] == TRAJECTORY).all(axis=-1)
    assert blue[:300].sum() > 60 and blue[320:].sum() == 0
    decoded = Image.open(io.BytesIO(encode_png(picture)))
    assert decoded.format == "PNG" and (np.asarray(decoded) == picture).all()


def test_the_palette_is_occ3d_and_the_trajectory_has_a_colour_of_its_own():
    """The colours occupancy papers draw nuScenes occupancy in (Occ3D, SurroundOcc, FlashOcc), by class."""
    expected = {"car": (0, 150, 245), "truck": (160, 32, 240), "pedestrian": (255, 0, 0), "bus": (255, 255, 0),
                "driveable_surface": (255, 0, 255), "sidewalk": (75, 0, 75), "vegetation": (0, 175, 0),
                "manmade": (230, 230, 250), "free": (255, 255, 255)}
    for name, colour in expected.items():
        assert tuple(CLASS_COLORS[CLASSES.index(name)]) == colour, name
    assert len({tuple(colour) for colour in CLASS_COLORS}) == len(CLASSES)  # no two classes look alike
    distances = np.linalg.norm(CLASS_COLORS.astype(float) - TRAJECTORY, axis=1)
    assert distances.min() > 100  # nothing in the grid can be taken for the plan


def test_the_ego_has_a_forward_arrow():
    """Without a trajectory, the ego box still says which way is forward: an arrow pointing up."""
    empty = np.full(GRID_SHAPE, FREE_LABEL, dtype=np.uint8)
    image = bev_image(empty, scale=3)
    dark = (image == (20, 20, 20)).all(axis=-1)  # (600, 600) the ego's ink
    rows, cols = np.nonzero(dark[270:310, 290:310])
    centre = cols.mean()
    inside = dark[270:310, 296:304]  # the box's middle column band: only the arrow is drawn there
    shaft = np.nonzero(inside.any(axis=1))[0]
    assert len(shaft) > 6, "no arrow inside the ego box"
    # The head (widest ink between the box's sides) is at the top end of the shaft: forward is up.
    widths = [dark[270 + r, 292:308].sum() for r in shaft]
    assert np.argmax(widths) < len(widths) / 2, widths
    assert abs(centre - 10) < 2
