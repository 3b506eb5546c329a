"""Training losses: closed forms on hand-built cases, references, ignore handling, gradients."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from drivepi.model.losses import (
    action_loss,
    flow_loss,
    focal_loss,
    geo_scal_loss,
    lm_loss,
    lovasz_softmax_loss,
    occupancy_loss,
    sem_scal_loss,
    total_loss,
)

C, FREE = 17, 16


def _random_case(seed: int = 0, shape: tuple[int, ...] = (2, 6, 5, 3)) -> tuple[torch.Tensor, torch.Tensor]:
    """Random logits [B, X, Y, Z, C] and labels with a few ignored voxels."""
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(*shape, C, generator=g) * 2
    target = torch.randint(0, C, shape, generator=g)
    target[torch.rand(shape, generator=g) < 0.1] = 255
    return logits, target


def _perfect_logits(target: torch.Tensor) -> torch.Tensor:
    return F.one_hot(target, C).float() * 30.0  # (…, C): p_target ≈ 1


def _lovasz_reference(probs: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Per-class loop from the definition (Berman et al. 2018): each Jaccard set function computed anew."""
    losses = []
    for c in range(probs.shape[1]):
        fg = (labels == c).float()
        if fg.sum() == 0:
            continue
        errors = (fg - probs[:, c]).abs()
        errors_sorted, order = torch.sort(errors, descending=True)
        fg_sorted = fg[order]
        jaccard = torch.empty_like(errors_sorted)
        for i in range(len(fg_sorted)):  # Jaccard loss when the i+1 largest errors are the mistakes
            mistakes = torch.zeros_like(fg)
            mistakes[order[: i + 1]] = 1.0
            kept = (fg * (1 - mistakes)).sum()  # |fg \ m|
            union = ((mistakes + fg) > 0).float().sum()  # |fg ∪ m|
            jaccard[i] = 1 - kept / union
        grad = torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]])
        losses.append((errors_sorted * grad).sum())
    return torch.stack(losses).mean()


# --- focal ----------------------------------------------------------------------------------------


def test_perfect_prediction_gives_near_zero_occupancy_terms() -> None:
    _, target = _random_case()
    target[target == 255] = FREE
    terms = occupancy_loss(_perfect_logits(target), target)
    for name in ("focal", "geo_scal", "sem_scal", "lovasz", "occ"):
        assert terms[name].item() == pytest.approx(0.0, abs=1e-5), name


def test_uniform_logits_focal_closed_form() -> None:
    target = torch.tensor([[[[0, 5, FREE]]]])  # (1, 1, 1, 3)
    logits = torch.zeros(1, 1, 1, 3, C)
    expected = (1 - 1 / C) ** 2 * math.log(C)
    assert focal_loss(logits, target).item() == pytest.approx(expected, rel=1e-6)
    # gamma = 0 is plain cross-entropy; alpha scales each voxel by its class weight, mean over voxels.
    assert focal_loss(logits, target, gamma=0.0).item() == pytest.approx(math.log(C), rel=1e-6)
    alpha = torch.ones(C)
    alpha[5] = 4.0
    assert focal_loss(logits, target, alpha=alpha).item() == pytest.approx(expected * 6 / 3, rel=1e-6)


def test_focal_matches_naive_formula() -> None:
    logits, target = _random_case(1)
    valid = target != 255
    log_p = F.log_softmax(logits[valid], -1).gather(1, target[valid][:, None]).squeeze(1)
    expected = (-((1 - log_p.exp()) ** 2) * log_p).mean()
    assert focal_loss(logits, target).item() == pytest.approx(expected.item(), rel=1e-5)


# --- scene-class affinity -------------------------------------------------------------------------


def test_geo_scal_closed_form_on_uniform_logits() -> None:
    # One occupied, one free voxel, every class at 1/17: precision 1/2, recall 16/17, specificity 1/17.
    target = torch.tensor([[[[3, FREE]]]])
    logits = torch.zeros(1, 1, 1, 2, C)
    expected = math.log(2) + math.log(17 / 16) + math.log(17)
    assert geo_scal_loss(logits, target).item() == pytest.approx(expected, rel=1e-5)


def test_scal_losses_lower_for_correct_than_wrong_predictions() -> None:
    _, target = _random_case(2)
    right = _perfect_logits(target.clamp(max=FREE)) * 0.1
    wrong = _perfect_logits((target.clamp(max=FREE) + 1) % C) * 0.1
    assert geo_scal_loss(right, target) < geo_scal_loss(wrong, target)
    assert sem_scal_loss(right, target) < sem_scal_loss(wrong, target)


