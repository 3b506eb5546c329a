"""Voxel mIoU and geometric IoU of semantic occupancy, as in Occ3D / the CVPR 2023 occupancy challenge.

Source: Occ3D-nuScenes ``Metric_mIoU`` (``hist_info`` / ``per_class_iu``, also SparseOcc
``loaders/old_metrics.py``): a confusion matrix over all 17 labels is accumulated over the dataset,
restricted to a visibility mask when one is given (Occ3D's ``mask_camera``);
IoU_c = TP_c / (TP_c + FP_c + FN_c) and mIoU is the NaN-mean over the 16 non-free classes, a class in
neither the ground truth nor the prediction being NaN and so skipped. The geometric IoU (occupied
vs free, the SSC "IoU") comes from the same matrix. Values are reported ×100.

Example::

    acc = VoxelIoUAccumulator()
    acc.update(pred_labels, gt_labels, mask=visible)   # uint8 [200, 200, 16], bool mask
    acc.compute()["mIoU"]
"""

from __future__ import annotations

import math

import numpy as np

from drivepi.clients.wire import CLASSES, FREE_LABEL

from .common import nanmean

NUM_LABELS = len(CLASSES)  # 17, free included


def confusion_matrix(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Counts [17, 17] int64, rows = ground truth, columns = prediction, over the voxels in ``mask``."""
    if pred.shape != gt.shape or (mask is not None and mask.shape != gt.shape):
        raise ValueError(f"pred, gt and mask must share a shape, got {pred.shape}, {gt.shape}")
    gt_flat = np.asarray(gt).reshape(-1).astype(np.int64)  # [N]
    pred_flat = np.asarray(pred).reshape(-1).astype(np.int64)  # [N]
    if mask is not None:
        keep = np.asarray(mask, dtype=bool).reshape(-1)
        gt_flat, pred_flat = gt_flat[keep], pred_flat[keep]
    if gt_flat.size and max(gt_flat.max(), pred_flat.max()) >= NUM_LABELS:
        raise ValueError(f"labels must lie in 0…{NUM_LABELS - 1}")
    counts = np.bincount(gt_flat * NUM_LABELS + pred_flat, minlength=NUM_LABELS * NUM_LABELS)
    return counts.reshape(NUM_LABELS, NUM_LABELS)  # [gt, pred]


def iou_from_confusion(confusion: np.ndarray) -> np.ndarray:
    """Per-label IoU (fraction) [17] from a confusion matrix; NaN where a label is in neither side."""
    tp = np.diag(confusion).astype(np.float64)
    union = confusion.sum(axis=0) + confusion.sum(axis=1) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        return tp / union


def geometric_iou(confusion: np.ndarray) -> float:
    """Occupied-vs-free IoU (fraction) from a confusion matrix; NaN when nothing is occupied anywhere."""
    occupied_gt = confusion[:FREE_LABEL].sum()  # rows: ground truth occupied
    occupied_pred = confusion[:, :FREE_LABEL].sum()
    both = confusion[:FREE_LABEL, :FREE_LABEL].sum()
    union = occupied_gt + occupied_pred - both
    return float(both / union) if union else math.nan


class VoxelIoUAccumulator:
    """Dataset-level voxel mIoU, geometric IoU and per-class IoU (×100) from a running confusion matrix.

    Example::

        acc = VoxelIoUAccumulator()
        acc.update(pred, gt)
        acc.compute()    # {"mIoU": 38.1, "IoU_geo": 71.0, "IoU/car": 44.2, ...}
    """

    def __init__(self) -> None:
        self.confusion = np.zeros((NUM_LABELS, NUM_LABELS), dtype=np.int64)

    def update(self, pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Add one scene: label grids [X, Y, Z] (free = 16), optional bool visibility mask [X, Y, Z]."""
        self.confusion += confusion_matrix(pred, gt, mask)

    def compute(self) -> dict[str, float]:
        iou = iou_from_confusion(self.confusion)[:FREE_LABEL]  # [16] the non-free classes
        out = {"mIoU": 100.0 * nanmean(iou), "IoU_geo": 100.0 * geometric_iou(self.confusion)}
        for c in range(FREE_LABEL):
            out[f"IoU/{CLASSES[c]}"] = 100.0 * float(iou[c])
        return out


def voxel_miou(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> dict[str, float]:
    """mIoU, geometric IoU and per-class IoU (×100) of a single scene; see :class:`VoxelIoUAccumulator`."""
    accumulator = VoxelIoUAccumulator()
    accumulator.update(pred, gt, mask)
    return accumulator.compute()
