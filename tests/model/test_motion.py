"""The heads' LiDAR branches: the motion image (flow), the voxel returns (occupancy), and what carries them; the
walkers' tracks in the motion image."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from drivepi.clients.wire import RANGE_MIN, VOXEL_SIZE
from drivepi.model.checkpoint import DEFAULT_DIR, load_model
from drivepi.model.drivepi import PrefixState
from drivepi.model.encoder import motion_image, voxel_returns
from drivepi.model.heads import DenseTargets
from drivepi.model.preprocess import SceneBatch, preprocess
from drivepi.model.train import PrefixCache, without_history

# Corners (where the convolutions pad), the ego's cells, a few inside.
VOXELS = [[0, 0, 3], [199, 199, 15], [199, 0, 9], [100, 100, 2], [63, 131, 6], [150, 40, 1]]


def cell(x: float, y: float) -> tuple[int, int]:
    return int((x - RANGE_MIN[0]) // VOXEL_SIZE), int((y - RANGE_MIN[1]) // VOXEL_SIZE)


def batch_of(points: list[list[float]]) -> SceneBatch:
    empty = torch.zeros(1, 0)
    return SceneBatch(torch.tensor(points), torch.zeros(len(points), dtype=torch.long), empty, empty, empty, empty,
                      torch.zeros(1, 5), torch.zeros(1, dtype=torch.bool), torch.zeros(1, dtype=torch.long))


def test_the_motion_image_puts_each_sweep_where_the_object_was_then():
    # A car moving +x at 10 m/s (its older sweeps behind it), a static pole, a road return, one point off the map.
    car = [[10.1 - 10 * lag, 5.1, 1.0, 30.0, lag] for lag in (0.0, 0.15, 0.45)]
    pole = [[-5.9, -2.9, 2.0, 20.0, lag] for lag in (0.0, 0.25, 0.45)]
    points = car + pole + [[3.0, 3.0, 0.02, 40.0, 0.0], [45.0, 0.0, 1.0, 10.0, 0.0]]
    image = motion_image(batch_of(points), (200, 200), 5, 0.5)
    assert image.shape == (1, 5, 200, 200) and image.dtype == torch.uint8
    assert image[0, 0][cell(10.1, 5.1)] == 1 and image[0, 1][cell(8.6, 5.1)] == 1 and image[0, 4][cell(5.6, 5.1)] == 1
    for t in (0, 2, 4):
        assert image[0, t][cell(-5.9, -2.9)] == 1  # the static world lands in one column in every bin
    assert image.sum() == 6  # the road return and the point off the map are not in it


def test_the_voxel_returns_count_the_newest_sweep_in_its_voxels():
    points = [[10.1, 5.1, 0.1, 30.0, 0.0], [10.1, 5.1, 0.15, 30.0, 0.0], [10.1, 5.1, 2.3, 30.0, 0.0],
              [10.1, 5.1, 2.3, 30.0, 0.05],  # an older sweep: not counted
              [-20.3, 33.0, -0.7, 10.0, 0.0], [0.0, 0.0, 7.0, 10.0, 0.0]]  # the lowest voxel; above the grid
    returns = voxel_returns(batch_of(points), (200, 200, 16))
    assert returns.shape == (1, 16, 200, 200) and returns.dtype == torch.uint8
    i, j = cell(10.1, 5.1)
    assert returns[0, 2, i, j] == 2 and returns[0, 8, i, j] == 1  # z 0.1, 0.15 → voxel 2; z 2.3 → voxel 8
    assert returns[0, 0][cell(-20.3, 33.0)] == 1
    assert returns.sum() == 4


def test_without_history_keeps_the_newest_bin_of_the_chosen_scenes():
    motion = torch.ones(3, 5, 4, 4, dtype=torch.uint8)
    kept = without_history(motion, np.array([False, True, False]))
    assert kept[1, 0].all() and not kept[1, 1:].any() and kept[[0, 2]].all()
    assert motion.all()  # the cached tensor is not changed in place


def test_heads_given_branches_start_as_they_were_and_their_voxels_read_as_the_map(tmp_path, scenes):
    # A checkpoint without branches (nor the object head, which reads their maps, nor its tracks).
    before = load_model(DEFAULT_DIR, motion_time_bins=0, use_voxel_returns=False, use_object_head=False,
                        track_agents=False, object_lidar_channels=0)
    before.save_pretrained(tmp_path)
    net = load_model(tmp_path, motion_time_bins=5, use_voxel_returns=True)
    batch = preprocess(scenes[:2], net.config)
    prefix, plain = net.encode(batch), before.encode(batch)
    assert prefix.motion.shape == (2, 5, 200, 200) and prefix.returns.shape == (2, 16, 200, 200)
    assert plain.motion is None and plain.returns is None
    for new, old in zip(net.dense_heads(prefix), before.dense_heads(plain)):
        assert torch.equal(new, old)  # zero projections: the same occupancy and flow
    with torch.no_grad():
        for name in ("flow", "occupancy"):
            net.heads[name].lidar.projection.weight.normal_(std=0.05)
    fresh = PrefixState.concat([prefix.select(0), prefix.select(1)])  # select and concat carry the images
    assert torch.equal(fresh.motion, prefix.motion) and torch.equal(fresh.returns, prefix.returns)
    inputs = net.head_inputs(fresh)
    labels, flow = net.dense_heads(fresh)
    assert not torch.allclose(flow, before.dense_heads(plain)[1])  # now they read the branches
    voxels, rows = torch.tensor(VOXELS), torch.tensor([0, 1] * (len(VOXELS) // 2))
    for name in ("flow", "occupancy"):
        head = net.heads[name]
        full = head(inputs)[rows, voxels[:, 0], voxels[:, 1]]
        assert torch.allclose(head.at(inputs, rows, voxels[:, :2]), full, atol=1e-4, rtol=1e-4), name


def test_the_prefix_cache_keeps_the_lidar_images(tmp_path, scenes):
    from safetensors.torch import save_file

    net = load_model(DEFAULT_DIR, motion_time_bins=5, use_voxel_returns=True)
    prefix = net.encode(preprocess(scenes[:1], net.config))
    cache = PrefixCache(tmp_path)
    tensors = {"vision_hidden": prefix.vision_hidden, "ego": prefix.ego, "ego_mask": prefix.ego_mask,
               "command": prefix.command, "bev": prefix.bev, "motion": prefix.motion, "returns": prefix.returns,
               **{f"keys.{i}": k for i, k in enumerate(prefix.keys)}, **{f"values.{i}": v for i, v in enumerate(prefix.values)}}
    save_file({name: t.contiguous() for name, t in tensors.items()}, str(cache.path(0)))
    loaded = cache.load(0, torch.device("cpu"))
    assert torch.equal(loaded.motion, prefix.motion) and torch.equal(loaded.returns, prefix.returns)


def _box(x: float, y: float, name: str, score: float = 0.9, size: tuple[float, float] = (0.7, 0.7)) -> list[float]:
    """An agent row (heads.AGENT_FIELDS) standing still by its box's own velocity."""
    from drivepi.clients.wire import MOVABLE_CLASSES

    return [x, y, MOVABLE_CLASSES.index(name), score, 0.9, *size, 1.8, 0.0, 0.0, 0.0]


