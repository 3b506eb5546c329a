"""Metrics on hand-built cases whose answers are known (model/metrics)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivepi.clients.wire import CLASSES, FREE_LABEL, GRID_SHAPE
from drivepi.model.metrics import (
    PlanningAccumulator,
    QAAccumulator,
    RayIoUAccumulator,
    action_accuracy,
    bev_obstacles_from_boxes,
    bev_obstacles_from_occupancy,
    box_collisions,
    cast_rays,
    class_accuracy,
    exact_match_accuracy,
    flow_error,
    lidar_ray_directions,
    normalize_answer,
    occ_score,
    planning_metrics,
    ray_iou,
    status_accuracy,
    trajectory_l2,
    voxel_miou,
    waypoint_headings,
)
from drivepi.model.prompts import format_class, format_trajectory

CAR, TRUCK, BUS, MANMADE, ROAD = (CLASSES.index(n) for n in ("car", "truck", "bus", "manmade", "driveable_surface"))
# The centre of voxel (100, 100, 3): x = -40 + 100.5·0.4, z = -1 + 3.5·0.4.
ORIGIN = np.array([[0.2, 0.2, 0.4]])
ALONG_X = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
AROUND = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])


def empty_grid() -> np.ndarray:
    return np.full(GRID_SHAPE, FREE_LABEL, dtype=np.uint8)


def walls(front: int | None = None, back: int | None = None, front_at: int = 150, back_at: int = 50) -> np.ndarray:
    """Planes of voxels across the grid at i = front_at (ahead) and i = back_at (behind)."""
    grid = empty_grid()
    if front is not None:
        grid[front_at] = front
    if back is not None:
        grid[back_at] = back
    return grid


def street_scene(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A road, buildings at the edges and moving cars and pedestrians; labels and flow."""
    rng = np.random.default_rng(seed)
    labels = empty_grid()
    labels[:, :, 0:2] = ROAD
    labels[:4], labels[-4:], labels[:, :4], labels[:, -4:] = MANMADE, MANMADE, MANMADE, MANMADE
    flow = np.zeros((*GRID_SHAPE, 2), dtype=np.float32)
    for _ in range(30):
        i, j = rng.integers(20, 170, size=2)
        if abs(i - 100) < 15 and abs(j - 100) < 15:
            continue  # keep the LiDAR origin clear
        kind = CAR if rng.random() < 0.7 else CLASSES.index("pedestrian")
        labels[i : i + 10, j : j + 5, 2:6] = kind
        flow[i : i + 10, j : j + 5, 2:6] = rng.normal(size=2)
    return labels, flow


# ---------------------------------------------------------------------------------------------- rays


def test_lidar_pattern_is_sparseoccs() -> None:
    directions = lidar_ray_directions()
    assert directions.shape == (39 * 360, 3)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0)
    pitch = np.degrees(np.arcsin(directions[:, 2]))
    assert pitch.min() == pytest.approx(-45.0) and 12.0 < pitch.max() < 12.6


def test_cast_depth_is_where_the_ray_leaves_the_hit_voxel() -> None:
    grid = walls(front=MANMADE)  # voxel 150 spans x ∈ [20.0, 20.4)
    directions = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 0, 1.0]])
    (hits,) = cast_rays([grid], ORIGIN, directions)
    np.testing.assert_array_equal(hits.labels, [MANMADE, FREE_LABEL, FREE_LABEL])
    # Hit: leaves voxel 150 at x = 20.4; misses: leave the grid at x = -40 and z = 5.4.
    np.testing.assert_allclose(hits.depths, [20.2, 40.2, 5.0])
    np.testing.assert_array_equal(hits.voxels, [[150, 100, 3], [0, 100, 3], [100, 100, 15]])


def test_cast_marches_several_grids_and_origins_at_once() -> None:
    near, far = walls(front=CAR, front_at=120), walls(front=CAR, front_at=180)
    origins = np.vstack([ORIGIN, ORIGIN + [4.0, 0.0, 0.0]])
    hits_near, hits_far = cast_rays([near, far], origins, np.array([[1.0, 0, 0]]))
    np.testing.assert_allclose(hits_near.depths, [8.2, 4.2])  # voxel 120 ends at x = 8.4
    np.testing.assert_allclose(hits_far.depths, [32.2, 28.2])  # voxel 180 ends at x = 32.4