def test_sem_scal_matches_per_class_loop() -> None:
    logits, target = _random_case(3)
    valid = target != 255
    probs, labels = logits[valid].softmax(-1), target[valid]
    per_class = []
    for c in range(C):
        y = (labels == c).float()
        if y.sum() == 0:
            continue
        p = probs[:, c]
        hit = (p * y).sum()
        spec = ((1 - p) * (1 - y)).sum() / (1 - y).sum()
        per_class.append(-torch.log(hit / p.sum()) - torch.log(hit / y.sum()) - torch.log(spec))
    expected = torch.stack(per_class).mean()
    assert sem_scal_loss(logits, target).item() == pytest.approx(expected.item(), rel=1e-5)


def test_scal_losses_finite_when_a_side_is_empty() -> None:
    # All free: geo recall and the occupied classes are undefined and must be skipped, not NaN.
    target = torch.full((1, 2, 2, 2), FREE)
    logits = torch.randn(1, 2, 2, 2, C, requires_grad=True)
    total = geo_scal_loss(logits, target) + sem_scal_loss(logits, target)
    total.backward()
    assert torch.isfinite(total) and torch.isfinite(logits.grad).all()


# --- Lovász ---------------------------------------------------------------------------------------


def test_lovasz_closed_form_single_class() -> None:
    # Both voxels are class 0 with p0 = 0.8, 0.6: the Jaccard extension reduces to the mean error 0.3.
    probs = torch.tensor([[0.8, 0.2], [0.6, 0.4]])
    logits = probs.log().view(1, 2, 1, 1, 2)  # (B, X, Y, Z, C=2)
    target = torch.zeros(1, 2, 1, 1, dtype=torch.long)
    assert lovasz_softmax_loss(logits, target).item() == pytest.approx(0.3, rel=1e-5)


def test_lovasz_matches_per_class_reference() -> None:
    logits, target = _random_case(4, shape=(1, 4, 3, 2))
    valid = target != 255
    expected = _lovasz_reference(logits[valid].softmax(-1), target[valid])
    assert lovasz_softmax_loss(logits, target).item() == pytest.approx(expected.item(), rel=1e-5)


def test_lovasz_subsample_is_seeded_and_bounded() -> None:
    logits, target = _random_case(5)
    full = lovasz_softmax_loss(logits, target)
    assert lovasz_softmax_loss(logits, target, max_voxels=10_000).item() == pytest.approx(full.item())
    a = lovasz_softmax_loss(logits, target, max_voxels=50, generator=torch.Generator().manual_seed(7))
    b = lovasz_softmax_loss(logits, target, max_voxels=50, generator=torch.Generator().manual_seed(7))
    assert a.item() == b.item() and 0.0 <= a.item() <= 1.0


# --- ignore, mask, gradients ----------------------------------------------------------------------


def test_ignored_voxels_neither_count_nor_receive_gradient() -> None:
    logits, target = _random_case(6)
    ignored = target == 255
    logits.requires_grad_(True)
    terms = occupancy_loss(logits, target)
    terms["occ"].backward()
    assert logits.grad[ignored].abs().max() == 0
    assert logits.grad[~ignored].abs().sum() > 0 and torch.isfinite(logits.grad).all()
    # Changing ignored logits leaves every term unchanged; an explicit mask does the same as 255.
    other = logits.detach().clone()
    other[ignored] = 100.0
    again = occupancy_loss(other, target)
    masked = occupancy_loss(logits.detach(), target.clamp(max=FREE), mask=~ignored)
    for name, value in terms.items():
        assert again[name].item() == pytest.approx(value.item(), rel=1e-6), name
        assert masked[name].item() == pytest.approx(value.item(), rel=1e-6), name


def test_all_ignored_gives_zero_with_a_graph() -> None:
    logits = torch.randn(1, 2, 2, 2, C, requires_grad=True)
    terms = occupancy_loss(logits, torch.full((1, 2, 2, 2), 255))
    terms["occ"].backward()
    assert terms["occ"].item() == 0.0 and logits.grad.abs().sum() == 0


def test_occupancy_terms_equal_the_standalone_functions() -> None:
    logits, target = _random_case(8)
    terms = occupancy_loss(logits, target)
    assert terms["focal"].item() == pytest.approx(focal_loss(logits, target).item(), rel=1e-6)
    assert terms["geo_scal"].item() == pytest.approx(geo_scal_loss(logits, target).item(), rel=1e-6)
    assert terms["sem_scal"].item() == pytest.approx(sem_scal_loss(logits, target).item(), rel=1e-6)
    assert terms["lovasz"].item() == pytest.approx(lovasz_softmax_loss(logits, target).item(), rel=1e-6)
    parts = terms["focal"] + terms["geo_scal"] + terms["sem_scal"] + terms["lovasz"]
    assert terms["occ"].item() == pytest.approx(parts.item(), rel=1e-6)