def _body(x: float, y: float, lag: float) -> list[list[float]]:
    """Six returns of a body at (x, y), hit ``lag`` seconds ago."""
    return [[x + dx, y + dy, z, 20.0, lag] for dx in (-0.15, 0.15) for dy in (-0.1, 0.1) for z in (0.8, 1.4)][:6]


def test_a_walking_pedestrians_track_is_its_walk_and_a_standing_ones_is_still():
    from drivepi.model.heads import agent_tracks, track_velocities

    lags = [0.05 * k for k in range(10)]  # ten sweeps, as a world scene's (nuScenes' 20 Hz LiDAR)
    walker = [p for lag in lags for p in _body(10.1, 5.1 - 1.3 * lag, lag)]  # walking +y at 1.3 m/s
    stander = [p for lag in lags for p in _body(-8.2, 3.3, lag)]
    one_sweep = _body(4.3, -12.1, 0.0)  # a keyframe's single sweep: nothing to track
    car = [p for lag in lags for p in _body(20.3 + 8 * lag, 0.3, lag)]
    batch = batch_of(walker + stander + one_sweep + car)
    agents = torch.tensor([[_box(10.1, 5.1, "pedestrian"), _box(-8.2, 3.3, "pedestrian"), _box(4.3, -12.1, "pedestrian"),
                            _box(20.3, 0.3, "car", size=(4.5, 1.9)), _box(-8.2, 3.3, "pedestrian", score=0.2)]])
    agents[0, 1, 9:11] = torch.tensor([0.01, 0.02])  # the standing one's own (the flow head's) velocity
    motion = motion_image(batch, (200, 200), 5, 0.5)
    tracks = agent_tracks(motion, agents, 0.5, 0.5)[0]
    assert torch.allclose(tracks[0], torch.tensor([0.0, 1.3]), atol=0.25)
    assert tracks[1].norm() < 0.1
    assert tracks[2:].isnan().all()  # one sweep; a car (not tracked); a box below the threshold
    moved = track_velocities(agents, motion, 0.5, 0.5)[0]
    assert torch.equal(moved[0, 9:11], tracks[0])  # the walk replaces the box's velocity
    assert torch.equal(moved[1:], agents[0, 1:])  # a still track keeps the box's own; the others are untouched