def test_origin_outside_the_grid_is_refused() -> None:
    with pytest.raises(ValueError, match="inside the grid"):
        cast_rays([empty_grid()], np.array([[45.0, 0.0, 1.0]]), ALONG_X)


def test_perfect_prediction_scores_100_and_zero_velocity_error() -> None:
    labels, flow = street_scene()
    result = ray_iou(labels, labels.copy(), pred_flow=flow, gt_flow=flow.copy())  # default: SparseOcc's rays
    for key in ("RayIoU", "RayIoU@1", "RayIoU@2", "RayIoU@4", "OccScore"):
        assert result[key] == pytest.approx(100.0), key
    assert result["mAVE"] == pytest.approx(0.0)
    assert result["RayIoU/car"] == pytest.approx(100.0) and math.isnan(result["RayIoU/bus"])
    assert result["num_rays"] > 5000


@pytest.mark.parametrize("shift", [1, 3, 6, 12])
def test_a_shift_along_the_ray_is_a_hit_only_above_its_length(shift: int) -> None:
    gt = walls(front=CAR, back=CAR)
    pred = walls(front=CAR, back=CAR, front_at=150 + shift, back_at=50 - shift)
    result = ray_iou(pred, gt, ORIGIN, directions=ALONG_X)
    error = shift * 0.4  # metres, the same on both rays
    for threshold in (1, 2, 4):
        assert result[f"RayIoU@{threshold}"] == pytest.approx(100.0 if error < threshold else 0.0)


def test_one_wrong_class_has_a_known_iou() -> None:
    gt = walls(front=CAR, back=TRUCK)
    pred = walls(front=CAR, back=BUS)
    result = ray_iou(pred, gt, ORIGIN, directions=ALONG_X)
    # car: 1 TP → 1; truck: missed → 0; bus: predicted but absent → 0 (counted, as in SparseOcc).
    assert result["RayIoU/car"] == pytest.approx(100.0)
    assert result["RayIoU/truck"] == 0.0 and result["RayIoU/bus"] == 0.0
    assert math.isnan(result["RayIoU/trailer"])
    assert result["RayIoU"] == pytest.approx(100.0 / 3)


def test_only_rays_that_hit_in_the_ground_truth_are_scored() -> None:
    gt = walls(front=CAR)
    pred = walls(front=CAR, back=TRUCK)  # the backward ray is free in the ground truth: not scored
    result = ray_iou(pred, gt, ORIGIN, directions=ALONG_X)
    assert result["RayIoU"] == pytest.approx(100.0) and result["num_rays"] == 1


def test_empty_prediction_scores_zero() -> None:
    result = ray_iou(empty_grid(), walls(front=CAR, back=TRUCK), ORIGIN, directions=ALONG_X)
    assert result["RayIoU"] == 0.0


def test_counts_accumulate_over_the_dataset() -> None:
    accumulator = RayIoUAccumulator(directions=AROUND)
    box = empty_grid()
    box[150], box[50], box[:, 150], box[:, 50] = CAR, CAR, CAR, CAR
    accumulator.update(box, box, ORIGIN)  # 4 TP
    accumulator.update(walls(front=CAR), box, ORIGIN)  # 1 TP, 3 missed
    # (4 + 1) / (8 + 5 − 5) = 62.5, not the mean of the scenes' IoUs (100 and 25).
    assert accumulator.compute()["RayIoU"] == pytest.approx(62.5)


def test_mave_and_occscore_from_a_known_velocity_error() -> None:
    gt, pred = walls(front=CAR, back=MANMADE), walls(front=CAR, back=MANMADE)
    gt_flow = np.zeros((*GRID_SHAPE, 2), dtype=np.float32)
    gt_flow[150] = (1.0, 0.0)
    pred_flow = np.zeros_like(gt_flow)
    pred_flow[150] = (1.3, 0.4)  # error 0.5 m/s on the car
    pred_flow[50] = (9.0, 9.0)  # manmade is static: its flow is not scored
    result = ray_iou(pred, gt, ORIGIN, pred_flow, gt_flow, directions=ALONG_X)
    assert result["mAVE"] == pytest.approx(0.5) and result["AVE/car"] == pytest.approx(0.5)
    assert result["OccScore"] == pytest.approx(100 * (0.9 * 1.0 + 0.1 * 0.5))