def test_occupancy_loss_on_bf16_grid_is_finite() -> None:
    logits, target = _random_case(9, shape=(1, 20, 20, 4))
    logits = logits.bfloat16().requires_grad_(True)
    terms = occupancy_loss(logits, target, lovasz_max_voxels=500)
    terms["occ"].backward()
    assert all(torch.isfinite(v) for v in terms.values()) and torch.isfinite(logits.grad.float()).all()


# --- flow -----------------------------------------------------------------------------------------


def test_flow_weights_dynamic_static_and_free_by_construction() -> None:
    labels = torch.tensor([[[[0, 14, FREE]]]])  # dynamic car, static manmade, free
    target = torch.tensor([[[[[3.0, 0.0], [0.0, 0.0], [5.0, 5.0]]]]])  # (1, 1, 1, 3, 2)
    pred = torch.tensor([[[[[1.0, 0.0], [0.4, 0.2], [0.0, 0.0]]]]], requires_grad=True)
    # Per-voxel error = mean |Δ|: dynamic 1.0, static 0.3; the free voxel's error 5.0 must not count.
    expected = (1.0 * 1.0 + 0.01 * 0.3) / (1.0 + 0.01)
    loss = flow_loss(pred, target, labels)
    assert loss.item() == pytest.approx(expected, rel=1e-6)
    loss.backward()
    assert pred.grad[0, 0, 0, 2].abs().sum() == 0 and pred.grad[0, 0, 0, 0].abs().sum() > 0
    # An explicit dynamic mask overrides the threshold: here both occupied voxels count as static.
    static = flow_loss(pred, target, labels, dynamic_mask=torch.zeros_like(labels, dtype=torch.bool))
    assert static.item() == pytest.approx((1.0 + 0.3) / 2, rel=1e-6)


def test_flow_with_equal_weights_is_plain_l1_over_occupied() -> None:
    g = torch.Generator().manual_seed(10)
    pred, target = torch.randn(2, 4, 4, 2, 2, generator=g), torch.randn(2, 4, 4, 2, 2, generator=g)
    labels = torch.randint(0, C, (2, 4, 4, 2), generator=g)
    occupied = labels != FREE
    loss = flow_loss(pred, target, labels, static_weight=1.0)
    assert loss.item() == pytest.approx(F.l1_loss(pred[occupied], target[occupied]).item(), rel=1e-6)
    assert flow_loss(pred, target, torch.full_like(labels, FREE)).item() == 0.0


def test_the_flow_head_pays_for_moving_a_parked_car_as_for_a_moving_one() -> None:
    """mAVE scores parked agents too: the head's loss weighs them 1, the static world ``flow_static_weight``."""
    from drivepi.model import DrivePIConfig
    from drivepi.model.heads import DenseTargets, FlowHead

    head = FlowHead(DrivePIConfig.from_preset("tiny"))
    labels = torch.tensor([[[[0, 0, 14]]]])  # a moving car, a parked car, a building
    target = torch.tensor([[[[[4.0, 0.0], [0.0, 0.0], [0.0, 0.0]]]]])
    pred = torch.tensor([[[[[4.0, 0.0], [3.0, 1.0], [3.0, 1.0]]]]])  # the parked car and the building "move" alike
    head.forward = lambda inputs: pred
    l1 = head.loss(None, DenseTargets(labels, target, None))["flow/l1"]
    # Per-voxel error = mean |Δ|: 0 for the moving car, 2 for the parked car and for the building.
    assert l1.item() == pytest.approx((1.0 * 2.0 + head.static_weight * 2.0) / (2.0 + head.static_weight), rel=1e-6)


# --- action, language, total ----------------------------------------------------------------------


def test_action_loss_plain_and_masked() -> None:
    g = torch.Generator().manual_seed(11)
    pred, target = torch.randn(3, 6, 2, generator=g), torch.randn(3, 6, 2, generator=g)
    assert action_loss(pred, target).item() == pytest.approx(F.l1_loss(pred, target).item(), rel=1e-6)
    mask = torch.ones(3, 6, dtype=torch.bool)
    mask[1] = False  # sample 1 has no ground truth trajectory
    masked = action_loss(pred, target, mask)
    keep = [0, 2]
    assert masked.item() == pytest.approx(F.l1_loss(pred[keep], target[keep]).item(), rel=1e-6)


