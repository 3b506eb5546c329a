"""Training losses of DrivePI (DESIGN §2): occupancy, flow, action, language modelling, and their total.

Every function takes raw head outputs and ground truth, returns a scalar tensor (or a dict of them),
stays differentiable, and returns a graph-connected zero instead of NaN when nothing is supervised.

Example::

    terms = occupancy_loss(occ_logits, occ_labels)  # {"focal", "geo_scal", "sem_scal", "lovasz", "occ"}
    terms["flow"] = flow_loss(flow_pred, flow_gt, occ_labels)
    terms["action"] = action_loss(traj_pred, traj_gt)
    terms["lm"] = lm_loss(lm_logits, labels)
    loss = total_loss(terms)  # λ1·lm + λ2·occ + λ3·flow + λ4·action
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from drivepi.clients.wire import FREE_LABEL

OCC_IGNORE_INDEX = 255
LM_IGNORE_INDEX = -100
TOTAL_TERMS = ("lm", "occ", "flow", "action", "ground", "objects")
_EPS = 1e-7


# --- helpers ---------------------------------------------------------------------------------------


def _zero(like: Tensor) -> Tensor:
    """A zero that is still connected to ``like``'s graph, so ``backward()`` works on an empty batch."""
    return like.sum() * 0.0


def _neg_log(x: Tensor) -> Tensor:
    """BCE against a target of 1, i.e. ``-log x``, clamped so a ratio of 0 (or 1 + rounding) stays finite."""
    return -torch.log(x.clamp(min=_EPS, max=1.0))


def _flatten_valid(
    logits: Tensor, target: Tensor, ignore_index: int | None, mask: Tensor | None
) -> tuple[Tensor, Tensor]:
    """[..., C] logits and [...] labels → the supervised voxels only: [N, C] float32 and [N] long."""
    num_classes = logits.shape[-1]
    if logits.shape[:-1] != target.shape:
        raise ValueError(f"logits {tuple(logits.shape)} and target {tuple(target.shape)} disagree")
    flat_logits = logits.reshape(-1, num_classes)  # (B·X·Y·Z, C)
    flat_target = target.reshape(-1).long()  # (B·X·Y·Z,)
    valid = None
    if ignore_index is not None:
        valid = flat_target != ignore_index
    if mask is not None:
        mask_flat = mask.reshape(-1).bool()  # (B·X·Y·Z,)
        valid = mask_flat if valid is None else valid & mask_flat
    if valid is not None:
        # Boolean indexing copies only the supervised rows; with no ignore index and no mask, no copy.
        flat_logits, flat_target = flat_logits[valid], flat_target[valid]
    # float32: softmax statistics summed over a million voxels lose too much in bf16/fp16.
    return flat_logits.float(), flat_target


# --- occupancy: per-term functions on flattened voxels ---------------------------------------------


def _focal_flat(logits: Tensor, target: Tensor, gamma: float, alpha: Tensor | None) -> Tensor:
    """Softmax focal loss on [N, C] logits, averaged over the N voxels."""
    # log p_t = z_t − logsumexp(z): no [N, C] log-softmax is kept alive beyond what autograd needs.
    log_pt = logits.gather(1, target[:, None]).squeeze(1) - torch.logsumexp(logits, dim=1)
    loss = -log_pt
    if gamma != 0.0:
        # Clamp: rounding can push p_t a hair above 1, and a negative base breaks a fractional gamma.
        loss = loss * (1.0 - log_pt.exp()).clamp(min=0.0) ** gamma
    if alpha is not None:
        loss = loss * alpha.to(loss)[target]
    # Normalised by the voxel count, as in RetinaNet: alpha re-weights classes, it does not renormalise.
    return loss.mean()