def test_tracking_agents_without_the_motion_image_or_an_object_head_is_refused():
    from drivepi.model.config import DrivePIConfig

    for missing in ({"motion_time_bins": 0, "use_object_head": True}, {"motion_time_bins": 5, "use_object_head": False}):
        with pytest.raises(ValueError, match="track_agents"):
            DrivePIConfig(track_agents=True, **missing)
    assert DrivePIConfig(track_agents=True, motion_time_bins=5, use_object_head=True).track_agents


def test_a_columns_track_reads_the_walk_around_it_and_only_pedestrian_voxels_take_it():
    from drivepi.clients.wire import FREE_LABEL, MOVABLE_CLASSES
    from drivepi.model.heads import column_tracks, column_tracks_at, walk_flow

    lags = [0.05 * k for k in range(10)]
    walker = [p for lag in lags for p in _body(10.1, 5.1 - 1.3 * lag, lag)]  # walking +y at 1.3 m/s
    pole = [p for lag in lags for p in _body(-8.2, 3.3, lag)]
    one_sweep = _body(4.3, -12.1, 0.0)
    motion = motion_image(batch_of(walker + pole + one_sweep), (200, 200), 5, 0.5)
    tracks = column_tracks(motion, 0.5)
    assert tracks.shape == (1, 200, 200, 2)
    assert torch.allclose(tracks[0][cell(10.1, 5.1)], torch.tensor([0.0, 1.3]), atol=0.25)
    assert torch.allclose(tracks[0][cell(10.1, 4.5)], torch.tensor([0.0, 1.3]), atol=0.25)  # a column of its trail
    assert tracks[0][cell(-8.2, 3.3)].norm() < 0.1
    assert tracks[0][cell(4.3, -12.1)].isnan().all() and tracks[0][cell(-30.0, 30.0)].isnan().all()
    columns = torch.tensor([cell(10.1, 5.1), cell(10.1, 4.5), cell(-8.2, 3.3), cell(4.3, -12.1), (0, 0), (199, 199), (0, 199)])
    alone = column_tracks_at(motion, torch.zeros(len(columns), dtype=torch.long), columns, 0.5)
    assert torch.allclose(alone, tracks[0][tuple(columns.T)], atol=1e-5, equal_nan=True)  # as the answers read them
    labels = torch.full((1, 200, 200, 16), FREE_LABEL, dtype=torch.uint8)
    flow = torch.full((1, 200, 200, 16, 2), 0.01)
    i, j = cell(10.1, 5.1)
    labels[0, i, j, 4] = MOVABLE_CLASSES.index("pedestrian")
    labels[0, i, j, 5] = MOVABLE_CLASSES.index("car")
    labels[0, (*cell(-8.2, 3.3), 4)] = MOVABLE_CLASSES.index("pedestrian")
    moved = walk_flow(labels, flow, tracks)
    assert torch.equal(moved[0, i, j, 4], tracks[0, i, j])  # the walker's voxel walks
    changed = (moved != flow).any(dim=-1)
    assert changed.sum() == 1  # not the car's voxel above it, the standing body's, or any free voxel


def test_the_object_heads_own_lidar_branch_starts_as_it_was_and_learns_from_the_returns(tmp_path, scenes):
    before = load_model(DEFAULT_DIR, object_lidar_channels=0)  # a checkpoint whose object head has no branch
    before.save_pretrained(tmp_path)
    net = load_model(tmp_path, object_lidar_channels=8)
    prefix = net.encode(preprocess(scenes[:2], net.config))
    assert torch.equal(net.agents(net.head_inputs(prefix)), before.agents(before.head_inputs(before.encode(
        preprocess(scenes[:2], before.config)))))  # a zero projection: the same agents
    # The training forward feeds it the same counts and its loss reaches the branch.
    truth_boxes = [torch.tensor([[10.0, 5.0, 0.9, 4.6, 1.9, 1.7, 0.0, 0.0, 0.0]])] * 2
    targets = DenseTargets(None, None, None, boxes=truth_boxes, box_labels=[torch.tensor([0])] * 2)
    loss = net(prefix, targets=targets, loss_heads=["objects"]).losses["objects"]
    loss.backward()
    branch = net.heads["objects"].lidar
    assert branch.projection.weight.grad.abs().sum() > 0
    with torch.no_grad():
        branch.projection.weight.normal_(std=0.05)
    fresh = PrefixState.concat([prefix.select(0), prefix.select(1)])
    assert not torch.equal(net.agents(net.head_inputs(fresh)), before.agents(before.head_inputs(before.encode(
        preprocess(scenes[:2], before.config)))))  # now it reads the returns
    from drivepi.model.config import DrivePIConfig

    with pytest.raises(ValueError, match="object_lidar_channels"):
        DrivePIConfig(object_lidar_channels=8, use_object_head=True, motion_time_bins=5, use_voxel_returns=False)