def test_mave_counts_only_true_positives_at_two_metres() -> None:
    gt = walls(front=CAR)
    pred = walls(front=CAR, front_at=156)  # 2.4 m too far: no true positive at 2 m
    flow = np.ones((*GRID_SHAPE, 2), dtype=np.float32)
    result = ray_iou(pred, gt, ORIGIN, flow, flow, directions=ALONG_X)
    assert math.isnan(result["mAVE"]) and math.isnan(result["OccScore"])
    assert result["RayIoU@4"] == pytest.approx(100.0)


def test_occ_score_formula() -> None:
    assert occ_score(40.0, 0.5) == pytest.approx(100 * (0.9 * 0.4 + 0.1 * 0.5))
    assert occ_score(40.0, 1.7) == pytest.approx(36.0)  # the flow term is floored at 0


def test_flows_come_in_pairs() -> None:
    with pytest.raises(ValueError, match="both"):
        ray_iou(empty_grid(), empty_grid(), pred_flow=np.zeros((*GRID_SHAPE, 2)))


# ---------------------------------------------------------------------------------------------- voxels


def test_voxel_miou_known_values() -> None:
    gt, pred = empty_grid(), empty_grid()
    gt[100:110, 100, 3] = CAR
    pred[100:105, 100, 3], pred[105:110, 100, 3] = CAR, TRUCK
    result = voxel_miou(pred, gt)
    # car 5 / (10 + 5 − 5) = 0.5; truck 0 / 5 = 0; the other classes are absent and skipped.
    assert result["IoU/car"] == pytest.approx(50.0) and result["IoU/truck"] == 0.0
    assert result["mIoU"] == pytest.approx(25.0) and result["IoU_geo"] == pytest.approx(100.0)
    mask = np.zeros(GRID_SHAPE, dtype=bool)
    mask[100:105] = True  # only the correctly labelled voxels are visible
    assert voxel_miou(pred, gt, mask)["mIoU"] == pytest.approx(100.0)
    assert voxel_miou(gt, gt)["mIoU"] == pytest.approx(100.0)


# ---------------------------------------------------------------------------------------------- planning

STRAIGHT = np.array([[2.0 * (t + 1), 0.0] for t in range(6)])  # 4 m/s along x


def test_l2_both_protocols() -> None:
    pred = STRAIGHT + np.array([[0.0, 0.5 * (t + 1)] for t in range(6)])  # errors 0.5, 1.0, … 3.0 m
    result = planning_metrics(pred, STRAIGHT)
    assert result["L2@1s"] == pytest.approx(0.75)  # mean(0.5, 1.0)
    assert result["L2@2s"] == pytest.approx(1.25)  # mean(0.5 … 2.0)
    assert result["L2@3s"] == pytest.approx(1.75)
    assert result["L2_avg"] == pytest.approx(1.25)
    assert (result["UniAD/L2@1s"], result["UniAD/L2@2s"], result["UniAD/L2@3s"]) == pytest.approx((1.0, 2.0, 3.0))
    assert "Collision@1s" not in result  # no obstacle map given


def test_driving_through_a_box_collides_and_beside_it_does_not() -> None:
    obstacles = bev_obstacles_from_boxes(np.array([[10.0, 0.0]]), np.array([[4.0, 2.0]]), np.array([0.0]))
    # The ego box spans [x − 1.542, x + 2.542] along the road: it reaches the box x ∈ [8, 12] from x = 6.
    np.testing.assert_array_equal(box_collisions(STRAIGHT, obstacles), [False, False, True, True, True, True])
    beside = STRAIGHT + [0.0, 5.0]
    assert not box_collisions(beside, obstacles).any()
    result = planning_metrics(STRAIGHT, beside, obstacles)
    assert result["Collision@1s"] == 0.0
    assert result["Collision@2s"] == pytest.approx(50.0)  # 2 of the 4 steps up to 2 s
    assert result["Collision@3s"] == pytest.approx(400.0 / 6)
    assert result["UniAD/Collision@2s"] == pytest.approx(100.0)
    # ST-P3: steps where the logged trajectory collides as well are not counted.
    assert planning_metrics(STRAIGHT, STRAIGHT, obstacles)["Collision@3s"] == 0.0


def test_the_ego_box_turns_with_the_trajectory() -> None:
    north = np.array([[0.0, 2.0 * (t + 1)] for t in range(6)])  # driving along +y
    np.testing.assert_allclose(waypoint_headings(north), math.pi / 2)
    obstacles = np.zeros((200, 200), dtype=bool)
    obstacles[104, 112] = True  # the cell x ∈ [2.0, 2.5), y ∈ [6.0, 6.5)
    # Heading +y the box spans x ∈ [−0.925, 0.925]; an unrotated one would reach x = 2.54.
    assert not box_collisions(north, obstacles).any()
    assert box_collisions(north + [1.5, 0.0], obstacles).any()