def _geo_scal_flat(probs: Tensor, target: Tensor, free_index: int) -> Tensor:
    """MonoScene geometric scene-class affinity: precision, recall, specificity of "occupied"."""
    empty_p = probs[:, free_index]
    occupied_p = 1.0 - empty_p
    occupied_t = (target != free_index).to(probs.dtype)
    num_occupied, num_empty = occupied_t.sum(), (1.0 - occupied_t).sum()
    hit = (occupied_t * occupied_p).sum()
    precision = hit / occupied_p.sum().clamp(min=_EPS)
    recall = hit / num_occupied.clamp(min=_EPS)
    specificity = ((1.0 - occupied_t) * empty_p).sum() / num_empty.clamp(min=_EPS)
    # A term whose ground truth is empty (an all-free or all-occupied batch) is undefined: drop it.
    zero = torch.zeros_like(precision)
    return (
        _neg_log(precision)
        + torch.where(num_occupied > 0, _neg_log(recall), zero)
        + torch.where(num_empty > 0, _neg_log(specificity), zero)
    )


def _sem_scal_flat(probs: Tensor, target: Tensor) -> Tensor:
    """MonoScene semantic scene-class affinity, vectorised over classes, averaged over present classes."""
    num_voxels, num_classes = probs.shape
    # Per-class sums from [C] vectors only; scatter_add avoids an [N, C] one-hot.
    count = torch.bincount(target, minlength=num_classes).to(probs.dtype)  # (C,) voxels labelled c
    prob_sum = probs.sum(0)  # (C,) Σ p_c
    p_true = probs.gather(1, target[:, None]).squeeze(1)  # (N,) p of the labelled class
    hit = torch.zeros(num_classes, dtype=probs.dtype, device=probs.device).scatter_add(0, target, p_true)
    precision = hit / prob_sum.clamp(min=_EPS)
    recall = hit / count.clamp(min=_EPS)
    # Σ (1−p)(1−y) = (N − Σp) − (count − hit): specificity without touching [N, C] again.
    num_negative = num_voxels - count
    specificity = ((num_voxels - prob_sum) - (count - hit)) / num_negative.clamp(min=_EPS)
    zero = torch.zeros_like(precision)
    per_class = (
        torch.where(prob_sum > 0, _neg_log(precision), zero)
        + _neg_log(recall)
        + torch.where(num_negative > 0, _neg_log(specificity), zero)
    )
    present = count > 0  # MonoScene averages over classes present in the ground truth only
    return (per_class * present).sum() / present.sum().clamp(min=1)


def _lovasz_gradient(fg_sorted: Tensor) -> Tensor:
    """Gradient of the Lovász extension of the Jaccard loss, per row of [K, N] sorted foreground flags."""
    num_fg = fg_sorted.sum(1, keepdim=True)  # (K, 1)
    intersection = num_fg - fg_sorted.cumsum(1)
    union = num_fg + (1.0 - fg_sorted).cumsum(1)  # ≥ num_fg ≥ 1 for a present class
    jaccard = 1.0 - intersection / union
    # Discrete derivative along the sorted order: the weight each sorted error gets.
    return torch.cat([jaccard[:, :1], jaccard[:, 1:] - jaccard[:, :-1]], dim=1)


def _lovasz_flat(probs: Tensor, target: Tensor) -> Tensor:
    """Lovász-softmax over [N, C] probabilities, averaged over the classes present in ``target``."""
    num_classes = probs.shape[1]
    present = torch.bincount(target, minlength=num_classes) > 0
    classes = present.nonzero().squeeze(1)  # (K,)
    # All present classes at once in [K, N] layout so the sort runs along contiguous rows.
    fg = (target[None, :] == classes[:, None]).to(probs.dtype)  # (K, N)
    errors = (fg - probs[:, classes].t()).abs()  # (K, N)
    errors_sorted, order = torch.sort(errors, dim=1, descending=True)
    grad = _lovasz_gradient(fg.gather(1, order))  # constant w.r.t. the logits
    return (errors_sorted * grad).sum(1).mean()


