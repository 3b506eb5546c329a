"""Data engine, world files, CLI and pictures of the synthetic world."""

from __future__ import annotations

import argparse
import collections
import io
import json
from dataclasses import replace

import numpy as np
import pytest
from PIL import Image

from drivepi.clients import wire
from drivepi.clients.wire import CLASSES, FREE_LABEL
from drivepi.model import prompts
from drivepi.model.world import WorldConfig, generate_scene, load_ground_truth, save_ground_truth
from drivepi.model.world.dataengine import (
    QAConfig,
    describe,
    describe_layout,
    describe_occupancy,
    expected_class_accuracy,
    expected_status_accuracy,
    format_caption,
    format_contents,
    generate_qa,
    parse_caption,
    position_weights,
    sample_positions,
    seen_agents,
)
from drivepi.model.world.files import (
    add_world_arguments,
    load_world,
    run_world,
    scene_seed,
    world_command,
    write_world,
)
from drivepi.model.world.render import CLASS_COLORS, bev_image, contact_sheet


@pytest.fixture(scope="module")
def truths():
    return [generate_scene(seed, WorldConfig(with_cameras=False), name=f"scene_{seed:05d}")[1] for seed in (0, 1, 2)]


def check_answer(record: dict, truth) -> None:
    """The answer parses back to exactly the ground truth it was written from."""
    task, answer = record["task"], record["answer"]
    positions = prompts.parse_positions(record["question"])
    if task == "status":
        (position,) = positions
        assert prompts.parse_status(answer) == (truth.labels[position] != FREE_LABEL)
    elif task == "class":
        (position,) = positions
        parsed = prompts.parse_class(answer)
        assert parsed is not None and parsed.label == truth.labels[position]
        np.testing.assert_allclose([parsed.vx, parsed.vy], truth.flow[position], atol=0.005 + 1e-6)
    elif task == "action":
        assert prompts.parse_action(answer) == truth.action
    elif task == "trajectory":
        steps = prompts.parse_trajectory(answer)
        assert steps is not None
        np.testing.assert_allclose(np.cumsum(steps, axis=0), truth.trajectory, atol=6 * 0.005 + 1e-5)
    elif task == "caption":
        assert parse_caption(answer) == describe(truth)
    else:
        raise AssertionError(f"unknown task {task}")


def test_every_answer_parses_back_to_its_ground_truth(truths):
    for truth in truths:
        records = generate_qa(truth, np.random.default_rng(0), QAConfig(num_status=24, num_class=24))
        assert collections.Counter(r["task"] for r in records) == {"status": 24, "class": 24, "action": 1,
                                                                     "trajectory": 1, "caption": 1}
        for record in records:
            assert record["scene"] == truth.name
            check_answer(record, truth)


def test_questions_use_the_exact_templates(truths):
    records = generate_qa(truths[0], np.random.default_rng(1))
    templates = {"status": prompts.STATUS_QUESTION, "class": prompts.CLASS_QUESTION}
    for record in records:
        if record["task"] in templates:
            (position,) = prompts.parse_positions(record["question"])
            assert record["question"] == templates[record["task"]].format(pos=prompts.format_position(*position))
    fixed = {r["task"]: r["question"] for r in records if r["task"] in ("action", "trajectory", "caption")}
    assert fixed == {"action": prompts.ACTION_QUESTION, "trajectory": prompts.TRAJECTORY_QUESTION,
                     "caption": prompts.CAPTION_QUESTION}


def test_positions_are_balanced_between_occupied_and_free_and_across_classes(truths):
    labels = truths[0].labels
    positions = sample_positions(labels, np.random.default_rng(0), 400)
    values = labels[tuple(positions.T)]
    assert (values != FREE_LABEL).sum() == 200
    counts = collections.Counter(values[values != FREE_LABEL].tolist())
    present = np.unique(labels[labels != FREE_LABEL])
    assert set(counts) == set(present.tolist())
    assert max(counts.values()) < 4 * 200 / len(present)  # no class dominates the way the road would
    free = positions[values == FREE_LABEL]
    low = (free[:, 2] <= 8).mean()
    assert low > 0.4  # "free" is not just sky: many free positions sit next to things