def test_headings_hold_when_standing_still() -> None:
    waypoints = np.array([[1.0, 1.0], [1.0, 1.0], [1.0, 2.0], [1.0, 2.01], [0.0, 2.01], [0.0, 2.01]])
    np.testing.assert_allclose(waypoint_headings(waypoints), [math.pi / 4, math.pi / 4, math.pi / 2, math.pi / 2, math.pi, math.pi])


def test_bev_map_from_occupancy_matches_the_box() -> None:
    labels = empty_grid()
    labels[100:110, 95:100, 2:5] = CAR  # x ∈ [0, 4), y ∈ [−2, 0)
    labels[:, :, 0] = ROAD  # static: not an obstacle
    from_voxels = bev_obstacles_from_occupancy(labels)
    from_box = bev_obstacles_from_boxes(np.array([[2.0, -1.0]]), np.array([[4.0, 2.0]]), np.array([0.0]))
    np.testing.assert_array_equal(from_voxels, from_box)
    assert from_voxels.sum() == 8 * 4


def test_planning_accumulator_averages_samples() -> None:
    accumulator = PlanningAccumulator()
    accumulator.update(STRAIGHT, STRAIGHT)
    accumulator.update(np.stack([STRAIGHT + [0.0, 2.0]] * 3), np.stack([STRAIGHT] * 3))
    result = accumulator.compute()
    assert result["L2@3s"] == pytest.approx(1.5) and result["num_samples"] == 4


# ---------------------------------------------------------------------------------------------- QA


def test_status_accuracy() -> None:
    assert status_accuracy(["Yes.", "No.", "maybe", "yes"], [True, "Yes.", False, "Yes."]) == pytest.approx(50.0)


def test_class_accuracy_and_flow_error() -> None:
    references = [format_class(CAR, 1.0, 0.0), format_class(TRUCK, 0.0, 2.0), "free", format_class(CAR, 0.0, 0.0)]
    predictions = [
        format_class(CAR, 1.3, 0.4),  # right class, 0.5 m/s off
        format_class(BUS, 0.0, 2.0),  # wrong class: no flow error counted
        "free",
        "a car going fast",  # unparseable: wrong
    ]
    assert class_accuracy(predictions, references) == pytest.approx(50.0)
    assert flow_error(predictions, references) == pytest.approx(0.5)
    assert math.isnan(flow_error(["free"], ["free"]))


def test_action_accuracy() -> None:
    assert action_accuracy(["Turn left.", "Stop.", "Go straight", "Accelerate."], ["Turn left.", 3, 1, 0]) == pytest.approx(50.0)


def test_trajectory_l2_from_text() -> None:
    truth = format_trajectory([(2.0, 0.0)] * 6)  # cumulative (2, 0) … (12, 0)
    drifting = format_trajectory([(2.0, 0.5)] * 6)  # cumulative y error 0.5 … 3.0
    result = trajectory_l2([drifting, "I would rather not say."], [truth, STRAIGHT])
    # The unparseable answer stands still: errors 2, 4, … 12 m.
    assert result["UniAD/L2@3s"] == pytest.approx((3.0 + 12.0) / 2)
    assert result["L2@1s"] == pytest.approx((0.75 + 3.0) / 2)
    assert result["parsed"] == pytest.approx(50.0)


def test_exact_match_normalises_like_vqa() -> None:
    assert normalize_answer("  Two cars. ") == "2 cars"
    assert exact_match_accuracy(["Two.", "The car", "cars", "Yes"], ["2", "car", "car", "no"]) == pytest.approx(50.0)


def test_bad_reference_is_a_data_error() -> None:
    with pytest.raises(ValueError, match="reference 0"):
        status_accuracy(["Yes."], ["perhaps"])


def test_qa_accumulator_scores_each_task() -> None:
    accumulator = QAAccumulator()
    accumulator.update("status", "Yes.", True)
    accumulator.update("status", "No.", True)
    accumulator.update("action", "Turn right.", "Turn right.")
    accumulator.update("exact", "three", "3")
    result = accumulator.compute()
    assert result["status_accuracy"] == pytest.approx(50.0) and result["num/status"] == 2
    assert result["action_accuracy"] == 100.0 and result["exact_match"] == 100.0
    assert "class_accuracy" not in result
    with pytest.raises(ValueError, match="task"):
        accumulator.update("weather", "", "")