def test_lm_loss_shifts_inside_and_ignores_minus_100() -> None:
    g = torch.Generator().manual_seed(12)
    logits = torch.randn(2, 5, 11, generator=g, requires_grad=True)
    labels = torch.randint(0, 11, (2, 5), generator=g)
    labels[:, :2] = -100  # the prompt is not supervised
    expected = F.cross_entropy(logits[:, :-1].reshape(-1, 11), labels[:, 1:].reshape(-1), ignore_index=-100)
    loss = lm_loss(logits, labels)
    assert loss.item() == pytest.approx(expected.item(), rel=1e-6)
    loss.backward()
    assert logits.grad[:, -1].abs().sum() == 0  # the last position predicts nothing
    # Logits peaked on the *next* label give ~0: the shift is position t → label t+1.
    peaked = F.one_hot(labels[:, 1:].clamp(min=0), 11).float() * 30
    peaked = torch.cat([peaked, torch.zeros(2, 1, 11)], dim=1)  # (B, T, V)
    assert lm_loss(peaked, labels).item() == pytest.approx(0.0, abs=1e-6)
    empty = lm_loss(logits, torch.full((2, 5), -100))
    assert empty.item() == 0.0 and empty.requires_grad


def test_total_loss_weights_skips_and_rejects_unknown() -> None:
    terms = {
        "lm": torch.tensor(1.0),
        "occ": torch.tensor(2.0),
        "flow": torch.tensor(3.0),
        "action": torch.tensor(4.0),
        "focal": torch.tensor(100.0),
    }
    assert total_loss(terms).item() == pytest.approx(10.0)  # components such as "focal" not re-added
    assert total_loss(terms, {"lm": 0.5, "action": 2.0}).item() == pytest.approx(0.5 + 2 + 3 + 8)
    assert total_loss({"occ": torch.tensor(2.0)}).item() == pytest.approx(2.0)
    with pytest.raises(ValueError, match="unknown loss weights"):
        total_loss(terms, {"llm": 1.0})
    with pytest.raises(ValueError, match="no loss term"):
        total_loss({"focal": torch.tensor(1.0)})


def test_centre_targets_peak_at_each_agent_and_its_offset_inside_the_cell() -> None:
    from drivepi.model.losses import centre_targets

    boxes = torch.tensor([[2.0, -3.5, 0.8, 4.5, 1.9, 1.7, 0.5, 6.0, -1.0],   # a car, driving
                          [-10.3, 7.9, 0.9, 0.7, 0.7, 1.8, -2.0, 0.0, 0.0],  # a pedestrian, standing
                          [90.0, 0.0, 0.8, 4.5, 1.9, 1.7, 0.0, 0.0, 0.0]])  # beyond the map: left out
    heatmap, centres, code, velocity = centre_targets(boxes, torch.tensor([0, 7, 0]), (8, 100, 100), (-40.0, -40.0), 0.8)
    assert centres.tolist() == [[0, 52, 45], [7, 37, 59]]
    assert torch.allclose(code[:, :2], torch.tensor([[0.5, 0.625], [0.125, 0.875]]), atol=1e-5)  # offset in the cell
    assert torch.allclose(code[:, 3:6].exp(), boxes[:2, 3:6]) and torch.allclose(code[:, 2], boxes[:2, 2])
    assert torch.allclose(torch.atan2(code[:, 6], code[:, 7]), boxes[:2, 6])
    assert velocity.tolist() == [[6.0, -1.0], [0.0, 0.0]]
    assert heatmap[0, 52, 45] == 1 and heatmap[7, 37, 59] == 1 and int((heatmap == 1).sum()) == 2
    assert heatmap[0].sum() > heatmap[7].sum() > 1  # the bigger agent spreads wider; neighbours are below 1
    assert heatmap[1:7].sum() == 0


def test_centre_focal_loss_rewards_the_true_peaks_and_stays_finite() -> None:
    from drivepi.model.losses import centre_focal_loss

    target = torch.zeros(1, 2, 6, 6)
    target[0, 1, 2, 3] = 1.0
    target[0, 1, 2, 2] = 0.6
    right = torch.full_like(target, -8.0)
    right[0, 1, 2, 3] = 8.0
    wrong = torch.full_like(target, -8.0)
    wrong[0, 0, 4, 4] = 8.0
    assert centre_focal_loss(right, target) < 0.01 < centre_focal_loss(wrong, target)
    assert torch.isfinite(centre_focal_loss(torch.full_like(target, 50.0), torch.zeros_like(target)))