# --- occupancy: public API -------------------------------------------------------------------------


def focal_loss(
    logits: Tensor,
    target: Tensor,
    *,
    gamma: float = 2.0,
    alpha: Tensor | None = None,
    ignore_index: int | None = OCC_IGNORE_INDEX,
    mask: Tensor | None = None,
) -> Tensor:
    """Multi-class softmax focal loss ``−α_t (1−p_t)^γ log p_t``, mean over supervised voxels.

    ``logits`` [B, X, Y, Z, C], ``target`` long [B, X, Y, Z]; ``alpha`` optional per-class weights [C];
    ``mask`` optional bool [B, X, Y, Z] (True = supervised), combined with ``ignore_index``.
    """
    flat_logits, flat_target = _flatten_valid(logits, target, ignore_index, mask)
    if flat_target.numel() == 0:
        return _zero(logits)
    return _focal_flat(flat_logits, flat_target, gamma, alpha)


def geo_scal_loss(
    logits: Tensor,
    target: Tensor,
    *,
    free_index: int = FREE_LABEL,
    ignore_index: int | None = OCC_IGNORE_INDEX,
    mask: Tensor | None = None,
) -> Tensor:
    """Geometric scene-class affinity (MonoScene): −log occupied precision, recall, and free specificity.

    Same shapes and masking as :func:`focal_loss`; ``free_index`` is the empty class.
    """
    flat_logits, flat_target = _flatten_valid(logits, target, ignore_index, mask)
    if flat_target.numel() == 0:
        return _zero(logits)
    return _geo_scal_flat(flat_logits.softmax(1), flat_target, free_index)


def sem_scal_loss(
    logits: Tensor, target: Tensor, *, ignore_index: int | None = OCC_IGNORE_INDEX, mask: Tensor | None = None
) -> Tensor:
    """Semantic scene-class affinity (MonoScene): per class −log precision, recall, specificity.

    Averaged over the classes present in the supervised ground truth; shapes as :func:`focal_loss`.
    """
    flat_logits, flat_target = _flatten_valid(logits, target, ignore_index, mask)
    if flat_target.numel() == 0:
        return _zero(logits)
    return _sem_scal_flat(flat_logits.softmax(1), flat_target)


def _subsample(
    probs: Tensor, target: Tensor, max_voxels: int | None, generator: torch.Generator | None
) -> tuple[Tensor, Tensor]:
    """At most ``max_voxels`` random rows: Lovász's [K, N] sort is the occupancy loss's memory peak."""
    num_voxels = target.numel()
    if max_voxels is None or num_voxels <= max_voxels:
        return probs, target
    # Draw on the generator's device (CPU when given) so seeded runs are reproducible anywhere.
    device = generator.device if generator is not None else probs.device
    keep = torch.randperm(num_voxels, generator=generator, device=device)[:max_voxels].to(probs.device)
    return probs[keep], target[keep]