def test_caption_facts_are_checked_against_every_agent() -> None:
    from drivepi.model.metrics.qa import CAPTION_FACT_KINDS, caption_facts, caption_scores
    from drivepi.model.world.dataengine import Caption, CaptionObject, format_caption

    truth = Caption(5.0, "straight", 0, (CaptionObject("car", 10.0, "ahead", 3.0), CaptionObject("pedestrian", 4.0, "left")),
                    {"car": 1, "pedestrian": 1}, cones=True)
    stated = Caption(5.3, "straight", 1, (CaptionObject("car", 11.5, "ahead-left", 2.0), CaptionObject("car", 4.0, "left")),
                     {"car": 2, "pedestrian": 1}, cones=True)
    # speed ok, layout ok, action wrong; the first car is there, the second is the pedestrian; car count wrong.
    assert caption_facts(stated, truth) == [True, True, False, True, False, False, True, True, True]
    scores = caption_scores([format_caption(stated), "gibberish"], [truth, truth])
    assert scores["caption/parsed"] == 50.0 and scores["caption/facts"] == pytest.approx(100 * 6 / 9)
    # by kind: the action is wrong, one of two named agents and one of two counts; the kinds' shares sum to 100.
    assert scores["caption/facts/action"] == 0.0 and scores["caption/facts/objects"] == 50.0
    assert scores["caption/facts/counts"] == 50.0 and scores["caption/facts/cones"] == 100.0
    assert scores["caption/share/objects"] == pytest.approx(100 * 2 / 9)
    assert sum(scores[f"caption/share/{kind}"] for kind in CAPTION_FACT_KINDS) == pytest.approx(100)


def test_text_vs_head_agreement() -> None:
    from drivepi.model.metrics.qa import agreement

    assert agreement("status", ["Yes.", "No.", "?"], ["Yes.", "Yes.", "No."]) == pytest.approx(100 / 3)
    assert agreement("class", ["{label: car}, {vx: 1.00, vy: 0.00}", "free"],
                     ["{label: car}, {vx: 1.20, vy: 0.00}", "{label: bus}, {vx: 0.00, vy: 0.00}"]) == 50.0
    # flow: only answers naming the heads' object count; 1.00 vs 1.20 m/s disagrees.
    assert agreement("flow", ["{label: car}, {vx: 1.00, vy: 0.00}", "free"],
                     ["{label: car}, {vx: 1.20, vy: 0.00}", "free"]) == 0.0
    plan = "Future 6-frame trajectory: [(1.00, 0.00), (1.00, 0.00), (1.00, 0.00), (1.00, 0.00), (1.00, 0.00), (1.00, 0.00)]"
    near = plan.replace("(1.00, 0.00)]", "(1.03, 0.00)]")
    far = plan.replace("(1.00, 0.00), (1.00, 0.00)]", "(1.05, 0.00), (1.05, 0.00)]")
    assert agreement("trajectory", [plan, near, far, "Go straight."], [plan] * 4) == 50.0
    assert agreement("action", ["Turn left.", "Stop."], ["Turn left.", "Go straight."]) == 50.0


def test_lidar_consistency_is_perfect_on_the_truth_and_sees_what_is_missing() -> None:
    from drivepi.model.metrics.consistency import lidar_consistency
    from drivepi.model.world import generate_scene

    scene, truth = generate_scene(5)
    origin = tuple(truth.lidar_origins[0])
    exact = lidar_consistency(truth.labels, scene.lidar_points, origin)
    assert exact["recall"] == 100.0 and exact["violation"] == 0.0 and exact["returns"] > 1000
    empty = lidar_consistency(np.full_like(truth.labels, FREE_LABEL), scene.lidar_points, origin)
    assert empty["recall"] == 0.0
    invented = truth.labels.copy()
    invented[95:105, 60:70, 4:8] = 0  # a car where the LiDAR looked through free space
    figures = lidar_consistency(invented, scene.lidar_points, origin)
    assert figures["recall"] == 100.0 and figures["violation"] > 0.0


