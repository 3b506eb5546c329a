"""The paper's evaluation metrics, numpy only, each module naming its source.

- ``ray``: RayIoU@1/2/4 m (SparseOcc), occupancy-flow mAVE and OccScore (OccNet CVPR'24 challenge);
- ``voxel``: voxel mIoU and geometric IoU (Occ3D);
- ``planning``: L2 and collision rate at 1/2/3 s, ST-P3/VAD (horizon-averaged) and UniAD (at-step);
- ``qa``: accuracies and errors of the text answers (status, class, flow, action, trajectory, exact match).

Conventions: IoUs, accuracies and collision rates in percent (×100); mAVE and flow errors in m/s;
L2 in metres; OccScore ×100. Each metric has a pure function for one sample and an accumulator
(``update`` per sample, ``compute() -> dict[str, float]``) for a dataset.

Example::

    from drivepi.model.metrics import RayIoUAccumulator
    acc = RayIoUAccumulator()
    acc.update(pred_labels, gt_labels, pred_flow=pred_flow, gt_flow=gt_flow)
    print(acc.compute()["OccScore"])
"""

from .planning import (
    PlanningAccumulator,
    bev_obstacles_from_boxes,
    bev_obstacles_from_occupancy,
    box_collisions,
    collision_flags,
    l2_per_step,
    planning_metrics,
    waypoint_headings,
)
from .qa import (
    QAAccumulator,
    action_accuracy,
    class_accuracy,
    exact_match_accuracy,
    flow_error,
    normalize_answer,
    status_accuracy,
    text_waypoints,
    trajectory_l2,
)
from .ray import RayHits, RayIoUAccumulator, cast_rays, lidar_ray_directions, occ_score, ray_iou
from .voxel import VoxelIoUAccumulator, confusion_matrix, voxel_miou

__all__ = [
    "PlanningAccumulator", "QAAccumulator", "RayHits", "RayIoUAccumulator", "VoxelIoUAccumulator",
    "action_accuracy", "bev_obstacles_from_boxes", "bev_obstacles_from_occupancy", "box_collisions",
    "cast_rays", "class_accuracy", "collision_flags", "confusion_matrix", "exact_match_accuracy",
    "flow_error", "l2_per_step", "lidar_ray_directions", "normalize_answer", "occ_score",
    "planning_metrics", "ray_iou", "status_accuracy", "text_waypoints", "trajectory_l2",
    "voxel_miou", "waypoint_headings",
]