def test_expected_status_accuracy_is_the_mean_over_the_sampled_questions(truths):
    from scipy import ndimage

    labels = truths[0].labels
    predicted = labels.copy()
    rarest = min(np.unique(labels[labels != FREE_LABEL]), key=lambda c: (labels == c).sum())
    predicted[labels == rarest] = FREE_LABEL  # a whole class missed: a class-balanced draw asks about it often
    grown = ndimage.binary_dilation(labels != FREE_LABEL, iterations=1)
    predicted[grown & (labels == FREE_LABEL)] = 0  # every free voxel next to something called occupied
    weights = position_weights(labels)
    assert weights.sum() == pytest.approx(1.0)
    expected = expected_status_accuracy(predicted, labels, weights)
    rng = np.random.default_rng(0)
    draws = np.concatenate([sample_positions(labels, rng, 400) for _ in range(40)])
    sampled = 100 * np.mean((predicted[tuple(draws.T)] != FREE_LABEL) == (labels[tuple(draws.T)] != FREE_LABEL))
    assert abs(expected - sampled) < 1.5  # 16,000 draws: a standard error of about 0.3 points
    # A class answer must name the label: the grown voxels are called class 0, right only where that is the truth.
    sampled_class = 100 * np.mean(predicted[tuple(draws.T)] == labels[tuple(draws.T)])
    assert abs(expected_class_accuracy(predicted, labels, weights) - sampled_class) < 1.5
    assert expected_status_accuracy(labels, labels, weights) == pytest.approx(100.0)
    assert expected_class_accuracy(labels, labels, weights) == pytest.approx(100.0)
    with pytest.raises(ValueError, match="labels"):
        position_weights(np.full_like(labels, FREE_LABEL))


def test_caption_names_nearby_agents_with_their_state(truths):
    truth = truths[1]
    caption = describe(truth)
    text = format_caption(caption)
    assert text.startswith("The ego car is ")
    assert caption.objects and all(item.distance <= 30 for item in caption.objects)
    seen = seen_agents(truth)
    assert 0 < seen.sum() < len(truth.boxes)  # this scene hides some agents from the LiDAR
    assert sum(caption.counts.values()) == seen.sum()  # the caption tells of the agents the LiDAR sees
    seen_distances = np.hypot(truth.boxes[seen, 0], truth.boxes[seen, 1])
    assert all(np.abs(seen_distances - item.distance).min() <= 0.05 for item in caption.objects)
    assert ("moving at" in text or "walking at" in text) and ("parked" in text or "standing" in text)
    assert parse_caption("not a caption") is None


def test_caption_tells_of_the_cones_and_barriers_the_lidar_sees(truths):
    truth = next(t for t in truths if (t.labels == CLASSES.index("traffic_cone")).any())
    cone, barrier = CLASSES.index("traffic_cone"), CLASSES.index("barrier")
    hits = truth.static_returns.copy()
    hits[[cone, barrier]] = [5, 0]
    caption = describe(replace(truth, static_returns=hits))
    assert caption.cones and not caption.barriers
    assert "Traffic cones are on the road." in format_caption(caption)
    hidden = hits.copy()
    hidden[cone] = 0  # every cone behind something: the grid holds them, the sweep shows none
    assert not describe(replace(truth, static_returns=hidden)).cones