def test_agent_check_is_perfect_on_the_truth_and_sees_phantoms_and_misses() -> None:
    from drivepi.clients.wire import CLASSES
    from drivepi.model.metrics.objects import agent_check
    from drivepi.model.world import generate_scene

    scene, truth = generate_scene(5)
    names = [CLASSES[label] for label in truth.box_labels]
    exact = agent_check(truth.labels, truth.boxes, names, scene.lidar_points)
    assert (exact["found"], exact["named"], exact["phantoms"]) == (100.0, 100.0, 0.0) and exact["boxes"] >= 10
    # A car drawn where no agent stands is a phantom; the nearest checked agent's voxels made free is a miss.
    planted = truth.labels.copy()
    free_cells = [(i, j) for i in range(20, 180, 8) for j in range(20, 180, 8)
                  if not in_any_box(truth.boxes, i, j)]
    i, j = free_cells[len(free_cells) // 2]
    planted[i : i + 4, j : j + 2, 3:6] = CLASSES.index("car")
    assert agent_check(planted, truth.boxes, names, scene.lidar_points)["phantom_agents"] == 1
    nearest = int(np.argmin(np.linalg.norm(truth.boxes[:, :2], axis=1)))
    erased = truth.labels.copy()
    erased[truth.labels == truth.labels[tuple(voxel_of(truth.boxes[nearest, :3]))]] = FREE_LABEL
    missed = agent_check(erased, truth.boxes, names, scene.lidar_points)
    assert missed["found_boxes"] < exact["found_boxes"]
    renamed = np.where(truth.labels == CLASSES.index("car"), CLASSES.index("truck"), truth.labels)
    assert agent_check(renamed, truth.boxes, names, scene.lidar_points)["named"] < 100.0


def in_any_box(boxes: np.ndarray, i: int, j: int, margin: float = 3.0) -> bool:
    from drivepi.clients.wire import RANGE_MIN, VOXEL_SIZE

    x, y = RANGE_MIN[0] + VOXEL_SIZE * (i + 2), RANGE_MIN[1] + VOXEL_SIZE * (j + 1)
    return bool((np.hypot(boxes[:, 0] - x, boxes[:, 1] - y) < np.hypot(boxes[:, 3], boxes[:, 4]) / 2 + margin).any())


def voxel_of(point: np.ndarray) -> np.ndarray:
    from drivepi.clients.wire import RANGE_MIN, VOXEL_SIZE

    return np.floor((point - np.asarray(RANGE_MIN)) / VOXEL_SIZE).astype(int)


def test_near_returns_marks_the_voxels_the_lidar_touched_and_their_neighbours() -> None:
    from drivepi.clients.wire import RANGE_MIN, VOXEL_SIZE
    from drivepi.model.metrics.consistency import near_returns

    centre = np.asarray(RANGE_MIN) + VOXEL_SIZE * (np.array([120, 80, 5]) + 0.5)
    points = np.array([[*centre, 10.0, 0.0], [500.0, 0.0, 0.0, 10.0, 0.0]])  # the second lies beyond the grid
    near = near_returns(points)
    assert near.sum() == 27 and near[119:122, 79:82, 4:7].all()
    assert near_returns(np.zeros((0, 5))).sum() == 0


def test_object_matches_counts_each_box_once_by_class_and_distance() -> None:
    from drivepi.model.metrics.objects import object_matches, object_percentages

    boxes = np.array([[10.0, 0.0], [13.0, 0.0], [-5.0, 5.0]])
    box_labels = np.array([0, 0, 7])  # two cars, a pedestrian
    objects = np.array([[10.5, 0.0, 0, 0.9],   # the first car
                        [10.0, 0.4, 0, 0.8],   # the same car again: no second box within 2 m
                        [-5.0, 5.5, 1, 0.7],   # a truck where the pedestrian is: wrong class
                        [30.0, 0.0, 0, 0.1]])  # below the threshold: not stated
    found = object_matches(objects, boxes, box_labels, threshold=0.3)
    assert found == {"object_boxes": 3.0, "objects_found": 3.0, "objects_matched": 1.0, "count_classes": 3.0,
                     "counts_right": 1.0}  # cars 2 = 2; trucks 1 ≠ 0, pedestrians 0 ≠ 1
    shares = object_percentages(found)
    assert shares["recall"] == pytest.approx(100 / 3) and shares["precision"] == pytest.approx(100 / 3)
    perfect = object_matches(np.array([[*b, c, 1.0] for b, c in zip(boxes, box_labels)]), boxes, box_labels, 0.3)
    assert object_percentages(perfect) == {"recall": 100.0, "precision": 100.0, "counts": 100.0}