def lovasz_softmax_loss(
    logits: Tensor,
    target: Tensor,
    *,
    ignore_index: int | None = OCC_IGNORE_INDEX,
    mask: Tensor | None = None,
    max_voxels: int | None = None,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Lovász-softmax (Berman et al., CVPR 2018) over present classes, the free class included.

    Written by hand: no maintained PyPI library ships it (the authors' reference is a repository
    script, not a package). ``max_voxels`` caps the voxels sorted, drawn at random with ``generator``.
    """
    flat_logits, flat_target = _flatten_valid(logits, target, ignore_index, mask)
    if flat_target.numel() == 0:
        return _zero(logits)
    probs, flat_target = _subsample(flat_logits.softmax(1), flat_target, max_voxels, generator)
    return _lovasz_flat(probs, flat_target)


def occupancy_loss(
    logits: Tensor,
    target: Tensor,
    *,
    mask: Tensor | None = None,
    ignore_index: int | None = OCC_IGNORE_INDEX,
    free_index: int = FREE_LABEL,
    gamma: float = 2.0,
    alpha: Tensor | None = None,
    lovasz_max_voxels: int | None = None,
    generator: torch.Generator | None = None,
) -> dict[str, Tensor]:
    """All four occupancy terms from one flatten and one softmax.

    ``logits`` [B, X, Y, Z, C] (C = 17), ``target`` long [B, X, Y, Z] (16 = free, 255 = ignored).
    Returns ``{"focal", "geo_scal", "sem_scal", "lovasz", "occ"}`` where ``occ`` is their plain sum.
    """
    flat_logits, flat_target = _flatten_valid(logits, target, ignore_index, mask)
    if flat_target.numel() == 0:
        zero = _zero(logits)
        return dict.fromkeys(("focal", "geo_scal", "sem_scal", "lovasz", "occ"), zero)
    probs = flat_logits.softmax(1)  # (N, C), shared by the three probability-based terms
    terms = {
        "focal": _focal_flat(flat_logits, flat_target, gamma, alpha),
        "geo_scal": _geo_scal_flat(probs, flat_target, free_index),
        "sem_scal": _sem_scal_flat(probs, flat_target),
        "lovasz": _lovasz_flat(*_subsample(probs, flat_target, lovasz_max_voxels, generator)),
    }
    terms["occ"] = terms["focal"] + terms["geo_scal"] + terms["sem_scal"] + terms["lovasz"]
    return terms


# --- flow, action, language ------------------------------------------------------------------------


FLOW_DYNAMIC_THRESHOLD = 0.2  # m/s: a voxel moving faster than this is dynamic


def flow_loss(
    pred: Tensor,
    target: Tensor,
    labels: Tensor,
    *,
    dynamic_mask: Tensor | None = None,
    dynamic_threshold: float = FLOW_DYNAMIC_THRESHOLD,
    dynamic_weight: float = 1.0,
    static_weight: float = 0.01,
    free_index: int = FREE_LABEL,
    ignore_index: int | None = OCC_IGNORE_INDEX,
) -> Tensor:
    """Weighted L1 on occupancy flow over voxels that are occupied in the ground truth.

    ``pred``/``target`` [B, X, Y, Z, 2] m/s, ``labels`` long [B, X, Y, Z]. A voxel is dynamic when
    ``dynamic_mask`` says so or, without one, when ‖target‖ > ``dynamic_threshold``; dynamic voxels
    weigh ``dynamic_weight``, other occupied ones ``static_weight``, free and ignored ones 0 — so the
    few moving voxels are not drowned by the static world. Per voxel the error is the mean of
    |Δvx| and |Δvy|; the sum is divided by the sum of weights (equal weights → plain L1 mean).
    """
    if pred.shape != target.shape or pred.shape[:-1] != labels.shape:
        raise ValueError(
            f"pred {tuple(pred.shape)}, target {tuple(target.shape)}, labels {tuple(labels.shape)} disagree"
        )
    occupied = labels != free_index
    if ignore_index is not None:
        occupied = occupied & (labels != ignore_index)
    if dynamic_mask is None:
        dynamic_mask = target.float().norm(dim=-1) > dynamic_threshold
    weight = torch.where(dynamic_mask.bool(), dynamic_weight, static_weight) * occupied  # (B, X, Y, Z)
    error = (pred.float() - target.float()).abs().mean(-1)  # (B, X, Y, Z)
    total_weight = weight.sum()
    return (error * weight).sum() / total_weight.clamp(min=_EPS)


def flow_direction_loss(pred: Tensor, target: Tensor, labels: Tensor, *, dynamic_threshold: float = FLOW_DYNAMIC_THRESHOLD,
                        free_index: int = FREE_LABEL) -> Tensor:
    """Mean 1 − cos(pred, target) over occupied voxels moving faster than ``dynamic_threshold`` (0 if none).

    The L1 of :func:`flow_loss` pays as much for a slow voxel's wrong heading as for a small speed error;
    this term is the heading alone, scale-free.
    """
    moving = (target.float().norm(dim=-1) > dynamic_threshold) & (labels != free_index)
    if not moving.any():
        return _zero(pred)
    return (1 - F.cosine_similarity(pred[moving].float(), target[moving].float(), dim=-1, eps=1e-6)).mean()


def action_loss(pred: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """L1 between trajectories ``pred``/``target`` [B, 6, 2], mean over elements.

    ``mask`` optional bool, broadcastable to [B, 6] (per waypoint) or [B, 1] (per sample): only
    True entries count, and the mean is over those.
    """
    if pred.shape != target.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)} disagree")
    error = (pred.float() - target.float()).abs()  # (B, 6, 2)
    if mask is None:
        return error.mean()
    weight = mask.to(error.dtype).unsqueeze(-1).expand_as(error)  # (B, 6, 2)
    return (error * weight).sum() / weight.sum().clamp(min=1.0)


def lm_loss(logits: Tensor, labels: Tensor, *, ignore_index: int = LM_IGNORE_INDEX) -> Tensor:
    """Next-token cross-entropy, mean over supervised tokens.

    ``labels`` [B, T] are aligned with ``logits`` [B, T, V] positions (HF convention: labels = input ids
    with unsupervised positions set to ``ignore_index``); the shift happens here, position t predicts
    label t+1.
    """
    if logits.shape[:-1] != labels.shape:
        raise ValueError(f"logits {tuple(logits.shape)} and labels {tuple(labels.shape)} disagree")
    shift_logits = logits[:, :-1]  # (B, T−1, V)
    shift_labels = labels[:, 1:]  # (B, T−1)
    supervised = shift_labels != ignore_index
    # Only the supervised rows are copied (and upcast): with a 152k vocabulary a full-sequence copy is
    # hundreds of MB, while answers are a small part of a sequence that is mostly vision tokens.
    picked = shift_logits[supervised].float()  # (M, V)
    if picked.shape[0] == 0:
        return _zero(logits)
    return F.cross_entropy(picked, shift_labels[supervised].long())


def total_loss(terms: dict[str, Tensor], weights: dict[str, float] | None = None) -> Tensor:
    """λ1·lm + λ2·occ + λ3·flow + λ4·action (+ our grounding probe), all λ = 1 unless ``weights`` overrides some.

    Terms absent from ``terms`` are skipped (a batch without text has no ``lm``); other keys, such as
    the occupancy components, are ignored. An unknown key in ``weights`` is an error, not a silent no-op.
    """
    lambdas = dict.fromkeys(TOTAL_TERMS, 1.0)
    if weights is not None:
        unknown = set(weights) - set(TOTAL_TERMS)
        if unknown:
            raise ValueError(f"unknown loss weights {sorted(unknown)}; expected some of {list(TOTAL_TERMS)}")
        lambdas.update(weights)
    present = [name for name in TOTAL_TERMS if name in terms]
    if not present:
        raise ValueError(f"no loss term to sum; expected some of {list(TOTAL_TERMS)}, got {sorted(terms)}")
    return torch.stack([lambdas[name] * terms[name].float() for name in present]).sum()


# --- agent centres (heads.ObjectHead) ---------------------------------------------------------------


def gaussian_radius(length: Tensor, width: Tensor, min_overlap: float = 0.1) -> Tensor:
    """CornerNet's radius (cells) within which a corner shifted by it still gives a box of IoU ≥ ``min_overlap``
    with the true one: the smallest root of its three cases (both corners inside, outside, one each)."""
    total, area = length + width, length * width
    r1 = (total + torch.sqrt(total**2 - 4 * area * (1 - min_overlap) / (1 + min_overlap))) / 2
    r2 = (2 * total + torch.sqrt(4 * total**2 - 16 * (1 - min_overlap) * area)) / 8
    b3 = -2 * min_overlap * total
    r3 = (b3 + torch.sqrt(b3**2 - 16 * min_overlap * (min_overlap - 1) * area)) / (8 * min_overlap)
    return torch.minimum(torch.minimum(r1, r2), r3)


BOX_CODE = 8  # a centre's regression: offset in its cell (2), z, log length, log width, log height, sin and cos of yaw


def centre_targets(boxes: Tensor, labels: Tensor, shape: tuple[int, int, int], origin: tuple[float, float],
                   cell: float, min_radius: int = 1) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """One scene's centre-heatmap targets (CenterNet/CenterPoint): ``boxes`` [M, ≥7] (x, y, z, length, width,
    height, yaw, …: ego frame, metres) of ``labels`` [M] → (heatmap [C, X, Y] with a Gaussian of each box's size
    peaking at 1 on its centre cell, the centres' cells [N, 3] (class, i, j) of the N boxes inside the map, and
    their regression targets [N, BOX_CODE]: the offset inside the cell in [0, 1), z, the log of the three sizes,
    sin and cos of the yaw, and their velocities [N, 2] (``boxes``' columns 7 and 8; zeros where it has none))."""
    classes, nx, ny = shape
    heatmap = torch.zeros(shape, dtype=torch.float32, device=boxes.device)
    at = (boxes[:, :2].float() - boxes.new_tensor(origin)) / cell  # (M, 2) in cells
    cells = at.floor().long()
    inside = (cells[:, 0] >= 0) & (cells[:, 0] < nx) & (cells[:, 1] >= 0) & (cells[:, 1] < ny) & (labels < classes)
    at, cells, labels, boxes = at[inside], cells[inside], labels[inside].long(), boxes[inside].float()
    sizes = boxes[:, 3:5] / cell
    radii = gaussian_radius(sizes[:, 0], sizes[:, 1]).floor().long().clamp(min=min_radius)
    for (i, j), label, radius in zip(cells.tolist(), labels.tolist(), radii.tolist()):
        sigma = (2 * radius + 1) / 6
        offsets = torch.arange(-radius, radius + 1, device=boxes.device)
        bump = torch.exp(-(offsets[:, None] ** 2 + offsets[None, :] ** 2) / (2 * sigma**2))
        rows, cols = slice(max(i - radius, 0), min(i + radius + 1, nx)), slice(max(j - radius, 0), min(j + radius + 1, ny))
        piece = bump[rows.start - i + radius : rows.stop - i + radius, cols.start - j + radius : cols.stop - j + radius]
        heatmap[label, rows, cols] = torch.maximum(heatmap[label, rows, cols], piece)
    code = torch.cat([at - cells, boxes[:, 2:3], boxes[:, 3:6].clamp(min=1e-3).log(),
                      boxes[:, 6:7].sin(), boxes[:, 6:7].cos()], dim=1)
    velocity = boxes[:, 7:9] if boxes.shape[1] >= 9 else boxes.new_zeros(len(boxes), 2)
    return heatmap, torch.cat([labels[:, None], cells], dim=1), code, velocity


def centre_focal_loss(logits: Tensor, heatmap: Tensor, alpha: float = 2.0, beta: float = 4.0) -> Tensor:
    """CenterNet's penalty-reduced focal loss of heatmap ``logits`` against Gaussian ``heatmap`` targets (same
    shape), summed and divided by the number of peaks (at least 1)."""
    prob = torch.sigmoid(logits.float()).clamp(_EPS, 1 - _EPS)
    peak = heatmap >= 1
    positive = ((1 - prob) ** alpha * _neg_log(prob))[peak].sum()
    negative = ((1 - heatmap) ** beta * prob**alpha * _neg_log(1 - prob))[~peak].sum()
    return (positive + negative) / peak.sum().clamp(min=1)