def road_grid(kind: str, ego_x: float, yaw: float = 0.0) -> np.ndarray:
    """An occupancy grid holding only the ground of a road layout of ``kind``, seen from an ego at map
    (``ego_x``, -1.7) heading ``yaw``: the road where the layout puts it, terrain elsewhere."""
    from drivepi.model.world.layout import build_roads

    roads = build_roads(np.random.default_rng(3), kind)
    centres = [(np.arange(n) + 0.5) * wire.VOXEL_SIZE + low for n, low in zip(wire.GRID_SHAPE[:2], wire.RANGE_MIN[:2])]
    x, y = np.meshgrid(*centres, indexing="ij")
    ground, _ = roads.classify(ego_x + np.cos(yaw) * x - np.sin(yaw) * y, -1.7 + np.sin(yaw) * x + np.cos(yaw) * y)
    labels = np.full(wire.GRID_SHAPE, FREE_LABEL, dtype=np.uint8)
    labels[:, :, 0] = ground
    return labels


@pytest.mark.parametrize("yaw", [0.0, 0.6])  # along the main road, and part-way through a turn
def test_a_grid_shows_its_road_layout(yaw):
    """A caption's layout read off the occupancy: the cross road's arms beside the main road, not its kerbs."""
    for kind in ("straight", "t_junction", "intersection"):
        assert describe_layout(road_grid(kind, ego_x=-10.0, yaw=yaw)) == kind
    # A junction 60 m ahead lies beyond the grid: the grid shows a straight road.
    assert describe_layout(road_grid("intersection", ego_x=-60.0)) == "straight"
    assert describe_layout(np.full(wire.GRID_SHAPE, FREE_LABEL, dtype=np.uint8)) == "straight"


def test_the_occupancy_tells_the_same_story_as_the_boxes(truths):
    """Read off the true occupancy and flow, a caption's surroundings match the one read off the boxes."""
    truth = truths[1]
    boxes = describe(truth)
    objects, counts, cones, barriers = describe_occupancy(truth.labels, truth.flow)
    assert (cones or not boxes.cones) and (barriers or not boxes.barriers)  # the grid holds the hazards the LiDAR sees
    assert sum(counts.values()) >= 0.8 * sum(boxes.counts.values())
    nearest = boxes.objects[0]
    assert any(o.name == nearest.name and abs(o.distance - nearest.distance) < 1.0 and o.direction == nearest.direction
               for o in objects)
    assert [o.distance for o in objects] == sorted(o.distance for o in objects) and len(objects) <= 8
    empty = np.full_like(truth.labels, FREE_LABEL)
    assert describe_occupancy(empty, np.zeros_like(truth.flow)) == ((), {}, False, False)
    text = format_contents(objects, counts, cones, barriers)
    assert text.startswith("Nearby: ") and "In the grid: " in text


def test_a_walker_whose_edge_voxels_carry_no_flow_is_still_stated_moving():
    """A predicted object's speed is its voxels' median: the still edge voxels the flow head draws around a
    pedestrian (here 2 of 5) do not drag its 0.3 m/s walk below the moving threshold, as a vector mean would."""
    labels = np.full(wire.GRID_SHAPE, FREE_LABEL, dtype=np.uint8)
    flow = np.zeros((*wire.GRID_SHAPE, 2), dtype=np.float32)
    cells = [(110, 100), (111, 100), (112, 100), (109, 100), (113, 100)]  # 4–5 m ahead, one column each
    for n, (i, j) in enumerate(cells):
        labels[i, j, 3] = wire.CLASSES.index("pedestrian")
        flow[i, j, 3] = (0.3, 0.0) if n < 3 else (0.0, 0.0)
    (walker,), counts, _, _ = describe_occupancy(labels, flow)
    assert (walker.name, walker.speed, counts) == ("pedestrian", 0.3, {"pedestrian": 1})
    assert "walking at 0.3 m/s" in format_contents((walker,), counts, False, False)


def test_ground_truth_round_trips_through_npz_without_pickle(tmp_path, truths):
    truth = truths[0]
    path = tmp_path / "truth.npz"
    save_ground_truth(path, truth)
    with np.load(path, allow_pickle=False) as data:
        assert all(data[key].dtype != object for key in data.files)
    again = load_ground_truth(path)
    for key in ("labels", "flow", "trajectory", "boxes", "box_labels", "lidar_origins", "ego_velocity"):
        np.testing.assert_array_equal(getattr(again, key), getattr(truth, key))
    assert (again.name, again.seed, again.command, again.action, again.layout) == (
        truth.name, truth.seed, truth.command, truth.action, truth.layout)
    assert again.labels.dtype == np.uint8 and again.flow.dtype == np.float32


def test_write_and_load_world(tmp_path):
    out = write_world(tmp_path / "world", n=2, seed=7, png=True, progress=False)
    world = load_world(out)
    assert world.names == ["scene_00000", "scene_00001"]
    scene, truth = generate_scene(scene_seed(7, 1), name="scene_00001")
    assert (out / "scene_00001.msgpack").read_bytes() == wire.encode_scene(scene)
    np.testing.assert_array_equal(world.truths[1].labels, truth.labels)
    assert world.manifest["scene_ids"][1] == wire.scene_id(wire.encode_scene(scene))
    assert {record["scene"] for record in world.qa} == set(world.names)
    for record in world.qa:
        check_answer(record, world.truths[world.names.index(record["scene"])])
    lines = (out / "qa.jsonl").read_text().splitlines()
    assert len(lines) == len(world.qa) and json.loads(lines[0])["task"] == "status"
    for name in world.names:
        assert Image.open(out / f"{name}_bev.png").size == (600, 600)
        assert Image.open(out / f"{name}_cameras.png").size == (3 * 352, 2 * 192)


def test_cli_arguments_and_command(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    add_world_arguments(parser)
    args = parser.parse_args(["--n", "1", "--seed", "3", "--out", str(tmp_path / "a"), "--quiet", "--width", "160",
                              "--height", "96"])
    assert run_world(args) == 0
    assert Image.open(io.BytesIO(load_world(tmp_path / "a").scenes[0].cameras[0].image)).size == (160, 96)
    assert world_command(["--n", "1", "--out", str(tmp_path / "b"), "--width", "5", "--quiet"]) == 2
    assert "camera width" in capsys.readouterr().err


def test_pictures(truths):
    scene, truth = generate_scene(2)
    bev = bev_image(truth.labels, truth.flow, truth.trajectory, scale=2)
    assert bev.shape == (400, 400, 3) and bev.dtype == np.uint8
    # The ego sits at the centre of the picture, on the road.
    road = CLASS_COLORS[wire.CLASSES.index("driveable_surface")]
    assert (np.abs(bev[190:210, 180:220].astype(int) - road).sum(axis=-1) < 80).mean() > 0.3
    sheet = contact_sheet(scene)
    assert sheet.shape == (384, 1056, 3)
    assert CLASS_COLORS.shape == (17, 3) and CLASS_COLORS.dtype == np.uint8


def agent_rows(*rows: tuple[float, ...]) -> np.ndarray:
    """Agents as ``DrivePI.agents`` gives them ([K, 11]) from (x, y, class, score[, vx, vy]); the box left zero."""
    agents = np.zeros((len(rows), 11), dtype=np.float32)
    for agent, row in zip(agents, rows):
        agent[:4], agent[9:] = row[:4], row[4:] or (0.0, 0.0)
    return agents


def test_a_caption_from_agent_centres_counts_neighbours_apart_and_states_their_velocity():
    """Two cars parked bumper to bumper make one group of the occupancy but two centres of the object head:
    the caption counts two, and a walker moves at its own velocity."""
    from drivepi.model.world.dataengine import describe_detections

    labels = np.full(wire.GRID_SHAPE, FREE_LABEL, dtype=np.uint8)
    flow = np.zeros((*wire.GRID_SHAPE, 2), dtype=np.float32)
    car, walker = wire.CLASSES.index("car"), wire.CLASSES.index("pedestrian")
    labels[110:132, 95:100, 2:5] = car  # 8.8 m of car along x: two cars touching
    labels[100:102, 120:122, 2:6] = walker  # 8 m to the left
    flow[100:102, 120:122, 2:6] = (1.2, 0.0)
    detections = agent_rows((6.4, -0.9, car, 0.9), (10.8, -0.9, car, 0.7), (0.4, 8.4, walker, 0.8, 1.2, 0.0),
                            (20.0, 20.0, car, 0.1))  # the last scores below the threshold
    objects, counts, cones, barriers = describe_detections(detections, labels, threshold=0.3)
    assert counts == {"car": 2, "pedestrian": 1} and not cones and not barriers
    assert [o.name for o in objects] == ["car", "pedestrian", "car"]  # nearest first
    assert objects[0].speed == 0.0 and objects[1].speed == 1.2 and objects[1].direction == "left"
    assert describe_occupancy(labels, flow)[1] == {"car": 1, "pedestrian": 1}  # the groups merge them


def test_a_few_stray_barrier_voxels_do_not_put_barriers_on_the_road():
    from drivepi.model.world.dataengine import BARRIER_MIN_VOXELS, static_hazards

    labels = np.full(wire.GRID_SHAPE, FREE_LABEL, dtype=np.uint8)
    labels[120, 80:83, 2] = wire.CLASSES.index("barrier")  # three voxels a predicted grid drew
    labels[100, 130, 1] = wire.CLASSES.index("traffic_cone")  # a cone is one or two voxels: one is enough
    assert static_hazards(labels) == (True, False)
    labels[120:125, 80:84, 2] = wire.CLASSES.index("barrier")  # a 2 m × 1.6 m run of barrier
    assert (labels == wire.CLASSES.index("barrier")).sum() >= BARRIER_MIN_VOXELS
    assert static_hazards(labels) == (True, True)
    assert describe_occupancy(labels, np.zeros((*wire.GRID_SHAPE, 2), np.float32))[2:] == (True, True)


def test_a_caption_counts_the_agents_its_centres_scores_add_up_to():
    """Counts are each class's scores summed and rounded: two half-sure cars are one car, a sure one is one, and
    centres below the naming threshold still count (a caption names only the agents it is sure of)."""
    from drivepi.model.world.dataengine import describe_detections, expected_counts

    car, truck = wire.CLASSES.index("car"), wire.CLASSES.index("truck")
    detections = agent_rows((5.0, 0.0, car, 0.95), (9.0, 3.0, car, 0.45), (15.0, -3.0, car, 0.5),
                            (-8.0, 0.0, truck, 0.3), (20.0, 9.0, truck, 0.1))
    assert expected_counts(detections).tolist() == [2, 0, 0, 0, 0, 0, 0, 0]  # cars 1.9; trucks 0.4
    labels = np.full(wire.GRID_SHAPE, FREE_LABEL, dtype=np.uint8)
    objects, counts, _, _ = describe_detections(detections, labels, 0.5)
    assert counts == {"car": 2} and [(o.name, o.distance) for o in objects] == [("car", 5.0), ("car", 15.3)]


def test_a_caption_states_each_agents_own_velocity_and_refuses_boxes_without_one():
    """A named agent moves at its own velocity (``DrivePI.agents``' last two columns): the car standing, the walker
    at 1.3 m/s; boxes without those columns are a clear error, not a caption of standing agents."""
    from drivepi.model.world.dataengine import describe_detections

    car, walker = wire.CLASSES.index("car"), wire.CLASSES.index("pedestrian")
    labels = np.full(wire.GRID_SHAPE, FREE_LABEL, dtype=np.uint8)
    detections = agent_rows((6.4, -0.9, car, 0.9), (0.4, 8.4, walker, 0.8, 1.1, 0.6))
    objects = describe_detections(detections, labels, threshold=0.5)[0]
    assert [(o.name, o.speed) for o in objects] == [("car", 0.0), ("pedestrian", 1.3)]
    with pytest.raises(ValueError, match=r"detections: want \[K, 11\]"):
        describe_detections(detections[:, :9], labels, threshold=0.5)
